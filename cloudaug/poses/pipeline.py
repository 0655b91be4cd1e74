"""Camera poses for a frame sequence: SfM (or a pose file), metric scale, quality figures.

    estimate_poses(sequence, cfg, work_dir) -> PoseResult

reads as the algorithm: keyframes -> features -> sequential matches -> mapper (with one
fallback) -> largest model -> non-keyframes by SE(3) interpolation -> metric scale ->
quality (and trajectory metrics when gt/poses.txt lies beside the input).
Each SfM stage is cached in work_dir/poses/ under a fingerprint of its inputs, so a re-run
resumes where the last one stopped.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cloudaug import CloudaugError
from cloudaug.config import PosesConfig
from cloudaug.poses import colmap
from cloudaug.poses.interp import interpolate_poses
from cloudaug.poses.keyframes import select_keyframes, stop_segments
from cloudaug.poses.metrics import trajectory_metrics
from cloudaug.poses.scale import (SCALE_METHODS, scale_drift, scale_from_camera_height, scale_from_speed,
                                  scale_poses)

log = logging.getLogger(__name__)

MAPPERS = ("incremental", "global")
CACHE_VERSION = 2
STOP_FLOW_PX = 0.5      # a stop: the image stays within this median motion ...
STOP_MIN_S = 1.0        # ... for at least this long (keyframes by parallax only)
# When the intrinsics were only a guess (--fov), SfM refines a SIMPLE_RADIAL camera (f, cx,
# cy, k); the frames are taken through the guess, so a refined camera this far from it means
# depth and clouds would be built through the wrong lens: the focal length, and the shift
# the radial term gives the farthest corner. On a 150-frame pinhole drive of town01 (640x360,
# 90 deg) the refined camera lay within 0.4 % and 0.5 px of the truth from the right FOV,
# and found f within 0.3 % from a 100 deg guess (16 % off).
LENS_FOCAL_TOL = 0.03
LENS_CORNER_TOL_PX = 1.0


@dataclass
class PoseResult:
    """Metric camera-to-world poses for every frame and how they were obtained."""

    T_wc: np.ndarray                     # (F, 4, 4) float64, metres
    quality: dict = field(default_factory=dict)
    points_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) metres
    keyframes: np.ndarray | None = None  # frame indices that went through SfM
    interpolated: np.ndarray | None = None  # (F,) bool: pose interpolated, not estimated
    stationary: np.ndarray | None = None    # (F,) bool: frames of a stop after its first (the stop's pose)
    point_spans: np.ndarray | None = None   # (M, 2) first and last frame of the window that made each point


# ----------------------------------------------------------------------------- helpers

def _say(progress: bool, msg: str) -> None:
    log.info(msg)
    if progress:
        print(f"[poses] {msg}", flush=True)


def _times(sequence) -> np.ndarray:
    """Frame timestamps, or frame indices when they are missing or not increasing."""
    F = len(sequence.images)
    ts = np.asarray(getattr(sequence, "timestamps", np.arange(F)), dtype=np.float64)
    if not (len(ts) == F and np.all(np.diff(ts) > 0)):
        ts = np.arange(F, dtype=np.float64)
    return ts


def _fingerprint(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(np.ascontiguousarray(p).tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"|")
    return h.hexdigest()[:16]


def _refine_intrinsics(sequence, cfg: PosesConfig) -> bool:
    mode = getattr(cfg, "intrinsics", "auto")
    if mode == "fixed":
        return False
    if mode == "refine":
        return True
    if mode != "auto":
        raise CloudaugError(f"poses.intrinsics: unknown mode {mode!r} (auto, fixed or refine)")
    if getattr(sequence, "intrinsics_known", False):     # self-calibrated (poses/selfcal.py)
        return False
    # auto: the intrinsics are known when intrinsics.json lies beside the input (frames.py
    # reads it from there); otherwise they came from --fov and are only approximate.
    src = Path(getattr(sequence, "source", ""))
    root = src if src.is_dir() else src.parent
    return not (root / "intrinsics.json").is_file()


def find_ground_truth(sequence) -> Path | None:
    """gt/poses.txt beside the input (what `cloudaug sim record` writes), if any."""
    src = Path(getattr(sequence, "source", ""))
    root = src if src.is_dir() else src.parent
    p = root / "gt" / "poses.txt"
    return p if p.is_file() else None


def _select_rows(T_all: np.ndarray, stamps: np.ndarray | None, sequence, what: Path) -> np.ndarray:
    """Pose-file rows for the sequence's frames (after stride / max_frames): one row per
    frame of the input, or a TUM file matched by its timestamps. Any other row count is
    refused: one extra row (a header, a frame the input lacks) would shift every pose."""
    F = len(sequence.images)
    idx = getattr(sequence, "frame_indices", None)
    n_in = getattr(sequence, "num_input_frames", None) or F
    if len(T_all) == n_in:
        return T_all if idx is None or len(idx) != F else T_all[np.asarray(idx, dtype=np.int64)]
    if stamps is not None and len(stamps) >= 2:
        ts = np.asarray(sequence.timestamps, dtype=np.float64)
        if ts[0] >= stamps[0] - 1e-6 and ts[-1] <= stamps[-1] + 1e-6:
            order = np.argsort(stamps)
            return interpolate_poses(stamps[order], T_all[order], ts)
    raise CloudaugError(f"{what}: {len(T_all)} poses for the {n_in} frames of the input (a pose file has one "
                        "row per input frame, or TUM timestamps that cover the frames)")


def ground_truth_metrics(sequence, T_wc: np.ndarray) -> dict | None:
    """trajectory_metrics against gt/poses.txt beside the input, or None when there is none."""
    p = find_ground_truth(sequence)
    if p is None:
        return None
    from cloudaug.io.posefiles import read_poses
    T_all, stamps = read_poses(p)
    T_gt = _select_rows(T_all, stamps, sequence, p)
    m = trajectory_metrics(T_wc, T_gt)
    m["gt_path"] = str(p)
    return m


def rotation_jumps(T_wc: np.ndarray, factor: float = 6.0, floor_deg: float = 4.0) -> list[int]:
    """Frames whose rotation step from the previous frame exceeds max(floor_deg, factor x the
    median step): no car turns like that between two frames, a broken model does."""
    from cloudaug.geometry import rotation_angle_deg
    R = np.asarray(T_wc)[:, :3, :3]
    if len(R) < 5:
        return []
    step = rotation_angle_deg(np.swapaxes(R[:-1], 1, 2) @ R[1:])
    thr = max(floor_deg, factor * float(np.median(step)))
    return [int(i + 1) for i in np.nonzero(step > thr)[0]]


def translation_jumps(T_wc: np.ndarray, times: np.ndarray, ratio: float = 3.0, window: int = 5,
                      two_sided: bool = False) -> list[int]:
    """Frames whose speed differs from the local median speed by more than `ratio` times.

    two_sided (with stops, keyframes by parallax): only a step faster than `ratio` times the
    median of the `window` steps before and the median of those after alike counts (at the
    drive's first and last step, the side there is). Braking into a stop and pulling away
    from it make slow steps next to fast ones (the last 10 cm before standing still take
    three times as long as the 10 cm before them), also where a drive starts or ends; a
    broken model's one long step still counts, a collapsed stretch is the scale-drift check's."""
    c = np.asarray(T_wc)[:, :3, 3]
    if len(c) < 2 * window:
        return []
    v = np.linalg.norm(np.diff(c, axis=0), axis=1) / np.maximum(np.diff(times), 1e-9)
    ref = np.median(v)
    out = []
    for i in range(len(v)):
        left, right = v[max(0, i - window): i], v[i + 1: i + 1 + window]
        if two_sided:
            sides = [float(np.median(side)) for side in (left, right) if len(side)]
            if min(sides) > 0.1 * ref and v[i] > ratio * max(sides):
                out.append(int(i + 1))
            continue
        m = np.median(np.concatenate([left, right]))
        if m > 0.1 * ref and (v[i] > ratio * m or v[i] < m / ratio):
            out.append(int(i + 1))
    return out


def model_checks(rec, db_path: Path, name_to_frame: dict[str, int], times: np.ndarray,
                 two_sided: bool = False) -> dict:
    """Signals of a bad model that need no ground truth (see colmap.two_view_consistency)."""
    poses = colmap.model_poses(rec, name_to_frame)
    idx = np.array(sorted(poses), dtype=np.int64)
    T = np.stack([poses[i] for i in idx]) if len(idx) else np.zeros((0, 4, 4))
    tv = colmap.two_view_consistency(rec, db_path, name_to_frame)
    rj = [int(idx[j]) for j in rotation_jumps(T)] if len(idx) else []
    # Scale drift: the camera rides at one height above the road, so the road-plane height
    # in model units must stay put along the drive. A model that collapsed on forward motion
    # (the straight part shrunk to a third, say) shows it plainly, reprojection error hardly.
    drift = scale_drift(T, colmap.model_points(rec)) if len(idx) >= 5 else None
    tj = [int(idx[j]) for j in translation_jumps(T, times[idx], two_sided=two_sided)] if len(idx) else []
    problems = []
    if drift is not None and drift > 0.25:
        problems.append(f"the scale drifts along the drive: the camera height above the road varies by "
                        f"{100 * drift:.0f} % (10th to 90th percentile)")
    if rj:
        problems.append(f"abrupt rotation at frames {rj[:10]}")
    if tj:
        problems.append(f"abrupt speed change at frames {tj[:10]}")
    # Single essential-matrix rotations are noisy on forward motion (a few are off by
    # degrees in a sound model), so only a broad disagreement counts.
    if tv["median_deg"] is not None and (tv["median_deg"] > 0.5 or tv["bad_ratio"] > 0.2):
        problems.append(f"the model's relative rotations disagree with the two-view geometries (median "
                        f"{tv['median_deg']:.2f} deg, {100 * tv['bad_ratio']:.0f} % of pairs > 3 deg, "
                        f"frames {tv['bad_frames'][:10]})")
    return {"rotation_jumps": rj, "translation_jumps": tj, "two_view": tv, "height_drift": drift,
            "problems": problems}


def lens_check(model_camera: dict | None, camera) -> dict | None:
    """How far the camera SfM refined (`colmap.model_camera`) lies from `camera`, the one the
    frames are stored with; None when the model's camera is not the refined SIMPLE_RADIAL."""
    if not model_camera or model_camera.get("model") != "SIMPLE_RADIAL":
        return None
    f, cx, cy, k = (float(v) for v in model_camera["params"][:4])
    r = np.hypot(max(cx, camera.width - 1 - cx), max(cy, camera.height - 1 - cy)) / f   # farthest corner
    corner_px = f * abs(k) * r ** 3
    focal_diff = f / camera.fx - 1
    return {"focal_px": f, "frames_focal_px": float(camera.fx), "focal_diff_pct": 100 * focal_diff, "k": k,
            "corner_px": float(corner_px),
            "disagrees": bool(abs(focal_diff) > LENS_FOCAL_TOL or corner_px > LENS_CORNER_TOL_PX)}


# ----------------------------------------------------------------------------- cache

class _Cache:
    """work_dir/poses/state.json: which stages finished, under which fingerprint."""

    def __init__(self, root: Path, key: str):
        self.root = root
        self.file = root / "state.json"
        state = {}
        if self.file.is_file():
            try:
                state = json.loads(self.file.read_text())
            except json.JSONDecodeError:
                state = {}
        if state.get("key") != key or state.get("version") != CACHE_VERSION:
            if root.exists():
                shutil.rmtree(root)
            state = {"key": key, "version": CACHE_VERSION, "done": {}}
        root.mkdir(parents=True, exist_ok=True)
        self.state = state

    def done(self, stage: str):
        return self.state["done"].get(stage)

    def mark(self, stage: str, info=True) -> None:
        self.state["done"][stage] = info
        tmp = self.file.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.state, indent=1, default=str))
        tmp.replace(self.file)


# ----------------------------------------------------------------------------- SfM

def _registration_error(F_key: int, recs: list, mapper: str, tried: list[dict]) -> CloudaugError:
    sizes = [r.num_reg_images() for r in recs]
    largest = sizes[0] if sizes else 0
    tried_txt = "; ".join(f"{t['mapper']}: {t['registered']}/{F_key} in the largest of {t['num_models']} model(s)"
                          for t in tried)
    return CloudaugError(
        f"camera pose estimation failed: {largest} of {F_key} keyframes registered in the largest model "
        f"({len(sizes)} model(s), sizes {sizes[:6]}); tried {tried_txt}. Try: --set poses.mapper="
        f"{'global' if mapper == 'incremental' else 'incremental'}, a larger --set poses.match_overlap=20, "
        f"--set poses.keyframe_min_flow_px=4 (more baseline), check the intrinsics (intrinsics.json or --fov), "
        f"or pass known poses with --poses FILE")


def _run_sfm(sequence, cfg: PosesConfig, root: Path, keys: np.ndarray, refine: bool, seed: int,
             progress: bool, timings: dict, times: np.ndarray | None = None) -> dict:
    """Features, matches and mapping over the keyframes (cached).

    Returns a summary of the chosen model (poses by frame, points, figures), which is cached
    in `selected_<mapper>.npz/.json`, so a re-run returns it without touching pycolmap."""
    num_threads = int(getattr(cfg, "num_threads", -1))
    image_dir = root / "images"
    db_path = root / "database.db"
    static = getattr(sequence, "static_mask", None)      # the car's hood: no features there
    sfm_key = _fingerprint("sfm", [int(k) for k in keys], refine, sequence.camera.K, cfg.match_overlap,
                           cfg.quadratic_overlap, cfg.max_features, *([times.tolist()] if times is not None else []),
                           *([np.packbits(static)] if static is not None else []))
    cache = _Cache(root, sfm_key)
    names = [colmap.image_name(int(i)) for i in keys]
    name_to_frame = {n: int(i) for n, i in zip(names, keys)}
    camera_mask = colmap.write_camera_mask(static, root / "camera_mask.png") if static is not None else None
    stage = f"selected_{cfg.mapper}_{'fb' if cfg.fallback else 'nofb'}" + ("_stops" if times is not None else "")
    if cache.done(stage) and (root / f"{stage}.npz").is_file():
        try:
            with np.load(root / f"{stage}.npz", allow_pickle=False) as z:
                frames, T_reg, points = z["frames"], z["T"], z["points"]
            summary = json.loads((root / f"{stage}.json").read_text())
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):   # a torn cache file: map again
            summary = None
        if summary is not None:
            summary["poses"] = {int(f): T for f, T in zip(frames, T_reg)}
            summary["points"] = points
            timings.update(features_s=0.0, matching_s=0.0, mapping_s=0.0)
            _say(progress, f"resumed the {summary['mapper']} model from {root}")
            return summary

    t = time.perf_counter()
    if not cache.done("features"):
        if db_path.exists():
            db_path.unlink()
        colmap.write_images(sequence.images, keys, image_dir)
        _say(progress, f"SIFT features for {len(keys)} keyframes")
        colmap.extract_features(db_path, image_dir, names, sequence.camera, refine, cfg.max_features, num_threads,
                                camera_mask)
        cache.mark("features")
    timings["features_s"] = time.perf_counter() - t

    t = time.perf_counter()
    if not cache.done("matches"):
        _say(progress, f"sequential matching (overlap {cfg.match_overlap}"
                       f"{', quadratic' if cfg.quadratic_overlap else ''})")
        pc = colmap._pycolmap()
        db = pc.Database.open(db_path)
        db.clear_matches()
        db.clear_two_view_geometries()
        db.close()
        colmap.match_sequential(db_path, cfg.match_overlap, cfg.quadratic_overlap, num_threads, seed)
        cache.mark("matches", colmap.database_stats(db_path))
    timings["matching_s"] = time.perf_counter() - t

    need = max(2, int(np.ceil(cfg.min_registered_ratio * len(keys))))
    order = [cfg.mapper] + ([m for m in MAPPERS if m != cfg.mapper] if cfg.fallback else [])
    ts = _times(sequence) if times is None else times
    attempts: list[dict] = []
    cands = []
    t = time.perf_counter()
    for mapper in order:
        out_dir = root / f"sparse_{mapper}"
        ta = time.perf_counter()
        if cache.done(f"map_{mapper}"):
            recs = colmap.read_models(out_dir)
        else:
            if out_dir.exists():
                shutil.rmtree(out_dir)
            _say(progress, f"{mapper} mapping")
            try:
                recs = colmap.run_mapper(mapper, db_path, image_dir, out_dir, refine, seed, num_threads)
            except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on bad input
                log.warning("%s mapper raised %s", mapper, e)
                recs = []
            # keep the models sorted largest first, so a resumed run reads the same order
            if out_dir.exists():
                shutil.rmtree(out_dir)
            for k, r in enumerate(recs):
                (out_dir / str(k)).mkdir(parents=True, exist_ok=True)
                r.write(out_dir / str(k))
            cache.mark(f"map_{mapper}", True)
        recs, contained = colmap.drop_contained(recs)
        reg = recs[0].num_reg_images() if recs else 0
        checks = model_checks(recs[0], db_path, name_to_frame, ts, two_sided=times is not None) if recs else \
            {"problems": []}
        att = {"mapper": mapper, "registered": int(reg), "num_models": len(recs),
               "model_sizes": [r.num_reg_images() for r in recs][:10], "contained_models": contained,
               "mean_reproj_error_px": float(recs[0].compute_mean_reprojection_error()) if recs else None,
               "problems": checks["problems"], "seconds": time.perf_counter() - ta}
        attempts.append(att)
        _say(progress, f"{mapper}: {reg}/{len(keys)} keyframes in the largest of {len(recs)} model(s), "
                       f"reprojection error {att['mean_reproj_error_px'] or float('nan'):.3f} px"
                       + (f"; suspect: {'; '.join(checks['problems'])}" if checks["problems"] else ""))
        if recs:
            cands.append((recs[0], mapper, recs, checks))
        if reg >= need and not checks["problems"]:
            break
    timings["mapping_s"] = time.perf_counter() - t
    ok = [c for c in cands if c[0].num_reg_images() >= need]
    if not ok:
        best = max(cands, key=lambda c: c[0].num_reg_images()) if cands else None
        raise _registration_error(len(keys), best[2] if best else [], cfg.mapper, attempts)
    # the first sound model in the order asked for; else the one with the fewest problems
    rec, mapper, recs, checks = min(ok, key=lambda c: (len(c[3]["problems"]) > 0,
                                                        len(c[3]["rotation_jumps"]) + len(c[3]["translation_jumps"])))
    poses = colmap.model_poses(rec, name_to_frame)
    frames = np.array(sorted(poses), dtype=np.int64)
    summary = {"mapper": mapper, "num_models": len(recs), "attempts": attempts, "checks": checks,
               "mean_reproj_error_px": float(rec.compute_mean_reprojection_error()),
               "mean_track_length": float(rec.compute_mean_track_length()),
               "num_points3D": int(rec.num_points3D()), "camera": colmap.model_camera(rec)}
    points = colmap.model_points(rec)
    np.savez(root / f"{stage}.npz", frames=frames, T=np.stack([poses[int(f)] for f in frames]), points=points)
    (root / f"{stage}.json").write_text(json.dumps(summary, indent=1, default=float))
    cache.mark(stage)
    summary["poses"] = {int(f): poses[int(f)] for f in frames}
    summary["points"] = points
    return summary


# ----------------------------------------------------------------------------- remedies

def _keyframes(sequence, cfg: PosesConfig, timings: dict, progress: bool):
    """(keys, flow, stopped, clock): keyframes, and with keyframes by parallax the stops and
    the clock without them (`keyframes.stop_segments`); else no stops and the frame times."""
    t = time.perf_counter()
    parallax = float(getattr(cfg, "keyframe_min_parallax_px", 0.0))
    keys, flow = select_keyframes(sequence.images, cfg.keyframe_min_flow_px, cfg.keyframe_max_gap,
                                  min_parallax_px=parallax)
    F = len(sequence.images)
    stopped, clock = np.zeros(F, bool), None
    if parallax > 0:
        stopped, clock = stop_segments(sequence.images, _times(sequence), stop_px=STOP_FLOW_PX, min_s=STOP_MIN_S)
    timings["keyframes_s"] = timings.get("keyframes_s", 0.0) + time.perf_counter() - t
    _say(progress, f"{len(keys)} keyframes of {F} frames (min flow {cfg.keyframe_min_flow_px} px"
                   + (f", min parallax {parallax:g} px; {int(stopped.sum())} frames stopped" if parallax > 0 else "")
                   + ")")
    return keys, flow, stopped, clock


def remedy_plans(cfg: PosesConfig, refine: bool) -> list[tuple[str, PosesConfig, bool]]:
    """What to try, in order, when the model checks flag the first model (each runs both
    mappers when poses.fallback is on): more parallax between keyframes and none during
    stops, then refined intrinsics when they were held fixed."""
    wider = dataclasses.replace(cfg, keyframe_min_flow_px=max(2.0 * cfg.keyframe_min_flow_px, 4.0),
                                keyframe_max_gap=3 * cfg.keyframe_max_gap,
                                keyframe_min_parallax_px=max(float(cfg.keyframe_min_parallax_px), 1.0))
    plans = [(f"keyframes by parallax (min flow {wider.keyframe_min_flow_px:g} px, max gap "
              f"{wider.keyframe_max_gap}, min parallax {wider.keyframe_min_parallax_px:g} px)", wider, refine)]
    if not refine and getattr(cfg, "intrinsics", "auto") != "fixed":
        plans.append(("refined intrinsics", cfg, True))
    return plans


def _flagged_error(tried: list[tuple[str, dict]]) -> CloudaugError:
    lines = []
    for name, model in tried:
        if isinstance(model, str):           # a remedy that registered too little
            lines.append(f"[{name}] {model}")
            continue
        for a in model["attempts"]:
            probs = "; ".join(a["problems"]) or "too few keyframes registered"
            lines.append(f"[{name}] {a['mapper']} ({a['registered']} keyframes registered): {probs}")
    return CloudaugError(
        "camera poses failed the pipeline's own checks in every attempt, so no dataset is written on them: "
        + " | ".join(lines) + ". Try: known intrinsics (intrinsics.json) or --set poses.self_calibrate=true, "
        "--set poses.match_overlap=20, known poses with --poses FILE, or --set poses.accept_flagged=true "
        "to write the dataset anyway (its trajectory is then suspect)")


def _recalibrate(sequence, cfg: PosesConfig, work: Path, lens: dict | None, failure: str | None, progress: bool,
                 seed: int) -> dict:
    """Self-calibration (poses/selfcal.py) of a --fov guess: from the focal SfM refined when
    it disagrees with the guess (`lens`), from a focal sweep when SfM from the guess failed
    (`failure`). Undistorts `sequence` in place, as `poses.self_calibrate` does before
    poses; returns its report."""
    from cloudaug.geometry import Camera
    from cloudaug.poses.selfcal import self_calibrate
    if lens is not None:
        why = (f"the lens SfM refined from the --fov guess disagrees with it (focal {lens['focal_diff_pct']:+.1f} %, "
               f"distortion {lens['corner_px']:.1f} px at the corners)")
        _say(progress, f"{why}: self-calibrating from f = {lens['focal_px']:.1f} px, then SfM again")
        cam, f = sequence.camera, lens["focal_px"]
        sequence.camera = Camera(np.array([[f, 0, cam.cx], [0, f, cam.cy], [0, 0, 1]]), cam.width, cam.height)
    else:
        why = f"SfM from the --fov guess failed ({failure})"
        _say(progress, f"{why}: self-calibrating with a focal sweep, then SfM again")
        sequence.focal_unknown = True         # selfcal.estimate_lens sweeps starting FOVs
    try:
        return self_calibrate(sequence, cfg, work, progress=progress, seed=seed)
    except CloudaugError as e:
        raise CloudaugError(f"{why}, and self-calibration failed: {e}") from None


def _sfm_with_remedies(sequence, cfg: PosesConfig, root: Path, seed: int, progress: bool, timings: dict):
    """Keyframes and SfM; when the model checks flag the chosen model, the remedies of
    `remedy_plans`, each in its own cache folder. Returns ((keys, flow, stopped, clock),
    refine, model, remedy name or None); raises when every attempt is flagged, unless poses.accept_flagged."""
    from cloudaug.poses import windows   # a long drive: overlapping windows joined by Sim(3)
    from cloudaug.poses.selfcal import has_calibration

    def sfm(c, where, kf, r):
        if windows.use_windows(c, len(kf[0])):
            return windows.run_windowed_sfm(sequence, c, where, kf[0], r, seed, progress, timings, kf[3])
        return _run_sfm(sequence, c, where, kf[0], r, seed, progress, timings, kf[3])

    refine = _refine_intrinsics(sequence, cfg)
    kf = _keyframes(sequence, cfg, timings, progress)
    guessed = refine and not (getattr(sequence, "intrinsics_known", False) or has_calibration(sequence))
    failure = None
    try:
        model = sfm(cfg, root, kf, refine)
    except CloudaugError as e:
        if not guessed:
            raise
        failure = str(e).split("; tried")[0]
    lens = lens_check(model.get("camera"), sequence.camera) if guessed and failure is None else None
    lens_report = {"lens_check": lens} if lens is not None else {}     # kept whichever model is taken
    if failure is not None or (lens is not None and lens["disagrees"]):
        # Checked first: a wrong lens also bends the two-view rotations the other checks use.
        lens_report["self_calibration"] = _recalibrate(sequence, cfg, root / "selfcal", lens, failure, progress,
                                                       seed)
        refine = False
        kf = _keyframes(sequence, cfg, timings, progress)
        model = sfm(cfg, root / "recalibrated", kf, refine)
    model.update(lens_report)
    if not model["checks"]["problems"] or getattr(cfg, "accept_flagged", False):
        return kf, refine, model, None
    tried = [("as configured", model)]
    for k, (name, c, r) in enumerate(remedy_plans(cfg, refine)):
        _say(progress, f"the model is flagged; remedy {k + 1}: {name}")
        kf = _keyframes(sequence, c, timings, progress)
        try:
            m = sfm(c, root / f"remedy-{k + 1}", kf, r)
        except CloudaugError as e:
            tried.append((name, str(e).split("; tried")[0]))
            continue
        tried.append((name, m))
        m.update(lens_report)
        if not m["checks"]["problems"]:
            m["attempts"] = [dict(a, plan=n) for n, mm in tried if not isinstance(mm, str) for a in mm["attempts"]]
            return kf, r, m, name
    raise _flagged_error(tried)


# ----------------------------------------------------------------------------- main

def poses_from_file(sequence, cfg: PosesConfig, work_dir, progress: bool, seed: int, path) -> PoseResult:
    """A KITTI or TUM pose file, taken as camera-to-world (the `file` pose source). Its stops
    are where the poses stand still (keyframes.stops_from_poses): no base frames, as with SfM."""
    from cloudaug.io.posefiles import read_poses
    from cloudaug.poses.keyframes import stops_from_poses
    path = Path(path)
    if not path.is_file():
        raise CloudaugError(f"{path}: pose file not found (poses.source is 'colmap' or a KITTI/TUM file)")
    T_all, stamps = read_poses(path)
    T = _select_rows(T_all, stamps, sequence, path)
    quality = {"source": str(path), "registered_ratio": 1.0, "num_models": 1, "mapper": "file",
               "interpolated_frames": 0}
    stopped = stops_from_poses(T, _times(sequence), min_s=STOP_MIN_S)
    if stopped.any():
        quality["stopped_frames"] = int(stopped.sum())
    return PoseResult(T_wc=T, quality=quality, keyframes=np.arange(len(T)), interpolated=np.zeros(len(T), bool),
                      stationary=stopped if stopped.any() else None)


def metric_scale(T: np.ndarray, points: np.ndarray, timestamps, cfg: PosesConfig, seed: int,
                 point_spans: np.ndarray | None = None) -> tuple[float, dict]:
    """The scale factor to metres by cfg.scale, whatever source gave the poses
    (point_spans: PoseResult's)."""
    if cfg.scale == "camera_height":
        if len(points) == 0:     # a pose file brings no sparse points to find the road plane in
            return 1.0, {"scale_method": "none",
                         "note": "poses taken as metric (scale=camera_height needs SfM points)"}
        return scale_from_camera_height(T, points, cfg.camera_height_m, seed=seed, point_spans=point_spans)
    if cfg.scale == "speed":
        return scale_from_speed(T, timestamps, cfg.speed_mps)
    if cfg.scale == "factor":
        return float(cfg.scale_factor), {"scale_method": "factor"}
    return 1.0, {"scale_method": "none"}


def estimate_poses(sequence, cfg: PosesConfig | None = None, work_dir: Path | str | None = None,
                   progress: bool = True, seed: int = 0) -> PoseResult:
    """Metric camera-to-world poses for every frame of `sequence` (see module docstring).

    cfg.source names a pose source (`cloudaug.registry.POSE_SOURCES`): 'colmap' runs SfM
    (cached in work_dir/poses/); any other value is a KITTI or TUM pose file. Whatever the
    source, the metric scale (cfg.scale) and the ground-truth metrics (gt/poses.txt beside
    the input) are done here, once. Raises CloudaugError with the figures when
    registration fails or fragments below cfg.min_registered_ratio.
    """
    from cloudaug.registry import POSE_SOURCES, split_source
    cfg = cfg or PosesConfig()
    if cfg.scale not in SCALE_METHODS:        # a PosesConfig made in code skips load_config's checks
        raise CloudaugError(f"poses.scale: unknown method {cfg.scale!r} (choose from {', '.join(SCALE_METHODS)})")
    kind, where = split_source(cfg.source, POSE_SOURCES, path_kind="file")
    work_dir = Path(work_dir) if work_dir is not None else Path(str(sequence.source) + ".work")
    res = POSE_SOURCES.get(kind)(sequence, cfg, work_dir, progress, seed, where)
    t = time.perf_counter()
    s, info = metric_scale(res.T_wc, res.points_world, sequence.timestamps, cfg, seed, res.point_spans)
    res.T_wc = scale_poses(res.T_wc, s)
    res.points_world = res.points_world * s
    res.quality.update(info)
    res.quality["scale_factor"] = float(s)
    if "windows" in res.quality:              # the joins' errors in metres
        from cloudaug.poses.windows import scale_report
        scale_report(res.quality["windows"], s)
    if "timings" in res.quality:
        res.quality["timings"]["scale_s"] = time.perf_counter() - t
        res.quality["timings"]["total_s"] = res.quality["timings"].get("total_s", 0.0) + res.quality["timings"]["scale_s"]
    gt = ground_truth_metrics(sequence, res.T_wc)
    if gt:
        res.quality.update({k: gt[k] for k in ("ate_m", "ate_pct_of_path", "rot_err_deg", "scale_error_pct")})
        res.quality["gt"] = gt
        _say(progress, f"vs ground truth: ATE {gt['ate_m']:.3f} m ({gt['ate_pct_of_path']:.3f} % of path), "
                       f"rotation {gt['rot_err_deg']:.3f} deg, scale error {gt['scale_error_pct']:+.2f} %")
    return res


def poses_from_colmap(sequence, cfg: PosesConfig, work_dir: Path, progress: bool, seed: int, _where=None) -> PoseResult:
    """pycolmap visual odometry over keyframes chosen by image motion (the `colmap` source);
    poses up to scale."""
    if cfg.mapper not in MAPPERS:
        raise CloudaugError(f"poses.mapper: unknown mapper {cfg.mapper!r} (incremental or global)")
    F = len(sequence.images)
    if F < 3:
        raise CloudaugError(f"camera pose estimation needs at least 3 frames, got {F}")
    root = work_dir / "poses"
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    (keys, flow, stopped, clock), refine, model, remedy = _sfm_with_remedies(sequence, cfg, root, seed, progress,
                                                                             timings)
    mapper, checks, attempts = model["mapper"], model["checks"], model["attempts"]

    t = time.perf_counter()
    poses = model["poses"]
    reg_frames = np.array(sorted(poses), dtype=np.int64)
    T_key = np.stack([poses[i] for i in reg_frames])
    missing_keys = sorted(set(int(k) for k in keys) - set(reg_frames.tolist()))
    ts = _times(sequence) if clock is None else clock     # the clock stands still during a stop
    uniq = np.r_[True, np.diff(ts[reg_frames]) > 0]        # one key per instant of that clock
    T = interpolate_poses(ts[reg_frames][uniq], T_key[uniq], ts, max_extrapolate=float(cfg.keyframe_max_gap))
    T[reg_frames] = T_key
    for i in np.flatnonzero(stopped):                      # a stop keeps the pose where it began
        T[i] = T[i - 1]
    interpolated = np.ones(F, bool)
    interpolated[reg_frames] = False
    gaps = np.diff(reg_frames)
    max_gap = int(max(gaps.max() if len(gaps) else 1, reg_frames[0] + 1, F - reg_frames[-1]))
    points = model["points"]
    timings["assemble_s"] = time.perf_counter() - t

    timings["total_s"] = time.perf_counter() - t0

    reproj = model["mean_reproj_error_px"]
    warnings = list(checks["problems"])
    if reproj > 1.0:
        warnings.append(f"mean reprojection error {reproj:.2f} px is high for fixed intrinsics")
    if missing_keys:
        warnings.append(f"{len(missing_keys)} keyframe(s) not registered, interpolated: {missing_keys[:10]}")
    quality = {
        "source": "colmap",
        "mapper": mapper,
        "registered_ratio": float(len(reg_frames) / len(keys)),
        "registered_frames": int(len(reg_frames)),
        "num_keyframes": int(len(keys)),
        "num_frames": int(F),
        "num_models": int(model["num_models"]),
        "mean_reproj_error_px": reproj,
        "mean_track_length": model["mean_track_length"],
        "num_points3D": model["num_points3D"],
        "interpolated_frames": int(interpolated.sum()),
        **({"stopped_frames": int(stopped.sum()), "moving_frames": int(F - stopped.sum())}
           if getattr(cfg, "keyframe_min_parallax_px", 0.0) > 0 or remedy else {}),
        "max_interpolation_gap": max_gap,
        "intrinsics": "refined" if refine else "fixed",
        "camera": model["camera"],
        **{k: model[k] for k in ("lens_check", "self_calibration") if k in model},
        "attempts": attempts,
        "remedy": remedy,
        "rotation_jumps": checks["rotation_jumps"],
        "translation_jumps": checks["translation_jumps"],
        "two_view_rot_median_deg": checks["two_view"]["median_deg"],
        "two_view_rot_bad_ratio": checks["two_view"]["bad_ratio"],
        "height_drift": checks.get("height_drift"),
        "warnings": warnings,
        "timings": timings,
    }
    if "windows" in model:
        quality["windows"] = model["windows"]
    for w in warnings:
        _say(progress, "warning: " + w)
    return PoseResult(T_wc=T, quality=quality, points_world=points, keyframes=keys, interpolated=interpolated,
                      stationary=stopped if stopped.any() else None, point_spans=model.get("point_spans"))


def _register() -> None:
    from cloudaug.registry import POSE_SOURCES
    POSE_SOURCES.register("colmap", poses_from_colmap)   # visual odometry on the video itself
    POSE_SOURCES.register("file", poses_from_file)       # any other poses.source: a pose file


_register()
