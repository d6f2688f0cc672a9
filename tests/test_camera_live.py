"""Live sources: newest-frame-wins, DepthAI (real SDK without a device, ReplayVideo), V4L2.

There is no camera on this machine. The real SDKs are used where they work
without one (DepthAI's "no device" error and its host-side ReplayVideo node,
OpenCV's V4L2 backend on a missing device); the hardware itself is faked only
at the SDK boundary (``cv2.VideoCapture``, the ``depthai`` module) to check
what the sources ask of it.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from vehicle_nlos.camera import DeviceLost, Frame, LatestSlot, source_class
from vehicle_nlos.camera.base import Backoff
from vehicle_nlos.camera.oak import import_depthai
from vehicle_nlos.camera.writers import write_video
from vehicle_nlos.errors import SourceError

H, W = 96, 160


def test_latest_slot_slow_consumer_gets_the_newest_frame():
    """A producer at ~1 kHz, a consumer at ~50 Hz: the consumer never sees a backlog. Each take gives a
    frame at least as new as the newest one put before it (a queue would hand out the oldest), whatever
    the machine's load does to the two rates."""
    slot = LatestSlot()
    produced = 300
    newest_put = [-1]  # the seq of the last frame put so far

    def produce():
        for k in range(produced):
            slot.put(Frame(np.full((2, 2), k % 256, np.uint8), k / 1000, k))
            newest_put[0] = k
            time.sleep(0.001)

    t = threading.Thread(target=produce)
    t.start()
    got = []
    while t.is_alive() or got[-1].seq < produced - 1:
        before = newest_put[0]
        frame = slot.take(timeout=0.5)
        assert frame is not None
        assert frame.seq >= before, (frame.seq, before)  # the newest, not the oldest waiting
        got.append(frame)
        time.sleep(0.02)  # slow consumer
    t.join()
    seqs = [f.seq for f in got]
    assert seqs == sorted(set(seqs)) and seqs[-1] == produced - 1
    assert len(got) < produced and sum(f.dropped for f in got) > 0  # frames were skipped, not queued
    assert len(got) + sum(f.dropped for f in got) == produced  # and every skip was counted
    for a, b in zip(got, got[1:]):
        assert b.dropped == b.seq - a.seq - 1
    assert slot.take(timeout=0.01) is None  # nothing stale left behind
    slot.close("unplugged")
    with pytest.raises(DeviceLost, match="unplugged"):
        slot.take(timeout=1.0)


def test_backoff_doubles_up_to_the_limit():
    b = Backoff(0.5, 3.0)
    assert [b.failed(10.0) for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert not b.due(12.9) and b.due(13.0)
    b.reset()
    assert b.failed(0.0) == 0.5


# ---------------------------------------------------------------- V4L2

def test_v4l2_without_a_device_is_a_clear_error():
    with pytest.raises(SourceError, match=r"no camera device /dev/video97 .*plugged in"):
        source_class("v4l2")("/dev/video97").open()


class FakeV4L2Capture:
    """Stands in for cv2.VideoCapture on a V4L2 camera: frames at ~500 Hz, controls recorded.

    Each read's buffer timestamp (``CAP_PROP_POS_MSEC``) is ``stamp(k)`` of the frame's number
    (default: every 2 ms from its opening on CLOCK_MONOTONIC: a camera stamps its own frame period,
    whatever the host's scheduling of the reads)."""

    def __init__(self, device, api, *, frames_before_unplug=10**9, refuse=(), stamp=None):
        self.device, self.api = device, api
        self.props: dict[int, float] = {}
        self.refuse = set(refuse)
        self.k = 0
        self.frames_before_unplug = frames_before_unplug
        self.released = False
        t0 = time.monotonic()
        self.stamp = stamp or (lambda k: (t0 + 0.002 * k) * 1000.0)
        self.stamps: list[float] = []  # the buffer timestamps given, in s

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.stamps[-1] * 1000.0 if self.stamps else 0.0
        return self.props.get(prop, -1.0)

    def isOpened(self):
        return True

    def set(self, prop, value):
        if prop in self.refuse:
            return False
        self.props[prop] = value
        return True

    def read(self):
        time.sleep(0.002)
        if self.k >= self.frames_before_unplug:
            return False, None
        img = np.full((H, W, 3), self.k % 256, np.uint8)
        self.stamps.append(self.stamp(self.k) / 1000.0)
        self.k += 1
        return True, img

    def release(self):
        self.released = True


def test_v4l2_locks_exposure_and_white_balance_and_newest_frame_wins(tmp_path, caplog):
    made = []

    def factory(device, api):
        made.append(FakeV4L2Capture(device, api, refuse={cv2.CAP_PROP_BUFFERSIZE}))
        return made[-1]

    src = source_class("v4l2")(str(tmp_path / "video0"), encoding="mono8", width=640, height=480, fps=60.0,
                               exposure_us=8000, white_balance_k=4600, gain=2.0, capture_factory=factory)
    src.open()
    cap = made[0]
    assert cap.api == cv2.CAP_V4L2
    p = cap.props
    assert p[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")
    assert (p[cv2.CAP_PROP_FRAME_WIDTH], p[cv2.CAP_PROP_FRAME_HEIGHT], p[cv2.CAP_PROP_FPS]) == (640, 480, 60.0)
    assert p[cv2.CAP_PROP_AUTO_EXPOSURE] == 1  # V4L2_EXPOSURE_MANUAL
    assert p[cv2.CAP_PROP_EXPOSURE] == 80  # exposure_time_absolute, 100 us units
    assert p[cv2.CAP_PROP_GAIN] == 2.0
    assert p[cv2.CAP_PROP_AUTO_WB] == 0 and p[cv2.CAP_PROP_WB_TEMPERATURE] == 4600
    assert p[cv2.CAP_PROP_AUTOFOCUS] == 0 and cv2.CAP_PROP_FOCUS not in p  # held where it is
    assert any("refused buffer size" in r.getMessage() for r in caplog.records)

    got = []
    for _ in range(8):
        frame = src.read()
        assert frame is not None and frame.valid and frame.image.shape == (H, W)
        assert frame.image[0, 0] == frame.seq % 256
        got.append(frame)
        time.sleep(0.03)  # slower than the camera
    src.close()
    assert cap.released
    assert all(b.seq > a.seq for a, b in zip(got, got[1:]))
    assert sum(f.dropped for f in got[1:]) == got[-1].seq - got[0].seq - (len(got) - 1) > 0


def test_v4l2_frames_carry_the_drivers_capture_stamps_and_its_drops(tmp_path):
    """The stamps are the buffers' (capture time), and a gap in them is frames the driver dropped: a camera
    at 200 Hz whose driver loses every 4th frame gives frame numbers that skip them, so the frames' numbers
    are the camera's and their drops add up to the gaps."""
    t0 = time.monotonic()
    numbers = [k + k // 3 for k in range(10**4)]  # frame 3, 7, 11, ... lost in the driver

    class Lossy(FakeV4L2Capture):
        def read(self):
            ok, img = super().read()
            if ok:
                img[:] = numbers[self.k - 1] % 256  # the camera's frame number
            return ok, img

    made = []
    src = source_class("v4l2")(str(tmp_path / "video0"), fps=200.0, capture_factory=lambda d, a: made.append(
        Lossy(d, a, stamp=lambda k: (t0 + numbers[k] / 200.0) * 1000.0)) or made[-1])
    src.open()
    got = [src.read() for _ in range(6)]
    src.close()
    assert all(f is not None and f.valid for f in got)
    given = made[0].stamps
    for f in got:
        assert f.image[0, 0] == f.seq % 256  # the frame number counts the driver's losses
        assert f.stamp == pytest.approx(t0 + f.seq / 200.0, abs=1e-9) and f.stamp in given
    assert sum(f.dropped for f in got[1:]) == got[-1].seq - got[0].seq - (len(got) - 1) > 0


def _clock_run(driver, arrivals, fps=30.0):
    """(stamps, drops, warnings) of a DriverClock fed driver stamps (s) and arrival times (s)."""
    from vehicle_nlos.camera.v4l2 import DriverClock

    log = logging.getLogger("test.v4l2")
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    log.addHandler(handler)
    try:
        c = DriverClock(fps, log, "v4l2:/dev/video0")
        out = [c.next(d * 1000.0, a) for d, a in zip(driver, arrivals)]
    finally:
        log.removeHandler(handler)
    return [s for s, _ in out], [n for _, n in out], [r.getMessage() for r in records]


@pytest.mark.parametrize("clock, why", [
    ("realtime", r"timestamps are 1\.7e\+09 s ahead of CLOCK_MONOTONIC"),
    ("none", "gives no buffer timestamps"),
    ("stuck", "3 buffer timestamps in a row did not increase"),
])
def test_a_v4l2_driver_clock_that_is_not_monotonic_falls_back_to_arrival_stamps(clock, why):
    """A driver on the wall clock, without stamps, or whose stamps stop increasing (3 in a row): frames are
    stamped as they arrive (still increasing), said once; no drop is guessed from arrival times."""
    now = 1000.0
    k = np.arange(8)
    driver = {"realtime": 1.7e9 + k / 30, "none": 0.0 * k,
              "stuck": now - 0.01 + np.minimum(k, 2) / 30}[clock]  # the driver's clock stops at frame 2
    arrivals = now + k / 10  # 3 periods apart: were they counted, every frame would be 2 drops
    stamps, lost, warned = _clock_run(driver, arrivals)
    assert all(b > a for a, b in zip(stamps, stamps[1:])) and lost == [0] * 8
    assert re.search(why, warned[-1]) and "stamped when they arrive" in warned[-1]
    first = {"realtime": 0, "none": 0, "stuck": 5}[clock]  # stuck: frames 3 and 4 just after frame 2's stamp
    assert stamps[first:] == [pytest.approx(a) for a in arrivals[first:]]
    if clock == "stuck":
        assert stamps[:3] == [pytest.approx(d) for d in driver[:3]] and len(warned) == 2
        assert stamps[2] < stamps[3] < stamps[4] < stamps[2] + 1e-5
    else:
        assert len(warned) == 1


def test_a_v4l2_driver_clock_survives_one_glitch_and_counts_drops_against_the_cameras_own_rate():
    """One repeated stamp (a buffer handed out twice) is taken as just after the last, said once, and the
    driver's clock goes on; a camera that cannot keep the rate its driver reports (15 frames/s of 30:
    exposure-limited) has no drops, each of its frames counted as one against the reported rate did; a
    real drop is still one."""
    now = 1000.0
    driver = [now + k / 30 for k in range(5)] + [now + 4 / 30] + [now + k / 30 for k in range(5, 10)]
    stamps, lost, warned = _clock_run(driver, [d + 0.004 for d in driver])
    assert len(warned) == 1 and "did not increase" in warned[0] and "taken as just after" in warned[0]
    assert stamps[6:] == [pytest.approx(d) for d in driver[6:]] and stamps[5] == pytest.approx(driver[4] + 1e-6)
    assert lost == [0] * 11
    slow = [now + k / 15 for k in range(20) if k != 12]  # 15 frames/s, frame 12 dropped by the driver
    stamps, lost, warned = _clock_run(slow, [d + 0.004 for d in slow], fps=30.0)
    assert not warned and sum(lost[3:]) == 1 and lost[12] == 1  # the first gaps: the reported rate's guess
    assert sum(lost[:3]) <= 2


def test_a_v4l2_grab_thread_that_fails_loses_the_camera_instead_of_going_silent(tmp_path, caplog):
    """An error the grab loop does not expect ends its thread: the reader is told the camera is lost (the node
    then reconnects with its back-off), not left timing out on a slot nobody fills."""
    class Broken(FakeV4L2Capture):
        def get(self, prop):
            if self.k >= 3:
                raise RuntimeError("driver went away mid-ioctl")
            return super().get(prop)

    src = source_class("v4l2")(str(tmp_path / "video0"), capture_factory=lambda d, a: Broken(d, a), timeout_s=2.0)
    src.open()
    with pytest.raises(DeviceLost, match=r"grab thread failed .*driver went away"):
        for _ in range(10):
            src.read()
    src.close()
    assert "the grab thread failed" in caplog.text


def test_v4l2_close_never_releases_the_camera_under_a_read_that_hangs(tmp_path, caplog):
    """A hung device: close() gives up waiting for the grab thread's read, and the thread releases the
    capture when that read returns (releasing it under the read could crash OpenCV)."""
    import threading

    gate = threading.Event()

    class Hanging(FakeV4L2Capture):
        def read(self):
            if self.k >= 3:
                gate.wait(10)  # the device hangs in this read
            return super().read()

    made = []
    src = source_class("v4l2")(str(tmp_path / "video0"),
                               capture_factory=lambda d, api: made.append(Hanging(d, api)) or made[-1])
    src.close_wait_s = 0.2
    src.open()
    while made[0].k < 3:
        time.sleep(0.01)
    src.close()
    assert not made[0].released and "still in a read" in caplog.text
    gate.set()
    deadline = time.monotonic() + 5
    while not made[0].released and time.monotonic() < deadline:
        time.sleep(0.01)
    assert made[0].released


def test_a_v4l2_grab_thread_abandoned_in_a_hung_read_stays_off_the_next_connection(tmp_path, caplog):
    """close() gives up on a hung read and the camera is opened again: when the old read returns, its thread
    releases the old capture and stops; it does not feed the new connection its frames (it did: the stop flag
    and the slot were the source's, cleared and replaced by the reopen)."""
    import threading

    gate = threading.Event()

    class Hanging(FakeV4L2Capture):
        def read(self):
            if self.k >= 3:
                gate.wait(10)
            return super().read()

    class Second(FakeV4L2Capture):
        def read(self):
            ok, img = super().read()
            return ok, (np.full_like(img, 200) if ok else img)

    made = []
    src = source_class("v4l2")(str(tmp_path / "video0"), capture_factory=lambda d, api: made.append(
        (Hanging if not made else Second)(d, api)) or made[-1])
    src.close_wait_s = 0.2
    src.open()
    while made[0].k < 3:
        time.sleep(0.01)
    src.close()
    src.open()  # a reconnect while the old thread is still in its read
    gate.set()
    got = [src.read() for _ in range(20)]
    src.close()
    assert all(f is not None and f.image[0, 0] == 200 for f in got)  # the second camera's frames only
    deadline = time.monotonic() + 5
    while not made[0].released and time.monotonic() < deadline:
        time.sleep(0.01)
    assert made[0].released and made[0].k <= 4  # the old thread read once more, then stopped


def test_v4l2_refused_exposure_lock_is_logged_and_unplug_raises_device_lost(tmp_path, caplog):
    cap = FakeV4L2Capture("x", cv2.CAP_V4L2, frames_before_unplug=3, refuse={cv2.CAP_PROP_AUTO_EXPOSURE})
    src = source_class("v4l2")(str(tmp_path / "video0"), capture_factory=lambda d, a: cap, timeout_s=0.5)
    src.open()
    assert any("NOT locked" in r.getMessage() for r in caplog.records)
    with pytest.raises(DeviceLost, match="stopped delivering"):
        while True:
            src.read()
    src.close()


# ---------------------------------------------------------------- DepthAI (real SDK)

def test_depthai_environment_is_set_before_import(monkeypatch):
    monkeypatch.delenv("DEPTHAI_PROTOCOL", raising=False)
    dai = import_depthai()
    import os

    assert hasattr(dai, "Pipeline")
    assert {k: os.environ[k] for k in ("DEPTHAI_TELEMETRY", "DEPTHAI_CRASHDUMP", "DEPTHAI_ZOO_INTERNET_CHECK",
                                        "DEPTHAI_PROTOCOL")} == {"DEPTHAI_TELEMETRY": "0", "DEPTHAI_CRASHDUMP": "0",
                                                                 "DEPTHAI_ZOO_INTERNET_CHECK": "0",
                                                                 "DEPTHAI_PROTOCOL": "usb"}
    for key in ("DEPTHAI_DISABLE_CRASHDUMP_COLLECTION", "DEPTHAI_DISABLE_STARTUP_NOTIFICATIONS",
                "DEPTHAI_DISABLE_FEEDBACK"):  # uploads to the vendor, named in depthai 3's binary
        assert os.environ[key] == "1"
    import_depthai(ip_camera=True)  # a PoE camera: not restricted to USB
    assert os.environ.get("DEPTHAI_PROTOCOL") != "usb"


def depthai_device_attached() -> bool:
    try:
        return bool(import_depthai().Device.getAllAvailableDevices())
    except RuntimeError:  # no USB access at all (e.g. a container without /dev/bus/usb)
        return False


NO_OAK = pytest.mark.skipif(depthai_device_attached(), reason="a DepthAI device is attached")


@NO_OAK
def test_depthai_without_a_device_says_so():
    """Through the real SDK: no device, or (in a container like this machine's) no USB access at all."""
    with pytest.raises(SourceError, match="no DepthAI device is attached|USB could not be opened"):
        source_class("depthai")().open()


@pytest.fixture(scope="module")
def replay_video(tmp_path_factory):
    frames = [np.dstack([np.full((H, W), 20 + 6 * k, np.uint8)] * 3) for k in range(30)]
    return write_video(tmp_path_factory.mktemp("replay") / "replay.mp4", frames, 30.0, "h264"), frames


def test_depthai_replay_video_runs_without_a_device(replay_video):
    path, frames = replay_video
    src = source_class("depthai")(replay=path, encoding="mono8", fps=60.0)
    assert not src.live  # a replay ends with its file
    got = []
    with src:
        while (frame := src.read()) is not None:
            got.append(frame)
            assert abs(frame.stamp - time.monotonic()) < 5.0  # host steady clock, like CLOCK_MONOTONIC
    assert len(got) >= 20 and all(f.valid for f in got)
    assert got[0].image.shape == (H, W) and got[0].image.dtype == np.uint8
    for f in got:  # the NV12 Y plane of a limited-range file, stretched to full range: the grey frame's own
        assert abs(f.image.mean() - (20 + 6 * f.seq)) < 4.0  # levels, as the video source reads the same file
    assert all(b.stamp > a.stamp for a, b in zip(got, got[1:]))


def test_depthai_replay_slow_consumer_newest_frame_wins(replay_video):
    path, _ = replay_video
    src = source_class("depthai")(replay=path, encoding="bgr8", fps=100.0)
    got = []
    with src:
        while (frame := src.read()) is not None:
            got.append(frame)
            time.sleep(0.1)  # 10 Hz consumer of a 100 Hz stream
    assert got and got[0].image.shape == (H, W, 3)
    seqs = [f.seq for f in got]
    assert seqs == sorted(set(seqs))
    assert sum(f.dropped for f in got) == seqs[-1] - seqs[0] - (len(got) - 1) > 0
    assert len(got) < 20  # not a backlog of all 30


# ---------------------------------------------------------------- DepthAI (fake SDK at the boundary)

class FakeDai:
    """The slice of the depthai module the source uses, recording what it is asked. As the real SDK (3.12,
    checked against it): a board socket the device does not have makes ``Camera.build`` raise RuntimeError,
    ``setManualFocus`` outside 0..255 raises TypeError, and the device has ``close`` and
    ``setMaxReconnectionAttempts``; ``sockets``: the device's."""

    class QueueException(Exception):
        pass

    def __init__(self, frames=(), attached=True, sockets=("CAM_A", "CAM_B")):
        self.calls: list[tuple] = []
        self.attached = attached
        self.quiet = False
        self.running = True
        self.queue_frames = list(frames)
        fake = self

        class DeviceInfo:
            def __init__(self, name):
                fake.calls.append(("DeviceInfo", name))
                self.name = name
                self.protocol = "X_LINK_TCP_IP" if name.count(".") == 3 else "X_LINK_ANY_PROTOCOL"

        class Device:
            def __init__(self, info=None):
                if not fake.attached:
                    raise RuntimeError("No available devices")
                fake.calls.append(("Device", getattr(info, "name", None)))
                fake.calls.append(("protocol", getattr(info, "protocol", None)))

            def setMaxReconnectionAttempts(self, n):
                fake.calls.append(("setMaxReconnectionAttempts", n))

            def close(self):
                fake.calls.append(("close",))

        class Control:
            def setManualFocus(self, position):
                if not 0 <= position <= 255:  # the real binding takes a uint8
                    raise TypeError("setManualFocus(): incompatible function arguments")
                fake.calls.append(("setManualFocus", position))

            def __getattr__(self, name):
                return lambda *a: fake.calls.append((name, *a))

        class Queue:
            def get(self, timeout):
                if fake.queue_frames:
                    return fake.queue_frames.pop(0)
                if fake.quiet:  # nothing within the timeout (the SDK returns None)
                    return None
                raise FakeDai.QueueException("MessageQueue was closed")

        class Output:
            def createOutputQueue(self, maxSize, blocking):
                fake.calls.append(("createOutputQueue", maxSize, blocking))
                return Queue()

        class Camera:
            initialControl = Control()

            def build(self, socket):
                fake.calls.append(("build", socket))
                if socket not in sockets:
                    raise RuntimeError("Camera socket not found on the connected device")
                return self

            def requestOutput(self, size, type, fps):
                fake.calls.append(("requestOutput", size, type, fps))
                return Output()

        class Pipeline:
            def __init__(self, device):
                fake.calls.append(("Pipeline", device))

            def create(self, kind):
                return kind()

            def start(self):
                fake.calls.append(("start",))

            def stop(self):
                fake.calls.append(("stop",))

            def isRunning(self):
                return fake.running

        Type = SimpleNamespace(NV12="NV12", BGR888i="BGR888i", GRAY8="GRAY8")
        self.DeviceInfo, self.Device, self.Pipeline = DeviceInfo, Device, Pipeline
        self.ImgFrame = SimpleNamespace(Type=Type)
        self.node = SimpleNamespace(Camera=Camera)
        self.CameraBoardSocket = SimpleNamespace(**{f"CAM_{c}": f"CAM_{c}" for c in "ABCDEFGHIJ"})
        self.CameraControl = SimpleNamespace(AutoWhiteBalanceMode=SimpleNamespace(AUTO="AWB_AUTO"),
                                             AutoFocusMode=SimpleNamespace(AUTO="AF_AUTO"))
        self.XLinkProtocol = SimpleNamespace(X_LINK_USB_VSC="X_LINK_USB_VSC")
        self.MessageQueue = SimpleNamespace(QueueException=FakeDai.QueueException)


class FakeImgFrame:
    def __init__(self, seq, value, w=W, h=H, stride=192):
        self.seq, self.w, self.h, self.stride = seq, w, h, stride
        data = np.zeros(stride * h * 3 // 2, np.uint8)
        data[: stride * h] = value
        self.data = data

    def getSequenceNum(self): return self.seq
    def getTimestamp(self): return __import__("datetime").timedelta(seconds=100 + self.seq / 30)
    def getWidth(self): return self.w
    def getHeight(self): return self.h
    def getType(self): return "NV12"
    def getStride(self): return self.stride
    def getData(self): return self.data


def test_depthai_camera_is_locked_by_default_and_picked_by_serial():
    sdk = FakeDai(frames=[FakeImgFrame(0, 50), FakeImgFrame(3, 80)])
    src = source_class("depthai")("18443010D1B0C81200", encoding="mono8", width=960, height=540, fps=25.0,
                                  exposure_us=5000, iso=200, white_balance_k=4500, sdk=sdk)
    src.open()
    assert ("DeviceInfo", "18443010D1B0C81200") in sdk.calls and ("Device", "18443010D1B0C81200") in sdk.calls
    # by MxID over USB only: the SDK's any-protocol search of a named device broadcasts UDP on the network
    assert ("protocol", "X_LINK_USB_VSC") in sdk.calls
    assert ("build", "CAM_A") in sdk.calls
    assert ("setManualExposure", 5000, 200) in sdk.calls
    assert ("setManualWhiteBalance", 4500) in sdk.calls
    assert not any(c[0].startswith(("setAutoExposure", "setAutoWhiteBalance")) for c in sdk.calls)
    # focused once, then held: the SDK's continuous autofocus hunts, which moves the image
    assert ("setAutoFocusMode", "AF_AUTO") in sdk.calls and ("setAutoFocusTrigger",) in sdk.calls
    assert ("requestOutput", (960, 540), "NV12", 25.0) in sdk.calls  # NV12: mono8 is its Y plane
    assert ("createOutputQueue", 1, False) in sdk.calls  # one slot, non-blocking: newest wins
    a, b = src.read(), src.read()
    assert a.image.shape == (H, W) and a.image.flags.c_contiguous and (a.image == 50).all()
    assert (b.seq, b.dropped, b.stamp) == (3, 2, 100.1)
    with pytest.raises(DeviceLost, match="stopped delivering"):
        src.read()  # the queue closed: the device is gone
    src.close()
    assert ("stop",) in sdk.calls


def test_depthai_device_that_stops_without_closing_its_queue_is_lost():
    """A live read that times out asks the pipeline: a stopped one is a lost device (reconnected by
    camera_ingest), not a camera that is slow, which would stay 'stalled' for good."""
    sdk = FakeDai()
    src = source_class("depthai")(sdk=sdk)
    src.open()
    sdk.quiet = True
    assert src.read() is None  # running, nothing yet: ask again
    sdk.running = False
    with pytest.raises(DeviceLost, match="pipeline stopped"):
        src.read()
    src.close()


def test_depthai_auto_modes_and_missing_device():
    sdk = FakeDai()
    src = source_class("depthai")(auto_exposure=True, auto_white_balance=True, sdk=sdk)
    src.open()
    assert ("setAutoExposureEnable",) in sdk.calls and ("setAutoWhiteBalanceMode", "AWB_AUTO") in sdk.calls
    with pytest.raises(SourceError, match="no DepthAI device is attached with id or address '10.0.0.9'"):
        source_class("depthai")("10.0.0.9", sdk=FakeDai(attached=False)).open()
    sdk = FakeDai()
    source_class("depthai")("10.0.0.9", lens_position=120, sdk=sdk).open()  # a PoE camera by address
    assert ("protocol", "X_LINK_TCP_IP") in sdk.calls and ("setManualFocus", 120) in sdk.calls
    assert not any(c[0] == "setAutoFocusMode" for c in sdk.calls)
    usb = FakeDai(attached=False)
    usb.Device = lambda info=None: (_ for _ in ()).throw(RuntimeError("Couldn't retrieve all connected devices - "
                                                                      "status 12"))
    with pytest.raises(SourceError, match="USB could not be opened: install Luxonis' udev rules"):
        source_class("depthai")(sdk=usb).open()  # not "check the cable": the device may well be there
    with pytest.raises(SourceError, match="unknown board socket 'CAM_Z'"):
        source_class("depthai")(board_socket="CAM_Z", sdk=FakeDai()).open()


def test_depthai_camera_set_up_failures_close_the_device_and_say_what():
    """A board socket this OAK does not have (the SDK's RuntimeError from Camera.build) is a SourceError
    naming it, and the device is closed (left open, the next attempt found it taken); a lens position the
    SDK cannot take (setManualFocus: 0..255) and an IPv6 address (the SDK searches every protocol for one,
    broadcasting) are refused at construction; the SDK's own reconnection is off (camera_ingest's is used)."""
    from vehicle_nlos.camera.oak import is_ip

    sdk = FakeDai(sockets=("CAM_A",))
    src = source_class("depthai")(board_socket="CAM_C", sdk=sdk)
    with pytest.raises(SourceError, match=r"could not be set up on CAM_C: Camera socket not found"):
        src.open()
    assert ("close",) in sdk.calls and not src.is_open
    with pytest.raises(SourceError, match=r"lens_position 300: expected -1 .* 0\.\.255"):
        source_class("depthai")(lens_position=300, sdk=FakeDai())
    sdk = FakeDai()
    src = source_class("depthai")(lens_position=255, sdk=sdk)
    src.open()
    assert ("setManualFocus", 255) in sdk.calls and ("setMaxReconnectionAttempts", 0) in sdk.calls
    src.close()
    assert ("close",) in sdk.calls
    assert is_ip("192.168.1.44") and not is_ip("fe80::1") and not is_ip("18443010D1B0C81200")
    with pytest.raises(SourceError, match="IPv6 address is not supported"):
        source_class("depthai")("fe80::1", sdk=FakeDai())
