"""Traffic figures (issue 17) for docs/results/traffic.md / traffic.json.

Each step reads simulator recordings and merges its figures into the JSON file (--json,
default docs/results/traffic.json), so the steps can run one at a time:

    nice -n 10 .venv/bin/cloudaug sim record --out /tmp/trd/clutter01_t10 --town clutter01 --frames 300 --traffic 10
    nice -n 10 .venv/bin/cloudaug sim record --out /tmp/trd/clutter01_t0 --town clutter01 --frames 300
    nice -n 10 .venv/bin/python scripts/traffic_results.py ghosts /tmp/trd/clutter01_t10
    nice -n 10 .venv/bin/python scripts/traffic_results.py poses /tmp/trd/clutter01_t10 /tmp/trd/clutter01_t0
    nice -n 10 .venv/bin/python scripts/traffic_results.py depth /tmp/trd/clutter01_t10 --time-budget 1500 \
        [--automask off] [--dynamic-mask gt [--contact-weight W]]
    nice -n 10 .venv/bin/python scripts/traffic_results.py render /tmp/trd/clutter01_t10
    nice -n 10 .venv/bin/python scripts/traffic_results.py eval clutter01 town02
    nice -n 10 .venv/bin/python scripts/traffic_results.py moving /tmp/trd/clutter01_t10 --depth-model DEPTH_MODEL
    nice -n 10 .venv/bin/python scripts/traffic_results.py snap /tmp/trd/clutter01_t10 --depth-model DEPTH_MODEL
    .venv/bin/cloudaug experiment --config datasets/traffic.yaml --profile fast --only ours \
        --results docs/results/traffic_experiment_two_sided
    .venv/bin/cloudaug experiment --config datasets/traffic.yaml --profile fast --only ours \
        --set dataset.clouds.moving_frames=past --results docs/results/traffic_experiment_drop_moving
    .venv/bin/cloudaug experiment --config datasets/traffic.yaml --profile fast --only ours \
        --set dataset.clouds.drop_moving=false --set dataset.clouds.moving_frames=past \
        --results docs/results/traffic_experiment
    .venv/bin/python scripts/traffic_results.py summary /tmp/trd/clutter01_t10

ghosts: cloudaug.sim.ghosts over every 5th base frame from frame 10, GT poses and depth,
offsets +-2 m and the paper's 10 offsets in [-2, 2] m, per fill-in mode with and without
the dynamic-point test. poses: estimate_poses (pycolmap, default PosesConfig) on each
drive, ATE against gt/poses.txt. depth: the self-supervised trainer (default profile, GT
poses) on the drive, AbsRel within 20 m on all pixels and on vehicle pixels
(gt/instances > 0). render: ms per frame of the renderer with and without the traffic.
eval: the closed loop (20 starts x 135 frames) of the built-in drivers with and without
traffic (the argument names towns). moving: the moving-object filter's share of vehicle and
static pixels dropped (clouds.drop_moving), with earlier frames only and with later ones too
(clouds.moving_frames). snap: the network's depth with moving pixels snapped to the road
where they stand (cloudaug/depth/contact.py), under the simulator's and the detected mask.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODES = (("missing", "missing_static"), ("visible", "visible_static"), ("all", "all_static"))


def merge(path: Path, key: str, value) -> None:
    js = json.loads(path.read_text()) if path.is_file() else {}
    js[key] = value
    path.write_text(json.dumps(js, indent=2) + "\n")


def masked_absrel(pred: np.ndarray, gt: np.ndarray, m: np.ndarray) -> float | None:
    """AbsRel pooled over the pixels of mask m (all frames together); None for an empty mask."""
    return float(np.mean(np.abs(pred[m] - gt[m]) / gt[m])) if m.any() else None


def cmd_ghosts(args) -> dict:
    from cloudaug.clouds import frame_cloud
    from cloudaug.config import CloudsConfig, TrajectoriesConfig
    from cloudaug.sim.ghosts import ghost_stats, load_drive, reference_ghosts
    d = load_drive(args.drives[0])
    ccfg = CloudsConfig()
    clouds = [frame_cloud(dep, rgb, d.camera, ccfg) for dep, rgb in zip(d.depth, d.rgb)]
    bases = list(range(10, len(d.T_wc), 5))
    out = {"drive": str(args.drives[0]), "bases": len(bases), "by_offsets": {}}
    for label, offs in (("pm2", (-2.0, 2.0)), ("paper10", tuple(TrajectoriesConfig().offset_list()))):
        base_only = ghost_stats(d, "none", offs, bases=bases, clouds=clouds)
        rows = {}
        for off_mode, on_mode in MODES:
            if label == "paper10" and off_mode not in args.paper10_modes.split(","):
                continue
            for m in (off_mode, on_mode):
                r = ghost_stats(d, m, offs, bases=bases, clouds=clouds)
                filled = r["points"] - base_only["points"]
                r["filled_points"] = filled
                r["ghost_pct_of_filled"] = 100.0 * r["ghosts"] / max(filled, 1)
                rows[m] = r
                print(label, m, r["points"], filled, r["ghosts"], f"{r['ghost_pct']:.3f} %", flush=True)
        out["by_offsets"][label] = {"offsets": list(offs), "base_only_points": base_only["points"], "modes": rows}
    out["reference_false_alarm_pct"] = reference_ghosts(d, bases, clouds=clouds)
    out["vehicle_point_pct"] = 100.0 * float(np.mean([(d.instances[b][d.depth[b] > 0] > 0).mean() for b in bases]))
    return out


def cmd_poses(args) -> dict:
    from cloudaug import CloudaugError
    from cloudaug.config import FramesConfig, PosesConfig
    from cloudaug.io.frames import load_sequence
    from cloudaug.poses import estimate_poses
    out = {}
    for drive in args.drives:
        drive = Path(drive)
        t = time.perf_counter()
        seq = load_sequence(drive, FramesConfig())
        work = Path(args.work) / (drive.name + ".poses")
        try:
            res = estimate_poses(seq, PosesConfig(), work, progress=False)
            q = res.quality
            gt = q.get("gt", {})
            row = {k: gt.get(k) for k in ("ate_m", "ate_pct_of_path", "rot_err_deg", "scale_error_pct", "path_length_m")}
            row.update(registered_ratio=q.get("registered_ratio"), mapper=q.get("mapper"), warnings=q.get("warnings"))
        except CloudaugError as e:
            row = {"error": str(e)}
        row["seconds"] = round(time.perf_counter() - t, 1)
        print(drive.name, row, flush=True)
        out[drive.name] = row
    return out


def detected_moving(d, depth_model: str | None) -> np.ndarray:
    """(F,H,W) bool: the two-sided moving-object filter (earlier and later frames, GT poses)
    on the depth of a first self-supervised network trained on the drive."""
    from cloudaug.depth import DepthModel
    from cloudaug.moving import drive_masks
    if not depth_model:
        raise SystemExit("--dynamic-mask detected needs --depth-model (the first network)")
    depth = DepthModel.load(depth_model).predict_batch(np.stack(d.rgb), out_size=(d.camera.width, d.camera.height))
    return np.stack(list(drive_masks(depth, d.T_wc, d.camera, future=True)))


def cmd_depth(args) -> dict:
    from cloudaug.depth.train import get_profile, train_depth
    from cloudaug.sim.ghosts import load_drive
    drive = Path(args.drives[0])
    d = load_drive(drive)
    prof = get_profile(args.profile, steps=args.steps)
    automask = args.automask == "on"
    work = Path(args.work) / f"{drive.name}.depth_{args.profile}_{args.automask}_{args.dynamic_mask}_{args.contact_weight}"
    t = time.perf_counter()
    kw: dict = {} if automask else {"automask": False}     # the trainer auto-masks by default
    if args.dynamic_mask == "gt":         # the oracle: the simulator's moving-vehicle pixels
        kw["dynamic_mask"] = d.instances > 0
    elif args.dynamic_mask == "detected":   # what the pipeline could do: the moving-object filter
        kw["dynamic_mask"] = detected_moving(d, args.depth_model)   # on a first network's depth
    if "dynamic_mask" in kw:
        kw["contact_weight"] = args.contact_weight
    res = train_depth(np.stack(d.rgb), d.T_wc, d.camera, prof, work, seed=0, progress=False,
                      time_budget_s=args.time_budget, **kw)
    pred = res.model.predict_batch(np.stack(d.rgb), out_size=(d.camera.width, d.camera.height))
    gt = d.depth
    valid = (gt > 0) & (gt <= 20.0)
    veh = valid & (d.instances > 0)
    stat = valid & (d.instances == 0)

    def absrel(m):
        return masked_absrel(pred, gt, m)

    # per-frame median scaling is NOT applied: the poses are metric, so is the depth
    row = {"profile": prof.name, "steps": res.info.get("steps"), "automask": automask,
           "dynamic_mask": args.dynamic_mask, "contact_weight": args.contact_weight, "absrel_all_20m": absrel(valid),
           "absrel_static_20m": absrel(stat), "absrel_vehicles_20m": absrel(veh),
           "vehicle_pixels_20m": int(veh.sum()), "train_s": round(time.perf_counter() - t, 1),
           "used_pixel_fraction": res.info.get("used_pixel_fraction")}
    # vehicles that move with the camera (same speed as the ego, in its lane) separately
    if d.traffic is not None:
        same = [v["id"] for v in d.traffic["vehicles"] if abs(v["v_desired"] - 5.0) < 1e-9]
        ms = valid & np.isin(d.instances, same)
        row["absrel_same_speed_vehicles_20m"] = absrel(ms)
        row["same_speed_vehicle_pixels_20m"] = int(ms.sum())
    print(row, flush=True)
    return row


def cmd_render(args) -> dict:
    import json as _json

    from cloudaug.sim import Renderer
    from cloudaug.sim.ghosts import load_drive
    from cloudaug.sim.traffic import boxes_from_record
    d = load_drive(args.drives[0], frames=60)
    ren = Renderer(d.town, d.camera, threads=1)
    meta = _json.loads((Path(args.drives[0]) / "gt" / "traffic.json").read_text())
    t_static, t_traffic = [], []
    for f in range(len(d.T_wc)):
        boxes = boxes_from_record(meta, f)
        t = time.process_time()
        ren.render(d.T_wc[f])
        t_static.append(time.process_time() - t)
        t = time.process_time()
        ren.render_traffic(d.T_wc[f], boxes)
        t_traffic.append(time.process_time() - t)
    row = {"frames": len(t_static), "vehicles": len(meta["vehicles"]), "static_cpu_ms": 1e3 * float(np.median(t_static)),
           "traffic_cpu_ms": 1e3 * float(np.median(t_traffic)), "threads": 1}
    print(row, flush=True)
    return row


def cmd_eval(args) -> dict:
    """Closed loop with traffic for the built-in drivers (no trained policy: see traffic.md)."""
    from cloudaug.sim import evaluate
    out = {}
    for town in args.drives:                 # here: town names
        for pol in ("expert", "expert:tour_cw", "straight"):
            for n in (0, args.traffic):
                r = evaluate(pol, town=town, traffic=n, keep_paths=False)
                row = {"ratio_on_lane": r["ratio_on_lane"], "collisions": sum(e["collision"] for e in r["episodes"]),
                       "traffic_collisions": sum(bool(e.get("collision_vehicle")) for e in r["episodes"]),
                       "episodes": len(r["episodes"])}
                out[f"{town}|{pol}|traffic={n}"] = row
                print(town, pol, n, row, flush=True)
    return out


def cmd_moving(args) -> dict:
    """The moving-object filter (cloudaug/moving.py, earlier frames only, GT poses) against the
    simulator's vehicle masks, on every frame, with GT depth and with a self-supervised depth
    network's (--depth-model): the share of moving-vehicle pixels within 20 m it drops, and
    of static pixels within 20 m."""
    from cloudaug.sim.ghosts import load_drive, moving_filter_stats
    d = load_drive(args.drives[0])
    sources = {"gt": d.depth}
    if args.depth_model:
        from cloudaug.depth import DepthModel
        sources["selfsup"] = DepthModel.load(args.depth_model).predict_batch(
            np.stack(d.rgb), out_size=(d.camera.width, d.camera.height))
    out: dict = {"drive": str(args.drives[0]), "frames": len(d.rgb), "depth_model": args.depth_model}
    for name, depth in sources.items():
        out[name] = moving_filter_stats(d, depth)
        print(name, out[name], flush=True)
        # the two-sided test generation may use (clouds.moving_frames: past_and_future)
        out[f"{name}_past_and_future"] = moving_filter_stats(d, depth, future=True)
        print(f"{name}_past_and_future", out[f"{name}_past_and_future"], flush=True)
    return out


def cmd_snap(args) -> dict:
    """A depth network's vehicles snapped to where they stand (cloudaug.depth.contact.snap_to_road)
    under the simulator's vehicle mask (an oracle) and under the two-sided moving-object filter
    run on the network's own depth: AbsRel within 20 m on vehicle and static pixels."""
    from cloudaug.depth import DepthModel
    from cloudaug.depth.contact import snap_to_road
    from cloudaug.depth.train import contact_rows
    from cloudaug.sim.ghosts import load_drive
    if not args.depth_model:
        raise SystemExit("snap needs --depth-model")
    d = load_drive(args.drives[0])
    pred = DepthModel.load(args.depth_model).predict_batch(np.stack(d.rgb), out_size=(d.camera.width, d.camera.height))
    gt = d.depth
    valid = (gt > 0) & (gt <= 20.0)
    veh, stat = valid & (d.instances > 0), valid & (d.instances == 0)

    def absrel(p, m):
        a = masked_absrel(p, gt, m)
        return None if a is None else round(a, 4)

    out: dict = {"drive": str(args.drives[0]), "depth_model": args.depth_model,
                 "network": {"vehicles": absrel(pred, veh), "static": absrel(pred, stat), "all": absrel(pred, valid)}}
    masks = {"gt": d.instances > 0, "detected": detected_moving(d, args.depth_model)}
    for name, mask in masks.items():
        snapped = np.stack([snap_to_road(p, m, d.camera) for p, m in zip(pred, mask)])
        out[f"snapped_{name}_mask"] = {"vehicles": absrel(snapped, veh), "static": absrel(snapped, stat),
                                       "all": absrel(snapped, valid), "changed_pixel_fraction_20m":
                                       round(float((snapped != pred)[valid].mean()), 4)}
        print(name, out[f"snapped_{name}_mask"], flush=True)
    # vehicle pixels whose run of mask reaches the image's bottom have no contact in view
    no_contact = veh & (contact_rows(d.instances > 0) < 0)
    out["vehicle_pixels_without_contact_in_view"] = round(float(no_contact[veh].mean()), 4)
    if no_contact.any():
        out["without_contact_true_depth_quartiles_m"] = np.round(np.percentile(gt[no_contact], [25, 50, 75]), 2).tolist()
        out["without_contact_median_network_over_true"] = round(float(np.median(pred[no_contact] / gt[no_contact])), 3)
        out["without_contact_instances"] = np.unique(d.instances[no_contact]).tolist()
    return out


def cmd_summary(args) -> None:
    """The issue's four keys at the top level of the JSON, from the steps' figures."""
    path = Path(args.json)
    js = json.loads(path.read_text())
    ghosts = js.get("ghosts", {}).get("by_offsets", {}).get("pm2", {}).get("modes", {})
    poses = js.get("poses", {})
    depth = js.get("depth_default_automask_on", {})
    js["ate_pct_of_path"] = poses.get(Path(args.drives[0]).name, {}).get("ate_pct_of_path")
    js["depth_absrel_vehicles"] = depth.get("absrel_vehicles_20m")
    js["ghost_points_pct"] = ghosts.get("missing_static", {}).get("ghost_pct")
    js["ghost_points_pct_handling_off"] = ghosts.get("missing", {}).get("ghost_pct")
    # ours in the closed loop with traffic: `cloudaug experiment --config datasets/traffic.yaml
    # --only ours` (trained on a clutter01 drive with 10 vehicles; generation's filter two-sided; 30 epochs)
    # with and without the moving-object filter, its clutter01 cell: the town01 with
    # parked cars and moving vehicles
    for key, exp in (("ratio_on_lane", Path(args.experiment)),
                     ("ratio_on_lane_moving_filter_off", Path(args.experiment_filter_off))):
        cell = (json.loads(exp.read_text())["configs"]["ours"].get("town01:clutter=2", {}).get("selfsup")
                if exp.is_file() else None)
        js[key] = cell["mean"] if cell else None
        js[f"{key}_ci95"] = cell["ci95"] if cell else None
    path.write_text(json.dumps(js, indent=2) + "\n")
    print({k: js[k] for k in ("ate_pct_of_path", "depth_absrel_vehicles", "ghost_points_pct",
                              "ghost_points_pct_handling_off", "ratio_on_lane", "ratio_on_lane_moving_filter_off")})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("step", choices=["ghosts", "poses", "depth", "render", "eval", "moving", "snap", "summary"])
    ap.add_argument("drives", nargs="+")
    ap.add_argument("--json", default=str(ROOT / "docs" / "results" / "traffic.json"))
    ap.add_argument("--experiment", default=str(ROOT / "docs" / "results" / "traffic_experiment_30_epochs"
                                                / "experiment.json"),
                    help="summary: the traffic experiment's results (ratio_on_lane)")
    ap.add_argument("--experiment-filter-off", default=str(ROOT / "docs" / "results" / "traffic_experiment"
                                                           / "experiment.json"),
                    help="summary: the same without the moving-object filter (ratio_on_lane_moving_filter_off)")
    ap.add_argument("--work", default="/tmp/trd/work")
    ap.add_argument("--profile", default="default")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--automask", choices=["on", "off"], default="on")
    ap.add_argument("--dynamic-mask", choices=["none", "gt", "detected"], default="none",
                    help="depth: pixels kept out of the photometric loss (gt: the simulator's vehicles, an "
                         "oracle; detected: the two-sided moving-object filter on --depth-model's depth)")
    ap.add_argument("--contact-weight", type=float, default=0.0,
                    help="depth: weight of the ground-contact term on the dynamic pixels (with --dynamic-mask)")
    ap.add_argument("--traffic", type=int, default=10, help="eval: vehicles per episode")
    ap.add_argument("--depth-model", default=None,
                    help="moving, snap, depth --dynamic-mask detected: a self-supervised depth network of the drive")
    ap.add_argument("--time-budget", type=float, default=None, help="depth: stop training after this many seconds")
    ap.add_argument("--paper10-modes", default="missing", help="ghosts: fill-in modes (off variants) for the 10 offsets")
    args = ap.parse_args()
    if args.step == "summary":
        cmd_summary(args)
        return
    t = time.time()
    res = {"ghosts": cmd_ghosts, "poses": cmd_poses, "depth": cmd_depth, "render": cmd_render,
           "eval": cmd_eval, "moving": cmd_moving, "snap": cmd_snap}[args.step](args)
    key = args.step if args.step != "depth" else f"depth_{args.profile}_automask_{args.automask}" + (
        f"_dynamic_mask_{args.dynamic_mask}" if args.dynamic_mask != "none" else "") + (
        f"_contact_{args.contact_weight:g}" if args.contact_weight > 0 else "")
    if isinstance(res, dict):
        res["wall_s"] = round(time.time() - t, 1)
    merge(Path(args.json), key, res)


if __name__ == "__main__":
    main()
