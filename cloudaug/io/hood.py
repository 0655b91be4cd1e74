"""The static region of a drive: the car's hood or dashboard in the bottom rows, which moves
with the camera and so never changes over the video.

    mask, info = static_mask(sequence, "auto" | "path/to/mask.png")

`frames.mask` (config) names it: `auto` detects it (`detect_static_mask`), any other value
is a PNG file, non-zero = static (at any size of the frames' aspect ratio; resized nearest).
The mask is (H, W) bool at the stored frame size, True = static. `generate` keeps those
pixels out of the SfM features (COLMAP's camera mask), out of the photometric loss of the
depth network (neither target nor sampled source pixels) and out of the clouds (their depth
is set to 0 = invalid); docs/depth.md, docs/poses.md.

Detection: over up to `samples` frames spread evenly over the drive, each frame's
intensities are divided by its gain (its median over the bottom-connected candidate region
is not known yet, so the whole frame's median: auto-exposure scales the hood with the scene)
and the per-pixel temporal spread (median absolute deviation) relative to the pixel's level
is taken. Scene pixels change as the car moves (the road right in front of the car fastest);
a static pixel changes only with noise and the residual of the gain. Pixels below
`rel_spread`, cleaned by a morphological opening and closing, that belong to a component
touching the bottom border are the static region (holes filled, then grown by `grow_px`
so its blended edge stays out too). A component smaller than `min_area` of the image is
no hood (noise, a uniform patch of road).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cloudaug import CloudaugError


def _gray_stack(images, samples: int) -> np.ndarray:
    F = len(images)
    idx = np.unique(np.linspace(0, F - 1, min(samples, F)).round().astype(int))
    g = np.stack([cv2.cvtColor(np.asarray(images[int(i)]), cv2.COLOR_RGB2GRAY) for i in idx]).astype(np.float32)
    return g


def _spread(g: np.ndarray, region: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(median, median absolute deviation) per pixel over time after dividing each frame by
    its gain: its median ratio to the temporal median image over `region` (all pixels if None)."""
    med0 = np.median(g, axis=0)
    sel = region if region is not None and region.sum() >= 50 else np.ones(med0.shape, bool)
    ratio = g[:, sel] / np.maximum(med0[sel], 1.0)
    gain = np.median(ratio, axis=1)
    gn = g / np.maximum(gain, 1e-3)[:, None, None]
    med = np.median(gn, axis=0)
    return med, np.median(np.abs(gn - med), axis=0)


def _bottom_components(static: np.ndarray, min_area: float) -> np.ndarray:
    H, W = static.shape
    k = np.ones((5, 5), np.uint8)
    m = cv2.morphologyEx(static.astype(np.uint8), cv2.MORPH_OPEN, k)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
    keep = np.zeros((H, W), bool)
    for c in range(1, n):
        if stats[c, cv2.CC_STAT_AREA] >= min_area * H * W and (lab[-1] == c).any():
            keep |= lab == c
    return keep


def detect_static_mask(images, samples: int = 60, abs_spread: float = 3.0, rel_spread: float = 0.03,
                       min_area: float = 0.005, grow_px: int = 2) -> np.ndarray:
    """(H, W) bool: pixels that do not change over the drive and connect to the bottom border."""
    g = _gray_stack(images, samples)
    if len(g) < 5:
        raise CloudaugError(f"static region detection needs at least 5 frames, got {len(g)}")
    H, W = g.shape[1:]
    keep: np.ndarray | None = None
    for _ in range(2):      # the gain from the whole frame, then from the static region found
        med, mad = _spread(g, keep)
        keep = _bottom_components(mad < np.maximum(abs_spread, rel_spread * med), min_area)
    assert keep is not None
    if not keep.any():
        return keep
    # fill holes: what the outside (flood from the top row) cannot reach belongs to the hood
    flood = (~keep).astype(np.uint8)
    ff = np.zeros((H + 2, W + 2), np.uint8)
    for x in range(W):
        if flood[0, x] == 1:
            cv2.floodFill(flood, ff, (x, 0), 2)
    keep |= flood == 1
    if grow_px > 0:
        keep = cv2.dilate(keep.astype(np.uint8), np.ones((2 * grow_px + 1,) * 2, np.uint8)) > 0
    return keep


def read_mask(path: str | Path, width: int, height: int) -> np.ndarray:
    """A mask PNG (non-zero = static) at the frames' size (H, W) bool; another aspect
    ratio is refused."""
    path = Path(path)
    if not path.is_file():
        raise CloudaugError(f"{path}: frames.mask file not found (frames.mask is 'auto' or a PNG mask)")
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise CloudaugError(f"{path}: frames.mask is not a readable image")
    if m.ndim == 3:
        m = m.max(axis=2)
    h, w = m.shape
    if abs(w / h - width / height) > 0.01:
        raise CloudaugError(f"{path}: mask of {w}x{h} pixels, but the frames are {width}x{height} "
                            "(another aspect ratio)")
    m = (m > 0).astype(np.uint8)
    if (w, h) != (width, height):
        m = cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
    return m > 0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


def find_gt_mask(sequence) -> Path | None:
    """The true static mask the simulator's dash-cam writes beside the input, if any."""
    src = Path(getattr(sequence, "source", ""))
    root = src if src.is_dir() else src.parent
    for name in ("hood_mask.png", "hood.png", "mask.png", "static_mask.png"):
        p = root / "gt" / name
        if p.is_file():
            return p
    return None


def encode_mask(mask: np.ndarray) -> dict:
    """A bool mask as JSON: its size and the run lengths of its rows, read one after the
    other, starting with a run of False (a hood's few runs a row stay small in a dataset's
    attributes)."""
    flat = np.asarray(mask, bool).ravel()
    edges = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.r_[0, edges, flat.size]
    runs = ([0] if flat.size and flat[0] else []) + np.diff(bounds).tolist()
    return {"width": int(mask.shape[1]), "height": int(mask.shape[0]), "runs": runs}


def decode_mask(d: dict) -> np.ndarray:
    """The (H, W) bool mask of `encode_mask`."""
    runs = np.asarray(d["runs"], dtype=np.int64)
    w, h = int(d["width"]), int(d["height"])
    if runs.sum() != w * h:
        raise CloudaugError(f"static mask runs cover {int(runs.sum())} pixels, not {w}x{h}")
    values = np.arange(len(runs)) % 2 == 1
    return np.repeat(values, runs).reshape(h, w)


def static_mask(sequence, spec: str | None) -> tuple[np.ndarray | None, dict]:
    """(mask or None, quality) for frames.mask = spec (None, 'auto' or a PNG path). The
    quality holds the mask itself (`mask`, `encode_mask`, in the frames as loaded: before
    any undistortion), so a model trained on the dataset can leave the same pixels out."""
    if spec is None:
        return None, {}
    H, W = sequence.images.shape[1:3]
    if spec == "auto":
        mask = detect_static_mask(sequence.images)
        info: dict[str, Any] = {"source": "auto"}
    else:
        mask = read_mask(spec, W, H)
        info = {"source": str(spec)}
    info.update(area_fraction=float(mask.mean()), pixels=int(mask.sum()))
    gt = find_gt_mask(sequence)
    if gt is not None:
        info["iou_vs_gt"] = mask_iou(mask, read_mask(gt, W, H))
        info["gt_path"] = str(gt)
    if mask.any():
        info["mask"] = encode_mask(mask)
    return (mask if mask.any() else None), info
