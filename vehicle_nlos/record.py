"""MCAP recording of what a run did, for Foxglove (foxglove-sdk).

Channels: camera frames and the rectified ground patch (both decimated; JPEG,
and PNG contrast-stretched per frame) as ``foxglove.CompressedImage``; every
other logged topic as a JSON channel (numbers and arrays, for plots; an
enum field as its number with its name beside it, fault bits with their names). Log
times are the messages' stamps (drive time in replay), so the recording lines
up with the drive and with the CAN log. The recording uses its own
`foxglove.Context`: nothing is sent anywhere but the file.

With ``background=True`` the encoding (JPEG, PNG, the patch's contrast
stretch) and the writing happen in one writer thread, in the order the
messages came, so a replay's second core does them while the graph works on
the next frame and the file is byte for byte the same. What the writer needs
is copied or serialised in the caller's thread first, so a node that reuses
its arrays after publishing cannot change what is recorded.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import foxglove
import numpy as np
from foxglove.channels import CameraCalibrationChannel, CompressedImageChannel
from foxglove.messages import CameraCalibration, CompressedImage, Timestamp

from vehicle_nlos import msgs


def to_jsonable(value: Any) -> Any:
    """A message (dataclass) as plain JSON data: arrays to lists, NaN to null, and an enum field
    ``f`` as its number (a Plot panel plots numbers only) with ``f_name`` beside it, a flag field
    as its bits with their names beside it (``faults`` -> ``fault_names``, as NLOS_STATUS's FAULT_*
    signals say them)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = {}
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            out[f.name] = to_jsonable(item)
            if isinstance(item, enum.Flag):
                out[f.name.removesuffix("s") + "_names"] = msgs.flag_names(item)
            elif isinstance(item, enum.Enum):
                out[f.name + "_name"] = item.name
        return out
    if isinstance(value, enum.Enum):
        return int(value.value)
    if isinstance(value, np.ndarray):  # whole-array conversion: profiles and grids have thousands of numbers
        if value.dtype.kind in "biu":
            return value.tolist()
        if value.dtype.kind == "f":
            finite = np.isfinite(value)
            if finite.all():
                return value.tolist()
            out = value.astype(object)
            out[~finite] = None
            return out.tolist()
        return to_jsonable(value.tolist())
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def json_schema(example: Any) -> dict[str, Any]:
    """A JSON schema of the fields of ``example`` (a channel's first message), so that Foxglove
    offers the fields by name in its message-path boxes (an empty object schema offers nothing).
    A field that is null in the example may be a number later (NaN is written as null)."""
    if isinstance(example, dict):
        return {"type": "object", "properties": {k: json_schema(v) for k, v in example.items()}}
    if isinstance(example, list):
        return {"type": "array", "items": json_schema(example[0]) if example else {}}
    if isinstance(example, bool):
        return {"type": "boolean"}
    if isinstance(example, (int, float)):
        return {"type": "number"}
    if isinstance(example, str):
        return {"type": "string"}
    return {"type": ["number", "null"]}


def _nanos(stamp: float) -> int:
    return int(round(stamp * 1e9))


def _timestamp(stamp: float) -> Timestamp:
    ns = _nanos(stamp)
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def patch_picture(patch: msgs.GroundPatch) -> np.ndarray | None:
    """The ground patch as an 8-bit picture (2-D grids only). An unobserved cell shows its nearest
    observed neighbour along psi in its row (near the corner the 0.25 deg columns are finer than
    the pixels, and most cells there see none: drawn black, 64% of parked_approach's picture was
    holes); a row without any observed cell stays black."""
    values, mask = np.asarray(patch.values), np.asarray(patch.mask, bool)
    if values.ndim != 2 or not mask.any():
        return None
    seen = values[mask]
    lo, hi = np.percentile(seen, [1, 99])
    cols = np.arange(values.shape[1])
    left = np.maximum.accumulate(np.where(mask, cols, -1), axis=1)  # last observed column at or before
    right = np.minimum.accumulate(np.where(mask, cols, values.shape[1])[:, ::-1], axis=1)[:, ::-1]
    nearest = np.where((left < 0) | ((right < values.shape[1]) & (right - cols < cols - left)), right, left)
    rows = np.arange(values.shape[0])[:, None]
    filled = values[rows, np.clip(nearest, 0, values.shape[1] - 1)]
    pic = np.clip((filled - lo) * (255.0 / max(hi - lo, 1e-6)), 0, 255).astype(np.uint8)
    pic[~mask.any(axis=1)] = 0
    return pic


class Recording:
    """Write messages into one MCAP file; close() finishes it (and re-raises a writer thread's error)."""

    def __init__(self, path: str | Path, camera_every: int = 5, jpeg_quality: int = 80, *,
                 background: bool = False, backlog: int = 64, camera_k: np.ndarray | None = None) -> None:
        self.path = Path(path)
        self.camera_k = None if camera_k is None else np.asarray(camera_k, np.float64)  # logged with frame 1
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.camera_every = max(1, camera_every)
        self.jpeg_quality = jpeg_quality
        self._ctx = foxglove.Context()
        self._writer = foxglove.open_mcap(str(self.path), allow_overwrite=True, context=self._ctx)
        self._images: dict[str, CompressedImageChannel] = {}
        self._json: dict[str, foxglove.Channel] = {}
        self._frames = 0
        self._patches = 0
        self._jobs: queue.Queue[Callable[[], None] | None] | None = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._jobs = queue.Queue(maxsize=backlog)  # a full backlog makes the caller wait: nothing is lost
            self._thread = threading.Thread(target=self._work, name=f"recording {self.path.name}", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------ writer side

    def _do(self, job: Callable[[], None]) -> None:
        """Run ``job`` now, or queue it for the writer thread (in order)."""
        if self._jobs is None:
            job()
            return
        if self._error is not None:
            raise RuntimeError(f"{self.path}: the recording's writer failed") from self._error
        self._jobs.put(job)

    def _work(self) -> None:
        assert self._jobs is not None
        while (job := self._jobs.get()) is not None:
            if self._error is None:
                try:
                    job()
                except BaseException as exc:  # reported by the next message() or close()
                    self._error = exc

    def _image_channel(self, topic: str) -> CompressedImageChannel:
        if topic not in self._images:
            self._images[topic] = CompressedImageChannel(topic, context=self._ctx)
        return self._images[topic]

    def _log_picture(self, topic: str, stamp: float, picture: np.ndarray, fmt: str, frame_id: str) -> None:
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if fmt == "jpeg" else []
        ok, data = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", picture, params)
        if ok:
            self._image_channel(topic).log(
                CompressedImage(timestamp=_timestamp(stamp), frame_id=frame_id, data=data.tobytes(), format=fmt),
                log_time=_nanos(stamp))

    def _log_patch(self, topic: str, patch: msgs.GroundPatch) -> None:
        pic = patch_picture(patch)
        if pic is not None:
            self._log_picture(topic, patch.stamp, pic, "png", "corner")

    def _log_json(self, topic: str, stamp: float, payload: bytes) -> None:
        if topic not in self._json:
            schema = foxglove.Schema(name=topic.strip("/").replace("/", "."), encoding="jsonschema",
                                     data=json.dumps(json_schema(json.loads(payload))).encode())
            self._json[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._ctx)
        self._json[topic].log(payload, log_time=_nanos(stamp))

    def _log_calibration(self, topic: str, stamp: float, K: np.ndarray, shape: tuple[int, ...],
                         frame_id: str) -> None:
        P = np.hstack([K, np.zeros((3, 1))])
        CameraCalibrationChannel(topic, context=self._ctx).log(
            CameraCalibration(timestamp=_timestamp(stamp), frame_id=frame_id, width=int(shape[1]),
                              height=int(shape[0]), distortion_model="plumb_bob", D=[0.0] * 5, K=K.ravel().tolist(),
                              R=np.eye(3).ravel().tolist(), P=P.ravel().tolist()),
            log_time=_nanos(stamp))

    # ------------------------------------------------------------ caller side

    def image(self, topic: str, msg: msgs.Image) -> None:
        """A camera frame; only every ``camera_every``-th is kept. With ``camera_k``, the first valid
        frame also gets the camera's calibration on ``camera_info`` beside it (Foxglove's 3D panel
        needs it to place the image)."""
        if self.camera_k is not None and msg.valid:
            K, self.camera_k = self.camera_k, None
            info = topic.rsplit("/", 1)[0] + "/camera_info"
            self._do(lambda: self._log_calibration(info, msg.stamp, K, msg.image.shape, msg.frame_id))
        self._frames += 1
        if (self._frames - 1) % self.camera_every == 0 and msg.valid:
            image = msg.image.copy() if self._jobs is not None else msg.image
            self._do(lambda: self._log_picture(topic, msg.stamp, image, "jpeg", msg.frame_id))

    def patch(self, topic: str, msg: msgs.GroundPatch) -> None:
        """The ground patch as a picture (every ``camera_every``-th, with the camera frames: a
        PNG of every patch was 10 MB of a 10 s drive's 11 MB), and its quality as JSON every frame."""
        self._patches += 1
        if (self._patches - 1) % self.camera_every == 0:
            if self._jobs is not None:
                msg = dataclasses.replace(msg, values=np.array(msg.values), mask=np.array(msg.mask))
            self._do(lambda: self._log_patch(topic, msg))
        self.json(topic + "/quality", msg.stamp, {"stamp": msg.stamp, "seq": msg.seq, "valid": msg.valid,
                                                 "n_pixels": msg.n_pixels, "quality": to_jsonable(msg.quality),
                                                 "faults": int(msg.faults), "fault_names": msgs.flag_names(msg.faults)})

    def json(self, topic: str, stamp: float, data: Any) -> None:
        """Any data as a JSON message (serialised at once); the channel's schema is the first message's fields."""
        payload = json.dumps(to_jsonable(data), allow_nan=False).encode()
        self._do(lambda: self._log_json(topic, stamp, payload))

    def message(self, topic: str, msg: msgs.Message) -> None:
        """Dispatch a message to its natural channel type."""
        if isinstance(msg, msgs.Image):
            self.image(topic, msg)
        elif isinstance(msg, msgs.GroundPatch):
            self.patch(topic, msg)
        else:
            self.json(topic, msg.stamp, msg)

    def close(self) -> None:
        """Write what is queued, finish the file; a writer thread's error is raised here."""
        if self._jobs is not None and self._thread is not None:
            self._jobs.put(None)
            self._thread.join()
            self._jobs, self._thread = None, None
        self._writer.close()
        if self._error is not None:
            raise RuntimeError(f"{self.path}: the recording's writer failed") from self._error
