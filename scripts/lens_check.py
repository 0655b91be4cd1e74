#!/usr/bin/env python
"""The poses' lens check (issue 16): with only a --fov guess, is the lens SfM refines far
from the guess, and does self-calibration then give the stored camera the true focal?
→ docs/results/lens_check.{json,md}.

    OMP_NUM_THREADS=1 python scripts/lens_check.py --work /tmp/lens_check

Two recordings of town01 (seed 0), each with its intrinsics.json removed: a pinhole drive
(640x360, 90 deg, 150 frames at 10 fps) and a dash-cam one (`cloudaug sim record --camera
dashcam`, 640x360, k1 = -0.3, hood, a stop, 300 frames at 30 fps). Poses run as `generate`
runs them (`poses.estimate_poses`, keyframes by parallax, the automatic hood mask for the
dash-cam, `poses.self_calibrate` off) from each --fov guess of CASES; the figures are the first
model's lens check, whether it self-calibrated, and the stored camera's focal error.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from cloudaug import CloudaugError, sim
from cloudaug.config import load_config
from cloudaug.geometry import Camera
from cloudaug.io.calibration import read_calibration
from cloudaug.io.hood import static_mask
from cloudaug.pipeline import _load_frames
from cloudaug.poses import estimate_poses

ROOT = Path(__file__).resolve().parents[1]
CASES = [("pinhole", 90.0), ("pinhole", 100.0), ("pinhole", 75.0), ("dashcam", 100.0), ("dashcam", 85.0),
         ("dashcam", 50.0)]


def record(work: Path, kind: str) -> tuple[Path, float]:
    """The recording's input path and its true focal length (pixels at 640x360)."""
    root = work / kind
    if kind == "pinhole":
        if not (root / "gt" / "poses.txt").is_file():
            sim.record_drive(root, town="town01", frames=150, seed=0, camera=Camera.from_fov(640, 360, 90.0),
                             overwrite=True)
        (root / "intrinsics.json").unlink(missing_ok=True)
        return root, Camera.from_fov(640, 360, 90.0).fx
    if not (root / "drive.mp4").is_file():
        (work / "dashcam.yaml").write_text("width: 640\nheight: 360\n")
        subprocess.run([sys.executable, "-m", "cloudaug.cli", "sim", "record", "--out", str(root), "--camera",
                        "dashcam", "--dashcam-config", str(work / "dashcam.yaml"), "--frames", "300",
                        "--town", "town01", "--overwrite"], check=True)
    return root / "drive.mp4", read_calibration(root / "gt" / "calibration.json").scaled(640, 360).fx


def run_case(work: Path, kind: str, fov: float) -> dict:
    drive, true_f = record(work, kind)
    cfg = load_config(values={"frames.width": 640, "frames.height": 360, "frames.fov_deg": fov,
                              "poses.keyframe_min_parallax_px": 1, "poses.num_threads": 1})
    seq = _load_frames(drive, cfg)
    guess_f = seq.camera.fx
    if kind == "dashcam":
        seq.static_mask, _ = static_mask(seq, "auto")
    t = time.perf_counter()
    row = {"recording": kind, "fov_guess_deg": fov, "true_focal_px": true_f, "guess_focal_px": guess_f,
           "guess_err_pct": 100 * (guess_f / true_f - 1)}
    try:
        q = estimate_poses(seq, cfg.poses, work / f"work-{kind}-{fov:g}", progress=True).quality
    except CloudaugError as e:
        return dict(row, error=str(e), seconds=time.perf_counter() - t)
    lc, sc = q.get("lens_check") or {}, q.get("self_calibration") or {}
    return dict(row, refined_focal_px=lc.get("focal_px"), refined_k=lc.get("k"),
                refined_focal_vs_guess_pct=lc.get("focal_diff_pct"), corner_px=lc.get("corner_px"),
                self_calibrated="focal_px" in sc, lens_focal_px=sc.get("focal_px", seq.camera.fx),
                lens_focal_err_pct=100 * (sc.get("focal_px", seq.camera.fx) / true_f - 1), stored_focal_px=seq.camera.fx,
                stored_focal_err_pct=100 * (seq.camera.fx / true_f - 1), line_rms_px=sc.get("line_rms_px"),
                ate_pct_of_path=q.get("ate_pct_of_path"), rot_err_deg=q.get("rot_err_deg"),
                remedy=q.get("remedy"), warnings=q.get("warnings"), seconds=time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "lens_check")
    ap.add_argument("--md-only", action="store_true", help="only write the .md from the .json")
    a = ap.parse_args()
    if a.md_only:
        write_md(json.loads(a.out.with_suffix(".json").read_text())["rows"], a.work, a.out)
        return
    a.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for kind, fov in CASES:
        rows.append(run_case(a.work, kind, fov))
        print(json.dumps(rows[-1]), flush=True)
        a.out.with_suffix(".json").write_text(json.dumps({"command": "python scripts/lens_check.py --work "
                                                          + str(a.work), "rows": rows}, indent=1))
    write_md(rows, a.work, a.out)


def write_md(rows: list[dict], work: Path, out: Path) -> None:
    def f(v, fmt):
        return "—" if v is None else format(v, fmt)
    lines = ["# The poses' lens check (issue 16)", "",
             f"Made by `OMP_NUM_THREADS=1 python scripts/lens_check.py --work {work}` (see the script's docstring).",
             "Guess: the --fov the frames are loaded with (no intrinsics.json). Refined: the SIMPLE_RADIAL camera "
             "the first SfM model refined, vs the guess, and the shift its k gives the farthest corner. Lens: the "
             "focal the frames are taken through in the end (self-calibration's, else the guess), vs the truth; "
             "stored: the focal of the pinhole the frames are undistorted into, the K of the dataset (balance 0: "
             "no black border, so it differs from the lens's where there is distortion). Lines: RMS of 3D straight "
             "lines after undistortion (dash-cam only: its true lens lies beside it). s: seconds of the poses "
             "stage in the run that wrote the table (a case resumed from an earlier run's cache takes seconds).", "",
             "| recording | --fov | guess vs truth % | refined f vs guess % | corner px | self-calibrated | "
             "lens f vs truth % | stored f px | lines px RMS | ATE % of path | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['recording']} | {r['fov_guess_deg']:g} | {r['guess_err_pct']:+.1f} | error: "
                         f"{r['error'][:200]} |  |  |  |  |  |  | {r['seconds']:.0f} |")
            continue
        lines.append(f"| {r['recording']} | {r['fov_guess_deg']:g} | {r['guess_err_pct']:+.1f} | "
                     f"{f(r['refined_focal_vs_guess_pct'], '+.1f')} | {f(r['corner_px'], '.2f')} | "
                     f"{'yes' if r['self_calibrated'] else 'no'} | {r['lens_focal_err_pct']:+.2f} | "
                     f"{r['stored_focal_px']:.1f} | "
                     f"{f(r['line_rms_px'], '.2f')} | {f(r['ate_pct_of_path'], '.3f')} | {r['seconds']:.0f} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
