"""`cloudaug experiment`: the paper's comparison table, end to end, in the built-in simulator.

    record drives -> generate one dataset per configuration and depth source -> train a
    PointNet on each -> train the RGB baselines -> closed-loop ratio on lane on the unseen
    starts of town01 and town02 -> perturbation study -> docs/results/experiment.{md,json}

Every stage caches its product in the cache folder under a key of its inputs, so a re-run
only redoes what changed. The `fast` profile fits a 2-core CPU in about an hour by
using fewer frames, points, epochs and episodes; `paper` uses the paper's settings.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cloudaug import CloudaugError, __version__
from cloudaug.config import ConfigError, flatten_config, load_config, read_yaml_mapping
from cloudaug.stats import bootstrap_summary, paired_difference

# name -> the config overrides that make the ablation (paper, Table I)
CONFIGS: dict[str, dict] = {
    "ours": {},
    "single_trajectory": {"trajectories.offsets": [], "trajectories.yaw_deg": None},   # reference trajectory only
    "shift_only": {"trajectories.fill_in": "none"},               # no alignment / fill-in
    "no_edge_filter": {"clouds.edge_filter": False},              # full cloud
    "no_max_depth": {"clouds.max_depth": 1000.0},                 # no 20 m cut
    "all_prior_points": {"trajectories.fill_in": "all"},
    "no_yaw": {"trajectories.yaw_deg": None},                     # lateral shifts only, as in the paper
}
RGB_CONFIGS = ("supervised_rgb", "supervised_rgb_noise_injection")
DEPTH_MODES = ("selfsup", "gt_depth")
TOWNS = ("town01", "town02")


@dataclass
class ExperimentProfile:
    name: str
    record_frames: int            # frames of the training drive (dt = 0.1 s)
    noise_injection: float        # steering noise of the noise-injection drive (fraction of max)
    poses: str                    # "gt" (recorded poses) or "colmap" (visual odometry)
    depth_profile: str            # self-supervised depth network profile
    model_profile: str            # PointNet profile
    rgb_profile: str
    epochs: int | None            # None: the model profile's
    num_points: int               # points per stored sample
    episodes: int | None          # per town; None: every evaluation start
    eval_frames: int
    perturbation: tuple[float, ...]
    perturbation_towns: tuple[str, ...]
    configs: tuple[str, ...] = tuple(CONFIGS)
    seed: int = 0                                # drives, datasets and evaluation
    train_seeds: tuple[int, ...] = (0,)          # one model per seed and configuration; intervals span them
    train_overrides: dict | None = None          # TrainConfig fields for the PointNets, e.g. {"scale_jitter": 0.05}
    note: str = ""
    record_town: str = "town01"                  # town of the training drives
    eval_towns: tuple[str, ...] = TOWNS          # any simulator town name: town01, clutter01, seed:N[:clutter=K]
    depth_modes: tuple[str, ...] = DEPTH_MODES   # which depth sources get datasets, models and evaluations
    # routes of the training drives, one drive of record_frames each, in one dataset (e.g.
    # [tour, tour_cw]: a loop in both directions, so the data hold bends of both signs);
    # ROUTE@TOWN drives in another town (e.g. loop_cw@seed:21); empty: one drive of the
    # town's default recording route
    record_routes: tuple[str, ...] = ()
    # what the report's reading checks ours against: the seed mean over every town and start,
    # and the floor for each start's mean over seeds (issue 12: 0.95 / 0.8 on the built-in
    # towns; 0.9 mean on towns the training drive never saw)
    goal_mean: float = 0.95
    goal_min_start: float | None = 0.8
    # the towns the goal is about (each one of eval_towns); empty: every evaluated town
    goal_towns: tuple[str, ...] = ()
    # moving vehicles in the training drives and in every closed-loop episode (sim --traffic);
    # a collision with one ends the episode
    record_traffic: int = 0
    eval_traffic: int = 0
    # how a PointNet's Δx becomes steering in the closed loop (sim eval --steering): "vehicle"
    # atan(W·κ) for the simulated car (camera 1.25 m ahead of its axle), "dataset" atan(α·Δx)
    # (the default until 2026-12-21: on six towns today's models drove as well or better with
    # "vehicle", docs/results/steering_gain/). The cache key names only "vehicle", so the
    # evaluations cached under "dataset" keep their keys
    eval_steering: str = "vehicle"


PROFILES = {
    "fast": ExperimentProfile(
        "fast", record_frames=300, noise_injection=0.2, poses="gt", depth_profile="default",
        model_profile="fast", rgb_profile="fast", epochs=15, num_points=1024, episodes=None, eval_frames=135,
        perturbation=(0.0, 0.05, 0.1, 0.2, 0.3), perturbation_towns=("town01",), train_seeds=(0, 1, 2),
        # patience = epochs: validation loss of one short drive jumps between epochs, and early
        # stopping after 3 cut two of three seeds at epoch 7-8 (docs/results/levers.md)
        train_overrides={"patience": 15},
        note="300-frame drive, recorded poses, 1024 points, narrow PointNet (15 epochs, the best on val kept), "
             "three training seeds, every unseen start, perturbation on town01 only (seed 0)"),
    "paper": ExperimentProfile(
        "paper", record_frames=1500, noise_injection=0.2, poses="colmap", depth_profile="quality",
        model_profile="paper", rgb_profile="paper", epochs=None, num_points=4096, episodes=None,
        eval_frames=135, perturbation=(0.0, 0.05, 0.1, 0.2, 0.3), perturbation_towns=TOWNS,
        note="the paper's settings: COLMAP poses, 4096 points, 1024-d PointNet, every unseen start"),
}


# TrainConfig fields added after models were cached: in a model's key only when not at
# their default (the way config options declare `since=`), so those models stay valid
TRAIN_FIELDS_ADDED_LATER = {"ema_decay": 0.0, "label_balance": 0.0, "roadside_shift": 0.0}


def _settings_key(tcfg) -> dict:
    return {k: v for k, v in dataclasses.asdict(tcfg).items()
            if not (k in TRAIN_FIELDS_ADDED_LATER and v == TRAIN_FIELDS_ADDED_LATER[k])}


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def load_experiment_file(path: str | Path | None) -> tuple[dict, dict]:
    """(dataset config values, experiment overrides) from the YAML file's two sections."""
    if path is None:
        return {}, {}
    path = Path(path)
    data = read_yaml_mapping(path, "experiment config")
    unknown = set(data) - {"dataset", "experiment"}
    if unknown:
        raise CloudaugError(f"{path}: unknown section(s) {', '.join(sorted(unknown))} (dataset, experiment)")
    return data.get("dataset") or {}, data.get("experiment") or {}


@dataclass
class Experiment:
    profile: ExperimentProfile
    dataset_values: dict
    cache: Path
    log: list = field(default_factory=list)
    progress: bool = True
    # seconds each evaluation and model training this run used took when it was computed,
    # now or by an earlier run whose cache this one reuses (by cache file: each counted once)
    eval_s: dict = field(default_factory=dict)
    train_s: dict = field(default_factory=dict)
    # each checkpoint's training figures (best epoch, its train and validation loss), by file name
    train_metrics: dict = field(default_factory=dict)

    def say(self, msg: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        self.log.append(f"{stamp} {msg}")
        print(f"[experiment {stamp}] {msg}", flush=True)

    def prefetch(self, calls: list[tuple[str, tuple]], jobs: int) -> None:
        """Compute the cache entries of `calls`, each (stage, arguments) with stage "train",
        "train_rgb" or "evaluate", `jobs` processes at a time. The caller then makes the same
        calls in order and finds them cached, so a run's results do not depend on `jobs`."""
        # one job per cache entry: the perturbation study's noise-0 run can be a main evaluation
        calls = list(dict.fromkeys(calls))
        if jobs <= 1 or len(calls) <= 1:
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        workers = min(jobs, len(calls))
        threads = max(1, (os.cpu_count() or 1) // workers)
        self.say(f"{len(calls)} jobs ({', '.join(sorted({stage for stage, _ in calls}))}) in {workers} processes "
                 f"of {threads} thread(s) each")
        # spawn, not fork: a forked child of a process that has run torch's thread pool can hang
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_worker_threads, initargs=(threads,)) as pool:
            state = (self.profile, self.dataset_values, self.cache)
            for log in pool.map(_prefetch_one, [(state, stage, args) for stage, args in calls]):
                self.log.extend(log)

    # -- stages -----------------------------------------------------------------
    def record(self, name: str, noise: float) -> list[Path]:
        """The training drives: one per route of record_routes (or the town's default one)."""
        from cloudaug.sim import record_drive
        from cloudaug.sim.town import TOWNS_REVISION
        p = self.profile
        drives = []
        for spec in p.record_routes or (None,):
            route, town = _route_and_town(spec, p.record_town) if spec else (None, p.record_town)
            # the key holds the town and the simulator's town revision, so a drive of an older
            # town geometry is never reused
            key = _key(p.record_frames, noise, p.seed, town, TOWNS_REVISION, *([route] if route else []),
                       *([f"traffic={p.record_traffic}"] if p.record_traffic else []))
            where = "" if town == p.record_town else f"@{_town_file(town)}"
            out = self.cache / "drives" / f"{name}{'-' + route if route else ''}{where}-{key}"
            if not (out / "gt" / "steer.txt").is_file():
                self.say(f"recording {name} in {town}{' on ' + route if route else ''} "
                         f"({p.record_frames} frames, noise {noise}"
                         + (f", {p.record_traffic} vehicles)" if p.record_traffic else ")"))
                record_drive(out, town=town, frames=p.record_frames, seed=p.seed, noise=noise,
                             route=route, overwrite=True, progress=self.progress, traffic=p.record_traffic)
            drives.append(out)
        return drives

    def dataset(self, drives: list[Path], config: str, depth_mode: str) -> Path:
        from cloudaug.pipeline import generate
        p = self.profile
        # relative sources name each drive's own ground truth (pipeline.resolve_sources)
        values = {**self.dataset_values, **CONFIGS[config], "seed": p.seed, "clouds.num_points": p.num_points,
                  "poses.source": "gt/poses.txt" if p.poses == "gt" else "colmap",
                  "depth.source": "selfsup" if depth_mode == "selfsup" else "gt/depth",
                  "depth.profile": p.depth_profile}
        try:
            cfg = load_config(values=values)
        except ConfigError as e:
            raise CloudaugError(f"experiment config {config!r}: {e}") from None
        names = [d.name for d in drives]
        out = self.cache / "datasets" / f"{config}-{depth_mode}-{_key(cfg.hash(), names)}.zarr"
        if not out.exists():
            self.say(f"generating {config} / {depth_mode}")
            out.parent.mkdir(parents=True, exist_ok=True)
            # one work folder per set of drives: poses and depth networks are shared by every config
            work = self.cache / "work" / (names[0] if len(names) == 1 else f"drives-{_key(names)}")
            generate(drives, out, cfg, work=work, progress=self.progress)
        return out

    def _model(self, name: str, key: str, what: str, train) -> Path:
        """The cached checkpoint `name-key.pt`, trained by `train(out)` when missing."""
        out = self.cache / "models" / f"{name}-{key}.pt"
        if not out.exists():
            self.say(f"training {what}")
            out.parent.mkdir(parents=True, exist_ok=True)
            # trainers write their best-so-far checkpoint as they go: train beside the cache
            # entry and move it in when done, so a killed run leaves no partial model that a
            # later run would take for the finished one
            tmp = out.with_name(f"{out.stem}.tmp-{os.getpid()}.pt")
            try:
                train(tmp)
                os.replace(tmp, out)
            finally:
                tmp.unlink(missing_ok=True)
        from cloudaug.model.checkpoint import load_checkpoint
        metrics = load_checkpoint(out).get("metrics", {})
        self.train_s[out.name] = sum(float(h.get("seconds", 0.0)) for h in metrics.get("history", []))
        self.train_metrics[out.name] = {k: metrics.get(k) for k in ("best_epoch", "train_loss", "val_loss")}
        return out

    def train(self, dataset: Path, name: str, seed: int) -> Path:
        from cloudaug.model import train_pointnet
        from cloudaug.model.train import resolve_profile
        p = self.profile
        extra = dict(p.train_overrides or {})
        # the key holds the resolved network and training settings, so a changed profile
        # default never reuses a model trained under the old one
        mcfg, tcfg = resolve_profile(p.model_profile, seed, p.epochs, train_overrides=extra)
        key = _key(dataset.name, dataclasses.asdict(mcfg), _settings_key(tcfg))
        return self._model(name, key, f"PointNet {name} (seed {seed})",
                           lambda out: train_pointnet(dataset, out, profile=p.model_profile, epochs=p.epochs,
                                                      seed=seed, train_overrides=extra or None,
                                                      progress=self.progress, log=None))

    def train_rgb(self, drives: list[Path], name: str, seed: int) -> Path:
        from cloudaug.model import train_rgb_baseline
        p = self.profile
        return self._model(name, _key([d.name for d in drives], p.rgb_profile, seed), f"{name} (seed {seed})",
                           lambda out: train_rgb_baseline(drives, out, profile=p.rgb_profile, seed=seed,
                                                          progress=self.progress, log=None))

    def evaluate(self, model: Path, depth_mode: str, town: str, noise: float = 0.0,
                 depth_model: Path | None = None) -> dict:
        from cloudaug.model import load_policy
        from cloudaug.sim import evaluate
        p = self.profile
        town_file = _town_file(town)
        key = _key(p.episodes, p.eval_frames, p.seed, *([f"traffic={p.eval_traffic}"] if p.eval_traffic else []),
                   *([f"steering={p.eval_steering}"] if p.eval_steering != "dataset" else []))
        out = self.cache / "evals" / f"{model.stem}-{depth_mode}-{town_file}-{noise}-{key}.json"
        if out.exists():
            res = json.loads(out.read_text())
            self.eval_s[out.name] = float(res.get("wall_s", 0.0))
            return res
        self.say(f"evaluating {model.stem} on {town} ({depth_mode}, noise {noise}"
                 + (f", {p.eval_traffic} vehicles)" if p.eval_traffic else ")"))
        policy = load_policy(model, depth="gt" if depth_mode == "gt_depth" else "selfsup",
                             depth_model=depth_model, seed=p.seed)
        if p.eval_steering == "vehicle":                  # the RGB baselines steer directly, unchanged
            from cloudaug.sim.vehicle import VehicleParams, steer_for_vehicle
            steer_for_vehicle(policy, VehicleParams())
        t0 = time.perf_counter()
        res = evaluate(policy, town=town, episodes=p.episodes, frames=p.eval_frames, noise=noise, seed=p.seed,
                       traffic=p.eval_traffic)
        res["wall_s"] = time.perf_counter() - t0
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f"{out.stem}.tmp-{os.getpid()}.json")
        tmp.write_text(json.dumps(res))
        os.replace(tmp, out)                  # a killed run leaves no torn cache entry
        self.eval_s[out.name] = res["wall_s"]
        return res


def _town_file(town: str) -> str:
    """A town name as part of a file name: seed:3:clutter=2 -> seed_3_clutter2."""
    return town.replace(":", "_").replace("=", "")


def _route_and_town(spec: str, default_town: str) -> tuple[str, str]:
    """A record_routes entry, ROUTE or ROUTE@TOWN (a drive in another town than record_town),
    as (route, canonical town name)."""
    from cloudaug.sim.town import canonical_town_name
    if "@" not in spec:
        return spec, default_town
    route, town = spec.split("@", 1)
    return route, canonical_town_name(town)


def _worker_threads(threads: int) -> None:
    import torch
    torch.set_num_threads(threads)


def _prefetch_one(task: tuple) -> list[str]:
    """One Experiment stage call in a worker process; returns the log lines it wrote."""
    (profile, dataset_values, cache), stage, args = task
    ex = Experiment(profile, dataset_values, cache, progress=False)
    getattr(ex, stage)(*args)
    return ex.log


def _depth_model_of(dataset: Path) -> Path | None:
    from cloudaug.data import open_dataset
    with open_dataset(dataset) as r:
        return r.meta.depth_model_path


def _check_towns(prof: ExperimentProfile) -> ExperimentProfile:
    """Every town setting holds valid simulator town names (normalised: clutter01 ->
    town01:clutter=2); a bad one fails before anything runs."""
    from cloudaug.sim.town import canonical_town_name

    def canon(setting, name):
        try:
            return canonical_town_name(name)
        except CloudaugError as e:
            raise CloudaugError(f"experiment setting {setting}: {e}") from None

    if prof.eval_steering not in ("dataset", "vehicle"):
        raise CloudaugError(f"experiment setting eval_steering: expected dataset or vehicle, got {prof.eval_steering!r}")
    for setting in ("eval_towns", "perturbation_towns"):
        if isinstance(getattr(prof, setting), str) or not getattr(prof, setting):
            raise CloudaugError(f"experiment setting {setting}: expected a non-empty list of town names")
    if isinstance(prof.goal_towns, str):
        raise CloudaugError("experiment setting goal_towns: expected a list of town names")
    eval_towns = tuple(canon("eval_towns", t) for t in prof.eval_towns)
    goal_towns = tuple(canon("goal_towns", t) for t in prof.goal_towns)
    if set(goal_towns) - set(eval_towns):
        raise CloudaugError(f"experiment setting goal_towns: {', '.join(sorted(set(goal_towns) - set(eval_towns)))} "
                            f"not among eval_towns ({', '.join(eval_towns)})")
    return dataclasses.replace(prof, record_town=canon("record_town", prof.record_town), eval_towns=eval_towns,
                               goal_towns=goal_towns,
                               perturbation_towns=tuple(canon("perturbation_towns", t) for t in prof.perturbation_towns))


def run_experiment(config_file: str | Path | None = None, profile: str = "fast", cache: str | Path = "experiment_cache",
                   results_dir: str | Path = "docs/results", progress: bool = True,
                   configs: list[str] | None = None, profile_overrides: dict | None = None, jobs: int = 1) -> dict:
    """`profile_overrides` (e.g. {"episodes": None}) apply after the file's experiment section;
    keys starting with "dataset." (e.g. "dataset.clouds.drop_moving") after its dataset section.
    `jobs` processes train the models and run the evaluations (the results do not depend on it)."""
    if profile not in PROFILES:
        raise CloudaugError(f"unknown experiment profile {profile!r} (choose from {', '.join(PROFILES)})")
    dataset_values, file_overrides = load_experiment_file(config_file)
    dataset_flat = flatten_config(dataset_values)
    setting_overrides = {}
    for k, v in (profile_overrides or {}).items():
        if k.startswith("dataset."):
            dataset_flat[k.removeprefix("dataset.")] = v
        else:
            setting_overrides[k] = v
    prof = PROFILES[profile]
    fields = {f.name for f in dataclasses.fields(prof)}
    for where, given in ((f"{config_file}: experiment section", file_overrides), ("--set", setting_overrides)):
        unknown = sorted(set(given) - fields)
        if unknown:
            raise CloudaugError(f"{where}: unknown setting(s) {', '.join(unknown)} "
                                f"(settings: {', '.join(sorted(fields))})")
    overrides: dict[str, Any] = {**file_overrides, **setting_overrides}
    as_fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    prof = dataclasses.replace(prof, **as_fields)
    prof = _check_towns(prof)
    if isinstance(prof.record_routes, str):
        raise CloudaugError(f"experiment setting record_routes: expected a list of route names, got {prof.record_routes!r}")
    if prof.record_routes:
        from cloudaug.sim.town import build_town
        for spec in prof.record_routes:
            try:
                route, town = _route_and_town(spec, prof.record_town)
                build_town(town).route(route)
            except CloudaugError as e:
                raise CloudaugError(f"experiment setting record_routes: {e}") from None
    if prof.train_overrides:
        from cloudaug.model.train import TrainConfig
        known = {f.name for f in dataclasses.fields(TrainConfig)}
        if not isinstance(prof.train_overrides, dict) or set(prof.train_overrides) - known:
            raise CloudaugError(f"experiment setting train_overrides: expected a mapping of TrainConfig fields "
                                f"({', '.join(sorted(known))}), got {prof.train_overrides!r}")
    if not prof.depth_modes or set(prof.depth_modes) - set(DEPTH_MODES) or isinstance(prof.depth_modes, str):
        raise CloudaugError(f"experiment setting depth_modes: expected a non-empty list of {', '.join(DEPTH_MODES)}, "
                            f"got {prof.depth_modes!r}")
    if configs:
        unknown = [c for c in configs if c not in CONFIGS and c not in RGB_CONFIGS]
        if unknown:
            raise CloudaugError(f"unknown configuration(s) {', '.join(unknown)}")
    chosen = [c for c in prof.configs if not configs or c in configs]
    rgb_chosen = [c for c in RGB_CONFIGS if not configs or c in configs]
    try:
        load_config(values=dataset_flat)            # a bad dataset field fails before any recording
    except ConfigError as e:
        raise CloudaugError(f"{config_file or 'experiment'}: dataset section / --set dataset.*: {e}") from None
    if jobs < 1:
        raise CloudaugError(f"experiment: --jobs must be at least 1, got {jobs}")
    ex = Experiment(prof, dataset_flat, Path(cache), progress=progress)
    ex.cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    drives = ex.record("train", 0.0)
    seeds = tuple(int(x) for x in prof.train_seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise CloudaugError(f"experiment setting train_seeds: expected distinct seeds, got {list(prof.train_seeds)}")
    depth_model = None
    modes = tuple(m for m in DEPTH_MODES if m in prof.depth_modes)
    datasets = {}
    for mode in modes:
        for c in chosen:
            datasets[(c, mode)] = ds = ex.dataset(drives, c, mode)
            if mode == "selfsup" and depth_model is None:
                depth_model = _depth_model_of(ds)
    rgb_drives = {"supervised_rgb": drives}
    if "supervised_rgb_noise_injection" in rgb_chosen:
        rgb_drives["supervised_rgb_noise_injection"] = ex.record("train_noise", prof.noise_injection)
    # models[(config, depth mode)] = one checkpoint per training seed; RGB baselines under mode "rgb"
    train_args = {key: [(ds, f"{key[0]}-{key[1]}", s) for s in seeds] for key, ds in datasets.items()}
    rgb_args = {(c, "rgb"): [(rgb_drives[c], c, s) for s in seeds] for c in rgb_chosen}
    ex.prefetch([("train", a) for args in train_args.values() for a in args]
                + [("train_rgb", a) for args in rgb_args.values() for a in args], jobs)
    models: dict[tuple[str, str], list[Path]] = {
        **{key: [ex.train(*a) for a in args] for key, args in train_args.items()},
        **{key: [ex.train_rgb(*a) for a in args] for key, args in rgb_args.items()}}

    def eval_args(c: str, mode: str, town: str) -> list[tuple]:
        """ex.evaluate's arguments for configuration c's models (RGB baselines: mode "rgb")."""
        run_mode = "rgb" if c in RGB_CONFIGS else mode
        dm = None if run_mode == "rgb" else depth_model
        return [(m, run_mode, town, 0.0, dm) for m in models[(c, run_mode)]]

    # the perturbation study drives the first seed's model of ours and of the RGB baseline
    pert_models = {"ours": ("selfsup", depth_model), "supervised_rgb": ("rgb", None)}
    pert_args = {(c, town): {x: (models[(c, mode)][0], mode, town, x, dm) for x in prof.perturbation}
                 for c, (mode, dm) in pert_models.items() if (c, mode) in models for town in prof.perturbation_towns}
    ex.prefetch([("evaluate", a) for c in [*chosen, *rgb_chosen] for t in prof.eval_towns for mode in modes
                 for a in eval_args(c, mode, t)]
                + [("evaluate", a) for by_noise in pert_args.values() for a in by_noise.values()], jobs)

    def starts(c: str, mode: str, town: str) -> np.ndarray:
        """(seeds, starts) ratios on lane of configuration c."""
        return np.array([[e["ratio_on_lane"] for e in ex.evaluate(*a)["episodes"]] for a in eval_args(c, mode, town)])

    scores = {c: {t: {mode: starts(c, mode, t) for mode in modes} for t in prof.eval_towns}
              for c in [*chosen, *rgb_chosen]}
    table = {c: {t: {mode: bootstrap_summary(scores[c][t][mode]) for mode in modes} for t in prof.eval_towns}
             for c in scores}
    # every configuration against ours, paired on the same starts (and seeds)
    versus = {c: {t: {mode: paired_difference(scores[c][t][mode], scores["ours"][t][mode]) for mode in modes}
                  for t in prof.eval_towns} for c in scores if c != "ours" and "ours" in scores}
    mean_over_towns = {c: {mode: bootstrap_summary(np.concatenate([scores[c][t][mode] for t in prof.eval_towns], axis=1))
                           for mode in modes} for c in scores}
    goal_towns = prof.goal_towns or prof.eval_towns
    goal = ({mode: bootstrap_summary(np.concatenate([scores["ours"][t][mode] for t in goal_towns], axis=1))
             for mode in modes} if "ours" in scores else {})

    perturbation: dict[str, dict] = {}
    for (c, town), by_noise in pert_args.items():
        perturbation.setdefault(c, {})[town] = {f"{x:g}": ex.evaluate(*a)["ratio_on_lane"] for x, a in by_noise.items()}

    # per configuration and depth mode ("rgb" for the baselines), one entry per training seed
    training: dict[str, dict] = {}
    for (c, mode), ms in models.items():
        training.setdefault(c, {})[mode] = [ex.train_metrics.get(m.name, {}) for m in ms]
    result = {
        "profile": prof.name, "profile_overrides": overrides,
        "profile_settings": {k: (list(v) if isinstance(v, tuple) else v)
                                                   for k, v in dataclasses.asdict(prof).items()},
        "configs": table, "versus_ours": versus, "perturbation": perturbation,
        "mean_over_towns": mean_over_towns, "train_seeds": list(seeds),
        # ours over the goal's towns (goal_towns; all of them by default): what the reading checks
        "goal": {"towns": list(goal_towns), "ours": goal},
        "training": training,
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "compute_s": {"evaluation": round(sum(ex.eval_s.values()), 1),
                      "training": round(sum(ex.train_s.values()), 1)},
        "cloudaug_version": __version__, "machine": platform.platform(), "seed": prof.seed,
        "command": " ".join([f"cloudaug experiment --config {config_file} --profile {profile}"]
                            + [f"--set {k}={json.dumps(v, separators=(',', ':'))}"
                               for k, v in (profile_overrides or {}).items()]
                            + [f"--only {c}" for c in configs or []]
                            + ([f"--cache {cache}"] if str(cache) != "experiment_cache" else [])
                            + ([f"--results {results_dir}"] if str(results_dir) != "docs/results" else [])),
        "log": ex.log,
    }
    write_results(result, ex, Path(results_dir), models, depth_model)
    return result


def write_results(result: dict, ex: Experiment, results_dir: Path, models: dict, depth_model: Path | None) -> None:
    from cloudaug.experiment_report import write_report
    results_dir.mkdir(parents=True, exist_ok=True)
    (results_dir / "experiment.json").write_text(json.dumps({k: v for k, v in result.items() if k != "log"},
                                                            indent=2) + "\n")
    write_report(result, ex, results_dir, models, depth_model)
