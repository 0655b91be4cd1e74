"""Readers: numpy reader, CloudDataset, workers, sampler, errors, the external example."""
from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from cloudaug import CloudaugError
from cloudaug.data import ChunkShuffleSampler, CloudDataset, open_dataset
from cloudaug.shards import write_dataset
from cloudaug.shards.synthetic import synthetic_content

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def content():
    return synthetic_content(num_frames=40, num_points=32, seed=1)


@pytest.fixture(scope="module", params=["zarr", "hdf5"])
def dataset(request, tmp_path_factory, content):
    d = tmp_path_factory.mktemp(request.param)
    return write_dataset(d / ("d.zarr" if request.param == "zarr" else "d.h5"), content,
                         format=request.param, samples_per_shard=32, chunk_samples=8)


def test_cloud_dataset_items(dataset, content):
    ds = CloudDataset(dataset, split="val")
    idx = content.arrays["splits/val"]
    assert len(ds) == len(idx)
    item = ds[3]
    j = int(idx[3])
    assert item["points"].dtype == torch.float32 and item["points"].shape == (32, 3)
    assert torch.equal(item["points"], torch.from_numpy(content.arrays["samples/points"][j]))
    assert item["dx"].dtype == torch.float32 and float(item["dx"]) == float(content.arrays["samples/dx"][j])
    assert int(item["frame"]) == int(content.arrays["samples/frame"][j]) and int(item["index"]) == j
    item["points"][0, 0] = 1e6                  # writable and does not poison the cache
    assert float(ds[3]["points"][0, 0]) != 1e6
    with pytest.raises(IndexError):
        ds[len(ds)]
    assert len(CloudDataset(dataset, split="all")) == content.num_samples
    with pytest.raises(CloudaugError, match="no split 'dev'"):
        CloudDataset(dataset, split="dev")


def test_transform(dataset):
    ds = CloudDataset(dataset, split="train", transform=lambda s: {**s, "points": s["points"] * 2})
    raw = CloudDataset(dataset, split="train")
    assert torch.equal(ds[0]["points"], raw[0]["points"] * 2)


@pytest.mark.parametrize("shuffle", ["none", "chunk", "random"])
def test_two_workers_each_sample_once_per_epoch(dataset, content, shuffle):
    ds = CloudDataset(dataset, split="train")
    sampler = {"none": None, "chunk": ChunkShuffleSampler(ds, seed=0, window=2), "random": None}[shuffle]
    loader = DataLoader(ds, batch_size=5, num_workers=2, sampler=sampler, shuffle=shuffle == "random",
                        persistent_workers=True)
    want = content.arrays["splits/train"].tolist()
    for epoch in range(2):
        seen = []
        for batch in loader:
            seen += batch["index"].tolist()
            for b, j in enumerate(batch["index"].tolist()):
                assert torch.equal(batch["points"][b], torch.from_numpy(content.arrays["samples/points"][j]))
                assert float(batch["dx"][b]) == float(content.arrays["samples/dx"][j])
        assert sorted(seen) == want, epoch
        assert len(seen) == len(want)


def test_chunk_shuffle_sampler(dataset):
    ds = CloudDataset(dataset, split="all")
    s = ChunkShuffleSampler(ds, seed=7, window=2)
    e0, e1 = list(s), list(s)
    assert sorted(e0) == sorted(e1) == list(range(len(ds)))
    assert e0 != e1 and e0 != list(range(len(ds)))
    s2 = ChunkShuffleSampler(ds, seed=7, window=2)
    s2.set_epoch(0)
    assert list(s2) == e0
    # within a window of 2 chunks, consecutive positions come from <= 2 chunks
    chunks = np.asarray(ds.indices)[e0] // ds.chunk_rows
    assert all(len(set(chunks[w:w + 16].tolist())) <= 2 for w in range(0, len(chunks), 16))


def test_reader_pickles_and_reopens(dataset, content):
    r = open_dataset(dataset)
    p0 = r.points(5)
    r2 = pickle.loads(pickle.dumps(r))
    assert r2._backend is None
    assert np.array_equal(r2.points(5), p0)
    r.close()
    r2.close()
    ds = CloudDataset(dataset)
    assert ds.reader._backend is None        # nothing held open before workers fork


def test_reader_api(dataset, content):
    with open_dataset(dataset) as r:
        assert len(r) == content.num_samples
        assert np.array_equal(r["frames/T_wc"], content.arrays["frames/T_wc"])
        assert set(r.splits) == {"train", "val", "test"}
        assert "samples/points" in r.names()
        with pytest.raises(IndexError):
            r.points(content.num_samples)
        assert np.array_equal(r.points(-1), content.arrays["samples/points"][-1])


def test_open_errors(tmp_path, dataset):
    with pytest.raises(CloudaugError, match="no such dataset"):
        open_dataset(tmp_path / "missing.zarr")
    (tmp_path / "junk.h5").write_bytes(b"hello world")
    with pytest.raises(CloudaugError, match=r"junk\.h5: not a cloudaug dataset"):
        open_dataset(tmp_path / "junk.h5")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CloudaugError, match="empty: not a cloudaug dataset"):
        open_dataset(tmp_path / "empty")
    import h5py
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(CloudaugError, match=r"other\.h5: not a cloudaug dataset"):
        open_dataset(tmp_path / "other.h5")


def _set_schema_version(path: Path, v):
    if path.is_dir():
        meta = json.loads((path / "zarr.json").read_text())
        meta["attributes"]["schema_version"] = v
        (path / "zarr.json").write_text(json.dumps(meta))
    else:
        import h5py
        with h5py.File(path, "r+") as f:
            f.attrs["schema_version"] = v


@pytest.mark.parametrize("fmt", ["zarr", "hdf5"])
def test_wrong_schema_version(tmp_path, content, fmt):
    p = write_dataset(tmp_path / ("d.zarr" if fmt == "zarr" else "d.h5"), content, format=fmt)
    _set_schema_version(p, 99)
    with pytest.raises(CloudaugError, match=r"d\.(zarr|h5): schema_version 99 is not supported"):
        open_dataset(p)


def test_numpy_reader_does_not_import_torch(dataset):
    code = ("import sys; from cloudaug.shards.reader import open_backend; "
            "import cloudaug.shards, cloudaug.shards.reader; b = open_backend(__import__('pathlib').Path(sys.argv[1])); "
            "b.read_chunk('samples/points', 0); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(dataset)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_train_external_example_runs(tmp_path, dataset):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "train_external.py"), str(dataset),
                          "--epochs", "2", "--batch-size", "8", "--workers", "2", "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["epochs"] == 2 and np.isfinite(res["train_loss"][-1]) and np.isfinite(res["val_loss"][-1])
    assert res["train_samples_per_epoch"] == res["train_size"]
