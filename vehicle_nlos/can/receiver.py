"""A checked receiver of the NLOS frames, as a consumer should build one.

Like opendbc's CANParser: every frame is checked before anything is applied,
and a frame is applied whole or not at all (the values a consumer reads are
always those of one good frame). Per message:

- a frame of the wrong length, with an out-of-range value or an invalid
  counter (15) is rejected (``bad_frame``);
- a frame whose CHECKSUM does not match the E2E profile 1 CRC is rejected
  (``bad_crc``);
- a repeated COUNTER is rejected (``counter_repeated``: a stuck sender),
  also after a timeout;
- a skipped COUNTER is reported (``counter_skipped``, with how many frames
  were lost) and the frame, being good, is applied; after a timeout any
  other counter is accepted without complaint (the sequence restarts);
- no good frame within ``timeout_factor`` x the DBC's ``GenMsgCycleTime``
  is a ``timeout`` (a missed cycle window: a dead or stalled sender), dated
  when the window closed; the next good frame ends it (``update``).

An ``update`` event is emitted when the applied values change (COUNTER and
CHECKSUM aside), on the first frame and after a timeout: one event per change.
Time is whatever the caller passes (log stamps, or bus receive times).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from vehicle_nlos.can.codec import COUNTER_MODULO, Codec, next_counter
from vehicle_nlos.errors import CanError

UPDATE = "update"
TIMEOUT = "timeout"
BAD_CRC = "bad_crc"
BAD_FRAME = "bad_frame"
COUNTER_REPEATED = "counter_repeated"
COUNTER_SKIPPED = "counter_skipped"

_EMPTY: Mapping[str, Any] = MappingProxyType({})


@dataclass(frozen=True, slots=True)
class Event:
    """Something a consumer should know: new values, or an integrity/timing problem."""

    t: float
    message: str
    kind: str
    signals: Mapping[str, Any]  # the applied values after the event
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON form: an update's ``signals``; a problem's ``last_good``, the values of the last good frame
        (not this one's: a program reading ``signals`` of a timeout would take the stale level for news)."""
        key = "signals" if self.kind == UPDATE else "last_good"
        return {"t": round(self.t, 6), "message": self.message, "event": self.kind,
                key: dict(self.signals), "detail": self.detail}


@dataclass(slots=True)
class MessageState:
    """What the receiver knows about one message."""

    timeout_s: float
    values: Mapping[str, Any] = field(default_factory=lambda: _EMPTY)  # values of the last applied frame (read-only)
    counter: int | None = None
    last_t: float | None = None  # time of the last applied frame (or of start())
    timed_out: bool = False
    applied: int = 0  # good frames applied
    events: Counter[str] = field(default_factory=Counter)


class AlertReceiver:
    """Checks counter, CRC and timeout of the DBC's messages and applies only good frames."""

    def __init__(self, codec: Codec, *, messages: Iterable[str] | None = None, timeout_factor: float = 1.5) -> None:
        self.codec = codec
        self.states: dict[str, MessageState] = {}
        for name in messages if messages is not None else codec.names:
            cycle = codec.message(name).cycle_time
            if not cycle:
                raise CanError(f"{codec.path.name}: message {name} has no GenMsgCycleTime; cannot time it out")
            self.states[name] = MessageState(timeout_s=timeout_factor * cycle / 1000.0)

    def values(self, name: str) -> Mapping[str, Any]:
        """The values of the last good ``name`` frame (empty before the first)."""
        return self.states[name].values

    def start(self, t: float) -> None:
        """Expect every message from time ``t`` on (a silent sender then times out)."""
        for st in self.states.values():
            if st.last_t is None:
                st.last_t = t

    def check_timeouts(self, t: float) -> list[Event]:
        """Timeouts of messages whose window closed by time ``t``."""
        events = []
        for name, st in self.states.items():
            if st.last_t is not None and not st.timed_out and t - st.last_t > st.timeout_s:
                st.timed_out = True
                since = "start" if st.counter is None else "the last good frame"
                events.append(self._event(st, st.last_t + st.timeout_s, name, TIMEOUT,
                                          f"no good frame within {st.timeout_s:.3f} s of {since}"))
        return events

    def feed(self, t: float, frame_id: int, data: bytes, *, is_extended_id: bool = False) -> list[Event]:
        """Check and maybe apply one received frame; frames of other IDs are ignored, and so is an
        extended (29-bit) frame whose number is that of a standard (11-bit) DBC message: another
        sender's frame (0x000002A0 is not 0x2A0), as a bus filter would tell them apart."""
        events = self.check_timeouts(t)
        name = self.codec.name_of(frame_id)
        st = self.states.get(name) if name is not None else None
        if st is None or bool(self.codec.message(name).is_extended_frame) != bool(is_extended_id):
            return events
        try:
            frame = self.codec.decode(frame_id, data)
        except CanError as exc:
            return [*events, self._event(st, t, name, BAD_FRAME, str(exc))]
        if not frame.crc_ok:
            return [*events, self._event(st, t, name, BAD_CRC, f"CHECKSUM 0x{frame.checksum:02X}, computed "
                                         f"0x{frame.expected_checksum:02X}; frame rejected")]
        problem = self._implausible(name, frame.counter, frame.signals)
        if problem:
            return [*events, self._event(st, t, name, BAD_FRAME, problem + "; frame rejected")]
        fresh = st.counter is None or st.timed_out  # no counter sequence to continue
        if st.counter is not None and frame.counter == st.counter:  # even after a timeout: a stuck sender
            return [*events, self._event(st, t, name, COUNTER_REPEATED,
                                         f"COUNTER {frame.counter} again; frame rejected")]
        if not fresh and frame.counter != next_counter(st.counter):
            lost = (frame.counter - st.counter - 1) % COUNTER_MODULO
            events.append(self._event(st, t, name, COUNTER_SKIPPED,
                                      f"COUNTER {st.counter} -> {frame.counter}: {lost} frame(s) lost"))
        changed = fresh or dict(st.values) != frame.signals
        st.counter, st.last_t, st.timed_out = frame.counter, t, False
        st.applied += 1
        if changed:
            st.values = MappingProxyType(dict(frame.signals))
            events.append(self._event(st, t, name, UPDATE))
        return events

    def _implausible(self, name: str, counter: int, signals: Mapping[str, Any]) -> str:
        if counter >= COUNTER_MODULO:
            return f"COUNTER {counter} is not a valid E2E profile 1 counter (0..{COUNTER_MODULO - 1})"
        for sig in self.codec.message(name).signals:
            value = signals.get(sig.name)
            if isinstance(value, (int, float)) and sig.minimum is not None and sig.maximum is not None:
                tol = 1e-9 + (sig.scale or 0) / 2
                if not (math.isfinite(value) and sig.minimum - tol <= value <= sig.maximum + tol):
                    return f"{sig.name}={value} outside [{sig.minimum}, {sig.maximum}]"
        return ""

    @staticmethod
    def _event(st: MessageState, t: float, name: str, kind: str, detail: str = "") -> Event:
        st.events[kind] += 1
        return Event(t, name, kind, st.values, detail)
