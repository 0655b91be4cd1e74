"""Depth from files, and the metric scale check (median scaling).

A depth folder holds one map per frame, in frame order (natural sort by name): `.npy`
float metres or 16-bit `.png` millimetres; 0 or non-finite = invalid (docs/architecture.md).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cloudaug import CloudaugError
from cloudaug.geometry import Camera, se3_inverse
from cloudaug.io.lazy import LazyStack

def read_depth_folder(folder: str | Path, num_frames: int, shape: tuple[int, int],
                      frame_indices: np.ndarray | None = None) -> LazyStack:
    """(F, H, W) float32 metres from a folder of per-frame depth files (one per input frame).

    Delegates to `cloudaug.io.depthfiles.read_depth_folder` (count and size checks, same-aspect
    maps resized nearest); a folder with no depth file at all gets its own message.
    """
    from cloudaug.io.depthfiles import list_depth_files, read_depth_folder as _read
    folder = Path(folder)
    if folder.is_dir() and not list_depth_files(folder):
        raise CloudaugError(f"{folder}: no depth files (.npy metres or 16-bit .png millimetres)")
    return _read(folder, num_frames, shape, frame_indices)


def read_depth_file(path: str | Path) -> np.ndarray:
    """One depth map as float32 metres, invalid = 0."""
    from cloudaug.io.depthfiles import read_depth
    return read_depth(path)


# ----------------------------------------------------------------------------- scale check

def sfm_depth_samples(points_world: np.ndarray, T_wc: np.ndarray, camera: Camera,
                      depth_shape: tuple[int, int], max_depth: float = 80.0, max_per_frame: int = 2000):
    """Project sparse world points into each frame: yields (frame, v, u, z) integer pixels of
    the depth map's size and the points' z-depth."""
    P = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    H, W = depth_shape
    cam = camera.scaled(W, H) if (camera.width, camera.height) != (W, H) else camera
    T_cw = se3_inverse(np.asarray(T_wc, dtype=np.float64))
    rng = np.random.default_rng(0)
    for f in range(len(T_wc)):
        if not np.all(np.isfinite(T_cw[f])):
            continue
        Pc = P @ T_cw[f, :3, :3].T + T_cw[f, :3, 3]
        z = Pc[:, 2]
        ok = (z > 0.1) & (z < max_depth)
        if not ok.any():
            continue
        Pc, z = Pc[ok], z[ok]
        u = np.round(cam.fx * Pc[:, 0] / z + cam.cx).astype(np.int64)
        v = np.round(cam.fy * Pc[:, 1] / z + cam.cy).astype(np.int64)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, z = u[ok], v[ok], z[ok]
        if len(z) > max_per_frame:
            idx = rng.choice(len(z), max_per_frame, replace=False)
            u, v, z = u[idx], v[idx], z[idx]
        if len(z):
            yield f, v, u, z


def median_scale_sfm(depth: np.ndarray | LazyStack, points_world: np.ndarray, T_wc: np.ndarray, camera: Camera,
                     max_depth: float = 80.0) -> dict | None:
    """Median over frames of median(z_sfm / z_pred) at the projected sparse points."""
    ratios, n = [], 0
    size = (int(depth.shape[1]), int(depth.shape[2]))
    for f, v, u, z in sfm_depth_samples(points_world, T_wc, camera, size, max_depth):
        d = depth[f, v, u]
        ok = np.isfinite(d) & (d > 0)
        if ok.sum() < 5:
            continue
        ratios.append(float(np.median(z[ok] / d[ok])))
        n += int(ok.sum())
    if not ratios:
        return None
    return {"scale_factor": float(np.median(ratios)), "scale_points": n, "scale_frames": len(ratios)}


def camera_height_from_depth(depth: np.ndarray, camera: Camera, max_depth: float = 15.0,
                             iters: int = 100, seed: int = 0) -> float | None:
    """Height of the camera above the road plane seen in one depth map (RANSAC plane fit
    on the lower-central image region; the plane must be roughly horizontal, i.e. its normal
    close to the camera's y axis)."""
    H, W = depth.shape
    cam = camera.scaled(W, H) if (camera.width, camera.height) != (W, H) else camera
    v0 = int(H * 0.6)
    u0, u1 = int(W * 0.2), int(W * 0.8)
    vv, uu = np.mgrid[v0:H, u0:u1]
    z = depth[v0:H, u0:u1]
    ok = np.isfinite(z) & (z > 0) & (z < max_depth)
    if ok.sum() < 50:
        return None
    z, uu, vv = z[ok], uu[ok], vv[ok]
    P = np.stack([(uu - cam.cx) / cam.fx * z, (vv - cam.cy) / cam.fy * z, z], 1)
    rng = np.random.default_rng(seed)
    if len(P) > 5000:
        P = P[rng.choice(len(P), 5000, replace=False)]
    best, best_n = None, 0
    tol = 0.05
    for _ in range(iters):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        nrm = np.cross(b - a, c - a)
        ln = np.linalg.norm(nrm)
        if ln < 1e-9:
            continue
        nrm /= ln
        if abs(nrm[1]) < 0.9:          # not a road-like plane
            continue
        dist = np.abs((P - a) @ nrm)
        cnt = int((dist < tol * np.maximum(1.0, P[:, 2] / 5)).sum())
        if cnt > best_n:
            best_n, best = cnt, (nrm, a)
    if best is None or best_n < 0.3 * len(P):
        return None
    nrm, a = best
    # least-squares refit on the inliers (twice, tightening the tolerance)
    for k in (1.0, 0.5):
        inl = np.abs((P - a) @ nrm) < k * tol * np.maximum(1.0, P[:, 2] / 5)
        if inl.sum() < 3:
            break
        Q = P[inl]
        a = Q.mean(0)
        nrm = np.linalg.svd(Q - a, full_matrices=False)[2][-1]
    return float(abs(a @ nrm))


def median_scale_camera_height(depth: np.ndarray | LazyStack, camera: Camera, camera_height_m: float,
                               stride: int = 5) -> dict | None:
    """Median over frames of camera_height_m / fitted road-plane height."""
    hs = []
    for f in range(0, len(depth), max(1, stride)):
        h = camera_height_from_depth(depth[f], camera, seed=f)
        if h is not None and h > 1e-3:
            hs.append(h)
    if not hs:
        return None
    h = float(np.median(hs))
    return {"scale_factor": float(camera_height_m / h), "fitted_camera_height_m": h, "scale_frames": len(hs)}
