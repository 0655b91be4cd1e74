"""The static hood region (frames.mask, cloudaug/io/hood.py; issue 16): detected on simulator
frames with a painted hood under exposure drift, kept out of SfM features and clouds."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.io.hood import decode_mask, detect_static_mask, encode_mask, mask_iou, read_mask

sim = pytest.importorskip("cloudaug.sim")

FRAMES = 40


def painted_hood(h: int, w: int) -> np.ndarray:
    """A hood: the bottom ~30 rows, its edge curved up towards the middle of the image."""
    u = np.arange(w)
    top = h - 34 + 14 * ((u - (w - 1) / 2) / (w / 2)) ** 2
    return np.arange(h)[:, None] >= top[None, :]


@pytest.fixture(scope="module")
def hood_drive(tmp_path_factory):
    """A simulator drive with a static painted hood (striped, so it has Canny edges) and an
    auto-exposure gain drifting by +-25 % over the whole frame, hood included."""
    root = tmp_path_factory.mktemp("hood")
    d = sim.record_drive(root / "drive", town="town01", frames=FRAMES, seed=0)
    first = cv2.imread(str(d / "frames" / "000000.png"))
    H, W = first.shape[:2]
    hood = painted_hood(H, W)
    rng = np.random.default_rng(0)
    u = np.arange(W)
    tex = np.clip(40 + 25 * np.sin(u / 9.0)[None, :] + rng.normal(0, 3, (H, W)), 0, 255)
    paint = np.stack([tex * 1.3, tex * 1.1, tex], -1)                 # BGR
    for i in range(FRAMES):
        p = d / "frames" / f"{i:06d}.png"
        x = cv2.imread(str(p)).astype(np.float32)
        x[hood] = paint[hood] + rng.normal(0, 2, (int(hood.sum()), 3))   # sensor noise every frame
        cv2.imwrite(str(p), np.clip(x * (1 + 0.25 * np.sin(i * 0.5)), 0, 255).astype(np.uint8))
    return d, hood


def _frames(d):
    return np.stack([cv2.cvtColor(cv2.imread(str(d / "frames" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB)
                     for i in range(FRAMES)])


def test_detected_hood_matches_the_painted_one(hood_drive):
    d, hood = hood_drive
    m = detect_static_mask(_frames(d))
    assert mask_iou(m, hood) >= 0.9, (mask_iou(m, hood), m.mean(), hood.mean())
    assert m[hood].mean() > 0.99                          # the whole hood: no hood pixel escapes
    # the unpainted drive has no static region
    clean = sim.record_drive(d.parent / "clean", town="town01", frames=12, seed=0)
    assert not detect_static_mask(_frames_n(clean, 12)).any()


def _frames_n(d, n):
    return np.stack([cv2.cvtColor(cv2.imread(str(d / "frames" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB)
                     for i in range(n)])


def test_mask_runs_round_trip():
    hood = painted_hood(96, 320)
    for m in (hood, ~hood, np.zeros((4, 5), bool), np.ones((4, 5), bool), np.eye(7, dtype=bool)):
        d = encode_mask(m)
        np.testing.assert_array_equal(decode_mask(d), m)
        assert sum(d["runs"]) == m.size and all(r > 0 for r in d["runs"][1:])
    assert len(encode_mask(hood)["runs"]) < 2 * 96 + 2          # one hood run a row (rows run into each other)
    with pytest.raises(CloudaugError, match="not 5x4"):
        decode_mask({"width": 5, "height": 4, "runs": [3, 4]})


def test_user_mask_file(tmp_path):
    hood = painted_hood(96, 320)
    cv2.imwrite(str(tmp_path / "m.png"), (hood * 255).astype(np.uint8))
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png", 320, 96), hood)
    big = read_mask(tmp_path / "m.png", 640, 192)
    np.testing.assert_array_equal(big, cv2.resize(hood.astype(np.uint8), (640, 192),
                                                  interpolation=cv2.INTER_NEAREST) > 0)
    with pytest.raises(CloudaugError, match="aspect ratio"):
        read_mask(tmp_path / "m.png", 320, 240)
    with pytest.raises(CloudaugError, match="not found"):
        read_mask(tmp_path / "nope.png", 320, 96)


def test_no_sfm_feature_on_the_hood(hood_drive, tmp_path):
    from cloudaug.geometry import Camera
    from cloudaug.poses import colmap
    d, hood = hood_drive
    imgs = _frames(d)[:3]
    cam = Camera.from_fov(imgs.shape[2], imgs.shape[1], 90.0)
    names = colmap.write_images(imgs, np.arange(3), tmp_path / "images")
    mask = colmap.write_camera_mask(hood, tmp_path / "mask.png")
    kp = {}
    for what, m in (("masked", mask), ("plain", None)):
        db = tmp_path / f"{what}.db"
        colmap.extract_features(db, tmp_path / "images", names, cam, False, 2000, 1, camera_mask=m)
        pc = colmap._pycolmap()
        dbh = pc.Database.open(db)
        pts = np.concatenate([dbh.read_keypoints(im.image_id)[:, :2] for im in dbh.read_all_images()])
        dbh.close()
        uv = np.floor(pts).astype(int)                   # COLMAP: the first pixel spans [0, 1)
        kp[what] = hood[uv[:, 1].clip(0, hood.shape[0] - 1), uv[:, 0].clip(0, hood.shape[1] - 1)].sum()
    assert kp["plain"] > 20 and kp["masked"] == 0, kp    # the striped hood has features, masked none


def test_no_cloud_point_from_hood_pixels(hood_drive, tmp_path):
    from cloudaug.config import load_config
    from cloudaug.data import open_dataset
    from cloudaug.geometry import Camera
    from cloudaug.pipeline import generate
    from cloudaug.sim.dashcam import dataset_static_mask
    d, hood = hood_drive
    drive = tmp_path / "drive"
    shutil.copytree(d, drive)
    W, H = 320, 96
    hood_s = cv2.resize(hood.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
    counts = {}
    for mask in (None, "auto"):
        values = {"poses.source": "gt/poses.txt", "depth.source": "gt/depth", "frames.width": W, "frames.height": H,
                  "clouds.num_points": 512, "trajectories.num": 2, "labels.lookahead_m": 3.0,
                  "trajectories.max_prior_frames": 0}
        if mask:
            values["frames.mask"] = mask
        out = generate([drive], tmp_path / f"out-{mask}.zarr", load_config(values=values), progress=False,
                       work=tmp_path / f"w-{mask}")
        with open_dataset(out) as r:
            K = np.asarray(r["sequences/K"])[0]
            off = np.asarray(r["samples/offset"])
            n = np.asarray(r["samples/n_valid"])
            sel = np.flatnonzero(off == 0)
            pts = r.points_batch(sel)
            cam = Camera(K, W, H)
            hit = 0
            for p, k in zip(pts, n[sel]):
                p = p[:k]
                uv = np.rint(p[:, :2] / p[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]).astype(int)
                inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
                hit += int(hood_s[uv[inside, 1], uv[inside, 0]].sum())
            counts[mask] = hit
            q = r.meta.quality
        if mask:                                          # the report says how much was masked
            assert q["frames"]["static_mask"]["area_fraction"] == pytest.approx(hood_s.mean(), abs=0.03)
            # ... and carries the mask itself, for a model trained on it to leave out the same pixels
            stored = dataset_static_mask(out)
            assert stored.shape == (H, W) and stored[hood_s].mean() > 0.99 and mask_iou(stored, hood_s) >= 0.8
            assert stored.sum() == q["frames"]["static_mask"]["pixels"]
        else:
            assert "frames" not in q and dataset_static_mask(out) is None
    assert counts[None] > 100 and counts["auto"] == 0, counts


@pytest.mark.slow
def test_hood_of_the_dashcam_recording(tmp_path):
    """The simulator's dash-cam (its own hood, exposure drift and jumps, noise, H.264): the
    detected mask against its gt/hood_mask.png (600 frames at 640x360 gave IoU 0.967)."""
    from cloudaug.sim.dashcam import load_dashcam_config, record_dashcam
    d = record_dashcam(tmp_path / "rec", frames=90, config=load_dashcam_config(None, width=640, height=360))
    import av
    with av.open(str(d / "drive.mp4")) as c:
        imgs = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    gt = read_mask(d / "gt" / "hood_mask.png", imgs.shape[2], imgs.shape[1])
    assert mask_iou(detect_static_mask(imgs), gt) >= 0.9
