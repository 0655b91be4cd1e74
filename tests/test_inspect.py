"""inspect / validate / show / export-ply, as functions and as CLI commands."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cloudaug.cli import main
from cloudaug.inspection import export_ply, show, summary, validate
from cloudaug.shards import DatasetContent, write_dataset
from cloudaug.shards.synthetic import synthetic_content

FORMATS = ["zarr", "hdf5"]


@pytest.fixture(scope="module")
def content():
    return synthetic_content(num_frames=20, num_points=64, seed=5)


def _write(tmp_path, content, fmt, **kw):
    name = "d.zarr" if fmt == "zarr" else "d.h5"
    return write_dataset(tmp_path / name, content, format=fmt, samples_per_shard=32, chunk_samples=8, **kw)


def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        b = f.read(1)
        f.seek(offset)
        f.write(bytes([b[0] ^ 0xFF]))


def _chunk_bytes(ds_path: Path, fmt: str, k: int) -> tuple[Path, int, int]:
    """(file, byte offset, size) of samples/points chunk k."""
    if fmt == "zarr":
        per = 32 // 8
        f = ds_path / "samples" / "points" / "c" / str(k // per) / "0" / "0"
        raw = f.read_bytes()
        idx = np.frombuffer(raw[-(16 * per + 4):-4], dtype="<u8").reshape(per, 2)
        off, n = idx[k % per]
        return f, int(off), int(n)
    import h5py
    with h5py.File(ds_path, "r") as h:
        info = h["samples/points"].id.get_chunk_info(k)
        return ds_path, int(info.byte_offset), int(info.size)


@pytest.mark.parametrize("fmt", FORMATS)
def test_clean_dataset_validates(tmp_path, content, fmt):
    assert validate(_write(tmp_path, content, fmt)) == []


@pytest.mark.parametrize("fmt", FORMATS)
def test_flipped_byte_is_located(tmp_path, content, fmt):
    p = _write(tmp_path, content, fmt)
    f, off, n = _chunk_bytes(p, fmt, 2)         # samples 16..23
    _flip(f, off + n // 2)
    problems = validate(p)
    assert problems, "corruption not detected"
    assert any(x.startswith("samples/points[16:24]") for x in problems), problems
    assert not any(x.startswith("samples/points[8:16]") for x in problems)


def test_flipped_byte_in_small_array_names_index(tmp_path, content):
    p = _write(tmp_path, content, "zarr", compression="none")
    f = p / "samples" / "dx" / "c" / "0"
    _flip(f, 4 * 13 + 3)                          # high byte of dx[13], uncompressed
    problems = validate(p)
    assert any(x.startswith("samples/dx[0:") and "checksum mismatch" in x for x in problems), problems
    assert any(x.startswith("samples/dx[13]") or x.startswith("samples/steer[13]") for x in problems), problems


@pytest.mark.parametrize("fmt", FORMATS)
def test_truncated_file_fails(tmp_path, content, fmt):
    p = _write(tmp_path, content, fmt)
    if fmt == "zarr":
        f = p / "samples" / "points" / "c" / "1" / "0" / "0"      # samples 32..63
        raw = f.read_bytes()
        f.write_bytes(raw[: len(raw) // 2])
        problems = validate(p)
        assert any(x.startswith("samples/points[32:40]") for x in problems), problems
        assert "samples/points/c/1/0/0" in " ".join(problems)
    else:
        raw = p.read_bytes()
        p.write_bytes(raw[: int(len(raw) * 0.6)])
        problems = validate(p)
        assert problems and str(p) in problems[0] and "truncated" in problems[0], problems


@pytest.mark.parametrize("fmt", FORMATS)
def test_wrong_schema_version_fails(tmp_path, content, fmt):
    p = _write(tmp_path, content, fmt)
    if fmt == "zarr":
        meta = json.loads((p / "zarr.json").read_text())
        meta["attributes"]["schema_version"] = 2
        (p / "zarr.json").write_text(json.dumps(meta))
    else:
        import h5py
        with h5py.File(p, "r+") as f:
            f.attrs["schema_version"] = 2
    problems = validate(p)
    assert len(problems) == 1 and str(p) in problems[0] and "schema_version 2" in problems[0]


def test_bad_values_are_named(tmp_path, content):
    arrays = {k: np.array(v, copy=True) for k, v in content.arrays.items()}
    arrays["samples/dx"][7] = np.nan
    arrays["samples/points"][11, 5, 2] = np.inf
    arrays["samples/frame"][19] = 10_000
    arrays["frames/T_wc"][3, :3, :3] *= 2
    p = write_dataset(tmp_path / "bad.zarr", DatasetContent(arrays, content.attrs))
    problems = validate(p)
    text = "\n".join(problems)
    assert "samples/dx[7]: non-finite" in text
    assert "samples/points[11]: non-finite" in text
    assert "samples/frame[19]: frame index outside" in text
    assert "frames/T_wc[3]: rotation is not orthonormal" in text


def test_steer_must_match_label(tmp_path, content):
    arrays = dict(content.arrays)
    st = arrays["samples/steer"].copy()
    st[4] += 0.1
    arrays["samples/steer"] = st
    problems = validate(write_dataset(tmp_path / "s.h5", DatasetContent(arrays, content.attrs), format="hdf5"))
    assert any(x.startswith("samples/steer[4]: steer does not equal atan(0.5 * dx)") for x in problems), problems


def test_overlapping_splits_fail(tmp_path, content):
    arrays = dict(content.arrays)
    arrays["splits/val"] = np.concatenate([arrays["splits/val"], arrays["splits/train"][:1]])
    arrays["splits/val"].sort()
    problems = validate(write_dataset(tmp_path / "o.zarr", DatasetContent(arrays, content.attrs)))
    assert any("is also in splits/train" in x for x in problems), problems


def test_block_splits_must_not_share_a_frame(tmp_path, content):
    import copy
    attrs = copy.deepcopy(content.attrs)
    attrs["config"]["output"]["split_by"] = "blocks"
    arrays = dict(content.arrays)
    frame = arrays["samples/frame"]
    val = arrays["splits/val"]
    moved = val[frame[val] == frame[val[0]]][:1]          # one cloud of a val frame goes to train
    arrays["splits/val"] = np.setdiff1d(val, moved)
    arrays["splits/train"] = np.sort(np.concatenate([arrays["splits/train"], moved]))
    problems = validate(write_dataset(tmp_path / "b.zarr", DatasetContent(arrays, attrs)))
    assert any(f"frame {frame[moved[0]]} of sequence" in x and "is also in splits/train" in x
               for x in problems), problems


def test_tampered_metadata_changes_content_hash(tmp_path, content):
    p = _write(tmp_path, content, "zarr")
    meta = json.loads((p / "zarr.json").read_text())
    meta["attributes"]["input_fingerprint"] = "something else"
    (p / "zarr.json").write_text(json.dumps(meta))
    assert any("content_hash" in x for x in validate(p))


def test_summary(tmp_path, content):
    p = _write(tmp_path, content, "hdf5")
    s = summary(p)
    json.dumps(s)
    assert s["quality"] == content.attrs["quality"]
    assert s["counts"] == {"samples": 60, "points_per_sample": 64, "frames": 20, "sequences": 1}
    assert s["splits"]["train"]["count"] == len(content.arrays["splits/train"])
    assert s["arrays"]["samples/points"] == {"shape": [60, 64, 3], "dtype": "float32"}
    assert s["labels"]["n_valid"]["min"] == float(content.arrays["samples/n_valid"].min())
    assert set(s["per_offset"]) == {"-1.000", "+0.000", "+1.000"}
    assert s["config"] == content.attrs["config"] and s["format"] == "hdf5"


@pytest.mark.parametrize("fmt", FORMATS)
def test_show_and_export(tmp_path, content, fmt):
    p = _write(tmp_path, content, fmt)
    png = show(p, tmp_path / "fig.png", sample=7)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import open3d as o3d
    ply = export_ply(p, 7, tmp_path / "s.ply")
    pc = o3d.io.read_point_cloud(str(ply))
    assert np.allclose(np.asarray(pc.points), content.arrays["samples/points"][7], atol=1e-6)


def test_cli(tmp_path, content):
    p = _write(tmp_path, content, "zarr")
    r = CliRunner()
    res = r.invoke(main, ["inspect", str(p), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["quality"] == content.attrs["quality"]
    res = r.invoke(main, ["inspect", str(p)])
    assert res.exit_code == 0 and "samples 60 x 64 points" in res.output
    res = r.invoke(main, ["inspect", str(p), "--card"])
    assert res.exit_code == 0 and res.output.startswith("---\n") and "# cloudaug dataset" in res.output
    res = r.invoke(main, ["validate", str(p)])
    assert res.exit_code == 0 and res.output.strip().endswith(": ok")
    res = r.invoke(main, ["show", str(p), "--out", str(tmp_path / "f.png"), "--sample", "3"])
    assert res.exit_code == 0 and (tmp_path / "f.png").exists()
    res = r.invoke(main, ["export-ply", str(p), "--sample", "3", "--out", str(tmp_path / "s.ply")])
    assert res.exit_code == 0 and (tmp_path / "s.ply").exists()
    res = r.invoke(main, ["export-ply", str(p), "--sample", "999", "--out", str(tmp_path / "t.ply")])
    assert res.exit_code == 2 and "error:" in res.output and "sample 999 out of range" in res.output
    res = r.invoke(main, ["inspect", str(tmp_path / "nothing.zarr")])
    assert res.exit_code == 2 and res.output.strip().count("\n") == 0 and "no such dataset" in res.output
    f, off, n = _chunk_bytes(p, "zarr", 1)
    _flip(f, off + n // 2)
    res = r.invoke(main, ["validate", str(p)])
    assert res.exit_code == 1 and "samples/points[8:16]" in res.output
