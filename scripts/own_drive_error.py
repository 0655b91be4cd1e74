#!/usr/bin/env python
"""A PointNet's Δx error on its own training drive: is a lean seen elsewhere already there?
(issue 12: the town01 models lean left on routes they were not trained on)

    python scripts/own_drive_error.py MODEL.pt --frames DRIVE/frames [--every 3] [--json OUT]

Reads the model's dataset (the path in its checkpoint). Every EVERY-th base frame: the
model's Δx minus the label on the dataset's own clouds, per lateral offset (heading
perturbations left out); and for the reference samples (offset 0) the same with the cloud
the `Steerer` builds from the drive's recorded frame (self-supervised depth from the
dataset's depth network), which tells a preprocessing mismatch between training and the
closed loop from a lean the net learned. Straights: |label| <= 0.3 m.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from cloudaug.data import open_dataset
from cloudaug.model.checkpoint import load_checkpoint
from cloudaug.model.steerer import Steerer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--frames", type=Path, required=True, help="the training drive's frames folder (NNNNNN.png)")
    ap.add_argument("--every", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ck = load_checkpoint(a.model)
    with open_dataset(ck["dataset"]["path"]) as r:
        st = Steerer.from_checkpoint(ck, depth_model=r.meta.depth_model_path, depth="selfsup", output="dx")
        fr, yaw, dx, off = (np.asarray(r[f"samples/{k}"]) for k in ("frame", "yaw", "dx", "offset"))
        sel = np.flatnonzero(np.isin(fr, np.unique(fr)[::a.every]) & (yaw == 0))
        err = np.array([st.predict_dx(p) for p in r.points_batch(sel)]) - dx[sel]
        T_wc = np.asarray(r["frames/T_wc"])
    out: dict = {"model": str(a.model), "base_frames": int(len(np.unique(fr[sel]))), "per_offset": {}}
    for o in np.unique(off[sel]):
        m = off[sel] == o
        out["per_offset"][f"{o:+.2f}"] = {"samples": int(m.sum()), "mean_error": float(err[m].mean()),
                                         "mae": float(np.abs(err[m]).mean())}
    at_ref = off[sel] == 0
    ref = sel[at_ref]
    straight = np.abs(dx[ref]) <= 0.3
    # a model whose clouds drop moving objects judges each frame by the ones before it:
    # then the Steerer sees every frame in driving order, with the dataset's poses
    wanted = {int(fr[j]): j for j in ref}
    order = range(max(wanted) + 1) if st.clouds_cfg.drop_moving else sorted(wanted)
    from_frames = []
    for f in order:
        path = a.frames / f"{f:06d}.png"
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise SystemExit(f"error: {path}: cannot read the frame")
        pred = st(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), T_wc=T_wc[f])
        if f in wanted:
            from_frames.append(pred - dx[wanted[f]])
    e_ds, e_fr = err[at_ref], np.array(from_frames)
    out["reference"] = {"straight_frames": int(straight.sum()),
                        "dataset_cloud": {"mean_error": float(e_ds.mean()), "straight": float(e_ds[straight].mean())},
                        "cloud_from_frame": {"mean_error": float(e_fr.mean()), "straight": float(e_fr[straight].mean())}}
    text = json.dumps(out, indent=2)
    if a.json:
        a.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
