"""Poses the pipeline's own checks flag are never written (remedies, then an error), and
keyframes by parallax with stops (issue 16).

The fast tests replace the pycolmap stage (`pipeline._run_sfm`) by a stand-in that returns
the true poses of a synthetic drive at the keyframes asked for, flagged or not, so the
keyframe choice, the remedies and the assembly of every frame's pose are judged against
that truth; the slow test runs pycolmap on a simulator drive with dropped frames.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.config import PosesConfig
from cloudaug.poses import pipeline as pp
from cloudaug.poses.keyframes import select_keyframes, stop_segments, stops_from_poses
from cloudaug.poses.pipeline import translation_jumps

FPS = 10.0


def texture(seed=0, h=120, w=600):
    import cv2
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def drive_with_stop(n_before=10, n_stop=20, n_after=10, px_per_m=3.0, seed=0):
    """Positions along x (1 m a frame, standing for n_stop frames), true poses and frames: a
    texture crop that shifts 3 px a metre, with sensor noise (so a stop is not bit-identical)."""
    x = np.r_[np.arange(n_before + 1), np.full(n_stop - 1, n_before), n_before + np.arange(1, n_after + 1)]
    x = x.astype(np.float64)
    F = len(x)
    T = np.tile(np.eye(4), (F, 1, 1))
    T[:, 0, 3] = x
    base = texture(seed)
    rng = np.random.default_rng(seed + 1)
    imgs = []
    for xi in x:
        s = int(round(xi * px_per_m))
        crop = base[:, s:s + 200].astype(np.int16) + rng.integers(-2, 3, (120, 200))
        imgs.append(np.repeat(np.clip(crop, 0, 255).astype(np.uint8)[:, :, None], 3, axis=2))
    return x, T, np.stack(imgs)


def fake_sequence(tmp_path, images):
    from cloudaug.geometry import Camera
    (tmp_path / "intrinsics.json").write_text('{"fx": 100, "fy": 100, "cx": 99.5, "cy": 59.5, "width": 200, '
                                              '"height": 120}')
    return SimpleNamespace(name="fake", images=images, timestamps=np.arange(len(images)) / FPS,
                           camera=Camera.from_fov(200, 120, 90.0), source=tmp_path,
                           frame_names=[f"{i}.png" for i in range(len(images))], frame_indices=np.arange(len(images)))


def stand_in_sfm(T_true, flagged, calls, camera=lambda sequence, refine: {}):
    """A `_run_sfm` that 'registers' every keyframe at its true pose; `flagged(call)` says
    whether the model checks flag this attempt, `camera` what the model's camera is."""
    def run(sequence, cfg, root, keys, refine, seed, progress, timings, times=None):
        k = len(calls)
        calls.append({"min_flow": cfg.keyframe_min_flow_px, "parallax": cfg.keyframe_min_parallax_px,
                      "refine": refine, "keys": np.asarray(keys).tolist(), "root": root})
        problems = ["abrupt speed change at frames [20]"] if flagged(k) else []
        checks = {"problems": problems, "rotation_jumps": [], "translation_jumps": [20] if problems else [],
                  "two_view": {"median_deg": 0.1, "bad_ratio": 0.0}, "height_drift": 0.05}
        att = [{"mapper": m, "registered": len(keys), "num_models": 1, "model_sizes": [len(keys)],
                "mean_reproj_error_px": 0.3, "problems": problems, "seconds": 0.0}
               for m in (("incremental", "global") if problems and cfg.fallback else ("incremental",))]
        return {"mapper": att[-1]["mapper"], "num_models": 1, "attempts": att, "checks": checks,
                "mean_reproj_error_px": 0.3, "mean_track_length": 3.0, "num_points3D": 0,
                "camera": camera(sequence, refine),
                "poses": {int(i): T_true[int(i)] for i in keys}, "points": np.zeros((0, 3))}
    return run


def test_keyframes_by_parallax_skip_a_stop_and_its_forced_gap_keys():
    x, _, imgs = drive_with_stop()
    stop = set(range(11, 30))
    old, _ = select_keyframes(imgs, min_flow_px=2.0, max_gap=5)
    assert set(old.tolist()) & stop                       # frame count forces keyframes at zero baseline
    keys, flow = select_keyframes(imgs, min_flow_px=2.0, max_gap=5, min_parallax_px=1.0)
    assert not set(keys.tolist()) & stop
    assert set(range(0, 11)) | set(range(30, 40)) <= set(keys.tolist())   # every 3-px move is one
    stopped, clock = stop_segments(imgs, np.arange(len(imgs)) / FPS)
    assert np.flatnonzero(stopped).tolist() == sorted(stop)
    assert np.all(clock[11:30] == clock[10])              # the clock stands still while the car does
    assert clock[30] - clock[10] == pytest.approx(0.1)
    # millimetre baselines: 0.3 px a frame is slow motion, not a stop, and never a keyframe by count
    base = texture(3).astype(np.float32)
    import cv2
    frames = []
    for k in range(31):                                   # a sub-pixel shift of 0.3 px a frame
        M = np.float32([[1, 0, -0.3 * k], [0, 1, 0]])
        g = cv2.warpAffine(base, M, (600, 120), flags=cv2.INTER_CUBIC)[:, 40:240]
        frames.append(np.repeat(np.clip(g, 0, 255).astype(np.uint8)[:, :, None], 3, 2))
    frames = np.stack(frames)
    keys, flow = select_keyframes(frames, min_flow_px=2.0, max_gap=3, min_parallax_px=1.0)
    assert np.all(np.diff(keys) >= 4)                     # >= 1 px of parallax between keyframes
    stopped, _ = stop_segments(frames, np.arange(len(frames)) / 30.0)
    assert not stopped.any()


def test_stops_from_a_pose_file_with_gps_like_jitter():
    """Poses that stand still (within 5 mm of jitter, 1 m steps when moving) for 1.9 s are a
    stop: every frame of it but the first; a 0.5-s halt is not, nor is slow steady motion."""
    x, T, _ = drive_with_stop()
    rng = np.random.default_rng(0)
    T = T.copy()
    T[:, :3, 3] += rng.normal(0, 0.005, (len(T), 3))
    t = np.arange(len(T)) / FPS
    assert np.flatnonzero(stops_from_poses(T, t)).tolist() == list(range(11, 30))
    assert not stops_from_poses(T[:16], t[:16]).any()           # 0.5 s standing: a halt, kept
    slow = np.tile(np.eye(4), (40, 1, 1))
    slow[:, 0, 3] = np.arange(40) * 0.05                          # steady 0.05 m a frame
    assert not stops_from_poses(slow, np.arange(40) / FPS).any()


def test_speed_check_with_the_moving_clock_does_not_flag_a_stop():
    x, T, imgs = drive_with_stop()
    keys = np.r_[0:11, 30:40]
    t = np.arange(len(x)) / FPS
    assert translation_jumps(T[keys], t[keys]) == [11]   # 1 m in 2 s among 1 m in 0.1 s
    _, clock = stop_segments(imgs, t)
    assert translation_jumps(T[keys], clock[keys]) == []


def test_pulling_away_from_a_stop_is_no_speed_jump_with_stops_but_a_long_step_is():
    # keyframes every 0.1 m near the stop, braking / accelerating at 1.5 m/s^2, 4 m/s beyond;
    # the moving clock (stop_segments) leaves the stop itself out
    d = np.r_[np.arange(1, 40) * 0.1, 3.9 + np.arange(1, 30) * 0.4]
    t = np.sqrt(2 * np.minimum(d, 5.33) / 1.5) + np.maximum(d - 5.33, 0) / 4.0
    x, times = np.r_[-d[::-1], 0.0, d], np.r_[-t[::-1], 0.0, t]
    T = np.tile(np.eye(4), (len(x), 1, 1))
    T[:, 0, 3] = x
    assert translation_jumps(T, times, two_sided=True) == []
    assert translation_jumps(T, times) != []          # the one-sided median calls the ramp a jump
    T2 = T.copy()
    T2[120:, 0, 3] += 2.0                              # one step 6x too long in a broken model
    assert translation_jumps(T2, times, two_sided=True) == [120]
    # a drive that ends braking into the stop, or starts pulling away: no jump at its ends ...
    end, start = slice(0, len(d) + 1), slice(len(d), None)
    assert translation_jumps(T[end], times[end], two_sided=True) == []
    assert translation_jumps(T[start], times[start], two_sided=True) == []
    T3 = T[end].copy()
    T3[-1, 0, 3] += 2.0                                # ... but a long last step is one
    assert translation_jumps(T3, times[end], two_sided=True) == [len(d)]


def test_frames_of_a_stop_get_the_stop_pose(tmp_path, monkeypatch):
    x, T, imgs = drive_with_stop()
    calls = []
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: False, calls))
    seq = fake_sequence(tmp_path, imgs)
    res = pp.estimate_poses(seq, PosesConfig(scale="none", keyframe_min_parallax_px=1.0, keyframe_max_gap=5),
                            tmp_path / "w", progress=False)
    assert not set(calls[0]["keys"]) & set(range(11, 30))
    np.testing.assert_allclose(res.T_wc[:, 0, 3], x, atol=1e-9)     # time interpolation would give 10.5 at 20
    assert np.flatnonzero(res.stationary).tolist() == list(range(11, 30))
    assert res.quality["stopped_frames"] == 19 and res.quality["moving_frames"] == len(x) - 19
    # without keyframes by parallax nothing changes: frame count keyframes, no stops
    res0 = pp.estimate_poses(seq, PosesConfig(scale="none", keyframe_max_gap=5), tmp_path / "w0", progress=False)
    assert res0.stationary is None and "stopped_frames" not in res0.quality


def test_a_pose_file_with_a_stop_marks_the_stop(tmp_path):
    """With poses from a file, the frames where they stand still are stopped (not base frames)."""
    from cloudaug.io.posefiles import write_kitti
    x, T, imgs = drive_with_stop()
    seq = fake_sequence(tmp_path, imgs)
    write_kitti(tmp_path / "poses.txt", T)
    res = pp.estimate_poses(seq, PosesConfig(source=str(tmp_path / "poses.txt"), scale="none"), tmp_path / "w",
                            progress=False)
    assert np.flatnonzero(res.stationary).tolist() == list(range(11, 30))
    assert res.quality["stopped_frames"] == 19


def test_flagged_poses_try_the_remedies_then_stop_with_the_attempts(tmp_path, monkeypatch):
    x, T, imgs = drive_with_stop()
    seq = fake_sequence(tmp_path, imgs)
    calls = []
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: True, calls))
    with pytest.raises(CloudaugError) as e:
        pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w", progress=False)
    msg = str(e.value)
    # as configured, then more parallax, then refined intrinsics (intrinsics.json made them fixed)
    assert [(c["min_flow"], c["parallax"] > 0, c["refine"]) for c in calls] == [
        (2.0, False, False), (4.0, True, False), (2.0, False, True)]
    assert len({c["root"] for c in calls}) == 3          # each in its own cache folder
    assert msg.count("abrupt speed change") == 6         # 3 plans x both mappers
    assert "keyframes by parallax" in msg and "refined intrinsics" in msg and "Try:" in msg
    assert "poses.accept_flagged=true" in msg
    # a remedy that passes the checks is taken and named
    calls.clear()
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: k == 0, calls))
    res = pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w", progress=False)
    assert res.quality["remedy"].startswith("keyframes by parallax") and res.quality["warnings"] == []
    assert {a["plan"] for a in res.quality["attempts"]} == {"as configured", res.quality["remedy"]}
    np.testing.assert_allclose(res.T_wc[:, 0, 3], x, atol=1e-9)
    # the explicit opt-out writes on the flagged model, with the problems as warnings
    calls.clear()
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: True, calls))
    res = pp.estimate_poses(seq, PosesConfig(scale="none", accept_flagged=True), tmp_path / "w", progress=False)
    assert len(calls) == 1 and res.quality["warnings"] == ["abrupt speed change at frames [20]"]


def test_lens_check_measures_focal_and_corner_distortion_of_the_refined_camera():
    """The corner shift is what OpenCV's projection with that k gives the frame's farthest
    corner ray; a pinhole-refined camera close to the frames' passes, 4 % of focal does not."""
    import cv2

    from cloudaug.geometry import Camera
    cam = Camera.from_fov(640, 360, 90.0)
    f, k = 321.0, -0.004
    q = pp.lens_check({"model": "SIMPLE_RADIAL", "params": [f, 319.5, 179.5, k]}, cam)
    ray = np.array([[[-319.5 / f, -179.5 / f, 1.0]]])            # through pixel (0, 0) without distortion
    K = np.array([[f, 0, 319.5], [0, f, 179.5], [0, 0, 1]])
    px, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, np.array([k, 0, 0, 0.0]))
    assert q["corner_px"] == pytest.approx(np.hypot(*px.ravel()), rel=1e-6)   # (0, 0) moved by the radial term
    assert q["focal_diff_pct"] == pytest.approx(100 * (321 / 320 - 1)) and q["disagrees"]    # 1.9 px at the corner
    assert not pp.lens_check({"model": "SIMPLE_RADIAL", "params": [321.0, 319.5, 179.5, -0.001]}, cam)["disagrees"]
    assert pp.lens_check({"model": "SIMPLE_RADIAL", "params": [333.0, 319.5, 179.5, 0.0]}, cam)["disagrees"]
    assert pp.lens_check({"model": "PINHOLE", "params": [320.0, 320.0, 319.5, 179.5]}, cam) is None
    assert pp.lens_check({}, cam) is None


def test_a_refined_lens_far_from_the_guess_self_calibrates_then_maps_again(tmp_path, monkeypatch):
    """No intrinsics.json, a --fov guess 20 % off: SfM refines the truth, so the frames are
    self-calibrated from the refined focal and mapped again with the intrinsics held, before
    any other check (the wrong lens also flags the first model)."""
    from cloudaug.geometry import Camera
    from cloudaug.poses import selfcal
    x, T, imgs = drive_with_stop()
    seq = fake_sequence(tmp_path, imgs)
    (tmp_path / "intrinsics.json").unlink()                   # the lens is only the guess
    true_f = 1.2 * seq.camera.fx
    calls, guesses = [], []

    def camera(sequence, refine):                 # SfM refines the true focal from any guess
        return ({"model": "SIMPLE_RADIAL", "params": [true_f, 99.5, 59.5, 0.0]} if refine
                else {"model": "PINHOLE", "params": [sequence.camera.fx] * 2 + [99.5, 59.5]})
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: k == 0, calls, camera))

    def fake_self_calibrate(sequence, cfg, work, progress=True, seed=0):
        guesses.append(sequence.camera.fx)
        sequence.camera = sequence.camera            # undistorted into the estimated pinhole
        return {"focal_px": true_f, "lens": {"fx": true_f}}
    monkeypatch.setattr(selfcal, "self_calibrate", fake_self_calibrate)
    res = pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w", progress=False)
    assert guesses == [pytest.approx(true_f)]                  # from the focal SfM refined
    assert [(c["refine"], c["root"].name) for c in calls] == [(True, "poses"), (False, "recalibrated")]
    q = res.quality
    assert q["lens_check"]["disagrees"] and q["lens_check"]["focal_diff_pct"] == pytest.approx(20.0)
    assert q["self_calibration"]["focal_px"] == true_f and q["intrinsics"] == "fixed" and q["remedy"] is None
    # the recalibrated model flagged too: a remedy's model is taken, with the lens report
    calls.clear()
    seq.camera = Camera.from_fov(200, 120, 90.0)
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: k < 2, calls, camera))
    res = pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w1", progress=False)
    assert [c["root"].name for c in calls] == ["poses", "recalibrated", "remedy-1"]
    assert res.quality["remedy"].startswith("keyframes by parallax") and "focal_px" in res.quality["self_calibration"]
    assert res.quality["lens_check"]["disagrees"]
    # the guess close to the truth: no self-calibration, the check is reported
    calls.clear()
    true_f = 1.01 * seq.camera.fx
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: False, calls, camera))
    res = pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w2", progress=False)
    assert len(calls) == 1 and len(guesses) == 2 and not res.quality["lens_check"]["disagrees"]
    assert "self_calibration" not in res.quality
    # a failing self-calibration is a clear error naming the disagreement
    true_f = 1.2 * seq.camera.fx

    def failing(sequence, cfg, work, progress=True, seed=0):
        raise CloudaugError("self-calibration failed: incremental: 3/40 keyframes")
    monkeypatch.setattr(selfcal, "self_calibrate", failing)
    with pytest.raises(CloudaugError, match=r"disagrees with it \(focal \+20.0 %.*3/40 keyframes"):
        pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w3", progress=False)


def test_sfm_failing_from_a_guess_self_calibrates_with_a_focal_sweep(tmp_path, monkeypatch):
    """A --fov guess so far off that SfM registers too little: self-calibration with the
    focal sweep (no guess), then SfM again; with known intrinsics the failure stands."""
    from cloudaug.poses import selfcal
    x, T, imgs = drive_with_stop()
    seq = fake_sequence(tmp_path, imgs)
    intrinsics = (tmp_path / "intrinsics.json").read_text()
    (tmp_path / "intrinsics.json").unlink()
    calls, swept = [], []
    registered = stand_in_sfm(T, lambda k: False, calls)

    def run(sequence, cfg, root, keys, refine, *args, **kw):
        if refine:                                   # from the guess: too little registers
            calls.append({"root": root, "refine": refine})
            raise CloudaugError("camera pose estimation failed: 3 of 40 keyframes registered in the largest "
                                "model (2 model(s)); tried incremental: 3/40")
        return registered(sequence, cfg, root, keys, refine, *args, **kw)
    monkeypatch.setattr(pp, "_run_sfm", run)

    def fake_self_calibrate(sequence, cfg, work, progress=True, seed=0):
        swept.append(getattr(sequence, "focal_unknown", False))
        return {"focal_px": 123.0}
    monkeypatch.setattr(selfcal, "self_calibrate", fake_self_calibrate)
    res = pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w", progress=False)
    assert swept == [True] and [c["root"].name for c in calls] == ["poses", "recalibrated"]
    assert res.quality["self_calibration"] == {"focal_px": 123.0} and "lens_check" not in res.quality

    def failing(sequence, cfg, work, progress=True, seed=0):
        raise CloudaugError("self-calibration with no focal guess: no starting FOV gave a model")
    monkeypatch.setattr(selfcal, "self_calibrate", failing)
    with pytest.raises(CloudaugError, match=r"SfM from the --fov guess failed \(camera pose estimation failed: 3 of "
                                            r"40 .*\), and self-calibration failed: .*no starting FOV"):
        pp.estimate_poses(seq, PosesConfig(scale="none"), tmp_path / "w2", progress=False)
    # intrinsics known (refined on request): nothing to self-calibrate, the failure stands
    (tmp_path / "intrinsics.json").write_text(intrinsics)
    with pytest.raises(CloudaugError, match="^camera pose estimation failed: 3 of 40"):
        pp.estimate_poses(seq, PosesConfig(scale="none", intrinsics="refine"), tmp_path / "w3", progress=False)


def test_generate_writes_no_dataset_on_flagged_poses(tmp_path, monkeypatch):
    from pathlib import Path

    from cloudaug.config import load_config
    from cloudaug.pipeline import generate
    sample = Path(__file__).resolve().parents[1] / "datasets" / "sample"
    T = np.tile(np.eye(4), (50, 1, 1))
    T[:, 2, 3] = np.arange(50) * 0.5
    monkeypatch.setattr(pp, "_run_sfm", stand_in_sfm(T, lambda k: True, []))
    cfg = load_config(values={"frames.width": 160, "frames.height": 48})
    with pytest.raises(CloudaugError, match="failed the pipeline's own checks"):
        generate([sample], tmp_path / "out.zarr", cfg, progress=False, work=tmp_path / "w")
    assert not (tmp_path / "out.zarr").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]   # nor a temporary


sim = pytest.importorskip("cloudaug.sim")


@pytest.mark.slow
def test_real_flagged_model_stops_generate(tmp_path):
    """Eight frames dropped from a simulator drive while the timestamps stay uniform: the car
    'jumps' 4.5 m in 0.1 s. Every mapper and remedy sees the speed jump; generate stops."""
    import shutil

    from cloudaug.config import load_config
    from cloudaug.pipeline import generate
    src = sim.record_drive(tmp_path / "rec", town="town01", frames=40, seed=0)
    drive = tmp_path / "drive"
    (drive / "frames").mkdir(parents=True)
    keep = [i for i in range(40) if not 20 <= i < 28]
    for j, i in enumerate(keep):
        shutil.copy(src / "frames" / f"{i:06d}.png", drive / "frames" / f"{j:06d}.png")
    shutil.copy(src / "intrinsics.json", drive / "intrinsics.json")
    np.savetxt(drive / "timestamps.txt", np.arange(len(keep)) * 0.1, fmt="%.3f")
    cfg = load_config(values={"poses.num_threads": 1, "frames.width": 640, "frames.height": 192})
    with pytest.raises(CloudaugError, match="abrupt speed change") as e:
        generate([drive], tmp_path / "out.zarr", cfg, progress=False, work=tmp_path / "w")
    assert "Try:" in str(e.value)
    assert not (tmp_path / "out.zarr").exists()


@pytest.mark.slow
def test_a_wrong_fov_guess_self_calibrates_to_the_true_focal(tmp_path):
    """A 90-degree pinhole drive of town01 loaded with a 110-degree guess (f 29 % short) and
    no intrinsics.json: SfM refines the focal (to 7 % of the truth), the lens check
    self-calibrates from it and the frames end up taken through a focal near the truth."""
    from cloudaug.config import FramesConfig
    from cloudaug.geometry import Camera
    from cloudaug.io.layouts import load_drive
    true = Camera.from_fov(320, 180, 90.0)
    rec = sim.record_drive(tmp_path / "rec", town="town01", frames=80, seed=0, camera=true)
    (rec / "intrinsics.json").unlink()
    seq = load_drive(rec, FramesConfig(width=320, height=180, fov_deg=110.0))
    assert seq.camera.fx < 0.75 * true.fx
    res = pp.estimate_poses(seq, PosesConfig(num_threads=1, keyframe_min_parallax_px=1.0), tmp_path / "w",
                            progress=False)
    q = res.quality
    # refined from the guess, nearer the truth (on this short drive not all the way: the start)
    assert q["lens_check"]["disagrees"] and abs(q["lens_check"]["focal_px"] / true.fx - 1) < 0.15
    # 8 s of mostly straight driving at 320x180 pin the focal down to about 6 % (150
    # frames at 640x360: 1 %, docs/results/lens_check.md); the guess was 30 % off
    assert abs(q["self_calibration"]["focal_px"] / true.fx - 1) < 0.1, q["self_calibration"]
    assert q["intrinsics"] == "fixed" and q["ate_pct_of_path"] < 1.0, q["ate_pct_of_path"]
