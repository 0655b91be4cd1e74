"""PointNet, trainer, checkpoints and Steerer (cloudaug.model)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cloudaug import CloudaugError
from cloudaug.config import CloudsConfig, Config
from cloudaug.geometry import Camera
from cloudaug.model import (POINTNET_KIND, RGBCNN_KIND, PointNet, PointNetConfig, Steerer, load_checkpoint,
                            load_pointnet, load_policy, save_checkpoint, train_pointnet)
from cloudaug.model.train import subsample
from cloudaug.sim.analytic import LaneClouds

FAST = PointNetConfig(mlp=(16, 16, 32), head=(16,), dropout=0.0)


def _meta():
    cfg = Config()
    cam = Camera.from_fov(160, 48, 90.0)
    return {"config": cfg.to_dict(), "config_hash": cfg.hash(), "camera": cam.to_dict()}


SMALL = {"mlp": (32, 32, 64), "head": (32,)}


def _train(tmp_path, name="m.pt", seed=0, epochs=4, train_extra=None, **kw):
    return train_pointnet(LaneClouds(96, seed=1), tmp_path / name, profile="fast", val=LaneClouds(32, seed=2),
                          meta=_meta(), epochs=epochs, batch_size=16, seed=seed, progress=False, log=None,
                          model_overrides=SMALL,
                          train_overrides={"num_points": 128, "patience": 10, "lr": 3e-3, **(train_extra or {})}, **kw)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("pn"), epochs=6)


def test_pointnet_is_invariant_to_point_order():
    torch.manual_seed(0)
    for norm in ("batch", "layer"):
        m = PointNet(PointNetConfig(mlp=(16, 16, 32), head=(16,), norm=norm, dropout=0.0,
                                    input_transform=True, feature_transform=True, feature_transform_after=1)).eval()
        x = torch.randn(3, 200, 3) * 5
        perm = torch.randperm(200)
        with torch.no_grad():
            a, b = m(x), m(x[:, perm])
            c = m(torch.randn(3, 200, 3) * 5)
        assert torch.allclose(a, b, atol=1e-5)
        assert not torch.allclose(a, c, atol=1e-4)  # not trivially constant


def test_tanh_head_bounds_output_to_a():
    a = 2.5
    m = PointNet(PointNetConfig(mlp=(8, 16), head=(8,), dropout=0.0, out_scale=a)).eval()
    x = torch.randn(4, 50, 3) * 100
    with torch.no_grad():
        m.head[-1].weight.mul_(1000.0)
        assert torch.all(m(x).abs() <= a)
        m.head[-1].weight.zero_()
        m.head[-1].bias.fill_(50.0)
        assert torch.allclose(m(x), torch.full((4,), a), atol=1e-5)
        m.head[-1].bias.fill_(-50.0)
        assert torch.allclose(m(x), torch.full((4,), -a), atol=1e-5)
        m.head[-1].bias.fill_(0.1)
        assert torch.allclose(m(x), torch.full((4,), a * math.tanh(0.1)), atol=1e-5)
    assert m(x[0]).dim() == 0  # a single (N, 3) cloud


def test_output_bound_covers_the_training_labels():
    from cloudaug.model.train import auto_out_scale, train_labels
    assert auto_out_scale(np.array([0.5, -3.9]), 3.0) == 5.0  # 1.2 * 3.9 = 4.68 -> 5.0
    assert auto_out_scale(np.array([0.5, 1.0]), 3.0) == 1.5  # no car-sized floor
    assert auto_out_scale(None, 3.0) == 3.0
    ds = LaneClouds(10)
    assert np.allclose(train_labels(ds), -ds.s)


def test_subsample_keeps_points_of_the_cloud():
    x = torch.arange(2 * 10 * 3, dtype=torch.float32).reshape(2, 10, 3)
    s = subsample(x, 4, torch.Generator().manual_seed(0))
    assert s.shape == (2, 4, 3)
    for b in range(2):
        rows = {tuple(r.tolist()) for r in x[b]}
        assert all(tuple(r.tolist()) in rows for r in s[b])
        assert len({tuple(r.tolist()) for r in s[b]}) == 4  # without replacement
    assert subsample(x, 20, None) is x


def test_training_lowers_loss_and_writes_checkpoint(trained):
    m = trained.metrics
    var = float(np.var(-LaneClouds(32, seed=2).s))  # loss of predicting the mean
    assert m["val_loss"] < 0.3 * var, m
    assert m["history"][-1]["train_loss"] < m["history"][0]["train_loss"]
    assert m["val_mae_m"] > 0 and m["val_mae_steer_rad"] > 0
    ck = load_checkpoint(trained.path)
    assert ck["kind"] == POINTNET_KIND
    for key in ("model_config", "state_dict", "train_config", "config_hash", "clouds", "alpha", "metrics", "camera"):
        assert key in ck
    assert ck["config_hash"] == Config().hash()
    assert ck["clouds"]["max_depth"] == 20.0 and ck["alpha"] == 0.5
    model, _ = load_pointnet(trained.path)
    for k, v in trained.model.state_dict().items():
        assert torch.equal(v, model.state_dict()[k])


def test_training_is_deterministic_for_a_seed(tmp_path):
    a = _train(tmp_path, "a.pt", seed=3, epochs=2)
    b = _train(tmp_path, "b.pt", seed=3, epochs=2)
    c = _train(tmp_path, "c.pt", seed=4, epochs=2)
    sa, sb, sc = (load_checkpoint(r.path)["state_dict"] for r in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert a.metrics["val_loss"] == b.metrics["val_loss"]


@pytest.mark.parametrize("native, asked, used", [(False, None, False), (True, None, True), (False, True, True),
                                                 (True, False, False)])
def test_bf16_autocast_only_where_the_cpu_has_it_unless_asked(tmp_path, monkeypatch, native, asked, used):
    # emulated bf16 ran the fast profile 7.6x slower than fp32 on an AVX2 CPU: the default
    # follows the device, an explicit choice wins, and the checkpoint records what ran
    import cloudaug.model.train as tr
    monkeypatch.setattr(tr, "native_bf16", lambda device: native)
    seen = []
    real = tr._autocast
    monkeypatch.setattr(tr, "_autocast", lambda device, enabled: seen.append(enabled) or real(device, enabled))
    res = _train(tmp_path, epochs=1, train_extra={} if asked is None else {"bf16": asked})
    assert seen and set(seen) == {used}
    assert load_checkpoint(res.path)["train_config"]["bf16"] is used


def test_weight_ema_is_what_validation_and_the_checkpoint_use(tmp_path):
    """With a decay near 1 the average stays at the weights after the first optimiser step,
    i.e. next to the initial net (one Adam step moves a weight by about the learning rate),
    while the raw weights of the same run travel far: the checkpoint and the validated
    net must be the average, and a moderate decay must still learn."""
    from cloudaug.model.train import resolve_profile
    mcfg, _ = resolve_profile("fast", seed=3, model_overrides=SMALL)
    torch.manual_seed(3)
    init = PointNet(mcfg).state_dict()
    raw = _train(tmp_path, "raw.pt", seed=3, epochs=3)
    frozen = _train(tmp_path, "frozen.pt", seed=3, epochs=3, train_extra={"ema_decay": 0.99999})

    def moved(res):
        sd = load_checkpoint(res.path)["state_dict"]
        return max(float((sd[k] - init[k]).abs().max()) for k in init if k.endswith("weight"))
    assert moved(frozen) < 0.005 < 0.02 < moved(raw)      # lr 3e-3: 18 steps against one
    assert frozen.metrics["val_loss"] > 2 * raw.metrics["val_loss"]     # validated: the average, not the raw net
    learnt = _train(tmp_path, "ema.pt", seed=3, epochs=6, train_extra={"ema_decay": 0.9})
    var = float(np.var(-LaneClouds(32, seed=2).s))
    assert learnt.metrics["val_loss"] < 0.3 * var
    with pytest.raises(CloudaugError, match="ema_decay"):
        _train(tmp_path, "bad.pt", epochs=1, train_extra={"ema_decay": 1.0})


def test_checkpoint_of_another_kind_is_refused(tmp_path):
    p = tmp_path / "rgb.pt"
    save_checkpoint(p, {"kind": RGBCNN_KIND, "state_dict": {}})
    with pytest.raises(CloudaugError) as e:
        load_pointnet(p)
    msg = str(e.value)
    assert "\n" not in msg and "cloudaug-rgbcnn" in msg and "cloudaug-pointnet" in msg
    q = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, q)
    with pytest.raises(CloudaugError, match="not a cloudaug model checkpoint"):
        load_policy(q)
    r = tmp_path / "junk.pt"
    r.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CloudaugError, match="not a cloudaug model checkpoint"):
        load_pointnet(r)
    with pytest.raises(CloudaugError, match="no such model checkpoint"):
        load_pointnet(tmp_path / "missing.pt")


def _road_frame(cam: Camera, offset: float = 0.0):
    """Ground plane 1.5 m below the camera, two white lane lines at x = ±1.75 - offset."""
    H, W = cam.height, cam.width
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    y = (v - cam.cy) / cam.fy
    with np.errstate(divide="ignore"):
        z = np.where(y > 1e-3, 1.5 / y, 0.0)
    x = (u - cam.cx) / cam.fx * z
    depth = np.where((z > 0) & (z < 80), z, 60.0).astype(np.float32)  # far wall above the horizon
    rgb = np.full((H, W, 3), 90, np.uint8)
    lines = (z > 0) & ((np.abs(x - (1.75 - offset)) < 0.12) | (np.abs(x + 1.75 + offset) < 0.12))
    rgb[lines] = 250
    return rgb, depth


def test_steerer_on_a_road_frame_returns_a_bounded_command(trained):
    from cloudaug.clouds import frame_cloud

    steerer = load_policy(trained.path, depth="gt")
    assert isinstance(steerer, Steerer)
    cam = Camera.from_dict(load_checkpoint(trained.path)["camera"])
    for offset in (-1.0, 0.0, 1.0):
        rgb, depth = _road_frame(cam, offset)
        steer = steerer(rgb, depth, np.eye(4))
        assert math.isfinite(steer) and abs(steer) <= steerer.max_steer_rad
        assert steerer.last["n_valid"] == len(frame_cloud(depth, rgb, cam, CloudsConfig()))
        assert steerer.last["n_valid"] > 50
    pts, n = steerer.cloud(*_road_frame(cam))
    assert pts.shape == (128, 3) and np.all(pts[:, 2] <= 20.0)
    # a frame twice the size (same camera geometry) is resized to the training frame size
    rgb2, depth2 = _road_frame(cam.scaled(320, 96))
    assert math.isfinite(steerer(rgb2, depth2))
    # float RGB in [0, 1] is accepted
    assert math.isfinite(steerer(rgb.astype(np.float32) / 255.0, depth))


def test_steerer_static_pixels_give_no_cloud_point(trained):
    steerer = load_policy(trained.path, depth="gt")
    cam = Camera.from_dict(load_checkpoint(trained.path)["camera"])
    big = cam.scaled(2 * cam.width, 2 * cam.height)        # handed in at twice the training size
    rgb, depth = _road_frame(big)
    hood = np.zeros(depth.shape, bool)
    hood[int(0.75 * big.height):] = True                  # the bottom quarter: a hood
    steerer(rgb, depth)
    n_all = steerer.last["n_valid"]
    steerer.static = hood
    pts, n = steerer.cloud(rgb, depth)
    v = pts[:, 1] / pts[:, 2] * cam.fy + cam.cy            # rows at the training size
    assert 0 < n < n_all and v.max() < 0.75 * cam.height + 1
    steerer.static = hood[:-2]
    with pytest.raises(CloudaugError, match="static"):
        steerer.cloud(rgb, depth)


def test_steerer_clips_to_the_vehicle_limit_and_uses_depth_model(trained):
    ck = load_checkpoint(trained.path)
    steerer = Steerer.from_checkpoint(ck, depth="gt")
    with torch.no_grad():
        steerer.model.head[-1].weight.zero_()
        steerer.model.head[-1].bias.fill_(20.0)   # dx -> out_scale (2 m here): atan(0.5*2) > 0.6
    rgb, depth = _road_frame(steerer.camera)
    assert steerer(rgb, depth) == pytest.approx(0.6)
    assert steerer.last["dx"] == pytest.approx(steerer.model.cfg.out_scale)

    class FakeDepth:
        calls = 0

        def predict(self, img):
            FakeDepth.calls += 1
            return depth

    s2 = Steerer.from_checkpoint(ck, depth="selfsup", depth_model=FakeDepth())
    assert math.isfinite(s2(rgb, None)) and FakeDepth.calls == 1
    with pytest.raises(CloudaugError, match="needs a depth model"):
        Steerer.from_checkpoint(ck, depth="selfsup")
    with pytest.raises(CloudaugError, match="needs a depth map"):
        Steerer.from_checkpoint(ck, depth="gt")(rgb, None)
    blank = np.full_like(rgb, 100)  # no edges -> no points -> straight ahead
    assert Steerer.from_checkpoint(ck, depth="gt")(blank, depth) == 0.0


def test_steerer_on_a_simulator_frame(trained):
    pytest.importorskip("cloudaug.sim.render")
    from cloudaug.sim.render import Renderer
    from cloudaug.sim.town import Town
    from cloudaug.sim.vehicle import Vehicle, VehicleParams

    town = Town("town01")
    cam = Camera.from_fov(320, 96, 90.0)
    veh = Vehicle.on_route(town.route("loop_ccw"), 10.0, VehicleParams())
    T = veh.camera_pose()
    rgb, depth = Renderer(town, cam).render(T)
    steerer = load_policy(trained.path, depth="gt", camera=cam)
    steer = steerer(rgb, depth, T)
    assert math.isfinite(steer) and abs(steer) <= VehicleParams().max_steer
    assert steerer.last["n_valid"] > 100  # the road's edges are seen
    steerer.reset()
    assert steerer(rgb, depth, T) == steer  # re-seeded resampling: same command


def test_dataset_meta_keeps_a_camera_only_when_every_sequence_shares_it(tmp_path):
    from cloudaug.model.train import dataset_meta
    from cloudaug.shards import write_dataset
    from cloudaug.shards.synthetic import synthetic_content
    c = synthetic_content(num_frames=6, num_sequences=2, num_points=16)
    same = dataset_meta(write_dataset(tmp_path / "same.zarr", c))
    K = c.arrays["sequences/K"][0]
    assert same["camera"] is not None and np.allclose(Camera.from_dict(same["camera"]).K, K)
    c.arrays["sequences/K"] = c.arrays["sequences/K"].copy()
    c.arrays["sequences/K"][1, 0, 0] *= 1.5                     # a second camera with another focal length
    assert dataset_meta(write_dataset(tmp_path / "mixed.zarr", c))["camera"] is None
