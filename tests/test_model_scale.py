"""Any size of vehicle: a dataset whose offsets and scene are 10x smaller (a 1:10 robot)
trains to a bound, a loss and Steerer outputs in that range, with no car-sized constant."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cloudaug import CloudaugError
from cloudaug.config import load_config
from cloudaug.geometry import Camera
from cloudaug.model import Steerer, load_checkpoint, train_pointnet
from cloudaug.model.train import auto_out_scale
from cloudaug.sim.analytic import LaneClouds

SCALE = 0.1          # 1:10
LANE = 1.75 * SCALE  # lane line half-spacing (m)
CAM_H = 1.5 * SCALE  # camera height (m)


def _meta():
    cfg = load_config(overrides=["clouds.max_depth=2.0", "labels.lookahead_m=0.5", "labels.wheelbase_m=0.26"])
    return {"config": cfg.to_dict(), "config_hash": cfg.hash(), "camera": Camera.from_fov(160, 48, 90.0).to_dict()}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return train_pointnet(LaneClouds(96, seed=1, scale=SCALE), tmp_path_factory.mktemp("small") / "robot.pt", profile="fast",
                          val=LaneClouds(32, seed=2, scale=SCALE), meta=_meta(), epochs=6, batch_size=16, progress=False,
                          log=None, model_overrides={"mlp": (32, 32, 64), "head": (32,)},
                          train_overrides={"num_points": 128, "patience": 10, "lr": 3e-3})


def test_output_scale_follows_the_labels_at_any_size():
    assert auto_out_scale(np.array([0.39, -0.1]), 3.0) == pytest.approx(0.5)     # 1.2 * 0.39 = 0.468
    assert auto_out_scale(np.array([0.039]), 3.0) == pytest.approx(0.05)
    assert auto_out_scale(np.array([3.9]), 3.0) == pytest.approx(5.0)
    assert auto_out_scale(np.zeros(4), 3.0) == 3.0                               # nothing to measure


def test_small_vehicle_trains_in_its_own_units(small):
    ck = load_checkpoint(small.path)
    a = ck["model_config"]["out_scale"]
    assert a == pytest.approx(0.2)                                  # 1.2 x 0.15 m, not a 3 m floor
    assert ck["lookahead_m"] == 0.5 and ck["clouds"]["max_depth"] == 2.0
    var = float(np.var(-LaneClouds(32, seed=2, scale=SCALE).s))             # ~0.0075 m^2
    m = small.metrics
    assert m["val_loss"] < 0.3 * var, m                             # learns, at centimetre scale
    assert m["val_mae_m"] < 0.1
    with torch.no_grad():
        pred = small.model(torch.from_numpy(LaneClouds(16, seed=3, scale=SCALE).points))
    assert float(pred.abs().max()) <= a


def _small_road(cam: Camera, offset: float):
    """Ground CAM_H below the camera, lane lines at x = ±LANE - offset (1:10 scale)."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    y = (v - cam.cy) / cam.fy
    with np.errstate(divide="ignore"):
        z = np.where(y > 1e-3, CAM_H / y, 0.0)
    x = (u - cam.cx) / cam.fx * z
    depth = np.where((z > 0) & (z < 8), z, 6.0).astype(np.float32)
    rgb = np.full((cam.height, cam.width, 3), 90, np.uint8)
    rgb[(z > 0) & ((np.abs(x - (LANE - offset)) < 0.012) | (np.abs(x + LANE + offset) < 0.012))] = 250
    return rgb, depth


def test_steerer_returns_dx_curvature_and_wheelbase_steering(small):
    ck = load_checkpoint(small.path)
    a = ck["model_config"]["out_scale"]
    dx_pol = Steerer.from_checkpoint(ck, depth="gt", output="dx")
    kappa_pol = Steerer.from_checkpoint(ck, depth="gt", output="curvature")
    robot = Steerer.from_checkpoint(ck, depth="gt", wheelbase_m=0.26, max_steer_rad=0.4)
    cam = dx_pol.camera
    dxs = []
    for off in (-0.1, 0.0, 0.1):
        rgb, depth = _small_road(cam, off)
        dx = dx_pol(rgb, depth)
        assert dx_pol.last["n_valid"] > 50 and abs(dx) <= a         # metres of a 1:10 robot
        assert kappa_pol(rgb, depth) == pytest.approx(2 * dx / 0.5 ** 2, rel=1e-6)
        assert robot(rgb, depth) == pytest.approx(float(np.clip(math.atan(0.26 * 2 * dx / 0.25), -0.4, 0.4)))
        assert dx_pol.last["steer"] == pytest.approx(math.atan(ck["alpha"] * dx))
        dxs.append(dx)
    assert dxs[0] > dxs[2]                                          # offset left -> target right, and back
    # the camera 0.1 m ahead of the robot's rear axle: a gentler arc, 2dx / (L^2 + 2aL)
    ahead = Steerer.from_checkpoint(ck, depth="gt", output="curvature", camera_ahead_m=0.1)
    assert ahead(rgb, depth) == pytest.approx(2 * ahead.last["dx"] / (0.25 + 2 * 0.1 * 0.5), rel=1e-6)
    kappa_pol.for_vehicle(0.26, 0.1, max_steer_rad=0.3)
    kappa_pol.output = "steer"
    steer = kappa_pol(rgb, depth)
    assert steer == pytest.approx(float(np.clip(math.atan(0.26 * 2 * kappa_pol.last["dx"] / 0.35), -0.3, 0.3)))
    ck["camera_ahead_m"] = 0.1                                      # what train stores from labels.camera_ahead_m
    assert Steerer.from_checkpoint(ck, depth="gt").camera_ahead_m == 0.1
    with pytest.raises(CloudaugError, match="camera's distance ahead"):
        kappa_pol.for_vehicle(0.26, -0.1)
    with pytest.raises(CloudaugError, match="output must be one of"):
        Steerer.from_checkpoint(ck, depth="gt", output="angle")
    del ck["lookahead_m"]
    ck["dataset_config"]["labels"].pop("lookahead_m")
    with pytest.raises(CloudaugError, match="look-ahead"):
        Steerer.from_checkpoint(ck, depth="gt", output="curvature")
