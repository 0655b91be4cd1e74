"""`cloudaug generate`: drives -> one dataset, as data flowing one way:

    decode -> poses -> depth -> edge clouds -> trajectories -> labels -> shards

Each stage is a plain function over numpy arrays. Per drive, `prepare_drive` runs the
stages that cost minutes (SfM, depth training; cached in the work folder, `DATASET.work/`
unless named, so a re-run resumes); `synthesize_batch` turns batches of base frames into
part files; `stream_parts` appends them to the streaming writer, which moves the dataset
into place only when complete. Both run on an executor (`cloudaug.executor`: local or Ray).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from cloudaug import CloudaugError
from cloudaug.augment import Drive, lateral_motions, synthesize_frame
from cloudaug.clouds import frame_cloud
from cloudaug.config import Config
from cloudaug.fill_in import FILL_IN
from cloudaug.io.frames import FocalUnknownError, Sequence
from cloudaug.io.lazy import CloudStore, LazyStack
from cloudaug.io.layouts import load_drive
from cloudaug.labels import delta_x_for_offsets, lookahead_targets, steering_from_dx


def input_fingerprint(path: Path, calibration: str | None = None) -> str:
    """sha256 over the input's files (frames or video, calibration, timestamps, poses), as
    its input layout lists them; `calibration` is the frames.calibration setting."""
    from cloudaug.io.layouts import calibration_files, layout_of
    path = Path(path)
    layout = layout_of(path)
    files = layout.files(path) if layout is not None else [path]
    if calibration:        # the named file, which the layout (looking by name) may not list
        files += calibration_files(path if path.is_dir() else path.parent, calibration, listed=files)
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


# A drive whose frames give (almost) no points is broken input, not a dataset: wrong depth
# units, a max_depth that cuts everything, frames without edges. Above this share of such
# frames generate stops and says why, instead of writing clouds of zeros.
MAX_UNUSABLE_FRAME_FRACTION = 0.1


def edge_clouds(seq: Sequence, depth, cfg: Config, store_path: Path, progress: bool = True,
                T_wc: np.ndarray | None = None) -> tuple[CloudStore, list[int], float | None]:
    """Per-frame edge clouds (camera frame, within max_depth, none from the static region,
    none from moving objects with clouds.drop_moving: needs the poses T_wc; judged from the
    frames before, and after with clouds.moving_frames "past_and_future"), written frame by
    frame to a CloudStore in the work folder, so a long drive's clouds never sit in memory
    whole. Also returns the share of valid depth pixels dropped as moving (None when off)."""
    from cloudaug.moving import drive_masks
    store = CloudStore(store_path)
    sizes = []
    hood = getattr(seq, "static_mask", None)       # the car's hood (frames.mask): never in a cloud
    moving = None
    if cfg.clouds.drop_moving:
        if T_wc is None:
            raise ValueError("clouds.drop_moving needs the drive's poses")
        moving = drive_masks(depth, T_wc, seq.camera, cfg.clouds.moving_frames == "past_and_future", progress)
    n_moving = n_valid = 0
    try:
        for i in tqdm(range(len(seq)), desc="clouds", unit="frame", disable=not progress):
            d, static = depth[i], hood
            if moving is not None:
                m = next(moving)
                n_moving += int(m.sum())
                n_valid += int((d > 0).sum())
                static = m if hood is None else (m | hood)
            c = frame_cloud(d, seq.images[i], seq.camera, cfg.clouds, static)
            store.append(c)
            sizes.append(len(c))
    except BaseException:
        store.close().remove()
        raise
    return store.close(), sizes, (n_moving / max(n_valid, 1) if moving is not None else None)


def check_frame_clouds(sizes: list[int], depth, cfg: Config, what: str) -> dict:
    """Count frames whose cloud is (nearly) empty, by cause; raise when too many are."""
    min_points = max(1, cfg.clouds.num_points // 100)
    causes = {"no_valid_depth": 0, "no_depth_within_max_depth": 0, "no_points_on_edges": 0}
    for i, n in enumerate(sizes):
        if n >= min_points:
            continue
        d = depth[i]
        valid = d > 0
        if not valid.any():
            causes["no_valid_depth"] += 1
        elif not (valid & (d <= cfg.clouds.max_depth)).any():
            causes["no_depth_within_max_depth"] += 1
        else:
            causes["no_points_on_edges"] += 1
    bad = sum(causes.values())
    if bad > MAX_UNUSABLE_FRAME_FRACTION * len(sizes):
        why = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in causes.items() if n)
        raise CloudaugError(f"{what}: {bad} of {len(sizes)} frames give fewer than {min_points} cloud points "
                            f"({why}); check the depth maps' units (metres), clouds.max_depth "
                            f"({cfg.clouds.max_depth} m) and the edge filter settings")
    return {"frames_under_min_points": bad, "min_points": min_points, **causes}


def _depth_stage(seq: Sequence, T_wc: np.ndarray, points_world, cfg: Config, work: Path, progress: bool):
    from cloudaug.depth import depth_metrics, estimate_depth
    res = estimate_depth(seq, T_wc, cfg.depth, work / "depth", points_world=points_world, progress=progress)
    static = getattr(seq, "static_mask", None)     # the car's hood: no cloud point (edge_clouds), no metric
    quality = dict(res.quality)
    if res.model_path is not None:
        quality["model_path"] = str(res.model_path)   # the network closed-loop inference uses
    gt_dir = Path(seq.source if seq.source.is_dir() else seq.source.parent) / "gt" / "depth"
    is_gt = cfg.depth.source != "selfsup" and Path(cfg.depth.source).resolve() == gt_dir.resolve()
    if gt_dir.is_dir() and not is_gt:
        from cloudaug.io.depthfiles import read_depth_folder
        size = (int(res.depth.shape[1]), int(res.depth.shape[2]))
        gt: np.ndarray | LazyStack = read_depth_folder(gt_dir, len(seq), size, seq.frame_indices)
        gt = _gt_depth_for(seq, gt)
        if static is not None:
            gt = np.array(gt)
            gt[:, static] = 0.0
        quality["vs_gt"] = depth_metrics(res.depth, gt, max_depth=cfg.clouds.max_depth)
        quality["vs_gt_80m"] = depth_metrics(res.depth, gt, max_depth=80.0)
        quality.update({k: v for k, v in quality["vs_gt"].items() if isinstance(v, (int, float))})
    return res.depth, quality


def _gt_depth_for(seq: Sequence, gt: np.ndarray | LazyStack) -> np.ndarray | LazyStack:
    """Ground-truth depth in the frames' camera. A dash-cam recording's gt/depth is in the
    undistorted pinhole of gt/pinhole.json: resampled (nearest) into the frames' pinhole
    through the rays (K_gt K^-1), so an estimated lens is judged with its errors."""
    root = Path(seq.source if seq.source.is_dir() else seq.source.parent)
    pj = root / "gt" / "pinhole.json"
    if not pj.is_file() or getattr(seq, "undistort", None) is None:
        return gt
    import cv2

    from cloudaug.io.frames import read_intrinsics
    H, W = seq.camera.height, seq.camera.width
    M = read_intrinsics(pj).scaled(W, H).K @ np.linalg.inv(seq.camera.K)
    return np.stack([cv2.warpPerspective(np.asarray(d, np.float32), M, (W, H),
                                         flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) for d in gt])


def _frames_stage(seq: Sequence, cfg: Config, work: Path, progress: bool) -> dict:
    """Before poses: the static region (frames.mask) and self-calibration (poses.self_calibrate),
    which replaces the frames by undistorted ones and the camera by their pinhole."""
    from cloudaug.io.hood import static_mask
    quality = {}
    lens = seq.lens_report()                    # a calibration file's lens (io/frames.py), undistorted on load
    if lens:
        quality["lens"] = lens
    seq.static_mask, q_mask = static_mask(seq, cfg.frames.mask)
    if q_mask:
        quality["static_mask"] = q_mask
    if getattr(cfg.poses, "self_calibrate", False) and cfg.poses.source == "colmap":
        from cloudaug.poses.selfcal import self_calibrate
        quality["self_calibration"] = self_calibrate(seq, cfg.poses, work / "selfcal", progress=progress,
                                                     seed=cfg.seed)
    return quality


def _poses_stage(seq: Sequence, cfg: Config, work: Path, progress: bool):
    from cloudaug.poses import estimate_poses
    res = estimate_poses(seq, cfg.poses, work / "poses", progress=progress, seed=cfg.seed)
    quality = dict(res.quality)
    quality.update(res.quality.get("gt") or {})      # the ground-truth figures, flat, as before
    return res.T_wc, res.points_world, quality, res.stationary


# ------------------------------------------------------------------ many drives, one dataset

@dataclass
class PreparedDrive:
    """One drive after the expensive stages: what synthesis and the writer need."""

    index: int
    name: str
    path: str
    fingerprint: str
    content_key: str                       # digest of poses and clouds: keys the cached parts
    camera_K: np.ndarray
    image_size: tuple[int, int]            # (height, width)
    T_wc: np.ndarray
    timestamps: np.ndarray
    clouds: CloudStore                     # per-frame clouds, in a file of the work folder
    depth: np.ndarray | None               # kept only for fill-in modes that need dense depth
    quality: dict
    bases: np.ndarray                      # base frames with a look-ahead target
    targets_w: np.ndarray                  # (F, 3) target positions
    frames_dropped: dict


@dataclass
class Failure:
    """A drive that could not be built, and why (one line)."""

    name: str
    path: str
    message: str


def is_drive(path: Path) -> bool:
    """Some input layout reads `path` (a video file, a folder of frames, ...)."""
    from cloudaug.io.layouts import layout_of
    return layout_of(path) is not None


def expand_inputs(inputs: list[str | Path]) -> list[Path]:
    """Drives named by the inputs: each a drive itself, or a folder of drives."""
    from cloudaug.io.frames import natural_key
    out: list[Path] = []
    for p in map(Path, inputs):
        if not p.exists():
            raise CloudaugError(f"{p}: input not found")
        if p.is_dir() and not is_drive(p):
            kids = sorted((c for c in p.iterdir() if is_drive(c)), key=lambda c: natural_key(c.name))
            out.extend(kids if kids else [p])          # an empty folder: let the reader say so
        else:
            out.append(p)
    return out


def sequence_names(paths: list[Path]) -> list[str]:
    """Unique names: the file or folder name, with -2, -3... for repeats."""
    names: list[str] = []
    seen: dict[str, int] = {}
    for p in paths:
        base = p.stem if p.is_file() else p.name
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return names


def resolve_sources(cfg: Config, drive: Path) -> Config:
    """A relative pose-file or depth-folder source names a path inside each drive when it
    exists there (e.g. `--poses gt/poses.txt` for a folder of recorded drives)."""
    root = drive if drive.is_dir() else drive.parent
    poses, depth = cfg.poses.source, cfg.depth.source
    if poses != "colmap" and not Path(poses).is_absolute() and (root / poses).exists():
        poses = str(root / poses)
    if depth != "selfsup" and not Path(depth).is_absolute() and (root / depth).exists():
        depth = str(root / depth)
    if (poses, depth) == (cfg.poses.source, cfg.depth.source):
        return cfg
    return dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, source=poses),
                               depth=dataclasses.replace(cfg.depth, source=depth))


# the provisional horizontal FOV of frames nothing is known about; self-calibration's focal
# sweep replaces it (cloudaug/poses/selfcal.py)
PROVISIONAL_FOV_DEG = 90.0


def _load_frames(path: Path, cfg: Config) -> Sequence:
    """The drive's frames; with no calibration file and no --fov, self-calibration (when on)
    starts from a focal sweep instead of a guess."""
    try:
        return load_drive(path, cfg.frames)
    except FocalUnknownError:
        if not (cfg.poses.self_calibrate and cfg.poses.source == "colmap"):
            raise
    seq = load_drive(path, dataclasses.replace(cfg.frames, fov_deg=PROVISIONAL_FOV_DEG))
    seq.focal_unknown = True
    return seq


def prepare_drive(item: tuple[int, str, str, str, bool], cfg: Config) -> PreparedDrive | Failure:
    """Decode, poses, depth and edge clouds of one drive (a task of its own)."""
    index, name, path, work_dir, progress = item
    cfg = resolve_sources(cfg, Path(path))
    try:
        seq = _load_frames(Path(path), cfg)
        seq.name = name
        fingerprint = input_fingerprint(Path(path), cfg.frames.calibration)
        work = Path(work_dir)
        work.mkdir(parents=True, exist_ok=True)
        q_frames = _frames_stage(seq, cfg, work, progress)
        T_wc, points_world, q_poses, stopped = _poses_stage(seq, cfg, work, progress)
        if "self_calibration" in q_poses:      # the poses' lens check undistorted the frames
            q_frames["self_calibration"] = q_poses.pop("self_calibration")
        depth, q_depth = _depth_stage(seq, T_wc, points_world, cfg, work, progress)
        clouds, sizes, moving_share = edge_clouds(seq, depth, cfg, work / f"clouds-{os.getpid()}-{index:03d}.f32",
                                                  progress, T_wc)
        try:
            q_clouds = check_frame_clouds(sizes, depth, cfg, path)
            if moving_share is not None:
                q_clouds["moving_pixel_share"] = round(moving_share, 5)
        except CloudaugError:
            clouds.remove()
            raise
    except CloudaugError as e:
        return Failure(name, path, str(e))
    targets = lookahead_targets(T_wc, cfg.labels.lookahead_m)
    dropped = {"no_lookahead_target": int((~targets.valid).sum())}
    bases = targets.valid.copy()
    if stopped is not None:     # frames of a stop repeat its first frame's sample: not base frames
        dropped["stopped"] = int((bases & stopped).sum())
        bases &= ~stopped
    # what the synthesis parts are made of, so cached parts are reused only for the same
    h = hashlib.sha256(np.ascontiguousarray(T_wc).tobytes())
    with open(clouds.path, "rb") as fh:           # the clouds' bytes, frame after frame
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return PreparedDrive(
        index=index, name=name, path=path, fingerprint=fingerprint, content_key=h.hexdigest(),
        camera_K=seq.camera.K,
        image_size=(seq.camera.height, seq.camera.width), T_wc=T_wc, timestamps=seq.timestamps,
        clouds=clouds, depth=depth if FILL_IN.get(cfg.trajectories.fill_in).needs_dense_depth else None,
        quality={**({"frames": q_frames} if q_frames else {}), "poses": q_poses, "depth": q_depth, "clouds": q_clouds},
        bases=np.flatnonzero(bases),
        targets_w=targets.position_w, frames_dropped=dropped)


def _lateral_offsets(cfg: Config) -> list[float]:
    tc = cfg.trajectories
    return ([0.0] if tc.include_reference else []) + [s for s in tc.offset_list()
                                                     if not (tc.include_reference and s == 0.0)]


def _extra_yaws(cfg: Config) -> list[float]:
    """The non-zero yaw perturbations (rad); each adds a copy of every lateral offset."""
    return [float(np.radians(y)) for y in (cfg.trajectories.yaw_deg or []) if y != 0]


def synthesis_offsets(cfg: Config) -> list[float]:
    """The lateral offset of each sample of a base frame, in order (one per motion)."""
    return _lateral_offsets(cfg) * (1 + len(_extra_yaws(cfg)))


def synthesis_yaws(cfg: Config) -> list[float] | None:
    """The yaw (rad) of each sample of a base frame, aligned with synthesis_offsets; None
    without yaw perturbations (the dataset then has no samples/yaw)."""
    extra = _extra_yaws(cfg)
    n = len(_lateral_offsets(cfg))
    return [0.0] * n + [y for y in extra for _ in range(n)] if extra else None


def synthesis_motions(cfg: Config) -> np.ndarray:
    """(K, 4, 4) relative motions T_BC = T_x(s) @ R_y(yaw) of the samples of a base frame."""
    yaws = synthesis_yaws(cfg)
    motions = lateral_motions(synthesis_offsets(cfg))
    if yaws is not None:
        from cloudaug.geometry import rot_y
        for k, y in enumerate(yaws):
            if y:
                motions[k, :3, :3] = rot_y(y)
    return motions


PART_FIELDS = ("points", "n_valid", "dx", "frame")


def synthesize_batch(item: tuple[int, int, int, str], shared: tuple) -> str:
    """Synthesize base frames bases[lo:hi] of one drive into its own part file (a task);
    `shared` is (the PreparedDrive, cfg)."""
    _, lo, hi, part_path = item
    d, cfg = shared
    part = Path(part_path)
    if part.exists():                                      # resumed: made by an earlier run
        return part_path
    from cloudaug.geometry import Camera
    cam = Camera(d.camera_K, d.image_size[1], d.image_size[0])
    offsets = synthesis_offsets(cfg)
    motions = synthesis_motions(cfg)
    drive = Drive(d.clouds, d.T_wc, cam, d.depth)
    bases = d.bases[lo:hi]
    k = len(offsets)
    points = np.empty((len(bases) * k, cfg.clouds.num_points, 3), np.float32)
    n_valid = np.empty(len(bases) * k, np.int32)
    dx = np.empty(len(bases) * k, np.float32)
    for j, b in enumerate(bases):
        out = synthesize_frame(drive, int(b), motions, cfg.clouds, cfg.trajectories, seed=cfg.seed)
        points[j * k:(j + 1) * k] = np.stack([p for p, _ in out])
        n_valid[j * k:(j + 1) * k] = [n for _, n in out]
        dx[j * k:(j + 1) * k] = delta_x_for_offsets(d.T_wc[b], motions, d.targets_w[b])
    tmp = part.with_name(part.name + f".tmp-{os.getpid()}.npz")
    np.savez(tmp, points=points, n_valid=n_valid, dx=dx, frame=np.repeat(bases.astype(np.int32), k))
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)                                       # on disk before it counts as done
    finally:
        os.close(fd)
    os.replace(tmp, part)                                  # a part appears whole or not at all
    return part_path


def read_part(path: str | Path, rows: int, num_points: int) -> dict | None:
    """A part file's arrays when it is whole (zip CRCs, fields, shapes), else None."""
    try:
        with np.load(path, allow_pickle=False) as z:
            part = {f: z[f] for f in PART_FIELDS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    shapes = {"points": (rows, num_points, 3), "n_valid": (rows,), "dx": (rows,), "frame": (rows,)}
    if any(part[f].shape != shapes[f] for f in PART_FIELDS):
        return None
    return part


def _synthesis_report(samples_n_valid: np.ndarray, offset: np.ndarray, offsets: list[float], n_points: int,
                      base_frames: int, dropped: dict, cfg: Config) -> dict:
    per_offset = {}
    for s in offsets:
        nv = samples_n_valid[offset == np.float32(s)]
        if len(nv):
            per_offset[f"{s:+.3f}"] = {"mean": float(nv.mean()), "min": int(nv.min()),
                                       "p05": float(np.percentile(nv, 5)), "empty": int((nv == 0).sum())}
    return {"samples": int((samples_n_valid > 0).sum()), "samples_dropped_empty": int((samples_n_valid == 0).sum()),
            "base_frames": int(base_frames),
            "offsets": [float(s) for s in offsets], "frames_dropped": dropped,
            "fill_in": cfg.trajectories.fill_in, "alpha": cfg.labels.resolved_alpha(),
            **({"yaw_deg": list(cfg.trajectories.yaw_deg)} if cfg.trajectories.yaw_deg else {}),
            "n_valid_per_offset": per_offset, "under_filled_samples": int((samples_n_valid < n_points).sum())}


def _quality(drives: list[PreparedDrive], reports: list[dict]) -> dict:
    """One drive: its stage reports. Several: each drive's under per_sequence, plus totals."""
    if len(drives) == 1:
        return {**drives[0].quality, "synthesis": reports[0]}
    per = {d.name: {**d.quality, "synthesis": r} for d, r in zip(drives, reports)}
    regs = [d.quality["poses"].get("registered_ratio") for d in drives]
    return {
        "poses": {"min_registered_ratio": min((r for r in regs if r is not None), default=None)},
        "synthesis": {"samples": sum(r["samples"] for r in reports),
                      "base_frames": sum(r["base_frames"] for r in reports)},
        "per_sequence": per,
    }


def protected_paths(paths: list[Path], cfg: Config, work: Path) -> dict[str, Path]:
    """The run's own inputs, which an output must never be, hold or replace."""
    out: dict[str, Path] = {"work folder": work}
    for p in paths:
        c = resolve_sources(cfg, p)
        out[f"input drive {p.name!r}"] = p
        if c.poses.source != "colmap":
            out[f"pose file of {p.name!r}"] = Path(c.poses.source)
        if c.depth.source != "selfsup":
            out[f"depth folder of {p.name!r}"] = Path(c.depth.source)
    return out


def _prune_empty_dirs(root: Path) -> None:
    """Remove `root` and its sub-folders bottom-up where they are empty (a failed run's)."""
    if not root.is_dir():
        return
    for dp, _, _ in sorted(os.walk(root), key=lambda t: -len(t[0])):
        try:
            os.rmdir(dp)
        except OSError:
            pass                                       # not empty: keep (a resumable cache)


def _remove_stray_temporaries(parts_dir: Path) -> None:
    """Part files a killed run was writing (the work-folder lock says none is running now)."""
    for p in parts_dir.glob("*.tmp-*.npz"):
        p.unlink(missing_ok=True)


def generate(inputs, out: str | Path, cfg: Config, work: str | Path | None = None,
             overwrite: bool = False, progress: bool = True, executor: str = "local",
             ray_address: str | None = None, workers: int | None = None, skip_failed: bool = False,
             batch_frames: int = 32) -> Path:
    """Build one dataset from one or more drives (a drive, several, or a folder of drives).

    The stages that cost minutes run as one task per drive, synthesis as batches of
    `batch_frames` base frames, each batch writing its own part file in the work folder;
    one merge step then writes the dataset atomically. `executor` local and ray give
    identical datasets. The output and the work folder are locked for the run; the output
    may replace only a cloudaug dataset and never one of the run's inputs.
    """
    from cloudaug.shards.target import TargetLock, check_target

    out = Path(out)
    paths = expand_inputs([inputs] if isinstance(inputs, (str, Path)) else list(inputs))
    if not paths:
        raise CloudaugError("no input drives given")
    work = Path(work) if work else out.with_name(out.name + ".work")
    protected = protected_paths(paths, cfg, work)
    check_target(out, overwrite, protected)
    real_work = Path(os.path.realpath(work))
    for what, p in protected.items():      # the work folder's caches are replaced wholesale
        real = Path(os.path.realpath(p))
        if what != "work folder" and (real == real_work or real_work in real.parents):
            raise CloudaugError(f"{work}: the work folder {'is' if real == real_work else 'holds'} the {what} {p}; "
                                "pass --work elsewhere")
    created_work = not work.exists()
    with TargetLock(out):
        check_target(out, overwrite, protected)        # again: another run may have finished meanwhile
        try:
            work.mkdir(parents=True, exist_ok=True)
            with TargetLock(work, inside=True, what="work folder"):
                return _generate(paths, out, cfg, work, overwrite, progress, executor, ray_address, workers,
                                 skip_failed, batch_frames)
        finally:
            if created_work and not out.exists():
                _prune_empty_dirs(work)


def _generate(paths, out: Path, cfg: Config, work: Path, overwrite, progress, executor, ray_address, workers,
              skip_failed, batch_frames) -> Path:
    from cloudaug.executor import make_executor
    from cloudaug.shards import DatasetWriter

    names = sequence_names(paths)
    single = len(paths) == 1
    t0 = time.perf_counter()
    # per-stage progress bars only for one drive: several would interleave
    items = [(q, names[q], str(p), str(work if single else work / f"{q:03d}-{names[q]}"), progress and single)
             for q, p in enumerate(paths)]
    ex = make_executor(executor, ray_address, workers, progress)
    prepared: list = []
    try:
        try:
            parts_dir = work / "parts"
            parts_dir.mkdir(exist_ok=True)
            _remove_stray_temporaries(parts_dir)
            key = cfg.hash()[:12]

            def drive_batches(q: int, d) -> list[tuple]:      # a drive's synthesis tasks, once it is prepared
                if isinstance(d, Failure):
                    return []
                n = len(d.bases)
                spans = [(lo, min(lo + batch_frames, n)) for lo in range(0, n, batch_frames)]
                return [(q, lo, hi, str(parts_dir / f"{d.content_key[:16]}-{key}-{lo:06d}-{hi:06d}.npz"))
                        for lo, hi in spans]

            prepared, parts = ex.map_then(prepare_drive, items, cfg, synthesize_batch, drive_batches,
                                          desc="drives", then_desc="trajectories")
            failed = [r for r in prepared if isinstance(r, Failure)]
            drives = [r for r in prepared if not isinstance(r, Failure)]
            if failed and not skip_failed:
                f = failed[0]
                more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
                raise CloudaugError(f"{f.message}{more}" if single else
                                    f"drive {f.name!r} failed: {f.message}{more}; pass --skip-failed to build from the rest")
            if not drives:
                raise CloudaugError("every drive failed: " + "; ".join(f"{f.name}: {f.message}" for f in failed))
            # batches numbered by the drives that were prepared (stream_parts' drive index)
            ok = [q for q, d in enumerate(prepared) if not isinstance(d, Failure)]
            batches = [(n, *b[1:]) for n, q in enumerate(ok) for b in drive_batches(q, prepared[q])]
            part_files = [f for q in ok for f in parts[q]]
        finally:
            ex.close()
        with DatasetWriter(out, cfg.output.format, num_points=cfg.clouds.num_points, overwrite=overwrite,
                           samples_per_shard=cfg.output.samples_per_shard, compression=cfg.output.compression) as w:
            arrays, attrs = stream_parts(w, drives, part_files, batches, cfg, failed)
            if w.num_samples == 0:
                raise CloudaugError(f"{paths[0] if single else 'inputs'}: no samples: every drive is shorter than the "
                                    f"look-ahead distance {cfg.labels.lookahead_m} m, or every synthetic cloud is empty")
            path = w.finish(arrays, attrs)
    finally:
        for d in prepared:                 # the clouds' files are rebuilt by any later run
            if isinstance(d, PreparedDrive):
                d.clouds.remove()
    (work / "last_run.json").write_text(json.dumps({"total_s": round(time.perf_counter() - t0, 3),
                                                     "executor": executor, "dataset": str(path)}, indent=2))
    return path


def _load_part(batch: tuple, path: str, drives: list[PreparedDrive], cfg: Config) -> dict:
    """A part's arrays; a damaged or torn cached part (a crash, a full disk) is rebuilt."""
    q, lo, hi, _ = batch
    rows = (hi - lo) * len(synthesis_offsets(cfg))
    part = read_part(path, rows, cfg.clouds.num_points)
    if part is None:
        Path(path).unlink(missing_ok=True)
        synthesize_batch(batch, (drives[q], cfg))
        part = read_part(path, rows, cfg.clouds.num_points)
        if part is None:
            raise CloudaugError(f"{path}: cannot write a readable part file in the work folder")
    return part


def stream_parts(writer, drives: list[PreparedDrive], part_files: list[str], batches: list[tuple], cfg: Config,
                 failed: list[Failure] | None = None) -> tuple[dict, dict]:
    """Append the part files (in drive, then frame order) to `writer`, one part in memory
    at a time; return the arrays and attributes `writer.finish` takes. Samples whose cloud
    is empty (n_valid = 0: nothing of the scene in the synthetic view) are left out and
    counted; they would teach a label from a cloud of zeros."""
    from cloudaug.shards import make_sequence_splits

    offsets = np.asarray(synthesis_offsets(cfg), np.float32)
    yaws = synthesis_yaws(cfg)
    alpha = cfg.labels.resolved_alpha()
    frame_start = np.cumsum([0] + [len(d.T_wc) for d in drives])
    per_drive: list[list] = [[] for _ in drives]
    sequence = []
    for batch, f in zip(batches, part_files):
        q = batch[0]
        z = _load_part(batch, f, drives, cfg)
        per_drive[q].append(z["n_valid"])
        keep = z["n_valid"] > 0
        dx = z["dx"][keep]
        writer.append(z["points"][keep], n_valid=z["n_valid"][keep], dx=dx,
                      steer=steering_from_dx(dx, alpha).astype(np.float32),
                      offset=np.tile(offsets, len(z["dx"]) // max(len(offsets), 1))[keep],
                      **({} if yaws is None else
                         {"yaw": np.tile(np.asarray(yaws, np.float32), len(z["dx"]) // len(yaws))[keep]}),
                      frame=z["frame"][keep] + frame_start[q], sequence=np.full(int(keep.sum()), q, np.int32))
        sequence.append(np.full(int(keep.sum()), q, np.int32))
    reports = []
    for d, nvs in zip(drives, per_drive):
        nv = np.concatenate(nvs) if nvs else np.zeros(0, np.int32)
        reports.append(_synthesis_report(nv, np.tile(offsets, len(d.bases)), list(dict.fromkeys(map(float, offsets))),
                                         cfg.clouds.num_points, len(d.bases), d.frames_dropped, cfg))
    arrays = {
        "frames/T_wc": np.concatenate([d.T_wc for d in drives]),
        "frames/timestamp": np.concatenate([d.timestamps for d in drives]),
        "sequences/K": np.stack([d.camera_K for d in drives]),
        "sequences/image_size": np.array([d.image_size for d in drives], np.int32),
        "sequences/name": np.array([d.name for d in drives]),
    }
    if cfg.output.split_by == "sequence":
        seq = np.concatenate(sequence) if sequence else np.zeros(0, np.int32)
        arrays.update({f"splits/{k}": v for k, v in make_sequence_splits(
            seq, cfg.output.val_fraction, cfg.output.test_fraction).items()})
    fingerprint = drives[0].fingerprint if len(drives) == 1 else hashlib.sha256(
        "".join(d.fingerprint for d in drives).encode()).hexdigest()
    attrs = {
        "config": cfg.to_dict(), "config_hash": cfg.hash(), "input_fingerprint": fingerprint,
        "inputs": [{"name": d.name, "path": d.path, "fingerprint": d.fingerprint,
                    "frame_range": [int(frame_start[q]), int(frame_start[q + 1])], "frames": len(d.T_wc),
                    "quality": {**d.quality, "synthesis": r}}
                   for q, (d, r) in enumerate(zip(drives, reports))],
        "quality": _quality(drives, reports),
        "label": {
            "dx": "x coordinate (m) in the sample's camera C of the reference-trajectory camera "
                  f"{cfg.labels.lookahead_m} m of path ahead of the base frame; > 0 = right",
            "steer": f"atan(alpha * dx), alpha = {alpha:.6g}",
            "lookahead_m": cfg.labels.lookahead_m, "alpha": alpha,
        },
    }
    if failed:
        attrs["skipped"] = [{"name": f.name, "path": f.path, "error": f.message} for f in failed]
    return arrays, attrs
