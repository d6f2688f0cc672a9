"""Deterministic executor: source-driven drive clock, fixed delivery order, byte-identical runs."""

from __future__ import annotations

import hashlib
import pickle

import numpy as np
import pytest
from graph_nodes import Crasher, FakeCamera, Reporter, Smoother

from vehicle_nlos.errors import TopicError
from vehicle_nlos.msgs import CanStatus, Image, Residual
from vehicle_nlos.runtime import DeterministicExecutor, Node, ThreadedExecutor


def _graph(frames: int = 40, fps: float = 30.0) -> tuple[DeterministicExecutor, list]:
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": frames, "fps": fps}))
    ex.add_node(Smoother("smoother", params={"alpha": 0.3}))
    ex.add_node(Reporter("reporter", params={"period_s": 0.1}))
    log: list = []
    for topic in ("/camera/image_raw", "/ground/residual", "/nlos/can_status"):
        ex.subscribe(topic, lambda msg, topic=topic: log.append((topic, ex.now(), msg)))
    return ex, log


def _digest(log: list) -> str:
    h = hashlib.sha256()
    for topic, now, msg in log:
        h.update(topic.encode())
        h.update(np.float64(now).tobytes())
        h.update(pickle.dumps(msg, protocol=5))
    return h.hexdigest()


def test_two_runs_give_byte_identical_outputs():
    runs = []
    for _ in range(2):
        ex, log = _graph()
        assert ex.run() == 41  # 40 frames, then the poll that ends the stream
        runs.append(log)
    assert len(runs[0]) == len(runs[1]) > 80
    assert _digest(runs[0]) == _digest(runs[1])
    res = [m for t, _, m in runs[0] if t == "/ground/residual"]
    assert len(res) == 40 and not np.array_equal(res[5].values, res[6].values)  # real, changing data


def test_each_frame_is_delivered_through_the_graph_before_the_next_poll():
    ex, log = _graph(frames=5)
    ex.run()
    order = [(t, m.seq) for t, _, m in log if t != "/nlos/can_status"]
    assert order == [(t, s) for s in range(5) for t in ("/camera/image_raw", "/ground/residual")]


def test_timers_fire_on_drive_time_before_the_frame_that_passes_them():
    ex, log = _graph(frames=31, fps=30.0)  # stamps 0 .. 1.0 s
    ex.run()
    status = [(now, m) for t, now, m in log if t == "/nlos/can_status"]
    assert [round(now, 6) for now, _ in status] == [round(0.1 * k, 6) for k in range(1, 11)]
    assert all(m.stamp == now for now, m in status)
    # the 0.1 s status waits for frame 3 (stamp 0.1, which rounds alike) and fires before frame 4:
    # a tick at T has seen every frame up to T, whichever way 3 / 30 and 0.1 k round
    for k, (i, _) in enumerate(((i, e) for i, e in enumerate(log) if e[0] == "/nlos/can_status"), start=1):
        assert max(m.seq for t, _, m in log[:i] if t == "/ground/residual") == 3 * k
    assert status[-1][0] == pytest.approx(1.0)  # due at the last frame's stamp: fired once the stream ended


def test_clock_starts_at_the_first_stamp_not_at_zero():
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 4, "stamp_offset": 1000.0}))
    ex.add_node(Reporter("reporter", params={"period_s": 0.045}))
    seen = []
    ex.subscribe("/nlos/can_status", seen.append)
    ex.run()
    assert [round(m.stamp, 6) for m in seen] == [1000.045, 1000.09]  # no catch-up burst from t=0
    assert ex.now() == pytest.approx(1000.1)


def test_rate_monitor_follows_drive_time():
    ex, log = _graph(frames=60, fps=30.0)
    ex.run()
    s = ex.topic_stats("/camera/image_raw")
    assert s.count == 60 and s.alive and s.rate_ok and s.rate_hz == pytest.approx(30.0)
    statuses = [m for t, _, m in log if t == "/nlos/can_status"]
    assert statuses[-1].valid  # the Reporter asked the monitor: residual rate ok

    slow, log = _graph(frames=30, fps=10.0)  # a third of the table's nominal 30 Hz
    slow.run()
    s = slow.topic_stats("/camera/image_raw")
    assert s.alive and not s.rate_ok and s.rate_hz == pytest.approx(10.0)
    assert not [m for t, _, m in log if t == "/nlos/can_status"][-1].valid


def test_processing_time_counts_every_callback_and_the_sources_polls():
    ex, _ = _graph(frames=12, fps=30.0)
    ex.run()
    cam = ex.monitor.node_stats("/camera")
    assert cam.calls == 13  # 12 frames and the poll that found the end: in replay, the decode
    assert ex.monitor.node_stats("/smoother").calls == 12
    assert "/camera" in ex.report() and "_observer" not in ex.report()


def test_topic_goes_dead_when_the_stream_stops():
    ex = DeterministicExecutor()
    ex.add_node(Reporter("reporter", params={"period_s": 0.1}))
    seen = []
    ex.subscribe("/nlos/can_status", seen.append)
    for seq in range(30):
        ex.publish("ground/residual", Residual(stamp=seq / 30, seq=seq, values=np.zeros(3, np.float32),
                                               mask=np.ones(3, bool)))
    assert ex.topic_stats("/ground/residual").rate_ok
    ex.publish("camera/image_raw", Image(stamp=2.0, seq=0, image=np.zeros((2, 2), np.uint8)))  # 1 s gap
    assert not ex.topic_stats("/ground/residual").alive
    assert seen[8].valid and not seen[-1].valid  # statuses during the gap say the input is gone



class LookingAhead(Node):
    """Subscribes camera frames with a lookahead; records what it was shown and when."""

    def on_start(self) -> None:
        self.events: list[tuple[str, int]] = []
        self.create_subscription("camera/image_raw", lambda m: self.events.append(("got", m.seq)),
                                 lookahead=lambda m: self.events.append(("ahead", m.seq)))


def test_lookahead_sees_each_frame_before_the_previous_one_is_delivered():
    ex, log = _graph(frames=6)
    node = ex.add_node(LookingAhead("ahead"))
    ex.run()
    assert node.events == [("ahead", 0), ("ahead", 1), ("got", 0), ("ahead", 2), ("got", 1), ("ahead", 3),
                           ("got", 2), ("ahead", 4), ("got", 3), ("ahead", 5), ("got", 4), ("got", 5)]


def test_lookahead_changes_no_delivery_order_clock_or_timer():
    plain, plain_log = _graph(frames=31)
    plain.run()
    ex, log = _graph(frames=31)
    ex.add_node(LookingAhead("ahead"))
    ex.run()
    assert [(t, now, m.seq) for t, now, m in log] == [(t, now, m.seq) for t, now, m in plain_log]
    assert _digest(log) == _digest(plain_log)


def test_run_with_max_polls_delivers_the_frame_held_for_the_lookahead():
    ex, log = _graph(frames=20)
    node = ex.add_node(LookingAhead("ahead"))
    assert ex.run(max_polls=5) == 5
    assert [s for kind, s in node.events if kind == "got"] == [0, 1, 2, 3, 4]
    assert [m.seq for t, _, m in log if t == "/ground/residual"] == [0, 1, 2, 3, 4]


class Deferring(Smoother):
    """The Smoother, deferring a step after each publish; also one outside any callback, in on_start."""

    def on_start(self) -> None:
        super().on_start()
        self.events: list[tuple[str, int]] = []
        self.defer(lambda: self.events.append(("at start", -1)))

    def on_image(self, msg: Image) -> None:
        super().on_image(msg)
        self.defer(lambda: self.events.append(("deferred", msg.seq)))


def test_deferred_work_runs_once_the_graph_is_quiescent():
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 4}))
    node = ex.add_node(Deferring("smoother"))
    ex.add_node(Reporter("reporter", params={"period_s": 10.0}))
    ex.subscribe("/ground/residual", lambda m: node.events.append(("residual", m.seq)))
    ex.run()
    assert node.events == [("at start", -1)] + [(k, s) for s in range(4) for k in ("residual", "deferred")]

class WrongType(Node):
    def on_start(self) -> None:
        self.pub = self.create_publisher("ground/residual")
        self.create_subscription("camera/image_raw", lambda m: self.pub.publish(m))


def test_publishing_the_wrong_type_is_an_error_at_once():
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 2}))
    ex.add_node(WrongType("wrong"))
    with pytest.raises(TopicError, match="published Image on '/ground/residual', which carries Residual"):
        ex.run()
    with pytest.raises(TopicError, match="carries Image"):
        ex.publish("camera/image_raw", CanStatus(stamp=0.0, seq=0))


class Unknown(Node):
    def on_start(self) -> None:
        self.create_publisher("camera/imgae_raw")


def test_unknown_topic_is_an_error():
    ex = DeterministicExecutor()
    ex.add_node(Unknown("u"))
    with pytest.raises(TopicError, match="unknown topic 'camera/imgae_raw'"):
        ex.start()


def test_remapping_to_a_topic_of_another_type_is_an_error():
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", remaps={"camera/image_raw": "/shared"}))
    ex.add_node(Reporter("reporter", remaps={"ground/residual": "/shared"}))
    with pytest.raises(TopicError, match="'/shared' carries Image .* uses it for Residual"):
        ex.start()


def test_namespaces_and_remaps_connect_the_right_nodes():
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", namespace="front", params={"frames": 3}))
    ex.add_node(FakeCamera("camera", namespace="rear", params={"frames": 3, "seed": 99}))
    ex.add_node(Smoother("smoother", namespace="front"))
    ex.add_node(Smoother("smoother", namespace="rear", remaps=[("ground/residual", "/rear_out")]))
    got: dict[str, list[int]] = {"/front/ground/residual": [], "/rear_out": [], "/rear/ground/residual": []}
    for topic, seqs in got.items():
        ex.subscribe(topic, lambda m, seqs=seqs: seqs.append(m.seq))
    ex.run()
    assert got == {"/front/ground/residual": [0, 1, 2], "/rear_out": [0, 1, 2], "/rear/ground/residual": []}
    assert ex.node("/front/smoother").resolve_topic("~/debug") == "/front/smoother/debug"


def test_exception_without_respawn_propagates_naming_the_node():
    Crasher.starts = 0
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 10}))
    ex.add_node(Crasher("crasher", params={"crash_at": 3}))
    with pytest.raises(RuntimeError, match="test crash at frame 2") as err:
        ex.run()
    assert any("/crasher" in note for note in err.value.__notes__)


def test_respawn_recreates_the_node_and_the_run_goes_on(caplog):
    Crasher.starts = 0
    ex = DeterministicExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 10}))
    ex.add_node(Crasher("crasher", params={"crash_at": 3}), respawn=True)
    out = []
    ex.subscribe("/nlos/can_status", lambda m: out.append(m.seq))
    ex.run()
    # incarnation 1 sees 0,1 and crashes on 2; #2 sees 3,4, crashes on 5; #3: 6,7 / 8; #4: 9
    assert out == [0, 1, 3, 4, 6, 7, 9]
    assert Crasher.starts == 4
    assert ex.monitor.node_stats("/crasher").respawns == 3
    assert "node '/crasher': exception in on_image" in caplog.text


def test_node_api_outside_an_executor_is_a_clear_error():
    with pytest.raises(RuntimeError, match="not in an executor"):
        Smoother("s").create_publisher("ground/residual")


class BrokenStart(Node):
    def on_start(self) -> None:
        raise OSError("device busy")


@pytest.mark.parametrize("executor", [DeterministicExecutor, ThreadedExecutor])
def test_a_failing_on_start_stops_the_nodes_already_started(executor):
    ex = executor()
    cam = ex.add_node(FakeCamera("camera"))
    ex.add_node(BrokenStart("broken"))
    late = ex.add_node(FakeCamera("late"))
    with pytest.raises(OSError, match="device busy"):
        ex.start()
    assert cam.stopped and not hasattr(late, "stopped")


def test_the_report_says_whether_a_rate_is_low_or_high():
    from vehicle_nlos.runtime.monitor import RateMonitor

    now = [0.0]
    mon = RateMonitor(lambda: now[0])
    for k in range(40):  # 40 Hz against 10 Hz nominal; 20 Hz against 30 Hz
        now[0] = k / 40
        mon.record("/fast", 10.0)
        if k % 2 == 0:
            mon.record("/slow", 30.0)
    rows = {line.split()[0]: line for line in mon.report().splitlines()}
    assert rows["/fast"].endswith("alive, rate HIGH") and rows["/slow"].endswith("alive, rate LOW")


class _Quitter(Node):
    """Cancels its timer after two calls and its subscription after three frames."""

    def on_start(self) -> None:
        self.ticks = self.images = 0
        self.timer = self.create_timer(0.05, self.on_tick)
        self.sub = self.create_subscription("camera/image_raw", self.on_image)

    def on_tick(self) -> None:
        self.ticks += 1
        if self.ticks == 2:
            self.timer.cancel()

    def on_image(self, msg: Image) -> None:
        self.images += 1
        if self.images == 3:
            self.sub.cancel()


@pytest.mark.parametrize("executor", [DeterministicExecutor, ThreadedExecutor])
def test_a_cancelled_timer_or_subscription_calls_back_no_more(executor):
    """Timer.cancel and Subscription.cancel (rclpy's timer.cancel / destroy_subscription) on both executors:
    0.5 s of 200 fps frames would give ten timer calls and a hundred frames (even a starved keep-last
    subscriber sees three)."""
    ex = executor()
    ex.add_node(FakeCamera("camera", params={"frames": 100, "fps": 200.0, "realtime": executor is ThreadedExecutor}))
    node = ex.add_node(_Quitter("quitter"))
    if executor is ThreadedExecutor:
        ex.run(until_sources_done=True, handle_signals=False)
    else:
        ex.run()
    assert (node.ticks, node.images) == (2, 3)
    assert node.sub not in node._subscriptions


class _Acquirer(Node):
    """Acquires a resource in on_start, then raises if told to; records what it released (class-wide)."""

    PARAMS = {}
    fail: set[str] = set()
    log_: list[str] = []

    def on_start(self) -> None:
        _Acquirer.log_.append(f"{self.name} acquired")
        if self.name in _Acquirer.fail:
            raise RuntimeError("on_start failed after acquiring")

    def on_stop(self) -> None:
        _Acquirer.log_.append(f"{self.name} released")


@pytest.mark.parametrize("executor", [DeterministicExecutor, ThreadedExecutor])
def test_a_node_whose_on_start_raises_is_stopped_with_those_started_before_it(executor):
    """`Node.on_stop` is "called once, also after a failure": the node that raised in on_start was left
    holding what it had acquired (a camera left open makes every later start find it busy)."""
    _Acquirer.fail, _Acquirer.log_ = {"second"}, []
    ex = executor()
    for name in ("first", "second", "third"):
        ex.add_node(_Acquirer(name))
    with pytest.raises(RuntimeError, match="after acquiring"):
        ex.start()
    assert _Acquirer.log_ == ["first acquired", "second acquired", "second released", "first released"]


class _FlakyRespawn(Node):
    """Raises in its first frame; its second incarnation fails in on_start, its third starts."""

    incarnations: list[str] = []
    starts = 0

    def on_start(self) -> None:
        k = _FlakyRespawn.starts
        _FlakyRespawn.starts += 1
        _FlakyRespawn.incarnations.append(f"{k} acquired")
        if k == 1:
            raise RuntimeError("respawn failed in on_start")
        self.k = k
        self.create_subscription("camera/image_raw", self.on_image)

    def on_image(self, msg) -> None:
        if self.k == 0:
            raise RuntimeError("crash")

    def on_stop(self) -> None:
        _FlakyRespawn.incarnations.append("released")


def test_a_respawn_that_fails_in_on_start_is_stopped_before_the_next_try():
    _FlakyRespawn.incarnations, _FlakyRespawn.starts = [], 0
    ex = ThreadedExecutor()
    ex.add_node(FakeCamera("camera", params={"frames": 200, "fps": 100.0, "realtime": True}))
    ex.add_node(_FlakyRespawn("flaky"), respawn=True, respawn_delay=0.01)
    ex.run(until_sources_done=True, handle_signals=False, duration_s=30)
    assert _FlakyRespawn.incarnations[:5] == ["0 acquired", "released", "1 acquired", "released", "2 acquired"]
