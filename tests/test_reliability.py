"""Reliability as a property of the suite: bad inputs, faults and damaged datasets.

Every case has an id; docs/reliability.md lists the same ids with what happens (a test
below keeps the two in step). Bad inputs go through the real CLI in a subprocess and must
give exit code 2, one `error:` line naming the file/key, no traceback, nothing at --out,
and the input untouched.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.data import CloudDataset, open_dataset
from cloudaug.inspection import validate
from cloudaug.shards import write_dataset
from cloudaug.shards.synthetic import synthetic_content

ARGS = ["--size", "320x96", "--num-points", "256", "--set", "labels.lookahead_m=4", "--quiet"]
DOC = Path(__file__).resolve().parents[1] / "docs" / "reliability.md"


def cli(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cloudaug.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


def tree_digest(root: Path) -> str:
    """sha256 over every file's relative path and bytes below root (or of one file)."""
    h = hashlib.sha256()
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    for f in files:
        h.update(str(f.relative_to(root.parent)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def assert_one_error_line(p: subprocess.CompletedProcess, match: str) -> None:
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert re.search(match, lines[0]), lines[0]


@pytest.fixture(scope="module")
def drive(drive):
    return drive[0]                      # conftest's analytic drive: its folder


# ------------------------------------------------------------------ bad inputs, via the CLI

def _npy_depth(src: Path, fn) -> None:
    """Replace gt/depth by .npy maps made by fn(shape) (the same for every frame)."""
    d = src / "gt" / "depth"
    shutil.rmtree(d)
    d.mkdir()
    for i in range(24):
        np.save(d / f"{i:06d}.npy", fn((96, 320)))


def _intrinsics(src: Path, **kw) -> None:
    p = src / "intrinsics.json"
    d = json.loads(p.read_text())
    d.update(kw)
    p.write_text(json.dumps(d).replace('"__NaN__"', "NaN").replace('"__Inf__"', "Infinity"))


def _poses(src: Path, fn) -> None:
    p = src / "gt" / "poses.txt"
    p.write_text(fn(p.read_text().splitlines()))


def _file(path: Path, text: str, args: list) -> list:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return args


def _reflect(lines: list[str]) -> str:
    row = lines[3].split()
    row[0] = str(-float(row[0]))            # x axis flipped: det R = -1
    lines[3] = " ".join(row)
    return "\n".join(lines) + "\n"


# id -> (prepare(src, tmp) -> extra CLI args, regex the error line must match)
BAD_INPUTS = {
    "out-is-input": (lambda s, t: ["--out", s, "--overwrite"], r"output is the input drive"),
    "out-contains-input": (lambda s, t: ["--out", t, "--overwrite"], r"output contains the input drive"),
    "out-is-pose-file": (lambda s, t: ["--out", s / "gt" / "poses.txt", "--overwrite"], r"is the pose file"),
    "out-is-depth-folder": (lambda s, t: ["--out", s / "gt" / "depth", "--overwrite"], r"is the depth folder"),
    "out-is-work-folder": (lambda s, t: ["--out", t / "o.zarr", "--work", s, "--overwrite"],
                           r"work folder is the input drive"),
    "out-not-a-dataset-folder": (lambda s, t: _file(t / "notes" / "a.txt", "x", ["--out", t / "notes", "--overwrite"]),
                                 r"notes: is a folder that is not a cloudaug"),
    "out-plain-file": (lambda s, t: _file(t / "f.zarr", "x", ["--out", t / "f.zarr", "--overwrite"]),
                       r"f.zarr: is a file that is not a cloudaug dataset"),
    "out-exists": (lambda s, t: (t / "o.zarr").mkdir() or ["--out", t / "o.zarr"], r"already exists"),
    "out-parent-missing": (lambda s, t: ["--out", t / "no" / "o.zarr"], r"output folder does not exist"),
    "depth-all-nan": (lambda s, t: _npy_depth(s, lambda sh: np.full(sh, np.nan, np.float32)), r"000000.npy: no valid depth"),
    "depth-all-negative": (lambda s, t: _npy_depth(s, lambda sh: -np.ones(sh, np.float32)), r"000000.npy: no valid depth"),
    "depth-integer-mm-npy": (lambda s, t: _npy_depth(s, lambda sh: np.full(sh, 5000, np.int32)),
                             r"000000.npy: .npy depth has dtype int32"),
    "depth-empty-map": (lambda s, t: _npy_depth(s, lambda sh: np.zeros((0, 0), np.float32)),
                        r"000000.npy: depth must be a non-empty 2-D array"),
    "depth-cut-everything": (lambda s, t: ["--set", "clouds.max_depth=0.01"],
                             r"drive: \d+ of 24 frames give fewer than 2 cloud points \(\d+ no depth within max depth"),
    "max-depth-nan": (lambda s, t: ["--set", "clouds.max_depth=.nan"], r"clouds.max_depth: nan is not a finite number"),
    "intrinsics-nan": (lambda s, t: _intrinsics(s, fx="__NaN__"), r"intrinsics.json: fx must be finite"),
    "intrinsics-infinity": (lambda s, t: _intrinsics(s, fy="__Inf__"), r"intrinsics.json: fy must be finite"),
    "intrinsics-aspect": (lambda s, t: _intrinsics(s, width=640, height=480), r"intrinsics.json: intrinsics for 640x480"),
    "poses-extra-row": (lambda s, t: _poses(s, lambda ln: "\n".join([ln[0]] + ln) + "\n"),
                        r"poses.txt: 25 poses for the 24 frames"),
    "poses-reflection": (lambda s, t: _poses(s, _reflect), r"poses.txt: row 4 is a reflection"),
    "max-frames-negative": (lambda s, t: ["--max-frames", "-10"], r"frames.max_frames: -10 is out of range"),
    "num-trajectories-negative": (lambda s, t: ["--set", "trajectories.num=-3"], r"trajectories.num: -3 is out of range"),
    "offsets-500m": (lambda s, t: ["--set", "trajectories.offsets=[-500, 500]"],
                     r"trajectories.offsets: -500.0 is out of range"),
    "no-offsets": (lambda s, t: ["--set", "trajectories.offsets=[]", "--set", "trajectories.include_reference=false"],
                   r"no offsets to synthesize"),
    "val-fraction-1.5": (lambda s, t: ["--set", "output.val_fraction=1.5"], r"output.val_fraction: 1.5 is out of range"),
    "seed-negative": (lambda s, t: ["--seed", "-1"], r"seed: -1 is out of range"),
    "set-yaml-syntax": (lambda s, t: ["--set", "clouds.max_depth=[1"], r"the value is not valid YAML"),
    "set-unknown-key": (lambda s, t: ["--set", "clouds.maxdepth=3"], r"unknown config key 'clouds.maxdepth'"),
    "compression-typo": (lambda s, t: ["--set", "output.compression=lz4"], r"output.compression: 'lz4' is not one of"),
    "depth-scale-typo": (lambda s, t: ["--set", "depth.scale=median-sfm"], r"depth.scale: 'median-sfm' is not one of"),
    "mapper-typo": (lambda s, t: ["--set", "poses.mapper=glob"], r"poses.mapper: 'glob' is not one of"),
    "fill-in-typo": (lambda s, t: ["--fill-in", "sideways"], r"Invalid value for '--fill-in'"),
    "config-yaml-syntax": (lambda s, t: _file(t / "c.yaml", "clouds: [1, 2\n", ["--config", t / "c.yaml"]),
                           r"c.yaml: not valid YAML"),
    "zarr-lzf": (lambda s, t: ["--set", "output.compression=lzf"], r"'lzf' exists only for HDF5"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_error_line_and_touches_nothing(drive, tmp_path, case):
    prepare, match = BAD_INPUTS[case]
    src = tmp_path / "drive"
    shutil.copytree(drive, src)
    args = prepare(src, tmp_path) or []
    if "--out" not in args:
        args += ["--out", tmp_path / "o.zarr"]
    out = Path(args[args.index("--out") + 1])
    existed = out.exists()
    before = tree_digest(src)
    others = sorted(p.name for p in tmp_path.iterdir())
    p = cli("generate", src, "--poses", src / "gt" / "poses.txt", "--depth", src / "gt" / "depth", *ARGS, *args)
    assert_one_error_line(p, match)
    assert tree_digest(src) == before                      # the input is untouched
    assert out.exists() == existed                          # nothing written at --out
    assert sorted(p.name for p in tmp_path.iterdir()) == others   # no stray work folder, lock or partial


def test_truncated_video_warns(tmp_path):
    import cv2
    from cloudaug.io.frames import load_video
    from cloudaug.config import FramesConfig
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(30):
        w.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    w.release()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])                # cut in the middle of the stream
    with pytest.warns(UserWarning, match=r"v.avi: decoded \d+ of the 30 frames"):
        seq = load_video(path, FramesConfig(width=64, height=48, fov_deg=90))
    assert 2 <= len(seq) < 30


# ------------------------------------------------------------------ faults

def _mount_tmpfs(path: Path, size: str, ro: bool = False) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    return subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True).returncode == 0


@pytest.fixture
def small_fs(tmp_path):
    mnt = tmp_path / "small"
    if os.geteuid() != 0 or not _mount_tmpfs(mnt, "2m"):
        pytest.skip("needs root and tmpfs mounts to make a full filesystem")
    yield mnt
    subprocess.run(["umount", str(mnt)], capture_output=True)


@pytest.mark.parametrize("fmt", ["zarr", "hdf5"])
def test_full_disk_is_a_clear_error_and_leaves_nothing(drive, tmp_path, small_fs, fmt):
    """fault-full-disk: 2 MB of space for a ~6 MB dataset (HDF5 used to segfault here)."""
    out = small_fs / ("d.zarr" if fmt == "zarr" else "d.h5")
    p = cli("generate", drive, "--out", out, "--work", tmp_path / "w", "--poses", drive / "gt" / "poses.txt",
            "--depth", drive / "gt" / "depth", *ARGS, "--num-points", "2048", "--set", "output.compression=none")
    assert_one_error_line(p, rf"{out.name}: cannot write the dataset: no space left on the device")
    assert list(small_fs.iterdir()) == []


def test_full_disk_in_the_work_folder(drive, tmp_path, small_fs):
    """fault-full-work-disk: the part files do not fit."""
    p = cli("generate", drive, "--out", tmp_path / "d.zarr", "--work", small_fs / "w", "--poses",
            drive / "gt" / "poses.txt", "--depth", drive / "gt" / "depth", *ARGS, "--num-points", "4096")
    assert_one_error_line(p, r"No space left on device")
    assert not (tmp_path / "d.zarr").exists()


def test_read_only_filesystem(drive, tmp_path):
    """fault-read-only: the output folder is on a read-only filesystem."""
    mnt = tmp_path / "ro"
    if os.geteuid() != 0 or not _mount_tmpfs(mnt, "1m", ro=True):
        pytest.skip("needs root and tmpfs mounts")
    try:
        p = cli("generate", drive, "--out", mnt / "d.zarr", "--work", tmp_path / "w", "--poses",
                drive / "gt" / "poses.txt", "--depth", drive / "gt" / "depth", *ARGS)
        assert_one_error_line(p, r"d.zarr: cannot write the output here: Read-only file system")
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_two_concurrent_generates_never_both_write(drive, tmp_path):
    """fault-concurrent: two runs to one --out; one writes, the other says why it did not."""
    args = [sys.executable, "-m", "cloudaug.cli", "generate", str(drive), "--out", str(tmp_path / "d.zarr"),
            "--poses", str(drive / "gt" / "poses.txt"), "--depth", str(drive / "gt" / "depth"), *ARGS]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    res = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(r[0] for r in res)
    assert codes == [0, 2], res
    loser = next(err for rc, err in res if rc == 2)
    assert re.search(r"another cloudaug run \(pid \d+\) is writing this output|already exists", loser), loser
    assert validate(tmp_path / "d.zarr") == []


def test_lock_names_a_holder_that_has_not_yet_written_its_pid(tmp_path):
    """The holder locks first and writes its pid just after: a run refused in between still names it."""
    import fcntl
    import threading

    from cloudaug.shards.target import TargetLock
    target = tmp_path / "d.zarr"
    fd = os.open(tmp_path / ".d.zarr.lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    late = threading.Timer(0.1, lambda: os.pwrite(fd, b"4242", 0))
    late.start()
    try:
        with pytest.raises(CloudaugError, match=r"another cloudaug run \(pid 4242\)"):
            with TargetLock(target):
                pass
    finally:
        late.join()
        os.close(fd)


@pytest.mark.parametrize("fmt", ["zarr", "hdf5"])
def test_reader_open_during_overwrite_raises(tmp_path, fmt):
    """fault-replaced-while-open: a reader never mixes the old and the new dataset."""
    path = tmp_path / ("d.zarr" if fmt == "zarr" else "d.h5")
    old = synthetic_content(num_frames=40, num_points=64, seed=0)
    write_dataset(path, old, format=fmt, samples_per_shard=16, chunk_samples=8)
    r = open_dataset(path)
    first = r.points(0)
    ds = CloudDataset(path, split="all")
    write_dataset(path, synthetic_content(num_frames=40, num_points=64, seed=1), format=fmt,
                  samples_per_shard=16, chunk_samples=8, overwrite=True)
    if fmt == "zarr":     # a new shard or array read from the replaced folder is refused
        with pytest.raises(CloudaugError, match="replaced"):
            r.points(r.num_samples - 1)
        with pytest.raises(CloudaugError, match="replaced"):
            r["samples/dx"]
    else:                 # the open HDF5 handle keeps reading the old file, consistently
        np.testing.assert_array_equal(r.points(0), first)
        np.testing.assert_array_equal(r["samples/dx"], old.arrays["samples/dx"])
    with pytest.raises(CloudaugError, match="replaced"):   # a worker re-opening it is refused
        import pickle
        pickle.loads(pickle.dumps(ds))[0]
    r.close()


KILL_GENERATE = """
import sys, time
import cloudaug.pipeline as pl
real = pl.synthesize_frame
n, when = [0], int(sys.argv[3])
def slow(*a, **k):
    n[0] += 1
    if n[0] == when:
        print("MIDWAY", flush=True)
        time.sleep(60)
    return real(*a, **k)
pl.synthesize_frame = slow
from cloudaug.cli import main
sys.argv = ["cloudaug", "generate", sys.argv[1], "--out", sys.argv[2], "--poses", sys.argv[1] + "/gt/poses.txt",
            "--depth", sys.argv[1] + "/gt/depth", *%r]
main()
""" % (ARGS,)


@pytest.mark.parametrize("when", [1, 10])
def test_kill_9_during_generate_then_resume_gives_the_same_dataset(drive, tmp_path, when):
    """fault-kill-9: killed at two points of synthesis; the re-run resumes (parts reused,
    stray temporaries removed) and gives the content hash of an uninterrupted run."""
    ref = tmp_path / "ref.zarr"
    assert cli("generate", drive, "--out", ref, "--poses", drive / "gt" / "poses.txt", "--depth",
               drive / "gt" / "depth", *ARGS).returncode == 0
    out = tmp_path / "d.zarr"
    proc = subprocess.Popen([sys.executable, "-c", KILL_GENERATE, str(drive), str(out), str(when)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "MIDWAY"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
    (tmp_path / "d.zarr.work" / "parts" / "x.npz.tmp-999999.npz").write_bytes(b"torn")   # a torn temporary
    p = cli("generate", drive, "--out", out, "--poses", drive / "gt" / "poses.txt", "--depth", drive / "gt" / "depth",
            *ARGS)
    assert p.returncode == 0, p.stderr
    assert not list((tmp_path / "d.zarr.work" / "parts").glob("*.tmp-*"))
    with open_dataset(ref) as a, open_dataset(out) as b:
        assert a.attrs["content_hash"] == b.attrs["content_hash"]


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_damaged_cached_part_is_rebuilt(drive, tmp_path, damage):
    """fault-damaged-part: a truncated, 0-byte or overwritten part file is rebuilt, not trusted."""
    out = tmp_path / "d.zarr"
    run = lambda *extra: cli("generate", drive, "--out", out, "--poses", drive / "gt" / "poses.txt",  # noqa: E731
                             "--depth", drive / "gt" / "depth", *ARGS, *extra)
    assert run().returncode == 0
    good = open_dataset(out).attrs["content_hash"]
    part = sorted((tmp_path / "d.zarr.work" / "parts").glob("*.npz"))[0]
    data = part.read_bytes()
    part.write_bytes({"truncated": data[: len(data) // 2], "empty": b"",
                      "garbage": data[:100] + bytes(len(data) - 100)}[damage])
    p = run("--overwrite")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert open_dataset(out).attrs["content_hash"] == good


def test_failed_run_leaves_no_empty_work_folder(drive, tmp_path):
    """fault-failed-run: a run that fails in its first stage leaves no empty DATASET.work."""
    bad = tmp_path / "bad_poses.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    p = cli("generate", drive, "--out", tmp_path / "d.zarr", "--poses", bad, "--depth", drive / "gt" / "depth", *ARGS)
    assert p.returncode == 2 and "1 poses for the 24 frames" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad_poses.txt"]


# ------------------------------------------------------------------ damaged datasets

def _dataset(tmp_path: Path, fmt: str, **kw) -> Path:
    path = tmp_path / ("d.zarr" if fmt == "zarr" else "d.h5")
    content = synthetic_content(num_frames=40, num_points=64, seed=0)
    return write_dataset(path, content, format=fmt, samples_per_shard=32, chunk_samples=8, **kw)


def _edit_zarr_json(path: Path, array: str, fn) -> None:
    p = path / array / "zarr.json"
    meta = json.loads(p.read_text())
    fn(meta)
    p.write_text(json.dumps(meta))


def _edit_root_attrs(path: Path, fn) -> None:
    if path.is_dir():
        p = path / "zarr.json"
        meta = json.loads(p.read_text())
        fn(meta["attributes"])
        p.write_text(json.dumps(meta))
    else:
        import h5py
        with h5py.File(path, "r+") as f:
            keys = json.loads(f.attrs["_json_keys"])
            attrs = {k: (json.loads(f.attrs[k]) if k in keys else f.attrs[k]) for k in keys}
            fn(attrs)
            for k in keys:
                f.attrs[k] = json.dumps(attrs[k], sort_keys=True, separators=(",", ":"))


def _flip_byte_in_chunk(path: Path, array: str, k: int = 1) -> None:
    if path.is_dir():
        f = path / array / "c" / "0" / "0" / "0"
        data = bytearray(f.read_bytes())
        data[len(data) // 3] ^= 0x40
        f.write_bytes(bytes(data))
    else:
        import h5py
        with h5py.File(path, "r") as h:
            ds = h[array]
            info = ds.id.get_chunk_info(k)
        with open(path, "r+b") as fh:
            fh.seek(info.byte_offset + info.size // 2)
            b = fh.read(1)
            fh.seek(info.byte_offset + info.size // 2)
            fh.write(bytes([b[0] ^ 0x40]))


def _damage_hdf5_header(path: Path, array: str) -> None:
    import h5py
    with h5py.File(path, "r") as h:
        addr = h5py.h5o.get_info(h[array].id).addr
    with open(path, "r+b") as fh:
        fh.seek(addr)
        fh.write(b"\xff" * 16)


# id -> (formats, damage(path), regex for validate, regex for the loader or None when it reads fine)
DAMAGE = {
    "points-shard-deleted": (["zarr"], lambda p: (p / "samples/points/c/0/0/0").unlink(),
                             r"samples/points\[0:8\]: missing", r"samples/points\[0:8\] cannot be read.*missing"),
    "small-chunk-deleted": (["zarr"], lambda p: (p / "samples/dx/c/0").unlink(),
                            r"samples/dx\[0:\d+\]: missing", r"samples/dx\[0:\d+\] is missing"),
    "points-byte-flipped": (["zarr", "hdf5"], lambda p: _flip_byte_in_chunk(p, "samples/points"),
                            r"samples/points\[\d+:\d+\]: (checksum mismatch|cannot be read)",
                            r"samples/points\[\d+:\d+\] (does not match its checksum|cannot be read)"),
    "dtype-edited": (["zarr"], lambda p: _edit_zarr_json(p, "samples/dx", lambda m: m.update(data_type="float64")),
                     r"samples/dx: dtype float64, expected float32", r"arrays do not match the schema: samples/dx: dtype"),
    "shape-edited": (["zarr"], lambda p: _edit_zarr_json(p, "samples/dx", lambda m: m.update(shape=[m["shape"][0] - 8])),
                     r"samples/dx: shape", r"arrays do not match the schema: samples/dx: shape"),
    "hdf5-header-damaged": (["hdf5"], lambda p: _damage_hdf5_header(p, "samples/dx"),
                            r"damaged", r"damaged"),
    "config-edited": (["zarr", "hdf5"],
                      lambda p: _edit_root_attrs(p, lambda a: a["config"]["clouds"].update(max_depth=30.0)),
                      r"config_hash does not match the stored config", None),
    "counts-edited": (["zarr", "hdf5"], lambda p: _edit_root_attrs(p, lambda a: a["counts"].update(samples=7)),
                      r"counts.samples = 7, the arrays hold 120", None),
    "quality-edited": (["zarr", "hdf5"], lambda p: _edit_root_attrs(p, lambda a: a["quality"].update(poses={"ate_m": 0.0})),
                       r"metadata_hash does not match", None),
}


@pytest.mark.parametrize("case,fmt", [(c, f) for c in sorted(DAMAGE) for f in DAMAGE[c][0]])
def test_damage_is_named_by_validate_and_raised_by_the_loader(tmp_path, case, fmt):
    _, damage, v_match, l_match = DAMAGE[case]
    path = _dataset(tmp_path, fmt)
    damage(path)
    problems = validate(path)
    assert any(re.search(v_match, q) for q in problems), problems
    p = cli("validate", path)
    assert p.returncode in (1, 2) and "Traceback" not in p.stderr and "INVALID" in p.stderr + p.stdout \
        or p.returncode == 2, p.stderr
    if l_match is None:
        return
    with pytest.raises(CloudaugError, match=l_match):
        with open_dataset(path) as r:
            r["samples/dx"], r["samples/n_valid"]
            r.points_batch(np.arange(r.num_samples))


def test_empty_clouds_are_reported_by_validate(tmp_path):
    """damage-empty-clouds: a dataset holding clouds with n_valid = 0."""
    content = synthetic_content(num_frames=10, num_points=16)
    content.arrays["samples/n_valid"][3] = 0
    path = write_dataset(tmp_path / "d.zarr", content)
    assert any("samples/n_valid[3]: empty cloud" in q for q in validate(path))


def test_merge_refuses_a_damaged_input(tmp_path):
    """damage-merge-input: merge validates its inputs first."""
    from cloudaug.merge import merge_datasets
    a = write_dataset(tmp_path / "a.zarr", synthetic_content(num_frames=10, num_points=16, seed=0))
    b = write_dataset(tmp_path / "b.zarr", synthetic_content(num_frames=10, num_points=16, seed=1))
    _edit_root_attrs(b, lambda at: at["counts"].update(samples=1))
    with pytest.raises(CloudaugError, match=r"b.zarr: fails validation, not merged: root attributes: metadata_hash"):
        merge_datasets([a, b], tmp_path / "m.zarr")
    with pytest.raises(CloudaugError, match=r"the output is the input dataset 1"):
        merge_datasets([a, b], a, overwrite=True)
    assert not (tmp_path / "m.zarr").exists()


@pytest.mark.parametrize("cmd", ["inspect", "validate", "show", "export-ply"])
def test_commands_on_a_damaged_hdf5_say_so_in_one_line(tmp_path, cmd):
    """damage-hdf5-header via every command that reads a dataset."""
    path = _dataset(tmp_path, "hdf5")
    _damage_hdf5_header(path, "samples/dx")
    extra = {"inspect": [], "validate": [], "show": ["--out", tmp_path / "f.png"],
             "export-ply": ["--sample", "0", "--out", tmp_path / "f.ply"]}[cmd]
    p = cli(cmd, path, *extra)
    assert p.returncode in (1, 2) and "Traceback" not in p.stderr, p.stderr
    assert "damaged" in p.stderr


# ------------------------------------------------------------------ the docs' table

def test_reliability_doc_lists_every_case():
    ids = set(BAD_INPUTS) | set(DAMAGE) | {
        "truncated-video", "fault-full-disk", "fault-full-work-disk", "fault-read-only", "fault-concurrent",
        "fault-replaced-while-open", "fault-kill-9", "fault-damaged-part", "fault-failed-run",
        "damage-empty-clouds", "damage-merge-input"}
    documented = set(re.findall(r"^\| `([a-z0-9.-]+)` \|", DOC.read_text(), flags=re.M))
    assert documented == ids, (sorted(ids - documented), sorted(documented - ids))
