"""Rendering drives: format and truth, determinism, the CLI, and every committed drive under sim_data/."""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
from videos import read_video

from vehicle_nlos import drive as drive_format
from vehicle_nlos.cli import main
from vehicle_nlos.errors import ConfigError
from vehicle_nlos.sim.camera import ground_to_image
from vehicle_nlos.sim.scenario import load_scenario
from vehicle_nlos.sim.simulate import make_renderer, render_drive

ROOT = Path(__file__).resolve().parents[1] / "sim_data"
SCENARIOS = sorted((ROOT / "scenarios").glob("*.yaml"))

TINY = """
expect: approach
seed: 7
duration_s: 0.2
fps: 30
camera: {width: 128, height: 96, hfov_deg: 70, yaw_deg: 30, pitch_deg: 14}
vehicle: {x: 2.5, y0: -5.0, speed: [[0, 1.0]]}
floor: {extent: [-4, 6, -8, 5], texel: 0.02}
people:
  - {path: [[0, -0.9, 1.3], [1, 0.5, 1.3]], radiance: 0.08}
codec: {name: CODEC}
"""


def _tiny(tmp_path: Path, codec: str = "h264", name: str = "tiny") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(textwrap.dedent(TINY).replace("CODEC", codec))
    return path


@pytest.mark.parametrize("codec", ["h264", "ffv1"])
def test_same_seed_same_bytes(tmp_path, codec):
    sc = load_scenario(_tiny(tmp_path, codec))
    a = render_drive(sc, tmp_path / "a").parent
    b = render_drive(sc, tmp_path / "b").parent
    for name in ("drive.yaml", "truth.json", f"video{sc.codec.suffix}"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_rendered_drive_follows_the_spec(tmp_path):
    sc = load_scenario(_tiny(tmp_path, "ffv1"))
    d = drive_format.load(render_drive(sc, tmp_path / "out"))
    truth = drive_format.load_truth(d.truth_path)
    assert truth.frames == sc.frames == len(truth.people[0]["rows"]) == len(truth.camera)
    frames = read_video(d.video)
    assert len(frames) == truth.frames and frames[0].shape == (96, 128, 3)
    rows = truth.people[0]["rows"]
    assert [r["t"] for r in rows] == pytest.approx([k / 30 for k in range(truth.frames)], abs=1e-6)
    # a person at the corner edge: in view, and the truth says so; t_emerge is the first los frame
    assert any(r["los"] for r in rows)
    assert truth.people[0]["t_emerge"] == next(r["t"] for r in rows if r["los"])
    assert all(r["los"] for r in rows if r["pixels"] > 0)
    r0 = rows[0]
    assert r0["bearing"] == pytest.approx(np.degrees(np.arctan2(0.9, 1.3)), abs=1e-3)
    assert r0["dist"] == pytest.approx(np.hypot(0.9, 1.3), abs=1e-4)
    # drive.yaml's homography is the first frame's, up to a small calibration error
    H_true, H_cal = truth.homography(0), d.image_to_ground
    pix = np.array([[64.0, 80.0, 1.0], [30.0, 70.0, 1.0], [100.0, 90.0, 1.0]])
    g_true = pix @ H_true.T
    g_cal = pix @ H_cal.T
    err = np.hypot(*(g_true[:, :2] / g_true[:, 2:] - g_cal[:, :2] / g_cal[:, 2:]).T)
    assert np.all(err < 0.2) and np.any(err > 1e-4)


def test_truth_homography_maps_pixels_to_the_rendered_floor(tmp_path):
    sc = load_scenario(_tiny(tmp_path))
    renderer, _ = make_renderer(sc)
    frame = renderer.render(0.1)
    H = frame.pose.image_to_ground(renderer.K)
    # project ground points into the image with an independent model and back
    G = np.array([[1.0, -1.0], [0.5, -2.5], [2.0, -0.5]])
    p = (ground_to_image(renderer.K, frame.pose.R, frame.pose.c) @ np.column_stack([G, np.ones(3)]).T).T
    uv = p[:, :2] / p[:, 2:]
    # the camera-frame ray of those pixels meets the floor at G
    rays = np.column_stack([uv, np.ones(3)]) @ np.linalg.inv(renderer.K).T @ frame.pose.R
    hit = frame.pose.c[None, :2] - frame.pose.c[2] * rays[:, :2] / rays[:, 2:3]
    np.testing.assert_allclose(hit, G, atol=1e-9)
    back = np.column_stack([uv, np.ones(3)]) @ H.T
    np.testing.assert_allclose(back[:, :2] / back[:, 2:], G, atol=1e-9)


def test_a_right_hand_corner_is_the_mirror_image(tmp_path):
    """``side: right``: the same scene mirrored, as a camera yawed right sees a corner on the right of the
    road; every homography holds the reflection (drive-format.md), so a pixel of the flipped frame goes
    to the same corner-frame point as its mirror pixel did, and the people's truth is unchanged."""
    left = load_scenario(_tiny(tmp_path, "ffv1"))
    right = dataclasses.replace(left, side="right")
    a = drive_format.load(render_drive(left, tmp_path / "left"))
    b = drive_format.load(render_drive(right, tmp_path / "right"))
    fa, fb = read_video(a.video, grey=True), read_video(b.video, grey=True)
    assert len(fa) == len(fb) == left.frames
    assert all(np.array_equal(x[:, ::-1], y) for x, y in zip(fa, fb))
    ta, tb = drive_format.load_truth(a.truth_path), drive_format.load_truth(b.truth_path)
    assert ta.people == tb.people
    w = left.camera.width
    pix = np.array([[10.0, 80.0, 1.0], [64.0, 60.0, 1.0], [120.0, 90.0, 1.0]])
    mirrored = pix * [-1.0, 1.0, 1.0] + [w - 1.0, 0.0, 0.0]
    for Ha, Hb in [(a.image_to_ground, b.image_to_ground), *((ta.homography(k), tb.homography(k)) for k in (0, 5))]:
        assert np.linalg.det(Ha) * np.linalg.det(Hb) < 0 and Hb[2, 2] == pytest.approx(1.0)
        ga, gb = pix @ Ha.T, mirrored @ Hb.T
        np.testing.assert_allclose(gb[:, :2] / gb[:, 2:], ga[:, :2] / ga[:, 2:], atol=1e-9)


def test_cli_renders_and_reports_bad_scenarios(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["sim", str(_tiny(tmp_path)), str(out), "--frames", "2", "--quiet"]) == 0
    assert drive_format.load_truth(out / "truth.json").frames == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("expect: approach\npeople: [{path: [[0, -3, 0.1]]}]\n")
    assert main(["sim", str(bad), str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "people[0].path" in err


def test_cli_renders_every_scenario_of_a_root_with_a_progress_bar(tmp_path, capsys):
    """``sim --all ROOT`` renders each ROOT/scenarios/*.yaml into ROOT/<name>/, drawing a bar per drive;
    a root without scenarios, or a scenario given as well, is one clear error."""
    (tmp_path / "scenarios").mkdir()
    for name in ("one", "two"):
        _tiny(tmp_path / "scenarios", name=name)
    assert main(["sim", "--all", str(tmp_path), "--frames", "3"]) == 0
    for name in ("one", "two"):
        assert drive_format.load_truth(tmp_path / name / "truth.json").frames == 3
    err = capsys.readouterr().err
    assert "3/3" in err and err.count("\n") == 2  # one bar per drive, each closed with its line
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["sim", "--all", str(empty)]) == 2
    assert "scenarios" in capsys.readouterr().err
    assert main(["sim", str(_tiny(tmp_path)), "--all", str(tmp_path)]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["sim", str(_tiny(tmp_path))]) == 2
    assert "OUTDIR" in capsys.readouterr().err


@pytest.mark.parametrize("text, key", [
    ("expect: maybe\n", "expect"),
    ("expect: negative\ncamera: {widht: 3}\n", "camera.widht"),
    ("expect: negative\ncamera: {width: 644}\n", "camera.width/height"),
    ("expect: negative\ncamera: {width: 600}\ncodec: {name: h264}\n", "camera.width"),
    ("expect: negative\ncodec: {name: vp9}\n", "codec.name"),
    ("expect: negative\nvehicle: {speed: [[0, fast]]}\n", "vehicle.speed[0]"),
    ("expect: negative\nfps: -3\n", "fps"),
    ("expect: negative\nside: up\n", "side"),
    # values that raised deep in the renderer (ZeroDivisionError, OverflowError, an x264 traceback)
    ("expect: negative\nfps: .nan\n", "fps"),
    ("expect: negative\nfps: 2000\n", "fps"),  # a drive replay refuses
    ("expect: negative\ncamera: {hfov_deg: 0}\n", "camera.hfov_deg"),
    ("expect: negative\nfloor: {texel: 0}\n", "floor.texel"),
    ("expect: negative\nfloor: {extent: [5, -5, 0, 10]}\n", "floor.extent"),
    ("expect: negative\nsensor: {gamma: 0}\n", "sensor.gamma"),
    ("expect: negative\ncodec: {preset: turbo}\n", "codec.preset"),
    ("expect: negative\ncalibration_error: {angle_deg: -1}\n", "calibration_error.angle_deg"),
    ("expect: approach\npeople: [{radius: 0.3}]\n", "people[0].path"),  # a person without a path
    ("expect: approach\npeople: [{path: [[0, -5, 2], [5, 0, 2]], radius: 0}]\n", "people[0].radius"),
])
def test_scenario_errors_name_the_key(tmp_path, text, key):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert exc.value.key == key and str(path) in str(exc.value)


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_committed_drive_validates(scenario):
    sc = load_scenario(scenario)
    d = drive_format.load(ROOT / sc.name / "drive.yaml")
    truth = drive_format.load_truth(d.truth_path)
    doc = json.loads(d.truth_path.read_text())
    assert doc["expect"] == sc.expect and doc["scenario"] == sc.name
    assert truth.frames == sc.frames == len(truth.camera)
    assert d.fps == sc.fps and (d.camera.width, d.camera.height) == (sc.camera.width, sc.camera.height)
    cap = cv2.VideoCapture(str(d.video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == truth.frames
    ok, img = cap.read()
    assert ok and img.shape[:2] == (sc.camera.height, sc.camera.width)
    for person in truth.people:
        assert len(person["rows"]) == truth.frames
    emerges = [p["t_emerge"] for p in truth.people if p["t_emerge"] is not None]
    if sc.expect == "approach":
        assert emerges, "an approach drive needs someone who emerges"


def test_committed_lossless_drive_is_what_the_code_renders(tmp_path):
    """The first frames of the committed FFV1 drive, re-rendered now, are what was committed.

    Bit for bit on the numpy build that rendered it; another build's SIMD kernels change the
    last bit of the float arithmetic (1e-16 relative), which moves a grey level that was within
    that of a rounding edge by one: allowed for at most 1 pixel in 10^4, nothing larger (a change
    of the renderer moves most pixels).
    """
    sc = load_scenario(ROOT / "scenarios" / "parked_approach_lossless.yaml")
    fresh = drive_format.load(render_drive(sc, tmp_path / "again", max_frames=3))
    committed = drive_format.load(ROOT / sc.name / "drive.yaml")
    np.testing.assert_allclose(fresh.image_to_ground, committed.image_to_ground, rtol=1e-13, atol=0)
    a, b = cv2.VideoCapture(str(fresh.video)), cv2.VideoCapture(str(committed.video))
    for _ in range(3):
        (ok_a, img_a), (ok_b, img_b) = a.read(), b.read()
        assert ok_a and ok_b
        diff = np.abs(img_a[..., 0].astype(int) - img_b[..., 0].astype(int))  # grey: the channels are equal
        assert diff.max() <= 1 and np.count_nonzero(diff) <= diff.size * 1e-4
    t_fresh = json.loads(fresh.truth_path.read_text())
    t_comm = json.loads(committed.truth_path.read_text())
    assert t_fresh["people"][0]["rows"] == t_comm["people"][0]["rows"][:3]
    for got, want in zip(t_fresh["camera"], t_comm["camera"][:3], strict=True):
        assert got["t"] == want["t"]
        np.testing.assert_allclose(got["image_to_ground"], want["image_to_ground"], rtol=1e-13, atol=1e-18)


def test_rendered_hidden_person_darkens_only_the_floor_that_sees_past_the_edge(tmp_path):
    sc = load_scenario(_tiny(tmp_path))
    person = dataclasses.replace(sc.scene.people[0], path=((0.0, -3.0, 1.5), (1.0, -3.0, 1.5)))
    with_p = dataclasses.replace(sc, scene=dataclasses.replace(sc.scene, people=(person,)))
    without = dataclasses.replace(sc, scene=dataclasses.replace(sc.scene, people=()))
    (ra, _), (rb, _) = make_renderer(with_p), make_renderer(without)
    a, b = ra.render(0.0), rb.render(0.0)
    assert a.person_pixels == [0] and a.person_los == [False]
    H = b.pose.image_to_ground(rb.K)
    u, v = np.meshgrid(np.arange(128), np.arange(96))
    g = np.stack([u, v, np.ones_like(u)], -1) @ H.T
    X, Y = g[..., 0] / g[..., 2], g[..., 1] / g[..., 2]
    floor = ((rb.rays @ b.pose.R.astype(np.float32))[..., 2] < 0) & (X >= 0) & (Y <= 0) & (np.hypot(X, Y) < 3)
    psi = np.degrees(np.arctan2(X, -Y))
    bearing = np.degrees(np.arctan2(3.0, 1.5))
    diff = a.radiance - b.radiance
    assert np.all(diff[floor & (psi < bearing - 15)] == 0.0)
    assert np.all(diff[floor & (psi > bearing + 15)] < 0.0)
