"""Camera sources behind one interface, found by name and imported lazily.

Like python-can's ``BACKENDS``: `SOURCES` maps a name to ``"module:Class"`` and
a source's module (and its SDK: depthai, rosbags, PyAV) is imported only when
that source is used, so a machine without a DepthAI device or ROS runs
everything else.

    with open_source("video", path="drive/video.mp4", encoding="mono8", fps=30.0) as src:
        while (frame := src.read()) is not None:
            ...  # frame.image (None if frame.valid is False), frame.stamp, frame.seq, frame.dropped

`source_for_drive` picks the source for a recorded drive from its ``video:``
and ``topic:`` (drive-format.md): a bag, a folder of images or a video file.
`vehicle_nlos.camera.readahead.ReadAhead` wraps a file source to decode a few
frames ahead in a thread (camera_ingest does so in replay).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vehicle_nlos.camera.base import ENCODINGS, DeviceLost, Frame, LatestSlot, Source, SourceStats
from vehicle_nlos.errors import SourceError

SOURCES: dict[str, str] = {
    "depthai": "vehicle_nlos.camera.oak:DepthAISource",
    "v4l2": "vehicle_nlos.camera.v4l2:V4L2Source",
    "video": "vehicle_nlos.camera.video:VideoSource",
    "images": "vehicle_nlos.camera.images:ImageFolderSource",
    "bag": "vehicle_nlos.camera.bag:BagSource",
}


def source_class(name: str) -> type[Source]:
    """The class registered under ``name`` (its module is imported now)."""
    try:
        module, cls = SOURCES[name].split(":")
    except KeyError:
        raise SourceError(f"unknown camera source {name!r} (expected one of {', '.join(SOURCES)})") from None
    return getattr(importlib.import_module(module), cls)


def open_source(name: str, **kwargs: Any) -> Source:
    """Construct and open the source ``name`` with its keyword arguments."""
    source = source_class(name)(**kwargs)
    source.open()
    return source


def kind_of_path(path: str | Path) -> str:
    """Which file source reads ``path``: 'bag', 'images' (a folder) or 'video'."""
    from vehicle_nlos.drive import is_bag

    path = Path(path)
    if is_bag(path):
        return "bag"
    return "images" if path.is_dir() else "video"


def source_for_path(path: str | Path, *, topic: str | None = None, fps: float | None = None,
                    encoding: str = "mono8", clock: str = "fps", bits: int = 16) -> Source:
    """An unopened file source for a video file, an image folder or a bag (which needs ``topic``);
    ``bits``: the data bits of a bag's or an image folder's 16-bit frames (`base.to_8bit`)."""
    kind = kind_of_path(path)
    if kind == "bag":
        return source_class("bag")(path, topic=topic or "", encoding=encoding, fps=fps, bits=bits)
    if kind == "images":
        return source_class("images")(path, encoding=encoding, fps=fps or 30.0, bits=bits)
    return source_class("video")(path, encoding=encoding, fps=fps, clock=clock)


def source_for_drive(drive: Any, encoding: str = "mono8", clock: str = "fps", bits: int = 16) -> Source:
    """The unopened source of a `vehicle_nlos.drive.Drive`: frame k at k / fps, bags on their stamps."""
    return source_for_path(drive.video, topic=drive.topic, fps=drive.fps, encoding=encoding, clock=clock, bits=bits)


def source_from_config(cfg: Mapping[str, Any], *, timeout_s: float = 0.1) -> Source:
    """The unopened source a camera_ingest parameter set describes (see launch/params/camera_ingest.yaml).

    ``drive`` wins; else ``source`` names the source ('auto': from ``path``).
    ``timeout_s`` is how long a live source's ``read`` waits for a frame.
    """
    from vehicle_nlos import drive as drive_format

    encoding = cfg["encoding"]
    if cfg.get("drive"):
        return source_for_drive(drive_format.load(cfg["drive"]), encoding=encoding, clock=cfg["clock"],
                                bits=cfg["depth_bits"])
    name = cfg["source"]
    camera = {k: cfg[k] for k in ("width", "height", "fps", "auto_exposure", "exposure_us", "auto_white_balance",
                                  "white_balance_k", "lens_position")}
    if name == "depthai":
        return source_class(name)(cfg["device"], encoding=encoding, board_socket=cfg["board_socket"],
                                  iso=cfg["iso"], replay=cfg["path"], timeout_s=timeout_s, **camera)
    if name == "v4l2":
        gain = cfg["gain"] if cfg["gain"] >= 0 else None
        return source_class(name)(cfg["device"] or "/dev/video0", encoding=encoding, fourcc=cfg["fourcc"],
                                  gain=gain, timeout_s=timeout_s, **camera)
    if not cfg["path"]:
        raise SourceError(f"camera source {name!r} needs a 'path' (or a 'drive')")
    if name == "auto":
        return source_for_path(cfg["path"], topic=cfg["topic"] or None, fps=cfg["fps"], encoding=encoding,
                               clock=cfg["clock"], bits=cfg["depth_bits"])
    extra = {"bag": {"topic": cfg["topic"], "bits": cfg["depth_bits"]}, "video": {"clock": cfg["clock"]},
             "images": {"bits": cfg["depth_bits"]}}.get(name, {})
    return source_class(name)(cfg["path"], encoding=encoding, fps=cfg["fps"], **extra)


__all__ = ["ENCODINGS", "SOURCES", "DeviceLost", "Frame", "LatestSlot", "Source", "SourceStats",
           "kind_of_path", "open_source", "source_class", "source_for_drive", "source_for_path",
           "source_from_config"]
