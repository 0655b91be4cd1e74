"""Keyframe selection: keep a frame once the image has moved enough since the last keyframe.

Forward motion gives little parallax between neighbouring frames, and a car waiting at a
light gives none; both starve SfM initialisation and triangulation. Corners tracked with
pyramidal Lucas-Kanade from the last keyframe measure the image motion (median flow, a
scale-free proxy for baseline); a new keyframe starts when it exceeds `min_flow_px`, when
too few corners survive (the view changed a lot), or after `max_gap` frames.
"""
from __future__ import annotations

import cv2
import numpy as np


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def select_keyframes(images: np.ndarray, min_flow_px: float = 3.0, max_gap: int = 10,
                     min_track_ratio: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Indices of keyframes (always including the first and last frame) and the flow (F,)
    of every frame relative to its preceding keyframe in pixels.

    min_flow_px <= 0 keeps every frame.
    """
    F = len(images)
    flow = np.zeros(F)
    if F <= 2 or min_flow_px <= 0:
        return np.arange(F), flow
    keys = [0]
    ref = _gray(images[0])
    pts = cv2.goodFeaturesToTrack(ref, maxCorners=400, qualityLevel=0.01, minDistance=8)
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
    for i in range(1, F):
        cur = _gray(images[i])
        if pts is None or len(pts) < 10:
            m, ratio = np.inf, 0.0
        else:
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(ref, cur, pts, None, **lk)
            st = st.reshape(-1).astype(bool)
            ratio = st.mean()
            m = float(np.median(np.linalg.norm((nxt - pts).reshape(-1, 2)[st], axis=1))) if st.any() else np.inf
        flow[i] = m
        if m >= min_flow_px or ratio < min_track_ratio or i - keys[-1] >= max_gap:
            keys.append(i)
            ref = cur
            pts = cv2.goodFeaturesToTrack(ref, maxCorners=400, qualityLevel=0.01, minDistance=8)
    if keys[-1] != F - 1:
        keys.append(F - 1)
    return np.asarray(keys, dtype=np.int64), flow
