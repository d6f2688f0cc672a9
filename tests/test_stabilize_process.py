"""The stabiliser's tracker and ground maps in a child process (`vehicle_nlos.stabilize_process`):
the same results, and clear failures.

Real child processes (``python -m vehicle_nlos.stabilize_process``) on a committed moving sim
drive's decoded video.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from videos import read_video

from vehicle_nlos import drive as drive_format
from vehicle_nlos import msgs
from vehicle_nlos.errors import GeometryError
from vehicle_nlos.geometry import GroundSampler, Region
from vehicle_nlos.ground_raster import GroundRaster, TexelMaps
from vehicle_nlos.nodes.stabilizer import Stabilizer as StabilizerNode
from vehicle_nlos.runtime import DeterministicExecutor, Param, SourceNode, ThreadedExecutor
from vehicle_nlos.stabilize import StabConfig, Stabilizer
from vehicle_nlos.stabilize_process import SLOTS, TrackerProcess

DRIVE = Path(__file__).resolve().parents[1] / "sim_data" / "moving_vibration_approach" / "drive.yaml"


@pytest.fixture(scope="module")
def drive():
    d = drive_format.load(DRIVE)
    return d.image_to_ground, read_video(d.video, grey=True)[:90]


def _process(H0: np.ndarray, shape: tuple[int, int], config: StabConfig | None = None,
             sampler: GroundSampler | None = None) -> TrackerProcess:
    tp = TrackerProcess()
    tp.setup(H0, shape, config, sampler)
    return tp


@pytest.fixture
def process(drive):
    H0, frames = drive
    tp = _process(H0, frames[0].shape)
    yield tp
    tp.close()


def test_results_are_the_in_process_ones_to_the_bit(drive):
    """Frames submitted two ahead (as the replay does), with a skipped frame and a drop reported:
    the same homographies and qualities as the tracker in this process, and the same maps."""
    H0, frames = drive
    config = StabConfig(max_features=400, corner_anchor=True)  # the config travels to the child
    here = Stabilizer(H0, frames[0].shape, config)
    sampler = GroundSampler(Region(0.4, 2.5), frames[0].shape, H0, psi_bins=400)  # and the sampler's settings
    tp = _process(H0, frames[0].shape, config, sampler)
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
    assert sum(r.valid for r in want) >= len(frames) - 5  # a real track
    assert here.frames == len(frames)
    assert here._anchor.x is not None  # the corner anchor took part (it moves the keyframes)
    for (a, maps), b, frame in zip(got, want, frames):
        assert (a.valid, a.reason, repr(a.quality)) == (b.valid, b.reason, repr(b.quality))  # repr: exact, NaN too
        assert np.array_equal(a.H, b.H)
        if not a.valid:
            assert maps is None
            continue
        mine = sampler.compute_maps(a.H)
        assert maps.box == mine.box and np.array_equal(maps.H, mine.H)
        for name in ("inside", "cell", "counts", "inv_counts"):
            x, y = getattr(maps, name), getattr(mine, name)
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
        adopted = GroundSampler(Region(0.4, 2.5), frame.shape, H0, psi_bins=400)
        adopted.adopt(maps)
        assert all(np.array_equal(x, y) for x, y in zip(adopted.sample(frame, a.H), sampler.sample(frame, a.H)))
    assert got[30][0].reason == "test gap"


def _results_one_by_one(H0: np.ndarray, frames: list[np.ndarray], sampler: GroundSampler) -> list[tuple]:
    """``(result, maps)`` of each frame from a tracker process with ``sampler``, one frame outstanding at a time."""
    tp = _process(H0, frames[0].shape, StabConfig(), sampler)
    try:
        results = []
        for f in frames:
            tp.submit(f)
            results.append(tp.result())
    finally:
        tp.close()
    return results


def test_the_maps_of_a_sampler_in_pixel_blocks_come_back_in_blocks(drive):
    """A sampler summing 2x2 blocks (a wide camera's) is made alike in the child: its maps are the
    in-process ones and sample the same."""
    H0, frames = drive
    sampler = GroundSampler(Region(), frames[0].shape, H0, block=2)
    results = _results_one_by_one(H0, frames[:6], sampler)
    fed = GroundSampler(Region(), frames[0].shape, H0, block=2)
    for (r, maps), f in zip(results[1:], frames[1:6]):
        assert r.valid and maps.block == 2
        mine = sampler.compute_maps(r.H)
        assert maps.box == mine.box and np.array_equal(maps.cell, mine.cell) and np.array_equal(maps.counts, mine.counts)
        fed.adopt(maps)
        assert all(np.array_equal(x, y) for x, y in zip(fed.sample(f, r.H), sampler.sample(f, r.H)))
    with pytest.raises(GeometryError, match="blocks"):
        GroundSampler(Region(), frames[0].shape, H0).adopt(maps)


def test_a_ground_raster_is_made_alike_in_the_child_and_its_texel_maps_come_back(drive):
    """The child makes the caller's sampler's class with its arguments: a `GroundRaster`'s texels are
    placed there, come back with each result, and sample as the caller's own would."""
    H0, frames = drive
    raster = GroundRaster(Region(0.4, 2.5), frames[0].shape, H0, texel_m=0.01, psi_bins=200)
    results = _results_one_by_one(H0, frames[:6], raster)
    fed = GroundRaster(Region(0.4, 2.5), frames[0].shape, H0, texel_m=0.01, psi_bins=200)
    for (r, maps), f in zip(results[1:], frames[1:6]):
        assert r.valid and isinstance(maps, TexelMaps)
        mine = raster.compute_maps(r.H)
        assert (maps.crop, maps.n, maps.n_pixels, maps.noise_gain) == (mine.crop, mine.n, mine.n_pixels,
                                                                 mine.noise_gain) and maps.n > 1000
        for name in ("map_u", "map_v", "cell", "inv_texels", "counts"):
            x, y = getattr(maps, name), getattr(mine, name)
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
        fed.adopt(maps)
        assert all(np.array_equal(x, y) for x, y in zip(fed.sample(f, r.H), raster.sample(f, r.H)))


def test_a_still_camera_gets_its_maps_once(drive):
    H0, frames = drive
    frames = [frames[0]] * 5  # an image that does not move: STATIC from the third, the same homography
    sampler = GroundSampler(Region(), frames[0].shape, H0)
    tp = _process(H0, frames[0].shape, StabConfig(max_duplicate_run=10), sampler)
    try:
        got = []
        for f in frames:
            tp.submit(f)
            got.append(tp.result())
    finally:
        tp.close()
    assert [r.quality.state for r, _ in got[2:]] == [msgs.StabState.STATIC] * 3
    assert all(np.array_equal(r.H, got[1][0].H) for r, _ in got[2:])
    assert got[0][1] is not None and got[1][1] is not None and [m for _, m in got[2:]] == [None] * 3


def test_misuse_is_a_clear_error(process, drive):
    H0, frames = drive
    fresh = TrackerProcess()
    with pytest.raises(RuntimeError, match="setup"):
        fresh.submit(frames[0])
    fresh.close()
    with pytest.raises(RuntimeError, match="already set up"):
        process.setup(H0, frames[0].shape)
    with pytest.raises(RuntimeError, match="no frame outstanding"):
        process.result()
    with pytest.raises(ValueError, match="expected"):
        process.submit(frames[0][:100])
    for _ in range(SLOTS):
        process.submit(frames[0])
    with pytest.raises(RuntimeError, match="outstanding"):
        process.submit(frames[0])
    assert all(process.result()[0].quality is not None for _ in range(SLOTS))


def test_a_failure_in_the_child_comes_back_with_its_traceback(drive):
    _, frames = drive
    tp = _process(np.zeros((3, 3)), frames[0].shape)  # singular: the child's Stabilizer refuses it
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

    orphan = _process(drive[0], frames[0].shape)
    orphan.submit(frames[0])
    orphan.result()
    orphan._conn.close()  # what the parent's exit does to the socket
    assert orphan._proc.wait(10.0) == 0
    orphan.close()  # idempotent after that


class _Frames(SourceNode):
    """Publishes `FRAMES` (grey, of the drive); ``paced``: each once the last one's patch is out
    (`DELIVERED`), so a live run drops none."""

    FRAMES: list[np.ndarray] = []
    DELIVERED: dict[int, msgs.GroundPatch] = {}
    PARAMS = {"paced": Param(False, "wait for the last frame's patch")}

    def on_start(self) -> None:
        self.pub = self.create_publisher("camera/image_raw")
        self.k = 0

    def poll(self) -> bool:
        if self.k >= len(self.FRAMES):
            return False
        deadline = time.monotonic() + 10.0
        while self.param("paced") and len(self.DELIVERED) < self.k and time.monotonic() < deadline:
            time.sleep(0.002)
        self.pub.publish(msgs.Image(stamp=self.k / 30, seq=self.k, image=self.FRAMES[self.k], encoding="mono8"))
        self.k += 1
        return True


def _patches(executor, drive, tracker_process: bool, paced: bool) -> dict[int, msgs.GroundPatch]:
    H0, frames = drive
    _Frames.FRAMES = frames[:30]
    executor.add_node(_Frames("camera", params={"paced": paced}))
    executor.add_node(StabilizerNode("stabilizer", params={"image_to_ground": H0.ravel().tolist(),
                                                          "tracker_process": tracker_process}))
    got = _Frames.DELIVERED = {}
    executor.subscribe("/ground/patch", lambda p: got.__setitem__(p.seq, p))
    if isinstance(executor, ThreadedExecutor):
        executor.run(until_sources_done=True, handle_signals=False, duration_s=60)
    else:
        executor.run()
    return got


def test_live_the_node_waits_for_each_frame_and_publishes_the_same_patches(drive):
    """On the threaded executor there is no lookahead: each frame is a round trip to the child."""
    live = _patches(ThreadedExecutor(shutdown_timeout_s=5.0), drive, tracker_process=True, paced=True)
    here = _patches(DeterministicExecutor(), drive, tracker_process=False, paced=False)
    assert len(here) == len(live) == 30 and sum(p.valid for p in live.values()) >= 25
    for seq, p in live.items():
        q = here[seq]
        assert p.valid == q.valid and np.array_equal(p.H, q.H) and np.array_equal(p.values, q.values)


def test_a_hung_child_is_killed_and_reported_not_waited_for(drive, monkeypatch):
    """A child that stops answering (stopped, deadlocked) was waited for without end: the replay hung. It is
    killed after `_RESULT_TIMEOUT_S` and the error says so; a child gone before a frame is handed over is
    'died', not a bare BrokenPipeError."""
    import os
    import signal

    import vehicle_nlos.stabilize_process as sp

    monkeypatch.setattr(sp, "_RESULT_TIMEOUT_S", 2.0)
    H0, frames = drive
    hung = _process(H0, frames[0].shape)
    hung.submit(frames[0])
    hung.result()
    os.kill(hung._proc.pid, signal.SIGSTOP)
    hung.submit(frames[1])
    with pytest.raises(RuntimeError, match="did not answer a frame within 2 s"):
        hung.result()
    assert hung._proc.poll() is not None  # killed, not left stopped
    hung.close()
    gone = _process(H0, frames[0].shape)
    gone.submit(frames[0])
    gone.result()
    gone._proc.kill()
    gone._proc.wait()
    with pytest.raises(RuntimeError, match="died"):
        for k in range(1, 50):  # the socket may take a send or two to report the peer gone
            gone.submit(frames[k % len(frames)])
    gone.close()
