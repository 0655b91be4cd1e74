#!/usr/bin/env python
"""Per-start ratio on lane of an experiment's cached evaluations beside the next bend of each
start (sign and radius of the loop_cw bend ahead), to see which bends a policy fails.

    python scripts/starts_by_bend.py EVALS_DIR TOWN [TOWN ...] [--config ours-selfsup]

EVALS_DIR is an experiment cache's evals/ folder (e.g. experiment_cache/evals); every
model of the configuration evaluated on TOWN with noise 0 gives one column. Sign -1 is a
right-hand bend (the starts lie on loop_cw), +1 a left-hand one.
"""
from __future__ import annotations

import argparse
import glob
import json

import numpy as np

from cloudaug.sim.town import build_town


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("evals")
    ap.add_argument("towns", nargs="+")
    ap.add_argument("--config", default="ours-selfsup")
    a = ap.parse_args()
    for town in a.towns:
        t = build_town(town)
        bends = t.routes["loop_cw"].bends
        starts = t.eval_starts()
        name = town.replace(":", "_").replace("=", "")
        files = sorted(glob.glob(f"{a.evals}/{a.config}-*-{name}-0.0-*.json"))
        if not files:
            raise SystemExit(f"no evaluations of {a.config} on {town} in {a.evals}")
        ratios = np.array([[e["ratio_on_lane"] for e in json.load(open(f))["episodes"]] for f in files])
        print(f"{town}: {len(files)} models; start, next bend (sign, radius m), ratio per model, mean")
        for i, st in enumerate(starts):
            _, _, sign, radius = bends[st.bend]
            print(f"  #{i:2d}  {sign:+.0f}  {radius:5.1f}  " + " ".join(f"{x:.2f}" for x in ratios[:, i])
                  + f"  {ratios[:, i].mean():.2f}")


if __name__ == "__main__":
    main()
