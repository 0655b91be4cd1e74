"""The input frames behind a dataset, when its drives are still on disk.

A dataset stores clouds, not frames. Its metadata names each drive (`inputs[*].path`,
as given to `generate`) with a fingerprint of the drive's files, so the frames can be
read back exactly when the same drive is still there. Only the frames asked for are
decoded (a long video is not read whole for a handful of thumbnails).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cloudaug.shards.meta import DatasetMeta


@dataclass
class DriveFrames:
    """Where sequence q's frames are, or why they are not available."""

    name: str
    path: Path | None
    frame_range: tuple[int, int]          # its rows of frames/* (global frame indices)
    stride: int                           # generate kept every stride-th input frame
    size: tuple[int, int]                 # stored (width, height)
    reason: str = ""                      # empty = available
    _files: list[Path] = field(default_factory=list)

    @property
    def available(self) -> bool:
        return not self.reason

    def read(self, frame: int) -> np.ndarray:
        """Global frame index -> (H, W, 3) uint8 RGB at the stored size."""
        import cv2

        from cloudaug.io.frames import _resize     # the resize generate used
        j = int(frame) - self.frame_range[0]
        i = j * max(self.stride, 1)                # row j of the dataset is input frame i
        if self._files:
            img = cv2.imread(str(self._files[i]), cv2.IMREAD_COLOR)
        else:
            cap = cv2.VideoCapture(str(self.path))
            try:
                cap.set(cv2.CAP_PROP_POS_FRAMES, i)
                ok, img = cap.read()
            finally:
                cap.release()
            img = img if ok else None
        if img is None:
            raise OSError(f"{self.path}: cannot read input frame {i}")
        return cv2.cvtColor(_resize(img, *self.size), cv2.COLOR_BGR2RGB)


def _resolve(recorded: str, dataset: Path) -> Path | None:
    """The recorded path as given to generate (relative to where it ran), tried from here
    and from beside the dataset."""
    p = Path(recorded)
    for cand in ([p] if p.is_absolute() else [p, dataset.parent / p]):
        if cand.exists():
            return cand
    return None


def drive_frames(meta: DatasetMeta, dataset: Path) -> list[DriveFrames]:
    """One DriveFrames per recorded input drive, each checked against its fingerprint."""
    from cloudaug.io.frames import frames_folder, list_frame_files
    from cloudaug.pipeline import input_fingerprint

    fc = meta.section("frames")
    size = (int(fc.get("width", 640)), int(fc.get("height", 192)))
    out = []
    for inp in meta.inputs:
        lo, hi = (int(v) for v in inp.get("frame_range", (0, 0)))
        d = DriveFrames(name=str(inp.get("name")), path=None, frame_range=(lo, hi),
                        stride=int(fc.get("stride") or 1), size=size)
        out.append(d)
        p = _resolve(str(inp.get("path", "")), dataset)
        if p is None:
            d.reason = f"the input drive {inp.get('path')!r} recorded in the dataset is not on disk here"
            continue
        d.path = p
        if inp.get("fingerprint") and input_fingerprint(p, fc.get("calibration")) != inp["fingerprint"]:
            d.reason = f"the input drive at {p} has changed since the dataset was built (fingerprint differs)"
            continue
        if p.is_dir():
            d._files = list_frame_files(frames_folder(p))
    return out
