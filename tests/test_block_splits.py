"""`output.split_by: blocks`: held-out blocks spread over one drive, through generate too."""
import numpy as np
import pytest

from cloudaug.shards.splits import make_block_splits


def _frames(n_frames, per_frame=11, sequences=1):
    f = np.tile(np.repeat(np.arange(n_frames), per_frame), sequences)
    q = np.repeat(np.arange(sequences), n_frames * per_frame)
    return f, q


@pytest.mark.parametrize("n,val,test,block", [(300, 0.1, 0.1, 20), (300, 0.2, 0.1, 20), (95, 0.1, 0.1, 10),
                                              (40, 0.1, 0.1, 20), (300, 0.0, 0.15, 25)])
def test_blocks_partition_whole_frames_and_spread_over_the_drive(n, val, test, block):
    f, q = _frames(n)
    s = make_block_splits(f, q, val, test, block)
    idx = np.concatenate(list(s.values()))
    assert len(idx) == len(f) and len(np.unique(idx)) == len(f)          # a partition of the samples
    blocks_of = {k: np.unique(f[v] // block) for k, v in s.items()}
    for k, b in blocks_of.items():                                         # a block is never split
        for other, b2 in blocks_of.items():
            assert other == k or not np.intersect1d(b, b2).size
    n_blocks = -(-n // block)
    for k, frac in (("val", val), ("test", test)):
        if frac == 0:
            assert len(s[k]) == 0
    held = np.sort(np.concatenate([blocks_of["val"], blocks_of["test"]]))
    if len(held) >= 2:
        # spread: no two held-out blocks adjacent, and the drive's both halves hold some
        assert np.diff(held).min() >= 2 and held.min() < n_blocks / 2 <= held.max()
    if n_blocks >= 10:
        assert len(s["train"]) >= (1 - val - test - 0.1) * len(f)


def test_each_sequence_gets_its_own_blocks():
    f, q = _frames(100, per_frame=3, sequences=2)
    s = make_block_splits(f, q, 0.1, 0.1, 10)
    for k in ("val", "test"):
        assert set(np.unique(q[s[k]])) == {0, 1}


def test_generate_with_block_splits(tmp_path):
    from cloudaug.config import load_config
    from cloudaug.data import open_dataset
    from cloudaug.pipeline import generate
    cfg = load_config(values={"poses.source": "datasets/sample/gt/poses.txt", "depth.source": "datasets/sample/gt/depth",
                              "frames.width": 160, "frames.height": 48, "clouds.num_points": 16,
                              "trajectories.num": 2, "output.split_by": "blocks", "output.split_block_frames": 5,
                              "output.val_fraction": 0.2, "output.test_fraction": 0.2})
    out = generate(["datasets/sample"], tmp_path / "b.zarr", cfg, progress=False, work=tmp_path / "w")
    with open_dataset(out) as r:
        frame = r["samples/frame"]
        held = [np.unique(frame[r[f"splits/{k}"]] // 5) for k in ("val", "test")]
        assert all(len(h) >= 2 for h in held)               # several blocks each ...
        assert min(h.min() for h in held) < frame.max() // 10  # ... from the first half of the drive on
        assert r.meta.config["output"]["split_by"] == "blocks"
        assert r.attrs["splits"]["split_by"] == "blocks" and "blocks" in r.attrs["splits"]["method"]
    from cloudaug.inspection import validate
    assert validate(out) == []                              # interleaved blocks are valid splits
