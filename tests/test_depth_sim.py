"""Depth against the built-in simulator: the warp with true depth and pose, and (slow) a
short self-supervised training run measured on held-out frames."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from cloudaug.depth.losses import warp
from cloudaug.geometry import Camera, relative_pose

sim = pytest.importorskip("cloudaug.sim")
torch.set_num_threads(1)  # the test machine is shared; 1 thread avoids barrier stalls


def _drive(tmp_path, frames, town="town01"):
    d = sim.record_drive(tmp_path / town, town=town, frames=frames, seed=0)
    cam = Camera.from_dict(json.loads((d / "intrinsics.json").read_text()))
    P = np.loadtxt(d / "gt" / "poses.txt").reshape(-1, 3, 4)
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3] = P
    imgs = np.stack([cv2.cvtColor(cv2.imread(str(d / "frames" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB)
                     for i in range(frames)])
    gt = np.stack([np.load(d / "gt" / "depth" / f"{i:06d}.npy") for i in range(frames)])
    return d, cam, T, imgs, gt


def _t(x):
    return torch.from_numpy(np.ascontiguousarray(x)).float()


def test_warp_reproduces_simulator_neighbour(tmp_path):
    _, cam, T, imgs, gt = _drive(tmp_path, 3)
    tgt = imgs[1] / 255.0
    for j in (0, 2):
        src = imgs[j] / 255.0
        w, valid = warp(_t(src).permute(2, 0, 1)[None], _t(gt[1])[None, None], _t(cam.K)[None],
                        _t(relative_pose(T[j], T[1]))[None])
        m = valid[0, 0].numpy() & (gt[1] > 0)
        m = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        err = np.abs(w[0].permute(1, 2, 0).numpy() - tgt).mean(-1)[m]
        ident = np.abs(src - tgt).mean(-1)[m]
        assert m.mean() > 0.5
        # residual: texture aliasing and occlusion edges (measured ~0.024 mean, ~0.010 median)
        assert err.mean() < 0.04 and np.median(err) < 0.02, (err.mean(), np.median(err))
        assert err.mean() < 0.6 * ident.mean()
        # and a depth 30 % off is clearly worse
        w2, _ = warp(_t(src).permute(2, 0, 1)[None], _t(gt[1] * 1.3)[None, None], _t(cam.K)[None],
                     _t(relative_pose(T[j], T[1]))[None])
        err2 = np.abs(w2[0].permute(1, 2, 0).numpy() - tgt).mean(-1)[m]
        assert err.mean() < 0.7 * err2.mean(), (err.mean(), err2.mean())


@pytest.mark.slow
def test_selfsup_depth_on_simulator_held_out(tmp_path):
    """60 frames, a shortened default profile; held-out frames (every 5th) within 20 m."""
    from cloudaug.depth import depth_metrics, get_profile, train_depth
    _, cam, T, imgs, gt = _drive(tmp_path, 60)
    hold = np.arange(60) % 5 == 2
    r = train_depth(imgs, T, cam, get_profile("default", steps=300), tmp_path / "work", exclude=hold, progress=False)
    pred = r.model.predict_batch(imgs[hold])
    m = depth_metrics(pred, gt[hold], max_depth=20.0)
    assert m["absrel"] < 0.15, m
