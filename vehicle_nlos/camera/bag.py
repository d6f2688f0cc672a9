"""ROS bags through rosbags' `AnyReader`: rosbag2 (sqlite3 or MCAP) and ROS 1 bags; an MCAP file of
ROS 1 messages (what ``mcap convert`` makes of a ROS 1 bag, which `AnyReader` refuses) through the
mcap reader and rosbags' ROS 1 deserialiser.

The image topic carries ``sensor_msgs/Image`` (the common encodings below) or
``sensor_msgs/CompressedImage`` (anything OpenCV's imdecode reads). Stamps are
the message headers', shifted so that the first frame is at 0 s. One clock: a
message without a usable header stamp (zero, or undecodable) is placed by the
bag's log time plus the latest header-minus-log offset (before any header is
seen, by log time, moved onto header time when the first comes): mixing the two
clocks pinned a sim-time drive at 0 s, or an epoch 1.7e9 s away. Messages are
put in stamp order within a window of `REORDER` (a publisher's out-of-order
frame was a false drop that shifted every later frame number); a stamp still
behind the frame before is taken as just after it (drive time never runs back);
a gap of more than 1.5 nominal periods counts as dropped frames. A message that
cannot be decoded is an invalid frame, not the end of the bag; a bag that cannot
be read further (a damaged chunk or page: the storage libraries' own errors)
ends with one invalid frame saying so.

The kind of bag is told from the path as drive-format.md does, in any case
(``X.BAG``, ``X.MCAP``, ``X.DB3``): a folder is a rosbag2 folder whatever its
name, a file is read by its suffix.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos.camera.base import Frame, Source, check_bits, to_8bit
from vehicle_nlos.errors import SourceError

REORDER = 8  # messages held to put the stream in header-stamp order
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"

# ROS encoding -> (channels, bytes per channel, cv2 code to bgr8, cv2 code to mono8); None = as is.
_ENCODINGS: dict[str, tuple[int, int, int | None, int | None]] = {
    "mono8": (1, 1, cv2.COLOR_GRAY2BGR, None),
    "8UC1": (1, 1, cv2.COLOR_GRAY2BGR, None),
    "mono16": (1, 2, cv2.COLOR_GRAY2BGR, None),
    "16UC1": (1, 2, cv2.COLOR_GRAY2BGR, None),
    "bgr8": (3, 1, None, cv2.COLOR_BGR2GRAY),
    "8UC3": (3, 1, None, cv2.COLOR_BGR2GRAY),
    "rgb8": (3, 1, cv2.COLOR_RGB2BGR, cv2.COLOR_RGB2GRAY),
    "bgra8": (4, 1, cv2.COLOR_BGRA2BGR, cv2.COLOR_BGRA2GRAY),
    "8UC4": (4, 1, cv2.COLOR_BGRA2BGR, cv2.COLOR_BGRA2GRAY),
    "rgba8": (4, 1, cv2.COLOR_RGBA2BGR, cv2.COLOR_RGBA2GRAY),
    "bgr16": (3, 2, None, cv2.COLOR_BGR2GRAY),  # 16-bit: the top 8 of the data bits (base.to_8bit)
    "16UC3": (3, 2, None, cv2.COLOR_BGR2GRAY),
    "rgb16": (3, 2, cv2.COLOR_RGB2BGR, cv2.COLOR_RGB2GRAY),
    "bgra16": (4, 2, cv2.COLOR_BGRA2BGR, cv2.COLOR_BGRA2GRAY),
    "16UC4": (4, 2, cv2.COLOR_BGRA2BGR, cv2.COLOR_BGRA2GRAY),
    "rgba16": (4, 2, cv2.COLOR_RGBA2BGR, cv2.COLOR_RGBA2GRAY),
    # OpenCV names Bayer patterns by the second row (as cv_bridge maps them)
    "bayer_rggb8": (1, 1, cv2.COLOR_BayerBG2BGR, cv2.COLOR_BayerBG2GRAY),
    "bayer_bggr8": (1, 1, cv2.COLOR_BayerRG2BGR, cv2.COLOR_BayerRG2GRAY),
    "bayer_gbrg8": (1, 1, cv2.COLOR_BayerGR2BGR, cv2.COLOR_BayerGR2GRAY),
    "bayer_grbg8": (1, 1, cv2.COLOR_BayerGB2BGR, cv2.COLOR_BayerGB2GRAY),
    "yuv422": (2, 1, cv2.COLOR_YUV2BGR_UYVY, cv2.COLOR_YUV2GRAY_UYVY),  # UYVY
    "uyvy": (2, 1, cv2.COLOR_YUV2BGR_UYVY, cv2.COLOR_YUV2GRAY_UYVY),
    "yuv422_yuy2": (2, 1, cv2.COLOR_YUV2BGR_YUY2, cv2.COLOR_YUV2GRAY_YUY2),  # YUYV
    "yuyv": (2, 1, cv2.COLOR_YUV2BGR_YUY2, cv2.COLOR_YUV2GRAY_YUY2),
}


def decode_image(msg: object, encoding: str, bits: int = 16) -> np.ndarray:
    """A sensor_msgs/Image as mono8 or bgr8; ``ValueError`` if its fields do not add up. 16-bit
    encodings hold ``bits`` of data from the least significant bit up (`to_8bit`)."""
    enc = msg.encoding
    if enc not in _ENCODINGS:
        raise ValueError(f"unsupported image encoding {enc!r} (supported: {', '.join(_ENCODINGS)})")
    channels, depth, to_bgr, to_mono = _ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * depth
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < row or data.size < h * step:
        raise ValueError(f"{enc} {w}x{h}: step {step} and {data.size} data bytes do not match")
    rows = data[: h * step].reshape(h, step)[:, :row]
    if depth == 2:
        rows = to_8bit(np.ascontiguousarray(rows).view(">u2" if msg.is_bigendian else "<u2"), bits)
    img = rows.reshape(h, w, channels) if channels > 1 else rows
    if channels == 2:  # packed YUV: OpenCV wants h x w x 2
        img = np.ascontiguousarray(img)
    code = to_bgr if encoding == "bgr8" else to_mono
    return cv2.cvtColor(img, code) if code is not None else np.ascontiguousarray(img)


def decode_compressed(msg: object, encoding: str) -> np.ndarray:
    """A sensor_msgs/CompressedImage (jpeg, png, ...) as mono8 or bgr8."""
    flag = cv2.IMREAD_GRAYSCALE if encoding == "mono8" else cv2.IMREAD_COLOR
    img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), flag)
    if img is None:
        raise ValueError(f"compressed image (format {msg.format!r}) could not be decoded")
    return img


@dataclass(frozen=True)
class _Channel:
    id: int
    topic: str
    msgtype: str  # as rosbags names it: sensor_msgs/msg/Image


class _Ros1Mcap:
    """An MCAP file of ROS 1 messages (profile ``ros1``) with the few `AnyReader` calls `BagSource` makes."""

    def __init__(self, path: Path, typestore) -> None:
        from mcap.reader import make_reader

        self._file = path.open("rb")
        self._reader = make_reader(self._file)
        self._store = typestore
        summary = self._reader.get_summary()
        if summary is None:
            self._file.close()
            raise ValueError("the MCAP file has no summary section")
        self.connections = [_Channel(c.id, c.topic, _ros2_name(summary.schemas[c.schema_id].name))
                            for c in summary.channels.values() if c.message_encoding == "ros1"]

    @staticmethod
    def holds(path: Path) -> bool:
        """``path`` is an MCAP file whose header says ROS 1."""
        if not path.is_file() or path.suffix.lower() != ".mcap":
            return False
        from mcap.reader import make_reader

        with path.open("rb") as f:
            try:
                return make_reader(f).get_header().profile == "ros1"
            except Exception:  # noqa: BLE001 - not an MCAP rosbags could read either: it says why
                return False

    def messages(self, connections: list[_Channel]) -> Iterator[tuple[_Channel, int, bytes]]:
        by_id = {c.id: c for c in connections}
        for _, channel, message in self._reader.iter_messages(topics=[c.topic for c in connections],
                                                              log_time_order=True):
            if channel.id in by_id:
                yield by_id[channel.id], message.log_time, message.data

    def deserialize(self, raw: bytes, msgtype: str) -> object:
        return self._store.deserialize_ros1(raw, msgtype)

    def close(self) -> None:
        self._file.close()


class _BagPath(type(Path())):
    """The path handed to rosbags, which picks its reader by ``suffix``, compared exactly: X.BAG, X.MCAP and X.DB3
    were "Unrecognized storage format", and a rosbag2 folder named ``x.bag`` was opened as a ROS 1 file. Here the
    suffix is in lower case, and none for a folder; the file is still opened by its real name (rosbags reads
    through its path protocol: ``open``, ``stat``, ``/``)."""

    @property
    def suffix(self) -> str:
        return "" if self.is_dir() else super().suffix.lower()


class _Unreadable(str):
    """The error of a bag that cannot be read further: its last frame's."""


class _Rebase(int):
    """Nanoseconds that move the frames placed by log time onto header time."""


def _ros2_name(ros1_name: str) -> str:
    """sensor_msgs/Image -> sensor_msgs/msg/Image, the typestores' names."""
    package, _, name = ros1_name.partition("/")
    return ros1_name if "/msg/" in ros1_name else f"{package}/msg/{name}"


class BagSource(Source):
    """The image topic of a rosbag2 folder, an .mcap / .db3 file or a ROS 1 .bag."""

    name = "bag"

    def __init__(self, path: str | Path, *, topic: str, encoding: str = "mono8",
                 fps: float | None = None, bits: int = 16) -> None:
        super().__init__(encoding=encoding)
        if not topic:
            raise SourceError(f"{path}: a bag needs the image topic (e.g. /camera/image_raw)")
        check_bits(bits)
        self.bits = bits
        self.path = Path(path)
        self.topic = topic
        self.fps = fps
        self._reader = None
        self._frames: Iterator[Frame] | None = None

    def describe(self) -> str:
        return f"{self.path}:{self.topic}"

    def _open(self) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        if not self.path.exists():
            raise SourceError(f"{self.path}: no such bag")
        path = _BagPath(self.path)
        store = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
        try:
            if _Ros1Mcap.holds(self.path):  # `mcap convert` of a ROS 1 bag: rosbags reads ROS 2 MCAP only
                reader = _Ros1Mcap(self.path, get_typestore(Stores.ROS1_NOETIC))
            else:
                reader = AnyReader([path], default_typestore=store)
                reader.open()
        except Exception as exc:  # noqa: BLE001 - the storage libraries raise their own (McapError, ZstdError, ...)
            raise SourceError(f"{self.path}: not a readable bag: {type(exc).__name__}: {exc}") from None
        conns = [c for c in reader.connections if c.topic == self.topic]
        if not conns:
            images = sorted({c.topic for c in reader.connections if c.msgtype in (IMAGE, COMPRESSED)})
            reader.close()
            raise SourceError(f"{self.path}: no topic {self.topic!r} in the bag "
                              f"(image topics: {', '.join(images) or 'none'})", key="topic")
        bad = [c.msgtype for c in conns if c.msgtype not in (IMAGE, COMPRESSED)]
        if bad:
            reader.close()
            raise SourceError(f"{self.path}: topic {self.topic!r} has type {bad[0]} "
                              f"(expected {IMAGE} or {COMPRESSED})", key="topic")
        if len(conns) > 1:  # a ROS 1 bag's publishers (callerids); rosbag2's recordings of one topic
            who = sorted({getattr(getattr(c, "ext", None), "callerid", None) or f"connection {c.id}" for c in conns})
            self.log.warning("%s: topic %s has %d connections in the bag (%s): their frames are taken as one "
                             "stream, in stamp order", self.path, self.topic, len(conns), ", ".join(who))
        self._reader = reader
        self._frames = self._iter(reader, conns)

    def _iter(self, reader, conns) -> Iterator[Frame]:
        """The frames of the topic's messages, on one clock, in stamp order (module doc)."""
        t0: int | None = None  # integer nanoseconds: epoch stamps as floats lose microseconds
        last: int | None = None
        seq = -1
        period_ns = 1e9 / self.fps if self.fps else None
        for t, image, error in self._ordered(reader, conns):
            if isinstance(error, _Rebase):  # log time's frames so far, moved onto header time
                t0, last = (None if t0 is None else t0 + error), (None if last is None else last + error)
                continue
            if isinstance(error, _Unreadable):
                after = (last - t0 if last is not None else 0) + (period_ns or 1.0)
                yield Frame(None, after * 1e-9, seq + 1, 0, str(error))
                return
            if t0 is None:
                t0 = t
            if last is not None and t <= last:  # still behind the frame before: just after it
                t = last + 1
            dropped = 0
            if period_ns and last is not None and t - last > 1.5 * period_ns:
                dropped = round((t - last) / period_ns) - 1
            seq += 1 + dropped
            last = t
            yield Frame(image, (t - t0) * 1e-9, seq, dropped, error)

    def _ordered(self, reader, conns) -> Iterator[tuple[int, np.ndarray | None, object]]:
        """``(t ns, image, error)`` per message, on header time, within `REORDER` messages in t order. Two
        markers in the error's place: `_Rebase` (the first header stamp came after frames placed by log
        time were given out: the shift onto header time) and `_Unreadable` (the rest of the bag, last)."""
        import heapq

        held: list[tuple[int, int, np.ndarray | None, str | None]] = []
        offset: int | None = None  # header ns - log ns of the latest message that had a header stamp
        given = 0  # items given out
        k = 0
        try:
            for conn, log_ns, raw in reader.messages(connections=conns):
                image = error = None
                header_ns = None
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    stamp = msg.header.stamp
                    if stamp.sec or stamp.nanosec:
                        header_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
                    image = (decode_compressed(msg, self.encoding) if conn.msgtype == COMPRESSED
                             else decode_image(msg, self.encoding, self.bits))
                except Exception as exc:  # noqa: BLE001 - a damaged message (SerdeError, cv2.error, ...) is one frame
                    error = f"undecodable message: {type(exc).__name__}: {exc}"
                if header_ns is not None:
                    if offset is None and k:  # the first header after log-time ones: move those onto header time
                        shift = header_ns - log_ns
                        held = [(t + shift, i, im, e) for t, i, im, e in held]
                        heapq.heapify(held)
                        if given:
                            yield 0, None, _Rebase(shift)
                    offset = header_ns - log_ns
                    t = header_ns
                else:
                    t = log_ns + (offset or 0)
                heapq.heappush(held, (t, k, image, error))
                k += 1
                if len(held) > REORDER:
                    t, _, image, error = heapq.heappop(held)
                    given += 1
                    yield t, image, error
        except Exception as exc:  # noqa: BLE001 - lz4 / zstd / sqlite / mcap errors of a damaged bag
            failure = _Unreadable(f"bag unreadable from here on: {type(exc).__name__}: {exc}")
        else:
            failure = None
        while held:
            t, _, image, error = heapq.heappop(held)
            yield t, image, error
        if failure is not None:
            yield 0, None, failure

    def _read(self) -> Frame | None:
        assert self._frames is not None
        return next(self._frames, None)

    def _close(self) -> None:
        self._frames = None
        if self._reader is not None:
            self._reader.close()
            self._reader = None
