"""Recorded drives (the input layout of docs/user_guide.md plus ground truth) and closed-loop evaluation."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from cloudaug import CloudaugError
from cloudaug.geometry import Camera
from cloudaug.sim.render import DEFAULT_CAMERA, Renderer
from cloudaug.sim.town import Town, build_town
from cloudaug.sim.vehicle import PurePursuit, RouteJoiner, Vehicle, VehicleParams

DEPTH_FORMATS = ("npy", "png16")
IMAGE_FORMATS = ("png", "jpg")
PNG16_MAX_M = 65.535         # beyond this a png16 depth pixel is written as 0 (invalid)


def _town(town: str | Town, seed: int = 0) -> Town:
    return town if isinstance(town, Town) else build_town(town, seed)


def _parse_route(town: Town, route: str | None, start: float | None) -> tuple[str, float]:
    """`route` is NAME or NAME@START_M; default the town's record route (the tour where the
    town has junctions, else loop_ccw) from its record start."""
    name, s = town.default_record_route(), None
    if route:
        name, _, rest = route.partition("@")
        if rest:
            try:
                s = float(rest)
            except ValueError:
                raise CloudaugError(f"bad route {route!r}: expected NAME or NAME@START_METRES") from None
    town.route(name)
    if start is not None:
        s = float(start)
    if s is None:
        s = town.default_record_start(name)
    return name, s


class SteeringNoise:
    """Codevilla-style noise injection: occasional triangular steering perturbations.

    An event starts with probability `rate` per step when none is active, lasts 0.5-1.5 s
    and peaks at +-amp * U(0.5, 1) * max_steer; the expert keeps correcting throughout.
    """

    def __init__(self, amp: float, max_steer: float, dt: float, rng: np.random.Generator, rate: float = 0.06):
        self.amp, self.max_steer, self.dt, self.rng, self.rate = amp, max_steer, dt, rng, rate
        self.left = 0
        self.profile = np.zeros(0)

    def __call__(self) -> float:
        if self.amp <= 0:
            return 0.0
        if self.left == 0 and self.rng.random() < self.rate:
            n = int(self.rng.integers(int(0.5 / self.dt), int(1.5 / self.dt) + 1))
            peak = self.amp * self.max_steer * self.rng.uniform(0.5, 1.0) * self.rng.choice([-1.0, 1.0])
            self.profile = peak * (1.0 - np.abs(np.linspace(-1.0, 1.0, n + 2)[1:-1]))
            self.left = n
        if self.left == 0:
            return 0.0
        v = float(self.profile[len(self.profile) - self.left])
        self.left -= 1
        return v


def _make_out_dirs(out_dir: str | Path, *subdirs: str) -> Path:
    """--out with its subfolders, checked writable (one clear error, not a traceback later)."""
    out = Path(out_dir)
    try:
        for d in subdirs:
            (out / d).mkdir(parents=True, exist_ok=True)
        probe = out / ".cloudaug_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise CloudaugError(f"cannot write to --out {out}: {e.strerror or e}") from None
    return out


def _prepare_out(out_dir: str | Path, overwrite: bool) -> Path:
    out = _make_out_dirs(out_dir, "frames", "gt/depth")
    if not overwrite and any((out / "frames").iterdir()):
        raise CloudaugError(f"{out}/frames is not empty; choose another --out or pass --overwrite")
    if overwrite:
        for d in (out / "frames", out / "gt" / "depth"):
            for f in d.iterdir():
                if f.suffix.lower() in (".png", ".jpg", ".npy"):
                    f.unlink()
    return out


def _write_kitti(path: Path, T: np.ndarray) -> None:
    try:
        from cloudaug.io.posefiles import write_kitti
    except ImportError:
        np.savetxt(path, np.asarray(T)[:, :3, :4].reshape(-1, 12), fmt="%.9g")
        return
    write_kitti(path, T)


def record_drive(out_dir: str | Path, town: str | Town = "town01", frames: int = 300, seed: int = 0,
                 noise: float = 0.0, route: str | None = None, depth_format: str = "npy",
                 start: float | None = None, image_format: str = "png", camera: Camera | None = None,
                 params: VehicleParams | None = None, supersample: int = 1, overwrite: bool = False,
                 threads: int = 0, progress: bool = False, traffic: int = 0) -> Path:
    """The expert drives `route` for `frames` steps (dt = 0.1 s) and the drive is written
    in the input layout of docs/user_guide.md plus ground truth:

        frames/000000.png ...   intrinsics.json   timestamps.txt
        gt/poses.txt (KITTI T_wc)   gt/depth/000000.npy (float32 m) or .png (uint16 mm)
        gt/steer.txt (the expert's command per frame, rad, + = right)
        gt/executed_steer.txt (what the vehicle did, = steer + injected noise)   gt/sim.json

    noise > 0 injects Codevilla-style steering perturbations of up to noise x max steering
    while the expert keeps correcting; the recorded label is the expert's command.
    traffic = N > 0 adds N moving vehicles (cloudaug/sim/traffic.py, seeded by `seed`) and
    gt/instances/, gt/dynamic/ and gt/traffic.json; 0 writes exactly what it did before.
    """
    if frames is None or int(frames) < 1:
        raise CloudaugError(f"--frames must be at least 1, got {frames}")
    if depth_format not in DEPTH_FORMATS:
        raise CloudaugError(f"depth format must be one of {', '.join(DEPTH_FORMATS)}, got {depth_format!r}")
    if image_format not in IMAGE_FORMATS:
        raise CloudaugError(f"image format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
    if not 0.0 <= float(noise) <= 1.0:
        raise CloudaugError(f"--noise must lie in [0, 1] (fraction of the steering limit), got {noise}")
    if traffic is None or int(traffic) < 0:
        raise CloudaugError(f"--traffic must be at least 0, got {traffic}")
    frames = int(frames)
    t = _town(town)
    rname, s0 = _parse_route(t, route, start)
    p = params or VehicleParams()
    cam = camera or DEFAULT_CAMERA
    out = _prepare_out(out_dir, overwrite)
    r = t.route(rname)
    veh = Vehicle.on_route(r, s0, p)
    expert = PurePursuit(r, p)
    inj = SteeringNoise(float(noise), p.max_steer, p.dt, np.random.default_rng(np.random.SeedSequence([seed, 17])))
    ren = Renderer(t, cam, supersample=supersample, threads=threads)
    traf = log = None
    if int(traffic) > 0:
        from cloudaug.sim import traffic as tr
        traf = tr.Traffic(t, int(traffic), seed, rname, s0, p)
        log = tr.TrafficLog(out, traf)
    poses, steer, executed = [], [], []
    t0 = time.time()
    it = range(frames)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="sim record", unit="frame")
    for i in it:
        T = veh.camera_pose()
        name = f"{i:06d}"
        if traf is None:
            rgb, depth = ren.render(T)
        else:
            rgb, depth, inst = ren.render_traffic(T, traf.boxes())
            assert log is not None                    # made with the traffic
            if not log.frame(name, inst):
                raise CloudaugError(f"could not write the instance masks of frame {i} under {out}")
        ok = cv2.imwrite(str(out / "frames" / f"{name}.{image_format}"), rgb[:, :, ::-1],
                         [cv2.IMWRITE_JPEG_QUALITY, 92] if image_format == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 6])
        if depth_format == "npy":
            np.save(out / "gt" / "depth" / f"{name}.npy", depth)
        else:
            mm = np.where(depth <= PNG16_MAX_M, np.round(depth * 1000.0), 0).astype(np.uint16)
            ok &= cv2.imwrite(str(out / "gt" / "depth" / f"{name}.png"), mm)
        if not ok:
            raise CloudaugError(f"could not write frame {i} under {out}")
        cmd = expert(veh.state)
        ex = float(np.clip(cmd + inj(), -p.max_steer, p.max_steer))
        poses.append(T)
        steer.append(cmd + 0.0)
        executed.append(ex)
        if traf is not None:
            traf.step(veh.state)
        veh.step(ex)
    _write_kitti(out / "gt" / "poses.txt", np.stack(poses))
    np.savetxt(out / "gt" / "steer.txt", np.array(steer), fmt="%.9f")
    np.savetxt(out / "gt" / "executed_steer.txt", np.array(executed), fmt="%.9f")
    np.savetxt(out / "timestamps.txt", np.arange(frames) * p.dt, fmt="%.3f")
    (out / "intrinsics.json").write_text(json.dumps(cam.to_dict(), indent=2) + "\n")
    meta = {"town": t.name, "town_seed": t.seed, "lane_width": t.lane_width, "route": rname, "start_s": s0,
            "frames": frames,
            "seed": seed, "noise": noise, "dt": p.dt, "speed": p.speed, "depth_format": depth_format,
            "image_format": image_format, "supersample": supersample,
            "vehicle": {k: getattr(p, k) for k in p.__dataclass_fields__},
            "world_frame": "z up, ground plane z = 0, metres",
            "steer_convention": "rad, positive turns right", "seconds": round(time.time() - t0, 2)}
    if log is not None:
        log.finish()
        meta["traffic"] = int(traffic)
    (out / "gt" / "sim.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out


# ---- closed loop -----------------------------------------------------------------------

Policy = Callable[[np.ndarray, np.ndarray, np.ndarray], float]


def _policy_name(policy) -> str:
    if isinstance(policy, str):
        return policy
    return getattr(policy, "name", None) or type(policy).__name__


def evaluate(policy: str | Policy, town: str | Town = "town01", episodes: int | None = None,
             frames: int = 135, noise: float = 0.0, seed: int = 0, camera: Camera | None = None,
             params: VehicleParams | None = None, threads: int = 0, keep_paths: bool = True,
             traffic: int = 0, view=None) -> dict:
    """Run `policy` closed loop from the town's fixed evaluation starts (Town.eval_starts:
    on loop_cw, 20 m before each bend, then between; never driven by a default recording).

    policy: "expert" (pure pursuit with the route), "expert:ROUTE" (pure pursuit of another
    route of the town wherever the car is on it, else of the start's route until it meets
    ROUTE: "expert:tour_cw" takes every branch it meets), "straight" (always 0), or a callable
    policy(rgb, depth, T_wc) -> steering rad (+ = right); `reset()` is called per episode
    if it exists. noise adds U(-noise, noise) x max steering to every command.
    Ratio on lane: the fraction of frames whose whole footprint is on lane (Town.on_lane:
    on the road, each point in a junction area or in ANY lane of the town driven in its
    legal direction, so taking the other branch at a junction counts) and that are not
    stopped by a collision (a collision ends the episode; the remaining frames count as off
    lane). Each episode also reports `route_lane_frames`, the frames inside the scripted
    route's own lane (the stricter rule that penalises the other branch), and where it first
    left its lane or collided (`first_off_frame`, `first_off_s`: arc length on the route).
    traffic = N > 0: N moving vehicles per episode (cloudaug/sim/traffic.py, seeded by
    (seed, episode)); touching one (footprint overlap) is a collision like any other.
    Returns {"ratio_on_lane": mean over episodes, "episodes": [...]}.
    """
    if frames is None or int(frames) < 1:
        raise CloudaugError(f"--frames must be at least 1, got {frames}")
    if noise < 0:
        raise CloudaugError(f"--noise must be >= 0, got {noise}")
    t = _town(town)
    p = params or VehicleParams()
    starts = t.eval_starts()
    n_ep = len(starts) if episodes is None else int(episodes)
    if n_ep < 1:
        raise CloudaugError(f"--episodes must be at least 1, got {episodes}")
    follow = None                 # "expert:ROUTE": pure pursuit of another route of the town
    if isinstance(policy, str) and policy.startswith("expert:"):
        follow = t.route(policy.partition(":")[2])
    elif isinstance(policy, str) and policy not in ("expert", "straight"):
        raise CloudaugError(f"unknown built-in policy {policy!r}; use 'expert', 'expert:ROUTE', 'straight' "
                            f"or a callable")
    if not isinstance(policy, str) and not callable(policy):
        raise CloudaugError("policy must be 'expert', 'straight' or a callable policy(rgb, depth, T_wc)")
    if traffic is None or int(traffic) < 0:
        raise CloudaugError(f"--traffic must be at least 0, got {traffic}")
    # view: what draws the policy's frames instead of the pinhole Renderer, e.g. the dash-cam
    # (sim/dashcam.DashcamView: render(T_wc) -> (rgb, depth), reset(episode) per episode)
    ren = (view or Renderer(t, camera or DEFAULT_CAMERA, threads=threads)) if callable(policy) else None
    eps = []
    for e in range(n_ep):
        st = starts[e % len(starts)]
        r = t.route(st.route)
        rng = np.random.default_rng(np.random.SeedSequence([seed, e, 99]))
        veh = Vehicle.on_route(r, st.s, p)
        expert: RouteJoiner | PurePursuit | None = None
        if follow is not None:
            expert = RouteJoiner(follow, r, p, half=t.lane_width / 2)
        elif policy == "expert":
            expert = PurePursuit(r, p)
        if callable(policy) and hasattr(policy, "reset"):
            policy.reset()
        if ren is not None and hasattr(ren, "reset"):
            ren.reset(e, int(frames))
        traf, hit = None, 0
        if int(traffic) > 0:
            from cloudaug.sim import traffic as tr
            traf = tr.Traffic(t, int(traffic), [seed, e], st.route, st.s, p)
        hint = None
        on, on_route, collided_at, path = 0, 0, None, [(veh.state.x, veh.state.y)]
        first_off: tuple[int, float] | None = None     # (frame, route arc length) where it first left its lane
        for i in range(int(frames)):
            if expert is not None:
                cmd = expert(veh.state)
            elif policy == "straight":
                cmd = 0.0
            else:
                T = veh.camera_pose()
                assert ren is not None and callable(policy)   # a callable policy has a renderer
                rgb, depth = ren.render(T, traf.boxes() if traf is not None else None)
                cmd = float(policy(rgb, depth, T))
                if not np.isfinite(cmd):
                    cmd = 0.0
            if noise > 0:
                cmd += float(rng.uniform(-noise, noise)) * p.max_steer
            if traf is not None:
                traf.step(veh.state)
            veh.step(cmd)
            path.append((veh.state.x, veh.state.y))
            fp = veh.footprint()
            if traf is not None:
                hit = traf.collides(veh.state)
            seg, s_route, _ = r.project(np.array([[veh.state.x, veh.state.y]]), hint)
            hint = int(seg[0])
            if hit or t.collides(fp):
                collided_at = i
                first_off = first_off or (i, float(s_route[0]))
                break
            legal = t.on_lane(fp, veh.state.yaw)
            on += legal
            if not legal and first_off is None:
                first_off = (i, float(s_route[0]))
            on_route += t.in_lane(r, fp, hint)
        ep = {"episode": e, "route": st.route, "start_s": round(st.s, 3), "bend": st.bend,
              "frames": int(frames), "on_lane_frames": int(on), "ratio_on_lane": on / int(frames),
              "route_lane_frames": int(on_route),
              "collision": collided_at is not None, "collision_frame": collided_at,
              # where the first frame off lane (or the collision) was: frame and arc length on the route
              "first_off_frame": None if first_off is None else first_off[0],
              "first_off_s": None if first_off is None else round(first_off[1], 2)}
        if traf is not None:
            ep["collision_vehicle"] = int(hit) or None
        if keep_paths:
            ep["path"] = np.round(np.array(path), 3).tolist()
        eps.append(ep)
    return {"town": t.name, "policy": _policy_name(policy), "frames": int(frames), "noise": float(noise),
            "seed": int(seed),
            "ratio_on_lane": float(np.mean(np.array([x["ratio_on_lane"] for x in eps], dtype=np.float64))),
            "episodes": eps, **({"traffic": int(traffic)} if int(traffic) > 0 else {})}


def plot_eval(result: dict, town: str | Town, path: str | Path) -> Path:
    """Bird's-eye view of the episodes' paths over the road map (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = _town(town)
    g = t.ground_map[::8, ::8]
    lo, hi = t.bounds
    img = np.full(g.shape + (3,), 0.85)
    img[g != 4] = (0.35, 0.35, 0.38)         # not grass = road / paint
    img[g == 3] = (1.0, 1.0, 1.0)
    fig, ax = plt.subplots(figsize=(8, 8 * g.shape[0] / g.shape[1] + 0.5), dpi=110)
    ax.imshow(img, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]))
    for ep in result["episodes"]:
        P = np.asarray(ep.get("path", []))
        if len(P) == 0:
            continue
        c = "tab:green" if ep["ratio_on_lane"] >= 0.99 else ("tab:red" if ep["collision"] else "tab:orange")
        ax.plot(P[:, 0], P[:, 1], "-", color=c, lw=1.5)
        ax.plot(P[0, 0], P[0, 1], "o", color=c, ms=4)
        if ep["collision"]:
            ax.plot(P[-1, 0], P[-1, 1], "x", color="k", ms=6)
    ax.set_title(f"{result['town']}  policy={result['policy']}  ratio on lane={result['ratio_on_lane']:.3f}")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
