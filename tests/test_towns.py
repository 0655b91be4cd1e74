"""Town networks, generated towns (seed:N), clutter and the junction rule of the evaluation.

Geometry is checked against analytic truth: curvature from three-point circumradii of the
sampled road centres, distances between roads, perpendicular T-junctions, the kinematics
of a car drifting on a straight under constant steering.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cloudaug import CloudaugError
from cloudaug.sim import Renderer, Vehicle, VehicleParams, VehicleState, build_town, evaluate
from cloudaug.sim import textures as tx
from cloudaug.sim.town import (MIN_EVAL_STARTS, MIN_RADIUS, SIDEWALK_W, Town, UnknownTownError,
                               canonical_town_name, parse_town_name)
from cloudaug.sim.vehicle import PurePursuit

SEEDS = range(50)
EPISODE_M = 135 * 0.5          # the default episode: 135 frames at 5 m/s, dt 0.1 s


@pytest.fixture(scope="module")
def towns():
    """seed:0 .. seed:49, built once (about 0.2 s each)."""
    return {n: Town(f"seed:{n}") for n in SEEDS}


# ---- names ------------------------------------------------------------------------------

def test_town_names_parse_and_normalise():
    assert parse_town_name("town01") == ("town01", None)
    assert parse_town_name("seed:007") == ("seed:7", None)
    assert parse_town_name("seed:3:clutter=2") == ("seed:3", 2)
    assert canonical_town_name("clutter01") == "town01:clutter=2"
    for bad, why in (("seed:abc", "non-negative integer"), ("seed:-1", "non-negative integer"),
                     ("nowhere", "no such town"), ("town01:clutter=3", "clutter"), ("seed:", "integer"),
                     ("", "name")):
        with pytest.raises(UnknownTownError, match=why) as e:
            build_town(bad)
        assert isinstance(e.value, CloudaugError) and isinstance(e.value, ValueError)
        assert "\n" not in str(e.value) and "seed:N" in str(e.value)


def test_cli_takes_seed_towns_and_rejects_bad_ones(tmp_path):
    from click.testing import CliRunner
    from cloudaug.cli import main
    run = CliRunner()
    for bad in ("seed:abc", "nowhere"):
        r = run.invoke(main, ["sim", "eval", "expert", "--town", bad, "--episodes", "1", "--frames", "2"])
        assert r.exit_code == 2 and r.output.startswith("error:") and bad in r.output
    r = run.invoke(main, ["sim", "record", "--out", str(tmp_path / "d"), "--town", "seed:3", "--frames", "2"])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "d" / "gt" / "sim.json").read_text())
    assert meta["town"] == "seed:3" and meta["lane_width"] == build_town("seed:3").lane_width
    r = run.invoke(main, ["sim", "eval", "expert", "--town", "seed:12", "--episodes", "2", "--frames", "10", "--json"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.output)
    assert js["town"] == "seed:12" and js["ratio_on_lane"] == 1.0


def test_cli_evaluates_a_model_with_selfsup_depth_in_a_seed_town(tmp_path, monkeypatch):
    """`sim eval MODEL.pt --town seed:N --depth selfsup --depth-model DEPTH.pt --json` with a
    tiny (untrained) PointNet and depth network: the plumbing, not the score."""
    torch = pytest.importorskip("torch")
    from click.testing import CliRunner
    from cloudaug.cli import main
    from cloudaug.config import Config
    from cloudaug.depth.train import DepthModel, get_profile
    from cloudaug.geometry import Camera
    from cloudaug.model import train_pointnet

    class Clouds(torch.utils.data.Dataset):
        def __init__(self, n):
            g = np.random.default_rng(n)
            self.p = g.normal(0, 1, (n, 64, 3)).astype(np.float32)
            self.y = g.normal(0, 0.3, n).astype(np.float32)

        def __len__(self):
            return len(self.y)

        def __getitem__(self, i):
            return {"points": torch.from_numpy(self.p[i]), "dx": torch.tensor(self.y[i])}

    cfg = Config()
    meta = {"config": cfg.to_dict(), "config_hash": cfg.hash(), "camera": Camera.from_fov(640, 192, 90).to_dict()}
    model = tmp_path / "m.pt"
    train_pointnet(Clouds(16), model, profile="fast", val=Clouds(8), meta=meta, epochs=1, batch_size=8,
                   progress=False, log=None, model_overrides={"mlp": (16, 16, 32), "head": (16,)},
                   train_overrides={"num_points": 64})
    prof = get_profile("fast")
    depth = DepthModel(DepthModel.build(prof), {"width": prof.width, "height": prof.height,
                                                "profile": prof.to_dict()}).save(tmp_path / "d.pt")
    r = CliRunner().invoke(main, ["sim", "eval", str(model), "--town", "seed:5", "--depth", "selfsup",
                                  "--depth-model", str(depth), "--episodes", "1", "--frames", "3", "--json"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.output)
    assert js["town"] == "seed:5" and len(js["episodes"]) == 1 and 0.0 <= js["ratio_on_lane"] <= 1.0
    # by default (and with --steering vehicle) the model steers for the simulated car (its
    # wheelbase, camera 1.25 m ahead of its axle); --steering dataset keeps the dataset's alpha
    import cloudaug.sim
    seen: dict = {}
    monkeypatch.setattr(cloudaug.sim, "evaluate", lambda pol, **kw: seen.update(pol=pol) or {"episodes": []})
    p = VehicleParams()
    for flag, wheelbase in (([], p.wheelbase), (["--steering", "vehicle"], p.wheelbase), (["--steering", "dataset"], None)):
        r = CliRunner().invoke(main, ["sim", "eval", str(model), "--depth", "selfsup", "--depth-model", str(depth),
                                      *flag, "--json"])
        assert r.exit_code == 0, r.output
        assert json.loads(r.output)["steering"] == ("vehicle" if wheelbase else "dataset")
        assert seen["pol"].wheelbase_m == wheelbase
        if wheelbase:
            assert seen["pol"].camera_ahead_m == p.cam_forward
    r = CliRunner().invoke(main, ["sim", "eval", "expert", "--steering", "vehicle"])
    assert r.exit_code != 0 and "needs a PointNet model" in r.output


def test_experiment_accepts_seed_towns_and_rejects_bad_names(tmp_path):
    from cloudaug.experiment import run_experiment
    p = tmp_path / "x.yaml"
    p.write_text("experiment: {eval_towns: [town01, nowhere]}\n")
    with pytest.raises(CloudaugError, match="eval_towns: unknown town 'nowhere'"):
        run_experiment(p, cache=tmp_path / "c", results_dir=tmp_path / "r", progress=False)
    p.write_text("experiment: {record_town: 'seed:x'}\n")
    with pytest.raises(CloudaugError, match="record_town"):
        run_experiment(p, cache=tmp_path / "c", results_dir=tmp_path / "r", progress=False)
    from cloudaug.experiment import PROFILES, _check_towns, load_experiment_file
    import dataclasses
    _, over = load_experiment_file("datasets/unseen_towns.yaml")
    prof = _check_towns(dataclasses.replace(PROFILES["fast"], **{k: tuple(v) if isinstance(v, list) else v
                                                                 for k, v in over.items()}))
    assert "seed:1001" in prof.eval_towns and "seed:1004:clutter=2" in prof.eval_towns
    assert prof.record_routes == ("tour", "tour_cw")
    named = _check_towns(dataclasses.replace(PROFILES["fast"], eval_towns=("clutter01", "seed:3:clutter=0")))
    assert named.eval_towns == ("town01:clutter=2", "seed:3:clutter=0")
    with pytest.raises(CloudaugError, match="eval_steering: expected dataset or vehicle"):
        _check_towns(dataclasses.replace(PROFILES["fast"], eval_steering="sideways"))


# ---- generated geometry -----------------------------------------------------------------

def _circumradius(P: np.ndarray, gap: int) -> np.ndarray:
    """Radius of the circle through P[i - gap], P[i], P[i + gap] (inf on straights)."""
    a, b, c = P[:-2 * gap], P[gap:-gap], P[2 * gap:]
    ab, bc, ca = (np.linalg.norm(x - y, axis=1) for x, y in ((a, b), (b, c), (c, a)))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        return ab * bc * ca / (2 * cross)


def test_seeded_town_roads_have_drivable_curvature(towns):
    radii_seen = set()
    for n, t in towns.items():
        for r in t.roads:
            P = np.r_[r.centre, r.centre[:8]] if r.closed else r.centre
            R = _circumradius(P, 8)          # three points 2 m apart
            assert R.min() >= MIN_RADIUS - 0.05, (n, r.name, R.min())
        loop_r = {round(float(x)) for x in t.spec.radii}
        radii_seen |= loop_r
        assert len(loop_r) >= 2, n                       # bends of several radii in every town
    assert {10, 12, 15, 20, 25, 30} <= radii_seen


def test_seeded_town_roads_do_not_cross_except_at_junctions(towns):
    """Centre lines of different roads (or one road far along itself) stay at least two
    road-plus-sidewalk widths apart, except within a junction's reach."""
    for n, t in towns.items():
        clear = 2 * (2 * t.lane_width + SIDEWALK_W)       # curb to curb of two roads + sidewalks
        pts, road, s = [], [], []
        for k, r in enumerate(t.roads):
            P = r.centre[::4]                             # ~1 m apart
            pts.append(P)
            road.append(np.full(len(P), k))
            s.append(np.r_[0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        L0 = s[0][-1] + np.linalg.norm(pts[0][-1] - pts[0][0])
        pts, road, s = map(np.concatenate, (pts, road, s))
        junctions = np.array([j.point for j in t.junctions]).reshape(-1, 2)
        reach = t.lane_width + t.spec.fillet + clear
        for i, j in cKDTree(pts).query_pairs(clear, output_type="ndarray"):
            if road[i] == road[j]:
                ds = abs(s[i] - s[j])
                if road[i] == 0:
                    ds = min(ds, L0 - ds)
                if ds < 3 * clear:                        # neighbours along the same road
                    continue
            near = np.linalg.norm(junctions - pts[i], axis=1) < reach
            near &= np.linalg.norm(junctions - pts[j], axis=1) < reach
            assert near.any(), (n, pts[i], pts[j])


def test_branches_end_in_perpendicular_t_junctions_no_dead_ends(towns):
    all_towns = [build_town("town01"), build_town("town02")] + list(towns.values())
    with_junctions = 0
    for t in all_towns:
        loop = t.roads[0].centre
        tree = cKDTree(loop)
        for r in t.roads[1:]:
            for end, nxt in ((r.centre[0], r.centre[1]), (r.centre[-1], r.centre[-2])):
                d, i = tree.query(end)
                assert d < 0.2, (t.name, r.name, end)                  # both ends on the loop
                tan = loop[(i + 1) % len(loop)] - loop[i - 1]
                u = (nxt - end) / np.linalg.norm(nxt - end)
                assert abs(u @ tan / np.linalg.norm(tan)) < 1e-6       # at a right angle
        with_junctions += bool(t.junctions)
        assert len(t.junctions) == 2 * (len(t.roads) - 1)
        for tour in ("tour", "tour_cw"):              # the tours drive every branch
            if t.junctions:
                for r in t.roads[1:]:
                    mid = r.centre[len(r.centre) // 2]
                    d = np.min(np.linalg.norm(t.routes[tour].points - mid, axis=1))
                    assert d == pytest.approx(t.lane_width / 2, abs=0.05), (t.name, tour, r.name)
    seeded = list(towns.values())
    assert sum(bool(t.junctions) for t in seeded) >= 15          # T-junction towns ...
    assert sum(not t.junctions for t in seeded) >= 10            # ... and junction-free loops


def test_seeded_towns_vary_lane_width_scenery_and_clutter(towns):
    lw = np.array([t.lane_width for t in towns.values()])
    assert lw.min() >= 3.0 and lw.max() <= 3.8 and lw.max() - lw.min() > 0.5
    assert {t.spec.clutter for t in towns.values()} == {0, 1, 2}
    assert len({t.spec.palette.facades for t in towns.values()}) == len(towns)
    # the road measured on the ground map across a straight is two lanes wide
    for t in list(towns.values())[:10]:
        r = t.roads[0]
        i0, i1 = max(r.straight_runs(), key=lambda ab: ab[1] - ab[0])
        c = r.centre[(i0 + i1) // 2 % len(r.centre)]
        d = r.centre[((i0 + i1) // 2 + 1) % len(r.centre)] - c
        nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        u = np.arange(-12, 12, 0.01)
        on = t.drivable(c + u[:, None] * nrm)
        if t.in_junction(c[None])[0] or any(b.near(c + u[:, None] * nrm, 1.0) for b in t.bays):
            continue                                  # junction mouth or parking bay
        width = on.sum() * 0.01
        assert width == pytest.approx(2 * t.lane_width, abs=0.11), t.name


def test_same_seed_same_town_byte_identical_render():
    a, b, c = Town("seed:21"), Town("seed:21"), Town("seed:22")
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.ground_map, b.ground_map)
    T = Vehicle.on_route(a.routes["loop_ccw"], 30.0).camera_pose()
    ra, rb = Renderer(a).render(T), Renderer(b).render(T)
    assert np.array_equal(ra[0], rb[0]) and np.array_equal(ra[1], rb[1])
    assert a.spec != c.spec


# ---- starts, routes, the junction rule ----------------------------------------------------

def test_eval_starts_are_on_lane_with_road_ahead(towns):
    p = VehicleParams()
    for t in [build_town("town01"), build_town("town02")] + list(towns.values())[:25]:
        starts = t.eval_starts()
        assert len(starts) >= MIN_EVAL_STARTS and len({round(s.s, 3) for s in starts}) == len(starts)
        r = t.routes["loop_cw"]
        for st in starts:
            for ds in np.arange(0.0, EPISODE_M + 5.0, 2.5):      # the lane ahead of the episode
                v = Vehicle.on_route(r, st.s + ds, p)
                assert t.on_lane(v.footprint(), v.state.yaw), (t.name, st.s, ds)
        # unseen: the default recording never drives there in loop_cw's direction (it may
        # cross loop_cw's lane while turning at a junction, at right angles)
        rec = t.routes[t.default_record_route()]
        d_rec = np.diff(np.r_[rec.points, rec.points[:1]], axis=0)
        for st in starts:
            p0, h = r.point_at(st.s), r.heading_at(st.s)
            close = np.linalg.norm(rec.points - p0, axis=1) < 1.0
            cosang = d_rec[close] @ np.array([np.cos(h), np.sin(h)]) / np.linalg.norm(d_rec[close], axis=1)
            assert np.all(cosang < np.cos(np.radians(30))), (t.name, st.s)


def _drive(t, route_for_expert, start_route, s0, steps, steer=None):
    """(on-lane flags, collision step or None) of pure pursuit (or a fixed steer)."""
    v = Vehicle.on_route(start_route, s0)
    pp = PurePursuit(route_for_expert) if route_for_expert is not None else None
    on = []
    for i in range(steps):
        v.step(pp(v.state) if pp else steer)
        fp = v.footprint()
        if t.collides(fp):
            return on, i
        on.append(t.on_lane(fp, v.state.yaw))
    return on, None


@pytest.mark.parametrize("n", [1, 2, 6, 7, 8, 9, 10, 12])
def test_record_route_is_drivable_by_pure_pursuit(n):
    t = build_town(f"seed:{n}")
    name = t.default_record_route()
    r = t.routes[name]
    on, hit = _drive(t, r, r, t.default_record_start(name), int(r.length / 0.5))
    assert hit is None and np.mean(on) >= 0.99


def test_taking_the_side_branch_is_on_lane_but_leaves_the_route():
    """The issue's case: a scripted driver that turns into every branch it meets (pure
    pursuit of tour_cw, joined from loop_cw) stays on lane through every episode from
    every start, while it leaves loop_cw's own lane, which the old rule counted as off."""
    for name in ("town01", "town02", "seed:7", "seed:9"):
        t = build_town(name)
        res = evaluate("expert:tour_cw", town=t, keep_paths=False)
        eps = res["episodes"]
        assert res["ratio_on_lane"] == 1.0 and not any(e["collision"] for e in eps), name
        assert sum(e["route_lane_frames"] < e["frames"] for e in eps) >= 2, name
    with pytest.raises(CloudaugError, match="unknown route"):
        evaluate("expert:nowhere", town="town01", episodes=1, frames=2)


def test_drifting_car_leaves_lane_then_road_when_geometry_says():
    """Constant steering on a straight: the rear axle moves on a circle of radius
    L / tan(delta); the first frame with a footprint corner over the centre line is the
    first off-lane frame, over the far curb the collision."""
    p = VehicleParams()
    t = build_town("town01")
    r = t.routes["loop_ccw"]
    # the top straight of town01 (y = 130, x from 105 down to 62), driven west by loop_ccw
    _, s0, _ = r.project(np.array([[103.0, 130.0 + t.lane_width / 2]]))
    for delta in (-0.03, 0.03):                # left (into oncoming traffic) and right (curb)
        on, hit = _drive(t, None, r, float(s0[0]), 120, steer=delta)
        kappa = -np.tan(delta) / p.wheelbase   # + = left
        x0, y0 = Vehicle.on_route(r, float(s0[0])).state.x, 130.0 + t.lane_width / 2
        hw, lw = t.lane_width / 2, t.lane_width
        first_off = first_hit = None
        for k in range(1, 121):
            yaw = np.pi + kappa * k * p.speed * p.dt           # heading west, turning
            # exact arc: rear axle relative to the start, then the body's four corners
            x = x0 + (np.sin(yaw) - np.sin(np.pi)) / kappa
            y = y0 - (np.cos(yaw) - np.cos(np.pi)) / kappa
            fwd, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
            corners = [np.array([x, y]) + fwd * a + left * b for a in (-p.rear_overhang, p.length - p.rear_overhang)
                       for b in (-p.width / 2, p.width / 2)]
            lat = np.array([y0 - c[1] for c in corners])         # + = left of westward travel
            if first_off is None and (lat.max() > hw or lat.min() < -hw):
                first_off = k - 1
            if first_hit is None and (lat.max() > hw + lw or lat.min() < -hw):
                first_hit = k - 1
                break
        assert first_hit is not None and hit is not None and abs(hit - first_hit) <= 1, (delta, hit, first_hit)
        assert all(on[:first_off]) and not any(on[first_off + 1:]), (delta, first_off, on)
        if delta < 0:
            assert first_hit - first_off > 5    # crosses the oncoming lane before the far curb


def test_wrong_way_and_junction_area():
    t = build_town("town01")
    r = t.routes["loop_ccw"]
    v = Vehicle.on_route(r, 40.0)
    assert t.on_lane(v.footprint(), v.state.yaw)
    assert not t.on_lane(v.footprint(), v.state.yaw + np.pi)     # its lane, the wrong way
    # diagonally across a junction mouth (mid-turn) is on lane; the same pose on a plain
    # straight, over the centre line, is not
    j = t.junctions[0]
    for where, expect in ((j.point + j.n * 2.0, True), (np.array([85.0, 130.0]), False)):   # top straight
        yaw = np.arctan2(*(j.t + j.n)[::-1])
        veh = Vehicle(VehicleState(*where, yaw))
        assert t.on_lane(veh.footprint(), yaw) is expect


# ---- clutter ----------------------------------------------------------------------------

def test_clutter_meshes_render_and_parked_cars_are_obstacles():
    plain, busy = build_town("town01"), build_town("clutter01")
    mats = np.bincount(busy.face_material, minlength=tx.N_MATERIALS)
    for m in (tx.MAT_GLASS, tx.MAT_TYRE, tx.MAT_SIGN, tx.MAT_FENCE):
        assert mats[m] > 0, tx.MATERIAL_NAMES[m]
    assert mats[tx.MAT_CAR0:tx.MAT_CAR0 + tx.N_CARS].sum() > 0
    assert not plain.obstacles and len(busy.obstacles) >= 10
    assert np.bincount(plain.face_material, minlength=tx.N_MATERIALS)[tx.MAT_CAR0:].sum() == 0
    b = busy.bays[0]
    car = b.car
    # the bay is road, the car in it is not; a footprint over the car collides
    assert busy.drivable((b.a + b.t * 0.3 + b.nrm * (b.rh + 0.2))[None])[0]
    assert busy.collides(car.centre[None]) and not plain.collides(car.centre[None] - b.nrm * 2.0)
    # the camera, 0.7 m above the ground in the lane, looking square at the car's side:
    # the centre ray's z-depth is the distance to the car's near side
    eye = car.centre - b.nrm * 4.0
    f = np.array([*b.nrm, 0.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(f, [0, 0, 1.0]) * -1, [0, 0, -1.0], f], axis=1)
    T[:3, 0] = np.cross(T[:3, 1], T[:3, 2])
    T[:3, 3] = (*eye, 0.7)
    ren = Renderer(busy)
    d = ren.depth(T)
    cy, cx = ren.camera.height // 2, ren.camera.width // 2
    assert d[cy, cx] == pytest.approx(4.0 - car.half[1], abs=0.01)


def test_evaluation_counts_collisions_with_parked_cars():
    """Steering right into the kerb where a car is parked ends the episode on the car."""
    t = build_town("clutter01")
    b = next(x for x in t.bays if x.road == 0 and x.side == 1)     # right of loop_ccw
    r = t.routes["loop_ccw"]
    _, s, _ = r.project(b.car.centre[None])
    v = Vehicle.on_route(r, float(s[0]) - 6.0)
    for i in range(40):
        v.step(0.25)
        fp = v.footprint()
        if t.collides(fp):
            break
    assert t.collides(fp) and any(b.car.contains(fp))


@pytest.mark.slow
def test_every_seeded_record_route_and_eval_is_drivable(towns):
    """All 50 seeds: pure pursuit drives the whole default record route on lane; the
    expert scores 1 from every evaluation start of the first ten (about 2 minutes)."""
    for n, t in towns.items():
        name = t.default_record_route()
        r = t.routes[name]
        on, hit = _drive(t, r, r, t.default_record_start(name), int(r.length / 0.5))
        assert hit is None and np.mean(on) >= 0.99, n
        if n < 10:
            assert evaluate("expert", town=t, frames=135, keep_paths=False)["ratio_on_lane"] == 1.0, n
