"""Threaded executor: inline chains (a processing node's output runs on in its thread, node semantics kept), gc."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest
from graph_nodes import FakeCamera, Smoother

from vehicle_nlos.msgs import AlertLevel, CanStatus, Detection, Residual
from vehicle_nlos.runtime import Node, Param, ThreadedExecutor


class _Checked(Node):
    """A node that records the thread and seq of each message and counts overlapping callbacks."""

    def _start_checks(self) -> None:
        self.threads: list[str] = []
        self.seqs: list[int] = []
        self.overlaps = 0
        self._running = threading.Lock()

    @contextlib.contextmanager
    def _exclusive(self, seq: int | None = None):
        """Run a callback body, counting it as an overlap if another callback of this node is running."""
        if not self._running.acquire(blocking=False):
            self.overlaps += 1
            self._running.acquire()
        try:
            if seq is not None:
                self.threads.append(threading.current_thread().name)
                self.seqs.append(seq)
            yield
        finally:
            self._running.release()


class Stage(_Checked):
    """residual -> detection, recording the thread each message ran in and any overlap of its callbacks."""

    def on_start(self) -> None:
        self._start_checks()
        self.pub = self.create_publisher("nlos/detection")
        self.create_subscription("ground/residual", self.on_residual)

    def on_residual(self, msg: Residual) -> None:
        with self._exclusive(msg.seq):
            self.pub.publish(Detection(stamp=msg.stamp, seq=msg.seq, level=AlertLevel.CLEAR))


class Sink(_Checked):
    """detection (depth 10, reliable) and a fast timer, all checked for overlap and order."""

    PARAMS = {"work_s": Param(0.0, "busy time per detection (s)", min=0.0),
              "period_s": Param(60.0, "timer period (s)", min=0.001)}

    def on_start(self) -> None:
        self._start_checks()
        self.ticks = 0
        self.pub = self.create_publisher("nlos/can_status")
        self.create_subscription("nlos/detection", self.on_detection)
        self.create_timer(self.param("period_s"), self.on_timer)

    def on_detection(self, msg: Detection) -> None:
        with self._exclusive(msg.seq):
            if self.param("work_s"):
                time.sleep(self.param("work_s"))
            self.pub.publish(CanStatus(stamp=msg.stamp, seq=msg.seq))

    def on_timer(self) -> None:
        with self._exclusive():
            self.ticks += 1
            time.sleep(0.001)


def run_chain(inline: bool, frames: int = 40, sink_work: float = 0.0, sink_period: float = 60.0):
    ex = ThreadedExecutor(inline=inline, shutdown_timeout_s=2.0)
    ex.add_node(FakeCamera("camera", params={"frames": frames, "fps": 200.0, "realtime": True}))
    ex.add_node(Smoother("smoother"))
    stage = ex.add_node(Stage("stage"))
    sink = ex.add_node(Sink("sink", params={"work_s": sink_work, "period_s": sink_period}))
    out: list[int] = []
    ex.subscribe("/nlos/can_status", lambda m: out.append(m.seq))
    ex.run(until_sources_done=True, handle_signals=False, duration_s=30)
    return ex, stage, sink, out


def test_a_chain_runs_back_to_back_in_the_thread_of_its_first_processing_node():
    ex, stage, sink, out = run_chain(inline=True)
    # camera -> smoother is a queue hand-over (the camera never waits); the rest runs in the smoother's thread
    assert stage.threads and set(stage.threads) == {"node/smoother"}
    assert set(sink.threads) == {"node/smoother"}
    assert out == stage.seqs == sink.seqs  # nothing lost or reordered on the way
    assert out[-1] == 39  # until_sources_done waited for the last frame's chain
    assert ex.monitor.node_stats("/stage").calls == len(stage.seqs)  # inline callbacks are timed per node


def test_without_inline_every_node_takes_its_messages_in_its_own_thread():
    _, stage, sink, out = run_chain(inline=False)
    assert set(stage.threads) == {"node/stage"} and set(sink.threads) == {"node/sink"}
    assert out[-1] == 39


@pytest.mark.parametrize("inline", [True, False])
def test_a_nodes_callbacks_never_overlap_and_a_busy_node_keeps_its_message_order(inline):
    # the sink is busy about half the time (1 ms per frame at 200 fps, a 1 ms timer every 3 ms):
    # detections reach it inline when it is idle and through its queue (depth 10) when it is busy
    _, stage, sink, out = run_chain(inline=inline, frames=120, sink_work=0.001, sink_period=0.003)
    assert stage.overlaps == 0 and sink.overlaps == 0
    assert sink.ticks > 0 and sink.seqs
    assert sink.seqs == sorted(set(sink.seqs))  # in order, no duplicates, whichever path each took
    assert out == sink.seqs
    if inline:
        assert set(sink.threads) == {"node/smoother", "node/sink"}  # both paths were taken


class Fragile(Node):
    """detection -> can_status; raises on its 3rd message (per incarnation)."""

    starts = 0

    def on_start(self) -> None:
        Fragile.starts += 1
        self.n = 0
        self.pub = self.create_publisher("nlos/can_status")
        self.create_subscription("nlos/detection", self.on_detection)

    def on_detection(self, msg: Detection) -> None:
        self.n += 1
        if self.n == 3:
            raise RuntimeError(f"fragile at {msg.seq}")
        self.pub.publish(CanStatus(stamp=msg.stamp, seq=msg.seq))


class _UntilRespawned(FakeCamera):
    """The FakeCamera, endless until the Fragile node has been re-created, then 20 frames more: the new
    incarnation gets frames however late a busy machine starts the chain (60 frames at 200 fps were once
    all gone before the chain's first three had reached it, and the respawn had nothing left to show)."""

    def poll(self) -> bool:
        if Fragile.starts >= 2:
            self.after = getattr(self, "after", 0) + 1
            if self.after > 20:
                return False
        return super().poll()


def test_a_node_failing_inline_is_respawned_by_its_own_thread(caplog):
    Fragile.starts = 0
    ex = ThreadedExecutor(shutdown_timeout_s=2.0)
    cam = ex.add_node(_UntilRespawned("camera", params={"frames": 0, "fps": 200.0, "realtime": True}))
    ex.add_node(Smoother("smoother"))
    stage = ex.add_node(Stage("stage"))
    ex.add_node(Fragile("fragile"), respawn=True, respawn_delay=0.05)
    out: list[int] = []
    ex.subscribe("/nlos/can_status", lambda m: out.append(m.seq))
    ex.run(until_sources_done=True, handle_signals=False, duration_s=30)
    assert "exception in on_detection" in caplog.text and "respawned" in caplog.text
    assert Fragile.starts >= 2 and ex.monitor.node_stats("/fragile").respawns >= 1
    # until_sources_done waited for the last frame's chain, which went on after the failure
    assert stage.seqs[-1] == cam.seq - 1 and out and out[-1] > stage.seqs[2]
    assert np.all(np.diff(out) > 0)


def test_the_started_graph_is_kept_out_of_the_collectors_scans_until_shutdown():
    import gc

    ex = ThreadedExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 5, "fps": 200.0, "realtime": True}))
    ex.add_node(Smoother("smoother"))
    with ex:
        assert gc.get_freeze_count() > 1000  # modules, node state: no full collection walks over them
    assert gc.get_freeze_count() == 0  # given back at shutdown
    plain = ThreadedExecutor(freeze_gc=False)
    with plain:
        assert gc.get_freeze_count() == 0


class Deferring(Smoother):
    """The Smoother, deferring a step after each publish (as the stabiliser defers its keyframe upkeep)."""

    def on_start(self) -> None:
        super().on_start()
        self.events: list[tuple[str, int]] = []

    def on_image(self, msg) -> None:
        super().on_image(msg)
        self.defer(lambda: self.events.append(("deferred", msg.seq)))


def test_deferred_work_runs_after_the_chain_its_callback_started():
    ex = ThreadedExecutor(shutdown_timeout_s=2.0)
    ex.add_node(FakeCamera("camera", params={"frames": 20, "fps": 40.0, "realtime": True}))
    node = ex.add_node(Deferring("smoother"))
    ex.add_node(Stage("stage"))
    ex.subscribe("/nlos/detection", lambda m: node.events.append(("detection", m.seq)))
    ex.run(until_sources_done=True, handle_signals=False, duration_s=30)
    # the detection of each frame (two nodes downstream, inline) comes before the smoother's deferred step
    seqs = [s for kind, s in node.events[::2]]  # (the camera's keep-last queue drops frames on a busy machine)
    assert len(seqs) >= 3 and seqs[-1] == 19
    assert node.events == [(kind, s) for s in seqs for kind in ("detection", "deferred")]
    assert ex.monitor.node_stats("/smoother").calls == 2 * len(seqs)  # the deferred steps count as its time
