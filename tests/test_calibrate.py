"""calibrate: image_to_ground from mounting + corner/wall pixels, or from ground points."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vehicle_nlos import drive, geometry
from vehicle_nlos.calibrate import from_mounting, from_points, vehicle_ground_to_image
from vehicle_nlos.cli import main
from vehicle_nlos.errors import GeometryError

def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    x, y, _ = geometry.apply_homography(H, pts[..., 0], pts[..., 1])
    return np.stack([x, y], axis=-1)


K = np.array([[680.0, 0.0, 480.0], [0.0, 680.0, 270.0], [0.0, 0.0, 1.0]])


def test_pitch_puts_the_aimed_floor_point_on_the_principal_point() -> None:
    h, pitch, yaw = 1.3, 20.0, 10.0
    d = h / np.tan(np.radians(pitch))
    G = vehicle_ground_to_image(K, h, pitch, yaw_deg=yaw)
    aim = d * np.array([np.cos(np.radians(yaw)), np.sin(np.radians(yaw))])
    np.testing.assert_allclose(apply_homography(G, aim), [480.0, 270.0], atol=1e-9)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_mounting_gives_the_corner_frame_of_the_spec(side: float) -> None:
    """Left-hand corner: right-handed frame; right-hand corner: the mirror (det < 0)."""
    G = vehicle_ground_to_image(K, 1.4, 18.0, roll_deg=1.5)
    corner, wall = np.array([6.0, 3.0 * side]), np.array([3.0, 3.0 * side])
    H = from_mounting(K, 1.4, 18.0, apply_homography(G, corner), apply_homography(G, wall), roll_deg=1.5)
    # vehicle-frame floor points and where the spec puts them in the corner frame
    pts = np.array([corner, corner + [0.0, -side], corner + [1.0, 0.0], wall])
    expect = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -3.0]])
    np.testing.assert_allclose(apply_homography(H, apply_homography(G, pts)), expect, atol=1e-9)
    assert np.sign(np.linalg.det(H)) == side


def test_four_points_recover_the_homography_and_reject_degenerate() -> None:
    G = vehicle_ground_to_image(K, 1.3, 25.0)
    ground = np.array([[0.5, -0.5], [2.0, -0.3], [2.5, -2.5], [0.3, -2.0], [1.0, -1.0]])
    corner_to_vehicle = np.array([[0.0, 1.0, 6.0], [-1.0, 0.0, 3.0], [0.0, 0.0, 1.0]])
    pixels = apply_homography(G @ corner_to_vehicle, ground)
    H = from_points(pixels, ground)
    np.testing.assert_allclose(apply_homography(H, pixels), ground, atol=1e-6)
    with pytest.raises(GeometryError, match="at least 4"):
        from_points(pixels[:3], ground[:3])


def test_pixel_above_horizon_is_refused() -> None:
    with pytest.raises(GeometryError, match="horizon"):
        from_mounting(K, 1.3, 10.0, (480.0, 100.0), (400.0, 400.0))


def test_calibrate_command_updates_the_drive_and_writes_a_parameter_file(tmp_path, capsys) -> None:
    import shutil

    import yaml

    from vehicle_nlos.runtime import load_param_file

    src = drive.load("sim_data/parked_approach/drive.yaml")
    shutil.copy(src.video, tmp_path / src.video.name)
    src.path = tmp_path / "drive.yaml"
    src.video = tmp_path / src.video.name
    drive.save(src)
    G = vehicle_ground_to_image(src.camera.K, 1.3, 15.0)
    (cu, cv), (wu, wv) = apply_homography(G, np.array([[6.0, 2.0], [4.0, 2.0]]))
    rc = main(["calibrate", str(src.path), "--height", "1.3", "--pitch", "15", "--corner", f"{cu},{cv}",
               "--wall", f"{wu},{wv}", "--params", str(tmp_path / "cal.yaml"), "--overlay", str(tmp_path / "ov.png")])
    assert rc == 0 and (tmp_path / "ov.png").stat().st_size > 0
    H = drive.load(src.path).image_to_ground
    np.testing.assert_allclose(apply_homography(H, np.array([[cu, cv], [wu, wv]])), [[0, 0], [0, -2]], atol=1e-9)
    params = yaml.safe_load((tmp_path / "cal.yaml").read_text())["stabilizer"]["ros__parameters"]
    np.testing.assert_allclose(np.reshape(params["image_to_ground"], (3, 3)), H)
    assert params["image_size"] == [640, 360]  # the frames it is for: the stabiliser refuses others
    assert load_param_file(tmp_path / "cal.yaml")["stabilizer"]["image_to_ground"] == params["image_to_ground"]
    assert main(["calibrate", str(src.path), "--height", "1.3"]) == 2
    assert "needs --pitch" in capsys.readouterr().err


def test_calibrate_changes_only_the_homography_of_the_drive(drive_copy) -> None:
    """A recorder's own keys (unknown keys are the spec's to keep) and the video path as written (a
    symlink was resolved to the far target's path) survive a calibration."""
    import yaml

    doc = yaml.safe_load(drive_copy.read_text())
    doc["recorded_at"] = "2026-12-18T10:00:00Z"
    doc["camera"]["distortion"] = [0.1, -0.02, 0.0, 0.0]
    drive_copy.write_text(yaml.safe_dump(doc, sort_keys=False))
    assert main(["calibrate", str(drive_copy), *MOUNTING]) == 0
    after = yaml.safe_load(drive_copy.read_text())
    assert after["corner"]["image_to_ground"] != doc["corner"]["image_to_ground"]
    assert {k: v for k, v in after.items() if k != "corner"} == {k: v for k, v in doc.items() if k != "corner"}


@pytest.mark.parametrize("style", ["block", "flow", "nested", "crlf"])
def test_calibrate_keeps_the_drive_files_comments_and_layout(drive_copy, capsys, style) -> None:
    """Only the nine numbers change, each where it stands: a hand-written drive.yaml's comments (on the
    rows' lines, between them, after the matrix), key order, spacing and line endings stay (PyYAML's dump
    dropped every comment; a first in-place edit lost those inside and just after the value); the old value
    is printed."""
    import yaml

    H = drive.load(drive_copy).image_to_ground.tolist()
    rows = [f"[{', '.join(repr(v) for v in r)}]" for r in H]
    if style == "flow":
        value = f" [{rows[0]},  # row 0\n    {rows[1]},\n    # the horizon row\n    {rows[2]}]  # from the rig"
    elif style == "nested":  # what yaml.safe_dump writes without flow style
        value = "".join(f"\n  - - {r[0]!r}\n    - {r[1]!r}  # row {i}\n    - {r[2]!r}" for i, r in enumerate(H))
    else:
        value = f"\n    - {rows[0]}  # row 0\n    # the horizon row\n    - {rows[1]}\n    - {rows[2]}  # row 2"
    text = (f"# drive 17, test track, 2026-12-01\nformat: 1   # the spec's\n\nvideo: {drive_copy.with_name('video.mp4').name}"
            f"\nfps: 30.0\ncamera:\n  width: 640\n  height: 360\n  K: {drive.load(drive_copy).camera.K.tolist()}\n"
            f"corner:  # by hand\n  image_to_ground:{value}\n  # after the matrix\nrecorder: {{version: 3}}  # ours\n")
    newline = "\r\n" if style == "crlf" else "\n"
    drive_copy.write_bytes(text.replace("\n", newline).encode())
    assert main(["calibrate", str(drive_copy), *MOUNTING]) == 0
    out = capsys.readouterr().out
    assert "not kept" not in out and f"it was {yaml.safe_dump(H, default_flow_style=True, width=10**6).strip()}" in out
    raw = drive_copy.read_bytes().decode()
    assert raw.count("\r\n") == (raw.count("\n") if style == "crlf" else 0)  # the file's own line endings
    after = raw.replace("\r\n", "\n")
    assert not np.allclose(drive.load(drive_copy).image_to_ground, H)
    before_lines, after_lines = text.splitlines(), after.splitlines()
    assert len(after_lines) == len(before_lines)
    changed = [(a, b) for a, b in zip(before_lines, after_lines) if a != b]
    assert changed
    for a, b in changed:  # only numbers changed, before the line's comment
        assert a.partition("#")[2] == b.partition("#")[2] and a.lstrip()[:1] == b.lstrip()[:1]
    comments = [line[line.index("#"):] for line in before_lines if "#" in line]
    assert [line[line.index("#"):] for line in after_lines if "#" in line] == comments  # every one, in place


def test_a_homography_that_cannot_be_edited_in_place_rewrites_the_drive_and_says_so(drive_copy, capsys) -> None:
    """An alias to an anchor used elsewhere: editing the anchor would change the other use too, so the drive
    is written anew from its keys (as before), the other use keeps its value, and the command says so."""
    import yaml

    doc = yaml.safe_load(drive_copy.read_text())
    H = doc["corner"]["image_to_ground"]
    text = drive_copy.read_text().replace("  image_to_ground:", "  image_to_ground: &h")
    drive_copy.write_text(text + "recorder_copy: *h\n")
    assert main(["calibrate", str(drive_copy), *MOUNTING]) == 0
    assert "comments and layout are not kept" in capsys.readouterr().out
    after = yaml.safe_load(drive_copy.read_text())
    assert after["recorder_copy"] == H and after["corner"]["image_to_ground"] != H


@pytest.fixture
def drive_copy(tmp_path):
    """A copy of parked_approach's drive.yaml (the video linked) that calibrate may rewrite."""
    src = drive.load("sim_data/parked_approach/drive.yaml")
    (tmp_path / src.video.name).symlink_to(src.video)
    src.path, src.video = tmp_path / "drive.yaml", tmp_path / src.video.name
    return drive.save(src)


MOUNTING = ["--height", "1.3", "--pitch", "15", "--corner", "170,157", "--wall", "102,203"]  # the region in view


def _replace(args: list[str], flag: str, value: str) -> list[str]:
    args = list(args)
    if flag in args:
        args[args.index(flag) + 1] = value
    else:
        args += [flag, value]
    return args


@pytest.mark.parametrize("flag, value", [
    ("--K", "1,2,3"), ("--K", "a,b,c,d"), ("--K", "0,0,0,0"), ("--K", "nan,nan,1,1"), ("--K", "680,680,inf,270"),
    ("--height", "nan"), ("--height", "inf"), ("--height", "-1"), ("--pitch", "nan"), ("--yaw", "nan"),
    ("--roll", "inf"), ("--corner", "nan,300"), ("--wall", "1,2,3")])
def test_calibrate_refuses_malformed_or_non_finite_numbers_and_writes_nothing(drive_copy, capsys, flag, value):
    """One line naming the argument and its form, exit 2, drive.yaml untouched (a NaN once
    wrote a matrix of .nan with exit 0; a short --K was a ValueError traceback)."""
    before = drive_copy.read_bytes()
    assert main(["calibrate", str(drive_copy), *_replace(MOUNTING, flag, value)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"'{flag}'" in err and "expected" in err, err
    assert drive_copy.read_bytes() == before


@pytest.mark.parametrize("point", ["nan,300,1,-1", "300,300,1", "300,300,1,inf"])
def test_calibrate_refuses_a_malformed_or_non_finite_point(drive_copy, capsys, point):
    before = drive_copy.read_bytes()
    points = ["100,400,1,-1", "500,400,2,-1", "500,300,2,-3", point]
    assert main(["calibrate", str(drive_copy), *[a for p in points for a in ("--point", p)]]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'--point'" in err and "U,V,X,Y" in err, err
    assert drive_copy.read_bytes() == before


@pytest.mark.parametrize("args, words", [
    (["--height", "1.3", "--pitch", "15", "--corner", "300,300", "--wall", "300,300"], "same floor point"),
    ([a for p in ("100,400,1,-1", "200,400,2,-1", "300,400,3,-1", "400,400,4,-1") for a in ("--point", p)],
     "degenerate"),
    (["--height", "1.3", "--pitch", "15", "--corner", "300,5", "--wall", "200,300"], "horizon"),
    # what the replay would refuse: a pixel off the frames, a region out of view
    (["--height", "1.3", "--pitch", "15", "--corner", "5000,4000", "--wall", "102,203"], "outside the 640x360"),
    (["--height", "1.3", "--pitch", "15", "--corner", "300,300", "--wall", "200,300"], "observation region")])
def test_calibrate_refuses_geometry_that_gives_no_homography_and_writes_nothing(drive_copy, capsys, args, words):
    """A wall pixel on the corner, four points in a row, a corner above the horizon, a pixel off the
    frames or a region the camera does not see: one line saying so, exit 2, drive.yaml untouched."""
    before = drive_copy.read_bytes()
    assert main(["calibrate", str(drive_copy), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err, err
    assert drive_copy.read_bytes() == before


def test_calibrate_from_mounting_needs_intrinsics(drive_copy, capsys):
    """Without camera.K in the drive, mounting needs --K: the error names the key and the drive."""
    d = drive.load(drive_copy)
    d.camera = replace(d.camera, K=None)
    drive.save(d)
    before = drive_copy.read_bytes()
    assert main(["calibrate", str(drive_copy), *MOUNTING]) == 2
    err = capsys.readouterr().err
    assert "camera.K" in err and "--K" in err and str(drive_copy) in err, err
    assert drive_copy.read_bytes() == before
    assert main(["calibrate", str(drive_copy), *MOUNTING, "--K", "680,680,320,180"]) == 0
    assert drive_copy.read_bytes() != before


def test_calibrate_checks_every_output_before_writing_any(drive_copy, tmp_path, capsys):
    """A folder as --params, a path under a file, an image type OpenCV cannot write: one line naming
    the path, and nothing written (drive.yaml was rewritten before the traceback)."""
    before = drive_copy.read_bytes()
    (tmp_path / "a_file").write_text("x")
    params, good_overlay = tmp_path / "out" / "cal.yaml", tmp_path / "out" / "ov.png"
    for outputs, key in [(["--params", str(tmp_path)], "--params"),
                         (["--params", str(tmp_path / "a_file" / "cal.yaml")], "--params"),
                         (["--params", str(params), "--overlay", str(tmp_path / "ov.xyz")], "--overlay"),
                         (["--params", str(params), "--overlay", str(tmp_path / "a_file" / "ov.png")], "--overlay"),
                         (["--overlay", str(good_overlay), "--params", str(tmp_path / "out")], "--params")]:
        assert main(["calibrate", str(drive_copy), *MOUNTING, *outputs]) == 2, outputs
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"'{key}'" in err, err
        assert drive_copy.read_bytes() == before
        assert not params.exists() and not good_overlay.exists() and not (tmp_path / "ov.xyz").exists()
    assert main(["calibrate", str(drive_copy), *MOUNTING, "--params", str(params), "--overlay", str(good_overlay)]) == 0
    assert drive_copy.read_bytes() != before and params.stat().st_size > 0 and good_overlay.stat().st_size > 0
