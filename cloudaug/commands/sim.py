"""`cloudaug sim record` and `cloudaug sim eval`: the built-in driving simulator."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from cloudaug import CloudaugError


TOWN_HELP = ("town01 | town02 | clutter01 | seed:N (a generated town), optionally with :clutter=0|1|2; "
             "see docs/simulator.md")


def _town_choice(name: str):
    from cloudaug.sim import build_town
    return build_town(name)          # UnknownTownError is a CloudaugError -> "error: ..." exit 2


@click.group(name="sim")
def sim() -> None:
    """Built-in driving simulator: record drives, evaluate policies closed loop."""


@sim.command("record")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output folder (input layout + gt/).")
@click.option("--town", default="town01", show_default=True, help=TOWN_HELP)
@click.option("--route", default=None,
              help="tour (default where the town has junctions) | tour_cw | loop_ccw (default otherwise) | "
                   "loop_cw, optionally NAME@START_METRES.")
@click.option("--start", type=float, default=None,
              help="Start arc length along the route (m); default: the town's record start.")
@click.option("--frames", type=int, default=None,
              help="Frames to record [default: 300 at dt = 0.1 s; dash-cam: 600 at its fps].")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the injected steering noise.")
@click.option("--noise", type=float, default=0.0, show_default=True,
              help="Inject steering perturbations up to NOISE x max steering "
                   "(the expert corrects; its command is recorded).")
@click.option("--depth-format", type=click.Choice(["npy", "png16"]), default="npy", show_default=True)
@click.option("--image-format", type=click.Choice(["png", "jpg"]), default="png", show_default=True)
@click.option("--supersample", type=int, default=1, show_default=True, help="s x s rays per pixel for RGB.")
@click.option("--overwrite", is_flag=True, help="Replace the frames of an existing recording.")
@click.option("--traffic", type=int, default=0, show_default=True,
              help="Moving vehicles (ahead and oncoming; docs/simulator.md); adds gt/instances, gt/traffic.json.")
@click.option("--camera", type=click.Choice(["pinhole", "dashcam", "dashcam-fisheye"]), default="pinhole",
              show_default=True,
              help="dashcam: a distorting wide lens, hood, exposure drift, noise, blur, a full stop, 30 fps, "
                   "written as DIR/drive.mp4 (H.264) with ground truth under gt/ (docs/simulator.md).")
@click.option("--dashcam-config", type=click.Path(dir_okay=False), default=None,
              help="YAML of DashcamConfig fields (cloudaug/sim/dashcam.py) for --camera dashcam.")
def record_cmd(out, town, route, start, frames, seed, noise, depth_format, image_format, supersample, overwrite,
               traffic, camera, dashcam_config):
    """Let the expert drive a route and write frames, intrinsics, timestamps and ground truth."""
    from cloudaug.sim import record_drive
    t = _town_choice(town)
    if camera != "pinhole":
        from cloudaug.sim.dashcam import load_dashcam_config, record_dashcam
        if traffic:
            raise CloudaugError("--traffic is not available with --camera dashcam")
        cfg = load_dashcam_config(dashcam_config, **({"lens": "fisheye"} if camera == "dashcam-fisheye" else {}))
        n = 600 if frames is None else frames
        path = record_dashcam(out, town=t, frames=n, seed=seed, noise=noise, route=route, start=start, config=cfg,
                              overwrite=overwrite, progress=True)
        meta = json.loads((path / "gt" / "sim.json").read_text())
        click.echo(f"recorded {n} dash-cam frames ({cfg.width}x{cfg.height}, {cfg.fps:g} fps, {cfg.lens} lens) of "
                   f"{t.name}/{meta['route']} (start {meta['start_s']:.1f} m, stop at frames {meta['stop_frames']}) "
                   f"to {path / meta['video']} in {meta['seconds']:.1f} s")
        return
    if dashcam_config:
        raise CloudaugError("--dashcam-config needs --camera dashcam")
    frames = 300 if frames is None else frames
    if supersample < 1:
        raise CloudaugError(f"--supersample must be at least 1, got {supersample}")
    path = record_drive(out, town=t, frames=frames, seed=seed, noise=noise, route=route, start=start,
                        depth_format=depth_format, image_format=image_format, supersample=supersample,
                        overwrite=overwrite, progress=True, traffic=traffic)
    meta = json.loads((path / "gt" / "sim.json").read_text())
    click.echo(f"recorded {frames} frames of {t.name}/{meta['route']} (start {meta['start_s']:.1f} m) "
               f"to {path} in {meta['seconds']:.1f} s")


def _load_policy(spec: str, depth: str, depth_model: str | None):
    if spec in ("expert", "straight") or spec.startswith("expert:"):
        return spec                  # evaluate() checks the route of expert:ROUTE
    p = Path(spec)
    if p.suffix != ".pt":
        raise CloudaugError(f"POLICY must be 'expert', 'expert:ROUTE', 'straight' or a trained model file (.pt), "
                            f"got {spec!r}")
    if not p.is_file():
        raise CloudaugError(f"model file not found: {spec}")
    try:
        from cloudaug.model import load_policy
    except ImportError as e:
        raise CloudaugError(f"evaluating a trained model needs cloudaug.model.load_policy, which is not "
                            f"available in this build ({e})") from None
    kw: dict[str, Any] = {"depth": depth}
    if depth_model:
        kw["depth_model"] = depth_model
    return load_policy(p, **kw)


def _dashcam_eval(town, pol, spec: str, camera: str, config_file, lens_file, hood_file, seed: int):
    """(policy, evaluate keywords) for --camera dashcam: a trained model is wrapped in a
    DashcamPolicy (undistort with the dataset's lens, no depth on the hood)."""
    import cv2

    from cloudaug.sim.dashcam import (DashcamPolicy, DashcamView, dataset_lens, dataset_static_mask,
                                      load_dashcam_config)
    cfg = load_dashcam_config(config_file, **({"lens": "fisheye"} if camera == "dashcam-fisheye" else {}))
    kw: dict = {"params": cfg.vehicle()}
    if isinstance(pol, str):                  # a scripted driver: only the dynamics change
        return pol, kw
    view = DashcamView(town, cfg, seed=seed)
    from cloudaug.io.calibration import Lens, read_calibration
    from cloudaug.model.checkpoint import load_checkpoint
    try:
        ds = (load_checkpoint(Path(spec)).get("dataset") or {}).get("path")
    except (CloudaugError, TypeError, KeyError):
        ds = None
    ds = ds if ds and Path(ds).exists() else None
    lens: Lens | None = None
    if lens_file:
        lens = read_calibration(lens_file)
    else:
        lens = dataset_lens(ds) if ds else None
        if lens is None:
            raise CloudaugError(f"{spec}: its dataset's quality report holds no lens (or the dataset is gone); "
                                "pass --lens CALIBRATION_FILE")
    # the hood: --hood, else the static region the dataset's clouds left out, else the simulator's
    hood = dataset_static_mask(ds) if ds else None
    if hood_file:
        m = cv2.imread(str(hood_file), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise CloudaugError(f"{hood_file}: cannot read the hood mask (PNG)")
        hood = m > 0
    if hood is None:
        hood = view.mask
    kw["view"] = view
    return DashcamPolicy(pol, lens, view.cameras.pinhole, hood), kw


@sim.command("eval")
@click.argument("policy")
@click.option("--town", default="town01", show_default=True, help=TOWN_HELP)
@click.option("--episodes", type=int, default=None, help="Episodes (default: one per fixed start of the town).")
@click.option("--frames", type=int, default=None,
              help="Frames per episode [default: 135 at dt = 0.1 s; dash-cam: 13.5 s at its fps].")
@click.option("--noise", type=float, default=0.0, show_default=True,
              help="Add U(-NOISE, NOISE) x max steering to every command.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--depth", type=click.Choice(["gt", "selfsup", "auto"]), default="gt", show_default=True,
              help="Depth a trained model sees: the simulator's ground truth or a self-supervised network.")
@click.option("--depth-model", type=click.Path(dir_okay=False), default=None, help="Depth network for --depth selfsup.")
@click.option("--json", "as_json", is_flag=True, help="Print {'ratio_on_lane': mean, 'episodes': [...]} as JSON.")
@click.option("--plot", type=click.Path(dir_okay=False), default=None, help="Draw the BEV paths over the road map (PNG).")
@click.option("--traffic", type=int, default=0, show_default=True,
              help="Moving vehicles per episode; touching one is a collision that ends the episode.")
@click.option("--camera", type=click.Choice(["pinhole", "dashcam", "dashcam-fisheye"]), default="pinhole",
              show_default=True, help="dashcam: the policy drives from dash-cam frames (distorted, hood, exposure, "
                                      "noise, blur) at the dash-cam's fps and cruise speed, undistorting them itself.")
@click.option("--dashcam-config", type=click.Path(dir_okay=False), default=None,
              help="YAML of DashcamConfig fields for --camera dashcam.")
@click.option("--lens", type=click.Path(dir_okay=False), default=None,
              help="Calibration file the model undistorts dash-cam frames with [default: the lens in its dataset's "
                   "quality report].")
@click.option("--hood-mask", type=click.Path(dir_okay=False), default=None,
              help="PNG mask (non-zero = hood) of the dash-cam frames the model ignores [default: the static "
                   "region of the model's dataset (frames.mask), else the camera's hood].")
@click.option("--steering", type=click.Choice(["dataset", "vehicle"]), default=None,
              help="How a PointNet model turns its Δx into a steering angle: atan(W·κ) for the simulated car "
                   "(its wheelbase W, camera position and limit; κ = 2Δx/(L² + 2aL), docs/model.md), or the "
                   "dataset's atan(α·Δx) [default: vehicle for a PointNet model; other policies steer directly].")
def eval_cmd(policy, town, episodes, frames, noise, seed, depth, depth_model, as_json, plot, traffic, camera,
             dashcam_config, lens, hood_mask, steering):
    """Run POLICY (expert | expert:ROUTE | straight | MODEL.pt) closed loop; report the ratio on lane
    (on lane: inside any lane of the town in its legal direction, or a junction area)."""
    from cloudaug.sim import evaluate, plot_eval
    t = _town_choice(town)
    pol = _load_policy(policy, depth, depth_model)
    kw: dict = {}
    if camera != "pinhole":
        if traffic:
            raise CloudaugError("--traffic is not available with --camera dashcam")
        pol, kw = _dashcam_eval(t, pol, policy, camera, dashcam_config, lens, hood_mask, seed)
        frames = int(round(13.5 * kw["params"].dt ** -1)) if frames is None else frames
    elif dashcam_config or lens or hood_mask:
        raise CloudaugError("--dashcam-config, --lens and --hood-mask need --camera dashcam")
    frames = 135 if frames is None else frames
    from cloudaug.sim.vehicle import VehicleParams, has_dx_output, steer_for_vehicle
    gain = None                                    # a policy that steers directly has none
    if steering != "dataset":
        if steer_for_vehicle(pol, kw.get("params") or VehicleParams()):
            gain = "vehicle"
        elif steering == "vehicle":
            raise CloudaugError(f"--steering vehicle needs a PointNet model (a Δx output), not {policy}")
    elif has_dx_output(pol):
        gain = "dataset"
    res = evaluate(pol, town=t, episodes=episodes, frames=frames, noise=noise, seed=seed, traffic=traffic, **kw)
    res["policy"], res["steering"] = policy, gain
    if plot:
        plot_eval(res, t, plot)
    if as_json:
        out = dict(res)
        out["episodes"] = [{k: v for k, v in e.items() if k != "path"} for e in res["episodes"]]
        click.echo(json.dumps(out, indent=2))
        return
    click.echo(f"{t.name}  policy={policy}  frames={frames}  noise={noise}  seed={seed}")
    click.echo(f"{'ep':>3} {'route':<9} {'start_m':>8} {'on_lane':>8} {'ratio':>6} {'left_at_m':>9}  collision")
    for e in res["episodes"]:
        col = f"frame {e['collision_frame']}" if e["collision"] else "-"
        off = "-" if e["first_off_s"] is None else f"{e['first_off_s']:.1f}"
        click.echo(f"{e['episode']:>3} {e['route']:<9} {e['start_s']:>8.1f} {e['on_lane_frames']:>8d} "
                   f"{e['ratio_on_lane']:>6.3f} {off:>9}  {col}")
    click.echo(f"ratio on lane: {res['ratio_on_lane']:.4f}")
    if plot:
        click.echo(f"plot: {plot}")
