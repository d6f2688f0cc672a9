"""The ``--stats`` table (`RateMonitor.report`): a silent camera's placeholder frames are said as such, not
counted as a live topic, and the CAN node's frames sent and send failures have a line."""

from __future__ import annotations

import numpy as np

from vehicle_nlos.msgs import CanStatus, Detection, Fault, Image
from vehicle_nlos.runtime import DeterministicExecutor, SourceNode
from vehicle_nlos.runtime.monitor import RateMonitor, is_placeholder

NO_IMAGE = np.zeros((0, 0), np.uint8)


def _placeholder(stamp: float, seq: int) -> Image:
    return Image(stamp=stamp, seq=seq, valid=False, image=NO_IMAGE, encoding="mono8", faults=Fault.NO_FRAMES)


def test_placeholders_are_counted_apart_and_do_not_make_the_camera_alive() -> None:
    now = [0.0]
    mon = RateMonitor(lambda: now[0])
    mon.declare("/camera/image_raw", 30.0)
    for k in range(20):  # a silent camera: only the source's stand-ins, 5 a second
        now[0] = k / 5
        mon.record("/camera/image_raw", 30.0, _placeholder(now[0], k))
    s = mon.stats("/camera/image_raw")
    assert s.count == 0 and s.rate_hz == 0.0 and not s.alive and not s.rate_ok
    assert s.placeholders == 20 and abs(s.placeholder_hz - 5.0) < 1e-9
    row = next(line for line in mon.report().splitlines() if line.startswith("/camera/image_raw"))
    assert row.split()[1:3] == ["0", "0.0"] and row.endswith("NOT ALIVE, placeholders 5.0 Hz (20)")


def test_damaged_frames_and_can_status_are_real_traffic() -> None:
    """Only a frame that never came is a placeholder: a damaged frame (invalid, no NO_FRAMES) shows the
    camera alive, and can_status (the CAN node's own, on its timer) counts even while it says NO_FRAMES."""
    damaged = Image(stamp=0.0, seq=0, valid=False, image=NO_IMAGE, faults=Fault.CORRUPT_FRAME)
    assert not is_placeholder(damaged) and not is_placeholder(None)
    assert is_placeholder(Detection(stamp=0.0, seq=0, valid=False, faults=Fault.NO_FRAMES))
    assert not is_placeholder(CanStatus(stamp=0.0, seq=0, valid=False, faults=Fault.NO_FRAMES))


class _SilentThenLive(SourceNode):
    """2 s of placeholders at 5 Hz (a silent camera), then 2 s of frames at 30 Hz."""

    def on_start(self) -> None:
        self.pub = self.create_publisher("camera/image_raw")
        self.status = self.create_publisher("nlos/can_status")
        self.k = 0

    def poll(self) -> bool:
        if self.k >= 70:
            return False
        t = self.k / 5 if self.k < 10 else 2.0 + (self.k - 10) / 30
        if self.k < 10:
            self.pub.publish(_placeholder(t, self.k))
        else:
            self.pub.publish(Image(stamp=t, seq=self.k, image=np.zeros((2, 2), np.uint8), encoding="mono8"))
        self.status.publish(CanStatus(stamp=t, seq=self.k, frames_sent=3 * self.k, send_errors=self.k // 20))
        self.k += 1
        return True


def test_the_executor_report_says_placeholders_and_the_can_counts() -> None:
    ex = DeterministicExecutor()
    ex.add_node(_SilentThenLive("camera"))
    ex.run()
    s = ex.topic_stats("/camera/image_raw")
    assert (s.count, s.placeholders) == (60, 10) and s.alive
    report = ex.report()
    row = next(line for line in report.splitlines() if line.startswith("/camera/image_raw"))
    assert row.split()[1] == "60" and row.endswith(", placeholders 0.0 Hz (10)")  # none within the last second
    assert "CAN (/nlos/can_status): 207 frames sent, 3 send failures" in report.splitlines()
