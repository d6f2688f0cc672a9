"""The recorded-drive format (``drive.yaml``, format 1): load, validate, save.

The contract is ``shared/spec/drive-format.md``; drives made by anyone are
replayed through this module, so it accepts exactly that format: unknown keys
are ignored, a missing or malformed required key raises `DriveFormatError`
naming the file and the key. ``truth.json`` (simulated drives) is loaded by
`load_truth` when it sits beside the drive, and held against that drive (its
frame rate and frames) so that a truth of another drive is refused, not scored.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vehicle_nlos import yamlio
from vehicle_nlos.errors import DriveFormatError
from vehicle_nlos.geometry import is_singular

FORMAT = 1
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
# fps outside these is refused: at 0.01 frames/s a 300-frame drive is 8 h of drive time, 300 thousand alert
# cycles (a 22 MB CAN log, 36 s) for frames the detector must call outages (> max_gap_s apart); at 1e-9 the
# replay would not end.
MIN_FPS, MAX_FPS = 0.1, 1000.0  # the camera_ingest fps parameter's range too


@dataclass(slots=True)
class CameraInfo:
    width: int | None = None
    height: int | None = None
    K: np.ndarray | None = None  # 3x3 intrinsics


@dataclass(slots=True)
class Drive:
    """A validated drive. ``video`` is an absolute path."""

    path: Path
    video: Path
    fps: float | None  # None only for a bag without one (its frames carry their own stamps)
    image_to_ground: np.ndarray  # 3x3, first frame pixel -> corner-frame ground (m)
    topic: str | None = None
    camera: CameraInfo = field(default_factory=CameraInfo)

    @property
    def is_bag(self) -> bool:
        return is_bag(self.video)

    @property
    def truth_path(self) -> Path:
        return self.path.parent / "truth.json"


def is_bag(path: Path) -> bool:
    """A rosbag2 folder (its metadata.yaml, and no images beside it), an MCAP file, a .db3 or a ROS 1 .bag
    (suffixes in any case: X.BAG is a bag too).

    A folder is told by what it holds, not by its name (a folder of images named ``frames.bag`` is an image
    folder); a folder of images that also holds a metadata.yaml of its own (a dataset's) is an image folder."""
    if path.suffix.lower() in BAG_SUFFIXES and not path.is_dir():
        return True
    if not (path.is_dir() and (path / "metadata.yaml").exists()):
        return False
    from vehicle_nlos.camera.images import IMAGE_SUFFIXES

    names = [p.suffix.lower() for p in path.iterdir()]
    return any(n in BAG_SUFFIXES for n in names) or not any(n in IMAGE_SUFFIXES for n in names)


def _numbers(value: Any) -> bool:
    """``value`` is numbers only, at any depth of lists (not "1.0", not true: fps refuses those too)."""
    if isinstance(value, list):
        return all(_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _matrix(value: Any, shape: tuple[int, int], file: Path, key: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64) if _numbers(value) else None
    except (TypeError, ValueError, OverflowError):  # 10**400 does not fit a float
        m = None
    if m is None or m.shape != shape or not np.all(np.isfinite(m)):
        raise DriveFormatError("malformed matrix", file=file, key=key,
                               expected=f"{shape[0]}x{shape[1]} list of finite numbers")
    return m


def load(path: str | Path) -> Drive:
    """Read and validate a drive.yaml; errors name the file and the key."""
    path = Path(path).resolve()
    if not path.is_file():
        raise DriveFormatError("no such drive file", file=path)
    try:
        doc = yamlio.safe_load(path.read_text(encoding="utf-8"), unique_keys=True)  # fps: 30 ... fps: 15
    except UnicodeDecodeError as exc:
        raise DriveFormatError(f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})",
                               file=path, expected="a YAML file in UTF-8") from None
    except OSError as exc:
        raise DriveFormatError(f"cannot read it: {exc.strerror or exc}", file=path) from None
    except yaml.YAMLError as exc:
        raise DriveFormatError(f"not valid YAML: {yamlio.where(exc)}", file=path) from None
    if not isinstance(doc, dict):
        raise DriveFormatError("top level is not a mapping", file=path, expected="format, video, fps, corner")
    for key in ("format", "video", "corner"):
        if key not in doc:
            raise DriveFormatError("missing required key", file=path, key=key)
    if isinstance(doc["format"], bool) or doc["format"] != FORMAT:  # True == 1 in Python
        raise DriveFormatError(f"unsupported format {doc['format']!r}", file=path, key="format", expected=str(FORMAT))
    if not isinstance(doc["video"], str) or not doc["video"]:
        raise DriveFormatError("malformed value", file=path, key="video", expected="a relative path string")
    try:
        video = (path.parent / doc["video"]).resolve()
        exists = video.exists()
    except (OSError, ValueError) as exc:  # a NUL in the name, a name too long for the file system
        raise DriveFormatError(f"not a usable path: {exc}", file=path, key="video",
                               expected="a path to the video file, image folder or bag") from None
    if not exists:
        raise DriveFormatError(f"video not found: {video}", file=path, key="video")
    topic = doc.get("topic")
    fps = doc.get("fps")
    if fps is None and not is_bag(video):  # a bag's frames carry their own stamps
        raise DriveFormatError("missing required key", file=path, key="fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float))
                            or not MIN_FPS <= fps <= MAX_FPS):  # NaN fails the range; 10**400 too, as an int
        raise DriveFormatError(f"malformed value {fps!r}", file=path, key="fps",
                               expected=f"a frame rate of {MIN_FPS:g} to {MAX_FPS:g} frames/s")
    if is_bag(video):
        if not isinstance(topic, str) or not topic:
            raise DriveFormatError("a bag needs the image topic", file=path, key="topic",
                                   expected="e.g. /camera/image_raw")
    corner = doc["corner"]
    if not isinstance(corner, dict) or "image_to_ground" not in corner:
        raise DriveFormatError("missing required key", file=path, key="corner.image_to_ground")
    H = _matrix(corner["image_to_ground"], (3, 3), path, "corner.image_to_ground")
    if is_singular(H):
        raise DriveFormatError("singular homography", file=path, key="corner.image_to_ground",
                               expected="an invertible 3x3 matrix")
    cam = CameraInfo()
    raw_cam = doc.get("camera")
    if isinstance(raw_cam, dict):
        for key in ("width", "height"):
            if key in raw_cam:
                v = raw_cam[key]
                if (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1_000_000
                        or not float(v).is_integer()):
                    raise DriveFormatError("malformed value", file=path, key=f"camera.{key}",
                                           expected="a positive integer")
                setattr(cam, key, int(v))
        if "K" in raw_cam:  # 3x3 rows, or the 9 numbers row by row (sensor_msgs/CameraInfo's k)
            K = raw_cam["K"]
            flat = isinstance(K, list) and len(K) == 9 and not any(isinstance(k, list) for k in K)
            cam.K = _matrix([K[0:3], K[3:6], K[6:9]] if flat else K, (3, 3), path, "camera.K")
    elif raw_cam is not None:
        raise DriveFormatError("malformed value", file=path, key="camera", expected="a mapping")
    return Drive(path=path, video=video, fps=float(fps) if fps is not None else None, image_to_ground=H,
                 topic=topic, camera=cam)


def to_dict(drive: Drive) -> dict[str, Any]:
    """The YAML document of a drive (video relative to the drive file)."""
    video = Path(drive.video)
    if video.is_absolute():
        video = Path(os.path.relpath(video, drive.path.parent))
    doc: dict[str, Any] = {"format": FORMAT, "video": video.as_posix()}
    if drive.topic:
        doc["topic"] = drive.topic
    if drive.fps is not None:
        doc["fps"] = float(drive.fps)
    cam = {k: v for k, v in (("width", drive.camera.width), ("height", drive.camera.height)) if v is not None}
    if drive.camera.K is not None:
        cam["K"] = np.asarray(drive.camera.K, dtype=float).tolist()
    if cam:
        doc["camera"] = cam
    doc["corner"] = {"image_to_ground": np.asarray(drive.image_to_ground, dtype=float).tolist()}
    return doc


def save(drive: Drive) -> Path:
    """Write ``drive.path`` (a drive.yaml) from a `Drive`."""
    drive.path.parent.mkdir(parents=True, exist_ok=True)
    drive.path.write_text(yaml.safe_dump(to_dict(drive), sort_keys=False, default_flow_style=None))
    return drive.path


def save_homography(path: str | Path, H: np.ndarray) -> bool:
    """Set ``corner.image_to_ground`` of the drive.yaml at ``path`` to ``H``, every other key as it was
    (unknown keys are the spec's to keep: a recorder's own; ``video`` as written, not resolved).

    Only the nine numbers' text is replaced, each where it stands, so every other byte of the file stays as
    the user wrote it: comments (on the rows' lines and between them too), layout, line endings, a tag or an
    anchor. True when it could; False when the file was written anew from its parsed keys instead, which
    PyYAML cannot do with comments: the edited text is parsed back and must give the old document with only
    the new homography (it does not when an alias elsewhere shares the homography's anchor)."""
    path = Path(path)
    load(path)  # a drive this could break is refused first
    text = path.read_bytes().decode("utf-8")  # as stored: a CRLF file stays CRLF
    doc = yamlio.safe_load(text, unique_keys=True)
    doc["corner"]["image_to_ground"] = np.asarray(H, dtype=float).tolist()
    edited = _edit_homography(text, doc["corner"]["image_to_ground"])
    try:
        kept = edited is not None and _same(yamlio.safe_load(edited, unique_keys=True), doc)
    except yaml.YAMLError:
        kept = False
    out = edited if kept else yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, allow_unicode=True)
    path.write_bytes(out.encode("utf-8"))
    return kept


def _same(a: Any, b: Any) -> bool:
    """The same YAML document, a NaN equal to a NaN (``.nan != .nan`` in Python)."""
    return yaml.safe_dump(a, sort_keys=True) == yaml.safe_dump(b, sort_keys=True)


def _edit_homography(text: str, rows: list[list[float]]) -> str | None:
    """``text`` with each number of ``corner.image_to_ground`` replaced by the one of ``rows`` at its place;
    None if the value is not three rows of three plain numbers."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return None
    node = root
    for key in ("corner", "image_to_ground"):
        if not isinstance(node, yaml.MappingNode):
            return None
        node = next((v for k, v in node.value if isinstance(k, yaml.ScalarNode) and k.value == key), None)
    if not (isinstance(node, yaml.SequenceNode) and len(node.value) == len(rows)
            and all(isinstance(r, yaml.SequenceNode) and len(r.value) == len(row) for r, row in zip(node.value, rows))):
        return None
    cells = [(c, v) for r, row in zip(node.value, rows) for c, v in zip(r.value, row)]
    if not all(isinstance(c, yaml.ScalarNode) and c.style is None for c, _ in cells):
        return None  # a quoted number is a string to YAML: leave it to the rewrite
    for c, v in sorted(cells, key=lambda cv: -cv[0].start_mark.index):  # from the end: earlier marks stay right
        number = yaml.safe_dump([v], default_flow_style=True, width=10**6).strip()[1:-1]  # a float YAML reads back
        text = text[:c.start_mark.index] + number + text[c.end_mark.index:]
    return text


@dataclass(slots=True)
class Truth:
    """Ground truth of a simulated drive (truth.json)."""

    fps: float
    frames: int
    people: list[dict[str, Any]]
    camera: list[dict[str, Any]] | None = None

    def homography(self, k: int) -> np.ndarray | None:
        """True image-to-ground homography of frame k, if the simulator wrote it (a list shorter than
        the drive has none for its last frames)."""
        if not self.camera or not 0 <= k < len(self.camera):
            return None
        return np.asarray(self.camera[k]["image_to_ground"], dtype=np.float64)


def _number(value: Any) -> bool:
    """A finite JSON number (not a bool, which Python counts as one)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _truth_list(value: Any, path: Path, key: str, what: str) -> list[dict[str, Any]]:
    """``value`` if it is a list of mappings; the error names the first entry that is not one."""
    if not isinstance(value, list):
        raise DriveFormatError(f"malformed value {value!r:.40}", file=path, key=key,
                               expected=f"a list of {what} mappings")
    for i, v in enumerate(value):
        if not isinstance(v, dict):
            raise DriveFormatError(f"malformed value {v!r:.40}", file=path, key=f"{key}[{i}]",
                                   expected=f"a {what} mapping")
    return value


def _check_person(person: dict[str, Any], path: Path, key: str) -> None:
    """What evaluate and spacetime read of a person: ``t_emerge`` and the rows' ``t``, ``bearing``, ``los``."""
    if person.get("t_emerge") is not None and not _number(person["t_emerge"]):
        raise DriveFormatError(f"malformed value {person['t_emerge']!r}", file=path, key=f"{key}.t_emerge",
                               expected="a number of seconds, or null if the person never emerges")
    if "rows" not in person:
        raise DriveFormatError("missing required key", file=path, key=f"{key}.rows", expected="one row per frame")
    for j, row in enumerate(_truth_list(person["rows"], path, f"{key}.rows", "row")):
        for name in ("t", "bearing"):
            if not _number(row.get(name)):
                raise DriveFormatError(f"malformed value {row.get(name)!r}" if name in row else "missing required key",
                                       file=path, key=f"{key}.rows[{j}].{name}", expected="a finite number")
        if not isinstance(row.get("los", False), bool):
            raise DriveFormatError(f"malformed value {row['los']!r}", file=path, key=f"{key}.rows[{j}].los",
                                   expected="true or false")


def _check_times(entries: list[dict[str, Any]], fps: float, path: Path, key: str) -> None:
    """Entry k is frame k: its ``t`` (where it has one) within half a frame of k / fps. `spacetime` draws a
    row at its own ``t`` while the scoring takes the row at ``floor(t * fps)``: rows out of step (another
    frame rate's, a list that skips frames) were drawn at one time and scored at another."""
    if not entries or any("t" not in e for e in entries):
        return
    t = np.array([e["t"] for e in entries], dtype=np.float64)
    off = np.flatnonzero(np.abs(t - np.arange(t.size) / fps) > 0.5 / fps)
    if off.size:
        k = int(off[0])
        raise DriveFormatError(f"t {t[k]:g} s", file=path, key=f"{key}[{k}].t",
                               expected=f"{k / fps:g} s: entry {k} is frame {k} at {fps:g} frames/s")


def _check_count(entries: list, frames: int, path: Path, key: str, what: str) -> None:
    """One entry per frame, as the spec says: the scoring reads a person's bearing at frame
    ``floor(t * fps)``, so a short list would score against its last row."""
    if len(entries) != frames:
        raise DriveFormatError(f"{len(entries)} entries", file=path, key=key,
                               expected=f"one {what} per frame ({frames}, the file's frames)")


def frame_count(drive: Drive) -> int | None:
    """The frames of the drive's video as its files say: the image files the image-folder source reads, or the
    video container's frame count; None where they do not say (a bag: its frames are its messages' stamps; a
    container without a count)."""
    if drive.is_bag:
        return None
    if drive.video.is_dir():
        from vehicle_nlos.camera.images import image_files

        return len(image_files(drive.video))
    import cv2

    cap = cv2.VideoCapture(str(drive.video))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    return n if n > 0 else None


def check_truth(truth: Truth, drive: Drive, path: str | Path, video_frames: int | None = None) -> None:
    """``truth`` (read from ``path``) is of ``drive``: the same frame rate, and one row (and homography) for
    each frame of its video. The scoring reads a person's row at ``floor(t * fps)`` of the truth's fps for alerts
    stamped at the drive's, and the replay draws the rows over the drive's frames: a truth.json of 15 fps beside a
    30 fps drive, or of another length, scored and drew wrong, silently. A bag without an fps, or a video whose
    container does not count its frames, is not checked for what it does not say. ``video_frames``: the
    drive's `frame_count`, if the caller has it (else it is counted here)."""
    if drive.fps is not None and not math.isclose(truth.fps, drive.fps, rel_tol=1e-6):
        raise DriveFormatError(f"fps {truth.fps:g}", file=path, key="fps",
                               expected=f"{drive.fps:g} frames/s, as its drive {drive.path} says")
    n = video_frames if video_frames is not None else frame_count(drive)
    if n is not None and truth.frames != n:
        raise DriveFormatError(f"{truth.frames} frames", file=path, key="frames",
                               expected=f"{n} frames, one row per frame of its drive's video {drive.video}")


def load_truth(path: str | Path, drive: Drive | None = None, video_frames: int | None = None) -> Truth:
    """Read and validate a truth.json (shared/spec/drive-format.md): everything the scoring and
    the space-time plot read is checked here, so a malformed file is one error naming the key,
    not a traceback (or a wrong score) later.

    It is then held against its drive (`check_truth`): ``drive``, or else the ``drive.yaml`` beside it if there
    is one (where the spec's drives keep it: what the replay and the benches load)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise DriveFormatError("no such truth file", file=path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DriveFormatError(f"malformed truth: {exc}", file=path) from None
    if not isinstance(doc, dict):
        raise DriveFormatError("top level is not a mapping", file=path, expected="fps, frames, people")
    for key in ("fps", "frames", "people"):
        if key not in doc:
            raise DriveFormatError("missing required key", file=path, key=key)
    fps, frames = doc["fps"], doc["frames"]
    if not _number(fps) or fps <= 0:
        raise DriveFormatError(f"malformed value {fps!r}", file=path, key="fps", expected="a positive number")
    if not _number(frames) or not float(frames).is_integer() or frames < 0:
        raise DriveFormatError(f"malformed value {frames!r}", file=path, key="frames", expected="a frame count")
    people = _truth_list(doc["people"], path, "people", "person")
    for i, person in enumerate(people):
        _check_person(person, path, f"people[{i}]")
        _check_count(person["rows"], int(frames), path, f"people[{i}].rows", "row")
    camera = doc.get("camera")
    if camera is not None:
        for k, cam in enumerate(_truth_list(camera, path, "camera", "frame")):
            _matrix(cam.get("image_to_ground"), (3, 3), path, f"camera[{k}].image_to_ground")
        _check_count(camera, int(frames), path, "camera", "homography")
    truth = Truth(fps=float(fps), frames=int(frames), people=people, camera=camera)
    beside = path.parent / "drive.yaml"
    if drive is None and beside.is_file():
        drive = load(beside)
    if drive is not None:
        check_truth(truth, drive, path, video_frames)
    for i, person in enumerate(people):  # after the drive's check: rows of another frame rate say that first
        _check_times(person["rows"], truth.fps, path, f"people[{i}].rows")
    _check_times(camera or [], truth.fps, path, "camera")
    return truth
