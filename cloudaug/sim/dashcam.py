"""A dash-cam for the simulator: a wide distorting lens, the car's hood, auto-exposure and
white-balance drift, sensor noise, motion blur, a speed profile with a full stop, 30 fps,
written as an H.264 mp4 (PyAV / libx264) with its ground truth.

How a frame is made (docs/simulator.md, "Dash-cam"):

1. ray-cast a pinhole image (`Renderer`) whose focal length is that of the undistorted
   pinhole camera `gt/pinhole.json` and whose field of view covers every ray of the lens;
2. motion blur: the average of taps warped by the camera's own motion during the exposure
   (per-pixel flow from the z-depth, the speed and the yaw rate), so blur grows with speed
   and is zero at a stop;
3. one cv2.remap through the lens (`calibration.distort_maps`);
4. the hood and dashboard (static, a curved edge) drawn over the bottom rows;
5. exposure gain and white balance (per-channel gains that drift slowly and jump a few
   times, applied in linear light: a factor (g * wb_c)^(1/2.2) on the display values,
   clipped at 255), then read + shot noise, then uint8 and the H.264 encoder.

The ground-truth depth is the z-depth of the undistorted pinhole view (`gt/pinhole.json`,
what `generate` stores when it undistorts with the true lens): the central crop of the
render, 0 on the hood and where nothing is hit.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from cloudaug import CloudaugError
from cloudaug.geometry import Camera, se3_inverse
from cloudaug.io.calibration import Lens, distort_maps, undistorter, write_calibration
from cloudaug.sim.drive import PNG16_MAX_M, SteeringNoise, _make_out_dirs, _parse_route, _town, _write_kitti
from cloudaug.sim.render import Renderer
from cloudaug.sim.town import Town
from cloudaug.sim.vehicle import PurePursuit, Vehicle, VehicleParams, VehicleState, camera_pose

VIDEO_NAME = "drive.mp4"


@dataclass(frozen=True)
class DashcamConfig:
    """The dash-cam and the drive it records (`cloudaug sim record --camera dashcam`;
    `--dashcam-config FILE.yaml` overrides any field)."""

    width: int = 960                  # frame size (pixels); 960x540 renders 600 frames in a few CPU minutes
    height: int = 540
    fps: float = 30.0
    lens: Literal["opencv", "fisheye"] = "opencv"
    hfov_deg: float = 115.0           # angle between the rays through the left and right edge, centre row
    opencv_dist: tuple[float, ...] = (-0.30, 0.10, 0.0, 0.0)      # k1 k2 p1 p2 [k3 ...]
    fisheye_dist: tuple[float, ...] = (0.02, -0.005, 0.0, 0.0)    # Kannala-Brandt k1..k4
    principal_offset: tuple[float, float] = (2.0, -1.5)          # (cx, cy) - image centre, pixels
    max_render_ratio: float = 2.0     # render at most this x the frame's pixels; rays beyond stay black
    # mount (VehicleParams): same as the pinhole camera's unless set
    cam_height: float = 1.5
    cam_forward: float = 1.25
    cam_pitch: float = 0.0
    # hood (bonnet) and dashboard: fractions of the frame height covered at the centre column and
    # at the left/right borders (the edge is a parabola), dashboard strip at the very bottom
    hood_centre_frac: float = 0.17
    hood_side_frac: float = 0.09
    dash_frac: float = 0.035
    # speed profile (m/s, m/s^2, s): cruise, brake at stop_at_s to a full stop, hold stop_s, accelerate
    cruise_speed: float = 8.0
    stop_at_s: float = 6.0
    stop_s: float = 5.0
    decel: float = 2.0
    accel: float = 1.5
    # image formation
    exposure_s: float = 0.006         # shutter time (motion blur)
    max_blur_px: float = 24.0         # cap on the blur half-length
    ae_drift: float = 0.18            # amplitude of the slow exposure drift (log gain)
    ae_jumps: int = 3                 # exposure jumps (log gain +-0.2..0.4, AE recovers with ae_recover_s)
    ae_recover_s: float = 1.2
    wb_drift: float = 0.05            # per-channel white-balance drift (log gain)
    read_noise: float = 1.5           # DN
    shot_noise: float = 0.05          # variance per DN of signal
    crf: int = 23                     # libx264 constant rate factor
    preset: str = "veryfast"
    depth_format: Literal["png16", "npy"] = "png16"
    depth_every: int = 1              # write gt depth of every k-th frame

    def __post_init__(self):
        object.__setattr__(self, "opencv_dist", tuple(float(c) for c in self.opencv_dist))
        object.__setattr__(self, "fisheye_dist", tuple(float(c) for c in self.fisheye_dist))
        object.__setattr__(self, "principal_offset", tuple(float(c) for c in self.principal_offset))
        bad = []
        if self.width < 16 or self.height < 16 or self.width % 2 or self.height % 2:
            bad.append("width and height must be even and at least 16 (H.264 4:2:0)")
        if not 0 < self.fps <= 240:
            bad.append("fps must lie in (0, 240]")
        if self.lens not in ("opencv", "fisheye"):
            bad.append(f"lens must be opencv or fisheye, got {self.lens!r}")
        if not 20.0 <= self.hfov_deg < 175.0:
            bad.append("hfov_deg must lie in [20, 175)")
        if not 0 <= self.hood_side_frac <= self.hood_centre_frac < 0.6 or not 0 <= self.dash_frac < 0.3:
            bad.append("hood fractions: 0 <= hood_side_frac <= hood_centre_frac < 0.6, 0 <= dash_frac < 0.3")
        if self.cruise_speed < 0 or self.decel <= 0 or self.accel <= 0 or self.stop_s < 0:
            bad.append("cruise_speed, stop_s >= 0 and decel, accel > 0")
        if self.exposure_s < 0 or self.read_noise < 0 or self.shot_noise < 0 or self.depth_every < 1:
            bad.append("exposure_s, read_noise, shot_noise >= 0 and depth_every >= 1")
        if self.depth_format not in ("png16", "npy"):
            bad.append("depth_format must be png16 or npy")
        if not 1.0 <= self.max_render_ratio <= 16.0:
            bad.append("max_render_ratio must lie in [1, 16]")
        if bad:
            raise CloudaugError("dash-cam config: " + "; ".join(bad))

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    def true_lens(self) -> Lens:
        """The lens: fx = fy chosen so the centre row's edge rays are hfov_deg apart."""
        dist = self.opencv_dist if self.lens == "opencv" else self.fisheye_dist
        probe = Lens(self.width, self.height, 1.0, 1.0, 0.0, 0.0, self.lens, dist)
        th = math.radians(self.hfov_deg / 2)
        if self.lens == "opencv":
            xd = float(probe.distort_normalized(np.array([[math.tan(th), 0.0]]))[0, 0])
        else:
            xd = float(probe._theta_d(np.array([th]))[0])
        if not xd > 0:
            raise CloudaugError(f"dash-cam config: distortion {list(dist)} folds the rays at {self.hfov_deg} deg")
        f = (self.width / 2) / xd
        return Lens(self.width, self.height, f, f, (self.width - 1) / 2 + self.principal_offset[0],
                    (self.height - 1) / 2 + self.principal_offset[1], self.lens, dist)

    def vehicle(self) -> VehicleParams:
        return VehicleParams(speed=self.cruise_speed, dt=self.dt, cam_forward=self.cam_forward,
                             cam_height=self.cam_height, cam_pitch=self.cam_pitch)


def load_dashcam_config(path: str | Path | None = None, **overrides) -> DashcamConfig:
    """DashcamConfig from a YAML mapping of its fields (and keyword overrides)."""
    values: dict = {}
    if path is not None:
        import yaml
        p = Path(path)
        try:
            values = yaml.safe_load(p.read_text()) or {}
        except FileNotFoundError:
            raise CloudaugError(f"{p}: dash-cam config not found") from None
        except yaml.YAMLError:
            raise CloudaugError(f"{p}: not valid YAML") from None
        if not isinstance(values, dict):
            raise CloudaugError(f"{p}: expected a mapping of DashcamConfig fields")
    values.update(overrides)
    names = {f.name for f in dataclasses.fields(DashcamConfig)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise CloudaugError(f"{path or 'dash-cam config'}: unknown field(s) {', '.join(map(str, unknown))} "
                            f"(fields: {', '.join(sorted(names))})")
    try:
        return DashcamConfig(**values)
    except TypeError as e:
        raise CloudaugError(f"{path or 'dash-cam config'}: {e}") from None


# ---- speed profile -------------------------------------------------------------------

def speed_knots(cfg: DashcamConfig) -> tuple[np.ndarray, np.ndarray]:
    """(t, v) knots of the piecewise-linear speed profile: cruise, brake, stop, accelerate, cruise."""
    v = cfg.cruise_speed
    t1 = cfg.stop_at_s
    t2 = t1 + v / cfg.decel
    t3 = t2 + cfg.stop_s
    t4 = t3 + v / cfg.accel
    return np.array([0.0, t1, t2, t3, t4, 1e9]), np.array([v, v, 0.0, 0.0, v, v])


def speed_at(cfg: DashcamConfig, t) -> np.ndarray:
    kt, kv = speed_knots(cfg)
    return np.interp(t, kt, kv)


def distance_at(cfg: DashcamConfig, t) -> np.ndarray:
    """Path length driven by time t: the exact integral of the piecewise-linear speed."""
    kt, kv = speed_knots(cfg)
    t = np.atleast_1d(np.asarray(t, np.float64))
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (kv[1:] + kv[:-1]) * np.diff(kt))])
    k = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
    dt = t - kt[k]
    slope = (kv[k + 1] - kv[k]) / (kt[k + 1] - kt[k])
    return cum[k] + kv[k] * dt + 0.5 * slope * dt * dt


# ---- exposure ------------------------------------------------------------------------

def exposure_track(cfg: DashcamConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4): per frame the linear exposure gain and the white-balance gains (r, g, b).

    log gain = slow drift (two sines) + jumps that AE takes back with ae_recover_s; white
    balance: per-channel slow drifts (green fixed at 1) and a jump at the first exposure jump."""
    t = np.arange(n) / cfg.fps
    dur = max(n / cfg.fps, 1.0)
    ph = rng.uniform(0, 2 * np.pi, 5)
    lg = cfg.ae_drift * (0.7 * np.sin(2 * np.pi * t / 17.0 + ph[0]) + 0.3 * np.sin(2 * np.pi * t / 5.3 + ph[1]))
    jumps = np.sort(rng.uniform(0.1 * dur, 0.9 * dur, cfg.ae_jumps))
    for tj in jumps:
        a = rng.uniform(0.2, 0.4) * rng.choice([-1.0, 1.0])
        after = t >= tj
        lg[after] += a * np.exp(-(t[after] - tj) / max(cfg.ae_recover_s, 1e-6))
    wr = cfg.wb_drift * np.sin(2 * np.pi * t / 23.0 + ph[2])
    wb = cfg.wb_drift * np.sin(2 * np.pi * t / 19.0 + ph[3])
    if len(jumps):
        j = rng.uniform(-1.0, 1.0, 2) * cfg.wb_drift
        after = t >= jumps[0]
        wr[after] += j[0]
        wb[after] += j[1]
    return np.stack([np.exp(lg), np.exp(wr), np.ones(n), np.exp(wb)], axis=1)


# ---- hood ------------------------------------------------------------------------------

def hood_mask(cfg: DashcamConfig) -> np.ndarray:
    """bool (H, W): the hood and dashboard region of the dash-cam frame (a parabola's edge)."""
    H, W = cfg.height, cfg.width
    u = (np.arange(W) - (W - 1) / 2) / (W / 2)
    edge = H * (1.0 - cfg.hood_centre_frac) + H * (cfg.hood_centre_frac - cfg.hood_side_frac) * u * u
    return np.arange(H)[:, None] >= np.ceil(edge)[None, :]


def hood_image(cfg: DashcamConfig, mask: np.ndarray) -> np.ndarray:
    """float32 (H, W, 3) RGB of the hood and dashboard (static): dark paint lit from the sky
    toward its edge, a soft highlight, a static mottle, a near-black dashboard strip."""
    H, W = mask.shape
    rows = np.arange(H, dtype=np.float32)[:, None]
    top = np.argmax(mask, axis=0).astype(np.float32)[None, :]        # first hood row per column
    depth_in = np.clip((rows - top) / max(H * cfg.hood_centre_frac, 1.0), 0, 1)
    base = np.array([38, 44, 58], np.float32)
    sky = np.array([120, 130, 150], np.float32)
    w = (np.exp(-depth_in * 4.0) * 0.55)[..., None]
    u = (np.arange(W, dtype=np.float32) - (W - 1) / 2) / (W / 2)
    hl = (0.25 * np.exp(-((depth_in - 0.35) / 0.12) ** 2) * np.exp(-(u / 0.5) ** 2)[None, :])[..., None]
    img = base * (1 - w) + sky * w + 90.0 * hl
    mottle = cv2.GaussianBlur(np.random.default_rng(12345).normal(0, 4, (H, W)).astype(np.float32), (0, 0), 6)
    img += mottle[..., None]
    dash = rows >= H * (1 - cfg.dash_frac)
    img = np.where(dash[..., None] & mask[..., None], np.float32(14) + 0.5 * mottle[..., None], img)
    img[~mask] = 0
    return np.clip(img, 0, 255).astype(np.float32)


# ---- cameras -----------------------------------------------------------------------------

@dataclass
class DashcamCameras:
    lens: Lens                 # the true lens of the frames
    pinhole: Camera            # the undistorted pinhole camera (gt/pinhole.json, the gt depth's)
    render: Camera             # what the renderer casts: pinhole's focal, wider
    crop: tuple[int, int]      # (x, y) offset of `pinhole` inside `render`
    map_x: np.ndarray          # remap render -> distorted frame
    map_y: np.ndarray
    covered: np.ndarray        # bool (H, W): frame pixels whose ray lies inside the render


def dashcam_cameras(cfg: DashcamConfig) -> DashcamCameras:
    lens = cfg.true_lens()
    pin, _ = undistorter(lens)                                 # balance 0: what generate stores
    mx, my = distort_maps(lens, pin)
    ok = (mx > -1e5) & (my > -1e5) & np.isfinite(mx) & np.isfinite(my)
    lo_x = max(0.0, -float(mx[ok].min())) + 3
    hi_x = max(0.0, float(mx[ok].max()) - (pin.width - 1)) + 3
    lo_y = max(0.0, -float(my[ok].min())) + 3
    hi_y = max(0.0, float(my[ok].max()) - (pin.height - 1)) + 3
    px, py = max(lo_x, hi_x), max(lo_y, hi_y)                  # symmetric margins: the pinhole crop is centred
    area = (pin.width + 2 * px) * (pin.height + 2 * py)
    limit = cfg.max_render_ratio * cfg.width * cfg.height
    if area > limit:                                           # shrink both margins by one factor
        a, b, c = 4 * px * py, 2 * (px * pin.height + py * pin.width), pin.width * pin.height - limit
        s = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a) if a > 0 else -c / b
        px, py = px * s, py * s
    mxi, myi = int(math.ceil(px)), int(math.ceil(py))
    K = pin.K.copy()
    K[0, 2] += mxi
    K[1, 2] += myi
    render = Camera(K, pin.width + 2 * mxi, pin.height + 2 * myi)
    map_x = np.where(ok, mx + mxi, -1e6).astype(np.float32)
    map_y = np.where(ok, my + myi, -1e6).astype(np.float32)
    covered = ok & (map_x >= 0) & (map_x <= render.width - 1) & (map_y >= 0) & (map_y <= render.height - 1)
    return DashcamCameras(lens, pin, render, (mxi, myi), map_x, map_y, covered)


# ---- motion blur ---------------------------------------------------------------------------

class MotionBlur:
    """Blur by the camera's own motion during the exposure: the pixel flow of a camera that
    moves by T_rel (its pose at +exposure/2 in its pose at the frame time) from the z-depth
    (sky: rotation only), then the average of taps sampled along -flow .. +flow."""

    def __init__(self, cam: Camera, max_px: float, max_taps: int = 7):
        self.max_taps = int(max_taps)
        u, v = np.meshgrid(np.arange(cam.width, dtype=np.float32), np.arange(cam.height, dtype=np.float32))
        self.u, self.v = u, v
        self.x = (u - np.float32(cam.cx)) / np.float32(cam.fx)
        self.y = (v - np.float32(cam.cy)) / np.float32(cam.fy)
        self.fx, self.fy, self.max_px = np.float32(cam.fx), np.float32(cam.fy), float(max_px)

    def flow(self, depth: np.ndarray, T_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zi = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-3), 0.0).astype(np.float32)
        Rt = T_rel[:3, :3].T.astype(np.float32)
        t = T_rel[:3, 3].astype(np.float32)
        a = (self.x - t[0] * zi, self.y - t[1] * zi, 1.0 - t[2] * zi)
        p = [Rt[k, 0] * a[0] + Rt[k, 1] * a[1] + Rt[k, 2] * a[2] for k in range(3)]
        zz = np.maximum(p[2], np.float32(1e-3))
        du = np.clip(self.fx * (p[0] / zz - self.x), -self.max_px, self.max_px)
        dv = np.clip(self.fy * (p[1] / zz - self.y), -self.max_px, self.max_px)
        return du, dv

    def __call__(self, img: np.ndarray, depth: np.ndarray, T_rel: np.ndarray | None) -> np.ndarray:
        out = img.astype(np.float32)
        if T_rel is None:
            return out
        du, dv = self.flow(depth, T_rel)
        m = float(np.percentile(np.hypot(du, dv)[::7, ::7], 95))
        taps = int(np.clip(math.ceil(m) + 1, 1, self.max_taps))    # taps about 2 px apart over 2 m
        if taps < 2:
            return out
        acc = np.zeros_like(out)
        for s in np.linspace(-1.0, 1.0, taps, dtype=np.float32):
            acc += cv2.remap(out, self.u - s * du, self.v - s * dv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return acc / taps


def _advance(state: VehicleState, p: VehicleParams, ds: float, steer: float) -> VehicleState:
    """The state after driving ds metres (may be negative) at steering `steer` (exact arc)."""
    st = state.copy()
    if ds == 0.0:
        return st
    kappa = -math.tan(float(np.clip(steer, -p.max_steer, p.max_steer))) / p.wheelbase
    if abs(kappa) < 1e-9:
        st.x += ds * math.cos(st.yaw)
        st.y += ds * math.sin(st.yaw)
    else:
        y1 = st.yaw + kappa * ds
        st.x += (math.sin(y1) - math.sin(st.yaw)) / kappa
        st.y -= (math.cos(y1) - math.cos(st.yaw)) / kappa
        st.yaw = y1
    return st


# ---- the encoder ---------------------------------------------------------------------------

class H264Writer:
    """H.264 (libx264, yuv420p) mp4 through PyAV, constant frame rate, frame i at i / fps."""

    def __init__(self, path: Path, width: int, height: int, fps: float, crf: int = 23, preset: str = "veryfast"):
        try:
            import av
        except ImportError:
            raise CloudaugError("writing the dash-cam video needs PyAV (pip install av)") from None
        self.path = Path(path)
        self.container = av.open(str(path), mode="w")
        rate = Fraction(fps).limit_denominator(1001)
        self.stream = self.container.add_stream("libx264", rate=rate)
        self.stream.width, self.stream.height = int(width), int(height)
        self.stream.pix_fmt = "yuv420p"
        self.stream.options = {"crf": str(int(crf)), "preset": preset}
        self.time_base = 1 / rate
        self.n = 0
        self._av = av

    def write(self, rgb: np.ndarray) -> None:
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.n
        frame.time_base = self.time_base
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.n += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def video_codec(path: str | Path) -> dict:
    """{"codec", "width", "height", "fps", "frames", "pix_fmt"} of a video file, read back with PyAV."""
    import av
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        n = s.frames or sum(1 for _ in c.demux(s) if _.size)
        return {"codec": s.codec_context.name, "width": s.codec_context.width, "height": s.codec_context.height,
                "fps": float(s.average_rate) if s.average_rate else None, "frames": int(n),
                "pix_fmt": s.codec_context.pix_fmt}


# ---- image formation, for recordings and the closed loop ----------------------------------

def _scaled_motion(T: np.ndarray, f: float) -> np.ndarray:
    """The rigid motion T scaled by f (rotation vector and translation times f; small motions)."""
    rv, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    R, _ = cv2.Rodrigues(rv * f)
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3] * f
    return out


class DashcamView:
    """The dash-cam's image formation (module docstring) for one town.

    frame(T_wc, T_rel) -> (frame uint8 (H, W, 3) RGB as the video holds it, before the
    encoder; z-depth float32 of the pinhole view `cameras.pinhole`, 0 on the hood), with the
    camera moving by T_rel during half the shutter (None: still). render(T_wc) is the
    hook of `cloudaug.sim.evaluate(view=...)`: the motion comes from the previous call's
    pose (one step of dt = 1 / fps). reset(episode, frames) starts a new exposure track and
    noise stream (seeded by seed, episode)."""

    def __init__(self, town: Town, cfg: DashcamConfig | None = None, seed: int = 0, threads: int = 0,
                 cameras: DashcamCameras | None = None):
        self.cfg = cfg or DashcamConfig()
        self.cameras = cameras or dashcam_cameras(self.cfg)
        self.renderer = Renderer(town, self.cameras.render, threads=threads)
        self.blur = MotionBlur(self.cameras.render, self.cfg.max_blur_px)
        self.mask = hood_mask(self.cfg)
        self.hood = hood_image(self.cfg, self.mask)
        _, und = undistorter(self.cameras.lens)
        self.mask_pinhole = und.mask(self.mask)
        self.seed = int(seed)
        self.reset(0)

    def reset(self, episode: int = 0, frames: int = 9000) -> None:
        self.episode, self.i = int(episode), 0
        self._last: tuple | None = None
        self._prev_T: np.ndarray | None = None
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 23, self.episode]))
        self.exposure = exposure_track(self.cfg, int(frames), rng)

    def frame(self, T_wc: np.ndarray, T_rel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        cfg, cams = self.cfg, self.cameras
        if self._last is not None and T_rel is None and np.array_equal(self._last[0], T_wc):
            img, depth = self._last[1], self._last[2]              # standing still: the same render
        else:
            rgb, depth = self.renderer.render(T_wc)
            img = self.blur(rgb, depth, T_rel)
            self._last = (np.array(T_wc), img, depth)
        frame: np.ndarray = cv2.remap(img, cams.map_x, cams.map_y, cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        frame[self.mask] = self.hood[self.mask]
        e = self.exposure[min(self.i, len(self.exposure) - 1)]
        frame *= ((e[0] * e[1:]) ** (1.0 / 2.2)).astype(np.float32)
        np.clip(frame, 0, 255, out=frame)
        nrng = np.random.default_rng(np.random.SeedSequence([self.seed, 29, self.episode, self.i]))
        sigma = np.sqrt(np.float32(cfg.read_noise ** 2) + np.float32(cfg.shot_noise) * frame)
        frame += sigma * nrng.standard_normal(frame.shape, dtype=np.float32)
        self.i += 1
        x0, y0 = cams.crop
        d = depth[y0:y0 + cfg.height, x0:x0 + cfg.width].copy()
        d[self.mask_pinhole] = 0.0
        return np.clip(frame + 0.5, 0, 255).astype(np.uint8), d

    def render(self, T_wc: np.ndarray, boxes=None) -> tuple[np.ndarray, np.ndarray]:
        if boxes is not None:
            raise CloudaugError("the dash-cam does not draw traffic")
        T_wc = np.asarray(T_wc, np.float64)
        T_rel = None
        if self._prev_T is not None and not np.array_equal(self._prev_T, T_wc):
            step = se3_inverse(self._prev_T) @ T_wc              # the last step's motion, continued
            T_rel = _scaled_motion(step, 0.5 * self.cfg.exposure_s * self.cfg.fps)
        self._prev_T = T_wc
        return self.frame(T_wc, T_rel)


class DashcamPolicy:
    """A frame policy (cloudaug.model.Steerer or any policy(rgb, depth, T_wc)) driving from
    dash-cam frames the way `generate` saw them: each frame is undistorted with `lens` (the
    dataset's lens: its calibration file or its self-calibration, at any size of the frame's
    aspect), the depth handed in (z-depth of `depth_camera`, the simulator's pinhole view)
    is moved into that lens's pinhole (a homography: same centre, no rotation), the hood
    (`hood`, a mask of the distorted frame) and the pixels from outside the frame get no
    depth, and both are resized to the inner policy's camera before it is called. An inner
    policy with a `static` mask (the Steerer) gets those pixels there too, so they give no
    cloud point even where it predicts depth itself (self-supervised)."""

    def __init__(self, inner, lens: Lens, depth_camera: Camera | None = None, hood: np.ndarray | None = None,
                 balance: float = 0.0):
        self.inner, self.lens, self.depth_camera, self.hood = inner, lens, depth_camera, hood
        self.balance = float(balance)
        self.name = f"dashcam+{getattr(inner, 'name', type(inner).__name__)}"
        self._key: tuple | None = None

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()

    def _prepare(self, W: int, H: int) -> None:
        lens = self.lens if (self.lens.width, self.lens.height) == (W, H) else self.lens.scaled(W, H)
        self.cam, self.und = undistorter(lens, balance=self.balance)
        blank = ~self.und.valid
        if self.hood is not None:
            hood = self.hood if self.hood.shape == (H, W) else cv2.resize(
                self.hood.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
            blank |= self.und.mask(hood)
        self.blank = blank
        if hasattr(self.inner, "camera") and self.inner.camera is None:
            # a model of merged drives (cameras per drive, none in its checkpoint): the frames
            # it gets are in the lens's pinhole
            self.inner.camera = self.cam
        inner_cam = getattr(self.inner, "camera", None)
        self.out_size = (inner_cam.width, inner_cam.height) if inner_cam is not None else (W, H)
        if hasattr(self.inner, "static"):   # a Steerer: no cloud point there, whatever depth it uses
            self.inner.static = cv2.resize(blank.astype(np.uint8), self.out_size, interpolation=cv2.INTER_NEAREST) > 0
        self._key = (W, H)

    def __call__(self, rgb: np.ndarray, depth: np.ndarray | None = None, T_wc: np.ndarray | None = None) -> float:
        H, W = rgb.shape[:2]
        if self._key != (W, H):
            self._prepare(W, H)
        img = self.und(np.ascontiguousarray(rgb))
        d = None
        if depth is not None:
            dc = self.depth_camera or self.cam
            if (dc.width, dc.height) != depth.shape[::-1]:
                dc = dc.scaled(depth.shape[1], depth.shape[0])
            M = dc.K @ np.linalg.inv(self.cam.K)                  # our pinhole pixel -> depth pixel
            d = cv2.warpPerspective(np.asarray(depth, np.float32), M, (self.cam.width, self.cam.height),
                                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
            d[self.blank] = 0.0
        if self.out_size != (self.cam.width, self.cam.height):
            img = cv2.resize(img, self.out_size, interpolation=cv2.INTER_AREA)
            if d is not None:
                d = cv2.resize(d, self.out_size, interpolation=cv2.INTER_NEAREST)
        return float(self.inner(img, d, T_wc))


def _frames_quality(path: str | Path) -> dict:
    """quality.frames of a dataset (lens, self-calibration, static mask); {} without it."""
    from cloudaug.data import open_dataset
    with open_dataset(path) as r:
        q = r.attrs.get("quality") or {}
    return q.get("frames") or {}


def dataset_static_mask(path: str | Path) -> np.ndarray | None:
    """The static region (hood) a dataset's clouds left out, in its frames before
    undistortion (quality.frames.static_mask.mask, `io.hood.encode_mask`); None without one."""
    from cloudaug.io.hood import decode_mask
    d = (_frames_quality(path).get("static_mask") or {}).get("mask")
    return decode_mask(d) if d else None


def dataset_lens(path: str | Path) -> Lens | None:
    """The lens a dataset's frames were undistorted with: quality.frames.lens (a calibration
    file) or quality.frames.self_calibration.lens (estimated); None when it has neither."""
    f = _frames_quality(path)
    d = f.get("lens") or (f.get("self_calibration") or {}).get("lens")
    if not d:
        return None
    dist = d.get("coeffs", d.get("distortion", {}).get("coeffs", d.get("dist", [])))
    model = d.get("model") or d.get("distortion", {}).get("model", "pinhole")
    return Lens(int(d["width"]), int(d["height"]), d["fx"], d["fy"], d["cx"], d["cy"], model, tuple(dist),
                source=f"{path} (quality.frames)")


# ---- recording -----------------------------------------------------------------------------

def _prepare(out_dir: str | Path, overwrite: bool) -> Path:
    out = _make_out_dirs(out_dir, "gt/depth")
    depth = [f for f in (out / "gt" / "depth").iterdir() if f.suffix.lower() in (".png", ".npy")]
    if not overwrite and ((out / VIDEO_NAME).exists() or depth):
        what = out / VIDEO_NAME if (out / VIDEO_NAME).exists() else out / "gt" / "depth"
        raise CloudaugError(f"{what} exists (another recording); choose another --out or pass --overwrite")
    for f in depth:
        f.unlink()
    return out


def record_dashcam(out_dir: str | Path, town: str | Town = "town01", frames: int = 600, seed: int = 0,
                   noise: float = 0.0, route: str | None = None, start: float | None = None,
                   config: DashcamConfig | None = None, overwrite: bool = False, threads: int = 0,
                   progress: bool = False) -> Path:
    """The expert drives `route` at the dash-cam's speed profile (a full stop included) for
    `frames` frames at cfg.fps and the drive is written as

        drive.mp4                     H.264, cfg.fps, the distorted frames with hood, exposure, noise, blur
        gt/calibration.json           the true lens (intrinsics.json format with "distortion")
        gt/pinhole.json               the undistorted pinhole camera of gt/depth (balance 0 crop)
        gt/poses.txt                  KITTI rows of T_wc of the camera, one per frame
        gt/depth/000000.png           z-depth in gt/pinhole.json's view (uint16 mm, or .npy metres); 0 = hood / none
        gt/hood_mask.png              255 = hood / dashboard, in the video's frames
        gt/hood_mask_pinhole.png      the same in gt/pinhole.json's view
        gt/speed.txt, gt/stopped.txt  speed (m/s) at each frame, 1 where the car stands still
        gt/exposure.txt               gain, white balance r g b per frame (linear light)
        gt/timestamps.txt             i / fps
        gt/steer.txt, gt/executed_steer.txt, gt/sim.json

    No calibration lies beside drive.mp4: `generate DIR/drive.mp4` runs without intrinsics
    unless told `--set frames.calibration=gt/calibration.json`.
    """
    cfg = config or DashcamConfig()
    if frames is None or int(frames) < 1:
        raise CloudaugError(f"--frames must be at least 1, got {frames}")
    if not 0.0 <= float(noise) <= 1.0:
        raise CloudaugError(f"--noise must lie in [0, 1] (fraction of the steering limit), got {noise}")
    frames = int(frames)
    t = _town(town)
    rname, s0 = _parse_route(t, route, start)
    p = cfg.vehicle()
    out = _prepare(out_dir, overwrite)
    cams = dashcam_cameras(cfg)
    r = t.route(rname)
    veh = Vehicle.on_route(r, s0, p)
    expert = PurePursuit(r, p)
    inj = SteeringNoise(float(noise), p.max_steer, p.dt, np.random.default_rng(np.random.SeedSequence([seed, 17])),
                        rate=0.06 * p.dt / 0.1)
    view = DashcamView(t, cfg, seed=seed, threads=threads, cameras=cams)
    view.reset(0, frames)
    ts = np.arange(frames) * p.dt
    speed = speed_at(cfg, ts)
    dist = distance_at(cfg, np.arange(frames + 1) * p.dt)
    stopped = (speed == 0.0)
    writer = H264Writer(out / VIDEO_NAME, cfg.width, cfg.height, cfg.fps, cfg.crf, cfg.preset)
    poses, steer, executed = [], [], []
    t0 = time.time()
    it = range(frames)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="sim record (dash-cam)", unit="frame")
    try:
        for i in it:
            T = camera_pose(veh.state, p)
            cmd = expert(veh.state)
            ex = float(np.clip(cmd + inj(), -p.max_steer, p.max_steer))
            half = 0.5 * cfg.exposure_s * float(speed[i])
            T_rel = se3_inverse(T) @ camera_pose(_advance(veh.state, p, half, ex), p) if half > 0 else None
            frame, depth = view.frame(T, T_rel)
            writer.write(frame)
            if i % cfg.depth_every == 0:
                name = f"{i:06d}"
                if cfg.depth_format == "npy":
                    np.save(out / "gt" / "depth" / f"{name}.npy", depth)
                else:
                    mm = np.where(depth <= PNG16_MAX_M, np.round(depth * 1000.0), 0).astype(np.uint16)
                    if not cv2.imwrite(str(out / "gt" / "depth" / f"{name}.png"), mm):
                        raise CloudaugError(f"could not write the depth of frame {i} under {out}")
            poses.append(T)
            steer.append(cmd + 0.0)
            executed.append(ex)
            ds = float(dist[i + 1] - dist[i])
            if ds > 0:                           # standing still: the pose stays bit for bit
                veh.p = dataclasses.replace(p, speed=ds / p.dt)
                veh.step(ex)
    finally:
        writer.close()
    expo, mask, mask_pin = view.exposure, view.mask, view.mask_pinhole
    g = out / "gt"
    _write_kitti(g / "poses.txt", np.stack(poses))
    np.savetxt(g / "steer.txt", np.array(steer), fmt="%.9f")
    np.savetxt(g / "executed_steer.txt", np.array(executed), fmt="%.9f")
    np.savetxt(g / "timestamps.txt", ts, fmt="%.6f")
    np.savetxt(g / "speed.txt", speed, fmt="%.6f")
    np.savetxt(g / "stopped.txt", stopped.astype(int), fmt="%d")
    np.savetxt(g / "exposure.txt", expo, fmt="%.6f", header="gain wb_r wb_g wb_b (linear light)")
    write_calibration(g / "calibration.json", cams.lens)
    (g / "pinhole.json").write_text(json.dumps(cams.pinhole.to_dict(), indent=2) + "\n")
    cv2.imwrite(str(g / "hood_mask.png"), mask.astype(np.uint8) * 255)
    cv2.imwrite(str(g / "hood_mask_pinhole.png"), mask_pin.astype(np.uint8) * 255)
    st_idx = np.flatnonzero(stopped)
    meta = {"camera": "dashcam", "town": t.name, "town_seed": t.seed, "lane_width": t.lane_width, "route": rname,
            "start_s": s0, "frames": frames, "seed": seed, "noise": noise, "dt": p.dt, "fps": cfg.fps,
            "video": VIDEO_NAME, "dashcam": dataclasses.asdict(cfg), "lens": cams.lens.to_dict(),
            "pinhole": cams.pinhole.to_dict(), "render": cams.render.to_dict(),
            "render_covers_frame": bool(cams.covered.all()),
            "stop_frames": [int(st_idx[0]), int(st_idx[-1])] if len(st_idx) else None,
            "path_length_m": float(dist[frames - 1]),
            "depth": "z-depth of gt/pinhole.json's view; 0 = hood or no hit",
            "vehicle": {k: getattr(p, k) for k in p.__dataclass_fields__},
            "world_frame": "z up, ground plane z = 0, metres",
            "steer_convention": "rad, positive turns right", "seconds": round(time.time() - t0, 2)}
    (g / "sim.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out
