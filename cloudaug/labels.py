"""Labels: the look-ahead target on the reference trajectory, Δx and steering δ.

The target is the reference camera a fixed *path distance* ahead of the base frame (not a
frame count), so speed changes and dropped frames do not move it. Δx is the target's
x coordinate in the synthetic camera C's frame (> 0: target to the right); δ = atan(α·Δx).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloudaug.geometry import se3_inverse


def pursuit_curvature_gain(lookahead_m: float, camera_ahead_m: float = 0.0) -> float:
    """g in κ = g·Δx: the curvature (1/m) of the path that keeps a car on the reference
    when the label's target is `lookahead_m` of path ahead of a camera `camera_ahead_m` in
    front of the rear axle (the point a car turns about). On a circle of radius R the
    camera's heading is the rear axle's tangent, turned by a/R from its own path's
    tangent, so it sees the target at Δx ≈ (L²/2 + a·L)/R: g = 2/(L² + 2aL). With a = 0
    this is pure pursuit, 2/L². Ignoring a (the camera ahead of the axle) oversteers: by
    (L² + 2aL)/L², 1.5x for a car's a = 1.25 m and L = 5 m, and the car cuts every bend
    (docs/architecture.md)."""
    return 2.0 / (lookahead_m ** 2 + 2.0 * camera_ahead_m * lookahead_m)


def pure_pursuit_alpha(wheelbase_m: float, lookahead_m: float, camera_ahead_m: float = 0.0) -> float:
    """α for δ = atan(α·Δx) that steers a car of wheelbase W along the reference:
    δ = atan(W·κ), κ = pursuit_curvature_gain(L, a)·Δx (a = 0: pure pursuit, 2W/L²)."""
    return wheelbase_m * pursuit_curvature_gain(lookahead_m, camera_ahead_m)


def steering_from_dx(dx: np.ndarray, alpha: float, max_steer: float | None = None) -> np.ndarray:
    delta = np.arctan(alpha * np.asarray(dx, dtype=np.float64))
    if max_steer is not None:
        delta = np.clip(delta, -max_steer, max_steer)
    return delta


def path_arclength(T_wc: np.ndarray) -> np.ndarray:
    """Cumulative distance (m) along the camera centres, 0 at the first frame."""
    c = T_wc[:, :3, 3]
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


@dataclass
class LookaheadTargets:
    """Per base frame: the world position of its target and whether one exists."""

    position_w: np.ndarray   # (F, 3); nan where there is no target
    valid: np.ndarray        # (F,) bool


def lookahead_targets(T_wc: np.ndarray, lookahead_m: float) -> LookaheadTargets:
    """The point on the reference path (camera centres, piecewise linear) `lookahead_m`
    of path length ahead of each frame. Frames too close to the end get no target."""
    c = T_wc[:, :3, 3]
    s = path_arclength(T_wc)
    want = s + lookahead_m
    valid = want <= s[-1] + 1e-9
    pos = np.full((len(c), 3), np.nan)
    if valid.any():
        j = np.clip(np.searchsorted(s, want[valid], side="right") - 1, 0, len(s) - 2)
        seg = s[j + 1] - s[j]
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(seg > 0, (want[valid] - s[j]) / seg, 0.0)
        t = np.clip(t, 0.0, 1.0)[:, None]
        pos[valid] = c[j] * (1 - t) + c[j + 1] * t
    return LookaheadTargets(pos, valid)


def delta_x(T_wc_camera: np.ndarray, target_w: np.ndarray) -> float:
    """x coordinate (m) of a world point in a camera's frame."""
    T_cw = se3_inverse(T_wc_camera)
    return float(T_cw[0, :3] @ target_w + T_cw[0, 3])


def delta_x_for_offsets(T_wb: np.ndarray, T_bc: np.ndarray, target_w: np.ndarray) -> np.ndarray:
    """Δx for one base pose and a stack (K, 4, 4) of relative motions T_BC."""
    T_wc = T_wb[None] @ T_bc
    T_cw = se3_inverse(T_wc)
    return T_cw[:, 0, :3] @ target_w + T_cw[:, 0, 3]
