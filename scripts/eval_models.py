#!/usr/bin/env python
"""Closed-loop ratio on lane of several trained models (one per training seed) with the
expert and straight drivers beside them, on any towns and traffic, with bootstrap intervals.

    python scripts/eval_models.py --models experiment_cache/models/ours-selfsup-*.pt \
        --depth-model experiment_cache/work/train-*/depth/depth_model.pt \
        --towns town01,town02 --traffic 10 --json docs/results/traffic_closed_loop.json

`--drop-moving` applies the moving-object filter at run time (cloudaug/moving.py, as
clouds.drop_moving) to models whose training clouds did not have it.
`--oracle-vehicle-mask` hands each model a perfect vehicle filter (no cloud point from a
pixel the simulator's instance mask gives to a vehicle): what a filter could buy at best.

Every model drives every unseen start of each town (`cloudaug.sim.evaluate`, self-supervised
depth, or the simulator's with `--depth gt`); the summary is the two-level bootstrap over models (seeds) and starts
(`cloudaug/stats.py`). The expert (pure pursuit of the route with its true pose) and
`straight` show what the towns and the traffic allow: with traffic a lateral controller
cannot brake, so collisions with cars ahead bound every policy, the expert's too.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from cloudaug.model import load_policy
from cloudaug.sim import build_town, evaluate
from cloudaug.sim.vehicle import VehicleParams, steer_for_vehicle
from cloudaug.stats import bootstrap_summary


class InstanceView:
    """The pinhole renderer that keeps each frame's vehicle pixels (the simulator's truth)."""

    def __init__(self, town):
        from cloudaug.sim.render import Renderer
        self.town, self.renderer, self.vehicles = town, Renderer(town), None

    def render(self, T_wc, boxes=None):
        rgb, depth, instances = self.renderer.render_traffic(T_wc, boxes)
        self.vehicles = instances > 0
        return rgb, depth


class WithoutVehicles:
    """A Steerer that gets no cloud point from the view's vehicle pixels."""

    def __init__(self, steerer, view: InstanceView):
        self.steerer, self.view, self.name = steerer, view, "without_vehicles"

    def reset(self):
        self.steerer.reset()

    def __call__(self, rgb, depth=None, T_wc=None):
        self.steerer.static = self.view.vehicles
        return self.steerer(rgb, depth, T_wc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", type=Path, nargs="+", required=True)
    ap.add_argument("--depth", choices=["selfsup", "gt"], default="selfsup", help="run-time depth")
    ap.add_argument("--depth-model", type=Path, default=None, help="the self-supervised network (--depth selfsup)")
    ap.add_argument("--towns", default="town01,town02")
    ap.add_argument("--steering", choices=["vehicle", "dataset"], default="vehicle",
                    help="Δx to steering: the simulated car's geometry (as `cloudaug experiment`) or the dataset's alpha")
    ap.add_argument("--traffic", type=int, default=0)
    ap.add_argument("--frames", type=int, default=135)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drop-moving", action="store_true",
                    help="the moving-object filter at run time whatever the model was trained with")
    ap.add_argument("--oracle-vehicle-mask", action="store_true",
                    help="no cloud point from the simulator's vehicle pixels (a perfect filter)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    if a.depth == "selfsup" and a.depth_model is None:
        ap.error("--depth selfsup needs --depth-model")
    out: dict = {"models": [str(m) for m in a.models], "depth": a.depth, "depth_model": str(a.depth_model),
                 "steering": a.steering, "traffic": a.traffic, "oracle_vehicle_mask": a.oracle_vehicle_mask,
                 "drop_moving": a.drop_moving,
                 "frames": a.frames, "seed": a.seed, "towns": {}}
    for town in a.towns.split(","):
        res: dict = {}
        for name in ("expert", "straight"):
            r = evaluate(name, town=town, frames=a.frames, seed=a.seed, traffic=a.traffic, keep_paths=False)
            res[name] = {"mean": r["ratio_on_lane"], "collisions": sum(e["collision"] for e in r["episodes"])}
        runs = []
        for m in a.models:
            policy = load_policy(m, depth=a.depth, depth_model=a.depth_model, seed=a.seed)
            if a.steering == "vehicle":
                steer_for_vehicle(policy, VehicleParams())
            if a.drop_moving:
                steerer: Any = policy
                steerer.clouds_cfg = dataclasses.replace(steerer.clouds_cfg, drop_moving=True)
            view = InstanceView(build_town(town)) if a.oracle_vehicle_mask else None
            driver: Any = WithoutVehicles(policy, view) if view else policy
            runs.append(evaluate(driver, town=view.town if view else town, frames=a.frames, seed=a.seed,
                                 traffic=a.traffic, keep_paths=False, view=view)["episodes"])
        res["models"] = {**bootstrap_summary(np.array([[e["ratio_on_lane"] for e in r] for r in runs])),
                         "collisions": [sum(e["collision"] for e in r) for r in runs],
                         "collisions_with_vehicles": [sum(bool(e.get("collision_vehicle")) for e in r) for r in runs]}
        out["towns"][town] = res
        print(town, json.dumps({k: v["mean"] for k, v in res.items()}), flush=True)
    text = json.dumps(out, indent=2)
    if a.json:
        a.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
