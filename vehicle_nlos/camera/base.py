"""The one interface every camera source implements, and the newest-frame-wins slot.

A `Source` yields `Frame`s: ``open()``, then ``read()`` until it returns
``None`` (end of a file; a live source returns ``None`` when no frame came
within its ``timeout_s`` and never ends), then ``close()``. A frame that could not be decoded
is not an exception: it comes back with ``valid=False`` and the reason, so the
node can publish an invalid image (downstream then says UNAVAILABLE) and go on.
Exceptions are for the cases where there is no stream at all: `SourceError`
when a source cannot be opened, `DeviceLost` when a live camera disappears.

File sources stamp frames in *drive time*: the first frame is at 0 s. Live
sources stamp frames with the sensor's clock and never queue stale frames:
the newest frame wins and ``dropped`` says how many were skipped before it.
"""

from __future__ import annotations

import abc
import logging
import math
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar

import numpy as np

from vehicle_nlos.errors import SourceError

ENCODINGS = ("mono8", "bgr8")
BITS_RANGE = (9, 16)  # data bits of 16-bit frames (camera_ingest's depth_bits)


def check_bits(bits: int) -> None:
    """Refuse data bits of 16-bit frames that `to_8bit` cannot take."""
    if not (isinstance(bits, int) and BITS_RANGE[0] <= bits <= BITS_RANGE[1]):
        raise SourceError(f"16-bit frames' data bits {bits!r}: expected an integer {BITS_RANGE[0]}-{BITS_RANGE[1]}")


def to_8bit(image: np.ndarray, bits: int = 16) -> np.ndarray:
    """16-bit pixels holding ``bits`` of data (from the least significant bit up) as 8-bit: the top 8 of
    those bits, values above ``2**bits - 1`` at 255. 16 keeps the top byte, as cv_bridge and imread do; a
    10- or 12-bit camera's frames in a 16-bit encoding (0..4095 for 12 bits) read nearly black that way."""
    return np.minimum(image >> (bits - 8), 255).astype(np.uint8)


class DeviceLost(SourceError):
    """A live camera stopped delivering (unplugged, crashed, link down): reconnect."""


@dataclass(slots=True)
class Frame:
    """One decoded frame: HxW (mono8) or HxWx3 (bgr8) uint8, or ``None`` when invalid."""

    image: np.ndarray | None
    stamp: float  # seconds: drive time for files, sensor time for live cameras
    seq: int  # frame number in the source's timeline (gaps = dropped frames)
    dropped: int = 0  # frames lost just before this one (gaps in the file, newest-wins skips)
    error: str | None = None  # why the frame is invalid
    missing: bool = False  # invalid because no frame came at all (a recording that ends early): NO_FRAMES downstream

    @property
    def valid(self) -> bool:
        return self.image is not None


@dataclass(slots=True)
class SourceStats:
    """What a source has delivered so far (reported by the node, read by tests)."""

    frames: int = 0  # valid frames returned
    invalid: int = 0  # frames returned with valid=False (decode errors, damaged frames)
    dropped: int = 0  # frames that never reached the reader


class Source(abc.ABC):
    """A stream of frames. Subclasses implement ``_open``, ``_read`` and ``_close``.

    ``encoding`` is fixed at construction so that each source can produce it
    the cheapest way (for YUV video, mono8 is the decoder's Y plane).
    """

    name: ClassVar[str]
    live: ClassVar[bool] = False

    def __init__(self, *, encoding: str = "mono8") -> None:
        if encoding not in ENCODINGS:
            raise SourceError(f"{self.name}: unsupported encoding {encoding!r} (expected one of {ENCODINGS})")
        self.encoding = encoding
        self.stats = SourceStats()
        self.log = logging.getLogger(f"vehicle_nlos.camera.{self.name}")
        self._is_open = False
        self._shape: tuple[int, ...] | None = None  # of the first valid frame: every frame must have it
        self._shape_of = "the first frame's"  # where _shape came from, for the error of a frame that differs
        self._invalid_run = 0  # invalid frames since the last valid one

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> None:
        """Open the file or device; `SourceError` with the reason when that is impossible."""
        if not self._is_open:
            self._open()
            self._is_open = True

    def read(self) -> Frame | None:
        """The next frame, an invalid frame (with ``error``; also a frame whose size is not the
        first frame's), or ``None``.

        ``None`` is the end of a file; from a live source (``live`` True) it
        means no frame arrived within its ``timeout_s``: call again. A live
        source that lost its device raises `DeviceLost` instead.
        """
        if not self._is_open:
            raise SourceError(f"{self.name}: read() before open()")
        frame = self._read()
        if frame is not None and frame.valid:
            if self._shape is None:
                self._shape = frame.image.shape
            elif frame.image.shape != self._shape:  # a stream's size is fixed: the graph was set up for it
                (h, w), (h0, w0) = frame.image.shape[:2], self._shape[:2]
                frame = Frame(None, frame.stamp, frame.seq, frame.dropped,
                              error=f"size {w}x{h} differs from {self._shape_of} {w0}x{h0}")
        if frame is not None:
            self.stats.dropped += frame.dropped
            if frame.valid:
                self.stats.frames += 1
                if self._invalid_run > 1:
                    self.log.warning("%s: %d invalid frames in a row, up to frame %d", self.describe(),
                                     self._invalid_run, frame.seq - 1)
                self._invalid_run = 0
            else:
                self.stats.invalid += 1
                self._invalid_run += 1
                # the first of a run says why; the rest only at DEBUG (a damaged GOP was 77 warnings)
                self.log.log(logging.WARNING if self._invalid_run == 1 else logging.DEBUG,
                             "%s: frame %d invalid: %s", self.describe(), frame.seq, frame.error)
            if frame.dropped:  # expected from a live source with a slow reader, notable in a file
                self.log.log(logging.DEBUG if self.live else logging.INFO, "%s: %d frame(s) dropped before "
                             "frame %d", self.describe(), frame.dropped, frame.seq)
        return frame

    def close(self) -> None:
        if self._is_open:
            self._is_open = False
            self._close()

    def describe(self) -> str:
        """Short text naming the source for logs and errors."""
        return self.name

    def __enter__(self) -> Source:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _read(self) -> Frame | None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...


class NominalClock:
    """Frame numbers and stamps of a file from its timestamps, with gaps counted as drops.

    With ``clock="fps"`` frame k is at ``k / fps`` (drive-format.md) and k comes
    from the container time in nominal periods (up to 3/4 of one late still the
    next frame), so a missing frame still shows up as a gap; with ``clock="container"`` the stamp is the
    container time itself (variable frame rate). Either way the first frame is
    at 0 s and frame numbers strictly increase.
    """

    def __init__(self, fps: float, clock: str = "fps") -> None:
        if clock not in ("fps", "container"):
            raise SourceError(f"unsupported clock {clock!r} (expected 'fps' or 'container')")
        if not fps > 0:
            raise SourceError(f"frame rate must be positive, got {fps!r}")
        self.fps = float(fps)
        self.clock = clock
        self.use_times = True  # False: ignore container times, frame k is simply the k-th frame
        self._t0: float | None = None
        self._last = -1

    @property
    def t0(self) -> float | None:
        """Container time of frame 0 (None until it is known)."""
        return self._t0

    def origin(self, t0: float) -> None:
        """Container time of frame 0 (the stream's start time), before any frame: frames that never
        decode at the start are then a gap, not frame 0 taken by the first one that does."""
        if self._t0 is None and self._last < 0 and math.isfinite(t0):
            self._t0 = t0

    def next(self, t: float | None) -> tuple[int, float, int]:
        """(seq, stamp, dropped) of the next frame at container time ``t`` (None: unknown)."""
        if t is None or not self.use_times:
            k = self._last + 1
            stamp = k / self.fps
        else:
            if self._t0 is None:
                self._t0 = t
            rel = t - self._t0
            # a frame up to 3/4 of a period late is timing jitter, not a lost frame before it (rounding
            # took a frame 0.6 late for the next slot and shifted every later frame by one)
            k = max(math.floor(rel * self.fps + 0.25), self._last + 1)
            stamp = k / self.fps if self.clock == "fps" else rel
        dropped = k - self._last - 1
        self._last = k
        return k, stamp, dropped

    def skip_to(self, rel: float) -> tuple[int, float, int]:
        """(seq, stamp, dropped) of a frame at drive time ``rel`` (s after the first frame), the frames
        between counted as dropped."""
        k = max(round(rel * self.fps), self._last + 1)
        dropped = k - self._last - 1
        self._last = k
        return k, (k / self.fps if self.clock == "fps" or not self.use_times else rel), dropped


class Backoff:
    """When to retry a lost device: ``min_s`` after the first failure, doubling up to ``max_s``."""

    def __init__(self, min_s: float = 0.5, max_s: float = 8.0) -> None:
        self.min_s, self.max_s = min_s, max_s
        self.delay = 0.0
        self.next_try = 0.0

    def failed(self, now: float) -> float:
        """Record a failure at ``now``; returns the delay until the next attempt."""
        self.delay = self.min_s if self.delay == 0.0 else min(self.delay * 2.0, self.max_s)
        self.next_try = now + self.delay
        return self.delay

    def due(self, now: float) -> bool:
        return now >= self.next_try

    def reset(self) -> None:
        self.delay = 0.0
        self.next_try = 0.0


class LatestSlot:
    """A one-frame mailbox between a grabber thread and a reader: the newest frame wins.

    ``put`` overwrites an unread frame (counting it as dropped); ``take`` waits
    up to ``timeout`` for a frame and returns it with the number of frames that
    were overwritten since the previous take. A slow reader therefore always
    gets the freshest frame, never a queue of stale ones.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._overwritten = 0
        self._closed: str | None = None

    def put(self, frame: Frame) -> None:
        with self._cond:
            if self._frame is not None:
                self._overwritten += 1 + self._frame.dropped
            self._frame = frame
            self._cond.notify()

    def close(self, reason: str) -> None:
        """The producer is gone: wake the reader, which raises `DeviceLost` with ``reason``."""
        with self._cond:
            self._closed = reason
            self._cond.notify_all()

    def take(self, timeout: float) -> Frame | None:
        """The newest frame (its ``dropped`` includes overwritten ones) or ``None`` on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._frame is None:
                if self._closed is not None:
                    raise DeviceLost(self._closed)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            frame, self._frame = self._frame, None
            frame.dropped += self._overwritten
            self._overwritten = 0
            return frame
