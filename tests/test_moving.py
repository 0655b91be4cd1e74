"""The moving-object filter (cloudaug/moving.py) on analytic scenes: a camera driving along
its z axis past a ground plane, a wall and boxes that stand still or move."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.config import CloudsConfig, Config
from cloudaug.geometry import Camera
from cloudaug.moving import MovingFilter, moving_mask, pick_past

CAM = Camera.from_fov(640, 192, 90.0)   # the default frame size: the road is one surface within 20 m
GROUND_Y = 1.5          # the road, 1.5 m below the camera (camera y points down)
WALL_Z = 30.0           # a wall across the road, world z


def _render(cam_z: float, boxes: list[tuple[float, ...]], cam: Camera = CAM) -> np.ndarray:
    """z-depth from a camera at (0, 0, cam_z) looking along +z: the nearest of the ground,
    the wall and axis-aligned boxes (x0, x1, y0, y1, z0, z1) in world coordinates."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)   # z = 1
    t = np.full(u.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(d[..., 1] > 0, GROUND_Y / d[..., 1], np.inf)
        t = np.minimum(t, tg)
        t = np.minimum(t, WALL_Z - cam_z)
        o = np.array([0.0, 0.0, cam_z])
        for x0, x1, y0, y1, z0, z1 in boxes:
            lo = (np.array([x0, y0, z0]) - o) / d
            hi = (np.array([x1, y1, z1]) - o) / d
            tn = np.nanmax(np.minimum(lo, hi), axis=-1)
            tf = np.nanmin(np.maximum(lo, hi), axis=-1)
            t = np.where((tn <= tf) & (tn > 0), np.minimum(t, tn), t)
    return t.astype(np.float32)       # the ray's z component is 1: t is the z-depth


def _pose(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def _drive(box_at, frames: int = 10, step: float = 0.5):
    """Depth maps and poses of a camera moving `step` m per frame; box_at(k, cam_z) gives
    frame k's boxes."""
    zs = step * np.arange(frames)
    return [_render(z, box_at(k, z)) for k, z in enumerate(zs)], [_pose(z) for z in zs]


def _last_mask(depths, poses):
    f = MovingFilter(CAM)
    for d, T in zip(depths, poses):
        m = f.mask(d, T)
    return m


def _box_pixels(depth_with, depth_without):
    return depth_with < depth_without - 1e-3


def test_pick_past_takes_the_latest_frame_beyond_each_baseline():
    centres = np.array([[0, 0, z] for z in (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)], float)
    assert pick_past(centres, np.array([0, 0, 3.0]), (0.5, 1.0, 2.0, 4.0)) == [2, 4, 5]   # 4 m: none yet
    centres[4] = np.nan                                   # an unposed frame is never picked
    assert pick_past(centres, np.array([0, 0, 3.0]), (0.5, 1.0, 2.0, 4.0)) == [2, 3, 5]
    assert pick_past(np.zeros((0, 3)), np.zeros(3)) == []


def test_a_static_scene_keeps_every_pixel():
    box = (0.8, 2.8, -0.5, GROUND_Y, 12.0, 16.0)          # a parked car, right of the road
    depths, poses = _drive(lambda k, z: [box])
    assert not _last_mask(depths, poses).any()


@pytest.mark.parametrize("speed", [0.5, 1.0])         # m per frame: with the camera, faster
def test_a_car_ahead_that_drives_away_is_dropped(speed):
    """A car ahead at or above the camera's speed: every earlier view saw it nearer, the
    receding test finds it; what it drops besides is the road it just left."""
    def car(k, z):
        return [(-1.0, 1.0, 0.0, GROUND_Y - 0.2, 8.0 + speed * k, 12.0 + speed * k)]
    depths, poses = _drive(car)
    m = _last_mask(depths, poses)
    t, z = len(depths) - 1, poses[-1][2, 3]
    empty = _render(z, [])
    px = _box_pixels(depths[-1], empty)
    assert px.sum() > 50
    assert m[px].mean() > 0.95
    # the rest lies where the car was in the frames judged by (seen from now), give or take
    # the sampling step
    was = np.zeros_like(px)
    for k in range(t - 8, t):
        was |= _box_pixels(_render(z, car(k, 0.0)), empty)
    was = cv2.dilate(was.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert not (m & ~px & ~was).any()


def test_an_oncoming_car_is_dropped():
    def car(k, z):
        return [(-3.5, -1.5, 0.0, GROUND_Y - 0.2, 20.0 - 0.6 * k, 24.0 - 0.6 * k)]
    depths, poses = _drive(car)
    m = _last_mask(depths, poses)
    px = _box_pixels(depths[-1], _render(poses[-1][2, 3], []))
    assert px.sum() > 100
    assert m[px].mean() > 0.95


def test_noisy_depth_widens_the_tolerance():
    """Self-supervised depth disagrees with itself from frame to frame: with 6 % per-pixel
    noise (log-normal) a fixed 5 % tolerance drops 15 % of a static scene; the tolerance
    follows each pair's own spread, so few static pixels go (0.4 %) and the car still does."""
    rng = np.random.default_rng(0)

    def noisy(depths):
        return [(d * np.exp(rng.normal(0, 0.06, d.shape))).astype(np.float32) for d in depths]
    box = (0.8, 2.8, -0.5, GROUND_Y, 12.0, 16.0)
    depths, poses = _drive(lambda k, z: [box])
    assert _last_mask(noisy(depths), poses).mean() < 0.02

    def car(k, z):
        return [(-1.0, 1.0, 0.0, GROUND_Y - 0.2, 8.0 + 1.0 * k, 12.0 + 1.0 * k)]
    depths, poses = _drive(car)
    px = _box_pixels(depths[-1], _render(poses[-1][2, 3], []))
    assert _last_mask(noisy(depths), poses)[px].mean() > 0.9


def test_a_stopped_camera_judges_nothing():
    """No baseline: the earlier frames are not picked, nothing is dropped (the moving car
    too: documented)."""
    depths = [_render(0.0, [(-1.0, 1.0, 0.0, 1.3, 8.0 + 0.5 * k, 12.0 + 0.5 * k)]) for k in range(6)]
    assert not _last_mask(depths, [_pose(0.0)] * 6).any()


def test_moving_mask_checks_sizes():
    d = _render(0.0, [])
    with pytest.raises(ValueError, match="depth map is 640x10, the camera 640x192"):
        moving_mask(d, _pose(1.0), [(d[:10], _pose(0.0))], CAM)
    with pytest.raises(ValueError, match="depth map is 640x10"):
        MovingFilter(CAM).mask(d[:10], _pose(0.0))


def _car_drive():
    """A car ahead at the camera's speed over a textured frame (every pixel on an edge)."""
    depths, poses = _drive(lambda k, z: [(-1.0, 1.0, 0.0, GROUND_Y - 0.2, 8.0 + 0.5 * k, 12.0 + 0.5 * k)])
    rgb = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    rgb[::2, :] = 255
    rgb[:, ::2] = 255 - rgb[:, ::2]
    return depths, poses, rgb


def test_generation_and_run_time_drop_the_same_points(tmp_path):
    """edge_clouds (generate) and the Steerer (closed loop) build every frame's cloud with the
    same filter: same point counts, and the car's points gone from both."""
    from cloudaug.model.pointnet import PointNet, PointNetConfig
    from cloudaug.model.steerer import Steerer
    from cloudaug.pipeline import edge_clouds
    depths, poses, rgb = _car_drive()
    clouds = CloudsConfig(drop_moving=True, edge_filter=False, max_depth=20.0, num_points=1 << 16)
    cfg = replace(Config(), clouds=clouds)
    seq = type("Seq", (), {"images": [rgb] * len(depths), "camera": CAM, "__len__": lambda s: len(depths)})()
    _, sizes, share = edge_clouds(seq, np.stack(depths), cfg, tmp_path / "c.f32", progress=False,
                                      T_wc=np.stack(poses))
    off = replace(cfg, clouds=replace(clouds, drop_moving=False))
    _, off_sizes, off_share = edge_clouds(seq, np.stack(depths), off, tmp_path / "d.f32", progress=False)
    assert off_share is None and 0 < share < 0.2
    assert sizes[0] == off_sizes[0] and sizes[-1] < off_sizes[-1]
    st = Steerer(PointNet(PointNetConfig()), clouds, CAM, alpha=1.0, max_steer_rad=0.5,
                 num_points=clouds.num_points, depth_mode="gt")
    with pytest.raises(CloudaugError, match="T_wc"):
        st.cloud(rgb, depths[0])
    st.reset()
    n_run = [st.cloud(rgb, d, T)[1] for d, T in zip(depths, poses)]
    assert n_run == sizes
    pts = st.cloud(rgb, depths[-1], poses[-1])[0]
    on_car = (np.abs(pts[:, 0]) < 1.0) & (pts[:, 2] > 7.5) & (pts[:, 2] < 8.5) & (pts[:, 1] < GROUND_Y - 0.3)
    assert not on_car.any()


def test_future_frames_judge_the_first_frame_too(tmp_path):
    """The first frame has no past: the run-time (past-only) test keeps the car ahead in it;
    a recorded drive's later frames find it (clouds.moving_frames: past_and_future), and
    the two-sided generation keeps every static pixel of a static scene."""
    from cloudaug.moving import future_masks
    from cloudaug.pipeline import edge_clouds
    depths, poses, rgb = _car_drive()
    fut = future_masks(np.stack(depths), np.stack(poses), CAM)
    first = np.unpackbits(fut[0], axis=-1, count=CAM.width).astype(bool)
    px = _box_pixels(depths[0], _render(0.0, []))
    assert px.sum() > 100 and first[px].mean() > 0.95
    assert not np.unpackbits(fut[-1], axis=-1).any()          # the last frame has no future

    clouds = CloudsConfig(drop_moving=True, edge_filter=False, max_depth=20.0, num_points=1 << 16)
    seq = type("Seq", (), {"images": [rgb] * len(depths), "camera": CAM, "__len__": lambda s: len(depths)})()

    def sizes(moving_frames, d=depths):
        cfg = replace(Config(), clouds=replace(clouds, moving_frames=moving_frames))
        return edge_clouds(seq, np.stack(d), cfg, tmp_path / f"{moving_frames}{len(d)}.f32", progress=False,
                           T_wc=np.stack(poses))[1]
    past, both = sizes("past"), sizes("past_and_future")
    assert both[0] < past[0] - 0.9 * px.sum()
    assert all(b <= p for b, p in zip(both, past))
    static, _ = _drive(lambda k, z: [(0.8, 2.8, -0.5, GROUND_Y, 12.0, 16.0)])
    assert sizes("past_and_future", static) == sizes("past", static) == [int((d <= 20.0).sum()) for d in static]
