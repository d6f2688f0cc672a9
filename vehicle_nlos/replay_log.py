"""What a replay keeps of its decisions while it runs, in memory that does not grow with the drive.

The replay summary needs the alert changes and two counts; ``--out`` needs every frame's detection
(``alerts.csv``) and bearing profile (``profiles.npz``, ``spacetime.png``). Holding each frame's
`msgs.Detection` and `msgs.BearingProfile` until the end, as the replay first did, took ~2.7 KB a
frame: ~290 MB for an hour of drive at 30 fps, and +14% of the process between minute 1 and minute 10
of a looped 960x540 drive (issue 8 asks for memory flat within 10%). `ReplayLog` instead writes
``alerts.csv`` row by row as the run goes, and spills each profile's values to unlinked temporary
files in the output folder, which the outputs read back memory-mapped at the end (`ProfileTable`).
What stays in memory is ~26 bytes a frame (stamps, sequence numbers, levels: ~3 MB an hour).
"""

from __future__ import annotations

import csv
import tempfile
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from vehicle_nlos import msgs

CSV_HEADER = ["t", "seq", "level", "bearing_deg", "bearing_rate_dps", "confidence", "snr", "faults", "fault_names"]


@dataclass(slots=True)
class Alert:
    """A change of the alert level, at drive time ``t``."""

    t: float
    level: msgs.AlertLevel
    bearing_deg: float
    confidence: float


def alerts_csv_row(d: msgs.Detection) -> list[object]:
    """One frame's row of ``alerts.csv``: drive time (as the CAN log writes it), level, the tracked
    target, faults. The target's bearing and rate are empty cells unless the level is MOTION or
    APPROACHING: bearing 0 is a real bearing (just behind the wall edge), not "no target". ``faults``
    is the bitmask of NLOS_STATUS, ``fault_names`` the same by name."""
    seen = d.level in msgs.TARGET_LEVELS
    return [f"{d.stamp:.6f}", d.seq, d.level.name, f"{d.bearing_deg:.2f}" if seen else "",
            f"{d.bearing_rate_dps:.2f}" if seen else "", f"{d.confidence:.3f}", f"{d.snr:.2f}",
            int(d.faults), "|".join(msgs.flag_names(msgs.Fault(int(d.faults))))]


@dataclass(slots=True)
class ProfileTable:
    """Every bearing profile of a run as arrays, frame by frame (``x`` NaN where a profile is invalid;
    ``level`` the frame's detection, UNAVAILABLE for a frame without one). ``x`` and ``std`` are
    memory-mapped from the spill files: read them, do not keep them past the log's ``close``."""

    t: np.ndarray
    bearings_deg: np.ndarray
    x: np.ndarray
    std: np.ndarray
    valid: np.ndarray
    level: np.ndarray


class _Spill:
    """Rows of one float vector per frame, appended to an unlinked temporary file."""

    def __init__(self, folder: Path, name: str) -> None:
        self.file: IO[bytes] = tempfile.TemporaryFile(dir=folder, prefix=f".{name}.", suffix=".partial")
        self.dtype: np.dtype | None = None
        self.width = 0
        self.rows = 0

    def append(self, row: np.ndarray, what: str) -> None:
        row = np.ascontiguousarray(row)
        if self.dtype is None:
            self.dtype, self.width = row.dtype, row.size
        if row.dtype != self.dtype or row.size != self.width:
            raise ValueError(f"{what}: frame {self.rows} has {row.size} {row.dtype} values, the first had "
                             f"{self.width} {self.dtype} (the bearing bins cannot change within a run)")
        self.file.write(row.tobytes())
        self.rows += 1

    def array(self) -> np.ndarray:
        self.file.flush()
        if not self.rows or not self.width:
            return np.zeros((self.rows, self.width), self.dtype or np.float64)
        return np.memmap(self.file, dtype=self.dtype, mode="r", shape=(self.rows, self.width))

    def close(self) -> None:
        self.file.close()


class ReplayLog:
    """Observes a replay's ``/nlos/detection`` and ``/nlos/profile`` (module doc).

    ``out_dir``: write ``alerts.csv`` there (at ``csv_path``, the run's partial name until it is
    renamed) and spill the profiles for `table`; None keeps only the summary. ``keep_messages`` also
    keeps every message in ``detections`` / ``profiles`` (memory grows with the drive: for tests and
    benches that look at them), else those are None."""

    def __init__(self, out_dir: Path | None = None, csv_path: Path | None = None, *,
                 keep_messages: bool = False) -> None:
        self.alerts: list[Alert] = []
        self.decided = 0  # detections seen
        self.unavailable = 0
        self.detections: list[msgs.Detection] | None = [] if keep_messages else None
        self.profiles: list[msgs.BearingProfile] | None = [] if keep_messages else None
        self._csv_file: IO[str] | None = None
        self._csv: Any = None
        self._x: _Spill | None = None
        self._std: _Spill | None = None
        self._bearings: np.ndarray | None = None
        self._det_seq, self._det_level = array("q"), array("b")
        self._t, self._seq, self._valid = array("d"), array("q"), array("B")
        if out_dir is not None:
            self._csv_file = (csv_path or out_dir / "alerts.csv").open("w", newline="")
            self._csv = csv.writer(self._csv_file)
            self._csv.writerow(CSV_HEADER)
            self._x, self._std = _Spill(out_dir, "x"), _Spill(out_dir, "std")

    def attach(self, executor: Any) -> None:
        """Subscribe to the executor's detections and profiles (as an outside observer)."""
        executor.subscribe("/nlos/detection", self.detection)
        executor.subscribe("/nlos/profile", self.profile)

    def detection(self, d: msgs.Detection) -> None:
        self.decided += 1
        self.unavailable += d.level == msgs.AlertLevel.UNAVAILABLE
        if not self.alerts or self.alerts[-1].level != d.level:
            self.alerts.append(Alert(d.stamp, d.level, d.bearing_deg, d.confidence))
        if self.detections is not None:
            self.detections.append(d)
        if self._csv is not None:
            self._csv.writerow(alerts_csv_row(d))
            self._det_seq.append(d.seq)
            self._det_level.append(int(d.level))

    def profile(self, p: msgs.BearingProfile) -> None:
        if self.profiles is not None:
            self.profiles.append(p)
        if self._x is None or self._std is None:
            return
        if self._bearings is None:
            self._bearings = np.array(p.bearings_deg, copy=True)
        self._x.append(np.where(p.valid, p.x, np.nan), "profile x")
        self._std.append(p.std, "profile std")
        self._t.append(p.stamp)
        self._seq.append(p.seq)
        self._valid.append(bool(p.valid))

    def close_csv(self) -> None:
        """Finish ``alerts.csv`` (before the run's partial name is renamed)."""
        if self._csv_file is not None:
            self._csv_file.close()
            self._csv = self._csv_file = None

    def table(self) -> ProfileTable | None:
        """The spilled profiles, or None when there were none (or no output folder)."""
        if self._x is None or self._std is None or self._bearings is None:
            return None
        seq = np.frombuffer(self._seq, np.int64)
        det_seq = np.frombuffer(self._det_seq, np.int64)
        level = np.full(len(seq), int(msgs.AlertLevel.UNAVAILABLE), np.int64)
        if len(det_seq):  # the frame's detection, the last one where a sequence number repeats
            order = np.argsort(det_seq, kind="stable")
            at = np.searchsorted(det_seq[order], seq, side="right") - 1
            found = (at >= 0) & (det_seq[order][np.maximum(at, 0)] == seq)
            level[found] = np.frombuffer(self._det_level, np.int8)[order][at[found]]
        return ProfileTable(t=np.frombuffer(self._t, np.float64).copy(), bearings_deg=self._bearings,
                            x=self._x.array(), std=self._std.array(),
                            valid=np.frombuffer(self._valid, np.uint8).astype(bool), level=level)

    def close(self) -> None:
        """Close ``alerts.csv`` and remove the spill files."""
        self.close_csv()
        for spill in (self._x, self._std):
            if spill is not None:
                spill.close()
        self._x = self._std = None
