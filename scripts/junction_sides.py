#!/usr/bin/env python
"""Which junction mouths a recording passes, and on which side of the road.

    python scripts/junction_sides.py TOWN [TOWN ...] [--routes loop_ccw,loop_cw] [--json OUT]

For every route, the T-junctions on it by distance from the route's default recording start
(`town.default_record_start`), each with the side its branch opens on: `near` (right, the
side of the car's lane in right-hand traffic) or `far` (left, across the oncoming lane). The
simulator's car records 0.5 m per frame (5 m/s, 0.1 s), so N frames pass the mouths within
N / 2 m and see those up to 20 m further. It is a way to choose a training drive that shows
mouths on the far side (docs/results/second_drive/README.md).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cloudaug.sim.town import build_town


def junction_sides(town_name: str, route_name: str) -> list[dict]:
    town = build_town(town_name)
    route = town.route(route_name)
    start = town.default_record_start(route_name)
    out = []
    for j in town.junctions:
        _, s, lat = route.project(j.point[None])
        if abs(float(lat[0])) > town.lane_width * 2:           # a junction of another road
            continue
        a, b = route.point_at(np.array([s[0], s[0] + 1.0]))[:, :2]
        heading = (b - a) / np.linalg.norm(b - a)
        left = np.array([-heading[1], heading[0]])
        out.append({"junction": [round(float(x), 1) for x in j.point],
                    "m_from_start": round(float((s[0] - start) % route.length), 1),
                    "side": "far" if float(j.n @ left) > 0 else "near"})
    return sorted(out, key=lambda r: r["m_from_start"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("towns", nargs="+")
    ap.add_argument("--routes", default="loop_ccw,loop_cw")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    res = {t: {r: junction_sides(t, r) for r in args.routes.split(",")} for t in args.towns}
    for t, routes in res.items():
        for r, rows in routes.items():
            print(f"{t} {r}: " + (", ".join(f"{x['side']} at {x['m_from_start']:.0f} m" for x in rows) or "no junctions"))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
