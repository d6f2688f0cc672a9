"""The stabiliser's tracker in a child process (`vehicle_nlos.stabilize_process`): same results, clear failures.

Real child processes (``python -m vehicle_nlos.stabilize_process``) on a committed moving sim
drive's decoded video.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from videos import read_video

from vehicle_nlos import drive as drive_format
from vehicle_nlos.stabilize import StabConfig, Stabilizer
from vehicle_nlos.stabilize_process import SLOTS, TrackerProcess

DRIVE = Path(__file__).resolve().parents[1] / "sim_data" / "moving_vibration_approach" / "drive.yaml"


@pytest.fixture(scope="module")
def drive():
    d = drive_format.load(DRIVE)
    return d.image_to_ground, read_video(d.video, grey=True)[:90]


@pytest.fixture
def process(drive):
    H0, frames = drive
    tp = TrackerProcess(H0, frames[0].shape)
    yield tp
    tp.close()


def test_results_are_the_in_process_trackers_to_the_bit(drive):
    """Frames submitted two ahead (as the replay does), with a skipped frame and a drop reported."""
    H0, frames = drive
    config = StabConfig(max_features=400)  # the config travels to the child
    here = Stabilizer(H0, frames[0].shape, config)
    tp = TrackerProcess(H0, frames[0].shape, config)
    try:
        def feed(k: int) -> None:
            tp.submit(None if k == 30 else frames[k], dropped=2 if k == 50 else 0, reason="test gap")

        feed(0)
        got = []
        for k in range(len(frames)):
            if k + 1 < len(frames):
                feed(k + 1)
            assert tp.outstanding == (2 if k + 1 < len(frames) else 1)
            got.append(tp.result())
        want = [here.skip("test gap") if k == 30 else here.update(f, dropped=2 if k == 50 else 0)
                for k, f in enumerate(frames)]
    finally:
        tp.close()
    assert sum(r.valid for r in want) >= len(frames) - 5  # a real track, with keyframes made on the way
    assert here._kf.n0 > 0 and here.frames == len(frames)
    for a, b in zip(got, want):
        assert (a.valid, a.reason, repr(a.quality)) == (b.valid, b.reason, repr(b.quality))  # repr: exact, NaN too
        assert np.array_equal(a.H, b.H)
    assert got[30].reason == "test gap"


def test_misuse_is_a_clear_error(process, drive):
    _, frames = drive
    with pytest.raises(RuntimeError, match="no frame outstanding"):
        process.result()
    with pytest.raises(ValueError, match="expected"):
        process.submit(frames[0][:100])
    for _ in range(SLOTS):
        process.submit(frames[0])
    with pytest.raises(RuntimeError, match="outstanding"):
        process.submit(frames[0])
    assert all(process.result().quality is not None for _ in range(SLOTS))


def test_a_failure_in_the_child_comes_back_with_its_traceback(drive):
    _, frames = drive
    tp = TrackerProcess(np.zeros((3, 3)), frames[0].shape)  # singular: the child's Stabilizer refuses it
    try:
        tp.submit(frames[0])
        with pytest.raises(RuntimeError, match="GeometryError: image_to_ground is singular"):
            tp.result()
    finally:
        tp.close()


def test_a_dead_child_is_reported_and_a_gone_parent_ends_the_child(process, drive):
    _, frames = drive
    process.submit(frames[0])
    process.result()
    process._proc.kill()
    process.submit(frames[1])
    with pytest.raises(RuntimeError, match="died"):
        process.result()

    orphan = TrackerProcess(drive[0], frames[0].shape)
    orphan.submit(frames[0])
    orphan.result()
    orphan._conn.close()  # what the parent's exit does to the socket
    assert orphan._proc.wait(10.0) == 0
    orphan.close()  # idempotent after that
