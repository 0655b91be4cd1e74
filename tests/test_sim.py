"""Built-in simulator: towns, ray-cast camera ground truth, vehicle, recordings, closed loop."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.geometry import Camera, backproject, transform_points
from cloudaug.sim import (LANE_WIDTH, Renderer, Town, Vehicle, VehicleParams, VehicleState, build_town,
                          camera_pose, evaluate, record_drive, vehicle_state_from_camera)
from cloudaug.sim import textures as tx
from cloudaug.sim.vehicle import PurePursuit, expert_lap, lap_frames


@pytest.fixture(scope="module")
def town01():
    return build_town("town01")


@pytest.fixture(scope="module")
def ren01(town01):
    return Renderer(town01)


def _straight_pose(town, ahead=2.0, params=None):
    """A camera pose on loop_ccw at the start of a long straight (bottom edge of town01)."""
    r = town.routes["loop_ccw"]
    v = Vehicle.on_route(r, 5.0, params)
    return v.camera_pose(), v


def test_unknown_town_names_valid_ones():
    with pytest.raises(ValueError, match="town01, town02"):
        build_town("town99")
    with pytest.raises(CloudaugError):
        build_town("nope")


def test_camera_pose_convention():
    st = VehicleState(10.0, -3.0, np.radians(30))
    p = VehicleParams()
    T = camera_pose(st, p)
    f = np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), 0])
    np.testing.assert_allclose(T[:3, 2], f, atol=1e-12)               # z forward = heading
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)      # y down
    np.testing.assert_allclose(np.cross(T[:3, 0], T[:3, 1]), T[:3, 2], atol=1e-12)
    assert T[2, 3] == pytest.approx(p.cam_height)
    back = vehicle_state_from_camera(T, p)
    assert (back.x, back.y, back.yaw) == pytest.approx((st.x, st.y, st.yaw))


@pytest.mark.parametrize("pitch_deg", [0.0, 4.0])
def test_depth_matches_analytic_flat_road(town01, pitch_deg):
    """z-depth of rays onto the flat road from height h equals h / tan(angle below horizon)."""
    p = VehicleParams(cam_pitch=np.radians(pitch_deg))
    T, _ = _straight_pose(town01, params=p)
    cam = Camera.from_fov(640, 192, 90)
    rgb, depth = Renderer(town01, cam).render(T)
    h = p.cam_height
    checked = 0
    for v in range(120, 192, 7):
        for u in (296, 320, 333, 345):
            # the ray (x, y, 1) points down by atan(y) + pitch; its downward world component
            # is y cos(a) + sin(a), so it meets z = 0 at z-depth h / (y cos a + sin a)
            y = (v - cam.cy) / cam.fy
            a = np.radians(pitch_deg)
            z_expected = h / (y * np.cos(a) + np.sin(a))
            assert np.sin(np.arctan(y) + a) * np.hypot(1, y) * z_expected == pytest.approx(h)
            assert depth[v, u] == pytest.approx(z_expected, abs=1e-3), (u, v, depth[v, u], z_expected)
            checked += 1
    assert checked >= 30


def test_pixel_centres_and_backprojection_on_ground(town01, ren01):
    """geometry.backproject of the rendered depth (integer pixel centres) lands ON z = 0."""
    T, _ = _straight_pose(town01)
    rgb, depth = ren01.render(T)
    mask = np.zeros_like(depth, bool)
    mask[110:, 200:440] = True
    P = transform_points(T, backproject(depth, ren01.camera, mask).astype(np.float64))
    # the pose looks east along the bottom straight of town01 (road centre y = 0, curbs at +-3.5)
    assert abs(T[1, 3] + LANE_WIDTH / 2) < 1e-6 and T[0, 2] > 0.999
    P = P[np.abs(P[:, 1]) < 3.3]                     # road surface only
    assert len(P) > 10000
    assert np.abs(P[:, 2]).max() < 1e-3          # a half-pixel shift would be >> 1 mm here


def test_rgb_and_depth_align_pixel_for_pixel(town01, ren01):
    T, _ = _straight_pose(town01)
    rgb, depth = ren01.render(T)
    sky_depth = depth == 0
    assert 0.05 < sky_depth.mean() < 0.7
    sky_rgb = np.all(rgb == np.clip(ren01._sky + 0.5, 0, 255).astype(np.uint8)[:, None, :], axis=2)
    assert np.array_equal(sky_depth, sky_rgb)
    # depth edges (occlusion boundaries) coincide with colour edges
    dz = np.abs(np.diff(np.log(np.maximum(depth, 1e-3)), axis=1)) > 0.3
    dc = np.abs(np.diff(rgb.astype(int), axis=1)).sum(-1) > 20
    assert dz.sum() > 100
    assert (dz & dc).sum() / dz.sum() > 0.9


def test_supersampling_keeps_depth_and_smooths_rgb(town01, ren01):
    T, _ = _straight_pose(town01)
    rgb1, d1 = ren01.render(T)
    rgb2, d2 = Renderer(town01, supersample=2).render(T)
    assert np.array_equal(d1, d2)
    assert np.array_equal(ren01.depth(T), d1)
    assert np.abs(rgb1.astype(int) - rgb2.astype(int)).mean() < 20


def test_images_carry_sift_texture(town01, ren01):
    """Frames 0.5 m apart match well all along the loop, also on the road. (Town revision
    2 changed the scenery; one fixed position no longer stands for the town, so the test
    takes seven: revision 1 had 180 matches at s = 60, revision 2 has 142 there.)"""
    r = town01.routes["loop_ccw"]
    sift = cv2.SIFT_create()
    good_counts = []
    for s0 in (20.0, 60.0, 100.0, 140.0, 180.0, 220.0, 260.0):
        ga, gb = (cv2.cvtColor(ren01.render(Vehicle.on_route(r, s).camera_pose())[0], cv2.COLOR_RGB2GRAY)
                  for s in (s0, s0 + 0.5))
        ka, da = sift.detectAndCompute(ga, None)
        kb, db = sift.detectAndCompute(gb, None)
        assert len(ka) > 350, s0
        m = cv2.BFMatcher().knnMatch(da, db, k=2)
        good_counts.append(sum(1 for x, y in m if x.distance < 0.75 * y.distance))
        # road area (lower centre) carries keypoints too, not only facades
        assert sum(1 for k in ka if k.pt[1] > 130 and 200 < k.pt[0] < 440) > 20, s0
    assert min(good_counts) > 80 and np.mean(good_counts) > 120, good_counts


def test_town_is_deterministic_from_seed(town01):
    again = Town("town01", 0)
    assert np.array_equal(again.vertices, town01.vertices)
    assert np.array_equal(again.ground_map, town01.ground_map)
    other = Town("town01", 1)
    assert other.vertices.shape != town01.vertices.shape or not np.allclose(other.vertices, town01.vertices)
    T, _ = _straight_pose(town01)
    a = Renderer(again).render(T)[0]
    b = Renderer(town01).render(T)[0]
    assert np.array_equal(a, b)


def test_town_has_scenery_and_markings(town01):
    mats = np.bincount(town01.face_material, minlength=tx.N_MATERIALS)
    for m in (tx.MAT_SIDEWALK, tx.MAT_CURB, tx.MAT_POLE, tx.MAT_TRUNK, tx.MAT_LEAVES):
        assert mats[m] > 0, tx.MATERIAL_NAMES[m]
    assert mats[tx.MAT_FACADE0:tx.MAT_FACADE0 + tx.N_FACADES].sum() > 200
    # no dead ends any more: three branches, each meeting the loop at both of its ends
    assert len(town01.junctions) == 6 and not town01.obstacles
    g = town01.ground_map
    assert (g == tx.MAT_PAINT).sum() > 0.05 * (g == tx.MAT_ASPHALT).sum()
    # bends of several radii, both directions
    bends = town01.routes["loop_ccw"].bends
    assert len({b[3] for b in bends}) >= 5 and {b[2] for b in bends} == {-1.0, 1.0}


def test_lane_membership_and_collisions(town01):
    r = town01.routes["loop_ccw"]
    v = Vehicle.on_route(r, 40.0)
    fp = v.footprint()
    assert town01.in_lane(r, fp) and not town01.collides(fp)
    c, s = np.cos(v.state.yaw), np.sin(v.state.yaw)
    left = np.array([-s, c])
    # 0.5 m shift keeps the 1.7 m body in the 3.5 m lane; 1.0 m puts it over the centre line
    assert town01.in_lane(r, fp + 0.5 * left)
    assert not town01.in_lane(r, fp + 1.0 * left)
    assert not town01.collides(fp + 1.0 * left)        # the other lane is still road
    assert town01.collides(fp - 1.2 * left)            # right wheels over the curb
    assert not town01.in_lane(r, fp - 1.2 * left)
    # the evaluation's rule (any lane in its legal direction) agrees on a plain straight
    yaw = v.state.yaw
    assert town01.on_lane(fp, yaw) and town01.on_lane(fp + 0.5 * left, yaw)
    assert not town01.on_lane(fp + 1.0 * left, yaw)      # over the centre into oncoming traffic
    assert town01.on_lane(fp + LANE_WIDTH * left, yaw + np.pi)   # that lane, driven its way


def test_bicycle_model_turns_right_for_positive_steer():
    p = VehicleParams()
    v = Vehicle(VehicleState(0.0, 0.0, 0.0), p)
    d = 0.3
    R = p.wheelbase / np.tan(d)
    n = int(round(2 * np.pi * R / (p.speed * p.dt)))
    ys = []
    for _ in range(n // 4):
        v.step(d)
        ys.append(v.state.y)
    assert ys[-1] < -0.9 * R                               # turned right (clockwise)
    # the rear axle stays on the circle of radius L / tan(delta) centred at (0, -R)
    for _ in range(n - n // 4):
        v.step(d)
        assert np.hypot(v.state.x, v.state.y + R) == pytest.approx(R, abs=1e-9)
    v2 = Vehicle(VehicleState(0.0, 0.0, 0.0), p)
    v2.step(5.0)                                           # clipped to the steering limit
    v3 = Vehicle(VehicleState(0.0, 0.0, 0.0), p)
    v3.step(p.max_steer)
    assert v2.state.yaw == pytest.approx(v3.state.yaw)


@pytest.mark.parametrize("name", ["town01", "town02"])
def test_expert_and_straight_closed_loop(name):
    t = build_town(name)
    ex = evaluate("expert", town=t)
    st = evaluate("straight", town=t)
    assert len(ex["episodes"]) == len(t.eval_starts()) >= 6
    assert ex["ratio_on_lane"] >= 0.99
    assert all(not e["collision"] for e in ex["episodes"])
    assert st["ratio_on_lane"] < 0.6
    assert any(e["collision"] for e in st["episodes"])
    # where an episode first leaves its lane: never for the expert; going straight, in a bend
    # (a straight lane keeps a straight car), and no later than just past the bend its start
    # lies EVAL_LEAD_M before (the first starts are one per bend, in order)
    assert all(e["first_off_frame"] is None and e["first_off_s"] is None for e in ex["episodes"])
    r = t.routes["loop_cw"]
    L = r.length
    for e, (b0, b1) in zip(st["episodes"], ((b[0], b[1]) for b in r.bends)):
        s_off = e["first_off_s"]
        assert e["first_off_frame"] is not None and e["on_lane_frames"] >= e["first_off_frame"]
        if e["collision"]:
            assert e["first_off_frame"] <= e["collision_frame"]
        assert any((s_off - c0) % L <= (c1 - c0) % L + 5.0 for c0, c1, *_ in r.bends), s_off
        assert (s_off - e["start_s"]) % L <= (b0 - e["start_s"]) % L + 15.0, (s_off, b0)


def test_eval_starts_unseen_by_default_recording(town01):
    rec = town01.routes["loop_ccw"]
    for s in town01.eval_starts():
        assert s.route == "loop_cw"
        P = town01.routes["loop_cw"].point_at(s.s)
        _, _, lat = rec.project(P[None])
        assert abs(lat[0]) >= LANE_WIDTH * 0.99          # the other lane, never driven by loop_ccw


def test_eval_is_deterministic_and_noise_hurts(town01):
    a = evaluate("expert", town=town01, episodes=3, frames=60, noise=0.5, seed=3)
    b = evaluate("expert", town=town01, episodes=3, frames=60, noise=0.5, seed=3)
    c = evaluate("expert", town=town01, episodes=3, frames=60, noise=0.5, seed=4)
    assert a == b
    assert a["episodes"][0]["path"] != c["episodes"][0]["path"]


def test_callable_policy_gets_frames(town01):
    seen = []

    def policy(rgb, depth, T_wc):
        seen.append((rgb.shape, rgb.dtype, depth.shape, depth.dtype, T_wc.shape))
        return 0.0

    res = evaluate(policy, town=town01, episodes=1, frames=5)
    assert seen[0] == ((192, 640, 3), np.uint8, (192, 640), np.float32, (4, 4))
    assert len(seen) == 5 and res["episodes"][0]["frames"] == 5


def test_pure_pursuit_corrects_offset(town01):
    r = town01.routes["loop_ccw"]
    v = Vehicle.on_route(r, 20.0)
    yaw = v.state.yaw
    v.state.x += 1.0 * np.sin(yaw)        # 1 m to the right of the lane centre
    v.state.y -= 1.0 * np.cos(yaw)
    pp = PurePursuit(r)
    assert pp(v.state) < 0                # steer left (negative)
    for _ in range(60):
        v.step(pp(v.state))
    _, _, lat = r.project(np.array([[v.state.x, v.state.y]]))
    assert abs(lat[0]) < 0.05


def test_expert_lap_drives_one_lap_on_the_lane_centre(town01):
    r, p = town01.routes["loop_cw"], VehicleParams()
    laps = [(i, (v.state.x, v.state.y)) for i, v in expert_lap(r, p, every=25)]   # one vehicle, stepped on
    assert [i for i, _ in laps] == list(range(0, lap_frames(r, p), 25))
    xy = np.array([q for _, q in laps])
    _, s, lat = r.project(xy)
    assert np.abs(lat).max() < 0.3                        # on the lane centre all lap
    assert s.max() > r.length - 2 * 25 * p.speed * p.dt   # and round it (the last point may project on the start)


def test_record_drive_layout(tmp_path, town01):
    out = record_drive(tmp_path / "d", town=town01, frames=6, depth_format="png16", noise=0.3, seed=1)
    frames = sorted((out / "frames").glob("*.png"))
    assert [f.name for f in frames][:2] == ["000000.png", "000001.png"] and len(frames) == 6
    K = json.loads((out / "intrinsics.json").read_text())
    assert set(K) == {"fx", "fy", "cx", "cy", "width", "height"} and K["width"] == 640
    ts = np.loadtxt(out / "timestamps.txt")
    np.testing.assert_allclose(ts, np.arange(6) * 0.1)
    P = np.loadtxt(out / "gt" / "poses.txt")
    assert P.shape == (6, 12)
    T0 = np.vstack([P[0].reshape(3, 4), [0, 0, 0, 1]])
    steps = np.linalg.norm(np.diff(P[:, [3, 7, 11]], axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.5, atol=0.01)        # 5 m/s x 0.1 s
    d = cv2.imread(str(out / "gt" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (192, 640)
    _, ref = Renderer(town01).render(T0)
    ok = (ref > 0) & (ref < 65)
    assert np.abs(d[ok] / 1000.0 - ref[ok]).max() <= 0.0006   # mm rounding (+ %.9g poses)
    rgb = cv2.imread(str(frames[0]))[:, :, ::-1]
    assert np.array_equal(rgb, Renderer(town01).render(T0)[0])
    steer = np.loadtxt(out / "gt" / "steer.txt")
    assert steer.shape == (6,)
    ex = np.loadtxt(out / "gt" / "executed_steer.txt")
    assert np.all(np.abs(ex) <= VehicleParams().max_steer)
    meta = json.loads((out / "gt" / "sim.json").read_text())
    assert meta["town"] == "town01" and meta["noise"] == 0.3


def test_record_drive_npy_and_errors(tmp_path, town01):
    out = record_drive(tmp_path / "n", town=town01, frames=2, route="loop_cw@100")
    d = np.load(out / "gt" / "depth" / "000001.npy")
    assert d.dtype == np.float32 and d.shape == (192, 640)
    with pytest.raises(CloudaugError, match="not empty"):
        record_drive(tmp_path / "n", town=town01, frames=2)
    with pytest.raises(CloudaugError, match="frames"):
        record_drive(tmp_path / "z", town=town01, frames=0)
    with pytest.raises(CloudaugError, match="route"):
        record_drive(tmp_path / "r", town=town01, frames=1, route="nowhere")


def test_noise_injection_recording_labels_expert(tmp_path, town01):
    out = record_drive(tmp_path / "noisy", town=town01, frames=80, noise=0.5, seed=2,
                       camera=Camera.from_fov(160, 48, 90))          # small frames: labels matter here
    steer = np.loadtxt(out / "gt" / "steer.txt")
    ex = np.loadtxt(out / "gt" / "executed_steer.txt")
    assert np.abs(ex - steer).max() > 0.1                    # perturbations were injected
    # the expert corrects: its command opposes the accumulated perturbation
    P = np.loadtxt(out / "gt" / "poses.txt")
    r = town01.routes["loop_ccw"]
    p = VehicleParams()
    rear = [vehicle_state_from_camera(np.vstack([row.reshape(3, 4), [0, 0, 0, 1]]), p) for row in P]
    _, _, lat = r.project(np.array([[s.x, s.y] for s in rear]))
    assert np.abs(lat).max() > 0.1 and np.abs(lat).max() < LANE_WIDTH / 2
    corr = np.corrcoef(lat[5:], steer[5:])[0, 1]            # left of centre (lat>0) -> steer right (>0)
    assert corr > 0.3


def test_cli_errors_exit_2(tmp_path):
    from click.testing import CliRunner
    from cloudaug.cli import main
    run = CliRunner()
    r = run.invoke(main, ["sim", "record", "--out", str(tmp_path / "a"), "--town", "town9", "--frames", "2"])
    assert r.exit_code == 2 and "error:" in r.output and "town01" in r.output
    r = run.invoke(main, ["sim", "record", "--out", str(tmp_path / "b"), "--frames", "0"])
    assert r.exit_code == 2 and "frames" in r.output
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = run.invoke(main, ["sim", "record", "--out", str(blocker / "sub"), "--frames", "2"])
    assert r.exit_code == 2 and "cannot write" in r.output
    r = run.invoke(main, ["sim", "eval", "missing.pt"])
    assert r.exit_code == 2 and "not found" in r.output
    r = run.invoke(main, ["sim", "eval", "expert", "--episodes", "2", "--frames", "20", "--json"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.output)
    assert js["ratio_on_lane"] == 1.0 and len(js["episodes"]) == 2


@pytest.mark.slow
def test_augment_fidelity_benchmark_quick(tmp_path):
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "fid.md"
    subprocess.run([sys.executable, str(root / "scripts" / "augment_fidelity.py"), "--quick",
                    "--frames", "120", "--out", str(out)], check=True, cwd=root)
    js = json.loads(out.with_suffix(".json").read_text())
    assert js["summary"]["none@2.0"]["coverage"] < js["summary"]["all@2.0"]["coverage"]
    assert js["summary"]["missing@0.5"]["precision_dense"] > 0.95
