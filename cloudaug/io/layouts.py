"""Input layouts: the kinds of drive `generate` reads, each a small reader yielding the
same `Sequence`, looked up through `cloudaug.registry.INPUT_LAYOUTS`.

A layout has `detect(path) -> bool` (is this a drive of mine?), `load(path, cfg) ->
Sequence` and `files(path) -> list[Path]` (what the input fingerprint hashes, besides a
calibration file the frames.calibration setting names). The first
layout that detects a path reads it. A new layout (e.g. KITTI raw) is one module that
calls `INPUT_LAYOUTS.register(name, Layout())`.
"""
from __future__ import annotations

from pathlib import Path

from cloudaug import CloudaugError
from cloudaug.io.frames import VIDEO_EXTS, calibration_file, frames_folder, list_frame_files, load_folder, load_video
from cloudaug.registry import INPUT_LAYOUTS


class VideoFile:
    """A video file (mp4, avi, mov, mkv); intrinsics.json may lie beside it."""

    def detect(self, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() in VIDEO_EXTS

    def load(self, path: Path, cfg):
        return load_video(path, cfg)

    def files(self, path: Path) -> list[Path]:
        return [path] + calibration_files(path.parent)


class FrameFolder:
    """A folder of png/jpg frames (directly or in frames/), with optional intrinsics.json,
    timestamps.txt and poses.txt beside them: the layout `cloudaug sim record` writes."""

    def detect(self, path: Path) -> bool:
        return path.is_dir() and bool(list_frame_files(frames_folder(path)))

    def load(self, path: Path, cfg):
        return load_folder(path, cfg)

    def files(self, path: Path) -> list[Path]:
        beside = [path / n for n in ("intrinsics.json", "timestamps.txt", "poses.txt") if (path / n).is_file()]
        return list_frame_files(frames_folder(path)) + beside + calibration_files(path, listed=beside)


def calibration_files(root: Path, named: str | None = None, listed: list[Path] = []) -> list[Path]:
    """The drive's calibration file (io/frames.calibration_file: `named`, the frames.calibration
    setting, else the first of CALIBRATION_FILES beside the frames) unless already listed."""
    try:
        f = calibration_file(root, named)
    except CloudaugError:
        return []
    return [f] if f is not None and f not in listed else []


INPUT_LAYOUTS.register("video", VideoFile())
INPUT_LAYOUTS.register("frames", FrameFolder())


def layout_of(path: Path):
    """The layout that reads `path`, or None."""
    path = Path(path)
    return next((INPUT_LAYOUTS.get(n) for n in INPUT_LAYOUTS.names() if INPUT_LAYOUTS.get(n).detect(path)), None)


def load_drive(path: Path, cfg):
    """Decode one drive through the first layout that recognises it."""
    path = Path(path)
    if not path.exists():
        raise CloudaugError(f"{path}: input not found")
    layout = layout_of(path)
    if layout is None:
        if path.is_dir():
            raise CloudaugError(f"{frames_folder(path)}: no frames found (expected .png or .jpg files)")
        raise CloudaugError(f"{path}: not a video ({', '.join(VIDEO_EXTS)}) or a folder of frames "
                            f"(input layouts: {', '.join(INPUT_LAYOUTS.names())})")
    return layout.load(path, cfg)
