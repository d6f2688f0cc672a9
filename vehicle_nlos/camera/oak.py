"""A Luxonis OAK camera through DepthAI v3, or a video replayed by ``dai.node.ReplayVideo``.

Live: ``dai.Pipeline(device)`` with a ``Camera`` node built on a board socket
and one ``requestOutput((w, h), type, fps=fps)``; the device is chosen by
MxID / serial or IP address (``dai.DeviceInfo``), or the first one found.
Exposure, ISO and white balance go into the camera's ``initialControl`` and
are manual (locked) by default, because auto exposure and auto white balance
move the floor brightness by far more than the ~0.1% corner-camera signal.

The host queue holds one frame and does not block: the device overwrites an
unread frame, so the newest frame wins, and gaps in the sequence numbers are
the dropped frames. A closed queue means the device is gone (`DeviceLost`).

``replay=PATH`` needs no device: a host-only pipeline (``dai.Pipeline(False)``)
with a ``ReplayVideo`` node feeds the same queue and conversion code (camera
controls do not apply then). A replayed file's limited-range luma is stretched
to 0-255 for mono8, as the video source stretches it, so the same file reads
the same through both; a live OAK's NV12 is taken as the device gives it (its
range is not in the SDK's frames or docs).

The environment of DESIGN.md is set before depthai is first imported: no
telemetry, no crash dumps, no model-zoo internet check, and USB only unless
an IP camera is configured (then the protocol is left to DeviceInfo, which
connects to that address over TCP/IP).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np

from vehicle_nlos.camera.base import DeviceLost, Frame, Source
from vehicle_nlos.camera.video import LIMITED_TO_FULL, file_is_limited_range
from vehicle_nlos.errors import SourceError

# no telemetry, crash reports, model-zoo checks, startup notifications or feedback uploads: the library
# would otherwise reach its vendor's servers (the DISABLE_* names are those in depthai 3's binary)
SAFE_ENV = {"DEPTHAI_TELEMETRY": "0", "DEPTHAI_CRASHDUMP": "0", "DEPTHAI_ZOO_INTERNET_CHECK": "0",
            "DEPTHAI_DISABLE_CRASHDUMP_COLLECTION": "1", "DEPTHAI_DISABLE_STARTUP_NOTIFICATIONS": "1",
            "DEPTHAI_DISABLE_FEEDBACK": "1"}


LENS_POSITIONS = (0, 255)  # CameraControl.setManualFocus's range (far .. near); it raises TypeError outside


def is_ip(device: str) -> bool:
    """An IPv4 address (a PoE OAK). Not IPv6: the SDK takes one for a device id and searches every protocol,
    broadcasting on the network (seen: 17 UDP broadcasts for "fe80::1")."""
    try:
        return isinstance(ipaddress.ip_address(device), ipaddress.IPv4Address)
    except ValueError:
        return False


def import_depthai(ip_camera: bool = False) -> ModuleType:
    """``import depthai`` with the safe environment (telemetry off, USB only unless ``ip_camera``)."""
    os.environ.update(SAFE_ENV)
    if not ip_camera:
        os.environ["DEPTHAI_PROTOCOL"] = "usb"
    elif os.environ.get("DEPTHAI_PROTOCOL") == "usb":
        del os.environ["DEPTHAI_PROTOCOL"]
    import depthai

    return depthai


class DepthAISource(Source):
    """An OAK camera (or a DepthAI ReplayVideo) as a live, newest-frame-wins source."""

    name = "depthai"
    live = True

    def __init__(self, device: str = "", *, encoding: str = "mono8", width: int = 1280, height: int = 720,
                 fps: float = 30.0, board_socket: str = "CAM_A", auto_exposure: bool = False,
                 exposure_us: int = 10000, iso: int = 400, auto_white_balance: bool = False,
                 white_balance_k: int = 5000, lens_position: int = -1, replay: str | Path = "",
                 timeout_s: float = 1.0, sdk: ModuleType | None = None) -> None:
        super().__init__(encoding=encoding)
        lo, hi = LENS_POSITIONS
        if lens_position > hi:
            raise SourceError(f"depthai: lens_position {lens_position}: expected -1 (focus once, then hold) or "
                              f"{lo}..{hi} (far..near)")
        if ":" in device and not is_ip(device):
            raise SourceError(f"depthai: device {device!r}: an IPv6 address is not supported (the SDK would "
                              "search every protocol for it, broadcasting on the network); give the IPv4 address")
        self.device = device
        self.width, self.height, self.fps, self.board_socket = width, height, fps, board_socket
        self.auto_exposure, self.exposure_us, self.iso = auto_exposure, exposure_us, iso
        self.auto_white_balance, self.white_balance_k = auto_white_balance, white_balance_k
        self.lens_position = lens_position
        self.replay = Path(replay) if replay else None
        self.timeout_s = timeout_s
        self._sdk = sdk  # the DepthAI boundary (tests substitute a fake SDK here)
        self._dai: ModuleType | None = None
        self._pipeline = None
        self._device = None
        self._queue = None
        self._last_seq = -1
        self._stretch = False  # mono8 of a limited-range replay file: stretched to full range
        self.live = self.replay is None  # a replay ends with its file

    def describe(self) -> str:
        if self.replay:
            return f"depthai-replay:{self.replay}"
        return f"depthai:{self.device or 'first device'}"

    # ------------------------------------------------------------ opening

    def _open(self) -> None:
        dai = self._sdk or import_depthai(ip_camera=is_ip(self.device))
        self._dai = dai
        frame_type = dai.ImgFrame.Type.NV12 if self.encoding == "mono8" else dai.ImgFrame.Type.BGR888i
        if self.replay is not None:
            if not self.replay.is_file():
                raise SourceError(f"depthai: no such replay video {self.replay}")
            self._stretch = self.encoding == "mono8" and bool(file_is_limited_range(self.replay))
            pipeline = dai.Pipeline(False)  # host only: no device
            node = pipeline.create(dai.node.ReplayVideo)
            node.setReplayVideoFile(self.replay)
            node.setOutFrameType(frame_type)
            node.setFps(self.fps)
            node.setLoop(False)
            output = node.out
        else:
            self._device = self._connect(dai)
            try:
                pipeline = dai.Pipeline(self._device)
                output = self._build_camera(dai, pipeline, frame_type)
            except Exception as exc:  # the device is open: close it, or the next open finds it taken
                self._close()
                if isinstance(exc, SourceError):
                    raise
                raise SourceError(f"{self.describe()}: the camera could not be set up on {self.board_socket}: "
                                  f"{exc}") from None
        self._queue = output.createOutputQueue(maxSize=1, blocking=False)
        try:
            pipeline.start()
        except RuntimeError as exc:
            self._close()
            raise SourceError(f"{self.describe()}: the pipeline did not start: {exc}") from None
        self._pipeline = pipeline
        self._last_seq = -1

    def _connect(self, dai: ModuleType):
        """The device by MxID / serial / IP, or the first one; a clear error when there is none. The SDK's own
        reconnection is turned off: camera_ingest reconnects (with its back-off, saying so), and the SDK's
        would hold the queue for 10 s an attempt and restart the sequence numbers behind its back."""
        try:
            if not self.device:
                device = dai.Device()
            else:
                info = dai.DeviceInfo(self.device)
                if not is_ip(self.device):  # an MxID keeps ANY_PROTOCOL, whose search broadcasts UDP on the network
                    info.protocol = dai.XLinkProtocol.X_LINK_USB_VSC
                device = dai.Device(info)
        except RuntimeError as exc:
            if re.search(r"status (9|12)\b", str(exc)):  # X_LINK_INSUFFICIENT_PERMISSIONS, X_LINK_INIT_USB_ERROR
                raise SourceError(f"depthai: USB could not be opened: install Luxonis' udev rules, or, in a "
                                  f"container, pass it the USB devices (SDK said: {exc})") from None
            which = f"with id or address {self.device!r}" if self.device else "(USB)"
            raise SourceError(f"depthai: no DepthAI device is attached {which}; check the cable / "
                              f"network, or use source 'video' for a file (SDK said: {exc})") from None
        device.setMaxReconnectionAttempts(0)
        return device

    def _build_camera(self, dai: ModuleType, pipeline, frame_type):
        try:
            socket = getattr(dai.CameraBoardSocket, self.board_socket)
        except AttributeError:
            raise SourceError(f"depthai: unknown board socket {self.board_socket!r} (e.g. CAM_A)") from None
        cam = pipeline.create(dai.node.Camera).build(socket)
        ctrl = cam.initialControl
        if self.auto_exposure:
            ctrl.setAutoExposureEnable()
        else:
            ctrl.setManualExposure(int(self.exposure_us), int(self.iso))
        if self.auto_white_balance:
            ctrl.setAutoWhiteBalanceMode(dai.CameraControl.AutoWhiteBalanceMode.AUTO)
        else:
            ctrl.setManualWhiteBalance(int(self.white_balance_k))
        # the SDK's default is continuous autofocus: a lens that hunts moves the image as a jolt would
        if self.lens_position >= 0:
            ctrl.setManualFocus(int(self.lens_position))
        else:  # focus once at start, then hold
            ctrl.setAutoFocusMode(dai.CameraControl.AutoFocusMode.AUTO)
            ctrl.setAutoFocusTrigger()
        return cam.requestOutput((self.width, self.height), frame_type, fps=self.fps)

    # ------------------------------------------------------------ reading

    def _read(self) -> Frame | None:
        dai = self._dai
        while True:
            try:
                msg = self._queue.get(datetime.timedelta(seconds=self.timeout_s))
            except dai.MessageQueue.QueueException as exc:  # the queue was closed
                if self.replay is not None:
                    return None  # the replay reached the end of its file
                raise DeviceLost(f"{self.describe()}: the device stopped delivering ({exc})") from None
            if msg is not None:
                break
            if self.replay is None:
                if not self._pipeline.isRunning():  # the device went away without closing the queue
                    raise DeviceLost(f"{self.describe()}: the pipeline stopped running")
                return None  # live: nothing within timeout_s, ask again
            if not self._pipeline.isRunning():
                return None  # replay: finished
        seq = int(msg.getSequenceNum())
        dropped = max(seq - self._last_seq - 1, 0) if self._last_seq >= 0 else 0
        self._last_seq = seq
        stamp = msg.getTimestamp().total_seconds()
        try:
            image = self._image(dai, msg)
        except (ValueError, cv2.error) as exc:
            return Frame(None, stamp, seq, dropped, f"unusable frame: {exc}")
        return Frame(image, stamp, seq, dropped)

    def _image(self, dai: ModuleType, msg) -> np.ndarray:
        """mono8 is the Y plane of NV12 / GRAY8 (no conversion); bgr8 is the interleaved BGR frame."""
        w, h = msg.getWidth(), msg.getHeight()
        kind = msg.getType()
        if self.encoding == "mono8" and kind in (dai.ImgFrame.Type.NV12, dai.ImgFrame.Type.GRAY8):
            stride = msg.getStride() or w
            data = np.asarray(msg.getData(), dtype=np.uint8)
            plane = np.ascontiguousarray(data[: h * stride].reshape(h, stride)[:, :w])
            return cv2.LUT(plane, LIMITED_TO_FULL) if self._stretch else plane
        img = msg.getCvFrame()
        if self.encoding == "mono8":
            return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        return img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)

    def _close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError as exc:
                self.log.debug("%s: stop: %s", self.describe(), exc)
        if self._device is not None and hasattr(self._device, "close"):
            self._device.close()  # release the USB / network link so a reopen can claim it
        self._pipeline = self._device = self._queue = None
