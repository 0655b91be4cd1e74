"""Depth -> point cloud, Canny edge filter, max-depth cut and resampling to N points.

Shared by dataset generation and closed-loop inference (`Steerer`), so a trained model
sees clouds made exactly the way its training clouds were.
"""
from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from cloudaug.config import CloudsConfig
from cloudaug.geometry import Camera
from cloudaug.io.depthfiles import sanitize_depth


def edge_mask(rgb: np.ndarray, cfg: CloudsConfig) -> np.ndarray:
    """(H, W) bool: pixels on Canny edges of the RGB frame, dilated by cfg.dilation px."""
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    if cfg.blur and cfg.blur > 1:
        k = cfg.blur | 1  # Gaussian kernels must be odd
        gray = cv2.GaussianBlur(gray, (k, k), 0)
    edges = cv2.Canny(gray, cfg.canny_low, cfg.canny_high)
    if cfg.dilation > 0:
        k = 2 * cfg.dilation + 1
        edges = cv2.dilate(edges, np.ones((k, k), np.uint8))
    return edges > 0


def depth_to_cloud(depth: np.ndarray, cam: Camera, max_depth: float | None = None,
                   mask: np.ndarray | None = None) -> np.ndarray:
    """Back-project z-depth (metres) to camera-frame points (N, 3) float32 with Open3D.

    Pixels that are masked out, invalid (0, nan, inf, <= 0) or beyond max_depth are dropped.
    Open3D's tensor `create_from_depth_image` drops points beyond 3 m unless given
    `depth_max`, so it is always passed.
    """
    d = sanitize_depth(depth)
    if mask is not None:
        d = np.where(mask, d, 0.0).astype(np.float32)
    if max_depth is not None:
        d = np.where(d <= max_depth, d, 0.0).astype(np.float32)
    # Open3D's stubs list no ndarray overload for Tensor(); it takes numpy arrays at runtime
    img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(d)))  # type: ignore[call-overload]
    K = o3d.core.Tensor(cam.K, dtype=o3d.core.Dtype.Float64)  # type: ignore[call-overload]
    pcd = o3d.t.geometry.PointCloud.create_from_depth_image(
        img, K, depth_scale=1.0, depth_max=float(np.finfo(np.float32).max), stride=1)
    if "positions" not in pcd.point:
        return np.zeros((0, 3), np.float32)
    pts = pcd.point.positions.numpy().astype(np.float32, copy=False)
    # Open3D compacts valid pixels in parallel, so its order changes from run to run;
    # restore row-major pixel order so the same input always gives the same array.
    u = np.rint(pts[:, 0] / pts[:, 2] * cam.fx + cam.cx).astype(np.int64)
    v = np.rint(pts[:, 1] / pts[:, 2] * cam.fy + cam.cy).astype(np.int64)
    return pts[np.argsort(v * cam.width + u, kind="stable")]


def frame_cloud(depth: np.ndarray, rgb: np.ndarray, cam: Camera, cfg: CloudsConfig,
                static: np.ndarray | None = None) -> np.ndarray:
    """The paper's per-frame cloud: points on (dilated) RGB edges closer than max_depth;
    none from `static` (H, W) bool pixels (a car's hood, cloudaug/io/hood.py), none higher
    than cfg.ceiling_m above the camera (camera y points down)."""
    mask = edge_mask(rgb, cfg) if cfg.edge_filter else None
    if static is not None:
        mask = ~static if mask is None else mask & ~static
    pts = depth_to_cloud(depth, cam, cfg.max_depth, mask)
    if cfg.ceiling_m is not None:
        pts = pts[-pts[:, 1] <= cfg.ceiling_m]
    return pts


def resample_indices(m: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """n indices into m points: a random subset when m >= n, else all m plus random repeats."""
    if m >= n:
        return rng.choice(m, size=n, replace=False)
    return np.concatenate([rng.permutation(m), rng.integers(0, m, size=n - m)])


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Exactly n points: a random subset when there are more, all of them plus random
    repeats when fewer, zeros when none. Returns (points (n, 3) float32, n_valid)."""
    m = len(points)
    if m == 0:
        return np.zeros((n, 3), np.float32), 0
    idx = resample_indices(m, n, rng)
    return np.ascontiguousarray(points[idx], dtype=np.float32), m
