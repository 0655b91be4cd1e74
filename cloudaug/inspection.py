"""Looking at a cloudaug dataset: summary (inspect), validate, show (figure), export_ply.

Each function takes the dataset path; user-facing failures raise CloudaugError with one
line naming the file and the problem.
"""
from __future__ import annotations

import hashlib
import os
import zlib
from pathlib import Path

import numpy as np

from cloudaug import CloudaugError
from cloudaug.data import open_dataset
from cloudaug.shards.meta import DatasetMeta
from cloudaug.shards.schema import SCHEMA, SPLIT_NAMES, check_shapes, infer_dims, present
from cloudaug.shards.splits import _scalar_stats
from cloudaug.shards.reader import open_backend
from cloudaug.shards.writer import content_hash, metadata_hash

REQUIRED_ATTRS = ("format", "schema_version", "created", "versions", "config", "config_hash",
                  "input_fingerprint", "conventions", "label", "quality", "counts", "splits", "stats",
                  "content_hash")      # and metadata_hash from schema 1.1 on
MAX_ABS_DX = 100.0       # m; any |dx| beyond this is a broken label
MAX_ABS_OFFSET = 50.0    # m


def size_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum((Path(dp) / f).stat().st_size for dp, _, fs in os.walk(path) for f in fs)


# ----------------------------------------------------------------------------- summary

def summary(path) -> dict:
    """Everything `cloudaug inspect --json` prints: counts, arrays, splits, label and
    n_valid stats, config, quality, storage and provenance."""
    path = Path(path)
    with open_dataset(path) as r:
        m = r.meta
        b = r.backend
        arrays = {n: {"shape": list(b.shape(n)), "dtype": str(b.dtype(n))} for n in b.names()}
        splits = {s: {"count": int(len(r.split(s))),
                      "frame_ranges": m.frame_ranges(s)}
                  for s in SPLIT_NAMES}
        labels = {k: _scalar_stats(np.asarray(r[f"samples/{k}"])) for k in ("dx", "steer", "offset", "n_valid")}
        offsets = np.asarray(r["samples/offset"])
        per_offset = {}
        for o in np.unique(offsets):
            nv = np.asarray(r["samples/n_valid"])[offsets == o]
            per_offset[f"{float(o):+.3f}"] = {"samples": int(len(nv)), "n_valid_mean": float(nv.mean()),
                                              "n_valid_min": int(nv.min())}
        from cloudaug.viz.quality import bend_coverage
        bends = (bend_coverage(np.asarray(r["samples/dx"]), offsets, np.asarray(r["samples/yaw"]), m.lookahead_m)
                 if m.lookahead_m else None)
        return {
            "path": str(path),
            "format": r.format,
            "schema_version": ".".join(map(str, m.schema_version)),
            "created": m.created,
            "versions": m.versions,
            "counts": {"samples": r.num_samples, "points_per_sample": r.num_points,
                       "frames": int(b.shape("frames/T_wc")[0]), "sequences": int(b.shape("sequences/K")[0])},
            "sequence_names": r.sequence_names,
            "arrays": arrays,
            "splits": splits,
            "label": m.label,
            "labels": labels,
            "per_offset": per_offset,
            "bend_coverage": bends,
            "split_stats": m.stats,
            "config": m.config,
            "config_hash": m.config_hash,
            "input_fingerprint": m.input_fingerprint,
            "content_hash": m.content_hash,
            "quality": m.quality,
            "storage": m.storage,
            "size_bytes": size_bytes(path),
        }


def card(path) -> str:
    with open_dataset(path) as r:
        return r.card


def format_summary(s: dict) -> str:
    c = s["counts"]
    lines = [f"{s['path']}: cloudaug dataset ({s['format']}, schema_version {s['schema_version']}, "
             f"{s['size_bytes'] / 1e6:.1f} MB)",
             f"  samples {c['samples']} x {c['points_per_sample']} points, frames {c['frames']}, "
             f"sequences {c['sequences']} ({', '.join(s['sequence_names'])})",
             "  splits: " + ", ".join(f"{k} {v['count']}" for k, v in s["splits"].items())]
    for k, st in s["labels"].items():
        if st["mean"] is None:
            continue
        lines.append(f"  {k:8s} mean {st['mean']:9.3f}  std {st['std']:8.3f}  min {st['min']:9.3f}  "
                     f"max {st['max']:9.3f}")
    lines.append("  n_valid per offset: " + ", ".join(
        f"{o}: {v['n_valid_mean']:.0f} (min {v['n_valid_min']})" for o, v in s["per_offset"].items()))
    b = s.get("bend_coverage")
    if b and b["reference_samples"]:
        from cloudaug.viz.quality import sparse_bend_sides
        few = sparse_bend_sides(b)                   # the report's rule
        lines.append(f"  bends: {100 * b['left']:.0f} % of reference samples look into a left bend, "
                     f"{100 * b['right']:.0f} % into a right one (|dx| > {b['threshold_m']:.2f} m)"
                     + (f"; warning: few {' and '.join(few)} bends, a policy learns the bends its data shows"
                        if few else ""))
    lines.append(f"  config hash {s['config_hash']}")
    lines.append(f"  input fingerprint {s['input_fingerprint']}")
    lines.append(f"  created {s['created']} with cloudaug {(s['versions'] or {}).get('cloudaug')}")
    for stage, q in (s["quality"] or {}).items():
        if isinstance(q, dict):
            flat = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                             for k, v in q.items() if not isinstance(v, (dict, list)))
            lines.append(f"  quality.{stage}: {flat}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- validate

def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(len(mask), -1).any(1) if mask.ndim > 1 else mask)[0])


def _value_problems(name: str, x: np.ndarray, r0: int, ctx: dict) -> list[str]:
    """Range checks of rows r0.. of array `name`; each problem names the first bad index."""
    out: list[str] = []
    if len(x) == 0:
        return out

    def bad(mask, what):
        if mask.any():
            i = _first(mask)
            rows = int(mask.reshape(len(mask), -1).any(1).sum()) if mask.ndim > 1 else int(mask.sum())
            out.append(f"{name}[{r0 + i}]: {what} ({rows} rows)")

    if x.dtype.kind == "f":
        fin = ~np.isfinite(x)
        bad(fin, "non-finite value")
        if fin.any():
            return out
    if name == "samples/points":
        bad(x[..., 2] < 0, "point behind the camera (z < 0)")
        if ctx.get("max_depth"):
            bad(x[..., 2] > ctx["max_depth"] * 1.001 + 1e-3, f"point beyond max_depth {ctx['max_depth']} m")
    elif name == "samples/n_valid":
        bad(x < 0, "negative n_valid")
        bad(x == 0, "empty cloud (n_valid = 0: its points are zeros)")
    elif name == "samples/dx":
        bad(np.abs(x) > MAX_ABS_DX, f"|dx| > {MAX_ABS_DX} m")
    elif name == "samples/steer":
        bad(np.abs(x) >= np.pi / 2, "|steer| >= pi/2")
        dx = ctx.get("dx")
        if ctx.get("alpha") is not None and dx is not None:
            want = np.arctan(ctx["alpha"] * dx[r0:r0 + len(x)].astype(np.float64))
            ok = np.abs(x - want) <= 1e-4 + 1e-4 * np.abs(want)
            if ctx.get("max_steer"):
                ok |= np.abs(x - np.clip(want, -ctx["max_steer"], ctx["max_steer"])) <= 1e-4
            bad(~ok, f"steer does not equal atan({ctx['alpha']} * dx)")
    elif name == "samples/offset":
        bad(np.abs(x) > MAX_ABS_OFFSET, f"|offset| > {MAX_ABS_OFFSET} m")
    elif name == "samples/frame":
        bad((x < 0) | (x >= ctx["F"]), f"frame index outside [0, {ctx['F']})")
    elif name == "samples/sequence":
        bad((x < 0) | (x >= ctx["Q"]), f"sequence index outside [0, {ctx['Q']})")
    elif name == "frames/T_wc":
        bad(np.abs(x[:, 3] - [0, 0, 0, 1]).max(1) > 1e-9, "last row is not [0, 0, 0, 1]")
        R = x[:, :3, :3]
        err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max((1, 2))
        bad((err > 1e-4) | (np.linalg.det(R) < 0), "rotation is not orthonormal with det +1")
    elif name == "sequences/K":
        bad(np.abs(x[:, 2] - [0, 0, 1]).max(1) > 1e-9, "last row is not [0, 0, 1]")
        bad((x[:, 0, 0] <= 0) | (x[:, 1, 1] <= 0), "fx or fy <= 0")
    elif name == "sequences/image_size":
        bad((x <= 0).any(1), "height or width <= 0")
    elif name.startswith("splits/"):
        bad((x < 0) | (x >= ctx["S"]), f"sample index outside [0, {ctx['S']})")
        if len(x) > 1:
            bad(np.concatenate([[False], np.diff(x) <= 0]), "indices not strictly increasing")
    return out


def validate(path, checksums: bool = True) -> list[str]:
    """Problems found in the dataset at `path` (empty list = valid). Checks the header
    (format, schema_version), the schema (arrays, shapes, dtypes), every chunk's
    readability and checksum, value ranges (finite values, label ranges, index ranges,
    poses, intrinsics), splits (in range, disjoint, contiguous frame ranges) and the
    content hash. Each problem names the array and the first index at fault."""
    path = Path(path)
    try:
        b = open_backend(path)
        a = b.attrs()
        m = DatasetMeta.from_attrs(a, path)
    except CloudaugError as e:
        return [str(e)]
    problems: list[str] = []
    try:
        for key in REQUIRED_ATTRS + (("metadata_hash",) if m.schema_version >= (1, 1) else ()):
            if key not in a:
                problems.append(f"root attributes: {key} missing")
        problems += _metadata_problems(a)
        try:
            names = set(b.names())
        except Exception as e:  # noqa: BLE001
            return problems + [f"cannot list arrays ({type(e).__name__}: {e})"]
        shapes = {n: b.shape(n) for n in names}
        dtypes = {n: b.dtype(n) for n in names}
        shape_problems = check_shapes(shapes, dtypes)
        problems += shape_problems
        bad_arrays = {p.split(":", 1)[0] for p in shape_problems}
        dims = infer_dims(shapes)
        if isinstance(a.get("counts"), dict):
            problems += _count_problems(a["counts"], dims)
        label = a.get("label") or {}
        cfg = a.get("config") or {}
        alpha = label.get("alpha")
        ctx = {"S": dims.S, "F": dims.F, "Q": dims.Q, "alpha": alpha,
               "max_steer": ((cfg.get("labels") or {}).get("max_steer_rad") if alpha is not None else None),
               "max_depth": (cfg.get("clouds") or {}).get("max_depth")}
        sha = {}
        data_ok = {}
        for spec in SCHEMA:
            name = spec.name
            if name in bad_arrays or name not in names:
                continue
            ck = b.array_attrs(name).get("checksum")
            if checksums and not isinstance(ck, dict):
                problems.append(f"{name}: no checksum recorded")
            rows = int(ck["chunk_rows"]) if isinstance(ck, dict) else b.chunk_rows(name)
            n = shapes[name][0]
            h = hashlib.sha256()
            ok = True          # every chunk readable and matching its checksum
            readable = True
            keep: list[np.ndarray] | None = [] if name in ("samples/dx", "splits/train", "splits/val", "splits/test",
                                  "samples/frame", "samples/sequence") else None
            missing = set(b.missing_chunks(name)) if hasattr(b, "missing_chunks") else set()
            for k, r0 in enumerate(range(0, max(n, 1), rows)):
                r1 = min(n, r0 + rows)
                stored = r0 // b.chunk_rows(name)          # the storage chunk holding row r0
                if stored in missing:
                    problems.append(f"{name}[{r0}:{r1}]: missing ({b.chunk_location(name, stored)} not found)")
                    ok = readable = False
                    continue
                try:
                    block = np.ascontiguousarray(b.read(name, slice(r0, r1)))
                except Exception as e:  # noqa: BLE001 - any decode/IO error is a finding
                    problems.append(f"{name}[{r0}:{r1}]: cannot be read from {b.chunk_location(name, k)} "
                                    f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})")
                    ok = readable = False
                    continue
                block = block.astype(block.dtype.newbyteorder("<"), copy=False)
                mv = block.data.cast("B") if block.size else b""
                if checksums and isinstance(ck, dict):
                    crcs = ck.get("crc32") or []
                    got = zlib.crc32(mv) & 0xFFFFFFFF
                    if k >= len(crcs) or crcs[k] != got:
                        problems.append(f"{name}[{r0}:{r1}]: checksum mismatch in {b.chunk_location(name, k)}")
                        ok = False
                h.update(mv)
                problems += _value_problems(name, block, r0, ctx)
                if keep is not None:
                    keep.append(block)
            # readable data is still cross-checked (e.g. steer vs dx names the bad index)
            if keep is not None and readable:
                data_ok[name] = np.concatenate(keep) if keep else np.zeros(0, spec.np_dtype)
                if name == "samples/dx":
                    ctx["dx"] = data_ok[name]
            if ok:
                sha[name] = h.hexdigest()
                if checksums and isinstance(ck, dict) and ck.get("sha256") != sha[name]:
                    problems.append(f"{name}: sha256 mismatch (whole array)")
        split_by = ((a.get("config") or {}).get("output") or {}).get("split_by", "frames")
        problems += _split_problems(data_ok, split_by)
        held = present(names)
        if checksums and all(s.name in sha for s in held) and "content_hash" in a:
            arrays = {s.name: {"dtype": s.dtype, "shape": list(shapes[s.name]), "sha256": sha[s.name]}
                      for s in held}
            hashed = {"config_hash": a.get("config_hash"), "input_fingerprint": a.get("input_fingerprint"),
                      "label": m.label, "sequence_names": a.get("sequence_names")}
            if content_hash(arrays, hashed) != a["content_hash"]:
                problems.append("root attributes: content_hash does not match the arrays and metadata")
    except CloudaugError as e:          # a damaged object (HDF5 header, Zarr metadata) ends the check
        problems.append(str(e))
    finally:
        b.close()
    return problems


def _metadata_problems(a: dict) -> list[str]:
    """The root metadata against itself: the config hash recomputed from the stored
    config, and the metadata hash over every attribute (quality, counts, splits, ...)."""
    from cloudaug.config import ConfigError, config_from_dict
    out = []
    if isinstance(a.get("config"), dict) and "config_hash" in a:
        try:
            if config_from_dict(a["config"]).hash() != a["config_hash"]:
                out.append("root attributes: config_hash does not match the stored config (config edited?)")
        except ConfigError as e:
            out.append(f"root attributes: config is not a cloudaug config ({e})")
    if "metadata_hash" in a and metadata_hash(a) != a["metadata_hash"]:
        out.append("root attributes: metadata_hash does not match the attributes (quality, counts, config or "
                   "splits edited?)")
    return out


def _count_problems(counts: dict, dims) -> list[str]:
    want = {"samples": dims.S, "points_per_sample": dims.N, "frames": dims.F, "sequences": dims.Q}
    return [f"root attributes: counts.{k} = {counts.get(k)!r}, the arrays hold {v}"
            for k, v in want.items() if counts.get(k) != v]


def _split_problems(d: dict, split_by: str = "frames") -> list[str]:
    """Splits hold each sample once and never share a base frame (a frame's clouds in two
    splits would leak); by frames (the default) each is one contiguous frame range per
    sequence, by blocks (output.split_by) several blocks of frames."""
    out: list[str] = []
    if not all(f"splits/{s}" in d for s in SPLIT_NAMES):
        return out
    owner: dict[int, str] = {}
    for s in SPLIT_NAMES:
        for i in d[f"splits/{s}"].tolist():
            if i in owner:
                out.append(f"splits/{s}: sample {i} is also in splits/{owner[i]}")
                return out
            owner[i] = s
    if "samples/frame" not in d or "samples/sequence" not in d:
        return out
    fr, sq = d["samples/frame"], d["samples/sequence"]
    idx = {s: d[f"splits/{s}"][(d[f"splits/{s}"] >= 0) & (d[f"splits/{s}"] < len(fr))] for s in SPLIT_NAMES}
    if split_by == "blocks":
        for i, s0 in enumerate(SPLIT_NAMES):
            for s1 in SPLIT_NAMES[i + 1:]:
                key0, key1 = (sq[idx[s]].astype(np.int64) * (1 << 32) + fr[idx[s]] for s in (s0, s1))
                shared = np.intersect1d(key0, key1)
                if len(shared):
                    q, f = divmod(int(shared[0]), 1 << 32)
                    out.append(f"splits/{s1}: frame {f} of sequence {q} is also in splits/{s0} "
                               f"({len(shared)} frames shared)")
        return out
    ranges: dict[int, list[tuple[int, int, str]]] = {}
    for s in SPLIT_NAMES:
        for q in np.unique(sq[idx[s]]):
            f = fr[idx[s]][sq[idx[s]] == q]
            ranges.setdefault(int(q), []).append((int(f.min()), int(f.max()), s))
    for q, rs in ranges.items():
        rs.sort()
        for (a0, a1, s0), (b0, b1, s1) in zip(rs, rs[1:]):
            if b0 <= a1:
                out.append(f"splits/{s1}: frames {b0}-{b1} of sequence {q} overlap splits/{s0} "
                           f"frames {a0}-{a1} (splits must be contiguous frame ranges)")
    return out


# ----------------------------------------------------------------------------- show

def _pick_sample(r, sample):
    if sample is None:
        off = np.asarray(r["samples/offset"])
        cand = np.flatnonzero(off != 0)
        cand = cand if len(cand) else np.arange(r.num_samples)
        if not len(cand):
            raise CloudaugError(f"{r.path}: dataset has no samples to show")
        return int(cand[len(cand) // 2])
    sample = int(sample)
    if not 0 <= sample < r.num_samples:
        raise CloudaugError(f"{r.path}: sample {sample} out of range (dataset has {r.num_samples} samples)")
    return sample


def bev_basis(T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two orthonormal world axes spanning the ground plane, seen from above: the plane is
    normal to the cameras' mean up direction (-y in OpenCV camera axes)."""
    up = -T_wc[:, :3, 1].mean(axis=0)
    up /= np.linalg.norm(up)
    ref = np.eye(3)[int(np.argmin(np.abs(up)))]          # the world axis least like up
    e1 = ref - (ref @ up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)                         # right-handed, looking down


def show(path, out_png, sample: int | None = None) -> Path:
    """One figure: BEV of the reference and synthetic camera trajectories over the frame
    poses (synthetic camera = T_wc[frame] @ T_x(offset)), one sample's cloud in BEV and
    projected into its camera, and the dx histogram per split."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from cloudaug.geometry import T_x

    out_png = Path(out_png)
    with open_dataset(path) as r:
        i = _pick_sample(r, sample)
        s = r.sample(i)
        T = np.asarray(r["frames/T_wc"])
        frame = np.asarray(r["samples/frame"])
        seq = np.asarray(r["samples/sequence"])
        off = np.asarray(r["samples/offset"])
        dx = np.asarray(r["samples/dx"])
        splits = r.splits
        names = r.sequence_names
        lookahead = r.meta.lookahead_m

    fig = Figure(figsize=(14, 10), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 2)

    # (a) trajectories seen from above. The world frame is the input's own (the simulator's
    # is z-up, COLMAP's arbitrary), so "above" is the cameras' mean up direction (-y).
    e1, e2 = bev_basis(T)
    a0 = ax[0, 0]
    for q in np.unique(seq):
        fs = np.unique(frame[seq == q])
        p = T[fs, :3, 3]
        a0.plot(p @ e1, p @ e2, "k-", lw=1.5, label=f"reference {names[q] if q < len(names) else q}")
    pairs = np.unique(np.stack([frame, off.astype(np.float64)], 1), axis=0) if len(frame) else np.zeros((0, 2))
    pairs = pairs[pairs[:, 1] != 0]
    if len(pairs):
        Ts = T[pairs[:, 0].astype(int)] @ np.stack([T_x(o) for o in pairs[:, 1]])
        sc = a0.scatter(Ts[:, :3, 3] @ e1, Ts[:, :3, 3] @ e2, c=pairs[:, 1], cmap="coolwarm", s=4,
                        label="synthetic cameras")
        fig.colorbar(sc, ax=a0, label="offset (m)")
    Tc = s["T_wc"] @ T_x(float(s["offset"]))
    a0.plot(Tc[:3, 3] @ e1, Tc[:3, 3] @ e2, "g*", ms=14, label=f"sample {i}")
    a0.set_aspect("equal", adjustable="datalim")
    a0.set_xlabel("ground axis 1 (m)")
    a0.set_ylabel("ground axis 2 (m)")
    a0.set_title("trajectories (BEV)")
    a0.legend(loc="best", fontsize=8)

    # (b) the sample's cloud in BEV of its own camera
    pts = s["points"]
    a1 = ax[0, 1]
    sc = a1.scatter(pts[:, 0], pts[:, 2], c=-pts[:, 1], s=1, cmap="viridis")
    fig.colorbar(sc, ax=a1, label="height -y (m)")
    a1.plot(0, 0, "r^", ms=10, label="camera")
    if lookahead:
        a1.plot(float(s["dx"]), float(lookahead), "mo", ms=9, label=f"target dx={float(s['dx']):+.2f} m")
    a1.set_aspect("equal", adjustable="datalim")
    a1.set_xlabel("camera x (m)")
    a1.set_ylabel("camera z (m)")
    a1.set_title(f"sample {i}: frame {int(s['frame'])}, offset {float(s['offset']):+.2f} m, "
                 f"n_valid {int(s['n_valid'])}")
    a1.legend(loc="upper right", fontsize=8)

    # (c) the cloud projected into its camera
    K = s["K"]
    h, w = (int(v) for v in s["image_size"])
    z = pts[:, 2]
    m = z > 1e-6
    u = K[0, 0] * pts[m, 0] / z[m] + K[0, 2]
    v = K[1, 1] * pts[m, 1] / z[m] + K[1, 2]
    a2 = ax[1, 0]
    sc = a2.scatter(u, v, c=z[m], s=1, cmap="turbo")
    fig.colorbar(sc, ax=a2, label="depth z (m)")
    a2.set_xlim(0, w)
    a2.set_ylim(h, 0)
    a2.set_aspect("equal")
    a2.set_xlabel("u (px)")
    a2.set_ylabel("v (px)")
    a2.set_title(f"projected into its camera ({w}x{h})")

    # (d) dx histogram per split
    a3 = ax[1, 1]
    finite = dx[np.isfinite(dx)]
    bins = np.linspace(finite.min(), finite.max(), 41) if finite.size and finite.min() < finite.max() else 20
    for name, idx in splits.items():
        if len(idx):
            a3.hist(dx[idx], bins=bins, alpha=0.5, label=f"{name} ({len(idx)})")
    a3.axvline(float(s["dx"]), color="m", ls="--", label=f"sample {i}")
    a3.set_xlabel("dx (m)")
    a3.set_ylabel("samples")
    a3.set_title("label dx per split")
    a3.legend(fontsize=8)
    fig.suptitle(str(path))
    fig.tight_layout()
    try:
        fig.savefig(out_png)
    except OSError as e:
        raise CloudaugError(f"{out_png}: cannot write figure ({e.strerror or e})") from None
    return out_png


# ----------------------------------------------------------------------------- export

def export_ply(path, sample: int, out) -> Path:
    """Write sample `sample`'s cloud (in its camera frame) as a PLY file, coloured by depth."""
    import open3d as o3d
    from matplotlib import colormaps

    out = Path(out)
    with open_dataset(path) as r:
        i = _pick_sample(r, sample)
        pts = r.points(i).astype(np.float64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if len(pts):
        z = pts[:, 2]
        t = (z - z.min()) / max(float(np.ptp(z)), 1e-9)
        pc.colors = o3d.utility.Vector3dVector(colormaps["turbo"](t)[:, :3])
    if not out.parent.exists():
        raise CloudaugError(f"{out}: folder {out.parent} does not exist")
    if not o3d.io.write_point_cloud(out, pc):
        raise CloudaugError(f"{out}: Open3D could not write the PLY file")
    return out
