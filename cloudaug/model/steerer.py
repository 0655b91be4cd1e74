"""Closed-loop inference: an RGB frame (+ depth) -> the training-time cloud -> Δx -> command.

``Steerer`` preprocesses exactly as dataset generation does, with the dataset's own
clouds config stored in the checkpoint: ``cloudaug.clouds.frame_cloud`` (Canny edges,
max-depth cut) then ``cloudaug.clouds.resample`` to the model's point count. The
PointNet's Δx (metres, in the units and range of the training labels, whatever the
vehicle's size) is the primary output; from it follow the curvature that keeps the car on
the reference, κ = 2·Δx / (L² + 2aL) (look-ahead L, camera a ahead of the rear axle;
pure pursuit for a = 0), and a steering angle, either the dataset's δ = atan(α·Δx) or,
for a given wheelbase W, δ = atan(W·κ), clipped to the limit.

    steer = load_policy("model.pt", depth="gt")          # simulator depth
    steer = load_policy("model.pt", depth_model="depth.pt")  # self-supervised depth
    delta = steer(rgb, depth, T_wc)                       # radians, + = right
    Steerer.from_checkpoint("model.pt", depth="gt", output="dx")           # -> Δx (m)
    Steerer.from_checkpoint("robot.pt", depth="gt", wheelbase_m=0.26)     # a 1:10 car's angle
    Steerer.from_checkpoint("model.pt", wheelbase_m=2.7, camera_ahead_m=1.6)  # this car's geometry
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
from cloudaug.labels import pursuit_curvature_gain
from cloudaug.model.checkpoint import POINTNET_KIND, load_checkpoint
from cloudaug.model.pointnet import PointNet, PointNetConfig
from cloudaug.model.policy import as_uint8_rgb, register_policy

STEERER_DEPTH_MODES = ("selfsup", "gt", "auto")
STEERER_OUTPUTS = ("steer", "dx", "curvature")   # what __call__ returns


def _clouds_config(d: dict) -> CloudsConfig:
    names = {f.name for f in dataclasses.fields(CloudsConfig)}
    return CloudsConfig(**{k: v for k, v in d.items() if k in names})


def _camera_ahead(a: float) -> float:
    if not a >= 0:
        raise CloudaugError(f"camera_ahead_m must be >= 0 (the camera's distance ahead of the rear axle), got {a}")
    return float(a)


class Steerer:
    """Callable policy ``steerer(rgb, depth=None, T_wc=None) -> steering (rad)`` (or, with
    ``output="dx"`` / ``"curvature"``, Δx in metres / κ in 1/m).

    depth_mode: ``gt`` uses the depth passed in (required); ``selfsup`` always predicts
    depth with ``depth_model`` (ignoring the one passed in); ``auto`` uses the given depth
    when there is one and predicts otherwise. ``camera`` describes the frames the Steerer
    receives; frames are resized to the dataset's frame size (``frame_size``) before the
    cloud is built, so edges are found at the resolution the training clouds had.
    ``lookahead_m`` (the labels' look-ahead distance L) and ``camera_ahead_m`` (a, the
    camera's distance ahead of the rear axle) give κ = 2Δx/(L² + 2aL); with ``wheelbase_m``
    the steering angle is atan(W·κ) (that vehicle follows the reference) instead of the
    dataset's atan(α·Δx). After each call ``self.last`` holds dx, curvature (None
    without L), steer, n_valid.
    """

    def __init__(self, model: PointNet, clouds_cfg: CloudsConfig, camera: Camera | None, alpha: float,
                 max_steer_rad: float, num_points: int, depth_model: Any = None, depth_mode: str = "auto",
                 frame_size: tuple[int, int] | None = None, depth_scale: float = 1.0, seed: int = 0,
                 bf16: bool = False, threads: int | None = 1, lookahead_m: float | None = None,
                 wheelbase_m: float | None = None, output: str = "steer", camera_ahead_m: float = 0.0):
        if depth_mode not in STEERER_DEPTH_MODES:
            raise CloudaugError(f"depth mode must be one of {', '.join(STEERER_DEPTH_MODES)}, got {depth_mode!r}")
        if output not in STEERER_OUTPUTS:
            raise CloudaugError(f"Steerer output must be one of {', '.join(STEERER_OUTPUTS)}, got {output!r}")
        if (output == "curvature" or wheelbase_m is not None) and not lookahead_m:
            raise CloudaugError("curvature and wheelbase steering need the look-ahead distance (lookahead_m); "
                                "this checkpoint stores none")
        if depth_mode == "selfsup" and depth_model is None:
            raise CloudaugError("depth='selfsup' needs a depth model: pass depth_model=PATH (the dataset's "
                                "DepthModel checkpoint) or use depth='gt'")
        self.model = model.eval()
        self.clouds_cfg = clouds_cfg
        self.camera = camera
        self.alpha = float(alpha)
        self.max_steer_rad = float(max_steer_rad)
        self.lookahead_m = float(lookahead_m) if lookahead_m else None
        self.wheelbase_m = float(wheelbase_m) if wheelbase_m is not None else None
        self.camera_ahead_m = _camera_ahead(camera_ahead_m)
        self.output = output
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
        # (H, W) bool pixels of the frames handed in that never give a cloud point, as
        # generate's frames.mask: a car's hood, an undistorted frame's blank border. With
        # self-supervised depth they get a depth like any pixel, and their edges would put
        # points the net never saw in training (DashcamPolicy sets it)
        self.static: np.ndarray | None = None
        # clouds.drop_moving: the frames before, to find moving objects by (cloudaug/moving.py)
        self.moving: Any = None

    def reset(self) -> None:
        """Start of an episode (called by cloudaug.sim.evaluate): re-seed the resampling,
        forget the frames the moving-object filter judges by."""
        self.rng = np.random.default_rng(self.seed)
        self.last = {}
        self.moving = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(cls, path: str | Path | dict, depth_model: Any = None, depth: str = "auto",
                        camera: Camera | None = None, seed: int = 0, bf16: bool = False,
                        wheelbase_m: float | None = None, max_steer_rad: float | None = None,
                        output: str = "steer", camera_ahead_m: float | None = None) -> "Steerer":
        """``max_steer_rad`` overrides the dataset's steering limit (another vehicle's),
        ``camera_ahead_m`` the dataset's ``labels.camera_ahead_m``."""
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
        # older checkpoints have no lookahead_m: take it from the dataset's labels config
        lookahead = ckpt.get("lookahead_m") or ((ckpt.get("dataset_config") or {}).get("labels") or {}).get("lookahead_m")
        limit = ckpt["max_steer_rad"] if max_steer_rad is None else max_steer_rad
        if camera_ahead_m is None:                   # train stores the labels' (older checkpoints: 0)
            camera_ahead_m = float(ckpt.get("camera_ahead_m", 0.0))
        return cls(model, _clouds_config(ckpt["clouds"]), cam, ckpt["alpha"], limit,
                   ckpt["num_points"], depth_model=depth_model, depth_mode=depth, frame_size=frame_size,
                   depth_scale=float(ckpt.get("depth_scale", 1.0)), seed=seed, bf16=bf16,
                   lookahead_m=lookahead, wheelbase_m=wheelbase_m, output=output, camera_ahead_m=camera_ahead_m)

    def for_vehicle(self, wheelbase_m: float, camera_ahead_m: float, max_steer_rad: float | None = None) -> "Steerer":
        """Steer as atan(W·κ) for a vehicle of this wheelbase, camera position and steering
        limit (the dataset's α and limit are another car's, or a hand-set gain)."""
        if not self.lookahead_m:
            raise CloudaugError("steering for a vehicle needs the look-ahead distance; this checkpoint stores none")
        if not wheelbase_m > 0:
            raise CloudaugError(f"vehicle geometry: the wheelbase must be > 0, got {wheelbase_m}")
        self.wheelbase_m, self.camera_ahead_m = float(wheelbase_m), _camera_ahead(camera_ahead_m)
        if max_steer_rad is not None:
            self.max_steer_rad = float(max_steer_rad)
        return self

    # ------------------------------------------------------------------ steps
    def depth_for(self, rgb: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
        if self.depth_mode == "gt" or (self.depth_mode == "auto" and depth is not None):
            if depth is None:
                raise CloudaugError("Steerer in depth='gt' mode needs a depth map with every frame")
            return np.asarray(depth, dtype=np.float32)
        if self.depth_model is None:
            raise CloudaugError("no depth given and the Steerer has no depth model")
        d: np.ndarray = np.asarray(self.depth_model.predict(rgb), dtype=np.float32)
        if d.shape != rgb.shape[:2]:
            d = cv2.resize(d, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
        return d * np.float32(self.depth_scale)

    def cloud(self, rgb: np.ndarray, depth: np.ndarray | None = None,
              T_wc: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """The model's input: (num_points, 3) float32 camera-frame cloud and n_valid. A model
        trained with clouds.drop_moving needs every frame's camera pose T_wc (odometry is
        enough: only the motion between frames counts), frames in driving order."""
        from cloudaug.clouds import frame_cloud, resample

        rgb = as_uint8_rgb(rgb)
        d = self.depth_for(rgb, depth)
        if d.shape != rgb.shape[:2]:
            raise CloudaugError(f"depth map {d.shape} does not match the frame {rgb.shape[:2]}")
        H, W = rgb.shape[:2]
        static = self.static
        if static is not None and static.shape != (H, W):
            raise CloudaugError(f"Steerer.static is {static.shape[1]}x{static.shape[0]}, the frame {W}x{H}")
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
            if static is not None:
                static = cv2.resize(static.astype(np.uint8), (fw, fh), interpolation=cv2.INTER_NEAREST) > 0
        if self.clouds_cfg.drop_moving:
            if T_wc is None:
                raise CloudaugError("this model's clouds drop moving objects (clouds.drop_moving), which needs "
                                    "the camera pose of every frame: pass T_wc")
            from cloudaug.moving import MovingFilter
            if self.moving is None or not self.moving.same_camera(cam):
                self.moving = MovingFilter(cam)
            m = self.moving.mask(d, T_wc)
            static = m if static is None else (m | static)
        pts = frame_cloud(d, rgb, cam, self.clouds_cfg, static)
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

    def curvature(self, dx: float) -> float | None:
        """κ (1/m, + = right) that keeps the car on the reference (labels.pursuit_curvature_gain)."""
        if not self.lookahead_m:
            return None
        return pursuit_curvature_gain(self.lookahead_m, self.camera_ahead_m) * dx

    def steering(self, dx: float) -> float:
        """δ (rad): atan(W·κ) for the given wheelbase, else the dataset's atan(α·Δx); clipped."""
        if self.wheelbase_m is not None:
            kappa = self.curvature(dx)
            assert kappa is not None                 # __init__ requires lookahead_m with a wheelbase
            raw = math.atan(self.wheelbase_m * kappa)
        else:
            raw = math.atan(self.alpha * dx)
        return float(np.clip(raw, -self.max_steer_rad, self.max_steer_rad))

    def __call__(self, rgb: np.ndarray, depth: np.ndarray | None = None, T_wc: np.ndarray | None = None) -> float:
        pts, n_valid = self.cloud(rgb, depth, T_wc)
        # nothing seen (no edges within max_depth): keep straight
        dx = self.predict_dx(pts) if n_valid > 0 else 0.0
        self.last = {"dx": dx, "curvature": self.curvature(dx), "steer": self.steering(dx), "n_valid": int(n_valid)}
        return float(self.last[self.output])


def _load_steerer(ckpt: dict, depth: str = "selfsup", depth_model: Any = None, camera: Camera | None = None,
                  seed: int = 0, **_: Any) -> Steerer:
    return Steerer.from_checkpoint(ckpt, depth_model=depth_model, depth=depth, camera=camera, seed=seed)


register_policy(POINTNET_KIND, _load_steerer)
