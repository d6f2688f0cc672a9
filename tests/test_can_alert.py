"""The alert logic and the can_alert node: what is sent, when, and never CLEAR when blind.

The node runs in the real DeterministicExecutor on the python-can virtual bus; its candump
log is read back with the package's checked receiver (`decode_log`). Rates are counted
over spans of drive time, never measured on the wall clock.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import can
import pytest

from vehicle_nlos.can.alerts import AlertConfig, CanAlertLogic
from vehicle_nlos.can.codec import Codec
from vehicle_nlos.can.listen import decode_log, read_log
from vehicle_nlos.errors import ConfigError, ParameterError
from vehicle_nlos.msgs import AlertLevel, CanStatus, Detection, Fault, StabState
from vehicle_nlos.nodes.can_alert import CanAlert
from vehicle_nlos.runtime import DeterministicExecutor, load_param_file

FPS = 30.0


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


def det(t: float, level: AlertLevel = AlertLevel.CLEAR, **kw) -> Detection:
    fields = {"bearing_deg": 30.0, "bearing_rate_dps": -4.0, "confidence": 0.9, "n_pixels": 50000, "noise": 1.4,
              "stab_state": StabState.TRACKING, **kw}
    return Detection(stamp=t, seq=round(t * FPS), level=level, **fields)


class Recorder:
    """A transmit callable that records (now, decoded frame) and can be told to fail."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.frames: list[tuple[float, float, object]] = []  # (now, frame stamp, DecodedFrame)
        self.fail = False

    def __call__(self, frame: can.Message, now: float) -> bool:
        if self.fail:
            return False
        self.frames.append((now, frame.timestamp, self.codec.decode(frame.arbitration_id, bytes(frame.data))))
        return True

    def alerts(self) -> list[tuple[float, dict]]:
        return [(stamp, d.signals) for _, stamp, d in self.frames if d.name == "NLOS_ALERT"]

    def statuses(self) -> list[tuple[float, dict]]:
        return [(stamp, d.signals) for _, stamp, d in self.frames if d.name == "NLOS_STATUS"]


# ---------------------------------------------------------------- pure logic


def test_startup_says_unavailable(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    logic.on_alert_tick(0.1)
    logic.on_status_tick(0.2)
    (_, alert), = rec.alerts()
    (_, status), = rec.statuses()
    assert alert == {"ALERT_LEVEL": "UNAVAILABLE", "BEARING": 0.0, "BEARING_RATE": 0.0, "CONFIDENCE": 0.0}
    assert status["FAULT_STARTUP"] == 1 and status["FRAME_RATE"] == 0 and status["NOISE"] == "UNKNOWN"
    assert logic.status(0.2).level == AlertLevel.UNAVAILABLE and logic.status(0.2).faults == Fault.STARTUP


@pytest.mark.parametrize(("kwargs", "fault"), [
    ({"valid": False}, Fault.NONE),
    ({"faults": Fault.STAB_LOST}, Fault.STAB_LOST),
    ({"faults": Fault.REGION_SMALL}, Fault.REGION_SMALL),
    ({"level": AlertLevel.UNAVAILABLE, "faults": Fault.STARTUP}, Fault.STARTUP),
])
def test_blind_inputs_never_give_clear(codec, kwargs, fault):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    level = kwargs.pop("level", AlertLevel.CLEAR)
    logic.on_detection(det(0.0, level, **kwargs), 0.0)
    logic.on_alert_tick(0.1)
    logic.on_status_tick(0.1)
    assert [a["ALERT_LEVEL"] for _, a in rec.alerts()] == ["UNAVAILABLE", "UNAVAILABLE"]
    (_, status), = rec.statuses()
    for bit in Fault:
        assert status[f"FAULT_{bit.name}"] == int(bool(fault & bit))


def test_nlos_status_tells_what_happened_since_the_last_one_not_only_the_last_frame(codec):
    """One corrupt frame between two NLOS_STATUS frames (the detector then says UNAVAILABLE with STARTUP
    while it warms again) is on the next NLOS_STATUS, and only that one; STAB_STATE is the period's worst:
    a parked car's shake, STATIC and TRACKING frames in turn, is TRACKING, not whichever the tick fell on,
    and one LOST frame is LOST."""
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    states = [StabState.STATIC, StabState.TRACKING] * 15
    for k in range(30):  # 0.0-0.97 s: a frame at 0.5 s is corrupt, then the warm-up
        t = k / FPS
        if k == 15:  # as the chain makes it: the stabiliser's invalid patch says LOST, the detector STAB_LOST
            d = det(t, AlertLevel.UNAVAILABLE, valid=False, faults=Fault.CORRUPT_FRAME | Fault.STAB_LOST,
                    stab_state=StabState.LOST)
        elif k > 15:
            d = det(t, AlertLevel.UNAVAILABLE, valid=False, faults=Fault.STARTUP, stab_state=states[k])
        else:
            d = det(t, stab_state=states[k])
        logic.on_detection(d, t)
        if k in (10, 29):  # status ticks at 0.33 s and 0.97 s
            logic.on_status_tick(t)
    before, after = (sig for _, sig in rec.statuses())
    assert before["FAULT_CORRUPT_FRAME"] == 0 and before["STAB_STATE"] == "TRACKING"
    assert after["FAULT_CORRUPT_FRAME"] == 1 and after["FAULT_STARTUP"] == 1 and after["STAB_STATE"] == "TRACKING"
    assert after["FAULT_STAB_LOST"] == 0  # the stabiliser had no image; it did not lose track
    for k in range(30, 36):  # still frames, then one the stabiliser lost
        logic.on_detection(det(k / FPS, stab_state=StabState.STATIC), k / FPS)
    logic.on_status_tick(36 / FPS)
    logic.on_detection(det(36 / FPS, stab_state=StabState.LOST), 36 / FPS)
    logic.on_detection(det(37 / FPS, stab_state=StabState.STATIC), 37 / FPS)
    logic.on_status_tick(37 / FPS)
    still, lost = (sig for _, sig in rec.statuses()[2:])
    assert still["STAB_STATE"] == "STATIC" and still["FAULT_CORRUPT_FRAME"] == 0 and still["FAULT_STARTUP"] == 0
    assert lost["STAB_STATE"] == "LOST"


def test_a_period_whose_nlos_status_failed_to_send_is_told_by_the_next(codec):
    """The corrupt frame of a period whose NLOS_STATUS the bus refused is on the next NLOS_STATUS, beside
    FAULT_CAN_SEND (the period was reset before the send, and lost)."""
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    for k in range(12):
        t = k / FPS
        bad = k == 5
        logic.on_detection(det(t, AlertLevel.UNAVAILABLE if bad else AlertLevel.CLEAR, valid=not bad,
                               faults=Fault.CORRUPT_FRAME if bad else Fault.NONE), t)
    rec.fail = True
    logic.on_status_tick(12 / FPS)
    rec.fail = False
    logic.on_detection(det(13 / FPS), 13 / FPS)
    logic.on_status_tick(0.6)
    (_, status), = rec.statuses()
    assert status["FAULT_CORRUPT_FRAME"] == 1 and status["FAULT_CAN_SEND"] == 1
    logic.on_status_tick(0.8)
    assert rec.statuses()[-1][1]["FAULT_CORRUPT_FRAME"] == 0


def test_detection_timeout_gives_unavailable_then_recovers(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec, AlertConfig(detection_timeout_s=0.3))
    for k in range(30):  # 1 s of frames, then the camera stalls for 1 s, then comes back
        logic.on_detection(det(k / FPS), k / FPS)
    for i in range(11, 21):
        logic.on_alert_tick(i / 10)
    logic.on_status_tick(2.0)
    levels = {round(t, 3): a["ALERT_LEVEL"] for t, a in rec.alerts()}
    assert levels[1.1] == "CLEAR" and levels[1.2] == "CLEAR"  # 0.233 s since the last frame
    assert {v for t, v in levels.items() if t >= 1.3} == {"UNAVAILABLE"}
    assert rec.statuses()[-1][1]["FAULT_NO_FRAMES"] == 1 and rec.statuses()[-1][1]["FRAME_RATE"] == 0
    logic.on_detection(det(2.0), 2.0)  # back: an immediate CLEAR frame stamped with the camera frame
    assert rec.alerts()[-1] == (2.0, {"ALERT_LEVEL": "CLEAR", "BEARING": 0.0, "BEARING_RATE": 0.0,
                                      "CONFIDENCE": 90.0})  # no target: no bearing (the DBC)


def test_a_silent_cameras_placeholders_are_no_frames_at_zero_rate(codec):
    """A lost camera's node publishes placeholder frames every 0.1 s; the chain's detections of them
    carry NO_FRAMES, and FRAME_RATE falls to 0 (it said 10 frames/s with no frame at all)."""
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    for k in range(30):
        logic.on_detection(det(k / FPS), k / FPS)
    for k in range(20):  # the camera is gone: 2 s of placeholders
        t = 1.0 + 0.1 * k
        logic.on_detection(det(t, AlertLevel.UNAVAILABLE, valid=False, faults=Fault.NO_FRAMES), t)
        logic.on_status_tick(t)
    (_, status) = rec.statuses()[-1]
    assert status["FRAME_RATE"] == 0 and status["FAULT_NO_FRAMES"] == 1 and status["FAULT_CORRUPT_FRAME"] == 0
    assert rec.alerts()[-1][1]["ALERT_LEVEL"] == "UNAVAILABLE"


def test_a_slow_camera_is_not_blind_between_its_frames_but_its_stall_is(codec):
    """At 3 frames/s the frames are 0.33 s apart, longer than detection_timeout_s: the timeout is
    2.5 frame spacings then, so the ticks between frames stay CLEAR and a stall still turns UNAVAILABLE."""
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec, AlertConfig(detection_timeout_s=0.3))
    ticks = iter(round(0.1 * i, 6) for i in range(1, 100))
    tick = next(ticks)
    for k in range(10):  # 3 s at 3 frames/s, a tick every 0.1 s in between
        logic.on_detection(det(k / 3), k / 3)
        while tick < (k + 1) / 3 and k < 9:
            logic.on_alert_tick(tick)
            tick = next(ticks)
    assert len(rec.alerts()) > 25 and {a["ALERT_LEVEL"] for _, a in rec.alerts()} == {"CLEAR"}
    assert logic.detection_timeout() == pytest.approx(2.5 / 3)
    logic.on_alert_tick(3.0 + 0.8)  # 0.8 s after the last frame: within 2.5 spacings
    logic.on_alert_tick(3.0 + 0.9)  # beyond: blind
    assert [a["ALERT_LEVEL"] for _, a in rec.alerts()[-2:]] == ["CLEAR", "UNAVAILABLE"]


def test_level_change_is_sent_at_once_with_the_camera_stamp(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    plan = [AlertLevel.CLEAR] * 10 + [AlertLevel.MOTION] * 5 + [AlertLevel.APPROACHING] * 5 + [AlertLevel.CLEAR] * 3
    for k, level in enumerate(plan):
        logic.on_detection(det(k / FPS, level), k / FPS)
    stamps = [(round(t * FPS), a["ALERT_LEVEL"]) for t, a in rec.alerts()]
    assert stamps == [(0, "CLEAR"), (10, "MOTION"), (15, "APPROACHING"), (20, "CLEAR")]  # no ticks: changes only


def test_values_are_clamped_to_the_dbc_and_zeroed_when_unavailable(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    logic.on_detection(det(0.0, AlertLevel.MOTION, bearing_deg=120.0, bearing_rate_dps=-1e4, confidence=1.7), 0.0)
    logic.on_detection(det(0.1, AlertLevel.APPROACHING, bearing_deg=math.nan, bearing_rate_dps=math.inf,
                           confidence=-0.2), 0.1)
    logic.on_detection(det(0.2, AlertLevel.APPROACHING, valid=False), 0.2)
    assert [a for _, a in rec.alerts()] == [
        {"ALERT_LEVEL": "MOTION", "BEARING": 90.0, "BEARING_RATE": -327.68, "CONFIDENCE": 100.0},
        {"ALERT_LEVEL": "APPROACHING", "BEARING": 0.0, "BEARING_RATE": 0.0, "CONFIDENCE": 0.0},
        {"ALERT_LEVEL": "UNAVAILABLE", "BEARING": 0.0, "BEARING_RATE": 0.0, "CONFIDENCE": 0.0}]


def test_status_reports_rate_pixels_noise_and_stabilisation(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    for k in range(45):  # 1.5 s at 30 fps
        logic.on_detection(det(k / FPS, n_pixels=123456, noise=2.34, stab_state=StabState.STATIC), k / FPS)
    logic.on_status_tick(44 / FPS)
    _, status = rec.statuses()[-1]
    assert status["FRAME_RATE"] == 30.0
    assert status["PIXEL_COUNT"] == pytest.approx(123456, abs=4)
    assert status["NOISE"] == pytest.approx(2.35) and status["STAB_STATE"] == "STATIC"
    assert not any(v for k, v in status.items() if k.startswith("FAULT_"))
    assert logic.status(44 / FPS) == CanStatus(stamp=44 / FPS, seq=44, valid=True, level=AlertLevel.CLEAR,
                                               frames_sent=2, send_errors=0, faults=Fault.NONE,
                                               frame_rate=pytest.approx(30.0), stab_state=StabState.STATIC,
                                               n_pixels=123456, noise=pytest.approx(2.34))  # NLOS_STATUS's too (unquantised)


def _feed(logic: CanAlertLogic, t0: float, t1: float, fps: float, level: AlertLevel = AlertLevel.MOTION) -> float:
    """Detections at ``fps`` from t0 to before t1, a status frame after each; the time of the last one."""
    t = t0
    while t < t1 - 1e-9:
        logic.on_detection(det(t, level), t)
        logic.on_status_tick(t)
        t = round(t + 1.0 / fps, 9)
    return t - 1.0 / fps


def test_a_camera_that_drops_frames_raises_rate_low_on_status_but_keeps_the_level(codec):
    """30 frames/s, then 10 (frames dropped), then 30 again: FAULT_RATE_LOW on NLOS_STATUS while the
    last second ran under 0.7 x the best full-second rate; NLOS_ALERT keeps saying MOTION throughout
    (the frames that do arrive are seen), and the bit clears once a second of full rate has passed."""
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    _feed(logic, 0.0, 2.0, 30.0)
    assert not any(s["FAULT_RATE_LOW"] for _, s in rec.statuses())  # the first second is not judged either
    _feed(logic, 2.0, 4.0, 10.0)
    low = [t for t, s in rec.statuses() if s["FAULT_RATE_LOW"]]
    assert low and 2.3 < min(low) < 2.9 and max(low) == pytest.approx(3.9)
    _feed(logic, 4.0, 6.0, 30.0)
    low = [t for t, s in rec.statuses() if s["FAULT_RATE_LOW"]]
    assert 4.0 < max(low) < 4.8
    assert not any(s["FAULT_RATE_LOW"] for t, s in rec.statuses() if t > 5.0)
    assert {a["ALERT_LEVEL"] for _, a in rec.alerts()} == {"MOTION"}
    assert all(s["FAULT_NO_FRAMES"] == 0 for _, s in rec.statuses())


def test_rate_low_against_a_nominal_rate_from_the_start(codec):
    """With nominal_rate_hz = 30 a camera that only ever delivers 15 frames/s is flagged once a second
    has been counted; with the learnt nominal (0) it is not (15 is all it has ever done)."""
    for nominal, expect in ((30.0, True), (0.0, False)):
        rec = Recorder(codec)
        logic = CanAlertLogic(codec, rec, AlertConfig(nominal_rate_hz=nominal))
        _feed(logic, 0.0, 3.0, 15.0)
        flagged = [t for t, s in rec.statuses() if s["FAULT_RATE_LOW"]]
        assert bool(flagged) == expect
        if expect:
            assert min(flagged) >= 0.9 and max(flagged) > 2.9
            assert logic.status(2.99).faults == Fault.RATE_LOW and logic.status(2.99).valid


def test_a_stall_is_no_frames_not_rate_low_and_a_new_time_base_is_counted_afresh(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    last = _feed(logic, 0.0, 2.0, 30.0)
    logic.on_status_tick(last + 1.0)  # nothing for a second: blind, said as NO_FRAMES
    _, status = rec.statuses()[-1]
    assert status["FAULT_NO_FRAMES"] == 1 and status["FAULT_RATE_LOW"] == 0
    _feed(logic, 0.0, 2.0, 30.0)  # stamps start again at 0 (another drive): no rate from the old ones
    assert all(s["FAULT_RATE_LOW"] == 0 for _, s in rec.statuses()[-55:])


def test_clear_only_ever_follows_a_fresh_valid_clear_detection(codec):
    """Random streams of good, invalid, faulted and missing detections, with send failures."""
    rng = random.Random(7)
    for _ in range(20):
        rec = Recorder(codec)
        logic = CanAlertLogic(codec, rec, AlertConfig(detection_timeout_s=0.3, fault_hold_s=0.5))
        last_good_clear = -math.inf  # arrival time of the last valid fault-free CLEAR detection
        last_bad = -math.inf  # the last time anything said "do not trust this"
        last_fail = -math.inf
        next_tick = 0.1
        t = 0.0
        while t < 6.0:
            t += rng.choice([1 / FPS] * 8 + [0.2, 0.5])  # sometimes the camera stalls
            while next_tick <= t:
                rec.fail = rng.random() < 0.05
                if rec.fail:
                    last_fail = next_tick
                logic.on_alert_tick(next_tick)
                for now, stamp, frame in rec.frames[-1:]:
                    if frame.name == "NLOS_ALERT" and frame.signals["ALERT_LEVEL"] == "CLEAR" and now == next_tick:
                        assert next_tick - last_good_clear <= 0.3 and last_bad < last_good_clear
                        assert next_tick - last_fail >= 0.5
                next_tick = round(next_tick + 0.1, 9)
            rec.fail = False
            valid = rng.random() > 0.1
            faults = rng.choice([Fault.NONE] * 8 + [Fault.STAB_LOST, Fault.BACKGROUND_RESET])
            level = rng.choice(list(AlertLevel))
            d = det(t, level, valid=valid, faults=faults)
            if valid and not faults and level == AlertLevel.CLEAR:
                last_good_clear = t
            else:
                last_bad = t
            n = len(rec.frames)
            logic.on_detection(d, t)
            for now, stamp, frame in rec.frames[n:]:
                if frame.signals["ALERT_LEVEL"] == "CLEAR":
                    assert last_good_clear == t and t - last_fail >= 0.5


def test_a_lost_frame_never_hides_an_approach_but_clear_waits_for_the_hold(codec):
    """A send failure: NLOS_STATUS says FAULT_CAN_SEND for ``fault_hold_s``; meanwhile NLOS_ALERT says
    UNAVAILABLE instead of CLEAR (frames were lost), but an APPROACHING goes out at the next tick."""
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec, AlertConfig(fault_hold_s=0.5))
    for k in range(60):
        t = k / FPS
        rec.fail = k == 30  # the frame of the change to APPROACHING at 1.0 s is lost
        logic.on_detection(det(t, AlertLevel.APPROACHING if t >= 1.0 - 1e-9 else AlertLevel.CLEAR), t)
        rec.fail = False
        if k % 3 == 0:
            logic.on_alert_tick(t)
            logic.on_status_tick(t)
    levels = [(round(t, 3), a["ALERT_LEVEL"]) for t, a in rec.alerts()]
    assert [lv for t, lv in levels if t >= 1.0] == ["APPROACHING"] * 10  # the tick at 1.0 s already says it
    assert all(s["FAULT_CAN_SEND"] == 1 for t, s in rec.statuses() if 1.0 <= t < 1.5)
    assert all(s["FAULT_CAN_SEND"] == 0 for t, s in rec.statuses() if t < 1.0 or t >= 1.5 + 1e-9)
    rec2 = Recorder(codec)
    logic = CanAlertLogic(codec, rec2, AlertConfig(fault_hold_s=0.5))
    for k in range(60):  # the same with nothing there: CLEAR only once the hold is over
        t = k / FPS
        logic.on_detection(det(t), t)
        rec2.fail = k == 30  # the tick of 1.0 s is lost
        if k % 3 == 0:
            logic.on_alert_tick(t)
        rec2.fail = False
    after = [(round(t, 3), a["ALERT_LEVEL"]) for t, a in rec2.alerts() if t > 1.0]
    assert {lv for t, lv in after if t < 1.5} == {"UNAVAILABLE"} and after[-1][1] == "CLEAR"
    assert min(t for t, lv in after if lv == "CLEAR") == pytest.approx(1.5, abs=1 / FPS + 1e-6)


@pytest.mark.parametrize("fps", [25.0, 24.0, 30.0])
def test_every_frame_carries_the_stamp_of_the_camera_frame_it_reports(codec, fps):
    """The contract's replay log: each frame stamped with the drive time of its camera frame. At 25 fps
    the 100 ms ticks fall between frames: a tick reports (and is stamped with) the latest frame."""
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    frames, k, tick = [], 0, 0.1
    while k / fps < 3.0:
        t = k / fps
        while tick < t - 1e-9:  # the executor runs a tick due before the next frame's stamp first
            logic.on_alert_tick(tick)
            logic.on_status_tick(tick)
            tick = round(tick + 0.1, 9)
        logic.on_detection(det(t, AlertLevel.MOTION if 1.0 <= t < 2.0 else AlertLevel.CLEAR), t)
        frames.append(t)
        k += 1
    stamps = [t for _, t, _ in rec.frames]
    assert all(any(abs(t - f) < 1e-9 for f in frames) for t in stamps)
    assert stamps == sorted(stamps) and max(b - a for a, b in zip(stamps, stamps[1:])) <= 0.1 + 1 / fps + 1e-9


def test_frame_rate_after_an_outage_counts_the_frames_of_the_last_second(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec, AlertConfig(nominal_rate_hz=30.0))
    last = _feed(logic, 0.0, 3.0, 30.0)  # 3 s at 30 fps, then nothing for 1 s, then 30 fps again
    assert logic.frame_rate(last) == pytest.approx(30.0)
    _feed(logic, 4.0, 4.18, 30.0)  # 6 frames in the last second
    assert logic.frame_rate(4.167) == pytest.approx(6.0)
    _, status = rec.statuses()[-1]
    assert status["FRAME_RATE"] == pytest.approx(6.0, abs=0.5) and status["FAULT_RATE_LOW"] == 1
    _feed(logic, 4.2, 5.2, 30.0)  # the window is full again
    assert logic.frame_rate(5.167) == pytest.approx(30.0) and rec.statuses()[-1][1]["FAULT_RATE_LOW"] == 0


def test_status_of_a_silent_camera_does_not_repeat_the_last_frame(codec):
    rec = Recorder(codec)
    logic = CanAlertLogic(codec, rec)
    _feed(logic, 0.0, 2.0, 30.0)
    _, live = rec.statuses()[-1]
    assert live["STAB_STATE"] == "TRACKING" and live["PIXEL_COUNT"] > 0 and live["NOISE"] != "UNKNOWN"
    logic.on_status_tick(4.0)
    _, silent = rec.statuses()[-1]
    assert silent["FAULT_NO_FRAMES"] == 1 and silent["STAB_STATE"] == "LOST"
    assert silent["PIXEL_COUNT"] == 0 and silent["NOISE"] == "UNKNOWN" and silent["FRAME_RATE"] == 0
    assert logic.status(4.0).stab_state == StabState.LOST and logic.status(4.0).n_pixels == 0  # the topic alike


# ---------------------------------------------------------------- the node in the executor


def run_node(tmp_path: Path, detections: list[Detection], name: str = "can.log", **params) -> tuple[Path, list]:
    """Run can_alert in the deterministic executor on ``detections``; its log and nlos/can_status."""
    log = tmp_path / name
    ex = DeterministicExecutor()
    ex.add_node(CanAlert(params={"can_log": str(log), "channel": f"test-{tmp_path.name}", **params}))
    statuses: list[CanStatus] = []
    ex.subscribe("nlos/can_status", statuses.append)
    for d in detections:
        ex.publish("nlos/detection", d)
    ex.stop()
    return log, statuses


def drive(seconds: float, level_at=lambda t: AlertLevel.CLEAR, skip=lambda t: False) -> list[Detection]:
    out = []
    for k in range(round(seconds * FPS)):
        t = k / FPS
        if not skip(t):
            out.append(det(t, level_at(t)))
    return out


def test_periodic_rate_holds_over_drive_time(tmp_path):
    changes = [6.0, 9.0, 12.5]  # three level changes inside the counted span

    def level_at(t: float) -> AlertLevel:
        return [AlertLevel.CLEAR, AlertLevel.MOTION, AlertLevel.APPROACHING, AlertLevel.CLEAR][
            sum(t >= c - 1e-9 for c in changes)]

    log, statuses = run_node(tmp_path, drive(20.0, level_at))
    alerts = decode_log(log, "NLOS_ALERT")
    status = decode_log(log, "NLOS_STATUS")
    in_span = [t for t, _ in alerts if 5.0 - 1e-6 <= t < 15.0 - 1e-6]
    assert len(in_span) == 100 + len(changes)  # 10 Hz + one immediate frame per change
    assert len([t for t, _ in status if 5.0 - 1e-6 <= t < 15.0 - 1e-6]) == 50  # 5 Hz
    times = [t for t, _ in alerts]
    assert times[0] == 0.0 and max(b - a for a, b in zip(times, times[1:])) <= 0.1 + 1e-6
    # immediate frames carry the stamp of the camera frame whose detection changed the level
    firsts = {}
    for t, sig in alerts:
        firsts.setdefault(sig["ALERT_LEVEL"], t)
    assert firsts["MOTION"] == pytest.approx(6.0, abs=1e-6) and firsts["APPROACHING"] == pytest.approx(9.0, abs=1e-6)
    # nlos/can_status at the alert rate (the topic table's 10 Hz)
    assert len([s for s in statuses if 5.0 - 1e-6 <= s.stamp < 15.0 - 1e-6]) == 100


def test_camera_dropout_keeps_the_heartbeat_and_says_unavailable(tmp_path):
    log, statuses = run_node(tmp_path, drive(10.0, skip=lambda t: 4.0 <= t < 6.0))
    alerts = decode_log(log, "NLOS_ALERT")
    times = [t for t, _ in alerts]
    # no heartbeat gap: the ticks carry their camera frame's stamp (at most a frame before the tick) while
    # frames come, and the tick time once the camera is silent
    assert max(b - a for a, b in zip(times, times[1:])) <= 0.1 + 1 / FPS + 1e-6
    during = {sig["ALERT_LEVEL"] for t, sig in alerts if 4.15 < t < 6.0}
    assert during == {"UNAVAILABLE"}  # the last frame's CLEAR stood 0.2 s at most (the default timeout)
    # at 6.0 the frame of 6.0 says CLEAR at once; the tick due at 6.0 waits for that frame and says it too
    assert [sig["ALERT_LEVEL"] for t, sig in alerts if abs(t - 6.0) < 1e-6] == ["CLEAR", "CLEAR"]
    assert [sig["ALERT_LEVEL"] for t, sig in alerts if 5.85 < t < 6.0] == ["UNAVAILABLE"]
    assert {sig["ALERT_LEVEL"] for t, sig in alerts if t > 6.0 + 1e-6} == {"CLEAR"}
    assert any(s.faults & Fault.NO_FRAMES for s in statuses if 4.3 < s.stamp < 6.0)
    assert any(sig["FAULT_NO_FRAMES"] for t, sig in decode_log(log, "NLOS_STATUS") if 4.3 < t < 6.0)


@pytest.mark.parametrize("case", ["3 fps", "dropout"])
def test_the_logs_heartbeat_stays_within_a_consumers_timeout_window(tmp_path, case, capsys):
    """A periodic frame took its camera frame's stamp when that frame came within the last whole cycle, so
    two consecutive frames could be stamped up to two cycles apart, and `listen --log` (a window of 1.5
    cycles) reported timeouts in a log sent on every tick: a 3 fps drive, a 30 fps one across a dropout.
    Within half a cycle the gaps stay under 1.5 cycles; at 30 fps every stamp is still a frame's."""
    from vehicle_nlos import cli

    if case == "3 fps":
        dets = [Detection(stamp=k / 3, seq=k, level=AlertLevel.CLEAR, n_pixels=50000, noise=1.4,
                          stab_state=StabState.TRACKING) for k in range(15)]
    else:
        dets = drive(6.0, skip=lambda t: 2.0 <= t < 3.03)
    log, _ = run_node(tmp_path, dets)
    times = [t for t, _ in decode_log(log, "NLOS_ALERT")]
    assert max(b - a for a, b in zip(times, times[1:])) < 0.15
    assert cli.main(["listen", "--log", str(log)]) == 0, capsys.readouterr().out
    if case == "dropout":
        stamps = {d.stamp for d in dets}
        assert all(any(abs(t - f) < 1e-6 for f in stamps) for t in times if t < 2.0 or t > 3.2)  # log: 1 us


def test_two_replays_write_byte_identical_logs(tmp_path):
    dets = drive(5.0, lambda t: AlertLevel.APPROACHING if 2.0 <= t < 3.0 else AlertLevel.CLEAR)
    a, _ = run_node(tmp_path, dets, "a.log")
    b, _ = run_node(tmp_path, dets, "b.log")
    assert a.read_bytes() == b.read_bytes() and a.stat().st_size > 0
    first = next(iter(read_log(a)))
    assert first.timestamp == 0.0 and not first.is_rx


def test_a_can_log_that_cannot_be_finished_still_closes_the_bus(tmp_path, monkeypatch, caplog):
    """A full disk fails the log's last flush at stop: the error escaped on_stop (a traceback in the log) and
    the bus was left open; now it is one line and the bus is shut down."""
    import errno
    import logging

    from vehicle_nlos.can.bus import ResilientSender

    closed = []
    real_close = ResilientSender.close

    def close(self) -> None:
        closed.append(1)
        real_close(self)

    monkeypatch.setattr(ResilientSender, "close", close)
    ex = DeterministicExecutor()
    node = ex.add_node(CanAlert(params={"channel": f"stop-{tmp_path.name}", "can_log": str(tmp_path / "c.log")}))
    ex.publish("nlos/detection", det(0.0))

    def full() -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(node.writer, "stop", full)
    with caplog.at_level(logging.ERROR):
        ex.stop()
    assert closed == [1]
    said = [r for r in caplog.records if "cannot finish the CAN log" in r.getMessage()]
    assert len(said) == 1 and "No space left on device" in said[0].getMessage() and not said[0].exc_info


def test_node_survives_a_full_receive_queue_and_reports_it(tmp_path):
    """A real python-can failure: a consumer's bounded queue is full, so send() raises
    CanOperationError; the node keeps going, reports it, and recovers when it drains."""
    channel = f"full-{tmp_path.name}"
    consumer = can.Bus(interface="virtual", channel=channel, rx_queue_size=20)
    ex = DeterministicExecutor()
    ex.add_node(CanAlert(params={"channel": channel, "can_log": str(tmp_path / "full.log"), "send_timeout_s": 0.0}))
    statuses: list[CanStatus] = []
    ex.subscribe("nlos/can_status", statuses.append)
    received = []
    for d in drive(6.0):
        if d.stamp >= 3.0:  # the consumer starts reading again
            while (m := consumer.recv(timeout=0)) is not None:
                received.append(m)
        ex.publish("nlos/detection", d)
    ex.stop()
    while (m := consumer.recv(timeout=0)) is not None:
        received.append(m)
    consumer.shutdown()
    failing = [s for s in statuses if s.stamp < 3.0 and s.send_errors > 0]
    assert failing and failing[0].faults & Fault.CAN_SEND and failing[0].level == AlertLevel.UNAVAILABLE
    last = statuses[-1]  # recovered (the sender retries within its 1 s maximum back-off)
    assert last.level == AlertLevel.CLEAR and not last.faults
    assert last.send_errors == next(s for s in statuses if s.stamp >= 5.0).send_errors >= failing[-1].send_errors
    logged = list(read_log(tmp_path / "full.log"))
    assert len(logged) == len(received) == last.frames_sent  # the log holds exactly what went out
    alerts = decode_log(tmp_path / "full.log")
    after = [sig["ALERT_LEVEL"] for t, sig in alerts if t >= 3.0]
    assert after[0] == "UNAVAILABLE" and after[-1] == "CLEAR"


def test_node_parameter_errors_are_clear(tmp_path):
    ex = DeterministicExecutor()
    ex.add_node(CanAlert(params={"can_log": str(tmp_path / "x.txt")}))
    with pytest.raises(ConfigError, match="can_log.*\\.log"):
        ex.start()
    with pytest.raises(ParameterError, match="interface.*socketcan"):
        CanAlert(params={"interface": "no_such_interface"})
    ex = DeterministicExecutor()  # a real interface whose device is missing is survived, not fatal
    node = ex.add_node(CanAlert(params={"interface": "socketcan", "channel": "nlos_missing0"}))
    statuses: list[CanStatus] = []
    ex.subscribe("nlos/can_status", statuses.append)
    for d in drive(1.0):
        ex.publish("nlos/detection", d)
    ex.stop()
    assert statuses and all(s.level == AlertLevel.UNAVAILABLE and s.faults & Fault.CAN_SEND for s in statuses)
    assert node.sender.stats.sent == 0 and node.sender.stats.failed > 0


def test_parameter_file_matches_the_node():
    path = Path(__file__).resolve().parents[1] / "launch" / "params" / "can_alert.yaml"
    values = load_param_file(path)["can_alert"]
    assert set(values) == set(CanAlert.PARAMS)
    node = CanAlert(params=values)  # validated like a launch would
    assert node.param("interface") == "virtual" and node.param("can_log") == ""


def test_a_respawned_sender_goes_on_with_the_can_log(tmp_path, monkeypatch):
    """can_alert raising once and respawned (as vehicle.launch.yaml does) reopened its log and
    wrote over what the first instance had sent; a new run still starts a new log."""
    calls = {"n": 0}
    original = CanAlert.on_detection

    def flaky(self, msg):
        calls["n"] += 1
        if calls["n"] == 40:
            raise RuntimeError("test crash")
        original(self, msg)

    monkeypatch.setattr(CanAlert, "on_detection", flaky)
    log = tmp_path / "respawn.log"
    ex = DeterministicExecutor()
    ex.add_node(CanAlert(params={"can_log": str(log), "channel": f"respawn-{tmp_path.name}"}), respawn=True)
    for d in drive(3.0):
        ex.publish("nlos/detection", d)
    ex.stop()
    times = [t for t, _ in decode_log(log, "NLOS_ALERT")]
    assert times[0] == 0.0 and times[-1] > 2.8 and max(b - a for a, b in zip(times, times[1:])) <= 0.2
    again, _ = run_node(tmp_path, drive(1.0), "respawn.log")  # another run: a fresh log
    assert [t for t, _ in decode_log(again, "NLOS_ALERT")][-1] < 1.0
