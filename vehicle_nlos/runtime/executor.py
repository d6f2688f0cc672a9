"""Executors: run a graph of nodes deterministically (replay, tests) or live (threads).

Both keep the same graph: resolved topic -> subscriptions in creation order,
with the message type of every endpoint checked against the topic table, and
both record every publication in a `RateMonitor` (``executor.monitor``).

`DeterministicExecutor`: one thread. Each ``poll()`` of a source publishes at
most one frame; its stamp advances the clock (drive time), timers due before
that stamp fire first (each at its own due time; a timer due at the stamp
itself fires after the frame, so a tick at T has seen every frame up to T),
then every message is delivered to every subscriber, breadth-first in a fixed
order, until the graph is quiescent, before the next poll. Same input, same
outputs, byte for byte.
A subscription with a ``lookahead`` sees a source's frame as soon as it is
polled; that frame is then delivered at the source's next poll, after the
lookahead has seen the following one (the deliveries and their order do not
change: the stabiliser tracks frame k+1 in a child process meanwhile).
What a callback hands to ``Node.defer`` runs once the graph is quiescent.
An exception in a callback propagates (with a note naming the node) unless the
node has ``respawn=True``: then it is logged, the node is re-created and
started at once (``respawn_delay`` is a live setting), and the run goes on.

`ThreadedExecutor`: live. Each node has its own thread (a source polls in
its thread), and the callbacks of one node never run concurrently. A
source's frame goes into every subscriber's keep-last queue (the topic's QoS
depth), so the camera never waits and a slow node drops old frames. What a
processing node publishes is delivered when its callback has returned, in
the same thread, to every subscriber that is idle with nothing queued (its
publications follow, breadth-first): a chain of nodes thus runs back to
back in one thread, with no thread hand-over, GIL hand-over or queueing per
stage (bench/throughput.py splits the frame-to-CAN latency into the nodes'
own time and this waiting). A subscriber that is busy gets the message in its
keep-last queue instead, for its own thread (``inline=False``: always so).
What a callback hands to ``Node.defer`` runs after the chain it started in
its thread (right after the callback when the node itself ran inline).
``start()`` also takes the started graph out of the garbage collector's full
scans (``freeze_gc``), which would stop every thread for tens of ms. Timers
and ``now()`` run on CLOCK_MONOTONIC, the live cameras' clock; a timer fires
in its node's thread when the node is free. An exception in a callback is
logged with the node's name; a node with ``respawn=True`` is re-created by
its own thread after ``respawn_delay`` s, any other node is stopped.
``run()`` returns on SIGINT or SIGTERM and shuts everything down within
``shutdown_timeout_s``.
"""

from __future__ import annotations

import gc
import heapq
import itertools
import logging
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from vehicle_nlos import topics as topic_table
from vehicle_nlos.errors import LaunchError, TopicError
from vehicle_nlos.heap import keep_freed_memory
from vehicle_nlos.runtime import registry
from vehicle_nlos.runtime.monitor import RateMonitor, TopicStats
from vehicle_nlos.runtime.names import expand
from vehicle_nlos.runtime.node import Node, Publisher, SourceNode, Subscription, Timer

if TYPE_CHECKING:
    from vehicle_nlos.msgs import Message
    from vehicle_nlos.runtime.launch import NodeSpec

log = logging.getLogger("vehicle_nlos.runtime")
_IDLE_CHECK_S = 0.02  # threaded run(until_sources_done=True): how often the graph is checked for idleness
_WAKE_MAX_S = 1.0  # threaded run(): longest sleep of the calling thread between its checks
_CRASH_LOOP_S = 5.0  # threaded: a node failing again this soon after its respawn is crash-looping
_MAX_RESPAWN_DELAY_S = 5.0  # ... and waits at most this long before the next respawn
_TIE_S = 1e-9  # deterministic clock: a timer due this close to a frame's stamp is due at it


class _Entry:
    """One resolved topic of the graph."""

    __slots__ = ("name", "topic", "owner", "subs")

    def __init__(self, name: str) -> None:
        self.name = name
        self.topic: topic_table.Topic | None = None  # table entry fixing the type
        self.owner = ""  # who fixed it, for error messages
        self.subs: tuple[Subscription, ...] = ()  # replaced, never mutated: publishers read it lock-free


@dataclass(eq=False)
class _Slot:
    """A place in the graph for one node; survives respawns (``node`` is replaced)."""

    node: Node
    respawn: bool
    respawn_delay: float
    internal: bool = False  # the executor's own observer node, not reported
    started: bool = False
    source_active: bool = False
    dead: bool = False
    busy: bool = False  # threaded: one of its callbacks runs (in its own thread or inline in another)
    respawning: bool = False  # threaded: it raised; its own thread re-creates it after respawn_delay
    respawned_at: float = -math.inf  # threaded: monotonic time of the last respawn
    crash_delay: float = 0.0  # threaded: the wait before the next respawn of a node that keeps failing
    rr: int = 0  # round-robin position over subscriptions
    deferred: list[Callable[[], None]] = field(default_factory=list)  # threaded: Node.defer of the running callback
    cond: threading.Condition = field(default_factory=threading.Condition)
    thread: threading.Thread | None = None


class _Observer(Node):
    """The executor's own node behind `Executor.subscribe` (tests, recorders)."""


class Executor:
    """What both executors share: the graph, the registry of nodes, the rate monitor."""

    live: ClassVar[bool] = False  # wall-clock time (threads), not a clock the sources' stamps drive

    def __init__(self, monitor_clock: Callable[[], float]) -> None:
        keep_freed_memory()  # the per-frame arrays' pages are reused, not faulted in again (vehicle_nlos/heap.py)
        self._entries: dict[str, _Entry] = {}
        self._slots: dict[str, _Slot] = {}
        self._slot_of: dict[Node, _Slot] = {}
        self._lock = threading.RLock()
        self._timer_seq = itertools.count()
        self._observer: _Observer | None = None
        self._started = False
        self.monitor = RateMonitor(monitor_clock)

    # ------------------------------------------------------------ building the graph

    def now(self) -> float:
        raise NotImplementedError

    def add_node(self, node: Node, *, respawn: bool = False, respawn_delay: float = 0.0) -> Node:
        """Add a node (started now if the executor already runs). Returns it."""
        return self._add(node, respawn, respawn_delay, internal=False)

    def add_spec(self, spec: NodeSpec) -> Node:
        """Build the node a launch `NodeSpec` describes and add it."""
        try:
            cls = registry.resolve(spec.pkg, spec.exec)
        except LookupError as exc:
            raise LaunchError(str(exc), file=spec.source, key="exec") from None
        node = cls(spec.name, namespace=spec.namespace, params=spec.params, remaps=spec.remaps,
                   param_sources=spec.param_sources)
        return self.add_node(node, respawn=spec.respawn, respawn_delay=spec.respawn_delay)

    def _add(self, node: Node, respawn: bool, respawn_delay: float, internal: bool) -> Node:
        with self._lock:
            if node.fqn in self._slots:
                raise LaunchError(f"two nodes are named '{node.fqn}'", key="name",
                                  expected="unique node names (use name: or namespace:)")
            slot = _Slot(node, respawn, respawn_delay, internal=internal)
            self._slots[node.fqn] = slot
            self._slot_of[node] = slot
            node._host = self
        if self._started:
            self._start_slot(slot)
        return node

    @property
    def nodes(self) -> list[Node]:
        """The current node instances, in the order they were added."""
        return [s.node for s in self._slots.values() if not s.internal and not s.dead]

    def node(self, fqn: str) -> Node:
        """The current instance of node ``fqn`` (e.g. after a respawn)."""
        return self._slots[fqn].node

    def subscribe(self, topic: str, callback: Callable[[Any], None], *, depth: int | None = None
                  ) -> Subscription:
        """Observe a resolved topic from outside the graph (``topic`` absolute, or relative to ``/``).

        Deterministic: called in line like any subscriber. Threaded: called
        from the executor's observer thread, keep-last ``depth`` (None = keep all).
        """
        obs = self._get_observer()
        resolved = self._resolve_outside(topic)
        sub = Subscription(obs, self._table_topic(topic, resolved), resolved, callback, depth)
        self._add_subscription(sub)
        obs._subscriptions.append(sub)
        return sub

    def publish(self, topic: str, msg: Message) -> None:
        """Inject ``msg`` on a resolved topic from outside the graph (as a source would)."""
        resolved = self._resolve_outside(topic)
        entry = self._entry(resolved, self._table_topic(topic, resolved), "an injected message")
        if entry.topic is not None and not isinstance(msg, entry.topic.type):
            raise TopicError(f"injected {type(msg).__name__} on '{resolved}', which carries "
                             f"{entry.topic.type.__name__}")
        self._inject(entry, msg)

    def topic_stats(self, topic: str) -> TopicStats:
        """Rate-monitor snapshot of a resolved topic."""
        return self.monitor.stats(self._resolve_outside(topic))

    def report(self) -> str:
        """Printable per-topic rates and per-node processing times."""
        return self.monitor.report()

    # ------------------------------------------------------------ host interface used by Node

    def _add_publisher(self, pub: Publisher) -> None:
        entry = self._entry(pub.resolved, pub.topic, f"node '{pub.node.fqn}'")
        self.monitor.declare(pub.resolved, entry.topic.rate_hz if entry.topic else 0.0)

    def _add_subscription(self, sub: Subscription) -> None:
        with self._lock:
            entry = self._entry(sub.resolved, sub.topic, f"node '{sub.node.fqn}'")
            sub.queue = deque(maxlen=sub.depth)
            entry.subs = (*entry.subs, sub)

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            sub.active = False
            if sub.queue is not None:
                sub.queue.clear()
            entry = self._entries.get(sub.resolved)
            if entry is not None:
                entry.subs = tuple(s for s in entry.subs if s is not sub)

    def _add_timer(self, node: Node, period_s: float, callback: Callable[[], None]) -> Timer:
        return Timer(node, period_s, callback, next(self._timer_seq))

    def _deliver(self, pub: Publisher, msg: Message) -> None:
        raise NotImplementedError

    def _inject(self, entry: _Entry, msg: Message) -> None:
        raise NotImplementedError

    def _defer(self, node: Node, fn: Callable[[], None]) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------ internals

    def _entry(self, resolved: str, topic: topic_table.Topic | None, who: str) -> _Entry:
        with self._lock:
            entry = self._entries.get(resolved)
            if entry is None:
                entry = self._entries[resolved] = _Entry(resolved)
            if topic is not None:
                if entry.topic is None:
                    entry.topic, entry.owner = topic, who
                elif entry.topic.type is not topic.type:
                    raise TopicError(f"topic '{resolved}' carries {entry.topic.type.__name__} ({entry.owner}) "
                                     f"but {who} uses it for {topic.type.__name__}")
            return entry

    def _nominal(self, entry: _Entry) -> float:
        return entry.topic.rate_hz if entry.topic else 0.0

    def _resolve_outside(self, topic: str) -> str:
        try:
            return expand(topic, "/", "_observer")
        except ValueError as exc:
            raise TopicError(str(exc)) from None

    def _table_topic(self, topic: str, resolved: str) -> topic_table.Topic | None:
        entry = self._entries.get(resolved)
        if entry is not None and entry.topic is not None:
            return entry.topic
        return topic_table.TOPICS.get(topic) if not topic.startswith("/") else None

    def _get_observer(self) -> _Observer:
        with self._lock:
            if self._observer is None:
                self._observer = _Observer("_observer")
                self._add(self._observer, False, 0.0, internal=True)
            return self._observer

    def _detach(self, node: Node) -> None:
        """Disconnect every handle of ``node`` from the graph."""
        for sub in node._subscriptions:
            self._unsubscribe(sub)
        for timer in node._timers:
            timer.active = False
        for pub in node._publishers:
            pub.active = False

    def _rebuild(self, slot: _Slot) -> Node:
        """Replace the slot's node with a fresh instance built with the same arguments."""
        old = slot.node
        new = type(old)(**old._init_kwargs)
        with self._lock:
            del self._slot_of[old]
            self._slot_of[new] = slot
            slot.node = new
            new._host = self
        return new

    def _start_all(self) -> list[_Slot]:
        """``on_start`` every node in order; if one raises, stop it (what it acquired before raising is
        released: `Node.on_stop`'s "also after a failure") and those already started, and re-raise."""
        started: list[_Slot] = []
        for slot in list(self._slots.values()):
            try:
                self._begin(slot)
            except BaseException:
                for done in [slot, *reversed(started)]:
                    self._detach(done.node)
                    _safe_stop(done.node)
                raise
            started.append(slot)
        self._started = True
        return started

    def _begin(self, slot: _Slot) -> None:
        slot.node.on_start()
        slot.source_active = isinstance(slot.node, SourceNode)
        slot.started = True

    def _start_slot(self, slot: _Slot) -> None:
        """Start a node added while the executor runs."""
        raise NotImplementedError


# ====================================================================== deterministic


class DeterministicExecutor(Executor):
    """Single-threaded, source-driven, reproducible. See the module docstring."""

    def __init__(self) -> None:
        super().__init__(monitor_clock=self.now)
        self._clock: float | None = None
        self._queue: deque[tuple[_Entry, Message]] = deque()
        self._timers: list[tuple[float, int, Timer]] = []
        self._unanchored: list[Timer] = []
        self._polling: Node | None = None
        self._polled: list[tuple[_Entry, Message]] = []
        self._held: dict[_Slot, list[tuple[_Entry, Message]]] = {}  # a source's frame shown to lookaheads, undelivered
        self._deferred: deque[tuple[Node, Callable[[], None]]] = deque()  # Node.defer, run once quiescent
        self._draining = False
        self._next_source = 0
        self._stopped = False

    def now(self) -> float:
        """Drive time: the stamp of the latest source frame (or timer due time); 0.0 before any."""
        return 0.0 if self._clock is None else self._clock

    # ------------------------------------------------------------ running

    def start(self) -> None:
        """Start every node (``on_start`` in the order they were added). Idempotent."""
        if not self._started:
            self._start_all()

    def step(self) -> bool:
        """Poll the next source once and deliver everything that follows. False when all ended."""
        self.start()
        sources = [s for s in self._slots.values() if s.source_active]
        if not sources:
            if self._clock is not None:
                self._fire_timers(self._clock + _TIE_S)  # those due at the last frame's stamp: it has been seen
            return False
        slot = sources[self._next_source % len(sources)]
        self._next_source += 1
        node = slot.node
        self._polling, self._polled = node, []
        try:
            more = self._invoke(slot, node.poll)  # timed: in replay, the decode not hidden by read-ahead
        finally:
            self._polling = None
        if more is False and slot.node is node:
            slot.source_active = False
        batch = self._polled
        held = self._held.pop(slot, [])
        if more is not False and self._look_ahead(batch):
            self._held[slot], batch = batch, []
        for entry, msg in held + batch:
            self._inject(entry, msg)
        return True

    def run(self, max_polls: int | None = None) -> int:
        """Start, poll the sources until they end (or ``max_polls``), stop. Returns the polls made.

        Every frame polled is delivered, also one held back for a lookahead when ``max_polls`` ends the run.
        """
        polls = 0
        try:
            while (max_polls is None or polls < max_polls) and self.step():
                polls += 1
            while self._held:
                for entry, msg in self._held.pop(next(iter(self._held))):
                    self._inject(entry, msg)
        finally:
            self.stop()
        return polls

    def stop(self) -> None:
        """Call every node's ``on_stop`` (once; errors are logged, not raised)."""
        if self._stopped or not self._started:
            return
        self._stopped = True
        for slot in self._slots.values():
            if slot.started and not slot.dead:
                _safe_stop(slot.node)

    def spin_until_quiescent(self) -> None:
        """Deliver everything still queued. (``publish`` and ``step`` already return quiescent;
        this is for code that wants to say so explicitly.)"""
        self._drain()

    # ------------------------------------------------------------ host interface

    def _start_slot(self, slot: _Slot) -> None:
        self._begin(slot)

    def _add_timer(self, node: Node, period_s: float, callback: Callable[[], None]) -> Timer:
        timer = super()._add_timer(node, period_s, callback)
        if self._clock is None:
            self._unanchored.append(timer)
        else:
            heapq.heappush(self._timers, (timer.schedule(self._clock), timer.seq, timer))
        return timer

    def _deliver(self, pub: Publisher, msg: Message) -> None:
        entry = self._entries[pub.resolved]
        if self._polling is not None and pub.node is self._polling:
            self._polled.append((entry, msg))  # stamps drive the clock once poll() returns
            return
        self.monitor.record(entry.name, self._nominal(entry), msg)
        self._queue.append((entry, msg))

    def _defer(self, node: Node, fn: Callable[[], None]) -> None:
        self._deferred.append((node, fn))
        self._drain()  # outside a cascade: at once

    def _inject(self, entry: _Entry, msg: Message) -> None:
        self.start()
        if not self._draining:
            self._advance(float(msg.stamp))
        self.monitor.record(entry.name, self._nominal(entry), msg)
        self._queue.append((entry, msg))
        self._drain()

    # ------------------------------------------------------------ internals

    def _advance(self, stamp: float) -> None:
        """Move the clock to ``stamp``, firing every timer due before it (each at its due time).

        A timer due at ``stamp`` itself (to `_TIE_S`: k / 30 and 0.1 n need not round alike) waits
        for the frame stamped so, and fires when the clock moves on."""
        if self._clock is None:
            self._clock = stamp
            for timer in self._unanchored:
                heapq.heappush(self._timers, (timer.schedule(stamp), timer.seq, timer))
            self._unanchored.clear()
            return
        self._fire_timers(stamp - _TIE_S)
        self._clock = max(self._clock, stamp)

    def _fire_timers(self, before: float) -> None:
        """Fire, in order of due time, every timer due before ``before`` (the clock at each due time)."""
        while self._timers and self._timers[0][0] < before:
            due, _, timer = heapq.heappop(self._timers)
            if not timer.active:
                continue
            self._clock = max(self._clock, due)
            slot = self._slot_of.get(timer.node)
            if slot is not None:
                self._invoke(slot, timer.callback)
                self._drain()
            if timer.active:
                heapq.heappush(self._timers, (timer.schedule(), timer.seq, timer))

    def _look_ahead(self, batch: list[tuple[_Entry, Message]]) -> bool:
        """Show a source's just-polled frame to the subscriptions that look ahead; False if none does.

        Then `step` holds the frame back until the source's next poll (the previous frame is
        delivered first): the same deliveries in the same order as without lookahead, with the
        next frame known one step early.
        """
        looked = False
        for entry, msg in batch:
            for sub in entry.subs:
                if sub.active and sub.lookahead is not None:
                    self._invoke(self._slot_of[sub.node], sub.lookahead, msg)
                    looked = True
        return looked

    def _drain(self) -> None:
        if self._draining:
            return
        self._draining = True
        try:
            while self._queue or self._deferred:
                while self._queue:
                    entry, msg = self._queue.popleft()
                    for sub in entry.subs:
                        if sub.active:
                            self._invoke(self._slot_of[sub.node], sub.callback, msg)
                if self._deferred:
                    node, fn = self._deferred.popleft()
                    slot = self._slot_of.get(node)
                    if slot is not None and slot.node is node:
                        self._invoke(slot, fn)
        finally:
            self._draining = False

    def _invoke(self, slot: _Slot, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one callback (or poll) of the slot's node, counted in its processing time."""
        node = slot.node
        t0 = time.perf_counter()
        try:
            return fn(*args)
        except Exception as exc:
            self.monitor.record_error(node.fqn, slot.respawn)
            if not slot.respawn:
                exc.add_note(f"raised in node '{node.fqn}' ({getattr(fn, '__qualname__', fn)})")
                raise
            node.log.error("node '%s': exception in %s: %r; respawning", node.fqn,
                           getattr(fn, "__name__", fn), exc, exc_info=exc)
            self._detach(node)
            _safe_stop(node)
            new = self._rebuild(slot)
            try:
                new.on_start()
            except BaseException:
                self._detach(new)
                _safe_stop(new)
                raise
            return True
        finally:
            if not slot.internal:
                self.monitor.record_call(node.fqn, time.perf_counter() - t0)


# ====================================================================== threaded


class ThreadedExecutor(Executor):
    """Live executor: a thread per node, inline chains, keep-last queues, monotonic-clock timers
    (see the module docstring)."""

    live = True

    def __init__(self, *, shutdown_timeout_s: float = 0.5, stats_period_s: float | None = None,
                 inline: bool = True, freeze_gc: bool = True) -> None:
        super().__init__(monitor_clock=time.monotonic)
        self.shutdown_timeout_s = shutdown_timeout_s
        self.stats_period_s = stats_period_s
        self.inline = inline
        self.freeze_gc = freeze_gc
        self._frozen = False
        self._stop = threading.Event()
        self._local = threading.local()  # .outbox, .running: publications of callbacks this thread runs

    def now(self) -> float:
        """Live time: CLOCK_MONOTONIC seconds, the time base of live camera stamps (DepthAI host
        timestamps, V4L2 frames), so ``now() - msg.stamp`` is a latency."""
        return time.monotonic()

    # ------------------------------------------------------------ running

    def start(self) -> None:
        """``on_start`` every node in order (errors propagate), then start their threads.

        With ``freeze_gc`` the objects alive once the nodes have started
        (modules, arrays, node state: ~50k objects) are moved out of the
        garbage collector's reach (`gc.freeze`): a full collection over them
        stops every thread for ~15-25 ms, several camera frames' worth of
        latency; what the running graph allocates is still collected.
        ``shutdown()`` gives them back (`gc.unfreeze`).
        """
        if not self._started:
            slots = self._start_all()
            if self.freeze_gc:
                gc.collect()
                gc.freeze()
                self._frozen = True
            for slot in slots:
                self._launch_thread(slot)

    def run(self, duration_s: float | None = None, *, until_sources_done: bool = False,
            handle_signals: bool = True) -> None:
        """Start and run until SIGINT/SIGTERM, ``shutdown()``, ``duration_s`` or (optionally) the
        sources ending and the graph going idle; then shut down."""
        self.start()
        restore = self._install_signals() if handle_signals else {}
        t_end = None if duration_s is None else time.monotonic() + duration_s
        next_stats = None if self.stats_period_s is None else time.monotonic() + self.stats_period_s
        try:
            while True:  # sleeps until the next thing to do: no 50 Hz wake-ups taking the GIL live
                now = time.monotonic()
                if t_end is not None and now >= t_end:
                    break
                if until_sources_done and self._idle():
                    break
                if next_stats is not None and now >= next_stats:
                    log.info("statistics:\n%s", self.report())
                    next_stats = now + self.stats_period_s
                wake = [d - now for d in (t_end, next_stats) if d is not None]
                if self._stop.wait(min([*wake, _IDLE_CHECK_S if until_sources_done else _WAKE_MAX_S])):
                    break
        finally:
            try:
                self.shutdown()  # with our handlers still in place: a second Ctrl-C must not abort it
            finally:
                for sig, handler in restore.items():
                    signal.signal(sig, handler)

    @property
    def stopping(self) -> bool:
        """A stop was asked for (a signal, `shutdown`, the end of ``run``'s time): it is or has been stopping."""
        return self._stop.is_set()

    def shutdown(self) -> None:
        """Stop every thread (each calls its node's ``on_stop``) within ``shutdown_timeout_s``."""
        if self._frozen:
            self._frozen = False
            gc.unfreeze()
        self._stop.set()
        slots = list(self._slots.values())
        for slot in slots:
            with slot.cond:
                slot.cond.notify_all()
        deadline = time.monotonic() + self.shutdown_timeout_s
        for slot in slots:
            if slot.thread is not None and slot.thread is not threading.current_thread():
                slot.thread.join(max(0.0, deadline - time.monotonic()))
                if slot.thread.is_alive():
                    log.warning("node '%s' did not stop within %.1f s", slot.node.fqn, self.shutdown_timeout_s)

    def __enter__(self) -> ThreadedExecutor:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # ------------------------------------------------------------ host interface

    def _start_slot(self, slot: _Slot) -> None:
        self._begin(slot)
        self._launch_thread(slot)

    def _add_timer(self, node: Node, period_s: float, callback: Callable[[], None]) -> Timer:
        timer = super()._add_timer(node, period_s, callback)
        timer.due = time.monotonic() + period_s
        slot = self._slot_of.get(node)
        if slot is not None:
            with slot.cond:
                slot.cond.notify()
        return timer

    def _deliver(self, pub: Publisher, msg: Message) -> None:
        entry = self._entries[pub.resolved]
        if self.inline and getattr(self._local, "running", False) and not isinstance(pub.node, SourceNode):
            self.monitor.record(entry.name, self._nominal(entry), msg)
            self._local.outbox.append((entry, msg))  # delivered when the publishing callback has returned
        else:
            self._inject(entry, msg)

    def _defer(self, node: Node, fn: Callable[[], None]) -> None:
        slot = self._slot_of.get(node)
        if slot is None or not getattr(self._local, "running", False):
            fn()  # not in a callback of this executor: at once
        else:
            slot.deferred.append(fn)  # the slot is claimed by this thread until its callback has ended

    def _inject(self, entry: _Entry, msg: Message) -> None:
        self.monitor.record(entry.name, self._nominal(entry), msg)
        for sub in entry.subs:
            slot = self._slot_of.get(sub.node)
            if slot is not None and sub.active:
                self._enqueue(slot, sub, entry, msg)

    # ------------------------------------------------------------ internals

    def _enqueue(self, slot: _Slot, sub: Subscription, entry: _Entry, msg: Message) -> None:
        """Hand ``msg`` to the subscriber's own thread (keep-last: a full queue drops its oldest)."""
        with slot.cond:
            q = sub.queue
            if q.maxlen is not None and len(q) == q.maxlen:
                self.monitor.record_drop(entry.name)
            q.append(msg)
            slot.cond.notify()

    def _flush(self) -> None:
        """Deliver what the callbacks run by this thread published, breadth-first in a fixed order.

        A subscriber that is idle with nothing queued runs at once in this
        thread (its own publications join the outbox); any other gets the
        message in its keep-last queue. The slot that started the flush stays
        claimed until it ends, so the graph never looks idle in between.
        """
        outbox = self._local.outbox
        while outbox:
            entry, msg = outbox.popleft()
            for sub in entry.subs:
                slot = self._slot_of.get(sub.node)
                if slot is None or not sub.active:
                    continue
                if self._claim_inline(slot):
                    try:
                        self._call(slot, sub.callback, msg)
                        self._run_deferred(slot)  # now: the slot is released next (its publications queue up)
                    finally:
                        self._release(slot)
                else:
                    self._enqueue(slot, sub, entry, msg)

    def _run_deferred(self, slot: _Slot) -> None:
        while slot.deferred:
            self._call(slot, slot.deferred.pop(0))

    def _claim_inline(self, slot: _Slot) -> bool:
        """Claim a processing node for a callback in the current thread: only if nothing of it runs
        or waits (so its messages keep their order). Sources are never run inline: their thread polls."""
        with slot.cond:
            if (slot.busy or slot.dead or slot.respawning or not slot.started or slot.source_active
                    or self._stop.is_set() or any(s.queue for s in slot.node._subscriptions)):
                return False
            slot.busy = True
            return True

    def _release(self, slot: _Slot) -> None:
        with slot.cond:
            slot.busy = False
            slot.cond.notify()  # its own thread may wait for it (a due timer, a queued message)

    def _install_signals(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum: int, _frame: object) -> None:
            log.info("%s: %s", signal.Signals(signum).name,
                     "already shutting down" if self._stop.is_set() else "shutting down")
            self._stop.set()

        return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _idle(self) -> bool:
        for slot in self._slots.values():
            if slot.dead:
                continue
            with slot.cond:
                if (slot.source_active or slot.busy or slot.respawning
                        or any(s.queue for s in slot.node._subscriptions)):
                    return False
        return True

    def _launch_thread(self, slot: _Slot) -> None:
        slot.thread = threading.Thread(target=self._work, args=(slot,), name=f"node{slot.node.fqn}", daemon=True)
        slot.thread.start()

    def _work(self, slot: _Slot) -> None:
        self._local.outbox = deque()
        while not self._stop.is_set() and not slot.dead:
            if slot.respawning:
                self._respawn(slot)
                continue
            item = self._next(slot, wait_s=0.0 if slot.source_active else 0.1)
            if item is not None:
                self._run(slot, *item)
            if slot.source_active and not slot.respawning and not self._stop.is_set():
                node = slot.node
                with slot.cond:
                    slot.busy = True  # never claimed by others (sources do not run inline)
                more = self._run(slot, node.poll, timed=False)
                if more is False and slot.node is node and not slot.respawning:
                    slot.source_active = False
                    node.log.info("end of stream")
        with slot.cond:  # wait for a callback another thread may still run for this node
            while slot.busy:
                slot.cond.wait(0.05)
            if slot.dead:
                return
            slot.busy = True
        self._detach(slot.node)
        _safe_stop(slot.node)

    def _run(self, slot: _Slot, fn: Callable[..., Any], *args: Any, timed: bool = True) -> Any:
        """Run one callback of the claimed slot in its own thread, then deliver what it published."""
        self._local.running = True
        try:
            result = self._call(slot, fn, *args, timed=timed)
            self._flush()
            if slot.deferred:  # Node.defer: after the chain this callback started
                self._run_deferred(slot)
                self._flush()
            return result
        finally:
            self._local.running = False
            self._release(slot)

    def _next(self, slot: _Slot, wait_s: float) -> tuple[Callable[..., Any], ...] | None:
        """Claim the slot for its next ready callback (due timers first, then round-robin messages);
        None if nothing is ready within ``wait_s`` (or another thread runs the node meanwhile)."""
        deadline = time.monotonic() + wait_s
        with slot.cond:
            while True:
                node = slot.node
                now = time.monotonic()
                timers = [t for t in node._timers if t.active]
                due = min(timers, key=lambda t: (t.due, t.seq), default=None)
                if not slot.busy and not slot.respawning:
                    if due is not None and due.due <= now:
                        due.due += due.period_s
                        if due.due <= now:  # fell behind: skip the missed calls, keep the phase (as rcl does)
                            due.due += math.ceil((now - due.due) / due.period_s) * due.period_s
                            if due.due <= now:
                                due.due += due.period_s
                        slot.busy = True
                        return (due.callback,)
                    subs = node._subscriptions
                    for i in range(len(subs)):
                        sub = subs[(slot.rr + i) % len(subs)]
                        if sub.queue:
                            slot.rr = (slot.rr + i + 1) % len(subs)
                            slot.busy = True
                            return (sub.callback, sub.queue.popleft())
                remaining = deadline - now
                if remaining <= 0 or self._stop.is_set() or slot.respawning:
                    return None
                if due is not None and not slot.busy:
                    remaining = min(remaining, due.due - now)
                slot.cond.wait(remaining)

    def _call(self, slot: _Slot, fn: Callable[..., Any], *args: Any, timed: bool = True) -> Any:
        """Run one callback of the slot's node (claimed by the caller); ``timed=False`` for ``poll``
        (it waits for the device). A failure stops the node, or marks it for respawn by its thread."""
        node = slot.node
        t0 = time.perf_counter()
        try:
            return fn(*args)
        except Exception as exc:
            node.log.error("node '%s': exception in %s: %r", node.fqn, getattr(fn, "__name__", fn), exc,
                           exc_info=exc)
            self.monitor.record_error(node.fqn, slot.respawn)
            slot.deferred.clear()  # Node.defer work of the failed instance: it is stopped (as the deterministic one)
            self._detach(node)
            _safe_stop(node)
            if slot.respawn:
                slot.respawning = True
            else:
                node.log.error("node '%s' stopped (respawn is false)", node.fqn)
                slot.dead = True
            return None
        finally:
            if timed and not slot.internal:
                self.monitor.record_call(node.fqn, time.perf_counter() - t0)

    def _respawn(self, slot: _Slot) -> None:
        """In the slot's own thread: wait ``respawn_delay``, then re-create and start the node.

        A node that fails again within `_CRASH_LOOP_S` of its respawn waits twice as long each time
        (from 0.1 s, up to `_MAX_RESPAWN_DELAY_S`): one that raised on every frame was re-created
        ~500 times a second, each start publishing and logging a traceback."""
        now = time.monotonic()
        if now - slot.respawned_at < _CRASH_LOOP_S:
            slot.crash_delay = min(max(2.0 * slot.crash_delay, 0.1), _MAX_RESPAWN_DELAY_S)
        else:
            slot.crash_delay = 0.0
        delay = max(slot.respawn_delay, slot.crash_delay)
        if slot.crash_delay:
            log.warning("node '%s' failed again %.1f s after its respawn: next respawn in %.1f s",
                        slot.node.fqn, now - slot.respawned_at, delay)
        while not self._stop.wait(delay):
            new = self._rebuild(slot)
            try:
                new.on_start()
            except Exception as exc:
                new.log.error("respawn of '%s' failed in on_start: %r", new.fqn, exc, exc_info=exc)
                self._detach(new)
                _safe_stop(new)
                delay = max(delay, 0.5)
                continue
            with slot.cond:
                slot.source_active = isinstance(new, SourceNode)
                slot.respawning = False
                slot.respawned_at = time.monotonic()
            new.log.warning("node '%s' respawned", new.fqn)
            return
        slot.dead = True  # shutting down while waiting to respawn: the old node is already stopped


def _safe_stop(node: Node) -> None:
    try:
        node.on_stop()
    except Exception as exc:
        node.log.error("exception in on_stop: %r", exc, exc_info=exc)
