"""The one description of a cloudaug dataset: which arrays exist, their dtypes and shapes,
units, and the conventions every writer records and every reader and validator checks.

Both writers (Zarr v3, HDF5) are driven from `SCHEMA`, so the two formats cannot drift.
Shape templates use the dimension letters S (samples), N (points per sample), F (frames),
Q (sequences) and one letter per split (its own length).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT_NAME = "cloudaug"
SCHEMA_VERSION = (1, 2)      # (major, minor); see meta.py. 1.1 added the metadata_hash, 1.2 the optional samples/yaw
SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class ArraySpec:
    name: str            # path inside the dataset, e.g. "samples/points"
    dtype: str           # numpy dtype string (little-endian on disk)
    shape: tuple         # template: dimension letters or fixed ints
    unit: str
    description: str
    optional: bool = False   # may be absent (then read as its default); hashed and checked only when present

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)

    @property
    def group(self) -> str:
        return self.name.split("/", 1)[0]


SCHEMA: tuple[ArraySpec, ...] = (
    ArraySpec("samples/points", "float32", ("S", "N", 3), "m",
              "one cloud per sample in its (synthetic or reference) camera frame, OpenCV axes"),
    ArraySpec("samples/n_valid", "int32", ("S",), "count",
              "points the cloud had before resampling to N"),
    ArraySpec("samples/dx", "float32", ("S",), "m",
              "label: lateral offset of the look-ahead target seen from the camera (> 0 = right)"),
    ArraySpec("samples/steer", "float32", ("S",), "rad", "label: steering angle atan(alpha * dx)"),
    ArraySpec("samples/offset", "float32", ("S",), "m",
              "lateral offset s of the sample's trajectory (0 = reference)"),
    ArraySpec("samples/yaw", "float32", ("S",), "rad",
              "yaw perturbation of the sample's camera about its vertical axis (> 0 = turned right); "
              "absent = 0 for every sample", optional=True),
    ArraySpec("samples/frame", "int32", ("S",), "index", "base frame: row of frames/*"),
    ArraySpec("samples/sequence", "int32", ("S",), "index", "row of sequences/*"),
    ArraySpec("frames/T_wc", "float64", ("F", 4, 4), "m",
              "camera-to-world pose of each reference frame"),
    ArraySpec("frames/timestamp", "float64", ("F",), "s", "frame timestamp"),
    ArraySpec("sequences/K", "float64", ("Q", 3, 3), "px", "pinhole intrinsics of the stored frame size"),
    ArraySpec("sequences/image_size", "int32", ("Q", 2), "px", "(height, width) of the stored frames"),
) + tuple(
    ArraySpec(f"splits/{s}", "int64", (s,), "index",
              f"sample indices of the {s} split (whole base frames: metadata splits.method says how)")
    for s in SPLIT_NAMES
)

SPEC_BY_NAME = {spec.name: spec for spec in SCHEMA}
SAMPLE_ARRAYS = tuple(s.name for s in SCHEMA if s.shape[:1] == ("S",))
OPTIONAL_ARRAYS = tuple(s.name for s in SCHEMA if s.optional)


def present(names) -> tuple[ArraySpec, ...]:
    """The schema's arrays that a dataset holds: every required one, and the optional ones
    among `names`."""
    names = set(names)
    return tuple(s for s in SCHEMA if not s.optional or s.name in names)

CONVENTIONS = {
    "units": {"length": "m", "angle": "rad", "time": "s", "pixel": "px"},
    "camera_frame": "OpenCV: x right, y down, z forward; pixel (u, v) = (column, row)",
    "pose": "T_wc: 4x4 float64 camera-to-world; p_w = T_wc @ p_c",
    "lateral": "camera x axis; positive offset = to the right; "
               "synthetic camera T_wc(C) = T_wc[frame] @ T_x(offset) @ R_y(yaw) (yaw = 0 without samples/yaw)",
    "dx_sign": "dx > 0: the look-ahead target lies to the right of the camera",
    "image_size": "(height, width) in pixels",
    "intrinsics": "K 3x3 with fx, fy, cx, cy in pixels of the stored frame size",
    "points_frame": "each sample's points are in its own camera frame (the synthetic camera "
                    "for offset != 0)",
}

DEFAULT_LABEL = {
    "dx": "lateral offset (m), seen from the sample's camera, of the reference-trajectory "
          "camera a fixed path distance ahead; > 0 = right",
    "steer": "atan(alpha * dx) (rad)",
}

FRAME_NAME = {"zarr": "Zarr v3", "hdf5": "HDF5"}


@dataclass
class Dims:
    S: int
    N: int
    F: int
    Q: int
    splits: dict = field(default_factory=dict)

    def expected(self, spec: ArraySpec) -> tuple[int, ...]:
        out = []
        for d in spec.shape:
            if isinstance(d, int):
                out.append(d)
            elif d in ("S", "N", "F", "Q"):
                out.append(getattr(self, d))
            else:  # a split's own length
                out.append(self.splits.get(d, -1))
        return tuple(out)


def infer_dims(shapes: dict[str, tuple]) -> Dims:
    """Dimension sizes from the arrays present (missing ones read as 0)."""
    def dim(name: str, axis: int) -> int:
        shp = shapes.get(name)
        return int(shp[axis]) if shp is not None and len(shp) > axis else 0
    return Dims(S=dim("samples/points", 0), N=dim("samples/points", 1), F=dim("frames/T_wc", 0),
                Q=dim("sequences/K", 0),
                splits={s: dim(f"splits/{s}", 0) for s in SPLIT_NAMES})


def check_shapes(shapes: dict[str, tuple], dtypes: dict[str, np.dtype] | None = None) -> list[str]:
    """Problems with the arrays' presence, shapes and dtypes (empty list = fine)."""
    problems = []
    dims = infer_dims(shapes)
    for spec in SCHEMA:
        if spec.name not in shapes:
            if not spec.optional:
                problems.append(f"{spec.name}: missing")
            continue
        want = dims.expected(spec)
        got = tuple(int(x) for x in shapes[spec.name])
        if got != want:
            problems.append(f"{spec.name}: shape {got}, expected {want} "
                            f"({'x'.join(str(d) for d in spec.shape)})")
        if dtypes is not None and np.dtype(dtypes[spec.name]) != spec.np_dtype:
            problems.append(f"{spec.name}: dtype {np.dtype(dtypes[spec.name])}, expected {spec.dtype}")
    return problems
