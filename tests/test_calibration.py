"""Lens model, calibration files and undistortion (cloudaug/io/calibration.py).

References are independent of the code under test: cv2.projectPoints / cv2.fisheye for the
distortion formulas, pycolmap's camera models for COLMAP's parameters and pixel convention,
analytic 3D lines for straightness."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cloudaug import CloudaugError
from cloudaug.geometry import Camera
from cloudaug.io.calibration import Lens, distort_maps, read_calibration, undistorter, write_calibration
from cloudaug.io.frames import read_intrinsics

DASHCAM = Lens(960, 540, 352.0, 351.0, 481.2, 268.7, "opencv", (-0.3, 0.1, 0.0008, -0.0005))
RATIONAL = Lens(800, 600, 600.0, 600.0, 399.5, 299.5, "opencv", (-0.28, 0.09, 0.0, 0.0, -0.012, 0.02, 0.01, 0.001))
FISHEYE = Lens(960, 540, 467.0, 467.0, 479.5, 269.5, "fisheye", (-0.02, 0.003, -0.001, 0.0002))
LENSES = [DASHCAM, RATIONAL, FISHEYE]


def _rays(n=2000, half=1.4, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-half, half, (n, 2)), np.ones(n)]


@pytest.mark.parametrize("lens", LENSES, ids=lambda L: f"{L.model}{len(L.dist)}")
def test_projection_matches_opencv(lens):
    P = _rays() * np.random.default_rng(1).uniform(1, 30, (2000, 1))
    uv = lens.project(P)
    if lens.model == "fisheye":
        ref, _ = cv2.fisheye.projectPoints(P[None], np.zeros(3), np.zeros(3), lens.K, np.array(lens.dist))
        ref = ref[0]
    else:
        ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), lens.K, np.array(lens.dist))
        ref = ref[:, 0]
    assert np.abs(uv - ref).max() < 1e-6


@pytest.mark.parametrize("lens", LENSES, ids=lambda L: f"{L.model}{len(L.dist)}")
def test_distort_undistort_grid_round_trip(lens):
    cam, _ = undistorter(lens)
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, 40), np.linspace(0, cam.height - 1, 25))
    grid = np.c_[u.ravel(), v.ravel()]                  # pixels of the undistorted pinhole camera
    P = np.c_[(grid[:, 0] - cam.cx) / cam.fx, (grid[:, 1] - cam.cy) / cam.fy, np.ones(len(grid))] * 7.0
    uv_d = lens.project(P)                               # where the lens images them
    inside = (uv_d >= 0).all(1) & (uv_d[:, 0] <= lens.width - 1) & (uv_d[:, 1] <= lens.height - 1)
    assert inside.all()                                  # balance 0: every pinhole pixel comes from the frame
    back = lens.undistort_pixels(uv_d, cam)
    assert np.abs(back - grid).max() < 0.05
    # and through the remap maps: the map of pixel g points where the lens images g's ray
    _, und = undistorter(lens)
    iu, iv = np.rint(grid).astype(int).T
    src = np.c_[und.map_x[iv, iu], und.map_y[iv, iu]]
    P2 = np.c_[(iu - cam.cx) / cam.fx, (iv - cam.cy) / cam.fy, np.ones(len(iu))]
    assert np.abs(src - lens.project(P2)).max() < 0.05


def _line_points(n=400):
    """A straight 3D kerb-like line crossing 1.5 m below the camera (a line through the
    principal point stays straight under radial distortion, so none of these passes it)
    and a slanted pole line."""
    t = np.linspace(0, 1, n)
    kerb = np.c_[-12.0 + 24.0 * t, np.full(n, 1.5), 4.0 + 3.0 * t]
    pole = np.c_[np.full(n, 4.0), -3.0 + 4.4 * t, 6.0 + 0.5 * t]
    return [kerb, pole]


def _dist_from_line(uv):
    c = uv.mean(0)
    _, _, vt = np.linalg.svd(uv - c)
    return np.abs((uv - c) @ vt[1])


@pytest.mark.parametrize("lens", LENSES, ids=lambda L: f"{L.model}{len(L.dist)}")
def test_straight_3d_line_is_straight_after_undistortion(lens):
    cam, _ = undistorter(lens, balance=1.0)
    for P in _line_points():
        P = P[(np.abs(P[:, 0] / P[:, 2]) < 1.4) & (np.abs(P[:, 1] / P[:, 2]) < 1.0)]   # within the lens's range
        uv_d = lens.project(P)
        ok = (uv_d >= 0).all(1) & (uv_d[:, 0] <= lens.width - 1) & (uv_d[:, 1] <= lens.height - 1)
        uv_d = uv_d[ok]
        assert len(uv_d) > 100
        assert _dist_from_line(uv_d).max() > 3.0          # the lens bends it visibly
        assert _dist_from_line(lens.undistort_pixels(uv_d, cam)).max() < 0.1


def test_undistorted_image_has_straight_edge():
    """A distorted frame of a straight edge (drawn analytically through the lens) is
    undistorted by the remap into an image whose edge lies on the analytic line."""
    lens = DASHCAM
    cam, und = undistorter(lens)
    # edge in normalised ideal coordinates: a x + b y = c (a slanted line), bright on one side
    a, b, c = 0.35, 1.0, 0.25
    u, v = np.meshgrid(np.arange(lens.width, dtype=float), np.arange(lens.height, dtype=float))
    xy = lens.pixels_to_normalized(np.c_[u.ravel(), v.ravel()])
    # signed distance in undistorted-camera pixels, a 1-px antialiased ramp
    dist = (a * xy[:, 0] + b * xy[:, 1] - c) / np.hypot(a / cam.fx, b / cam.fy)
    img = np.clip(127.5 + 127.5 * dist, 0, 255).reshape(lens.height, lens.width).astype(np.float32)
    raw_rows = []
    for row in range(30, lens.height - 30, 4):           # the distorted edge: strongly curved
        p = img[row]
        k = np.flatnonzero((p[:-1] < 127.5) != (p[1:] < 127.5))
        if len(k) == 1:
            j = k[0]
            raw_rows.append((j + (127.5 - p[j]) / (p[j + 1] - p[j]), row))
    assert _dist_from_line(np.array(raw_rows)).max() > 3.0
    out = und(img)
    errs = []
    for row in range(5, cam.height - 5, 3):
        p = out[row]
        k = np.flatnonzero((p[:-1] < 127.5) != (p[1:] < 127.5))
        k = k[(k > 2) & (k < cam.width - 3)]
        if len(k) != 1:
            continue
        j = k[0]
        uc = j + (127.5 - p[j]) / (p[j + 1] - p[j])
        # the analytic line in the undistorted camera's pixels
        y = (row - cam.cy) / cam.fy
        x = (c - b * y) / a
        errs.append(uc - (cam.fx * x + cam.cx))
    assert len(errs) > 50
    assert np.abs(errs).max() < 0.1


def test_undistort_mask_nearest_and_camera_properties():
    cam, und = undistorter(DASHCAM)
    assert (cam.width, cam.height) == (DASHCAM.width, DASHCAM.height)
    assert cam.cx == (cam.width - 1) / 2 and cam.cy == (cam.height - 1) / 2
    assert abs(cam.fx / cam.fy - DASHCAM.fx / DASHCAM.fy) < 1e-12
    assert und.valid.all()                              # balance 0: no black border
    m = np.zeros((DASHCAM.height, DASHCAM.width), bool)
    m[400:] = True
    mu = und.mask(m)
    assert mu.dtype == bool and set(np.unique(mu)) <= {False, True}
    assert mu[-1].all() and not mu[:200].any()
    cam1, und1 = undistorter(DASHCAM, balance=1.0)
    assert cam1.fx < cam.fx and not und1.valid.all()   # the whole frame visible: black corners
    # rows of a pinhole lens are unchanged
    pin = Lens.pinhole(Camera.from_fov(64, 32, 90))
    cam_p, und_p = undistorter(pin)
    np.testing.assert_allclose(cam_p.K, pin.K)
    img = np.random.default_rng(0).integers(0, 255, (32, 64, 3), np.uint8)
    assert np.array_equal(und_p(img), img)
    with pytest.raises(CloudaugError, match="calibrated for 960x540"):
        und(np.zeros((10, 10, 3), np.uint8))


def test_distort_maps_sample_the_pinhole_render():
    """distort_maps(lens, cam) sends each distorted pixel to where its ray meets `cam`."""
    cam = Camera(np.array([[300.0, 0, 600.0], [0, 300.0, 350.0], [0, 0, 1]]), 1201, 701)
    mx, my = distort_maps(DASHCAM, cam)
    rng = np.random.default_rng(2)
    iu, iv = rng.integers(0, DASHCAM.width, 200), rng.integers(0, DASHCAM.height, 200)
    P = np.c_[(mx[iv, iu] - cam.cx) / cam.fx, (my[iv, iu] - cam.cy) / cam.fy, np.ones(200)]
    assert np.abs(DASHCAM.project(P) - np.c_[iu, iv]).max() < 1e-3


def test_scaled_lens_keeps_coefficients_and_rays():
    half = DASHCAM.scaled(480, 270)
    assert half.dist == DASHCAM.dist
    P = _rays(50, 1.0)
    uv, uv2 = DASHCAM.project(P), half.project(P)
    np.testing.assert_allclose((uv + 0.5) * 0.5 - 0.5, uv2, atol=1e-9)


# ---- files ---------------------------------------------------------------------------

def test_intrinsics_json_with_and_without_distortion(tmp_path):
    p = tmp_path / "intrinsics.json"
    p.write_text(json.dumps({"fx": 300.0, "fy": 301.0, "cx": 319.5, "cy": 95.5, "width": 640, "height": 192}))
    lens = read_calibration(p)
    assert lens.model == "pinhole" and not lens.distorted and lens.source == str(p)
    np.testing.assert_array_equal(lens.camera().K, read_intrinsics(p).K)
    write_calibration(tmp_path / "c.json", DASHCAM)
    back = read_calibration(tmp_path / "c.json")
    assert back == DASHCAM
    d = json.loads((tmp_path / "c.json").read_text())
    assert d["distortion"] == {"model": "opencv", "coeffs": list(DASHCAM.dist)}
    write_calibration(tmp_path / "f.json", FISHEYE)
    assert read_calibration(tmp_path / "f.json") == FISHEYE


def _write_filestorage(path, lens, fisheye_flag=False):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", lens.width)
    fs.write("image_height", lens.height)
    fs.write("camera_matrix", lens.K)
    fs.write("distortion_coefficients", np.array(lens.dist).reshape(1, -1))
    if fisheye_flag:
        fs.write("fisheye_model", 1)
    fs.release()


@pytest.mark.parametrize("suffix", [".yaml", ".xml"])
def test_opencv_filestorage(tmp_path, suffix):
    p = tmp_path / f"calibration{suffix}"
    _write_filestorage(p, DASHCAM)
    assert read_calibration(p) == DASHCAM
    _write_filestorage(p, RATIONAL)
    assert read_calibration(p) == RATIONAL
    _write_filestorage(p, FISHEYE, fisheye_flag=True)
    assert read_calibration(p) == FISHEYE


def test_ros_camera_info_yaml(tmp_path):
    p = tmp_path / "calibration.yaml"
    p.write_text(f"""image_width: 960
image_height: 540
camera_name: dashcam
camera_matrix:
  rows: 3
  cols: 3
  data: [352.0, 0.0, 481.2, 0.0, 351.0, 268.7, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [{", ".join(map(str, DASHCAM.dist))}, 0.0]
""")
    lens = read_calibration(p)
    assert lens.model == "opencv" and lens.dist == DASHCAM.dist + (0.0,)
    assert lens.project(_rays(5)).tolist() == DASHCAM.project(_rays(5)).tolist()


def test_kalibr_camchain(tmp_path):
    p = tmp_path / "camchain.yaml"
    p.write_text("""cam0:
  cam_overlaps: []
  camera_model: pinhole
  distortion_coeffs: [-0.3, 0.1, 0.0008, -0.0005]
  distortion_model: radtan
  intrinsics: [352.0, 351.0, 481.2, 268.7]
  resolution: [960, 540]
  rostopic: /cam0/image_raw
""")
    assert read_calibration(p) == DASHCAM
    p.write_text(p.read_text().replace("radtan", "equidistant")
                 .replace("[-0.3, 0.1, 0.0008, -0.0005]", "[-0.02, 0.003, -0.001, 0.0002]")
                 .replace("[352.0, 351.0, 481.2, 268.7]", "[467.0, 467.0, 479.5, 269.5]"))
    assert read_calibration(p) == FISHEYE


COLMAP_CASES = [
    ("SIMPLE_PINHOLE", [300.0, 320.0, 96.0]),
    ("PINHOLE", [300.0, 302.0, 320.0, 96.0]),
    ("SIMPLE_RADIAL", [300.0, 320.0, 96.0, -0.12]),
    ("RADIAL", [300.0, 320.0, 96.0, -0.2, 0.05]),
    ("OPENCV", [300.0, 302.0, 320.0, 96.0, -0.3, 0.1, 0.001, -0.002]),
    ("FULL_OPENCV", [300.0, 302.0, 320.0, 96.0, -0.3, 0.1, 0.001, -0.002, -0.01, 0.02, 0.01, 0.001]),
    ("OPENCV_FISHEYE", [300.0, 302.0, 320.0, 96.0, -0.02, 0.003, -0.001, 0.0002]),
    ("SIMPLE_RADIAL_FISHEYE", [300.0, 320.0, 96.0, -0.05]),
    ("RADIAL_FISHEYE", [300.0, 320.0, 96.0, -0.05, 0.004]),
]


@pytest.mark.parametrize("model,params", COLMAP_CASES, ids=[c[0] for c in COLMAP_CASES])
def test_colmap_cameras_txt_matches_pycolmap(tmp_path, model, params):
    pycolmap = pytest.importorskip("pycolmap")
    p = tmp_path / "cameras.txt"
    p.write_text("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                 f"# Number of cameras: 1\n1 {model} 640 192 {' '.join(map(str, params))}\n")
    lens = read_calibration(p)
    ref_cam = pycolmap.Camera(model=model, width=640, height=192, params=params)
    P = _rays(300, 0.9, seed=3)
    ref = ref_cam.img_from_cam(P)                   # COLMAP pixels: first pixel centre at (0.5, 0.5)
    assert np.abs(lens.project(P) - (ref - 0.5)).max() < 1e-6


def test_colmap_several_cameras(tmp_path):
    p = tmp_path / "cameras.txt"
    p.write_text("1 PINHOLE 640 192 300 300 320 96\n2 PINHOLE 640 192 300 300 320 96\n")
    assert read_calibration(p).fx == 300.0
    p.write_text("1 PINHOLE 640 192 300 300 320 96\n2 PINHOLE 640 192 310 300 320 96\n")
    with pytest.raises(CloudaugError, match="2 different cameras"):
        read_calibration(p)


BAD_FILES = [
    ("intrinsics.json", '{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 8, "height": 8, "distortion": {"model": "brown"}}',
     "distortion"),
    ("intrinsics.json", '{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 8, "height": 8, '
                        '"distortion": {"model": "opencv", "coeffs": [0.1, 0.2, 0.3]}}', "4, 5 or 8"),
    ("intrinsics.json", '{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 8, "height": 8, '
                        '"distortion": {"model": "fisheye", "coeffs": [0.1, "x", 0, 0]}}', "list of numbers"),
    ("intrinsics.json", '{"fx": 1, "cx": 0}', "missing key"),
    ("intrinsics.json", "{not json", "not valid JSON"),
    ("cameras.txt", "1 THIN_PRISM_FISHEYE 640 192 1 2 3 4 5 6 7 8 9 10 11 12\n", "not supported"),
    ("cameras.txt", "1 OPENCV 640 192 300 300 320 96 0.1\n", "takes 8 parameters"),
    ("cameras.txt", "1 PINHOLE 640 192 300 abc 320 96\n", "must be numbers"),
    ("cameras.txt", "# nothing\n", "no camera"),
    ("cameras.txt", "1 PINHOLE 640.5 192 300 300 320 96\n", "whole number"),
    ("camchain.yaml", "cam0:\n  camera_model: omni\n  intrinsics: [1, 1, 1, 1, 1]\n  resolution: [8, 8]\n", "omni"),
    ("camchain.yaml", "cam0:\n  camera_model: pinhole\n  intrinsics: [1, 1, 1]\n  resolution: [8, 8]\n",
     "intrinsics must hold 4"),
    ("camchain.yaml", "cam0:\n  intrinsics: [1, 1, 1, 1]\n  resolution: [8, 8]\n  distortion_model: radtan\n"
                      "  distortion_coeffs: [0.1]\n", "radtan must hold 4"),
    ("camchain.yaml", "cam0:\n  intrinsics: [1, 1, 1, 1]\n", "resolution missing"),
    ("calibration.yaml", "image_width: 8\ncamera_matrix:\n  data: [1, 0, 1, 0, 1, 1, 0, 0, 1]\n", "image_height"),
    ("calibration.yaml", "image_width: 8\nimage_height: 8\ncamera_matrix:\n  data: [1, 0, 1, 0, 1, 1]\n", "9 numbers"),
    ("calibration.yaml", "foo: [1, 2\n", "not valid YAML"),
    ("calibration.yaml", "foo: 1\n", "neither a Kalibr"),
    ("calibration.yaml", "%YAML:1.0\n---\nimage_width: 8\n", "camera_matrix"),
    ("calibration.xml", "<opencv_storage><camera_matrix>oops", "OpenCV calibration"),
    ("calib.ini", "fx=1\n", "unknown calibration file kind"),
]


@pytest.mark.parametrize("name,text,msg", BAD_FILES, ids=[f"{n}:{m}" for n, _, m in BAD_FILES])
def test_bad_calibration_files_name_file_and_problem(tmp_path, name, text, msg):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(CloudaugError) as e:
        read_calibration(p)
    assert str(p) in str(e.value) and msg in str(e.value)


def test_missing_calibration_file(tmp_path):
    with pytest.raises(CloudaugError, match="calibration file not found"):
        read_calibration(tmp_path / "nope.yaml")


def test_equidistant_fisheye_with_zero_coefficients_is_distorted():
    lens = Lens(64, 48, 30.0, 30.0, 31.5, 23.5, "fisheye", (0.0, 0.0, 0.0, 0.0))
    assert lens.distorted
    P = np.array([[1.0, 0.0, 1.0]])                     # 45 degrees: r_d = theta = pi / 4
    np.testing.assert_allclose(lens.project(P)[0], (31.5 + 30.0 * np.pi / 4, 23.5))
    assert not Lens(64, 48, 30.0, 30.0, 31.5, 23.5, "opencv", (0.0, 0.0, 0.0, 0.0)).distorted


def test_lens_rejects_bad_parameters():
    with pytest.raises(ValueError, match="4 coefficients"):
        Lens(8, 8, 1, 1, 1, 1, "fisheye", (0.1,))
    with pytest.raises(ValueError, match="model"):
        Lens(8, 8, 1, 1, 1, 1, "kb", ())


# ---- input loading -------------------------------------------------------------------

def _edge_frame(lens, a=0.35, b=1.0, c=0.25):
    """A distorted frame (BGR uint8) of the straight edge a x + b y = c (ideal coordinates)."""
    u, v = np.meshgrid(np.arange(lens.width, dtype=float), np.arange(lens.height, dtype=float))
    xy = lens.pixels_to_normalized(np.c_[u.ravel(), v.ravel()])
    d = (a * xy[:, 0] + b * xy[:, 1] - c) * lens.fx
    g = np.clip(127.5 + 127.5 * d, 0, 255).reshape(lens.height, lens.width).astype(np.uint8)
    return np.repeat(g[:, :, None], 3, axis=2)


def _edge_rows(gray, lo=4):
    pts = []
    for row in range(lo, gray.shape[0] - lo, 2):
        p = gray[row].astype(float)
        k = np.flatnonzero((p[:-1] < 127.5) != (p[1:] < 127.5))
        k = k[(k > 2) & (k < len(p) - 3)]
        if len(k) == 1:
            j = k[0]
            pts.append((j + (127.5 - p[j]) / (p[j + 1] - p[j]), row))
    return np.array(pts)


@pytest.mark.parametrize("calib", ["calibration.yaml", "camchain.yaml", "cameras.txt", "intrinsics.json", "named"])
def test_folder_with_a_distorted_lens_is_undistorted_on_load(tmp_path, calib):
    from cloudaug.config import FramesConfig
    from cloudaug.io.frames import load_folder
    lens = DASHCAM.scaled(480, 270)
    drive = tmp_path / "drive"
    (drive / "frames").mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(drive / "frames" / f"{i:06d}.png"), _edge_frame(lens))
    if calib == "calibration.yaml":
        _write_filestorage(drive / calib, lens)
    elif calib == "camchain.yaml":
        (drive / calib).write_text(f"cam0:\n  camera_model: pinhole\n  intrinsics: [{lens.fx}, {lens.fy}, {lens.cx}, "
                                   f"{lens.cy}]\n  distortion_model: radtan\n  distortion_coeffs: {list(lens.dist)}\n"
                                   f"  resolution: [{lens.width}, {lens.height}]\n")
    elif calib == "cameras.txt":
        (drive / calib).write_text(f"1 OPENCV {lens.width} {lens.height} {lens.fx} {lens.fy} {lens.cx + 0.5} "
                                   f"{lens.cy + 0.5} {' '.join(map(str, lens.dist))}\n")
    elif calib == "intrinsics.json":
        write_calibration(drive / calib, DASHCAM)                 # for 960x540: scaled to the frames
    else:
        (drive / "gt").mkdir()
        write_calibration(drive / "gt" / "lens.json", lens)
    cfg = FramesConfig(width=480, height=270, calibration="gt/lens.json" if calib == "named" else None)
    seq = load_folder(drive, cfg)
    cam, _ = undistorter(lens)
    np.testing.assert_allclose(seq.camera.K, cam.K, atol=1e-6)
    assert seq.undistorted and seq.lens == lens
    rep = seq.lens_report()
    assert rep["model"] == "opencv" and rep["coeffs"] == list(lens.dist) and rep["source"].endswith(
        "lens.json" if calib == "named" else calib)
    raw = _edge_rows(_edge_frame(lens)[:, :, 0])
    assert _dist_from_line(raw).max() > 2.0
    pts = _edge_rows(seq.images[0][:, :, 0])
    assert len(pts) > 60 and _dist_from_line(pts).max() < 0.15


def test_pinhole_intrinsics_load_as_before(tmp_path):
    from cloudaug.config import FramesConfig
    from cloudaug.io.frames import load_folder
    drive = tmp_path / "d"
    drive.mkdir()
    img = np.random.default_rng(0).integers(0, 255, (48, 160, 3), np.uint8)
    for i in range(2):
        cv2.imwrite(str(drive / f"{i}.png"), img)
    cam = Camera.from_fov(160, 48, 90)
    (drive / "intrinsics.json").write_text(json.dumps(cam.to_dict()))
    (drive / "cameras.txt").write_text("1 OPENCV 160 48 80 80 80 24 -0.3 0 0 0\n")   # intrinsics.json wins
    seq = load_folder(drive, FramesConfig(width=160, height=48))
    np.testing.assert_array_equal(seq.camera.K, cam.K)
    assert not seq.undistorted and seq.lens_report() is None
    assert np.array_equal(seq.images[0], img[:, :, ::-1])


def test_video_with_cameras_txt_beside(tmp_path):
    from cloudaug.config import FramesConfig
    from cloudaug.io.frames import load_video
    from cloudaug.io.layouts import layout_of
    lens = DASHCAM.scaled(320, 180)
    vid = tmp_path / "drive.avi"
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"MJPG"), 30, (320, 180))
    for _ in range(3):
        w.write(_edge_frame(lens))
    w.release()
    (tmp_path / "cameras.txt").write_text(f"1 OPENCV 320 180 {lens.fx} {lens.fy} {lens.cx + 0.5} {lens.cy + 0.5} "
                                          f"{' '.join(map(str, lens.dist))}\n")
    seq = load_video(vid, FramesConfig(width=320, height=180))
    assert seq.undistorted and len(seq) == 3
    assert tmp_path / "cameras.txt" in layout_of(vid).files(vid)     # part of the input fingerprint
    assert _dist_from_line(_edge_rows(seq.images[0][:, :, 0])).max() < 0.5   # MJPEG-compressed


def test_named_calibration_missing(tmp_path):
    from cloudaug.config import FramesConfig
    from cloudaug.io.frames import load_folder
    drive = tmp_path / "d"
    drive.mkdir()
    for i in range(2):
        cv2.imwrite(str(drive / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(CloudaugError, match="frames.calibration: calibration file not found: nope.yaml"):
        load_folder(drive, FramesConfig(width=8, height=8, calibration="nope.yaml"))



def test_input_fingerprint_covers_the_calibration_in_use(tmp_path):
    """The fingerprint changes with the content of a calibration file named by
    frames.calibration (outside the drive too) and of intrinsics.json beside a video,
    and stays put when only an unused file changes."""
    from cloudaug.pipeline import input_fingerprint
    drive = tmp_path / "d"
    drive.mkdir()
    for i in range(2):
        cv2.imwrite(str(drive / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    calib = tmp_path / "cam.yaml"
    calib.write_text("a")
    named = input_fingerprint(drive, str(calib))
    assert named != input_fingerprint(drive)
    calib.write_text("b")
    changed = input_fingerprint(drive, str(calib))
    assert changed != named
    (tmp_path / "unused.yaml").write_text("x")
    assert input_fingerprint(drive, str(calib)) == changed

    vid = tmp_path / "v" / "drive.mp4"
    vid.parent.mkdir()
    vid.write_bytes(b"not decoded here")
    bare = input_fingerprint(vid)
    (vid.parent / "intrinsics.json").write_text("{}")
    with_intrinsics = input_fingerprint(vid)
    (vid.parent / "intrinsics.json").write_text('{"fx": 1}')
    assert len({bare, with_intrinsics, input_fingerprint(vid)}) == 3

def test_generate_undistorts_a_distorted_drive_and_reports_the_lens(tmp_path):
    """The bundled sample drive seen through a barrel lens (its frames remapped through the
    lens, its depth warped into the undistorted pinhole): generate undistorts the frames
    back (they match the original pinhole frames resampled into the stored camera), stores
    that pinhole's K and records the lens in the quality report."""
    from pathlib import Path

    from cloudaug.config import load_config
    from cloudaug.data import open_dataset
    from cloudaug.io.frames import list_frame_files, load_folder
    from cloudaug.pipeline import generate
    root = Path(__file__).resolve().parents[1] / "datasets" / "sample"
    orig = read_intrinsics(root / "intrinsics.json")
    lens = Lens(orig.width, orig.height, orig.fx * 1.3, orig.fy * 1.3, orig.cx, orig.cy, "opencv", (-0.25, 0.06, 0, 0))
    cam_u, _ = undistorter(lens)
    mx, my = distort_maps(lens, orig)
    assert mx.min() >= 0 and mx.max() <= orig.width - 1          # every lens ray lies inside the original view
    drive = tmp_path / "barrel"
    (drive / "frames").mkdir(parents=True)
    (drive / "gt" / "depth").mkdir(parents=True)
    files = list_frame_files(root / "frames")[:24]
    for f in files:
        cv2.imwrite(str(drive / "frames" / f"{f.stem}.png"), cv2.remap(cv2.imread(str(f)), mx, my, cv2.INTER_LINEAR))
    M = orig.K @ np.linalg.inv(cam_u.K)                          # undistorted pixel -> original pixel
    for f in sorted((root / "gt" / "depth").iterdir())[:24]:
        d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(drive / "gt" / "depth" / f.name), cv2.warpPerspective(
            d, M, (cam_u.width, cam_u.height), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP))
    lines = (root / "gt" / "poses.txt").read_text().splitlines()[:24]
    (drive / "gt" / "poses.txt").write_text("\n".join(lines) + "\n")
    (drive / "timestamps.txt").write_text("\n".join((root / "timestamps.txt").read_text().split()[:24]) + "\n")
    write_calibration(drive / "intrinsics.json", lens)

    from cloudaug.config import FramesConfig
    seq = load_folder(drive, FramesConfig(width=640, height=192))
    np.testing.assert_allclose(seq.camera.K, cam_u.K)
    ref = cv2.cvtColor(cv2.warpPerspective(cv2.imread(str(files[3])), M, (640, 192), flags=cv2.INTER_LINEAR
                                           | cv2.WARP_INVERSE_MAP), cv2.COLOR_BGR2RGB).astype(float)
    raw = cv2.cvtColor(cv2.imread(str(drive / "frames" / f"{files[3].stem}.png")), cv2.COLOR_BGR2RGB).astype(float)
    err = np.abs(seq.images[3].astype(float) - ref)[4:-4, 4:-4].mean()
    assert err < 4.0 and err < 0.5 * np.abs(raw - ref)[4:-4, 4:-4].mean()

    cfg = load_config(values={"poses.source": "gt/poses.txt", "depth.source": "gt/depth", "frames.width": 160,
                              "frames.height": 48, "clouds.num_points": 16, "trajectories.num": 2})
    out = generate([drive], tmp_path / "barrel.zarr", cfg, progress=False, work=tmp_path / "w")
    with open_dataset(out) as r:
        q = r.attrs["quality"]["frames"]
        K = np.asarray(r["sequences/K"])
        fitted_h = r.attrs["quality"]["depth"]["fitted_camera_height_m"]
    assert abs(fitted_h - 1.5) < 0.03                  # depth and the stored pinhole agree (camera 1.5 m up)
    assert q["lens"]["model"] == "opencv" and q["lens"]["coeffs"] == [-0.25, 0.06, 0, 0]
    assert q["lens"]["source"].endswith("intrinsics.json") and q["lens"]["undistorted"]
    np.testing.assert_allclose(K.reshape(-1, 3, 3)[0], cam_u.scaled(160, 48).K, atol=1e-6)
