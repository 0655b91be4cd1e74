"""Unit tests of the pure parts of cloudaug.poses (no SfM): alignment, metrics, interpolation,
scale calibration, keyframes, pose files, failure messages."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cloudaug import CloudaugError
from cloudaug.config import PosesConfig
from cloudaug.geometry import Camera, make_T, rot_y
from cloudaug.poses import (align_sim3, apply_sim3, estimate_poses, interpolate_poses, path_length,
                            scale_from_camera_height, scale_from_speed, trajectory_metrics, umeyama)
from cloudaug.poses.keyframes import select_keyframes
from cloudaug.poses.pipeline import rotation_jumps
from cloudaug.poses.scale import camera_heights, scale_drift


def drive(n=60, step=0.8, turn=0.02, height=1.5):
    """A camera driving along a bend: OpenCV frame, y down, road plane at y = 0 (world y down)."""
    T = np.zeros((n, 4, 4))
    x = z = yaw = 0.0
    for i in range(n):
        T[i] = make_T(rot_y(yaw), (x, -height, z))
        yaw += turn if 15 < i < 45 else 0.0
        x += step * np.sin(yaw)
        z += step * np.cos(yaw)
    return T


def random_sim3(seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    return float(rng.uniform(0.2, 5.0)), R, rng.normal(size=3) * 10


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(50, 3))
    s, R, t = random_sim3(2)
    Q = s * P @ R.T + t
    s2, R2, t2 = umeyama(P, Q)
    assert s2 == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    s3, R3, _ = umeyama(P, Q, with_scale=False)
    assert s3 == 1.0 and abs(np.linalg.det(R3) - 1) < 1e-9


def test_metrics_zero_for_similar_trajectory():
    T_gt = drive()
    s, R, t = random_sim3(3)
    # T_est is the truth seen in another frame and scale: gt = s' R' est + t'
    T_est = apply_sim3(T_gt, 1.0 / s, R.T, -R.T @ t / s)
    m = trajectory_metrics(T_est, T_gt)
    assert m["ate_m"] < 1e-9 and m["rot_err_deg"] < 1e-5 and m["rpe_trans_m"] < 1e-9
    assert m["scale_error_pct"] == pytest.approx(100 * (s - 1), rel=1e-9)
    assert m["path_length_m"] == pytest.approx(path_length(T_gt))


def test_metrics_measure_errors():
    T_gt = drive()
    T_est = T_gt.copy()
    T_est[:, :3, 3] *= 1.02                       # 2 % too large -> alignment scale 1/1.02
    m = trajectory_metrics(T_est, T_gt)
    assert m["scale_error_pct"] == pytest.approx(100 * (1 / 1.02 - 1), abs=1e-6)
    assert m["ate_m"] < 1e-9
    T_est = T_gt.copy()
    T_est[30, :3, :3] = T_est[30, :3, :3] @ rot_y(np.radians(6.0))   # one bad rotation
    m = trajectory_metrics(T_est, T_gt)
    assert m["rot_err_max_deg"] == pytest.approx(6.0, abs=0.2)
    assert 0.05 < m["rot_err_deg"] < 0.3         # the global alignment shares out one outlier
    assert m["rot_err_sim3_deg"] == pytest.approx(6.0 / 60, abs=0.05)
    assert m["rpe_rot_deg"] > 0.1
    T_est = T_gt.copy()
    T_est[:, 0, 3] += 0.1 * np.sin(np.arange(60))  # lateral jitter
    m = trajectory_metrics(T_est, T_gt)
    assert 0.03 < m["ate_m"] < 0.1
    assert m["ate_pct_of_path"] == pytest.approx(100 * m["ate_m"] / m["path_length_m"])


def test_alignment_of_a_straight_drive_uses_orientations():
    T_gt = drive(turn=0.0)
    s, R, t = 2.0, Rotation.from_euler("xyz", [10, 40, -5], degrees=True).as_matrix(), np.array([1.0, 2, 3])
    T_est = apply_sim3(T_gt, 1 / s, R.T, -R.T @ t / s)
    s2, R2, t2 = align_sim3(T_est, T_gt)
    assert s2 == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    m = trajectory_metrics(T_est, T_gt)
    assert m["rot_err_deg"] < 1e-5 and m["ate_m"] < 1e-9


def test_metrics_reject_bad_shapes():
    with pytest.raises(ValueError):
        trajectory_metrics(np.zeros((5, 4, 4)), np.zeros((6, 4, 4)))


def test_interpolation_is_exact_on_a_screw_motion():
    # constant angular and linear velocity: slerp + linear centres reproduce it exactly
    # for the rotation and the centre's chord between keys.
    n = 21
    T = np.stack([make_T(rot_y(0.05 * i), (0.0, 0.0, 0.5 * i)) for i in range(n)])
    keys = np.arange(0, n, 4)
    ts = np.arange(n) * 0.1
    Ti = interpolate_poses(ts[keys], T[keys], ts)
    np.testing.assert_allclose(Ti, T, atol=1e-12)
    # extrapolation continues the last key pair's motion, and can be limited
    Te = interpolate_poses(ts[keys[:-1]], T[keys[:-1]], ts)
    np.testing.assert_allclose(Te[-1], T[-1], atol=1e-12)
    Tl = interpolate_poses(ts[:2], T[:2], ts, max_extrapolate=1.0)
    np.testing.assert_allclose(Tl[-1], T[2], atol=1e-12)


def test_interpolation_midpoint_rotation():
    T0 = make_T(np.eye(3), (0, 0, 0))
    T1 = make_T(rot_y(np.radians(30)), (2, 0, 0))
    Tm = interpolate_poses(np.array([0.0, 1.0]), np.stack([T0, T1]), np.array([0.5]))[0]
    np.testing.assert_allclose(Tm[:3, :3], rot_y(np.radians(15)), atol=1e-12)
    np.testing.assert_allclose(Tm[:3, 3], (1, 0, 0), atol=1e-12)
    with pytest.raises(ValueError):
        interpolate_poses(np.array([1.0, 0.0]), np.stack([T0, T1]), np.array([0.5]))


def road_points(T_wc, height=1.5, n=6000, seed=0):
    """Sparse 'SfM' points: the road plane (world y = 0) near the path, plus walls and clutter."""
    rng = np.random.default_rng(seed)
    c = T_wc[:, :3, 3]
    k = rng.integers(0, len(c), n)
    road = np.column_stack([c[k, 0] + rng.uniform(-5, 5, n), rng.normal(0, 0.01, n), c[k, 2] + rng.uniform(-2, 25, n)])
    walls = np.column_stack([c[k, 0] + rng.choice([-8, 8], n) + rng.normal(0, 0.05, n), rng.uniform(-8, 0, n),
                             c[k, 2] + rng.uniform(0, 25, n)])
    m = n // 5
    kc = k[:m]
    clutter = np.column_stack([c[kc, 0] + rng.uniform(-10, 10, m), rng.uniform(-5, 0.5, m),
                               c[kc, 2] + rng.uniform(0, 30, m)])
    return np.concatenate([road, walls, clutter])


def test_scale_from_camera_height():
    T = drive(height=1.5)
    P = road_points(T)
    s_true = 0.37                         # the model is 1/0.37 times too large... in model units
    T_model = T.copy()
    T_model[:, :3, 3] /= s_true
    s, info = scale_from_camera_height(T_model, P / s_true, camera_height_m=1.5)
    assert s == pytest.approx(s_true, rel=0.01)
    assert info["scale_method"] == "camera_height" and info["height_cameras_used"] >= 30
    h = camera_heights(T, P)
    assert np.nanmedian(h) == pytest.approx(1.5, rel=0.01)


def test_scale_drift_detects_a_shrunk_part_of_the_drive():
    T = drive(n=60)
    P = road_points(T)
    assert scale_drift(T, P) < 0.1
    # the first half of the model shrunk to a third (forward-motion collapse): its cameras
    # sit at a third of the height above the road seen from the unchanged second half
    T_bad = T.copy()
    c0 = T[30, :3, 3]
    T_bad[:30, :3, 3] = c0 + (T[:30, :3, 3] - c0) / 3.0
    T_bad[:30, 1, 3] = -0.5
    assert scale_drift(T_bad, P) > 0.25


def test_scale_from_camera_height_with_pitch():
    T = drive(height=1.6)
    T[:, :3, :3] = T[:, :3, :3] @ Rotation.from_euler("x", -4, degrees=True).as_matrix()  # pitched down
    P = road_points(T)
    s, _ = scale_from_camera_height(T, P, camera_height_m=1.6)
    assert s == pytest.approx(1.0, rel=0.01)


def test_scale_from_camera_height_fails_clearly_without_road():
    T = drive()
    P = road_points(T)
    P = P[P[:, 1] < -0.5]                 # no road points
    with pytest.raises(CloudaugError, match="camera height"):
        scale_from_camera_height(T, P, 1.5)


def test_scale_from_speed():
    T = drive(step=0.5)
    ts = np.arange(len(T)) * 0.1          # 5 m/s
    T_model = T.copy()
    T_model[:, :3, 3] *= 3.0
    s, info = scale_from_speed(T_model, ts, 5.0)
    assert s == pytest.approx(1 / 3.0, rel=1e-6)
    with pytest.raises(CloudaugError, match="speed_mps"):
        scale_from_speed(T, ts, None)


def test_rotation_jumps():
    T = drive()
    assert rotation_jumps(T) == []
    T[30, :3, :3] = T[30, :3, :3] @ rot_y(np.radians(8))
    assert 30 in rotation_jumps(T)


def textured(seed=0, h=120, w=200):
    rng = np.random.default_rng(seed)
    import cv2
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h * 2, w * 2)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return base


def test_keyframes_skip_a_standing_car():
    base = textured()
    shifts = [0, 0, 0, 0, 0, 3, 6, 9, 12, 12, 12, 12, 15, 18]   # stands, drives, stands, drives
    imgs = np.stack([np.repeat(base[40:160, 20 + s:220 + s, None], 3, axis=2) for s in shifts])
    keys, flow = select_keyframes(imgs, min_flow_px=2.0, max_gap=10)
    assert keys[0] == 0 and keys[-1] == len(imgs) - 1
    # while standing no new keyframe; each 3-px move makes one
    assert set(keys.tolist()) >= {5, 6, 7, 8, 12, 13}
    assert not set(keys.tolist()) & {1, 2, 3, 4, 9, 10, 11}
    assert flow[6] == pytest.approx(3.0, abs=0.3)
    keys_all, _ = select_keyframes(imgs, min_flow_px=0)
    assert len(keys_all) == len(imgs)


def fake_sequence(tmp_path: Path, images=None, n=8, gt=None):
    cam = Camera.from_fov(200, 120, 90.0)
    (tmp_path / "intrinsics.json").write_text('{"fx": 100, "fy": 100, "cx": 100, "cy": 60, "width": 200, "height": 120}')
    if gt is not None:
        from cloudaug.io.posefiles import write_kitti
        (tmp_path / "gt").mkdir(exist_ok=True)
        write_kitti(tmp_path / "gt" / "poses.txt", gt)
    imgs = images if images is not None else np.zeros((n, 120, 200, 3), np.uint8)
    return SimpleNamespace(name="fake", images=imgs, timestamps=np.arange(len(imgs)) * 0.1, camera=cam,
                           source=tmp_path, frame_names=[f"{i}.png" for i in range(len(imgs))],
                           frame_indices=np.arange(len(imgs)))


def test_pose_file_source_kitti_and_tum(tmp_path):
    from cloudaug.io.posefiles import write_kitti, write_tum
    T = drive(n=8)
    seq = fake_sequence(tmp_path, n=8, gt=T)
    write_kitti(tmp_path / "est.txt", T * np.array([1, 1, 1, 1.0]))
    r = estimate_poses(seq, PosesConfig(source=str(tmp_path / "est.txt")), tmp_path / "work", progress=False)
    np.testing.assert_allclose(r.T_wc, T)
    assert r.quality["mapper"] == "file" and r.quality["scale_factor"] == 1.0
    assert r.quality["ate_m"] < 1e-6           # gt/poses.txt beside the input is measured
    write_tum(tmp_path / "est_tum.txt", T, seq.timestamps)
    r = estimate_poses(seq, PosesConfig(source=str(tmp_path / "est_tum.txt"), scale="factor", scale_factor=2.0),
                       tmp_path / "work", progress=False)
    np.testing.assert_allclose(r.T_wc[:, :3, 3], 2 * T[:, :3, 3], atol=1e-6)
    assert r.quality["scale_method"] == "factor"
    with pytest.raises(CloudaugError, match="not found"):
        estimate_poses(seq, PosesConfig(source=str(tmp_path / "nope.txt")), tmp_path / "work", progress=False)


def test_bad_config_values(tmp_path):
    seq = fake_sequence(tmp_path)
    with pytest.raises(CloudaugError, match="poses.scale"):
        estimate_poses(seq, PosesConfig(scale="magic"), tmp_path / "w", progress=False)
    with pytest.raises(CloudaugError, match="poses.mapper"):
        estimate_poses(seq, PosesConfig(mapper="magic"), tmp_path / "w", progress=False)


def test_unregistrable_video_gives_one_clear_error(tmp_path):
    # Unrelated random textures: features but no consistent geometry -> no model.
    imgs = np.stack([np.repeat(textured(seed=i)[:120, :200, None], 3, axis=2) for i in range(8)])
    seq = fake_sequence(tmp_path, images=imgs)
    with pytest.raises(CloudaugError) as e:
        estimate_poses(seq, PosesConfig(keyframe_min_flow_px=0, max_features=500), tmp_path / "w", progress=False)
    msg = str(e.value)
    assert "keyframes registered in the largest model" in msg and "Try:" in msg and "global" in msg


class _Image:
    def __init__(self, name, has_pose=True):
        self.name, self.has_pose = name, has_pose


class _Model:
    """What drop_contained reads of a pycolmap Reconstruction: its images and their poses."""

    def __init__(self, names, unposed=()):
        self.images = {i: _Image(n) for i, n in enumerate(names)}
        self.images.update({len(names) + i: _Image(n, False) for i, n in enumerate(unposed)})


def test_models_inside_the_largest_are_dropped_and_fragments_kept():
    from cloudaug.poses.colmap import drop_contained
    largest = _Model([f"{i}.png" for i in range(300)])
    inside = _Model(["10.png", "11.png", "12.png"])
    # an unposed image outside the largest does not make a fragment: only registered ones count
    inside_unposed = _Model(["5.png", "6.png"], unposed=["400.png"])
    fragment = _Model(["299.png", "300.png", "301.png"])          # frames the largest lacks
    kept, dropped = drop_contained([largest, inside, fragment, inside_unposed])
    assert kept == [largest, fragment] and dropped == 2
    assert drop_contained([largest]) == ([largest], 0) and drop_contained([]) == ([], 0)
