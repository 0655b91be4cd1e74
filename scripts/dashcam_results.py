"""Issue 16 figures on the simulator's dash-cam recording: docs/results/dashcam.md + .json.

    python scripts/dashcam_results.py --work /tmp/dashcam [--frames 600] [--size 640x360]
        [--depth-steps 1000] [--no-record] [--no-generate] [--ablation] [--results DIR]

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
   scripts/dashcam_closed_loop.py; a run of this script keeps its value;
5. with `--ablation`, generates again with each handling step off in turn (the rest on),
   each from a copy of the full run's work folder, so only the stages the step changes run
   again, and adds a row per step to the table (`ablation` in dashcam.json).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from cloudaug.io.calibration import Lens, read_calibration, undistorter

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("focal_err_pct", "line_rms_px", "registered_ratio", "ate_pct_of_path", "depth_absrel", "hood_points",
        "ratio_on_lane")


def run(cmd: list[str]) -> float:
    """Seconds of a command that must succeed; its output streams (progress bars)."""
    print("+", " ".join(cmd), flush=True)
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t


def run_or_error(cmd: list[str]) -> tuple[float, str | None]:
    """(seconds, None) or, when the command fails, (seconds, its last error line): an
    ablation row whose generate stops (say, on poses its checks flag) reports why."""
    print("+", " ".join(cmd), flush=True)
    t = time.perf_counter()
    res = subprocess.run(cmd, stderr=subprocess.PIPE, text=True)
    sys.stderr.write(res.stderr)
    if res.returncode == 0:
        return time.perf_counter() - t, None
    glog = re.compile(r"^[IWEF]\d{8} |^\s+@|^\*\*\*")             # COLMAP's log and stack lines
    lines = [x for x in res.stderr.splitlines() if x.strip() and not glog.match(x)]
    return time.perf_counter() - t, (lines[-1] if lines else f"exit status {res.returncode}")


def dataset_lens(ds: Path, selfcal: dict) -> Lens:
    """The lens the dataset's frames were seen through: the self-calibrated one, else the
    stored pinhole (the --fov guess; frames then stay as recorded, distorted)."""
    d = selfcal.get("lens")
    if d:
        dist = d.get("distortion", {}).get("coeffs", [])
        return Lens(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], "opencv" if dist else "pinhole", dist)
    from cloudaug.data import open_dataset
    with open_dataset(ds) as r:
        K = np.asarray(r["sequences/K"])[0]
        h, w = (int(x) for x in np.asarray(r["sequences/image_size"])[0])
    return Lens(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def lens_figures(rec: Path, lens: Lens, selfcal: dict) -> dict:
    """focal_err_pct and line_rms_px: the self-calibration's own, else the lens's against gt."""
    if selfcal.get("focal_err_pct") is not None:
        return {"focal_err_pct": selfcal["focal_err_pct"], "line_rms_px": selfcal.get("line_rms_px")}
    from cloudaug.poses.selfcal import focal_error_pct, line_rms_px
    true = read_calibration(rec / "gt" / "calibration.json")
    return {"focal_err_pct": focal_error_pct(true, lens),
            "line_rms_px": line_rms_px(true.scaled(lens.width, lens.height), lens)}


def hood_points(ds: Path, rec: Path, lens: Lens) -> int:
    from cloudaug.data import open_dataset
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


def figures(ds: Path, rec: Path) -> tuple[dict, dict]:
    """The issue's figures of one generated dataset (ratio_on_lane aside), and its quality report."""
    from cloudaug.data import open_dataset
    with open_dataset(ds) as r:
        q = r.meta.quality
    sc = q.get("frames", {}).get("self_calibration", {})
    lens = dataset_lens(ds, sc)
    res = {**lens_figures(rec, lens, sc),
           "registered_ratio": q["poses"].get("registered_ratio"),
           "ate_pct_of_path": q["poses"].get("ate_pct_of_path"),
           "depth_absrel": q["depth"].get("absrel"),
           "hood_points": hood_points(ds, rec, lens)}
    return res, q


# each handling step switched off in turn, the others on (--ablation)
ABLATION = {          # cheapest first: each row reruns only the stages its step changes
    "no exposure compensation": ["depth.exposure_compensation=false"],
    "keyframes by frame count (no parallax rule, no stop handling)": ["poses.keyframe_min_parallax_px=0"],
    "no hood mask": ["frames.mask=null"],
    "no self-calibration (pinhole from --fov 100)": ["poses.self_calibrate=false"],
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--depth-steps", type=int, default=1000)
    ap.add_argument("--no-record", action="store_true", help="reuse WORK/rec")
    ap.add_argument("--no-generate", action="store_true", help="report on WORK/dashcam.zarr as it is")
    ap.add_argument("--ablation", action="store_true", help="also generate with each handling step off")
    ap.add_argument("--results", type=Path, default=ROOT / "docs" / "results",
                    help="folder of dashcam.json and dashcam.md (default docs/results)")
    ap.add_argument("--steps", default=None,
                    help="with --ablation: only these rows of ABLATION (0-based, comma-separated), e.g. to run "
                         "rows in two processes at once")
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
    def generate_cmd(out: Path, sets: list[str], *work_dir: str) -> list[str]:   # the full run's and each row's
        return cli + ["generate", str(rec / "drive.mp4"), "--out", str(out), *work_dir, "--fov", "100",
                      "--size", f"{w}x{h}", "--overwrite"] + [x for s in sets for x in ("--set", s)]

    cmd = generate_cmd(ds, sets)
    env = " ".join(f"{k}={os.environ[k]}" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS") if k in os.environ)
    cmds["generate"] = (env + " " if env else "") + " ".join(["cloudaug"] + cmd[3:])
    seconds = None if a.no_generate else run(cmd)
    out = a.results
    out.mkdir(parents=True, exist_ok=True)
    old = json.loads((out / "dashcam.json").read_text()) if (out / "dashcam.json").is_file() else {}
    if not same_recording(old, {"work": str(work), "frames": a.frames}):
        old = {}                         # another recording's figures: none of them carries over
    if seconds is None:                  # reporting again: the generate time of the run that made it
        seconds = old.get("details", {}).get("generate_s")
    res, q = figures(ds, rec)
    sc = q.get("frames", {}).get("self_calibration", {})
    extra = {"frames": a.frames, "size": [w, h], "depth_steps": a.depth_steps, "work": str(work),
             "generate_s": round(seconds, 1) if seconds else None, "commands": cmds,
             "self_calibration": {k: sc.get(k) for k in ("focal_px", "focal_guess_px", "k1", "k2", "k1_err", "k2_err",
                                                         "registered_ratio", "mean_reproj_error_px")},
             "static_mask": q.get("frames", {}).get("static_mask"),
             "poses": {k: q["poses"].get(k) for k in ("stopped_frames", "moving_frames", "num_keyframes", "mapper",
                                                      "rot_err_deg", "scale_error_pct", "remedy", "warnings")},
             "synthesis": q.get("synthesis", {}).get("frames_dropped")}
    report = {**res, "details": extra}
    save(report, out)
    if a.ablation:
        steps = {int(x) for x in a.steps.split(",")} if a.steps else set(range(len(ABLATION)))
        for i, (name, off) in enumerate(ABLATION.items()):
            if i not in steps:
                continue
            keys = {x.split("=")[0] for x in off}
            var_sets = [x for x in sets if x.split("=")[0] not in keys] + off
            var_ds, var_work = work / f"ablation{i}.zarr", work / f"ablation{i}.work"
            if not var_work.exists():   # the full run's caches: only what this step changes runs again
                shutil.copytree(work / "dashcam.zarr.work", var_work,
                                ignore=shutil.ignore_patterns("parts", "clouds-*", "*.lock"))
            var_cmd = generate_cmd(var_ds, var_sets, "--work", str(var_work))
            # reporting again: the generate time of the run that made the row
            was = old.get("ablation", {}).get(name, {})
            t, err = (was.get("generate_s"), was.get("stopped")) if var_ds.exists() or was.get("stopped") else \
                run_or_error(var_cmd)
            if err:                          # generate stopped: the row says why, no figures
                f, vq = {k: None for k in KEYS}, {"poses": {}}
            else:
                f, vq = figures(var_ds, rec)
            report.setdefault("ablation", {})[name] = {**f, "sets": off, "generate_s": round(t, 1) if t else None,
                                                       "mapper": vq["poses"].get("mapper"),
                                                       "warnings": vq["poses"].get("warnings"),
                                                       **({"stopped": err} if err else {})}
            print(name, json.dumps(f), flush=True)
            save(report, out)           # row by row: a stopped run keeps what it measured
    print(json.dumps(res, indent=2))


def same_recording(report: dict, details: dict) -> bool:
    d = report.get("details", {})
    return d.get("work") == details["work"] and d.get("frames") == details["frames"]


def save(report: dict, folder: Path) -> None:
    """FOLDER/dashcam.json and dashcam.md; from what is there of the same recording:
    ratio_on_lane as dashcam_closed_loop.py last wrote it and ablation rows another run
    (--steps) wrote (either may run at the same time)."""
    path = folder / "dashcam.json"
    now = json.loads(path.read_text()) if path.is_file() else {}
    if not same_recording(now, report["details"]):
        now = {}
    out = {**report, "ratio_on_lane": now.get("ratio_on_lane")}
    # the rows this run measured, and every other row as it is on disk (another --steps run's)
    mine, disk = report.get("ablation", {}), now.get("ablation", {})
    out["ablation"] = {k: mine.get(k) or disk.get(k) for k in ABLATION if k in mine or k in disk}
    if not out["ablation"]:
        del out["ablation"]
    if "ratio_on_lane" in now.get("details", {}):
        out["details"] = {**report["details"], "ratio_on_lane": now["details"]["ratio_on_lane"]}
    path.write_text(json.dumps(out, indent=2, default=float) + "\n")
    write_md(out, folder)


def _cell(v) -> str:
    if v is None:
        return "—"
    return str(v) if isinstance(v, int) else f"{v:.3g}"


def write_md(report: dict, folder: Path) -> None:
    """FOLDER/dashcam.md from dashcam.json (also called by dashcam_closed_loop.py)."""
    d = report["details"]
    rows = [("full handling", report)] + list(report.get("ablation", {}).items())
    table = "\n".join(f"| {name} | " + " | ".join(_cell(r.get(k)) for k in KEYS) + " |" for name, r in rows)
    cmds = d["commands"]
    abl = " --ablation" if report.get("ablation") else ""
    rol = d.get("ratio_on_lane")
    rol_note = (f"ratio_on_lane is the mean over {', '.join(rol['towns'])} and seeds "
                f"{', '.join(map(str, rol['seeds']))}, from `dashcam_closed_loop.md`; it was measured for "
                "the full handling only." if rol else "ratio_on_lane was not measured.")
    abl_rows = report.get("ablation", {})
    stopped = "".join(f"{name}: generate stopped after {r['generate_s']} s, with \"{r['stopped']}\" (no dataset). "
                      for name, r in abl_rows.items() if r.get("stopped"))
    not_run = [k for k in ABLATION if k not in abl_rows]
    runs_note = ("".join(f"{name}: {r['mapper']} mapper, generate {r['generate_s']} s. " for name, r in abl_rows.items()
                         if r.get("generate_s") and not r.get("stopped")) + stopped
                 + ("Not run: " + "; ".join(not_run) + " (`--steps`). " if abl_rows and not_run else ""))
    res = "" if folder.resolve() == (ROOT / "docs" / "results").resolve() else \
        f" --results {folder.resolve().relative_to(ROOT) if folder.resolve().is_relative_to(ROOT) else folder}"
    (folder / "dashcam.md").write_text(f"""# Dash-cam recording (issue 16)

Made by `OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 nice -n 10 python scripts/dashcam_results.py --work {d['work']}
--frames {d['frames']} --size {d['size'][0]}x{d['size'][1]} --depth-steps {d['depth_steps']}{abl}{res}`, which ran:

    {cmds['record']}
    {cmds['generate']}

Full handling: self-calibration, hood mask, keyframes by parallax with stops, exposure
compensation; no intrinsics.json, `--fov 100` as the guess. Each ablation row switches one
step off (the `--set` it names replaces the full run's) and generates again from a copy of
the full run's work folder, so only the stages that step changes run again.

| run | {' | '.join(KEYS)} |
|---|{'---|' * len(KEYS)}
{table}

{rol_note} {runs_note}Details (self-calibration, hood, stops, each run's settings): `dashcam.json`.
""")


if __name__ == "__main__":
    main()
