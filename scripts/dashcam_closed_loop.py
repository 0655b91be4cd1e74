#!/usr/bin/env python
"""Issue 16, closed loop: a PointNet trained on the dash-cam dataset drives from dash-cam
frames → docs/results/dashcam_closed_loop.{md,json}, and `ratio_on_lane` in dashcam.json.

    python scripts/dashcam_closed_loop.py --work /tmp/dashcam [--seeds 0,1,2] [--towns town01,town02]
        [--set trajectories.yaw_deg=[-6,6]] [--steering dataset,vehicle] [--epochs 15] [--results DIR]
        [--variant NAME] [--train-arg=--side-cutout=0.5] [--merge-with OTHER.zarr] [--jobs 2]

Needs WORK from `scripts/dashcam_results.py` (the recording WORK/rec, the dataset's work
folder WORK/dashcam.zarr.work with its poses and self-supervised depth network). Then:
1. `cloudaug generate` the dash-cam drive again into WORK/closed_loop.zarr with the same
   settings plus `--set` ones, reusing the work folder (no SfM or depth training again);
2. `cloudaug train --profile fast` one PointNet per seed (15 epochs unless --epochs, patience
   as many);
3. `cloudaug sim eval MODEL --camera dashcam --depth selfsup` on every unseen start of each
   town: the policy gets distorted frames with hood, exposure drift, noise and blur at 30 fps
   and undistorts them with the lens the dataset estimated; `--steering` as in sim eval (each
   mode listed is a row; dashcam.json takes the last): `dataset` steers atan(α·Δx) with the
   dataset's α, `vehicle` atan(W·κ) for the simulated car, whose camera sits 1.25 m ahead of
   its rear axle.

`--variant NAME` is an experiment beside the dataset's own figure: its dataset, models and
evaluations are WORK/closed_loop-NAME*, its page dashcam_closed_loop-NAME.{md,json}, and
dashcam.json keeps its ratio_on_lane; a variant with the `--set`s of that figure trains on its
dataset WORK/closed_loop.zarr (`--train-arg` passes an option to `cloudaug train`). `--jobs N`
runs N trainings or evaluations at once (each on one thread with OMP_NUM_THREADS=1).
`--merge-with OTHER.zarr` (with --variant) trains on that dataset merged with other drives'
(`cloudaug merge`, WORK/closed_loop-NAME.merged.zarr); the evaluation keeps the recording's lens
and hood (written beside it as closed_loop-NAME.lens.json / .hood.png).
"""
from __future__ import annotations

import argparse
import json
import subprocess
from concurrent.futures import ThreadPoolExecutor
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "cloudaug.cli"]


def run(cmd: list[str], capture: bool = False) -> str:
    print("+ cloudaug", " ".join(cmd[3:]), flush=True)
    res = subprocess.run(cmd, check=True, text=True, stdout=subprocess.PIPE if capture else None)
    return res.stdout if capture else ""


def run_all(jobs: list[tuple[list[str], Path | None]], workers: int) -> None:
    """Run the commands, `workers` at a time; a command with a path writes its stdout there."""
    def one(job: tuple[list[str], Path | None]) -> None:
        cmd, to = job
        text = run(cmd, capture=to is not None)
        if to is not None:
            to.write_text(text)
    with ThreadPoolExecutor(max(1, workers)) as pool:
        list(pool.map(one, jobs))          # list(): re-raises a failed command's error


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--towns", default="town01,town02")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra generate --set values")
    ap.add_argument("--train-arg", dest="train_args", action="append", default=[],
                    help="extra cloudaug train argument, e.g. --train-arg=--side-cutout=0.5")
    ap.add_argument("--merge-with", action="append", default=[], type=Path,
                    help="with --variant: train on the dataset merged with this one (another drive's)")
    ap.add_argument("--steering", default="vehicle", help="sim eval --steering modes, comma-separated")
    ap.add_argument("--epochs", type=int, default=15, help="training epochs (patience: all of them)")
    ap.add_argument("--results", type=Path, default=ROOT / "docs" / "results",
                    help="folder of WORK's dashcam.json (scripts/dashcam_results.py --results); the outputs go there")
    ap.add_argument("--variant", default="", help="name of an experiment beside the dataset's own figure")
    ap.add_argument("--jobs", type=int, default=1, help="trainings / evaluations run at once")
    a = ap.parse_args()
    work, rec, res = a.work, a.work / "rec", a.results
    details = json.loads((res / "dashcam.json").read_text())["details"]
    if details["work"] != str(work):
        sys.exit(f"{res / 'dashcam.json'} describes the recording in {details['work']}, not {work}")
    old = details["commands"]["generate"]
    sets = [s.split(" ")[0] for s in old.split("--set ")[1:]] + a.sets
    tag = f"closed_loop-{a.variant}" if a.variant else "closed_loop"
    base = res / "dashcam_closed_loop.json"       # a variant of training only reuses the figure's dataset
    same_data = bool(a.variant) and base.exists() and json.loads(base.read_text())["sets"] == sets
    ds = work / ("closed_loop.zarr" if same_data else f"{tag}.zarr")
    gen = CLI + ["generate", str(rec / "drive.mp4"), "--out", str(ds), "--work", str(work / "dashcam.zarr.work"),
                 "--fov", "100", "--size", "640x360", "--overwrite", "--quiet"] + [x for s in sets for x in ("--set", s)]
    if not ds.exists():
        run(gen)
    depth_model = work / "dashcam.zarr.work" / "depth" / "depth_model.pt"
    cmds = {"generate": " ".join(["cloudaug"] + gen[3:])}
    ev_lens: list[str] = []
    if a.merge_with:
        if not a.variant:
            sys.exit("--merge-with needs --variant (the figure's own dataset stays as it is)")
        merged = work / f"{tag}.merged.zarr"
        merge = CLI + ["merge", str(ds), *map(str, a.merge_with), "--out", str(merged)]
        cmds["merge"] = " ".join(["cloudaug"] + merge[3:])
        if not merged.exists():
            run(merge)
        ev_lens = eval_camera_files(ds, work / tag)
        ds = merged
    out: dict = {"dataset": str(ds), "sets": sets, "seeds": [int(s) for s in a.seeds.split(",")], "towns": {},
                 "steering": a.steering.split(",")}
    models, trainings = [], []
    for seed in out["seeds"]:
        model = work / f"{tag}-seed{seed}.pt"
        partial = model.with_name(model.stem + ".training.pt")     # the trainer saves its best so far as it goes:
        train = CLI + ["train", str(ds), "--out", str(partial), "--profile", "fast", "--epochs", str(a.epochs),
                       "--patience", str(a.epochs), "--seed", str(seed), "--quiet"] + a.train_args
        cmds["train"] = " ".join(["cloudaug"] + train[3:]).replace(str(partial), str(model))
        if not model.exists():
            trainings.append((train, None))
        models.append(model)
    run_all(trainings, a.jobs)
    for model in models:
        partial = model.with_name(model.stem + ".training.pt")
        if not model.exists():
            partial.replace(model)                                 # ... only a finished model takes the name
    from cloudaug.model.checkpoint import load_checkpoint
    out["models"] = {}
    for model in models:      # what training did (a model stopped early says so: "partial")
        m = load_checkpoint(model).get("metrics", {})
        out["models"][model.name] = {"epochs_run": len(m.get("history", [])), "best_epoch": m.get("best_epoch"),
                                     "partial": bool(m.get("partial", False)),
                                     "val_mae_m": min((h["val_mae_m"] for h in m.get("history", [])), default=None)}
    from cloudaug.stats import bootstrap_summary

    def eval_file(model: Path, town: str, steering: str) -> Path:
        return model.with_suffix(f".{town}.json" if steering == "dataset" else f".{town}.{steering}.json")
    evals = []
    for town in a.towns.split(","):
        for steering in out["steering"]:
            for model in models:
                ev = CLI + ["sim", "eval", str(model), "--town", town, "--camera", "dashcam", "--dashcam-config",
                            str(work / "dashcam.yaml"), "--depth", "selfsup", "--depth-model", str(depth_model),
                            "--steering", steering, "--json"] + ev_lens
                cmds["eval"] = " ".join(["cloudaug"] + ev[3:])
                if not eval_file(model, town, steering).exists():
                    evals.append((ev, eval_file(model, town, steering)))
    run_all(evals, a.jobs)
    for town in a.towns.split(","):
        for steering in out["steering"]:
            per_seed = [[e["ratio_on_lane"] for e in json.loads(eval_file(m, town, steering).read_text())["episodes"]]
                        for m in models]
            out["towns"].setdefault(town, {})[steering] = bootstrap_summary(np.array(per_seed))
            x = out["towns"][town][steering]
            print(town, steering, x["mean"], x["ci95"], flush=True)
    out["commands"] = cmds
    page = f"dashcam_closed_loop-{a.variant}" if a.variant else "dashcam_closed_loop"
    (res / f"{page}.json").write_text(json.dumps(out, indent=2) + "\n")
    if not a.variant:
        write_headline(res, out)
    write_page(res / f"{page}.md", a, work, details, cmds, out)


def eval_camera_files(ds: Path, stem: Path) -> list[str]:
    """sim eval arguments that undistort with the lens and mask the hood of dataset `ds`
    (the evaluated dash-cam's drive): a merged dataset's report holds one per drive."""
    import cv2

    from cloudaug.sim.dashcam import dataset_lens, dataset_static_mask
    lens, hood = dataset_lens(ds), dataset_static_mask(ds)
    if lens is None or hood is None:
        sys.exit(f"{ds}: its quality report holds no lens or static mask")
    lens_file, hood_file = stem.with_suffix(".lens.json"), stem.with_suffix(".hood.png")
    lens_file.write_text(json.dumps(lens.to_dict(), indent=2) + "\n")
    cv2.imwrite(str(hood_file), hood.astype(np.uint8) * 255)
    return ["--lens", str(lens_file), "--hood-mask", str(hood_file)]


def write_headline(res: Path, out: dict) -> None:
    """dashcam.json's one figure: the mean over the towns' starts and seeds (and dashcam.md again)."""
    dash = json.loads((res / "dashcam.json").read_text())
    last = out["steering"][-1]
    dash["ratio_on_lane"] = float(np.mean([x[last]["mean"] for x in out["towns"].values()]))
    dash["details"]["ratio_on_lane"] = {"towns": {t: x[last]["mean"] for t, x in out["towns"].items()},
                                        "seeds": out["seeds"], "steering": last, "from": "dashcam_closed_loop.json"}
    (res / "dashcam.json").write_text(json.dumps(dash, indent=2, default=float) + "\n")
    from dashcam_results import write_md      # this script's folder is on sys.path
    write_md(dash, res)


def write_page(page: Path, a, work: Path, details: dict, cmds: dict, out: dict) -> None:
    res_arg = "" if a.results.resolve() == (ROOT / "docs" / "results").resolve() else f" --results {a.results}"
    extra = ((f" --variant {a.variant}" if a.variant else "") + "".join(f" --train-arg={t}" for t in a.train_args)
             + "".join(f" --merge-with {m}" for m in a.merge_with)
             + (f" --jobs {a.jobs}" if a.jobs > 1 else ""))
    rows = "\n".join(f"| {t} | {m} | {x['mean']:.3f} [{x['ci95'][0]:.2f}, {x['ci95'][1]:.2f}] | "
                     + " ".join(f"{v:.2f}" for v in x["starts"]) + " | " + " ".join(f"{v:.3f}" for v in x["seeds"])
                     + " |" for t, by in out["towns"].items() for m, x in by.items())
    merge_line = "\n    " + cmds["merge"] if "merge" in cmds else ""
    page.write_text(f"""# Dash-cam closed loop (issue 16)

Made by `OMP_NUM_THREADS=1 python scripts/dashcam_closed_loop.py --work {work} --seeds {a.seeds} --towns {a.towns}
--steering {a.steering} --epochs {a.epochs}{"".join(f" --set {s}" for s in a.sets)}{res_arg}{extra}`, which ran:

    {cmds['generate']}{merge_line}
    {cmds['train']}        # one per seed
    {cmds['eval']}         # per model, town and steering

The dataset is the one of `dashcam.md` ({details['frames']} frames of 30-fps dash-cam video of town01, no
intrinsics.json, self-calibrated lens, automatic hood mask, COLMAP poses, self-supervised
depth), synthesised again with the settings above. The policy drives from dash-cam frames
(distorted, hood, exposure drift, noise, motion blur, 30 fps) and undistorts them with the
lens the dataset estimated; depth from the dataset's self-supervised network; the hood and
the blank border give no cloud point (the Steerer's static mask), as in the training clouds. Ratio on lane
over every unseen start, mean over seeds and starts with the two-level bootstrap 95 % interval.
Steering: `dataset` turns the predicted Δx into δ = atan(α·Δx) with the dataset's α = 2W/L²
(`labels.wheelbase_m=2.5`, the camera taken for the rear axle); `vehicle` into atan(W·κ),
κ = 2Δx/(L² + 2aL), for the simulated car whose camera sits a = 1.25 m ahead of its rear
axle: the same models, 1.5x less steering per metre of Δx. With the camera taken for the
axle a car steered by its own true labels cuts a 10 m bend by 0.5 m, with a counted by 0.07 m
(tests/test_labels.py).

| town | steering | ratio on lane | per start (mean over seeds) | per seed |
|---|---|---|---|---|
{rows}

Training (from each checkpoint): {"; ".join(f"{k}: {v['epochs_run']} epochs run, best epoch {v['best_epoch']}, "
                                           f"val MAE {v['val_mae_m']:.3f} m" + (" (stopped before the last epoch)"
                                           if v["partial"] else "") for k, v in out["models"].items())}.
""")


if __name__ == "__main__":
    main()
