"""``vehicle-nlos listen``: one line per change from a candump -L log written here with
python-can's writer (and from a live virtual bus), with counter, CRC and timeout checks."""

from __future__ import annotations

import json
import threading
import time

import can
import can.interfaces.virtual as virtual
import pytest

from vehicle_nlos import cli
from vehicle_nlos.can.codec import Codec, crc8_e2e_p01, next_counter
from vehicle_nlos.can.listen import decode_log
from vehicle_nlos.can.receiver import BAD_FRAME, UPDATE, AlertReceiver
from vehicle_nlos.errors import ConfigError


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


class LogBuilder:
    """Writes NLOS frames into a candump -L log the way a sender (or a broken one) would."""

    def __init__(self, codec: Codec, path) -> None:
        self.codec = codec
        self.writer = can.CanutilsLogWriter(path, channel="can0")
        self.counters = {"NLOS_ALERT": 0, "NLOS_STATUS": 0}

    def frame(self, t: float, name: str, signals: dict, *, counter: int | None = None, flip_bit: int | None = None,
              advance: bool = True) -> None:
        c = self.counters[name] if counter is None else counter
        data = bytearray(self.codec.encode(name, signals, c))
        if flip_bit is not None:
            data[flip_bit // 8] ^= 1 << (flip_bit % 8)
        self.writer.on_message_received(can.Message(timestamp=t, arbitration_id=self.codec.frame_id(name),
                                                    data=bytes(data), is_extended_id=False, is_rx=False))
        if advance:
            self.counters[name] = next_counter(c)

    def alert(self, t: float, level: str, bearing: float = 0.0, **kw) -> None:
        self.frame(t, "NLOS_ALERT", {"ALERT_LEVEL": level, "BEARING": bearing, "BEARING_RATE": -2.0,
                                     "CONFIDENCE": 80.0}, **kw)

    def close(self) -> None:
        self.writer.stop()


STATUS = {"STAB_STATE": "TRACKING", "FRAME_RATE": 30.0, "PIXEL_COUNT": 40000, "NOISE": 1.5, "SEND_ERRORS": 0,
          **{f"FAULT_{n}": 0 for n in ("NO_FRAMES", "CORRUPT_FRAME", "STAB_LOST", "REGION_SMALL",
                                       "BACKGROUND_RESET", "CAN_SEND", "STARTUP", "RATE_LOW")}}


@pytest.fixture
def log_path(codec, tmp_path):
    path = tmp_path / "drive.log"
    b = LogBuilder(codec, path)
    b.alert(0.0, "UNAVAILABLE")
    b.frame(0.0, "NLOS_STATUS", {**STATUS, "FAULT_STARTUP": 1})
    for i in range(1, 10):  # 0.1 .. 0.9 s: CLEAR; status every 0.2 s until 0.8 s, then it goes quiet
        b.alert(0.1 * i, "CLEAR", 5.0 if i == 5 else 0.0)  # a measurement moves, the state does not
        if i % 2 == 0:
            b.frame(0.1 * i, "NLOS_STATUS", STATUS)
        if i == 2:
            b.writer.on_message_received(can.Message(timestamp=0.25, arbitration_id=0x123, data=b"\x01\x02",
                                                     is_extended_id=False))  # someone else's traffic
    b.alert(0.95, "APPROACHING", 20.0)  # the change, at once (counter 10)
    b.alert(1.0, "APPROACHING", 20.0, flip_bit=17, advance=False)  # counter 11, corrupted on the wire
    b.alert(1.02, "APPROACHING", 20.0, counter=10, advance=False)  # counter 10 again: a stuck sender
    b.alert(1.05, "APPROACHING", 20.0)  # counter 11, good, nothing changed: no line
    b.counters["NLOS_ALERT"] = next_counter(next_counter(b.counters["NLOS_ALERT"]))  # two frames lost
    b.alert(1.15, "APPROACHING", 19.5)  # counter 14
    b.alert(1.25, "APPROACHING", 19.5)  # counter 0: the wrap is fine; no change: no line
    # the sender stalls: nothing from 1.25 s to 2.0 s
    b.alert(2.0, "CLEAR")
    b.close()
    return path


def test_listen_prints_one_line_per_change(log_path, capsys):
    assert cli.main(["listen", "--log", str(log_path)]) == 1  # the log has a bad CRC, counter faults, timeouts
    out, err = capsys.readouterr()
    lines = [line.split(None, 3) for line in out.splitlines()]
    events = [(float(t), msg, kind) for t, msg, kind, *_ in lines]
    assert events == [
        (0.0, "NLOS_ALERT", "update"), (0.0, "NLOS_STATUS", "update"), (0.1, "NLOS_ALERT", "update"),
        (0.2, "NLOS_STATUS", "update"), (0.95, "NLOS_ALERT", "update"), (1.0, "NLOS_ALERT", "bad_crc"),
        (1.02, "NLOS_ALERT", "counter_repeated"),
        (1.1, "NLOS_STATUS", "timeout"),  # dated when its window closed (0.8 + 1.5 x 0.2 s)
        (1.15, "NLOS_ALERT", "counter_skipped"), (1.15, "NLOS_ALERT", "update"),
        (1.4, "NLOS_ALERT", "timeout"), (2.0, "NLOS_ALERT", "update")]
    text = out.splitlines()
    assert "ALERT_LEVEL=UNAVAILABLE" in text[0] and "FAULTS=STARTUP" in text[1]
    assert "ALERT_LEVEL=CLEAR" in text[2] and "FAULTS=none" in text[3]
    assert "ALERT_LEVEL=APPROACHING BEARING=20 BEARING_RATE=-2 CONFIDENCE=80" in text[4]
    assert "frame rejected" in text[5] and "COUNTER 10 again" in text[6]
    assert "COUNTER 11 -> 14: 2 frame(s) lost" in text[8] and "BEARING=19.5" in text[9]
    assert "NLOS_ALERT: bad_crc 1, counter_repeated 1, counter_skipped 1, timeout 1, update 7" in err
    assert "NLOS_STATUS: timeout 1, update 2" in err


def test_listen_all_prints_every_change_of_any_signal(log_path, capsys):
    assert cli.main(["listen", "--log", str(log_path), "--all", "--message", "NLOS_ALERT"]) == 1
    lines = capsys.readouterr().out.splitlines()
    updates = [(float(line.split()[0]), line.split(None, 3)[3]) for line in lines if " update " in line]
    assert [t for t, _ in updates] == [0.0, 0.1, 0.5, 0.6, 0.95, 1.15, 2.0]
    assert "BEARING=5 " in updates[2][1] and "BEARING=0 " in updates[3][1]


def test_listen_json_lines(log_path, capsys):
    assert cli.main(["listen", "--log", str(log_path), "--json", "--message", "NLOS_ALERT"]) == 1
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {r["message"] for r in rows} == {"NLOS_ALERT"}
    change = rows[2]
    assert change == {"t": 0.95, "message": "NLOS_ALERT", "event": "update", "detail": "",
                      "signals": {"ALERT_LEVEL": "APPROACHING", "BEARING": 20.0, "BEARING_RATE": -2.0,
                                  "CONFIDENCE": 80.0}}
    bad = rows[3]
    # nothing of it applied; the last good values are there, but not as this frame's "signals"
    assert bad["event"] == "bad_crc" and bad["last_good"] == change["signals"] and "signals" not in bad
    timeout = next(r for r in rows if r["event"] == "timeout")
    assert "signals" not in timeout and timeout["last_good"]["ALERT_LEVEL"] in ("APPROACHING", "CLEAR")


def test_decode_log_keeps_only_good_frames(log_path):
    good = decode_log(log_path)
    assert [round(t, 2) for t, _ in good] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.05, 1.15,
                                              1.25, 2.0]
    assert [sig["ALERT_LEVEL"] for t, sig in good if t > 0.9] == ["APPROACHING"] * 4 + ["CLEAR"]


def test_listen_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.log"
    bad.write_text("this is not candump\n")
    assert cli.main(["listen", "--log", str(bad)]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    assert cli.main(["listen", "--log", str(tmp_path / "missing.log")]) == 2
    assert "missing.log" in capsys.readouterr().err
    assert cli.main(["listen", "--log", str(bad), "--message", "NOPE"]) == 2
    assert "no message 'NOPE'" in capsys.readouterr().err
    assert cli.main(["listen", "--interface", "virtual", "--channel", "x", "--duration", "-1"]) == 2  # once: forever
    assert "--duration" in capsys.readouterr().err
    assert cli.main(["listen", "--log", str(bad), "--timeout-factor", "1"]) == 2  # the cycle itself: always late
    assert "--timeout-factor" in capsys.readouterr().err
    other = tmp_path / "frames.txt"
    other.write_text("(0.000000) vcan0 2A0#0000000000000000\n")
    assert cli.main(["listen", "--log", str(other)]) == 2
    err = capsys.readouterr().err
    assert "frames.txt" in err and "candump -L" in err


def test_listen_live_on_a_virtual_bus(codec, capsys, caplog):
    """Live: frames on a virtual bus are decoded; when the sender stops, a timeout is reported (the
    listener runs 3 s: ample time after the 0.6 s of sending, on a busy machine too). It warns that a
    virtual bus is one process's: a replay in another terminal cannot reach it."""
    channel = "listen-live"
    result = {}
    listener = threading.Thread(target=lambda: result.setdefault("rc", cli.main(
        ["listen", "--interface", "virtual", "--channel", channel, "--duration", "3", "--json"])))
    listener.start()
    deadline = time.monotonic() + 10
    while not virtual.channels.get(channel) and time.monotonic() < deadline:  # the listener's bus is up
        time.sleep(0.01)
    bus = can.Bus(interface="virtual", channel=channel)
    counter = 0
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:
        data = codec.encode("NLOS_ALERT", {"ALERT_LEVEL": "MOTION", "BEARING": 40.0, "BEARING_RATE": 1.0,
                                           "CONFIDENCE": 60.0}, counter)
        bus.send(can.Message(arbitration_id=0x2A0, data=data, is_extended_id=False))
        counter = next_counter(counter)
        time.sleep(0.02)
    bus.shutdown()
    listener.join(timeout=10)
    assert result.get("rc") == 1  # the timeouts
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    alert = [r for r in rows if r["message"] == "NLOS_ALERT"]
    assert alert[0]["event"] == "update" and alert[0]["signals"]["ALERT_LEVEL"] == "MOTION"
    assert alert[-1]["event"] == "timeout"
    assert not [r for r in alert if r["event"] not in ("update", "timeout")]
    assert any(r["message"] == "NLOS_STATUS" and r["event"] == "timeout" for r in rows)  # never sent
    assert "a bus inside one process" in caplog.text


def test_error_frames_on_the_bus_do_not_hide_a_dead_sender(capsys):
    """Live: the timeouts were looked for only when nothing arrived; error frames every 10 ms (a bus in
    trouble, which SocketCAN passes on) kept that from happening, and a dead sender went unreported."""
    channel, stop = "listen-errors", threading.Event()

    def flood() -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        while not stop.is_set():
            bus.send(can.Message(is_error_frame=True, arbitration_id=0x4, data=bytes(8), is_extended_id=True))
            time.sleep(0.01)
        bus.shutdown()

    sender = threading.Thread(target=flood)
    sender.start()
    try:
        rc = cli.main(["listen", "--interface", "virtual", "--channel", channel, "--duration", "1", "--json"])
    finally:
        stop.set()
        sender.join()
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rc == 1 and {r["message"] for r in rows if r["event"] == "timeout"} == {"NLOS_ALERT", "NLOS_STATUS"}


def test_a_log_without_one_message_or_where_it_starts_late_is_a_timeout(codec, tmp_path, capsys):
    """--log: a message's window opens at the log's first frame (it was opened by its own first frame, so
    a log without NLOS_STATUS, or whose NLOS_STATUS began 3 s in, read as clean)."""
    for name, first_status in (("none", None), ("late", 3.0)):
        b = LogBuilder(codec, tmp_path / f"{name}.log")
        for i in range(50):
            b.alert(0.1 * i, "CLEAR")
            if first_status is not None and 0.1 * i >= first_status and i % 2 == 0:
                b.frame(0.1 * i, "NLOS_STATUS", STATUS)
        b.close()
        assert cli.main(["listen", "--log", str(tmp_path / f"{name}.log"), "--json"]) == 1, name
        rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
        timeouts = [r for r in rows if r["event"] == "timeout"]
        assert [r["message"] for r in timeouts] == ["NLOS_STATUS"], (name, rows)


def test_receiver_rejects_implausible_frames_whole(codec):
    """Frames with a good CRC but an impossible content are rejected, nothing of them applied."""
    data_id = codec.message("NLOS_ALERT").dbc.attributes["E2EDataID"].value

    def frame(level_raw: int, counter: int, bearing_raw: int = 1000) -> bytes:
        body = bytes([(level_raw << 4) | counter]) + bearing_raw.to_bytes(2, "little") + bytes(4)
        return bytes([crc8_e2e_p01(data_id, body)]) + body

    receiver = AlertReceiver(codec, messages=["NLOS_ALERT"])
    assert [e.kind for e in receiver.feed(0.0, 0x2A0, frame(1, 0))] == [UPDATE]
    good = receiver.values("NLOS_ALERT")
    assert good["ALERT_LEVEL"] == "MOTION" and good["BEARING"] == 10.0
    for t, data, why in [(0.05, frame(7, 1), "ALERT_LEVEL=7"), (0.06, frame(1, 1, bearing_raw=9001), "BEARING=90.01"),
                         (0.07, frame(1, 15), "COUNTER 15"), (0.08, frame(1, 1)[:6], "6 data bytes")]:
        (event,) = receiver.feed(t, 0x2A0, data)
        assert event.kind == BAD_FRAME and why in event.detail
        assert receiver.values("NLOS_ALERT") is good
    assert [e.kind for e in receiver.feed(0.1, 0x2A0, frame(2, 1))] == [UPDATE]
    assert receiver.values("NLOS_ALERT")["ALERT_LEVEL"] == "APPROACHING"


def test_an_extended_frame_with_a_dbc_id_is_not_the_dbc_message(codec, tmp_path, capsys):
    """The DBC's IDs are standard 11-bit ones: 0x000002A0 (29-bit) is another sender's frame,
    ignored like any unknown ID (it was decoded as NLOS_ALERT)."""
    data = codec.encode("NLOS_ALERT", {"ALERT_LEVEL": "APPROACHING", "BEARING": 30.0, "BEARING_RATE": -2.0,
                                       "CONFIDENCE": 80.0}, 0)
    receiver = AlertReceiver(codec, messages=["NLOS_ALERT"])
    assert receiver.feed(0.0, 0x2A0, data, is_extended_id=True) == []
    assert receiver.values("NLOS_ALERT") == {} and not receiver.states["NLOS_ALERT"].events
    assert [e.kind for e in receiver.feed(0.01, 0x2A0, data)] == [UPDATE]
    log = tmp_path / "ext.log"
    log.write_text(f"(0.000000) can0 000002A0#{data.hex().upper()}\n(0.100000) can0 000002A1#{data.hex()}\n")
    assert cli.main(["listen", "--log", str(log)]) == 1  # no frame of ours at all: not a clean log
    out, err = capsys.readouterr()
    assert out == "" and "NLOS_ALERT: nothing received" in err and "NLOS_STATUS: nothing received" in err
    assert decode_log(log) == []


def test_listen_exit_status_says_whether_a_log_was_clean(tmp_path, capsys):
    """0 for a replay's log (every frame good and on time), 1 once a frame is lost or damaged."""
    from vehicle_nlos.replay import project_share, replay

    log = tmp_path / "replay.log"
    replay(project_share() / "sim_data/parked_approach/drive.yaml", can_log=log, duration=1.5)
    assert cli.main(["listen", "--log", str(log)]) == 0
    lines = log.read_text().splitlines()
    (tmp_path / "lost.log").write_text("\n".join(lines[:5] + lines[6:]) + "\n")  # one frame lost
    assert cli.main(["listen", "--log", str(tmp_path / "lost.log")]) == 1
    capsys.readouterr()


BAD_LINES = ["(0.310000) can0 2A0#001122334455667",  # odd number of hex digits (was a bad_crc)
             "(inf) can0 2A0#0011223344556677",  # was {"t": Infinity in --json
             "(nan) can0 2A0#0011223344556677", "(-5.0) can0 2A0#0011223344556677",
             "(0.320000) can0 2A0#60 31 00", "(0.330000) can0 2A0#ZZ", "(0.340000) can0 FFFFFFFFF#00",
             "(0.350000) can0 2A0#001122334455667788", "(0.36) can0 2A0#0011 X", "garbage"]


def test_listen_reports_each_malformed_line_and_reads_on(log_path, tmp_path, capsys, caplog):
    """Bad lines (a logger killed mid-line leaves the last one cut) are reported as FILE:LINE: why
    and skipped; every frame after them is still decoded, the summary printed, exit status 1
    (the whole decode used to abort at the first one, with no line number)."""
    assert cli.main(["listen", "--log", str(log_path), "--json"]) == 1
    clean = capsys.readouterr().out
    lines = log_path.read_text().splitlines()
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines[:5] + BAD_LINES + lines[5:]) + "\n(2.100000) can0 2A0#00112")  # cut short
    with caplog.at_level("WARNING"):
        assert cli.main(["listen", "--log", str(bad), "--json"]) == 1
    out, err = capsys.readouterr()
    no_constants = {"parse_constant": lambda c: pytest.fail(f"{c} in --json output")}
    rows = [json.loads(line, **no_constants) for line in out.splitlines()]
    assert out == clean and rows[-1]["t"] == 2.0  # nothing after the bad lines lost, nothing of them applied
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    numbers = [*range(6, 6 + len(BAD_LINES)), len(lines) + len(BAD_LINES) + 1]
    assert [w.split(": ", 1)[0] for w in warned] == [f"{bad}:{n}" for n in numbers]
    assert all("malformed candump line" in w for w in warned)
    assert f"{bad}: {len(numbers)} malformed line(s) skipped" in err and "NLOS_ALERT: bad_crc 1," in err


def test_a_file_without_one_good_line_or_a_strict_reader_is_one_error(log_path, tmp_path, capsys):
    """No good line at all: not a candump log, one error naming the first line. `decode_log` (for
    programs) refuses any bad line, naming it."""
    odd = tmp_path / "odd.log"
    odd.write_text(BAD_LINES[0] + "\n")
    assert cli.main(["listen", "--log", str(odd)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{odd}:1: malformed candump line" in err and "hex" in err
    lines = log_path.read_text().splitlines()
    log_path.write_text("\n".join(lines[:3] + ["(inf) can0 2A0#0011223344556677"] + lines[3:]) + "\n")
    with pytest.raises(ConfigError, match=f"{log_path}:4: malformed candump line: timestamp"):
        decode_log(log_path)


@pytest.mark.parametrize("line, check", [
    ("(0.5) can0 2A0#0011", lambda m: not m.is_extended_id and m.data == b"\x00\x11" and m.is_rx),
    ("(0.5) can0 000002A0#00 T", lambda m: m.is_extended_id and m.arbitration_id == 0x2A0 and not m.is_rx),
    ("(0.5) vcan1 2A0# R", lambda m: m.dlc == 0 and not m.is_remote_frame and m.is_rx),
    ("(0.5) can0 2A0#R", lambda m: m.is_remote_frame),
    ("(0.5) can0 2A0#R8", lambda m: m.is_remote_frame and m.dlc == 8),
    ("(0.5) can0 2A0##1" + "00" * 12, lambda m: m.is_fd and m.bitrate_switch and len(m.data) == 12),
    ("(0.5) can0 20000080#0000000000000000", lambda m: m.is_error_frame)])
def test_candump_lines_are_parsed_as_candump_writes_them(line, check):
    from vehicle_nlos.can.listen import parse_candump_line

    assert check(parse_candump_line(line))


@pytest.mark.parametrize("line, why", [
    ("(0.5) can0 2A0##" + "00" * 8, "not whole bytes"),  # an FD frame without its flags digit
    ("(0.5) can0 2A0##1" + "00" * 9, "9 data bytes"), ("(0.5) can0 2A0#R9", "DLC must be 0..8"),
    ("(0.5) can0 800#00", "the ID is not 3"), ("(0.5) can0 2A0", "the ID is not 3"),
    ("0.5 can0 2A0#00", "in parentheses"), ("(0.5) can0 2A#00", "the ID is not 3"),
    ("(1e999) can0 2A0#00", "not a finite time"), ("(0.5) can0 40000000#00", "above 1FFFFFFF")])
def test_malformed_candump_lines_raise_value_error(line, why):
    from vehicle_nlos.can.listen import parse_candump_line

    with pytest.raises(ValueError, match=why):
        parse_candump_line(line)
