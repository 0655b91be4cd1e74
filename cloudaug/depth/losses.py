"""Photometric warp and the monodepth2 losses, in torch.

Conventions (docs/architecture.md): OpenCV camera frame, pixel centres at integer (u, v), z-depth.
`T_st` maps points of the target camera into the source camera (T_st = T_ws^-1 T_wt,
`cloudaug.geometry.relative_pose(T_ws, T_wt)`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def pixel_grid(h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(3, h*w) homogeneous pixel centres [u, v, 1]."""
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=dtype),
                          torch.arange(w, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, device=device, dtype=dtype)], 0)


def project_to_source(depth: torch.Tensor, K: torch.Tensor, T_st: torch.Tensor,
                      grid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each target pixel lands in the source image.

    depth (B,1,H,W) target z-depth, K (B,3,3), T_st (B,4,4).
    Returns (sample grid (B,H,W,2) normalised for `grid_sample(align_corners=False)`,
    valid (B,1,H,W) bool: positive depth, in front of the source camera, inside its image).
    """
    B, _, H, W = depth.shape
    if grid is None:
        grid = pixel_grid(H, W, depth.device, depth.dtype)
    rays = torch.linalg.inv(K) @ grid                                           # K^-1 [u v 1]
    P = rays * depth.reshape(B, 1, H * W)
    Ps = T_st[:, :3, :3] @ P + T_st[:, :3, 3:4]
    q = K @ Ps
    z = q[:, 2:3]
    zc = z.clamp(min=1e-3)
    u = q[:, 0:1] / zc
    v = q[:, 1:2] / zc
    valid = (z > 1e-3) & (depth.reshape(B, 1, -1) > 0) & (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
    gx = (2.0 * u + 1.0) / W - 1.0
    gy = (2.0 * v + 1.0) / H - 1.0
    g = torch.stack([gx, gy], dim=-1).reshape(B, H, W, 2)
    return g, valid.reshape(B, 1, H, W)


def warp(source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T_st: torch.Tensor,
         grid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from `source` (B,C,H,W) through target depth and pose.

    Returns (warped (B,C,H,W), valid (B,1,H,W)).
    """
    g, valid = project_to_source(depth, K, T_st, grid)
    out = F.grid_sample(source, g, mode="bilinear", padding_mode="border", align_corners=False)
    return out, valid


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 - SSIM) / 2 over 3x3 windows (reflection padded), per pixel and channel."""
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    C = x.shape[1]
    st = F.pad(torch.cat([x, y, x * x, y * y, x * y], 1), (1, 1, 1, 1), mode="reflect")
    mu = F.avg_pool2d(st, 3, 1)          # one pooling call for all five moments
    mx, my, xx, yy, xy = mu.split(C, 1)
    mxy = mx * my
    mx2, my2 = mx * mx, my * my
    n = (2 * mxy + C1) * (2 * (xy - mxy) + C2)
    d = (mx2 + my2 + C1) * (xx - mx2 + yy - my2 + C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """alpha * (1-SSIM)/2 + (1-alpha) * L1, averaged over channels: (B,1,H,W)."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    ss = ssim_dissimilarity(pred, target).mean(1, keepdim=True)
    return alpha * ss + (1 - alpha) * l1


def edge_aware_smoothness(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness of mean-normalised disparity (monodepth2)."""
    d = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    gdx = (d[:, :, :, :-1] - d[:, :, :, 1:]).abs()
    gdy = (d[:, :, :-1, :] - d[:, :, 1:, :]).abs()
    gix = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, keepdim=True)
    giy = (img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()


BIG = 1e3


@torch.no_grad()
def _moments(x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n = w.sum(dim=(2, 3), keepdim=True).clamp(min=1.0)
    mu = (x * w).sum(dim=(2, 3), keepdim=True) / n
    var = (((x - mu) ** 2) * w).sum(dim=(2, 3), keepdim=True) / n
    return mu, var.clamp(min=1e-8).sqrt()


def match_brightness(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Per-pair affine brightness compensation: `pred` (B,C,H,W) scaled and shifted per image
    and channel so that its mean and standard deviation over the `valid` (B,1,H,W) pixels are
    the target's. An exposure or white-balance change between two frames is such an affine
    map of the intensities; the gain and offset are statistics (no gradient), so the network
    cannot lower the loss through them."""
    w = torch.ones_like(pred[:, :1]) if valid is None else valid.to(pred.dtype)
    mp, sp = _moments(pred, w)
    mt, st = _moments(target, w)
    return (pred - mp) * (st / sp) + mt


def erode3(mask: torch.Tensor) -> torch.Tensor:
    """A pixel stays True only if its whole 3x3 window (the SSIM window) is True."""
    m = mask.to(torch.float32)
    m = F.pad(m, (1, 1, 1, 1), mode="replicate")
    return (-F.max_pool2d(-m, 3, 1)) > 0.5


def min_reprojection_loss(target: torch.Tensor, sources: list[torch.Tensor], depth: torch.Tensor,
                          K: torch.Tensor, T_st: list[torch.Tensor], automask: bool = True,
                          target_valid: torch.Tensor | None = None, grid: torch.Tensor | None = None,
                          generator: torch.Generator | None = None,
                          identity: torch.Tensor | None = None,
                          exposure: bool = False,
                          source_valid: torch.Tensor | list[torch.Tensor] | None = None) -> tuple[torch.Tensor, dict]:
    """Per-pixel minimum reprojection with auto-masking (monodepth2).

    target (B,3,H,W), sources list of S (B,3,H,W), depth (B,1,H,W), K (B,3,3), T_st list of
    S (B,4,4). (Several scales go in as one batch: repeat target, sources, K and T.)
    A source whose projection leaves its image (or falls behind it) anywhere in a pixel's
    3x3 SSIM window is not a candidate at that pixel; pixels with no candidate, pixels
    auto-masked as static (identity error of an unwarped source below the best
    reprojection) and pixels whose SSIM window leaves `target_valid` never reach the loss,
    so nothing sampled at an invalid pixel enters its value or its gradient.
    `identity` (B,1,H,W) may pass the precomputed minimum identity error. `exposure`: each
    warped source is brightness-matched to the target over its valid pixels
    (`match_brightness`) before the photometric error, and so is each unwarped source of the
    identity error. `source_valid` (B,1,H,W) bool, the pixels of every source that may be
    sampled (e.g. not a static hood), or a list of S such masks, one per source: a target
    pixel whose warp lands outside them is no candidate for that source.
    Returns (mean loss over used pixels, info with the used-pixel mask `mask` (B,1,H,W)).
    """
    S = len(sources)
    B = target.shape[0]
    src = torch.cat(sources, 0)
    tgt = target.repeat(S, 1, 1, 1)
    if source_valid is not None:          # warp the sources' valid pixels along, as a fourth channel
        sv = torch.cat(source_valid, 0) if isinstance(source_valid, list) else source_valid.repeat(S, 1, 1, 1)
        src = torch.cat([src, sv.to(src.dtype)], 1)
    warped, valid = warp(src, depth.repeat(S, 1, 1, 1), K.repeat(S, 1, 1), torch.cat(T_st, 0), grid)
    if source_valid is not None:
        valid = valid & (warped[:, 3:] > 0.999)
        warped = warped[:, :3]
    valid = erode3(valid)
    if exposure:
        warped = match_brightness(warped, tgt, valid)
    e = photometric_error(warped, tgt)
    e = torch.where(valid, e, torch.full_like(e, BIG))
    best = e.reshape(S, B, *e.shape[1:]).min(0).values
    mask = valid.reshape(S, B, *valid.shape[1:]).any(0)
    if automask:
        if identity is None:
            identity = identity_error(target, sources, exposure)
        noise = torch.randn(identity.shape, generator=generator, dtype=identity.dtype, device=identity.device) * 1e-5
        mask = mask & (best < identity + noise)
    if target_valid is not None:
        mask = mask & erode3(target_valid)
    n = mask.sum()
    loss = torch.where(mask, best, torch.zeros_like(best)).sum() / n.clamp(min=1).to(best.dtype)
    return loss, {"mask": mask, "used_fraction": float(n) / mask.numel()}


@torch.no_grad()
def identity_error(target: torch.Tensor, sources: list[torch.Tensor], exposure: bool = False) -> torch.Tensor:
    """(B,1,H,W) minimum photometric error between the target and the unwarped sources
    (brightness-matched to the target with `exposure`)."""
    S = len(sources)
    B = target.shape[0]
    src, tgt = torch.cat(sources, 0), target.repeat(S, 1, 1, 1)
    e = photometric_error(match_brightness(src, tgt) if exposure else src, tgt)
    return e.reshape(S, B, *e.shape[1:]).min(0).values
