"""``vehicle-nlos listen``: a consumer of the NLOS frames, from a live bus or a candump log.

Decodes with the DBC, checks counter, CRC and timeout with `AlertReceiver`
and prints one line per change, or JSON lines with ``--json``: every timeout,
bad CRC, repeated or skipped counter, and every change of state (the signals
the DBC enumerates: ALERT_LEVEL, STAB_STATE, the fault bits), with the values
of that frame; ``--all`` prints a line whenever any signal changes (a moving
BEARING, a varying PIXEL_COUNT); a problem's JSON line carries the last good
frame's values as ``last_good``, not ``signals``. A summary goes to stderr at
the end. A malformed log line (a logger killed mid-line cuts the last one) is a
warning naming FILE:LINE and is skipped, the rest still decoded. The exit status
is 1 when anything was wrong (a malformed line, a timeout, a bad CRC or frame, a
repeated or skipped counter, a log with no frame of the DBC's messages at all),
so a script can check a log; 2 for bad arguments.
Extended (29-bit) frames are not the DBC's standard-ID messages, whatever their number.

`decode_log` is the same check for programs (the benchmark, tests): the good
frames of a candump ``-L`` log as ``(time, signals)`` pairs.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import string
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TextIO

import can
from can.interfaces.virtual import VirtualBus

from vehicle_nlos.can.bus import open_bus
from vehicle_nlos.can.codec import DBC_PATH, Codec
from vehicle_nlos.can.receiver import UPDATE, AlertReceiver, Event
from vehicle_nlos.errors import ConfigError

log = logging.getLogger(__name__)
LINE_FORM = "lines like '(0.100000) can0 2A0#0011223344556677'"
_CAN_ERR_FLAG = 0x20000000  # SocketCAN: an error frame, in an 8-digit ID
_FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = ("exit status: 0 all frames good and on time; 1 a malformed log line, a timeout, a bad CRC or "
                     "frame, a repeated or skipped counter, or a log without any frame of the DBC's messages; "
                     "2 bad arguments or an unreadable log")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--log", metavar="FILE", type=Path, help="read a candump -L log (.log) instead of a bus")
    src.add_argument("--interface", metavar="I", default="",
                     help="python-can interface (default: python-can config: can.rc, CAN_INTERFACE, ~/.canrc)")
    parser.add_argument("--channel", metavar="C", default="", help="bus channel, e.g. can0 (default: python-can config)")
    parser.add_argument("--bitrate", metavar="B", type=int, default=0,
                        help="bit rate (default: python-can config: CAN_BITRATE, can.rc, else the interface's)")
    parser.add_argument("--json", action="store_true", help="print JSON lines instead of text")
    parser.add_argument("--all", action="store_true",
                        help="a line whenever any signal changes (default: level, state and fault changes)")
    parser.add_argument("--message", action="append", metavar="NAME",
                        help="only this message (repeatable; default: all messages of the DBC)")
    parser.add_argument("--timeout-factor", type=float, default=1.5,
                        help="timeout = factor x GenMsgCycleTime (default 1.5: one missed cycle window)")
    parser.add_argument("--duration", type=float, default=0.0, help="live: stop after this many seconds (0 = never)")
    parser.add_argument("--dbc", type=Path, default=DBC_PATH, help="DBC file (default: the package's)")


def run(args: argparse.Namespace) -> int:
    if not args.timeout_factor > 1.0:
        raise ConfigError(f"bad timeout factor {args.timeout_factor}", key="--timeout-factor",
                          expected="a number > 1 (a window longer than one cycle)")
    if not args.duration >= 0:
        raise ConfigError(f"bad duration {args.duration}", key="--duration", expected="seconds >= 0 (0: never stop)")
    codec = Codec(args.dbc)
    for name in args.message or []:
        codec.message(name)  # unknown name -> one clear error
    receiver = AlertReceiver(codec, messages=args.message, timeout_factor=args.timeout_factor)
    out = _Printer(sys.stdout, codec, as_json=args.json, every_change=args.all)
    malformed: list[str] = []

    def skip(problem: str) -> None:  # a bad line (a logger killed mid-line) costs that line only
        malformed.append(problem)
        log.warning("%s", problem)

    try:
        if args.log is not None:
            last = None
            for msg in read_log(args.log, on_malformed=skip):
                if last is None:  # the log's first frame starts every message's window (a silent one times out)
                    receiver.start(msg.timestamp)
                last = msg.timestamp
                if is_data_frame(msg):
                    out.write(receiver.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data),
                                            is_extended_id=msg.is_extended_id))
                else:  # an error or remote frame still moves the clock
                    out.write(receiver.check_timeouts(msg.timestamp))
            if last is not None:
                out.write(receiver.check_timeouts(last))
        else:
            _listen_live(args, receiver, out)
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keeps the interpreter's final flush quiet
        return 0
    problems = 0
    for name, st in receiver.states.items():
        counts = ", ".join(f"{k} {v}" for k, v in sorted(st.events.items())) or "nothing received"
        print(f"{name}: {counts}", file=sys.stderr)
        problems += sum(v for k, v in st.events.items() if k != UPDATE)
    if malformed:
        print(f"{args.log}: {len(malformed)} malformed line(s) skipped", file=sys.stderr)
    silent = args.log is not None and not any(st.applied for st in receiver.states.values())
    return 1 if malformed or problems or silent else 0  # a log with no frame of ours is not a clean one


def _listen_live(args: argparse.Namespace, receiver: AlertReceiver, out: _Printer) -> None:
    bus = open_bus(args.interface, args.channel, args.bitrate)
    if isinstance(bus, VirtualBus):
        log.warning("the virtual interface is a bus inside one process: a sender in another process (a replay, "
                    "a launched graph) cannot reach it; listen on SocketCAN (vcan0) or decode its --can-log")
    poll = min(st.timeout_s for st in receiver.states.values()) / 4
    end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
    receiver.start(time.time())
    try:
        while time.monotonic() < end:
            msg = bus.recv(timeout=poll)
            if msg is not None and is_data_frame(msg):  # arrival time: interfaces' stamps differ
                out.write(receiver.feed(time.time(), msg.arbitration_id, bytes(msg.data),
                                        is_extended_id=msg.is_extended_id))
            else:  # nothing, or an error / remote frame (a flood of them must not hide a dead sender)
                out.write(receiver.check_timeouts(time.time()))
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()


def is_data_frame(msg: can.Message) -> bool:
    """Not an error frame nor a remote frame: one that carries a message's signals."""
    return not msg.is_error_frame and not msg.is_remote_frame


def _hex(text: str) -> bool:
    return all(c in string.hexdigits for c in text)


def parse_candump_line(line: str) -> can.Message:
    """One line of a candump ``-L`` log, ``(TIMESTAMP) CHANNEL ID#DATA`` (python-can's writer adds
    `` R``/`` T``: received/sent). ID: 3 hex digits (standard) or 8 (extended); DATA: up to 8
    bytes as hex pairs, ``R`` [DLC] for a remote frame, ``#F`` (FD flags) and up to 64 bytes for
    CAN FD. Raises ValueError saying what is wrong: python-can's reader stops at the first bad line
    (no line number, the rest of the log lost), and takes an odd hex digit or a stamp ``inf``."""
    fields = line.split()
    is_rx = True
    if len(fields) == 4 and fields[3] in ("R", "T"):
        is_rx = fields.pop() == "R"
    if len(fields) != 3:
        raise ValueError(f"{len(fields)} field(s), expected (TIMESTAMP) CHANNEL ID#DATA")
    stamp, channel, frame = fields
    try:
        t = float(stamp[1:-1]) if stamp[:1] == "(" and stamp[-1:] == ")" else None
    except ValueError:
        t = None
    if t is None or not math.isfinite(t) or t < 0:
        raise ValueError(f"timestamp {stamp} is not a finite time >= 0 in parentheses")
    ident, sep, data = frame.partition("#")
    if not sep or len(ident) not in (3, 8) or not _hex(ident) or (len(ident) == 3 and int(ident, 16) > 0x7FF):
        raise ValueError(f"'{frame}': the ID is not 3 (standard, up to 7FF) or 8 (extended) hex digits and '#'")
    can_id, extended = int(ident, 16), len(ident) == 8
    if extended and can_id & _CAN_ERR_FLAG:
        return can.Message(timestamp=t, is_error_frame=True, channel=channel, is_rx=is_rx)
    if extended and can_id > 0x1FFFFFFF:
        raise ValueError(f"'{frame}': extended ID above 1FFFFFFF")
    fd, flags = data[:1] == "#", 0
    if fd:
        if not data[1:2] or not _hex(data[1:2]):
            raise ValueError(f"'{frame}': CAN FD data must start with one hex flags digit after '##'")
        flags, data = int(data[1], 16), data[2:]
    if not fd and data[:1] in ("R", "r"):
        dlc = data[1:]
        if dlc and not (dlc.isdigit() and int(dlc) <= 8):
            raise ValueError(f"'{frame}': a remote frame's DLC must be 0..8")
        return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=extended, is_remote_frame=True,
                           dlc=int(dlc or 0), channel=channel, is_rx=is_rx)
    if len(data) % 2 or not _hex(data):
        raise ValueError(f"'{frame}': the data is not whole bytes of hex digits")
    if len(data) // 2 not in (_FD_LENGTHS if fd else range(9)):
        raise ValueError(f"'{frame}': {len(data) // 2} data bytes, more than a {'CAN FD' if fd else 'CAN'} frame holds")
    return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=extended, is_fd=fd,
                       bitrate_switch=bool(flags & 1), error_state_indicator=bool(flags & 2),
                       data=bytes.fromhex(data), channel=channel, is_rx=is_rx)


def read_log(path: str | Path, on_malformed: Callable[[str], None] | None = None) -> Iterator[can.Message]:
    """The frames of a candump ``-L`` log (errors name the file and the line).

    A malformed line raises `ConfigError`, or, given ``on_malformed``, is passed to it as
    ``"FILE:LINE: why"`` and skipped (the lines after it are still read). A file with no good
    line at all is no candump log: that is an error either way."""
    path = Path(path)
    if path.suffix != ".log":
        raise ConfigError("not a candump log", file=path, expected="a .log file written by candump -L")
    held: list[ConfigError] = []  # problems before the first good line: reported once the file proves a log
    good = False
    try:
        with path.open("rb") as f:
            for n, raw in enumerate(f, start=1):
                try:
                    text = raw.decode("ascii").strip()
                    msg = parse_candump_line(text) if text else None
                except (UnicodeDecodeError, ValueError) as exc:
                    why = "not text" if isinstance(exc, UnicodeDecodeError) else str(exc)
                    problem = ConfigError(f"malformed candump line: {why}", file=f"{path}:{n}", expected=LINE_FORM)
                    if on_malformed is None:
                        raise problem from None
                    if good:
                        on_malformed(str(problem))
                    else:
                        held.append(problem)
                    continue
                if msg is None:
                    continue
                if not good and on_malformed is not None:
                    for problem in held:
                        on_malformed(str(problem))
                good = True
                yield msg
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror or exc}", file=path) from None
    if not good and held:
        raise held[0]


def decode_log(path: str | Path, name: str = "NLOS_ALERT", codec: Codec | None = None,
               ) -> list[tuple[float, dict[str, Any]]]:
    """``(time, signals)`` of every good ``name`` frame in a candump log (bad CRC,
    repeated counter or implausible values left out, as a consumer would)."""
    codec = codec or Codec()
    receiver = AlertReceiver(codec, messages=[name])
    frame_id = codec.frame_id(name)
    good = []
    for msg in read_log(path):
        if msg.arbitration_id != frame_id or not is_data_frame(msg):
            continue
        st = receiver.states[name]
        applied = st.applied
        receiver.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data), is_extended_id=msg.is_extended_id)
        if st.applied != applied:
            good.append((msg.timestamp, dict(st.values)))
    return good


def state_signals(codec: Codec, name: str) -> tuple[str, ...]:
    """The signals of ``name`` that are states, not measurements: enumerations whose
    value table covers their whole range (ALERT_LEVEL, STAB_STATE) and single bits (faults)."""
    out = []
    for sig in codec.message(name).signals:
        enum = sig.choices and sig.minimum is not None and sig.maximum is not None and \
            len(sig.choices) == sig.maximum - sig.minimum + 1
        if enum or sig.length == 1:
            out.append(sig.name)
    return tuple(out)


class _Printer:
    """One line per event (text for people, JSON lines for programs); updates only when
    a state signal changed, unless ``every_change``."""

    def __init__(self, stream: TextIO, codec: Codec, *, as_json: bool, every_change: bool) -> None:
        self.stream = stream
        self.as_json = as_json
        self.every_change = every_change
        self._states = {name: state_signals(codec, name) for name in codec.names}
        self._shown: dict[str, tuple[Any, ...] | None] = {}  # state last printed per message

    def write(self, events: list[Event]) -> None:
        for ev in events:
            if ev.kind == UPDATE and not self.every_change:
                state = tuple(ev.signals.get(k) for k in self._states[ev.message])
                if self._shown.get(ev.message) == state:
                    continue
                self._shown[ev.message] = state
            elif ev.kind != UPDATE:
                self._shown[ev.message] = None  # after a problem, the next good frame is shown
            print(json.dumps(ev.as_dict()) if self.as_json else self.text(ev), file=self.stream, flush=True)

    @staticmethod
    def text(ev: Event) -> str:
        head = f"{ev.t:12.3f}  {ev.message:<12} {ev.kind:<17}"
        if ev.kind != UPDATE:
            return f"{head} {ev.detail}"
        faults = [k.removeprefix("FAULT_") for k, v in ev.signals.items() if k.startswith("FAULT_") and v]
        parts = [f"{k}={_fmt(v)}" for k, v in ev.signals.items() if not k.startswith("FAULT_")]
        if any(k.startswith("FAULT_") for k in ev.signals):
            parts.append(f"FAULTS={'|'.join(faults) or 'none'}")
        return f"{head} {' '.join(parts)}"


def _fmt(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)

