"""The dataset card: a README generated from a dataset's metadata (README.md inside a Zarr
folder; the `card` root attribute of an HDF5 file; printed by `cloudaug inspect --card`)."""
from __future__ import annotations


def _f(x, nd=3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def render_card(meta: dict) -> str:
    c = meta.get("counts", {})
    st = meta.get("storage", {})
    sp = meta.get("splits", {})
    stats = meta.get("stats", {})
    lines = [
        "# cloudaug dataset",
        "",
        "Point-cloud training set for lateral (steering) control, made by "
        f"cloudaug {meta.get('versions', {}).get('cloudaug', '?')} from unlabeled monocular "
        "driving video (after Müller, Khan, Cremers, arXiv 2203.10662): every base frame "
        "yields the reference cloud and clouds of synthetic laterally offset cameras, "
        "each labelled with the lateral offset dx of a look-ahead target and a steering angle.",
        "",
        "## Contents",
        "",
        f"- samples: {c.get('samples')} clouds of {c.get('points_per_sample')} points",
        f"- frames: {c.get('frames')}, sequences: {c.get('sequences')} "
        f"({', '.join(meta.get('sequence_names', []))})",
        f"- storage: {st.get('format')} (schema_version {meta.get('schema_version')}), "
        f"compression {st.get('compression')}, {st.get('points_chunk_samples')} samples per points chunk"
        + (f", {st.get('samples_per_shard')} per shard" if st.get("samples_per_shard") else ""),
        f"- created: {meta.get('created')}",
        f"- config hash: `{meta.get('config_hash')}`",
        f"- input fingerprint: `{meta.get('input_fingerprint')}`",
        f"- content hash: `{meta.get('content_hash')}`",
        "",
        "## Splits",
        "",
        f"{sp.get('method', '')}.",
        "",
        "| split | samples | frame ranges (sequence: first-last) | dx mean | dx std | dx min | dx max |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, n in (sp.get("counts") or {}).items():
        dx = (stats.get(name) or {}).get("dx") or {}
        ranges = ", ".join(f"{q}: {a}-{b}" for q, a, b in (sp.get("frame_ranges") or {}).get(name, []))
        lines.append(f"| {name} | {n} | {ranges or '-'} | {_f(dx.get('mean'))} | {_f(dx.get('std'))} "
                     f"| {_f(dx.get('min'))} | {_f(dx.get('max'))} |")
    lines += ["", "## Labels", ""]
    for k, v in (meta.get("label") or {}).items():
        lines.append(f"- `{k}`: {v}")
    lines += ["", "## Conventions", ""]
    for k, v in (meta.get("conventions") or {}).items():
        lines.append(f"- {k}: {v}")
    lines += ["", "## Arrays", "", "| name | dtype | shape | unit | description |", "|---|---|---|---|---|"]
    for name, a in (meta.get("arrays") or {}).items():
        lines.append(f"| `{name}` | {a.get('dtype')} | {tuple(a.get('shape', []))} | {a.get('unit')} "
                     f"| {a.get('description')} |")
    q = meta.get("quality") or {}
    if q:
        lines += ["", "## Quality report", ""]
        for stage, vals in q.items():
            if isinstance(vals, dict):
                flat = ", ".join(f"{k}={_f(v)}" for k, v in vals.items() if not isinstance(v, (dict, list)))
                lines.append(f"- {stage}: {flat or '(see metadata)'}")
            else:
                lines.append(f"- {stage}: {vals}")
    lines += [
        "", "## Loading", "",
        "```python",
        "from cloudaug.data import CloudDataset, open_dataset",
        "ds = CloudDataset(PATH, split=\"train\")     # PyTorch: dict of tensors per sample",
        "with open_dataset(PATH) as r:              # numpy, no torch needed",
        "    pts, dx = r.points(0), r[\"samples/dx\"][0]",
        "```",
        "",
        "Without cloudaug: the arrays are plain Zarr v3 (zarr-python >= 3) or HDF5 (stock h5py) "
        "arrays under the names above; metadata is in the root attributes.",
        "",
        "`cloudaug validate PATH` checks schema, values and the per-array checksums.",
        "",
    ]
    return "\n".join(lines)
