"""bench/detection.py's result column: an approaching drive that fails says how (late, after the
emergence, never flagged, a heartbeat gap), where it printed MISSED for each."""

from __future__ import annotations

import importlib.util
import types
from pathlib import Path

import pytest

from vehicle_nlos import evaluate

BENCH = Path(__file__).resolve().parents[1] / "bench" / "detection.py"


@pytest.fixture(scope="module")
def bench() -> types.ModuleType:
    spec = importlib.util.spec_from_file_location("bench_detection", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _score(name: str, *, lead: float | None, approaching: bool = True, gap: float = 0.1, bearing: float = 1.0,
           approaching_frames: int = 0) -> evaluate.DriveScore:
    t_emerge = 5.0 if approaching else None
    return evaluate.DriveScore(
        name=name, approaching=approaching, duration_s=10.0, t_emerge=t_emerge,
        t_first_approach=None if lead is None else 5.0 - lead, lead_s=lead,
        bearing_error_deg=None if lead is None else bearing, approach_episodes=int(approaching_frames > 0),
        approaching_frames=approaching_frames if not approaching else int(lead is not None),
        false_alerts_per_min=None if approaching else 6.0 * (approaching_frames > 0), max_gap_s=gap,
        frac_unavailable=0.1, frames=100, rejected=0)


CASES = [
    ("ok", _score("ok", lead=2.0), "ok"),
    ("short", _score("short", lead=0.7), "in time (spec), short of target"),
    ("late", _score("late", lead=0.47), "late (lead 0.47 s < 0.5)"),
    ("just_late", _score("just_late", lead=0.496), "late (lead 0.496 s < 0.5)"),
    ("after", _score("after", lead=-1.7), "after emergence (1.70 s after)"),
    ("never", _score("never", lead=None), "MISSED (never)"),
    ("gap", _score("gap", lead=2.0, gap=0.35), "in time, but a heartbeat GAP of 0.350 s"),
    ("clean", _score("clean", lead=None, approaching=False), "clean"),
    ("false", _score("false", lead=None, approaching=False, approaching_frames=3), "FALSE ALERT"),
]


@pytest.mark.parametrize(("name", "score", "label"), CASES, ids=[c[0] for c in CASES])
def test_each_kind_of_result_has_its_own_label(bench: types.ModuleType, name: str, score: evaluate.DriveScore,
                                               label: str) -> None:
    assert bench.verdict(score) == label


def test_the_printed_table_labels_each_drive_and_keeps_the_summary(bench: types.ModuleType, monkeypatch,
                                                                   tmp_path: Path, capsys) -> None:
    """Through main(), with the replays and their scores stubbed: the rows' result column, and the
    summary's figures as before (in time: ok, short and the one with a gap, by lead alone; a late drive is not)."""
    scores = {c[0]: c[1] for c in CASES}
    paths = [tmp_path / name / "drive.yaml" for name in scores]
    monkeypatch.setattr(bench, "drives", lambda args: paths)
    monkeypatch.setattr(bench, "replay", lambda path, can_log, params: types.SimpleNamespace(wall_s=1.0))
    monkeypatch.setattr(bench, "load_truth", lambda path: types.SimpleNamespace(frames=300, fps=30.0))
    monkeypatch.setattr(evaluate, "read_alerts", lambda log: [])
    monkeypatch.setattr(evaluate, "load_expect", lambda path: None)
    monkeypatch.setattr(evaluate, "score_drive", lambda alerts, truth, name, expect: scores[name])
    assert bench.main(["--keep", str(tmp_path / "logs")]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line for line in out.splitlines() if line.split() and line.split()[0] in scores}
    for name, _, label in CASES:
        assert rows[name].endswith("  " + label), rows[name]
    assert "MISSED" not in out.replace("MISSED (never)", "")
    assert "approaching drives detected in time (lead >= 0.5 s): 3/7" in out
