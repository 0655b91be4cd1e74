"""Fill-in modes of the trajectory synthesizer: which points of the aligned neighbouring
frames a synthetic view gets, and what the mode needs to decide it.

A mode declares what it needs (`uses_neighbours`, `needs_dense_depth`); the pipeline
gives a drive's dense depth maps to the synthesizer only for modes that ask for them.

    missing  (paper) neighbour points whose projection falls outside B's image
    all      every neighbour point
    none     no neighbour points (shift only)
    visible  (beyond the paper) every neighbour point, then a z-buffer of B's dense
             surface, moved into C, drops what C could not see
    missing_static  (beyond the paper) `missing`, without the neighbour points that
             moving objects left behind: a dynamic-point test (`dynamic_test`) drops every
             prior point whose location the frames around its own (±1, ±2, ±4, ±8) saw as
             free space (their dense depth, nearest in a 3x3 window, farther than the point)
    visible_static, all_static  `visible` and `all` with the same dynamic-point test

A new mode is one module: a class like these, then `FILL_IN.register(name, Mode())`.
"""
from __future__ import annotations

import numpy as np

from cloudaug.geometry import Camera, view_mask
from cloudaug.registry import FILL_IN


class FillInMode:
    """The interface. `select(Q, cam)`: the rows of neighbour points Q (already in B's
    camera frame) to add. `occlusion_test`: drop points of the synthetic view that B's
    dense surface hides from C (needs dense depth)."""

    uses_neighbours = True
    needs_dense_depth = False
    occlusion_test = False
    dynamic_test = False     # drop neighbour points that their own frames' neighbours contradict

    def select(self, Q: np.ndarray, cam: Camera) -> np.ndarray:
        return Q


class Missing(FillInMode):
    def select(self, Q, cam):
        inside = view_mask(Q[:, 0], Q[:, 1], Q[:, 2], cam, margin=1e-3)  # border points count as inside
        return Q[~inside]


class All(FillInMode):
    pass


class NoFillIn(FillInMode):
    uses_neighbours = False


class Visible(FillInMode):
    needs_dense_depth = True
    occlusion_test = True


class MissingStatic(Missing):
    needs_dense_depth = True
    dynamic_test = True


class VisibleStatic(Visible):
    dynamic_test = True


class AllStatic(All):
    needs_dense_depth = True
    dynamic_test = True


# The dynamic-point test: a point of frame A is checked in the frames A+-1, +-2, +-4, +-8
# (those that exist). Where it lands in such a frame's image in front of the camera, the nearest
# valid depth in the 3x3 pixel window around it (no valid depth = sky = infinitely far)
# must not lie beyond z (1 + DYN_REL_TOL) + DYN_ABS_TOL: else that frame saw through the
# point's location (free space violated), so what A saw there has moved. Static points
# agree with every frame; the window keeps silhouette points (edges!) from failing on
# parallax.
DYN_NEIGHBOURS = (-8, -4, -2, -1, 1, 2, 4, 8)
DYN_REL_TOL = 0.05
DYN_ABS_TOL = 0.25
DYN_WINDOW = 1           # half size of the depth window (pixels)
# Object level: the frame's dense depth is cut into surfaces at depth jumps (neighbouring
# pixels more than DYN_JUMP_REL apart); where at least DYN_SEGMENT_SHARE of a surface's
# tested points fail, the whole surface goes (a car's side moving along itself agrees with
# every view, its ends do not).
DYN_JUMP_REL = 0.05
DYN_SEGMENT_SHARE = 0.3


def depth_segments(depth: np.ndarray, jump_rel: float = DYN_JUMP_REL) -> np.ndarray:
    """(H, W) int labels of the surfaces of a dense depth map: 4-neighbours belong together
    when both are valid and their depths differ by at most jump_rel of the nearer one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    H, W = depth.shape
    d = np.where(depth > 0, depth, np.nan).astype(np.float64)
    idx = np.arange(H * W).reshape(H, W)
    rows, cols = [], []
    for a, b in ((d[:, :-1], d[:, 1:]), (d[:-1, :], d[1:, :])):
        with np.errstate(invalid="ignore"):
            ok = np.abs(a - b) <= jump_rel * np.fmin(a, b)
        ia = idx[:, :-1] if a.shape[1] == W - 1 else idx[:-1, :]
        ib = idx[:, 1:] if a.shape[1] == W - 1 else idx[1:, :]
        rows.append(ia[ok])
        cols.append(ib[ok])
    r, c = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(H * W, H * W))
    return connected_components(g, directed=False)[1].reshape(H, W)


def nearest_depth(depth: np.ndarray, r: int = DYN_WINDOW) -> np.ndarray:
    """The nearest valid depth in each pixel's (2r+1)^2 window; inf where none (sky)."""
    H, W = depth.shape
    d = np.where(depth > 0, depth, np.inf).astype(np.float32)
    pad = np.pad(d, r, mode="constant", constant_values=np.inf)
    near = np.full((H, W), np.inf, np.float32)
    for dv in range(2 * r + 1):
        for du in range(2 * r + 1):
            np.minimum(near, pad[dv:dv + H, du:du + W], out=near)
    return near


def static_mask(points_a: np.ndarray, a: int, T_wc: np.ndarray, depth: np.ndarray, cam: Camera) -> np.ndarray:
    """(M,) bool: which points of frame a (in a's camera frame) no neighbouring frame
    contradicts (see DYN_* above). T_wc (F, 4, 4), depth (F, H, W) dense z-depth, 0 = none."""
    from cloudaug.geometry import relative_pose, transform_points
    keep = np.ones(len(points_a), bool)
    if len(points_a) == 0:
        return keep
    tested = np.zeros(len(points_a), bool)
    H, W = cam.height, cam.width
    r = DYN_WINDOW
    for off in DYN_NEIGHBOURS:
        n = a + off
        if n < 0 or n >= len(T_wc) or not np.all(np.isfinite(T_wc[n])):
            continue
        P = transform_points(relative_pose(T_wc[n], T_wc[a]), points_a)
        z = P[:, 2]
        ok = z > 0.1
        u = np.rint(cam.fx * P[:, 0] / np.where(ok, z, 1.0) + cam.cx)
        v = np.rint(cam.fy * P[:, 1] / np.where(ok, z, 1.0) + cam.cy)
        ok &= (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        if not ok.any():
            continue
        near = nearest_depth(depth[n], r)
        i = np.flatnonzero(ok)
        front = near[v[i].astype(np.int64), u[i].astype(np.int64)]
        keep[i[front > z[i] * (1 + DYN_REL_TOL) + DYN_ABS_TOL]] = False
        tested[i] = True
    if keep.all() or DYN_SEGMENT_SHARE >= 1:
        return keep
    # object level: drop the surfaces of frame a whose tested points mostly failed
    z = points_a[:, 2]
    ok = z > 0
    u = np.clip(np.rint(cam.fx * points_a[:, 0] / np.where(ok, z, 1.0) + cam.cx), 0, W - 1).astype(np.int64)
    v = np.clip(np.rint(cam.fy * points_a[:, 1] / np.where(ok, z, 1.0) + cam.cy), 0, H - 1).astype(np.int64)
    lab = depth_segments(depth[a])[v, u]
    n_tested = np.bincount(lab[tested], minlength=lab.max() + 1)
    n_failed = np.bincount(lab[tested & ~keep], minlength=lab.max() + 1)
    bad = n_failed >= DYN_SEGMENT_SHARE * np.maximum(n_tested, 1)
    bad &= n_failed > 0
    keep &= ~bad[lab]
    return keep


for _name, _mode in (("missing", Missing()), ("all", All()), ("none", NoFillIn()), ("visible", Visible()),
                     ("missing_static", MissingStatic()), ("visible_static", VisibleStatic()),
                     ("all_static", AllStatic())):
    FILL_IN.register(_name, _mode)
