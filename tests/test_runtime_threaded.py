"""Threaded executor: keep-last dropping, a camera that never waits, respawn, prompt shutdown."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
from graph_nodes import Crasher, FakeCamera, Reporter, SlowConsumer, Smoother

from vehicle_nlos.runtime import Node, ThreadedExecutor


class _GatedCamera(FakeCamera):
    """The FakeCamera, setting ``done`` once it has published its last frame."""

    done = threading.Event()

    def poll(self) -> bool:
        more = super().poll()
        if more is False:
            _GatedCamera.done.set()
        return more


class _StuckConsumer(SlowConsumer):
    """Stuck in its first callback until the camera has published every frame (at most 30 s)."""

    camera_finished_meanwhile: bool | None = None

    def on_image(self, msg) -> None:
        first = not self.seqs
        super().on_image(msg)
        if first:
            _StuckConsumer.camera_finished_meanwhile = _GatedCamera.done.wait(30.0)


def test_slow_subscriber_drops_old_frames_and_never_blocks_the_camera():
    """Ordering, not timing: the consumer sits in its first callback until the camera has published all
    60 frames, which a camera that waited for its subscriber could never do (the wait would time out)."""
    _GatedCamera.done.clear()
    _StuckConsumer.camera_finished_meanwhile = None
    ex = ThreadedExecutor()
    cam = ex.add_node(_GatedCamera("camera", params={"frames": 60, "fps": 100.0, "realtime": True}))
    slow = ex.add_node(_StuckConsumer("slow", params={"delay_s": 0.05}))
    ex.run(until_sources_done=True, handle_signals=False, duration_s=60)
    assert _StuckConsumer.camera_finished_meanwhile is True  # the camera went on while its subscriber was busy
    assert cam.finished_at is not None and cam.seq == 60
    # keep-last: after its first frame the consumer got only the newest one, the last
    assert len(slow.seqs) <= 2 and slow.seqs == sorted(set(slow.seqs)) and slow.seqs[-1] == 59
    stats = ex.topic_stats("/camera/image_raw")
    assert stats.count == 60 and stats.dropped == 60 - len(slow.seqs)
    assert ex.monitor.node_stats("/slow").mean_s >= 0.045  # processing time is measured per node


def test_timers_run_on_the_live_clock_and_stats_are_printable():
    ex = ThreadedExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 0, "fps": 30.0, "realtime": True}))
    ex.add_node(Smoother("smoother"))
    ex.add_node(Reporter("reporter", params={"period_s": 0.05}))
    statuses = []
    enough = threading.Event()

    def on_status(msg) -> None:
        statuses.append(msg)
        if len(statuses) >= 6:
            enough.set()

    ex.subscribe("/nlos/can_status", on_status)
    stopper = threading.Thread(target=lambda: (enough.wait(60.0), ex.shutdown()))
    t0 = time.monotonic()
    stopper.start()
    ex.run(handle_signals=False)  # until the stopper has seen six statuses (or a minute has passed)
    elapsed = time.monotonic() - t0
    stopper.join()
    assert enough.is_set(), len(statuses)
    # 20 Hz from the timer's creation: at most one call per period (a late timer skips, never bursts)
    assert len(statuses) <= elapsed / 0.05 + 1, (len(statuses), elapsed)
    assert t0 <= statuses[-1].stamp <= time.monotonic()  # live: now() is the monotonic clock, not drive time
    report = ex.report()
    assert "/camera/image_raw" in report and "/smoother" in report and "/reporter" in report


def test_respawn_after_a_node_raises(caplog):
    Crasher.starts = 0
    ex = ThreadedExecutor()
    # 100 frames over 0.5 s: even a subscriber starved by a busy machine (keep-last 1) sees 3 of them
    ex.add_node(FakeCamera("camera", params={"frames": 100, "fps": 200.0, "realtime": True}))
    ex.add_node(Crasher("crasher", params={"crash_at": 3}), respawn=True, respawn_delay=0.01)
    out = []
    ex.subscribe("/nlos/can_status", lambda m: out.append(m.seq))
    ex.run(until_sources_done=True, handle_signals=False)
    assert Crasher.starts >= 2
    assert ex.monitor.node_stats("/crasher").respawns == Crasher.starts - 1 >= 1
    assert "node '/crasher': exception in on_image" in caplog.text and "respawned" in caplog.text
    first_crash = out[1] + 1  # the third frame the first incarnation saw
    assert any(seq > first_crash for seq in out)  # the new incarnation published again


def test_a_node_that_keeps_raising_respawns_ever_more_slowly(caplog):
    """Raising on its first frame, each time: with no back-off it was re-created ~500 times a
    second (a traceback and a start each); now the waits double from 0.1 s (0.1 + 0.2 + 0.4 + 0.8)."""
    Crasher.starts = 0
    ex = ThreadedExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 400, "fps": 200.0, "realtime": True}))  # 2 s
    ex.add_node(Crasher("crasher", params={"crash_at": 1}), respawn=True, respawn_delay=0.0)
    t0 = time.monotonic()
    ex.run(until_sources_done=True, handle_signals=False)
    elapsed = time.monotonic() - t0  # the camera's 2 s and the respawn still waited for (longer on a busy machine)
    # respawn k (k >= 2) comes after waits of 0.1 (2^(k-1) - 1) s in all: within the run, at most
    # 1 + log2(elapsed / 0.1 + 1) respawns (without the back-off: hundreds)
    assert 3 <= Crasher.starts <= 2 + math.log2(elapsed / 0.1 + 1), (Crasher.starts, elapsed)
    assert "failed again" in caplog.text


def test_a_node_that_raises_without_respawn_stops_and_the_rest_goes_on(caplog):
    Crasher.starts = 0
    ex = ThreadedExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 30, "fps": 200.0, "realtime": True}))
    # it raises on the first frame it sees: a crasher starved by a busy machine (keep-last 1) may see only one
    ex.add_node(Crasher("crasher", params={"crash_at": 1}))
    res = []
    ex.add_node(Smoother("smoother"))
    ex.subscribe("/ground/residual", lambda m: res.append(m.seq))
    ex.run(until_sources_done=True, handle_signals=False)
    assert Crasher.starts == 1
    assert "stopped (respawn is false)" in caplog.text
    assert [n.name for n in ex.nodes] == ["camera", "smoother"]
    assert res and res[-1] == 29


def test_shutdown_is_prompt_and_stops_every_node():
    """An endless camera and a consumer mid-callback: shutdown() ends the run and every node thread. The
    join may wait long (a busy machine); the bound is for a shutdown that does not happen, not a speed."""
    ex = ThreadedExecutor(shutdown_timeout_s=10.0)
    cam = ex.add_node(FakeCamera("camera", params={"frames": 0, "fps": 30.0, "realtime": True}))
    ex.add_node(SlowConsumer("slow", params={"delay_s": 0.2}))
    asked = []
    threading.Timer(0.3, lambda: (asked.append(time.monotonic()), ex.shutdown())).start()
    ex.run(handle_signals=False)
    assert time.monotonic() - asked[0] < 5.0
    assert cam.stopped
    assert not any(t.name.startswith("node/") for t in threading.enumerate())


class _DeferThenRaise(Node):
    """Defers work, then raises, in its first frame's callback."""

    ran_on_stopped: list[bool] = []

    def on_start(self) -> None:
        self.stopped = False
        self.create_subscription("camera/image_raw", self.on_image)

    def on_stop(self) -> None:
        self.stopped = True

    def on_image(self, msg) -> None:
        self.defer(lambda: _DeferThenRaise.ran_on_stopped.append(self.stopped))
        raise RuntimeError("after a defer")


def test_the_deferred_work_of_a_callback_that_raised_is_dropped_with_its_node(caplog):
    """The failed instance is stopped: its deferred work ran on it all the same (and, raising, stopped it a
    second time); the deterministic executor always dropped it."""
    _DeferThenRaise.ran_on_stopped = []
    ex = ThreadedExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 20, "fps": 200.0, "realtime": True}))
    ex.add_node(_DeferThenRaise("deferrer"), respawn=True, respawn_delay=0.01)
    ex.run(until_sources_done=True, handle_signals=False)
    assert "exception in on_image" in caplog.text
    assert _DeferThenRaise.ran_on_stopped == []


class _SlowTick(Node):
    """A 0.1 s timer whose third call takes 0.35 s."""

    def on_start(self) -> None:
        self.calls: list[float] = []
        self.t0 = time.monotonic()
        self.create_timer(0.1, self.tick)

    def tick(self) -> None:
        self.calls.append(time.monotonic() - self.t0)
        if len(self.calls) == 3:
            time.sleep(0.35)


def test_a_timer_that_fell_behind_skips_the_missed_calls_and_keeps_its_phase():
    """As rcl's timers: after the slow call the next ones fall on t0 + n x period again (they were put one
    period after the late call, so a CAN cycle went without its call). Phases are measured against the
    calls before the slow one, on the live clock: a busy machine delays calls, it does not move them later
    by the same amount each time, so the median phase offset stays well under a third of the period."""
    ex = ThreadedExecutor()
    node = ex.add_node(_SlowTick("ticker"))
    ex.run(duration_s=1.3, handle_signals=False)
    before, after = node.calls[:3], node.calls[4:]
    assert len(after) >= 3, node.calls
    phase0 = float(np.median([c % 0.1 for c in before]))
    drift = [((c - phase0 + 0.05) % 0.1) - 0.05 for c in after]  # signed offset from the first calls' phase
    assert abs(float(np.median(drift))) < 0.033, (node.calls, drift)
