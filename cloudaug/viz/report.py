"""`cloudaug report DATASET --out report.html`: one self-contained HTML page to look at
a dataset before sharing it.

The page needs no network when it is opened: plotly.js is inlined once and every figure
is data in the page, so it works from a file:// URL and as an e-mail attachment. It
holds the quality report judged against thresholds (`cloudaug.viz.quality`), interactive
3D clouds of a few base frames at every offset, the trajectories from above, label and
n_valid distributions, thumbnails of the input frames (when the drive is still on disk)
with the edge mask and a cloud re-projected, provenance and the dataset card.

Large datasets are subsampled for the page (`Limits`); the page says what it left out.
Distributions are drawn from numpy summaries, so their size does not grow with S.
"""
from __future__ import annotations

import base64
import dataclasses
import html
import json
import shlex
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cloudaug import CloudaugError, __version__
from cloudaug.data import open_dataset
from cloudaug.inspection import bev_basis, size_bytes
from cloudaug.shards.meta import DatasetMeta
from cloudaug.shards.schema import SPLIT_NAMES
from cloudaug.viz import figures, quality


@dataclass
class Limits:
    """What the page shows at most (it says so when it shows less)."""

    clouds: int = 3            # base frames drawn as 3D clouds (one per split first)
    thumbnails: int = 6        # base frames shown as thumbnails
    cloud_points: int = 1024   # points per drawn cloud (evenly strided)
    bev_points: int = 20000    # synthetic camera positions in the BEV
    listed: int = 100          # under-filled samples listed


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _evenly(n_items: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n_items) (all of them when k >= n_items)."""
    if k <= 0 or n_items == 0:
        return np.zeros(0, np.int64)
    if k >= n_items:
        return np.arange(n_items)
    return np.unique(np.round(np.linspace(0, n_items - 1, k)).astype(np.int64))


def seq_ranges(meta: DatasetMeta, frame: np.ndarray, seq: np.ndarray, num_frames: int,
               num_seqs: int) -> list[tuple[int, int]]:
    """Rows [lo, hi) of frames/* that belong to each sequence: from `inputs` when
    recorded, else from where each sequence's base frames start."""
    inputs = meta.inputs
    if len(inputs) == num_seqs and all("frame_range" in i for i in inputs):
        return [(int(i["frame_range"][0]), int(i["frame_range"][1])) for i in inputs]
    starts = [int(frame[seq == q].min()) if (seq == q).any() else num_frames for q in range(num_seqs)]
    starts[0] = 0
    return [(starts[q], starts[q + 1] if q + 1 < num_seqs else num_frames) for q in range(num_seqs)]


class _View:
    """The arrays a report needs, read once."""

    def __init__(self, r):
        self.r = r
        self.attrs = r.attrs
        self.meta: DatasetMeta = r.meta
        self.offset = np.asarray(r["samples/offset"], np.float64)
        self.yaw = np.asarray(r["samples/yaw"], np.float64)          # zeros without heading perturbations
        self.dx = np.asarray(r["samples/dx"], np.float64)
        self.steer = np.asarray(r["samples/steer"], np.float64)
        self.n_valid = np.asarray(r["samples/n_valid"], np.int64)
        self.frame = np.asarray(r["samples/frame"], np.int64)
        self.seq = np.asarray(r["samples/sequence"], np.int64)
        self.T = np.asarray(r["frames/T_wc"], np.float64)
        self.K = np.asarray(r["sequences/K"], np.float64)
        self.sizes = np.asarray(r["sequences/image_size"], np.int64)
        self.splits = {s: np.asarray(v, np.int64) for s, v in r.splits.items()}
        self.names = r.sequence_names or [str(q) for q in range(len(self.K))]
        self.S, self.N = r.num_samples, r.num_points
        self.split_of = np.full(self.S, "-", dtype=object)
        for s, idx in self.splits.items():
            self.split_of[idx] = s
        self.ranges = seq_ranges(self.meta, self.frame, self.seq, len(self.T), len(self.K))
        self.lookahead = self.meta.lookahead_m
        self.bases = np.unique(self.frame)             # global frame indices with samples
        self._targets: dict[int, np.ndarray] = {}

    def seq_name(self, q: int) -> str:
        return self.names[q] if q < len(self.names) else str(q)

    def split_of_frame(self, f: int) -> str:
        return str(self.split_of[np.flatnonzero(self.frame == f)[0]])

    def target_w(self, f: int) -> np.ndarray | None:
        """The look-ahead target of base frame f in world coordinates (NaN if none)."""
        from cloudaug.labels import lookahead_targets
        if not self.lookahead:
            return None
        q = int(self.seq[np.flatnonzero(self.frame == f)[0]])
        if q not in self._targets:
            lo, hi = self.ranges[q]
            self._targets[q] = lookahead_targets(self.T[lo:hi], float(self.lookahead)).position_w
        return self._targets[q][f - self.ranges[q][0]]


# ----------------------------------------------------------------------------- sections

def _pick_cloud_frames(v: _View, k: int) -> list[int]:
    """The middle base frame of each split first (so every split is seen), then frames
    spread evenly over the rest."""
    out: list[int] = []
    for s in SPLIT_NAMES:
        fs = np.unique(v.frame[v.splits[s]])
        if len(fs) and len(out) < k:
            out.append(int(fs[len(fs) // 2]))
    for i in _evenly(len(v.bases), k):
        if len(out) >= k:
            break
        if int(v.bases[i]) not in out:
            out.append(int(v.bases[i]))
    return out[:k]


def _cloud_section(v: _View, lim: Limits) -> tuple[str, list]:
    from cloudaug.geometry import T_x, se3_inverse
    frames_shown = _pick_cloud_frames(v, lim.clouds)
    figs: list[tuple[str, object]] = []
    divs: list[str] = []
    for f in frames_shown:
        idx = np.flatnonzero(v.frame == f)
        idx = idx[np.argsort(v.offset[idx], kind="stable")]
        pts = v.r.points_batch(idx)
        keep = _evenly(v.N, lim.cloud_points)
        tw = v.target_w(f)
        clouds = []
        for j, i in enumerate(idx):
            o = float(v.offset[i])
            if tw is not None and np.all(np.isfinite(tw)):
                tc = (se3_inverse(v.T[f] @ T_x(o)) @ np.r_[tw, 1.0])[:3]
                tc[0] = v.dx[i]          # draw the label itself (equal to tc[0] when the label is right)
            else:
                tc = np.array([v.dx[i], 0.0, float(v.lookahead or 5.0)])
            clouds.append({"offset": o, "points": pts[j][keep], "dx": float(v.dx[i]), "target": tc, "index": int(i)})
        q = int(v.seq[idx[0]])
        note = (f"{len(keep)} of {v.N} points per cloud (evenly strided); " if len(keep) < v.N else "") + \
            "drag the slider to switch offsets; drag to rotate, scroll to zoom"
        title = (f"{_e(v.seq_name(q))} frame {f - v.ranges[q][0]} ({v.split_of_frame(f)}): "
                 f"{len(idx)} clouds, offsets {v.offset[idx].min():+.2f} .. {v.offset[idx].max():+.2f} m")
        fid = f"fig-cloud-{len(figs)}"
        figs.append((fid, figures.cloud_figure(title, clouds, v.K[q], v.sizes[q], note)))
        divs.append(f'<div class="plot" id="{fid}"></div>')
    more = (f"<p class='note'>{len(frames_shown)} of {len(v.bases)} base frames are drawn "
            f"(the middle base frame of each split first).</p>")
    body = "".join(divs) if divs else "<p>No clouds drawn (--clouds 0).</p>"
    text = ("<p>Each sample's cloud in its own camera frame (what the network sees): the reference "
            "(s = 0) and every synthetic lateral offset of the same base frame, coloured by height above "
            "the camera (−y). The black frustum is the camera, the red diamond the look-ahead target whose "
            "lateral offset is the label dx.</p>")
    return text + more + body, figs


def _bev_section(v: _View, lim: Limits) -> tuple[str, list]:
    e1, e2 = bev_basis(v.T)
    B = np.stack([e1, e2], 1)
    drives = [{"name": v.seq_name(q), "xy": v.T[lo:hi, :3, 3] @ B} for q, (lo, hi) in enumerate(v.ranges)]
    syn = np.flatnonzero(v.offset != 0)
    shown = syn[_evenly(len(syn), lim.bev_points)]
    # synthetic camera centre = T_wc[frame] @ T_x(s): the base centre moved s along its x axis
    c = v.T[v.frame[shown], :3, 3] + v.offset[shown, None] * v.T[v.frame[shown], :3, 0]
    split_bases = {s: v.T[np.unique(v.frame[v.splits[s]]), :3, 3] @ B for s in SPLIT_NAMES}
    note = f"{len(shown)} of {len(syn)} synthetic cameras drawn (evenly strided)" if len(shown) < len(syn) else ""
    fig = figures.bev_figure(drives, {"xy": c @ B, "offset": v.offset[shown]}, split_bases, note)
    return ("<p>The reference trajectory of every sequence (black), the synthetic cameras coloured by "
            "offset, and the base frames of each split (open circles). The ground plane is the one "
            "normal to the cameras' mean up direction.</p><div class='plot' id='fig-bev'></div>"), [("fig-bev", fig)]


def _stats_row(x: np.ndarray) -> str:
    if not len(x):
        return "<td>-</td>" * 3
    return f"<td>{x.mean():+.3f}</td><td>{x.std():.3f}</td><td>{x.min():+.3f} .. {x.max():+.3f}</td>"


def _labels_section(v: _View, lim: Limits) -> tuple[str, list]:
    fig = figures.labels_figure(v.offset, v.dx, v.steer, v.n_valid, v.splits, v.N)
    rows = []
    for o in np.unique(v.offset):
        i = np.flatnonzero(v.offset == o)
        nv = v.n_valid[i]
        under = int((nv < v.N).sum())
        rows.append(f"<tr><td>{o:+.3f}</td><td>{len(i)}</td>{_stats_row(v.dx[i])}<td>{nv.mean():.0f}</td>"
                    f"<td>{nv.min()}</td><td class='{'warn' if under else ''}'>{under}</td></tr>")
    per_offset = ("<h3>Per offset</h3><table><tr><th>offset (m)</th><th>samples</th><th>dx mean</th><th>dx std</th>"
                  "<th>dx range</th><th>n_valid mean</th><th>n_valid min</th><th>under-filled</th></tr>"
                  + "".join(rows) + "</table>")
    rows = []
    for s in SPLIT_NAMES:
        i = v.splits[s]
        rng = ", ".join(f"{v.seq_name(int(q))}: {a}-{b}" for q, a, b in v.meta.frame_ranges(s))
        rows.append(f"<tr><td>{s}</td><td>{len(i)}</td><td>{_e(rng or '-')}</td>{_stats_row(v.dx[i])}"
                    f"{_stats_row(v.steer[i])}</tr>")
    per_split = ("<h3>Per split</h3><table><tr><th>split</th><th>samples</th><th>frames (sequence: first-last)</th>"
                 "<th>dx mean</th><th>dx std</th><th>dx range</th><th>steer mean</th><th>steer std</th>"
                 "<th>steer range</th></tr>" + "".join(rows) + "</table>")
    under_idx = np.flatnonzero(v.n_valid < v.N)
    if len(under_idx):
        listed = under_idx[:lim.listed]
        trs = "".join(f"<tr><td>{i}</td><td>{_e(v.seq_name(int(v.seq[i])))}</td><td>{v.frame[i]}</td>"
                      f"<td>{v.offset[i]:+.3f}</td><td>{v.n_valid[i]}</td><td>{v.split_of[i]}</td></tr>" for i in listed)
        more = (f"<p class='note'>first {len(listed)} of {len(under_idx)} listed.</p>"
                if len(listed) < len(under_idx) else "")
        uf = (f"<h3 id='under-filled'>Under-filled samples ({len(under_idx)})</h3><p>Fewer than {v.N} points before "
              "resampling: their clouds repeat points to reach N.</p>" + more +
              "<table><tr><th>sample</th><th>sequence</th><th>frame</th><th>offset (m)</th><th>n_valid</th>"
              "<th>split</th></tr>" + trs + "</table>")
    else:
        uf = f"<h3 id='under-filled'>Under-filled samples (0)</h3><p>Every sample had at least {v.N} points.</p>"
    return "<div class='plot tall' id='fig-labels'></div>" + per_offset + per_split + uf, [("fig-labels", fig)]


def _thumbnail(v: _View, f: int, img: np.ndarray) -> tuple[str, str]:
    """(JPEG data URI, caption): the frame with its edge mask over it, and above it the
    cloud of the sample nearest the reference re-projected, coloured by depth."""
    import cv2

    from cloudaug.clouds import edge_mask
    from cloudaug.config import CloudsConfig
    cc = v.meta.section("clouds")
    cfg = CloudsConfig(**{k.name: cc[k.name] for k in dataclasses.fields(CloudsConfig) if k.name in cc})
    top = img.astype(np.float32)
    m = edge_mask(img, cfg)
    top[m] = 0.35 * top[m] + 0.65 * np.array([255, 0, 255], np.float32)
    idx = np.flatnonzero(v.frame == f)
    i = int(idx[np.argmin(np.abs(v.offset[idx]))])
    q = int(v.seq[i])
    # the cloud lives in camera C = B @ T_x(s); move it into the base camera B
    p = v.r.points(i).astype(np.float64) + np.array([v.offset[i], 0.0, 0.0])
    K = v.K[q]
    h, w = img.shape[:2]
    z = np.maximum(p[:, 2], 1e-6)
    u = np.rint(K[0, 0] * p[:, 0] / z + K[0, 2]).astype(np.int64)
    vv = np.rint(K[1, 1] * p[:, 1] / z + K[1, 2]).astype(np.int64)
    ok = (p[:, 2] > 1e-6) & (u >= 0) & (u < w) & (vv >= 0) & (vv < h)
    bottom = img.astype(np.float32) * 0.4
    zmax = float(cfg.max_depth or max(float(p[:, 2].max()), 1.0))
    col = cv2.applyColorMap(np.clip(255 * p[ok, 2] / zmax, 0, 255).astype(np.uint8)[:, None],
                            cv2.COLORMAP_TURBO)[:, 0, ::-1]          # BGR -> RGB
    for du in (0, 1):                                                # 2x2 px dots
        for dv in (0, 1):
            bottom[np.minimum(vv[ok] + dv, h - 1), np.minimum(u[ok] + du, w - 1)] = col
    both = np.concatenate([top, bottom]).clip(0, 255).astype(np.uint8)
    ok_, jpg = cv2.imencode(".jpg", cv2.cvtColor(both, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])
    cap = (f"{v.seq_name(q)} frame {f - v.ranges[q][0]} ({v.split_of[i]}): edge mask (magenta); "
           f"sample {i} (s = {v.offset[i]:+.2f} m) re-projected into the base frame, coloured by depth "
           f"(0-{zmax:g} m): {int(ok.sum())} of {len(p)} points fall inside the image")
    return "data:image/jpeg;base64," + base64.b64encode(jpg.tobytes()).decode(), cap


def _frames_section(v: _View, path: Path, lim: Limits) -> str:
    from cloudaug.viz.frames import drive_frames
    drives = drive_frames(v.meta, path)
    if len(drives) != len(v.K):
        return ("<p class='missing'>The dataset does not record its input drives (metadata "
                "<code>inputs</code>), so no frames can be shown.</p>")
    notes = [f"<p class='missing'>{_e(d.name)}: {_e(d.reason)}; its frames are not shown.</p>"
             for d in drives if not d.available]
    want = v.bases[_evenly(len(v.bases), lim.thumbnails)]
    cells = []
    for f in want:
        q = int(v.seq[np.flatnonzero(v.frame == f)[0]])
        d = drives[q]
        if not d.available:
            continue
        try:
            uri, cap = _thumbnail(v, int(f), d.read(int(f)))
        except OSError as e:
            notes.append(f"<p class='missing'>{_e(e)}</p>")
            continue
        cells.append(f"<figure><img alt='frame {int(f)}' src='{uri}'><figcaption>{_e(cap)}</figcaption></figure>")
    head = (f"<p class='note'>{len(want)} of {len(v.bases)} base frames, spread evenly; frames are read from "
            "the input drives recorded in the dataset (the dataset stores clouds, not frames).</p>")
    return head + "".join(notes) + ("<div class='thumbs'>" + "".join(cells) + "</div>" if cells else "")


def _quality_section(checks: list[quality.Check]) -> str:
    rows = "".join(f"<tr class='{c.verdict}'><td>{_e(c.scope)}</td><td>{_e(c.stage)}</td><td>{_e(c.name)}</td>"
                   f"<td>{_e(c.value)}</td><td class='verdict'>{c.verdict}</td><td>{_e(c.rule)}</td></tr>"
                   for c in checks)
    return ("<table class='quality'><tr><th>scope</th><th>stage</th><th>check</th><th>value</th><th>verdict</th>"
            "<th>threshold</th></tr>" + rows + "</table><p class='note'>Thresholds: docs/user_guide.md, "
            "“Reading the report”. <code>cloudaug validate</code> checks the stored bytes.</p>")


def equivalent_command(meta: DatasetMeta, dataset: Path) -> str:
    """A `cloudaug generate` line that rebuilds the dataset: its inputs and every config
    field that differs from the defaults, as --set (dataset metadata records no argv)."""
    from cloudaug.config import Config, flatten_config
    default = flatten_config(Config().to_dict())
    have = flatten_config(meta.config)
    sets = []
    for k, val in have.items():
        if k in default and default[k] == val:
            continue
        txt = val if isinstance(val, str) else json.dumps(val)
        sets.append(f"--set {shlex.quote(f'{k}={txt}')}")
    ins = [shlex.quote(str(i.get("path"))) for i in meta.inputs] or ["INPUT"]
    return " ".join(["cloudaug generate", *ins, "--out", shlex.quote(dataset.name), *sets])


def _provenance_section(v: _View, path: Path) -> str:
    import yaml
    a = v.attrs
    cmd = a.get("command")
    cmd_html = (f"<pre class='cmd'>{_e(cmd if isinstance(cmd, str) else ' '.join(map(str, cmd)))}</pre>" if cmd else
                "<p>The dataset does not record the command it was made with; this one is equivalent "
                "(its inputs and every config field that differs from the defaults):</p>"
                f"<pre class='cmd'>{_e(equivalent_command(v.meta, path))}</pre>")
    st = a.get("storage") or {}
    hashes = "".join(f"<tr><th>{k}</th><td><code>{_e(a.get(k))}</code></td></tr>"
                     for k in ("config_hash", "input_fingerprint", "content_hash"))
    ins = "".join(f"<tr><td>{_e(i.get('name'))}</td><td><code>{_e(i.get('path'))}</code></td><td>{i.get('frames')}</td>"
                  f"<td>{_e(i.get('frame_range'))}</td><td><code>{_e(str(i.get('fingerprint'))[:16])}…</code></td></tr>"
                  for i in a.get("inputs") or [])
    vers = "".join(f"<tr><th>{_e(k)}</th><td>{_e(val)}</td></tr>" for k, val in (a.get("versions") or {}).items())
    skipped = "".join(f"<p class='missing'>skipped drive {_e(s.get('name'))}: {_e(s.get('error'))}</p>"
                      for s in a.get("skipped") or [])
    return (f"<table><tr><th>created</th><td>{_e(a.get('created'))}</td></tr>"
            f"<tr><th>format</th><td>{_e(v.r.format)}, schema_version {_e(a.get('schema_version'))}, compression "
            f"{_e(st.get('compression'))}</td></tr>{hashes}</table>"
            "<h3>Command</h3>" + cmd_html + skipped +
            ("<h3>Inputs</h3><table><tr><th>name</th><th>path</th><th>frames</th><th>frame range</th>"
             f"<th>fingerprint</th></tr>{ins}</table>" if ins else "") +
            f"<h3>Versions</h3><table>{vers}</table>"
            f"<h3>Config</h3><pre>{_e(yaml.safe_dump(a.get('config') or {}, sort_keys=False))}</pre>")


# ----------------------------------------------------------------------------- page

CSS = """
body{font-family:system-ui,sans-serif;margin:0;color:#1d2330;background:#fff}
header{padding:16px 28px;background:#f3f5f8;border-bottom:1px solid #dde2ea}
h1{margin:0 0 4px;font-size:22px} h2{margin-top:34px;border-bottom:1px solid #dde2ea;padding-bottom:4px}
nav a{margin-right:14px} main{padding:0 28px 40px;max-width:1280px}
table{border-collapse:collapse;margin:8px 0;font-size:13px} td,th{border:1px solid #dde2ea;padding:3px 8px;text-align:left}
th{background:#f6f7f9} pre{background:#f6f7f9;padding:10px;overflow:auto;font-size:12px;max-height:480px}
pre.cmd{white-space:pre-wrap;word-break:break-all}
.plot{width:100%;height:560px;margin:10px 0}.plot.tall{height:950px}
.note{color:#5a6270;font-size:13px}.missing{color:#8a5300;background:#fff4e0;padding:6px 10px}
tr.ok td.verdict{background:#d9f2dd;color:#14532d}tr.warn td.verdict,td.warn{background:#fff1c2;color:#7a5200}
tr.bad td{background:#fde2e2}tr.bad td.verdict{background:#e53e3e;color:#fff;font-weight:bold}
tr.info td.verdict{color:#5a6270}
.banner{display:inline-block;padding:6px 14px;border-radius:4px;font-weight:bold;margin-top:8px}
.banner.ok{background:#d9f2dd;color:#14532d}.banner.warn{background:#fff1c2;color:#7a5200}
.banner.bad{background:#e53e3e;color:#fff}
.thumbs{display:grid;grid-template-columns:repeat(auto-fill,minmax(420px,1fr));gap:14px}
figure{margin:0}figure img{width:100%;image-rendering:pixelated;border:1px solid #dde2ea}
figcaption{font-size:12px;color:#5a6270}
"""

# Plotly.newPlot returns a promise; `data-plots="ready"` on <body> says every figure drew.
SCRIPT = """
const CONFIG = {responsive: true, displaylogo: false};
Promise.all(FIGS.map(([id, f]) => Plotly.newPlot(id, f.data, f.layout, CONFIG)))
  .then(() => { document.body.dataset.plots = "ready"; })
  .catch((e) => { console.error("cloudaug report: a figure failed to draw: " + e); });
"""


def _fig_json(fig) -> str:
    # "</" inside an inline <script> would end it; "<\\/" is the same string to JS
    return fig.to_json().replace("</", "<\\/")


def write_report(path, out, limits: Limits | None = None) -> Path:
    """Write the HTML report of the dataset at `path` to `out`; returns `out`."""
    import plotly.offline

    lim = limits or Limits()
    path, out = Path(path), Path(out)
    if not out.parent.exists():
        raise CloudaugError(f"{out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise CloudaugError(f"{out}: is a folder; give the HTML file to write")
    with open_dataset(path) as r:
        v = _View(r)
        if v.S == 0:
            raise CloudaugError(f"{path}: dataset has no samples to report on")
        checks = quality.judge(v.meta)
        if v.lookahead:
            checks += quality.coverage_checks(quality.bend_coverage(v.dx, v.offset, v.yaw, v.lookahead))
        sections, figs = [], []
        for sid, title, fn in (("clouds", "Clouds in 3D", lambda: _cloud_section(v, lim)),
                               ("bev", "Trajectories (BEV)", lambda: _bev_section(v, lim)),
                               ("labels", "Labels", lambda: _labels_section(v, lim))):
            body, f = fn()
            sections.append((sid, title, body))
            figs += f
        sections.append(("frames", "Frames", _frames_section(v, path, lim)))
        sections.append(("provenance", "Provenance", _provenance_section(v, path)))
        sections.append(("card", "Dataset card", f"<pre>{_e(r.card or '(no card)')}</pre>"))
        verdict = quality.overall(checks)
        n_bad = sum(c.verdict == "bad" for c in checks)
        n_warn = sum(c.verdict == "warn" for c in checks)
        counts = (f"{v.S} samples × {v.N} points, {len(v.bases)} base frames, {len(v.T)} frames, "
                  f"{len(v.K)} sequence{'s' if len(v.K) != 1 else ''} ({', '.join(v.names)}), "
                  f"{size_bytes(path) / 1e6:.1f} MB on disk")
        fmt = r.format
    banner = {"ok": "every check passes", "warn": f"{n_warn} check{'s' if n_warn != 1 else ''} to look at",
              "bad": f"BAD: {n_bad} check{'s' if n_bad != 1 else ''} fail"
                     + (f", {n_warn} to look at" if n_warn else "")}[verdict]
    nav = " ".join(f"<a href='#{s}'>{t}</a>" for s, t, _ in [("quality", "Quality", "")] + sections)
    body = "".join(f"<section id='{s}'><h2>{t}</h2>{b}</section>" for s, t, b in sections)
    figs_js = "const FIGS = [" + ",".join(f'["{fid}", {_fig_json(f)}]' for fid, f in figs) + "];"
    page = (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>cloudaug report: {_e(path.name)}</title><style>{CSS}</style></head><body>"
        f"<header><h1>cloudaug dataset report: {_e(path.name)}</h1>"
        f"<div>{_e(path)} ({fmt}) · {_e(counts)} · report by cloudaug {__version__}</div>"
        f"<div class='banner {verdict}' id='verdict'>{_e(banner)}</div><nav>{nav}</nav></header><main>"
        f"<section id='quality'><h2>Quality</h2>{_quality_section(checks)}</section>{body}</main>"
        f"<script>{plotly.offline.get_plotlyjs()}</script><script>{figs_js}{SCRIPT}</script></body></html>")
    try:
        out.write_text(page, encoding="utf-8")
    except OSError as e:
        raise CloudaugError(f"{out}: cannot write the report ({e.strerror or e})") from None
    return out
