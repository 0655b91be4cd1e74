"""Self-calibration: focal length and lens distortion from the video itself, when no
calibration is known (`poses.self_calibrate`, issue 16).

    info = self_calibrate(sequence, cfg.poses, work_dir)   # undistorts `sequence` in place

1. keyframes by parallax over the whole drive (at most `MAX_KEYFRAMES`, evenly thinned, so
   a long drive's bends — which pin the focal length down; straight forward motion hardly
   does — are all in);
2. pycolmap SIFT features (none on the static hood, `cloudaug.io.hood`), one shared camera
   of model RADIAL (f, cx, cy, k1, k2) starting from the focal length of the frames'
   camera (`--fov` or the default guess) with zero distortion, sequential matching;
3. the incremental mapper (the global one as fallback) with the focal length and the
   distortion refined in every bundle adjustment (`ba_refine_focal_length`,
   `ba_refine_extra_params`; the principal point stays at the centre: it is poorly
   determined and a dash-cam's is within a few pixels of it);
4. the refined camera, read through COLMAP's cameras.txt (`io.calibration.read_colmap_cameras`),
   is the lens; the frames are undistorted into the balance-0 pinhole of
   `io.calibration.undistorter` (no black border), the stored K is that pinhole, the static
   mask is undistorted with them. Poses then run with these intrinsics held fixed.

Every estimate goes into the quality report (`quality.frames.self_calibration`): focal
length, k1, k2, the model's registration and reprojection error, and, when the true lens
lies beside the input (`gt/calibration.json`, what `cloudaug sim record --camera dashcam`
writes), `focal_err_pct` and `line_rms_px`: how straight 3D lines stay after undistorting
with the estimate (`line_rms_px`).
"""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np

from cloudaug import CloudaugError
from cloudaug.geometry import Camera
from cloudaug.io.calibration import Lens, read_calibration, read_colmap_cameras, undistorter

log = logging.getLogger(__name__)

MODEL = "RADIAL"
MAX_KEYFRAMES = 150
VERSION = 1
# with no focal guess at all (no --fov): starting guesses (horizontal FOV of the stored
# frames), each tried on SWEEP_KEYFRAMES keyframes; the best model's refined focal is the guess
SWEEP_FOV_DEG = (50.0, 70.0, 90.0, 110.0, 130.0)
SWEEP_KEYFRAMES = 40
SWEEP_AGREE = 0.02


# ---------------------------------------------------------------------------- metrics

def line_rms_px(true: Lens, est: Lens, n_lines: int = 40, n_points: int = 60, seed: int = 0) -> float:
    """RMS distance (pixels of the estimate's undistorted pinhole) of undistorted points of
    3D straight lines from their fitted lines.

    Straight 3D lines are straight in the ideal image; `n_lines` random ones are drawn
    through the true lens (the pixels a real frame shows, kept where they fall inside the
    frame), undistorted with the estimate and put into the estimate's pinhole camera; a
    perfect estimate leaves them exactly straight. 0 when both lenses agree."""
    if (true.width, true.height) != (est.width, est.height):
        est = est.scaled(true.width, true.height)
    cam, _ = undistorter(est)
    rng = np.random.default_rng(seed)
    # the ideal normalised coordinates the true frame covers (its outline, undistorted)
    outline = np.array([[0, 0], [true.width - 1, 0], [0, true.height - 1], [true.width - 1, true.height - 1],
                        [(true.width - 1) / 2, 0], [(true.width - 1) / 2, true.height - 1],
                        [0, (true.height - 1) / 2], [true.width - 1, (true.height - 1) / 2]], float)
    xy = true.pixels_to_normalized(outline)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    res: list = []
    for _ in range(n_lines * 4):
        if len(res) >= n_lines:
            break
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        t = np.linspace(0, 1, n_points)[:, None]
        ideal = a + t * (b - a)
        d = true.distort_normalized(ideal)
        uv = np.stack([true.fx * d[:, 0] + true.cx, true.fy * d[:, 1] + true.cy], axis=1)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] <= true.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= true.height - 1)
        if ok.sum() < 10:
            continue
        p = est.undistort_pixels(uv[ok], cam)
        p = p[np.all(np.isfinite(p), axis=1)]
        inside = (p[:, 0] >= 0) & (p[:, 0] <= cam.width - 1) & (p[:, 1] >= 0) & (p[:, 1] <= cam.height - 1)
        p = p[inside]
        if len(p) < 10 or np.ptp(p, axis=0).max() < 0.2 * min(cam.width, cam.height):
            continue
        c = p - p.mean(axis=0)
        _, _, vt = np.linalg.svd(c, full_matrices=False)
        res.append(c @ vt[1])                  # distances from the total-least-squares line
    if not res:
        return float("nan")
    r = np.concatenate(res)
    return float(np.sqrt(np.mean(r * r)))


def focal_error_pct(true: Lens, est: Lens) -> float:
    """(mean focal of the estimate / true - 1) x 100, at the true lens's frame size."""
    e = est.scaled(true.width, true.height)
    return float(100.0 * (0.5 * (e.fx + e.fy) / (0.5 * (true.fx + true.fy)) - 1.0))


def find_gt_lens(sequence) -> Path | None:
    src = Path(getattr(sequence, "source", ""))
    root = src if src.is_dir() else src.parent
    p = root / "gt" / "calibration.json"
    return p if p.is_file() else None


def compare_with_gt(sequence, est: Lens) -> dict:
    p = find_gt_lens(sequence)
    if p is None:
        return {}
    true = read_calibration(p)
    ts = true.scaled(est.width, est.height) if abs(true.width / true.height - est.width / est.height) < 0.01 else true
    out = {"gt_path": str(p), "gt_lens": ts.describe(), "focal_err_pct": focal_error_pct(true, est),
           "line_rms_px": line_rms_px(ts, est)}
    if true.model == "opencv" and len(true.dist) >= 2 and est.model == "opencv":
        out["k1_err"] = float(est.dist[0] - true.dist[0])
        out["k2_err"] = float(est.dist[1] - true.dist[1])
    return out


# ---------------------------------------------------------------------------- estimate

def has_calibration(sequence) -> bool:
    """The frames come with their intrinsics: an intrinsics.json beside them or a calibration file."""
    src = Path(getattr(sequence, "source", ""))
    root = src if src.is_dir() else src.parent
    lens = getattr(sequence, "lens", None)      # io.frames: a calibration file's lens; --fov has no source
    return (root / "intrinsics.json").is_file() or (lens is not None and lens.source is not None)


def estimate_lens(sequence, cfg, work: Path, progress: bool = True, seed: int = 0) -> tuple[Lens, dict]:
    """The lens of the frames (at their stored size) by pycolmap self-calibration (cached in
    `work` under a fingerprint of the keyframes, the guess and the mask)."""
    from cloudaug.poses.keyframes import select_keyframes
    from cloudaug.poses.pipeline import _fingerprint, _say

    images = sequence.images
    focal_unknown = bool(getattr(sequence, "focal_unknown", False))   # no --fov: sweep_focal finds a guess
    guess: Camera = sequence.camera
    static = getattr(sequence, "static_mask", None)
    keys, _ = select_keyframes(images, cfg.keyframe_min_flow_px, 3 * cfg.keyframe_max_gap,
                               min_parallax_px=max(float(cfg.keyframe_min_parallax_px), 1.0))
    if len(keys) > MAX_KEYFRAMES:
        keys = keys[np.unique(np.linspace(0, len(keys) - 1, MAX_KEYFRAMES).round().astype(int))]
    if len(keys) < 8:
        raise CloudaugError(f"{sequence.source}: self-calibration needs at least 8 keyframes with parallax, found "
                            f"{len(keys)} (does the camera move?); pass the intrinsics (intrinsics.json)")
    sample = np.stack([np.asarray(images[int(k)])[::8, ::8] for k in keys[:: max(1, len(keys) // 10)]])
    fp = _fingerprint("selfcal", VERSION, MODEL, [int(k) for k in keys], guess.K, guess.width, guess.height, sample,
                      *([np.packbits(static)] if static is not None else []), cfg.match_overlap, cfg.max_features,
                      *(["focal sweep", SWEEP_FOV_DEG, SWEEP_KEYFRAMES] if focal_unknown else []))
    out = work / "lens.json"
    if out.is_file():
        try:
            blob = json.loads(out.read_text())
            if blob.get("fingerprint") == fp:
                d = blob["lens"]
                return Lens(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], d["model"],
                            tuple(d["dist"])), blob["info"]
        except (OSError, ValueError, KeyError):
            pass
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    sweep = None
    if focal_unknown:
        guess, sweep = sweep_focal(images, keys, guess, static, cfg, work / "sweep", progress, seed)
    _say(progress, f"self-calibration: {MODEL} camera from f = {guess.fx:.1f} px over {len(keys)} keyframes")
    best, tried = _calibrate(images, keys, guess, static, cfg, work, seed, ("incremental", "global"))
    if best is None or best[0].num_reg_images() < max(8, 0.5 * len(keys)):
        raise CloudaugError(f"{sequence.source}: self-calibration failed: "
                            + "; ".join(f"{t['mapper']}: {t['registered']}/{len(keys)} keyframes" for t in tried)
                            + ". Try: intrinsics.json with the camera's calibration, or another --fov guess")
    rec, mapper = best
    lens = _lens_of(rec, work, guess)
    info = {"model": MODEL, "mapper": mapper, "attempts": tried, "num_keyframes": int(len(keys)),
            "registered": int(rec.num_reg_images()), "registered_ratio": float(rec.num_reg_images() / len(keys)),
            "mean_reproj_error_px": float(rec.compute_mean_reprojection_error()),
            "focal_guess_px": float(guess.fx), "focal_px": float(lens.fx), "k1": float(lens.dist[0]) if lens.dist else 0.0,
            "k2": float(lens.dist[1]) if len(lens.dist) > 1 else 0.0, "lens": lens.to_dict()}
    if sweep is not None:
        info["focal_sweep"] = sweep
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"fingerprint": fp, "lens": {**lens.to_dict(), "model": lens.model,
                                                            "dist": list(lens.dist)}, "info": info}, indent=1))
    tmp.replace(out)
    return lens, info


def _calibrate(images, keys, guess: Camera, static, cfg, work: Path, seed: int, mappers) -> tuple:
    """Features, sequential matches and a mapping with the intrinsics refined, from `guess`
    (a RADIAL camera): ((largest reconstruction, mapper) or None, what each mapper registered).
    Stops at the first mapper that registers 90 % of the keyframes."""
    from cloudaug.poses import colmap
    num_threads = int(getattr(cfg, "num_threads", -1))
    names = colmap.write_images(images, keys, work / "images")
    db = work / "database.db"
    mask = colmap.write_camera_mask(static, work / "camera_mask.png") if static is not None else None
    colmap.extract_features(db, work / "images", names, guess, True, cfg.max_features, num_threads, mask,
                            camera_model=MODEL)
    colmap.match_sequential(db, cfg.match_overlap, False, num_threads, seed)
    best, tried = None, []
    for mapper in mappers:
        try:
            recs = colmap.run_mapper(mapper, db, work / "images", work / f"sparse_{mapper}", True, seed, num_threads)
        except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError/ValueError
            log.warning("self-calibration: %s mapper raised %s", mapper, e)
            recs = []
        n = recs[0].num_reg_images() if recs else 0
        tried.append({"mapper": mapper, "registered": int(n)})
        if recs and (best is None or n > best[0].num_reg_images()):
            best = (recs[0], mapper)
        if n >= 0.9 * len(keys):
            break
    return best, tried


def _lens_of(rec, work: Path, guess: Camera) -> Lens:
    """The reconstruction's camera as a Lens at the guess's frame size."""
    txt = work / "model_txt"
    txt.mkdir(exist_ok=True)
    rec.write_text(str(txt))
    lens = read_colmap_cameras(txt / "cameras.txt")
    lens = Lens(lens.width, lens.height, lens.fx, lens.fy, lens.cx, lens.cy, lens.model, lens.dist)
    if (lens.width, lens.height) != (guess.width, guess.height):
        lens = lens.scaled(guess.width, guess.height)
    return lens


def sweep_focal(images, keys, guess: Camera, static, cfg, work: Path, progress: bool, seed: int) -> tuple[Camera, list]:
    """A starting focal when nothing is known of it: self-calibration (incremental mapper)
    from each horizontal FOV of SWEEP_FOV_DEG in turn on SWEEP_KEYFRAMES evenly spread
    keyframes, until two starts converge to the same focal. Bundle adjustment need not
    converge from a guess far from the truth; the attempt that registers the most
    keyframes, then with the lowest reprojection error, gives its refined focal as the
    guess of the full self-calibration."""
    from cloudaug.poses.pipeline import _say
    sub = keys[np.unique(np.linspace(0, len(keys) - 1, min(SWEEP_KEYFRAMES, len(keys))).round().astype(int))]
    tried, best = [], None
    for fov in SWEEP_FOV_DEG:
        start = Camera.from_fov(guess.width, guess.height, fov)
        res, _ = _calibrate(images, sub, start, static, cfg, work / f"fov{fov:g}", seed, ("incremental",))
        row: dict = {"fov_deg": fov, "focal_start_px": float(start.fx), "registered": 0}
        if res is not None:
            rec = res[0]
            lens = _lens_of(rec, work / f"fov{fov:g}", start)
            row.update(registered=int(rec.num_reg_images()), focal_px=float(lens.fx),
                       mean_reproj_error_px=float(rec.compute_mean_reprojection_error()))
            score = (row["registered"], -row["mean_reproj_error_px"])
            if best is None or score > best[0]:
                best = (score, lens)
        tried.append(row)
        _say(progress, f"focal sweep: from {fov:g} deg (f = {start.fx:.0f} px): {row['registered']}/{len(sub)} "
             f"keyframes" + (f", f = {row['focal_px']:.0f} px, {row['mean_reproj_error_px']:.2f} px error"
                             if "focal_px" in row else ""))
        # two starts that register 90 % and converge to one focal (within SWEEP_AGREE) settle it
        good = [r["focal_px"] for r in tried if r["registered"] >= 0.9 * len(sub)]
        if any(abs(a / b - 1) < SWEEP_AGREE for i, a in enumerate(good) for b in good[:i]):
            break
    if best is None or best[0][0] < max(8, 0.5 * len(sub)):
        raise CloudaugError("self-calibration with no focal guess: no starting FOV of "
                            f"{', '.join(f'{f:g}' for f in SWEEP_FOV_DEG)} deg gave a model; pass --fov DEGREES "
                            "(a rough guess will do) or the intrinsics (intrinsics.json)")
    lens = best[1]
    f = 0.5 * (lens.fx + lens.fy)
    return Camera(np.array([[f, 0, guess.cx], [0, f, guess.cy], [0, 0, 1]]), guess.width, guess.height), tried


def apply_lens(sequence, lens: Lens) -> Camera:
    """Undistort `sequence` in place into the lens's balance-0 pinhole: frames (decoded on
    demand), camera, static mask; `sequence.undistort` keeps the map (for ground truth in
    the distorted view)."""
    from cloudaug.io.lazy import LazyStack
    cam, und = undistorter(lens)
    src = sequence.images
    sequence.images = LazyStack(len(src), lambda i: und(np.asarray(src[i])), (cam.height, cam.width, 3), np.uint8,
                                cache=8)
    sequence.camera = cam
    sequence.undistort = und
    sequence.intrinsics_known = True            # poses hold this pinhole fixed
    static = getattr(sequence, "static_mask", None)
    if static is not None:
        sequence.static_mask = und.mask(static) | ~und.valid
    return cam


def self_calibrate(sequence, cfg, work: Path, progress: bool = True, seed: int = 0) -> dict:
    """Estimate the lens (unless the intrinsics are known), undistort the sequence, report."""
    if has_calibration(sequence):
        return {"skipped": "the intrinsics are known (intrinsics.json or a calibration file)"}
    lens, info = estimate_lens(sequence, cfg, Path(work), progress, seed)
    cam = apply_lens(sequence, lens)
    info = dict(info, pinhole=cam.to_dict())
    info.update(compare_with_gt(sequence, lens))
    if progress:
        extra = (f"; vs truth: focal {info['focal_err_pct']:+.2f} %, lines {info['line_rms_px']:.2f} px RMS"
                 if "focal_err_pct" in info else "")
        print(f"[selfcal] f = {lens.fx:.1f} px, k1 = {info['k1']:+.4f}, k2 = {info['k2']:+.4f}{extra}", flush=True)
    return info
