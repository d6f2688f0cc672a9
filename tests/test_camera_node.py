"""The camera_ingest node on the real runtime: drives, bags, DepthAI replay, a camera that drops."""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np
import pytest
import yaml

from vehicle_nlos.camera.oak import import_depthai
from vehicle_nlos.camera.writers import damage_packet, pattern_frames, write_bag, write_video
from vehicle_nlos.errors import ParameterError, SourceError
from vehicle_nlos.msgs import Fault, Image
from vehicle_nlos.nodes.camera_ingest import CameraIngest
from vehicle_nlos.runtime import DeterministicExecutor, ThreadedExecutor, load_param_file, registry

H, W = 96, 160


def _oak_attached() -> bool:
    try:
        return bool(import_depthai().Device.getAllAvailableDevices())
    except RuntimeError:  # no USB access at all
        return False


NO_OAK = pytest.mark.skipif(_oak_attached(), reason="a DepthAI device is attached")


def run_node(params: dict, max_polls: int | None = None) -> list[Image]:
    ex = DeterministicExecutor()
    ex.add_node(CameraIngest("camera_ingest", params=params))
    seen: list[Image] = []
    ex.subscribe("/camera/image_raw", seen.append)
    ex.run(max_polls=max_polls)
    return seen


def test_replaying_a_drive_flags_the_corrupt_frame_and_goes_on(tmp_path):
    frames = pattern_frames(30)
    write_video(tmp_path / "video.avi", frames, 15.0, "mjpg")  # intra-only: one damaged frame
    damage_packet(tmp_path / "video.avi", 12)
    (tmp_path / "drive.yaml").write_text(yaml.safe_dump({
        "format": 1, "video": "video.avi", "fps": 15.0,
        "corner": {"image_to_ground": [[0.01, 0, -0.8], [0, 0.01, -0.5], [0, 0, 1]]}}))
    seen = run_node({"drive": str(tmp_path / "drive.yaml")})

    assert len(seen) == 30 and all(isinstance(m, Image) for m in seen)
    assert [m.seq for m in seen] == list(range(30))
    assert [m.stamp for m in seen] == [k / 15.0 for k in range(30)]
    assert [m.valid for m in seen].count(False) == 1 and not seen[12].valid
    assert seen[12].image.size == 0  # nothing to look at: downstream must say UNAVAILABLE
    ok = seen[13]
    assert ok.encoding == "mono8" and ok.image.shape == (H, W) and ok.frame_id == "camera"
    assert np.abs(ok.image.astype(float) - cv2.cvtColor(frames[13], cv2.COLOR_BGR2GRAY)).mean() < 3.0


def test_frames_of_another_size_than_the_drive_says_are_warned_about(tmp_path, caplog):
    """The drive's (optional) camera.width/height are what its image_to_ground was made for: frames
    of another size were replayed without a word, looking at the wrong patch of floor."""
    write_video(tmp_path / "video.avi", pattern_frames(5), 15.0, "mjpg")
    doc = {"format": 1, "video": "video.avi", "fps": 15.0,
           "corner": {"image_to_ground": [[0.01, 0, -0.8], [0, 0.01, -0.5], [0, 0, 1]]}}
    for size, warned in (((W, H), False), ((2 * W, 2 * H), True)):
        (tmp_path / "drive.yaml").write_text(yaml.safe_dump({**doc, "camera": {"width": size[0], "height": size[1]}}))
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="camera_ingest"):
            assert len(run_node({"drive": str(tmp_path / "drive.yaml")})) == 5
        said = [r.getMessage() for r in caplog.records if "camera.width/height" in r.getMessage()]
        assert len(said) == warned and (not warned or f"frames are {W}x{H}" in said[0])


def test_start_and_duration_select_a_span_of_the_drive(tmp_path):
    write_video(tmp_path / "v.mp4", pattern_frames(30), 10.0, "h264")
    seen = run_node({"path": str(tmp_path / "v.mp4"), "fps": 10.0, "start_s": 1.0, "duration_s": 1.5})
    assert [m.seq for m in seen] == list(range(10, 25))  # drive time kept: 1.0 s <= stamp < 2.5 s
    assert seen[0].stamp == 1.0 and all(m.valid for m in seen)


def test_a_span_ends_where_it_says_despite_float_sums(tmp_path):
    """0.1 + 0.2 is 0.30000000000000004: a span of 0.2 s from 0.1 s took frame 9 (0.3 s) too."""
    write_video(tmp_path / "v.mp4", pattern_frames(30), 30.0, "h264")
    seen = run_node({"path": str(tmp_path / "v.mp4"), "fps": 30.0, "start_s": 0.1, "duration_s": 0.2})
    assert [m.seq for m in seen] == list(range(3, 9))


def test_bag_by_path_and_topic_in_bgr8(tmp_path):
    frames = pattern_frames(12)
    bag = write_bag(tmp_path / "cam", frames, 30.0, topic="/front/image", storage="mcap", compressed=True)
    seen = run_node({"path": str(bag), "topic": "/front/image", "encoding": "bgr8", "frame_id": "front"})
    assert len(seen) == 12 and all(m.valid for m in seen)
    assert np.allclose([m.stamp for m in seen], np.arange(12) / 30.0)
    assert seen[5].image.shape == (H, W, 3) and seen[5].encoding == "bgr8" and seen[5].frame_id == "front"
    assert np.abs(seen[5].image.astype(float) - frames[5]).mean() < 3.0


def test_a_12_bit_bag_reads_nearly_black_with_a_warning_until_depth_bits_says_12(tmp_path, caplog):
    g = cv2.cvtColor(pattern_frames(1)[0], cv2.COLOR_BGR2GRAY)
    bag = write_bag(tmp_path / "cam", [g.astype(np.uint16) << 4] * 4, 30.0)
    for bits, want, warned in ((16, g >> 4, True), (12, g, False)):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="camera_ingest"):
            seen = run_node({"path": str(bag), "topic": "/camera/image_raw", "depth_bits": bits})
        assert len(seen) == 4 and all(np.array_equal(m.image, want) for m in seen)
        said = [r.getMessage() for r in caplog.records if "nearly black" in r.getMessage()]
        assert len(said) == warned
        assert not warned or f"brightest pixel {g.max() >> 4} of 255" in said[0] and "depth_bits" in said[0]
    with pytest.raises(ParameterError, match="depth_bits"):
        run_node({"path": str(bag), "topic": "/camera/image_raw", "depth_bits": 8})


def test_depthai_replay_video_feeds_the_node(tmp_path):
    """No device here, but DepthAI's ReplayVideo host node drives the same node and code path."""
    write_video(tmp_path / "rec.mp4", pattern_frames(20), 30.0, "h264")
    seen = run_node({"source": "depthai", "path": str(tmp_path / "rec.mp4"), "fps": 60.0})
    assert len(seen) >= 10 and all(m.valid for m in seen)
    assert seen[0].image.shape == (H, W) and seen[0].encoding == "mono8"
    assert all(b.stamp > a.stamp and b.seq > a.seq for a, b in zip(seen, seen[1:]))


def test_depthai_replay_in_the_threaded_executor(tmp_path):
    """Live-style run: the node polls in its own thread; the frames arrive in order, then the source ends.
    The replay plays at 60 fps into a queue of one (newest wins): a frame the poll thread was too late for
    (a busy machine: 15 of 20 arrived) is not queued up but counted as dropped before the next one."""
    write_video(tmp_path / "rec.mp4", pattern_frames(20), 30.0, "h264")
    ex = ThreadedExecutor()
    ex.add_node(CameraIngest("camera_ingest", params={"source": "depthai", "path": str(tmp_path / "rec.mp4"),
                                                      "fps": 60.0}))
    seen: list[Image] = []
    ex.subscribe("/camera/image_raw", seen.append, depth=1000)
    ex.run(duration_s=20.0, until_sources_done=True, handle_signals=False)
    seqs = [m.seq for m in seen]
    assert seen and all(m.valid for m in seen) and seqs == sorted(set(seqs)) and 0 <= seqs[0] <= seqs[-1] <= 19
    assert all(b.dropped == b.seq - a.seq - 1 for a, b in zip(seen, seen[1:]))  # every frame seen or counted


def test_a_file_on_the_live_executor_plays_at_its_own_rate(tmp_path):
    """`vehicle-nlos launch launch/replay.launch.yaml drive:=...` runs a file live: its frames come
    at their drive times, as a camera's would (unpaced, a slow subscriber's keep-last queue of one
    kept 11 of a drive's 300 frames). Frame k is published no sooner than k / fps after the first,
    which is no sooner than the run began: lower bounds, which a busy machine cannot break."""
    write_video(tmp_path / "v.mp4", pattern_frames(15), 30.0, "h264")
    ex = ThreadedExecutor()
    ex.add_node(CameraIngest("camera_ingest", params={"path": str(tmp_path / "v.mp4"), "fps": 30.0}))
    arrivals: list[tuple[float, int]] = []
    ex.subscribe("/camera/image_raw", lambda m: arrivals.append((time.monotonic(), m.seq)), depth=100)
    t0 = time.monotonic()
    ex.run(duration_s=60.0, until_sources_done=True, handle_signals=False)
    assert [s for _, s in arrivals] == list(range(15))
    times = np.array([t for t, _ in arrivals])
    assert np.all(times - t0 >= np.arange(15) / 30)  # never ahead of the drive's clock
    assert np.median(np.diff(times)) > 0.5 / 30  # a frame period apart (unpaced: the decode's few ms)
    assert times[-1] - times[0] < 14 / 30 + 5.0  # and not held back (a second per frame, say)


@NO_OAK
def test_no_device_and_bad_paths_fail_at_start_with_a_clear_error(tmp_path):
    with pytest.raises(SourceError, match="no DepthAI device is attached|USB could not be opened"):
        run_node({"source": "depthai"})
    with pytest.raises(SourceError, match="no such replay video"):
        run_node({"source": "depthai", "path": str(tmp_path / "none.mp4")})
    with pytest.raises(SourceError, match="no camera device /dev/video42"):
        run_node({"source": "v4l2", "device": "/dev/video42"})
    with pytest.raises(SourceError, match=r"missing\.mp4: no such video file"):
        run_node({"path": str(tmp_path / "missing.mp4")})
    with pytest.raises(SourceError, match="needs a 'path'"):
        run_node({"source": "video"})
    with pytest.raises(ParameterError, match="source"):
        CameraIngest("camera_ingest", params={"source": "gige"})


class UnpluggableCamera:
    """cv2.VideoCapture stand-in: the camera delivers, is unplugged, refuses two reopens, comes back."""

    opens: list[float] = []
    absent = (2, 3)  # the 2nd and 3rd attempts find no camera
    unplug_after = 5  # frames the first connection delivers

    def __init__(self, device, api):
        UnpluggableCamera.opens.append(time.monotonic())
        self.n = len(UnpluggableCamera.opens)
        self.k = 0

    def isOpened(self):
        return self.n not in self.absent

    def set(self, prop, value):
        return True

    def get(self, prop):  # the buffer timestamp of the last frame read, as a V4L2 camera's (CLOCK_MONOTONIC)
        return time.monotonic() * 1000.0 if prop == cv2.CAP_PROP_POS_MSEC else -1.0

    def read(self):
        time.sleep(0.005)
        if self.n == 1 and self.k >= self.unplug_after:
            return False, None  # unplugged
        self.k += 1
        return True, np.full((H, W, 3), 100, np.uint8)

    def release(self):
        pass


def test_a_dropped_camera_publishes_invalid_frames_and_reconnects_with_backoff(tmp_path, monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger="camera_ingest")
    UnpluggableCamera.opens = []
    monkeypatch.setattr(cv2, "VideoCapture", UnpluggableCamera)
    ex = DeterministicExecutor()
    ex.add_node(CameraIngest("camera_ingest", params={
        "source": "v4l2", "device": str(tmp_path / "video0"), "reconnect_min_s": 0.05, "reconnect_max_s": 5.0}))
    seen: list[Image] = []
    ex.subscribe("/camera/image_raw", seen.append)
    deadline = time.monotonic() + 10.0
    ex.start()
    while time.monotonic() < deadline and sum(m.valid for m in seen) < 10:
        ex.step()
    ex.stop()

    valid = [m.valid for m in seen]
    first_gap = valid.index(False)
    assert all(valid[:first_gap]) and first_gap >= 3  # frames before the unplug
    resumed = valid.index(True, first_gap)
    assert not any(valid[first_gap:resumed]) and all(valid[resumed:])  # invalid until it is back
    assert all(m.image.size == 0 for m in seen[first_gap:resumed])
    # the first open, then reopen attempts after 0.05 s (plus the unplug itself), 0.1 s and 0.2 s
    gaps = np.diff(UnpluggableCamera.opens)
    assert len(UnpluggableCamera.opens) == 4
    assert gaps[0] >= 0.05 and gaps[1] >= 0.1 and gaps[2] >= 0.2  # never sooner than the back-off
    assert gaps[2] < 2.0  # and not at the 5 s cap (loose: the machine is shared)
    assert all(b.stamp >= a.stamp for a, b in zip(seen, seen[1:]))  # one clock throughout
    assert any("reconnected" in r.getMessage() for r in caplog.records)


def test_wait_for_device_starts_blind_and_picks_the_camera_up(tmp_path, monkeypatch):
    UnpluggableCamera.opens = []
    monkeypatch.setattr(UnpluggableCamera, "absent", (1, 2))
    monkeypatch.setattr(UnpluggableCamera, "unplug_after", 10**9)
    monkeypatch.setattr(cv2, "VideoCapture", UnpluggableCamera)
    params = {"source": "v4l2", "device": str(tmp_path / "video0"), "reconnect_min_s": 0.02}
    with pytest.raises(SourceError, match="cannot open"):
        run_node(params)  # by default a missing camera stops the launch
    UnpluggableCamera.opens = []
    seen: list[Image] = []
    ex = DeterministicExecutor()
    ex.add_node(CameraIngest("camera_ingest", params={**params, "wait_for_device": True}))
    ex.subscribe("/camera/image_raw", seen.append)
    ex.start()
    assert UnpluggableCamera.opens == []  # opened by poll, in the node's thread: a device search held up start
    while sum(m.valid for m in seen) < 3:
        ex.step()
    ex.stop()
    first_valid = [m.valid for m in seen].index(True)
    assert first_valid >= 1 and not any(m.valid for m in seen[:first_valid])
    assert len(UnpluggableCamera.opens) == 3


class StallingCamera(UnpluggableCamera):
    """Delivers 3 frames, then nothing for 0.6 s (still connected), then frames again."""

    def read(self):
        self.k += 1
        time.sleep(0.6 if self.k == 4 else 0.005)
        return True, np.full((H, W, 3), 100, np.uint8)


def test_a_stalled_camera_publishes_invalid_frames_until_frames_return(tmp_path, monkeypatch):
    UnpluggableCamera.opens = []
    monkeypatch.setattr(UnpluggableCamera, "absent", ())
    monkeypatch.setattr(cv2, "VideoCapture", StallingCamera)
    ex = DeterministicExecutor()
    ex.add_node(CameraIngest("camera_ingest", params={"source": "v4l2", "device": str(tmp_path / "v0"),
                                                      "stall_timeout_s": 0.1}))
    seen: list[Image] = []
    ex.subscribe("/camera/image_raw", seen.append)
    ex.start()
    while sum(m.valid for m in seen) < 6:
        ex.step()
    ex.stop()
    valid = [m.valid for m in seen]
    gap = valid.index(False)
    back = valid.index(True, gap)
    assert gap >= 1 and back - gap >= 2  # ~0.5 s of stall ...
    stamps = [m.stamp for m in seen[gap:back]]  # (a placeholder is stamped when it is published)
    assert all(b - a >= 0.09 for a, b in zip(stamps, stamps[1:]))  # ... at one invalid frame per 0.1 s poll
    assert len(UnpluggableCamera.opens) == 1  # a stall is not a reconnect
    # a placeholder says why: no frames (it was taken downstream for a corrupt frame)
    assert all(m.faults == Fault.NO_FRAMES for m in seen[gap:back]) and seen[0].faults == Fault.NONE


def test_a_bad_fourcc_names_its_parameter():
    ex = DeterministicExecutor()
    ex.add_node(CameraIngest("camera_ingest", params={"source": "v4l2", "fourcc": "MJPEG"},
                             param_sources={"fourcc": "params/cam.yaml"}))
    with pytest.raises(ParameterError) as err:
        ex.start()
    assert err.value.key == "fourcc" and err.value.file == "params/cam.yaml" and "4 characters" in str(err.value)


def test_a_board_socket_typo_is_a_parameter_error_not_a_missing_camera():
    """It was retried for ever as if the device were not attached (wait_for_device)."""
    with pytest.raises(ParameterError) as err:
        CameraIngest("camera_ingest", params={"source": "depthai", "board_socket": "CAM_Z", "wait_for_device": True},
                     param_sources={"board_socket": "params/cam.yaml"})
    assert err.value.key == "board_socket" and err.value.file == "params/cam.yaml" and "CAM_A" in str(err.value)


def test_parameter_file_and_registry():
    params = load_param_file(registry_root() / "launch/params/camera_ingest.yaml")["camera_ingest"]
    assert set(params) == set(CameraIngest.PARAMS)
    node = CameraIngest("camera_ingest", params=params)
    assert node.param("auto_exposure") is False and node.param("auto_white_balance") is False
    assert registry.resolve("vehicle_nlos", "camera_ingest") is CameraIngest


def registry_root():
    from pathlib import Path

    return Path(__file__).resolve().parents[1]
