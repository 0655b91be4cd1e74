#!/usr/bin/env python
"""Self-calibration with nothing known of the focal length (issue 16): the focal sweep of
cloudaug/poses/selfcal.py, then the full self-calibration, on a dash-cam recording
→ docs/results/selfcal_no_fov.json.

    OMP_NUM_THREADS=1 python scripts/selfcal_no_fov.py /tmp/dashcam/rec/drive.mp4 --work /tmp/selfcal_no_fov

The recording is the one of scripts/dashcam_results.py (`cloudaug sim record --camera dashcam`);
the frames load at 640x360 with the automatic hood mask and keyframes by parallax, as there,
but with no --fov: the provisional camera is generate's (pipeline.PROVISIONAL_FOV_DEG).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from cloudaug.config import load_config
from cloudaug.io.hood import static_mask
from cloudaug.pipeline import _load_frames
from cloudaug.poses.selfcal import compare_with_gt, estimate_lens

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("drive", type=Path)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--size", default="640x360")
    a = ap.parse_args()
    w, h = (int(x) for x in a.size.split("x"))
    cfg = load_config(values={"frames.width": w, "frames.height": h, "poses.self_calibrate": True,
                              "poses.keyframe_min_parallax_px": 1, "poses.num_threads": 1})
    seq = _load_frames(a.drive, cfg)
    assert seq.focal_unknown, "the recording has a calibration file beside it"
    seq.static_mask, _ = static_mask(seq, "auto")
    t = time.perf_counter()
    lens, info = estimate_lens(seq, cfg.poses, a.work, progress=True)
    info.pop("lens", None)
    res = {"drive": str(a.drive), "size": [w, h], "seconds": round(time.perf_counter() - t, 1), **info,
           **{k: v for k, v in compare_with_gt(seq, lens).items() if k != "gt_path"},
           "command": f"OMP_NUM_THREADS=1 python scripts/selfcal_no_fov.py {a.drive} --work {a.work}"}
    (ROOT / "docs" / "results" / "selfcal_no_fov.json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    print(json.dumps({k: res[k] for k in ("focal_err_pct", "line_rms_px", "registered_ratio", "seconds")}))


if __name__ == "__main__":
    main()
