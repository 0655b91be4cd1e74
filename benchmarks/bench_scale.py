"""Several drives, local vs Ray (2 workers): wall time, speedup, identical output.

By default the work that matters: 4 simulator drives x 300 frames with pycolmap poses
(one SfM thread per task, so both executors build the same models) and depth from gt/.
`--gt-poses` takes the poses from gt/ too (the figure then measures the executor over
clouds, synthesis and writing only); `--analytic` makes the drives from the analytic
scene of the tests, which needs no simulator.
Run: .venv/bin/python benchmarks/bench_scale.py [--drives 4] [--frames 300] [--repeats 1]
     .venv/bin/python benchmarks/bench_scale.py --gt-poses --drives 3 --frames 60 --repeats 3
Prints JSON. `per_drive`: each drive's pose-estimation seconds under each executor (the
tasks' balance and how much slower a task runs beside another); `local_cores_busy`: the
local run's CPU seconds per wall second (above 1: its own OpenCV / BLAS threads already use
part of the second core, which bounds what two workers can gain).

`--long-drive N --window W` measures instead one N-frame simulator drive with pycolmap
poses in SfM windows of W keyframes (poses.window_frames; depth from gt/), local vs Ray:
the windows are the tasks that let one long drive use every worker. Ray's start-up is
timed separately (`ray_startup_s`, an empty task round trip). pycolmap runs on
`--sfm-threads` (default 1: deterministic, so the two datasets can be identical; local then
maps one window at a time on one core).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from cloudaug.config import load_config
from cloudaug.data import open_dataset
from cloudaug.pipeline import generate


TOWNS = ("town01", "town02", "seed:1001", "seed:1002")


def record(root: Path, drives: int, frames: int, analytic: bool) -> None:
    for i in range(drives):
        if analytic:
            from cloudaug.sim.analytic import make_drive
            make_drive(root / f"drive{i}", frames)
        else:
            from cloudaug.sim import record_drive
            record_drive(root / f"drive{i}", town=TOWNS[i % len(TOWNS)], frames=frames, seed=i)


def identical(a: Path, b: Path) -> bool:
    ra, rb = open_dataset(a), open_dataset(b)
    names = [n for n in ra.names() if n != "samples/points"]
    same = all(np.array_equal(ra[n], rb[n]) for n in names)
    same &= np.array_equal(ra.points_batch(np.arange(len(ra))), rb.points_batch(np.arange(len(rb))))
    return bool(same and ra.attrs["config_hash"] == rb.attrs["config_hash"])


def per_drive_s(dataset: Path) -> list[dict]:
    """Each drive's pose-estimation seconds, as its quality report gives them: the tasks'
    balance (one drive per task) bounds what the workers can gain."""
    out = []
    for inp in open_dataset(dataset).attrs["inputs"]:
        t = inp["quality"]["poses"].get("timings", {})
        out.append({"name": inp["name"], "poses_s": round(float(t.get("total_s", 0.0)), 1)})
    return out


def ray_startup_s(workers: int) -> float:
    from cloudaug.executor import make_executor
    t = time.perf_counter()
    ex = make_executor("ray", num_cpus=workers, progress=False)
    ex.map(lambda x, _: x, [0])
    ex.close()
    return time.perf_counter() - t


def long_drive(args) -> dict:
    from cloudaug.sim import record_drive
    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_long_"))
    try:
        drive = tmp / "long"
        record_drive(drive, town="town01", frames=args.long_drive, seed=0)
        cfg = load_config(values={"poses.window_frames": args.window, "poses.window_overlap": args.overlap,
                                  "poses.num_threads": args.sfm_threads, "depth.source": "gt/depth"})
        times, loads = {}, {}
        startup = ray_startup_s(2)
        for ex in ("local", "ray"):
            l0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            generate(drive, tmp / f"{ex}.zarr", cfg, work=tmp / f"{ex}.work", progress=False, executor=ex, workers=2)
            times[ex] = time.perf_counter() - t0
            loads[ex] = [round(l0, 2), round(os.getloadavg()[0], 2)]
        return {"benchmark": "scale_long_drive", "frames": args.long_drive, "window_frames": args.window,
                "window_overlap": args.overlap, "sfm_threads": args.sfm_threads, "workers": 2,
                "local_s": round(times["local"], 1),
                "ray_s": round(times["ray"], 1), "speedup": round(times["local"] / times["ray"], 3),
                "ray_startup_s": round(startup, 1),
                "identical": identical(tmp / "local.zarr", tmp / "ray.zarr"),
                "load_1min_before_after": loads, "source": "simulator"}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=int, default=4)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--gt-poses", action="store_true", help="poses from gt/ (no SfM)")
    ap.add_argument("--analytic", action="store_true")
    ap.add_argument("--long-drive", type=int, default=0, help="one drive of this many frames, SfM in windows")
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--overlap", type=int, default=20)
    ap.add_argument("--sfm-threads", type=int, default=1,
                    help="poses.num_threads; 1 makes pycolmap deterministic, so local and Ray can be identical")
    args = ap.parse_args()
    if args.long_drive:
        print(json.dumps(long_drive(args), indent=2))
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    try:
        record(tmp / "fleet", args.drives, args.frames, args.analytic)
        poses = ({"poses.source": "gt/poses.txt"} if args.gt_poses or args.analytic
                 else {"poses.num_threads": args.sfm_threads})
        cfg = load_config(values={**poses, "depth.source": "gt/depth"})
        startup = ray_startup_s(2)
        times: dict[str, list[float]] = {"local": [], "ray": []}
        loads: dict[str, list] = {"local": [], "ray": []}
        cores: list[float] = []
        for r in range(args.repeats):
            for ex in ("local", "ray"):
                out = tmp / f"{ex}{r}.zarr"
                l0 = os.getloadavg()[0]
                c0 = resource.getrusage(resource.RUSAGE_SELF)
                t0 = time.perf_counter()
                generate(tmp / "fleet", out, cfg, work=tmp / f"{ex}{r}.work", progress=False, executor=ex,
                         workers=2, batch_frames=16)
                times[ex].append(time.perf_counter() - t0)
                c1 = resource.getrusage(resource.RUSAGE_SELF)
                if ex == "local":   # cores the local run keeps busy on average (its own threads: OpenCV, BLAS)
                    cores.append((c1.ru_utime - c0.ru_utime + c1.ru_stime - c0.ru_stime) / times[ex][-1])
                loads[ex].append([round(l0, 2), round(os.getloadavg()[0], 2)])
        local, ray_ = statistics.median(times["local"]), statistics.median(times["ray"])
        print(json.dumps({
            "benchmark": "scale", "drives": args.drives, "frames_per_drive": args.frames, "workers": 2,
            "poses": "gt" if "poses.source" in poses else f"pycolmap ({args.sfm_threads} thread per task)",
            "local_s": round(local, 2), "ray_s": round(ray_, 2), "speedup": round(local / ray_, 3),
            "ray_startup_s": round(startup, 1), "load_1min_before_after": loads,
            "local_cores_busy": round(statistics.median(cores), 2),
            "identical": identical(tmp / "local0.zarr", tmp / "ray0.zarr"),
            "per_drive": {ex: per_drive_s(tmp / f"{ex}0.zarr") for ex in ("local", "ray")},
            "runs": {k: [round(t, 2) for t in v] for k, v in times.items()},
            "source": "analytic" if args.analytic else "simulator",
        }, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
