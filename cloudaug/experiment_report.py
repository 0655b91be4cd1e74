"""docs/results/experiment.md: the table, the perturbation plot and BEV paths on one start."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

LABELS = {
    "ours": "Ours", "single_trajectory": "Single trajectory", "shift_only": "Shift only (no alignment / fill-in)",
    "no_edge_filter": "Full cloud (no edge filter)", "no_max_depth": "No max distance",
    "all_prior_points": "All prior points", "no_yaw": "No heading perturbations (lateral shifts only)",
    "supervised_rgb": "Supervised RGB",
    "supervised_rgb_noise_injection": "Supervised RGB + noise injection",
}


def _plot_perturbation(result: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for name, towns in result["perturbation"].items():
        for town, curve in towns.items():
            xs = [float(k) * 100 for k in curve]
            ax.plot(xs, list(curve.values()), "o-", label=f"{LABELS.get(name, name)} ({town})")
    ax.set_xlabel("steering noise (% of max steering)")
    ax.set_ylabel("ratio on lane")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    if result["perturbation"]:            # none without the selfsup or RGB models it drives
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def _plot_paths(ex, pairs: list[tuple[str, Path, str]], town: str, out: Path, depth_model) -> None:
    """BEV paths of several policies from the first evaluation start of `town`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cloudaug.sim import build_town

    t = build_town(town)
    g = t.ground_map[::8, ::8]
    lo, hi = t.bounds
    img = np.full(g.shape + (3,), 0.85)
    img[g != 4] = (0.35, 0.35, 0.38)
    img[g == 3] = (1.0, 1.0, 1.0)
    fig, ax = plt.subplots(figsize=(8, 8 * g.shape[0] / g.shape[1] + 0.5), dpi=110)
    ax.imshow(img, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]))
    starts = []
    for (label, model, mode), color in zip(pairs, ("tab:green", "tab:red", "tab:blue")):
        res = ex.evaluate(model, mode, town, 0.0, depth_model)
        ep = res["episodes"][0]
        P = np.asarray(ep.get("path", []))
        if len(P):
            ax.plot(P[:, 0], P[:, 1], "-", color=color, lw=2, label=f"{label}: {ep['ratio_on_lane']:.2f}")
            starts.append(P[0])
    if starts:
        c = np.mean(starts, axis=0)
        ax.set_xlim(c[0] - 45, c[0] + 45)
        ax.set_ylim(c[1] - 45, c[1] + 45)
    ax.set_title(f"{town}, first unseen start: ratio on lane per policy")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def _drives_text(settings: dict) -> str:
    """Which drives the models learnt from, e.g. "town01, one drive of 300 frames (its default route)"."""
    routes = settings.get("record_routes") or []
    town, n = settings.get("record_town", "town01"), settings.get("record_frames")
    traffic = f", {settings['record_traffic']} moving vehicles" if settings.get("record_traffic") else ""
    if not routes:
        return f"{town}, one drive of {n} frames (the town's default recording route){traffic}"
    return f"{town}, {len(routes)} drives of {n} frames each, on {', '.join(routes)}{traffic}"


def _compute_text(result: dict) -> str:
    """What the closed loop and the models cost when computed, now or by the run whose
    cache this one reused (the wall time of a cached run says nothing of that)."""
    c = result.get("compute_s")
    if not c:
        return ""
    return (f" (closed-loop evaluations {c['evaluation'] / 60:.1f} min and model training "
            f"{c.get('training', c.get('pointnet_training', 0.0)) / 60:.1f} min of compute when made, cached or not)")


def _episodes_text(result: dict) -> str:
    """'8 in town01, 7 in town02': how many evaluation starts "every start" means."""
    from cloudaug.sim import build_town

    towns = sorted({t for per_town in result["configs"].values() for t in per_town})
    return ", ".join(f"{len(build_town(t).eval_starts())} in {t}" for t in towns)


def _cell(x: dict) -> str:
    lo, hi = x["ci95"]
    return f"{x['mean']:.3f} [{lo:.2f}, {hi:.2f}]"


MODE_WORDS = {"selfsup": "self-supervised depth", "gt_depth": "true depth"}
MODE_COLUMNS = {"selfsup": "selfsup", "gt_depth": "true depth"}


def _modes(result: dict) -> list[str]:
    """The depth modes this run evaluated, in table order."""
    first = next(iter(next(iter(result["configs"].values())).values()))
    return [m for m in MODE_WORDS if m in first]


def val_loss_reading(result: dict, mode: str, config: str = "ours") -> list[str]:
    """Whether the validation loss each seed's model was kept by ranks the seeds as they drive:
    Spearman's rho between the losses and the seed means over towns (negative: a lower loss,
    a better driver). Nothing with fewer than 3 seeds or a model without a validation loss."""
    from cloudaug.stats import rank_correlation
    trained = result.get("training", {}).get(config, {}).get(mode, [])
    drive = result["mean_over_towns"][config][mode]["seeds"]
    val = [t.get("val_loss") for t in trained]
    if len(val) < 3 or len(val) != len(drive) or any(v is None for v in val):
        return []
    rho = rank_correlation(val, drive)
    return [f"{LABELS.get(config, config)} ({MODE_WORDS[mode]}): validation loss per seed "
            + ", ".join(f"{v:.3f}" for v in val) + f" m²; Spearman's rho with the seed's ratio on lane "
            f"(mean over towns) {rho:+.2f} (negative: the lower loss drives better)."]


def reading(result: dict) -> list[str]:
    """Plain sentences of what the numbers say: the goal for ours, and each paired comparison
    with ours that its interval supports ("below"/"above"); ties are listed as ties."""
    out = []
    towns = list(next(iter(result["configs"].values())))
    ours = result["configs"].get("ours")
    modes = _modes(result)
    settings = result.get("profile_settings", {})
    goal_mean = settings.get("goal_mean", 0.95)
    goal_floor = settings.get("goal_min_start", 0.8)
    # the towns the goal is about (goal_towns; results made before the setting: every town)
    goal_towns = result.get("goal", {}).get("towns") or towns
    if ours is not None:
        for mode in modes:
            word = MODE_WORDS[mode]
            m = result.get("goal", {}).get("ours", {}).get(mode) or result["mean_over_towns"]["ours"][mode]
            # "starts" holds each start's mean over the training seeds (the goal is about the seed mean)
            worst = min((v, t, i) for t in goal_towns for i, v in enumerate(ours[t][mode]["starts"]))
            ok = m["mean"] >= goal_mean and (goal_floor is None or worst[0] >= goal_floor)
            goal = f"mean >= {goal_mean}" + (f", no start below {goal_floor}" if goal_floor is not None else "")
            over = f"{len(towns)} town(s)" if len(goal_towns) == len(towns) else ", ".join(goal_towns)
            out.append(f"Ours with {word}: mean {m['mean']:.3f} [{m['ci95'][0]:.2f}, {m['ci95'][1]:.2f}] over "
                       f"{over}; worst start (mean over seeds) {worst[0]:.2f} ({worst[1]} #{worst[2]}); "
                       f"the goal ({goal}) is {'met' if ok else 'not met'}. Seed means: "
                       + "; ".join(f"{t} " + ", ".join(f"{x:.3f}" for x in ours[t][mode]["seeds"]) for t in towns)
                       + ".")
            out.extend(val_loss_reading(result, mode))
    for c, per_town in result.get("versus_ours", {}).items():
        for mode in modes:
            v = [f"{t} {per_town[t][mode]['verdict']} ({per_town[t][mode]['diff']:+.3f})" for t in towns]
            out.append(f"{LABELS.get(c, c)} vs ours ({mode}): " + ", ".join(v) + ".")
    return out


def write_report(result: dict, ex, results_dir: Path, models: dict, depth_model) -> None:
    _plot_perturbation(result, results_dir / "experiment_perturbation.png")
    town = next(iter(next(iter(result["configs"].values()))), "town01")   # the first evaluated town
    if ("ours", "selfsup") in models:
        pairs = [("ours", models[("ours", "selfsup")][0], "selfsup")]
        if ("single_trajectory", "selfsup") in models:
            pairs.append(("single trajectory", models[("single_trajectory", "selfsup")][0], "selfsup"))
        if ("supervised_rgb", "rgb") in models:
            pairs.append(("supervised RGB", models[("supervised_rgb", "rgb")][0], "rgb"))
        _plot_paths(ex, pairs, town, results_dir / "experiment_paths.png", depth_model)

    eval_towns = list(next(iter(result["configs"].values())))      # the towns this run evaluated
    modes = _modes(result)
    n_cols = len(eval_towns) * len(modes)
    rows = ["| configuration | " + " | ".join(f"{t} {MODE_COLUMNS[m]}" for t in eval_towns for m in modes)
            + " | " + " | ".join(f"mean {MODE_COLUMNS[m]}" for m in modes) + " |",
            "|---|" + "---|" * (n_cols + len(modes))]
    for c, towns in result["configs"].items():
        cells = [_cell(towns[t][m]) for t in eval_towns for m in modes]
        rows.append(f"| {LABELS.get(c, c)} | " + " | ".join(cells) + " | "
                    + " | ".join(_cell(result["mean_over_towns"][c][m]) for m in modes) + " |")
    vrows = ["| configuration - ours | " + " | ".join(f"{t} {MODE_COLUMNS[m]}" for t in eval_towns for m in modes)
             + " |", "|---|" + "---|" * n_cols]
    for c, towns in result.get("versus_ours", {}).items():
        cells = []
        for t in eval_towns:
            for m in modes:
                d = towns[t][m]
                cells.append(f"{d['diff']:+.3f} [{d['ci95'][0]:+.2f}, {d['ci95'][1]:+.2f}] {d['verdict']}")
        vrows.append(f"| {LABELS.get(c, c)} | " + " | ".join(cells) + " |")
    versus_text = ("### Against ours (paired on the same starts and seeds)\n\n\"below\" / \"above\": the 95 % "
                   "interval of the difference excludes 0; \"tie\" otherwise.\n\n" + "\n".join(vrows) + "\n\n"
                   if len(vrows) > 2 else "")
    srows = []
    if "ours" in result["configs"]:
        for t in eval_towns:
            for m in modes:
                x = result["configs"]["ours"][t][m]
                srows.append(f"| {t} | {m} | " + " ".join(f"{v:.2f}" for v in x["starts"]) + " | "
                             + " ".join(f"{v:.3f}" for v in x["seeds"]) + " |")
    curves = [curve for towns in result["perturbation"].values() for curve in towns.values()]
    prow = ["| policy | town | " + " | ".join(f"{float(k) * 100:g} %" for k in (curves[0] if curves else [])) + " |"]
    prow.append("|---|---|" + "---|" * (len(prow[0].split("|")) - 4))
    for name, towns in result["perturbation"].items():
        for town, curve in towns.items():
            prow.append(f"| {LABELS.get(name, name)} | {town} | " + " | ".join(f"{v:.3f}" for v in curve.values()) + " |")
    s = result["profile_settings"]
    episodes = f"{s['episodes']} episodes" if s["episodes"] else f"one episode per start: {_episodes_text(result)}"
    wall = f"{result['wall_time_s'] / 60:.1f} min{_compute_text(result)}"
    traffic_text = (f", {s['eval_traffic']} moving vehicles in every episode (touching one is a collision)"
                    if s.get("eval_traffic") else "")
    if s.get("eval_steering") == "vehicle":
        traffic_text += (", the PointNets steering atan(W·κ) for the simulated car (κ = 2Δx/(L² + 2aL), its camera "
                         "a = 1.25 m ahead of the rear axle)")
    else:                                          # results made before the setting existed used it too
        traffic_text += ", the PointNets steering with the dataset's gain atan(α·Δx)"
    text = f"""# The paper's experiment in the built-in simulator

Made by `{result['command']}` (profile `{result['profile']}`, by default: {s.get('note', '')};
overrides of those defaults, from the config file and --set: {json.dumps(result.get('profile_overrides') or {})}),
cloudaug {result['cloudaug_version']}, seed {result['seed']}, wall time {wall}
on {result['machine']}. The numbers in `experiment.json` are the same.
Training data: {_drives_text(s)}.

Ratio on lane (fraction of frames whose whole footprint is inside any lane of the town in
its legal direction, or a junction area; a collision ends the episode) over the unseen evaluation starts of each town
({episodes} x {s['eval_frames']} frames per town){traffic_text}. "selfsup": the
datasets and the closed loop use depth from the self-supervised network trained on the
training drive; "true depth": the simulator's depth. The RGB baselines use no depth, so
they show one score under both.

Each cell: mean over training seeds ({', '.join(str(x) for x in result.get('train_seeds', [result['seed']]))}) and
starts, with the two-level bootstrap 95 % interval (seeds and starts resampled; cloudaug/stats.py).
Three seeds are few for any bootstrap: the intervals are, if anything, too narrow.

{chr(10).join(rows)}

### Reading

{chr(10).join("- " + x for x in reading(result))}

{versus_text}### Ours per start (mean over seeds) and per seed (mean over starts)

| town | depth | per start | per seed |
|---|---|---|---|
{chr(10).join(srows)}

## Steering noise (perturbation study)

Uniform noise of ±X x max steering added to every command (self-supervised depth, the seed-0 model).

{chr(10).join(prow)}

![perturbation](experiment_perturbation.png)

## Paths on one unseen start

![paths](experiment_paths.png)

## Settings

```
{json.dumps(s, indent=2)}
```

## Log

```
{chr(10).join(result.get('log', []))}
```
"""
    (results_dir / "experiment.md").write_text(text)
