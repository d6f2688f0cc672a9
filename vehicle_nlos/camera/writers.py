"""Write frames in every format the file sources read: video, image folder, ROS bags.

Used to export a drive's frames for other tools and, by the tests and the
decode benchmark, to make real files to read back (`pattern_frames`,
`damage_packet` for fault injection). Frames are HxWx3 bgr8 or HxW mono8
uint8 arrays; frame k is stamped ``start + k / fps``.
"""

from __future__ import annotations

from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos.errors import SourceError

# codec name -> (writer, fourcc or PyAV codec, pixel format for PyAV)
VIDEO_CODECS: dict[str, tuple[str, str, str]] = {
    "mp4v": ("opencv", "mp4v", ""),
    "ffv1": ("opencv", "FFV1", ""),
    "mjpg": ("opencv", "MJPG", ""),
    "h264": ("pyav", "libx264", "yuv420p"),
    "ffv1-yuv": ("pyav", "ffv1", "yuv420p"),
    "ffv1-gray": ("pyav", "ffv1", "gray"),  # what the simulator writes for lossless drives
}


def pattern_frames(n: int, height: int = 96, width: int = 160) -> list[np.ndarray]:
    """``n`` smooth, moving, colourful bgr8 frames whose mean brightness rises with k."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    frames = []
    for k in range(n):
        b = 60 + 40 * np.sin((xx + 2 * k) / 17.0) + 2 * k
        g = 90 + 30 * np.cos((yy - k) / 11.0) + 2 * k
        r = 70 + 0.4 * xx * (160.0 / width) + 2 * k
        frames.append(np.clip(np.dstack([b, g, r]), 0, 255).astype(np.uint8))
    return frames


def damage_packet(path: str | Path, index: int, seed: int = 0) -> int:
    """Overwrite the middle half of the ``index``-th video packet (decode order) with random bytes.

    Returns the display frame number (at the stream's average rate) of the damaged packet.
    """
    import av

    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        packets = [(p.pos, p.size, p.pts * stream.time_base) for p in c.demux(stream) if p.size]
        rate = stream.average_rate
    pos, size, t = packets[index]
    with open(path, "r+b") as f:
        f.seek(pos + size // 4)
        f.write(np.random.default_rng(seed).integers(0, 256, size // 2, dtype=np.uint8).tobytes())
    return round(t * rate)


def _bgr(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float, codec: str = "mp4v",
                crf: int = 18, gop: int | None = None) -> Path:
    """A video file; ``codec`` is a key of `VIDEO_CODECS` (h264 through PyAV's libx264).

    ``gop`` (PyAV codecs only): frames from one key frame to the next.
    """
    path = Path(path)
    try:
        writer, name, pix_fmt = VIDEO_CODECS[codec]
    except KeyError:
        raise SourceError(f"unknown codec {codec!r} (expected one of {', '.join(VIDEO_CODECS)})") from None
    frames = iter(frames)
    first = _bgr(next(frames))
    h, w = first.shape[:2]
    if writer == "opencv":
        out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*name), fps, (w, h))
        if not out.isOpened():
            raise SourceError(f"{path}: OpenCV cannot write {codec}")
        out.write(first)
        for f in frames:
            out.write(_bgr(f))
        out.release()
        return path
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream(name, rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
        if gop is not None:
            stream.codec_context.gop_size = gop
        if name == "libx264":
            stream.options = {"crf": str(crf), "preset": "veryfast"}
        for f in (first, *map(_bgr, frames)):
            container.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="bgr24")))
        container.mux(stream.encode())
    return path


def write_images(folder: str | Path, frames: Iterable[np.ndarray], ext: str = ".png") -> Path:
    """One file per frame, ``000000.png`` ... (sorted by name = frame order)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(frames):
        if not cv2.imwrite(str(folder / f"{k:06d}{ext}"), f):
            raise SourceError(f"{folder}: cannot write {ext} images")
    return folder


def write_bag(path: str | Path, frames: Iterable[np.ndarray], fps: float, *, topic: str = "/camera/image_raw",
              storage: str = "sqlite3", compressed: bool = False, start: float = 1_700_000_000.0,
              frame_id: str = "camera") -> Path:
    """A bag of sensor_msgs/Image (or CompressedImage, JPEG) with header stamps: mono8, bgr8 or, for
    uint16 frames, mono16.

    ``storage``: 'sqlite3' or 'mcap' (a rosbag2 folder), 'ros1' (a .bag file) or 'ros1_mcap' (an MCAP
    file of ROS 1 messages, as ``mcap convert`` makes of a .bag).
    """
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    ros1 = storage in ("ros1", "ros1_mcap")
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = store.types
    msgtype = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"

    def message(k: int, f: np.ndarray) -> object:
        t = start + k / fps
        sec = int(t)
        nsec = int(round((t - sec) * 1e9))
        stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        header = (T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id=frame_id) if ros1
                  else T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id))
        if compressed:
            ok, buf = cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 95])
            return T[msgtype](header=header, format="jpeg", data=buf.ravel())
        enc = ("mono16" if f.dtype == np.uint16 else "mono8") if f.ndim == 2 else "bgr8"
        f = np.ascontiguousarray(f, dtype="<u2" if f.dtype == np.uint16 else np.uint8)
        return T[msgtype](header=header, height=f.shape[0], width=f.shape[1], encoding=enc, is_bigendian=0,
                          step=f.strides[0], data=f.reshape(-1).view(np.uint8))

    if storage == "ros1_mcap":
        from mcap.writer import Writer as McapWriter

        with path.open("wb") as f:
            writer = McapWriter(f)
            writer.start(profile="ros1")
            msgdef, _ = store.generate_msgdef(msgtype)
            schema = writer.register_schema(msgtype.replace("/msg/", "/"), "ros1msg", msgdef.encode())
            channel = writer.register_channel(topic, "ros1", schema)
            for k, frame in enumerate(frames):
                t = int((start + k / fps) * 1e9)
                writer.add_message(channel, t, bytes(store.serialize_ros1(message(k, frame), msgtype)), t)
            writer.finish()
        return path
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        with Writer1(path) as writer:
            conn = writer.add_connection(topic, msgtype, typestore=store)
            for k, f in enumerate(frames):
                writer.write(conn, int((start + k / fps) * 1e9), store.serialize_ros1(message(k, f), msgtype))
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        for k, f in enumerate(frames):
            writer.write(conn, int((start + k / fps) * 1e9), store.serialize_cdr(message(k, f), msgtype))
    return path
