"""MCAP recording of what a run did, for Foxglove (foxglove-sdk).

Channels: camera frames and the rectified ground patch (both decimated; JPEG,
and PNG contrast-stretched per frame) as ``foxglove.CompressedImage``; every
other logged topic as a JSON channel (numbers and arrays, for plots; an
enum field as its number with its name beside it, fault bits with their names;
floats rounded per field to the digits that mean something, `JSON_FIELDS`,
which also gives the schemas their descriptions and units). Log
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
import math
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

from vehicle_nlos import msgs, topics


@dataclasses.dataclass(frozen=True, slots=True)
class JsonField:
    """How a field is written into the recording's JSON: how far its floats are rounded, and what its
    schema says it is. Floats are rounded because what the nodes compute (``k * 2.0 + 1.0``, float32
    arrays widened) prints as 0.30000000000000004 or 0.2670911839938492: digits no plot needs, in
    every message of a channel. Rounding here leaves the CAN frames and alerts.csv as they are."""

    description: str = ""
    digits: int = 6  # significant digits of a float, for a quantity whose scale varies (a noise, an image value)
    decimals: int | None = None  # else a fixed resolution of 10**-decimals, for a quantity with a known scale


_ANY = JsonField()
# by field name (the same name means the same quantity in every message); others: 6 significant digits
JSON_FIELDS: dict[str, JsonField] = {
    "stamp": JsonField("time of the source camera frame (s; drive time in replay, CLOCK_MONOTONIC live)",
                       decimals=6),  # 1 us, the candump -L log's resolution
    "seq": JsonField("source camera frame number"),
    "valid": JsonField("false: not usable (faults say why)"),
    "level": JsonField("alert level (0 CLEAR, 1 MOTION, 2 APPROACHING, 3 UNAVAILABLE)"),
    "level_name": JsonField("alert level by name"),
    "faults": JsonField("fault bits, as NLOS_STATUS's FAULT_* signals"),
    "fault_names": JsonField("names of the fault bits set"),
    "bearing_deg": JsonField("bearing of the strongest hidden target (deg, 0 at the wall edge .. 90)", decimals=3),
    "bearing_rate_dps": JsonField("rate of change of the bearing (deg/s)", decimals=3),
    "confidence": JsonField("confidence in the level (0..1)", decimals=4),
    "amplitude": JsonField("the target's penumbra step (grey levels)", digits=4),
    "amplitude_trend_per_s": JsonField("d(ln amplitude)/dt (1/s; > 0 while the target gets closer)", digits=4),
    "snr": JsonField("the target's signal-to-noise ratio", digits=4),
    "noise": JsonField("per-pixel noise standard deviation (grey levels)", digits=4),
    "n_pixels": JsonField("image pixels in the observation region (px)"),
    "stab_state": JsonField("stabiliser state (0 INIT, 1 TRACKING, 2 STATIC, 3 LOST)"),
    "stab_state_name": JsonField("stabiliser state by name"),
    "frames_sent": JsonField("CAN frames that went out"),
    "send_errors": JsonField("CAN frames that could not be sent"),
    "frame_rate": JsonField("camera frames processed per second over the last second (Hz)", decimals=3),
    "bearings_deg": JsonField("bearing bin centres (deg, 0..90)", decimals=4),
    "x": JsonField("MAP estimate of the hidden 1-D image per bearing bin (grey levels per radian)", digits=4),
    "std": JsonField("standard deviation of x under the noise (grey levels per radian)", digits=4),
    "posterior_std": JsonField("posterior standard deviation of x (grey levels per radian)", digits=4),
    "visible": JsonField("MAP estimate of the visible scene's constant term (grey levels)", digits=5),
    "quality": JsonField("how well the frame's image-to-ground homography is known"),
    "state": JsonField("stabiliser state (0 INIT, 1 TRACKING, 2 STATIC, 3 LOST)"),
    "state_name": JsonField("stabiliser state by name"),
    "features": JsonField("features tracked"),
    "inliers": JsonField("features consistent with the homography"),
    "inlier_ratio": JsonField("inliers / features (0..1)", decimals=4),
    "reproj_px": JsonField("reprojection error of the inliers (px)", digits=3),
    "reproj_cm": JsonField("reprojection error of the inliers on the ground (cm)", digits=3),
    "corner_px": JsonField("the wall corner in the image (px; u, v)", decimals=2),
    "frame": JsonField("corner frame epoch: changes when the stabiliser moves the frame"),
}


def _round(x: float, rule: JsonField) -> float:
    """``x`` to ``rule``'s digits (Python's correctly rounded `round`: the result prints as its digits;
    -0.0, which a small negative value rounds to, as 0.0)."""
    if x == 0.0 or not math.isfinite(x):
        return x + 0.0
    mag = math.floor(math.log10(abs(x)))
    places = rule.digits - 1 - mag if rule.decimals is None else min(rule.decimals, 14 - mag)
    return round(x, places) + 0.0


def _round_array(a: np.ndarray, rule: JsonField) -> np.ndarray:
    """`_round` over a float array at once (float64): ``k / 10**e`` of the rounded integer ``k`` is the
    double nearest that decimal, which prints as it. Non-finite values stay as they are; -0.0 is 0.0."""
    a = a.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.floor(np.log10(np.abs(a)))
    mag = np.where(np.isfinite(mag), mag, 0.0)
    places = rule.digits - 1 - mag if rule.decimals is None else np.minimum(rule.decimals, 14 - mag)
    places = np.clip(places, -300, 300)
    p = 10.0 ** np.abs(places)
    with np.errstate(over="ignore", invalid="ignore"):
        return np.where(places >= 0, np.round(a * p) / p, np.round(a / p) * p) + 0.0


def to_jsonable(value: Any, name: str = "") -> Any:
    """A message (dataclass) or a dict of fields as plain JSON data: arrays to lists, NaN to null,
    floats rounded as `JSON_FIELDS` says for the field ``name`` they are in, and an enum field
    ``f`` as its number (a Plot panel plots numbers only) with ``f_name`` beside it, a flag field
    as its bits with their names beside it (``faults`` -> ``fault_names``, as NLOS_STATUS's FAULT_*
    signals say them)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = {}
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            out[f.name] = to_jsonable(item, f.name)
            if isinstance(item, enum.Flag):
                out[f.name.removesuffix("s") + "_names"] = msgs.flag_names(item)
            elif isinstance(item, enum.Enum):
                out[f.name + "_name"] = item.name
        return out
    if isinstance(value, dict):
        return {k: to_jsonable(v, k) for k, v in value.items()}
    if isinstance(value, enum.Enum):
        return int(value.value)
    if isinstance(value, np.ndarray):  # whole-array conversion: profiles and grids have thousands of numbers
        if value.dtype.kind in "biu":
            return value.tolist()
        if value.dtype.kind == "f":
            rounded = _round_array(value, JSON_FIELDS.get(name, _ANY))
            finite = np.isfinite(rounded)
            if finite.all():
                return rounded.tolist()
            out = rounded.astype(object)
            out[~finite] = None
            return out.tolist()
        return to_jsonable(value.tolist(), name)
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, name) for v in value]
    if isinstance(value, (float, np.floating)):
        return _round(float(value), JSON_FIELDS.get(name, _ANY)) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


_NUMBER_OR_NULL = {"type": ["number", "null"]}  # a float: NaN is written as null


def _items_schema(example: list[Any], name: str) -> dict[str, Any]:
    """The schema of a list's items, typed even when the example list is empty or all null: the names of
    a flag's bits (``*_names``) are strings, every other list of a message is numbers (arrays, pairs)."""
    if name.endswith("_names"):
        return {"type": "string"}
    first = next((v for v in example if v is not None), None)
    if first is None or isinstance(first, (int, float)) and not isinstance(first, bool):
        return dict(_NUMBER_OR_NULL)
    return json_schema(first)


def json_schema(example: Any, name: str = "") -> dict[str, Any]:
    """A JSON schema of the fields of ``example`` (a channel's first message, as `to_jsonable` made it),
    so that Foxglove offers the fields by name in its message-path boxes (an empty object schema offers
    nothing), each with its `JSON_FIELDS` description (units). A float field may be null later (NaN is
    written as null), an int field may not; a list's items are typed even when the example's is empty."""
    if isinstance(example, dict):
        schema: dict[str, Any] = {"type": "object", "properties": {k: json_schema(v, k) for k, v in example.items()}}
    elif isinstance(example, list):
        schema = {"type": "array", "items": _items_schema(example, name)}
    elif isinstance(example, bool):
        schema = {"type": "boolean"}
    elif isinstance(example, int):
        schema = {"type": "number"}
    elif isinstance(example, str):
        schema = {"type": "string"}
    else:
        schema = dict(_NUMBER_OR_NULL)
    description = JSON_FIELDS[name].description if name in JSON_FIELDS else ""
    if description:
        schema["description"] = description
    return schema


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


# The writer thread and close() wait on the backlog with a timeout, not for ever: a Ctrl-C (KeyboardInterrupt)
# that lands inside the queue's own locking, between a notify and the waiter's removal, can leave a stale waiter
# that swallows the next notify, and close() then waited for ever on a writer that was never woken (replay --out,
# Ctrl-C: 2 runs in 22, ~1 in 8 under load). A lost wake-up now costs at most this long.
_WAKE_S = 0.1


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
        while True:
            try:
                job = self._jobs.get(timeout=_WAKE_S)
            except queue.Empty:  # nothing queued, or a wake-up lost (below): look again
                continue
            if job is None:
                return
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
                                                 "n_pixels": msg.n_pixels, "quality": msg.quality,
                                                 "faults": int(msg.faults), "fault_names": msgs.flag_names(msg.faults)})

    def json(self, topic: str, stamp: float, data: Any) -> None:
        """Any data (a message, a dict of fields) as a JSON message, serialised at once by `to_jsonable`
        (floats rounded per field); the channel's schema is the first message's fields (`json_schema`)."""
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

    def attach(self, executor: Any) -> None:
        """Record every logged topic of ``topics.TOPICS`` an executor's graph publishes (as an outside
        observer)."""
        for name, topic in topics.TOPICS.items():
            if topic.logged:
                executor.subscribe("/" + name, lambda m, t="/" + name: self.message(t, m))

    def close(self) -> None:
        """Write what is queued, finish the file; a writer thread's error is raised here."""
        if self._jobs is not None and self._thread is not None:
            while self._thread.is_alive():  # the end marker, however full the backlog (the writer drains it)
                try:
                    self._jobs.put(None, timeout=_WAKE_S)
                    break
                except queue.Full:
                    continue
            self._thread.join()
            self._jobs, self._thread = None, None
        self._writer.close()
        if self._error is not None:
            raise RuntimeError(f"{self.path}: the recording's writer failed") from self._error
