#!/usr/bin/env python
"""Measure one training lever for ours (self-supervised depth) against the experiment's models.

    python scripts/lever_run.py --set '{"patience": 15}' --towns town01,town02 [--seeds 0,1,2]
        [--baseline-set '{"patience": 15}'] [--dataset-set '{"trajectories.yaw_deg": [-6, 6]}']
        [--epochs N] [--record-frames N] [--cache experiment_cache] [--json docs/results/lever_patience.json]
        [--jobs N]

Uses the cache of `cloudaug experiment --config datasets/paper.yaml --profile fast` (run it
first: the drive, the self-supervised depth network, the ours/selfsup dataset and the
baseline models come from there). Trains ours on the same dataset with the lever (the
profile's `train_overrides`), one model per seed, evaluates each on every start of the
towns, and compares with the baseline models (the same seeds without the lever), paired
start by start (cloudaug/stats.py). `--baseline-set` gives the baseline's own training
overrides; `--dataset-set` changes the lever's dataset (generate config values, e.g. heading
perturbations), `--epochs` its epochs (e.g. fewer over a dataset with more samples per frame),
`--record-frames` the length of its training drive (a longer drive of the same town,
with its own self-supervised depth network, which its models then drive with). `--jobs N`
trains and evaluates in N processes, as `cloudaug experiment --jobs` does (same results).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from cloudaug.experiment import PROFILES, Experiment, load_experiment_file
from cloudaug.config import flatten_config
from cloudaug.stats import bootstrap_summary, paired_difference


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", dest="overrides", required=True, help="TrainConfig fields as JSON")
    ap.add_argument("--baseline-set", default="{}", help="TrainConfig fields of the baseline as JSON")
    ap.add_argument("--dataset-set", default="{}", help="generate config values of the lever's dataset as JSON")
    ap.add_argument("--epochs", type=int, default=None, help="the lever's epochs (default: the profile's)")
    ap.add_argument("--record-frames", type=int, default=None, help="the lever's training drive length")
    ap.add_argument("--towns", default="town01,town02")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--config", default="datasets/paper.yaml")
    ap.add_argument("--cache", type=Path, default=Path("experiment_cache"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--jobs", type=int, default=1, help="processes that train and evaluate at once")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    towns = args.towns.split(",")
    values, _ = load_experiment_file(args.config)
    fast = PROFILES["fast"]
    base = Experiment(dataclasses.replace(fast, train_overrides=json.loads(args.baseline_set) or None),
                      flatten_config(values), args.cache)
    lever = Experiment(dataclasses.replace(fast, train_overrides=json.loads(args.overrides) or None,
                                           epochs=args.epochs or fast.epochs,
                                           record_frames=args.record_frames or fast.record_frames),
                       {**flatten_config(values), **json.loads(args.dataset_set)}, args.cache)
    datasets = {"baseline": base.dataset(base.record("train", 0.0), "ours", "selfsup"),
                "lever": lever.dataset(lever.record("train", 0.0), "ours", "selfsup")}
    from cloudaug.data import open_dataset
    depth_models = {}
    for name, ds in datasets.items():
        with open_dataset(ds) as r:
            depth_models[name] = r.meta.depth_model_path
    out: dict = {"lever": json.loads(args.overrides), "baseline_train": json.loads(args.baseline_set),
                 "lever_dataset": json.loads(args.dataset_set), "lever_epochs": lever.profile.epochs,
                 "lever_record_frames": lever.profile.record_frames,
                 "seeds": seeds, "datasets": {k: str(v) for k, v in datasets.items()}, "towns": {}}
    runs = (("baseline", base), ("lever", lever))
    for name, ex in runs:
        ex.prefetch([("train", (datasets[name], "ours-selfsup", s)) for s in seeds], args.jobs)
    models = {name: [ex.train(datasets[name], "ours-selfsup", s) for s in seeds] for name, ex in runs}
    evals = {(name, t): [(m, "selfsup", t, 0.0, depth_models[name]) for m in models[name]]
             for name, _ in runs for t in towns}
    for name, ex in runs:
        ex.prefetch([("evaluate", a) for t in towns for a in evals[(name, t)]], args.jobs)
    for t in towns:
        scores = {}
        for name, ex in runs:
            scores[name] = np.array([[e["ratio_on_lane"] for e in ex.evaluate(*a)["episodes"]] for a in evals[(name, t)]])
        out["towns"][t] = {"baseline": bootstrap_summary(scores["baseline"]), "lever": bootstrap_summary(scores["lever"]),
                           "lever_minus_baseline": paired_difference(scores["lever"], scores["baseline"])}
        print(t, json.dumps({k: (v["mean"], v.get("ci95")) if "mean" in v else v
                             for k, v in out["towns"][t].items()}), flush=True)
    text = json.dumps(out, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
