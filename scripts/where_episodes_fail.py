#!/usr/bin/env python
"""Where closed-loop episodes first leave their lane: per `sim eval --json` file, each
episode's `first_off_s` put next to what the route has there (the junction whose area it
is in, else the bend it is in, else the straight and the next bend), and a count per place
over all files.

    python scripts/where_episodes_fail.py EVAL.json [EVAL.json ...] [--town town01] [--json OUT]

Several models' failures at the same place point at the scene, not at one model's seed.
"""
from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np

from cloudaug.sim.town import build_town


def place(town, route_name: str, s: float) -> str:
    """A name for the stretch of route at arc length s."""
    r = town.route(route_name)
    p = r.point_at(np.array([s]))[0][:2]
    if bool(town.in_junction(p[None])[0]):
        j = min(town.junctions, key=lambda j: float(np.hypot(*(j.point - p))))
        return f"junction at ({j.point[0]:.0f}, {j.point[1]:.0f})"
    for k, b in enumerate(r.bends):
        b0, b1 = float(b[0]), float(b[1])
        if (s - b0) % r.length <= (b1 - b0) % r.length:
            return f"bend {k} ({b0:.0f}-{b1:.0f} m)"
    ahead = min(((float(b[0]) - s) % r.length, k) for k, b in enumerate(r.bends))
    return f"straight, {ahead[0]:.0f} m before bend {ahead[1]}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("evals", nargs="+", type=Path)
    ap.add_argument("--town", default=None, help="default: the town named in the first file")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    runs = [json.loads(f.read_text()) for f in a.evals]
    town = build_town(a.town or runs[0]["town"])
    out: dict = {"files": {}, "places": collections.Counter()}
    for f, run in zip(a.evals, runs):
        eps = []
        for e in run["episodes"]:
            if "first_off_s" not in e:
                raise SystemExit(f"{f}: episodes carry no first_off_s (an evaluation from before it was recorded)")
            if e["first_off_s"] is None:
                continue
            where = place(town, e["route"], e["first_off_s"])
            eps.append({"episode": e["episode"], "first_off_s": e["first_off_s"], "collision": e["collision"],
                        "place": where})
            out["places"][where] += 1
        out["files"][str(f)] = eps
        print(f"{f}: {len(eps)} of {len(run['episodes'])} episodes leave their lane")
        for x in eps:
            print(f"  #{x['episode']:<3} at {x['first_off_s']:7.1f} m  {'collision' if x['collision'] else 'off lane':9}  "
                  f"{x['place']}")
    print("per place, over all files:")
    for where, n in out["places"].most_common():
        print(f"  {n:3d}  {where}")
    if a.json:
        a.json.write_text(json.dumps({**out, "places": dict(out["places"].most_common())}, indent=2) + "\n")


if __name__ == "__main__":
    main()
