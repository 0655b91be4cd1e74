"""Keyframe selection: keep a frame once the image has moved enough since the last keyframe.

Forward motion gives little parallax between neighbouring frames, and a car waiting at a
light gives none; both starve SfM initialisation and triangulation. Corners tracked with
pyramidal Lucas-Kanade from the last keyframe measure the image motion (median flow, a
scale-free proxy for baseline); a new keyframe starts when it exceeds `min_flow_px`, when
too few corners survive (the view changed a lot), or after `max_gap` frames.

Keyframes by parallax (`min_parallax_px` > 0, for 30 fps video, stops and millimetre
baselines): `max_gap` forces a keyframe only once the image has moved at least
`min_parallax_px`, and the last frame is a keyframe only if it moved that much; frames of a
stop never become keyframes. `stop_segments` finds the stops themselves: runs of at least
`min_s` seconds over which the image stays within `stop_px` of the run's first frame.
"""
from __future__ import annotations

import cv2
import numpy as np


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


LK: dict = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))


def _corners(gray: np.ndarray):
    return cv2.goodFeaturesToTrack(gray, maxCorners=400, qualityLevel=0.01, minDistance=8)


def _median_flow(ref: np.ndarray, cur: np.ndarray, pts) -> tuple[float, float]:
    """(median corner displacement in px, share of corners tracked) from ref to cur."""
    if pts is None or len(pts) < 10:
        return np.inf, 0.0
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(ref, cur, pts, None, **LK)
    st = st.reshape(-1).astype(bool)
    m = float(np.median(np.linalg.norm((nxt - pts).reshape(-1, 2)[st], axis=1))) if st.any() else np.inf
    return m, float(st.mean())


def select_keyframes(images: np.ndarray, min_flow_px: float = 3.0, max_gap: int = 10,
                     min_track_ratio: float = 0.5, min_parallax_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Indices of keyframes (always the first frame; the last one too unless
    min_parallax_px > 0 and it has not moved that much) and the flow (F,) of every frame
    relative to its preceding keyframe in pixels.

    min_flow_px <= 0 keeps every frame.
    """
    F = len(images)
    flow = np.zeros(F)
    if F <= 2 or min_flow_px <= 0:
        return np.arange(F), flow
    keys = [0]
    ref = _gray(images[0])
    pts = _corners(ref)
    for i in range(1, F):
        cur = _gray(images[i])
        m, ratio = _median_flow(ref, cur, pts)
        flow[i] = m
        if m >= min_flow_px or ratio < min_track_ratio or (i - keys[-1] >= max_gap and m >= min_parallax_px):
            keys.append(i)
            ref = cur
            pts = _corners(ref)
    if keys[-1] != F - 1 and flow[F - 1] >= min_parallax_px:
        keys.append(F - 1)
    return np.asarray(keys, dtype=np.int64), flow


def stop_segments(images: np.ndarray, times: np.ndarray, stop_px: float = 0.5,
                  min_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Stops: (stopped (F,) bool, moving_time (F,)).

    A stop is a run of frames that all lie within `stop_px` of median image motion from the
    run's first frame and that lasts at least `min_s` seconds; `stopped` marks every frame
    of it but the first (which keeps the stop's pose as an ordinary frame). `moving_time`
    is the clock with the stops taken out: it stands still during a stop, so poses
    interpolated in it keep the car where it stood and move it only while it moves.
    """
    F = len(images)
    times = np.asarray(times, dtype=np.float64)
    stopped = np.zeros(F, bool)
    if F < 2:
        return stopped, times.copy()
    starts = [0]
    ref = _gray(images[0])
    pts = _corners(ref)
    for i in range(1, F):
        cur = _gray(images[i])
        m, ratio = _median_flow(ref, cur, pts)
        if m >= stop_px or ratio < 0.5:
            starts.append(i)
            ref = cur
            pts = _corners(ref)
    bounds = starts + [F]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if times[b - 1] - times[a] >= min_s:
            stopped[a + 1:b] = True
    dt = np.diff(times, prepend=times[0])
    dt[stopped] = 0.0
    return stopped, times[0] + np.cumsum(dt)


def stops_from_poses(T_wc: np.ndarray, times: np.ndarray, rel_step: float = 0.02,
                     min_s: float = 1.0) -> np.ndarray:
    """Stops of a drive whose poses are given (a pose file): `stopped` (F,) bool as in
    `stop_segments`, with a run's frames all within rel_step x the typical moving step
    (90th percentile of the per-frame camera displacement, so the test has no unit) of
    the run's first frame, for at least `min_s` seconds."""
    C = np.asarray(T_wc, dtype=np.float64)[:, :3, 3]
    F = len(C)
    stopped = np.zeros(F, bool)
    if F < 2:
        return stopped
    typical = float(np.percentile(np.linalg.norm(np.diff(C, axis=0), axis=1), 90))
    if typical <= 0:
        return stopped
    starts = [0]
    for i in range(1, F):
        if np.linalg.norm(C[i] - C[starts[-1]]) >= rel_step * typical:
            starts.append(i)
    bounds = starts + [F]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if times[b - 1] - times[a] >= min_s:
            stopped[a + 1:b] = True
    return stopped

