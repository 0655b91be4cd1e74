"""Pixels of moving objects in a frame, judged from earlier frames alone: what a car has
while it drives (its depth maps and its ego-motion), so dataset generation and the closed
loop (`Steerer`) can drop the same points.

A static surface agrees with every view of it. With frame t and an earlier frame k (dense
z-depth and camera poses), two tests find what moved:

    approaching   a point of t, moved into k's camera, where k saw free space: the nearest
                  valid depth in the 3x3 window around its pixel lies beyond it (an oncoming
                  car was farther away at k's time);
    receding      a point of k, moved into t's camera, where t sees free space: then t's
                  pixel there is flagged (a car ahead that drives away from us, or at our
                  speed, was nearer at k's time; what t sees where it was is farther).

Each test allows z (1 + tol) + ABS_TOL, tol = REL_TOL or, where the pair's depth maps
disagree more (self-supervised depth), NOISE_SIGMAS robust standard deviations of their
log depth ratio. Past frames are picked by how far the camera
travelled (BASELINES_M: the latest frame at least that far behind), not by frame count, so
30 fps video and the simulator's 10 Hz get the same geometry; a stopped camera tests
nothing. Object level: the frame's depth is cut into surfaces at depth jumps
(cloudaug.fill_in.depth_segments) and a surface goes whole when at least SEGMENT_SHARE of
its tested pixels failed (a car's side moving along itself agrees with every view; its
ends do not). Flagged pixels go too, dilated by one sampling step.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import NamedTuple

import numpy as np

from cloudaug.geometry import Camera, relative_pose, transform_points

BASELINES_M = (0.5, 1.0, 2.0, 4.0)
MAX_HISTORY = 64          # frames a caller keeps at most (the baselines need far fewer at driving speed)
REL_TOL = 0.05
ABS_TOL = 0.25
NOISE_SIGMAS = 2.0
SEGMENT_SHARE = 0.3
STRIDE = 2                # pixels sampled every STRIDE rows and columns (the test's cost)


def pick_past(centres: np.ndarray, now: np.ndarray, baselines: Sequence[float] = BASELINES_M) -> list[int]:
    """Indices into `centres` (K, 3) camera centres of earlier frames, oldest first: for
    each baseline the latest frame at least that far from `now` (3,). Non-finite rows
    (unposed frames) are never picked."""
    if len(centres) == 0:
        return []
    dist = np.linalg.norm(np.asarray(centres, np.float64) - np.asarray(now, np.float64), axis=1)
    dist = np.where(np.isfinite(dist), dist, -1.0)
    picked = set()
    for b in baselines:
        far = np.flatnonzero(dist >= b)
        if len(far):
            picked.add(int(far[-1]))
    return sorted(picked)


def _sampled_points(depth: np.ndarray, cam: Camera, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points of the valid pixels on a stride grid, and their (v, u)."""
    v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    z = depth[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    v, u, z = v[ok], u[ok], z[ok]
    P = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=1)
    return P, v, u


def _project(P: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (v, u) int and the mask of points in front of the camera inside its image."""
    z = P[:, 2]
    ok = z > 0.1
    zs = np.where(ok, z, 1.0)
    u = np.rint(cam.fx * P[:, 0] / zs + cam.cx)
    v = np.rint(cam.fy * P[:, 1] / zs + cam.cy)
    ok &= (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
    return np.where(ok, v, 0).astype(np.int64), np.where(ok, u, 0).astype(np.int64), ok


def _beyond(seen: np.ndarray, z: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Where the depth seen along a point's ray lies beyond the point (free space), allowing
    for the depth maps' own disagreement: the relative tolerance grows to NOISE_SIGMAS
    robust standard deviations of log(seen / z) over the pair (mostly static points)."""
    tol = REL_TOL
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.log(seen[ok] / z[ok])
    r = r[np.isfinite(r)]
    if len(r) >= 100:
        tol = max(tol, float(np.expm1(NOISE_SIGMAS * 1.4826 * np.median(np.abs(r - np.median(r))))))
    return seen > z * (1 + tol) + ABS_TOL


class View(NamedTuple):
    """One frame as the tests use it, computed once per frame (a frame is judged against up
    to len(BASELINES_M) later ones): its depth, pose, sampled camera-frame points (and their
    pixels) and the nearest depth in each pixel's 3x3 window."""
    depth: np.ndarray
    T_wc: np.ndarray
    points: np.ndarray
    v: np.ndarray
    u: np.ndarray
    near: np.ndarray


def view(depth: np.ndarray, T_wc: np.ndarray, cam: Camera, stride: int = STRIDE) -> View:
    from cloudaug.fill_in import nearest_depth
    depth = np.asarray(depth, np.float32)
    if depth.shape != (cam.height, cam.width):
        raise ValueError(f"moving-object filter: a depth map is {depth.shape[1]}x{depth.shape[0]}, "
                         f"the camera {cam.width}x{cam.height}")
    P, v, u = _sampled_points(depth, cam, stride)
    return View(depth, np.asarray(T_wc, np.float64), P, v, u, nearest_depth(depth, 1))


def moving_mask(depth: np.ndarray, T_wc: np.ndarray, past: Sequence[tuple[np.ndarray, np.ndarray]],
                cam: Camera, stride: int = STRIDE) -> np.ndarray:
    """(H, W) bool: the pixels of frame t (dense z-depth `depth`, pose `T_wc`) on objects that
    moved, judged from `past` [(depth_k, T_wc_k), ...] (pick them with `pick_past`)."""
    return _moving_mask(view(depth, T_wc, cam, stride), [view(d, T, cam, stride) for d, T in past], cam, stride)


def _moving_mask(now: View, past: Sequence[View], cam: Camera, stride: int) -> np.ndarray:
    from cloudaug.fill_in import depth_segments
    H, W = now.depth.shape
    failed = np.zeros((H, W), bool)
    tested = np.zeros((H, W), bool)
    if not past:
        return failed
    for k in past:
        # approaching: t's points where k saw through them
        Q = transform_points(relative_pose(k.T_wc, now.T_wc), now.points)
        v, u, ok = _project(Q, cam)
        bad = ok & _beyond(k.near[v, u], Q[:, 2], ok)
        tested[now.v[ok], now.u[ok]] = True
        failed[now.v[bad], now.u[bad]] = True
        # receding: k's points where t sees through them flag t's pixel there
        Q = transform_points(relative_pose(now.T_wc, k.T_wc), k.points)
        v, u, ok = _project(Q, cam)
        bad = ok & _beyond(now.near[v, u], Q[:, 2], ok)
        tested[v[ok], u[ok]] = True
        failed[v[bad], u[bad]] = True
    if not failed.any():
        return failed
    lab = depth_segments(now.depth)
    n_tested = np.bincount(lab[tested], minlength=lab.max() + 1)
    n_failed = np.bincount(lab[failed], minlength=lab.max() + 1)
    bad_seg = (n_failed > 0) & (n_failed >= SEGMENT_SHARE * np.maximum(n_tested, 1))
    moving = bad_seg[lab] & (now.depth > 0)
    if stride > 1:                  # the sparse flags cover their sampling cell
        import cv2
        failed = cv2.dilate(failed.astype(np.uint8), np.ones((stride + 1, stride + 1), np.uint8)) > 0
    return moving | failed


class MovingFilter:
    """Feed one drive's (or episode's) frames in driving order (`mask(depth, T_wc)`), get
    each one's moving pixels from the frames before it."""

    def __init__(self, cam: Camera):
        self.cam = cam
        self.history: list[View] = []

    def same_camera(self, cam: Camera) -> bool:
        return (cam.width, cam.height) == (self.cam.width, self.cam.height) and np.allclose(cam.K, self.cam.K)

    def mask(self, depth: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
        T = np.asarray(T_wc, np.float64)
        if not np.all(np.isfinite(T)):         # an unposed frame: nothing to judge it by
            return np.zeros(np.shape(depth), bool)
        now = view(depth, T, self.cam)
        centres = np.array([k.T_wc[:3, 3] for k in self.history]).reshape(-1, 3)
        m = _moving_mask(now, [self.history[i] for i in pick_past(centres, T[:3, 3])], self.cam, STRIDE)
        self.history.append(now)
        # keep the frames that may still be picked: the latest beyond the largest baseline and after
        c = np.array([k.T_wc[:3, 3] for k in self.history])
        far = np.flatnonzero(np.linalg.norm(c - T[:3, 3], axis=1) >= max(BASELINES_M))
        start = int(far[-1]) if len(far) else 0
        self.history = self.history[max(start, len(self.history) - MAX_HISTORY):]
        return m


def future_masks(depth, T_wc: np.ndarray, cam: Camera, progress: bool = False) -> np.ndarray:
    """(F, H, ceil(W/8)) uint8, bit-packed along W (np.unpackbits(..., axis=-1, count=W)): each
    frame's moving pixels judged from the frames after it, i.e. the filter run over the drive
    backwards. Only a recorded drive has them; OR-ed with the forward (past) masks this is
    the two-sided test generation may use (clouds.moving_frames)."""
    from tqdm import tqdm
    n = len(depth)
    H, W = np.shape(depth[0])
    out = np.zeros((n, H, (W + 7) // 8), np.uint8)
    f = MovingFilter(cam)
    for i in tqdm(range(n - 1, -1, -1), desc="moving (future frames)", unit="frame", disable=not progress):
        out[i] = np.packbits(f.mask(depth[i], T_wc[i]), axis=-1)
    return out


def drive_masks(depth, T_wc: np.ndarray, cam: Camera, future: bool = False,
                progress: bool = False) -> Iterator[np.ndarray]:
    """Each frame's moving pixels (H, W) bool, in driving order: judged from the frames before
    it (the run time's test) and, with `future`, from the frames after it too."""
    later = future_masks(depth, T_wc, cam, progress) if future else None
    f = MovingFilter(cam)
    for i in range(len(depth)):
        m = f.mask(depth[i], T_wc[i])
        if later is not None:
            m |= np.unpackbits(later[i], axis=-1, count=m.shape[1]).astype(bool)
        yield m
