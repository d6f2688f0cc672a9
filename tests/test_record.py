"""MCAP recording: channels, schemas and drive-time log times, read back with the mcap reader."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from vehicle_nlos import msgs
from vehicle_nlos.record import Recording, patch_picture, to_jsonable


def read(path: Path) -> list[tuple[str, str, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, s.name, m.log_time, m.data) for s, c, m in make_reader(f).iter_messages()]


def test_recording_holds_decimated_jpegs_patch_pngs_and_json(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    rec = Recording(path, camera_every=2)
    frame = np.full((24, 32), 128, np.uint8)
    for k in range(4):
        t = 0.5 + k / 30
        rec.message("/camera/image_raw", msgs.Image(stamp=t, seq=k, image=frame, encoding="mono8"))
        values = np.arange(12, dtype=np.float32).reshape(3, 4)
        rec.message("/ground/patch", msgs.GroundPatch(stamp=t, seq=k, values=values, mask=np.ones((3, 4), bool),
                                                       H=np.eye(3)))
        rec.message("/nlos/detection", msgs.Detection(stamp=t, seq=k, level=msgs.AlertLevel.MOTION,
                                                       faults=msgs.Fault.STAB_LOST, noise=float("nan")))
    rec.close()
    rows = read(path)
    camera = [r for r in rows if r[0] == "/camera/image_raw"]
    assert len(camera) == 2 and camera[0][1] == "foxglove.CompressedImage"
    assert [r[2] for r in camera] == [500_000_000, round((0.5 + 2 / 30) * 1e9)]
    detections = [json.loads(r[3]) for r in rows if r[0] == "/nlos/detection"]
    assert len(detections) == 4
    # numbers, which a Foxglove Plot panel can draw, with their names beside them
    assert detections[0]["level"] == int(msgs.AlertLevel.MOTION) and detections[0]["level_name"] == "MOTION"
    assert detections[0]["faults"] == int(msgs.Fault.STAB_LOST) and detections[0]["fault_names"] == ["STAB_LOST"]
    assert detections[0]["noise"] is None
    patch = [r for r in rows if r[0] == "/ground/patch"]
    assert len(patch) == 2  # decimated with the camera
    with path.open("rb") as f:
        schemas = {c.topic: json.loads(sc.data) for sc, c, _ in make_reader(f).iter_messages()
                   if sc.encoding == "jsonschema"}
    props = schemas["/nlos/detection"]["properties"]  # field names for Foxglove's message paths
    assert props["level"]["type"] == "number" and props["level_name"]["type"] == "string"
    assert {k: props["fault_names"][k] for k in ("type", "items")} == {"type": "array", "items": {"type": "string"}}
    quality = [json.loads(r[3]) for r in rows if r[0] == "/ground/patch/quality"]
    assert [q["seq"] for q in quality] == [0, 1, 2, 3] and quality[0]["quality"]["state_name"] == "INIT"


def test_the_camera_calibration_is_logged_once_beside_the_frames(tmp_path: Path) -> None:
    """Foxglove's 3D panel places an image only with its CameraCalibration: given the drive's K, one
    is logged on camera_info with the first frame."""
    path = tmp_path / "cal.mcap"
    K = np.array([[680.0, 0, 16], [0, 680.0, 12], [0, 0, 1]])
    rec = Recording(path, camera_every=1, camera_k=K)
    frame = np.full((24, 32), 128, np.uint8)
    for k in range(3):
        rec.message("/camera/image_raw", msgs.Image(stamp=1.0 + k / 30, seq=k, image=frame, encoding="mono8"))
    rec.close()
    info = [r for r in read(path) if r[0] == "/camera/camera_info"]
    assert [(r[1], r[2]) for r in info] == [("foxglove.CameraCalibration", 1_000_000_000)]
    assert np.float64(680.0).tobytes() in info[0][3]  # K's focal length is in the message


def test_the_patch_picture_fills_unobserved_cells_from_their_row() -> None:
    """Unobserved cells (most of the fine psi columns near the corner) were black holes."""
    values = np.array([[1, 0, 0, 5, 0], [0, 0, 0, 0, 0], [0, 2, 0, 0, 9]], np.float32)
    pic = patch_picture(msgs.GroundPatch(stamp=0.0, seq=0, values=values, mask=values != 0, H=np.eye(3)))
    # nearest observed column in the row (ties to the left); a row with none stays black
    assert [len(set(row)) for row in pic.tolist()] == [2, 1, 2]
    assert pic[0, 1] == pic[0, 0] < pic[0, 2] == pic[0, 3] == pic[0, 4]
    assert pic[2, 0] == pic[2, 1] == pic[2, 2] < pic[2, 3] == pic[2, 4] and not pic[1].any()


def test_to_jsonable_converts_arrays_enums_and_nan() -> None:
    prof = msgs.BearingProfile(stamp=1.0, seq=3, bearings_deg=np.array([0.0, 45.0]), x=np.array([1.0, np.nan]),
                               std=np.ones(2, np.float32))
    data = to_jsonable(prof)
    assert data["x"] == [1.0, None] and data["std"] == [1.0, 1.0]
    assert json.dumps(data, allow_nan=False)


def test_to_jsonable_arrays_keep_shape_and_python_types() -> None:
    grid = np.array([[1.5, np.inf], [-np.inf, np.nan]], np.float32)
    assert to_jsonable(grid) == [[1.5, None], [None, None]]
    assert to_jsonable(np.arange(4, dtype=np.int16).reshape(2, 2)) == [[0, 1], [2, 3]]
    assert to_jsonable(np.array([True, False])) == [True, False]
    values = to_jsonable(np.linspace(0, 1, 5, dtype=np.float32))
    assert all(type(v) is float for v in values) and values[1] == float(np.float32(0.25))
    assert json.dumps(to_jsonable([grid]), allow_nan=False) == "[[[1.5, null], [null, null]]]"


def _feed(rec: Recording, frames: list[np.ndarray]) -> None:
    for k, frame in enumerate(frames):
        t = k / 30
        values = (frame[:12, :16].astype(np.float32) - 100.0) / 7.0
        patch = msgs.GroundPatch(stamp=t, seq=k, values=values, mask=values > -10, H=np.eye(3))
        rec.message("/camera/image_raw", msgs.Image(stamp=t, seq=k, image=frame, encoding="mono8"))
        rec.message("/ground/patch", patch)
        rec.message("/nlos/profile", msgs.BearingProfile(stamp=t, seq=k, bearings_deg=np.arange(4.0),
                                                         x=values[0, :4], std=np.ones(4)))
        frame[:] = 0  # the publisher reuses its buffers once the message is out:
        values[:] = np.nan  # what was recorded must be what was published


def test_a_background_recording_is_the_same_file_and_snapshots_what_it_was_given(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (48, 64), dtype=np.uint8) for _ in range(12)]
    here = Recording(tmp_path / "here.mcap", camera_every=2)
    _feed(here, [f.copy() for f in frames])
    here.close()
    behind = Recording(tmp_path / "behind.mcap", camera_every=2, background=True, backlog=3)
    _feed(behind, [f.copy() for f in frames])
    behind.close()
    assert (tmp_path / "behind.mcap").read_bytes() == (tmp_path / "here.mcap").read_bytes()
    assert not any(t.name.startswith("recording") for t in threading.enumerate())
    profiles = [json.loads(r[3]) for r in read(tmp_path / "behind.mcap") if r[0] == "/nlos/profile"]
    published = (frames[0][0, :4].astype(np.float32) - 100.0) / 7.0
    assert profiles[0]["x"] == [float(f"{v:.4g}") for v in published]  # rounded as JSON_FIELDS["x"] says


def test_a_failure_in_the_writer_thread_is_raised_by_close(tmp_path: Path) -> None:
    rec = Recording(tmp_path / "bad.mcap", background=True)
    bad = msgs.GroundPatch(stamp=0.0, seq=0, values=np.ones((3, 4), np.float32), mask=np.ones((2, 2), bool),
                           H=np.eye(3))  # a mask that does not fit the grid
    rec.message("/ground/patch", bad)
    with pytest.raises(RuntimeError, match="writer failed"):
        rec.close()


def _schemas(path: Path) -> dict[str, dict]:
    with path.open("rb") as f:
        return {c.topic: json.loads(sc.data) for sc, c, _ in make_reader(f).iter_messages()
                if sc.encoding == "jsonschema"}


def test_list_fields_are_typed_even_when_the_first_message_has_them_empty(tmp_path: Path) -> None:
    """A patch without faults came first: its ``fault_names`` [] gave an untyped ``items: {}``, and an
    all-NaN or empty array nothing either."""
    path = tmp_path / "types.mcap"
    rec = Recording(path)
    rec.message("/ground/patch", msgs.GroundPatch(stamp=0.0, seq=0, values=np.ones((3, 4), np.float32),
                                                   mask=np.ones((3, 4), bool), H=np.eye(3)))
    rec.message("/nlos/profile", msgs.BearingProfile(stamp=0.0, seq=0, bearings_deg=np.array([]),
                                                     x=np.full(2, np.nan), std=np.full(2, np.nan)))
    rec.close()
    schemas = _schemas(path)
    quality = schemas["/ground/patch/quality"]["properties"]
    assert quality["fault_names"]["type"] == "array" and quality["fault_names"]["items"] == {"type": "string"}
    profile = schemas["/nlos/profile"]["properties"]
    for name in ("bearings_deg", "x", "std"):
        assert profile[name]["items"] == {"type": ["number", "null"]}, name
    assert profile["quality"]["properties"]["corner_px"]["items"] == {"type": ["number", "null"]}
    assert profile["noise"]["type"] == ["number", "null"] and profile["n_pixels"]["type"] == "number"


def test_schema_properties_say_their_units(tmp_path: Path) -> None:
    path = tmp_path / "units.mcap"
    rec = Recording(path)
    rec.message("/nlos/detection", msgs.Detection(stamp=0.0, seq=0))
    rec.close()
    props = _schemas(path)["/nlos/detection"]["properties"]
    assert "(s;" in props["stamp"]["description"] and "(deg" in props["bearing_deg"]["description"]
    assert "(deg/s)" in props["bearing_rate_dps"]["description"] and "0..1" in props["confidence"]["description"]
    assert "(px)" in props["n_pixels"]["description"]


def test_json_floats_are_rounded_per_field_and_print_short(tmp_path: Path) -> None:
    """0.1 + 0.2 was written as 0.30000000000000004, float32 arrays with 17 digits."""
    det = msgs.Detection(stamp=0.1 + 0.2, seq=1, bearing_deg=12.345678, confidence=0.1 + 0.2, noise=1 / 3,
                         snr=-1e-9, amplitude=123456.789)
    data = to_jsonable(det)
    assert data["stamp"] == 0.3 and data["confidence"] == 0.3 and data["bearing_deg"] == 12.346
    assert data["noise"] == 0.3333 and data["amplitude"] == 123500.0
    assert json.dumps(data["snr"]) == "-1e-09"  # significant digits: a small value is not lost
    prof = msgs.BearingProfile(stamp=1 / 30, seq=0, bearings_deg=np.arange(1, 90, 2) * (np.pi / 180) * (180 / np.pi),
                               x=np.array([0.2670911839938492, -1e-5, np.nan], np.float32), std=np.ones(3))
    data = to_jsonable(prof)
    assert data["stamp"] == 0.033333 and data["bearings_deg"] == [float(b) for b in range(1, 90, 2)]
    assert data["x"] == [0.2671, -1e-05, None]
    assert json.dumps(to_jsonable(np.array([-1e-4]), "bearing_deg")) == "[0.0]"  # no -0.0
    rec = Recording(tmp_path / "short.mcap")
    rec.message("/nlos/profile", prof)
    rec.message("/nlos/detection", det)
    rec.close()
    text = b" ".join(r[3] for r in read(tmp_path / "short.mcap")).decode()
    longest = max(len(t.strip("[],")) for t in text.split() if t.strip("[],")[:1].isdigit())
    assert longest <= 8, text
