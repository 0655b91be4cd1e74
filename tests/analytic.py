"""Analytic scenes for tests: a flat ground plane plus vertical posts, ray-cast exactly.

World frame: level cameras (OpenCV axes, y down) whose centres lie at world y = 0, with
the ground plane at world y = +h, so a camera is h metres above the ground.
"""
from __future__ import annotations

import numpy as np

from cloudaug.geometry import Camera, make_T, pixel_rays, rot_y


def level_pose(x: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """Camera at (x, 0, z) turned by yaw about the (down-pointing) y axis."""
    return make_T(rot_y(yaw), (x, 0.0, z))


def straight_drive(n: int, step: float = 0.5) -> np.ndarray:
    return np.stack([level_pose(0.0, i * step) for i in range(n)])


def circle_drive(n: int, radius: float, step: float = 0.5, right: bool = True) -> np.ndarray:
    """Drive along a circle of given radius, camera heading tangent to it.

    Starting at the origin heading +z; a right turn curves towards +x.
    """
    sgn = 1.0 if right else -1.0
    poses = []
    for i in range(n):
        th = i * step / radius
        x = sgn * radius * (1 - np.cos(th))
        z = radius * np.sin(th)
        poses.append(level_pose(x, z, yaw=sgn * th))
    return np.stack(poses)


def render_depth(T_wc: np.ndarray, cam: Camera, h: float = 1.5,
                 posts: list[tuple[float, float, float]] = ()) -> np.ndarray:
    """Exact z-depth of the ground plane (world y = h) and vertical cylinder posts
    (x, z, radius) seen from T_wc; 0 where a ray hits nothing (sky)."""
    rays_c = pixel_rays(cam).reshape(-1, 3)            # z = 1 in the camera frame
    R, c = T_wc[:3, :3], T_wc[:3, 3]
    d = rays_c @ R.T                                    # world directions, scaled so t = z-depth
    t = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = (h - c[1]) / d[:, 1]
    t = np.where((d[:, 1] > 1e-12) & (tg > 0), tg, t)
    for px, pz, r in posts:
        ox, oz = c[0] - px, c[2] - pz
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        bq = 2 * (ox * d[:, 0] + oz * d[:, 2])
        cq = ox ** 2 + oz ** 2 - r ** 2
        disc = bq ** 2 - 4 * a * cq
        with np.errstate(invalid="ignore", divide="ignore"):
            tp = (-bq - np.sqrt(disc)) / (2 * a)
        hit = (disc >= 0) & (tp > 0) & (tp < t)
        t = np.where(hit, tp, t)
    t = np.where(np.isfinite(t), t, 0.0)
    return t.reshape(cam.height, cam.width).astype(np.float32)
