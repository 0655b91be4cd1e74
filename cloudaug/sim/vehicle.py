"""Kinematic bicycle vehicle, its footprint and camera mount, and the pure-pursuit expert.

Steering convention: radians, POSITIVE TURNS RIGHT (the sign of the label delta =
atan(alpha * dx) with dx > 0 to the right, docs/architecture.md). The state is the rear-axle centre
(x, y) in the world (z up) and the heading yaw (counter-clockwise from +x).
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from cloudaug.geometry import rot_x
from cloudaug.sim.roads import Route


@dataclass(frozen=True)
class VehicleParams:
    wheelbase: float = 2.5          # m
    length: float = 4.0             # m
    width: float = 1.7              # m
    rear_overhang: float = 0.75     # m behind the rear axle
    max_steer: float = 0.6          # rad, steering limit
    speed: float = 5.0              # m/s, fixed
    dt: float = 0.1                 # s per step (and per recorded frame)
    cam_forward: float = 1.25       # m ahead of the rear axle (the vehicle centre)
    cam_height: float = 1.5         # m above the ground
    cam_pitch: float = 0.0          # rad, + looks down


@dataclass
class VehicleState:
    x: float
    y: float
    yaw: float

    def copy(self) -> "VehicleState":
        return VehicleState(self.x, self.y, self.yaw)


class Vehicle:
    def __init__(self, state: VehicleState, params: VehicleParams | None = None):
        self.p = params or VehicleParams()
        self.state = state.copy()
        self._fp_local = _footprint_local(self.p)

    @staticmethod
    def on_route(route: Route, s: float, params: VehicleParams | None = None) -> "Vehicle":
        """A vehicle with its rear axle on the route's lane centre at arc length s."""
        xy = route.point_at(s)
        return Vehicle(VehicleState(float(xy[0]), float(xy[1]), float(route.heading_at(s))), params)

    def step(self, steer: float) -> None:
        """Advance dt at fixed speed with steering `steer` (rad, + = right), clipped."""
        p, st = self.p, self.state
        d = float(np.clip(steer, -p.max_steer, p.max_steer))
        kappa = -np.tan(d) / p.wheelbase          # + = left (counter-clockwise)
        ds = p.speed * p.dt
        if abs(kappa) < 1e-9:
            st.x += ds * np.cos(st.yaw)
            st.y += ds * np.sin(st.yaw)
        else:
            y1 = st.yaw + kappa * ds
            st.x += (np.sin(y1) - np.sin(st.yaw)) / kappa
            st.y -= (np.cos(y1) - np.cos(st.yaw)) / kappa
            st.yaw = float(np.arctan2(np.sin(y1), np.cos(y1)))

    def footprint(self) -> np.ndarray:
        """Points (M, 2) sampled every <= 0.25 m on the outline of the body rectangle."""
        c, s = np.cos(self.state.yaw), np.sin(self.state.yaw)
        R = np.array([[c, -s], [s, c]])
        return self._fp_local @ R.T + (self.state.x, self.state.y)

    def camera_pose(self) -> np.ndarray:
        return camera_pose(self.state, self.p)


def _footprint_local(p: VehicleParams) -> np.ndarray:
    x0, x1 = -p.rear_overhang, p.length - p.rear_overhang
    y0, y1 = -p.width / 2, p.width / 2
    nx = int(np.ceil(p.length / 0.25)) + 1
    ny = int(np.ceil(p.width / 0.25)) + 1
    xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    pts = np.concatenate([np.c_[xs, np.full(nx, y0)], np.c_[xs, np.full(nx, y1)],
                          np.c_[np.full(ny, x0), ys], np.c_[np.full(ny, x1), ys]])
    return pts


def camera_pose(state: VehicleState, p: VehicleParams) -> np.ndarray:
    """T_wc (4x4) of the vehicle's camera: OpenCV axes (x right, y down, z forward)."""
    c, s = np.cos(state.yaw), np.sin(state.yaw)
    f = np.array([c, s, 0.0])
    r = np.array([s, -c, 0.0])
    dn = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([r, dn, f], axis=1) @ rot_x(-p.cam_pitch)
    T[:3, 3] = (state.x + p.cam_forward * c, state.y + p.cam_forward * s, p.cam_height)
    return T


def has_dx_output(policy) -> bool:
    """A model policy with a Δx output (a Steerer, or one a DashcamPolicy wraps), which the
    vehicle's geometry can turn into a steering angle; an RGB policy steers directly."""
    return hasattr(getattr(policy, "inner", policy), "for_vehicle")


def steer_for_vehicle(policy, p: VehicleParams) -> bool:
    """Make a policy with a Δx output steer atan(W·κ) for this vehicle's wheelbase, camera
    position and limit; False if it has none."""
    if not has_dx_output(policy):
        return False
    getattr(policy, "inner", policy).for_vehicle(p.wheelbase, p.cam_forward, p.max_steer)
    return True


def vehicle_state_from_camera(T_wc: np.ndarray, p: VehicleParams) -> VehicleState:
    """Inverse of camera_pose for a level camera mount."""
    f = T_wc[:3, 2]
    yaw = float(np.arctan2(f[1], f[0]))
    x = T_wc[0, 3] - p.cam_forward * np.cos(yaw)
    y = T_wc[1, 3] - p.cam_forward * np.sin(yaw)
    return VehicleState(float(x), float(y), yaw)


class PurePursuit:
    """The expert: pure pursuit from the rear axle onto the route's lane centre.

    steer = atan(2 L dx / ld^2) with dx the target's offset to the right of the vehicle,
    the target lying `lookahead` metres (path length) beyond the nearest route point.
    """

    def __init__(self, route: Route, params: VehicleParams | None = None, lookahead: float | None = None):
        self.route = route
        self.p = params or VehicleParams()
        self.lookahead = float(lookahead) if lookahead is not None else max(3.0, 0.9 * self.p.speed)
        self.hint: int | None = None

    def reset(self) -> None:
        self.hint = None

    def __call__(self, state: VehicleState) -> float:
        seg, s, _ = self.route.project(np.array([[state.x, state.y]]), self.hint)
        self.hint = int(seg[0])
        tgt = self.route.point_at(s[0] + self.lookahead)
        dxw, dyw = tgt[0] - state.x, tgt[1] - state.y
        c, sn = np.cos(state.yaw), np.sin(state.yaw)
        right = dxw * sn - dyw * c            # offset to the right of the heading
        ld2 = dxw * dxw + dyw * dyw
        return float(np.arctan(2.0 * self.p.wheelbase * right / max(ld2, 1e-6)))


def lap_frames(route: Route, p: VehicleParams) -> int:
    """Frames of one lap of `route` at the vehicle's speed."""
    return int(route.length / (p.speed * p.dt))


def expert_lap(route: Route, p: VehicleParams, every: int = 1) -> Iterator[tuple[int, Vehicle]]:
    """The expert (pure pursuit) driving one lap of `route` from its start: (frame, vehicle)
    at every `every`-th frame, before the frame's step (one vehicle, stepped on after each yield)."""
    veh, expert = Vehicle.on_route(route, 0.0, p), PurePursuit(route, p)
    for i in range(lap_frames(route, p)):
        if i % every == 0:
            yield i, veh
        veh.step(expert(veh.state))


class RouteJoiner:
    """Pure pursuit of `route` wherever the car drives on it (within `half` metres of its
    lane centre, heading within 30 degrees), else of `fallback` (the start's route) until
    the car meets `route` again. With route = a tour, a scripted driver that takes every
    branch it can, from any start."""

    def __init__(self, route: Route, fallback: Route, params: VehicleParams | None = None, half: float = 1.75):
        self.main, self.fallback = PurePursuit(route, params), PurePursuit(fallback, params)
        self.half = float(half)
        self.joined = False

    def reset(self) -> None:
        self.main.reset()
        self.fallback.reset()
        self.joined = False

    def __call__(self, state: VehicleState) -> float:
        if not self.joined:
            seg, _, lat = self.main.route.project(np.array([[state.x, state.y]]))
            d = self.main.route.seg_dir[seg[0]]
            aligned = d @ np.array([np.cos(state.yaw), np.sin(state.yaw)]) > np.cos(np.radians(30))
            self.joined = bool(abs(lat[0]) <= self.half and aligned)
            self.main.hint = int(seg[0]) if self.joined else None
        return (self.main if self.joined else self.fallback)(state)
