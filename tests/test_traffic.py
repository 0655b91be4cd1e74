"""Traffic in the simulator (cloudaug/sim/traffic.py): analytic depth and masks of a vehicle,
traffic=0 output unchanged, gap keeping, collisions with traffic in the closed loop."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.sim import Renderer, Vehicle, build_town, evaluate, record_drive
from cloudaug.sim import traffic as tr


@pytest.fixture(scope="module")
def town01():
    return build_town("town01")


def _one_car_ahead(town, gap_m: float, kind: int = 1):
    """Ego on loop_ccw at s = 5 m (a long straight) and one vehicle of `kind` whose rear
    face lies `gap_m` ahead of the camera, in the same lane."""
    p = Vehicle.on_route(town.routes["loop_ccw"], 5.0).p
    ego = Vehicle.on_route(town.routes["loop_ccw"], 5.0)
    traf = tr.Traffic(town, 1, seed=0, ego_route="loop_ccw", ego_s=5.0)
    car = traf.cars[0]
    car.kind = kind
    car.s = 5.0 + p.cam_forward + gap_m + tr.KINDS[kind][1] / 2
    return ego, traf, car


def test_vehicle_depth_and_mask_match_the_analytic_box(town01):
    ren = Renderer(town01, threads=1)
    ego, traf, car = _one_car_ahead(town01, 10.0, kind=1)
    T = ego.camera_pose()
    rgb, depth, inst = ren.render_traffic(T, traf.boxes())
    cam = ren.camera
    name, L, W, clr, hb, lc, hc, back = tr.KINDS[1]
    # the rear face of the body: a plane perpendicular to the optical axis 10 m ahead,
    # spanning x in +-W/2 around the lane centre and heights clr .. clr + hb
    h = ego.p.cam_height
    u0, u1 = cam.cx - cam.fx * (W / 2) / 10.0, cam.cx + cam.fx * (W / 2) / 10.0
    v0, v1 = cam.cy + cam.fy * (h - clr - hb) / 10.0, cam.cy + cam.fy * (h - clr) / 10.0
    uu, vv = np.meshgrid(np.arange(int(np.ceil(u0)) + 1, int(np.floor(u1))),
                         np.arange(int(np.ceil(v0)) + 1, int(np.floor(v1))))
    assert uu.size > 100
    np.testing.assert_allclose(depth[vv, uu], 10.0, atol=2e-4)
    assert np.all(inst[vv, uu] == car.id)
    # nothing of the car is nearer than its rear face; nothing is seen outside the
    # projection of its two boxes (all 16 corners), and the static world keeps id 0
    m = inst == car.id
    assert depth[m].min() == pytest.approx(10.0, abs=2e-4)
    Pc = np.concatenate([b.corners() for b in traf.boxes()])
    Pc = (Pc - T[:3, 3]) @ T[:3, :3]
    u = cam.fx * Pc[:, 0] / Pc[:, 2] + cam.cx
    v = cam.fy * Pc[:, 1] / Pc[:, 2] + cam.cy
    rows, cols = np.nonzero(m)
    assert cols.min() >= np.floor(u.min()) and cols.max() <= np.ceil(u.max())
    assert rows.min() >= np.floor(v.min()) and rows.max() <= np.ceil(v.max())
    # the silhouette fills the projected box: the pixel rows of the projection are covered
    assert rows.max() >= np.floor(v.max()) - 1 and rows.min() <= np.ceil(v.min()) + 1
    # where the car is seen, the town alone would be seen farther (or sky)
    static = ren.depth(T)
    assert np.all((static[m] == 0) | (static[m] > depth[m]))
    assert np.array_equal(static[~m], depth[~m])
    # the car's pixels have the car's colours: rendering without it changes exactly them
    rgb0, _ = ren.render(T)
    assert np.array_equal(rgb0[~m], rgb[~m])


def test_traffic_zero_writes_what_the_static_renderer_renders(tmp_path):
    """traffic=0 leaves a recording as it was before traffic existed: every frame and depth
    map is the static renderer's at the recorded pose, an empty traffic cast changes no
    pixel, and no traffic file or key is written. (This compared a sha256 of the files
    until a fresh install of the same pinned ranges changed the rendered bits.)"""
    out = record_drive(tmp_path / "d", town="clutter01", frames=4, threads=1)
    ren = Renderer(build_town("clutter01"), threads=1)
    poses = np.loadtxt(out / "gt" / "poses.txt").reshape(-1, 3, 4)
    assert len(poses) == 4
    for i, P in enumerate(poses):
        T = np.vstack([P, [0, 0, 0, 1]])
        rgb, depth = ren.render(T)
        png = cv2.imread(str(out / "frames" / f"{i:06d}.png"))[:, :, ::-1]
        assert np.array_equal(png, rgb)
        np.testing.assert_array_equal(np.load(out / "gt" / "depth" / f"{i:06d}.npy"), depth)
        rgb_t, depth_t, inst = ren.render_traffic(T, [])
        assert np.array_equal(rgb_t, rgb) and np.array_equal(depth_t, depth) and not inst.any()
    assert not (out / "gt" / "instances").exists() and not (out / "gt" / "traffic.json").exists()
    assert "traffic" not in json.loads((out / "gt" / "sim.json").read_text())


def test_record_with_traffic_writes_consistent_ground_truth(tmp_path, town01):
    out = record_drive(tmp_path / "d", town="clutter01", frames=12, traffic=8, threads=1)
    meta = json.loads((out / "gt" / "traffic.json").read_text())
    assert len(meta["vehicles"]) == 8 and len(meta["poses"]) == 12
    assert json.loads((out / "gt" / "sim.json").read_text())["traffic"] == 8
    routes = {v["route"] for v in meta["vehicles"]}
    assert routes == {"loop_ccw", "loop_cw"}                      # ahead of us and oncoming
    town = build_town("clutter01")
    T = np.loadtxt(out / "gt" / "poses.txt").reshape(-1, 3, 4)
    seen = 0
    for f in (0, 11):
        inst = cv2.imread(str(out / "gt" / "instances" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
        dyn = cv2.imread(str(out / "gt" / "dynamic" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert inst.dtype == np.uint16 and np.array_equal(dyn > 0, inst > 0)
        depth = np.load(out / "gt" / "depth" / f"{f:06d}.npy")
        # every vehicle pixel back-projects onto the surface of its box in traffic.json
        boxes = tr.boxes_from_record(meta, f)
        v, u = np.nonzero(inst > 0)
        seen += len(v)
        cam = Renderer(town).camera
        Pc = np.stack([(u - cam.cx) / cam.fx * depth[v, u], (v - cam.cy) / cam.fy * depth[v, u], depth[v, u]], 1)
        Pw = Pc @ T[f, :, :3].T + T[f, :, 3]
        for i in np.unique(inst[v, u]):
            sel = inst[v, u] == i
            d = tr.distance_to_boxes(Pw[sel], [b for b in boxes if b.instance == i])
            assert d.max() < 2e-3
        # and static pixels are off every box
        vs, us = np.nonzero((inst == 0) & (depth > 0) & (depth < 30))
        Ps = np.stack([(us - cam.cx) / cam.fx * depth[vs, us], (vs - cam.cy) / cam.fy * depth[vs, us], depth[vs, us]], 1)
        assert tr.distance_to_boxes(Ps @ T[f, :, :3].T + T[f, :, 3], boxes).min() > 1e-3
    assert seen > 500


def test_gap_keeping_no_vehicle_drives_through_another(town01):
    traf = tr.Traffic(town01, 12, seed=3, ego_route="loop_ccw", ego_s=5.0)
    traf.cars[1].v_desired = 1.0                   # a slow leader: the ones behind must queue
    for _ in range(600):
        traf.step()
        fps = traf.footprints()
        for i in range(len(fps)):
            for j in range(i + 1, len(fps)):
                assert not tr._rect_overlap(*fps[i], *fps[j])
    speeds = [c.v for c in traf.cars]
    assert speeds[0] <= 1.0 + 1e-9                 # car 0 caught up with the slow car and queues
    for c in traf.cars:
        r = town01.routes[c.route]
        _, _, lat = r.project(traf.poses()[c.id - 1, :2][None])
        assert abs(lat[0]) < 1e-6                  # on its lane centre


def test_rect_overlap_is_exact():
    a = np.array([1.0, 0.0])
    assert tr._rect_overlap((0, 0), a, (2, 1), (3.9, 0), a, (2, 1))
    assert not tr._rect_overlap((0, 0), a, (2, 1), (4.1, 0), a, (2, 1))
    r = np.array([np.cos(0.7), np.sin(0.7)])
    assert not tr._rect_overlap((0, 0), a, (2, 1), (0, 3.2), r, (1.0, 0.5))


def test_a_collision_with_traffic_ends_the_episode(town01, monkeypatch):
    """A vehicle standing in the ego's lane ahead: the expert (it only steers) drives into
    it after the bumper gap / (5 m/s x 0.1 s) frames; the rest of the episode is off lane."""
    class Standing(tr.Traffic):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            for c in self.cars:
                c.v_desired = 0.0

    monkeypatch.setattr(tr, "Traffic", Standing)
    res = evaluate("expert", town=town01, episodes=1, frames=135, traffic=1)
    ep = res["episodes"][0]
    st = town01.eval_starts()[0]
    probe = Standing(town01, 1, [0, 0], st.route, st.s)
    car = probe.cars[0]
    p = probe.p
    r = town01.routes[car.route]
    s_ego = float(r.project(r.point_at(st.s)[None])[1][0]) + p.length - p.rear_overhang   # front bumper
    gap = np.mod(car.s - car.dims[1] / 2 - s_ego, r.length)
    expected = int(np.ceil(gap / (p.speed * p.dt))) - 1
    assert ep["collision"] and ep["collision_vehicle"] == car.id
    assert abs(ep["collision_frame"] - expected) <= 1
    assert ep["ratio_on_lane"] == pytest.approx(ep["collision_frame"] / 135)


def test_expert_keeps_clear_of_moving_traffic(town01):
    res = evaluate("expert", town=town01, episodes=3, frames=135, traffic=8)
    assert res["traffic"] == 8
    assert all(not e["collision"] and e["ratio_on_lane"] == 1.0 for e in res["episodes"])


def test_bad_traffic_count(tmp_path, town01):
    with pytest.raises(CloudaugError, match="--traffic"):
        record_drive(tmp_path / "x", town=town01, frames=2, traffic=-1)
    with pytest.raises(CloudaugError, match="--traffic"):
        evaluate("expert", town=town01, episodes=1, traffic=-2)


def test_a_camera_policy_sees_the_traffic(town01):
    """evaluate() renders the vehicles for callable policies: the depth it hands over is
    nearer than the empty town's somewhere (the car ahead), never farther."""
    ren = Renderer(town01, threads=1)
    seen = []

    def policy(rgb, depth, T_wc):
        seen.append((depth, ren.depth(T_wc)))
        return 0.0

    evaluate(policy, town=town01, episodes=1, frames=3, traffic=4, threads=1)
    assert len(seen) == 3
    for d, static in seen:
        nearer = (d > 0) & ((static == 0) | (d < static - 1e-3))
        assert nearer.sum() > 50
        assert np.all((d == static) | nearer)
