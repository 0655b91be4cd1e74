"""Closed-loop inference: an RGB frame (+ depth) -> the training-time cloud -> Δx -> steering.

``Steerer`` preprocesses exactly as dataset generation does, with the dataset's own
clouds config stored in the checkpoint: ``cloudaug.clouds.frame_cloud`` (Canny edges,
max-depth cut) then ``cloudaug.clouds.resample`` to the model's point count. The
PointNet's Δx becomes δ = atan(α·Δx), clipped to ±max_steer_rad (both from the dataset's
labels config).

    steer = load_policy("model.pt", depth="gt")          # simulator depth
    steer = load_policy("model.pt", depth_model="depth.pt")  # self-supervised depth
    delta = steer(rgb, depth, T_wc)                       # radians, + = right
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from cloudaug import CloudaugError
from cloudaug.config import CloudsConfig
from cloudaug.geometry import Camera
from cloudaug.model.checkpoint import POINTNET_KIND, RGBCNN_KIND, load_checkpoint
from cloudaug.model.pointnet import PointNet, PointNetConfig

DEPTH_MODES = ("selfsup", "gt", "auto")


def as_uint8_rgb(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB from uint8 or float ([0, 1] or [0, 255]) input."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise CloudaugError(f"expected an (H, W, 3) RGB frame, got shape {rgb.shape}")
    if rgb.dtype == np.uint8:
        return np.ascontiguousarray(rgb)
    x = rgb.astype(np.float32)
    if np.nanmax(x) <= 1.0 + 1e-6:
        x = x * 255.0
    return np.clip(np.nan_to_num(x), 0, 255).round().astype(np.uint8)


def _clouds_config(d: dict) -> CloudsConfig:
    names = {f.name for f in dataclasses.fields(CloudsConfig)}
    return CloudsConfig(**{k: v for k, v in d.items() if k in names})


class Steerer:
    """Callable policy ``steerer(rgb, depth=None, T_wc=None) -> steering (rad)``.

    depth_mode: ``gt`` uses the depth passed in (required); ``selfsup`` always predicts
    depth with ``depth_model`` (ignoring the one passed in); ``auto`` uses the given depth
    when there is one and predicts otherwise. ``camera`` describes the frames the Steerer
    receives; frames are resized to the dataset's frame size (``frame_size``) before the
    cloud is built, so edges are found at the resolution the training clouds had.
    After each call ``self.last`` holds dx, steer, n_valid.
    """

    def __init__(self, model: PointNet, clouds_cfg: CloudsConfig, camera: Camera | None, alpha: float,
                 max_steer_rad: float, num_points: int, depth_model: Any = None, depth_mode: str = "auto",
                 frame_size: tuple[int, int] | None = None, depth_scale: float = 1.0, seed: int = 0,
                 bf16: bool = False, threads: int | None = 1):
        if depth_mode not in DEPTH_MODES:
            raise CloudaugError(f"depth mode must be one of {', '.join(DEPTH_MODES)}, got {depth_mode!r}")
        if depth_mode == "selfsup" and depth_model is None:
            raise CloudaugError("depth='selfsup' needs a depth model: pass depth_model=PATH (the dataset's "
                                "DepthModel checkpoint) or use depth='gt'")
        self.model = model.eval()
        self.clouds_cfg = clouds_cfg
        self.camera = camera
        self.alpha = float(alpha)
        self.max_steer_rad = float(max_steer_rad)
        self.num_points = int(num_points)
        self.depth_model = depth_model
        self.depth_mode = depth_mode
        self.frame_size = tuple(frame_size) if frame_size else None
        self.depth_scale = float(depth_scale)
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.bf16 = bool(bf16)
        # intra-op threads for the net (None = torch's setting). One cloud is small: on a
        # shared CPU, 2+ threads waiting at every op's barrier made a 1024-point forward
        # ~300 ms instead of ~5 ms with 1 thread (docs/model.md).
        self.threads = threads
        self.name = "pointnet"
        self.last: dict = {}

    def reset(self) -> None:
        """Start of an episode (called by cloudaug.sim.evaluate): re-seed the resampling."""
        self.rng = np.random.default_rng(self.seed)
        self.last = {}

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(cls, path: str | Path | dict, depth_model: Any = None, depth: str = "auto",
                        camera: Camera | None = None, seed: int = 0, bf16: bool = False) -> "Steerer":
        ckpt = path if isinstance(path, dict) else load_checkpoint(path, POINTNET_KIND)
        model = PointNet(PointNetConfig.from_dict(ckpt["model_config"]))
        model.load_state_dict(ckpt["state_dict"])
        if isinstance(depth_model, (str, Path)):
            from cloudaug.depth import DepthModel
            depth_model = DepthModel.load(depth_model)
        cam = camera
        if cam is None and ckpt.get("camera"):
            cam = Camera.from_dict(ckpt["camera"])
        frames = (ckpt.get("dataset_config") or {}).get("frames") or {}
        frame_size = (int(frames["width"]), int(frames["height"])) if "width" in frames else None
        if ckpt.get("camera"):
            frame_size = (int(ckpt["camera"]["width"]), int(ckpt["camera"]["height"]))
        return cls(model, _clouds_config(ckpt["clouds"]), cam, ckpt["alpha"], ckpt["max_steer_rad"],
                   ckpt["num_points"], depth_model=depth_model, depth_mode=depth, frame_size=frame_size,
                   depth_scale=float(ckpt.get("depth_scale", 1.0)), seed=seed, bf16=bf16)

    # ------------------------------------------------------------------ steps
    def depth_for(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        if self.depth_mode == "gt" or (self.depth_mode == "auto" and depth is not None):
            if depth is None:
                raise CloudaugError("Steerer in depth='gt' mode needs a depth map with every frame")
            return np.asarray(depth, dtype=np.float32)
        if self.depth_model is None:
            raise CloudaugError("no depth given and the Steerer has no depth model")
        d = np.asarray(self.depth_model.predict(rgb), dtype=np.float32)
        if d.shape != rgb.shape[:2]:
            d = cv2.resize(d, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
        return d * np.float32(self.depth_scale)

    def cloud(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """The model's input: (num_points, 3) float32 camera-frame cloud and n_valid."""
        from cloudaug.clouds import frame_cloud, resample

        rgb = as_uint8_rgb(rgb)
        d = self.depth_for(rgb, depth)
        if d.shape != rgb.shape[:2]:
            raise CloudaugError(f"depth map {d.shape} does not match the frame {rgb.shape[:2]}")
        H, W = rgb.shape[:2]
        cam = self.camera
        if cam is None:
            raise CloudaugError("Steerer has no camera: the checkpoint stores none, pass camera=Camera(...)")
        if (cam.width, cam.height) != (W, H):
            if abs(cam.width / cam.height - W / H) > 0.02:
                raise CloudaugError(f"frame size {W}x{H} does not match the camera's {cam.width}x{cam.height}; "
                                    "pass the camera of these frames")
            cam = cam.scaled(W, H)
        if self.frame_size is not None and self.frame_size != (W, H):
            fw, fh = self.frame_size
            rgb = cv2.resize(rgb, (fw, fh), interpolation=cv2.INTER_AREA)
            d = cv2.resize(d, (fw, fh), interpolation=cv2.INTER_NEAREST)
            cam = cam.scaled(fw, fh)
        pts = frame_cloud(d, rgb, cam, self.clouds_cfg)
        return resample(pts, self.num_points, self.rng)

    @torch.inference_mode()
    def predict_dx(self, points: np.ndarray) -> float:
        x = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
        old = torch.get_num_threads()
        if self.threads and self.threads != old:
            torch.set_num_threads(int(self.threads))
        try:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                dx = self.model(x)
        finally:
            if torch.get_num_threads() != old:
                torch.set_num_threads(old)
        return float(dx.float())

    def steering(self, dx: float) -> float:
        return float(np.clip(math.atan(self.alpha * dx), -self.max_steer_rad, self.max_steer_rad))

    def __call__(self, rgb: np.ndarray, depth: np.ndarray | None = None, T_wc: np.ndarray | None = None) -> float:
        pts, n_valid = self.cloud(rgb, depth)
        if n_valid == 0:  # nothing seen (no edges within max_depth): keep straight
            self.last = {"dx": 0.0, "steer": 0.0, "n_valid": 0}
            return 0.0
        dx = self.predict_dx(pts)
        steer = self.steering(dx)
        self.last = {"dx": dx, "steer": steer, "n_valid": int(n_valid)}
        return steer


def load_policy(path: str | Path, depth: str = "selfsup", depth_model: Any = None,
                camera: Camera | None = None, seed: int = 0) -> Any:
    """A callable ``policy(rgb, depth, T_wc) -> steering_rad`` for any cloudaug checkpoint.

    ``cloudaug-pointnet`` -> Steerer (depth: ``selfsup`` predicts with ``depth_model``, a
    DepthModel or its path; ``gt`` uses the depth passed per frame; ``auto`` either);
    ``cloudaug-rgbcnn`` -> RGBPolicy (depth ignored).
    """
    ckpt = load_checkpoint(path)
    if ckpt["kind"] == RGBCNN_KIND:
        from cloudaug.model.baseline import RGBPolicy
        return RGBPolicy.from_checkpoint(ckpt)
    return Steerer.from_checkpoint(ckpt, depth_model=depth_model, depth=depth, camera=camera, seed=seed)
