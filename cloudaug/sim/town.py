"""Procedural towns: road network, lane-centre routes, scenery meshes, ground map.

A town is a closed loop of two-lane roads (straights joined by circular bends of several
radii, both left and right bends) plus dead-end spurs that meet the loop at T-junctions
and end at a barrier. The ground is ONE plane z = 0 whose material (asphalt, paint,
grass) comes from a 5 cm raster, so lane markings are exactly coplanar with the road (no
z-fighting, exact analytic depth). Sidewalks are raised 0.15 m strips with a vertical curb
face; buildings, poles, trees and barriers are trimesh primitives. All of it is
deterministic from (name, seed).

Routes: ``loop_ccw`` and ``loop_cw`` drive the loop in either direction, each in its own
(right-hand) lane. Recordings default to ``loop_ccw``; the evaluation starts lie on
``loop_cw`` ("unseen during training"), 20 m before each of its bends.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from cloudaug import CloudaugError
from cloudaug.sim import textures as tx
from cloudaug.sim.roads import LANE_WIDTH, ROAD_HALF, Road, Route, offset, rounded_path

SIDEWALK_W = 3.0        # m
CURB_H = 0.15           # m
GROUND_RES = 0.05       # m per ground-map cell
EVAL_LEAD_M = 20.0      # eval episodes start this far before a bend


class UnknownTownError(CloudaugError, ValueError):
    pass


@dataclass(frozen=True)
class TownSpec:
    loop: tuple                       # CCW vertices of the road centre loop
    radii: tuple                      # bend radius at each vertex (road centre)
    spurs: tuple                      # ((vertices...), (radii...)) dead-end roads
    palette: str
    building_height: tuple = (6.0, 18.0)
    building_gap: tuple = (1.0, 6.0)
    tree_rate: float = 0.4            # probability of trees filling a gap
    record_bend: int = 1              # default recording starts before this CCW bend


TOWNS: dict[str, TownSpec] = {
    # CARLA-Town01-like: rectilinear network, 90 degree bends of radii 10..25 m, six left
    # and two right bends counter-clockwise, three T-junctions with dead ends.
    "town01": TownSpec(
        loop=((0, 0), (180, 0), (180, 70), (120, 70), (120, 130), (50, 130), (50, 90), (0, 90)),
        radii=(20, 12, 25, 11, 15, 12, 10, 18),
        spurs=((((90, 0), (90, -45)), ()),
               (((0, 45), (-32, 45), (-32, 85)), (12,)),
               (((150, 70), (150, 112)), ())),
        palette="town01"),
    # Different curvature: 45 degree bends and a long sweeping curve, lower buildings,
    # more trees, another palette.
    "town02": TownSpec(
        loop=((0, 0), (110, 0), (150, 40), (150, 100), (90, 100), (60, 70), (0, 70)),
        radii=(14, 30, 30, 16, 20, 20, 12),
        spurs=((((70, 0), (70, -40)), ()),
               (((150, 70), (190, 70)), ())),
        palette="town02",
        building_height=(4.0, 10.0),
        building_gap=(3.0, 12.0),
        tree_rate=0.9),
}


def town_names() -> list[str]:
    return sorted(TOWNS)


@dataclass
class EvalStart:
    route: str
    s: float                          # arc length along the route (m)
    bend: int                         # index of the bend it leads into


@dataclass
class Barrier:
    centre: np.ndarray                # (2,)
    axis: np.ndarray                  # (2,) unit, along the road
    half: tuple                       # (half length along axis, half width across)

    def contains(self, pts: np.ndarray) -> np.ndarray:
        r = pts - self.centre
        a = r @ self.axis
        b = r @ np.array([-self.axis[1], self.axis[0]])
        return (np.abs(a) <= self.half[0]) & (np.abs(b) <= self.half[1])


class _MeshBuilder:
    """Collects triangles with a material and a texture basis per triangle."""

    def __init__(self):
        self.V: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.M: list[np.ndarray] = []
        self.align: list[np.ndarray] = []
        self.nv = 0

    def add(self, mesh: trimesh.Trimesh | tuple, material, align: bool = False):
        if isinstance(mesh, trimesh.Trimesh):
            V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        else:
            V, F = mesh
        if len(F) == 0:
            return
        mat = np.broadcast_to(np.asarray(material, np.int32), (len(F),)).copy()
        self.V.append(V)
        self.F.append(F + self.nv)
        self.M.append(mat)
        self.align.append(np.full(len(F), align))
        self.nv += len(V)

    def build(self):
        V = np.concatenate(self.V)
        F = np.concatenate(self.F)
        M = np.concatenate(self.M)
        A = np.concatenate(self.align)
        tri = V[F]                                        # (T, 3, 3)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        # texture basis: horizontal faces map world (x, y); others (along-wall, -z)
        horiz = np.abs(n[:, 2]) > 0.7
        tu = np.zeros_like(n)
        tv = np.zeros_like(n)
        tu[horiz] = (1.0, 0.0, 0.0)
        tv[horiz] = (0.0, 1.0, 0.0)
        h = np.stack([-n[~horiz, 1], n[~horiz, 0], np.zeros((~horiz).sum())], axis=1)
        tu[~horiz] = h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
        tv[~horiz] = (0.0, 0.0, -1.0)
        ou = np.zeros(len(F))
        a = A & ~horiz        # facades: u starts at the wall's own edge so windows align
        if a.any():
            ou[a] = -np.einsum("tkj,tj->tk", tri[a], tu[a]).min(axis=1)
        basis = np.concatenate([tu, tv, ou[:, None], np.zeros((len(F), 1))], axis=1).astype(np.float32)
        return V, F, M, n.astype(np.float32), basis


def _strip(inner: np.ndarray, outer: np.ndarray, z_in: float, z_out: float, keep: np.ndarray, closed: bool):
    """Quads between two sampled polylines (i -> i+1), kept where keep[i]."""
    N = len(inner)
    nq = N if closed else N - 1
    i = np.arange(nq)
    j = (i + 1) % N
    i, j = i[keep[:nq]], j[keep[:nq]]
    V = np.concatenate([np.c_[inner, np.full(N, z_in)], np.c_[outer, np.full(N, z_out)]])
    a, b, c, d = i, j, N + j, N + i
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


def _wall(line: np.ndarray, z0: float, z1: float, keep: np.ndarray, closed: bool):
    return _strip(line, line, z0, z1, keep, closed)


class Town:
    """A procedural town: meshes, ground map, routes, lane membership and collisions."""

    def __init__(self, name: str, seed: int = 0):
        if name not in TOWNS:
            raise UnknownTownError(f"unknown town {name!r}; valid towns: {', '.join(town_names())}")
        self.name, self.seed = name, int(seed)
        self.spec = spec = TOWNS[name]
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, sum(map(ord, name))]))

        # ---- roads -----------------------------------------------------------------
        P, arcs = rounded_path(spec.loop, spec.radii, closed=True)
        self.roads = [Road("loop", P, True, arcs, primary=True)]
        for k, (verts, radii) in enumerate(spec.spurs):
            Q, qarcs = rounded_path(verts, radii, closed=False)
            self.roads.append(Road(f"spur{k}", Q, False, qarcs, primary=False))
        # polylines used to cull markings/sidewalks near *other* roads: a spur's starts
        # 2 m off the loop centre so the far side of the loop keeps its markings
        self._road_pts = [self.roads[0].centre]
        for r in self.roads[1:]:
            d = np.min(np.linalg.norm(r.centre[:, None, :] - self.roads[0].centre[None, ::4, :], axis=2), axis=1)
            self._road_pts.append(r.centre[d >= 2.0])

        # ---- routes (lane centres, right-hand traffic) --------------------------------
        loop = self.roads[0]
        N = len(loop.centre)
        ccw = offset(loop.centre, LANE_WIDTH / 2, closed=True)
        rev = loop.centre[::-1].copy()
        cw = offset(rev, LANE_WIDTH / 2, closed=True)
        self.routes: dict[str, Route] = {}
        r_ccw = Route("loop_ccw", ccw, True)
        r_cw = Route("loop_cw", cw, True)
        r_ccw.bends = [(r_ccw.s[i0], r_ccw.s[i1], sg, rad) for i0, i1, sg, rad in loop.arcs]
        bends_cw = []
        for i0, i1, sg, rad in loop.arcs:
            j0, j1 = N - i1, N - i0             # reversed index range
            bends_cw.append((r_cw.s[j0], r_cw.s[min(j1, N)], -sg, rad))
        r_cw.bends = sorted(bends_cw)
        self.routes = {"loop_ccw": r_ccw, "loop_cw": r_cw}

        lo = np.min([r.centre.min(0) for r in self.roads], axis=0) - (ROAD_HALF + SIDEWALK_W + 2)
        hi = np.max([r.centre.max(0) for r in self.roads], axis=0) + (ROAD_HALF + SIDEWALK_W + 2)
        self.bounds = (lo, hi)

        self._build_ground_map()
        self._build_meshes(rng)
        self._scene = None

    # ---- distances --------------------------------------------------------------------
    def _dist_to_road(self, pts: np.ndarray, k: int) -> np.ndarray:
        """Distance of points (M, 2) to road k's centre polyline (via dense samples)."""
        from scipy.spatial import cKDTree
        if not hasattr(self, "_trees"):
            self._trees = [cKDTree(p) for p in self._road_pts]
        d, _ = self._trees[k].query(pts)
        return d

    def _dist_other(self, pts: np.ndarray, k: int, primary_only: bool = False) -> np.ndarray:
        d = np.full(len(pts), np.inf)
        for j, r in enumerate(self.roads):
            if j != k and (r.primary or not primary_only):
                d = np.minimum(d, self._dist_to_road(pts, j))
        return d

    # ---- ground map -------------------------------------------------------------------
    def _to_px(self, P: np.ndarray) -> np.ndarray:
        return np.round((P - self.bounds[0]) / GROUND_RES * 8).astype(np.int32)   # shift=3

    def _build_ground_map(self):
        lo, hi = self.bounds
        W, H = (np.ceil((hi - lo) / GROUND_RES)).astype(int) + 1
        g = np.full((H, W), tx.MAT_GRASS, np.uint8)
        loop = self.roads[0]
        rings = [offset(loop.centre, +ROAD_HALF, True), offset(loop.centre, -ROAD_HALF, True)]
        area = [abs(np.sum(r[:, 0] * np.roll(r[:, 1], -1) - np.roll(r[:, 0], -1) * r[:, 1])) for r in rings]
        outer, inner = (rings[0], rings[1]) if area[0] > area[1] else (rings[1], rings[0])
        cv2.fillPoly(g, [self._to_px(outer)], tx.MAT_ASPHALT, lineType=cv2.LINE_8, shift=3)
        cv2.fillPoly(g, [self._to_px(inner)], tx.MAT_GRASS, lineType=cv2.LINE_8, shift=3)
        for k, r in enumerate(self.roads[1:], start=1):
            band = np.concatenate([offset(r.centre, ROAD_HALF, False), offset(r.centre, -ROAD_HALF, False)[::-1]])
            cv2.fillPoly(g, [self._to_px(band)], tx.MAT_ASPHALT, lineType=cv2.LINE_8, shift=3)
        self.drivable_map = g == tx.MAT_ASPHALT          # before paint: paint is drivable too
        th = max(1, int(round(0.15 / GROUND_RES)))
        for k, r in enumerate(self.roads):
            # solid edge lines 0.3 m inside the curb, interrupted at junction mouths
            for side in (+1, -1):
                line = offset(r.centre, side * (ROAD_HALF - 0.3), r.closed)
                keep = self._dist_other(line, k) > ROAD_HALF + 0.2
                self._draw_runs(g, line, keep, r.closed, th)
            # dashed centre line: 3 m dash, 5 m gap
            seg = np.linalg.norm(np.diff(r.centre, axis=0), axis=1)
            s = np.concatenate([[0.0], np.cumsum(seg)])
            keep = (np.mod(s, 8.0) < 3.0) & (self._dist_other(r.centre, k) > ROAD_HALF + 1.0)
            self._draw_runs(g, r.centre, keep, r.closed and keep.all(), th)
        self.ground_map = g
        self._ground_flat = g.ravel()

    def _draw_runs(self, img, line, keep, closed, th):
        if closed and keep.all():
            cv2.polylines(img, [self._to_px(line)], True, tx.MAT_PAINT, th, cv2.LINE_8, shift=3)
            return
        idx = np.flatnonzero(keep)
        if len(idx) == 0:
            return
        breaks = np.flatnonzero(np.diff(idx) > 1)
        for run in np.split(idx, breaks + 1):
            if len(run) >= 2:
                cv2.polylines(img, [self._to_px(line[run])], False, tx.MAT_PAINT, th, cv2.LINE_8, shift=3)

    def ground_material(self, xy: np.ndarray) -> np.ndarray:
        """Material id of the ground plane at world points (M, 2)."""
        lo = self.bounds[0]
        ix = np.floor((xy[:, 0] - lo[0]) * (1.0 / GROUND_RES)).astype(np.int64)
        iy = np.floor((xy[:, 1] - lo[1]) * (1.0 / GROUND_RES)).astype(np.int64)
        H, W = self.ground_map.shape
        ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        out = np.full(len(xy), tx.MAT_GRASS, np.uint8)
        out[ok] = self.ground_map[iy[ok], ix[ok]]
        return out

    def ground_material_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fast path of ground_material for float32 coordinate arrays (renderer)."""
        lo = self.bounds[0]
        H, W = self.ground_map.shape
        ix = np.floor((x - np.float32(lo[0])) * np.float32(1.0 / GROUND_RES)).astype(np.int32)
        iy = np.floor((y - np.float32(lo[1])) * np.float32(1.0 / GROUND_RES)).astype(np.int32)
        ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        flat = np.where(ok, iy * W + ix, 0)
        out = np.take(self._ground_flat, flat)
        out[~ok] = tx.MAT_GRASS
        return out

    # ---- meshes -----------------------------------------------------------------------
    def _build_meshes(self, rng: np.random.Generator):
        mb = _MeshBuilder()
        lo, hi = self.bounds
        c = (lo + hi) / 2
        R = 800.0
        ground = np.array([[c[0] - R, c[1] - R, 0], [c[0] + R, c[1] - R, 0],
                           [c[0] + R, c[1] + R, 0], [c[0] - R, c[1] + R, 0]])
        mb.add((ground, np.array([[0, 1, 2], [0, 2, 3]])), tx.MAT_GROUND)

        # coarse occupancy (0.5 m) for scenery placement
        self._occ_res = 0.5
        self._occ_lo = lo - 60
        occ_hw = (np.ceil((hi - lo + 120) / self._occ_res)).astype(int)
        occ = np.zeros((occ_hw[1], occ_hw[0]), np.uint8)
        for r in self.roads:
            cv2.polylines(occ, [self._occ_px(r.centre)], r.closed, 1,
                          int(2 * (ROAD_HALF + SIDEWALK_W + 0.6) / self._occ_res), cv2.LINE_8, shift=3)

        # sidewalks and curbs
        for k, r in enumerate(self.roads):
            for side in (+1, -1):
                inner = offset(r.centre, side * ROAD_HALF, r.closed)
                outer = offset(r.centre, side * (ROAD_HALF + SIDEWALK_W), r.closed)
                mid = 0.5 * (inner + np.roll(inner, -1, axis=0)) if r.closed else 0.5 * (inner[:-1] + inner[1:])
                midw = 0.5 * (inner + outer)
                midw = 0.5 * (midw + np.roll(midw, -1, axis=0)) if r.closed else 0.5 * (midw[:-1] + midw[1:])
                clear = ROAD_HALF if r.primary else ROAD_HALF + SIDEWALK_W
                keep_top = self._dist_other(midw, k) > ROAD_HALF
                if not r.primary:
                    keep_top &= self._dist_other(midw, k, primary_only=True) > clear
                keep_curb = self._dist_other(mid, k) > ROAD_HALF - 0.02
                if not r.closed:
                    keep_top, keep_curb = np.r_[keep_top, False], np.r_[keep_curb, False]
                mb.add(_strip(inner, outer, CURB_H, CURB_H, keep_top, r.closed), tx.MAT_SIDEWALK)
                mb.add(_wall(inner, 0.0, CURB_H, keep_curb, r.closed), tx.MAT_CURB)

        # barriers at dead ends
        self.barriers: list[Barrier] = []
        for r in self.roads[1:]:
            end, prev = r.centre[-1], r.centre[-8]
            ax = (end - prev) / np.linalg.norm(end - prev)
            ctr = end - ax * 0.6
            half = (0.25, ROAD_HALF + 0.3)
            self.barriers.append(Barrier(ctr, ax, half))
            yaw = np.arctan2(ax[1], ax[0])
            T = trimesh.transformations.rotation_matrix(yaw, (0, 0, 1))
            T[:3, 3] = (ctr[0], ctr[1], 0.55)
            mb.add(trimesh.creation.box((2 * half[0], 2 * half[1], 1.1), T), tx.MAT_BARRIER)

        self._place_scenery(mb, occ, rng)
        V, F, M, n, basis = mb.build()
        self.vertices, self.faces, self.face_material = V, F, M
        self.face_normals, self.face_basis = n, basis

    def _occ_px(self, P):
        return np.round((np.asarray(P) - self._occ_lo) / self._occ_res * 8).astype(np.int32)

    def _occ_free(self, occ, poly) -> bool:
        m = np.zeros_like(occ)
        cv2.fillPoly(m, [self._occ_px(poly)], 1, cv2.LINE_8, shift=3)
        return not np.any(occ[m > 0])

    def _place_scenery(self, mb: _MeshBuilder, occ: np.ndarray, rng: np.random.Generator):
        spec = self.spec
        n_fac = tx.N_FACADES
        for k, r in enumerate(self.roads):
            P = r.centre
            N = len(P)
            for (i0, i1) in r.straight_runs():
                idx = np.arange(i0, i1) % N
                if len(idx) < 8:
                    continue
                a, b = P[idx[0]], P[idx[-1]]
                L = float(np.linalg.norm(b - a))
                t = (b - a) / L
                for side in (+1, -1):
                    nrm = side * np.array([t[1], -t[0]])          # right (side=+1) or left
                    s = rng.uniform(0, 4)
                    while s < L - 4:
                        w = rng.uniform(8, 18)
                        d = rng.uniform(8, 14)
                        h = rng.uniform(*spec.building_height)
                        back = ROAD_HALF + SIDEWALK_W + rng.uniform(0.8, 3.0)
                        if s + w > L:
                            w = L - s
                        if w >= 5:
                            p0 = a + t * s + nrm * back
                            poly = np.array([p0, p0 + t * w, p0 + t * w + nrm * d, p0 + nrm * d])
                            if self._occ_free(occ, poly):
                                cv2.fillPoly(occ, [self._occ_px(poly)], 1, cv2.LINE_8, shift=3)
                                self._add_building(mb, poly, h, int(rng.integers(n_fac)))
                        gap = rng.uniform(*spec.building_gap)
                        if rng.random() < spec.tree_rate:
                            tp = a + t * (s + w + gap / 2) + nrm * (ROAD_HALF + SIDEWALK_W + 2.0)
                            self._try_tree(mb, occ, tp, rng)
                        s += w + gap
                # street lamps on the sidewalk every ~28 m, alternating sides
                for j, sp in enumerate(np.arange(rng.uniform(3, 12), L - 2, 28.0)):
                    side = 1 if j % 2 == 0 else -1
                    nrm = side * np.array([t[1], -t[0]])
                    p = a + t * sp + nrm * (ROAD_HALF + 0.5)
                    if self._dist_other(p[None], k)[0] > ROAD_HALF + SIDEWALK_W + 1.0:
                        self._add_pole(mb, p, -nrm)
            # trees at the outside of bends
            for i0, i1, sg, rad in r.arcs:
                im = (i0 + i1) // 2
                tng = P[(im + 1) % N] - P[im - 1]
                tng /= np.linalg.norm(tng)
                out = -sg * np.array([-tng[1], tng[0]])
                for off in (2.0, 5.0, 8.0):
                    self._try_tree(mb, occ, P[im] + out * (ROAD_HALF + SIDEWALK_W + off), rng)

    def _add_building(self, mb, poly, h, variant):
        p0, p1, p2 = poly[0], poly[1], poly[3]
        ex, ey = p1 - p0, p2 - p0
        w, d = np.linalg.norm(ex), np.linalg.norm(ey)
        ctr = p0 + (ex + ey) / 2
        T = np.eye(4)
        T[:3, 0] = (*(ex / w), 0)
        T[:3, 1] = (*(ey / d), 0)
        T[:3, 2] = np.cross(T[:3, 0], T[:3, 1])
        if T[2, 2] < 0:
            T[:3, 1] *= -1
            T[:3, 2] *= -1
        T[:3, 3] = (ctr[0], ctr[1], h / 2)
        box = trimesh.creation.box((w, d, h), T)
        nz = box.face_normals[:, 2]
        mat = np.where(nz > 0.5, tx.MAT_ROOF, tx.MAT_FACADE0 + variant)
        keep = nz > -0.5
        mb.add((np.asarray(box.vertices), np.asarray(box.faces)[keep]), mat[keep], align=True)

    def _try_tree(self, mb, occ, p, rng):
        rad = rng.uniform(1.4, 2.4)
        sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * (rad + 0.3) + p
        if not self._occ_free(occ, sq):
            return
        cv2.fillPoly(occ, [self._occ_px(sq)], 1, cv2.LINE_8, shift=3)
        trunk_h = rng.uniform(2.5, 3.5)
        T = np.eye(4)
        T[:3, 3] = (p[0], p[1], trunk_h / 2)
        trunk = trimesh.creation.cylinder(radius=0.18, height=trunk_h, sections=7, transform=T)
        mb.add(trunk, tx.MAT_TRUNK)
        crown = trimesh.creation.icosphere(subdivisions=1, radius=rad)
        v = np.asarray(crown.vertices) * rng.uniform(0.8, 1.15, size=(len(crown.vertices), 1))
        v[:, 2] *= 1.25
        v += (p[0], p[1], trunk_h + rad * 0.9)
        mb.add((v, np.asarray(crown.faces)), tx.MAT_LEAVES)

    def _add_pole(self, mb, p, toward_road):
        T = np.eye(4)
        T[:3, 3] = (p[0], p[1], CURB_H + 3.0)
        mb.add(trimesh.creation.box((0.18, 0.18, 6.0), T), tx.MAT_POLE)
        arm_c = p + toward_road * 0.8
        yaw = np.arctan2(toward_road[1], toward_road[0])
        T = trimesh.transformations.rotation_matrix(yaw, (0, 0, 1))
        T[:3, 3] = (arm_c[0], arm_c[1], CURB_H + 5.9)
        mb.add(trimesh.creation.box((1.6, 0.12, 0.12), T), tx.MAT_POLE)

    # ---- public queries ---------------------------------------------------------------
    @property
    def mesh(self) -> trimesh.Trimesh:
        """The whole town as one trimesh (face attribute 'material')."""
        m = trimesh.Trimesh(self.vertices, self.faces, process=False)
        m.face_attributes["material"] = self.face_material
        return m

    @property
    def scene(self):
        """open3d.t.geometry.RaycastingScene of the town (built on first use)."""
        if self._scene is None:
            import open3d as o3d
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                             o3d.core.Tensor(self.faces.astype(np.uint32)))
            self._scene = sc
        return self._scene

    def route(self, name: str) -> Route:
        if name not in self.routes:
            raise CloudaugError(f"unknown route {name!r} in {self.name}; valid routes: {', '.join(self.routes)}")
        return self.routes[name]

    def drivable(self, xy: np.ndarray) -> np.ndarray:
        """True where world points (M, 2) lie on the road surface and not in a barrier."""
        xy = np.atleast_2d(xy)
        lo = self.bounds[0]
        ix = np.floor((xy[:, 0] - lo[0]) / GROUND_RES).astype(np.int64)
        iy = np.floor((xy[:, 1] - lo[1]) / GROUND_RES).astype(np.int64)
        H, W = self.drivable_map.shape
        ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        out = np.zeros(len(xy), bool)
        out[ok] = self.drivable_map[iy[ok], ix[ok]]
        for b in self.barriers:
            out &= ~b.contains(xy)
        return out

    def collides(self, footprint: np.ndarray) -> bool:
        """True if a footprint (points sampled on its outline, (M, 2)) touches a curb,
        sidewalk, building, pole, tree or barrier, i.e. any point leaves the road."""
        return not bool(np.all(self.drivable(footprint)))

    def in_lane(self, route: str | Route, footprint: np.ndarray, hint: int | None = None) -> bool:
        """True if every footprint point lies inside the route's own lane (the band of
        width LANE_WIDTH around its lane centre)."""
        r = self.route(route) if isinstance(route, str) else route
        _, _, lat = r.project(footprint, hint)
        return bool(np.all(np.abs(lat) <= LANE_WIDTH / 2))

    def eval_starts(self) -> list[EvalStart]:
        """The fixed evaluation starts: on loop_cw, EVAL_LEAD_M before each bend."""
        r = self.routes["loop_cw"]
        return [EvalStart("loop_cw", float(np.mod(b[0] - EVAL_LEAD_M, r.length)), i)
                for i, b in enumerate(r.bends)]

    def default_record_start(self) -> float:
        r = self.routes["loop_ccw"]
        return float(np.mod(r.bends[self.spec.record_bend][0] - 15.0, r.length))


@functools.lru_cache(maxsize=4)
def _cached_town(name: str, seed: int) -> Town:
    return Town(name, seed)


def build_town(name: str, seed: int = 0) -> Town:
    """Build (or fetch the cached) town `name` ("town01", "town02") for a scenery seed.

    Raises ValueError (an UnknownTownError, also a CloudaugError) for unknown names.
    """
    if name not in TOWNS:
        raise UnknownTownError(f"unknown town {name!r}; valid towns: {', '.join(town_names())}")
    return _cached_town(name, int(seed))
