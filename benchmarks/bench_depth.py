"""Self-supervised depth on simulator drives: train, then measure on training and held-out frames.

    .venv/bin/python benchmarks/bench_depth.py --drive DRIVE_DIR [--drive ...] --profile default \
        --work /tmp/depth_bench --json out.json --figure docs/results/depth.png

A drive is a folder written by `cloudaug sim record` (frames/, intrinsics.json, gt/poses.txt,
gt/depth/). Frames in 10-frame blocks (i mod 50 >= 40, i.e. 20 %) are held out from training
entirely (neither target nor source), and metrics are reported separately for training and
held-out frames, within 20 m and within 80 m. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def load_drive(path: Path):
    from cloudaug.config import FramesConfig
    from cloudaug.depth.sources import read_depth_folder
    from cloudaug.io.frames import load_sequence
    seq = load_sequence(path, FramesConfig())
    T = np.loadtxt(path / "gt" / "poses.txt").reshape(-1, 3, 4)
    T_wc = np.tile(np.eye(4), (len(T), 1, 1))
    T_wc[:, :3, :] = T
    gt = read_depth_folder(path / "gt" / "depth", len(seq), seq.images.shape[1:3])
    return seq, T_wc, gt


def holdout_mask(n: int, period: int = 50, block: int = 10) -> np.ndarray:
    return (np.arange(n) % period) >= (period - block)


def figure(rows, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(rows), 4, figsize=(16, 1.35 * len(rows) + 0.4), squeeze=False)
    for r, (title, rgb, pred, gt) in enumerate(rows):
        valid = gt > 0
        err = np.where(valid, np.abs(pred - gt) / np.maximum(gt, 1e-3), np.nan)
        err[gt > 20] = np.nan
        ims = [(rgb, None, None, "RGB"), (np.clip(pred, 0, 40), "magma_r", (0, 40), "predicted depth (0-40 m)"),
               (np.where(valid, np.clip(gt, 0, 40), np.nan), "magma_r", (0, 40), "true depth (sky: invalid)"),
               (err, "inferno", (0, 0.3), "abs. rel. error within 20 m (0-0.3)")]
        for c, (im, cmap, lim, name) in enumerate(ims):
            ax = axes[r, c]
            if cmap is None:
                ax.imshow(im)
            else:
                ax.imshow(im, cmap=cmap, vmin=lim[0], vmax=lim[1])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=9)
            if c == 0:
                ax.set_ylabel(title, fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", action="append", required=True, type=Path)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("/tmp/depth_bench"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--no-holdout", action="store_true")
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from cloudaug.depth import depth_metrics, get_profile, train_depth

    prof = get_profile(args.profile, steps=args.steps)
    report = {"profile": prof.to_dict(), "threads": args.threads, "drives": {},
              "command": " ".join([Path(sys.executable).name, *sys.argv])}
    rows = []
    for drive in args.drive:
        seq, T_wc, gt = load_drive(drive)
        if args.frames:
            seq.images, T_wc, gt = seq.images[:args.frames], T_wc[:args.frames], gt[:args.frames]
        n = len(seq.images)
        hold = np.zeros(n, bool) if args.no_holdout else holdout_mask(n)
        t0 = time.perf_counter()
        tr = train_depth(seq.images, T_wc, seq.camera, prof, args.work / drive.name, exclude=hold,
                         progress=args.progress)
        t_pred = time.perf_counter()
        pred = tr.model.predict_batch(seq.images)
        pred_s = time.perf_counter() - t_pred
        t1 = time.perf_counter()
        tr.model.predict(seq.images[0])
        one = time.perf_counter() - t1
        res = {"frames": n, "held_out_frames": int(hold.sum()), "train": tr.info,
               "predict_ms_per_frame_batch": round(1e3 * pred_s / n, 1), "predict_ms_single": round(1e3 * one, 1),
               "wall_s_total": round(time.perf_counter() - t0, 1)}
        from cloudaug.depth import scale_check
        res["scale_check"] = {"predicted": scale_check(pred, T_wc, seq.camera, "camera_height"),
                              "true_depth": scale_check(gt, T_wc, seq.camera, "camera_height")}
        for name, sel in (("train_frames", ~hold), ("held_out_frames", hold)):
            if sel.any():
                res[name] = {f"within_{m}m": depth_metrics(pred[sel], gt[sel], max_depth=float(m)) for m in (20, 80)}
        report["drives"][drive.name] = res
        k = int(np.nonzero(hold)[0][len(np.nonzero(hold)[0]) // 2]) if hold.any() else n // 2
        rows.append((f"{drive.name}\nframe {k}" + (" (held out)" if hold[k] else ""), seq.images[k], pred[k], gt[k]))
        print(json.dumps({drive.name: {kk: res.get(kk) for kk in ("train_frames", "held_out_frames")}}), file=sys.stderr)
    if args.figure:
        figure(rows, args.figure)
        report["figure"] = str(args.figure)
    txt = json.dumps(report, indent=1)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(txt)
    print(txt)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
