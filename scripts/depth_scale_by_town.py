#!/usr/bin/env python
"""How far off is a self-supervised depth network's scale in towns it never saw, and would the
road plane's height fix it? (issue 12: a per-frame scale from the camera height)

    python scripts/depth_scale_by_town.py DEPTH.pt [--model MODEL.pt] [--towns town01,town02,seed:1001]
        [--every 15] [--json OUT]

The expert drives each town's `loop_cw`; every EVERY-th frame the network predicts depth
(times the model's `depth_scale`, as the `Steerer` applies it). Per town: the median over
frames of median(true / predicted depth) within 20 m (1: the scale is right), and the scale
a per-frame road-plane fit would set, camera height / fitted height
(`cloudaug.depth.sources.camera_height_from_depth`), with its median per-frame disagreement
with the true scale.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from cloudaug.depth import DepthModel
from cloudaug.depth.sources import camera_height_from_depth
from cloudaug.sim.render import DEFAULT_CAMERA, Renderer
from cloudaug.sim.town import build_town
from cloudaug.sim.vehicle import VehicleParams, expert_lap


def town_scale(depth_model: DepthModel, town_name: str, depth_scale: float, every: int, max_depth: float) -> dict:
    town = build_town(town_name)
    p, view = VehicleParams(), Renderer(town, DEFAULT_CAMERA)
    route = town.route("loop_cw")
    true_scale, height_scale = [], []
    for i, veh in expert_lap(route, p, every):
        rgb, depth = view.render(veh.camera_pose())
        d = np.asarray(depth_model.predict(rgb), np.float32)
        if d.shape != depth.shape:
            d = cv2.resize(d, depth.shape[::-1], interpolation=cv2.INTER_NEAREST)
        d = d * np.float32(depth_scale)
        ok = np.isfinite(depth) & (depth > 0) & (depth < max_depth) & (d > 0)
        true_scale.append(float(np.median(depth[ok] / d[ok])))
        h = camera_height_from_depth(d, DEFAULT_CAMERA, seed=i)
        height_scale.append(np.nan if h is None else p.cam_height / h)
    t, h = np.array(true_scale), np.array(height_scale)
    return {"frames": len(t), "true_scale_median": float(np.median(t)),
            "true_scale_p10_p90": [float(np.percentile(t, 10)), float(np.percentile(t, 90))],
            "height_scale_median": float(np.nanmedian(h)), "height_found_share": float(np.isfinite(h).mean()),
            "height_vs_true_median_abs_pct": float(100 * np.nanmedian(np.abs(h / t - 1)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("depth_model", type=Path)
    ap.add_argument("--model", type=Path, default=None, help="a PointNet checkpoint: its depth_scale is applied")
    ap.add_argument("--towns", default="town01,town02,seed:1001,seed:1002,seed:1003,seed:1004:clutter=2")
    ap.add_argument("--every", type=int, default=15, help="every N-th frame of the loop")
    ap.add_argument("--max-depth", type=float, default=20.0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    scale = 1.0
    if a.model:
        from cloudaug.model.checkpoint import load_checkpoint
        scale = float(load_checkpoint(a.model).get("depth_scale", 1.0))
    dm = DepthModel.load(a.depth_model)
    out: dict = {"depth_model": str(a.depth_model), "model": str(a.model) if a.model else None,
                 "depth_scale": scale, "every": a.every, "max_depth_m": a.max_depth, "towns": {}}
    for name in a.towns.split(","):
        out["towns"][name] = town_scale(dm, name, scale, a.every, a.max_depth)
        print(name, json.dumps(out["towns"][name]), flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
