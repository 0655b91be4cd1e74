"""`cloudaug report` (HTML, checked in headless Chromium), the Hub-ready card and
`cloudaug show --rerun` (read back with the Rerun SDK)."""
from __future__ import annotations

import dataclasses
import re
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from cloudaug.cli import main
from cloudaug.config import load_config
from cloudaug.data import open_dataset
from cloudaug.pipeline import generate
from cloudaug.shards import write_dataset
from cloudaug.shards.card import size_category
from cloudaug.shards.meta import DatasetMeta
from cloudaug.shards.schema import FORMAT_NAME, SCHEMA_VERSION
from cloudaug.shards.synthetic import synthetic_content
from cloudaug.viz import quality
from cloudaug.viz.frames import drive_frames
from cloudaug.viz.report import Limits, write_report

SAMPLE = Path(__file__).resolve().parent.parent / "datasets" / "sample"
SMALL = {"frames.width": 320, "frames.height": 96, "clouds.num_points": 512,
         "poses.source": "gt/poses.txt", "depth.source": "gt/depth"}


@pytest.fixture(scope="module")
def sample_ds(tmp_path_factory):
    """The bundled sample drive with its recorded poses and depth, at a small size."""
    out = tmp_path_factory.mktemp("sample") / "sample.zarr"
    return generate(SAMPLE, out, load_config(values=SMALL), progress=False)


@pytest.fixture(scope="module")
def multi_ds(tmp_path_factory):
    """Two drives (every 2nd frame, 4 offsets); drive b is deleted after the build, so
    the report has frames for a and must say that b's are gone."""
    root = tmp_path_factory.mktemp("fleet")
    (root / "drives").mkdir()
    (root / "drives" / "a").symlink_to(SAMPLE)
    shutil.copytree(SAMPLE, root / "drives" / "b")
    cfg = load_config(values={**SMALL, "frames.stride": 2, "trajectories.num": 4})
    path = generate(root / "drives", root / "fleet.zarr", cfg, progress=False)
    shutil.rmtree(root / "drives" / "b")
    return path


# ----------------------------------------------------------------------------- browser

@pytest.fixture(scope="module")
def browser():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium; `make setup` tries)")
    pw = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
    with pw.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe)
        yield b
        b.close()


def open_page(browser, html: Path):
    """Load the page with every request but file:// blocked; wait for every figure.
    Returns (page, console errors, blocked requests)."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    errors, blocked = [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))

    def route(r):
        if r.request.url.startswith("file://"):
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()
    page.route("**/*", route)
    page.goto(html.resolve().as_uri())
    page.wait_for_function("document.body.dataset.plots === 'ready'", timeout=60_000)
    return page, errors, blocked


def colour_fraction(png: bytes) -> float:
    """Share of clearly coloured pixels (points, markers, bars; not white, grey or text)."""
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    return float(((hsv[..., 1] > 60) & (hsv[..., 2] > 40)).mean())


def check_page(browser, html: Path, n_plots: int) -> object:
    page, errors, blocked = open_page(browser, html)
    assert errors == [], f"JavaScript console errors: {errors}"
    assert blocked == [], f"the page made network requests: {blocked}"
    plots = page.locator(".plot")
    assert plots.count() == n_plots
    for k in range(n_plots):
        el = plots.nth(k)
        el.scroll_into_view_if_needed()
        frac = colour_fraction(el.screenshot())
        assert frac > 0.002, f"plot {el.get_attribute('id')} looks blank ({frac:.4%} coloured pixels)"
    return page


def test_sample_report_in_chromium(browser, sample_ds, tmp_path):
    html = write_report(sample_ds, tmp_path / "report.html")
    assert html.stat().st_size < 8e6
    page = check_page(browser, html, n_plots=3 + 2)                # 3 clouds, BEV, labels
    # a sound build, but the sample's 50 frames turn 20 degrees left and never right: the one
    # warning is that its data show no right bend
    assert page.locator("#verdict").get_attribute("class") == "banner warn"
    warned = page.locator("#quality tr.warn").all_inner_texts()
    assert len(warned) == 1 and "right bend" in warned[0], warned
    thumbs = page.locator(".thumbs img")
    assert thumbs.count() == 6
    assert page.evaluate("[...document.querySelectorAll('.thumbs img')].every(i => i.naturalWidth == 320)")
    # the slider shows one offset at a time: its reference first, then whichever step is taken
    vis = page.evaluate("""() => {
        const gd = document.getElementById('fig-cloud-0');
        const shown = () => gd.data.filter(t => t.visible === true).map(t => t.name);
        const out = [shown()];
        Plotly.restyle(gd, gd.layout.sliders[0].steps[0].args[0]);
        out.push(shown());
        return out; }""")
    assert vis[0] == ["cloud s=+0.00 m", "look-ahead target", "camera"]
    assert vis[1][0].startswith("cloud s=-2.00") and len(vis[1]) == 3
    page.close()


def test_multi_sequence_report_in_chromium(browser, multi_ds, tmp_path):
    html = write_report(multi_ds, tmp_path / "report.html", Limits(clouds=2, thumbnails=8))
    page = check_page(browser, html, n_plots=2 + 2)
    refs = page.evaluate("document.getElementById('fig-bev').data.filter(t => t.name.startsWith('reference'))"
                         ".map(t => t.name)")
    assert refs == ["reference a", "reference b"]
    text = page.inner_text("#frames")
    assert "b: the input drive" in text and "is not on disk here" in text
    assert page.locator(".thumbs img").count() >= 1               # a's frames are still there
    assert "a frame" in text and "b frame" not in text
    page.close()


# ----------------------------------------------------------------------------- page content

def test_page_is_self_contained_and_states_its_subsampling(sample_ds, tmp_path):
    html = write_report(sample_ds, tmp_path / "r.html", Limits(cloud_points=100, bev_points=50, thumbnails=2))
    s = html.read_text()
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)=['\"]?(https?:)?//", s)
    assert s.count("<script>") == 2                                # plotly.js once, then the figures
    assert "100 of 512 points per cloud" in s
    with open_dataset(sample_ds) as r:
        n_syn = int((r["samples/offset"] != 0).sum())
        n_bases = len(np.unique(r["samples/frame"]))
    assert f"50 of {n_syn} synthetic cameras drawn" in s
    assert f"2 of {n_bases} base frames, spread evenly" in s
    assert "cloudaug generate" in s and "--set" in s               # the equivalent command
    assert "task_categories" in s                                  # the card


@pytest.mark.parametrize("fmt", ["zarr", "hdf5"])
def test_bad_quality_is_visibly_bad(tmp_path, fmt):
    content = synthetic_content(num_frames=12, num_points=64, seed=1)
    content.attrs["quality"] = {
        "poses": {"registered_ratio": 0.6, "ate_pct_of_path": 3.0, "rot_err_deg": 0.1, "height_drift": 0.6},
        "depth": {"scale_method": "camera_height", "scale_factor": 1.4},
        "synthesis": {"samples": 36, "under_filled_samples": 9}}
    p = write_dataset(tmp_path / f"bad.{'zarr' if fmt == 'zarr' else 'h5'}", content, format=fmt)
    s = write_report(p, tmp_path / "r.html").read_text()
    assert "class='banner bad'" in s and "BAD: 5 checks fail" in s
    assert "# cloudaug dataset" in s                               # the card, from either format
    assert "does not record its input drives" in s                 # no inputs, no frames


def _meta(**attrs) -> DatasetMeta:
    """Typed metadata of a dataset whose root attributes are `attrs` (plus the header)."""
    return DatasetMeta.from_attrs({"format": FORMAT_NAME, "schema_version": list(SCHEMA_VERSION), **attrs})


def test_judge_thresholds():
    def verdicts(q, **attrs):
        return {c.name: c.verdict for c in quality.judge(_meta(quality=q, **attrs))}
    good = verdicts({"poses": {"registered_ratio": 1.0, "ate_pct_of_path": 0.1, "rot_err_deg": 0.2,
                               "scale_error_pct": -0.5, "mean_reproj_error_px": 0.3, "height_drift": 0.05},
                     "depth": {"scale_method": "median_sfm", "scale_factor": 1.02, "absrel": 0.04},
                     "synthesis": {"samples": 100, "under_filled_samples": 0}})
    assert set(good.values()) == {"ok"} and len(good) == 10, good
    v = verdicts({"poses": {"registered_ratio": 0.94, "ate_pct_of_path": 0.5, "rot_err_deg": 3.0,
                            "scale_error_pct": -4.0, "mean_reproj_error_px": 1.5, "warnings": ["x"]},
                  "depth": {"scale_method": "median_sfm", "scale_factor": 0.9, "absrel": 0.3},
                  "clouds": {"frames_under_min_points": 2, "min_points": 40, "no_valid_depth": 2},
                  "synthesis": {"samples": 100, "under_filled_samples": 3, "samples_dropped_empty": 1,
                                "n_valid_per_offset": {"+0.000": {"empty": 1}}}})
    assert v == {"registered keyframes": "bad", "ATE vs ground truth": "warn",
                 "rotation error vs ground truth": "bad", "metric scale error vs ground truth": "warn",
                 "mean reprojection error": "warn", "pose pipeline warning": "warn",
                 "depth scale check (median_sfm)": "warn", "AbsRel vs ground truth (20 m)": "bad",
                 "frames with fewer than 40 cloud points": "warn", "empty clouds dropped": "warn",
                 "samples": "ok", "under-filled samples (n_valid < points per sample)": "warn",
                 "empty clouds (n_valid = 0)": "bad"}
    # the configured registered ratio is the threshold, and no ground truth is said plainly
    assert verdicts({"poses": {"registered_ratio": 0.8}}, config={"poses": {"min_registered_ratio": 0.75}}) == \
        {"registered keyframes": "ok", "ATE vs ground truth": "info"}
    # several sequences: each judged under its own name
    per = quality.judge(_meta(quality={"per_sequence": {"a": {"poses": {"registered_ratio": 1.0}},
                                                          "b": {"poses": {"registered_ratio": 0.5}}}}))
    assert [(c.scope, c.verdict) for c in per if c.name == "registered keyframes"] == [("a", "ok"), ("b", "bad")]
    assert quality.overall(per) == "bad"


def _arc_drive(radii_and_lengths, step=0.5):
    """Camera poses (x right, y down, z forward; world z up) along arcs of the given signed
    radii (> 0 turns left, inf straight), each `length` metres long."""
    x = y = yaw = 0.0
    T = []
    for radius, length in radii_and_lengths:
        for _ in range(int(length / step)):
            f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            down = np.array([0.0, 0.0, -1.0])
            M = np.eye(4)
            M[:3, :3] = np.stack([np.cross(down, f), down, f], axis=1)
            M[:3, 3] = (x, y, 1.5)
            T.append(M)
            x, y = x + step * np.cos(yaw), y + step * np.sin(yaw)
            yaw += step / radius if np.isfinite(radius) else 0.0
    return np.array(T)


def test_bend_coverage_from_the_look_ahead_geometry():
    """Reference labels of a drive along known arcs: a 40-m arc (tighter than 12 look-aheads
    = 60 m) is a bend on its side, a 100-m arc is not; the drive without right bends warns."""
    from cloudaug.labels import delta_x, lookahead_targets
    L = 5.0
    T = _arc_drive([(np.inf, 50), (40.0, 50), (np.inf, 50), (-100.0, 50), (np.inf, 10)])
    tg = lookahead_targets(T, L)
    idx = np.flatnonzero(tg.valid)
    dx = np.array([delta_x(T[i], tg.position_w[i]) for i in idx])
    cov = quality.bend_coverage(dx, np.zeros(len(dx)), None, L)
    # left: the 50 m of the 40-m arc, less the look-ahead that reaches into the straight after it,
    # plus the 5 m before it whose target already lies on it (in part)
    assert 0.20 < cov["left"] < 0.27 and cov["right"] == 0.0
    assert {c.name.split()[-2]: c.verdict for c in quality.coverage_checks(cov)} == {"left": "ok", "right": "warn"}
    assert quality.sparse_bend_sides(cov) == ["right"]          # what `cloudaug inspect` warns about
    # heading-perturbed and shifted samples are not the drive's bends
    cov2 = quality.bend_coverage(np.r_[dx, np.full(500, 3.0)], np.r_[np.zeros(len(dx)), np.full(500, 1.0)],
                                 np.zeros(len(dx) + 500), L)
    assert cov2 == cov


def test_drive_frames_are_the_stored_frames(multi_ds, tmp_path):
    from cloudaug.config import FramesConfig
    from cloudaug.io.frames import load_sequence
    with open_dataset(multi_ds) as r:
        meta = r.meta
    a, b = drive_frames(meta, multi_ds)
    assert a.available and not b.available
    seq = load_sequence(SAMPLE, FramesConfig(width=320, height=96, stride=2))
    lo = a.frame_range[0]
    for j in (0, 7, len(seq) - 1):
        assert np.array_equal(a.read(lo + j), seq.images[j])
    # a drive that changed since the build is not trusted
    changed = tmp_path / "changed"
    shutil.copytree(SAMPLE, changed)
    first = sorted((changed / "frames").iterdir())[0]
    first.write_bytes(first.read_bytes()[:-10])
    meta = dataclasses.replace(meta, inputs=[{**meta.inputs[0], "path": str(changed)}])
    (d,) = drive_frames(meta, multi_ds)
    assert not d.available and "has changed" in d.reason


def test_cli_report_and_errors(sample_ds, tmp_path):
    r = CliRunner()
    res = r.invoke(main, ["report", str(sample_ds), "--out", str(tmp_path / "r.html"), "--clouds", "1",
                          "--thumbnails", "0"])
    assert res.exit_code == 0, res.output
    assert res.output.strip().endswith("MB)") and (tmp_path / "r.html").exists()
    for args, msg in (([str(tmp_path / "nothing.zarr")], "no such dataset"),
                      ([str(tmp_path)], "not a cloudaug dataset"),
                      ([str(sample_ds), "--out", str(tmp_path / "no" / "r.html")], "does not exist")):
        if "--out" not in args:
            args = args + ["--out", str(tmp_path / "x.html")]
        res = r.invoke(main, ["report", *args])
        assert res.exit_code == 2 and res.output.startswith("error: ") and msg in res.output, res.output
        assert res.output.strip().count("\n") == 0


# ----------------------------------------------------------------------------- card

def test_card_is_hub_ready(sample_ds):
    text = (sample_ds / "README.md").read_text()
    assert text.startswith("---\n")
    head, prose = text[4:].split("\n---\n", 1)
    meta = yaml.safe_load(head)
    assert "license" in meta and "set your data's license" in head
    assert meta["task_categories"] == ["robotics"] and "point-cloud" in meta["tags"]
    with open_dataset(sample_ds) as r:
        S, N = r.num_samples, r.num_points
        counts = {s: len(r.split(s)) for s in ("train", "val", "test")}
    assert meta["size_categories"] == [size_category(S)]
    info = meta["dataset_info"]
    assert {s["name"]: s["num_examples"] for s in info["splits"]} == counts
    feats = {f["name"]: f["dtype"] for f in info["features"]}
    assert feats["points"] == {"array2_d": {"shape": [N, 3], "dtype": "float32"}}
    assert feats["dx"] == "float32" and feats["n_valid"] == "int32"
    assert prose.startswith("# cloudaug dataset") and "hf upload" in prose


def test_size_categories():
    assert [size_category(n) for n in (0, 999, 1000, 54_321, 2_000_000)] == \
        ["n<1K", "n<1K", "1K<n<10K", "10K<n<100K", "1M<n<10M"]


# ----------------------------------------------------------------------------- rerun

def test_rerun_recording_reads_back(sample_ds, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install -e '.[viz]')")
    from rerun.chunk import RrdReader

    res = CliRunner().invoke(main, ["show", str(sample_ds), "--rerun", str(tmp_path / "d.rrd")])
    assert res.exit_code == 0, res.output
    with open_dataset(sample_ds) as r:
        frames = np.unique(r["samples/frame"])
        offsets = np.unique(r["samples/offset"])
        N = r.num_points
    chunks = RrdReader(tmp_path / "d.rrd").stream().to_chunks()
    paths = {c.entity_path for c in chunks}
    names = ["reference" if o == 0 else f"{'right' if o > 0 else 'left'}_{abs(o):.2f}" for o in offsets]
    want = {"/world/sample/trajectory", "/world/sample/camera", "/world/sample/camera/image"}
    want |= {f"/world/sample/offsets/{n}/cloud" for n in names} | {f"/world/sample/offsets/{n}" for n in names}
    want |= {f"/labels/sample/{k}/{n}" for k in ("dx", "steer", "n_valid") for n in names}
    assert want <= paths, sorted(want - paths)

    def column(path, name):
        out = []
        for c in chunks:
            if c.entity_path == path and not c.is_static:
                out += c.to_record_batch().column(name).to_pylist()
        return out
    assert sorted(column("/world/sample/camera", "frame")) == frames.tolist()
    assert sorted(column("/world/sample/camera/image", "frame")) == frames.tolist()
    assert sorted(column("/world/sample/offsets/reference/cloud", "frame")) == frames.tolist()
    pos = [c for c in chunks if c.entity_path == "/world/sample/offsets/reference/cloud"][0].to_record_batch()
    col = [n for n in pos.schema.names if n.endswith("positions")][0]
    assert len(pos.column(col)[0]) == N
    # a long drive can be logged in part: base frames spread evenly
    res = CliRunner().invoke(main, ["show", str(sample_ds), "--rerun", str(tmp_path / "e.rrd"), "--rerun-frames", "5"])
    assert res.exit_code == 0, res.output
    got = sorted(f for c in RrdReader(tmp_path / "e.rrd").stream().to_chunks()
                 if c.entity_path == "/world/sample/camera" and not c.is_static
                 for f in c.to_record_batch().column("frame").to_pylist())
    assert len(got) == 5 and got[0] == frames[0] and got[-1] == frames[-1]


def test_rerun_missing_says_how_to_install(sample_ds, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)                # import rerun -> ImportError
    res = CliRunner().invoke(main, ["show", str(sample_ds), "--rerun", str(tmp_path / "d.rrd")])
    assert res.exit_code == 2 and res.output.count("\n") == 1
    assert "pip install 'cloudaug[viz]'" in res.output
    res = CliRunner().invoke(main, ["show", str(sample_ds)])
    assert res.exit_code == 2 and "--rerun" in res.output
