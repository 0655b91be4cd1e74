"""RGB baselines, the policy loader and `cloudaug train` (cloudaug.model)."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cloudaug import CloudaugError
from cloudaug.cli import main
from cloudaug.model import RGBPolicy, Steerer, load_checkpoint, load_pointnet, load_policy, train_rgb_baseline
from cloudaug.model.baseline import read_steer_file


def _drive(root, n=40, seed=0):
    """A fake `sim record` folder: a bright vertical bar whose column encodes the steering."""
    rng = np.random.default_rng(seed)
    (root / "frames").mkdir(parents=True)
    (root / "gt").mkdir()
    steer = rng.uniform(-0.4, 0.4, n)
    for i, s in enumerate(steer):
        img = np.full((48, 160, 3), 60, np.uint8)
        c = int(80 + s / 0.4 * 60)
        img[:, c - 6:c + 6] = 230
        cv2.imwrite(str(root / "frames" / f"{i:06d}.png"), img)
    np.savetxt(root / "gt" / "steer.txt", steer, fmt="%.9f")
    return root, steer


def test_rgb_baseline_trains_and_loads_as_policy(tmp_path):
    d, steer = _drive(tmp_path / "drive")
    d2, _ = _drive(tmp_path / "noisy", seed=1)
    out = train_rgb_baseline([d, d2], tmp_path / "rgb.pt", profile="fast", seed=0, epochs=3, progress=False, log=None)
    ck = load_checkpoint(out)
    assert ck["kind"] == "cloudaug-rgbcnn" and ck["metrics"]["train_frames"] + ck["metrics"]["val_frames"] == 80
    policy = load_policy(out)
    assert isinstance(policy, RGBPolicy)
    img = cv2.cvtColor(cv2.imread(str(d / "frames" / "000000.png")), cv2.COLOR_BGR2RGB)
    s = policy(img, None, np.eye(4))
    assert math.isfinite(s) and abs(s) <= 0.6
    with pytest.raises(CloudaugError, match="kind is 'cloudaug-rgbcnn'"):
        load_pointnet(out)
    with pytest.raises(CloudaugError, match="kind is 'cloudaug-rgbcnn'"):
        Steerer.from_checkpoint(out)
    # deterministic for a seed
    out2 = train_rgb_baseline([d, d2], tmp_path / "rgb2.pt", profile="fast", seed=0, epochs=3, progress=False, log=None)
    a, b = ck["state_dict"], load_checkpoint(out2)["state_dict"]
    assert all((a[k] == b[k]).all() for k in a)


def test_rgb_baseline_rejects_bad_drive_folders(tmp_path):
    with pytest.raises(CloudaugError, match="no frames"):
        train_rgb_baseline(tmp_path, tmp_path / "x.pt", progress=False, log=None)
    d, _ = _drive(tmp_path / "d", n=12)
    (d / "gt" / "steer.txt").write_text("0.1\n0.2\n")
    with pytest.raises(CloudaugError, match="12 frames but 2 steering"):
        train_rgb_baseline(d, tmp_path / "x.pt", progress=False, log=None)
    p = tmp_path / "s.txt"
    p.write_text("# header\n0 0.25\n1, -0.5\n\n")
    assert read_steer_file(p).tolist() == [0.25, -0.5]


@pytest.fixture(scope="module")
def zarr_dataset(tmp_path_factory):
    from cloudaug.shards import write_dataset
    from cloudaug.shards.synthetic import synthetic_content
    return write_dataset(tmp_path_factory.mktemp("ds") / "s.zarr", synthetic_content(num_frames=20, num_points=128))


def test_train_command_on_a_dataset(tmp_path, zarr_dataset):
    out = tmp_path / "m.pt"
    r = CliRunner().invoke(main, ["train", str(zarr_dataset), "--out", str(out), "--epochs", "2", "--points", "64",
                                  "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output[r.output.index("{"):])
    assert res["epochs_run"] == 2 and res["val_samples"] > 0 and math.isfinite(res["val_mae_m"])
    assert "test_mae_m" in res
    ck = load_checkpoint(out)
    from cloudaug.data import open_dataset
    with open_dataset(zarr_dataset) as ds:
        assert ck["config_hash"] == ds.attrs["config_hash"]
        K = ds["sequences/K"][0]
    assert ck["camera"]["fx"] == K[0, 0] and ck["camera"]["width"] == 640
    assert ck["num_points"] == 64 and ck["train_config"]["profile"] == "fast"
    # another kind is refused with one clear line
    bad = tmp_path / "bad.pt"
    import torch
    torch.save({"kind": "something-else"}, bad)
    r = CliRunner().invoke(main, ["train", str(tmp_path / "missing.zarr"), "--out", str(out)])
    assert r.exit_code == 2 and "no such dataset" in r.output
    with pytest.raises(CloudaugError, match="kind is 'something-else'"):
        load_policy(bad)
