"""Pose-estimation benchmark: seconds per stage and accuracy against simulator truth.

    python benchmarks/bench_poses.py                       # town01, 300 frames, incremental
    python benchmarks/bench_poses.py --towns town01,town02 --mappers incremental,global \
        --markdown docs/results/poses.md                   # the results table

Drives are recorded with cloudaug.sim into --drives (default /tmp/cloudaug_bench_drives),
reused when already there. Each (town, mapper) runs on a fresh work folder, except that
a second mapper reuses the first one's features and matches (the stages they share), so
its features_s / matching_s are ~0. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path



def record(drives: Path, town: str, frames: int, seed: int) -> Path:
    import cloudaug.sim
    out = drives / f"{town}_{frames}_s{seed}"
    if not (out / "gt" / "poses.txt").is_file():
        if out.exists():
            shutil.rmtree(out)
        t = time.perf_counter()
        cloudaug.sim.record_drive(out, town=town, frames=frames, seed=seed)
        print(f"recorded {out} in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return out


def run_one(drive: Path, mapper: str, work: Path, overrides: dict) -> dict:
    from cloudaug.config import FramesConfig, PosesConfig
    from cloudaug.io.frames import load_sequence
    from cloudaug.poses import estimate_poses
    t = time.perf_counter()
    seq = load_sequence(drive, FramesConfig())
    load_s = time.perf_counter() - t
    cfg = PosesConfig(mapper=mapper, fallback=False, **overrides)
    res = estimate_poses(seq, cfg, work, progress=False)
    q = res.quality
    gt = q.get("gt", {})
    return {
        "drive": drive.name, "mapper": q["mapper"], "frames": len(seq),
        "registered_ratio": q["registered_ratio"], "num_models": q["num_models"],
        "keyframes": q["num_keyframes"], "interpolated_frames": q["interpolated_frames"],
        "mean_reproj_error_px": q["mean_reproj_error_px"],
        "scale_method": q["scale_method"], "scale_factor": q["scale_factor"],
        "path_length_m": gt.get("path_length_m"), "ate_m": gt.get("ate_m"),
        "ate_pct_of_path": gt.get("ate_pct_of_path"), "rot_err_deg": gt.get("rot_err_deg"),
        "rot_err_max_deg": gt.get("rot_err_max_deg"), "rpe_trans_m": gt.get("rpe_trans_m"),
        "rpe_rot_deg": gt.get("rpe_rot_deg"), "scale_error_pct": gt.get("scale_error_pct"),
        "warnings": q["warnings"],
        "seconds": {"load_frames_s": load_s, **{k: v for k, v in q["timings"].items()}},
    }


def markdown(rows: list[dict], meta: dict) -> str:
    head = ("| drive | mapper | registered | models | reproj px | ATE m | ATE % path | rot err ° (max) "
            "| RPE m / ° | scale err % | SfM s (feat / match / map) |\n|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        s = r["seconds"]
        lines.append(
            f"| {r['drive']} | {r['mapper']} | {100 * r['registered_ratio']:.1f} % | {r['num_models']} "
            f"| {r['mean_reproj_error_px']:.3f} | {r['ate_m']:.3f} | {r['ate_pct_of_path']:.3f} "
            f"| {r['rot_err_deg']:.3f} ({r['rot_err_max_deg']:.2f}) | {r['rpe_trans_m']:.3f} / {r['rpe_rot_deg']:.3f} "
            f"| {r['scale_error_pct']:+.2f} | {s['features_s']:.0f} / {s['matching_s']:.0f} / {s['mapping_s']:.0f} |")
    return head + "\n".join(lines) + "\n"


NOTES = """
Columns: keyframes registered in the largest model and the number of models; mean
reprojection error; ATE = RMSE of the camera centres after a Sim(3) (Umeyama) alignment to
the simulator's truth, in metres and in % of the path length; rotation error after the best
global rotation (mean and max); RPE over consecutive frames; scale error = how far the
camera-height scale is from the truth; seconds for SIFT features, sequential matching and
mapping (the second mapper of a drive reuses the first one's features and matches, hence 0).
Each mapper runs alone here (`fallback` off); `generate` runs the configured mapper and
falls back to the other when the first fragments or looks broken (docs/poses.md).

Acceptance (issue 4): >= 98 % registered in one model, ATE <= 0.2 % of the path, rotation
error <= 0.5 deg, scale from camera height within 3 %.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--towns", default="town01")
    ap.add_argument("--mappers", default="incremental")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drives", type=Path, default=Path("/tmp/cloudaug_bench_drives"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/cloudaug_bench_poses_work"))
    ap.add_argument("--set", action="append", default=[], help="PosesConfig override key=value (YAML value)")
    ap.add_argument("--markdown", type=Path, help="also write the results table (Markdown) here")
    args = ap.parse_args()
    import yaml
    overrides = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.set)}
    rows = []
    t0 = time.perf_counter()
    for town in args.towns.split(","):
        drive = record(args.drives, town, args.frames, args.seed)
        work = args.work / drive.name
        if work.exists():
            shutil.rmtree(work)
        for mapper in args.mappers.split(","):
            rows.append(run_one(drive, mapper, work, overrides))
            print(json.dumps({k: rows[-1][k] for k in ("drive", "mapper", "registered_ratio", "ate_pct_of_path",
                                                        "rot_err_deg", "scale_error_pct")}), file=sys.stderr)
    import pycolmap
    meta = {"cpu_count": os.cpu_count(), "load_avg": os.getloadavg(), "python": platform.python_version(),
            "pycolmap": pycolmap.__version__, "frames": args.frames, "overrides": overrides}
    first = rows[0]["seconds"]
    out = {"benchmark": "poses", **meta, "runs": rows,
           "seconds_per_stage": {k: v for k, v in first.items() if k != "total_s"},
           "total_s": first["total_s"] + first["load_frames_s"], "wall_s": time.perf_counter() - t0}
    print(json.dumps(out, indent=1, default=float))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(
            "<!-- made by benchmarks/bench_poses.py; edit the script, not this table -->\n"
            f"Simulator drives of {args.frames} frames (seed {args.seed}), 640x192, on {os.cpu_count()} CPU cores "
            f"(load average at the end {os.getloadavg()[0]:.1f}), pycolmap {pycolmap.__version__}.\n\n"
            + markdown(rows, meta) + NOTES)


if __name__ == "__main__":
    main()
