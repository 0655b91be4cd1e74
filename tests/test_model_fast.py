"""The fast training path of the PointNet (critical-point max pool) computes the same
function and gradient as the plain dense autograd path on the same weights."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from cloudaug.model.pointnet import PointNet, PointNetConfig, critical_max_pool

CFG = PointNetConfig(mlp=(16, 16, 32, 64), head=(32, 16), dropout=0.0)


def _pair(cfg=CFG):
    torch.manual_seed(0)
    fast = PointNet(cfg)
    dense = PointNet(cfg, critical_points=False)
    dense.load_state_dict(fast.state_dict())
    return fast, dense


def _clouds(b=3, n=300):
    g = torch.Generator().manual_seed(1)
    return torch.randn(b, n, 3, generator=g) * 5 + torch.tensor([0.0, 1.5, 10.0])


def _grads(model, x, bf16=False):
    model.train().zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(x)
    (out.float() ** 2).sum().backward()
    return out.detach().float(), [p.grad.clone() for p in model.parameters()]


@pytest.mark.parametrize("head_norm", [None, "batch"])   # the paper profile's head is BatchNorm
def test_critical_pool_equals_the_dense_max_and_its_gradient_fp32(head_norm):
    fast, dense = _pair(dataclasses.replace(CFG, head_norm=head_norm))
    x = _clouds()
    of, gf = _grads(fast, x)
    od, gd = _grads(dense, x)
    assert torch.allclose(of, od, atol=1e-6)
    for a, b in zip(gf, gd):
        assert torch.allclose(a, b, atol=1e-6 + 1e-4 * float(b.abs().max())), (a - b).abs().max()
    # the gradient is not trivially zero: the check above compares real numbers
    assert sum(float(g.abs().sum()) for g in gd) > 0


def test_paper_profile_uses_the_critical_path():
    from cloudaug.model.train import get_model_profile
    p = get_model_profile("paper")
    assert p.model.mlp == (64, 64, 64, 128, 1024) and p.model.head == (512, 256) and p.train.num_points == 4096
    assert p.train.critical_points and p.train.bf16 is None and PointNet(p.model).pointwise   # bf16 where native


def test_critical_pool_matches_within_bf16_tolerance():
    fast, dense = _pair()
    x = _clouds()
    of, gf = _grads(fast, x, bf16=True)
    od, gd = _grads(dense, x, bf16=True)
    assert torch.allclose(of, od, atol=2e-2 * float(od.abs().max()) + 1e-3)
    cos = [torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0) for a, b in zip(gf, gd)
           if b.abs().max() > 0]
    assert min(cos) > 0.98, cos


def test_critical_pool_is_chunk_independent_and_exact_without_autograd():
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.LayerNorm(8), torch.nn.ReLU())
    x = torch.randn(2, 101, 3)
    ref = mlp(x).amax(dim=1)
    for rows in (1, 7, 64, 10_000):                      # chunk boundaries everywhere
        with torch.no_grad():
            assert torch.allclose(critical_max_pool(mlp, x, rows), ref, atol=1e-6)
        assert torch.allclose(critical_max_pool(mlp, x, rows), ref, atol=1e-6)
    # the gradient flows to the argmax points of x only
    x.requires_grad_(True)
    critical_max_pool(mlp, x, 16).sum().backward()
    touched = (x.grad.abs().sum(-1) > 0).sum(dim=1)
    assert 0 < int(touched.max()) <= 8                   # at most one point per channel


def test_dense_path_is_used_where_the_mlp_is_not_per_point():
    assert PointNet(CFG).pointwise
    assert not PointNet(PointNetConfig(mlp=(8, 16), head=(8,), norm="batch")).pointwise
    assert not PointNet(PointNetConfig(mlp=(8, 16), head=(8,), input_transform=True)).pointwise
