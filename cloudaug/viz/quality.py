"""The quality report judged: each figure a dataset records, against a threshold.

The thresholds are the ones the stages themselves use where they have one (the pose
pipeline's own checks in `cloudaug/poses/pipeline.py`: registered ratio, reprojection
error, scale drift, two-view agreement) and otherwise sit between what
`docs/results/` measured on sound builds and what the docs describe as broken
(`docs/poses.md`, `docs/depth.md`). docs/user_guide.md ("Reading the report") lists them.

A verdict is "ok", "warn" (look at it), "bad" (do not share without understanding it) or
"info" (a figure with no threshold, shown for context).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloudaug.shards.meta import DatasetMeta

VERDICTS = ("ok", "warn", "bad", "info")

# (ok up to, warn up to); above the second is bad. On |value| unless said otherwise.
ATE_PCT = (0.25, 1.0)           # % of path: sound builds 0.06-0.12 %, a bent model 0.48 %
ROT_ERR_DEG = (0.5, 2.0)        # sound 0.09-0.25 deg, a bent model 6 deg
SCALE_ERR_PCT = (2.0, 5.0)      # sound within 0.9 %, --fov only -3.5 %
DEPTH_SCALE = (0.05, 0.15)      # |scale_factor - 1|: depth and poses disagree about scale
DEPTH_ABSREL = (0.10, 0.20)     # sound 0.032-0.051 within 20 m
UNDER_FILLED = (0.0, 0.05)      # fraction of samples with fewer than N points before resampling
REPROJ_PX = 1.0                 # the pose pipeline warns above it (fixed intrinsics)
HEIGHT_DRIFT = 0.25             # the pose pipeline calls a model broken above it
TWO_VIEW_MEDIAN_DEG = 0.5       # the pose pipeline calls a model suspect above these
TWO_VIEW_BAD_RATIO = 0.2
# Bend coverage: a policy learns the bends its data shows. The reference samples whose
# look-ahead target lies beyond the Δx of an arc of radius 12 L (60 m for L = 5 m; κ = 2Δx/L²)
# look into a bend. Measured (docs/results/levers.md): a town01 drive with 44 % left / 15 %
# right drove 0.96 on lane; a seed:8 drive with 20 % / 0 % drove 0.42-0.69 on town01.
BEND_RADIUS_LOOKAHEADS = 12.0
BEND_SHARE = 0.10               # warn below this share of reference samples per side


@dataclass
class Check:
    scope: str        # a sequence name, or "dataset"
    stage: str        # poses / depth / clouds / synthesis / dataset
    name: str
    value: str        # formatted
    verdict: str      # one of VERDICTS
    rule: str         # the threshold, in words


def _band(x: float, limits: tuple[float, float]) -> str:
    return "ok" if x <= limits[0] else "warn" if x <= limits[1] else "bad"


def _num(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def _poses(scope: str, q: dict, min_ratio: float) -> list[Check]:
    out = []
    r = _num(q.get("registered_ratio"))
    if r is not None:
        out.append(Check(scope, "poses", "registered keyframes", f"{100 * r:.1f} %",
                         "ok" if r >= min_ratio else "bad", f">= {100 * min_ratio:.0f} % (poses.min_registered_ratio)"))
    n = q.get("num_models")
    if isinstance(n, int) and n > 1:
        out.append(Check(scope, "poses", "SfM models", str(n), "warn", "1 (the largest is used)"))
    e = _num(q.get("mean_reproj_error_px"))
    if e is not None:
        out.append(Check(scope, "poses", "mean reprojection error", f"{e:.3f} px",
                         "ok" if e <= REPROJ_PX else "warn", f"<= {REPROJ_PX} px (sound models ~0.3 px)"))
    d = _num(q.get("height_drift"))
    if d is not None:
        out.append(Check(scope, "poses", "scale drift (camera height p90-p10 / median)", f"{100 * d:.1f} %",
                         "ok" if d <= HEIGHT_DRIFT else "bad", f"<= {100 * HEIGHT_DRIFT:.0f} % (sound 4-7 %)"))
    m = _num(q.get("two_view_rot_median_deg"))
    b = _num(q.get("two_view_rot_bad_ratio"))
    if m is not None:
        ok = m <= TWO_VIEW_MEDIAN_DEG and (b is None or b <= TWO_VIEW_BAD_RATIO)
        out.append(Check(scope, "poses", "agreement with two-view rotations",
                         f"median {m:.2f} deg" + (f", {100 * b:.0f} % off by > 3 deg" if b is not None else ""),
                         "ok" if ok else "warn",
                         f"median <= {TWO_VIEW_MEDIAN_DEG} deg and <= {100 * TWO_VIEW_BAD_RATIO:.0f} % off"))
    if _num(q.get("ate_pct_of_path")) is not None:
        a = float(q["ate_pct_of_path"])
        out.append(Check(scope, "poses", "ATE vs ground truth", f"{a:.3f} % of path"
                         + (f" ({float(q['ate_m']):.3f} m)" if _num(q.get("ate_m")) is not None else ""),
                         _band(abs(a), ATE_PCT), f"ok <= {ATE_PCT[0]} %, warn <= {ATE_PCT[1]} %"))
        rot = _num(q.get("rot_err_deg"))
        if rot is not None:
            out.append(Check(scope, "poses", "rotation error vs ground truth", f"{rot:.3f} deg",
                             _band(abs(rot), ROT_ERR_DEG), f"ok <= {ROT_ERR_DEG[0]} deg, warn <= {ROT_ERR_DEG[1]} deg"))
        se = _num(q.get("scale_error_pct"))
        if se is not None:
            out.append(Check(scope, "poses", "metric scale error vs ground truth", f"{se:+.2f} %",
                             _band(abs(se), SCALE_ERR_PCT), f"ok <= {SCALE_ERR_PCT[0]} %, warn <= {SCALE_ERR_PCT[1]} %"))
    elif q:
        out.append(Check(scope, "poses", "ATE vs ground truth", "not measured", "info",
                         "needs gt/poses.txt beside the input"))
    interp = q.get("interpolated_frames")
    if isinstance(interp, int) and interp > 0:
        out.append(Check(scope, "poses", "interpolated frames", str(interp), "info", "frames SfM did not register"))
    for w in q.get("warnings") or []:
        out.append(Check(scope, "poses", "pose pipeline warning", str(w), "warn", "none expected"))
    return out


def _depth(scope: str, q: dict) -> list[Check]:
    out = []
    f = _num(q.get("scale_factor"))
    if f is not None and q.get("scale_method") not in (None, "none"):
        out.append(Check(scope, "depth", f"depth scale check ({q.get('scale_method')})", f"{f:.3f}",
                         _band(abs(f - 1.0), DEPTH_SCALE),
                         f"ok within 1 +- {DEPTH_SCALE[0]}, warn within 1 +- {DEPTH_SCALE[1]}"))
    a = _num(q.get("absrel"))
    if a is not None:
        out.append(Check(scope, "depth", "AbsRel vs ground truth (20 m)", f"{a:.3f}", _band(a, DEPTH_ABSREL),
                         f"ok <= {DEPTH_ABSREL[0]}, warn <= {DEPTH_ABSREL[1]}"))
    return out


def _clouds(scope: str, q: dict) -> list[Check]:
    bad = q.get("frames_under_min_points")
    if not isinstance(bad, int):
        return []
    why = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in q.items()
                    if k.startswith("no_") and isinstance(n, int) and n)
    return [Check(scope, "clouds", f"frames with fewer than {q.get('min_points', '?')} cloud points",
                  str(bad) + (f" ({why})" if why else ""), "ok" if bad == 0 else "warn",
                  "0 (generate fails when too many are)")]


def _synthesis(scope: str, q: dict) -> list[Check]:
    out = []
    dropped_empty = q.get("samples_dropped_empty")
    if isinstance(dropped_empty, int):
        out.append(Check(scope, "synthesis", "empty clouds dropped", str(dropped_empty),
                         "ok" if dropped_empty == 0 else "warn", "0"))
    n = q.get("samples")
    if isinstance(n, int):
        out.append(Check(scope, "synthesis", "samples", str(n), "ok" if n > 0 else "bad", "> 0"))
    per = q.get("n_valid_per_offset") or {}
    if per:
        empty = sum(int(v.get("empty", 0)) for v in per.values())
        out.append(Check(scope, "synthesis", "empty clouds (n_valid = 0)", str(empty),
                         "ok" if empty == 0 else "bad", "0"))
    u = q.get("under_filled_samples")
    if isinstance(u, int) and isinstance(n, int) and n > 0:
        frac = u / n
        out.append(Check(scope, "synthesis", "under-filled samples (n_valid < points per sample)",
                         f"{u} ({100 * frac:.1f} %)", _band(frac, UNDER_FILLED),
                         f"ok 0, warn <= {100 * UNDER_FILLED[1]:.0f} %"))
    dropped = q.get("frames_dropped")
    if isinstance(dropped, dict):
        for why, k in dropped.items():
            out.append(Check(scope, "synthesis", f"frames dropped ({why.replace('_', ' ')})", str(k), "info",
                             "the drive's last look-ahead metres have no target"))
    return out


def bend_coverage(dx: np.ndarray, offset: np.ndarray, yaw: np.ndarray | None, lookahead_m: float) -> dict:
    """Shares of the reference samples (offset 0, no heading perturbation) that look into a
    left and into a right bend (|Δx| beyond that of an arc of radius 12 look-aheads)."""
    ref = (np.asarray(offset) == 0) & (np.asarray(yaw) == 0 if yaw is not None else True)
    d = np.asarray(dx, np.float64)[ref]
    t = lookahead_m / (2.0 * BEND_RADIUS_LOOKAHEADS)
    n = len(d)
    return {"reference_samples": n, "threshold_m": t,
            "left": float((d < -t).mean()) if n else 0.0, "right": float((d > t).mean()) if n else 0.0}


def sparse_bend_sides(cov: dict) -> list[str]:
    """The sides ("left", "right") with fewer than BEND_SHARE of the reference samples."""
    return [side for side in ("left", "right") if cov["reference_samples"] and cov[side] < BEND_SHARE]


def coverage_checks(cov: dict) -> list[Check]:
    """The bend coverage judged: each side warns below BEND_SHARE of the reference samples."""
    if not cov["reference_samples"]:
        return []
    sparse = sparse_bend_sides(cov)
    return [Check("dataset", "labels", f"reference samples looking into a {side} bend",
                  f"{100 * cov[side]:.0f} %", "warn" if side in sparse else "ok",
                  f">= {100 * BEND_SHARE:.0f} % (|dx| > {cov['threshold_m']:.2f} m: a policy learns the bends "
                  "its data shows; add drives with such bends)")
            for side in ("left", "right")]


def judge(meta: DatasetMeta) -> list[Check]:
    """Every figure of the dataset's quality report (per sequence when there are several) judged."""
    quality = meta.quality
    min_ratio = float(meta.section("poses").get("min_registered_ratio") or 0.95)
    names = meta.sequence_names
    per = quality.get("per_sequence") or {(names[0] if len(names) == 1 else "dataset"): quality}
    out: list[Check] = []
    counts = meta.splits.get("counts") or {}
    for s in ("train", "val", "test"):
        if s in counts and not counts[s]:
            out.append(Check("dataset", "dataset", f"{s} split", "empty", "warn", "> 0 samples"))
    for scope, q in per.items():
        q = q or {}
        out += _poses(scope, q.get("poses") or {}, min_ratio)
        out += _depth(scope, q.get("depth") or {})
        out += _clouds(scope, q.get("clouds") or {})
        out += _synthesis(scope, q.get("synthesis") or {})
    return out


def overall(checks: list[Check]) -> str:
    """The worst verdict: bad > warn > ok."""
    v = {c.verdict for c in checks}
    return "bad" if "bad" in v else "warn" if "warn" in v else "ok"
