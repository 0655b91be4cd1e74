#!/usr/bin/env python
"""Why does a self-supervised-depth policy leave its lane on some starts? Per episode:
depth error against the simulator's depth and how much the PointNet's Δx depends on it.

    python scripts/diagnose_episodes.py --model experiment_cache/models/ours-selfsup-*.pt \
        --depth-model experiment_cache/work/train-*/depth/depth_model.pt [--town town01]

Drives every evaluation start closed loop with the self-supervised policy (as `sim eval`
and `cloudaug experiment` do) and, at each frame, also builds the cloud from the true
depth. Prints JSON per episode: ratio on lane; median AbsRel of the predicted depth
within max_depth over all pixels and over the edge pixels the cloud keeps; the spread of
Δx over re-drawn point subsets of the same cloud; and |Δx(self-supervised cloud) −
Δx(true-depth cloud)| for the same frame and model; and the label's own error: Δx
predicted against the true Δx of the start's route (its lane centre `--lookahead` m along
the path ahead, in the camera frame) at the first frame (on the lane centre, heading along
it) and over the frames within 1 m of that lane centre, with their largest heading error
against the lane.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cloudaug.clouds import edge_mask, frame_cloud, resample
from cloudaug.model import load_policy
from cloudaug.sim import evaluate


class DiagnosedPolicy:
    """The self-supervised Steerer, steering as usual, recording per-frame diagnostics."""

    def __init__(self, policy, redraws: int, seed: int, town, lookahead: float):
        self.policy = policy
        self.redraws = redraws
        self.rng = np.random.default_rng(seed)
        self.town = town
        self.lookahead = lookahead
        self.episodes: list[list[tuple]] = []

    def reset(self):
        starts = self.town.eval_starts()
        self.route = self.town.route(starts[len(self.episodes) % len(starts)].route)
        self.hint = None
        self.episodes.append([])

    def _route_truth(self, T_wc) -> tuple[float, float, float]:
        """(true Δx at the look-ahead, lateral offset from the lane centre, heading error in
        degrees), all against the start's route, in the camera's ground-plane axes."""
        c = T_wc[:2, 3]
        right = T_wc[:2, 0] / np.linalg.norm(T_wc[:2, 0])
        fwd = T_wc[:2, 2] / np.linalg.norm(T_wc[:2, 2])
        seg, s, _ = self.route.project(c[None], self.hint)
        self.hint = int(seg[0])
        h = float(self.route.heading_at(s[0]))
        d = np.array([np.cos(h), np.sin(h)])
        heading = np.degrees(np.arctan2(fwd[0] * d[1] - fwd[1] * d[0], fwd @ d))
        off = c - self.route.point_at(s[0])
        # signed distance from the lane centre: its size from the full offset (a car that left
        # the route along another road is far from it though its offset lies along its heading)
        return (float((self.route.point_at(s[0] + self.lookahead) - c) @ right),
                float(np.copysign(np.linalg.norm(off), off @ right)), float(heading))

    def _dx(self, depth, rgb) -> np.ndarray:
        p = self.policy
        pts = frame_cloud(depth, rgb, p.camera, p.clouds_cfg)
        return np.array([p.predict_dx(resample(pts, p.num_points, self.rng)[0]) for _ in range(self.redraws)])

    def __call__(self, rgb, depth, T_wc):
        cmd = self.policy(rgb, depth, T_wc)
        dx_route, lateral, heading = self._route_truth(T_wc)
        dx_policy = self.policy.last["dx"]
        pred = self.policy.depth_for(rgb, None)
        near = (depth > 0) & (depth < self.policy.clouds_cfg.max_depth)
        edges = near & edge_mask(rgb, self.policy.clouds_cfg)
        rel = np.abs(pred - depth) / np.where(near, depth, 1.0)
        dx_self, dx_true = self._dx(pred, rgb), self._dx(depth, rgb)
        self.episodes[-1].append((rel[near].mean(), rel[edges].mean() if edges.any() else np.nan,
                                  dx_self.std(), abs(dx_self.mean() - dx_true.mean()),
                                  dx_policy, dx_route, lateral, heading))
        return cmd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="PointNet checkpoint trained on self-supervised clouds")
    ap.add_argument("--depth-model", type=Path, required=True)
    ap.add_argument("--town", default="town01")
    ap.add_argument("--episodes", type=int, default=None, help="default: every evaluation start")
    ap.add_argument("--frames", type=int, default=135)
    ap.add_argument("--redraws", type=int, default=4, help="point subsets drawn per cloud and frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lookahead", type=float, default=None, help="m (default: the checkpoint's labels')")
    args = ap.parse_args()
    policy = load_policy(args.model, depth="selfsup", depth_model=args.depth_model, seed=args.seed)
    from cloudaug.sim import build_town
    diag = DiagnosedPolicy(policy, args.redraws, args.seed, build_town(args.town),
                           args.lookahead or policy.lookahead_m or 5.0)
    res = evaluate(diag, town=args.town, episodes=args.episodes, frames=args.frames, seed=args.seed)
    rows = []
    for ep, frames in zip(res["episodes"], diag.episodes):
        a = np.array(frames, dtype=np.float64)
        rows.append({"ratio_on_lane": round(ep["ratio_on_lane"], 3),
                     "absrel_all": round(float(np.median(a[:, 0])), 3),
                     "absrel_edges": round(float(np.nanmedian(a[:, 1])), 3),
                     "dx_spread_over_redraws_m": round(float(np.median(a[:, 2])), 3),
                     "dx_self_vs_true_depth_m": {"median": round(float(np.median(a[:, 3])), 3),
                                                 "p90": round(float(np.quantile(a[:, 3], 0.9)), 3)},
                     "first_frame_dx_m": {"predicted": round(float(a[0, 4]), 3), "true": round(float(a[0, 5]), 3)},
                     "dx_error_near_lane_centre_m": (round(float(np.median(np.abs(a[near, 4] - a[near, 5]))), 3)
                                                     if (near := np.abs(a[:, 6]) < 1.0).any() else None),
                     "max_heading_error_near_lane_centre_deg": (round(float(np.abs(a[near, 7]).max()), 1)
                                                                if near.any() else None)})
    print(json.dumps({"model": str(args.model), "depth_model": str(args.depth_model), "town": args.town,
                      "frames": args.frames, "redraws": args.redraws, "episodes": rows}, indent=1))


if __name__ == "__main__":
    main()
