"""Self-supervised monocular depth trainer (monodepth2 recipe) with known metric poses.

Each step takes a batch of target frames, predicts their depth at several scales, warps
the neighbouring (source) frames into the target through that depth and the known
relative pose T_st = T_ws^-1 T_wt, and minimises

    per-pixel min over sources of [0.85 (1-SSIM)/2 + 0.15 L1]      (auto-masked)
  + 1e-3 / 2^s * edge-aware smoothness of mean-normalised disparity

averaged over the scales s (the disparity of scale s, at 1/2^s of the training
resolution, is compared with images of that size: the multi-scale form of monodepth,
3x cheaper on a CPU than monodepth2's upsampling of every scale to full size). Because the
poses are metric, the depth is in metres without any scale recovery. Optionally sparse
SfM points add an L1 log-depth term.

Training is resumable: a checkpoint in the work folder carries the step, the model and
the optimiser and a fingerprint of the inputs; everything random is derived from
(seed, step), so a resumed run follows the same path as an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from cloudaug import CloudaugError
from cloudaug.geometry import Camera, se3_inverse
from cloudaug.depth.losses import edge_aware_smoothness, identity_error, min_reprojection_loss, pixel_grid
from cloudaug.depth.net import DepthNet
from cloudaug.model.schedule import cosine_lr


@dataclass(frozen=True)
class Profile:
    """Everything that shapes training; the profile name picks one of PROFILES."""
    name: str
    width: int = 320            # training resolution (multiples of 32)
    height: int = 96
    net_width: int = 16         # channel multiplier of the network
    blocks: int = 1             # residual blocks per encoder stage
    num_scales: int = 4
    batch: int = 4
    steps: int = 3000
    lr: float = 5e-4
    lr_final: float = 0.05      # final lr as a fraction of lr (cosine decay)
    warmup: int = 100
    smooth_weight: float = 1e-3
    ssim_alpha: float = 0.85
    min_depth: float = 0.5
    max_depth: float = 100.0
    init_depth: float = 10.0
    min_baseline: float = 0.3   # m: a source frame is chosen at least this far from the target ...
    max_offset: int = 3         # ... but at most this many frames away
    flip: bool = True           # horizontal-flip augmentation of the network input
    color_jitter: float = 0.2
    sfm_weight: float = 0.0     # weight of the sparse-SfM log-depth term (0 = off)
    bf16: bool = False          # bfloat16 autocast for the network (CPU AMX)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PROFILES: dict[str, Profile] = {
    # seconds to a couple of minutes: tests and demos
    "fast": Profile("fast", width=192, height=64, net_width=8, num_scales=3, batch=4, steps=150,
                    lr=1e-3, warmup=10),
    # <= 20 min on 2 CPU cores for a 300-frame 640x192 drive
    "default": Profile("default", width=320, height=96, net_width=16, num_scales=4, batch=4, steps=1000),
    # longer: higher resolution, wider network
    "quality": Profile("quality", width=416, height=128, net_width=24, blocks=2, num_scales=4, batch=6,
                       steps=8000, lr=3e-4),
}


def get_profile(name: str, **overrides) -> Profile:
    if name not in PROFILES:
        raise CloudaugError(f"depth.profile: unknown profile {name!r} (choose from {', '.join(PROFILES)})")
    p = PROFILES[name]
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(p, **overrides) if overrides else p


# ----------------------------------------------------------------------------- model

class DepthModel:
    """A trained depth network plus what it needs to run: `predict(rgb) -> depth (m)`."""

    def __init__(self, net: DepthNet, meta: dict):
        self.net = net.eval()
        self.meta = dict(meta)
        self.train_size = (int(meta["width"]), int(meta["height"]))

    @staticmethod
    def build(profile: Profile) -> DepthNet:
        return DepthNet(width=profile.net_width, num_scales=profile.num_scales, blocks=profile.blocks,
                        min_depth=profile.min_depth, max_depth=profile.max_depth, init_depth=profile.init_depth)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save({"format": "cloudaug.depth", "state_dict": self.net.state_dict(), "meta": self.meta}, tmp)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "DepthModel":
        path = Path(path)
        if not path.is_file():
            raise CloudaugError(f"{path}: depth model not found")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
            raise CloudaugError(f"{path}: not a cloudaug depth model ({type(e).__name__}: {e})") from None
        if not isinstance(blob, dict) or blob.get("format") != "cloudaug.depth":
            raise CloudaugError(f"{path}: not a cloudaug depth model")
        meta = blob["meta"]
        prof = Profile(**meta["profile"])
        net = cls.build(prof)
        net.load_state_dict(blob["state_dict"])
        return cls(net, meta)

    def _to_tensor(self, images: np.ndarray) -> torch.Tensor:
        w, h = self.train_size
        x = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images])
        return torch.from_numpy(x).permute(0, 3, 1, 2).float().div_(255.0)

    @torch.inference_mode()
    def predict_batch(self, images: np.ndarray, batch: int = 8, out_size: tuple[int, int] | None = None) -> np.ndarray:
        """(F,H,W,3) uint8 RGB -> (F,H,W) float32 metres (at out_size=(W,H) if given)."""
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise CloudaugError(f"depth predict: expected (F,H,W,3) RGB images, got shape {images.shape}")
        H, W = images.shape[1:3]
        if out_size is not None:
            W, H = out_size
        out = np.empty((len(images), H, W), dtype=np.float32)
        for i in range(0, len(images), batch):
            x = self._to_tensor(images[i:i + batch])
            s = self.net(x)[0]
            min_disp, max_disp = 1.0 / self.net.max_depth, 1.0 / self.net.min_depth
            disp = min_disp + (max_disp - min_disp) * s
            disp = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
            out[i:i + batch] = (1.0 / disp[:, 0]).numpy()
        return out

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """(H,W,3) uint8 RGB -> (H,W) float32 z-depth in metres (network resolution upsampled)."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise CloudaugError(f"depth predict: expected an (H,W,3) RGB image, got shape {rgb.shape}")
        return self.predict_batch(rgb[None])[0]


# ----------------------------------------------------------------------------- data

def resize_images(images: np.ndarray, width: int, height: int) -> torch.Tensor:
    x = np.stack([cv2.resize(im, (width, height), interpolation=cv2.INTER_AREA) for im in images])
    return torch.from_numpy(x).permute(0, 3, 1, 2).contiguous()   # uint8 (F,3,h,w)


def choose_sources(T_wc: np.ndarray, usable: np.ndarray, min_baseline: float, max_offset: int) -> np.ndarray:
    """(F, 2) source frame per target (backward, forward); -1 where none.

    In each direction the nearest usable frame at least `min_baseline` metres away, else the
    farthest usable one within `max_offset` frames that moved at all (> 1 cm).
    """
    Fn = len(T_wc)
    pos = T_wc[:, :3, 3]
    out = -np.ones((Fn, 2), dtype=np.int64)
    for t in range(Fn):
        if not usable[t]:
            continue
        for slot, d in enumerate((-1, 1)):
            best = -1
            for k in range(1, max_offset + 1):
                j = t + d * k
                if j < 0 or j >= Fn or not usable[j]:
                    continue
                b = float(np.linalg.norm(pos[j] - pos[t]))
                if b >= min_baseline:
                    best = j
                    break
                if b > 0.01:
                    best = j
            out[t, slot] = best
    return out


def fingerprint(images: np.ndarray, T_wc: np.ndarray, K: np.ndarray, profile: Profile, seed: int,
                usable: np.ndarray, extra: dict | None = None) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(images[:, ::4, ::4]).tobytes())
    h.update(np.nan_to_num(np.asarray(T_wc, dtype=np.float64)).tobytes())
    h.update(np.asarray(K, dtype=np.float64).tobytes())
    h.update(np.asarray(usable, dtype=bool).tobytes())
    h.update(repr(sorted(profile.to_dict().items())).encode())
    h.update(str(int(seed)).encode())
    if extra:                        # options added later, only when set (old fingerprints stay)
        h.update(repr(sorted(extra.items())).encode())
    return h.hexdigest()


def _jitter(x: torch.Tensor, rng: np.random.Generator, amount: float) -> torch.Tensor:
    """Brightness, contrast and saturation jitter per sample (network input only)."""
    if amount <= 0:
        return x
    B = x.shape[0]
    b = torch.from_numpy(rng.uniform(1 - amount, 1 + amount, (B, 1, 1, 1))).float()
    c = torch.from_numpy(rng.uniform(1 - amount, 1 + amount, (B, 1, 1, 1))).float()
    s = torch.from_numpy(rng.uniform(1 - amount, 1 + amount, (B, 1, 1, 1))).float()
    x = x * b
    m = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - m) * c + m
    g = x.mean(dim=1, keepdim=True)
    x = (x - g) * s + g
    return x.clamp(0, 1)


@dataclass
class TrainResult:
    model: DepthModel
    model_path: Path
    info: dict = field(default_factory=dict)


def _loss_pixels(static_mask: np.ndarray | None, dynamic_mask: np.ndarray | None, w: int, h: int) -> torch.Tensor:
    """(F or 1, 1, h, w) bool: the pixels of each frame (or of all, with only a static mask)
    that may enter the photometric loss at training size w x h."""
    keep = np.ones((1, h, w), bool)
    if static_mask is not None:
        keep &= (cv2.resize(np.asarray(static_mask, np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) == 0)[None]
    if dynamic_mask is not None:      # area-resized: a pixel any part of which is dynamic is dynamic
        keep = keep & np.stack([cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) == 0
                                for m in dynamic_mask])
    return torch.from_numpy(keep)[:, None]


def contact_rows(dynamic: np.ndarray) -> np.ndarray:
    """(F,h,w) int16: for each dynamic pixel, the row of the first static pixel below its run
    of dynamic pixels in its column (where the object meets the ground); -1 for static pixels
    and for runs that reach the image's bottom."""
    dynamic = np.asarray(dynamic, bool)
    out = np.full(dynamic.shape, -1, np.int16)
    below = np.full((dynamic.shape[0], dynamic.shape[2]), -1, np.int16)   # the contact of a dynamic pixel in this row
    for r in range(dynamic.shape[1] - 1, -1, -1):
        out[:, r] = np.where(dynamic[:, r], below, -1)
        below = np.where(dynamic[:, r], below, r)
    return out


def contact_loss(depth: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Mean |log depth - log depth at the contact row| (no gradient through the contact) over
    the pixels with a contact; depth (B,1,h,w), rows (B,h,w) from `contact_rows`."""
    log_d = depth[:, 0].log()
    has = rows >= 0
    ground = torch.gather(log_d, 1, rows.long().clamp(min=0)).detach()
    return torch.where(has, (log_d - ground).abs(), torch.zeros_like(log_d)).sum() / has.sum().clamp(min=1)


def _rows(keep: torch.Tensor, frames: np.ndarray, batch: int) -> torch.Tensor:
    """The loss pixels of these frames, (batch, 1, h, w)."""
    return keep[torch.from_numpy(np.asarray(frames))] if keep.shape[0] > 1 else keep.expand(batch, *keep.shape[1:])


def train_depth(images: np.ndarray, T_wc: np.ndarray, camera: Camera, profile: Profile, work_dir: str | Path,
                seed: int = 0, exclude: np.ndarray | None = None, points_world: np.ndarray | None = None,
                progress: bool = True, time_budget_s: float | None = None, ckpt_every_s: float = 60.0,
                prefix: str = "depth", exposure_compensation: bool = False,
                static_mask: np.ndarray | None = None, automask: bool = True,
                dynamic_mask: np.ndarray | None = None, contact_weight: float = 0.0) -> TrainResult:
    """Train (or resume, or reuse) a depth network on one posed sequence.

    images (F,H,W,3) uint8 RGB, T_wc (F,4,4) metric camera-to-world (rows with non-finite
    values = frames without a pose, never used in training), camera: intrinsics of `images`.
    `exclude` (F,) bool keeps frames out of training entirely (held-out evaluation).
    `exposure_compensation`: per-pair affine brightness matching in the photometric loss
    (`losses.match_brightness`), for auto-exposure drift. `static_mask` (H,W) bool: pixels
    that never move with the scene (a car's hood) never reach the photometric loss.
    `automask=False` switches monodepth2's auto-masking off (an ablation: then pixels whose
    unwarped error beats the warped one, e.g. a car moving with the camera, reach the loss).
    `dynamic_mask` (F,H,W) bool: per frame, pixels that may have moved (other vehicles); they
    are neither a target of the photometric loss nor sampled as a source, so a moving car's
    depth comes from the network's prior (learnt on the static world) and smoothness, not
    from a static-scene reading of its motion. `contact_weight` > 0 adds a ground-contact
    term on them (`contact_rows`): a car stands on the road, and a vertical surface has one
    depth down its image column, so each dynamic pixel is pulled (L1 on log depth) towards the
    depth of the static pixel just below its run of dynamic pixels.
    Files in work_dir: `{prefix}_ckpt.pt` (resumable state) and `{prefix}_model.pt`.
    """
    images = np.asarray(images)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    Fn = len(images)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    usable = np.all(np.isfinite(T_wc.reshape(Fn, -1)), axis=1)
    if exclude is not None:
        usable &= ~np.asarray(exclude, dtype=bool)
    p = profile
    srcs = choose_sources(np.nan_to_num(T_wc), usable, p.min_baseline, p.max_offset)
    targets = np.nonzero(usable & (srcs >= 0).any(1))[0]
    if len(targets) == 0:
        raise CloudaugError("self-supervised depth: no frame has a posed neighbour that moved (> 1 cm); "
                            "the camera must move")
    # fill a missing direction with the other one
    srcs = srcs.copy()
    for t in targets:
        if srcs[t, 0] < 0:
            srcs[t, 0] = srcs[t, 1]
        if srcs[t, 1] < 0:
            srcs[t, 1] = srcs[t, 0]

    cam_t = camera.scaled(p.width, p.height)
    extra: dict[str, bool | str] = {}
    if not automask:
        extra["automask"] = False
    if exposure_compensation:
        extra["exposure_compensation"] = True
    if static_mask is not None:
        extra["static_mask"] = hashlib.sha256(np.packbits(np.asarray(static_mask, bool)).tobytes()).hexdigest()
    if dynamic_mask is not None:
        dynamic_mask = np.asarray(dynamic_mask, bool)
        if dynamic_mask.shape != images.shape[:3]:
            raise CloudaugError(f"self-supervised depth: dynamic_mask has shape {dynamic_mask.shape}, "
                                f"the images {images.shape[:3]}")
        extra["dynamic_mask"] = hashlib.sha256(np.packbits(dynamic_mask).tobytes()).hexdigest()
        if contact_weight > 0:
            extra["contact_weight"] = str(float(contact_weight))
    fp = fingerprint(images, T_wc, cam_t.K, p, seed, usable, extra)
    model_path = work_dir / f"{prefix}_model.pt"
    ckpt_path = work_dir / f"{prefix}_ckpt.pt"

    if model_path.is_file():
        try:
            m = DepthModel.load(model_path)
            if m.meta.get("fingerprint") == fp and m.meta.get("train", {}).get("steps") == p.steps:
                info = dict(m.meta.get("train", {}))
                info["reused"] = True
                return TrainResult(m, model_path, info)
        except CloudaugError:
            pass

    torch.manual_seed(seed)
    net = DepthModel.build(p)
    opt = torch.optim.Adam(net.parameters(), lr=p.lr)
    step0, elapsed0, cpu0, losses = 0, 0.0, 0.0, []
    if ckpt_path.is_file():
        try:
            ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
            if ck.get("fingerprint") == fp:
                net.load_state_dict(ck["model"])
                opt.load_state_dict(ck["opt"])
                step0 = int(ck["step"])
                elapsed0 = float(ck["elapsed"])
                cpu0 = float(ck.get("cpu", 0.0))
                losses = list(ck.get("losses", []))
        except Exception:  # noqa: BLE001 - a torn checkpoint: start over
            step0 = 0

    imgs = resize_images(images, p.width, p.height)
    T_t = torch.tensor(np.nan_to_num(T_wc), dtype=torch.float64)
    T_inv = torch.tensor(se3_inverse(np.nan_to_num(T_wc)), dtype=torch.float64)
    min_disp, max_disp = 1.0 / p.max_depth, 1.0 / p.min_depth
    # per scale s (1/2**s of the training size): images, intrinsics, pixel grids and the
    # identity (unwarped) photometric error of every target against its sources
    pyr, Ks, grids, ident = {}, {}, {}, {}
    full = imgs.float().div_(255.0)
    for s in range(p.num_scales):
        hs, ws = p.height >> s, p.width >> s
        pyr[s] = full if s == 0 else F.interpolate(full, size=(hs, ws), mode="area")
        Ks[s] = torch.tensor(camera.scaled(ws, hs).K, dtype=torch.float32).expand(p.batch, 3, 3).contiguous()
        grids[s] = pixel_grid(hs, ws)
        ident[s] = torch.zeros(Fn, 1, hs, ws)
        for i in range(0, len(targets), 32):
            tt = targets[i:i + 32]
            ident[s][tt] = identity_error(pyr[s][tt], [pyr[s][srcs[tt, k]] for k in range(2)], exposure_compensation)
    del full
    # per scale, the pixels that may enter the photometric loss: not the static region (resized,
    # nearest) and, per frame, no pixel that a dynamic pixel touches at that scale
    keep = {s: _loss_pixels(static_mask, dynamic_mask, p.width >> s, p.height >> s)
            for s in range(p.num_scales)} if static_mask is not None or dynamic_mask is not None else {}
    contact = (torch.from_numpy(contact_rows(~_loss_pixels(None, dynamic_mask, p.width, p.height)[:, 0].numpy()))
               if dynamic_mask is not None and contact_weight > 0 else None)
    sfm = _sfm_maps(points_world, T_wc, cam_t, usable) if (points_world is not None and p.sfm_weight > 0) else None

    def save_ckpt(step: int, elapsed: float, cpu: float) -> None:
        tmp = ckpt_path.with_suffix(".pt.tmp")
        torch.save({"fingerprint": fp, "model": net.state_dict(), "opt": opt.state_dict(), "step": step,
                    "elapsed": elapsed, "cpu": cpu, "losses": losses}, tmp)
        tmp.replace(ckpt_path)

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=p.steps, initial=step0, desc=f"depth[{p.name}]", unit="step", dynamic_ncols=True)
    net.train()
    t_start = time.perf_counter()
    c_start = time.process_time()
    last_ckpt = t_start
    ema = None
    used = []
    step = step0
    stopped_early = False
    for step in range(step0, p.steps):
        if time_budget_s is not None and step > step0 and elapsed0 + time.perf_counter() - t_start > time_budget_s:
            stopped_early = True
            break
        rng = np.random.default_rng([seed, step])
        gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + step)
        idx = rng.choice(targets, size=p.batch, replace=len(targets) < p.batch)
        tgt = pyr[0][idx]
        src_idx = srcs[idx]
        sources = [pyr[0][src_idx[:, k]] for k in range(2)]
        T_st = [(T_inv[src_idx[:, k]] @ T_t[idx]).float() for k in range(2)]
        x = _jitter(tgt, rng, p.color_jitter)
        flip = torch.from_numpy(rng.random(p.batch) < 0.5) if p.flip else torch.zeros(p.batch, dtype=torch.bool)
        fl = flip.view(-1, 1, 1, 1)
        x = torch.where(fl, x.flip(3), x)
        for g in opt.param_groups:
            g["lr"] = cosine_lr(step, p.steps, p.lr, p.lr_final, p.warmup)   # the one schedule of model/ too
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=p.bf16):
            outs = net(x)
        total: torch.Tensor | float = 0.0
        frac = 0.0
        for s, sig in enumerate(outs):
            sig = sig.float()
            sig = torch.where(fl, sig.flip(3), sig)
            disp = min_disp + (max_disp - min_disp) * sig
            tgt_s = tgt if s == 0 else pyr[s][idx]
            src_s = sources if s == 0 else [pyr[s][src_idx[:, k]] for k in range(2)]
            photo, inf = min_reprojection_loss(tgt_s, src_s, 1.0 / disp, Ks[s], T_st, automask=automask, grid=grids[s],
                                               generator=gen, identity=ident[s][idx], exposure=exposure_compensation,
                                               target_valid=_rows(keep[s], idx, p.batch) if s in keep else None,
                                               source_valid=[_rows(keep[s], src_idx[:, k], p.batch)
                                                             for k in range(2)] if s in keep else None)
            total = total + photo + p.smooth_weight * edge_aware_smoothness(disp, tgt_s) / (2 ** s)
            if sfm is not None and s == 0:
                total = total + p.sfm_weight * _sfm_loss(1.0 / disp, sfm, idx)
            if contact is not None and s == 0:
                total = total + contact_weight * contact_loss(1.0 / disp, contact[torch.from_numpy(idx)])
            if s == 0:
                frac = inf["used_fraction"]
        loss = total / len(outs)
        assert isinstance(loss, torch.Tensor)      # every scale added its photometric loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        lv = float(loss.detach())
        losses.append(lv)
        used.append(frac)
        ema = lv if ema is None else 0.98 * ema + 0.02 * lv
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{ema:.4f}")
        now = time.perf_counter()
        if now - last_ckpt > ckpt_every_s:
            save_ckpt(step + 1, elapsed0 + now - t_start, cpu0 + time.process_time() - c_start)
            last_ckpt = now
    else:
        step = p.steps
    if bar is not None:
        bar.close()
    elapsed = elapsed0 + time.perf_counter() - t_start
    cpu = cpu0 + time.process_time() - c_start
    done = step if stopped_early else p.steps
    save_ckpt(done, elapsed, cpu)
    tail = losses[-max(1, len(losses) // 20):] if losses else [float("nan")]
    info = {
        "profile": p.name,
        "steps": int(done),
        "train_time_s": round(elapsed, 1),
        "train_cpu_s": round(cpu, 1),        # process CPU time, all threads (contention-free cost)
        "final_loss": float(np.mean(tail)),
        "first_loss": float(np.mean(losses[:max(1, len(losses) // 20)])) if losses else float("nan"),
        "train_frames": int(usable.sum()),
        "target_frames": int(len(targets)),
        "train_size": [p.width, p.height],
        "used_pixel_fraction": float(np.mean(used)) if used else float("nan"),
        "stopped_by_time_budget": bool(stopped_early),
        "torch_threads": torch.get_num_threads(),
        "reused": False,
        "resumed_from_step": int(step0),
    }
    meta = {"width": p.width, "height": p.height, "profile": p.to_dict(), "fingerprint": fp,
            "camera": cam_t.to_dict(), "train": info}
    model = DepthModel(net, meta)
    model.save(model_path)
    return TrainResult(model, model_path, info)


# ----------------------------------------------------------------------------- sparse SfM term

def _sfm_maps(points_world, T_wc, cam_t: Camera, usable) -> torch.Tensor:
    from cloudaug.depth.sources import sfm_depth_samples
    Fn = len(T_wc)
    maps = np.zeros((Fn, 1, cam_t.height, cam_t.width), dtype=np.float32)
    Tw = np.where(usable[:, None, None], np.nan_to_num(T_wc), np.nan)
    for f, v, u, z in sfm_depth_samples(points_world, Tw, cam_t, (cam_t.height, cam_t.width), max_depth=80.0):
        maps[f, 0, v, u] = z
    return torch.from_numpy(maps)


def _sfm_loss(depth: torch.Tensor, sfm: torch.Tensor, idx) -> torch.Tensor:
    z = sfm[idx]
    m = z > 0
    if not bool(m.any()):
        return depth.sum() * 0.0
    return (torch.log(depth[m]) - torch.log(z[m])).abs().mean()
