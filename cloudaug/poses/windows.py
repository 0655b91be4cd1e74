"""Windowed SfM for long drives: overlapping windows of keyframes, each its own pycolmap
model, joined by Sim(3) on their shared frames into one trajectory.

    window_ranges(n, window, overlap)  -> [(lo, hi), ...] keyframe index ranges
    fit_join(T_src, T_dst)             -> the Sim(3) dst ~ s R src + t, robustly, and its error
    join_windows(models, ...)          -> one trajectory (frame -> T_wc) and a report per join
    run_windowed_sfm(...)              -> what pipeline._run_sfm returns, for a whole long drive

Incremental SfM slows down faster than linearly with the number of images (bundle
adjustment over every image) and a long drive breaks into several models more often; a
window of a few hundred keyframes maps in a bounded time, so the time per frame does not
grow with the drive's length, and the windows are independent jobs for the executor
(`cloudaug.executor.current_executor`: `--executor ray` maps them in parallel).

Each window is a `_run_sfm` work folder of its own, `poses/windows/<first>-<last>/` (named
by its first and last frame), cached and resumed like the single model. Window k+1 is
brought into window k's frame (already chained to window 0's) by the similarity fitted to
the keyframes both registered: the rotation from the cameras' orientations (each window
knows them to a fraction of a degree, while the roll of a nearly straight run of centres
is barely determined), then scale and translation from the camera centres, with shared
frames off by more than 3x the median residual dropped and the fit redone. Across the
overlap the poses are blended from the earlier window's to the later's (linear weights;
slerp on rotations), so the trajectory has no step at a join.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cloudaug import CloudaugError
from cloudaug.poses.metrics import _mean_rotation, path_length

WINDOWS_DIR = "windows"


def use_windows(cfg, num_keyframes: int) -> bool:
    """Whether a drive of `num_keyframes` keyframes is mapped in windows (cfg: PosesConfig)."""
    w = int(getattr(cfg, "window_frames", 0) or 0)
    return w > 0 and num_keyframes > w


def window_ranges(n: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """Half-open keyframe index ranges [lo, hi) covering range(n): `window` long, consecutive
    ones sharing `overlap`. A last window shorter than half a window is merged into the one
    before (which then holds up to 1.5 windows), so no window is too short to map."""
    window, overlap = int(window), int(overlap)
    if window < 10:
        raise CloudaugError(f"poses.window_frames: a window needs at least 10 keyframes, got {window}")
    if not 3 <= overlap <= window // 2:
        raise CloudaugError(f"poses.window_overlap: {overlap} keyframes for windows of {window}; it must lie "
                            f"between 3 and half a window ({window // 2})")
    if n <= window:
        return [(0, n)]
    step = window - overlap
    out = []
    lo = 0
    while True:
        hi = min(lo + window, n)
        out.append((lo, hi))
        if hi == n:
            break
        lo += step
    if len(out) > 1 and out[-1][1] - out[-1][0] < window // 2:
        out.pop()
        out[-1] = (out[-1][0], n)
    return out


def _fit(Rs: np.ndarray, cs: np.ndarray, Rd: np.ndarray, cd: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim(3) cd ~ s R cs + t: R from the orientations (Rd ~ R Rs), then s and t from the centres."""
    R = _mean_rotation(Rd @ np.swapaxes(Rs, 1, 2))
    xs = (cs - cs.mean(0)) @ R.T
    xd = cd - cd.mean(0)
    den = float((xs ** 2).sum())
    s = float((xs * xd).sum() / den) if den > 0 else 1.0
    t = cd.mean(0) - s * R @ cs.mean(0)
    return s, R, t


def fit_join(T_src: np.ndarray, T_dst: np.ndarray, outlier_factor: float = 3.0, iterations: int = 3) -> dict:
    """Robust Sim(3) that maps the poses T_src (K, 4, 4) onto T_dst (the same frames in
    another model): fitted to all, then again without the frames whose centre is off by
    more than `outlier_factor` x the median residual (at least 3 frames kept).

    Returns s, R, t, `rms` (RMS of all shared centres after the fit, in T_dst's units),
    `rms_inliers`, `max`, `rot_rms_deg` (orientation residual) and `outliers` (indices)."""
    from cloudaug.geometry import rotation_angle_deg
    T_src = np.asarray(T_src, dtype=np.float64)
    T_dst = np.asarray(T_dst, dtype=np.float64)
    K = len(T_src)
    if K < 3 or T_dst.shape != T_src.shape:
        raise ValueError(f"fit_join needs at least 3 shared poses of equal shape, got {T_src.shape}, {T_dst.shape}")
    Rs, cs, Rd, cd = T_src[:, :3, :3], T_src[:, :3, 3], T_dst[:, :3, :3], T_dst[:, :3, 3]
    keep = np.ones(K, bool)
    for _ in range(iterations):
        s, R, t = _fit(Rs[keep], cs[keep], Rd[keep], cd[keep])
        res = np.linalg.norm(s * cs @ R.T + t - cd, axis=1)
        thr = outlier_factor * max(float(np.median(res)), 1e-12)
        new = res <= thr
        if new.sum() < 3:                     # keep the 3 best frames at least
            new = np.zeros(K, bool)
            new[np.argsort(res)[:3]] = True
        if np.array_equal(new, keep):
            break
        keep = new
    s, R, t = _fit(Rs[keep], cs[keep], Rd[keep], cd[keep])
    res = np.linalg.norm(s * cs @ R.T + t - cd, axis=1)
    rot = rotation_angle_deg(np.swapaxes(Rd, 1, 2) @ (R @ Rs))
    return {"s": s, "R": R, "t": t, "rms": float(np.sqrt(np.mean(res ** 2))),
            "rms_inliers": float(np.sqrt(np.mean(res[keep] ** 2))), "max": float(res.max()),
            "rot_rms_deg": float(np.sqrt(np.mean(rot ** 2))), "outliers": [int(i) for i in np.flatnonzero(~keep)]}


def _apply(T: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, :3] = R @ out[..., :3, :3]
    out[..., :3, 3] = s * out[..., :3, 3] @ R.T + t
    return out


def _blend(Ta: np.ndarray, Tb: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Poses (K, 4, 4) moving from Ta (w = 0) to Tb (w = 1): slerp on rotations, linear on centres."""
    out = np.tile(np.eye(4), (len(w), 1, 1))
    for i, (a, b, wi) in enumerate(zip(Ta, Tb, w)):
        sl = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))
        out[i, :3, :3] = sl([float(wi)]).as_matrix()[0]
        out[i, :3, 3] = (1.0 - wi) * a[:3, 3] + wi * b[:3, 3]
    return out


def frame_range(frames) -> str:
    frames = list(frames)
    return f"frames {int(frames[0])}-{int(frames[-1])}" if frames else "no frames"


def join_windows(models: list[dict[int, np.ndarray]], spans: list[tuple[int, int]] | None = None,
                 max_error_pct: float | None = None) -> tuple[dict[int, np.ndarray], list[dict], list[tuple]]:
    """Chain window models ({frame: T_wc} each, in time order, consecutive ones sharing
    frames) into window 0's frame.

    Returns (poses {frame: T_wc}, one report per join, the Sim(3) (s, R, t) of each window).
    A join's `rms` is in the chained model's units, `rms_pct_of_window_path` relative to the
    later window's path there. `spans` ((first, last) frame of each window) name the
    windows in errors; with `max_error_pct` a join above it is a CloudaugError."""
    if not models:
        raise ValueError("join_windows needs at least one window")
    spans = spans or [(min(m), max(m)) if m else (0, 0) for m in models]
    chained = {int(f): np.asarray(T, dtype=np.float64) for f, T in models[0].items()}
    prev = dict(chained)                       # the previous window, already in the chained frame
    sims: list[tuple] = [(1.0, np.eye(3), np.zeros(3))]
    joins: list[dict] = []
    for k in range(1, len(models)):
        cur = models[k]
        shared = sorted(set(prev) & set(cur))
        what = (f"windows {k - 1} ({spans[k - 1][0]}-{spans[k - 1][1]}) and {k} "
                f"(frames {spans[k][0]}-{spans[k][1]})")
        if len(shared) < 3:
            raise CloudaugError(
                f"camera pose estimation failed: {what} share only {len(shared)} registered keyframe(s), "
                "too few to join them (3 at least). Try a larger --set poses.window_overlap=30, larger windows "
                "(--set poses.window_frames=...), or --set poses.window_frames=0 for one model")
        fit = fit_join(np.stack([cur[f] for f in shared]), np.stack([prev[f] for f in shared]))
        s, R, t = fit["s"], fit["R"], fit["t"]
        sims.append((s, R, t))
        cur_c = {int(f): _apply(T, s, R, t) for f, T in cur.items()}
        frames_k = sorted(cur_c)
        L = path_length(np.stack([cur_c[f] for f in frames_k]))
        pct = 100.0 * fit["rms"] / L if L > 0 else float("nan")
        join = {"windows": [k - 1, k], "shared_frames": len(shared), "shared_range": [shared[0], shared[-1]],
                "rms": fit["rms"], "rms_inliers": fit["rms_inliers"], "max": fit["max"],
                "rot_rms_deg": fit["rot_rms_deg"], "outliers": len(fit["outliers"]), "scale": s,
                "window_path": L, "rms_pct_of_window_path": pct}
        joins.append(join)
        if max_error_pct is not None and not pct <= max_error_pct:
            raise CloudaugError(
                f"camera pose estimation failed: {what} disagree on their {len(shared)} shared keyframes "
                f"({frame_range(shared)}): RMS {fit['rms']:.3g} (model units) after the Sim(3) fit, {pct:.2f} % "
                f"of the window's path, above poses.window_max_join_error_pct={max_error_pct}. One of the two "
                "models is bent; try a larger --set poses.window_overlap=30, --set poses.mapper=global, or "
                "--set poses.window_frames=0 for one model")
        # across the shared frames: blend from the earlier window's poses to the later's
        w = (np.arange(len(shared)) + 1.0) / (len(shared) + 1.0)
        blended = _blend(np.stack([prev[f] for f in shared]), np.stack([cur_c[f] for f in shared]), w)
        for f, T in zip(shared, blended):
            chained[f] = T
        for f in frames_k:
            if f > shared[-1] or f not in chained:
                chained[f] = cur_c[f]
        prev = cur_c
    return chained, joins, sims


def scale_report(windows: dict, s: float) -> None:
    """Add metric figures to quality['windows'] once the trajectory's scale factor is known."""
    for j in windows.get("joins", []):
        j["rms_m"] = float(j["rms"] * s)
        j["max_m"] = float(j["max"] * s)
        j["window_path_m"] = float(j["window_path"] * s)
    if windows.get("joins"):
        windows["max_join_rms_m"] = max(j["rms_m"] for j in windows["joins"])


def anchor_scale(frames: np.ndarray, T: np.ndarray, models: list[dict[int, np.ndarray]], points: list[np.ndarray],
                 sims: list[tuple], seed: int = 0, num_cameras: int = 30) -> tuple[np.ndarray, list[np.ndarray], dict]:
    """Take the scale drift out of a joined trajectory with the camera height above the road.

    Each join's Sim(3) scale is fitted on a short run of centres, so its error (~1 %)
    compounds over the joins (8 % over 12 joins of a 1,000-frame drive). The camera rides at
    one height, so each window's own road-plane height (`scale.camera_heights`, in its units)
    gives its metres per chained unit independently of the others. Their ratio to the
    median (a 3-window running median, against a window whose road fit is off) rescales the
    trajectory's steps frame by frame (interpolated between window centres), orientations
    unchanged; each window's points follow its centre frame. Returns (T, points per window,
    info with the factors); windows without a road fit are interpolated, and with none the
    trajectory is returned as it was. `points`: each window's sparse points in its own
    units; `sims`: the Sim(3) of each window into the chained frame (join_windows)."""
    from cloudaug.poses.scale import camera_heights
    f = np.full(len(models), np.nan)
    centre = np.zeros(len(models))
    for k, (m, P, (s, _, _)) in enumerate(zip(models, points, sims)):
        fr = sorted(m)
        centre[k] = float(np.mean(fr))
        h = camera_heights(np.stack([m[i] for i in fr]), P, num_cameras=num_cameras, seed=seed)
        h = h[np.isfinite(h)]
        if len(h) >= 5 and np.median(h) > 0:
            f[k] = 1.0 / (float(np.median(h)) * s)          # metres per chained unit, up to camera_height_m
    ok = np.isfinite(f)
    info: dict = {"method": "camera_height", "windows_without_road": [int(k) for k in np.flatnonzero(~ok)]}
    if not ok.any():
        info["factors"] = None
        return T, [s * P @ R.T + t if len(P) else P for P, (s, R, t) in zip(points, sims)], info
    g = f / np.median(f[ok])
    g = np.interp(np.arange(len(g)), np.flatnonzero(ok), g[ok])
    g = np.array([np.median(g[max(0, k - 1): k + 2]) for k in range(len(g))])
    info["factors"] = [float(x) for x in g]
    gi = np.interp(frames, centre, g)
    c = T[:, :3, 3]
    out = np.array(T, copy=True)
    out[1:, :3, 3] = c[0] + np.cumsum(np.diff(c, axis=0) * (0.5 * (gi[1:] + gi[:-1]))[:, None], axis=0)
    new_points = []
    for k, (P, (s, R, t)) in enumerate(zip(points, sims)):
        j = int(np.argmin(np.abs(frames - centre[k])))
        new_points.append(out[j, :3, 3] + gi[j] * (s * P @ R.T + t - c[j]) if len(P) else P)
    return out, new_points, info


# ------------------------------------------------------------------------- the SfM of a long drive

def _window_task(item: tuple, shared: tuple):
    """Map one window (an executor task): its _run_sfm summary, or ('error', message)."""
    from cloudaug.poses.pipeline import _run_sfm
    k, lo, hi, root = item
    sequence, cfg, keys, refine, seed, progress, times = shared
    timings: dict[str, float] = {}
    t = time.perf_counter()
    try:
        summary = _run_sfm(sequence, cfg, Path(root), np.asarray(keys[lo:hi]), refine, seed, progress, timings,
                           times)
    except CloudaugError as e:
        return ("error", str(e))
    timings["window_s"] = time.perf_counter() - t
    summary["timings"] = timings
    return summary


def _prune_stale(wdir: Path, names: set[str]) -> None:
    """Window folders of another windowing (other sizes, other keyframes) are of no use."""
    if wdir.is_dir():
        for d in wdir.iterdir():
            if d.is_dir() and d.name not in names:
                shutil.rmtree(d, ignore_errors=True)


def run_windowed_sfm(sequence, cfg, root: Path, keys: np.ndarray, refine: bool, seed: int, progress: bool,
                     timings: dict, times: np.ndarray | None = None) -> dict:
    """_run_sfm for a drive of more keyframes than cfg.window_frames: one model per window,
    mapped through the current executor, joined into one trajectory. Returns a summary with
    the keys _run_sfm's has (poses by frame in window 0's frame, points, checks, attempts,
    ...) plus `windows` (the windows and their joins) for the quality report. `times`: the
    clock of the frames for _run_sfm's checks (None: the frame times)."""
    from cloudaug.executor import current_executor
    from cloudaug.poses.pipeline import _say, _times, rotation_jumps, translation_jumps
    from cloudaug.poses.scale import scale_drift
    keys = np.asarray(keys, dtype=np.int64)
    ranges = window_ranges(len(keys), cfg.window_frames, cfg.window_overlap)
    spans = [(int(keys[lo]), int(keys[hi - 1])) for lo, hi in ranges]
    wdir = Path(root) / WINDOWS_DIR
    names = [f"{a:06d}-{b:06d}" for a, b in spans]
    _prune_stale(wdir, set(names))
    wdir.mkdir(parents=True, exist_ok=True)
    _say(progress, f"{len(keys)} keyframes in {len(ranges)} windows of {cfg.window_frames} "
                   f"(overlap {cfg.window_overlap})")
    items = [(k, lo, hi, str(wdir / n)) for k, ((lo, hi), n) in enumerate(zip(ranges, names))]
    t = time.perf_counter()
    ex = current_executor(progress)
    results = ex.map(_window_task, items, (sequence, cfg, keys, refine, seed, progress, times),
                     desc="SfM windows")
    timings["windows_wall_s"] = time.perf_counter() - t
    failed = [(k, r[1]) for k, r in enumerate(results) if isinstance(r, tuple)]
    if failed:
        k, msg = failed[0]
        more = f" ({len(failed) - 1} more window(s) failed too)" if len(failed) > 1 else ""
        raise CloudaugError(f"window {k} of {len(ranges)} (frames {spans[k][0]}-{spans[k][1]}): {msg}{more}; "
                            "smaller or larger windows (--set poses.window_frames=...) move the window's borders")
    for key in ("features_s", "matching_s", "mapping_s"):
        timings[key] = float(sum(r["timings"].get(key, 0.0) for r in results))
    chained, joins, sims = join_windows([r["poses"] for r in results], spans,
                                        max_error_pct=float(cfg.window_max_join_error_pct))
    frames = np.array(sorted(chained), dtype=np.int64)
    T = np.stack([chained[int(f)] for f in frames])
    pts = [r["points"] * s @ R.T + t if len(r["points"]) else np.asarray(r["points"]).reshape(0, 3)
           for r, (s, R, t) in zip(results, sims)]
    anchor = None
    if getattr(cfg, "scale", None) == "camera_height":      # no scale drift along the joins
        T, pts, anchor = anchor_scale(frames, T, [r["poses"] for r in results],
                                      [np.asarray(r["points"]).reshape(-1, 3) for r in results], sims, seed)
        if anchor["factors"]:
            _say(progress, "scale along the windows from the camera height: factors "
                           + ", ".join(f"{x:.3f}" for x in anchor["factors"]))
    points = np.concatenate(pts).reshape(-1, 3)
    # each point's window, so that a camera finds the road in its own pass (scale.camera_heights)
    point_spans = np.concatenate([np.tile(np.array(span, np.int64), (len(P), 1)) for P, span in zip(pts, spans)]
                                 ).reshape(-1, 2)
    for j in joins:
        _say(progress, f"join of windows {j['windows'][0]}-{j['windows'][1]}: RMS "
                       f"{j['rms_pct_of_window_path']:.3f} % of the window's path over {j['shared_frames']} frames")

    # checks on the whole trajectory (a bad join shows as a jump), and each window's own
    ts = _times(sequence) if times is None else np.asarray(times, dtype=np.float64)
    rj = [int(frames[j]) for j in rotation_jumps(T)]
    tj = [int(frames[j]) for j in translation_jumps(T, ts[frames])]
    drift = scale_drift(T, points, point_spans=point_spans, cam_frames=frames) if len(frames) >= 5 else None
    problems = [f"window {k} (frames {spans[k][0]}-{spans[k][1]}): {p}"
                for k, r in enumerate(results) for p in r["checks"]["problems"]]
    if drift is not None and drift > 0.25:
        problems.append(f"the scale drifts along the joined drive: the camera height above the road varies by "
                        f"{100 * drift:.0f} % (10th to 90th percentile)")
    if rj:
        problems.append(f"abrupt rotation at frames {rj[:10]} of the joined trajectory")
    if tj:
        problems.append(f"abrupt speed change at frames {tj[:10]} of the joined trajectory")
    tvs = [r["checks"]["two_view"] for r in results if r["checks"]["two_view"].get("median_deg") is not None]
    pairs = sum(tv["pairs"] for tv in tvs)
    two_view = {"pairs": pairs,
                "median_deg": float(np.median([tv["median_deg"] for tv in tvs])) if tvs else None,
                "bad_ratio": float(sum(tv["bad_ratio"] * tv["pairs"] for tv in tvs) / pairs) if pairs else None,
                "bad_frames": sorted({f for tv in tvs for f in tv["bad_frames"]})}
    checks = {"rotation_jumps": rj, "translation_jumps": tj, "two_view": two_view, "height_drift": drift,
              "problems": problems}
    nreg = [len(r["poses"]) for r in results]
    per_window = [{"frames": [a, b], "keyframes": hi - lo, "registered": n, "mapper": r["mapper"],
                   "num_models": r["num_models"], "mean_reproj_error_px": r["mean_reproj_error_px"],
                   "problems": r["checks"]["problems"], "seconds": r["timings"].get("window_s", 0.0)}
                  for (a, b), (lo, hi), n, r in zip(spans, ranges, nreg, results)]
    mappers = sorted({r["mapper"] for r in results})
    w = sum(nreg)
    return {
        "mapper": mappers[0] if len(mappers) == 1 else "+".join(mappers),
        "num_models": 1,                      # one joined trajectory; per-window counts under windows
        "attempts": [dict(a, window=k) for k, r in enumerate(results) for a in r["attempts"]],
        "checks": checks,
        "mean_reproj_error_px": float(sum(r["mean_reproj_error_px"] * n for r, n in zip(results, nreg)) / w),
        "mean_track_length": float(sum(r["mean_track_length"] * n for r, n in zip(results, nreg)) / w),
        "num_points3D": int(sum(r["num_points3D"] for r in results)),
        "camera": results[0]["camera"],
        "windows": {"window_frames": int(cfg.window_frames), "overlap": int(cfg.window_overlap),
                    "count": len(ranges), "windows": per_window, "joins": joins,
                    "max_join_rms_pct": max((j["rms_pct_of_window_path"] for j in joins), default=None),
                    "scale_anchor": anchor},
        "poses": {int(f): T for f, T in zip(frames, T)},
        "points": points,
        "point_spans": point_spans,
    }
