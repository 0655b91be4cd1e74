import json
from pathlib import Path

import pytest

from cloudaug import CloudaugError
from cloudaug.config import load_config
from cloudaug.experiment import CONFIGS, PROFILES, RGB_CONFIGS, _key, load_experiment_file, run_experiment


def test_every_ablation_changes_exactly_what_it_names():
    from pathlib import Path

    from cloudaug.config import flatten_config
    values, _ = load_experiment_file(Path(__file__).resolve().parents[1] / "datasets" / "paper.yaml")
    values = flatten_config(values)
    base = load_config(values=values)
    hashes = {load_config(values={**values, **v}).hash() for v in CONFIGS.values()}
    assert len(hashes) == len(CONFIGS)                   # all different, "ours" = the experiment's dataset
    assert load_config(values={**values, **CONFIGS["ours"]}).hash() == base.hash()
    assert load_config(values={**values, **CONFIGS["no_yaw"]}).trajectories.yaw_deg is None
    assert base.trajectories.yaw_deg
    single = load_config(values={**values, **CONFIGS["single_trajectory"]}).trajectories
    assert single.offset_list() == [] and single.yaw_deg is None
    assert load_config(values=CONFIGS["shift_only"]).trajectories.fill_in == "none"
    assert load_config(values=CONFIGS["no_edge_filter"]).clouds.edge_filter is False
    assert load_config(values=CONFIGS["all_prior_points"]).trajectories.fill_in == "all"
    assert load_config(values=CONFIGS["no_max_depth"]).clouds.max_depth > 100
    assert set(RGB_CONFIGS) == {"supervised_rgb", "supervised_rgb_noise_injection"}


def test_paper_profile_uses_the_papers_settings():
    p = PROFILES["paper"]
    assert p.num_points == 4096 and p.model_profile == "paper" and p.poses == "colmap"
    assert p.perturbation == (0.0, 0.05, 0.1, 0.2, 0.3)


def test_experiment_file_errors(tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text("datasett: {}\n")
    with pytest.raises(CloudaugError, match="e.yaml: unknown section.*datasett"):
        load_experiment_file(p)
    p.write_text("experiment: {episodes: 1, colour: red}\n")
    with pytest.raises(CloudaugError, match="e.yaml: experiment section: unknown setting.*colour"):
        run_experiment(p, "fast", tmp_path / "cache", tmp_path / "res", progress=False)
    with pytest.raises(CloudaugError, match="--set: unknown setting.*epsiodes"):
        run_experiment(None, "fast", tmp_path / "cache", tmp_path / "res", profile_overrides={"epsiodes": 2})
    with pytest.raises(CloudaugError, match="unknown experiment profile"):
        run_experiment(None, "huge", tmp_path / "cache", tmp_path / "res")
    with pytest.raises(CloudaugError, match="dataset.*bogus"):
        run_experiment(None, "fast", tmp_path / "cache", tmp_path / "res",
                       profile_overrides={"dataset.clouds.bogus": 1})
    assert not (tmp_path / "cache").exists()          # refused before recording anything


def test_set_dataset_fields_override_the_files_dataset_section(tmp_path, monkeypatch):
    from cloudaug.experiment import Experiment
    seen: dict = {}

    class Recorded(Exception):
        pass

    def record(self, *a, **k):
        seen.update(self.dataset_values, episodes=self.profile.episodes)
        raise Recorded
    monkeypatch.setattr(Experiment, "record", record)
    p = tmp_path / "e.yaml"
    p.write_text("dataset: {clouds: {max_depth: 15.0, drop_moving: true}}\n")
    with pytest.raises(Recorded):
        run_experiment(p, "fast", tmp_path / "cache", tmp_path / "res", progress=False,
                       profile_overrides={"dataset.clouds.drop_moving": False, "episodes": 2})
    assert seen["clouds.drop_moving"] is False and seen["clouds.max_depth"] == 15.0 and seen["episodes"] == 2


@pytest.mark.slow
def test_tiny_experiment_end_to_end(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("""
dataset: {labels: {lookahead_m: 5.0, wheelbase_m: 2.5}}
experiment: {record_frames: 100, episodes: 1, eval_frames: 15, perturbation: [0.0, 0.2],
             perturbation_towns: [town01], depth_profile: fast, epochs: 1, num_points: 256,
             configs: [ours, single_trajectory], train_seeds: [0, 1]}
""")
    res = run_experiment(cfg, "fast", tmp_path / "cache", tmp_path / "res", progress=False)
    out = json.loads((tmp_path / "res" / "experiment.json").read_text())
    assert set(out["configs"]) == {"ours", "single_trajectory", *RGB_CONFIGS}
    for c, towns in out["configs"].items():
        for t in ("town01", "town02"):
            for mode in ("selfsup", "gt_depth"):
                x = towns[t][mode]
                assert len(x["starts"]) == 1 and len(x["seeds"]) == 2
                assert 0.0 <= x["ci95"][0] <= x["mean"] <= x["ci95"][1] <= 1.0
                assert x["mean"] == pytest.approx(sum(x["seeds"]) / 2)
    assert set(out["versus_ours"]) == {"single_trajectory", *RGB_CONFIGS}
    assert len(list((tmp_path / "cache" / "models").glob("ours-selfsup-*.pt"))) == 2     # one per seed
    # each seed's training figures, in train_seeds order, as its checkpoint has them
    from cloudaug.model.checkpoint import load_checkpoint
    trained = out["training"]["ours"]["selfsup"]
    kept = sorted(load_checkpoint(m)["metrics"]["val_loss"]
                  for m in (tmp_path / "cache" / "models").glob("ours-selfsup-*.pt"))
    assert len(trained) == 2 and sorted(t["val_loss"] for t in trained) == pytest.approx(kept)
    assert out["goal"]["towns"] == ["town01", "town02"]                    # every town by default
    assert out["goal"]["ours"]["selfsup"]["mean"] == pytest.approx(out["mean_over_towns"]["ours"]["selfsup"]["mean"])
    assert set(out["perturbation"]) == {"ours", "supervised_rgb"}
    assert (tmp_path / "res" / "experiment.md").read_text().count("|") > 20
    assert res["configs"] == out["configs"]
    assert f"--cache {tmp_path / 'cache'}" in out["command"]          # the command re-runs it


def test_train_overrides_are_checked(tmp_path):
    with pytest.raises(CloudaugError, match="train_overrides.*scale_jitter"):
        run_experiment(None, "fast", tmp_path / "cache", tmp_path / "res", progress=False,
                       profile_overrides={"train_overrides": {"scale_jiter": 0.05}})


def test_the_reading_checks_the_goal_on_the_mean_and_the_worst_start():
    from cloudaug.experiment_report import reading

    def res(starts):
        x = {"mean": sum(starts) / len(starts), "ci95": [0.0, 1.0], "starts": starts, "seeds": [sum(starts) / len(starts)]}
        return {"configs": {"ours": {"town01": {"selfsup": x, "gt_depth": x}}},
                "mean_over_towns": {"ours": {"selfsup": x, "gt_depth": x}}, "versus_ours": {}}
    assert "is met" in reading(res([1.0, 0.96, 0.95]))[0]
    assert "is not met" in reading(res([1.0, 1.0, 1.0, 0.79]))[0]        # mean 0.95, one start below 0.8
    assert "is not met" in reading(res([0.9, 0.9]))[0] and "town01 #0" in reading(res([0.9, 0.9]))[0]
    # the config's own goal: an unseen-towns run asks a mean of 0.9 and sets no floor
    unseen = {"profile_settings": {"goal_mean": 0.9, "goal_min_start": None}}
    assert "is met" in reading({**res([1.0, 1.0, 0.5, 1.0, 1.0]), **unseen})[0]        # mean 0.9, one start at 0.5
    assert "is not met" in reading(res([1.0, 1.0, 0.5, 1.0, 1.0]))[0]                   # the built-in towns goal
    assert "is not met" in reading({**res([0.9, 0.89]), **unseen})[0]
    assert "no start below" not in reading({**res([0.9, 0.9]), **unseen})[0]


def test_the_goal_is_read_over_goal_towns_only(tmp_path):
    from cloudaug.experiment_report import reading

    def cell(starts):
        m = sum(starts) / len(starts)
        return {"mean": m, "ci95": [0.0, 1.0], "starts": starts, "seeds": [m]}
    busy, quiet = cell([0.85, 0.85]), cell([1.0, 1.0])
    res = {"configs": {"ours": {"town01:clutter=2": {"selfsup": busy}, "town02": {"selfsup": quiet}}},
           "mean_over_towns": {"ours": {"selfsup": cell([0.85, 0.85, 1.0, 1.0])}}, "versus_ours": {},
           "profile_settings": {"goal_mean": 0.9, "goal_min_start": None}}
    assert "is met" in reading(res)[0]                                   # 0.925 over both towns
    res["goal"] = {"towns": ["town01:clutter=2"], "ours": {"selfsup": busy}}
    line = reading(res)[0]
    assert "is not met" in line and "0.850" in line and "over town01:clutter=2;" in line
    with pytest.raises(CloudaugError, match="goal_towns.*town03"):
        run_experiment(None, "fast", tmp_path / "cache", tmp_path / "res", progress=False,
                       profile_overrides={"goal_towns": ["town03"]})
    with pytest.raises(CloudaugError, match="goal_towns.*seed:5.*not among eval_towns"):
        run_experiment(None, "fast", tmp_path / "cache", tmp_path / "res", progress=False,
                       profile_overrides={"goal_towns": ["seed:5"]})


def test_the_reading_ranks_the_seeds_validation_loss_against_their_driving():
    from cloudaug.experiment_report import reading

    def res(val, seeds):
        x = {"mean": 0.8, "ci95": [0.7, 0.9], "starts": [0.8], "seeds": seeds}
        return {"configs": {"ours": {"town01": {"selfsup": x}}}, "mean_over_towns": {"ours": {"selfsup": x}},
                "versus_ours": {}, "training": {"ours": {"selfsup": [{"val_loss": v} for v in val]}}}
    lines = reading(res([0.05, 0.2, 0.1], [0.9, 0.7, 0.8]))        # the lower loss drives better
    assert len(lines) == 2 and "rho" in lines[1] and "-1.00" in lines[1]
    assert "+1.00" in reading(res([0.05, 0.2, 0.1], [0.7, 0.9, 0.8]))[1]
    assert len(reading(res([0.05, 0.2], [0.9, 0.7]))) == 1           # two seeds rank nothing
    assert len(reading(res([0.05, None, 0.1], [0.9, 0.7, 0.8]))) == 1


def test_depth_modes_are_checked_and_the_reading_covers_only_those_run(tmp_path):
    from cloudaug.experiment_report import reading
    for bad in ([], ["lidar"], "selfsup"):
        with pytest.raises(CloudaugError, match="depth_modes"):
            run_experiment(None, "fast", tmp_path / "cache", tmp_path / "res", progress=False,
                           profile_overrides={"depth_modes": bad})
    x = {"mean": 0.97, "ci95": [0.9, 1.0], "starts": [0.97], "seeds": [0.97]}
    res = {"configs": {"ours": {"seed:3": {"selfsup": x}}}, "mean_over_towns": {"ours": {"selfsup": x}},
           "versus_ours": {}}
    lines = reading(res)
    assert len(lines) == 1 and lines[0].startswith("Ours with self-supervised depth") and "is met" in lines[0]


def test_record_routes_give_one_drive_per_route(tmp_path):
    import dataclasses

    import numpy as np

    from cloudaug.experiment import Experiment
    prof = dataclasses.replace(PROFILES["fast"], record_frames=3, record_routes=("loop_ccw", "loop_cw"))
    drives = Experiment(prof, {}, tmp_path, progress=False).record("train", 0.0)
    assert [json.loads((d / "gt" / "sim.json").read_text())["route"] for d in drives] == ["loop_ccw", "loop_cw"]
    a, b = (np.loadtxt(d / "gt" / "poses.txt").reshape(-1, 3, 4) for d in drives)
    # each lane is driven in its own direction: the camera's forward axes (z) differ
    assert not np.allclose(a[0, :, 2], b[0, :, 2], atol=1e-3)
    one = Experiment(dataclasses.replace(prof, record_routes=()), {}, tmp_path, progress=False).record("train", 0.0)
    assert len(one) == 1 and json.loads((one[0] / "gt" / "sim.json").read_text())["route"] == "loop_ccw"
    # ROUTE@TOWN: a drive in another town; the plain entry keeps record_town (and its cache key)
    mixed = Experiment(dataclasses.replace(prof, record_routes=("loop_ccw", "loop_cw@seed:52")), {}, tmp_path,
                       progress=False).record("train", 0.0)
    assert mixed[0] == drives[0]
    meta = json.loads((mixed[1] / "gt" / "sim.json").read_text())
    assert (meta["town"], meta["route"]) == ("seed:52", "loop_cw") and ":" not in mixed[1].name
    for bad, match in (("tour", "list of route names"), (["loop_ccw", "figure8"], "unknown route 'figure8'"),
                       (["loop_cw@nowhere"], "nowhere"), (["figure8@seed:52"], "unknown route 'figure8'")):
        with pytest.raises(CloudaugError, match=f"record_routes: .*{match}"):
            run_experiment(None, "fast", tmp_path / "cache", tmp_path / "res", progress=False,
                           profile_overrides={"record_routes": bad})


def test_several_drives_reuse_the_first_drives_depth_network():
    one = {"depth": {"model_path": "/w/a/depth.pt", "scale_applied": True, "scale_factor": 1.5}}
    two = {"depth": {"model_path": "/w/b/depth.pt", "scale_applied": True, "scale_factor": 0.7}}
    several = _meta({"poses": {}, "per_sequence": {"a": one, "b": two}})
    assert str(several.depth_model_path) == "/w/a/depth.pt" and several.depth_scale_applied == 1.5
    single = _meta(two)
    assert str(single.depth_model_path) == "/w/b/depth.pt" and single.depth_scale_applied == 0.7
    assert _meta({"poses": {}}).depth_model_path is None


def _meta(quality):
    from cloudaug.shards.meta import DatasetMeta
    return DatasetMeta(path="", schema_version=(1, 0), config={}, config_hash=None, input_fingerprint=None,
                       content_hash=None, metadata_hash=None, label={}, quality=quality, counts={}, splits={},
                       stats={}, storage={}, arrays={}, sequence_names=[], inputs=[], skipped=[])


def test_model_cache_key_follows_the_resolved_training_settings(tmp_path, monkeypatch):
    from cloudaug.experiment import Experiment
    from cloudaug.model.train import MODEL_PROFILES
    ex = Experiment(PROFILES["fast"], {}, tmp_path, progress=False)
    monkeypatch.setattr(Experiment, "_model", lambda self, name, key, what, train: key)
    ds = tmp_path / "d.zarr"
    key = ex.train(ds, "ours", 0)
    assert ex.train(ds, "ours", 0) == key and ex.train(ds, "ours", 1) != key
    # a changed profile default (not an override) must not reuse the old model
    monkeypatch.setattr(MODEL_PROFILES["fast"].train, "lr", MODEL_PROFILES["fast"].train.lr / 2)
    assert ex.train(ds, "ours", 0) != key
    monkeypatch.undo()
    # a training field added later enters the key only when set: cached models stay valid
    # (the key of a model cached before ema_decay, label_balance and roadside_shift existed);
    # the fast profile now sets roadside_shift, so its models are new ones
    import dataclasses
    tcfg = dataclasses.asdict(MODEL_PROFILES["fast"].train)
    old_key = _key(ds.name, dataclasses.asdict(MODEL_PROFILES["fast"].model),
                   {k: v for k, v in {**tcfg, "seed": 0, "epochs": 15, "patience": 15}.items()
                    if k not in ("ema_decay", "label_balance", "roadside_shift")})
    monkeypatch.setattr(Experiment, "_model", lambda self, name, key, what, train: key)
    assert ex.train(ds, "ours", 0) != old_key
    before = Experiment(dataclasses.replace(PROFILES["fast"], train_overrides={"patience": 15, "roadside_shift": 0.0}),
                        {}, tmp_path, progress=False)
    assert before.train(ds, "ours", 0) == old_key
    ema = Experiment(dataclasses.replace(PROFILES["fast"], train_overrides={"patience": 15, "ema_decay": 0.998}),
                     {}, tmp_path, progress=False)
    assert ema.train(ds, "ours", 0) != old_key


def test_the_command_prints_the_depth_modes_that_ran(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import cloudaug.experiment
    from cloudaug.cli import main
    x = {"mean": 0.5, "ci95": [0.4, 0.6], "starts": [0.5], "seeds": [0.5]}
    monkeypatch.setattr(cloudaug.experiment, "run_experiment",
                        lambda *a, **k: {"configs": {"ours": {"seed:3": {"selfsup": x}}}})
    r = CliRunner().invoke(main, ["experiment", "--results", str(tmp_path), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "per town, selfsup" in r.output and "seed:3: 0.500" in r.output


def test_a_killed_training_leaves_no_cached_model(tmp_path):
    """Trainers write best-so-far checkpoints as they go; one killed mid-way must not be
    taken for the finished model by the next run."""
    from cloudaug.experiment import Experiment
    ex = Experiment(PROFILES["fast"], {}, tmp_path, progress=False)

    def killed(out):
        out.write_bytes(b"best so far")
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        ex._model("ours", "k", "ours", killed)
    assert not list((tmp_path / "models").iterdir())
    from cloudaug.model.checkpoint import POINTNET_KIND, load_checkpoint, save_checkpoint
    calls = []

    def finished(out):
        calls.append(out)
        save_checkpoint(out, {"kind": POINTNET_KIND, "metrics": {"history": [{"seconds": 2.0}, {"seconds": 3.0}]}})
    path = ex._model("ours", "k", "ours", finished)
    assert calls and path.name == "ours-k.pt" and load_checkpoint(path)["metrics"]["history"][1]["seconds"] == 3.0
    assert ex._model("ours", "k", "ours", lambda out: calls.append(out)) == path and len(calls) == 1
    assert ex.train_s == {"ours-k.pt": 5.0}            # its training time, counted once


def test_traffic_reaches_the_recording_and_every_episode_and_keys_only_when_set(tmp_path, monkeypatch):
    import dataclasses

    import cloudaug.model
    import cloudaug.sim
    from cloudaug.experiment import Experiment
    from cloudaug.sim.town import TOWNS_REVISION
    calls = []

    def record(out, **kw):
        calls.append(("record", kw["traffic"]))
        (out / "gt").mkdir(parents=True)
        (out / "gt" / "steer.txt").write_text("0\n")
    monkeypatch.setattr(cloudaug.sim, "record_drive", record)
    monkeypatch.setattr(cloudaug.sim, "evaluate", lambda policy, **kw: calls.append(("eval", kw["traffic"])) or {})
    monkeypatch.setattr(cloudaug.model, "load_policy", lambda *a, **k: None)
    dataset_gain = dataclasses.replace(PROFILES["fast"], eval_steering="dataset")   # the older caches' gain
    quiet = Experiment(dataset_gain, {}, tmp_path, progress=False)
    busy = Experiment(dataclasses.replace(dataset_gain, record_traffic=10, eval_traffic=8), {}, tmp_path,
                      progress=False)
    d0, d1 = quiet.record("train", 0.0), busy.record("train", 0.0)
    assert d0 != d1 and calls == [("record", 0), ("record", 10)]
    # without traffic the keys are the ones the caches were made under (no traffic term)
    assert d0[0].name == "train-" + _key(300, 0.0, 0, "town01", TOWNS_REVISION)
    model = tmp_path / "m.pt"
    quiet.evaluate(model, "selfsup", "town01")
    busy.evaluate(model, "selfsup", "town01")
    assert calls[2:] == [("eval", 0), ("eval", 8)]
    assert len(list((tmp_path / "evals").iterdir())) == 2
    # a cached evaluation counts the compute it took when made, once per cache file
    again = Experiment(dataset_gain, {}, tmp_path, progress=False)
    again.evaluate(model, "selfsup", "town01")
    again.evaluate(model, "selfsup", "town01")
    assert list(again.eval_s.values()) == list(quiet.eval_s.values()) and len(again.eval_s) == 1
    assert (tmp_path / "evals" / f"m-selfsup-town01-0.0-{_key(None, 135, 0)}.json").is_file()
    # eval_steering=vehicle: a PointNet steers for the simulated car, cached apart
    geometry = []

    class Steers:
        def for_vehicle(self, *a):
            geometry.append(a)
    monkeypatch.setattr(cloudaug.model, "load_policy", lambda *a, **k: Steers())
    Experiment(dataclasses.replace(PROFILES["fast"], eval_steering="vehicle"), {}, tmp_path,
               progress=False).evaluate(model, "selfsup", "town01")
    assert geometry == [(2.5, 1.25, 0.6)] and len(list((tmp_path / "evals").iterdir())) == 3


@pytest.mark.parametrize("name", sorted(p.name for p in (Path(__file__).resolve().parents[1] / "datasets").glob("*.yaml")))
def test_every_shipped_experiment_file_has_a_valid_dataset_section(name):
    """A typo or an out-of-range value in datasets/*.yaml fails here, not an hour into a run."""
    from cloudaug.config import flatten_config
    values, _ = load_experiment_file(Path(__file__).resolve().parents[1] / "datasets" / name)
    cfg = load_config(values=flatten_config(values))
    for key, v in flatten_config(values).items():       # and every value reached the config
        obj = cfg
        for part in key.split("."):
            obj = getattr(obj, part)
        assert obj == v or (isinstance(v, list) and list(obj) == v), key


def test_parallel_jobs_give_the_same_models_and_results_as_one_process(tmp_path):
    """--jobs trains and evaluates in spawned worker processes; every checkpoint and every
    figure must equal the one-process run's (same seeds, same cache keys)."""
    import torch

    from cloudaug.model.checkpoint import load_checkpoint
    overrides = {"record_frames": 40, "episodes": 2, "eval_frames": 10, "perturbation": [0.0, 0.2],
                 "perturbation_towns": ["town01"], "eval_towns": ["town01"], "depth_modes": ["gt_depth"],
                 "epochs": 1, "num_points": 128, "train_seeds": [0, 1]}
    runs = {jobs: run_experiment(None, "fast", tmp_path / f"cache{jobs}", tmp_path / f"res{jobs}", progress=False,
                                 configs=["ours"], profile_overrides=overrides, jobs=jobs) for jobs in (1, 2)}
    assert runs[2]["configs"] == runs[1]["configs"] and runs[2]["training"] == runs[1]["training"]
    assert len(runs[2]["configs"]["ours"]["town01"]["gt_depth"]["starts"]) == 2
    models = {jobs: sorted((tmp_path / f"cache{jobs}" / "models").glob("ours-gt_depth-*.pt")) for jobs in (1, 2)}
    assert [m.name for m in models[2]] == [m.name for m in models[1]] and len(models[1]) == 2
    for a, b in zip(models[1], models[2]):
        wa, wb = (load_checkpoint(m)["state_dict"] for m in (a, b))
        assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # both seeds trained in worker processes, whose log lines reach the report's log
    assert any("2 jobs (train) in 2 processes" in line for line in runs[2]["log"])
    assert sum("training PointNet" in line for line in runs[2]["log"]) == 2
    with pytest.raises(CloudaugError, match="--jobs must be at least 1"):
        run_experiment(None, "fast", tmp_path / "cache1", tmp_path / "res", progress=False, jobs=0)
    # the same call twice is one job: nothing to spread over processes, so none start
    from cloudaug.experiment import Experiment
    ex = Experiment(PROFILES["fast"], {}, tmp_path / "cache1", progress=False)
    ex.prefetch([("evaluate", (models[1][0], "gt_depth", "town01", 0.0, None))] * 2, jobs=2)
    assert ex.log == []
