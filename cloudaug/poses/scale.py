"""Metric scale for an up-to-scale SfM trajectory.

- camera_height: the road is the dominant plane below the camera; fit it (RANSAC, normal
  close to the camera's down axis) to the sparse SfM points near each of many cameras and
  compare the camera's distance to it with the known mounting height.
- speed: the known mean speed times the elapsed time over the estimated path length.
- factor: a given factor.
"""
from __future__ import annotations

import numpy as np

from cloudaug import CloudaugError
from cloudaug.poses.metrics import path_length

SCALE_METHODS = ("camera_height", "speed", "factor", "none")


def ransac_plane(P: np.ndarray, rng: np.random.Generator, iters: int, rel_thresh: float,
                 max_normal_deg: float) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Plane n·p = d (|n| = 1, d > 0 is the distance of the origin) with n near +y.

    The inlier threshold is rel_thresh · d, so the fit does not depend on the unknown scale.
    """
    n_pts = len(P)
    if n_pts < 10:
        return None
    idx = rng.integers(0, n_pts, size=(iters, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    ok = nn > 1e-12
    n = n[ok] / nn[ok, None]
    a = a[ok]
    n *= np.sign(n[:, 1:2] + 1e-300)       # normal pointing down (+y), towards the road
    d = np.einsum("ij,ij->i", n, a)
    good = (n[:, 1] > np.cos(np.radians(max_normal_deg))) & (d > 0)
    if not good.any():
        return None
    n, d = n[good], d[good]
    res = np.abs(P @ n.T - d[None, :])     # (N, H)
    score = (res < rel_thresh * d[None, :]).sum(0)
    k = int(np.argmax(score))
    inl = res[:, k] < rel_thresh * d[k]
    if inl.sum() < 10:
        return None
    # Least-squares refinement on the inliers (twice, re-selecting inliers).
    nk, dk = n[k], d[k]
    for _ in range(2):
        Q = P[inl]
        mu = Q.mean(0)
        _, _, Vt = np.linalg.svd(Q - mu, full_matrices=False)
        nk = Vt[2] * np.sign(Vt[2, 1] + 1e-300)
        dk = float(nk @ mu)
        if dk <= 0:
            return None
        inl = np.abs(P @ nk - dk) < rel_thresh * dk
        if inl.sum() < 10:
            return None
    return nk, dk, inl


def camera_heights(T_wc: np.ndarray, points_world: np.ndarray, num_cameras: int = 60, seed: int = 0,
                   min_points: int = 30, max_normal_deg: float = 25.0, point_spans: np.ndarray | None = None,
                   cam_frames: np.ndarray | None = None) -> np.ndarray:
    """Height (in model units) of sampled cameras above the road plane fitted locally; nan where no fit.

    point_spans (M, 2): the first and last frame of the model that made each point (windowed
    SfM's window); a camera then uses only the points whose span holds its frame
    (`cam_frames`, default 0..F-1). A drive that passes a place twice has the other pass's
    points there, off by the drift between the passes, and a plane fitted to both passes'
    road is neither (a 3,000-frame tour read 0.33-1.39 model units where each pass read 0.34-0.36)."""
    T_wc = np.asarray(T_wc, dtype=np.float64)
    P_all = np.asarray(points_world, dtype=np.float64)
    rng = np.random.default_rng(seed)
    sel = np.unique(np.linspace(0, len(T_wc) - 1, min(num_cameras, len(T_wc))).round().astype(int))
    out = np.full(len(sel), np.nan)
    if len(P_all) == 0:
        return out
    frames = np.arange(len(T_wc)) if cam_frames is None else np.asarray(cam_frames)
    for j, i in enumerate(sel):
        P = P_all
        if point_spans is not None:
            P = P_all[(point_spans[:, 0] <= frames[i]) & (frames[i] <= point_spans[:, 1])]
        R, c = T_wc[i, :3, :3], T_wc[i, :3, 3]
        Pc = (P - c) @ R                     # camera frame: x right, y down, z forward
        x, y, z = Pc[:, 0], Pc[:, 1], Pc[:, 2]
        cand = (z > 0) & (y > np.tan(np.radians(3.0)) * z) & (np.abs(x) < 1.2 * z + y)
        Q = Pc[cand]
        if len(Q) < min_points:
            continue
        fit = ransac_plane(Q, rng, 300, 0.05, max_normal_deg)
        if fit is None:
            continue
        # Second pass: only the road just ahead (within 10 heights ahead and one height to
        # either side: the own lane, not the raised kerb and sidewalk), where SfM points are
        # most accurate.
        h0 = fit[1]
        Q2 = Q[(Q[:, 2] < 10.0 * h0) & (np.abs(Q[:, 0]) < 1.0 * h0) & (Q[:, 1] > 0.3 * h0)]
        if len(Q2) < min_points:
            continue
        fit2 = ransac_plane(Q2, rng, 300, 0.06, max_normal_deg)
        if fit2 is None or fit2[2].sum() < 20:
            continue
        out[j] = fit2[1]
    return out


def scale_drift(T_wc: np.ndarray, points_world: np.ndarray, num_cameras: int = 20,
                point_spans: np.ndarray | None = None, cam_frames: np.ndarray | None = None) -> float | None:
    """Spread of the camera height above the road along the drive: (p90 - p10) / median.

    The height is constant on a real drive, so a large spread means the model's scale
    drifts (None when the road was found below fewer than 5 cameras). point_spans,
    cam_frames: as camera_heights."""
    h = camera_heights(T_wc, points_world, num_cameras=num_cameras, point_spans=point_spans, cam_frames=cam_frames)
    h = h[np.isfinite(h)]
    if len(h) < 5:
        return None
    return float((np.percentile(h, 90) - np.percentile(h, 10)) / np.median(h))


def scale_from_camera_height(T_wc: np.ndarray, points_world: np.ndarray, camera_height_m: float,
                             seed: int = 0, point_spans: np.ndarray | None = None) -> tuple[float, dict]:
    """Factor that makes the median camera height above the road equal camera_height_m
    (point_spans: as camera_heights, the cameras being frames 0..F-1)."""
    if not camera_height_m or camera_height_m <= 0:
        raise CloudaugError(f"poses.camera_height_m must be > 0 for scale=camera_height, got {camera_height_m}")
    h = camera_heights(T_wc, points_world, seed=seed, point_spans=point_spans)
    ok = np.isfinite(h)
    if ok.sum() < max(3, 0.2 * len(h)):
        raise CloudaugError(
            f"metric scale from camera height failed: the road plane was found below only {int(ok.sum())} of "
            f"{len(h)} sampled cameras ({len(points_world)} sparse points). Try --set poses.scale=speed with "
            f"--set poses.speed_mps=..., or --set poses.scale=factor --set poses.scale_factor=...")
    med = float(np.median(h[ok]))
    spread = float(np.median(np.abs(h[ok] - med)) / med)
    info = {"scale_method": "camera_height", "camera_height_m": float(camera_height_m),
            "height_model_units": med, "height_rel_mad": spread,
            "height_cameras_used": int(ok.sum()), "height_cameras_sampled": int(len(h))}
    return float(camera_height_m / med), info


def scale_from_speed(T_wc: np.ndarray, timestamps: np.ndarray, speed_mps: float | None) -> tuple[float, dict]:
    """Factor that makes the estimated path length equal speed · elapsed time."""
    if speed_mps is None or speed_mps <= 0:
        raise CloudaugError("poses.scale=speed needs poses.speed_mps > 0 (the mean driving speed in m/s)")
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.ndim != 1 or len(ts) != len(T_wc) or not np.all(np.isfinite(ts)):
        raise CloudaugError("poses.scale=speed needs one finite timestamp per frame")
    dt = float(ts[-1] - ts[0])
    L = path_length(T_wc)
    if dt <= 0 or L <= 0:
        raise CloudaugError(f"poses.scale=speed: elapsed time {dt:.3f} s and path length {L:.3g} must be > 0")
    return float(speed_mps * dt / L), {"scale_method": "speed", "speed_mps": float(speed_mps),
                                       "elapsed_s": dt, "path_length_model_units": L}


def scale_poses(T_wc: np.ndarray, s: float) -> np.ndarray:
    """Camera centres multiplied by s (rotations unchanged)."""
    T = np.array(T_wc, dtype=np.float64, copy=True)
    T[..., :3, 3] *= s
    return T
