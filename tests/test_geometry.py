import numpy as np
import pytest

from cloudaug.clouds import depth_to_cloud, edge_mask, frame_cloud, resample
from cloudaug.config import CloudsConfig
from cloudaug.geometry import (Camera, T_x, backproject, in_image, make_T, project, relative_pose,
                               rot_x, rot_y, rot_z, se3_inverse, transform_points)


def random_pose(rng):
    R = rot_z(rng.uniform(-3, 3)) @ rot_y(rng.uniform(-3, 3)) @ rot_x(rng.uniform(-3, 3))
    return make_T(R, rng.normal(size=3) * 10)


def test_se3_inverse_and_relative_pose_on_hand_built_poses():
    # B at (0,0,10) facing +z; A at (0,0,4), turned 90 deg left (yaw -pi/2 about down-y).
    T_wb = make_T(np.eye(3), (0, 0, 10))
    T_wa = make_T(rot_y(-np.pi / 2), (0, 0, 4))
    T_ba = relative_pose(T_wb, T_wa)
    # a point 1 m in front of A: A looks along world -x, so it sits at world (-1, 0, 4)
    p_a = np.array([[0.0, 0.0, 1.0]])
    p_w = transform_points(T_wa, p_a)
    np.testing.assert_allclose(p_w, [[-1.0, 0.0, 4.0]], atol=1e-12)
    # seen from B it is 6 m behind and 1 m to the left
    np.testing.assert_allclose(transform_points(T_ba, p_a), [[-1.0, 0.0, -6.0]], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(10):
        T = random_pose(rng)
        np.testing.assert_allclose(se3_inverse(T) @ T, np.eye(4), atol=1e-12)
        T2 = random_pose(rng)
        np.testing.assert_allclose(T @ relative_pose(T, T2), T2, atol=1e-9)


def test_lateral_shift_moves_camera_right_in_its_own_frame():
    T_wb = make_T(rot_y(np.pi / 2), (5, 0, 0))       # facing world +x... camera x = world -z
    C = T_wb @ T_x(2.0)
    np.testing.assert_allclose(C[:3, 3], [5, 0, -2], atol=1e-12)


def test_projection_roundtrip_and_image_bounds():
    cam = Camera.from_fov(640, 192, 90)
    assert cam.fx == pytest.approx(320.0)
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 50, (192, 640)).astype(np.float32)
    P = backproject(depth, cam)
    uv, z = project(P, cam.K)
    v, u = np.nonzero(depth > 0)
    np.testing.assert_allclose(uv[:, 0], u, atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], v, atol=1e-3)
    np.testing.assert_allclose(z, depth[v, u], rtol=1e-6)
    assert in_image(uv, cam.width, cam.height).all()
    off = np.array([[-0.6, 10], [639.6, 10], [10, 191.6], [np.nan, 3]])
    assert not in_image(off, cam.width, cam.height).any()
    _, zb = project(np.array([[0.0, 0.0, -1.0]]), cam.K)
    assert zb[0] < 0


def test_scaled_intrinsics():
    big = Camera.from_fov(1280, 384, 90)
    assert (big.cx, big.cy) == (639.5, 191.5)
    cam = big.scaled(640, 192)
    # the same field of view, principal point still at the image centre
    assert cam.fx == pytest.approx(320.0) and cam.fy == pytest.approx(320.0)
    assert (cam.cx, cam.cy) == pytest.approx((319.5, 95.5))
    # a pixel's ray is unchanged by the resize: big pixel (2u+0.5) ~ small pixel u
    u = 100.0
    assert (u - cam.cx) / cam.fx == pytest.approx((2 * u + 0.5 - big.cx) / big.fx)


def test_open3d_cloud_matches_inverse_K_backprojection_and_masks_invalid_depth():
    cam = Camera(np.array([[300.0, 0, 310.5], [0, 290.0, 97.25], [0, 0, 1]]), 640, 192)
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 40, (192, 640)).astype(np.float32)
    depth[0, :10] = np.nan
    depth[1, :10] = np.inf
    depth[2, :10] = -3.0
    depth[3, :10] = 0.0
    P = depth_to_cloud(depth, cam, max_depth=20.0)
    v, u = np.nonzero((depth > 0) & (depth <= 20.0) & np.isfinite(depth))
    z = depth[v, u]
    expect = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=1)
    assert P.shape == expect.shape
    np.testing.assert_allclose(P, expect, rtol=1e-5, atol=1e-5)
    assert np.isfinite(P).all() and (P[:, 2] > 0).all() and (P[:, 2] <= 20).all()
    # beyond 3 m is kept (Open3D's default depth_max would drop it)
    assert P[:, 2].max() > 19.0
    # same input -> same array (Open3D's own output order varies between runs)
    assert np.array_equal(P, depth_to_cloud(depth, cam, max_depth=20.0))


def test_edge_filter_keeps_only_edge_pixels():
    rgb = np.zeros((192, 640, 3), np.uint8)
    rgb[:, 320:] = 255                     # one vertical edge at u = 320
    cfg = CloudsConfig(dilation=1, blur=0)
    m = edge_mask(rgb, cfg)
    cols = np.nonzero(m.any(axis=0))[0]
    assert cols.min() >= 317 and cols.max() <= 322
    cam = Camera.from_fov(640, 192, 90)
    depth = np.full((192, 640), 10.0, np.float32)
    P = frame_cloud(depth, rgb, cam, cfg)
    u = P[:, 0] / P[:, 2] * cam.fx + cam.cx
    assert len(P) == m.sum() and np.all(np.abs(u - 319.5) < 4)
    far = frame_cloud(np.full((192, 640), 25.0, np.float32), rgb, cam, cfg)
    assert len(far) == 0                   # beyond max_depth = 20 m


def test_resample_exact_count_and_seeded():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    r1, n1 = resample(pts, 4, np.random.default_rng(5))
    r2, _ = resample(pts, 4, np.random.default_rng(5))
    assert r1.shape == (4, 3) and n1 == 10 and np.array_equal(r1, r2)
    assert len({tuple(p) for p in r1}) == 4         # subset without repeats
    up, n = resample(pts, 25, np.random.default_rng(0))
    assert up.shape == (25, 3) and n == 10
    assert {tuple(p) for p in up} == {tuple(p) for p in pts}  # all points kept
    z, n0 = resample(np.zeros((0, 3), np.float32), 8, np.random.default_rng(0))
    assert n0 == 0 and z.shape == (8, 3) and not z.any()


def test_ceiling_drops_points_above_the_camera_and_no_others():
    # a wall 10 m ahead, striped so every row has edges: pixel row v sees height -(v - cy) / fy * 10 above the camera
    cam = Camera.from_fov(640, 192, 90)
    rgb = np.zeros((192, 640, 3), np.uint8)
    rgb[:, ::2] = 255
    depth = np.full((192, 640), 10.0, np.float32)
    cfg = CloudsConfig(dilation=1, blur=0)
    full = frame_cloud(depth, rgb, cam, cfg)
    for ceiling in (0.5, -1.2):
        cut = frame_cloud(depth, rgb, cam, CloudsConfig(dilation=1, blur=0, ceiling_m=ceiling))
        v = np.arange(192)
        kept_rows = v[-(v - cam.cy) / cam.fy * 10.0 <= ceiling + 1e-4]
        assert len(cut) == (edge_mask(rgb, cfg)[kept_rows]).sum()
        assert cut[:, 1].min() >= -ceiling - 1e-4
        # what stays is exactly the full cloud's points at or below the ceiling
        np.testing.assert_array_equal(cut, full[-full[:, 1] <= ceiling])
        assert 0 < len(cut) < len(full)
