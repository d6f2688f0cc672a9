"""Runtime overhead: what the executors cost per message, apart from the nodes' own work.

Prints (noisy on a shared machine; ratios from one run are the meaningful part):
- deterministic: source frames per second through a 3-node chain of no-op
  nodes, and the cost per delivery;
- threaded: publish-to-callback latency (median, p99) of one subscriber, and
  the time one publish() takes with a slow subscriber attached (the camera's
  cost: it must not depend on how slow the subscriber is);
- threaded, a camera at 30 fps feeding a chain of 4 nodes that each spend
  ~1 ms in Python (holding the GIL) and ~1 ms in a GIL-free call: the
  camera-to-end latency minus the nodes' own (mean, measured) time, with the chain run inline
  (the default) and with every node taking its messages in its own thread.

Run: python bench/runtime.py
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from vehicle_nlos.msgs import BearingProfile, Detection, GroundPatch, Image, Residual
from vehicle_nlos.runtime import DeterministicExecutor, Node, SourceNode, ThreadedExecutor

IMG = np.zeros((480, 640), np.uint8)
GRID = np.zeros(1000, np.float32)
MASK = np.ones(1000, bool)


class Source(SourceNode):
    frames = 20000
    period_s = 0.0

    def on_start(self) -> None:
        self.pub = self.create_publisher("camera/image_raw")
        self.seq = 0
        self.publish_s: list[float] = []

    def poll(self) -> bool:
        if self.seq >= self.frames:
            return False
        if self.period_s:
            time.sleep(self.period_s)
        msg = Image(stamp=time.monotonic() if self.period_s else self.seq / 30.0, seq=self.seq, image=IMG)
        t = time.perf_counter()
        self.pub.publish(msg)
        self.publish_s.append(time.perf_counter() - t)
        self.seq += 1
        return True


class Stage1(Node):
    def on_start(self) -> None:
        self.pub = self.create_publisher("ground/patch")
        self.create_subscription("camera/image_raw", self.on_msg)

    def on_msg(self, m: Image) -> None:
        self.pub.publish(GroundPatch(stamp=m.stamp, seq=m.seq, values=GRID, mask=MASK, H=np.eye(3)))


class Stage2(Node):
    def on_start(self) -> None:
        self.pub = self.create_publisher("ground/residual")
        self.create_subscription("ground/patch", self.on_msg)

    def on_msg(self, m: GroundPatch) -> None:
        self.pub.publish(Residual(stamp=m.stamp, seq=m.seq, values=GRID, mask=MASK))


class Sink(Node):
    delay_s = 0.0

    def on_start(self) -> None:
        self.latency: list[float] = []
        self.create_subscription("camera/image_raw", self.on_msg)

    def on_msg(self, m: Image) -> None:
        self.latency.append(time.monotonic() - m.stamp)
        if self.delay_s:
            time.sleep(self.delay_s)


def deterministic() -> None:
    ex = DeterministicExecutor()
    src = ex.add_node(Source("camera"))
    ex.add_node(Stage1("stage1"))
    ex.add_node(Stage2("stage2"))
    out = []
    ex.subscribe("/ground/residual", out.append)
    t = time.perf_counter()
    ex.run()
    dt = time.perf_counter() - t
    deliveries = 3 * src.frames  # image -> stage1, patch -> stage2, residual -> observer
    print(f"deterministic: {src.frames / dt:,.0f} frames/s through 3 no-op nodes, "
          f"{dt / deliveries * 1e6:.1f} us per delivery (incl. message construction)")


def threaded(delay_s: float, label: str) -> None:
    Source.frames, Source.period_s, Sink.delay_s = 300, 1 / 200, delay_s
    ex = ThreadedExecutor()
    src = ex.add_node(Source("camera"))
    sink = ex.add_node(Sink("sink"))
    ex.run(until_sources_done=True, handle_signals=False)
    lat = sorted(sink.latency)
    pub = sorted(src.publish_s)
    print(f"threaded, {label}: latency median {statistics.median(lat) * 1e3:.2f} ms, "
          f"p99 {lat[int(0.99 * (len(lat) - 1))] * 1e3:.2f} ms; publish() median {statistics.median(pub) * 1e6:.1f} us, "
          f"max {pub[-1] * 1e6:.0f} us; subscriber saw {len(lat)}/{src.frames} frames")


def work(seconds: float) -> None:
    """Half the time in Python (holds the GIL, like node code), half in a GIL-free call (like OpenCV)."""
    end = time.perf_counter() + seconds / 2
    while time.perf_counter() < end:
        pass
    time.sleep(seconds / 2)


class Chain(Node):
    """One stage of the chain camera -> patch -> residual -> profile -> detection; ``work_s`` per message."""

    work_s = 0.002
    STAGES = {"camera/image_raw": ("ground/patch", lambda m: GroundPatch(stamp=m.stamp, seq=m.seq, values=GRID,
                                                                         mask=MASK, H=np.eye(3))),
              "ground/patch": ("ground/residual", lambda m: Residual(stamp=m.stamp, seq=m.seq, values=GRID,
                                                                     mask=MASK)),
              "ground/residual": ("nlos/profile", lambda m: BearingProfile(stamp=m.stamp, seq=m.seq,
                                                                           bearings_deg=GRID, x=GRID, std=GRID)),
              "nlos/profile": ("nlos/detection", lambda m: Detection(stamp=m.stamp, seq=m.seq))}

    def __init__(self, name: str, topic: str) -> None:
        super().__init__(name)
        self.topic = topic

    def on_start(self) -> None:
        out, self.make = self.STAGES[self.topic]
        self.pub = self.create_publisher(out)
        self.create_subscription(self.topic, self.on_msg)

    def on_msg(self, m) -> None:
        work(self.work_s)
        self.pub.publish(self.make(m))


def chain(inline: bool) -> None:
    Source.frames, Source.period_s = 150, 1 / 30
    ex = ThreadedExecutor(inline=inline)
    ex.add_node(Source("camera"))
    for k, topic in enumerate(Chain.STAGES):
        ex.add_node(Chain(f"stage{k}", topic))
    lat: list[float] = []
    ex.subscribe("/nlos/detection", lambda m: lat.append(time.monotonic() - m.stamp))
    ex.run(until_sources_done=True, handle_signals=False)
    busy = sum(ex.monitor.node_stats(f"/stage{k}").mean_s for k in range(len(Chain.STAGES)))  # measured work
    over = sorted(x - busy for x in lat[15:])
    print(f"threaded chain of {len(Chain.STAGES)} x {Chain.work_s * 1e3:.0f} ms at 30 fps, "
          f"{'inline' if inline else 'a thread per node'}: latency minus work median "
          f"{statistics.median(over) * 1e3:.2f} ms, p99 {over[int(0.99 * (len(over) - 1))] * 1e3:.2f} ms "
          f"({len(lat)}/{Source.frames} frames)")


if __name__ == "__main__":
    deterministic()
    threaded(0.0, "fast subscriber")
    threaded(0.05, "subscriber taking 50 ms")
    chain(inline=True)
    chain(inline=False)
