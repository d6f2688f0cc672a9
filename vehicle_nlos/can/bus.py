"""The CAN bus from parameters, and a sender that survives a failing bus.

`open_bus` builds a python-can bus from ``interface`` / ``channel`` /
``bitrate``; whatever is left empty comes from python-can's usual
configuration (``can.rc``, the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` /
``CAN_BITRATE`` environment variables, ``~/.canrc``...), so the vehicle's
own CAN setup is honoured.

`ResilientSender` is the boundary between the alert logic and the bus. A send
that fails (transmit buffer full, bus-off, interface gone: python-can raises
``CanOperationError``) is caught and counted, never raised: the pipeline must
keep running and say UNAVAILABLE. After a failure the sender backs off
(exponentially, on the caller's clock, so replay stays deterministic) and,
after several failures in a row, closes and reopens the bus. A failed frame is
dropped, not queued: a late alert is worse than the next fresh one.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from vehicle_nlos.errors import CanError


REFUSED_INTERFACES = {"udp_multicast": "it sends every frame to an IP multicast group, off this machine"}


class BusUnavailable(CanError):
    """The bus is configured correctly but cannot be opened now (device missing or down)."""


def open_bus(interface: str = "", channel: str = "", bitrate: int = 0, **kwargs: Any) -> can.BusABC:
    """A python-can bus; empty/zero arguments fall back to python-can's config.

    An unknown interface or bad argument raises CanError (a configuration
    error); a device that is missing or down raises its subclass BusUnavailable.
    """
    config: dict[str, Any] = dict(kwargs)
    if interface:
        config["interface"] = interface
    if channel:
        config["channel"] = channel
    if bitrate:
        config["bitrate"] = int(bitrate)
    where = f"interface={interface or '(python-can config)'} channel={channel or '(default)'}"
    try:
        effective = can.util.load_config(config=dict(config)).get("interface")
        if effective in REFUSED_INTERFACES:
            raise CanError(f"CAN interface {effective!r} is refused: {REFUSED_INTERFACES[effective]}")
        return can.Bus(**config)
    except (can.CanInitializationError, OSError) as exc:
        raise BusUnavailable(f"cannot open CAN bus {where}: {exc}") from None
    except (can.CanError, ValueError, ImportError, TypeError) as exc:
        if not interface and "None" in str(exc):
            raise CanError("no CAN interface configured: set the interface parameter or python-can's "
                           "config (CAN_INTERFACE, can.rc, ~/.canrc)") from None
        raise CanError(f"cannot open CAN bus {where}: {exc}") from None


def configured_channel(interface: str = "", channel: str = "") -> str:
    """The channel `open_bus` opens for these arguments: ``channel``, else python-can's config's (a candump
    log names it, and ``canplayer`` replays onto it), else ``vcan0``."""
    if channel:
        return channel
    try:
        found = can.util.load_config(config={"interface": interface} if interface else {}).get("channel")
    except (can.CanError, ValueError):
        found = None
    return str(found) if found not in (None, "") else "vcan0"


@dataclass(slots=True)
class SendStats:
    """Counts kept by `ResilientSender` (reported on NLOS_STATUS and nlos/can_status)."""

    sent: int = 0
    failed: int = 0  # send attempts that raised
    skipped: int = 0  # frames dropped while backing off
    reopens: int = 0
    last_error: str = ""


_RETRY_SLACK_S = 1e-6  # n * 0.1 + 0.1 is not always <= (n + 1) * 0.1 in floating point
WARN_EVERY_S = 10.0  # while sends keep failing, a warning this often (the others at DEBUG)


class ResilientSender:
    """Send frames on a bus opened by ``opener``; failures are caught, counted and backed off.

    ``send(msg, now)`` returns True if the frame went out. ``now`` is the
    caller's clock (drive time in replay). Back-off starts at
    ``backoff_initial_s``, doubles per consecutive failure up to
    ``backoff_max_s``, and resets on success; after ``reopen_after``
    consecutive failures the bus is closed and reopened. The cap is one
    NLOS_ALERT cycle (100 ms) by default: a periodic message is tried on every
    cycle, so a bus that comes back is used at once (a cap of 1 s kept the bus
    silent for up to 1 s after it had recovered).
    """

    def __init__(self, opener: Callable[[], can.BusABC], *, send_timeout_s: float = 0.005,
                 backoff_initial_s: float = 0.05, backoff_max_s: float = 0.1, reopen_after: int = 5,
                 log: logging.Logger | None = None) -> None:
        self._opener = opener
        self.send_timeout_s = send_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.reopen_after = reopen_after
        self.log = log or logging.getLogger(__name__)
        self.stats = SendStats()
        self._consecutive = 0
        self._retry_at = float("-inf")
        self._warned_at = float("-inf")
        self.bus: can.BusABC | None = None
        try:
            self.bus = opener()
        except BusUnavailable as exc:  # may come up later: retried on the first send
            self.log.warning("%s; will retry", exc)

    def send(self, msg: can.Message, now: float) -> bool:
        """Send ``msg``; False (and counted) if it failed or was skipped while backing off."""
        if now < self._retry_at - _RETRY_SLACK_S:  # a tick due at the retry time is tried, rounding aside
            self.stats.skipped += 1
            return False
        try:
            due = self._consecutive > 0 and self._consecutive % self.reopen_after == 0
            bus = self._reopen() if self.bus is None or due else self.bus
            bus.send(msg, timeout=self.send_timeout_s)
        except (can.CanError, OSError) as exc:
            self._fail(exc, now)
            return False
        if self._consecutive:
            self.log.info("CAN send recovered after %d failures", self._consecutive)
        self._consecutive = 0
        self._retry_at = float("-inf")
        self.stats.sent += 1
        return True

    def _reopen(self) -> can.BusABC:
        if self.bus is not None:
            bus, self.bus = self.bus, None
            try:
                bus.shutdown()
            except (can.CanError, OSError) as exc:
                self.log.debug("closing failed bus: %s", exc)
        self.stats.reopens += 1
        try:
            self.bus = self._opener()
        except BusUnavailable as exc:  # still gone: counted as a failed send by the caller
            raise can.CanOperationError(str(exc)) from None
        return self.bus

    def _fail(self, exc: Exception, now: float) -> None:
        self._consecutive += 1
        self.stats.failed += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"
        backoff = min(self.backoff_max_s, self.backoff_initial_s * 2 ** (self._consecutive - 1))
        self._retry_at = now + backoff
        # the first failure, then a reminder every WARN_EVERY_S while it lasts (an operator watching the log
        # saw two lines at start-up and nothing while no frame went out for minutes)
        remind = self._consecutive == 1 or now - self._warned_at >= WARN_EVERY_S
        if remind:
            self._warned_at = now
        self.log.log(logging.WARNING if remind else logging.DEBUG, "CAN send failed (%d in a row, retry in %.2f s): %s",
                     self._consecutive, backoff, self.stats.last_error)

    def close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
