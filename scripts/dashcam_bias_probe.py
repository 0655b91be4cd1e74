#!/usr/bin/env python
"""Open-loop probe of a dash-cam model along a whole route: is its Δx biased to one side
in bends? (issue 16: which way the closed-loop failures lean)

    python scripts/dashcam_bias_probe.py MODEL.pt --work /tmp/dashcam [--town town01] [--route loop_cw] [--every 3]
        [--depth selfsup|gt]
    python scripts/dashcam_bias_probe.py MODEL.pt --pinhole-depth-model DEPTH.pt ...   # a pinhole model

The expert (pure pursuit on the lane centre) drives ROUTE of TOWN (town01) with the dash-cam's
dynamics; every EVERY-th frame the model, run as `sim eval --camera dashcam --depth selfsup`
runs it, predicts Δx from the dash-cam frame. The truth is the labels' Δx with the lane
centre as the reference: the point of the lane centre's camera path `lookahead_m` of path
ahead, in the camera's frame. Prints JSON: per kind of stretch (true Δx below -0.3 m: a
left bend, above 0.3 m: a right bend, else straight; straights again split by whether the
car is in a junction area or not) the frames, the mean true and predicted Δx, the mean
error (predicted - true; < 0: leans left) and the slope of predicted on true Δx (1: right
scale; below 1 a car steered by the right gain under-steers). `--depth gt` hands the model
the simulator's depth instead of its self-supervised network's; `--depth-scale F` multiplies
it by F (how far a global depth scale error moves the model's Δx).
`training_drive`: the same stretches over the model's own dataset, from its labels (per base
frame the median of dx + offset over the samples with no yaw: the reference's own Δx).
`--dataset-only` prints that alone.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cloudaug.commands.sim import _dashcam_eval, _load_policy, _town_choice
from cloudaug.labels import delta_x
from cloudaug.sim.render import DEFAULT_CAMERA, Renderer
from cloudaug.sim.vehicle import VehicleParams, expert_lap, lap_frames


STRETCHES = (("left bend", lambda t: t < -0.3), ("straight", lambda t: np.abs(t) <= 0.3),
             ("right bend", lambda t: t > 0.3))


def lane_centre_dx(route, s: float, lookahead_m: float, T_wc: np.ndarray, p: VehicleParams) -> float:
    """The labels' Δx with the lane centre as the reference: the point of the lane centre's
    camera path `lookahead_m` of path beyond arc length s, in the camera T_wc's frame."""
    ahead = s + lookahead_m
    h = route.heading_at(ahead)
    xy = route.point_at(ahead) + p.cam_forward * np.array([np.cos(h), np.sin(h)])
    return float(delta_x(T_wc, np.array([xy[0], xy[1], p.cam_height])))


def training_drive(model: Path) -> dict:
    """Share of the dataset's base frames per stretch and their mean reference Δx."""
    from cloudaug.data import open_dataset
    from cloudaug.model.checkpoint import load_checkpoint
    with open_dataset(load_checkpoint(model)["dataset"]["path"]) as r:
        fr, yaw, dx, off = (np.asarray(r[f"samples/{k}"]) for k in ("frame", "yaw", "dx", "offset"))
    m = yaw == 0
    frames = np.unique(fr[m])
    ref = np.array([np.median(dx[m & (fr == f)] + off[m & (fr == f)]) for f in frames])
    return {name: {"frames": int(sel(ref).sum()), "share": float(sel(ref).mean()),
                   "reference_dx": float(ref[sel(ref)].mean()) if sel(ref).any() else None}
            for name, sel in STRETCHES}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--work", type=Path, help="scripts/dashcam_results.py's work folder (the dash-cam's)")
    ap.add_argument("--pinhole-depth-model", type=Path, default=None,
                    help="instead of the dash-cam: the simulator's pinhole camera and this depth network "
                         "(a model of `cloudaug experiment`, whose drives are pinhole)")
    ap.add_argument("--town", default="town01", help="any simulator town (town01, seed:N, ...)")
    ap.add_argument("--route", default="loop_cw")
    ap.add_argument("--every", type=int, default=3, help="predict on every N-th frame")
    ap.add_argument("--depth", choices=("selfsup", "gt"), default="selfsup", help="depth the model sees")
    ap.add_argument("--depth-scale", type=float, default=1.0,
                    help="with --depth gt: the simulator's depth times this factor (a global depth scale error)")
    ap.add_argument("--dataset-only", action="store_true", help="only the training drive's stretches")
    a = ap.parse_args()
    if a.depth_scale != 1.0 and a.depth != "gt":
        ap.error("--depth-scale scales the simulator's depth: it needs --depth gt")
    if a.dataset_only:
        print(json.dumps({"model": str(a.model), "training_drive": training_drive(a.model)}, indent=2))
        return
    town = _town_choice(a.town)
    if a.pinhole_depth_model:
        pol = inner = _load_policy(str(a.model), a.depth, str(a.pinhole_depth_model))
        p, view = VehicleParams(), Renderer(town, DEFAULT_CAMERA)
    elif a.work:
        depth_model = a.work / "dashcam.zarr.work" / "depth" / "depth_model.pt"
        pol, kw = _dashcam_eval(town, _load_policy(str(a.model), a.depth, str(depth_model)), str(a.model),
                                "dashcam", a.work / "dashcam.yaml", None, None, 0)
        inner, p, view = pol.inner, kw["params"], kw["view"]
    else:
        ap.error("--work (dash-cam) or --pinhole-depth-model is needed")
    inner.output = "dx"
    L = float(inner.lookahead_m)
    route = town.route(a.route)
    if hasattr(view, "reset"):                       # the dash-cam's exposure track
        view.reset(0, lap_frames(route, p))
    inner.reset()
    true, pred, junction, hint = [], [], [], None
    for _, veh in expert_lap(route, p, a.every):
        T = veh.camera_pose()
        rgb, depth = view.render(T)
        seg, s, _ = route.project(np.array([[veh.state.x, veh.state.y]]), hint)
        hint = int(seg[0])
        true.append(lane_centre_dx(route, float(s[0]), L, T, p))
        pred.append(float(pol(rgb, depth * a.depth_scale if a.depth == "gt" else None, T)))
        junction.append(bool(town.in_junction(np.array([[veh.state.x, veh.state.y]]))[0]))
    t, q, jn = np.array(true), np.array(pred), np.array(junction)
    out: dict = {"model": str(a.model), "town": town.name, "route": a.route, "depth": a.depth, "depth_scale": a.depth_scale,
                 "frames": len(t), "lookahead_m": L,
                 "training_drive": training_drive(a.model)}
    straight = STRETCHES[1][1]
    for name, sel in STRETCHES + (("straight, junction", lambda t: straight(t) & jn),
                                  ("straight, no junction", lambda t: straight(t) & ~jn)):
        m = sel(t)
        if m.sum() < 3:
            continue
        slope = float(np.polyfit(t[m], q[m], 1)[0]) if np.ptp(t[m]) > 0.2 else None
        out[name] = {"frames": int(m.sum()), "true_dx": float(t[m].mean()), "pred_dx": float(q[m].mean()),
                     "mean_error": float((q[m] - t[m]).mean()), "mae": float(np.abs(q[m] - t[m]).mean()),
                     "slope": slope}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
