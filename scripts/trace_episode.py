#!/usr/bin/env python
"""One closed-loop dash-cam episode frame by frame (issue 16: how an episode leaves its lane).

    python scripts/trace_episode.py MODEL.pt --work /tmp/dashcam900 --start 2 [--frames 150] [--json OUT]
    python scripts/trace_episode.py expert --work /tmp/dashcam900 --start 2      # the expert, for comparison

Drives start START of town01 (Town.eval_starts, as `sim eval --camera dashcam --depth selfsup`
does, WORK being scripts/dashcam_results.py's) and records per frame: the arc length `s` on
the route, the rear axle's lateral offset from the lane centre (`lat_m`, + = left), the
heading error, the model's Δx (`pred_dx`) against the lane centre's (`true_dx`: the point of
the lane centre's camera path `lookahead_m` ahead, in the camera's frame:
scripts/dashcam_bias_probe.py's `lane_centre_dx`), the steering command and whether the footprint is on lane.
Prints a summary: where the episode first left its lane, and the first frame (and its s)
where the model's Δx and the lane centre's differ by more than 0.3 m.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cloudaug.commands.sim import _dashcam_eval, _load_policy, _town_choice
from cloudaug.sim.dashcam import load_dashcam_config
from cloudaug.sim.vehicle import PurePursuit, Vehicle
from dashcam_bias_probe import lane_centre_dx  # noqa: E402  (the probe's truth, beside this script)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model", help="a PointNet checkpoint, or 'expert'")
    ap.add_argument("--work", type=Path, required=True, help="scripts/dashcam_results.py's work folder")
    ap.add_argument("--start", type=int, required=True, help="index into the town's evaluation starts")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--lookahead", type=float, default=5.0, help="for the expert: the labels' look-ahead (m)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    town = _town_choice("town01")
    st = town.eval_starts()[a.start]
    route = town.route(st.route)
    if a.model == "expert":
        pol, inner, view = None, None, None
        p = load_dashcam_config(a.work / "dashcam.yaml").vehicle()
        expert, L = PurePursuit(route, p), float(a.lookahead)
    else:
        depth_model = a.work / "dashcam.zarr.work" / "depth" / "depth_model.pt"
        pol, kw = _dashcam_eval(town, _load_policy(a.model, "selfsup", str(depth_model)), a.model, "dashcam",
                                a.work / "dashcam.yaml", None, None, 0)
        inner, p, view = pol.inner, kw["params"], kw["view"]
        view.reset(a.start, a.frames)
        inner.reset()
        L = float(inner.lookahead_m)
    veh = Vehicle.on_route(route, st.s, p)
    rows, hint = [], None
    for i in range(a.frames):
        T = veh.camera_pose()
        seg, s, lat = route.project(np.array([[veh.state.x, veh.state.y]]), hint)
        hint = int(seg[0])
        true_dx = lane_centre_dx(route, float(s[0]), L, T, p)
        if pol is None:
            cmd, pred = expert(veh.state), None
        else:
            rgb, _ = view.render(T)
            cmd = float(pol(rgb, None, T))
            pred = round(float(inner.last["dx"]), 3)
        yaw_err = float(np.degrees(np.angle(np.exp(1j * (veh.state.yaw - route.heading_at(float(s[0])))))))
        rows.append({"frame": i, "s": round(float(s[0]), 2), "lat_m": round(float(lat[0]), 3),
                     "yaw_err_deg": round(yaw_err, 2), "true_dx": round(true_dx, 3), "pred_dx": pred,
                     "steer": round(float(cmd), 4), "on_lane": bool(town.on_lane(veh.footprint(), veh.state.yaw))})
        veh.step(cmd)
    off = next((r for r in rows if not r["on_lane"]), None)
    wrong = next((r for r in rows if r["pred_dx"] is not None and abs(r["pred_dx"] - r["true_dx"]) > 0.3), None)
    bend = next(((float(b[0]), float(b[1]), int(b[2]), float(b[3])) for b in route.bends
                 if float(b[0]) >= st.s - 1e-6), None)
    out = {"model": a.model, "start": a.start, "route": st.route, "start_s": round(st.s, 2),
           "next_bend": None if bend is None else {"s": [round(bend[0], 2), round(bend[1], 2)],
                                                  "left": bend[2] > 0, "radius_m": bend[3]},
           "first_off_lane": off and {k: off[k] for k in ("frame", "s", "lat_m")},
           "first_dx_error_over_0.3m": wrong and {k: wrong[k] for k in ("frame", "s", "true_dx", "pred_dx")},
           "max_abs_lat_m": max(abs(r["lat_m"]) for r in rows), "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(out))
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}, indent=2))


if __name__ == "__main__":
    main()
