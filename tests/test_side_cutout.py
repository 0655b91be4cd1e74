"""Training-time augmentation for roadsides that open (cloudaug train --side-cutout)."""
import torch

from cloudaug.model.train import CUTOUT_LENGTH, CUTOUT_LATERAL, side_cutout


def _walls(B=200, per_wall=200):
    """Each cloud: a wall 3 m left and one 3 m right of the camera, every 0.1 m from z = 0 to 20."""
    z = torch.arange(per_wall, dtype=torch.float32) * 0.1
    left = torch.stack([torch.full_like(z, -3.0), torch.zeros_like(z), z], dim=1)
    right = torch.stack([torch.full_like(z, 3.0), torch.zeros_like(z), z], dim=1)
    return torch.cat([left, right])[None].repeat(B, 1, 1)


def test_one_wall_loses_one_band_and_nothing_else_changes():
    pts = _walls()
    out, removed = side_cutout(pts, 1.0, 20.0, torch.Generator().manual_seed(0))
    assert out.shape == pts.shape
    n_cut = 0
    for b in range(pts.shape[0]):
        kept = ~removed[b]
        assert torch.equal(out[b][kept], pts[b][kept])              # untouched points stay where they were
        src = {tuple(p) for p in pts[b][kept].tolist()}
        assert all(tuple(p) in src for p in out[b][removed[b]].tolist())   # removed ones become copies of kept ones
        gone = pts[b][removed[b]]
        if len(gone) == 0:
            continue                                                # the band missed the wall (beyond 20 m or
        n_cut += 1                                                  # a lateral distance past 3 m)
        assert len(set(torch.sign(gone[:, 0]).tolist())) == 1       # one side only
        wall = pts[b][torch.sign(pts[b][:, 0]) == torch.sign(gone[0, 0])]
        z_gone = gone[:, 2]
        lo, hi = float(z_gone.min()), float(z_gone.max())
        inside = (wall[:, 2] >= lo) & (wall[:, 2] <= hi)
        assert int(inside.sum()) == len(gone)                       # one contiguous band of that wall
        assert hi - lo <= CUTOUT_LENGTH[1] * 20.0 + 1e-4
        if hi < 19.85 and lo > 0.05:                                # a band wholly inside the wall
            assert hi - lo >= CUTOUT_LENGTH[0] * 20.0 - 0.1 - 1e-4
    # a 3 m wall is beyond the lateral distance (1-4 m) about 2/3 of the time, and bands start in [0, 20)
    assert 0.4 * len(pts) < n_cut < 0.9 * len(pts)
    assert CUTOUT_LATERAL[0] * 20.0 < 3.0 < CUTOUT_LATERAL[1] * 20.0


def test_probability_zero_is_identity_and_a_half_cuts_about_half():
    pts = _walls()
    out, removed = side_cutout(pts, 0.0, 20.0, torch.Generator().manual_seed(1))
    assert torch.equal(out, pts) and not removed.any()
    # every point far out on both sides: a cut cloud always loses something
    far = pts.clone()
    far[..., 0] *= 3.0                                              # walls at +-9 m
    far[..., 2] *= 0.5                                              # within 10 m: any band start < 10 m hits
    cut = 0
    for seed in range(5):
        _, removed = side_cutout(far, 0.5, 20.0, torch.Generator().manual_seed(seed))
        cut += int(removed.any(dim=1).sum())
    share = cut / (5 * len(pts))
    assert 0.2 < share < 0.5                                        # 0.5 x P(band starts before 10 m) = 0.25


def test_a_cloud_that_would_keep_too_few_points_stays_whole():
    pts = _walls(B=50)
    pts[..., 0] = -5.0                                              # everything on the left, far out
    pts[..., 2] = 1.0                                               # at one depth
    out, removed = side_cutout(pts, 1.0, 20.0, torch.Generator().manual_seed(2))
    assert torch.equal(out, pts) and not removed.any()
