"""Training-time augmentation for roadsides set back from the lane (cloudaug train --roadside-shift)."""
import math

import numpy as np
import torch

from cloudaug.model.train import SHIFT_DISTANCE, reference_lateral, roadside_shift

L = 5.0            # look-ahead of the labels


def test_reference_path_matches_analytic_cameras():
    z = torch.linspace(0.5, 12.0, 24)[None]
    # a straight road, the camera 1 m right of it and turned 6 degrees right: the road's centre
    # line (x = 0 in the unturned frame) seen from it; its label is that line's x at depth L
    psi, o = math.radians(6.0), 1.0
    zp = torch.linspace(0.5, 14.0, 400)
    x_cam = (-o) * math.cos(psi) - zp * math.sin(psi)
    z_cam = (-o) * math.sin(psi) + zp * math.cos(psi)
    dx = torch.tensor([float(np.interp(L, z_cam.numpy(), x_cam.numpy()))])
    est = reference_lateral(z, dx, torch.tensor([o]), torch.tensor([psi]), L)
    truth = torch.from_numpy(np.interp(z.numpy()[0], z_cam.numpy(), x_cam.numpy())).float()
    assert torch.allclose(est[0], truth, atol=0.03)
    # a right bend of radius 30 m tangent at the camera: x = R - sqrt(R^2 - z^2)
    R = 30.0
    circle = R - torch.sqrt(R * R - z * z)
    dx = torch.tensor([R - math.sqrt(R * R - L * L)])
    est = reference_lateral(z, dx, torch.zeros(1), torch.zeros(1), L)
    assert float((est - circle).abs().max()) < 0.1


def _road(B=300):
    """Each cloud seen from the reference (offset 0, yaw 0, straight): lane markings at +-1.75 m,
    kerbs at +-3.6 m, every 0.1 m from z = 0 to 20."""
    z = torch.arange(200, dtype=torch.float32) * 0.1
    rows = [torch.stack([torch.full_like(z, x), torch.zeros_like(z), z], dim=1) for x in (-3.6, -1.75, 1.75, 3.6)]
    return torch.cat(rows)[None].repeat(B, 1, 1)


def test_only_the_roadside_moves_outward_in_one_band_and_the_lane_stays():
    pts = _road()
    B = pts.shape[0]
    zeros = torch.zeros(B)
    out, moved = roadside_shift(pts, zeros, zeros, zeros, 1.0, 20.0, L, torch.Generator().manual_seed(0))
    assert out.shape == pts.shape
    assert torch.equal(out[..., 1:], pts[..., 1:])                  # y and z never change
    lane = pts[..., 0].abs() < 2.0
    assert not moved[lane].any() and torch.equal(out[lane], pts[lane])  # the markings stay: inside 2 m
    n_moved = 0
    for b in range(B):
        if not moved[b].any():
            continue                                                # the band missed the kerbs
        n_moved += 1
        x0, x1 = pts[b][moved[b]][:, 0], out[b][moved[b]][:, 0]
        assert len(set(torch.sign(x0).tolist())) == 1               # one side only
        d = (x1 - x0) * torch.sign(x0)                              # outward, all by one distance
        assert float(d.min()) > 0 and float(d.max() - d.min()) < 1e-5
        assert SHIFT_DISTANCE[0] * 20 - 1e-5 <= float(d[0]) <= SHIFT_DISTANCE[1] * 20 + 1e-5
        zs = pts[b][moved[b]][:, 2]
        kerb = pts[b][(pts[b][:, 0] == x0[0])]
        inside = (kerb[:, 2] >= zs.min()) & (kerb[:, 2] <= zs.max())
        assert int(inside.sum()) == len(zs)                         # one contiguous band of that kerb
    assert 0.65 * B < n_moved < 0.92 * B                            # 3.6 m kerbs: beyond a 2-4 m distance 4 in 5 times


def test_an_offset_camera_keeps_the_lane_it_is_beside():
    """The camera 1.5 m right of the reference: the left marking lies 3.25 m to its left,
    beyond the lateral distance from the camera but not from the reference path."""
    pts = _road(100)
    pts[..., 0] -= 1.5
    B = pts.shape[0]
    off = torch.full((B,), 1.5)
    out, moved = roadside_shift(pts, -off, off, torch.zeros(B), 1.0, 20.0, L, torch.Generator().manual_seed(1))
    markings = (pts[..., 0] + 1.5).abs() < 2.0
    assert not moved[markings].any() and moved.any()


def test_probability_zero_is_identity():
    pts = _road(20)
    zeros = torch.zeros(20)
    out, moved = roadside_shift(pts, zeros, zeros, zeros, 0.0, 20.0, L, torch.Generator().manual_seed(2))
    assert torch.equal(out, pts) and not moved.any()

