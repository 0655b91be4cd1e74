"""Streaming, atomic writer of cloudaug datasets, driven by the one schema in `schema.py`.

    with DatasetWriter("drive.zarr", format="zarr", num_points=4096) as w:
        w.append(points, n_valid=..., dx=..., steer=..., offset=..., frame=..., sequence=...)
        ...                                           # as many batches as there are
        w.finish({"frames/T_wc": ..., ...}, attrs)     # frames, sequences, optional splits

Points go to storage a shard at a time, checksums and the content hash are kept as rows
arrive, and the per-sample scalars (28 bytes a sample) are the only thing kept until
`finish`, so memory does not grow with the clouds. Everything is written into a hidden
temporary sibling of the target (`.NAME.partial-PID-XXXX`) under a lock on the target
and renamed into place only when complete: a crash or a kill never leaves a half dataset
at the target path, and leftover partials of dead writers are removed by the next write.
The storage format is a small object from `cloudaug.shards.formats` (Zarr, HDF5).
`write_dataset(path, DatasetContent(...))` writes arrays already in memory the same way.
"""
from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import importlib.metadata
import json
import os
import platform
import shutil
import uuid
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import google_crc32c
import numpy as np

from cloudaug import CloudaugError, __version__
from cloudaug.shards.card import render_card
from cloudaug.shards.formats import Store, StoreSpec, get_format
from cloudaug.shards.schema import (CONVENTIONS, DEFAULT_LABEL, FORMAT_NAME, OPTIONAL_ARRAYS, SAMPLE_ARRAYS,
                                    SCHEMA_VERSION, SPEC_BY_NAME, SPLIT_NAMES, check_shapes, present)
from cloudaug.shards.splits import make_block_splits, make_splits, split_frame_ranges, split_stats

TARGET_CHUNK_BYTES = 1 << 20      # samples/points chunks hold about this many bytes
VERSIONED_PACKAGES = ("numpy", "zarr", "numcodecs", "h5py", "torch", "open3d", "pycolmap",
                      "opencv-python-headless", "scipy")
if TYPE_CHECKING:
    from cloudaug.shards.target import TargetLock

SCALAR_SAMPLE_ARRAYS = tuple(n for n in SAMPLE_ARRAYS if n != "samples/points" and n not in OPTIONAL_ARRAYS)
OPTIONAL_SAMPLE_ARRAYS = tuple(n for n in SAMPLE_ARRAYS if n in OPTIONAL_ARRAYS)


@dataclass
class DatasetContent:
    """Everything a dataset holds, independent of the storage format.

    arrays: keyed by schema name ("samples/points", ..., "splits/train"); plus the
        optional "sequences/name" (Q,) strings. Missing splits are computed from the
        config's output fractions by contiguous frame ranges.
    attrs: JSON-serialisable metadata: "config" (dict), "config_hash",
        "input_fingerprint", "quality" (dict per stage), "label" (definition dict) and
        any further keys, which are stored as given.
    """
    arrays: dict[str, np.ndarray]
    attrs: dict = field(default_factory=dict)

    @property
    def num_samples(self) -> int:
        return int(self.arrays["samples/points"].shape[0])


# ----------------------------------------------------------------------------- helpers

def _json_safe(obj):
    """Make numpy scalars/arrays and paths JSON-serialisable; fail on anything else."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    raise TypeError(f"attribute value {obj!r} of type {type(obj).__name__} is not JSON-serialisable")


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def library_versions() -> dict:
    out = {"cloudaug": __version__, "python": platform.python_version()}
    for pkg in VERSIONED_PACKAGES:
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def auto_chunk_rows(num_points: int, samples_per_shard: int) -> int:
    """Samples per samples/points chunk: a power of two near 1 MiB, in [8, 64]."""
    per = max(1, num_points * 3 * 4)
    rows = 1 << max(0, int(round(np.log2(max(1.0, TARGET_CHUNK_BYTES / per)))))
    return int(max(1, min(max(8, min(64, rows)), samples_per_shard)))


def array_checksum(data: np.ndarray, chunk_rows: int) -> dict:
    """sha256 of the whole array's little-endian C-order bytes, plus a crc32 and a crc32c
    per block of `chunk_rows` rows along axis 0 (so validate can say where a mismatch is)."""
    data = np.ascontiguousarray(data)
    data = data.astype(data.dtype.newbyteorder("<"), copy=False)
    ck = RunningChecksum(chunk_rows)
    ck.update(data.reshape(1) if data.ndim == 0 else data)
    return ck.result()


def content_hash(checksums: dict, hashed_attrs: dict) -> str:
    """sha256 over every array's name, dtype, shape and sha256 and the hashed attrs
    (config hash, input fingerprint, label, sequence names). `created` and the library
    versions are left out, so the same content gives the same hash."""
    blob = canonical_json({"arrays": checksums, "attrs": hashed_attrs})
    return hashlib.sha256(blob.encode()).hexdigest()


# Root attributes outside the metadata hash: the hash itself, and HDF5's copy of the card
# (rendered from the hashed metadata).
UNHASHED_ATTRS = ("metadata_hash", "card")


def metadata_hash(attrs: dict) -> str:
    """sha256 over every root attribute (config, counts, quality, splits, stats, ...), so
    `validate` notices an edited quality report or count that the content hash (arrays and
    their definition) does not cover."""
    return hashlib.sha256(canonical_json({k: v for k, v in attrs.items()
                                          if k not in UNHASHED_ATTRS}).encode()).hexdigest()


def resolve_compression(fmt: str, compression: str | None) -> str:
    """The effective compression of format `fmt` for a requested one (None = auto)."""
    return get_format(fmt).resolve_compression((compression or "auto").lower())


def _cast(name: str, value) -> np.ndarray:
    """One array as the schema says: its dtype, little-endian, C-contiguous."""
    spec = SPEC_BY_NAME.get(name)
    if spec is None:
        raise CloudaugError(f"dataset content has an array {name!r} that the schema "
                            f"(version {'.'.join(map(str, SCHEMA_VERSION))}) does not define")
    a = np.asarray(value)
    if spec.np_dtype.kind in "iu" and a.dtype.kind == "f":
        if a.size and not np.array_equal(a, np.round(a)):
            raise CloudaugError(f"{name}: non-integer values for an {spec.dtype} array")
    return np.ascontiguousarray(a.astype(spec.np_dtype.newbyteorder("<"), copy=False))


def _sequence_names(names, q: int) -> list[str]:
    if names is None:
        return [f"seq{i:03d}" for i in range(q)]
    out = [str(x) for x in np.asarray(names).reshape(-1).tolist()]
    if len(out) != q:
        raise CloudaugError(f"sequences/name has {len(out)} entries, sequences/K has {q}")
    return out


class RunningChecksum:
    """What `array_checksum` gives, over rows that arrive in batches: sha256 of all bytes
    and a crc32 and a crc32c per block of `chunk_rows` rows."""

    def __init__(self, chunk_rows: int):
        self.rows, self.sha, self._crc, self._n = int(chunk_rows), hashlib.sha256(), 0, 0
        self.crcs: list[int] = []
        self.crc32cs: list[int] = []
        self._crc32c = 0

    def update(self, a: np.ndarray) -> None:
        i = 0
        while i < len(a):
            take = min(self.rows - self._n, len(a) - i)
            mv = a[i:i + take].data.cast("B")
            self.sha.update(mv)
            self._crc = zlib.crc32(mv, self._crc)
            self._crc32c = google_crc32c.extend(self._crc32c, mv)
            self._n += take
            i += take
            if self._n == self.rows:
                self.crcs.append(self._crc & 0xFFFFFFFF)
                self.crc32cs.append(int(self._crc32c))
                self._crc, self._crc32c, self._n = 0, 0, 0

    def result(self) -> dict:
        open_block = bool(self._n or not self.crcs)
        crcs = self.crcs + ([self._crc & 0xFFFFFFFF] if open_block else [])
        crc32cs = self.crc32cs + ([int(self._crc32c)] if open_block else [])
        # crc32 for `validate` and other tools; crc32c (hardware, ~1.5x faster here) for the loader
        return {"sha256": self.sha.hexdigest(), "chunk_rows": self.rows, "crc32": crcs, "crc32c": crc32cs}


SPLIT_METHODS = {      # metadata splits.method, by output.split_by
    "frames": "contiguous base-frame ranges per sequence, in time order: train, val, test",
    "sequence": "whole sequences",
    "blocks": "blocks of output.split_block_frames base frames; the held-out blocks spread over each sequence",
}


def build_metadata(shapes: dict[str, tuple], checksums: dict[str, dict], splits: dict[str, np.ndarray],
                   frame: np.ndarray, sequence: np.ndarray, stats: dict, seq_names: list[str], attrs: dict, *,
                   fmt: str, compression: str, requested_compression: str | None,
                   chunk_rows: int, samples_per_shard: int) -> tuple[dict, dict]:
    """Root attributes and per-array attributes (unit, description, checksum)."""
    attrs = _json_safe(dict(attrs))
    specs = present(shapes)          # an optional array enters the hash only when written
    array_attrs = {spec.name: {"unit": spec.unit, "description": spec.description, "checksum": checksums[spec.name]}
                   for spec in specs}
    hashed_arrays = {spec.name: {"dtype": spec.dtype, "shape": list(shapes[spec.name]),
                                 "sha256": checksums[spec.name]["sha256"]} for spec in specs}
    label = attrs.pop("label", None) or dict(DEFAULT_LABEL)
    hashed = {"config_hash": attrs.get("config_hash"), "input_fingerprint": attrs.get("input_fingerprint"),
              "label": label, "sequence_names": seq_names}
    out_cfg = (attrs.get("config") or {}).get("output") or {}
    meta = {
        "format": FORMAT_NAME,
        "schema_version": list(SCHEMA_VERSION),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "versions": library_versions(),
        "config": attrs.pop("config", None),
        "config_hash": attrs.pop("config_hash", None),
        "input_fingerprint": attrs.pop("input_fingerprint", None),
        "conventions": CONVENTIONS,
        "label": label,
        "quality": attrs.pop("quality", None) or {},
        "counts": {"samples": int(shapes["samples/points"][0]),
                   "points_per_sample": int(shapes["samples/points"][1]),
                   "frames": int(shapes["frames/T_wc"][0]),
                   "sequences": int(shapes["sequences/K"][0])},
        "splits": {
            "method": SPLIT_METHODS.get(out_cfg.get("split_by", "frames"), str(out_cfg.get("split_by"))),
            "split_by": out_cfg.get("split_by", "frames"),
            "val_fraction": out_cfg.get("val_fraction"),
            "test_fraction": out_cfg.get("test_fraction"),
            "counts": {s: int(len(v)) for s, v in splits.items()},
            "frame_ranges": split_frame_ranges(frame, sequence, splits),
        },
        "stats": _json_safe(stats),
        "storage": {"format": fmt, "compression": compression,
                    "requested_compression": requested_compression,
                    "points_chunk_samples": int(chunk_rows),
                    "samples_per_shard": int(samples_per_shard) if get_format(fmt).shards else None,
                    "small_chunk_rows": get_format(fmt).small_chunk_rows},
        "arrays": {spec.name: {"dtype": spec.dtype, "shape": list(shapes[spec.name]),
                               "dims": [str(d) for d in spec.shape], "unit": spec.unit,
                               "description": spec.description} for spec in specs},
        "sequence_names": seq_names,
        "content_hash": content_hash(hashed_arrays, hashed),
    }
    for k, v in attrs.items():      # any extra metadata the caller gave
        meta.setdefault(k, v)
    meta["metadata_hash"] = metadata_hash(meta)
    return meta, array_attrs


# ----------------------------------------------------------------------------- atomic write

def _partial_prefix(target: Path) -> str:
    return f".{target.name}.partial-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_partials(target: Path) -> list[Path]:
    """Remove temporary siblings of `target` left by writers that died (SIGKILL, power)."""
    removed = []
    for p in target.parent.glob(_partial_prefix(target) + "*"):
        try:
            pid = int(p.name[len(_partial_prefix(target)):].split("-", 1)[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            _remove(p)
            removed.append(p)
    return removed


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists() or p.is_symlink():
        p.unlink(missing_ok=True)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_failure(target: Path, e: OSError) -> CloudaugError:
    """One line for a failed write; a full disk is named as such even when HDF5 only died."""
    try:
        full = e.errno == errno.ENOSPC or shutil.disk_usage(target.parent).free < (1 << 20)
    except OSError:
        full = False
    why = "no space left on the device" if full else (e.strerror or str(e))
    return CloudaugError(f"{target}: cannot write the dataset: {why}; nothing was written")


def _move_into_place(tmp: Path, target: Path, overwrite: bool) -> None:
    """Rename the finished `tmp` to `target`. Refuses when something appeared at the
    target meanwhile and overwrite was not given, and never replaces a non-dataset."""
    from cloudaug.shards.target import is_cloudaug_dataset
    if target.exists() or target.is_symlink():
        if not overwrite:
            raise CloudaugError(f"{target}: appeared while the dataset was being written; left it as it is "
                                "(pass --overwrite to replace it)")
        if not is_cloudaug_dataset(target):
            raise CloudaugError(f"{target}: is no longer a cloudaug dataset; --overwrite replaces only datasets")
        old = target.parent / f"{_partial_prefix(target)}{os.getpid()}-old-{uuid.uuid4().hex[:8]}"
        os.replace(target, old)
        os.replace(tmp, target)
        _fsync_dir(target.parent)
        _remove(old)
        return
    try:
        if tmp.is_dir():
            os.rename(tmp, target)       # fails on a non-empty folder that appeared meanwhile
        else:
            try:
                os.link(tmp, target)     # fails if a file appeared meanwhile (rename would replace it)
                os.unlink(tmp)
            except OSError as e:         # filesystems without hard links (FAT, some network mounts)
                if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
                    raise
                if target.exists():
                    raise FileExistsError(errno.EEXIST, "exists", str(target)) from None
                os.replace(tmp, target)
    except OSError as e:
        if e.errno in (errno.EEXIST, errno.ENOTEMPTY, errno.EISDIR, errno.ENOTDIR):
            raise CloudaugError(f"{target}: appeared while the dataset was being written; left it as it is") from None
        raise
    _fsync_dir(target.parent)


def _write_array(store: Store, name: str, data: np.ndarray, attrs: dict) -> None:
    """One array into the store (a seam the tests use to simulate a crash mid-way)."""
    store.write_array(name, data, attrs)


class DatasetWriter:
    """Create, append batches of samples, finish: a dataset written as it is made.

    `format`: a registered format name (zarr, hdf5). `compression`: auto (the fastest to
    read: Zarr blosc, HDF5 none) or Zarr zstd | blosc (lz4 + byte shuffle) | blosc-zstd |
    gzip | none; HDF5 gzip | lzf (each with the shuffle filter) | none (zstd/blosc-zstd map
    to gzip and blosc to lzf for HDF5). `chunk_samples`: samples per samples/points chunk
    (default: about 1 MiB per chunk). Refuses an existing `path` unless `overwrite`, and
    even then replaces only a cloudaug dataset. Leaving the `with` block without
    `finish()` (an error, a kill) leaves nothing at `path`.
    """

    def __init__(self, path, format: str = "zarr", *, num_points: int, samples_per_shard: int = 256,
                 compression: str | None = None, overwrite: bool = False, chunk_samples: int | None = None):
        from cloudaug.shards.target import check_target
        self.fmt = get_format(format)
        self.target = Path(path)
        self.requested_compression = compression
        self.compression = resolve_compression(self.fmt.name, compression)
        self.overwrite = overwrite
        self.num_points = int(num_points)
        check_target(self.target, overwrite)
        sps = max(1, int(samples_per_shard))
        rows = int(chunk_samples) if chunk_samples else auto_chunk_rows(self.num_points, sps)
        self.chunk_rows = max(1, min(rows, sps))
        self.samples_per_shard = -(-sps // self.chunk_rows) * self.chunk_rows     # shards hold whole chunks
        self._store: Store | None = None
        self._tmp: Path | None = None
        self._lock: TargetLock | None = None
        self._done = False

    # -- lifecycle -----------------------------------------------------------------
    def __enter__(self) -> "DatasetWriter":
        from cloudaug.shards.target import TargetLock, check_target
        self._lock = lock = TargetLock(self.target)
        lock.__enter__()
        try:
            check_target(self.target, self.overwrite)           # again, now that no other writer can run
            clean_stale_partials(self.target)
            self._tmp = tmp = self.target.parent / f"{_partial_prefix(self.target)}{os.getpid()}-{uuid.uuid4().hex[:8]}"
            spec = StoreSpec(self.num_points, self.chunk_rows, self.samples_per_shard, self.compression)
            self._store = self.fmt.create(tmp, spec)
        except OSError as e:
            self._cleanup()
            raise _write_failure(self.target, e) from None
        except BaseException:
            self._cleanup()
            raise
        self._buffer: list[np.ndarray] = []
        self._buffered = 0
        self._scalars: dict[str, list[np.ndarray]] = {n: [] for n in SCALAR_SAMPLE_ARRAYS}
        self._points_ck = RunningChecksum(self.chunk_rows)
        self.num_samples = 0
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._cleanup()
        if isinstance(exc, OSError):          # a full disk, a read-only folder: one clear line
            raise _write_failure(self.target, exc) from None

    def _cleanup(self) -> None:
        if self._store is not None and not self._done:
            try:
                self._store.abort()
            except Exception:  # noqa: BLE001 - the store is being thrown away
                pass
        if self._tmp is not None:
            _remove(self._tmp)
        if self._lock is not None:
            self._lock.__exit__(None, None, None)
            self._lock = None

    def _open_store(self) -> tuple[Store, Path]:
        """The store being written and its temporary path (set up by __enter__)."""
        if self._store is None or self._tmp is None:
            raise RuntimeError("DatasetWriter: append and finish only inside `with DatasetWriter(...)`")
        return self._store, self._tmp

    # -- samples -------------------------------------------------------------------
    def append(self, points: np.ndarray, **scalars) -> None:
        """A batch of samples: points (B, N, 3) and every per-sample array of the schema
        (n_valid, dx, steer, offset, frame, sequence) as keywords, each (B,); the optional
        ones (yaw) in every batch or in none."""
        pts = _cast("samples/points", points)
        if pts.ndim != 3 or pts.shape[1:] != (self.num_points, 3):
            raise CloudaugError(f"samples/points: batch of shape {pts.shape}, expected (B, {self.num_points}, 3)")
        names = {n.split("/", 1)[1] for n in SCALAR_SAMPLE_ARRAYS}
        optional = {n.split("/", 1)[1] for n in OPTIONAL_SAMPLE_ARRAYS}
        given_optional = set(scalars) & optional
        if set(scalars) - given_optional != names:
            raise CloudaugError(f"append needs {', '.join(sorted(names))} (optional: {', '.join(sorted(optional))}); "
                                f"got {', '.join(sorted(scalars))}")
        had_optional = {n.split("/", 1)[1] for n in self._scalars} - names
        if self.num_samples == 0:
            for k in given_optional:
                self._scalars[f"samples/{k}"] = []
        elif had_optional != given_optional:
            raise CloudaugError(f"append: optional arrays must come with every batch or none "
                                f"(first batches had {sorted(had_optional)}, this one {sorted(given_optional)})")
        for k, v in scalars.items():
            a = _cast(f"samples/{k}", v).reshape(-1)
            if len(a) != len(pts):
                raise CloudaugError(f"samples/{k}: {len(a)} values for {len(pts)} clouds")
            self._scalars[f"samples/{k}"].append(a)
        self._points_ck.update(pts)
        self._buffer.append(pts)
        self._buffered += len(pts)
        self.num_samples += len(pts)
        while self._buffered >= self.samples_per_shard:
            self._flush(self.samples_per_shard)

    def _flush(self, n: int) -> None:
        block = np.concatenate(self._buffer) if len(self._buffer) > 1 else self._buffer[0]
        self._open_store()[0].append_points(block[:n])
        rest = block[n:]
        self._buffer = [rest] if len(rest) else []
        self._buffered = len(rest)

    # -- the end -------------------------------------------------------------------
    def finish(self, arrays: dict[str, np.ndarray], attrs: dict | None = None) -> Path:
        """Write frames/*, sequences/* (and "sequences/name"), optional splits/* (else
        contiguous frame ranges by the config's fractions), the metadata and the card;
        move the dataset into place. Returns its path."""
        store, tmp = self._open_store()
        attrs = dict(attrs or {})
        if self._buffered:
            self._flush(self._buffered)
        small = {n: (np.concatenate(v) if v else np.zeros(0, SPEC_BY_NAME[n].np_dtype))
                 for n, v in self._scalars.items()}
        arrays = dict(arrays)
        seq_names_in = arrays.pop("sequences/name", None)
        for name, value in arrays.items():
            if name in SAMPLE_ARRAYS:
                raise CloudaugError(f"{name}: per-sample arrays go through append(), not finish()")
            small[name] = _cast(name, value)
        if not all(f"splits/{s}" in small for s in SPLIT_NAMES):
            out_cfg = (attrs.get("config") or {}).get("output") or {}
            if out_cfg.get("split_by") == "blocks":
                made = make_block_splits(small["samples/frame"], small["samples/sequence"],
                                         out_cfg.get("val_fraction", 0.1), out_cfg.get("test_fraction", 0.1),
                                         out_cfg.get("split_block_frames", 20))
            else:
                made = make_splits(small["samples/frame"], small["samples/sequence"],
                                   out_cfg.get("val_fraction", 0.1), out_cfg.get("test_fraction", 0.1))
            for s in SPLIT_NAMES:
                small.setdefault(f"splits/{s}", made[s])
        shapes = {k: v.shape for k, v in small.items()}
        shapes["samples/points"] = (self.num_samples, self.num_points, 3)
        problems = check_shapes(shapes)
        if problems:
            raise CloudaugError("dataset content does not match the schema: " + "; ".join(problems))
        seq_names = _sequence_names(seq_names_in, shapes["sequences/K"][0])
        splits = {s: small[f"splits/{s}"] for s in SPLIT_NAMES}
        # (an OSError here becomes one clear line in __exit__, like one from append)
        xyz = store.xyz_stats(splits)
        stats = split_stats(small, splits)
        for s in SPLIT_NAMES:
            stats[s]["xyz"] = xyz[s]
        checksums = {n: array_checksum(small[n], self.fmt.small_chunk_rows) for n in small}
        checksums["samples/points"] = self._points_ck.result()
        meta, array_attrs = build_metadata(
            shapes, checksums, splits, small["samples/frame"], small["samples/sequence"], stats, seq_names,
            attrs, fmt=self.fmt.name, compression=self.compression,
            requested_compression=self.requested_compression, chunk_rows=self.chunk_rows,
            samples_per_shard=self.samples_per_shard)
        for spec in present(small):
            if spec.name == "samples/points":
                store.set_array_attrs(spec.name, array_attrs[spec.name])
            else:
                _write_array(store, spec.name, small[spec.name], array_attrs[spec.name])
        store.finish(meta, render_card(meta))
        self._done = True
        _move_into_place(tmp, self.target, self.overwrite)
        return self.target


def write_dataset(path, content: DatasetContent, format: str = "zarr", samples_per_shard: int = 256,
                  compression: str | None = None, overwrite: bool = False,
                  chunk_samples: int | None = None) -> Path:
    """Write `content` (arrays in memory) as a cloudaug dataset at `path` (a Zarr v3 folder
    or an HDF5 file) through `DatasetWriter`: atomic, locked, and the same bytes a
    streamed write of the same samples gives. Returns the path."""
    arrays = dict(content.arrays)
    if "samples/points" not in arrays:
        raise CloudaugError("dataset content has no samples/points")
    points = _cast("samples/points", arrays.pop("samples/points"))
    scalars = {n: _cast(n, arrays.pop(n)) for n in SCALAR_SAMPLE_ARRAYS + OPTIONAL_SAMPLE_ARRAYS if n in arrays}
    missing = [n for n in SCALAR_SAMPLE_ARRAYS if n not in scalars]
    if missing:
        raise CloudaugError("dataset content does not match the schema: " + "; ".join(f"{n}: missing" for n in missing))
    bad = [f"{n}: shape {a.shape}, expected ({len(points)},)" for n, a in scalars.items() if a.shape != (len(points),)]
    if points.ndim != 3 or bad:
        raise CloudaugError("dataset content does not match the schema: " + "; ".join(
            bad or [f"samples/points: shape {points.shape}, expected (S, N, 3)"]))
    for name in arrays:
        if name != "sequences/name" and name not in SPEC_BY_NAME:
            raise CloudaugError(f"dataset content has an array {name!r} that the schema "
                                f"(version {'.'.join(map(str, SCHEMA_VERSION))}) does not define")
    with DatasetWriter(path, format, num_points=points.shape[1], samples_per_shard=samples_per_shard,
                       compression=compression, overwrite=overwrite, chunk_samples=chunk_samples) as w:
        step = w.samples_per_shard
        for r in range(0, len(points), step):
            w.append(points[r:r + step], **{n.split("/", 1)[1]: a[r:r + step] for n, a in scalars.items()})
        return w.finish(arrays, content.attrs)
