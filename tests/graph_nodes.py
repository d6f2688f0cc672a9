"""Test nodes for the runtime tests (package ``nlos_test``), not part of the product.

``register()`` makes them launchable as ``pkg: nlos_test`` with
``$(find-pkg-share nlos_test)`` = this folder; ``run_with_test_nodes.py``
does that for a ``vehicle-nlos`` subprocess, so no launch file has to name a
Python path.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from vehicle_nlos.msgs import AlertLevel, CanStatus, Image, Residual
from vehicle_nlos.runtime import Node, Param, SourceNode, registry

TESTS = Path(__file__).resolve().parent


class FakeCamera(SourceNode):
    """Publishes seeded random frames stamped ``seq / fps``; paced in real time if ``realtime``."""

    PARAMS = {
        "frames": Param(30, "frames to publish; 0 = endless", min=0),
        "fps": Param(30.0, "frame rate (stamps are seq / fps)", min=0.1, max=1000.0),
        "realtime": Param(False, "sleep between frames (live use)"),
        "size": Param([24, 32], "image height, width", type=list, length=2, min=1),
        "seed": Param(7, "random seed"),
        "stamp_offset": Param(0.0, "added to every stamp (s)"),
    }

    def on_start(self) -> None:
        self.pub = self.create_publisher("camera/image_raw")
        self.seq = 0
        self.t0 = time.monotonic()
        self.finished_at: float | None = None
        self.stopped = False

    def on_stop(self) -> None:
        self.stopped = True

    def poll(self) -> bool:
        frames = self.param("frames")
        if frames and self.seq >= frames:
            self.finished_at = time.monotonic()
            return False
        if self.param("realtime"):
            wait = self.t0 + self.seq / self.param("fps") - time.monotonic()
            if wait > 0:
                time.sleep(min(wait, 0.1))
                if wait > 0.1:
                    return True
        rng = np.random.default_rng(self.param("seed") + self.seq)
        h, w = self.param("size")
        img = rng.integers(0, 256, size=(h, w), dtype=np.uint8)
        msg = Image(stamp=self.param("stamp_offset") + self.seq / self.param("fps"), seq=self.seq, image=img,
                    encoding="mono8")
        self.pub.publish(msg)
        self.seq += 1
        return True


class Smoother(Node):
    """camera/image_raw -> ground/residual: frame minus an exponential average (float math)."""

    PARAMS = {"alpha": Param(0.2, "EMA weight of the new frame", min=0.0, max=1.0)}

    def on_start(self) -> None:
        self.avg: np.ndarray | None = None
        self.pub = self.create_publisher("ground/residual")
        self.create_subscription("camera/image_raw", self.on_image)

    def on_image(self, msg: Image) -> None:
        frame = msg.image.astype(np.float32) / 255.0
        self.avg = frame if self.avg is None else (1 - self.param("alpha")) * self.avg + self.param("alpha") * frame
        self.pub.publish(Residual(stamp=msg.stamp, seq=msg.seq, values=frame - self.avg,
                                  mask=np.ones(frame.shape, bool)))


class Reporter(Node):
    """A timer node: every ``period_s`` publishes nlos/can_status with the residual energy seen so far."""

    PARAMS = {"period_s": Param(0.1, "status period (s)", min=0.001)}

    def on_start(self) -> None:
        self.energy = 0.0
        self.n = 0
        self.pub = self.create_publisher("nlos/can_status")
        self.create_subscription("ground/residual", self.on_residual)
        self.create_timer(self.param("period_s"), self.on_timer)

    def on_residual(self, msg: Residual) -> None:
        self.energy += float(np.square(msg.values, dtype=np.float64).sum())

    def on_timer(self) -> None:
        alive = self.topic_stats("ground/residual").rate_ok
        self.pub.publish(CanStatus(stamp=self.now(), seq=self.n, valid=alive, frame_rate=self.energy,
                                   level=AlertLevel.CLEAR if alive else AlertLevel.UNAVAILABLE))
        self.n += 1


class SlowConsumer(Node):
    """Takes ``delay_s`` per frame and records which frames it got."""

    PARAMS = {"delay_s": Param(0.02, "processing time per frame (s)", min=0.0)}

    def on_start(self) -> None:
        self.seqs: list[int] = []
        self.create_subscription("camera/image_raw", self.on_image)

    def on_image(self, msg: Image) -> None:
        self.seqs.append(msg.seq)
        time.sleep(self.param("delay_s"))


class Crasher(Node):
    """Raises on its ``crash_at``-th frame; counts its incarnations (class-wide) to show respawn."""

    PARAMS = {"crash_at": Param(3, "frame count (per incarnation) that raises", min=1)}
    starts = 0
    lock = threading.Lock()

    def on_start(self) -> None:
        with Crasher.lock:
            Crasher.starts += 1
        self.count = 0
        self.pub = self.create_publisher("nlos/can_status")
        self.create_subscription("camera/image_raw", self.on_image)

    def on_image(self, msg: Image) -> None:
        self.count += 1
        if self.count == self.param("crash_at"):
            raise RuntimeError(f"test crash at frame {msg.seq}")
        self.pub.publish(CanStatus(stamp=msg.stamp, seq=msg.seq))


class Idle(Node):
    """Does nothing; has parameters of every type for the validation tests."""

    PARAMS = {
        "gain": Param(1.5, "a float", min=0.0, max=10.0),
        "count": Param(3, "an int", min=0),
        "mode": Param("auto", "a choice", choices=("auto", "fixed")),
        "enabled": Param(True, "a bool"),
        "H": Param([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "3x3 homography, row-major", type=list, length=9),
        "label": Param("x", "a string"),
    }


class SlowStart(Node):
    """Takes ``start_s`` to start (a device being opened); writes its start and stop into ``marks``."""

    PARAMS = {"start_s": Param(0.0, "on_start duration (s)", min=0.0), "marks": Param("", "file of marks")}

    def _mark(self, what: str) -> None:
        with open(self.param("marks"), "a") as f:
            f.write(f"{self.fqn} {what}\n")

    def on_start(self) -> None:
        self._mark("starting")
        time.sleep(self.param("start_s"))
        self._mark("started")

    def on_stop(self) -> None:
        self._mark("stopped")


NODES = {"fake_camera": FakeCamera, "smoother": Smoother, "reporter": Reporter, "slow_consumer": SlowConsumer,
         "crasher": Crasher, "idle": Idle, "slow_start": SlowStart}


def register() -> None:
    """Make the test nodes launchable as ``pkg: nlos_test``."""
    registry.register_package("nlos_test", share=TESTS)
    for exec_name, cls in NODES.items():
        registry.register_node("nlos_test", exec_name, cls)
