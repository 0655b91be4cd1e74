"""Depth: warp, losses, training, model I/O, sources, metrics and errors.

An analytic textured scene (a road plane, two side walls and a far wall, ray-cast
exactly, with a smooth random texture) stands in for the simulator.
"""
from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from cloudaug import CloudaugError
from cloudaug.config import DepthConfig
from cloudaug.depth import DepthModel, depth_metrics, estimate_depth, get_profile, train_depth
from cloudaug.depth.train import contact_loss, contact_rows
from cloudaug.depth.losses import min_reprojection_loss, photometric_error, project_to_source, warp
from cloudaug.depth.sources import camera_height_from_depth
from cloudaug.geometry import Camera, make_T, pixel_rays, relative_pose, rot_y

torch.set_num_threads(1)  # the test machine is shared; 1 thread avoids barrier stalls

# ----------------------------------------------------------------------------- analytic scene

_TEX = None


def _texture() -> np.ndarray:
    global _TEX
    if _TEX is None:
        rng = np.random.default_rng(3)
        t = rng.random((256, 256, 3)).astype(np.float32)
        t = cv2.GaussianBlur(t, (0, 0), 1.5)
        t = (t - t.min()) / (t.max() - t.min())
        _TEX = t
    return _TEX


def _sample(a: np.ndarray, b: np.ndarray, texel: float = 0.3) -> np.ndarray:
    tex = _texture()
    n = tex.shape[0]
    mx = (a / texel) % n
    my = (b / texel) % n
    return cv2.remap(tex, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_WRAP)


def render(T_wc: np.ndarray, cam: Camera, h: float = 1.5, half_width: float = 5.0, far: float = 40.0):
    """(rgb float32 (H,W,3) in [0,1], z-depth (H,W), 0 = sky) of road y=h, walls x=±half_width, z=far."""
    rays = pixel_rays(cam)                                   # (H,W,3), z = 1
    R, c = T_wc[:3, :3], T_wc[:3, 3]
    d = rays @ R.T
    H, W = rays.shape[:2]
    t = np.full((H, W), np.inf)
    col = np.zeros((H, W, 3), np.float32)
    planes = [(1, h, lambda p: (p[..., 0], p[..., 2])),
              (0, half_width, lambda p: (p[..., 2], p[..., 1])),
              (0, -half_width, lambda p: (p[..., 2] + 7.0, p[..., 1])),
              (2, far, lambda p: (p[..., 0] + 3.0, p[..., 1]))]
    for axis, val, uvf in planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            ti = (val - c[axis]) / d[..., axis]
        ok = np.isfinite(ti) & (ti > 0) & (ti < t)
        if axis == 0 or axis == 2:
            p = c + d * ti[..., None]
            ok &= p[..., 1] > -4.0 + 0 * ti                    # walls 5.5 m tall above the road
        if not ok.any():
            continue
        p = c + d * np.where(ok, ti, 0)[..., None]
        a, b = uvf(p)
        cc = _sample(a, b)
        t = np.where(ok, ti, t)
        col = np.where(ok[..., None], cc, col)
    sky = ~np.isfinite(t)
    col[sky] = (0.5, 0.7, 0.9)
    depth = np.where(sky, 0.0, t).astype(np.float32)
    return col, depth


def drive(n: int, step: float = 0.6) -> np.ndarray:
    poses = []
    for i in range(n):
        yaw = 0.03 * np.sin(i / 3.0)
        poses.append(make_T(rot_y(yaw), (0.3 * np.sin(i / 5.0), 0.0, i * step)))
    return np.stack(poses)


def scene_sequence(n: int = 8, W: int = 192, H: int = 64):
    cam = Camera.from_fov(W, H, 90.0)
    T = drive(n)
    rgb, dep = zip(*(render(T[i], cam) for i in range(n)))
    images = (np.stack(rgb) * 255).round().astype(np.uint8)
    seq = SimpleNamespace(name="analytic", images=images, camera=cam, frame_names=[f"{i:06d}.png" for i in range(n)],
                          frame_indices=None, timestamps=np.arange(n) * 0.1)
    return seq, T, np.stack(dep)


def _t(x):
    return torch.from_numpy(np.ascontiguousarray(x)).float()


# ----------------------------------------------------------------------------- warp

def test_warp_with_true_depth_and_pose_reproduces_neighbour():
    W, H = 320, 96
    cam = Camera.from_fov(W, H, 90.0)
    T = drive(3)
    (tgt, dt), (src, _) = render(T[1], cam), render(T[2], cam)
    T_st = relative_pose(T[2], T[1])
    warped, valid = warp(_t(src).permute(2, 0, 1)[None], _t(dt)[None, None], _t(cam.K)[None], _t(T_st)[None])
    m = valid[0, 0].numpy() & (dt > 0)
    # stay off the walls' edges and occlusion boundaries: erode the mask
    m = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    err = np.abs(warped[0].permute(1, 2, 0).numpy() - tgt).mean(-1)
    ident = np.abs(src - tgt).mean(-1)
    assert m.mean() > 0.5
    assert err[m].mean() < 0.01, err[m].mean()
    assert ident[m].mean() > 5 * err[m].mean()
    # a wrong depth (x 1.3) is clearly worse
    warped2, _ = warp(_t(src).permute(2, 0, 1)[None], _t(dt * 1.3)[None, None], _t(cam.K)[None], _t(T_st)[None])
    err2 = np.abs(warped2[0].permute(1, 2, 0).numpy() - tgt).mean(-1)
    assert err2[m].mean() > 3 * err[m].mean()


def test_warp_identity_pose_is_identity():
    cam = Camera.from_fov(64, 32, 90.0)
    img = torch.rand(1, 3, 32, 64)
    out, valid = warp(img, torch.full((1, 1, 32, 64), 7.0), _t(cam.K)[None], torch.eye(4)[None])
    assert bool(valid.all())
    assert torch.allclose(out, img, atol=1e-4)


# ----------------------------------------------------------------------------- losses

def test_invalid_pixels_never_reach_the_loss():
    """Pixels that project outside every source, and pixels outside target_valid, have no
    effect on the photometric loss's value or gradient."""
    W, H = 96, 32
    cam = Camera.from_fov(W, H, 90.0)
    torch.manual_seed(0)
    tgt = torch.rand(1, 3, H, W)
    src = [torch.rand(1, 3, H, W), torch.rand(1, 3, H, W)]
    # both sources 3 m to the right: the target's left part lands outside their images
    T = make_T(t=(-3.0, 0.0, 0.0))
    T_st = [_t(T)[None], _t(T)[None]]
    K = _t(cam.K)[None]
    depth = torch.full((1, 1, H, W), 6.0, requires_grad=True)
    tv = torch.ones(1, 1, H, W, dtype=torch.bool)
    tv[..., 20:26, 60:70] = False
    g = torch.Generator().manual_seed(0)
    loss, info = min_reprojection_loss(tgt, src, depth, K, T_st, automask=False, target_valid=tv, generator=g)
    loss.backward()
    mask = info["mask"][0, 0]
    assert 0.2 < mask.float().mean() < 0.9
    grad = depth.grad[0, 0]
    # no gradient at invalid pixels (outside every source, or outside target_valid)
    _, inview = project_to_source(depth.detach(), K, T_st[0])
    invalid = ~inview[0, 0] | ~tv[0, 0]
    assert invalid.float().mean() > 0.1
    assert not bool((mask & invalid).any())
    assert float(grad[invalid].abs().max()) == 0.0
    assert float(grad[mask].abs().sum()) > 0
    # changing the target far (> 2 px, the SSIM window) from every used pixel changes nothing
    far = cv2.dilate(mask.numpy().astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
    assert far.sum() > 100
    tgt2 = tgt.clone()
    tgt2[:, :, torch.from_numpy(far)] = torch.rand(3, int(far.sum())) * 1e3
    loss2, _ = min_reprojection_loss(tgt2, src, depth.detach(), K, T_st, automask=False, target_valid=tv,
                                     generator=torch.Generator().manual_seed(0))
    assert abs(float(loss2) - float(loss.detach())) < 1e-6
    # and with no valid pixel at all the loss is exactly 0, not nan
    loss3, _ = min_reprojection_loss(tgt, src, depth.detach(), K, T_st, automask=False,
                                     target_valid=torch.zeros_like(tv))
    assert float(loss3) == 0.0


def test_a_per_source_mask_removes_only_that_source_as_candidate():
    """source_valid as one mask per source: a target pixel whose warp lands on a masked pixel
    of source 1 still takes source 0 (its error, not source 1's); masked in both, it is out."""
    W, H = 64, 32
    cam = Camera.from_fov(W, H, 90.0)
    torch.manual_seed(1)
    tgt = torch.rand(1, 3, H, W)
    good, bad = tgt.clone(), torch.rand(1, 3, H, W)        # identity pose: source 0 matches exactly
    T_st = [_t(np.eye(4))[None]] * 2
    K = _t(cam.K)[None]
    depth = torch.full((1, 1, H, W), 5.0)
    masked = torch.ones(1, 1, H, W, dtype=torch.bool)
    masked[..., :, 20:40] = False
    _, both = min_reprojection_loss(tgt, [bad, good], depth, K, T_st, automask=False, source_valid=masked)
    loss, one = min_reprojection_loss(tgt, [bad, good], depth, K, T_st, automask=False,
                                      source_valid=[torch.ones_like(masked), masked])
    assert not bool(both["mask"][..., :, 22:38].any())           # masked for every source: no candidate
    assert bool(one["mask"][..., 4:-4, 22:38].all())             # source 0 remains a candidate there
    # where source 1 (the exact match) is masked, the error is source 0's; elsewhere it is 0
    unmasked, _ = min_reprojection_loss(tgt, [bad, good], depth, K, T_st, automask=False)
    assert float(unmasked) < 1e-5 and float(loss) > 0.05


def test_automask_hides_static_pixels():
    cam = Camera.from_fov(64, 32, 90.0)
    img = torch.rand(1, 3, 32, 64)
    T = make_T(t=(0.0, 0.0, -0.5))
    loss, info = min_reprojection_loss(img, [img, img], torch.full((1, 1, 32, 64), 5.0), _t(cam.K)[None],
                                       [_t(T)[None]] * 2, automask=True)
    # a source identical to the target (no apparent motion) is masked out almost everywhere
    assert info["mask"].float().mean() < 0.05


def test_photometric_error_zero_for_identical_images():
    x = torch.rand(2, 3, 16, 16)
    assert float(photometric_error(x, x).max()) < 1e-6


# ----------------------------------------------------------------------------- training

def test_training_lowers_loss_and_resumes(tmp_path):
    seq, T, gt = scene_sequence(8, 128, 64)
    prof = get_profile("fast", width=128, height=64, steps=30, warmup=5)
    # an interrupted run (a tiny time budget stops it after one step) ...
    r0 = train_depth(seq.images, T, seq.camera, prof, tmp_path, progress=False, time_budget_s=1e-3)
    assert r0.info["steps"] == 1 and r0.info["stopped_by_time_budget"]
    # ... resumes from its checkpoint and finishes
    r = train_depth(seq.images, T, seq.camera, prof, tmp_path, progress=False)
    assert r.info["resumed_from_step"] == 1 and r.info["steps"] == 30 and not r.info["reused"]
    assert r.info["final_loss"] < 0.85 * r.info["first_loss"], r.info
    assert (tmp_path / "depth_model.pt").is_file() and (tmp_path / "depth_ckpt.pt").is_file()
    # a second run with the same inputs reuses the model
    r2 = train_depth(seq.images, T, seq.camera, prof, tmp_path, progress=False)
    assert r2.info["reused"]
    # model I/O and predict
    m = DepthModel.load(r.model_path)
    d = m.predict(seq.images[0])
    assert d.shape == seq.images.shape[1:3] and d.dtype == np.float32
    assert np.all(np.isfinite(d)) and d.min() > 0
    np.testing.assert_allclose(m.predict_batch(seq.images[:2])[0], d, rtol=1e-5)


def test_dynamic_pixels_stay_out_of_the_loss(tmp_path):
    """A per-frame dynamic mask keeps its pixels out of the photometric loss (fewer pixels
    used, a different model fingerprint); a mask of the wrong shape is a clear error."""
    seq, T, _ = scene_sequence(4, 96, 32)
    prof = get_profile("fast", width=96, height=32, steps=1, batch=2, num_scales=1)
    plain = train_depth(seq.images, T, seq.camera, prof, tmp_path / "plain", progress=False, automask=False)
    dyn = np.zeros(seq.images.shape[:3], bool)
    dyn[:, :, 48:] = True                        # the right half of every frame may move
    masked = train_depth(seq.images, T, seq.camera, prof, tmp_path / "masked", progress=False, automask=False,
                         dynamic_mask=dyn)
    assert masked.info["used_pixel_fraction"] < 0.55 * plain.info["used_pixel_fraction"]
    assert masked.model.meta["fingerprint"] != plain.model.meta["fingerprint"]
    with pytest.raises(CloudaugError, match="dynamic_mask"):
        train_depth(seq.images, T, seq.camera, prof, tmp_path / "bad", progress=False, dynamic_mask=dyn[:, :16])


def test_ground_contact_of_a_box_standing_on_the_road():
    """A camera 1.5 m above a flat road, a box face 8 m ahead standing on it: its pixels'
    contact is the road pixel just below the face's bottom edge, whose depth is the face's
    (a vertical surface has one depth down its column); a run reaching the image's bottom
    has no contact, and the loss pulls a wrong face depth, never the road's, towards it."""
    W, H = 128, 96
    cam = Camera.from_fov(W, H, 90.0)
    rows = np.arange(H)[:, None] + 0.5 - cam.K[1, 2]
    with np.errstate(divide="ignore"):
        road = np.where(rows > 0, 1.5 * cam.K[1, 1] / rows, np.inf) * np.ones((1, W))
    face = np.zeros((H, W), bool)
    face[:, 40:80] = (road[:, 40:80] > 8.0)                  # the face hides the road beyond 8 m ...
    face[: int(cam.K[1, 2]) - 12, 40:80] = False              # ... up to its top (12 px above the horizon)
    depth = np.where(face, 8.0, road)
    dyn = face.copy()
    dyn[:, 100:104] = True                                     # a run down to the image's bottom
    c = contact_rows(dyn[None])[0]
    bottom = np.max(np.nonzero(face[:, 60])[0])
    assert (c[face] == bottom + 1).all() and (c[~dyn] == -1).all() and (c[:, 100:104] == -1).all()
    assert np.allclose(road[bottom + 1, 60], 8.0, rtol=0.1)   # the contact's road depth is the face's
    d = torch.tensor(depth, dtype=torch.float32)[None, None].clamp(max=100.0).requires_grad_()
    wrong = torch.where(torch.from_numpy(face)[None, None], d * 0.5, d)   # the face seen too near
    loss = contact_loss(wrong, torch.from_numpy(c)[None])
    loss.backward()
    assert float(loss.detach()) == pytest.approx(np.log(road[bottom + 1, 60] / 4.0), abs=1e-4)   # |log 4 - log contact|
    g = d.grad[0, 0].numpy()
    assert np.abs(g[face]).min() > 0 and (g[~face] == 0).all()
    right = torch.where(torch.from_numpy(face)[None, None], torch.full_like(d, float(road[bottom + 1, 60])), d)
    assert float(contact_loss(right.detach(), torch.from_numpy(c)[None])) < 0.01 + 1e-6


def test_checkpoints_load_with_weights_only(tmp_path):
    seq, T, _ = scene_sequence(4, 96, 32)
    r = train_depth(seq.images, T, seq.camera, get_profile("fast", steps=2, warmup=1), tmp_path, progress=False)
    for f in ("depth_model.pt", "depth_ckpt.pt"):
        torch.load(tmp_path / f, weights_only=True)
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(CloudaugError, match="junk.pt"):
        DepthModel.load(tmp_path / "junk.pt")
    assert r.info["steps"] == 2


def test_estimate_depth_selfsup_fast(tmp_path):
    seq, T, gt = scene_sequence(6, 128, 64)
    cfg = DepthConfig(profile="fast", steps=4, scale="camera_height")
    res = estimate_depth(seq, T, cfg, tmp_path, progress=False)
    assert res.depth.shape == gt.shape and res.depth.dtype == np.float32
    q = res.quality
    for k in ("scale_method", "scale_factor", "train_time_s", "profile", "final_loss"):
        assert k in q
    assert q["profile"] == "fast" and q["scale_applied"] is False
    assert res.model_path.is_file()


# ----------------------------------------------------------------------------- sources and errors

def test_depth_folder_source(tmp_path):
    seq, T, gt = scene_sequence(4, 96, 32)
    d = tmp_path / "depth"
    d.mkdir()
    for i, g in enumerate(gt):
        cv2.imwrite(str(d / f"{i:06d}.png"), np.round(g * 1000).astype(np.uint16))
    res = estimate_depth(seq, T, DepthConfig(source=str(d), scale="camera_height"), tmp_path / "w", progress=False)
    np.testing.assert_allclose(res.depth, gt, atol=1e-3)
    assert res.model_path is None
    # the camera-height check on true depth finds the 1.5 m camera
    assert abs(res.quality["scale_factor"] - 1.0) < 0.03, res.quality
    # count mismatch
    (d / "000003.png").unlink()
    with pytest.raises(CloudaugError, match="3 depth files for 4 frames"):
        estimate_depth(seq, T, DepthConfig(source=str(d)), tmp_path / "w", progress=False)
    # size mismatch (other aspect ratio)
    cv2.imwrite(str(d / "000003.png"), np.ones((40, 40), np.uint16))
    with pytest.raises(CloudaugError, match="000003.png"):        # maps are read when a stage asks
        np.asarray(estimate_depth(seq, T, DepthConfig(source=str(d)), tmp_path / "w", progress=False).depth)
    with pytest.raises(CloudaugError, match="not found"):
        estimate_depth(seq, T, DepthConfig(source=str(tmp_path / "nope")), tmp_path / "w", progress=False)


def test_npy_folder_source(tmp_path):
    seq, T, gt = scene_sequence(3, 96, 32)
    for i, g in enumerate(gt):
        np.save(tmp_path / f"{i}.npy", g)
    res = estimate_depth(seq, T, DepthConfig(source=str(tmp_path), scale="none"), tmp_path / "w", progress=False)
    np.testing.assert_array_equal(res.depth, gt)


def test_clear_errors(tmp_path):
    seq, T, _ = scene_sequence(4, 96, 32)
    cfg = DepthConfig(profile="fast", steps=1)
    few = SimpleNamespace(**{**vars(seq), "images": seq.images[:2]})
    with pytest.raises(CloudaugError, match="too few frames"):
        estimate_depth(few, T[:2], cfg, tmp_path, progress=False)
    with pytest.raises(CloudaugError, match="without poses"):
        estimate_depth(seq, None, cfg, tmp_path, progress=False)
    with pytest.raises(CloudaugError, match="3 poses for 4 frames"):
        estimate_depth(seq, T[:3], cfg, tmp_path, progress=False)
    Tn = T.copy()
    Tn[1:] = np.nan
    with pytest.raises(CloudaugError, match="without poses.*000001.png"):
        estimate_depth(seq, Tn, cfg, tmp_path, progress=False)
    still = np.repeat(T[:1], 4, axis=0)
    with pytest.raises(CloudaugError, match="must move"):
        estimate_depth(seq, still, cfg, tmp_path, progress=False)
    with pytest.raises(CloudaugError, match="unknown profile"):
        estimate_depth(seq, T, DepthConfig(profile="bogus"), tmp_path, progress=False)


def test_camera_height_fit():
    cam = Camera.from_fov(192, 64, 90.0)
    _, d = render(drive(1)[0], cam, h=1.5)
    assert abs(camera_height_from_depth(d, cam) - 1.5) < 0.03
    assert abs(camera_height_from_depth(d * 2, cam) - 3.0) < 0.06


# ----------------------------------------------------------------------------- metrics

def test_depth_metrics():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 30, (20, 30)).astype(np.float32)
    gt[0, :5] = 0
    gt[1, :5] = np.nan
    m = depth_metrics(gt.copy(), gt, max_depth=20.0)
    assert m["absrel"] == 0 and m["rmse"] == 0 and m["a1"] == 1.0
    assert m["n"] == int((np.nan_to_num(gt) > 0).sum() - (gt > 20).sum())
    g = np.full((10, 10), 10.0)
    m = depth_metrics(g * 1.1, g)
    assert abs(m["absrel"] - 0.1) < 1e-9 and abs(m["rmse"] - 1.0) < 1e-9 and abs(m["sqrel"] - 0.1) < 1e-9
    assert abs(m["rmse_log"] - np.log(1.1)) < 1e-9 and m["a1"] == 1.0
    m = depth_metrics(g * 1.3, g)
    assert m["a1"] == 0.0 and m["a2"] == 1.0
    # stacks average per frame; invalid predictions count as bad
    s = depth_metrics(np.stack([g, g * 1.1]), np.stack([g, g]))
    assert abs(s["absrel"] - 0.05) < 1e-9 and s["frames"] == 2
    bad = g.copy()
    bad[:5] = np.nan
    assert depth_metrics(bad, g)["a1"] == 0.5
    # different resolution is resized to gt
    assert depth_metrics(np.full((5, 5), 10.0), g)["absrel"] < 1e-9
    assert depth_metrics(g, np.zeros_like(g))["n"] == 0
