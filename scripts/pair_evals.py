#!/usr/bin/env python
"""Two sets of `cloudaug sim eval --json` results, one file per training seed, paired start by start.

    python scripts/pair_evals.py 'DIR/dataset-*.town01.json' 'DIR/vehicle-*.town01.json' [--json OUT]

Each pattern's files, sorted by name, are the seeds of one setting (so name them by model
key or seed, the same in both sets). Prints the bootstrap summary of each setting (mean,
95 % interval, seed and start means; cloudaug/stats.py), the collisions, and the paired
difference B - A over the shared starts. Used where the same models were driven two ways
outside `cloudaug experiment` (e.g. the steering gain).
"""
from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np

from cloudaug.stats import bootstrap_summary, paired_difference


def load_set(pattern: str) -> tuple[list[str], np.ndarray, int]:
    files = sorted(glob.glob(pattern))
    if not files:
        raise SystemExit(f"error: no file matches {pattern}")
    runs = [json.loads(Path(f).read_text())["episodes"] for f in files]
    if len({len(r) for r in runs}) != 1:
        raise SystemExit(f"error: the files of {pattern} hold different numbers of episodes")
    ratios = np.array([[e["ratio_on_lane"] for e in r] for r in runs])
    return files, ratios, sum(bool(e.get("collision")) for r in runs for e in r)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", help="glob of setting A's files (one per seed)")
    ap.add_argument("b", help="glob of setting B's files, in the same seed order")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    out: dict = {}
    sets = {}
    for name, pattern in (("a", args.a), ("b", args.b)):
        files, ratios, collisions = load_set(pattern)
        sets[name] = ratios
        out[name] = {"files": files, "collisions": collisions, **bootstrap_summary(ratios)}
    if sets["a"].shape != sets["b"].shape:
        raise SystemExit(f"error: A has {sets['a'].shape} (seeds, starts), B {sets['b'].shape}")
    out["b_minus_a"] = paired_difference(sets["b"], sets["a"])
    text = json.dumps(out, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
