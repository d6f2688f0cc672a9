"""The node API: `Node`, `SourceNode` and the handles they create.

A node declares its parameters in the class attribute ``PARAMS``, is built
with a name, namespace, parameter values and remaps (by a launch file or by
hand), and is added to an executor, which calls ``on_start`` (create
publishers, subscriptions and timers there) and later ``on_stop``. The
executor never runs two callbacks of one node at once, so node code needs no
locks (the threaded executor may run them in different threads: a chain of
nodes runs in the thread of the node that started it).

Do not override ``__init__``: put set-up in ``on_start`` (the executor
re-creates a node with the same constructor arguments when it respawns it).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar

from vehicle_nlos import topics as topic_table
from vehicle_nlos.errors import ParameterError, TopicError
from vehicle_nlos.runtime.names import Remaps, as_pairs, fully_qualified, normalize_namespace, resolve, valid_node_name
from vehicle_nlos.runtime.params import Param, resolve_params

if TYPE_CHECKING:
    from vehicle_nlos.msgs import Message
    from vehicle_nlos.runtime.executor import Executor
    from vehicle_nlos.runtime.monitor import TopicStats

Callback = Callable[[Any], None]


class Publisher:
    """Publishes on one resolved topic; the message type is checked on every publish."""

    __slots__ = ("node", "topic", "resolved", "_host", "active")

    def __init__(self, node: Node, topic: topic_table.Topic | None, resolved: str, host: Executor) -> None:
        self.node = node
        self.topic = topic
        self.resolved = resolved
        self._host = host
        self.active = True

    def publish(self, msg: Message) -> None:
        """Send ``msg`` to every subscriber (``TopicError`` at once if its type is wrong)."""
        if self.topic is not None and not isinstance(msg, self.topic.type):
            raise TopicError(f"node '{self.node.fqn}' published {type(msg).__name__} on '{self.resolved}', "
                             f"which carries {self.topic.type.__name__}")
        if self.active:
            self._host._deliver(self, msg)


class Subscription:
    """A callback on one resolved topic. ``depth`` is its keep-last queue in the threaded executor.

    ``lookahead``, if set, is called with each source frame that the deterministic executor has
    polled but not yet delivered, in order, before the previous frame is delivered: a node can
    start slow work on frame k+1 elsewhere (a child process) while the graph runs on frame k.
    ``callback`` still gets every message, in order; the threaded executor never calls ``lookahead``.
    """

    __slots__ = ("node", "topic", "resolved", "callback", "depth", "lookahead", "queue", "active")

    def __init__(self, node: Node, topic: topic_table.Topic | None, resolved: str, callback: Callback,
                 depth: int | None, lookahead: Callback | None = None) -> None:
        self.node = node
        self.topic = topic
        self.resolved = resolved
        self.callback = callback
        self.depth = depth
        self.lookahead = lookahead
        self.queue: Any = None  # owned by the executor
        self.active = True

    def cancel(self) -> None:
        """Stop receiving (pending messages are discarded)."""
        self.node._require_host()._unsubscribe(self)
        if self in self.node._subscriptions:
            self.node._subscriptions.remove(self)


class Timer:
    """Calls ``callback()`` every ``period_s`` seconds of executor clock."""

    __slots__ = ("node", "period_s", "callback", "due", "seq", "active", "anchor", "calls")

    def __init__(self, node: Node, period_s: float, callback: Callable[[], None], seq: int) -> None:
        self.node = node
        self.period_s = period_s
        self.callback = callback
        self.due: float | None = None  # executor clock of the next call
        self.seq = seq
        self.active = True
        self.anchor = 0.0  # clock the schedule counts from: call n is due at anchor + n * period_s
        self.calls = 0

    def schedule(self, anchor: float | None = None) -> float:
        """Set ``due`` to the next call's time, ``anchor + n * period_s`` (no drift from adding up periods)."""
        if anchor is not None:
            self.anchor, self.calls = anchor, 0
        self.calls += 1
        self.due = self.anchor + self.calls * self.period_s
        return self.due

    def cancel(self) -> None:
        """Stop calling the callback."""
        self.active = False


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


class Node:
    """Base class of every node. See the module docstring and `vehicle_nlos.runtime`."""

    PARAMS: ClassVar[dict[str, Param]] = {}

    def __init__(self, name: str | None = None, *, namespace: str = "/", params: Mapping[str, Any] | None = None,
                 remaps: Remaps | None = None, param_sources: Mapping[str, str] | None = None) -> None:
        name = name or _snake(type(self).__name__)
        if not valid_node_name(name):
            raise ParameterError(f"bad node name '{name}'", expected="letters, digits and '_', not starting "
                                 "with a digit")
        try:
            namespace = normalize_namespace(namespace)
        except ValueError as exc:
            raise ParameterError(str(exc), expected="a ROS namespace like '/front'") from None
        self.name = name
        self.namespace = namespace
        self.fqn = fully_qualified(namespace, name)
        self._init_kwargs = {"name": name, "namespace": namespace, "params": dict(params or {}),
                             "remaps": as_pairs(remaps), "param_sources": dict(param_sources or {})}
        self._params = resolve_params(self.fqn, self.PARAMS, params or {}, param_sources)
        self._remaps = as_pairs(remaps)
        self.log = logging.getLogger(self.fqn.strip("/").replace("/", "."))
        self._host: Executor | None = None
        self._publishers: list[Publisher] = []
        self._subscriptions: list[Subscription] = []
        self._timers: list[Timer] = []

    # ------------------------------------------------------------ hooks

    def check(self) -> None:
        """Refuse parameter values that are each well-typed but unusable together (a `ParameterError`),
        opening nothing: ``launch --print`` calls it, and a node's ``on_start`` first thing."""

    def on_start(self) -> None:
        """Create publishers, subscriptions and timers. Parameters are validated before this."""

    def on_stop(self) -> None:
        """Release resources (files, devices, buses). Called once, also after a failure."""

    # ------------------------------------------------------------ API

    def param(self, name: str) -> Any:
        """The validated value of a declared parameter."""
        try:
            return self._params[name]
        except KeyError:
            raise ParameterError(f"node '{self.fqn}' has no parameter '{name}'", key=name,
                                 expected=f"one of: {', '.join(sorted(self._params)) or 'none'}") from None

    def param_error(self, name: str, message: str, expected: str) -> ParameterError:
        """A `ParameterError` for a parameter that is well-typed but unusable, naming where it came from."""
        return ParameterError(f"node '{self.fqn}': bad value for parameter '{name}': {message}",
                              file=self._init_kwargs["param_sources"].get(name), key=name, expected=expected)

    @property
    def params(self) -> Mapping[str, Any]:
        """All parameter values (read-only)."""
        return MappingProxyType(self._params)

    def resolve_topic(self, topic: str) -> str:
        """The resolved name of ``topic`` for this node (namespace and remaps applied)."""
        try:
            return resolve(topic, self.namespace, self.name, self._remaps)
        except ValueError as exc:
            raise TopicError(f"node '{self.fqn}': {exc}") from None

    def create_publisher(self, topic: str) -> Publisher:
        """A publisher on ``topic`` (a name from `vehicle_nlos.topics.TOPICS`)."""
        host = self._require_host()
        pub = Publisher(self, topic_table.lookup(topic), self.resolve_topic(topic), host)
        host._add_publisher(pub)
        self._publishers.append(pub)
        return pub

    def create_subscription(self, topic: str, callback: Callback, *,
                            lookahead: Callback | None = None) -> Subscription:
        """Call ``callback(msg)`` for each message on ``topic`` (keep-last depth from the table's QoS).

        ``lookahead(msg)``: see `Subscription` (a source frame one step early, deterministic executor only).
        """
        host = self._require_host()
        entry = topic_table.lookup(topic)
        sub = Subscription(self, entry, self.resolve_topic(topic), callback, entry.qos.depth, lookahead)
        host._add_subscription(sub)
        self._subscriptions.append(sub)
        return sub

    def defer(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` in this node once what the running callback published has been delivered.

        For work the node's next message needs and this one's subscribers need not wait for (the
        stabiliser's keyframe upkeep): the threaded executor runs it after the chain the callback
        started in its thread, the deterministic one once the graph is quiescent. Outside a
        callback it runs at once.
        """
        self._require_host()._defer(self, fn)

    def create_timer(self, period_s: float, callback: Callable[[], None]) -> Timer:
        """Call ``callback()`` every ``period_s`` seconds of executor clock (first call after one period)."""
        if not period_s > 0:
            raise ValueError(f"node '{self.fqn}': timer period must be > 0, got {period_s!r}")
        timer = self._require_host()._add_timer(self, float(period_s), callback)
        self._timers.append(timer)
        return timer

    def now(self) -> float:
        """The executor clock in seconds: drive time (deterministic) or CLOCK_MONOTONIC (threaded)."""
        return self._require_host().now()

    @property
    def executor_live(self) -> bool:
        """Running on the live (threaded) executor, where time is the wall clock's."""
        return self._require_host().live

    def topic_stats(self, topic: str) -> TopicStats:
        """Rate-monitor snapshot of ``topic`` as this node resolves it ("alive", "rate ok", rate)."""
        return self._require_host().monitor.stats(self.resolve_topic(topic))

    def _require_host(self) -> Executor:
        if self._host is None:
            raise RuntimeError(f"node '{self.fqn}' is not in an executor: create publishers, subscriptions "
                               "and timers in on_start()")
        return self._host

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.fqn}>"


class SourceNode(Node):
    """A node that brings data in (camera, file, bag): the executor calls ``poll()`` repeatedly.

    ``poll`` publishes at most one frame and returns False at the end of the
    stream. In the deterministic executor the stamps a source publishes drive
    the clock. In the threaded executor ``poll`` runs in the source's own
    thread and should block at most ~0.1 s waiting for a frame, so shutdown
    stays prompt; a live source paces itself (the executor does not sleep).
    """

    def poll(self) -> bool:
        raise NotImplementedError
