"""Issue 16 figures on the simulator's dash-cam recording: docs/results/dashcam.md + .json.

    python scripts/dashcam_results.py --work /tmp/dashcam [--frames 600] [--size 640x360]
        [--depth-steps 1000] [--no-record]

1. records town01 with the dash-cam (`cloudaug sim record --camera dashcam`, a
   `--dashcam-config` for the frame size): distorted wide lens (k1 = -0.3), hood, exposure
   drift, a 5-s stop, 30 fps, H.264;
2. `cloudaug generate WORK/rec/drive.mp4` with no intrinsics.json: `--fov 100` as the guess,
   `poses.self_calibrate`, `frames.mask=auto`, keyframes by parallax, exposure compensation;
3. reads the dataset's quality report and counts cloud points on the hood: every offset-0
   sample's points projected with the stored K onto the true hood (gt/hood_mask.png,
   undistorted with the estimated lens);
4. writes the figures; what was not measured is null. ratio_on_lane (a PointNet trained on
   the dataset, driven in the closed loop with the dash-cam camera) is measured by
   scripts/dashcam_closed_loop.py; a run of this script keeps its value.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("focal_err_pct", "line_rms_px", "registered_ratio", "ate_pct_of_path", "depth_absrel", "hood_points",
        "ratio_on_lane")


def run(cmd: list[str]) -> float:
    print("+", " ".join(cmd), flush=True)
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t


def hood_points(ds: Path, rec: Path, selfcal: dict) -> int:
    from cloudaug.data import open_dataset
    from cloudaug.io.calibration import Lens, undistorter
    d = selfcal["lens"]
    dist = d.get("distortion", {}).get("coeffs", [])
    lens = Lens(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], "opencv" if dist else "pinhole", dist)
    cam, und = undistorter(lens)
    gt = cv2.imread(str(rec / "gt" / "hood_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    gt = cv2.resize(gt.astype(np.uint8), (lens.width, lens.height), interpolation=cv2.INTER_NEAREST) > 0
    hood = und.mask(gt)
    hits = 0
    with open_dataset(ds) as r:
        K = np.asarray(r["sequences/K"])[0]
        sel = np.flatnonzero(np.asarray(r["samples/offset"]) == 0)
        n = np.asarray(r["samples/n_valid"])[sel]
        for lo in range(0, len(sel), 256):
            pts = r.points_batch(sel[lo:lo + 256])
            for p, k in zip(pts, n[lo:lo + 256]):
                p = p[:k]
                u = np.rint(p[:, 0] / p[:, 2] * K[0, 0] + K[0, 2]).astype(int)
                v = np.rint(p[:, 1] / p[:, 2] * K[1, 1] + K[1, 2]).astype(int)
                ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
                hits += int(hood[v[ok], u[ok]].sum())
    return hits


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--depth-steps", type=int, default=1000)
    ap.add_argument("--no-record", action="store_true", help="reuse WORK/rec")
    ap.add_argument("--no-generate", action="store_true", help="report on WORK/dashcam.zarr as it is")
    a = ap.parse_args()
    w, h = (int(x) for x in a.size.split("x"))
    work = a.work
    work.mkdir(parents=True, exist_ok=True)
    rec = work / "rec"
    cli = [sys.executable, "-m", "cloudaug.cli"]
    cmds = {}
    cmd = cli + ["sim", "record", "--out", str(rec), "--camera", "dashcam", "--dashcam-config",
                 str(work / "dashcam.yaml"), "--frames", str(a.frames), "--town", "town01", "--overwrite"]
    cmds["record"] = " ".join(["cloudaug"] + cmd[3:]) + f"   # dashcam.yaml: width: {w}, height: {h}"
    if not a.no_record:
        (work / "dashcam.yaml").write_text(f"width: {w}\nheight: {h}\n")
        run(cmd)
    ds = work / "dashcam.zarr"
    sets = ["poses.self_calibrate=true", "frames.mask=auto", "poses.keyframe_min_parallax_px=1",
            "depth.exposure_compensation=true", f"depth.steps={a.depth_steps}"]
    cmd = cli + ["generate", str(rec / "drive.mp4"), "--out", str(ds), "--fov", "100", "--size", f"{w}x{h}",
                 "--overwrite"] + [x for s in sets for x in ("--set", s)]
    env = " ".join(f"{k}={os.environ[k]}" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS") if k in os.environ)
    cmds["generate"] = (env + " " if env else "") + " ".join(["cloudaug"] + cmd[3:])
    seconds = None if a.no_generate else run(cmd)
    old = ROOT / "docs" / "results" / "dashcam.json"
    if seconds is None and old.is_file():          # reporting again: the generate time of the run that made it
        seconds = json.loads(old.read_text()).get("details", {}).get("generate_s")
    from cloudaug.data import open_dataset
    with open_dataset(ds) as r:
        q = r.meta.quality
    sc = q.get("frames", {}).get("self_calibration", {})
    res = {
        "focal_err_pct": sc.get("focal_err_pct"),
        "line_rms_px": sc.get("line_rms_px"),
        "registered_ratio": q["poses"].get("registered_ratio"),
        "ate_pct_of_path": q["poses"].get("ate_pct_of_path"),
        "depth_absrel": q["depth"].get("absrel"),
        "hood_points": hood_points(ds, rec, sc) if sc.get("lens") else None,
        # measured by scripts/dashcam_closed_loop.py, kept when this report is made again
        "ratio_on_lane": json.loads(old.read_text()).get("ratio_on_lane") if old.is_file() else None,
    }
    extra = {"frames": a.frames, "size": [w, h], "generate_s": round(seconds, 1) if seconds else None, "commands": cmds,
             "self_calibration": {k: sc.get(k) for k in ("focal_px", "focal_guess_px", "k1", "k2", "k1_err", "k2_err",
                                                         "registered_ratio", "mean_reproj_error_px")},
             "static_mask": q.get("frames", {}).get("static_mask"),
             "poses": {k: q["poses"].get(k) for k in ("stopped_frames", "moving_frames", "num_keyframes", "mapper",
                                                      "rot_err_deg", "scale_error_pct", "remedy", "warnings")},
             "synthesis": q.get("synthesis", {}).get("frames_dropped")}
    out = ROOT / "docs" / "results"
    (out / "dashcam.json").write_text(json.dumps({**res, "details": extra}, indent=2, default=float) + "\n")
    rows = "\n".join(f"| {k} | {res[k] if res[k] is not None else 'not measured'} |" for k in KEYS)
    (out / "dashcam.md").write_text(f"""# Dash-cam recording (issue 16)

Made by `OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 nice -n 10 python scripts/dashcam_results.py --work {work}
--frames {a.frames} --size {a.size} --depth-steps {a.depth_steps}` (the recording was made by a first run,
later runs passed `--no-record` and reused it), which ran:

    {cmds['record']}
    {cmds['generate']}

Full handling (self-calibration, hood mask, keyframes by parallax with stops, exposure
compensation); no intrinsics.json, `--fov 100` as the guess.

| figure | value |
|---|---|
{rows}

Details (self-calibration, hood, stops): `dashcam.json`. The ablation (each step off) and
ratio_on_lane were not run.
""")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
