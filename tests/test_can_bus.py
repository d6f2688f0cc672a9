"""Back-to-back bus tests (as python-can's Back2BackTestCase): the same tests on the
python-can ``virtual`` interface everywhere and on SocketCAN ``vcan0`` where the kernel
has it. Frames go through a real bus between two real bus objects."""

from __future__ import annotations

import errno
import socket
import sys
from pathlib import Path

import can
import pytest

from vehicle_nlos.can.alerts import AlertConfig, CanAlertLogic
from vehicle_nlos.can.bus import BusUnavailable, ResilientSender, configured_channel, open_bus
from vehicle_nlos.can.codec import COUNTER_MODULO, Codec
from vehicle_nlos.can.receiver import BAD_CRC, COUNTER_REPEATED, COUNTER_SKIPPED, TIMEOUT, UPDATE, AlertReceiver
from vehicle_nlos.errors import CanError, ParameterError
from vehicle_nlos.msgs import AlertLevel, Detection, Fault
from vehicle_nlos.nodes.can_alert import CanAlert
from vehicle_nlos.runtime import DeterministicExecutor

IDS = (0x2A0, 0x2A1)


def _socketcan_missing() -> str | None:
    """Why SocketCAN vcan0 cannot be used here, or None if it can."""
    if not sys.platform.startswith("linux"):
        return "SocketCAN exists only on Linux"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return f"the kernel has no SocketCAN (AF_CAN: {exc.strerror})"
        raise
    if not Path("/sys/class/net/vcan0").exists():
        return ("no vcan0 interface (modprobe vcan; ip link add dev vcan0 type vcan; "
                "ip link set up vcan0)")
    return None


_NO_VCAN = _socketcan_missing()
BUS_KINDS = [pytest.param("virtual", id="virtual"),
             pytest.param("socketcan", id="vcan0", marks=pytest.mark.skipif(_NO_VCAN is not None,
                                                                           reason=_NO_VCAN or ""))]


@pytest.fixture(params=BUS_KINDS)
def bus_config(request) -> dict:
    if request.param == "virtual":
        return {"interface": "virtual", "channel": f"b2b-{request.node.name}"}
    return {"interface": "socketcan", "channel": "vcan0"}


@pytest.fixture
def bus_pair(bus_config):
    tx = open_bus(**bus_config)
    rx = open_bus(**bus_config, can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in IDS])
    yield tx, rx
    tx.shutdown()
    rx.shutdown()


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


def _recv_all(rx: can.BusABC, n: int) -> list[can.Message]:
    out = []
    while len(out) < n:
        msg = rx.recv(timeout=2.0)
        assert msg is not None, f"only {len(out)} of {n} frames arrived"
        out.append(msg)
    assert rx.recv(timeout=0.05) is None, "more frames than sent"
    return out


class FailingBus(can.BusABC):
    """A real bus whose transmit path fails while ``failing`` is set, raising what a
    SocketCAN driver raises when its transmit queue is full (ENOBUFS)."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.failing = False
        self.attempts = 0
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.attempts += 1
        if self.failing:
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available",
                                        error_code=errno.ENOBUFS)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


def _detection(t: float, level: AlertLevel = AlertLevel.CLEAR, **kw) -> Detection:
    return Detection(stamp=t, seq=round(t * 30), level=level, bearing_deg=kw.pop("bearing", 30.0),
                     bearing_rate_dps=kw.pop("rate", -4.0), confidence=kw.pop("confidence", 0.9),
                     n_pixels=kw.pop("n_pixels", 50000), noise=kw.pop("noise", 1.4), **kw)


@pytest.mark.usefixtures("bus_config")
class TestBackToBack:
    def test_every_signal_round_trips_encode_bus_decode(self, bus_pair, codec):
        tx, rx = bus_pair
        sent = []
        for name in ("NLOS_ALERT", "NLOS_STATUS"):
            msg = codec.message(name)
            for counter, pick in enumerate((0, 1, 2)):
                values = {}
                for sig in msg.signals:
                    if sig.name in ("COUNTER", "CHECKSUM"):
                        continue
                    if sig.choices and len(sig.choices) > 1:
                        values[sig.name] = str(list(sig.choices.values())[pick % len(sig.choices)])
                    else:
                        top = sig.maximum - (sig.scale if sig.choices else 0)  # NOISE: top raw = UNKNOWN
                        values[sig.name] = [sig.minimum, top, sig.minimum + (top - sig.minimum) / 3][pick]
                data = codec.encode(name, values, counter)
                tx.send(can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False))
                sent.append((name, counter, values))
        received = _recv_all(rx, len(sent))
        for (name, counter, values), frame in zip(sent, received):
            assert not frame.is_extended_id and frame.dlc == 8
            decoded = codec.decode(frame.arbitration_id, bytes(frame.data))
            assert decoded.name == name and decoded.counter == counter and decoded.crc_ok
            scales = {s.name: s.scale for s in codec.message(name).signals}
            assert set(decoded.signals) == set(values)
            for key, value in values.items():
                if isinstance(value, str):
                    assert decoded.signals[key] == value
                else:
                    assert decoded.signals[key] == pytest.approx(value, abs=scales[key] / 2 + 1e-9), key

    def test_counter_wraps_and_receiver_accepts_the_wrap(self, bus_pair, codec):
        tx, rx = bus_pair
        sender = ResilientSender(lambda: tx)
        logic = CanAlertLogic(codec, sender.send)
        n = 2 * COUNTER_MODULO + 5
        for i in range(n):
            logic.on_alert_tick(0.1 * i)
        frames = _recv_all(rx, n)
        counters = [codec.decode(f.arbitration_id, bytes(f.data)).counter for f in frames]
        assert counters == [i % COUNTER_MODULO for i in range(n)]
        receiver = AlertReceiver(codec, messages=["NLOS_ALERT"])
        kinds = [ev.kind for i, f in enumerate(frames) for ev in receiver.feed(0.1 * i, f.arbitration_id,
                                                                               bytes(f.data))]
        assert kinds == [UPDATE]  # one update (UNAVAILABLE at startup), no counter complaint at the wraps
        assert receiver.states["NLOS_ALERT"].applied == n

    def test_a_flipped_bit_is_caught_by_the_crc(self, bus_pair, codec):
        tx, rx = bus_pair
        good = codec.encode("NLOS_ALERT", {"ALERT_LEVEL": "APPROACHING", "BEARING": 21.5, "BEARING_RATE": -6.0,
                                           "CONFIDENCE": 90.0}, 4)
        corrupted = []
        for bit in range(64):
            data = bytearray(good)
            data[bit // 8] ^= 1 << (bit % 8)
            corrupted.append(bytes(data))
        tx.send(can.Message(arbitration_id=0x2A0, data=good, is_extended_id=False))
        for data in corrupted:
            tx.send(can.Message(arbitration_id=0x2A0, data=data, is_extended_id=False))
        frames = _recv_all(rx, 65)
        receiver = AlertReceiver(codec, messages=["NLOS_ALERT"])
        assert [e.kind for e in receiver.feed(0.0, 0x2A0, bytes(frames[0].data))] == [UPDATE]
        applied = receiver.values("NLOS_ALERT")
        for i, frame in enumerate(frames[1:]):
            events = receiver.feed(0.001 * (i + 1), frame.arbitration_id, bytes(frame.data))
            assert [e.kind for e in events] == [BAD_CRC], f"bit {i} not caught"
            assert receiver.values("NLOS_ALERT") is applied  # nothing of the bad frame was applied
        assert receiver.states["NLOS_ALERT"].events[BAD_CRC] == 64

    def test_a_stalled_sender_is_detected_by_the_listener_timeout(self, bus_pair, codec):
        tx, rx = bus_pair
        sender = ResilientSender(lambda: tx)
        logic = CanAlertLogic(codec, sender.send)
        for i in range(6):  # t = 0.0 .. 0.5 s, then the sender stalls: it repeats its last frame
            logic.on_alert_tick(0.1 * i)
        frames = _recv_all(rx, 6)
        for _ in range(4):
            tx.send(frames[-1])
        frames += _recv_all(rx, 4)
        receiver = AlertReceiver(codec, messages=["NLOS_ALERT"])  # timeout 1.5 x 100 ms
        events = []
        for i, frame in enumerate(frames):
            events += receiver.feed(0.1 * i, frame.arbitration_id, bytes(frame.data))
        kinds = [e.kind for e in events]
        assert kinds[:1] == [UPDATE] and kinds.count(COUNTER_REPEATED) == 4
        timeouts = [e for e in events if e.kind == TIMEOUT]
        assert len(timeouts) == 1 and timeouts[0].t == pytest.approx(0.5 + 0.15)  # dated when the window closed
        assert receiver.states["NLOS_ALERT"].timed_out
        # the sender comes back: the next good frame ends the timeout, without a counter complaint
        logic.on_alert_tick(1.0)
        (frame,) = _recv_all(rx, 1)
        assert [e.kind for e in receiver.feed(1.0, frame.arbitration_id, bytes(frame.data))] == [UPDATE]
        assert not receiver.states["NLOS_ALERT"].timed_out

    def test_a_send_failure_is_survived_and_reported(self, bus_pair, codec):
        tx, rx = bus_pair
        flaky = FailingBus(tx)
        sender = ResilientSender(lambda: flaky, backoff_initial_s=0.05, backoff_max_s=0.4, reopen_after=1000)
        went_out: list[tuple[float, can.Message]] = []

        def transmit(frame: can.Message, now: float) -> bool:
            ok = sender.send(frame, now)
            if ok:
                went_out.append((now, frame))
            return ok

        logic = CanAlertLogic(codec, transmit, AlertConfig(fault_hold_s=1.0))
        statuses = []
        for k in range(150):  # 5 s of drive at 30 fps; the bus fails from 1.0 s to 2.0 s
            t = k / 30
            flaky.failing = 1.0 <= t < 2.0
            logic.on_detection(_detection(t), t)  # the corner is seen all along: CLEAR
            if k % 3 == 0:
                logic.on_alert_tick(t)
                statuses.append(logic.status(t))
            if k % 6 == 0:
                logic.on_status_tick(t)
        # survived: caught, counted, backed off (fewer attempts than frames)
        assert sender.stats.failed >= 3 and sender.stats.skipped >= 1
        assert logic.send_errors == sender.stats.failed + sender.stats.skipped
        assert not [now for now, _ in went_out if 1.0 <= now < 2.0]
        received = _recv_all(rx, len(went_out))
        assert [bytes(m.data) for m in received] == [bytes(f.data) for _, f in went_out]
        decoded = [(now, codec.decode(f.arbitration_id, bytes(f.data))) for now, f in went_out]
        alerts = [(now, d.signals["ALERT_LEVEL"]) for now, d in decoded if d.name == "NLOS_ALERT"]
        status = [(now, d.signals) for now, d in decoded if d.name == "NLOS_STATUS"]
        assert {lv for now, lv in alerts if now < 1.0} == {"CLEAR"}
        # reported: the first frames after the outage say UNAVAILABLE / FAULT_CAN_SEND, held ~1 s
        after = [(now, lv) for now, lv in alerts if now >= 2.0]
        assert after[0][1] == "UNAVAILABLE"
        assert {lv for now, lv in after if now < 2.8} == {"UNAVAILABLE"}
        assert {lv for now, lv in after if now > 3.1} == {"CLEAR"}
        first_status_after = next(sig for now, sig in status if now >= 2.0)
        assert first_status_after["FAULT_CAN_SEND"] == 1 and first_status_after["SEND_ERRORS"] == logic.send_errors
        assert status[-1][1]["FAULT_CAN_SEND"] == 0
        assert next(s for s in statuses if s.stamp >= 2.0).faults & Fault.CAN_SEND
        assert statuses[-1].level == AlertLevel.CLEAR and statuses[-1].send_errors == logic.send_errors
        # a consumer sees the outage as a timeout; the counter was not advanced for lost frames
        receiver = AlertReceiver(codec)
        kinds = [e.kind for now, f in went_out for e in receiver.feed(now, f.arbitration_id, bytes(f.data))]
        assert TIMEOUT in kinds and COUNTER_SKIPPED not in kinds and BAD_CRC not in kinds


def test_bus_from_python_can_config(monkeypatch):
    """Empty parameters fall back to python-can's config: can.rc, then CAN_INTERFACE/CAN_CHANNEL."""
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    bus = open_bus()
    assert bus.channel_info == "Virtual bus channel from-env"
    bus.shutdown()
    monkeypatch.setitem(can.rc, "interface", "virtual")
    monkeypatch.setitem(can.rc, "channel", "from-rc")
    bus = open_bus()
    assert bus.channel_info == "Virtual bus channel from-rc"
    bus.shutdown()
    bus = open_bus("virtual", "explicit", 250000)  # parameters win over the config
    assert bus.channel_info == "Virtual bus channel explicit"
    bus.shutdown()


def test_the_nodes_default_bitrate_leaves_python_cans_config_its_say(monkeypatch):
    """can_alert's bitrate defaulted to 500000, which replaced a can.rc bitrate of 250000: on a 250 kbit/s
    vehicle bus an adapter that takes the bitrate (pcan, kvaser, slcan) would have disturbed the bus."""
    from can.interfaces.virtual import VirtualBus

    opened: dict = {}
    real = VirtualBus.__init__

    def spy(self, channel=None, **kwargs) -> None:
        opened.update(kwargs)
        real(self, channel, **kwargs)

    monkeypatch.setattr(VirtualBus, "__init__", spy)
    monkeypatch.setitem(can.rc, "interface", "virtual")
    monkeypatch.setitem(can.rc, "bitrate", 250000)
    open_bus("", "rc-bitrate", CanAlert.PARAMS["bitrate"].default).shutdown()
    assert opened["bitrate"] == 250000
    open_bus("", "rc-bitrate", 125000).shutdown()  # a bitrate given wins
    assert opened["bitrate"] == 125000


def test_the_can_log_names_the_channel_the_config_gives(monkeypatch, tmp_path):
    """A candump log names its bus (canplayer replays onto it): with the channel parameter empty it said
    vcan0 whatever python-can's config named."""
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setitem(can.rc, "interface", "virtual")
    monkeypatch.setitem(can.rc, "channel", "can1")
    assert configured_channel("", "") == "can1" and configured_channel("virtual", "can2") == "can2"
    ex = DeterministicExecutor()
    ex.add_node(CanAlert(params={"interface": "", "channel": "", "can_log": str(tmp_path / "c.log")}))
    ex.publish("nlos/detection", _detection(0.0))
    ex.stop()
    assert (tmp_path / "c.log").read_text().split()[1] == "can1"
    monkeypatch.delitem(can.rc, "channel")
    assert configured_channel("", "") == "vcan0"


def test_a_multicast_interface_is_refused_however_it_is_configured(monkeypatch):
    """udp_multicast sends every frame to an IP multicast group: never opened, whether named as the
    interface parameter or taken from python-can's config."""
    with pytest.raises(CanError, match="udp_multicast.*refused"):
        open_bus("udp_multicast", "239.74.163.2")
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    with pytest.raises(CanError, match="refused"):
        open_bus()
    with pytest.raises(ParameterError, match="interface"):
        CanAlert(params={"interface": "udp_multicast"})


def test_bus_errors_are_clear(monkeypatch):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can.util, "load_file_config", lambda *a, **k: {})  # ignore a ~/.canrc
    with pytest.raises(CanError, match="no CAN interface configured"):
        open_bus()
    with pytest.raises(CanError, match="nonsense"):
        open_bus("nonsense", "x")


def test_sender_backs_off_and_reopens_a_bus_that_is_gone(codec):
    opened: list[FailingBus] = []

    def opener() -> can.BusABC:
        if len(opened) == 1:  # the device vanished: the first reopen fails too
            opened.append(None)  # type: ignore[arg-type]
            raise BusUnavailable("cannot open CAN bus: [Errno 19] No such device")
        bus = FailingBus(open_bus("virtual", "gone"))
        opened.append(bus)
        return bus

    sender = ResilientSender(opener, backoff_initial_s=0.1, backoff_max_s=0.4, reopen_after=3)
    frame = can.Message(arbitration_id=0x2A0, data=bytes(8), is_extended_id=False)
    opened[0].failing = True
    results = [(round(t * 0.05, 2), sender.send(frame, t * 0.05)) for t in range(60)]  # 3 s
    sent_at = [t for t, ok in results if ok]
    tried = opened[0].attempts
    assert tried == 3  # 0.0, 0.1, 0.3: back-off 0.1 then 0.2, then the reopen is due
    assert sender.stats.reopens == 2 and len(opened) == 3  # one failed reopen, one that worked
    assert sent_at and sent_at[0] > 0.3 and sender.stats.failed == 4
    assert sender.stats.skipped == len(results) - len(sent_at) - sender.stats.failed
    assert "No such device" in sender.stats.last_error or "No buffer space" in sender.stats.last_error
    sender.close()


def test_a_bus_that_comes_back_is_used_within_one_alert_cycle():
    """The default back-off is capped at the NLOS_ALERT cycle: after a 2 s outage the first frame
    tried once the bus works again goes out at most 0.1 s later (a 1 s cap kept it silent ~0.6 s)."""
    bus = FailingBus(open_bus("virtual", "back-off"))
    sender = ResilientSender(lambda: bus, reopen_after=1000)
    frame = can.Message(arbitration_id=0x2A0, data=bytes(8), is_extended_id=False)
    sent = []
    for k in range(50):  # a tick every 0.1 s; the bus fails from 0.5 s to 2.5 s
        t = round(k * 0.1, 9)
        bus.failing = 0.5 <= t < 2.5
        if sender.send(frame, t):
            sent.append(t)
    assert not [t for t in sent if 0.5 <= t < 2.5] and min(t for t in sent if t >= 2.5) <= 2.6 + 1e-9
    assert bus.attempts >= 15  # still tried on (nearly) every cycle of the outage
    sender.close()


def test_a_bus_that_keeps_failing_is_tried_on_every_tick_of_the_executors_clock():
    """Ticks at n x 0.1 s as the executor makes them (not rounded): 0.1 * n + 0.1 is sometimes a hair
    above 0.1 * (n + 1), and 6 of 100 ticks fell just before the retry time and were skipped."""
    bus = FailingBus(open_bus("virtual", "every-tick"))
    bus.failing = True
    sender = ResilientSender(lambda: bus, reopen_after=10**9)
    frame = can.Message(arbitration_id=0x2A0, data=bytes(8), is_extended_id=False)
    for n in range(1, 101):
        sender.send(frame, n * 0.1)
    assert bus.attempts == 100 and sender.stats.skipped == 0
    sender.close()


def test_a_lasting_send_failure_is_warned_about_again(caplog):
    """The first failure is a warning, then one every WARN_EVERY_S while sends keep failing (only the
    first was, so minutes without a frame on the bus showed nothing in the log)."""
    import logging

    from vehicle_nlos.can.bus import WARN_EVERY_S

    bus = FailingBus(open_bus("virtual", "warn-again"))
    bus.failing = True
    sender = ResilientSender(lambda: bus, reopen_after=1000)
    frame = can.Message(arbitration_id=0x2A0, data=bytes(8), is_extended_id=False)
    with caplog.at_level(logging.WARNING, logger=sender.log.name):
        for k in range(int(3 * WARN_EVERY_S * 10) + 1):  # 30 s of 10 Hz ticks
            sender.send(frame, k / 10)
    warned = [r for r in caplog.records if "CAN send failed" in r.getMessage()]
    assert len(warned) == 4  # at 0, 10, 20, 30 s
    sender.close()


def test_sender_survives_a_bus_missing_at_start():
    calls = []

    def opener() -> can.BusABC:
        calls.append(1)
        if len(calls) == 1:
            raise BusUnavailable("cannot open CAN bus interface=socketcan channel=can0: no such device")
        return open_bus("virtual", "late")

    sender = ResilientSender(opener)
    assert sender.bus is None
    assert sender.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False), 0.0)
    assert sender.stats.sent == 1 and len(calls) == 2
    sender.close()
