"""Threaded executor: keep-last dropping, a camera that never waits, respawn, prompt shutdown."""

from __future__ import annotations

import threading
import time

from graph_nodes import Crasher, FakeCamera, Reporter, SlowConsumer, Smoother

from vehicle_nlos.runtime import ThreadedExecutor


def test_slow_subscriber_drops_old_frames_and_never_blocks_the_camera():
    ex = ThreadedExecutor()
    cam = ex.add_node(FakeCamera("camera", params={"frames": 60, "fps": 100.0, "realtime": True}))
    slow = ex.add_node(SlowConsumer("slow", params={"delay_s": 0.05}))
    t0 = time.monotonic()
    ex.run(until_sources_done=True, handle_signals=False)
    camera_s = cam.finished_at - t0
    # blocked by the consumer it would need 60 x 50 ms = 3 s; paced at 100 Hz it needs 0.6 s
    assert camera_s < 1.5, camera_s
    assert sum(cam.publish_s) < 0.3  # 60 publishes; waiting for the consumer would take 60 x 50 ms
    assert len(slow.seqs) < 30  # it could not keep up ...
    assert slow.seqs == sorted(set(slow.seqs)) and slow.seqs[-1] == 59  # ... so it saw newer frames, last one too
    stats = ex.topic_stats("/camera/image_raw")
    assert stats.count == 60 and stats.dropped == 60 - len(slow.seqs)
    assert ex.monitor.node_stats("/slow").mean_s >= 0.045  # processing time is measured per node


def test_timers_run_on_the_live_clock_and_stats_are_printable():
    ex = ThreadedExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 0, "fps": 30.0, "realtime": True}))
    ex.add_node(Smoother("smoother"))
    ex.add_node(Reporter("reporter", params={"period_s": 0.05}))
    statuses = []
    ex.subscribe("/nlos/can_status", statuses.append)
    t0 = time.monotonic()
    ex.run(duration_s=0.6, handle_signals=False)
    elapsed = time.monotonic() - t0  # 0.6 s plus starting and stopping the threads (longer on a busy machine)
    # 20 Hz from the timer's creation: at most one call per period (a late timer skips, never bursts),
    # and at least half of them on a shared machine
    assert 5 <= len(statuses) <= elapsed / 0.05 + 1, (len(statuses), elapsed)
    assert abs(statuses[-1].stamp - time.monotonic()) < 1.0  # live: now() is the monotonic clock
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
    ex.run(until_sources_done=True, handle_signals=False)
    assert 3 <= Crasher.starts <= 7, Crasher.starts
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
    ex = ThreadedExecutor()
    cam = ex.add_node(FakeCamera("camera", params={"frames": 0, "fps": 30.0, "realtime": True}))
    ex.add_node(SlowConsumer("slow", params={"delay_s": 0.2}))
    asked = []
    threading.Timer(0.3, lambda: (asked.append(time.monotonic()), ex.shutdown())).start()
    ex.run(handle_signals=False)
    assert time.monotonic() - asked[0] < 1.0
    assert cam.stopped
    assert not any(t.name.startswith("node/") for t in threading.enumerate())
