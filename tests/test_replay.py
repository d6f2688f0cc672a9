"""vehicle-nlos replay: the whole graph over a committed sim drive, its outputs and its errors."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from vehicle_nlos import msgs
from vehicle_nlos.background import GroundBackground
from vehicle_nlos.can.listen import decode_log
from vehicle_nlos.cli import main
from vehicle_nlos.cornercam import CornerInference
from vehicle_nlos.detect import DetectorConfig
from vehicle_nlos.replay import project_share, replay

DRIVE = project_share() / "sim_data/parked_approach/drive.yaml"


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("replay")
    result = replay(DRIVE, can_log=out / "can.log", out=out, start=1.0, duration=2.0, keep_messages=True)
    return result, out


def test_span_and_summary(replayed) -> None:
    result, _ = replayed
    assert result.frames == 60
    stamps = [d.stamp for d in result.detections]
    assert stamps[0] == pytest.approx(1.0) and stamps[-1] == pytest.approx(1.0 + 59 / 30)
    text = result.summary()
    assert "replayed 60 frames" in text and "x real time" in text and "unavailable" in text
    # the system starts blind: nothing but UNAVAILABLE until it has warmed up, never CLEAR first
    assert result.detections[0].level == msgs.AlertLevel.UNAVAILABLE


def test_the_warm_ups_overlap_so_the_system_sees_after_about_two_seconds() -> None:
    """The background's cells, then a few frames of the inference's noise estimates, then the detector's
    warm-up, which learns from the inference's profiles while they settle (not after them): UNAVAILABLE
    (STARTUP) until then, CLEAR from ~2.2 s of a parked drive."""
    result = replay(DRIVE, duration=2.5, keep_messages=True)
    clear = [d.stamp for d in result.detections if d.level == msgs.AlertLevel.CLEAR]
    assert clear, "no CLEAR in the first 2.5 s: the warm-ups ran one after the other again"
    start = (GroundBackground().warmup_frames + CornerInference().warmup_frames) / 30 + DetectorConfig().warmup_s
    assert clear[0] == pytest.approx(start, abs=0.05) and clear[0] < 2.3
    before = [d for d in result.detections if d.stamp < clear[0]]
    assert before and all(d.level == msgs.AlertLevel.UNAVAILABLE for d in before)
    assert msgs.Fault.STARTUP in before[-1].faults


def test_outputs_a_person_can_open(replayed) -> None:
    result, out = replayed
    with (out / "recording.mcap").open("rb") as f:
        topics = {c.topic for _, c, _ in make_reader(f).iter_messages()}
    assert {"/camera/image_raw", "/ground/patch", "/nlos/profile", "/nlos/detection", "/nlos/can_status"} <= topics
    for name in ("spacetime.png", "overlay.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 300
    with (out / "alerts.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == result.frames and {r["level"] for r in rows} <= {lv.name for lv in msgs.AlertLevel}


def test_the_outputs_hold_every_frame_the_graph_published(replayed) -> None:
    """alerts.csv is written row by row and the profiles spilled to disk as the run goes (`replay_log`),
    not from messages kept to the end: both hold exactly the messages the graph published."""
    from vehicle_nlos.replay_log import alerts_csv_row

    result, out = replayed
    with (out / "alerts.csv").open(newline="") as f:
        rows = list(csv.reader(f))[1:]
    assert rows == [[str(v) for v in alerts_csv_row(d)] for d in result.detections]
    with np.load(out / "profiles.npz") as z:
        saved = {k: z[k] for k in z.files}
    ps = result.profiles
    assert np.array_equal(saved["t"], [p.stamp for p in ps])
    assert np.array_equal(saved["x"], np.stack([np.where(p.valid, p.x, np.nan) for p in ps]).astype(np.float32),
                          equal_nan=True)
    assert np.array_equal(saved["std"], np.stack([p.std for p in ps]), equal_nan=True)
    levels = {d.seq: int(d.level) for d in result.detections}
    assert saved["level"].tolist() == [levels[p.seq] for p in ps] and saved["valid"].any()
    assert sorted(p.name for p in out.iterdir()) == ["alerts.csv", "can.log", "overlay.png", "profiles.npz",
                                                     "recording.mcap", "spacetime.png"]  # no spill file left


def test_can_log_is_in_drive_time(replayed) -> None:
    _, out = replayed
    alerts = decode_log(out / "can.log", "NLOS_ALERT")
    times = [t for t, _ in alerts]
    assert times[0] >= 1.0 - 1e-6 and times[-1] <= 3.0 + 1e-6
    assert max(b - a for a, b in zip(times, times[1:])) <= 0.2


def test_bad_drive_is_one_clear_line(tmp_path: Path, capsys) -> None:
    doc = yaml.safe_load(DRIVE.read_text())
    doc["corner"]["image_to_ground"] = [[1, 2, 3]]
    doc["video"] = str(DRIVE.parent / doc["video"])
    bad = tmp_path / "drive.yaml"
    bad.write_text(yaml.safe_dump(doc))
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "corner.image_to_ground" in err


def test_unreadable_frames_name_the_drive_and_its_key(tmp_path: Path, capsys) -> None:
    """The drive's video (or bag topic) cannot be read: the error names the drive.yaml and the key to fix,
    not only the media file."""
    (tmp_path / "junk.mp4").write_bytes(b"\0" * 4096)
    doc = yaml.safe_load(DRIVE.read_text())
    doc["video"] = "junk.mp4"
    bad = tmp_path / "drive.yaml"
    bad.write_text(yaml.safe_dump(doc))
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{bad}, key 'video'" in err and "junk.mp4" in err


@pytest.mark.parametrize("args, words", [
    (["--start", "1e9"], ["'start'", "no frame to replay from", "300 frames"]),  # past the end: once exit 0, silent
    (["--start", "nan"], ["start", "finite"]),
    (["--duration", "inf"], ["duration", "finite"]),
    (["--out", "/proc/no/such/dir"], ["'out'", "/proc/no/such/dir"]),  # was a FileNotFoundError traceback
])
def test_bad_span_or_output_folder_is_one_clear_line(args, words, capsys) -> None:
    assert main(["replay", str(DRIVE), *args]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(err) == 1 and all(w in err[0] for w in words), err


@pytest.mark.parametrize("args, words", [
    (["--param", "detector.no_such_param:=1"], ["no_such_param", "detector"]),
    # values each fine alone, inconsistent together: the node, the key and the source are named
    (["--param", "stabilizer.rho_min:=3.5"], ["command line", "'rho_min'", "/stabilizer", "rho_max 3.0"]),
    (["--param", "detector.warmup_s:=0.5"], ["command line", "'warmup_s'", "/detector", "settling time"]),
    # the tracker's own consistency check named the key alone, not the node or where the value came from
    (["--param", "stabilizer.min_inliers:=4000"], ["command line", "'min_inliers'", "/stabilizer", "min_features"]),
    (["--can-log", "x.txt"], ["key '--can-log'", "x.txt", ".log"]),
])
def test_bad_param_override_is_one_clear_line(args, words, capsys) -> None:
    assert main(["replay", str(DRIVE), "--duration", "1", *args]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and all(w in err for w in words), err


def test_progress_bar_counts_frames_against_the_video_and_ends_on_its_own_line(capsys) -> None:
    """On a terminal the replay redraws one line on stderr (frames done of those in the replayed span,
    frames/s, time left) and ends it; `ProgressBar` without a total counts frames alone."""
    from vehicle_nlos.progress import ProgressBar

    result = replay(DRIVE, start=8.0, duration=1.0, progress=True)
    err = capsys.readouterr().err
    assert result.frames == 30
    draws = err.split("\r")[1:]
    assert len(draws) == 4 and all(d.startswith("replay parked_approach [") for d in draws)  # 10, 20, 30, end
    assert "10/30" in draws[0] and "fps" in draws[0] and "s left" in draws[0]  # of the span, not the video's 300
    assert "30/30" in draws[-1] and "#" * 30 in draws[-1] and err.endswith("\n")
    result = replay(DRIVE, start=9.5, progress=True)  # to the end of the video
    assert result.frames == 15 and capsys.readouterr().err.split("\r")[1].count("/15 ") == 1
    bar = ProgressBar("bag")
    bar(7, None)
    bar.close()
    assert capsys.readouterr().err.startswith("\rbag 7 frames ")


def test_a_log_line_during_the_progress_bar_gets_a_line_of_its_own() -> None:
    """"... 3 s left[INFO] [background]: ..." : a log record on the bar's stream clears its line first."""
    import io
    import logging

    from vehicle_nlos.progress import ProgressBar

    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        bar = ProgressBar("replay", stream=stream)
        bar(5, 10)
        logging.getLogger("background").warning("reset")
        bar(10, 10)
        bar.close()
        logging.getLogger("background").warning("after")  # the bar is gone: nothing cleared
    finally:
        root.removeHandler(handler)
    text = stream.getvalue()
    assert "left\r\x1b[Kreset\n\rreplay [" in text and text.endswith("s left\nafter\n")


def test_realtime_is_paced_to_drive_time() -> None:
    """--realtime never runs ahead of the drive's own clock (a lower bound: a slow machine may lag)."""
    result = replay(DRIVE, realtime=True, duration=1.0)
    assert result.frames == 30
    assert result.wall_s >= 29 / 30 - 0.01


def _image_drive(tmp_path: Path, frames: int, damage: dict[int, str]) -> Path:
    """The committed drive's first frames as an image folder; ``damage`` frame -> "garbage" (an
    unreadable file) or "small" (half size)."""
    cap = cv2.VideoCapture(str(DRIVE.parent / "video.mp4"))
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(frames):
        ok, img = cap.read()
        assert ok
        if damage.get(k) == "garbage":
            (folder / f"{k:05d}.png").write_bytes(b"not an image")
            continue
        if damage.get(k) == "small":
            img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2))
        cv2.imwrite(str(folder / f"{k:05d}.png"), img)
    doc = yaml.safe_load(DRIVE.read_text())
    doc["video"] = "frames"
    path = tmp_path / "drive.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_damaged_frames_are_survived_reported_and_unavailable(tmp_path: Path, caplog) -> None:
    """Unreadable first frames (before there is anything to track: the tracker process was once
    handed the next frame ahead and the replay stopped with an error), a frame of another size
    mid-stream and unreadable frames later: the replay goes on, those frames' detections are
    UNAVAILABLE with CORRUPT_FRAME (also on NLOS_STATUS), and the child process changes no byte."""
    damage = {0: "garbage", 1: "garbage", 70: "small", 71: "garbage", 72: "garbage"}
    drive = _image_drive(tmp_path, 90, damage)
    child = replay(drive, can_log=tmp_path / "child.log", keep_messages=True)
    inline = replay(drive, can_log=tmp_path / "inline.log", params=["stabilizer.tracker_process:=false"])
    assert child.frames == inline.frames == 90
    # the drive's homography is frame 0's, and frames 0-1 were unreadable: tracking starts on frame 2 with it
    assert sum("frames before frame 2 could be read" in r.getMessage() for r in caplog.records) == 2
    assert (tmp_path / "child.log").read_bytes() == (tmp_path / "inline.log").read_bytes()
    assert [d.seq for d in child.detections] == list(range(90))  # a detection for every frame, damaged ones too
    for d in child.detections:
        if d.seq in damage:
            assert d.level == msgs.AlertLevel.UNAVAILABLE and d.faults & msgs.Fault.CORRUPT_FRAME, d.seq
    assert not any(d.faults & msgs.Fault.CORRUPT_FRAME for d in child.detections if d.seq not in damage)
    status = [(t, sig) for t, sig in decode_log(tmp_path / "child.log", "NLOS_STATUS")]
    assert any(sig["FAULT_CORRUPT_FRAME"] for t, sig in status if 70 / 30 <= t <= 73 / 30 + 0.2)
    levels = {t: sig["ALERT_LEVEL"] for t, sig in decode_log(tmp_path / "child.log", "NLOS_ALERT")}
    assert all(v == "UNAVAILABLE" for t, v in levels.items() if 70 / 30 <= t <= 72 / 30)


def _glare_drive(tmp_path: Path, psi_from_deg: float) -> Path:
    """The committed drive's first 5 s as an image folder, the floor of the observation region at 255 from
    2.5 s wherever its angle psi from the wall is above ``psi_from_deg`` (sun glare; the rest of the image,
    tracked, unchanged)."""
    from vehicle_nlos import drive as drive_format

    H = drive_format.load(DRIVE).image_to_ground
    cap = cv2.VideoCapture(str(DRIVE.parent / "video.mp4"))
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(150):
        ok, img = cap.read()
        assert ok
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if k == 0:
            v, u = np.mgrid[0:g.shape[0], 0:g.shape[1]]
            p = H @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
            X, Y = p[0] / p[2], p[1] / p[2]
            front = p[2] * np.sign((H @ [g.shape[1] / 2, g.shape[0] - 1, 1])[2]) > 0  # geometry: the sign of w
            psi = np.degrees(np.arctan2(X, -Y))
            floor = ((X > -0.05) & (Y < 0.05) & (np.hypot(X, Y) < 3.05) & front & (psi > psi_from_deg))
            floor = floor.reshape(g.shape)
        if k >= 75:
            g[floor] = 255
        cv2.imwrite(str(folder / f"{k:05d}.png"), g)
    doc = yaml.safe_load(DRIVE.read_text())
    (tmp_path / "drive.yaml").write_text(yaml.safe_dump({**doc, "video": "frames"}))
    return tmp_path / "drive.yaml"


@pytest.mark.parametrize("psi_from_deg", [-10.0, 40.0])
def test_glare_that_clips_the_floor_is_unavailable_never_clear(tmp_path: Path, psi_from_deg: float) -> None:
    """From 2.5 s the floor is at 255 (sun glare) over the whole region, or beyond psi 40 deg (the
    bearings above ~40 deg unseen): the background learnt the clipped floor and its residual was exactly 0,
    a profile that said CLEAR from ~3.8 s on. Now clipped cells are not observed (`background`): too few
    pixels, or too few psi bins (`cornercam`), and the system says it is blind: UNAVAILABLE, REGION_SMALL."""
    result = replay(_glare_drive(tmp_path, psi_from_deg), keep_messages=True)
    assert any(d.level == msgs.AlertLevel.CLEAR for d in result.detections if d.stamp < 2.5)  # it saw before
    blind = [d for d in result.detections if d.stamp >= 2.5]
    assert blind and all(d.level == msgs.AlertLevel.UNAVAILABLE for d in blind)
    assert all(d.faults & msgs.Fault.REGION_SMALL for d in blind if d.stamp > 3.5)


def test_a_failed_replay_into_a_used_folder_leaves_no_mix_of_two_runs(tmp_path: Path, capsys) -> None:
    """--out of an earlier run: a drive whose frames cannot be opened fails before anything there is
    touched (its recording.mcap was emptied); one whose frames are all unreadable replays, says so with
    exit status 2, and leaves no overlay.png of the earlier run beside its own outputs."""
    out = tmp_path / "out"
    assert main(["replay", str(DRIVE), "--out", str(out), "--duration", "1"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "v.mp4").write_bytes(b"\0" * 4096)
    doc = yaml.safe_load(DRIVE.read_text())
    (junk / "drive.yaml").write_text(yaml.safe_dump({**doc, "video": "v.mp4"}))
    assert main(["replay", str(junk / "drive.yaml"), "--out", str(out)]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    (tmp_path / "blind").mkdir()
    blind = _image_drive(tmp_path / "blind", 20, {k: "garbage" for k in range(20)})
    capsys.readouterr()
    assert main(["replay", str(blind), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "none of its 20 frames could be decoded" in err and f"{blind}, key 'video'" in err
    assert "overlay.png" in before and not (out / "overlay.png").exists()
    assert (out / "alerts.csv").read_bytes() != before["alerts.csv"]  # this run's, all UNAVAILABLE


def test_a_failure_inside_the_run_keeps_the_earlier_runs_recording_and_can_log(tmp_path: Path, monkeypatch) -> None:
    """A node that fails halfway (here the detector, made to raise at its 20th frame): the recording and
    CAN log of the earlier run into the same --out stay as they were (they were written over as the run
    went, and lost); this run's, up to the failure, are beside them under partial names, which the error
    names. A run that ends renames its own onto the outputs' names and leaves no partial file."""
    from vehicle_nlos import detect

    out = tmp_path / "out"
    replay(DRIVE, can_log=out / "can.log", out=out, duration=1.0)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"can.log", "recording.mcap"} <= set(before) and not any(".partial" in name for name in before)
    real, calls = detect.Detector.update, []

    def failing(self, profile):
        calls.append(profile.seq)
        if len(calls) == 20:
            raise RuntimeError("injected failure")
        return real(self, profile)

    monkeypatch.setattr(detect.Detector, "update", failing)
    with pytest.raises(RuntimeError, match="injected failure") as failed:
        replay(DRIVE, can_log=out / "can.log", out=out, duration=2.0)
    assert {p.name: p.read_bytes() for p in out.iterdir() if ".partial" not in p.name} == before
    partial = out / "can.partial.log"
    assert partial.stat().st_size > 0 and (out / "recording.partial.mcap").exists()
    assert str(partial) in " ".join(failed.value.__notes__)
    monkeypatch.undo()
    replay(DRIVE, can_log=out / "can.log", out=out, duration=2.0)
    assert not any(".partial" in p.name for p in out.iterdir())
    assert (out / "can.log").read_bytes() != before["can.log"]  # this run's: 2 s, not 1


def test_ctrl_c_keeps_what_was_replayed(tmp_path: Path) -> None:
    """Ctrl-C during a replay (to the whole process group, as a terminal sends it): the outputs hold the
    frames replayed until then, the summary says so, exit status 130 (it exited silently, alerts.csv,
    spacetime.png and overlay.png never written, and the tracker process died with a traceback)."""
    import os
    import pty
    import re
    import signal
    import subprocess
    import sys
    import threading
    import time

    out = tmp_path / "out"
    # stderr on a terminal: the replay draws its progress bar there ("60/300" once 60 frames are done),
    # which says when it is running and how far, however long the start-up takes on a busy machine
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "vehicle_nlos.cli", "replay", str(DRIVE),
                             "--out", str(out), "--can-log", str(tmp_path / "can.log"), "--realtime"],
                            stdout=subprocess.PIPE, stderr=slave, text=True, start_new_session=True,
                            # a shell's background job starts with SIGINT ignored, and Python then installs no
                            # KeyboardInterrupt: the child gets SIGINT as a terminal's foreground job has it
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    os.close(slave)
    err = bytearray()

    def drain() -> None:
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # EIO: the child has closed its end
                return
            if not chunk:
                return
            err.extend(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()

    def frames_done() -> int:
        return max((int(n) for n in re.findall(rb"(\d+)/300 ", bytes(err))), default=0)

    try:
        deadline = time.monotonic() + 120
        while frames_done() < 60 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        done = frames_done()
        assert 60 <= done < 300, bytes(err).decode(errors="replace")  # 2 s of the drive's 10, paced at its rate
        os.killpg(proc.pid, signal.SIGINT)
        try:
            stdout, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGABRT)  # -X faulthandler: where each of its threads waits, onto stderr
            proc.wait(timeout=30)
            reader.join(timeout=10)
            pytest.fail("the replay did not end within 60 s of Ctrl-C; its threads:\n"
                        + bytes(err).decode(errors="replace")[-3000:])
    finally:
        proc.kill()
        reader.join(timeout=10)
        os.close(master)
    stderr = bytes(err).decode(errors="replace")
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    said = re.search(r"interrupted \(Ctrl-C\) after (\d+) frames", stdout)
    assert said, stdout
    replayed = int(said.group(1))
    rows = (out / "alerts.csv").read_text().splitlines()[1:]  # after the header, a row per frame replayed
    assert done <= replayed < 300 and len(rows) == replayed  # the frame Ctrl-C cut short is not counted
    assert {p.name for p in out.iterdir()} >= {"alerts.csv", "overlay.png", "recording.mcap", "spacetime.png"}


def test_an_output_that_cannot_be_written_is_reported_and_the_rest_made(tmp_path: Path, capsys) -> None:
    """A full disk or a path taken by a folder: the outputs that can be made are, the summary is printed,
    and one error line names what was not written (a traceback before, and nothing after it)."""
    out = tmp_path / "out"
    (out / "spacetime.png").mkdir(parents=True)
    assert main(["replay", str(DRIVE), "--out", str(out), "--duration", "3"]) == 2
    captured = capsys.readouterr()
    assert "could not write" in captured.err and "spacetime.png" in captured.err
    assert len(captured.err.strip().splitlines()) == 1 and "replayed 90 frames" in captured.out
    assert "alerts.csv" in captured.out and (out / "alerts.csv").stat().st_size > 0
    (out / "recording.mcap").unlink()
    (out / "recording.mcap").mkdir()  # the recording itself cannot be opened: refused before the replay
    assert main(["replay", str(DRIVE), "--out", str(out), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "cannot write the recording" in err and "key 'out'" in err and len(err.strip().splitlines()) == 1


def test_a_recording_that_ends_early_says_unavailable_to_its_end(tmp_path: Path) -> None:
    """A video cut short (a recorder that stopped, a full disk): the frames end at ~2 s of a container
    that says 10 s. The camera was blind from there, so the log goes on to the container's end with
    UNAVAILABLE and FAULT_NO_FRAMES, instead of stopping on whatever the last frame said (CLEAR)."""
    import av

    full = tmp_path / "full.mp4"
    with av.open(str(DRIVE.parent / "video.mp4")) as src, av.open(str(full), "w",
                                                                  options={"movflags": "faststart"}) as dst:
        ost = dst.add_stream_from_template(src.streams.video[0])
        for pkt in src.demux(src.streams.video[0]):
            if pkt.dts is not None:
                pkt.stream = ost
                dst.mux(pkt)
    with av.open(str(full)) as c:
        length = c.duration / av.time_base
        ends = [p.pos + p.size for p in c.demux(c.streams.video[0]) if p.pos is not None and p.size]
    drive = tmp_path / "drive.yaml"
    drive.write_text(DRIVE.read_text())
    (tmp_path / "video.mp4").write_bytes(full.read_bytes()[: ends[59]])  # 60 whole packets: 2 s
    result = replay(drive, can_log=tmp_path / "can.log", keep_messages=True)
    last_frame = max(d.stamp for d in result.detections if not d.faults & msgs.Fault.NO_FRAMES)
    assert last_frame < 2.1 and length > 9.9
    alerts = decode_log(tmp_path / "can.log", "NLOS_ALERT")
    assert alerts[-1][0] >= length - 0.2
    assert {sig["ALERT_LEVEL"] for t, sig in alerts if t > last_frame + 0.3 + 1e-6} == {"UNAVAILABLE"}
    status = [sig for t, sig in decode_log(tmp_path / "can.log", "NLOS_STATUS") if t > last_frame + 0.4]
    assert status and all(sig["FAULT_NO_FRAMES"] for sig in status)
    assert result.detections[-1].faults & msgs.Fault.NO_FRAMES


def test_a_malformed_truth_is_refused_before_the_replay(tmp_path: Path) -> None:
    """--out draws truth.json into spacetime.png at the end: a malformed one was a traceback after
    the whole replay; now it is refused before the first frame, naming the key."""
    from vehicle_nlos.errors import DriveFormatError

    doc = yaml.safe_load(DRIVE.read_text())
    doc["video"] = str(DRIVE.parent / doc["video"])
    (tmp_path / "drive.yaml").write_text(yaml.safe_dump(doc))
    (tmp_path / "truth.json").write_text('{"fps": 30, "frames": 300, "people": [{"t_emerge": "soon", "rows": []}]}')
    with pytest.raises(DriveFormatError, match="people.0..t_emerge"):
        replay(tmp_path / "drive.yaml", out=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_moving_drive_replayed_from_start_is_stabilised_as_from_frame_0() -> None:
    """The drive's image_to_ground is its first frame's: --start 4 on a moving drive drew the first
    patch with it, ~125 px off the corner, and never recovered; the stabiliser now tracks the frames
    before the start first, and from 4 s its homographies are those of a replay from frame 0."""
    moving = project_share() / "sim_data/moving_approach/drive.yaml"
    full = replay(moving, duration=4.2, params=["stabilizer.tracker_process:=false"], keep_messages=True)
    late = replay(moving, start=4.0, duration=0.2, keep_messages=True)  # with the tracker process, as the command runs
    corner = {p.seq: p.quality.corner_px for p in full.profiles}
    assert [p.seq for p in late.profiles] == list(range(120, 126))
    assert all(p.quality.corner_px == corner[p.seq] for p in late.profiles)
    assert abs(late.profiles[0].quality.corner_px[0] - 346.0) < 1.0  # not frame 0's (461, 121)


def test_the_overlay_shows_the_replayed_frame_with_its_own_homography_and_region(tmp_path: Path) -> None:
    """overlay.png was drawn with the drive's frame-0 homography and the default region whatever
    --start and stabilizer.rho_max said: the corner cross hung in mid-air on a moving drive."""
    from vehicle_nlos import geometry
    from vehicle_nlos import overlay as ov
    from vehicle_nlos.replay import write_outputs
    from vehicle_nlos.replay_log import ReplayLog

    moving = project_share() / "sim_data/moving_approach/drive.yaml"
    r = replay(moving, start=4.0, duration=0.1, out=tmp_path, params=["stabilizer.rho_max:=2.0"], keep_messages=True)
    img = cv2.imread(str(tmp_path / "overlay.png"))
    marks = np.all(img == ov.CORNER_COLOUR, axis=2)
    marks[:80, :420] = False  # the key's line "corner (...)" is written in that colour too
    v, u = np.nonzero(marks)
    cu, cv_ = r.profiles[0].quality.corner_px
    assert len(u) > 20 and abs(np.median(u) - cu) < 2 and abs(np.median(v) - cv_) < 2
    # the frame and the patch's homography and region are what is drawn
    frame = msgs.Image(stamp=0.0, seq=0, image=img[:, :, 0].copy(), encoding="mono8")
    H = r.drive.image_to_ground
    patch = msgs.GroundPatch(stamp=0.0, seq=0, values=np.zeros((2, 2), np.float32), mask=np.zeros((2, 2), bool),
                             H=H, rho_range=(0.3, 2.0))
    (tmp_path / "unit").mkdir()
    write_outputs(replace(r, log=ReplayLog()), tmp_path / "unit", (frame, patch))
    drawn = cv2.imread(str(tmp_path / "unit" / "overlay.png"))
    assert np.array_equal(drawn, ov.draw(frame.image, H, geometry.Region(0.3, 2.0)))
    assert not np.array_equal(drawn, ov.draw(frame.image, H, geometry.Region()))


def test_a_disk_that_fills_during_the_run_is_one_clear_error(tmp_path, monkeypatch, capsys) -> None:
    """ENOSPC while alerts.csv / the profiles' spill are written: one error naming the folder, not a chain of
    OSErrors from the clean-up (alerts.csv's flush fails again on the same disk)."""
    import errno

    from vehicle_nlos import replay_log

    def full(self, *args):
        raise OSError(errno.ENOSPC, "No space left on device")

    close_csv = replay_log.ReplayLog.close_csv

    def close_full(self):  # as a file's close() on a full disk: the flush fails, the file is closed all the same
        if self._csv_file is not None:
            close_csv(self)
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(replay_log.ReplayLog, "profile", full)
    monkeypatch.setattr(replay_log.ReplayLog, "close_csv", close_full)
    out = tmp_path / "out"
    assert main(["replay", str(DRIVE), "--out", str(out), "--duration", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "cannot write the outputs: No space left on device" in err and "Traceback" not in err
