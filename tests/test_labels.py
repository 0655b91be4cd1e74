import numpy as np
import pytest

from cloudaug.sim.analytic import circle_drive, straight_drive
from cloudaug.augment import lateral_motions
from cloudaug.labels import (delta_x, delta_x_for_offsets, lookahead_targets, path_arclength,
                             pure_pursuit_alpha, pursuit_curvature_gain, steering_from_dx)
from cloudaug.sim.vehicle import Vehicle, VehicleParams, VehicleState, camera_pose

OFFSETS = np.linspace(-2, 2, 10)


def test_straight_drive_dx_is_minus_offset():
    T = straight_drive(40, step=0.5)
    tg = lookahead_targets(T, lookahead_m=5.0)
    for b in range(0, 30):
        assert tg.valid[b]
        dx = delta_x_for_offsets(T[b], lateral_motions(OFFSETS), tg.position_w[b])
        np.testing.assert_allclose(dx, -OFFSETS, atol=1e-3)


@pytest.mark.parametrize("right", [True, False])
@pytest.mark.parametrize("radius", [12.0, 30.0])
def test_constant_curvature_dx_matches_circle_geometry(radius, right):
    L = 6.0
    T = circle_drive(80, radius, step=0.4, right=right)
    tg = lookahead_targets(T, lookahead_m=L)
    th = L / radius
    x_target = (1 if right else -1) * radius * (1 - np.cos(th))   # target in the base camera frame
    for b in (0, 10, 40):
        dx = delta_x_for_offsets(T[b], lateral_motions(OFFSETS), tg.position_w[b])
        np.testing.assert_allclose(dx, x_target - OFFSETS, atol=0.01)


def test_target_is_a_path_distance_not_a_frame_count():
    # irregular spacing (speed changes, dropped frames) on a straight line
    z = np.cumsum(np.r_[0, np.random.default_rng(0).uniform(0.1, 1.5, 60)])
    T = np.stack([np.eye(4)] * len(z))
    T[:, 2, 3] = z
    tg = lookahead_targets(T, 7.0)
    idx = np.nonzero(tg.valid)[0]
    np.testing.assert_allclose(tg.position_w[idx, 2] - z[idx], 7.0, atol=1e-9)
    # frames within 7 m of the end have no target and are flagged
    assert not tg.valid[z > z[-1] - 7.0 + 1e-9].any()
    assert tg.valid[z <= z[-1] - 7.0].all()


def test_arclength_and_steering():
    T = straight_drive(5, step=2.0)
    np.testing.assert_allclose(path_arclength(T), [0, 2, 4, 6, 8])
    a = pure_pursuit_alpha(2.7, 5.0)
    assert a == pytest.approx(2 * 2.7 / 25)
    # pure pursuit: delta = atan(2 L sin(eta) / ld) with sin(eta) = dx / ld
    dx = 1.2
    assert steering_from_dx(dx, a) == pytest.approx(np.arctan(2 * 2.7 * (dx / 5.0) / 5.0))
    assert steering_from_dx(100.0, a, max_steer=0.5) == pytest.approx(0.5)
    assert np.sign(steering_from_dx(-1.0, 0.3)) == -1


def _bend_offset(radius: float, alpha: float, p: VehicleParams, lookahead: float) -> float:
    """Mean distance (m, + = outside) of the rear axle from a circle of `radius` over the
    second half of a drive that steers atan(alpha * dx) with the labels' Δx: the target
    `lookahead` of path ahead, on the reference camera path, of the nearest reference frame."""
    th = np.linspace(0.0, 1.5 * np.pi, 4000)                     # counter-clockwise: a left bend
    ref = np.stack([camera_pose(VehicleState(radius * np.cos(t), radius * np.sin(t), t + np.pi / 2), p)
                    for t in th])
    tg = lookahead_targets(ref, lookahead)
    veh = Vehicle(VehicleState(radius, 0.0, np.pi / 2), p)
    offs = []
    for _ in range(int(0.8 * np.pi * radius / (p.speed * p.dt))):
        T = veh.camera_pose()
        j = int(np.argmin(np.linalg.norm(ref[:, :3, 3] - T[:3, 3], axis=1)))
        veh.step(float(steering_from_dx(delta_x(T, tg.position_w[j]), alpha, p.max_steer)))
        offs.append(np.hypot(veh.state.x, veh.state.y) - radius)
    return float(np.mean(offs[len(offs) // 2:]))


@pytest.mark.parametrize("radius", [10.0, 25.0])
def test_label_steering_keeps_the_bend_with_the_camera_ahead_of_the_axle(radius):
    """A kinematic car steered by its labels' Δx (δ = atan(α·Δx)) stays on a bend when α
    counts the camera's distance ahead of the rear axle; α = 2W/L² (the camera taken for
    the axle) oversteers and cuts the bend by ~L·a/R (0.45 m at R = 10 m: a quarter lane)."""
    p, L = VehicleParams(speed=8.0, dt=1 / 30), 5.0                # a dash-cam car: camera 1.25 m ahead
    assert pursuit_curvature_gain(L, 0.0) == pytest.approx(2 / L ** 2)
    assert pure_pursuit_alpha(p.wheelbase, L, p.cam_forward) == pytest.approx(2 * p.wheelbase / (L ** 2 + 2.5 * L))
    kept = _bend_offset(radius, pure_pursuit_alpha(p.wheelbase, L, p.cam_forward), p, L)
    cut = _bend_offset(radius, pure_pursuit_alpha(p.wheelbase, L), p, L)
    assert abs(kept) < 0.15 * 10 / radius
    assert cut < -0.5 * L * p.cam_forward / radius
