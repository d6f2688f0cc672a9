"""camera_ingest: publishes the camera's frames on ``camera/image_raw``.

The source is a recorded drive (``drive``: its ``video:``/``topic:`` decide),
a file (``path``, ``source: auto`` infers video / image folder / bag), or a
live camera (``source: depthai`` or ``v4l2``). Each ``poll`` publishes at most
one `Image`; a file is decoded ``read_ahead`` frames ahead in a thread (same
frames, same order: `vehicle_nlos.camera.readahead`). A corrupt frame, a stalled camera or a lost device is published
as an Image with ``valid=False`` (and an empty array), so downstream says
UNAVAILABLE instead of guessing; a lost device is reopened with back-off. A
video that ends before its container's length (a recorder that stopped) ends
with such an image at the last frame time the container promised, marked
NO_FRAMES: the replay runs on to it, blind, as a live camera that stopped would.
"""

from __future__ import annotations

import time

import numpy as np

from vehicle_nlos import drive as drive_format
from vehicle_nlos.camera import SOURCES, DeviceLost, Frame, Source, source_from_config
from vehicle_nlos.camera.base import Backoff
from vehicle_nlos.camera.readahead import ReadAhead
from vehicle_nlos.errors import DriveFormatError, SourceError
from vehicle_nlos.msgs import Fault, Image
from vehicle_nlos.runtime import Param, SourceNode

NO_IMAGE = np.zeros((0, 0), np.uint8)  # the image of an invalid frame: nothing to look at
POLL_S = 0.1  # longest a poll waits for a live frame (the threaded executor's budget)
PACE_MAX_S = 1.0  # a file played live waits at most this long for its next frame
SPAN_EPS_S = 1e-6  # stamps within this of a span's edge are on it (float sums)
DARK_MAX = 16  # a first frame brightest below this is "nearly black", said once (12 bits in 16 keep 0..15)


class CameraIngest(SourceNode):
    """Frames from a drive, a file or a camera -> camera/image_raw (invalid frames flagged, never dropped)."""

    PARAMS = {
        "drive": Param("", "drive.yaml to replay (its video/topic/fps win over source/path/topic/fps)"),
        "source": Param("auto", "auto (from path) or a source name", choices=("auto", *SOURCES)),
        "path": Param("", "video file, image folder or bag; for depthai: a video for ReplayVideo"),
        "topic": Param("", "image topic in a bag (sensor_msgs/Image or CompressedImage)"),
        "fps": Param(30.0, "nominal frame rate: file frame k at k/fps; camera rate", min=0.1, max=1000.0),
        "start_s": Param(0.0, "files: publish from this drive time on (earlier frames are skipped)", min=0.0),
        "duration_s": Param(0.0, "files: stop after this many seconds of drive (0 = to the end)", min=0.0),
        "clock": Param("fps", "file stamps: k/fps or the container's own", choices=("fps", "container")),
        "read_ahead": Param(4, "files: frames decoded ahead in a thread (0 = decode in poll)", min=0, max=64),
        "encoding": Param("mono8", "published encoding (mono8: luma, Y plane when the video is YUV)",
                          choices=("mono8", "bgr8")),
        "frame_id": Param("camera", "frame_id of the published images"),
        "depth_bits": Param(16, "image folders and bags' sensor_msgs/Image (not CompressedImage): data bits of "
                                "16-bit frames, from the least significant bit up (12: a 12-bit camera's 0..4095); "
                                "the top 8 of them are published", min=9, max=16),
        "device": Param("", "v4l2: /dev/videoN; depthai: MxID/serial or IP ('' = first device)"),
        "width": Param(1280, "camera output width (px)", min=16, max=8192),
        "height": Param(720, "camera output height (px)", min=16, max=8192),
        "fourcc": Param("MJPG", "v4l2 pixel format"),
        "board_socket": Param("CAM_A", "depthai camera socket (dai.CameraBoardSocket)",
                              choices=("AUTO", *(f"CAM_{c}" for c in "ABCDEFGHIJ"))),
        "auto_exposure": Param(False, "auto exposure (off: it swamps the 0.1% signal)"),
        "exposure_us": Param(10000, "manual exposure time (us)", min=1, max=1_000_000),
        "iso": Param(400, "depthai manual sensitivity (ISO)", min=100, max=1600),
        "gain": Param(-1.0, "v4l2 manual gain (-1 = leave as the camera has it)", min=-1.0),
        "auto_white_balance": Param(False, "auto white balance (off: locked)"),
        "white_balance_k": Param(5000, "manual white balance (K)", min=1000, max=12000),
        "lens_position": Param(-1, "focus: -1 = focus once at start, then hold (depthai; v4l2: autofocus off, "
                               "held where it is); 0.. = that lens position (depthai 0..255 far..near; v4l2: "
                               "the driver's focus_absolute)", min=-1, max=100000),
        "stall_timeout_s": Param(0.5, "live: no frame for this long -> publish invalid frames", min=0.05, max=60.0),
        "reconnect_min_s": Param(0.5, "first delay before reopening a lost camera", min=0.01, max=60.0),
        "reconnect_max_s": Param(8.0, "longest delay between reopen attempts", min=0.01, max=600.0),
        "wait_for_device": Param(False, "live: if no camera at start, publish invalid frames and retry"),
    }

    def check(self) -> None:
        if len(self.param("fourcc")) != 4:
            raise self.param_error("fourcc", f"{self.param('fourcc')!r}", "4 characters, e.g. MJPG or YUYV")
        self.source: Source = source_from_config(self.params, timeout_s=POLL_S)  # a drive loaded, nothing opened

    def on_start(self) -> None:
        self.check()
        self.pub = self.create_publisher("camera/image_raw")
        self.backoff = Backoff(self.param("reconnect_min_s"), self.param("reconnect_max_s"))
        self.live = self.source.live
        # a file on the live executor plays at its own rate, as a camera would deliver it (unpaced,
        # the keep-last queues dropped 289 of a drive's 300 frames); replay paces with --realtime
        self.paced = not self.live and self.executor_live
        self.pace_origin: tuple[float, float] | None = None  # (wall clock, stamp) of the first frame
        if not self.live and self.param("read_ahead") > 0:  # decode the next frames while the graph works
            self.source = ReadAhead(self.source, self.param("read_ahead"))
        self.last_frame_wall = time.monotonic()
        self.seq = -1
        self.published = 0
        self.drive_size: tuple[int, int] | None = None  # the drive's camera.width/height until the first frame
        self.dark_checked = False  # the first valid frame is looked at once: nearly black?
        if self.param("drive"):
            cam = drive_format.load(self.param("drive")).camera
            if cam.width and cam.height:
                self.drive_size = (cam.width, cam.height)
        if self.live and self.param("wait_for_device"):
            return  # opened by poll, in this node's thread: a device search (DepthAI: ~10 s) holds up nothing else
        try:
            self.source.open()
        except SourceError as exc:  # a drive's frames that cannot be read: the drive file and its key
            if not self.param("drive"):
                raise
            raise DriveFormatError(str(exc), file=self.param("drive"), key=exc.key or "video") from None

    def poll(self) -> bool:
        if not self.source.is_open:
            return self._reconnect()
        try:
            frame = self.source.read()
        except DeviceLost as exc:
            self._lost(str(exc))
            return True
        if not self.live:
            # [start, start + duration) with a microsecond's slack: 0.1 + 0.2 is 0.30000000000000004, and
            # frame 9 at 30 fps (0.3) was one frame past a span of 0.2 s from 0.1
            start, duration = self.param("start_s") - SPAN_EPS_S, self.param("duration_s")
            while frame is not None and frame.stamp < start:
                frame = self.source.read()
            if frame is None or (duration > 0 and frame.stamp >= start + duration):
                return False  # end of the file or of the requested span
        elif frame is None:  # live: nothing yet
            if time.monotonic() - self.last_frame_wall > self.param("stall_timeout_s"):
                self._publish_invalid("camera stalled: no frame")
            return True
        if self.paced:
            self._wait_for(frame.stamp)
        self.last_frame_wall = time.monotonic()
        self._publish(frame)
        return True

    def _wait_for(self, stamp: float) -> None:
        """Sleep until a file frame is due at its drive time (at most PACE_MAX_S: a gap in the file)."""
        now = time.monotonic()
        if self.pace_origin is None:
            self.pace_origin = (now, stamp)
        lag = self.pace_origin[0] + (stamp - self.pace_origin[1]) - now
        if lag > PACE_MAX_S:  # a jump in the stamps: carry on from here
            self.pace_origin, lag = (now + PACE_MAX_S, stamp), PACE_MAX_S
        if lag > 0:
            time.sleep(lag)

    def _publish(self, frame: Frame) -> None:
        self.seq = frame.seq
        self.published += 1
        if frame.valid and self.drive_size:  # the first frame: the drive's image_to_ground is for that size
            expected, self.drive_size = self.drive_size, None
            size = frame.image.shape[1], frame.image.shape[0]
            if size != expected:
                self.log.warning("%s: frames are %dx%d, the drive's camera.width/height say %dx%d: is "
                                 "corner.image_to_ground for these frames?", self.source.describe(), *size, *expected)
        if frame.valid and not self.dark_checked:
            self.dark_checked = True
            brightest = int(frame.image.max())
            if brightest < DARK_MAX:
                self.log.warning("%s: the first frame is nearly black (brightest pixel %d of 255): too little light "
                                 "or exposure, or 16-bit frames of a 10- or 12-bit camera (set camera_ingest."
                                 "depth_bits)", self.source.describe(), brightest)
        image = frame.image if frame.valid else NO_IMAGE
        self.pub.publish(Image(stamp=frame.stamp, seq=frame.seq, valid=frame.valid, image=image,
                               encoding=self.param("encoding"), frame_id=self.param("frame_id"),
                               dropped=frame.dropped, faults=Fault.NO_FRAMES if frame.missing else Fault.NONE))

    def _publish_invalid(self, reason: str) -> None:
        """An invalid image for a live camera that is silent or gone (files report their own).

        Stamped with the live sources' clock, CLOCK_MONOTONIC (DepthAI's host
        timestamps use it too), so stamps stay in one time base.
        """
        self.log.debug("invalid frame: %s", reason)
        self.pub.publish(Image(stamp=time.monotonic(), seq=self.seq + 1, valid=False, image=NO_IMAGE,
                               encoding=self.param("encoding"), frame_id=self.param("frame_id"),
                               faults=Fault.NO_FRAMES))

    def _lost(self, reason: str) -> None:
        self.source.close()
        delay = self.backoff.failed(time.monotonic())
        self.log.warning("%s; retrying in %.2g s", reason, delay)
        self._publish_invalid(reason)

    def _reconnect(self) -> bool:
        """While the camera is gone: invalid frames every POLL_S, reopen attempts on the back-off."""
        now = time.monotonic()
        if not self.backoff.due(now):
            time.sleep(min(POLL_S, self.backoff.next_try - now))
            self._publish_invalid("camera disconnected")
            return True
        try:
            self.source.open()
        except SourceError as exc:
            self._lost(str(exc))
            return True
        self.log.info("%s %s", self.source.describe(), "reconnected" if self.backoff.delay else "opened")
        self.backoff.reset()
        self.last_frame_wall = time.monotonic()
        return True

    def on_stop(self) -> None:
        if getattr(self, "source", None) is not None:
            st = self.source.stats  # decoded, read-ahead included: a span (--duration) publishes fewer
            self.log.info("%s: %d frames published; decoded %d (with those before the span and read ahead), "
                          "%d invalid, %d dropped", self.source.describe(), self.published, st.frames, st.invalid,
                          st.dropped)
            self.source.close()


NODE = CameraIngest
