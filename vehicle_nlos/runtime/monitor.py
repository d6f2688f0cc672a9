"""Rate monitor and processing-time statistics.

Every publication is recorded per resolved topic at the executor clock (drive
time in the deterministic executor, so the figures are themselves
deterministic; the monotonic clock live). A topic with a nominal rate in the topic table
is *alive* when its last message is at most ``alive_periods`` nominal periods
old, and its *rate is ok* when it is alive and the rate measured over the last
``window_s`` lies within ``[low, high]`` times nominal (like openpilot's
SubMaster ``alive`` / ``freq_ok``). Event-driven topics (rate 0) are alive
once anything was published and are never "rate low".

A *placeholder* (`is_placeholder`: a per-frame message that is invalid with
NO_FRAMES, which a source publishes for a camera that is silent or gone and
the nodes after it pass on) stands for a frame that never came: it is counted
apart (``placeholders``, ``placeholder_hz``) and does not make a topic alive,
so the table says "NOT ALIVE, placeholders 5.0 Hz" for a silent camera rather
than a live one. The last ``CanStatus`` seen is kept for the table's CAN line
(frames sent, send failures).

Nodes query this through ``Node.topic_stats(topic)``; the executors expose the
monitor as ``executor.monitor`` and print ``executor.report()``.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from vehicle_nlos.msgs import BearingProfile, CanStatus, Detection, Fault, GroundPatch, Image, Message, Residual

# messages that each stand for one camera frame (can_status is the CAN node's own, on its timer)
_PER_FRAME = (Image, GroundPatch, Residual, BearingProfile, Detection)


def is_placeholder(msg: Message | None) -> bool:
    """``msg`` stands for a camera frame that never came: a per-frame message, invalid with NO_FRAMES."""
    return isinstance(msg, _PER_FRAME) and not msg.valid and Fault.NO_FRAMES in msg.faults


@dataclass(frozen=True, slots=True)
class TopicStats:
    """A snapshot of one topic's traffic at time ``now``."""

    topic: str
    nominal_hz: float  # 0 = event-driven
    count: int  # messages published so far (placeholders apart)
    rate_hz: float  # measured over the monitor window (placeholders apart)
    age_s: float  # since the last message that was not a placeholder (inf if none)
    alive: bool
    rate_ok: bool
    dropped: int  # messages dropped by keep-last queues of subscribers (threaded executor)
    placeholders: int = 0  # placeholders published so far (`is_placeholder`: frames that never came)
    placeholder_hz: float = 0.0  # their rate over the monitor window


@dataclass(frozen=True, slots=True)
class NodeStats:
    """Callback processing time of one node (wall time, seconds)."""

    node: str
    calls: int
    total_s: float
    max_s: float
    errors: int
    respawns: int

    @property
    def mean_s(self) -> float:
        return self.total_s / self.calls if self.calls else 0.0


class _Topic:
    __slots__ = ("nominal", "times", "count", "last", "dropped", "placeholder_times", "placeholders", "can")

    def __init__(self, nominal: float) -> None:
        self.nominal = nominal
        self.times: deque[float] = deque()
        self.count = 0
        self.last = float("-inf")
        self.dropped = 0
        self.placeholder_times: deque[float] = deque()
        self.placeholders = 0
        self.can: tuple[int, int] | None = None  # the last CanStatus's (frames_sent, send_errors)


class RateMonitor:
    """Per-topic rates against nominal, and per-node processing time."""

    def __init__(self, clock: Callable[[], float], *, window_s: float = 1.0, alive_periods: float = 5.0,
                 low: float = 0.8, high: float = 1.25) -> None:
        self._clock = clock
        self.window_s = window_s
        self.alive_periods = alive_periods
        self.low = low
        self.high = high
        self._topics: dict[str, _Topic] = {}
        self._nodes: dict[str, list[float]] = {}  # calls, total, max, errors, respawns
        self._lock = threading.Lock()

    def declare(self, topic: str, nominal_hz: float) -> None:
        """Make a topic known (so it is reported, and not alive, before its first message)."""
        with self._lock:
            self._topics.setdefault(topic, _Topic(nominal_hz))

    def record(self, topic: str, nominal_hz: float = 0.0, msg: Message | None = None) -> None:
        """One message (``msg``, if given: a placeholder is counted apart) published on ``topic`` now."""
        now = self._clock()
        placeholder = is_placeholder(msg)
        with self._lock:
            t = self._topics.get(topic)
            if t is None:
                t = self._topics[topic] = _Topic(nominal_hz)
            if placeholder:
                t.placeholders += 1
                t.placeholder_times.append(now)
            else:
                t.count += 1
                t.last = now
                t.times.append(now)
            if isinstance(msg, CanStatus):
                t.can = (msg.frames_sent, msg.send_errors)
            self._trim(t, now)

    def record_drop(self, topic: str, n: int = 1) -> None:
        with self._lock:
            if topic in self._topics:
                self._topics[topic].dropped += n

    def _trim(self, t: _Topic, now: float) -> None:
        horizon = now - self._window(t)
        for times in (t.times, t.placeholder_times):
            while times and times[0] <= horizon:
                times.popleft()

    def _window(self, t: _Topic) -> float:
        return max(self.window_s, 10.0 / t.nominal) if t.nominal > 0 else self.window_s

    def stats(self, topic: str) -> TopicStats:
        """Snapshot of ``topic`` (a resolved name); unknown topics report zero traffic."""
        now = self._clock()
        with self._lock:
            t = self._topics.get(topic) or _Topic(0.0)
            self._trim(t, now)
            rate, placeholder_rate = _rate(t.times), _rate(t.placeholder_times)
            age = now - t.last if t.count else float("inf")
            if t.nominal > 0:
                alive = age <= self.alive_periods / t.nominal
                rate_ok = alive and self.low * t.nominal <= rate <= self.high * t.nominal
            else:
                alive = rate_ok = t.count > 0
            return TopicStats(topic, t.nominal, t.count, rate, age, alive, rate_ok, t.dropped, t.placeholders,
                              placeholder_rate)

    def topics(self) -> list[str]:
        with self._lock:
            return sorted(self._topics)

    def can_counts(self) -> dict[str, tuple[int, int]]:
        """Per topic that carried a ``CanStatus``: the last one's (frames sent, send failures)."""
        with self._lock:
            return {name: t.can for name, t in sorted(self._topics.items()) if t.can is not None}

    # -------------------------------------------------------------- nodes

    def record_call(self, node: str, seconds: float) -> None:
        with self._lock:
            s = self._nodes.setdefault(node, [0, 0.0, 0.0, 0, 0])
            s[0] += 1
            s[1] += seconds
            s[2] = max(s[2], seconds)

    def record_error(self, node: str, respawned: bool) -> None:
        with self._lock:
            s = self._nodes.setdefault(node, [0, 0.0, 0.0, 0, 0])
            s[3] += 1
            s[4] += int(respawned)

    def node_stats(self, node: str) -> NodeStats:
        with self._lock:
            calls, total, peak, errors, respawns = self._nodes.get(node, [0, 0.0, 0.0, 0, 0])
            return NodeStats(node, int(calls), total, peak, int(errors), int(respawns))

    def nodes(self) -> list[str]:
        with self._lock:
            return sorted(self._nodes)

    def report(self) -> str:
        """A printable table of every topic (placeholders apart), the CAN node's counts and every node."""
        lines = [f"{'topic':<32} {'count':>7} {'rate':>7} {'nominal':>7} {'dropped':>7}  state"]
        for name in self.topics():
            s = self.stats(name)
            high = s.rate_hz > s.nominal_hz
            state = "ok" if s.rate_ok else (f"alive, rate {'HIGH' if high else 'LOW'}" if s.alive else "NOT ALIVE")
            if s.nominal_hz == 0:
                state = "event" if s.alive else "silent"
            if s.placeholders:  # a silent camera's stand-ins: not counted above, said here
                state += f", placeholders {s.placeholder_hz:.1f} Hz ({s.placeholders})"
            lines.append(f"{name:<32} {s.count:>7} {s.rate_hz:>7.1f} {s.nominal_hz:>7.1f} {s.dropped:>7}  {state}")
        for name, (sent, failed) in self.can_counts().items():
            lines.append(f"CAN ({name}): {sent} frames sent, {failed} send failures")
        lines.append(f"{'node':<32} {'calls':>7} {'mean ms':>8} {'max ms':>8} {'errors':>6} {'respawns':>8}")
        for name in self.nodes():
            n = self.node_stats(name)
            lines.append(f"{name:<32} {n.calls:>7} {n.mean_s * 1e3:>8.2f} {n.max_s * 1e3:>8.2f} "
                         f"{n.errors:>6} {n.respawns:>8}")
        return "\n".join(lines)


def _rate(times: deque[float]) -> float:
    """Messages per second over the span of ``times`` (0 with fewer than two)."""
    span = times[-1] - times[0] if len(times) >= 2 else 0.0
    return (len(times) - 1) / span if span > 0 else 0.0
