"""A V4L2 camera (``/dev/videoN``) through OpenCV's ``CAP_V4L2`` backend.

A grabber thread reads the device as fast as it delivers into a `LatestSlot`,
so the driver's buffer queue never holds stale frames for a slow reader: the
newest frame wins and the skipped ones are counted as dropped.

Exposure and white balance are locked by default: the corner-camera signal is
~0.1% of the floor brightness and auto exposure / auto white balance move it
by far more. Through OpenCV's V4L2 backend, ``CAP_PROP_AUTO_EXPOSURE`` 1 is
``V4L2_EXPOSURE_MANUAL`` (3 is aperture priority, i.e. auto) and
``CAP_PROP_EXPOSURE`` is ``exposure_time_absolute`` in units of 100 us. A
control the camera refuses is logged: the frames still flow, but the log
says the image is not locked.

Frames are stamped with the driver's buffer timestamp (`DriverClock`), the time the
frame was captured, not when this process got it: on CLOCK_MONOTONIC, as the
other live sources and the node's own stamps are, without the USB transfer and
the grabber thread's scheduling in it, so the detector's time steps are the
camera's. Its gaps also count the frames the driver dropped (a full buffer
queue) before the grabber saw them, so the stabiliser's motion prediction
knows how many frame periods passed.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos.camera.base import Frame, LatestSlot, Source
from vehicle_nlos.errors import SourceError

V4L2_EXPOSURE_MANUAL = 1
V4L2_EXPOSURE_APERTURE_PRIORITY = 3
MAX_STAMP_AGE_S = 0.5  # a first driver stamp further than this from CLOCK_MONOTONIC now is on another clock
PERIOD_GAPS = 15  # the frame period is the median of this many recent gaps between driver stamps
MIN_PERIOD_GAPS = 2  # fewer gaps seen: the driver's reported rate is the period
GLITCHES_BEFORE_ARRIVAL = 3  # this many stamps in a row that do not increase: the driver's clock is not used


class DriverClock:
    """Stamps and driver-side drops of a V4L2 camera's frames from its buffers' timestamps.

    OpenCV gives a buffer's ``v4l2_buffer.timestamp`` as ``CAP_PROP_POS_MSEC`` (0 before the
    first frame). Drivers stamp on CLOCK_MONOTONIC (``V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC``;
    uvcvideo by default), the clock of ``time.monotonic()``; one that does not (uvcvideo's
    ``clock=realtime`` option, a driver without stamps) is told by the first frame's distance
    from now, and then frames are stamped on arrival, said once in the log. A stamp that does
    not increase (a buffer handed out twice) is taken as just after the previous one, with a
    warning; `GLITCHES_BEFORE_ARRIVAL` of them in a row switch to arrival stamps too.

    Drops: the frame period is measured, the median of the last `PERIOD_GAPS` gaps between
    stamps (a camera that cannot keep the rate its driver reports, exposure-limited at 15
    frames/s of a reported 30, runs at its own period: counted against the reported one, every
    frame was a drop); a gap of n periods, rounded, is n - 1 frames the driver dropped. Until
    `MIN_PERIOD_GAPS` gaps are seen the period is the rate the driver reports (``fps``; none: no
    drop is counted).
    """

    def __init__(self, fps: float, log: logging.Logger, name: str) -> None:
        self.period = 1.0 / fps if fps > 0 and math.isfinite(fps) else math.nan  # until gaps are measured
        self.log, self.name = log, name
        self.driver: bool | None = None  # None until the first frame decides
        self.last: float | None = None
        self.gaps: deque[float] = deque(maxlen=PERIOD_GAPS)
        self.glitches = 0  # stamps in a row that did not increase
        self.warned_glitch = False

    def next(self, driver_ms: float, arrival: float) -> tuple[float, int]:
        """``(stamp, frames the driver dropped just before this one)`` of a frame read at ``arrival``
        (monotonic s) whose buffer timestamp OpenCV gave as ``driver_ms``."""
        t = driver_ms / 1000.0
        if self.driver is None:
            why = self._other_clock(t, arrival)
            if why:
                self._to_arrival(why)
            else:
                self.driver = True
        if self.driver and self.last is not None and t <= self.last:
            self.glitches += 1
            if self.glitches >= GLITCHES_BEFORE_ARRIVAL:
                self._to_arrival(f"{self.glitches} buffer timestamps in a row did not increase")
            else:
                if not self.warned_glitch:
                    self.log.warning("%s: a buffer timestamp did not increase (%.6f s after %.6f s); taken as "
                                     "just after it", self.name, t, self.last)
                    self.warned_glitch = True
                self.last += 1e-6
                return self.last, 0
        if not self.driver:
            t = arrival if self.last is None else max(arrival, self.last + 1e-6)
            self.last = t
            return t, 0
        self.glitches = 0
        lost = 0
        if self.last is not None:
            gap = t - self.last
            period = float(np.median(self.gaps)) if len(self.gaps) >= MIN_PERIOD_GAPS else self.period
            if period > 0:  # NaN: no rate to count against yet
                lost = max(round(gap / period) - 1, 0)
            self.gaps.append(gap)
        self.last = t
        return t, lost

    def _to_arrival(self, why: str) -> None:
        self.log.warning("%s: %s; frames are stamped when they arrive", self.name, why)
        self.driver = False

    def _other_clock(self, t: float, arrival: float) -> str:
        if not t > 0:
            return "the driver gives no buffer timestamps"
        if abs(arrival - t) > MAX_STAMP_AGE_S:
            return (f"the driver's buffer timestamps are {abs(t - arrival):.3g} s "
                    f"{'ahead of' if t > arrival else 'behind'} CLOCK_MONOTONIC (another clock)")
        return ""


class V4L2Source(Source):
    """A live V4L2 device; ``read`` returns the newest frame, or ``None`` if none came within ``timeout_s``."""

    name = "v4l2"
    live = True
    close_wait_s = 2.0  # close() waits this long for the grab thread's read to return

    def __init__(self, device: str = "/dev/video0", *, encoding: str = "mono8", width: int = 1280,
                 height: int = 720, fps: float = 30.0, fourcc: str = "MJPG", auto_exposure: bool = False,
                 exposure_us: int = 10000, gain: float | None = None, auto_white_balance: bool = False,
                 white_balance_k: int = 5000, lens_position: int = -1, timeout_s: float = 1.0,
                 capture_factory: Callable[[str, int], cv2.VideoCapture] | None = None) -> None:
        super().__init__(encoding=encoding)
        if len(fourcc) != 4:
            raise SourceError(f"v4l2: fourcc must be 4 characters, got {fourcc!r}")
        self.device = device or "/dev/video0"
        self.width, self.height, self.fps, self.fourcc = width, height, fps, fourcc
        self.auto_exposure, self.exposure_us, self.gain = auto_exposure, exposure_us, gain
        self.auto_white_balance, self.white_balance_k = auto_white_balance, white_balance_k
        self.lens_position = lens_position
        self.timeout_s = timeout_s
        self._factory = capture_factory  # the OpenCV boundary (None: cv2.VideoCapture)
        self._cap: cv2.VideoCapture | None = None
        self._slot = LatestSlot()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def describe(self) -> str:
        return f"v4l2:{self.device}"

    def _open(self) -> None:
        if self.device.startswith("/dev/") and not Path(self.device).exists():
            raise SourceError(f"v4l2: no camera device {self.device} (no such device node; "
                              "is the camera plugged in and the v4l2 driver loaded?)")
        target = int(self.device) if self.device.isdigit() else self.device  # "0" = /dev/video0 by index
        cap = (self._factory or cv2.VideoCapture)(target, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"v4l2: cannot open {self.device} (busy, not a capture device, or no permission)")
        self._configure(cap)
        # each connection its own slot and stop flag: a grab thread left in a hung read by close() that
        # returns after a reconnect must not feed, close or keep running on the new connection
        self._cap, self._slot, self._stop = cap, LatestSlot(), threading.Event()
        self._thread = threading.Thread(target=self._grab_loop, args=(cap, self._slot, self._stop),
                                        name=f"v4l2-grab-{self.device}", daemon=True)
        self._thread.start()

    def _configure(self, cap: cv2.VideoCapture) -> None:
        """Format first (it resets controls on some drivers), then the locked exposure / white balance."""
        wanted = [(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc), "fourcc"),
                  (cv2.CAP_PROP_FRAME_WIDTH, self.width, "width"),
                  (cv2.CAP_PROP_FRAME_HEIGHT, self.height, "height"),
                  (cv2.CAP_PROP_FPS, self.fps, "fps"),
                  (cv2.CAP_PROP_BUFFERSIZE, 1, "buffer size")]
        if self.auto_exposure:
            wanted.append((cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_APERTURE_PRIORITY, "auto exposure"))
        else:
            wanted += [(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL, "manual exposure"),
                       (cv2.CAP_PROP_EXPOSURE, self.exposure_us / 100.0, "exposure")]
            if self.gain is not None:
                wanted.append((cv2.CAP_PROP_GAIN, self.gain, "gain"))
        wanted.append((cv2.CAP_PROP_AUTO_WB, 1 if self.auto_white_balance else 0, "auto white balance"))
        if not self.auto_white_balance:
            wanted.append((cv2.CAP_PROP_WB_TEMPERATURE, self.white_balance_k, "white balance"))
        wanted.append((cv2.CAP_PROP_AUTOFOCUS, 0, "autofocus off"))  # a hunting lens moves the image; off: held
        if self.lens_position >= 0:
            wanted.append((cv2.CAP_PROP_FOCUS, self.lens_position, "focus"))
        for prop, value, what in wanted:
            if not cap.set(prop, value):
                self.log.warning("%s: the camera refused %s = %s%s", self.describe(), what, value,
                                 " (the image is NOT locked)" if what in ("manual exposure", "exposure",
                                                                          "auto white balance",
                                                                          "white balance") else "")

    def _grab_loop(self, cap: cv2.VideoCapture, slot: LatestSlot, stop: threading.Event) -> None:
        """Read frames as fast as the device delivers; a failed read means the device is gone."""
        try:
            self._grab(cap, slot, stop)
        except Exception as exc:  # the reader must not wait for a thread that is gone: the camera is lost
            self.log.exception("%s: the grab thread failed", self.describe())
            slot.close(f"{self.describe()}: the grab thread failed ({exc!r})")
        finally:
            if stop.is_set() and self._cap is not cap:  # closed while this thread was reading: release here
                cap.release()

    def _grab(self, cap: cv2.VideoCapture, slot: LatestSlot, stop: threading.Event) -> None:
        seq = -1
        failures = 0
        rate = cap.get(cv2.CAP_PROP_FPS)  # what the driver agreed to; -1 or 0 when it does not say
        clock = DriverClock(rate if rate > 0 else self.fps, self.log, self.describe())
        while not stop.is_set():
            try:
                ok, img = cap.read()
            except cv2.error:
                ok = False
            if not ok:
                failures += 1
                if failures >= 3:
                    slot.close(f"{self.describe()}: the camera stopped delivering frames")
                    return
                continue
            failures = 0
            stamp, lost = clock.next(cap.get(cv2.CAP_PROP_POS_MSEC), time.monotonic())
            seq += 1 + lost
            slot.put(Frame(img, stamp, seq, lost))

    def _read(self) -> Frame | None:
        frame = self._slot.take(self.timeout_s)  # raises DeviceLost when the grabber gave up
        if frame is not None:  # convert here: only frames that are read cost a conversion
            img = frame.image
            if self.encoding == "mono8" and img.ndim == 3:
                frame.image = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            elif self.encoding == "bgr8" and img.ndim == 2:
                frame.image = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return frame

    def _close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=self.close_wait_s)
            if thread.is_alive():  # stuck in a read of a hung device: releasing under it could crash OpenCV
                self.log.warning("%s: the grab thread is still in a read; it releases the camera when it returns",
                                 self.describe())
                self._cap = None
                return
        if self._cap is not None:
            self._cap.release()
            self._cap = None

