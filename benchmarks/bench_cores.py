"""How much two processes gain over one on this machine: the ceiling of any 2-worker speed-up.

Each workload runs single-threaded, first alone, then as `--procs` copies at once in
separate processes; `scaling` = procs x t_alone / t_together (2.0 on two free cores, less
where the cores share execution units, caches or memory bandwidth, e.g. SMT siblings on the
host of a virtual machine). Workloads: `python` (an interpreter loop), `matmul` (numpy, one
BLAS thread), `memory` (copies of a 64 MB array), `sift` (OpenCV SIFT on a 640x192 texture,
what pycolmap's feature extraction does). Median over `--repeats` runs.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_cores.py [--procs 2] [--repeats 3]
Prints JSON. Run it on a quiet machine: another job on the cores lowers `scaling`.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def _python(n: int) -> None:
    s = 0
    for i in range(n * 20_000_000):
        s += i * i % 7


def _matmul(n: int) -> None:
    a = np.random.default_rng(0).standard_normal((384, 384))
    for _ in range(n * 500):
        a = a @ a
        a /= np.abs(a).max()


def _memory(n: int) -> None:
    a = np.ones(8_000_000)
    b = np.empty_like(a)
    for _ in range(n * 80):
        np.copyto(b, a)
        np.copyto(a, b)


def _sift(n: int) -> None:
    import cv2
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((192, 640)) * 255).astype(np.uint8), (5, 5), 1.5)
    sift = cv2.SIFT_create()
    for _ in range(n * 10):
        sift.detectAndCompute(img, None)


WORKLOADS = {"python": _python, "matmul": _matmul, "memory": _memory, "sift": _sift}


def _timed(name: str, n: int, start, out) -> None:
    start.wait()
    t = time.perf_counter()
    WORKLOADS[name](n)
    out.put(time.perf_counter() - t)


def run_together(name: str, n: int, procs: int) -> float:
    """Mean seconds per process when `procs` copies start at the same moment."""
    ctx = mp.get_context("spawn")
    start, out = ctx.Barrier(procs), ctx.Queue()
    ps = [ctx.Process(target=_timed, args=(name, n, start, out)) for _ in range(procs)]
    for p in ps:
        p.start()
    times = [out.get() for _ in ps]
    for p in ps:
        p.join()
    return float(np.mean(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", type=int, default=1, help="work per run (1: about 1-3 s alone)")
    ap.add_argument("--workloads", default=",".join(WORKLOADS))
    args = ap.parse_args()
    res: dict = {"benchmark": "cores", "procs": args.procs, "repeats": args.repeats,
                 "cpu_count": os.cpu_count(), "machine": platform.processor() or platform.machine(),
                 "load_1min_before": os.getloadavg()[0], "workloads": {}}
    for name in args.workloads.split(","):
        alone = statistics.median(run_together(name, args.size, 1) for _ in range(args.repeats))
        together = statistics.median(run_together(name, args.size, args.procs) for _ in range(args.repeats))
        res["workloads"][name] = {"alone_s": round(alone, 3), "together_s": round(together, 3),
                                  "scaling": round(args.procs * alone / together, 3)}
    res["load_1min_after"] = os.getloadavg()[0]
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
