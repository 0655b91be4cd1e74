"""Typed configuration: paper defaults, YAML loading, dotted CLI overrides, a stable hash.

One `Config` holds every knob of `generate`; sections are plain dataclasses so a stage
takes only its own section. `--set clouds.num_points=1024` and a YAML file address the
same fields, so a config file and the command line are one thing.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import numpy as np
import yaml


class ConfigError(ValueError):
    """A config file or override that cannot be used; the message says which key and why."""


@dataclass
class FramesConfig:
    width: int = 640            # stored frame size in pixels
    height: int = 192
    fov_deg: float | None = None  # horizontal FOV to derive K when no intrinsics.json exists
    fps: float | None = None    # frame rate for a folder of frames without timestamps.txt
    max_frames: int | None = None
    stride: int = 1             # keep every k-th frame


@dataclass
class CloudsConfig:
    max_depth: float = 20.0     # m; the paper cuts clouds at 20 m
    num_points: int = 4096      # points per sample after resampling
    edge_filter: bool = True    # keep only points on (dilated) Canny edges
    canny_low: int = 50
    canny_high: int = 150
    dilation: int = 1           # edge dilation radius in pixels (kernel 2r+1)
    blur: int = 3               # Gaussian blur kernel before Canny (odd; 0 = none)


@dataclass
class TrajectoriesConfig:
    num: int = 10               # number of synthetic trajectories
    min_offset: float = -2.0    # m
    max_offset: float = 2.0     # m
    offsets: list[float] | None = None  # explicit offsets override num/min/max
    include_reference: bool = True      # also emit the s = 0 reference sample
    fill_in: str = "missing"    # missing | all | none | visible
    max_prior_frames: int = 30  # how far back to reach at most
    prior_stride: int = 1       # use every k-th preceding frame
    min_prior_distance: float = 0.0  # m; skip priors closer than this along the path
    # reach back reach_factor * |s| / tan(hfov/2) + reach_margin_m of path (see augment.py)
    reach_factor: float = 1.5
    reach_margin_m: float = 1.0
    future_m: float = 0.0       # m; also use following frames this far ahead (0 = paper: preceding only)

    def offset_list(self) -> list[float]:
        if self.offsets is not None:
            return [float(s) for s in self.offsets]
        if self.num < 1:
            return []
        if self.num == 1:
            return [0.5 * (self.min_offset + self.max_offset)]
        return [float(s) for s in np.linspace(self.min_offset, self.max_offset, self.num)]


@dataclass
class LabelsConfig:
    lookahead_m: float = 5.0    # path distance to the target on the reference trajectory
    alpha: float = 0.5          # steering gain: delta = atan(alpha * dx)
    wheelbase_m: float | None = None  # if set, alpha = 2 L / lookahead^2 (pure pursuit)
    max_steer_rad: float = 0.6

    def resolved_alpha(self) -> float:
        if self.wheelbase_m is not None:
            from cloudaug.labels import pure_pursuit_alpha
            return pure_pursuit_alpha(self.wheelbase_m, self.lookahead_m)
        return float(self.alpha)


@dataclass
class PosesConfig:
    source: str = "colmap"      # colmap | path to a KITTI/TUM pose file
    mapper: str = "incremental"  # incremental | global
    scale: str = "camera_height"  # camera_height | speed | factor | none
    camera_height_m: float = 1.5
    speed_mps: float | None = None
    scale_factor: float = 1.0
    intrinsics: str = "auto"    # auto | fixed | refine (auto: refine only without intrinsics.json)
    keyframe_min_flow_px: float = 2.0  # new keyframe once the median image motion exceeds this (0 = all)
    keyframe_max_gap: int = 10  # ... or after this many frames
    match_overlap: int = 10     # sequential matching: pair each frame with the next N
    quadratic_overlap: bool = False  # also pair i + 2^k (off: alone it bent the trajectory at turns)
    max_features: int = 4096    # SIFT features per frame
    min_registered_ratio: float = 0.95  # fewer keyframes in the largest model -> error
    fallback: bool = True       # try the other mapper when the first fragments
    num_threads: int = -1       # -1 = all cores


@dataclass
class DepthConfig:
    source: str = "selfsup"     # selfsup | path to a folder of depth maps
    profile: str = "default"    # default | quality | fast
    scale: str = "median_sfm"   # median_sfm | camera_height | none
    apply_scale: bool = False   # rescale by the scale check's factor (poses are metric already)
    camera_height_m: float = 1.5  # for the camera_height scale check
    steps: int | None = None    # training steps (None = the profile's)
    time_budget_s: float | None = None  # stop training after this many seconds (None = no limit)
    seed: int = 0


@dataclass
class OutputConfig:
    format: str = "zarr"        # zarr | hdf5
    samples_per_shard: int = 256
    compression: str = "auto"   # fastest reads (bench_loader.py): zarr blosc lz4 + shuffle, hdf5 none
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    split_by: str = "frames"    # frames: contiguous frame ranges per sequence | sequence: whole sequences


@dataclass
class Config:
    seed: int = 0
    frames: FramesConfig = field(default_factory=FramesConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    clouds: CloudsConfig = field(default_factory=CloudsConfig)
    trajectories: TrajectoriesConfig = field(default_factory=TrajectoriesConfig)
    labels: LabelsConfig = field(default_factory=LabelsConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def hash(self) -> str:
        """sha256 of the canonical JSON of the resolved config, less the storage-only
        options (format, compression, shard size), which do not change a dataset's content."""
        d = self.to_dict()
        for k in STORAGE_ONLY:
            d["output"].pop(k)
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()

    def validate(self) -> "Config":
        t = self.trajectories
        if t.fill_in not in FILL_IN_MODES:
            raise ConfigError(f"trajectories.fill_in: unknown mode {t.fill_in!r} (choose from {', '.join(FILL_IN_MODES)})")
        if self.clouds.num_points < 1:
            raise ConfigError("clouds.num_points must be >= 1")
        if self.clouds.max_depth <= 0:
            raise ConfigError("clouds.max_depth must be > 0")
        if self.labels.lookahead_m <= 0:
            raise ConfigError("labels.lookahead_m must be > 0")
        if self.output.split_by not in ("frames", "sequence"):
            raise ConfigError(f"output.split_by: {self.output.split_by!r} (frames or sequence)")
        if self.output.format not in ("zarr", "hdf5"):
            raise ConfigError(f"output.format: unknown format {self.output.format!r} (zarr or hdf5)")
        if self.frames.width < 8 or self.frames.height < 8:
            raise ConfigError("frames.width and frames.height must be >= 8")
        return self


FILL_IN_MODES = ("missing", "all", "none", "visible")
STORAGE_ONLY = ("format", "compression", "samples_per_shard")


def _coerce(value: Any, typ: Any, key: str) -> Any:
    """Coerce a YAML/CLI value to a dataclass field type."""
    origin = get_origin(typ)
    args = get_args(typ)
    if value is None:
        if type(None) in args:
            return None
        raise ConfigError(f"{key}: null is not allowed")
    if origin is not None and type(None) in args:  # Optional[X]
        inner = [a for a in args if a is not type(None)][0]
        return _coerce(value, inner, key)
    if origin is list:
        if isinstance(value, str):
            value = yaml.safe_load(value)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return [_coerce(v, args[0], key) for v in value]
    try:
        if typ is bool:
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if typ is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if typ is float:
            return float(value)
        if typ is str:
            return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: cannot read {value!r} as {typ.__name__}") from None
    return value


def _apply(obj: Any, data: dict, prefix: str = "") -> None:
    hints = get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if k not in names:
            raise ConfigError(f"unknown config key {key!r} (known: {', '.join(sorted(names))})")
        cur = getattr(obj, k)
        if dataclasses.is_dataclass(cur):
            if not isinstance(v, dict):
                raise ConfigError(f"{key}: expected a mapping of its fields")
            _apply(cur, v, prefix=f"{key}.")
        else:
            setattr(obj, k, _coerce(v, hints[k], key))


def _nested(dotted: str, value: Any) -> dict:
    out: dict = {}
    cur = out
    parts = dotted.split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """'clouds.num_points=1024' -> ('clouds.num_points', 1024) with YAML value parsing."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.sub=value")
    k, v = text.split("=", 1)
    return k.strip(), yaml.safe_load(v)


def read_yaml_mapping(path: Path, what: str = "config file") -> dict:
    """A YAML file holding a mapping, with one-line errors naming the file."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | dict | None = None,
                values: dict | None = None) -> Config:
    """Paper defaults, then the YAML file (if any), then `overrides` ('key.sub=value'
    strings or a dict), then `values` (dotted key -> value, None = unset); validated."""
    cfg = Config()
    if path is not None:
        path = Path(path)
        data = read_yaml_mapping(path)
        try:
            _apply(cfg, data)
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None
    items = overrides.items() if isinstance(overrides, dict) else [parse_override(o) for o in (overrides or [])]
    for k, v in items:
        _apply(cfg, _nested(k, v))
    for k, v in (values or {}).items():
        if v is not None:
            _apply(cfg, _nested(k, v))
    return cfg.validate()


def config_from_dict(data: dict) -> Config:
    cfg = Config()
    _apply(cfg, data)
    return cfg
