"""Speed of the PointNet steering model on this machine; prints JSON.

Throughput: for each profile (fast, paper) and variant (critical-point pooling on/off,
bf16 autocast on/off, LayerNorm/BatchNorm in the shared MLP and the head, and the classic
Conv1d+BatchNorm PointNet as the reference), it measures
  train_samples_per_s   forward + backward + Adam step, batch 16, median over runs
  infer_ms_per_cloud    one cloud (batch 1), eval mode, median over runs
  speedup_vs_conv1d     train_samples_per_s / the Conv1d+BN fp32 reference's (same run)
and the Steerer's whole per-frame path (edge cloud from a 640x192 frame + resample + net).

Training comparison (``--train DATASET``): trains the chosen variants with the profile's
recipe through ``train_pointnet`` (same data, same loop, same epochs, no early stop) for
each seed, and reports each run's best val loss, epoch samples/s (median over epochs),
wall time, and the speed-up of every variant over the Conv1d reference.

    .venv/bin/python benchmarks/bench_model.py [--runs 5] [--steps 3] [--profiles fast,paper] [--quick]
    .venv/bin/python benchmarks/bench_model.py --train /tmp/m/sample.zarr --profiles paper --epochs 6 \
        --seeds 0,1 --train-variants conv1d_bn_fp32,linear_ln_bnhead_bf16_critical --threads 1
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cloudaug.model.pointnet import PointNet, PointNetConfig
from cloudaug.model.train import get_model_profile


class ConvPointNet(PointNet):
    """Reference: the classic PointNet layout, Conv1d(k=1) + BatchNorm over (B, C, N) in the
    shared MLP and Linear + BatchNorm in the head, dense autograd, fp32. Same widths, input
    standardisation and a·tanh output as PointNet, so the trainer handles it alike."""

    def __init__(self, cfg: PointNetConfig):
        super().__init__(dataclasses.replace(cfg, norm="batch", head_norm="batch"), critical_points=False)
        layers, c = [], 3
        for w in cfg.mlp:
            layers += [nn.Conv1d(c, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(True)]
            c = w
        self.mlp1, self.mlp2 = nn.Sequential(*layers), nn.Identity()

    def global_feature(self, points: torch.Tensor) -> torch.Tensor:
        x = (points - self.in_mean) / self.in_std
        return self.mlp1(x.transpose(1, 2)).amax(-1)


# name -> (model overrides, bf16, critical points); norm None = ConvPointNet
VARIANTS = {
    "linear_ln_bnhead_bf16_critical": ({"norm": "layer", "head_norm": "batch"}, True, True),  # default with native bf16
    "linear_ln_bnhead_bf16_dense": ({"norm": "layer", "head_norm": "batch"}, True, False),    # same function
    "linear_ln_bnhead_fp32_critical": ({"norm": "layer", "head_norm": "batch"}, False, True),
    "linear_ln_bf16_critical": ({"norm": "layer", "head_norm": "layer"}, True, True),
    "linear_ln_bf16_dense": ({"norm": "layer", "head_norm": "layer"}, True, False),           # the old default
    "linear_ln_fp32_dense": ({"norm": "layer", "head_norm": "layer"}, False, False),
    "linear_bn_bf16_dense": ({"norm": "batch", "head_norm": "batch"}, True, False),
    "conv1d_bn_fp32": ({"norm": None}, False, False),                                         # the reference
}
DEFAULT_VARIANT = "linear_ln_bnhead_bf16_critical"
REFERENCE = "conv1d_bn_fp32"


def build(variant: str, cfg: PointNetConfig) -> PointNet:
    over, _, critical = VARIANTS[variant]
    if over["norm"] is None:
        return ConvPointNet(cfg)
    return PointNet(dataclasses.replace(cfg, **over), critical_points=critical)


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
    p = get_model_profile(profile)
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


def train_compare(dataset: str, profile: str, variants: list[str], seeds: list[int], epochs: int,
                  threads: int | None) -> dict:
    """Train each variant for each seed on ``dataset`` with the profile's recipe (fixed epochs)."""
    from cloudaug.model.train import train_pointnet

    runs: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for v in variants:
            mover, bf16, critical = VARIANTS[v]
            conv = mover["norm"] is None
            for seed in seeds:
                over = {"bf16": bf16, "critical_points": critical, "patience": epochs + 1}
                if threads:
                    over["threads"] = threads
                t0 = time.perf_counter()
                res = train_pointnet(dataset, Path(tmp) / f"{v}_{seed}.pt", profile=profile, epochs=epochs, seed=seed,
                                     model_overrides={"norm": "batch", "head_norm": "batch"} if conv else mover,
                                     train_overrides=over, model_factory=ConvPointNet if conv else None, progress=False,
                                     log=lambda s, v=v, seed=seed: print(f"[{v} seed {seed}] {s}", flush=True,
                                                                         file=sys.stderr))
                m = res.metrics
                runs.setdefault(v, []).append({
                    "seed": seed, "best_val_loss": round(m["val_loss"], 5), "best_epoch": m["best_epoch"],
                    "final_val_loss": round(m["history"][-1]["val_loss"], 5),
                    "val_mae_m": round(m["val_mae_m"], 4), "test_loss": round(m.get("test_loss", float("nan")), 5),
                    "train_samples_per_s": round(statistics.median(h["samples_per_s"] for h in m["history"]), 2),
                    "wall_s": round(time.perf_counter() - t0, 1)})
    return summarise({"dataset": dataset, "profile": profile, "epochs": epochs, "threads": threads, "runs": runs})


def summarise(out: dict) -> dict:
    """Per variant: mean best val loss, median epoch samples/s, mean wall; ratios to the reference."""
    out["summary"] = {}
    for v, rs in out["runs"].items():
        out["summary"][v] = {"best_val_loss_mean": round(statistics.mean(r["best_val_loss"] for r in rs), 5),
                             "train_samples_per_s_median": round(statistics.median(r["train_samples_per_s"] for r in rs), 2),
                             "wall_s_mean": round(statistics.mean(r["wall_s"] for r in rs), 1)}
    if REFERENCE in out["summary"]:
        ref = out["summary"][REFERENCE]
        for v, sm in out["summary"].items():
            sm["speedup_vs_conv1d"] = round(sm["train_samples_per_s_median"] / ref["train_samples_per_s_median"], 2)
            sm["val_loss_vs_conv1d"] = round(sm["best_val_loss_mean"] / ref["best_val_loss_mean"], 3)
    return out


def merge(paths: list[str]) -> dict:
    """One JSON from several --train runs (e.g. one per variant, to keep each run short)."""
    merged: dict = {"benchmark": "model", "merged_from": paths, "train_compare": {}, "runs_meta": []}
    for path in paths:
        d = json.loads(Path(path).read_text())
        merged["runs_meta"].append({k: d.get(k) for k in ("torch", "threads", "cpu", "load_avg_1min_at_start",
                                                           "load_avg_1min_at_end")})
        for prof, tc in d["train_compare"].items():
            m = merged["train_compare"].setdefault(prof, {k: tc[k] for k in ("dataset", "profile", "epochs")} | {"runs": {}})
            if (tc["dataset"], tc["epochs"]) != (m["dataset"], m["epochs"]):
                raise SystemExit(f"{path}: another dataset or epoch count than {paths[0]}")
            for v, rs in tc["runs"].items():
                m["runs"].setdefault(v, []).extend(rs)
    for m in merged["train_compare"].values():
        summarise(m)
    return merged


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--profiles", default="fast,paper")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--quick", action="store_true", help="default variant and the reference, 3 runs x 2 steps")
    ap.add_argument("--variants", default=None, help=f"comma list (default: all): {', '.join(VARIANTS)}")
    ap.add_argument("--no-steerer", action="store_true", help="skip the Steerer per-frame timing")
    ap.add_argument("--train", metavar="DATASET", default=None,
                    help="instead of throughput: train the --train-variants on DATASET and compare val losses")
    ap.add_argument("--train-variants", default=f"{REFERENCE},{DEFAULT_VARIANT}")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--json-out", default=None, help="also write the JSON to this file")
    ap.add_argument("--merge", nargs="+", metavar="JSON", default=None,
                    help="merge the JSON of several --train runs into one summary (nothing is measured)")
    a = ap.parse_args()
    if a.merge:
        text = json.dumps(merge(a.merge), indent=2)
        print(text)
        if a.json_out:
            Path(a.json_out).write_text(text + "\n")
        return
    if a.threads:
        torch.set_num_threads(a.threads)
    out = {"benchmark": "model", "torch": torch.__version__, "threads": torch.get_num_threads(),
           "cpu": platform.processor() or platform.machine(), "load_avg_1min_at_start": round(os.getloadavg()[0], 2)}
    if a.train:
        out["train_compare"] = {p: train_compare(a.train, p, a.train_variants.split(","),
                                                 [int(x) for x in a.seeds.split(",")], a.epochs, a.threads)
                                for p in a.profiles.split(",")}
    else:
        if a.quick:
            a.runs, a.steps = 3, 2
        names = a.variants.split(",") if a.variants else ([DEFAULT_VARIANT, REFERENCE] if a.quick else list(VARIANTS))
        out.update(batch=16, runs=a.runs, steps=a.steps, profiles={})
        for name in a.profiles.split(","):
            p = get_model_profile(name)
            res = {"num_points": p.train.num_points, "global_feature": p.model.mlp[-1], "variants": {}}
            for vname in names:
                torch.manual_seed(0)
                res["variants"][vname] = bench_variant(build(vname, p.model), p.train.num_points, VARIANTS[vname][1],
                                                       a.runs, a.steps)
            if REFERENCE in res["variants"]:
                ref = res["variants"][REFERENCE]["train_samples_per_s"]
                for r in res["variants"].values():
                    r["speedup_vs_conv1d"] = round(r["train_samples_per_s"] / ref, 2)
            if DEFAULT_VARIANT in res["variants"]:
                res["default"] = {"variant": DEFAULT_VARIANT, **res["variants"][DEFAULT_VARIANT]}
            if not a.no_steerer:
                res.update(bench_steerer(name, a.runs))
            out["profiles"][name] = res
    out["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    text = json.dumps(out, indent=2)
    print(text)
    if a.json_out:
        Path(a.json_out).write_text(text + "\n")


if __name__ == "__main__":
    main()
