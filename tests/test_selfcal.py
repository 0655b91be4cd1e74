"""Self-calibration (poses.self_calibrate, cloudaug/poses/selfcal.py; issue 16): the line
straightness metric, the COLMAP camera it starts from, undistorting a sequence in place, and
(slow) the focal length and distortion recovered from simulator frames drawn through a
distorting lens."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.config import PosesConfig
from cloudaug.geometry import Camera
from cloudaug.io.calibration import Lens, distort_maps
from cloudaug.io.frames import FocalUnknownError
from cloudaug.poses import selfcal
from cloudaug.poses.selfcal import apply_lens, estimate_lens, focal_error_pct, line_rms_px

# a dash-cam-like lens (k1 = -0.3) at 640x360
LENS = Lens(640, 360, 330.0, 330.0, 319.5, 179.5, "opencv", (-0.3, 0.1, 0.0, 0.0))


def test_line_rms_is_zero_for_the_true_lens_and_grows_with_the_error():
    assert line_rms_px(LENS, LENS) < 1e-6
    pinhole = Lens(640, 360, 330.0, 330.0, 319.5, 179.5)             # the distortion ignored
    assert line_rms_px(LENS, pinhole) > 2.0                          # measured 3.1 px
    errs = [line_rms_px(LENS, Lens(640, 360, 330.0, 330.0, 319.5, 179.5, "opencv", (-0.3 + dk, 0.1, 0.0, 0.0)))
            for dk in (0.005, 0.02, 0.08)]
    assert 0 < errs[0] < errs[1] < errs[2]
    # the same lens at another frame size gives the same figure
    assert line_rms_px(LENS, LENS.scaled(320, 180)) < 1e-6


def test_focal_error():
    est = Lens(320, 180, 168.3, 168.3, 159.5, 89.5, "opencv", (-0.3, 0.1, 0, 0))
    assert focal_error_pct(LENS, est) == pytest.approx(100 * (2 * 168.3 / 330.0 - 1), abs=0.3)


def test_colmap_starts_from_a_radial_camera_with_the_guess(tmp_path):
    from cloudaug.poses import colmap
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (2, 120, 200, 3), dtype=np.uint8)
    names = colmap.write_images(imgs, np.arange(2), tmp_path / "images")
    cam = Camera.from_fov(200, 120, 90.0)
    colmap.extract_features(tmp_path / "db.db", tmp_path / "images", names, cam, True, 200, 1, camera_model="RADIAL")
    pc = colmap._pycolmap()
    db = pc.Database.open(tmp_path / "db.db")
    c = db.read_all_cameras()[0]
    db.close()
    assert str(c.model).endswith("RADIAL") and not str(c.model).endswith("SIMPLE_RADIAL")
    np.testing.assert_allclose(list(c.params), [cam.fx, cam.cx + 0.5, cam.cy + 0.5, 0.0, 0.0])


def test_apply_lens_undistorts_frames_mask_and_camera(tmp_path):
    from cloudaug.poses.pipeline import _refine_intrinsics
    # straight lines drawn in the pinhole view, seen through the lens
    rcam = Camera(np.array([[330.0, 0, 399.5], [0, 330.0, 229.5], [0, 0, 1]]), 800, 460)
    ideal = np.zeros((460, 800, 3), np.uint8)
    for v in range(30, 460, 40):
        cv2.line(ideal, (0, v), (799, v), (255, 255, 255), 3)
    mx, my = distort_maps(LENS, rcam)
    frame = cv2.remap(ideal, mx, my, cv2.INTER_LINEAR)
    hood = np.zeros((360, 640), bool)
    hood[-40:] = True
    seq = SimpleNamespace(images=np.stack([frame] * 3), camera=Camera.from_fov(640, 360, 100.0), source=tmp_path,
                          static_mask=hood)
    cam = apply_lens(seq, LENS)
    assert seq.camera is cam and seq.images.shape == (3, cam.height, cam.width, 3)
    assert not _refine_intrinsics(seq, PosesConfig())         # the pinhole is held fixed in SfM
    assert seq.static_mask.shape == (cam.height, cam.width) and seq.static_mask[-1].all()
    # the lines are straight again: each bright row band is horizontal in the undistorted frame
    g = np.asarray(seq.images[0])[:, :, 0].astype(float)
    cols = np.arange(40, cam.width - 40, 20)
    rows = [np.argmax(g[:, c] > 128) for c in cols]         # the first line's top edge per column
    assert np.ptp(rows) <= 2, rows


sim = pytest.importorskip("cloudaug.sim")


class _Model:
    def __init__(self, registered, error):
        self.registered, self.error = registered, error

    def num_reg_images(self):
        return self.registered

    def compute_mean_reprojection_error(self):
        return self.error


def _fake_sweep(monkeypatch, outcomes):
    """sweep_focal over fake mappings: outcomes[fov] = (registered, error, refined focal) or None."""
    calls = []

    def calibrate(images, keys, guess, static, cfg, work, seed, mappers):
        fov = float(np.degrees(2 * np.arctan(guess.width / 2 / guess.fx)))
        fov = min(selfcal.SWEEP_FOV_DEG, key=lambda f: abs(f - fov))
        calls.append(fov)
        o = outcomes[fov]
        return ((_Model(o[0], o[1]), "incremental") if o else None), []

    def lens_of(rec, work, guess):
        f = next(o[2] for o in outcomes.values() if o and o[0] == rec.registered and o[1] == rec.error)
        return Lens(guess.width, guess.height, f, f, guess.cx, guess.cy)

    monkeypatch.setattr(selfcal, "_calibrate", calibrate)
    monkeypatch.setattr(selfcal, "_lens_of", lens_of)
    return calls


def test_focal_sweep_stops_when_two_starts_agree_and_takes_the_best(monkeypatch, tmp_path):
    calls = _fake_sweep(monkeypatch, {50.0: (40, 0.6, 500.0), 70.0: (40, 0.5, 234.0), 90.0: (40, 0.4, 236.0),
                                      110.0: (40, 0.3, 900.0), 130.0: None})
    guess = Camera.from_fov(640, 360, 90.0)
    cam, tried = selfcal.sweep_focal(None, np.arange(100), guess, None, PosesConfig(), tmp_path, False, 0)
    assert calls == [50.0, 70.0, 90.0]                   # 234 and 236 agree within 2 %: no more starts
    assert cam.fx == pytest.approx(236.0) and cam.fy == pytest.approx(236.0)   # lowest error of the best registered
    assert (cam.cx, cam.cy, cam.width, cam.height) == (guess.cx, guess.cy, 640, 360)
    assert [r["fov_deg"] for r in tried] == calls


def test_focal_sweep_prefers_registration_and_fails_clearly_without_a_model(monkeypatch, tmp_path):
    _fake_sweep(monkeypatch, {50.0: (30, 0.2, 400.0), 70.0: (39, 0.9, 250.0), 90.0: None, 110.0: (12, 0.1, 100.0),
                              130.0: (20, 0.3, 700.0)})
    cam, _ = selfcal.sweep_focal(None, np.arange(100), Camera.from_fov(640, 360, 90.0), None, PosesConfig(),
                                 tmp_path, False, 0)
    assert cam.fx == pytest.approx(250.0)              # most keyframes registered beats a lower error
    _fake_sweep(monkeypatch, {f: None for f in selfcal.SWEEP_FOV_DEG})
    with pytest.raises(CloudaugError, match="--fov"):
        selfcal.sweep_focal(None, np.arange(100), Camera.from_fov(640, 360, 90.0), None, PosesConfig(), tmp_path,
                            False, 0)


def test_frames_without_any_intrinsics_load_for_self_calibration_only(tmp_path):
    from cloudaug.config import load_config
    from cloudaug.pipeline import PROVISIONAL_FOV_DEG, _load_frames
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i:06d}.png"), np.full((90, 160, 3), 40 * i, np.uint8))
    with pytest.raises(FocalUnknownError, match="--fov"):
        _load_frames(tmp_path, load_config(values={"frames.width": 160, "frames.height": 90}))
    seq = _load_frames(tmp_path, load_config(values={"frames.width": 160, "frames.height": 90,
                                                     "poses.self_calibrate": True}))
    assert seq.focal_unknown and len(seq) == 3
    np.testing.assert_allclose(seq.camera.K, Camera.from_fov(160, 90, PROVISIONAL_FOV_DEG).K)
    seq = _load_frames(tmp_path, load_config(values={"frames.width": 160, "frames.height": 90, "frames.fov_deg": 60,
                                                     "poses.self_calibrate": True}))
    assert not seq.focal_unknown                        # a --fov guess is taken as it is


@pytest.mark.slow
@pytest.mark.parametrize("fov_guess", [100.0, None])
def test_self_calibration_on_simulator_frames_through_a_distorting_lens(tmp_path, fov_guess):
    """80 frames of town01 ray-cast in a wide pinhole and remapped through LENS (k1 = -0.3):
    self-calibration from a 100-degree guess (f = 268.5 px; true 330), or with nothing
    known of the focal length (a focal sweep first)."""
    N = 80
    rcam = Camera(np.array([[330.0, 0, 399.5], [0, 330.0, 229.5], [0, 0, 1]]), 800, 460)
    d = sim.record_drive(tmp_path / "rec", town="town01", frames=N, seed=0, camera=rcam)
    mx, my = distort_maps(LENS, rcam)
    imgs = np.stack([cv2.remap(cv2.cvtColor(cv2.imread(str(d / "frames" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB),
                               mx, my, cv2.INTER_LINEAR) for i in range(N)])
    seq = SimpleNamespace(images=imgs, camera=Camera.from_fov(640, 360, fov_guess or 90.0),
                          source=Path(tmp_path / "none"), static_mask=None, focal_unknown=fov_guess is None)
    est, info = estimate_lens(seq, PosesConfig(num_threads=1), tmp_path / "work", progress=False)
    assert info["registered_ratio"] >= 0.9, info
    assert abs(focal_error_pct(LENS, est)) < 2.0, (est, info)
    assert line_rms_px(LENS, est) < 1.0, est
    assert ("focal_sweep" in info) == (fov_guess is None)
