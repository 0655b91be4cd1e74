"""`cloudaug generate`: one drive -> one dataset, as data flowing one way:

    decode -> poses -> depth -> edge clouds -> trajectories -> labels -> shards

Each stage is a plain function over numpy arrays. The stages that cost minutes (SfM,
depth training) cache their results in the work folder (`DATASET.work/` unless named),
so an interrupted or repeated run resumes; the dataset itself is written to a temporary
path and moved into place only when complete.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from cloudaug import CloudaugError
from cloudaug.augment import Drive, lateral_motions, synthesize_frame
from cloudaug.clouds import frame_cloud
from cloudaug.config import Config
from cloudaug.io.frames import Sequence, frames_folder, list_frame_files, load_sequence
from cloudaug.labels import delta_x_for_offsets, lookahead_targets, steering_from_dx


@dataclass
class Samples:
    """Synthesized samples of one drive, ready for the shard writer."""

    points: np.ndarray      # (S, N, 3) float32
    n_valid: np.ndarray     # (S,) int32
    dx: np.ndarray          # (S,) float32
    steer: np.ndarray       # (S,) float32
    offset: np.ndarray      # (S,) float32
    frame: np.ndarray       # (S,) int32
    report: dict = field(default_factory=dict)


def input_fingerprint(path: Path) -> str:
    """sha256 over the input's files (frames or video, intrinsics, timestamps, poses)."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        files = list_frame_files(frames_folder(path))
        files += [path / n for n in ("intrinsics.json", "timestamps.txt", "poses.txt") if (path / n).is_file()]
    else:
        files = [path]
    for f in files:
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def edge_clouds(seq: Sequence, depth: np.ndarray, cfg: Config, progress: bool = True) -> list[np.ndarray]:
    """Per-frame edge clouds (camera frame, within max_depth)."""
    return [frame_cloud(depth[i], seq.images[i], seq.camera, cfg.clouds)
            for i in tqdm(range(len(seq)), desc="clouds", unit="frame", disable=not progress)]


def synthesize_drive(clouds: list[np.ndarray], T_wc: np.ndarray, seq: Sequence, cfg: Config,
                     depth: np.ndarray | None = None, progress: bool = True) -> Samples:
    """Every base frame with a look-ahead target x every offset (reference s = 0 first)."""
    tc, lc = cfg.trajectories, cfg.labels
    offsets = ([0.0] if tc.include_reference else []) + [s for s in tc.offset_list()
                                                        if not (tc.include_reference and s == 0.0)]
    motions = lateral_motions(offsets)
    targets = lookahead_targets(T_wc, lc.lookahead_m)
    drive = Drive(clouds, T_wc, seq.camera, depth if tc.fill_in == "visible" else None)
    alpha = lc.resolved_alpha()
    bases = np.flatnonzero(targets.valid)
    S, N = len(bases) * len(offsets), cfg.clouds.num_points
    points = np.empty((S, N, 3), np.float32)
    n_valid = np.empty(S, np.int32)
    dx = np.empty(S, np.float32)
    for j, b in enumerate(tqdm(bases, desc="trajectories", unit="frame", disable=not progress)):
        out = synthesize_frame(drive, int(b), motions, cfg.clouds, tc, seed=cfg.seed)
        rows = slice(j * len(offsets), (j + 1) * len(offsets))
        points[rows] = np.stack([p for p, _ in out])
        n_valid[rows] = [n for _, n in out]
        dx[rows] = delta_x_for_offsets(T_wc[b], motions, targets.position_w[b])
    offset = np.tile(np.asarray(offsets, np.float32), len(bases))
    frame = np.repeat(bases.astype(np.int32), len(offsets))
    steer = steering_from_dx(dx, alpha).astype(np.float32)
    per_offset = {}
    for s in offsets:
        nv = n_valid[offset == np.float32(s)]
        if len(nv):
            per_offset[f"{s:+.3f}"] = {"mean": float(nv.mean()), "min": int(nv.min()),
                                       "p05": float(np.percentile(nv, 5)), "empty": int((nv == 0).sum())}
    report = {
        "samples": int(S), "base_frames": int(len(bases)), "offsets": [float(s) for s in offsets],
        "frames_dropped": {"no_lookahead_target": int((~targets.valid).sum())},
        "fill_in": tc.fill_in, "alpha": alpha, "n_valid_per_offset": per_offset,
        "under_filled_samples": int((n_valid < N).sum()),
    }
    return Samples(points, n_valid, dx, steer, offset, frame, report)


def _depth_stage(seq: Sequence, T_wc: np.ndarray, points_world, cfg: Config, work: Path, progress: bool):
    from cloudaug.depth import depth_metrics, estimate_depth
    res = estimate_depth(seq, T_wc, cfg.depth, work / "depth", points_world=points_world, progress=progress)
    quality = dict(res.quality)
    gt_dir = Path(seq.source if seq.source.is_dir() else seq.source.parent) / "gt" / "depth"
    if gt_dir.is_dir() and str(cfg.depth.source) != str(gt_dir):
        from cloudaug.io.depthfiles import read_depth_folder
        gt = read_depth_folder(gt_dir, len(seq), res.depth.shape[1:], seq.frame_indices)
        quality["vs_gt"] = depth_metrics(res.depth, gt, max_depth=cfg.clouds.max_depth)
        quality.update({k: v for k, v in quality["vs_gt"].items() if isinstance(v, (int, float))})
    return res.depth, quality


def _poses_stage(seq: Sequence, cfg: Config, work: Path, progress: bool):
    from cloudaug.poses import estimate_poses, ground_truth_metrics
    res = estimate_poses(seq, cfg.poses, work / "poses", progress=progress, seed=cfg.seed)
    quality = dict(res.quality)
    gt = ground_truth_metrics(seq, res.T_wc)
    if gt is not None:
        quality.update(gt)
    return res.T_wc, res.points_world, quality


def generate(input_path: str | Path, out: str | Path, cfg: Config, work: str | Path | None = None,
             overwrite: bool = False, progress: bool = True) -> Path:
    """Build a dataset from one drive. Returns the dataset path."""
    from cloudaug.shards import DatasetContent, write_dataset

    input_path, out = Path(input_path), Path(out)
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise CloudaugError(f"{out}: already exists (pass --overwrite to replace it)")
    if not out.parent.exists():
        raise CloudaugError(f"{out.parent}: output folder does not exist")
    work = Path(work) if work else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings = {}

    seq = load_sequence(input_path, cfg.frames)
    fingerprint = input_fingerprint(input_path)
    timings["frames_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    T_wc, points_world, q_poses = _poses_stage(seq, cfg, work, progress)
    timings["poses_s"] = time.perf_counter() - t

    t = time.perf_counter()
    depth, q_depth = _depth_stage(seq, T_wc, points_world, cfg, work, progress)
    timings["depth_s"] = time.perf_counter() - t

    t = time.perf_counter()
    clouds = edge_clouds(seq, depth, cfg, progress)
    samples = synthesize_drive(clouds, T_wc, seq, cfg, depth, progress)
    timings["synthesis_s"] = time.perf_counter() - t
    if len(samples.points) == 0:
        raise CloudaugError(f"{input_path}: no samples: the drive ({samples.report['frames_dropped']}) is "
                            f"shorter than the look-ahead distance {cfg.labels.lookahead_m} m")

    cam = seq.camera
    content = DatasetContent(
        arrays={
            "samples/points": samples.points, "samples/n_valid": samples.n_valid,
            "samples/dx": samples.dx, "samples/steer": samples.steer, "samples/offset": samples.offset,
            "samples/frame": samples.frame, "samples/sequence": np.zeros(len(samples.points), np.int32),
            "frames/T_wc": T_wc, "frames/timestamp": seq.timestamps,
            "sequences/K": cam.K[None], "sequences/image_size": np.array([[cam.height, cam.width]], np.int32),
            "sequences/name": np.array([seq.name]),
        },
        attrs={
            "config": cfg.to_dict(), "config_hash": cfg.hash(), "input_fingerprint": fingerprint,
            "inputs": [{"name": seq.name, "path": str(input_path), "fingerprint": fingerprint,
                        "frames": len(seq)}],
            "quality": {"poses": q_poses, "depth": q_depth, "synthesis": samples.report},
            "label": {
                "dx": "x coordinate (m) in the sample's camera C of the reference-trajectory camera "
                      f"{cfg.labels.lookahead_m} m of path ahead of the base frame; > 0 = right",
                "steer": f"atan(alpha * dx), alpha = {samples.report['alpha']:.6g}",
                "lookahead_m": cfg.labels.lookahead_m, "alpha": samples.report["alpha"],
            },
        },
    )
    t = time.perf_counter()
    path = write_dataset(out, content, format=cfg.output.format, samples_per_shard=cfg.output.samples_per_shard,
                         compression=cfg.output.compression, overwrite=overwrite)
    timings["write_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    (work / "last_run.json").write_text(json.dumps({"timings": {k: round(v, 3) for k, v in timings.items()},
                                                     "dataset": str(path)}, indent=2))
    return path
