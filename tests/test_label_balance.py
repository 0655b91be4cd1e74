"""Loss weights against imbalanced labels (TrainConfig.label_balance, label distribution smoothing)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from cloudaug import CloudaugError
from cloudaug.config import Config
from cloudaug.geometry import Camera
from cloudaug.model import train_pointnet
from cloudaug.model.train import label_balance_weights


def _weights_of(dx, beta):
    inner, w = label_balance_weights(dx, beta)
    return w[np.searchsorted(inner, dx, side="left")]


def test_two_separate_groups_get_the_analytic_weights():
    dx = np.r_[np.zeros(900), np.ones(100)]          # far apart: the smoothing kernel never joins them
    for beta, ratio in ((1.0, 9.0), (0.5, 3.0)):
        w = _weights_of(dx, beta)
        assert w.mean() == pytest.approx(1.0)
        assert w[-1] / w[0] == pytest.approx(ratio)  # density^-beta: (900 / 100) ** beta
    w = _weights_of(dx, 1.0)
    assert w[:900].sum() == pytest.approx(w[900:].sum())   # beta = 1: each group weighs the same in the loss
    assert np.all(_weights_of(dx, 0.0) == 1.0)


def test_a_lone_outlier_is_capped():
    dx = np.r_[np.zeros(10000), 5.0]
    w = _weights_of(dx, 1.0)
    assert w[-1] / w[0] == pytest.approx(10.0)       # not 10000: LDS_MAX_WEIGHT


def test_smoothed_density_spreads_weight_to_neighbours():
    rng = np.random.default_rng(0)
    dx = np.r_[rng.normal(-1.0, 0.3, 3000), rng.normal(1.0, 0.3, 1000)]   # one bend direction 3x as common
    w = _weights_of(dx, 1.0)
    assert w.mean() == pytest.approx(1.0)
    left, right = w[dx < 0].sum(), w[dx > 0].sum()
    assert 0.8 < left / right < 1.25                 # balanced where plain MSE weighs them 3 : 1


def test_a_rare_label_beside_a_common_one_shares_its_density():
    # one label a bin away from a cluster of 1000: the smoothed density is the cluster's, not
    # the raw histogram's count of 1 (which would give it the cap, 10x the cluster's weight)
    dx = np.r_[np.zeros(1000), 0.02, np.ones(1000)]
    w = _weights_of(dx, 1.0)
    assert w[1000] / w[0] < 1.5


class _SameCloud(Dataset):
    """Every sample the same cloud: no input tells the labels apart, so the net can only
    learn a constant, the weighted mean of the labels that its loss minimises."""

    def __init__(self, labels):
        self.labels = np.asarray(labels, np.float32)
        self.points = torch.as_tensor(np.random.default_rng(0).uniform(-5, 5, (256, 3)), dtype=torch.float32)

    def __len__(self):
        return len(self.labels)

    def __getitem__(self, i):
        return {"points": self.points, "dx": torch.tensor(self.labels[i])}


def _constant_learnt(tmp_path, beta):
    ds = _SameCloud(np.r_[np.zeros(90), np.full(10, 4.0)])
    cfg, cam = Config(), Camera.from_fov(160, 48, 90.0)
    res = train_pointnet(ds, tmp_path / f"m{beta}.pt", profile="fast", val=ds, epochs=40, batch_size=20,
                         meta={"config": cfg.to_dict(), "config_hash": cfg.hash(), "camera": cam.to_dict()},
                         # LayerNorm: BatchNorm's eval-mode statistics of identical inputs are degenerate
                         model_overrides={"mlp": (16, 16), "head": (16,), "dropout": 0.0, "norm": "layer",
                                          "head_norm": "layer"},
                         train_overrides={"num_points": 64, "patience": 40, "lr": 1e-2, "label_balance": beta},
                         progress=False, log=None)
    with torch.no_grad():
        return float(res.model(ds.points[None]).squeeze())


def test_the_weighted_loss_moves_the_minimiser(tmp_path):
    # labels 0 (90 of them) and 4 (10); the validation loss (which picks the epoch) is weighted alike
    assert _constant_learnt(tmp_path, 0.0) == pytest.approx(0.4, abs=0.15)   # MSE: the plain mean
    assert _constant_learnt(tmp_path, 1.0) == pytest.approx(2.0, abs=0.15)   # both groups weigh the same


def test_negative_balance_is_refused(tmp_path):
    with pytest.raises(CloudaugError, match="label_balance"):
        train_pointnet(_SameCloud([0.0, 1.0]), tmp_path / "m.pt", profile="fast", progress=False, log=None,
                       train_overrides={"label_balance": -1.0})


def test_the_cli_trains_a_cloudaug_dataset_with_it(tmp_path):
    from pathlib import Path

    from click.testing import CliRunner

    from cloudaug.cli import main
    from cloudaug.model.checkpoint import load_checkpoint
    golden = Path(__file__).parent / "golden" / "schema-1.1.zarr"
    r = CliRunner().invoke(main, ["train", str(golden), "--out", str(tmp_path / "m.pt"), "--epochs", "1",
                                  "--points", "16", "--label-balance", "0.5", "--quiet"])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(tmp_path / "m.pt")["train_config"]["label_balance"] == 0.5
