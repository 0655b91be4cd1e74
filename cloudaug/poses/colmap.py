"""pycolmap 4.x structure from motion for one forward-moving frame sequence.

The steps are plain functions over a work folder (images/, database.db, sparse_<mapper>/)
so `pipeline.estimate_poses` can skip the ones a previous run finished:

    write_images -> extract_features -> match_sequential -> run_mapper -> largest model

Choices for driving video (forward motion, low parallax, one camera):
- one shared camera (CameraMode.SINGLE); PINHOLE with the known intrinsics held fixed in
  every bundle adjustment and absolute-pose step, or SIMPLE_RADIAL refined when only a
  field of view is known;
- sequential pairing with a linear window (`overlap`); quadratic pairs (i + 2^k) are
  optional and off by default: alone they gave silent rotation errors at bends;
- incremental mapping with a relaxed initialisation: forward motion makes the epipole sit
  inside the image and triangulation angles small, so COLMAP's defaults
  (init_max_forward_motion 0.95, init_min_tri_angle 16°) reject every pair ("no good
  initial image pair");
- the global mapper (GLOMAP in pycolmap 4) as the alternative.
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from cloudaug.geometry import Camera

log = logging.getLogger(__name__)


def _pycolmap():
    import pycolmap  # imported lazily: it is heavy and only this stage needs it
    return pycolmap


PIXEL_OFFSET = 0.5   # COLMAP pixel coordinates minus OpenCV pixel coordinates


def image_name(i: int) -> str:
    return f"{i:06d}.png"


def write_images(images: np.ndarray, indices: np.ndarray, image_dir: Path) -> list[str]:
    """Write the chosen RGB frames as PNG (what COLMAP's reader takes); returns their names."""
    image_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for i in indices:
        name = image_name(int(i))
        p = image_dir / name
        if not p.exists():
            tmp = image_dir / f".{name}.tmp.png"
            cv2.imwrite(str(tmp), cv2.cvtColor(images[int(i)], cv2.COLOR_RGB2BGR))
            tmp.replace(p)
        names.append(name)
    return names


def write_camera_mask(static: np.ndarray, path: Path) -> Path:
    """COLMAP's camera mask (one for every image): 0 where no feature may be (the static
    region, True in `static`), 255 elsewhere."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.where(np.asarray(static, bool), 0, 255).astype(np.uint8))
    return path


def extract_features(db_path: Path, image_dir: Path, names: list[str], camera: Camera, refine_intrinsics: bool,
                     max_features: int = 4096, num_threads: int = -1, camera_mask: Path | None = None,
                     camera_model: str | None = None) -> None:
    """`camera_model` RADIAL or OPENCV (self-calibration) starts from `camera` with zero
    distortion; otherwise PINHOLE (fixed) or SIMPLE_RADIAL (refine_intrinsics)."""
    pc = _pycolmap()
    ro = pc.ImageReaderOptions()
    if camera_mask is not None:          # no features on the car's hood (cloudaug.io.hood)
        ro.camera_mask_path = str(camera_mask)
    # COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV (our K) at (0, 0).
    cx, cy = camera.cx + PIXEL_OFFSET, camera.cy + PIXEL_OFFSET
    if camera_model == "RADIAL":
        ro.camera_model = "RADIAL"
        ro.camera_params = f"{0.5 * (camera.fx + camera.fy)!r},{cx!r},{cy!r},0,0"
    elif camera_model == "OPENCV":
        ro.camera_model = "OPENCV"
        ro.camera_params = f"{camera.fx!r},{camera.fy!r},{cx!r},{cy!r},0,0,0,0"
    elif camera_model is not None:
        raise ValueError(f"unknown camera model {camera_model!r}")
    elif refine_intrinsics:
        ro.camera_model = "SIMPLE_RADIAL"
        ro.camera_params = f"{0.5 * (camera.fx + camera.fy)!r},{cx!r},{cy!r},0"
    else:
        ro.camera_model = "PINHOLE"
        ro.camera_params = f"{camera.fx!r},{camera.fy!r},{cx!r},{cy!r}"
    eo = pc.FeatureExtractionOptions()
    eo.num_threads = num_threads
    eo.use_gpu = False
    eo.sift.max_num_features = int(max_features)
    pc.extract_features(db_path, image_dir, image_names=names, camera_mode=pc.CameraMode.SINGLE,
                        reader_options=ro, extraction_options=eo, device=pc.Device.cpu)


def match_sequential(db_path: Path, overlap: int, quadratic_overlap: bool, num_threads: int = -1, seed: int = 0) -> None:
    pc = _pycolmap()
    po = pc.SequentialPairingOptions()
    po.overlap = int(overlap)
    po.quadratic_overlap = bool(quadratic_overlap)
    po.loop_detection = False
    po.num_threads = num_threads
    mo = pc.FeatureMatchingOptions()
    mo.num_threads = num_threads
    mo.use_gpu = False
    vo = pc.TwoViewGeometryOptions()
    vo.compute_relative_pose = True    # kept for the mapper-independent consistency check
    ro = vo.ransac
    ro.random_seed = int(seed)
    vo.ransac = ro
    pc.match_sequential(db_path, matching_options=mo, pairing_options=po, verification_options=vo,
                        device=pc.Device.cpu)


def database_stats(db_path: Path) -> dict:
    pc = _pycolmap()
    db = pc.Database.open(db_path)
    try:
        n = db.num_images()
        return {"num_images": int(n), "mean_keypoints": float(db.num_keypoints() / max(n, 1)),
                "verified_pairs": int(db.num_verified_image_pairs())}
    finally:
        db.close()


def incremental_options(refine_intrinsics: bool, seed: int, num_threads: int, relaxed: int = 1):
    """IncrementalPipelineOptions for forward motion; `relaxed` 2 loosens the init further."""
    pc = _pycolmap()
    o = pc.IncrementalPipelineOptions()
    o.num_threads = num_threads
    o.random_seed = int(seed)
    o.multiple_models = True           # so fragmentation is seen and reported, not hidden
    o.min_model_size = 5
    o.extract_colors = False
    o.ba_refine_focal_length = refine_intrinsics
    o.ba_refine_extra_params = refine_intrinsics
    o.ba_refine_principal_point = False
    m = o.mapper
    m.random_seed = int(seed)
    m.num_threads = num_threads
    m.abs_pose_refine_focal_length = refine_intrinsics
    m.abs_pose_refine_extra_params = refine_intrinsics
    m.init_max_forward_motion = 1.0     # forward motion is the normal case here
    m.init_min_tri_angle = 4.0 if relaxed <= 1 else 2.0
    m.init_min_num_inliers = 100 if relaxed <= 1 else 50
    m.init_max_reg_trials = 2 if relaxed <= 1 else 4
    m.max_reg_trials = 3 if relaxed <= 1 else 5
    # local BA over the 20 images that share most points with the new one, not COLMAP's 6: a
    # camera driving ahead sees a point over many frames, and the short window let the
    # trajectory drift (300-frame drives, ATE % of the path: town01 0.357 -> 0.138, town02
    # 0.213 -> 0.197; docs/results/poses.md)
    m.ba_local_num_images = 20
    o.mapper = m
    o.init_num_trials = 200 if relaxed <= 1 else 400
    return o


def global_options(refine_intrinsics: bool, seed: int, num_threads: int):
    pc = _pycolmap()
    o = pc.GlobalPipelineOptions()
    o.num_threads = num_threads
    o.random_seed = int(seed)
    o.min_model_size = 5
    m = o.mapper
    m.random_seed = int(seed)
    m.num_threads = num_threads
    ba = m.bundle_adjustment
    ba.refine_focal_length = refine_intrinsics
    ba.refine_extra_params = refine_intrinsics
    ba.refine_principal_point = False
    m.bundle_adjustment = ba
    gp = m.global_positioning
    gp.use_gpu = False
    gp.random_seed = int(seed)
    m.global_positioning = gp
    ra = m.rotation_averaging
    ra.random_seed = int(seed)
    m.rotation_averaging = ra
    o.mapper = m
    return o


def run_mapper(mapper: str, db_path: Path, image_dir: Path, out_dir: Path, refine_intrinsics: bool,
               seed: int = 0, num_threads: int = -1, relaxed: int = 1) -> list:
    """Run the incremental or global mapper; returns the reconstructions, largest first."""
    pc = _pycolmap()
    pc.set_random_seed(int(seed))
    out_dir.mkdir(parents=True, exist_ok=True)
    if mapper == "incremental":
        recs = pc.incremental_mapping(db_path, image_dir, out_dir,
                                      incremental_options(refine_intrinsics, seed, num_threads, relaxed))
    elif mapper == "global":
        recs = pc.global_mapping(db_path, image_dir, out_dir, global_options(refine_intrinsics, seed, num_threads))
    else:
        raise ValueError(f"unknown mapper {mapper!r}")
    return sorted(recs.values(), key=lambda r: r.num_reg_images(), reverse=True)


def read_models(out_dir: Path) -> list:
    """Reconstructions a previous run wrote under out_dir/<k>/, largest first."""
    pc = _pycolmap()
    recs = []
    for d in sorted(p for p in out_dir.iterdir() if p.is_dir()) if out_dir.is_dir() else []:
        if (d / "images.bin").exists() or (d / "frames.bin").exists():
            recs.append(pc.Reconstruction(d))
    return sorted(recs, key=lambda r: r.num_reg_images(), reverse=True)


def drop_contained(recs: list) -> tuple[list, int]:
    """The models (largest first) less those whose every registered image is in the largest
    too, and how many were dropped. The mappers may grow a new model from image pairs that an
    earlier one registered already (a 300-frame town01 drive gave a model of all 300 frames
    and one of 3 of them): such a model adds no frame, so it is no fragment."""
    if len(recs) < 2:
        return list(recs), 0

    def names(rec) -> set[str]:
        return {img.name for img in rec.images.values() if img.has_pose}

    largest = names(recs[0])
    kept = [recs[0]] + [r for r in recs[1:] if not names(r) <= largest]
    return kept, len(recs) - len(kept)


def model_poses(rec, name_to_frame: dict[str, int]) -> dict[int, np.ndarray]:
    """{frame index: T_wc (4, 4)} for every registered image of a reconstruction."""
    out = {}
    for img in rec.images.values():
        if not img.has_pose or img.name not in name_to_frame:
            continue
        T_cw = np.eye(4)
        T_cw[:3, :4] = img.cam_from_world().matrix()
        R, t = T_cw[:3, :3], T_cw[:3, 3]
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ t
        out[name_to_frame[img.name]] = T
    return out


def model_points(rec, min_track: int = 3, max_error_px: float = 2.0) -> np.ndarray:
    """Sparse 3D points (M, 3) seen in >= min_track images with reprojection error <= max_error_px."""
    pts = [(pid, p.xyz) for pid, p in rec.points3D.items() if p.track.length() >= min_track and p.error <= max_error_px]
    pts.sort(key=lambda x: x[0])            # by id: the same order in memory and read back from disk
    return np.asarray([x for _, x in pts], dtype=np.float64).reshape(-1, 3)


def model_camera(rec) -> dict:
    """The model's camera, with the principal point back in OpenCV pixel coordinates."""
    cam = next(iter(rec.cameras.values()))
    model = str(cam.model).split(".")[-1]
    params = [float(v) for v in cam.params]
    pp = {"PINHOLE": (2, 3), "SIMPLE_RADIAL": (1, 2), "SIMPLE_PINHOLE": (1, 2)}.get(model)
    if pp:
        for k in pp:
            params[k] -= PIXEL_OFFSET
    return {"model": model, "params": params, "principal_point": "opencv"}


def two_view_consistency(rec, db_path: Path, name_to_frame: dict[str, int], max_gap: int = 10,
                         min_inliers: int = 50, bad_deg: float = 3.0) -> dict:
    """Compare the model's relative rotations with the two-view geometries of the database.

    Each verified pair of nearby frames has its own essential-matrix rotation, estimated
    before and independently of any mapper. A sound model agrees with them to a fraction of
    a degree; a model bent at a turn (a known failure on forward motion, with an unremarkable
    reprojection error) disagrees by degrees around the break. Returns the median and 95th
    percentile disagreement, the share of pairs above `bad_deg` and the frames involved.
    """
    pc = _pycolmap()
    db = pc.Database.open(db_path)
    try:
        id_to_name = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, tvgs = db.read_two_view_geometries()
    finally:
        db.close()
    calibrated = pc.TwoViewGeometryConfiguration.CALIBRATED  # essential matrix: a trustworthy rotation
    poses = {}
    for img in rec.images.values():
        if img.has_pose:
            M = np.eye(4)
            M[:3, :4] = img.cam_from_world().matrix()
            poses[img.name] = M
    errs: list[float] = []
    bad_frames: set[int] = set()
    for pid, g in zip(pair_ids, tvgs):
        if g.cam2_from_cam1 is None or len(g.inlier_matches) < min_inliers or g.config != calibrated:
            continue
        i1, i2 = pc.pair_id_to_image_pair(pid)
        n1, n2 = id_to_name.get(i1), id_to_name.get(i2)
        if n1 not in poses or n2 not in poses or n1 not in name_to_frame or n2 not in name_to_frame:
            continue
        if abs(name_to_frame[n1] - name_to_frame[n2]) > max_gap:
            continue
        R_model = poses[n2][:3, :3] @ poses[n1][:3, :3].T
        R_tv = np.asarray(g.cam2_from_cam1.rotation.matrix())
        c = (np.trace(R_model.T @ R_tv) - 1.0) / 2.0
        e = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
        errs.append(e)
        if e > bad_deg:
            bad_frames.update((name_to_frame[n1], name_to_frame[n2]))
    if not errs:
        return {"pairs": 0, "median_deg": None, "p95_deg": None, "bad_ratio": None, "bad_frames": []}
    e_deg = np.asarray(errs)
    return {"pairs": int(len(e_deg)), "median_deg": float(np.median(e_deg)), "p95_deg": float(np.percentile(e_deg, 95)),
            "bad_ratio": float((e_deg > bad_deg).mean()), "bad_frames": sorted(int(f) for f in bad_frames)}
