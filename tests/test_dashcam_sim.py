"""The simulator's dash-cam (cloudaug/sim/dashcam.py): checked against ground truth that
does not come from the code under test — the town's road geometry (a straight edge line),
the ground plane's analytic depth, the codec read back by PyAV and OpenCV, the recorded
poses and exposure gains."""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from cloudaug import CloudaugError
from cloudaug.config import FramesConfig
from cloudaug.geometry import se3_inverse
from cloudaug.io.calibration import read_calibration, undistorter
from cloudaug.io.frames import load_video
from cloudaug.io.posefiles import read_poses
from cloudaug.sim import build_town
from cloudaug.sim.dashcam import (DashcamConfig, MotionBlur, dashcam_cameras, distance_at, hood_image, hood_mask,
                                  load_dashcam_config, record_dashcam, speed_at, video_codec)
from cloudaug.sim.vehicle import PurePursuit, Vehicle

av = pytest.importorskip("av")

# 12 frames at 30 fps: 3 moving at 2 m/s, braking to a stop, 6 standing, accelerating again
SHORT = DashcamConfig(cruise_speed=2.0, stop_at_s=0.0, decel=20.0, stop_s=0.2, accel=20.0)
FRAMES = 12


@pytest.fixture(scope="module")
def town():
    return build_town("town01")


@pytest.fixture(scope="module")
def drive(town, tmp_path_factory):
    """A short recording inside the first bend of loop_ccw: the straight after the bend lies
    ahead at an angle, so its edge line is no ray through the principal point (which radial
    distortion would leave straight)."""
    r = town.route("loop_ccw")
    out = record_dashcam(tmp_path_factory.mktemp("dashcam"), town=town, frames=FRAMES,
                         route=f"loop_ccw@{r.bends[0][0] + 13.5}", config=SHORT)
    frames = [f.to_ndarray(format="rgb24") for f in av.open(str(out / "drive.mp4")).decode(video=0)]
    return out, frames


def test_video_is_h264_at_30_fps(drive):
    out, frames = drive
    info = video_codec(out / "drive.mp4")
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert (info["width"], info["height"]) == (SHORT.width, SHORT.height)
    assert info["frames"] == FRAMES and len(frames) == FRAMES and abs(info["fps"] - 30.0) < 1e-9
    # no calibration beside the video: generate must run without intrinsics unless pointed at gt/
    assert not any((out / n).exists() for n in ("intrinsics.json", "cameras.txt", "calibration.yaml"))
    seq = load_video(out / "drive.mp4", FramesConfig(width=480, height=270, fov_deg=110))
    assert len(seq) == FRAMES
    np.testing.assert_allclose(np.diff(seq.timestamps), 1 / 30, atol=1e-3)
    np.testing.assert_allclose(np.loadtxt(out / "gt" / "timestamps.txt"), np.arange(FRAMES) / 30, atol=1e-6)


def _normalized(frame, gains):
    """Undo the recorded exposure (linear gain x white balance, applied as ^(1/2.2))."""
    g = gains[0] * gains[1:]
    return frame.astype(np.float32) / (g ** (1 / 2.2)).astype(np.float32)


def test_hood_mask_covers_the_drawn_hood(drive):
    out, frames = drive
    mask = cv2.imread(str(out / "gt" / "hood_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert mask.shape == (SHORT.height, SHORT.width)
    rows = mask.mean(axis=1)
    assert rows[: int(SHORT.height * 0.8)].max() == 0 and rows[-1] == 1.0      # bottom rows only
    cols = np.argmax(mask, axis=0)
    assert cols[SHORT.width // 2] < cols[0] and cols[SHORT.width // 2] < cols[-1]   # a curved (bulging) edge
    expo = np.loadtxt(out / "gt" / "exposure.txt")
    assert np.ptp(expo[:, 0]) > 0.05                                   # the exposure does change
    drawn = hood_image(SHORT, hood_mask(SHORT))
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    above = cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    above &= ~mask
    above[: int(SHORT.height * 0.6)] = False
    for i in (0, 1):                                                    # moving frames
        n = _normalized(frames[i], expo[i])
        assert np.abs(n[inner] - drawn[inner]).mean() < 4.0           # the hood is what is drawn there
    d01 = np.abs(_normalized(frames[0], expo[0]) - _normalized(frames[1], expo[1])).mean(axis=2)
    assert d01[inner].mean() < 2.5                                     # static under the mask
    assert d01[above].mean() > 2 * d01[inner].mean()                   # the road just above it moves


def test_stop_frames_share_one_pose(drive):
    out, frames = drive
    T, _ = read_poses(out / "gt" / "poses.txt")
    stopped = np.loadtxt(out / "gt" / "stopped.txt").astype(bool)
    speed = np.loadtxt(out / "gt" / "speed.txt")
    idx = np.flatnonzero(stopped)
    assert len(idx) >= 5 and np.all(np.diff(idx) == 1)                 # one stop
    assert np.all(speed[idx] == 0) and np.all(speed[~stopped] > 0)
    assert all(np.array_equal(T[idx[0]], T[k]) for k in idx)
    assert not np.array_equal(T[0], T[idx[0]]) and not np.array_equal(T[-1], T[idx[-1]])
    rows = (out / "gt" / "poses.txt").read_text().splitlines()
    assert len({rows[k] for k in idx}) == 1 and len(rows) == FRAMES
    meta = json.loads((out / "gt" / "sim.json").read_text())
    assert meta["stop_frames"] == [int(idx[0]), int(idx[-1])]
    assert abs(meta["dt"] - 1 / 30) < 1e-12
    # images during the stop differ only by exposure and noise
    expo = np.loadtxt(out / "gt" / "exposure.txt")
    d_stop = np.abs(_normalized(frames[idx[1]], expo[idx[1]]) - _normalized(frames[idx[2]], expo[idx[2]])).mean()
    d_move = np.abs(_normalized(frames[0], expo[0]) - _normalized(frames[1], expo[1])).mean()
    assert d_stop < 0.6 * d_move


def _dist_from_line(uv):
    c = uv.mean(0)
    _, _, vt = np.linalg.svd(uv - c)
    return np.abs((uv - c) @ vt[1])


def _ridge(gray, uv, half=5.0):
    """Sub-pixel position of the brightest point along each point's normal (a painted line)."""
    d = np.gradient(uv, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = np.c_[-d[:, 1], d[:, 0]]
    offs = np.arange(-half, half + 0.25, 0.5)
    S = uv[:, None, :] + offs[None, :, None] * n[:, None, :]
    vals = map_coordinates(gray, [S[..., 1].ravel(), S[..., 0].ravel()], order=1).reshape(len(uv), -1)
    j = np.clip(np.argmax(vals, axis=1), 1, len(offs) - 2)
    k = np.arange(len(uv))
    a, b, c = vals[k, j - 1], vals[k, j], vals[k, j + 1]
    den = a - 2 * b + c
    sub = np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0) * 0.5
    ok = (np.argmax(vals, axis=1) == j) & (b - np.median(vals, axis=1) > 25)
    return uv + (offs[j] + sub)[:, None] * n, ok


def test_kerb_line_is_curved_in_the_frame_and_straight_after_undistortion(drive, town):
    out, frames = drive
    r = town.route("loop_ccw")
    b0, b1 = r.bends[0], r.bends[1]
    # the left edge line of the straight after the first bend: 0.3 m inside the curb, which is
    # one lane left of the road centre, which is half a lane left of the lane centre
    s = np.linspace(b0[1] + 0.5, b1[0] - 0.5, 800)
    h = r.heading_at(s)
    P = r.point_at(s) - (1.5 * town.lane_width - 0.3) * np.c_[np.sin(h), -np.cos(h)]
    stopped = np.flatnonzero(np.loadtxt(out / "gt" / "stopped.txt"))
    k = int(stopped[2])                                                 # no motion blur
    T = read_poses(out / "gt" / "poses.txt")[0][k]
    Pc = (se3_inverse(T) @ np.c_[P, np.zeros(len(s)), np.ones(len(s))].T).T[:, :3]
    Pc = Pc[(Pc[:, 2] > 3) & (Pc[:, 2] < 25)]
    lens = read_calibration(out / "gt" / "calibration.json")
    assert lens.model == "opencv" and abs(lens.dist[0] + 0.3) < 1e-12
    mask = cv2.imread(str(out / "gt" / "hood_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    uv = lens.project(Pc)
    keep = (uv[:, 0] > 6) & (uv[:, 0] < lens.width - 7) & (uv[:, 1] > 6) & (uv[:, 1] < lens.height - 7)
    keep[keep] &= ~mask[uv[keep, 1].astype(int), uv[keep, 0].astype(int)]
    uv, Pc = uv[keep], Pc[keep]
    assert len(uv) > 200

    def gray(img):
        return cv2.GaussianBlur(cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY).astype(np.float32),
                                (0, 0), 0.8)

    found, ok = _ridge(gray(frames[k]), uv)
    assert ok.mean() > 0.6
    assert np.median(np.linalg.norm(found[ok] - uv[ok], axis=1)) < 1.0   # the image follows the true lens
    assert _dist_from_line(found[ok]).max() > 4.0                           # ... and the line is curved
    cam, und = undistorter(lens)
    uvp = np.c_[cam.fx * Pc[:, 0] / Pc[:, 2] + cam.cx, cam.fy * Pc[:, 1] / Pc[:, 2] + cam.cy]
    found2, ok2 = _ridge(gray(und(frames[k])), uvp)
    assert ok2.mean() > 0.6
    dev = _dist_from_line(found2[ok2])
    assert np.sqrt(np.mean(dev ** 2)) < 0.5 and np.median(dev) < 0.3      # straight once undistorted


def test_depth_is_the_pinhole_views_and_zero_on_the_hood(drive):
    out, _ = drive
    pin = json.loads((out / "gt" / "pinhole.json").read_text())
    cam, _ = undistorter(read_calibration(out / "gt" / "calibration.json"))
    np.testing.assert_allclose([pin["fx"], pin["fy"], pin["cx"], pin["cy"]], [cam.fx, cam.fy, cam.cx, cam.cy])
    d = cv2.imread(str(out / "gt" / "depth" / "000005.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
    assert d.shape == (cam.height, cam.width)
    hood = cv2.imread(str(out / "gt" / "hood_mask_pinhole.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert hood.any() and np.all(d[hood] == 0)
    # road pixels in front of the car (level camera 1.5 m above the flat ground): z = fy h / (v - cy)
    T = read_poses(out / "gt" / "poses.txt")[0][5]
    assert abs(T[2, 3] - 1.5) < 1e-9
    v = np.arange(cam.height)
    with np.errstate(divide="ignore"):
        z = np.where(v > cam.cy, cam.fy * 1.5 / (v - cam.cy), np.inf)
    band = (z < 6.0) & ~hood[:, cam.width // 2]               # the lane ahead (in a 25 m bend: < 1 m aside)
    assert band.sum() > 20
    cols = slice(cam.width // 2 - 20, cam.width // 2 + 20)
    want = z[band]
    got = np.median(d[band][:, cols], axis=1)
    assert np.all(np.abs(got / want - 1) < 0.01)


def test_speed_profile_integrates_and_stops_for_stop_s():
    cfg = DashcamConfig()
    t = np.arange(0, 30, 1 / cfg.fps)
    v = speed_at(cfg, t)
    s = distance_at(cfg, t)
    fine = np.linspace(0, 30, 300001)
    np.testing.assert_allclose(s, np.interp(t, fine, np.concatenate(
        [[0], np.cumsum(0.5 * (speed_at(cfg, fine)[1:] + speed_at(cfg, fine)[:-1]) * np.diff(fine))])), atol=1e-4)
    stopped = v == 0
    assert abs(stopped.sum() / cfg.fps - cfg.stop_s) <= 1.5 / cfg.fps
    assert v.max() == cfg.cruise_speed and v[0] == cfg.cruise_speed
    # a 600-frame recording contains the whole stop, moving before and after it
    idx = np.flatnonzero(stopped[:600])
    assert len(idx) and idx[0] > 0 and idx[-1] < 599


def _drive_profile(town, cfg, seconds):
    import dataclasses
    p = cfg.vehicle()
    r = town.route("loop_ccw")
    s0 = town.default_record_start("loop_ccw")
    veh = Vehicle.on_route(r, s0, p)
    expert = PurePursuit(r, p)
    n = int(round(seconds * cfg.fps))
    dist = distance_at(cfg, np.arange(n + 1) * p.dt)
    on, lat = 0, []
    for i in range(n):
        cmd = expert(veh.state)
        ds = float(dist[i + 1] - dist[i])
        if ds > 0:
            veh.p = dataclasses.replace(p, speed=ds / p.dt)
            veh.step(cmd)
        fp = veh.footprint()
        assert not town.collides(fp)
        on += town.on_lane(fp, veh.state.yaw)
        _, _, la = r.project(np.array([[veh.state.x, veh.state.y]]))
        lat.append(abs(la[0]))
    _, s_end, _ = r.project(np.array([[veh.state.x, veh.state.y]]))
    return on / n, np.array(lat), np.mod(s_end[0] - s0, r.length), dist[n]


def test_vehicle_dynamics_at_30_fps_keep_the_lane(town):
    """The expert at dt = 1/30 with the speed profile (cruise 8 m/s, a stop) keeps its lane
    through the town's bends, tracks like at dt = 0.1 s (no discretisation instability), and
    ends where the speed profile's integral says."""
    cfg = DashcamConfig()
    assert abs(cfg.vehicle().dt - 1 / 30) < 1e-12
    ratio, lat, along, want = _drive_profile(town, cfg, 50.0)          # several bends
    assert ratio == 1.0 and lat.max() < 0.8                            # 0.9 m: body edge to lane edge
    assert abs(along - want) < 0.01 * want
    ratio10, lat10, _, _ = _drive_profile(town, dataclasses.replace(cfg, fps=10.0), 50.0)
    assert ratio10 == 1.0 and abs(lat.max() - lat10.max()) < 0.1
    assert np.mean(lat) <= np.mean(lat10) + 0.02


def test_motion_blur_grows_with_speed():
    cam = dashcam_cameras(DashcamConfig(width=320, height=180)).render
    mb = MotionBlur(cam, max_px=1e9)
    depth = np.full((cam.height, cam.width), 8.0, np.float32)
    flows = []
    for d in (0.01, 0.02, 0.04):
        T = np.eye(4)
        T[2, 3] = d                                              # forward during half the exposure
        du, dv = mb.flow(depth, T)
        flows.append(np.hypot(du, dv))
    assert flows[0].max() > 0.1
    np.testing.assert_allclose(flows[1], 2 * flows[0], rtol=0.01, atol=1e-4)
    np.testing.assert_allclose(flows[2], 4 * flows[0], rtol=0.02, atol=1e-4)
    assert flows[0][cam.height // 2, cam.width // 2] < 0.01      # the focus of expansion does not move
    img = np.random.default_rng(0).integers(0, 255, (cam.height, cam.width, 3)).astype(np.uint8)
    assert np.array_equal(mb(img, depth, None), img.astype(np.float32))   # standing still: no blur


def test_fisheye_variant_and_cli(tmp_path):
    from click.testing import CliRunner
    from cloudaug.cli import main
    cfg_file = tmp_path / "small.yaml"
    cfg_file.write_text("width: 160\nheight: 90\nhfov_deg: 120\n")
    cfg = load_dashcam_config(cfg_file, lens="fisheye")
    cams = dashcam_cameras(cfg)
    assert cams.lens.model == "fisheye" and cams.covered.mean() > 0.9
    r = CliRunner().invoke(main, ["sim", "record", "--camera", "dashcam-fisheye", "--dashcam-config", str(cfg_file),
                                  "--frames", "3", "--out", str(tmp_path / "f")])
    assert r.exit_code == 0, r.output
    assert video_codec(tmp_path / "f" / "drive.mp4")["codec"] == "h264"
    assert read_calibration(tmp_path / "f" / "gt" / "calibration.json").model == "fisheye"
    bad = tmp_path / "bad.yaml"
    bad.write_text("widht: 100\n")
    r = CliRunner().invoke(main, ["sim", "record", "--camera", "dashcam", "--dashcam-config", str(bad),
                                  "--frames", "2", "--out", str(tmp_path / "g")])
    assert r.exit_code == 2 and "unknown field(s) widht" in r.output
    r = CliRunner().invoke(main, ["sim", "record", "--camera", "dashcam", "--dashcam-config", str(cfg_file),
                                  "--frames", "2", "--out", str(tmp_path / "f")])
    assert r.exit_code == 2 and "--overwrite" in r.output
    (tmp_path / "h" / "gt" / "depth").mkdir(parents=True)                  # a pinhole recording's depth
    (tmp_path / "h" / "gt" / "depth" / "000000.npy").write_bytes(b"")
    r = CliRunner().invoke(main, ["sim", "record", "--camera", "dashcam", "--dashcam-config", str(cfg_file),
                                  "--frames", "2", "--out", str(tmp_path / "h")])
    assert r.exit_code == 2 and "gt/depth exists" in r.output and (tmp_path / "h" / "gt" / "depth" / "000000.npy").exists()
    with pytest.raises(CloudaugError, match="even"):
        DashcamConfig(width=161)


class _Recorder:
    """A stand-in for the Steerer: its camera, and what it was handed each step."""

    def __init__(self, camera):
        self.camera, self.calls, self.resets = camera, [], 0
        self.static = None

    def reset(self):
        self.resets += 1

    def __call__(self, rgb, depth, T_wc):
        self.calls.append((rgb, depth, T_wc))
        return 0.0


def test_closed_loop_policy_sees_undistorted_frames_without_hood_depth(town):
    from cloudaug.sim import evaluate
    from cloudaug.sim.dashcam import DashcamPolicy, DashcamView
    cfg = DashcamConfig(width=320, height=180)
    view = DashcamView(town, cfg, seed=3)
    pin = view.cameras.pinhole
    stored = pin.scaled(160, 48)                      # the dataset's stored frame size
    inner = _Recorder(stored)
    lens_small = view.cameras.lens.scaled(160, 90)    # a lens given at another size of the same aspect
    pol = DashcamPolicy(inner, lens_small, pin, view.mask)
    res = evaluate(pol, town=town, episodes=2, frames=3, params=cfg.vehicle(), view=view)
    assert len(res["episodes"]) == 2 and inner.resets == 2 and len(inner.calls) == 6
    rgb, depth, T = inner.calls[1]
    assert rgb.shape == (48, 160, 3) and depth.shape == (48, 160)
    # the depth handed on is the simulator's pinhole depth at the stored size, none on the hood
    frame, d_pin = view.frame(T)                      # the same pose drawn again
    want = cv2.resize(d_pin, (160, 48), interpolation=cv2.INTER_NEAREST)
    hood = cv2.resize(view.mask_pinhole.astype(np.uint8), (160, 48), interpolation=cv2.INTER_NEAREST) > 0
    assert np.all(depth[hood] == 0) and hood.any()
    assert np.isclose(depth, want, rtol=1e-3).mean() > 0.99
    # a policy that predicts its own depth gets the hood as pixels that give no cloud point
    assert inner.static.shape == (48, 160) and inner.static[hood].mean() > 0.95
    assert not inner.static[:30].any()                 # the road above the hood stays
    # the image handed on is the undistorted frame: the pinhole render's crop, up to noise and blur
    rgb_r, _ = view.renderer.render(T)
    x0, y0 = view.cameras.crop
    ref = cv2.resize(rgb_r[y0:y0 + pin.height, x0:x0 + pin.width], (160, 48), interpolation=cv2.INTER_AREA)
    top = slice(0, 30)                                 # above the hood
    e = np.abs(rgb[top].astype(float) - ref[top].astype(float)).mean()
    expo = view.exposure[1]
    raw = cv2.resize(frame, (160, 48), interpolation=cv2.INTER_AREA)        # not undistorted: ~3x further
    assert e < 12 and e < 0.6 * np.abs(raw[top].astype(float) - ref[top].astype(float)).mean()
    assert abs(np.log(rgb[top].mean() / ref[top].mean()) - np.log(expo[0]) / 2.2) < 0.15


def test_a_policy_without_a_camera_gets_the_lens_pinhole(town):
    from cloudaug.io.calibration import undistorter
    from cloudaug.sim import evaluate
    from cloudaug.sim.dashcam import DashcamPolicy, DashcamView
    cfg = DashcamConfig(width=320, height=180)
    view = DashcamView(town, cfg, seed=3)
    inner = _Recorder(None)                           # a checkpoint of merged drives stores no camera
    pol = DashcamPolicy(inner, view.cameras.lens, view.cameras.pinhole, view.mask)
    evaluate(pol, town=town, episodes=1, frames=2, params=cfg.vehicle(), view=view)
    want, _ = undistorter(view.cameras.lens)
    assert inner.camera is not None and np.allclose(inner.camera.K, want.K)
    rgb, depth, _ = inner.calls[0]
    assert rgb.shape == (want.height, want.width, 3) and depth.shape == (want.height, want.width)


def test_eval_cli_with_the_dashcam(tmp_path):
    from click.testing import CliRunner
    from cloudaug.cli import main
    r = CliRunner().invoke(main, ["sim", "eval", "expert", "--camera", "dashcam", "--episodes", "2", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["frames"] == 405 and out["ratio_on_lane"] == 1.0       # 13.5 s at 30 fps, 8 m/s
    r = CliRunner().invoke(main, ["sim", "eval", "expert", "--lens", "x.json"])
    assert r.exit_code == 2 and "need --camera dashcam" in r.output


@pytest.mark.slow
def test_generate_with_the_true_lens_on_a_dashcam_drive(tmp_path, town):
    """generate drive.mp4 with the recorded poses and depth and the true lens: the stored K
    is gt/pinhole.json's, and the gt depth fits the undistorted frames (camera 1.5 m up)."""
    from cloudaug.config import load_config
    from cloudaug.data import open_dataset
    from cloudaug.pipeline import generate
    cfg_d = DashcamConfig(width=640, height=360, stop_at_s=1.0, stop_s=1.0)
    out = record_dashcam(tmp_path / "d", town=town, frames=150, config=cfg_d)
    cfg = load_config(values={"poses.source": str(out / "gt" / "poses.txt"), "depth.source": str(out / "gt" / "depth"),
                              "frames.calibration": "gt/calibration.json", "frames.width": 320, "frames.height": 180,
                              "clouds.num_points": 256, "trajectories.num": 2})
    ds = generate([out / "drive.mp4"], tmp_path / "d.zarr", cfg, progress=False, work=tmp_path / "w")
    pin = json.loads((out / "gt" / "pinhole.json").read_text())
    from cloudaug.geometry import Camera
    want = Camera.from_dict(pin).scaled(320, 180).K
    with open_dataset(ds) as r:
        q = r.attrs["quality"]
        np.testing.assert_allclose(np.asarray(r["sequences/K"])[0], want, atol=1e-6)
    assert q["frames"]["lens"]["model"] == "opencv" and q["frames"]["lens"]["undistorted"]
    assert abs(q["depth"]["fitted_camera_height_m"] - 1.5) < 0.02
