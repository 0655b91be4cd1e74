"""Typed configuration: paper defaults, YAML loading, dotted CLI overrides, a stable hash.

One `Config` holds every knob of `generate`; sections are plain dataclasses so a stage
takes only its own section. `--set clouds.num_points=1024` and a YAML file address the
same fields, so a config file and the command line are one thing.

Every field is checked when the config is loaded, before any stage runs: enum-like
fields are `Literal[...]` types (a typo lists the allowed values), numbers must be
finite and inside the range declared beside the field (`ranged(default, ge=..., ...)`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

import numpy as np
import yaml

from cloudaug import CloudaugError


class ConfigError(CloudaugError, ValueError):
    """A config file or override that cannot be used; the message says which key and why."""


def ranged(default, *, ge=None, gt=None, le=None, lt=None, since: str | None = None):
    """A numeric field with its allowed range (checked by `Config.validate`).

    `since`: the cloudaug version that added the field (see `option`)."""
    return field(default=default, metadata={"ge": ge, "gt": gt, "le": le, "lt": lt, "since": since})


def registered(default: str, registry: str, since: str | None = None):
    """A name looked up in one of `cloudaug.registry.REGISTRIES` (checked by `Config.validate`):
    a newly registered implementation is accepted without touching the config."""
    return field(default=default, metadata={"registry": registry, "since": since})


def option(default, since: str):
    """A field added after datasets were first made (`since`: the version that added it).
    It enters the config hash only when set to a value other than its default, so adding an
    option leaves every existing dataset's config hash and content hash as they were; the
    default must therefore keep the behaviour from before the option existed."""
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda: type(default)(default), metadata={"since": since})
    return field(default=default, metadata={"since": since})


def _drop_unset_later_options(obj, d: dict) -> None:
    """Remove from `d` (obj's dict) the fields that have `since` and hold their default."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _drop_unset_later_options(value, d[f.name])
        elif f.metadata.get("since"):
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                continue
            if value == default:
                d.pop(f.name, None)


Mapper = Literal["incremental", "global"]
PoseScale = Literal["camera_height", "speed", "factor", "none"]
IntrinsicsMode = Literal["auto", "fixed", "refine"]
DepthProfile = Literal["default", "quality", "fast"]
DepthScale = Literal["median_sfm", "camera_height", "none"]
Format = Literal["zarr", "hdf5"]
Compression = Literal["auto", "zstd", "blosc", "blosc-zstd", "gzip", "lzf", "none"]
SplitBy = Literal["frames", "sequence", "blocks"]
MovingFrames = Literal["past", "past_and_future"]

MAX_OFFSET_M = 50.0         # |lateral offset| beyond this is no lane-keeping perturbation


@dataclass
class FramesConfig:
    width: int = ranged(640, ge=8, le=16384)             # stored frame size in pixels
    height: int = ranged(192, ge=8, le=16384)
    fov_deg: float | None = ranged(None, gt=0, lt=180)   # horizontal FOV to derive K when no intrinsics.json exists
    fps: float | None = ranged(None, gt=0)               # frame rate for a folder of frames without timestamps.txt
    max_frames: int | None = ranged(None, ge=2)
    stride: int = ranged(1, ge=1)                        # keep every k-th frame
    # static region (a car's hood, the dashboard) kept out of SfM, the depth loss and the
    # clouds: None = none, "auto" = detected (cloudaug/io/hood.py), else a PNG mask file
    # (non-zero = static, at any size of the frames' aspect ratio)
    mask: str | None = option(None, since="0.2")
    # calibration file of the camera (intrinsics.json with "distortion", OpenCV / ROS YAML or
    # XML, Kalibr camchain, COLMAP cameras.txt); None = found by name beside the frames or
    # video (docs/user_guide.md). A distorted lens is undistorted into a pinhole camera.
    calibration: str | None = option(None, since="0.2")
    # undistortion crop: 0 = every pixel from inside the frame (no black border), 1 = the
    # whole frame visible (black corners)
    undistort_balance: float = ranged(0.0, ge=0, le=1, since="0.2")


@dataclass
class CloudsConfig:
    max_depth: float = ranged(20.0, gt=0)    # m; the paper cuts clouds at 20 m
    num_points: int = ranged(4096, ge=1, le=1 << 20)  # points per sample after resampling
    edge_filter: bool = True              # keep only points on (dilated) Canny edges
    canny_low: int = ranged(50, ge=0)
    canny_high: int = ranged(150, ge=0)
    dilation: int = ranged(1, ge=0, le=64)   # edge dilation radius in pixels (kernel 2r+1)
    blur: int = ranged(3, ge=0, le=99)       # Gaussian blur kernel before Canny (odd; 0 = none)
    # drop points higher than this above the camera centre (m, along the camera's -y; negative =
    # below it): keeps the road, its markings and kerbs and cuts façades (docs/user_guide.md)
    ceiling_m: float | None = ranged(None, ge=-50, le=50, since="0.2")
    # no points from moving objects (other cars): pixels that the frames before contradict,
    # judged from depth and ego-motion alone (cloudaug/moving.py), in generation and at run time
    drop_moving: bool = option(False, since="0.2")
    # which frames judge a frame in generation: "past" (what the car has while it drives: the
    # Steerer's test) or "past_and_future" (a recorded drive has both; the base clouds of the
    # training data come out cleaner). The closed loop always uses the past alone.
    moving_frames: MovingFrames = option("past", since="0.2")


@dataclass
class TrajectoriesConfig:
    num: int = ranged(10, ge=0, le=1000)     # number of synthetic trajectories
    min_offset: float = ranged(-2.0, ge=-MAX_OFFSET_M, le=MAX_OFFSET_M)  # m
    max_offset: float = ranged(2.0, ge=-MAX_OFFSET_M, le=MAX_OFFSET_M)   # m
    offsets: list[float] | None = ranged(None, ge=-MAX_OFFSET_M, le=MAX_OFFSET_M)  # explicit offsets override num/min/max
    # heading perturbations (deg, > 0 = camera turned right): each non-zero yaw adds a copy of
    # every offset's sample (the reference's too) seen from a camera turned by it (docs/dataset_format.md)
    yaw_deg: list[float] | None = ranged(None, ge=-45, le=45, since="0.2")
    include_reference: bool = True        # also emit the s = 0 reference sample
    fill_in: str = registered("missing", "fill_in")   # see cloudaug/fill_in.py
    max_prior_frames: int = ranged(30, ge=0)  # how far back to reach at most
    prior_stride: int = ranged(1, ge=1)      # use every k-th preceding frame
    min_prior_distance: float = ranged(0.0, ge=0)  # m; skip priors closer than this along the path
    # reach back reach_factor * |s| / tan(hfov/2) + reach_margin_m of path (see augment.py)
    reach_factor: float = ranged(1.5, ge=0)
    reach_margin_m: float = ranged(1.0, ge=0)
    future_m: float = ranged(0.0, ge=0)      # m; also use following frames this far ahead (0 = paper: preceding only)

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
    lookahead_m: float = ranged(5.0, gt=0)   # path distance to the target on the reference trajectory
    alpha: float = ranged(0.5, gt=0)         # steering gain: delta = atan(alpha * dx)
    wheelbase_m: float | None = ranged(None, gt=0)  # if set, alpha = 2 W / (L^2 + 2 a L) (pure pursuit)
    max_steer_rad: float = ranged(0.6, gt=0, le=math.pi / 2)
    # a: the camera's distance ahead of the rear axle; with wheelbase_m it enters alpha
    # (labels.pure_pursuit_alpha). 0 keeps the alpha of datasets made before it existed
    camera_ahead_m: float = ranged(0.0, ge=0, since="0.2")

    def resolved_alpha(self) -> float:
        if self.wheelbase_m is not None:
            from cloudaug.labels import pure_pursuit_alpha
            return pure_pursuit_alpha(self.wheelbase_m, self.lookahead_m, self.camera_ahead_m)
        return float(self.alpha)


@dataclass
class PosesConfig:
    source: str = "colmap"      # colmap | path to a KITTI/TUM pose file
    mapper: Mapper = "incremental"
    scale: PoseScale = "camera_height"
    camera_height_m: float = ranged(1.5, gt=0)
    speed_mps: float | None = ranged(None, gt=0)
    scale_factor: float = ranged(1.0, gt=0)
    intrinsics: IntrinsicsMode = "auto"  # auto: refine only without intrinsics.json
    keyframe_min_flow_px: float = ranged(2.0, ge=0)  # new keyframe once the median image motion exceeds this (0 = all)
    keyframe_max_gap: int = ranged(10, ge=1)  # ... or after this many frames
    match_overlap: int = ranged(10, ge=1)    # sequential matching: pair each frame with the next N
    quadratic_overlap: bool = False  # also pair i + 2^k (off: alone it bent the trajectory at turns)
    max_features: int = ranged(4096, ge=64)  # SIFT features per frame
    min_registered_ratio: float = ranged(0.95, ge=0, le=1)  # fewer keyframes in the largest model -> error
    fallback: bool = True       # try the other mapper when the first fragments
    num_threads: int = ranged(-1, ge=-1)  # -1 = all cores
    # windowed SfM for long drives (docs/poses.md): more keyframes than window_frames are mapped in
    # overlapping windows of that many keyframes (0 = one model always), joined by Sim(3) on shared frames
    window_frames: int = ranged(0, ge=0, since="0.2")
    window_overlap: int = ranged(15, ge=3, since="0.2")  # keyframes shared by consecutive windows
    window_max_join_error_pct: float = ranged(1.0, gt=0, since="0.2")  # join RMS above this % of the window's path -> error
    # write a dataset even when the model checks flag every attempt (otherwise an error)
    accept_flagged: bool = option(False, since="0.2")
    # > 0: keyframes by parallax: no keyframe below this median flow (max_gap does not force
    # one during a stop), and frames of a stop take the stop's pose (docs/poses.md)
    keyframe_min_parallax_px: float = ranged(0.0, ge=0, since="0.2")
    # estimate focal length and distortion with pycolmap and undistort the frames into a
    # pinhole camera before poses, depth and clouds (cloudaug/poses/selfcal.py)
    self_calibrate: bool = option(False, since="0.2")


@dataclass
class DepthConfig:
    source: str = "selfsup"     # selfsup | path to a folder of depth maps
    profile: DepthProfile = "default"
    scale: DepthScale = "median_sfm"
    apply_scale: bool = False   # rescale by the scale check's factor (poses are metric already)
    camera_height_m: float = ranged(1.5, gt=0)  # for the camera_height scale check
    steps: int | None = ranged(None, ge=1)  # training steps (None = the profile's)
    time_budget_s: float | None = ranged(None, gt=0)  # stop training after this many seconds (None = no limit)
    seed: int = ranged(0, ge=0, lt=2 ** 32)
    # per-pair affine brightness compensation in the photometric loss (auto-exposure drift)
    exposure_compensation: bool = option(False, since="0.2")
    # multiplies the depth network's depth range (0.5-100 m), initial depth (10 m) and minimum
    # source baseline (0.3 m) of the profile, which are car-sized; set by vehicle_scale
    range_scale: float = ranged(1.0, gt=0, since="0.2")


@dataclass
class OutputConfig:
    format: Format = "zarr"
    samples_per_shard: int = ranged(256, ge=1)
    compression: Compression = "auto"   # fastest reads (bench_loader.py): zarr blosc lz4 + shuffle, hdf5 none
    val_fraction: float = ranged(0.1, ge=0, lt=1)
    test_fraction: float = ranged(0.1, ge=0, lt=1)
    # frames: contiguous frame ranges per sequence (train, val, test in time order) | sequence: whole
    # sequences | blocks: blocks of split_block_frames base frames, the held-out ones spread over each drive
    split_by: SplitBy = "frames"
    split_block_frames: int = ranged(20, ge=1, since="0.2")


@dataclass
class Config:
    seed: int = ranged(0, ge=0, lt=2 ** 32)
    # size of the vehicle and its scene relative to a car (0.1 for a 1:10 robot): scales every
    # car-sized default that is not set explicitly (VEHICLE_SCALED); the stored config holds the results
    vehicle_scale: float = ranged(1.0, gt=0, le=100, since="0.2")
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
        options (format, compression, shard size), which do not change a dataset's content,
        and less the options added later (`option(..., since=...)`) that hold their default."""
        d = self.to_dict()
        for k in STORAGE_ONLY:
            d["output"].pop(k)
        _drop_unset_later_options(self, d)
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()

    def validate(self) -> "Config":
        """Every field's type and range, then the rules that tie fields together."""
        _check_fields(self, "")
        for f in dataclasses.fields(self):
            if dataclasses.is_dataclass(getattr(self, f.name)):
                _check_fields(getattr(self, f.name), f"{f.name}.")
        t, o = self.trajectories, self.output
        if t.min_offset > t.max_offset:
            raise ConfigError(f"trajectories.min_offset ({t.min_offset}) is larger than trajectories.max_offset "
                              f"({t.max_offset})")
        if not t.offset_list() and not t.include_reference:
            raise ConfigError("trajectories: no offsets to synthesize (trajectories.offsets is empty or "
                              "trajectories.num is 0) and trajectories.include_reference is false")
        if self.clouds.canny_low > self.clouds.canny_high:
            raise ConfigError(f"clouds.canny_low ({self.clouds.canny_low}) is larger than clouds.canny_high "
                              f"({self.clouds.canny_high})")
        if o.val_fraction + o.test_fraction >= 1:
            raise ConfigError(f"output.val_fraction + output.test_fraction = {o.val_fraction + o.test_fraction:g} "
                              "leaves no training data (must be < 1)")
        if o.format == "zarr" and o.compression == "lzf":
            raise ConfigError("output.compression: 'lzf' exists only for HDF5 (Zarr: auto, zstd, blosc, "
                              "blosc-zstd, gzip, none)")
        for key, v in (("poses.source", self.poses.source), ("depth.source", self.depth.source)):
            if not v.strip():
                raise ConfigError(f"{key}: empty")
        return self


STORAGE_ONLY = ("format", "compression", "samples_per_shard")
def choices(section: type, name: str) -> tuple[str, ...]:
    """The allowed values of an enum-like field, e.g. choices(OutputConfig, "format"),
    so the command line's choice lists come from the config types (or registries)."""
    f = next(f for f in dataclasses.fields(section) if f.name == name)
    if "registry" in f.metadata:
        from cloudaug.registry import REGISTRIES
        return REGISTRIES[f.metadata["registry"]].names()
    return get_args(get_type_hints(section)[name])


def _check_number(key: str, x: Any, meta: Mapping) -> None:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return
    if not math.isfinite(x):
        raise ConfigError(f"{key}: {x!r} is not a finite number")
    for bound, ok, word in (("ge", lambda a, b: a >= b, ">="), ("gt", lambda a, b: a > b, ">"),
                            ("le", lambda a, b: a <= b, "<="), ("lt", lambda a, b: a < b, "<")):
        b = meta.get(bound)
        if b is not None and not ok(x, b):
            raise ConfigError(f"{key}: {x!r} is out of range (must be {word} {b:g})")


def _check_fields(section: Any, prefix: str) -> None:
    hints = get_type_hints(type(section))
    for f in dataclasses.fields(section):
        if dataclasses.is_dataclass(getattr(section, f.name)):
            continue
        key, value = f"{prefix}{f.name}", getattr(section, f.name)
        # re-coerce: catches values set in code (dataclasses.replace, attribute writes) too
        _coerce(value, hints[f.name], key)
        if "registry" in f.metadata:
            from cloudaug.registry import REGISTRIES
            names = REGISTRIES[f.metadata["registry"]].names()
            if value not in names:
                raise ConfigError(f"{key}: {value!r} is not one of {', '.join(names)}")
        for x in (value if isinstance(value, list) else [value]):
            _check_number(key, x, f.metadata)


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
    if origin is Literal:
        if not isinstance(value, str) or value not in args:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(args)}")
        return value
    if origin is list:
        if isinstance(value, str):
            try:
                value = yaml.safe_load(value)
            except yaml.YAMLError:
                raise ConfigError(f"{key}: cannot read {value!r} as a list") from None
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
            if not isinstance(value, (bool, int)):
                raise ValueError(value)
            return bool(value)
        if typ is int:
            if isinstance(value, bool) or isinstance(value, str):
                raise ValueError(value)
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if typ is float:
            if isinstance(value, bool):
                raise ValueError(value)
            return float(value)
        if typ is str:
            if isinstance(value, (dict, list)):
                raise ValueError(value)
            return str(value)
    except (TypeError, ValueError, OverflowError):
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


def flatten_config(d: dict, prefix: str = "") -> dict:
    """A nested config mapping as dotted keys ("clouds.max_depth": 20.0), the form `--set` takes."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten_config(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """'clouds.num_points=1024' -> ('clouds.num_points', 1024) with YAML value parsing."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.sub=value")
    k, v = text.split("=", 1)
    try:
        return k.strip(), yaml.safe_load(v)
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: the value is not valid YAML ({str(e).splitlines()[0]})") from None


def read_yaml_mapping(path: Path, what: str = "config file") -> dict:
    """A YAML file holding a mapping, with one-line errors naming the file."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except (IsADirectoryError, UnicodeDecodeError):
        raise ConfigError(f"{path}: {what} is not a YAML text file") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


# Car-sized defaults and how they follow `vehicle_scale` (power 1: lengths; -1: the steering
# gain alpha, 1/m, so that steering = atan(alpha * dx) is the same angle at every scale).
# Not scaled: pixel thresholds, counts, and what the user measured (speed_mps, explicit offsets).
VEHICLE_SCALED: dict[str, int] = {
    "trajectories.min_offset": 1, "trajectories.max_offset": 1, "trajectories.reach_margin_m": 1,
    "trajectories.min_prior_distance": 1, "clouds.max_depth": 1, "labels.lookahead_m": 1, "labels.alpha": -1,
    "labels.camera_ahead_m": 1,
    "poses.camera_height_m": 1, "depth.camera_height_m": 1, "depth.range_scale": 1,
}


def _apply_vehicle_scale(cfg: Config, explicit: set[str]) -> None:
    """Every VEHICLE_SCALED field not set explicitly becomes its default x vehicle_scale^power."""
    s = float(cfg.vehicle_scale)
    if s == 1.0:
        return
    if not math.isfinite(s) or s <= 0:
        return                                       # validate() names the bad value
    for key, power in VEHICLE_SCALED.items():
        if key in explicit:
            continue
        section, name = key.split(".")
        sec = getattr(cfg, section)
        setattr(sec, name, getattr(type(sec)(), name) * s ** power)


def load_config(path: str | Path | None = None, overrides: list[str] | dict | None = None,
                values: dict | None = None) -> Config:
    """Paper defaults, then the YAML file (if any), then `overrides` ('key.sub=value'
    strings or a dict), then `values` (dotted key -> value, None = unset), then the
    vehicle scale applied to the car-sized defaults not set explicitly; validated."""
    cfg = Config()
    explicit: set[str] = set()
    if path is not None:
        path = Path(path)
        data = read_yaml_mapping(path)
        try:
            _apply(cfg, data)
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None
        explicit |= set(flatten_config(data))
    items = overrides.items() if isinstance(overrides, dict) else [parse_override(o) for o in (overrides or [])]
    for k, v in items:
        _apply(cfg, _nested(k, v))
        explicit |= set(flatten_config(_nested(k, v)))
    for k, v in (values or {}).items():
        if v is not None:
            _apply(cfg, _nested(k, v))
            explicit |= set(flatten_config(_nested(k, v)))
    if "labels.wheelbase_m" in explicit:
        explicit.add("labels.alpha")                 # alpha comes from the wheelbase then
    _apply_vehicle_scale(cfg, explicit)
    return cfg.validate()


def config_from_dict(data: dict) -> Config:
    cfg = Config()
    _apply(cfg, data)
    return cfg
