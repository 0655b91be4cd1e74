"""Typed dataset metadata: the one place that knows the root attributes' key names.

    meta = DatasetMeta.from_attrs(reader.attrs, path)
    meta.lookahead_m, meta.alpha, meta.depth_scale_applied, meta.depth_model_path, ...

Schema versions are (major, minor): a reader of (M, m) reads any (M, m') — a newer minor
only adds optional arrays or attributes, which it ignores — and refuses another major
with a clear error. Datasets written before versions had a minor store the integer 1,
read as (1, 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cloudaug import CloudaugError, __version__

from cloudaug.shards.schema import FORMAT_NAME, SCHEMA_VERSION


def parse_schema_version(value) -> tuple[int, int] | None:
    """(major, minor) from a stored value: [1, 1], "1.1" or the old integer 1."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return (value, 0)
    if isinstance(value, str):
        parts = value.split(".")
        if len(parts) == 2 and all(p.isdigit() for p in parts):
            return (int(parts[0]), int(parts[1]))
        return None
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return (int(value[0]), int(value[1]))
    return None


def check_header(path: Path, attrs: dict) -> tuple[int, int]:
    """Raise unless the root attributes say: a cloudaug dataset of a schema major we read."""
    fmt = attrs.get("format")
    if fmt != FORMAT_NAME:
        raise CloudaugError(f"{path}: not a cloudaug dataset (root attribute format={fmt!r})")
    raw = attrs.get("schema_version")
    v = parse_schema_version(raw)
    if v is None or v[0] != SCHEMA_VERSION[0]:
        raise CloudaugError(f"{path}: schema_version {raw!r} is not supported (cloudaug {__version__} reads "
                            f"schema {SCHEMA_VERSION[0]}.x; write it again with a matching cloudaug)")
    return v


def _dict(attrs: dict, key: str) -> dict:
    v = attrs.get(key)
    return v if isinstance(v, dict) else {}


@dataclass(frozen=True)
class DatasetMeta:
    path: str
    schema_version: tuple[int, int]
    config: dict                      # the resolved generate config, as stored
    config_hash: str | None
    input_fingerprint: str | None
    content_hash: str | None
    metadata_hash: str | None
    label: dict
    quality: dict
    counts: dict
    splits: dict
    stats: dict
    storage: dict
    arrays: dict
    sequence_names: list[str]
    inputs: list[dict]
    skipped: list[dict]
    created: str | None = None
    versions: dict = field(default_factory=dict)

    @classmethod
    def from_attrs(cls, attrs: dict, path: str | Path = "") -> "DatasetMeta":
        version = check_header(Path(path), attrs)
        return cls(path=str(path), schema_version=version, config=_dict(attrs, "config"),
                   config_hash=attrs.get("config_hash"), input_fingerprint=attrs.get("input_fingerprint"),
                   content_hash=attrs.get("content_hash"), metadata_hash=attrs.get("metadata_hash"),
                   label=_dict(attrs, "label"), quality=_dict(attrs, "quality"), counts=_dict(attrs, "counts"),
                   splits=_dict(attrs, "splits"), stats=_dict(attrs, "stats"), storage=_dict(attrs, "storage"),
                   arrays=_dict(attrs, "arrays"), sequence_names=list(attrs.get("sequence_names") or []),
                   inputs=list(attrs.get("inputs") or []), skipped=list(attrs.get("skipped") or []),
                   created=attrs.get("created"), versions=_dict(attrs, "versions"))

    def section(self, name: str) -> dict:
        """One section of the stored generate config ("clouds", "labels", ...)."""
        v = self.config.get(name)
        return v if isinstance(v, dict) else {}

    @property
    def lookahead_m(self) -> float | None:
        return self.label.get("lookahead_m", self.section("labels").get("lookahead_m"))

    @property
    def alpha(self) -> float | None:
        return self.label.get("alpha")

    @property
    def max_depth(self) -> float | None:
        return self.section("clouds").get("max_depth")

    @property
    def depth_quality(self) -> dict:
        """The depth stage's report; of several drives, each with a network of its own, the
        first drive's (the network closed-loop inference reuses, and its scale)."""
        q = self.quality.get("depth")
        if q is None:
            first = next(iter((self.quality.get("per_sequence") or {}).values()), None)
            q = first.get("depth") if isinstance(first, dict) else None
        return q if isinstance(q, dict) else {}

    @property
    def depth_scale_applied(self) -> float:
        """The factor generation multiplied predicted depth by (1 when it applied none)."""
        q = self.depth_quality
        return float(q.get("scale_factor", 1.0) or 1.0) if q.get("scale_applied") else 1.0

    @property
    def depth_model_path(self) -> Path | None:
        """The depth network that made the clouds (closed-loop inference reuses it)."""
        mp = self.depth_quality.get("model_path")
        return Path(mp) if mp else None

    def frame_ranges(self, split: str) -> list:
        return (self.splits.get("frame_ranges") or {}).get(split, [])
