"""`cloudaug train DATASET --out MODEL.pt`: train the PointNet steering regressor (or, with
`--model rgbcnn`, the supervised RGB baseline on `sim record` folders)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import click

from cloudaug import CloudaugError


@click.command("train")
@click.argument("inputs", nargs=-1, required=True, metavar="DATASET")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="Checkpoint to write (best epoch).")
@click.option("--model", "model_kind", type=click.Choice(["pointnet", "rgbcnn"]), default="pointnet", show_default=True,
              help="pointnet: a cloudaug dataset; rgbcnn: the RGB baseline on one or more `sim record` folders.")
@click.option("--profile", type=click.Choice(["fast", "paper"]), default="fast", show_default=True,
              help="fast: narrow net, 1024 points, few epochs (CPU); paper: the paper's PointNet, 4096 points.")
@click.option("--epochs", type=int, default=None, help="Maximum epochs (default: the profile's).")
@click.option("--batch-size", type=int, default=None, help="Batch size (default: the profile's).")
@click.option("--lr", type=float, default=None, help="Adam learning rate (default: the profile's).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--patience", type=int, default=None, help="Early stopping: epochs without a better val loss.")
@click.option("--points", "num_points", type=int, default=None, help="Points per cloud fed to the net.")
@click.option("--bf16/--no-bf16", default=None, help="bf16 autocast (default: on where the CPU/GPU computes bf16 natively).")
@click.option("--mirror/--no-mirror", default=None, help="Mirror augmentation (x -> -x, label negated).")
@click.option("--scale-jitter", type=click.FloatRange(0, 0.5), default=None,
              help="Scale each training cloud by a factor in [1-j, 1+j] (the depth network's scale error).")
@click.option("--depth-noise", type=click.FloatRange(0, 0.5), default=None,
              help="Move each training point along its ray by 1 + N(0, sigma) (per-pixel depth error).")
@click.option("--side-cutout", type=click.FloatRange(0, 1), default=None,
              help="Probability that a training cloud loses one roadside over a band of depth (a junction mouth).")
@click.option("--roadside-shift", type=click.FloatRange(0, 1), default=None,
              help="Probability that a training cloud's roadside beyond the lane moves outward over a band of "
                   "depth (a parking bay, a shoulder) [default: the profile's, fast 0.5, paper 0].")
@click.option("--label-balance", type=click.FloatRange(0, None), default=None,
              help="Weight each sample's loss by its label's smoothed density to the power -B (0 = plain MSE).")
@click.option("--ema-decay", type=click.FloatRange(0, 1, max_open=True), default=None,
              help="Keep an exponential moving average of the weights per step (e.g. 0.998); validate and save it.")
@click.option("--workers", type=int, default=None, help="DataLoader workers (default 0).")
@click.option("--device", default=None, help="torch device (default cpu).")
@click.option("--threads", type=int, default=None,
              help="torch CPU threads (default: torch's; 1 can be faster on a busy CPU).")
@click.option("--json", "as_json", is_flag=True, help="Print the final metrics as JSON.")
@click.option("--quiet", is_flag=True, help="No progress bar or per-epoch lines.")
def train_cmd(inputs, out, model_kind, profile, epochs, batch_size, lr, seed, patience, num_points, bf16, mirror,
              scale_jitter, depth_noise, side_cutout, roadside_shift, label_balance, ema_decay, workers, device, threads,
              as_json, quiet):
    """Train a steering model on DATASET and write the best checkpoint to --out.

    Each epoch reports the validation loss (MSE of Δx, m²) and MAE (m and degrees of
    steering) on the dataset's val split; training stops early when the val loss has not
    improved for --patience epochs. The checkpoint keeps the dataset's config hash and
    clouds config, so `Steerer` / `cloudaug sim eval` preprocess frames identically.
    """
    log = None if (quiet or as_json) else (lambda s: click.echo(s, err=True))
    if model_kind == "rgbcnn":
        from cloudaug.model.baseline import train_rgb_baseline
        from cloudaug.model.checkpoint import load_checkpoint
        path = train_rgb_baseline(list(inputs), out, profile=profile, seed=seed, epochs=epochs,
                                  batch_size=batch_size, lr=lr, progress=not (quiet or as_json), log=log)
        metrics = load_checkpoint(path)["metrics"]
    else:
        if len(inputs) != 1:
            raise CloudaugError("train --model pointnet takes exactly one DATASET (merge datasets with 'cloudaug merge')")
        src = Path(inputs[0])
        if not src.exists():
            raise CloudaugError(f"{src}: no such dataset")
        from cloudaug.model.train import train_pointnet
        overrides = {k: v for k, v in {"patience": patience, "num_points": num_points, "bf16": bf16,
                                       "mirror": mirror, "scale_jitter": scale_jitter, "depth_noise": depth_noise,
                                       "side_cutout": side_cutout, "roadside_shift": roadside_shift,
                                       "label_balance": label_balance, "ema_decay": ema_decay,
                                       "workers": workers, "device": device,
                                       "threads": threads}.items() if v is not None}
        res = train_pointnet(src, out, profile=profile, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                             train_overrides=overrides, progress=not (quiet or as_json), log=log)
        path, metrics = res.path, res.metrics
    if as_json:
        click.echo(json.dumps({"checkpoint": str(path), "model": model_kind, "profile": profile,
                               **{k: v for k, v in metrics.items() if k != "history"}}, indent=2))
    else:
        parts = [f"best epoch {metrics['best_epoch']}/{metrics['epochs_run']}"]
        if "val_mae_m" in metrics:
            parts.append(f"val MAE {metrics['val_mae_m']:.3f} m ({math.degrees(metrics['val_mae_steer_rad']):.2f} deg)")
        if "val_mae_rad" in metrics:
            parts.append(f"val MAE {math.degrees(metrics['val_mae_rad']):.2f} deg")
        if "test_mae_m" in metrics:
            parts.append(f"test MAE {metrics['test_mae_m']:.3f} m")
        click.echo(f"wrote {path}: " + ", ".join(parts))
