"""The dynamic-point test of the fill-in (`missing_static` and friends, cloudaug/fill_in.py)
and the ghost measurement (cloudaug/sim/ghosts.py) against the simulator's truth."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cloudaug.augment import Drive, lateral_motions, synthesize_frame
from cloudaug.clouds import frame_cloud
from cloudaug.config import CloudsConfig, TrajectoriesConfig
from cloudaug.fill_in import FILL_IN, static_mask
from cloudaug.geometry import Camera, backproject


def _forward_poses(n: int, step: float = 0.5) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = step * np.arange(n)          # the camera drives along its own z axis
    return T


def test_static_mask_drops_what_the_neighbours_see_through():
    """A wall 20 m ahead of frame 0 (static) and a box 6 m ahead that only frame 3 sees
    (it moved away): the neighbours' depth (the wall, nearer as the camera advances) keeps
    every wall point and drops every box point."""
    cam = Camera.from_fov(64, 32, 90.0)
    T = _forward_poses(7)
    depth = np.stack([np.full((32, 64), 20.0 - 0.5 * k, np.float32) for k in range(7)])
    a = 3
    depth_a = depth[a].copy()
    depth_a[10:20, 20:40] = 6.0
    depth[a] = depth_a
    P = backproject(depth_a, cam)
    car = np.zeros((32, 64), bool)
    car[10:20, 20:40] = True
    keep = static_mask(P, a, T, depth, cam)
    assert not keep[car.ravel()].any()
    assert keep[~car.ravel()].all()
    # a point the neighbours see in front of it (occluded there, not contradicted) stays
    near = depth.copy()
    near[[1, 2, 4, 5]] = 1.0
    assert static_mask(P, a, T, near, cam).all()


def test_the_static_modes_declare_dense_depth():
    for name in ("missing_static", "visible_static", "all_static"):
        m = FILL_IN.get(name)
        assert m.dynamic_test and m.needs_dense_depth and m.uses_neighbours
    assert not FILL_IN.get("missing").dynamic_test
    assert TrajectoriesConfig(fill_in="missing_static").fill_in == "missing_static"


@pytest.fixture(scope="module")
def traffic_drive(tmp_path_factory):
    """Frames 0-47 of the measured drive (clutter01, 10 vehicles): an oncoming van passes
    on the left around frames 28-44, so the +-2 m views of bases 38-46 fill in its old
    positions from preceding frames."""
    from cloudaug.sim import record_drive
    from cloudaug.sim.ghosts import load_drive
    out = record_drive(tmp_path_factory.mktemp("t") / "d", town="clutter01", frames=48, traffic=10, threads=1)
    d = load_drive(out)
    clouds = [frame_cloud(dep, rgb, d.camera, CloudsConfig()) for dep, rgb in zip(d.depth, d.rgb)]
    return d, clouds


def test_missing_static_removes_the_ghosts_of_moving_vehicles(traffic_drive):
    from cloudaug.sim.ghosts import ghost_mask, ghost_stats, reference_ghosts
    d, clouds = traffic_drive
    bases = range(36, 40)
    off = ghost_stats(d, "missing", (-2.0, 2.0), bases=bases, clouds=clouds)
    on = ghost_stats(d, "missing_static", (-2.0, 2.0), bases=bases, clouds=clouds)
    assert off["ghosts"] > 200                         # the paper's fill-in copies the van
    assert on["ghosts"] <= 0.05 * off["ghosts"]
    assert reference_ghosts(d, bases, clouds=clouds) == 0.0   # base frames' own points are never ghosts
    # the test costs few points of the static world: what `missing` fills in there stays
    none = ghost_stats(d, "none", (-2.0, 2.0), bases=bases, clouds=clouds)
    filled_off = off["static_points"] - none["static_points"]
    filled_on = on["static_points"] - none["static_points"]
    assert filled_off > 1000 and filled_on >= 0.99 * filled_off
    # and the base frame's own points are all kept, in front: the static mode only filters priors
    drive = Drive(clouds=clouds, T_wc=d.T_wc, camera=d.camera, depth=d.depth)
    big = replace(CloudsConfig(), num_points=400_000)
    T = lateral_motions([0.0])
    ref = synthesize_frame(drive, 38, T, big, TrajectoriesConfig(fill_in="missing_static"))[0]
    ref_none = synthesize_frame(drive, 38, T, big, TrajectoriesConfig(fill_in="none"))[0]
    assert ref[1] == ref_none[1]
    assert not ghost_mask(d, 38, T[0], ref[0][:ref[1]]).any()


def test_ghost_test_flags_a_point_off_every_surface(traffic_drive):
    """Analytic: a point 1 m above the road 3 m ahead (before the first vehicle) is a ghost; the same
    point on the road, or on a vehicle's box at that frame, is not."""
    from cloudaug.sim.ghosts import ghost_mask
    from cloudaug.sim.traffic import boxes_from_record
    d, _ = traffic_drive
    b = 20
    T_wc = d.T_wc[b]
    ahead = T_wc[:3, 3] + 3.0 * T_wc[:3, 2]
    road = ahead.copy()
    road[2] = 0.0
    air = road + np.array([0, 0, 1.0])
    box = boxes_from_record(d.traffic, b)[0]
    on_box = box.centre + np.array([0, 0, box.half[2]])         # the middle of its top face
    P_w = np.stack([road, air, on_box])
    P_c = (P_w - T_wc[:3, 3]) @ T_wc[:3, :3]
    assert ghost_mask(d, b, np.eye(4), P_c).tolist() == [False, True, False]


def test_moving_filter_finds_the_vehicles_from_earlier_frames(traffic_drive):
    """The run-time filter (cloudaug/moving.py: earlier frames only) against the simulator's
    instance masks: most moving-vehicle pixels within 20 m go, few static ones."""
    from cloudaug.sim.ghosts import moving_filter_stats
    d, _ = traffic_drive
    st = moving_filter_stats(d)
    assert st["vehicle_pixels_20m"] > 100_000        # the drive has vehicles within 20 m
    assert st["vehicle_pixels_dropped"] > 0.8         # measured 0.85
    assert st["static_pixels_dropped"] < 0.05         # measured 0.029
