"""drive.yaml (shared/spec/drive-format.md): what replay accepts and how it refuses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from vehicle_nlos import drive
from vehicle_nlos.errors import DriveFormatError

H = [[0.01, 0.0, -4.8], [0.0, -0.02, 5.0], [0.0, 0.001, 1.0]]


def write(tmp_path: Path, doc: dict, video: str | None = "video.mp4") -> Path:
    if video:
        (tmp_path / video).write_bytes(b"\0")
    path = tmp_path / "drive.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def base() -> dict:
    return {"format": 1, "video": "video.mp4", "fps": 30.0, "corner": {"image_to_ground": H},
            "unknown_key": "ignored"}


def test_load_valid_drive_resolves_video_and_matrix(tmp_path: Path) -> None:
    d = drive.load(write(tmp_path, base()))
    assert d.video == (tmp_path / "video.mp4").resolve()
    assert d.fps == 30.0 and d.topic is None and not d.is_bag
    np.testing.assert_array_equal(d.image_to_ground, np.array(H))


def test_save_then_load_round_trips(tmp_path: Path) -> None:
    d = drive.load(write(tmp_path, {**base(), "camera": {"width": 960, "height": 540,
                                                          "K": [[680, 0, 480], [0, 680, 270], [0, 0, 1]]}}))
    d.path = tmp_path / "copy" / "drive.yaml"
    drive.save(d)
    doc = yaml.safe_load(d.path.read_text())
    assert doc["video"] == "../video.mp4"
    again = drive.load(d.path)
    assert again.video == d.video and again.camera.width == 960
    np.testing.assert_array_equal(again.camera.K, d.camera.K)


def test_homography_is_taken_at_any_scale_and_camera_in_common_spellings(tmp_path: Path) -> None:
    """H is only known up to scale (ground ~ H @ [u, v, 1]): a tiny or huge multiple is the same drive;
    the optional camera block may write integral floats and K as ROS CameraInfo's nine numbers."""
    for scale in (1e-6, 1e6):
        d = drive.load(write(tmp_path, {**base(), "corner": {"image_to_ground": (np.array(H) * scale).tolist()}}))
        np.testing.assert_allclose(d.image_to_ground / scale, H)
    d = drive.load(write(tmp_path, {**base(), "camera": {"width": 960.0, "height": 540,
                                                          "K": [680, 0, 480, 0, 680, 270, 0, 0, 1]}}))
    assert (d.camera.width, d.camera.height) == (960, 540) and isinstance(d.camera.width, int)
    np.testing.assert_array_equal(d.camera.K, [[680, 0, 480], [0, 680, 270], [0, 0, 1]])


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d.pop("fps"), "fps"),
    (lambda d: d.update(fps=-1), "fps"),
    (lambda d: d.update(fps="fast"), "fps"),
    (lambda d: d.update(fps=1e-9), "fps"),  # a replay that would not end (a frame every 30 years)
    (lambda d: d.update(fps=5000), "fps"),  # beyond camera_ingest's fps range
    (lambda d: d.update(format=2), "format"),
    (lambda d: d.update(format=True), "format"),  # True == 1 in Python
    (lambda d: d.pop("corner"), "corner"),
    (lambda d: d.update(corner={}), "corner.image_to_ground"),
    (lambda d: d.update(corner={"image_to_ground": [[1, 0], [0, 1]]}), "corner.image_to_ground"),
    (lambda d: d.update(corner={"image_to_ground": [[0] * 3] * 3}), "corner.image_to_ground"),
    (lambda d: d.update(video="missing.mp4"), "video"),
    (lambda d: d.update(camera={"width": "wide"}), "camera.width"),
    (lambda d: d.update(camera={"width": 960.5}), "camera.width"),
    (lambda d: d.update(camera={"K": [1, 2, 3]}), "camera.K"),
    (lambda d: d.update(corner={"image_to_ground": [[1e-6, 2e-6, 0], [2e-6, 4e-6, 0], [0, 0, 1e-6]]}),
     "corner.image_to_ground"),  # singular, however small
    (lambda d: d.update(corner={"image_to_ground": [["a", 0, 0], [0, 1, 0], [0, 0, 1]]}), "corner.image_to_ground"),
    (lambda d: d.update(corner={"image_to_ground": [["1", 0, 0], [0, 1, 0], [0, 0, 1]]}), "corner.image_to_ground"),
    (lambda d: d.update(corner={"image_to_ground": [[True, 0, 0], [0, 1, 0], [0, 0, 1]]}),
     "corner.image_to_ground"),  # a quoted number or true is refused here as for fps (it was taken as 1.0)
    (lambda d: d.update(video=7), "video"),
    (lambda d: d.update(video=""), "video"),
    (lambda d: d.update(camera="webcam"), "camera"),
    # numbers no float holds, a path no file system takes: tracebacks, not the key
    (lambda d: d.update(fps=10 ** 400), "fps"),
    (lambda d: d.update(camera={"width": 10 ** 400}), "camera.width"),
    (lambda d: d.update(corner={"image_to_ground": [[10 ** 400, 0, 0], [0, 1, 0], [0, 0, 1]]}),
     "corner.image_to_ground"),
    (lambda d: d.update(video="a\0b.mp4"), "video"),
    (lambda d: d.update(video="x" * 5000 + ".mp4"), "video"),
])
def test_malformed_drive_names_file_and_key(tmp_path: Path, mutate, key: str) -> None:
    doc = base()
    mutate(doc)
    path = write(tmp_path, doc)
    with pytest.raises(DriveFormatError) as err:
        drive.load(path)
    assert err.value.key == key
    assert str(path) in str(err.value) and key in str(err.value)


def test_bag_requires_topic(tmp_path: Path) -> None:
    doc = {**base(), "video": "drive.mcap"}
    with pytest.raises(DriveFormatError, match="topic"):
        drive.load(write(tmp_path, doc, video="drive.mcap"))
    doc["topic"] = "/camera/image_raw"
    assert drive.load(write(tmp_path, doc, video="drive.mcap")).is_bag
    del doc["fps"]  # a bag's frames carry their own stamps (drive-format.md): fps may be left out
    assert drive.load(write(tmp_path, doc, video="drive.mcap")).fps is None


def test_not_yaml_and_not_mapping(tmp_path: Path) -> None:
    path = tmp_path / "drive.yaml"
    path.write_text("format: [1\n")
    with pytest.raises(DriveFormatError, match="YAML"):
        drive.load(path)
    path.write_text("- 1\n")
    with pytest.raises(DriveFormatError, match="mapping"):
        drive.load(path)
    with pytest.raises(DriveFormatError, match="no such drive file") as err:
        drive.load(tmp_path / "nowhere.yaml")
    assert "nowhere.yaml" in str(err.value)
    path.write_bytes("# r\xfcckw\xe4rts\nformat: 1\n".encode("latin-1"))  # was a UnicodeDecodeError traceback
    with pytest.raises(DriveFormatError, match="not UTF-8") as err:
        drive.load(path)
    assert str(path) in str(err.value)


def test_a_key_given_twice_is_refused_on_one_line(tmp_path: Path) -> None:
    """fps: 30 then fps: 15 replayed at 15 frames/s without a word; YAML 1.2 forbids it."""
    path = write(tmp_path, base())
    path.write_text(path.read_text() + "fps: 15.0\n")
    with pytest.raises(DriveFormatError, match="found key 'fps' twice at line") as err:
        drive.load(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_an_image_folder_with_a_metadata_yaml_of_its_own_is_not_a_bag(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("camera: front\n")
    (folder / "000.png").write_bytes(b"\0")
    assert not drive.is_bag(folder)
    (folder / "000.png").unlink()
    (folder / "bag_0.mcap").write_bytes(b"\0")
    assert drive.is_bag(folder)


def test_yaml_1_2_floats_are_numbers(tmp_path: Path) -> None:
    """YAML 1.2 (ROS 2's yaml-cpp, most writers) reads 3.0e1 and 1e-3 as floats; PyYAML's 1.1 as strings."""
    path = write(tmp_path, base())
    path.write_text(path.read_text().replace("fps: 30.0", "fps: 3.0e1"))
    assert drive.load(path).fps == 30.0


@pytest.mark.parametrize("text, words", [(None, "no such truth file"), ("{ 'fps':", "malformed truth"),
                                         ("[1, 2]", "not a mapping")])
def test_a_missing_or_unreadable_truth_names_the_file(tmp_path: Path, text: str | None, words: str) -> None:
    path = tmp_path / "truth.json"
    if text is not None:
        path.write_text(text)
    with pytest.raises(DriveFormatError, match=words) as err:
        drive.load_truth(path)
    assert str(path) in str(err.value)


def test_truth_loads_per_frame_homography(tmp_path: Path) -> None:
    path = tmp_path / "truth.json"
    path.write_text('{"fps": 30.0, "frames": 2, "people": [], "camera": '
                    '[{"t": 0.0, "image_to_ground": %s}, {"t": 0.033, "image_to_ground": %s}]}' % (H, H))
    truth = drive.load_truth(path)
    np.testing.assert_array_equal(truth.homography(1), np.array(H))
    assert truth.homography(2) is None  # a list shorter than the drive: none there (an IndexError before)
    path.write_text('{"fps": 30.0}')
    with pytest.raises(DriveFormatError, match="missing required key"):  # ("truth" matched the file's name)
        drive.load_truth(path)


def _truth_doc() -> dict:
    rows = [{"t": k / 30.0, "x": -8.0, "y": 1.3, "bearing": 80.0 - k, "dist": 8.1, "los": k > 1} for k in range(3)]
    return {"fps": 30.0, "frames": 3, "people": [{"t_emerge": 2 / 30.0, "rows": rows}],
            "camera": [{"t": k / 30.0, "image_to_ground": H} for k in range(3)]}


def _set(doc: dict, dotted: str, value) -> dict:
    """``doc`` with the item at ``people.0.rows.1.t`` replaced (``value`` DELETE: removed)."""
    *parents, last = [int(p) if p.isdigit() else p for p in dotted.split(".")]
    node = doc
    for p in parents:
        node = node[p]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    return doc


DELETE = object()


@pytest.mark.parametrize("dotted, value, key", [
    ("people.0", 5, "people[0]"), ("people", None, "people"), ("people.0.rows", 5, "people[0].rows"),
    ("people.0.rows", DELETE, "people[0].rows"), ("people.0.rows.1", "row", "people[0].rows[1]"),
    ("people.0.rows.2.bearing", DELETE, "people[0].rows[2].bearing"),
    ("people.0.rows.2.bearing", "y", "people[0].rows[2].bearing"),
    ("people.0.rows.1.t", "x", "people[0].rows[1].t"), ("people.0.rows.1.t", float("nan"), "people[0].rows[1].t"),
    ("people.0.rows.0.t", True, "people[0].rows[0].t"), ("people.0.rows.0.los", "no", "people[0].rows[0].los"),
    ("people.0.t_emerge", "soon", "people[0].t_emerge"), ("fps", "abc", "fps"), ("fps", 0, "fps"),
    ("frames", 2.5, "frames"), ("camera.1", 3, "camera[1]"),
    ("frames", 4, "people[0].rows"), ("people.0.rows.2", DELETE, "people[0].rows"), ("camera.2", DELETE, "camera"),
    ("camera.2.image_to_ground", [[1, 0], [0, 1]], "camera[2].image_to_ground")])
def test_truth_refuses_what_scoring_and_plots_cannot_read(tmp_path: Path, dotted: str, value, key: str) -> None:
    """Each malformed truth.json is one DriveFormatError naming the file and the key (the people
    entries and rows were not checked: tracebacks later in spacetime, replay --out, scoring; a
    person's rows or the homographies not one per frame: scored against the last row)."""
    import json

    path = tmp_path / "truth.json"
    path.write_text(json.dumps(_set(_truth_doc(), dotted, value)))
    with pytest.raises(DriveFormatError) as exc:
        drive.load_truth(path)
    assert exc.value.key == key and str(path) in str(exc.value)


def test_truth_accepts_what_the_spec_allows(tmp_path: Path) -> None:
    """A person who never emerges (t_emerge null), rows without los, no camera, frames as 3.0."""
    import json

    path = tmp_path / "truth.json"
    doc = _set(_set(_truth_doc(), "people.0.t_emerge", None), "frames", 3.0)
    del doc["camera"]
    for row in doc["people"][0]["rows"]:
        del row["los"]
    path.write_text(json.dumps(doc))
    truth = drive.load_truth(path)
    assert truth.frames == 3 and truth.camera is None and truth.people[0]["t_emerge"] is None
    committed = sorted((Path(__file__).resolve().parents[1] / "sim_data").glob("*/truth.json"))
    assert committed  # (the folder was found from the working directory: elsewhere, nothing was checked)
    for path in committed:
        assert drive.load_truth(path).frames > 0
