"""Windowed SfM (cloudaug/poses/windows.py): windows of a known trajectory, each in its own
random similarity frame and with noise, must join back into the truth up to one Sim(3);
the join errors must be the noise's; a bent window or a window that fails is an error
naming its frames. The pycolmap run on a simulator drive is slow (marked)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cloudaug import CloudaugError
from cloudaug.config import PosesConfig, load_config
from cloudaug.poses.metrics import apply_sim3, trajectory_metrics
from cloudaug.poses.windows import (anchor_scale, fit_join, join_windows, run_windowed_sfm, use_windows,
                                   window_ranges)


def drive(F: int = 200, step: float = 0.5, curve: float = 0.02, seed: int = 0) -> np.ndarray:
    """Camera-to-world poses (OpenCV camera, z-up world) along a road with bends."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(curve * np.sin(np.arange(F) / 15.0) + 0.002 * rng.standard_normal(F))
    c = np.cumsum(np.stack([np.cos(heading), np.sin(heading), np.zeros(F)], 1) * step, axis=0)
    c[:, 2] = 1.5 + 0.05 * np.sin(np.arange(F) / 20.0)
    T = np.tile(np.eye(4), (F, 1, 1))
    for i in range(F):
        f = np.array([np.cos(heading[i]), np.sin(heading[i]), 0.0])
        d = np.array([0.0, 0.0, -1.0])
        T[i, :3, :3] = np.stack([np.cross(d, f), d, f], 1)     # columns: right, down, forward
        T[i, :3, 3] = c[i]
    return T


def random_sim3(rng) -> tuple[float, np.ndarray, np.ndarray]:
    return float(np.exp(rng.uniform(-1.5, 1.5))), Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 20, 3)


def windows_of(T: np.ndarray, ranges, rng, sigma: float = 0.0, rot_sigma_deg: float = 0.0) -> list[dict]:
    """Each window of the truth in a frame of its own (random Sim(3)), with centre noise
    sigma (truth metres, per axis) and orientation noise."""
    out = []
    for lo, hi in ranges:
        s, R, t = random_sim3(rng)
        W = T[lo:hi].copy()
        W[:, :3, 3] += rng.normal(0, sigma, (hi - lo, 3))
        if rot_sigma_deg:
            dR = Rotation.from_rotvec(np.radians(rot_sigma_deg) * rng.standard_normal((hi - lo, 3))).as_matrix()
            W[:, :3, :3] = dR @ W[:, :3, :3]
        W = apply_sim3(W, s, R, t)
        out.append({lo + i: W[i] for i in range(hi - lo)})
    return out


def test_window_ranges_cover_overlap_and_merge_a_short_tail():
    assert window_ranges(40, 50, 15) == [(0, 40)]
    r = window_ranges(120, 50, 15)
    assert r == [(0, 50), (35, 85), (70, 120)]
    for n, w, o in [(1000, 200, 40), (333, 50, 15), (101, 40, 10), (3000, 300, 30)]:
        r = window_ranges(n, w, o)
        assert r[0][0] == 0 and r[-1][1] == n
        for (a0, b0), (a1, b1) in zip(r, r[1:]):
            assert b0 - a1 >= o and a1 > a0                  # consecutive windows share >= overlap
        assert all(b - a >= w // 2 for a, b in r) and all(b - a <= w + w // 2 for a, b in r)
    with pytest.raises(CloudaugError, match="window_overlap"):
        window_ranges(100, 20, 15)
    assert not use_windows(PosesConfig(), 5000)                 # off by default: one model
    assert use_windows(PosesConfig(window_frames=100), 101) and not use_windows(PosesConfig(window_frames=100), 100)


def test_new_options_keep_the_config_hash():
    base = load_config()
    assert load_config(values={"poses.window_overlap": 15}).hash() == base.hash()
    assert load_config(values={"poses.window_frames": 300}).hash() != base.hash()


@pytest.mark.parametrize("curve", [0.02, 0.0])        # bends, and a straight road (collinear centres)
def test_joined_windows_match_the_truth_up_to_one_sim3(curve):
    rng = np.random.default_rng(1)
    T = drive(260, curve=curve)
    ranges = window_ranges(len(T), 60, 15)
    sigma = 0.01                                            # 1 cm per axis: a sound SfM window
    models = windows_of(T, ranges, rng, sigma=sigma, rot_sigma_deg=0.05)
    poses, joins, sims = join_windows(models, max_error_pct=1.0)
    assert sorted(poses) == list(range(len(T)))
    T_est = np.stack([poses[i] for i in range(len(T))])
    m = trajectory_metrics(T_est, T)
    # the truth is recovered up to one Sim(3): what is left is the noise, and the joins'
    # rotation and scale errors, which accumulate but stay small over 5 joins
    assert m["ate_m"] < 0.1 and m["ate_pct_of_path"] < 0.1, m
    assert m["rot_err_deg"] < 0.2, m
    assert len(joins) == len(ranges) - 1
    for j in joins:
        # shared centres of two copies with independent noise differ by ~sqrt(2 * 3) sigma (3D)
        rms_m = j["rms"] * m["align_scale"]
        assert 1.2 * sigma < rms_m < 3.5 * sigma, j
        assert j["shared_frames"] == 15 and j["rms_pct_of_window_path"] < 0.2


def test_a_wrong_shared_frame_is_dropped_from_the_fit():
    rng = np.random.default_rng(2)
    T = drive(120)
    ranges = window_ranges(len(T), 60, 15)
    models = windows_of(T, ranges, rng, sigma=0.005)
    f = ranges[1][0] + 3                                   # one shared frame far off in window 1
    models[1][f] = models[1][f].copy()
    models[1][f][:3, 3] += 5.0 * np.linalg.norm(models[1][f + 1][:3, 3] - models[1][f][:3, 3])
    poses, joins, _ = join_windows(models)
    assert joins[0]["outliers"] >= 1
    assert joins[0]["rms_inliers"] < 0.2 * joins[0]["rms"]         # the rms reports it, the fit ignores it
    others = [i for i in range(len(T)) if i != f]
    m = trajectory_metrics(np.stack([poses[i] for i in others]), T[others])
    assert m["ate_pct_of_path"] < 0.05, m


def test_fit_join_is_exact_without_noise():
    rng = np.random.default_rng(3)
    T = drive(30)
    s, R, t = random_sim3(rng)
    fit = fit_join(apply_sim3(T, s, R, t), T)
    assert abs(fit["s"] * s - 1) < 1e-9 and fit["rms"] < 1e-9
    np.testing.assert_allclose(fit["R"], R.T, atol=1e-9)


def test_a_bent_window_is_an_error_naming_its_frames():
    rng = np.random.default_rng(4)
    T = drive(200)
    ranges = window_ranges(len(T), 60, 15)
    models = windows_of(T, ranges, rng, sigma=0.005)
    # window 2 breaks inside its overlap with window 1: its first frames turned by 10 degrees
    lo = ranges[2][0]
    R = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    piv = models[2][lo + 8][:3, 3]
    for f in range(lo, lo + 8):
        models[2][f] = models[2][f].copy()
        models[2][f][:3, 3] = R @ (models[2][f][:3, 3] - piv) + piv
    with pytest.raises(CloudaugError) as e:
        join_windows(models, [(a, b - 1) for a, b in ranges], max_error_pct=0.5)
    msg = str(e.value)
    assert f"frames {ranges[2][0]}-{ranges[2][1] - 1}" in msg and "window_max_join_error_pct" in msg, msg
    models[2] = {f: T for f, T in models[2].items() if f >= ranges[1][1] - 2}   # shares 2 frames only
    with pytest.raises(CloudaugError, match="share only 2 registered"):
        join_windows(models)


def test_scale_drift_of_the_joins_is_taken_out_by_the_camera_height():
    """A chained trajectory whose scale drifts by 8 % along the drive (what compounding
    join-scale errors do), windows that each see the road 1.5 m below the camera in their
    own units: anchor_scale must bring the steps back to one scale."""
    rng = np.random.default_rng(6)
    T = drive(300)
    T[:, 2, 3] = 1.5                                        # the camera rides 1.5 m above the road
    F = len(T)
    ranges = window_ranges(F, 60, 15)
    drift = np.linspace(1.0, 1.08, F)                       # chain units per metre along the drive
    c = T[:, :3, 3]
    chain = T.copy()
    chain[1:, :3, 3] = c[0] + np.cumsum(np.diff(c, axis=0) * drift[1:, None], axis=0)
    models, points, sims = [], [], []
    for lo, hi in ranges:
        a, R, t = random_sim3(rng)
        models.append({i: apply_sim3(T[i:i + 1], a, R, t)[0] for i in range(lo, hi)})
        # the road (z = 0 in the truth) ahead of each camera: 3-15 m ahead, 1.2 m to either side
        P = []
        for i in range(lo, hi, 2):
            fwd, right = T[i, :3, 2], T[i, :3, 0]
            u, v = rng.uniform(3, 15, 20), rng.uniform(-1.2, 1.2, 20)
            q = c[i] + u[:, None] * fwd + v[:, None] * right
            q[:, 2] = 0.0
            P.append(q)
        P = np.concatenate(P)
        points.append(a * P @ R.T + t)
        j = (lo + hi) // 2
        d = drift[j]
        s_k, R_k = d / a, R.T
        sims.append((s_k, R_k, chain[j, :3, 3] - s_k * R_k @ (a * R @ c[j] + t)))
    frames = np.arange(F)
    before = trajectory_metrics(chain, T)
    out, new_points, info = anchor_scale(frames, chain, models, points, sims)
    after = trajectory_metrics(out, T)
    assert before["ate_pct_of_path"] > 0.25 and after["ate_pct_of_path"] < 0.4 * before["ate_pct_of_path"], \
        (before, after)
    g = np.asarray(info["factors"])
    d_centres = np.array([drift[(lo + hi) // 2] for lo, hi in ranges])
    np.testing.assert_allclose(g * d_centres / np.median(g * d_centres), 1.0, atol=0.01)   # g ~ 1 / drift
    np.testing.assert_allclose(out[:, :3, :3], chain[:, :3, :3])                           # orientations kept
    assert len(new_points) == len(points) and info["windows_without_road"] == []


class FakeSequence:
    def __init__(self, F):
        self.images = np.zeros((F, 4, 4, 3), np.uint8)
        self.timestamps = np.arange(F) * 0.1


def test_run_windowed_sfm_joins_window_models_and_names_a_failed_window(monkeypatch, tmp_path):
    """The windowed path with pycolmap replaced by the truth in a random frame per window:
    one trajectory, the quality figures per window and join, and a failing window named."""
    import cloudaug.poses.pipeline as pp
    T = drive(150)
    rng = np.random.default_rng(5)
    calls = []

    def fake_sfm(sequence, cfg, root, keys, refine, seed, progress, timings, times=None):
        calls.append((root.name, int(keys[0]), int(keys[-1])))
        if int(keys[0]) == 90 and getattr(cfg, "_fail", False):
            raise CloudaugError("camera pose estimation failed: 3 of 60 keyframes registered")
        s, R, t = random_sim3(rng)
        W = apply_sim3(T[keys] + 0.0, s, R, t)
        W[:, :3, 3] += rng.normal(0, 0.003 * s, (len(keys), 3))
        pts = s * (T[keys, :3, 3] + np.array([0, 0, -1.5])) @ R.T + t
        timings.update(features_s=1.0, matching_s=1.0, mapping_s=1.0)
        return {"mapper": "incremental", "num_models": 1, "attempts": [{"mapper": "incremental"}],
                "checks": {"problems": [], "two_view": {"pairs": 10, "median_deg": 0.1, "bad_ratio": 0.0,
                                                         "bad_frames": []}},
                "mean_reproj_error_px": 0.5, "mean_track_length": 5.0, "num_points3D": len(pts),
                "camera": {}, "poses": {int(k): W[i] for i, k in enumerate(keys)}, "points": pts}

    monkeypatch.setattr(pp, "_run_sfm", fake_sfm)
    cfg = PosesConfig(window_frames=60, window_overlap=15)
    (tmp_path / "windows" / "stale-window").mkdir(parents=True)
    timings = {}
    out = run_windowed_sfm(FakeSequence(150), cfg, tmp_path, np.arange(150), False, 0, False, timings)
    assert [c[1:] for c in calls] == [(0, 59), (45, 104), (90, 149)]
    assert not (tmp_path / "windows" / "stale-window").exists()      # another windowing's folder
    assert {c[0] for c in calls} == {"000000-000059", "000045-000104", "000090-000149"}
    m = trajectory_metrics(np.stack([out["poses"][i] for i in range(150)]), T)
    assert m["ate_pct_of_path"] < 0.05 and len(out["points"]) == 180
    np.testing.assert_array_equal(np.unique(out["point_spans"], axis=0), [[0, 59], [45, 104], [90, 149]])
    w = out["windows"]
    assert w["count"] == 3 and len(w["joins"]) == 2 and [x["frames"] for x in w["windows"]] == [[0, 59], [45, 104],
                                                                                                  [90, 149]]
    assert timings["features_s"] == 3.0 and out["checks"]["problems"] == []
    import json
    json.dumps(w)                                  # goes into the dataset's quality report as is
    object.__setattr__(cfg, "_fail", True)
    with pytest.raises(CloudaugError, match=r"window 2 of 3 \(frames 90-149\): camera pose estimation failed"):
        run_windowed_sfm(FakeSequence(150), cfg, tmp_path, np.arange(150), False, 0, False, {})


@pytest.mark.slow
def test_windowed_sfm_on_a_simulator_drive(tmp_path):
    """pycolmap on a 120-frame simulator drive in windows of 50 (overlap 15) against the
    simulator's truth: one trajectory, every frame, small ATE, join errors reported."""
    sim = pytest.importorskip("cloudaug.sim")
    from cloudaug.config import FramesConfig
    from cloudaug.io.frames import load_sequence
    from cloudaug.poses import estimate_poses
    drive_dir = tmp_path / "town01_120"
    sim.record_drive(drive_dir, town="town01", frames=120, seed=0)
    seq = load_sequence(drive_dir, FramesConfig())
    cfg = PosesConfig(num_threads=1, window_frames=50, window_overlap=15)
    res = estimate_poses(seq, cfg, tmp_path / "work", progress=False)
    q = res.quality
    assert res.T_wc.shape == (120, 4, 4)
    assert q["registered_ratio"] >= 0.98
    w = q["windows"]
    assert w["count"] == 3 and len(w["joins"]) == 2
    for j in w["joins"]:
        assert j["rms_m"] < 0.05 and j["rms_pct_of_window_path"] < 0.3, j
    assert q["ate_pct_of_path"] <= 0.3 and abs(q["scale_error_pct"]) <= 3.0, q["gt"]
    assert (tmp_path / "work" / "poses" / "windows" / "000035-000084" / "database.db").is_file()
    res2 = estimate_poses(seq, cfg, tmp_path / "work", progress=False)        # resumed from the windows' caches
    np.testing.assert_array_equal(res2.T_wc, res.T_wc)
    assert {res2.quality["timings"][k] for k in ("features_s", "matching_s", "mapping_s")} == {0.0}


def test_window_tasks_run_on_ray_from_inside_a_ray_task():
    """A drive's task (holding one of 2 CPUs) maps its windows through current_executor:
    they must go to the same Ray and finish while both drive tasks wait (a blocked task
    gives its CPU back), not deadlock or fall back to running in the drive's process."""
    pytest.importorskip("ray")
    from cloudaug.executor import current_executor, make_executor

    def window(k, drive):
        import os
        return drive * 100 + k, os.getpid()

    def drive_task(d, _shared):
        import os
        from cloudaug.executor import current_executor as cur
        ex = cur(progress=False)
        return ex.name, os.getpid(), ex.map(window, [0, 1, 2], d)

    ex = make_executor("ray", num_cpus=2, progress=False)
    try:
        assert current_executor() is ex                     # in the driver: the run's own executor
        out = ex.map(drive_task, [1, 2])
    finally:
        ex.close()
    assert current_executor().name == "local"               # closed: back to this process
    for d, (name, pid, wins) in zip([1, 2], out):
        assert name == "ray" and [w for w, _ in wins] == [d * 100, d * 100 + 1, d * 100 + 2]


def two_laps_in_windows(lap_shift_z: float, scale_last: float = 1.0):
    """A 60 m circle driven twice (400 frames, 4 windows of 100), the camera 1.5 m above
    its road; each window's cameras and road points shifted up by `lap_shift_z` per lap
    (the drift between two passes of one place), the last window's scaled by `scale_last`
    about its first camera. Returns (T, points, point_spans)."""
    F, R_m = 400, 30.0
    a = np.arange(F) * (4 * np.pi / F)
    T = np.tile(np.eye(4), (F, 1, 1))
    rng = np.random.default_rng(3)
    pts, spans = [], []
    for i in range(F):
        f = np.array([-np.sin(a[i]), np.cos(a[i]), 0.0])
        d = np.array([0.0, 0.0, -1.0])
        T[i, :3, :3] = np.stack([np.cross(d, f), d, f], 1)
        T[i, :3, 3] = [R_m * np.cos(a[i]), R_m * np.sin(a[i]), 1.5 + lap_shift_z * (i // 200)]
    for lo in range(0, F, 100):
        P = []
        for i in range(lo, lo + 100, 2):     # the road 3-15 m ahead, 1.2 m to either side
            u, v = rng.uniform(3, 15, 20), rng.uniform(-1.2, 1.2, 20)
            q = T[i, :3, 3] + u[:, None] * T[i, :3, 2] + v[:, None] * T[i, :3, 0]
            q[:, 2] = T[i, 2, 3] - 1.5
            P.append(q)
        P = np.concatenate(P)
        if lo == F - 100 and scale_last != 1.0:
            c0 = T[lo, :3, 3].copy()
            P = c0 + scale_last * (P - c0)
            T[lo:, :3, 3] = c0 + scale_last * (T[lo:, :3, 3] - c0)
        pts.append(P)
        spans.append(np.tile([lo, lo + 99], (len(P), 1)))
    return T, np.concatenate(pts), np.concatenate(spans)


def test_scale_drift_of_a_drive_that_passes_twice_uses_each_pass_own_points():
    """Two laps 0.8 m apart in height (each lap consistent in itself): with every point,
    the road under a camera mixes both passes and the check cries drift; with each
    window's own points it reads one height. A window at 1.5x scale is still found."""
    from cloudaug.poses.scale import camera_heights, scale_drift, scale_from_camera_height
    T, P, spans = two_laps_in_windows(0.8)
    assert scale_drift(T, P) > 0.25                                # the false alarm of a 3,000-frame tour
    assert scale_drift(T, P, point_spans=spans) < 0.05
    np.testing.assert_allclose(camera_heights(T, P, num_cameras=8, point_spans=spans), 1.5, atol=0.05)
    T2 = T.copy()
    T2[:, :3, 3] *= 2.0                                           # the model at twice the metric scale
    s, _ = scale_from_camera_height(T2, P * 2.0, 1.5, point_spans=spans)
    assert s == pytest.approx(0.5, rel=0.03)
    T, P, spans = two_laps_in_windows(0.8, scale_last=1.5)
    assert scale_drift(T, P, point_spans=spans) > 0.25
    # the cameras given by frame number: the last window's cameras alone read 1.5 x 1.5 m
    last = np.arange(300, 400)
    np.testing.assert_allclose(camera_heights(T[last], P, num_cameras=5, point_spans=spans, cam_frames=last),
                               2.25, atol=0.08)
