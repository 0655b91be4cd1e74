"""Training-time augmentation for the depth network's errors (cloudaug train --scale-jitter/--depth-noise)."""
import numpy as np
import torch

from cloudaug.model.train import depth_error_augment


def _cloud(B=64, N=256):
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(B, N, 3, generator=g) * torch.tensor([8.0, 2.0, 18.0]) + torch.tensor([-4.0, -0.5, 1.0])
    return pts


def test_points_stay_on_their_pixels_and_scale_within_the_bounds():
    pts = _cloud()
    out = depth_error_augment(pts, 0.1, 0.05, torch.Generator().manual_seed(1))
    f = out[..., 2] / pts[..., 2]                          # the factor along each ray
    np.testing.assert_allclose((out[..., :2] / out[..., 2:]).numpy(), (pts[..., :2] / pts[..., 2:]).numpy(),
                               rtol=1e-5, atol=1e-6)       # same (x/z, y/z): same pixel
    per_cloud = f.median(dim=1).values
    assert per_cloud.min() >= 0.88 and per_cloud.max() <= 1.12 and per_cloud.std() > 0.04
    rel = f / per_cloud[:, None] - 1
    assert abs(float(rel.std()) - 0.05) < 0.01             # per-point noise of the asked size


def test_scale_only_keeps_each_cloud_similar_and_zero_is_identity():
    pts = _cloud()
    out = depth_error_augment(pts, 0.2, 0.0, torch.Generator().manual_seed(2))
    f = out / pts
    assert torch.allclose(f, f[:, :1, :1].expand_as(f), rtol=1e-5)   # one factor per cloud
    assert torch.equal(depth_error_augment(pts, 0.0, 0.0, torch.Generator()), pts)


def test_the_cli_passes_the_augmentation_to_training(tmp_path):
    from pathlib import Path

    from click.testing import CliRunner

    from cloudaug.cli import main
    from cloudaug.model.checkpoint import load_checkpoint
    golden = Path(__file__).parent / "golden" / "schema-1.1.zarr"
    r = CliRunner().invoke(main, ["train", str(golden), "--out", str(tmp_path / "m.pt"), "--epochs", "1",
                                  "--points", "16", "--scale-jitter", "0.1", "--depth-noise", "0.05", "--side-cutout", "0.5",
                                  "--roadside-shift", "0.25", "--quiet"])
    assert r.exit_code == 0, r.output
    tc = load_checkpoint(tmp_path / "m.pt")["train_config"]
    assert tc["scale_jitter"] == 0.1 and tc["depth_noise"] == 0.05 and tc["side_cutout"] == 0.5
    assert tc["roadside_shift"] == 0.25
    r = CliRunner().invoke(main, ["train", str(golden), "--out", str(tmp_path / "m2.pt"), "--scale-jitter", "2"])
    assert r.exit_code == 2 and "scale-jitter" in r.output
