#!/usr/bin/env python
"""Train a small steering regressor on a cloudaug dataset with a plain PyTorch loop.

This is what your own training code looks like: cloudaug is only the data source.

    python examples/train_external.py DATASET [--epochs 5] [--batch-size 32] [--workers 2]

DATASET is a cloudaug Zarr folder or HDF5 file (`cloudaug generate ... --out DATASET`).
The model sees a cloud (N x 3 points in the camera frame) and regresses dx, the lateral
offset of the look-ahead target; steering follows as atan(alpha * dx).
"""
from __future__ import annotations

import argparse
import json
import time

import torch
from torch import nn
from torch.utils.data import DataLoader

from cloudaug.data import ChunkShuffleSampler, CloudDataset


class TinyPointNet(nn.Module):
    """Shared per-point MLP, max pool, MLP head with a scaled tanh (|dx| <= max_dx)."""

    def __init__(self, width: int = 64, max_dx: float = 4.0):
        super().__init__()
        self.max_dx = max_dx
        self.point = nn.Sequential(nn.Linear(3, width), nn.ReLU(), nn.Linear(width, 2 * width), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(2 * width, width), nn.ReLU(), nn.Linear(width, 1))

    def forward(self, points: torch.Tensor) -> torch.Tensor:   # (B, N, 3) -> (B,)
        feat = self.point(points).max(dim=1).values
        return self.max_dx * torch.tanh(self.head(feat).squeeze(-1))


def run_epoch(model, loader, opt=None) -> tuple[float, int]:
    model.train(opt is not None)
    total, n = 0.0, 0
    with torch.set_grad_enabled(opt is not None):
        for batch in loader:
            pred = model(batch["points"])
            loss = nn.functional.mse_loss(pred, batch["dx"])
            if opt is not None:
                opt.zero_grad()
                loss.backward()
                opt.step()
            total += float(loss) * len(pred)
            n += len(pred)
    return total / max(n, 1), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    args = ap.parse_args()

    torch.manual_seed(args.seed)
    train = CloudDataset(args.dataset, split="train")
    val = CloudDataset(args.dataset, split="val")
    common = dict(batch_size=args.batch_size, num_workers=args.workers,
                  persistent_workers=args.workers > 0)
    # Shuffle by storage chunk: random enough for SGD, and each chunk is decoded once.
    train_loader = DataLoader(train, sampler=ChunkShuffleSampler(train, seed=args.seed), **common)
    val_loader = DataLoader(val, **common)

    model = TinyPointNet()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    hist = {"train_loss": [], "val_loss": []}
    seen = 0
    for epoch in range(args.epochs):
        t0 = time.perf_counter()
        tr, seen = run_epoch(model, train_loader, opt)
        va, _ = run_epoch(model, val_loader) if len(val) else (float("nan"), 0)
        hist["train_loss"].append(tr)
        hist["val_loss"].append(va)
        print(f"epoch {epoch + 1}/{args.epochs}: train mse {tr:.4f}  val mse {va:.4f}  "
              f"({seen / (time.perf_counter() - t0):.0f} samples/s)", flush=True)
    if args.json:
        print(json.dumps({"epochs": args.epochs, "train_size": len(train), "val_size": len(val),
                          "train_samples_per_epoch": seen, **hist}))


if __name__ == "__main__":
    main()
