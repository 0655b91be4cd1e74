"""Frames from a video file or a folder of images, resized, with intrinsics and timestamps.

One `Sequence` comes out whatever the input kind; each input kind is one small reader.
"""
from __future__ import annotations

import json
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

# FFmpeg prints its own complaints about broken files straight to stderr; we report
# those files ourselves in one line, so keep it quiet (must be set before opening).
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
import cv2  # noqa: E402
import numpy as np  # noqa: E402

from cloudaug import CloudaugError, CloudaugWarning
from cloudaug.config import FramesConfig
from cloudaug.geometry import Camera
from cloudaug.io.calibration import Lens, read_calibration, read_intrinsics_json, undistorter
from cloudaug.io.lazy import LazyStack

VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
# calibration files found by name beside the frames (a folder) or the video, first match wins;
# frames.calibration names one explicitly (docs/user_guide.md)
CALIBRATION_FILES = ("intrinsics.json", "calibration.yaml", "calibration.yml", "calibration.xml",
                     "camchain.yaml", "cameras.txt")


class FocalUnknownError(CloudaugError):
    """No calibration file and no --fov: nothing is known of the focal length (generate then
    self-calibrates from a focal sweep when poses.self_calibrate is on)."""


@dataclass
class Sequence:
    """A decoded drive: RGB frames at the stored size, their camera and timestamps."""

    name: str
    images: np.ndarray | LazyStack  # (F, H, W, 3) uint8 RGB: an array, or a LazyStack decoding on demand
    timestamps: np.ndarray      # (F,) float64 seconds
    camera: Camera              # intrinsics for the stored size
    source: Path
    frame_names: list[str] = field(default_factory=list)
    frame_indices: np.ndarray | None = None  # indices into the original input (after stride)
    num_input_frames: int | None = None      # frames the input holds (before stride / max_frames)
    lens: Lens | None = None                 # the input's lens at its native size (None: --fov)
    undistorted: bool = False                # frames were undistorted into `camera`
    static_mask: np.ndarray | None = None    # (H, W) bool: the car's own hood (frames.mask), set by generate
    focal_unknown: bool = False              # camera is a provisional guess (no calibration, no --fov)

    def lens_report(self) -> dict | None:
        """What the quality report records about the input lens (model, coefficients, source
        file, whether the frames were undistorted); None for a plain pinhole input (a pinhole
        intrinsics.json or --fov), whose report is as it always was."""
        if self.lens is None or not (self.undistorted or (
                self.lens.source is not None and Path(self.lens.source).name != "intrinsics.json")):
            return None
        return {**self.lens.describe(), "undistorted": self.undistorted, "pinhole_K": self.camera.K.tolist()}

    def __len__(self) -> int:
        return len(self.images)


def natural_key(name: str) -> list:
    """Sort key so frame2.png < frame10.png."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def read_intrinsics(path: Path) -> Camera:
    """intrinsics.json: {"fx", "fy", "cx", "cy", "width", "height"} in pixels (its K; an
    optional "distortion" is read by `cloudaug.io.calibration.read_intrinsics_json`)."""
    return read_intrinsics_json(path).camera()


def write_intrinsics(path: Path, cam: Camera) -> None:
    Path(path).write_text(json.dumps(cam.to_dict(), indent=2) + "\n")


def list_frame_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS]
    return sorted(files, key=lambda p: natural_key(p.name))


def frames_folder(path: Path) -> Path:
    """The folder holding the frame images: `path/frames/` if present, else `path` itself."""
    sub = path / "frames"
    return sub if sub.is_dir() else path


def _resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    if img.shape[1] == width and img.shape[0] == height:
        return img
    interp = cv2.INTER_AREA if img.shape[1] > width else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def calibration_file(root: Path, named: str | None = None) -> Path | None:
    """The calibration file of the drive at `root` (the frames' folder or the video's):
    `named` (the frames.calibration setting) when set (a relative path names a file inside
    the drive when one is there, else is taken from the working directory), else the first
    of CALIBRATION_FILES beside the frames, else None."""
    if named:
        p = Path(named)
        if not p.is_absolute() and (root / p).is_file():
            return root / p
        if not p.is_file():
            raise CloudaugError(f"frames.calibration: calibration file not found: {named}")
        return p
    return next((root / n for n in CALIBRATION_FILES if (root / n).is_file()), None)


def _native_lens(root: Path, native_w: int, native_h: int, cfg: FramesConfig, what: Path) -> Lens:
    """Lens at the input's native size: the calibration file (see `calibration_file`), else
    --fov (pinhole), else an error."""
    ij = calibration_file(root, cfg.calibration)
    if ij is not None:
        lens = read_calibration(ij)
        if (lens.width, lens.height) != (native_w, native_h):
            # intrinsics given for another size of the same frames: scale them; another
            # aspect ratio means they belong to another camera (or a crop) and are refused
            if abs(lens.width / lens.height - native_w / native_h) > 0.01 * native_w / native_h:
                raise CloudaugError(f"{ij}: intrinsics for {lens.width}x{lens.height} frames, but {what} holds "
                                    f"{native_w}x{native_h} frames (another aspect ratio)")
            lens = lens.scaled(native_w, native_h)
        return lens
    if cfg.fov_deg is not None:
        return Lens.pinhole(Camera.from_fov(native_w, native_h, cfg.fov_deg))
    raise FocalUnknownError(f"{what}: no intrinsics.json (or other calibration file) beside the frames and no --fov "
                            "given; pass --fov DEGREES (horizontal field of view), add intrinsics.json, or "
                            "--set poses.self_calibrate=true to estimate the lens from the video")


def _camera_and_undistort(root: Path, native_w: int, native_h: int, cfg: FramesConfig, what: Path):
    """(stored camera, lens, undistort or None): a distorted lens is undistorted at the native
    size into a pinhole camera (`calibration.undistorter`) before the resize to cfg's size."""
    lens = _native_lens(root, native_w, native_h, cfg, what)
    if not lens.distorted:
        return lens.camera().scaled(cfg.width, cfg.height), lens, None
    cam, und = undistorter(lens, native_w, native_h, balance=getattr(cfg, "undistort_balance", 0.0))
    return cam.scaled(cfg.width, cfg.height), lens, und


def _read_timestamps(root: Path, n: int, fps: float | None) -> np.ndarray:
    ts_file = root / "timestamps.txt"
    if ts_file.is_file():
        try:
            ts = np.loadtxt(ts_file, dtype=np.float64, ndmin=1)
        except ValueError as e:
            raise CloudaugError(f"{ts_file}: cannot read timestamps ({e})") from None
        if ts.ndim != 1 or len(ts) != n:
            raise CloudaugError(f"{ts_file}: {len(ts)} timestamps for {n} frames")
        return ts
    return np.arange(n, dtype=np.float64) / float(fps or 10.0)


def load_folder(path: Path, cfg: FramesConfig) -> Sequence:
    folder = frames_folder(path)
    files = list_frame_files(folder)
    if not files:
        raise CloudaugError(f"{folder}: no frames found (expected .png or .jpg files)")
    ts_all = _read_timestamps(path, len(files), cfg.fps)
    idx = np.arange(len(files))[:: max(cfg.stride, 1)]
    if cfg.max_frames is not None:
        idx = idx[: cfg.max_frames]
    if len(idx) < 2:
        raise CloudaugError(f"{folder}: only {len(idx)} frame(s); at least 2 are needed")
    first = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
    if first is None:
        raise CloudaugError(f"{files[0]}: cannot read image")
    native_h, native_w = first.shape[:2]
    cam, lens, und = _camera_and_undistort(path, native_w, native_h, cfg, folder)

    def frame(j: int) -> np.ndarray:     # decoded when a stage asks: a long drive is never in memory whole
        f = files[idx[j]]
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise CloudaugError(f"{f}: cannot read image")
        if img.shape[:2] != (native_h, native_w):
            raise CloudaugError(f"{f}: size {img.shape[1]}x{img.shape[0]} differs from the first frame's "
                                f"{native_w}x{native_h}")
        if und is not None:
            img = und(img)
        return cv2.cvtColor(_resize(img, cfg.width, cfg.height), cv2.COLOR_BGR2RGB)

    images = LazyStack(len(idx), frame, (cfg.height, cfg.width, 3), np.uint8, cache=32)
    return Sequence(name=path.name, images=images, timestamps=ts_all[idx], camera=cam, source=path,
                    frame_names=[files[i].name for i in idx], frame_indices=idx, num_input_frames=len(files),
                    lens=lens, undistorted=und is not None)


def load_video(path: Path, cfg: FramesConfig) -> Sequence:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CloudaugError(f"{path}: cannot open video (unreadable or unsupported codec)")
    fps = cap.get(cv2.CAP_PROP_FPS) or cfg.fps or 30.0
    reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)   # from the container; 0 = unknown
    frames, stamps, native = [], [], None
    cam = lens = und = None
    i = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if i % max(cfg.stride, 1) == 0:
                if native is None:
                    native = img.shape[:2]
                    cam, lens, und = _camera_and_undistort(path.parent, native[1], native[0], cfg, path)
                if und is not None:
                    img = und(img)
                pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                stamps.append(pos_ms / 1000.0 if pos_ms > 0 or i == 0 else i / fps)
                frames.append(cv2.cvtColor(_resize(img, cfg.width, cfg.height), cv2.COLOR_BGR2RGB))
                if cfg.max_frames is not None and len(frames) >= cfg.max_frames:
                    break
            i += 1
    finally:
        cap.release()
    if len(frames) < 2:
        raise CloudaugError(f"{path}: decoded {len(frames)} frame(s); at least 2 are needed "
                            "(is the file a valid video?)")
    if cfg.max_frames is None or len(frames) < cfg.max_frames:
        if reported and i < reported - 1:
            warnings.warn(f"{path}: decoded {i} of the {reported} frames the file announces "
                          "(truncated or damaged video?); using those", CloudaugWarning, stacklevel=2)
    assert cam is not None      # set with the first decoded frame
    ts = np.asarray(stamps, np.float64)
    if not np.all(np.diff(ts) > 0):  # some containers report no per-frame time
        ts = np.arange(len(frames)) * max(cfg.stride, 1) / fps
    return Sequence(name=path.stem, images=np.stack(frames), timestamps=ts, camera=cam, source=path,
                    frame_names=[f"{path.name}#{k}" for k in range(len(frames))],
                    frame_indices=np.arange(len(frames)) * max(cfg.stride, 1),
                    num_input_frames=i if cfg.max_frames is None or len(frames) < cfg.max_frames else (reported or None),
                    lens=lens, undistorted=und is not None)


def load_sequence(path: str | Path, cfg: FramesConfig | None = None) -> Sequence:
    """Decode a video file or a folder of frames (any registered input layout) into a
    Sequence at cfg's size."""
    from cloudaug.io.layouts import load_drive
    return load_drive(Path(path), cfg or FramesConfig())
