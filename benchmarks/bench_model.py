"""Throughput of the PointNet steering model on this machine; prints JSON.

For each profile (fast, paper) and variant (bf16 autocast on/off, LayerNorm/BatchNorm,
and the classic Conv1d+BatchNorm PointNet as a reference), it measures
  train_samples_per_s   forward + backward + Adam step, batch 16, median over runs
  infer_ms_per_cloud    one cloud (batch 1), eval mode, median over runs
and the Steerer's whole per-frame path (edge cloud from a 640x192 frame + resample + net).

    .venv/bin/python benchmarks/bench_model.py [--runs 5] [--steps 3] [--profiles fast,paper] [--quick]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np
import torch
from torch import nn

from cloudaug.model.pointnet import PointNet
from cloudaug.model.train import get_profile


class ConvPointNet(nn.Module):
    """Reference: the classic Conv1d(k=1) + BatchNorm PointNet over (B, C, N)."""

    def __init__(self, mlp, head):
        super().__init__()
        layers, c = [], 3
        for w in mlp:
            layers += [nn.Conv1d(c, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(True)]
            c = w
        self.feat = nn.Sequential(*layers)
        hl = []
        for w in head:
            hl += [nn.Linear(c, w, bias=False), nn.BatchNorm1d(w), nn.ReLU(True)]
            c = w
        self.head = nn.Sequential(*hl, nn.Linear(c, 1))

    def forward(self, x):
        single = x.dim() == 2
        if single:
            x = x[None]
        z = self.head(self.feat(x.transpose(1, 2)).amax(-1)).squeeze(-1)
        out = 3.0 * torch.tanh(z.float())
        return out[0] if single else out


CPU_TIMES: list[float] = []  # per-step process CPU seconds of the last _median_time call


def _median_time(fn, runs: int, steps: int) -> float:
    """Median wall seconds per call. Also records process CPU seconds per call in CPU_TIMES:
    on a shared machine, CPU time / threads estimates the uncontended wall time."""
    fn()  # warm-up
    ts, cs = [], []
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        for _ in range(steps):
            fn()
        ts.append((time.perf_counter() - t) / steps)
        cs.append((time.process_time() - c) / steps)
    CPU_TIMES[:] = [statistics.median(cs)]
    return statistics.median(ts)


def bench_variant(model: nn.Module, n_points: int, bf16: bool, runs: int, steps: int, batch: int = 16) -> dict:
    torch.manual_seed(0)
    x = torch.randn(batch, n_points, 3) * 5 + torch.tensor([0.0, 1.0, 10.0])
    y = torch.randn(batch)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    model.train()

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(x)
        loss = ((out.float() - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t_train = _median_time(step, runs, steps)
    c_train = CPU_TIMES[0] / torch.get_num_threads()
    model.eval()
    one = x[0]

    @torch.inference_mode()
    def infer():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            model(one)

    t_inf = _median_time(infer, runs, max(5, steps * 3))
    c_inf = CPU_TIMES[0] / torch.get_num_threads()
    return {"train_samples_per_s": round(batch / t_train, 2), "infer_ms_per_cloud": round(1000 * t_inf, 2),
            "train_samples_per_s_cpu_est": round(batch / c_train, 2), "infer_ms_per_cloud_cpu_est": round(1000 * c_inf, 2)}


def bench_steerer(profile: str, runs: int) -> dict:
    """Steerer per frame on a synthetic road frame: edges + back-projection + resample + net."""
    from cloudaug.config import CloudsConfig
    from cloudaug.geometry import Camera
    from cloudaug.model.steerer import Steerer

    cam = Camera.from_fov(640, 192, 90.0)
    p = get_profile(profile)
    st = Steerer(PointNet(p.model), CloudsConfig(), cam, 0.5, 0.6, p.train.num_points, depth_mode="gt",
                 threads=torch.get_num_threads())
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    y = (v - cam.cy) / cam.fy
    z = np.where(y > 1e-3, 1.5 / np.maximum(y, 1e-3), 60.0)
    x = (u - cam.cx) / cam.fx * z
    depth = z.astype(np.float32)
    rgb = np.full((cam.height, cam.width, 3), 90, np.uint8)
    rgb[(y > 1e-3) & ((np.abs(x - 1.75) < 0.12) | (np.abs(x + 1.75) < 0.12))] = 250
    t_total = _median_time(lambda: st(rgb, depth), runs, 3)
    t_cloud = _median_time(lambda: st.cloud(rgb, depth), runs, 3)
    return {"steerer_ms_per_frame": round(1000 * t_total, 2), "cloud_ms_per_frame": round(1000 * t_cloud, 2),
            "n_valid": int(st.last.get("n_valid", 0))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--profiles", default="fast,paper")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--quick", action="store_true", help="default variant only, 3 runs x 2 steps")
    ap.add_argument("--variants", default=None,
                    help="comma list (default: all): linear_layernorm_bf16, linear_layernorm_fp32, "
                         "linear_batchnorm_bf16, linear_batchnorm_fp32, conv1d_batchnorm_fp32")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.quick:
        a.runs, a.steps = 3, 2
    out = {"benchmark": "model", "torch": torch.__version__, "threads": torch.get_num_threads(),
           "cpu": platform.processor() or platform.machine(), "batch": 16, "runs": a.runs,
           "load_avg_1min_at_start": round(__import__("os").getloadavg()[0], 2), "profiles": {}}
    for name in a.profiles.split(","):
        p = get_profile(name)
        n = p.train.num_points
        res = {"num_points": n, "global_feature": p.model.mlp[-1], "variants": {}}
        variants = [("linear_layernorm_bf16", "layer", True)]
        if not a.quick:
            variants += [("linear_layernorm_fp32", "layer", False), ("linear_batchnorm_bf16", "batch", True),
                         ("linear_batchnorm_fp32", "batch", False), ("conv1d_batchnorm_fp32", None, False)]
        if a.variants:
            keep = set(a.variants.split(","))
            variants = [v for v in [("linear_layernorm_bf16", "layer", True), ("linear_layernorm_fp32", "layer", False),
                                    ("linear_batchnorm_bf16", "batch", True), ("linear_batchnorm_fp32", "batch", False),
                                    ("conv1d_batchnorm_fp32", None, False)] if v[0] in keep]
        for vname, norm, bf16 in variants:
            torch.manual_seed(0)
            if norm is None:
                m = ConvPointNet(p.model.mlp, p.model.head)
            else:
                import dataclasses
                m = PointNet(dataclasses.replace(p.model, norm=norm))
            res["variants"][vname] = bench_variant(m, n, bf16, a.runs, a.steps)
        if "linear_layernorm_bf16" in res["variants"]:
            res["default"] = {"variant": "linear_layernorm_bf16", **res["variants"]["linear_layernorm_bf16"]}
        res.update(bench_steerer(name, a.runs))
        out["profiles"][name] = res
    out["load_avg_1min_at_end"] = round(__import__("os").getloadavg()[0], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
