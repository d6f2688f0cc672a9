"""evaluate.py on small candump -L logs written here with the product's DBC codec."""

from __future__ import annotations

import math

import can
import pytest

from vehicle_nlos import evaluate
from vehicle_nlos.can.codec import Codec, next_counter
from vehicle_nlos.drive import Truth
from vehicle_nlos.errors import ConfigError

FPS = 10.0


def _truth(frames: int, people: list[dict]) -> Truth:
    return Truth(fps=FPS, frames=frames, people=people)


def _walker(frames: int, t_emerge: float | None, start_bearing: float = 80.0, rate: float = -10.0) -> dict:
    rows = [{"t": k / FPS, "x": 0.0, "y": 0.0, "bearing": start_bearing + rate * k / FPS, "dist": 5.0,
             "los": t_emerge is not None and k / FPS >= t_emerge} for k in range(frames)]
    return {"t_emerge": t_emerge, "rows": rows}


def _write_log(path, frames: list[tuple[float, str, float]], corrupt: set[int] = frozenset()) -> None:
    """frames: (t, level name, bearing); indices in ``corrupt`` get a flipped payload bit."""
    codec = Codec()
    writer = can.CanutilsLogWriter(str(path), channel="vcan0")
    counter = 0
    for i, (t, level, bearing) in enumerate(frames):
        data = bytearray(codec.encode("NLOS_ALERT", {"ALERT_LEVEL": level, "BEARING": bearing,
                                                     "BEARING_RATE": -5.0, "CONFIDENCE": 80.0}, counter))
        if i in corrupt:
            data[3] ^= 0x04
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=codec.frame_id("NLOS_ALERT"),
                                               is_extended_id=False, data=bytes(data)))
        # a status frame in between must be ignored by the alert decoding
        writer.on_message_received(can.Message(timestamp=t + 0.01, arbitration_id=codec.frame_id("NLOS_STATUS"),
                                               is_extended_id=False, data=bytes(8)))
        counter = next_counter(counter)
    writer.stop()


def test_approaching_drive_lead_time_bearing_error_gap_and_unavailable(tmp_path):
    log = tmp_path / "drive.log"
    # 0.0-0.9 UNAVAILABLE, 1.0-2.9 CLEAR, 3.0-3.9 MOTION, 4.0-... APPROACHING; person emerges at 5.5 s
    frames = []
    for k in range(60):
        t = k / 10.0
        level = "UNAVAILABLE" if t < 1.0 else "CLEAR" if t < 3.0 else "MOTION" if t < 4.0 else "APPROACHING"
        frames.append((t, level, 42.0 if level == "APPROACHING" else 0.0))
    _write_log(log, frames)
    alerts = evaluate.read_alerts(log)
    assert len(alerts) == 60 and all(a.crc_ok for a in alerts)
    truth = _truth(60, [_walker(60, t_emerge=5.5)])
    s = evaluate.score_drive(alerts, truth, "approach")
    assert s.approaching and s.t_emerge == 5.5
    assert s.t_first_approach == pytest.approx(4.0)
    assert s.lead_s == pytest.approx(1.5)
    # truth bearing at 4.0 s is 80 - 10 * 4.0 = 40 deg; the alert says 42
    assert s.bearing_error_deg == pytest.approx(2.0, abs=0.01)
    assert s.max_gap_s == pytest.approx(0.1)
    assert s.frac_unavailable == pytest.approx(1.0 / 5.9)
    assert s.detected_in_time and s.success
    assert s.false_alerts_per_min is None


def test_negative_drive_counts_episodes_and_a_corrupt_frame_is_a_gap(tmp_path):
    log = tmp_path / "neg.log"
    frames = []
    for k in range(61):
        t = k / 10.0
        level = "APPROACHING" if 2.0 <= t < 2.5 or 4.0 <= t < 4.2 else "CLEAR"
        frames.append((t, level, 30.0))
    # frames 30..32 corrupt: a consumer loses them, so the gap from 2.9 to 3.3 s is 0.4 s
    _write_log(log, frames, corrupt={30, 31, 32})
    alerts = evaluate.read_alerts(log)
    truth = _truth(61, [{"t_emerge": None, "rows": _walker(61, None)["rows"]}])
    s = evaluate.score_drive(alerts, truth, "neg")
    assert not s.approaching and s.rejected == 3
    assert s.approach_episodes == 2 and s.approaching_frames == 7
    assert s.false_alerts_per_min == pytest.approx(2 / (6.0 / 60.0))
    assert s.max_gap_s == pytest.approx(0.4)
    assert not s.clean and not s.success


def test_silence_at_the_end_and_a_late_alert(tmp_path):
    log = tmp_path / "late.log"
    frames = [(k / 10.0, "CLEAR" if k < 30 else "APPROACHING", 5.0) for k in range(40)]
    _write_log(log, frames)
    truth = _truth(80, [_walker(80, t_emerge=2.8)])  # drive lasts to 7.9 s; log stops at 3.9 s
    s = evaluate.score_drive(evaluate.read_alerts(log), truth, "late")
    assert s.lead_s == pytest.approx(-0.2)
    assert not s.detected_in_time
    assert s.max_gap_s == pytest.approx(4.0)


def test_summary_figures(tmp_path):
    def score(name, approaching, lead, err, episodes, gap):
        return evaluate.DriveScore(name=name, approaching=approaching, duration_s=30.0, t_emerge=5.0 if approaching else None,
                                   t_first_approach=None, lead_s=lead, bearing_error_deg=err,
                                   approach_episodes=episodes, approaching_frames=episodes * 10,
                                   false_alerts_per_min=None, max_gap_s=gap, frac_unavailable=0.1, frames=300, rejected=0)
    scores = [score("a", True, 2.5, 1.0, 1, 0.1), score("b", True, 0.3, 3.0, 1, 0.1), score("c", True, None, None, 0, 0.1),
              score("n1", False, None, None, 0, 0.1), score("n2", False, None, None, 1, 0.15)]
    s = evaluate.summarize(scores)
    assert (s.approaching_in_time, s.approaching_total) == (1, 3)
    assert s.median_lead_s == pytest.approx(1.4)
    assert s.median_lead_all_s == pytest.approx(0.3)  # the never-flagged c counts below every lead
    more_missed = scores + [score("d", True, None, None, 0, 0.1)]
    assert evaluate.summarize(more_missed).median_lead_all_s is None  # the median is a drive never flagged
    assert (s.negatives_clean, s.negatives_total) == (1, 2)
    assert s.false_alerts_per_min == pytest.approx(1.0)
    assert s.median_bearing_error_deg == pytest.approx(2.0) and s.max_bearing_error_deg == 3.0
    assert s.max_gap_s == 0.15 and math.isclose(s.mean_frac_unavailable, 0.1)


def test_unreadable_log_is_one_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="missing.log"):
        evaluate.read_alerts(tmp_path / "missing.log")


def test_expect_key_decides_the_kind(tmp_path):
    log = tmp_path / "x.log"
    _write_log(log, [(k / 10.0, "CLEAR", 0.0) for k in range(20)])
    truth_file = tmp_path / "truth.json"
    truth_file.write_text('{"fps": 10, "frames": 20, "people": [], "expect": "negative"}')
    assert evaluate.load_expect(truth_file) == "negative"
    assert evaluate.load_expect(tmp_path / "none.json") is None
    walker = _truth(20, [_walker(20, t_emerge=1.5)])
    alerts = evaluate.read_alerts(log)
    assert evaluate.score_drive(alerts, walker).approaching
    s = evaluate.score_drive(alerts, walker, expect="negative")  # e.g. a person who is visible all along
    assert not s.approaching and s.clean and s.false_alerts_per_min == 0.0


def test_limits_hold_to_the_logs_microsecond_and_a_stuck_sender_is_not_a_heartbeat(tmp_path):
    """An exact 0.5 s lead and an exact 0.2 s gap pass though float subtraction misses them by an ulp
    (4.1 - 3.6 = 0.49999999999999956); frames that repeat their COUNTER (a stuck sender) are dropped
    like a consumer drops them, so they neither fill a gap nor raise an alert."""
    assert 4.1 - 3.6 < 0.5 and 1.1 - 0.9 > 0.2  # the float facts the test rests on
    log = tmp_path / "edges.log"
    frames = [(0.0, "CLEAR", 0.0), (0.2, "CLEAR", 0.0), (0.3, "CLEAR", 0.0), (0.4, "CLEAR", 0.0), (0.5, "CLEAR", 0.0),
              (0.7, "CLEAR", 0.0), (0.9, "CLEAR", 0.0), (1.1, "CLEAR", 0.0), (1.3, "CLEAR", 0.0), (1.5, "CLEAR", 0.0),
              (1.7, "CLEAR", 0.0), (1.9, "CLEAR", 0.0), (2.1, "CLEAR", 0.0), (2.3, "CLEAR", 0.0), (2.5, "CLEAR", 0.0),
              (2.7, "CLEAR", 0.0), (2.9, "CLEAR", 0.0), (3.1, "CLEAR", 0.0), (3.3, "CLEAR", 0.0), (3.5, "CLEAR", 0.0),
              (3.6, "APPROACHING", 40.0), (3.8, "APPROACHING", 40.0), (4.0, "APPROACHING", 40.0)]
    _write_log(log, frames)
    truth = _truth(41, [_walker(41, t_emerge=4.1)])
    s = evaluate.score_drive(evaluate.read_alerts(log), truth, "edges")
    assert s.lead_s < evaluate.LEAD_OK_S and s.detected_in_time
    assert s.max_gap_s > evaluate.MAX_GAP_S and s.success

    stuck = tmp_path / "stuck.log"
    codec = Codec()
    writer = can.CanutilsLogWriter(str(stuck), channel="vcan0")
    for k in range(30):  # one good frame at 0.0 s, then the same bytes (COUNTER 0) every 0.1 s
        data = codec.encode("NLOS_ALERT", {"ALERT_LEVEL": "CLEAR" if k == 0 else "APPROACHING", "BEARING": 10.0,
                                           "BEARING_RATE": -5.0, "CONFIDENCE": 80.0}, 0)
        writer.on_message_received(can.Message(timestamp=k / 10.0, arbitration_id=codec.frame_id("NLOS_ALERT"),
                                               is_extended_id=False, data=data))
    writer.stop()
    alerts = evaluate.read_alerts(stuck)
    assert [a.received for a in alerts] == [True] + [False] * 29 and all(a.crc_ok for a in alerts)
    s = evaluate.score_drive(alerts, _truth(30, [_walker(30, t_emerge=2.5)]), "stuck")
    assert s.rejected == 29 and s.max_gap_s == pytest.approx(2.9) and s.t_first_approach is None


def test_bearing_error_uses_the_alerts_own_frame_at_30_fps():
    """candump -L rounds stamps to 1 us: frame 205 of a 30 fps drive is logged at 6.833333 s."""
    rows = [{"t": k / 30.0, "x": 0.0, "y": 0.0, "bearing": float(k), "dist": 5.0, "los": False}
            for k in range(300)]
    person = {"t_emerge": None, "rows": rows}
    for k in range(300):
        assert evaluate._true_bearing(person, float(f"{k / 30.0:.6f}"), 30.0) == float(k)
