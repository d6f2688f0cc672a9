"""truth.json held against its drive: the same frame rate and one row (and homography) per frame of the video.

A truth.json of another drive (15 fps beside a 30 fps drive, rows for 150 of 300 frames) loaded as if it were
the drive's: the benches scored against it and the replay drew it, silently.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from vehicle_nlos import drive as drive_format
from vehicle_nlos.camera.writers import pattern_frames, write_images, write_video
from vehicle_nlos.errors import DriveFormatError

H = [[0.01, 0.0, -4.8], [0.0, -0.02, 5.0], [0.0, 0.001, 1.0]]
N, FPS = 6, 30.0
SIM = Path(__file__).resolve().parents[1] / "sim_data"


def truth_doc(frames: int = N, fps: float = FPS, rows: int | None = None, camera: int | None = None) -> dict:
    """A truth.json of ``frames`` frames at ``fps``; ``rows`` / ``camera``: list lengths (default: ``frames``)."""
    rows_ = [{"t": k / fps, "x": -8.0, "y": 1.3, "bearing": 80.0 - k, "dist": 8.1, "los": False}
             for k in range(frames if rows is None else rows)]
    return {"fps": fps, "frames": frames, "people": [{"t_emerge": None, "rows": rows_}],
            "camera": [{"t": k / fps, "image_to_ground": H} for k in range(frames if camera is None else camera)]}


def make_drive(folder: Path, video: str = "frames", name: str = "drive.yaml", truth: dict | None = None) -> Path:
    """A drive of ``N`` frames at ``FPS`` (an image folder, or a video file if ``video`` has a suffix), with
    ``truth`` as its truth.json."""
    folder.mkdir(parents=True, exist_ok=True)
    frames = pattern_frames(N)
    if Path(video).suffix:
        write_video(folder / video, frames, FPS, "mp4v")
    else:
        write_images(folder / video, frames)
    path = folder / name
    path.write_text(yaml.safe_dump({"format": 1, "video": video, "fps": FPS, "corner": {"image_to_ground": H}}))
    if truth is not None:
        (folder / "truth.json").write_text(json.dumps(truth))
    return path


@pytest.mark.parametrize("video", ["frames", "video.mp4"])
def test_a_consistent_truth_loads_as_before(tmp_path: Path, video: str) -> None:
    path = make_drive(tmp_path, video, truth=truth_doc())
    d = drive_format.load(path)
    assert drive_format.frame_count(d) == N
    for truth in (drive_format.load_truth(d.truth_path), drive_format.load_truth(d.truth_path, drive=d)):
        assert (truth.fps, truth.frames, len(truth.people[0]["rows"]), len(truth.camera)) == (FPS, N, N, N)
        np.testing.assert_array_equal(truth.homography(N - 1), np.array(H))


@pytest.mark.parametrize("video", ["frames", "video.mp4"])
@pytest.mark.parametrize("doc, key, expected", [
    (truth_doc(fps=15.0), "fps", "30 frames/s, as its drive"),
    (truth_doc(frames=N - 2), "frames", f"{N} frames, one row per frame"),  # rows and homographies for the first 4
    (truth_doc(frames=N + 3), "frames", f"{N} frames, one row per frame"),
])
def test_a_truth_of_another_drive_is_refused_naming_truth_json_and_the_key(tmp_path: Path, video: str, doc: dict,
                                                                           key: str, expected: str) -> None:
    """The drive.yaml beside it is the one it is held against (what the replay and the benches load); ``drive=``
    says which one where the drive file is named otherwise."""
    path = make_drive(tmp_path, video, truth=doc)
    d = drive_format.load(path)
    for call in (lambda: drive_format.load_truth(d.truth_path), lambda: drive_format.load_truth(d.truth_path, d)):
        with pytest.raises(DriveFormatError) as err:
            call()
        assert err.value.key == key and err.value.file == str(d.truth_path) and expected in err.value.expected
        assert str(err.value).startswith(f"{d.truth_path}, key '{key}'")
        assert (str(d.path) if key == "fps" else str(d.video)) in str(err.value)  # which drive it was held to
    other = make_drive(tmp_path / "other", video, name="run.yaml", truth=doc)  # no drive.yaml beside it
    assert drive_format.load_truth(other.parent / "truth.json").frames == doc["frames"]  # nothing to hold it to
    with pytest.raises(DriveFormatError, match=f"key '{key}'"):
        drive_format.load_truth(other.parent / "truth.json", drive=drive_format.load(other))


def test_rows_or_homographies_of_another_length_than_the_drive_are_refused(tmp_path: Path) -> None:
    """Lists of the truth's own length but not the drive's are the ``frames`` error; lists of neither length are
    named by their own key (as before)."""
    for doc, key in ((truth_doc(frames=3, rows=3, camera=3), "frames"), (truth_doc(rows=N - 1), "people[0].rows"),
                     (truth_doc(camera=N + 1), "camera")):
        make_drive(tmp_path, truth=doc)
        with pytest.raises(DriveFormatError) as err:
            drive_format.load_truth(tmp_path / "truth.json")
        assert err.value.key == key


def test_a_drive_whose_frames_are_not_counted_is_held_to_its_fps_only(tmp_path: Path) -> None:
    """A bag (its frames are its messages' stamps) or a container without a count: the frames are not checked."""
    from vehicle_nlos.camera.writers import write_bag

    write_bag(tmp_path / "rec.bag", pattern_frames(N), FPS, storage="ros1")
    path = tmp_path / "drive.yaml"
    path.write_text(yaml.safe_dump({"format": 1, "video": "rec.bag", "topic": "/camera/image_raw", "fps": FPS,
                                    "corner": {"image_to_ground": H}}))
    d = drive_format.load(path)
    assert drive_format.frame_count(d) is None
    (tmp_path / "truth.json").write_text(json.dumps(truth_doc(frames=N + 10)))
    assert drive_format.load_truth(d.truth_path).frames == N + 10
    (tmp_path / "truth.json").write_text(json.dumps(truth_doc(fps=15.0)))
    with pytest.raises(DriveFormatError, match="key 'fps'"):
        drive_format.load_truth(d.truth_path)


def test_the_replay_refuses_a_truth_of_another_drive_before_it_runs(tmp_path: Path) -> None:
    """replay --out draws truth.json on its space-time image: one of another frame rate (a committed drive's, with
    its fps halved) is refused up front, like a malformed one, before anything is written (it was drawn)."""
    import shutil

    from vehicle_nlos.replay import replay

    committed = SIM / "parked_heavy_compression_empty"  # the smallest video
    if not committed.is_dir():
        pytest.skip("no committed drives in sim_data/")
    folder = tmp_path / "drive"
    folder.mkdir()
    for name in ("drive.yaml", "video.mp4"):
        shutil.copy(committed / name, folder / name)
    doc = json.loads((committed / "truth.json").read_text())
    (folder / "truth.json").write_text(json.dumps({**doc, "fps": doc["fps"] / 2}))
    with pytest.raises(DriveFormatError, match=r"truth\.json, key 'fps': fps 15 \(expected 30 frames/s"):
        replay(folder / "drive.yaml", out=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_committed_sim_drives_are_consistent_with_their_truth() -> None:
    drives = sorted(SIM.glob("*/drive.yaml"))
    assert drives, f"no committed drives in {SIM}"
    for path in drives:
        d = drive_format.load(path)
        truth = drive_format.load_truth(d.truth_path, drive=d)
        assert truth.frames == drive_format.frame_count(d) and truth.fps == d.fps


@pytest.mark.parametrize("where, key", [("rows", "people[0].rows[3].t"), ("camera", "camera[3].t")])
def test_rows_out_of_step_with_their_frames_are_refused(tmp_path: Path, where: str, key: str) -> None:
    """Entry k is frame k: a row whose ``t`` is another frame's (rows of another frame rate, a list that skips a
    frame) is refused naming it; spacetime drew rows at their own ``t`` and the scoring took them by index."""
    doc = truth_doc()
    entries = doc["people"][0]["rows"] if where == "rows" else doc["camera"]
    for k in range(3, N):
        entries[k]["t"] = (k + 1) / FPS  # frame 3 skipped
    (tmp_path / "truth.json").write_text(json.dumps(doc))
    with pytest.raises(DriveFormatError, match=rf"truth\.json, key '{re.escape(key)}'.*0\.1 s: entry 3 is frame 3"):
        drive_format.load_truth(tmp_path / "truth.json")
    entries[3]["t"] = 3 / FPS + 0.4 / FPS  # within half a frame: the same frame
    for k in range(4, N):
        entries[k]["t"] = k / FPS
    (tmp_path / "truth.json").write_text(json.dumps(doc))
    assert drive_format.load_truth(tmp_path / "truth.json").frames == N
