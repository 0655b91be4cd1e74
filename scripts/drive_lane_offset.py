#!/usr/bin/env python
"""How far a recorded drive's camera is from its route's lane centre, per kind of stretch.

    python scripts/drive_lane_offset.py DRIVE_DIR [--json]

DRIVE_DIR is a `cloudaug sim record` folder (gt/sim.json names the town and route; gt/poses.txt
the camera poses). Each frame's camera position is projected on the route's lane centre
(`Route.project`: signed lateral offset, + = left of the direction of travel); stretches by
the camera's heading change over the next 10 frames (above 0.15 rad left: a left bend, below
-0.15 rad: a right bend, else straight). A reference drive that cuts its bends teaches a policy
to cut them: this tells whether the labels' reference keeps to its lane.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cloudaug.io.posefiles import read_poses
from cloudaug.sim import build_town

AHEAD = 10          # frames over which the heading change is taken
BEND_RAD = 0.15


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("drive", type=Path)
    ap.add_argument("--json", action="store_true", help="print JSON instead of lines")
    a = ap.parse_args()
    sim = json.loads((a.drive / "gt" / "sim.json").read_text())
    T, _ = read_poses(a.drive / "gt" / "poses.txt")
    route = build_town(sim["town"]).route(sim["route"])
    hint, lateral = None, []
    for xy in T[:, :2, 3]:
        seg, _, lat = route.project(xy[None], hint)
        hint = int(seg[0])
        lateral.append(float(lat[0]))
    lat = np.array(lateral)
    fwd = T[:, :2, 2]                                   # the camera's optical axis on the ground plane
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    turn = np.r_[yaw[AHEAD:] - yaw[:-AHEAD], np.zeros(AHEAD)]
    out = {"drive": str(a.drive), "town": sim["town"], "route": sim["route"], "frames": len(lat),
           "mean_lateral_m": float(lat.mean())}
    for name, m in (("left bend", turn > BEND_RAD), ("straight", np.abs(turn) <= BEND_RAD),
                    ("right bend", turn < -BEND_RAD)):
        if m.any():
            p10, p90 = np.percentile(lat[m], [10, 90])
            out[name] = {"frames": int(m.sum()), "mean_lateral_m": float(lat[m].mean()),
                         "p10_m": float(p10), "p90_m": float(p90)}
    if a.json:
        print(json.dumps(out, indent=2))
        return
    for k, v in out.items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
