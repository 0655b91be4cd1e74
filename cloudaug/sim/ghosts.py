"""Ghost points: synthesized points that lie where nothing is at the base frame's time.

For a drive recorded with traffic (`sim record --traffic N`), clouds are synthesized with
`cloudaug.augment.synthesize_frame` from the simulator's GT poses and GT depth (so only
the fill-in's handling of moving objects is measured, not pose or depth errors). Every
synthesized point, moved back into the world with C = T_B · T_x(s), is a **ghost** when it
lies farther than `tol` from the static town's surface (open3d distance to the town's
triangles; parked cars are part of the town) AND from every vehicle's box at the base
frame's time (gt/traffic.json). A vehicle point copied from a preceding frame to where
the vehicle no longer is, is one; a point that is really there is not.

    from cloudaug.sim.ghosts import load_drive, ghost_stats
    d = load_drive("drive")                        # a recording with gt/traffic.json
    ghost_stats(d, fill_in="missing", offsets=[-2.0, 2.0])["ghost_pct"]
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from cloudaug import CloudaugError
from cloudaug.augment import Drive, lateral_motions, synthesize_frame
from cloudaug.clouds import frame_cloud
from cloudaug.config import CloudsConfig, TrajectoriesConfig
from cloudaug.geometry import Camera, T_x, transform_points

if TYPE_CHECKING:
    from cloudaug.sim.town import Town

GHOST_TOL_M = 0.1


@dataclass
class SimDrive:
    town: Town
    camera: Camera
    T_wc: np.ndarray
    rgb: list
    depth: np.ndarray
    instances: np.ndarray | None
    traffic: dict | None


def _imread(p: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    img = cv2.imread(str(p), flags)
    if img is None:
        raise CloudaugError(f"{p}: cannot read the image")
    return img


def load_drive(path: str | Path, frames: int | None = None) -> SimDrive:
    """A `sim record` folder: frames, GT poses, GT depth (npy or png16), instance masks
    and traffic.json where the recording has traffic."""
    from cloudaug.io.depthfiles import read_depth
    from cloudaug.io.posefiles import read_poses
    from cloudaug.sim import build_town
    path = Path(path)
    sim = path / "gt" / "sim.json"
    if not sim.is_file():
        raise CloudaugError(f"{path}: not a simulator recording (no gt/sim.json)")
    meta = json.loads(sim.read_text())
    town = build_town(meta["town"], meta.get("town_seed", 0))
    cam = Camera.from_dict(json.loads((path / "intrinsics.json").read_text()))
    T = read_poses(path / "gt" / "poses.txt")[0]
    names = sorted(p.stem for p in (path / "frames").iterdir() if p.suffix in (".png", ".jpg"))
    if frames is not None:
        names = names[:frames]
    rgb = [_imread(next((path / "frames").glob(f"{n}.*")))[:, :, ::-1].copy() for n in names]
    ext = "npy" if meta.get("depth_format", "npy") == "npy" else "png"
    depth = np.stack([read_depth(path / "gt" / "depth" / f"{n}.{ext}") for n in names]).astype(np.float32)
    inst, traf = None, None
    if (path / "gt" / "traffic.json").is_file():
        traf = json.loads((path / "gt" / "traffic.json").read_text())
        inst = np.stack([_imread(path / "gt" / "instances" / f"{n}.png", cv2.IMREAD_UNCHANGED) for n in names])
    return SimDrive(town, cam, T[:len(names)], rgb, depth, inst, traf)


def _boxes(d: SimDrive, frame: int):
    from cloudaug.sim.traffic import boxes_from_record
    return boxes_from_record(d.traffic, frame) if d.traffic is not None else []


def classify(d: SimDrive, b: int, T_bc: np.ndarray, points_c: np.ndarray, tol: float = GHOST_TOL_M):
    """(on the static town, on a vehicle box at frame b's time): two (M,) bool masks of
    points in C's frame (C = T_B · T_bc), each within `tol`."""
    import open3d as o3d
    from cloudaug.sim.traffic import distance_to_boxes
    if len(points_c) == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    Pw = transform_points(d.T_wc[b] @ T_bc, points_c.astype(np.float64))
    # Open3D's stubs list no ndarray overload for Tensor(); it takes numpy arrays at runtime
    ds = d.town.scene.compute_distance(o3d.core.Tensor(Pw.astype(np.float32))).numpy()  # type: ignore[call-overload]
    on_static = ds <= tol
    on_vehicle = distance_to_boxes(Pw, _boxes(d, b)) <= tol
    return on_static, on_vehicle


def ghost_mask(d: SimDrive, b: int, T_bc: np.ndarray, points_c: np.ndarray, tol: float = GHOST_TOL_M) -> np.ndarray:
    """(M,) bool: which points (in C's frame, C = T_B · T_bc) lie farther than `tol` from
    the static town and from every vehicle box at frame b's time."""
    on_static, on_vehicle = classify(d, b, T_bc, points_c, tol)
    return ~on_static & ~on_vehicle


def ghost_stats(d: SimDrive, fill_in: str = "missing", offsets=(-2.0, 2.0), bases=None, first: int = 10,
                every: int = 5, clouds_cfg: CloudsConfig | None = None, tol: float = GHOST_TOL_M,
                clouds: list | None = None) -> dict:
    """Ghost share of all synthesized points (every valid point, no resampling) over the
    base frames (default every `every`-th from `first`), for one fill-in mode."""
    ccfg = clouds_cfg or CloudsConfig()
    if clouds is None:
        clouds = [frame_cloud(dep, rgb, d.camera, ccfg) for dep, rgb in zip(d.depth, d.rgb)]
    drive = Drive(clouds=clouds, T_wc=d.T_wc, camera=d.camera, depth=d.depth)
    tcfg = TrajectoriesConfig(fill_in=fill_in)
    big = replace(ccfg, num_points=400_000)
    motions = lateral_motions(list(offsets))
    if bases is None:
        bases = range(first, len(d.T_wc), every)
    n_all = n_ghost = n_base = n_static = n_vehicle = 0
    per_base = []
    for b in bases:
        res = synthesize_frame(drive, int(b), motions, big, tcfg, seed=0)
        g_b = 0
        for (pts, nv), T in zip(res, motions):
            on_static, on_vehicle = classify(d, int(b), T, pts[:nv], tol)
            g = ~on_static & ~on_vehicle
            g_b += int(g.sum())
            n_all += nv
            n_ghost += int(g.sum())
            n_static += int(on_static.sum())
            n_vehicle += int((on_vehicle & ~on_static).sum())
        n_base += 1
        per_base.append([int(b), g_b])
    return {"fill_in": fill_in, "offsets": [float(s) for s in offsets], "bases": n_base, "points": int(n_all),
            "ghosts": int(n_ghost), "ghost_pct": 100.0 * n_ghost / max(n_all, 1), "static_points": n_static,
            "vehicle_points": n_vehicle, "tol_m": tol, "worst_bases": sorted(per_base, key=lambda x: -x[1])[:5]}


def reference_ghosts(d: SimDrive, bases, tol: float = GHOST_TOL_M, clouds: list | None = None) -> float:
    """Share (%) of the base frames' own (unshifted) cloud points that the ghost test
    flags: the test's false-alarm floor (0 with GT depth)."""
    ccfg = CloudsConfig()
    n = g = 0
    for b in bases:
        P = clouds[b] if clouds is not None else frame_cloud(d.depth[b], d.rgb[b], d.camera, ccfg)
        m = ghost_mask(d, int(b), T_x(0.0), P, tol)
        n += len(P)
        g += int(m.sum())
    return 100.0 * g / max(n, 1)


def moving_filter_stats(d: SimDrive, depth: np.ndarray | None = None, max_depth: float = 20.0,
                        future: bool = False) -> dict:
    """The moving-object filter (cloudaug/moving.py, earlier frames only, or with `future`
    later frames too) over the whole drive with its GT poses and `depth` (default its GT
    depth), against the instance masks: the share of moving-vehicle pixels within max_depth it
    drops, of static ones, and ms per frame (the forward pass; the backward one costs the same)."""
    import time

    from cloudaug.moving import drive_masks
    if d.instances is None:
        raise CloudaugError("the filter's figures need a recording with traffic (gt/instances)")
    depth = d.depth if depth is None else depth
    masks = drive_masks(depth, d.T_wc, d.camera, future)
    caught = vehicle = dropped = static = 0
    ms = []
    for i in range(len(depth)):
        t = time.perf_counter()
        m = next(masks)             # (with `future`, the first one runs the backward pass too)
        ms.append(1e3 * (time.perf_counter() - t))
        valid = (d.depth[i] > 0) & (d.depth[i] <= max_depth) & (depth[i] > 0) & (depth[i] <= max_depth)
        veh = valid & (d.instances[i] > 0)
        caught, vehicle = caught + int((m & veh).sum()), vehicle + int(veh.sum())
        dropped, static = dropped + int((m & valid & ~veh).sum()), static + int((valid & ~veh).sum())
    return {"vehicle_pixels_dropped": round(caught / max(vehicle, 1), 4),
            "static_pixels_dropped": round(dropped / max(static, 1), 4),
            "vehicle_pixels_20m": vehicle, "ms_per_frame_median": round(float(np.median(ms)), 1)}
