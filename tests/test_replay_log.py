"""replay_log: a replay's decisions kept without memory that grows with the drive."""

from __future__ import annotations

import csv
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from vehicle_nlos import msgs
from vehicle_nlos.replay_log import ReplayLog

BINS = np.linspace(1.0, 89.0, 45)
LEVELS = (msgs.AlertLevel.UNAVAILABLE, msgs.AlertLevel.CLEAR, msgs.AlertLevel.MOTION)


def _profile(k: int, valid: bool = True, bins: int = 45) -> msgs.BearingProfile:
    rng = np.random.default_rng(k)
    return msgs.BearingProfile(stamp=k / 30, seq=k, valid=valid, bearings_deg=BINS[:bins], x=rng.normal(size=bins),
                               std=rng.uniform(0.1, 1.0, bins), posterior_std=np.ones(bins))


def _detection(k: int, level: msgs.AlertLevel) -> msgs.Detection:
    return msgs.Detection(stamp=k / 30, seq=k, valid=True, level=level, bearing_deg=float(k % 90),
                          confidence=0.5, faults=msgs.Fault.STARTUP if level == msgs.AlertLevel.UNAVAILABLE
                          else msgs.Fault.NONE)


def test_the_table_and_the_csv_are_the_messages(tmp_path: Path) -> None:
    log = ReplayLog(tmp_path, tmp_path / "alerts.partial.csv")
    levels = [LEVELS[min(k // 4, 2)] for k in range(12)]
    for k in range(12):
        log.profile(_profile(k, valid=k != 5))
        if k != 7:  # a frame without a detection is UNAVAILABLE in the table
            log.detection(_detection(k, levels[k]))
    log.detection(_detection(3, msgs.AlertLevel.MOTION))  # a repeated frame number: the last detection counts
    log.close_csv()
    table = log.table()
    assert table is not None
    assert np.array_equal(table.t, np.arange(12) / 30) and np.array_equal(table.bearings_deg, BINS)
    x = np.stack([_profile(k).x for k in range(12)])
    x[5] = np.nan
    assert np.array_equal(table.x, x, equal_nan=True)
    assert np.array_equal(table.std, np.stack([_profile(k).std for k in range(12)]))
    assert table.valid.tolist() == [k != 5 for k in range(12)]
    want = [int(lv) for lv in levels]
    want[7], want[3] = int(msgs.AlertLevel.UNAVAILABLE), int(msgs.AlertLevel.MOTION)
    assert table.level.tolist() == want
    assert [(a.t, a.level) for a in log.alerts] == [(0.0, LEVELS[0]), (4 / 30, LEVELS[1]), (8 / 30, LEVELS[2])]
    assert (log.decided, log.unavailable, log.detections, log.profiles) == (12, 4, None, None)
    with (tmp_path / "alerts.partial.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["seq"]) for r in rows] == [k for k in range(12) if k != 7] + [3]
    assert rows[0]["fault_names"] == "STARTUP" and rows[0]["bearing_deg"] == "" and rows[-1]["bearing_deg"] == "3.00"
    log.close()
    assert [p.name for p in tmp_path.iterdir()] == ["alerts.partial.csv"]  # the spill files are gone


def test_without_an_output_folder_only_the_summary_is_kept(tmp_path: Path) -> None:
    log = ReplayLog()
    for k in range(5):
        log.profile(_profile(k))
        log.detection(_detection(k, msgs.AlertLevel.CLEAR))
    assert log.table() is None and log.decided == 5 and len(log.alerts) == 1
    kept = ReplayLog(keep_messages=True)
    kept.profile(_profile(0))
    kept.detection(_detection(0, msgs.AlertLevel.CLEAR))
    assert [p.seq for p in kept.profiles] == [0] and [d.seq for d in kept.detections] == [0]


def test_a_change_of_bearing_bins_within_a_run_is_an_error(tmp_path: Path) -> None:
    log = ReplayLog(tmp_path)
    log.profile(_profile(0))
    with pytest.raises(ValueError, match="frame 1 has 30 float64 values, the first had 45"):
        log.profile(_profile(1, bins=30))
    log.close()


def test_memory_does_not_grow_with_the_frames(tmp_path: Path) -> None:
    """Python-heap growth (tracemalloc: numpy's buffers too) per frame from frame 1000 to 6000, with an output
    folder: the small per-frame arrays only (26 bytes a frame), not the messages (~2.5 KB a frame kept)."""
    def feed(log: ReplayLog, start: int, stop: int) -> None:
        for k in range(start, stop):  # new messages each frame, as a graph publishes them
            log.profile(_profile(k % 50))
            log.detection(_detection(k, msgs.AlertLevel.CLEAR))

    per_frame = {}
    for keep in (False, True):
        (tmp_path / str(keep)).mkdir()
        log = ReplayLog(tmp_path / str(keep), keep_messages=keep)
        feed(log, 0, 1000)
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        feed(log, 1000, 6000)
        per_frame[keep] = (tracemalloc.get_traced_memory()[0] - before) / 5000
        tracemalloc.stop()
        log.close()
    assert per_frame[False] < 64, per_frame
    assert per_frame[True] > 1000, per_frame  # the measure sees kept messages
