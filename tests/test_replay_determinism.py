"""Two replays of the same committed sim drive give byte-identical CAN logs (issue 8).

The whole replay graph runs (launch/replay.launch.yaml on the deterministic
executor: real video decode, stabiliser, background, corner inference,
detector, can_alert on python-can's virtual bus writing a candump -L log).
The log must be the same bytes both times, non-empty, and every frame in it
must decode with the project's DBC (cantools) with a valid E2E checksum,
stamped with drive time at the DBC's cycle times.
"""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import numpy as np

from vehicle_nlos.can.codec import DBC_PATH, Codec, next_counter
from vehicle_nlos.replay import LAUNCH_FILE, project_share, replay
from vehicle_nlos.runtime import load_launch

DRIVE = Path(__file__).resolve().parents[1] / "sim_data" / "moving_approach" / "drive.yaml"
DURATION_S = 3.5  # ~105 frames: past the warm-ups (CLEAR at 2.2 s), short enough for CI


def _replay_log(path: Path) -> tuple[bytes, int]:
    result = replay(DRIVE, can_log=path, duration=DURATION_S)
    return path.read_bytes(), result.frames


def test_two_replays_give_byte_identical_can_logs(tmp_path: Path) -> None:
    first, frames = _replay_log(tmp_path / "first.log")
    second, _ = _replay_log(tmp_path / "second.log")
    assert frames == int(DURATION_S * 30)
    assert first, "the replay sent no CAN frame"
    assert first == second

    db = cantools.database.load_file(DBC_PATH)
    codec = Codec()
    sent = list(can.LogReader(tmp_path / "first.log"))
    by_name: dict[str, list[can.Message]] = {}
    for msg in sent:
        db.decode_message(msg.arbitration_id, msg.data)  # raises if the frame does not fit the DBC
        decoded = codec.decode(msg.arbitration_id, msg.data)
        assert decoded.crc_ok, f"{decoded.name} at t={msg.timestamp}: bad checksum"
        by_name.setdefault(decoded.name, []).append(msg)
    assert set(by_name) == {"NLOS_ALERT", "NLOS_STATUS"}
    for name, msgs in by_name.items():
        stamps = np.array([m.timestamp for m in msgs])
        assert 0.0 <= stamps[0] and stamps[-1] <= DURATION_S, "stamps are drive time, not wall time"
        cycle = db.get_message_by_name(name).cycle_time / 1000.0
        # periodic frames at the DBC's cycle (NLOS_ALERT also goes out at once on a level change)
        assert abs(np.median(np.diff(stamps)) - cycle) < 1e-6
        counters = [codec.decode(m.arbitration_id, m.data).counter for m in msgs]
        assert all(b == next_counter(a) for a, b in zip(counters, counters[1:])), f"{name} counters skip"
        assert len(msgs) >= int(DURATION_S / cycle) - 1


def test_tracking_in_a_child_process_changes_no_byte(tmp_path: Path) -> None:
    """launch/replay.launch.yaml tracks the next frame in a child process (stabilizer.tracker_process);
    the CAN log is the one of tracking in the replay's own process."""
    child = replay(DRIVE, can_log=tmp_path / "child.log", duration=DURATION_S)
    inline = replay(DRIVE, can_log=tmp_path / "inline.log", duration=DURATION_S,
                    params=["stabilizer.tracker_process:=false"])
    assert child.frames == inline.frames == int(DURATION_S * 30)
    specs = load_launch(project_share() / LAUNCH_FILE, {"drive": str(DRIVE)})
    assert next(s for s in specs if s.name == "stabilizer").params["tracker_process"] is True
    assert (tmp_path / "child.log").read_bytes() == (tmp_path / "inline.log").read_bytes()
