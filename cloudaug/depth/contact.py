"""Moving vehicles' depth from where they stand on the road (a post-process of a depth map).

A self-supervised depth network cannot learn the depth of a vehicle that moves: its
photometric loss assumes a static scene (docs/results/traffic.md). But a vehicle stands on
the road and its faces are close to vertical, and a vertical surface has one depth down an
image column: the depth of the road where it meets it. So, given a mask of moving pixels,
each masked pixel takes the depth of the road plane (fitted per frame to the depth map's
lower image) at the nearest row below it from which the depth map agrees with that plane
(`snap_to_road`). A masked pixel with no such row in its column (the run reaches the
image's bottom: a vehicle too close for its wheels to be in view) keeps its depth.
"""
from __future__ import annotations

import numpy as np

from cloudaug.geometry import Camera, pixel_rays
from cloudaug.poses.scale import ransac_plane

ROAD_ROWS = 0.6           # the plane is fitted to the pixels below this fraction of the image height
ROAD_MAX_DEPTH = 15.0     # ... within this depth (m): the road just ahead
ROAD_MAX_TILT_DEG = 25.0  # its normal within this angle of the camera's down axis


def road_plane(depth: np.ndarray, camera: Camera, seed: int = 0,
               sample: int = 3000) -> tuple[np.ndarray, float] | None:
    """The road plane n·p = d (camera frame, n unit and pointing down, d > 0 the camera's
    height above it) in one (H, W) depth map: RANSAC over its lower image; None when no
    road-like plane is found."""
    H, W = depth.shape
    z = np.asarray(depth, np.float64)
    rows = np.arange(H)[:, None] >= ROAD_ROWS * H
    ok = rows & np.isfinite(z) & (z > 0) & (z < ROAD_MAX_DEPTH)
    idx = np.flatnonzero(ok)
    if len(idx) < 30:
        return None
    rng = np.random.default_rng(seed)
    if len(idx) > sample:
        idx = rng.choice(idx, sample, replace=False)
    P = pixel_rays(camera).reshape(-1, 3)[idx] * z.reshape(-1)[idx, None]
    fit = ransac_plane(P, rng, 200, 0.05, ROAD_MAX_TILT_DEG)
    return None if fit is None else (fit[0], fit[1])


def plane_depth(n: np.ndarray, d: float, camera: Camera) -> np.ndarray:
    """(H, W) z-depth at which each pixel's ray meets the plane n·p = d (inf where it does
    not, at and above the horizon)."""
    den = pixel_rays(camera) @ np.asarray(n, np.float64)
    with np.errstate(divide="ignore"):
        return np.where(den > 1e-9, d / den, np.inf)


def snap_to_road(depth: np.ndarray, mask: np.ndarray, camera: Camera, tol: float = 0.1,
                 seed: int = 0) -> np.ndarray:
    """A copy of one (H, W) depth map where every masked pixel takes the road plane's depth
    at the nearest row below it where the depth map lies on the plane (within tol x its
    depth) and still does further down: the bottom of the standing thing it belongs to.
    Unchanged when no road plane is found, and for masked pixels without such a row below."""
    depth = np.asarray(depth, np.float32)
    mask = np.asarray(mask, bool)
    if depth.shape != mask.shape or depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth {depth.shape}, mask {mask.shape} and camera "
                         f"{(camera.height, camera.width)} differ")
    out = depth.copy()
    plane = road_plane(depth, camera, seed=seed) if mask.any() else None
    if plane is None:
        return out
    road = plane_depth(*plane, camera)
    agrees = np.isfinite(road) & (np.abs(depth - road) < tol * road)
    H, W = depth.shape
    # A surface at one depth (a misread vehicle) agrees with the plane on the few rows where
    # the plane passes that depth; the road agrees on down. So a pixel counts as road when
    # the depth map also agrees lower down, where the plane is (1 - 3 tol) as deep (or at the
    # image's bottom row when that lies below it).
    rows = np.arange(H)
    lower = np.empty((H, W), np.int64)
    for c in range(W):
        # bottom up, the plane's depth rises (to inf at the horizon): the lowest row still
        # as deep as (1 - 3 tol) x this row's
        col = road[:, c]
        lower[:, c] = H - 1 - np.searchsorted(col[::-1], col * (1 - 3 * tol))
    lower = np.clip(np.maximum(lower, rows[:, None]), 0, H - 1)
    on_road = agrees & np.take_along_axis(agrees, lower, axis=0)
    below = np.full(W, -1)              # per column: the nearest on-road row below this row
    contact = np.full((H, W), -1)
    for r in range(H - 1, -1, -1):
        contact[r] = np.where(mask[r], below, -1)
        below = np.where(on_road[r], r, below)
    rr, cc = np.nonzero(contact >= 0)
    out[rr, cc] = road[contact[rr, cc], cc]
    return out
