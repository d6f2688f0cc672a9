"""Replay a recorded drive through the vehicle's node graph: ``vehicle-nlos replay``.

The graph is ``launch/replay.launch.yaml`` (the same nodes as the vehicle),
run on the deterministic executor: every frame is processed completely before
the next is read, the clock is the drive's own time, and the same drive gives
byte-identical CAN logs on every run, as fast as the CPU allows unless
``--realtime``. With ``--out DIR`` it writes what a person looks at:
``recording.mcap`` (Foxglove), ``spacetime.png``, ``overlay.png``,
``alerts.csv`` and ``profiles.npz`` (input of ``vehicle-nlos spacetime``).
The recording, ``alerts.csv`` and the CAN log, written as the run goes, carry
partial names (``can.partial.log``) until it ends: a run that fails inside
leaves an earlier run's outputs whole. What the run keeps in memory for the
summary and the outputs does not grow with the drive (`replay_log`).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from vehicle_nlos import drive as drive_format
from vehicle_nlos import msgs
from vehicle_nlos.errors import ConfigError
from vehicle_nlos.replay_log import Alert, ReplayLog

LAUNCH_FILE = "launch/replay.launch.yaml"


def project_share() -> Path:
    """The folder holding launch/ (what ``$(find-pkg-share vehicle_nlos)`` resolves to)."""
    return Path(__file__).resolve().parent.parent


@dataclass(slots=True)
class ReplayResult:
    """What a replay did: its frames, speed and decisions."""

    drive: drive_format.Drive
    frames: int = 0
    decoded: int = 0  # frames the camera could give (the others were invalid: damaged, unreadable)
    interrupted: bool = False  # stopped by Ctrl-C: the outputs hold the frames replayed until then
    written: list[Path] = field(default_factory=list)  # the --out files made
    problems: list[str] = field(default_factory=list)  # outputs that could not be written, and why
    wall_s: float = 0.0
    drive_s: float = 0.0
    log: ReplayLog = field(default_factory=ReplayLog)
    report: str = ""

    @property
    def detections(self) -> list[msgs.Detection] | None:
        """Every frame's Detection, if the replay was asked to keep them (``keep_messages``), else None."""
        return self.log.detections

    @property
    def profiles(self) -> list[msgs.BearingProfile] | None:
        """Every frame's BearingProfile, if the replay was asked to keep them, else None."""
        return self.log.profiles

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def realtime_multiple(self) -> float:
        return self.drive_s / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def alerts(self) -> list[Alert]:
        return self.log.alerts

    @property
    def fraction_unavailable(self) -> float:
        return self.log.unavailable / self.log.decided if self.log.decided else 1.0

    def summary(self) -> str:
        lines = [f"replayed {self.frames} frames ({self.drive_s:.1f} s of drive) in {self.wall_s:.2f} s: "
                 f"{self.fps:.0f} frames/s, {self.realtime_multiple:.1f}x real time",
                 f"unavailable {self.fraction_unavailable:.0%} of frames; alerts:"]
        lines += [f"  t={a.t:7.2f} s  {a.level.name:<11} "  # a bearing only with a target: 0 is a bearing
                  + (f"bearing {a.bearing_deg:5.1f} deg  " if a.level in msgs.TARGET_LEVELS else " " * 19)
                  + f"confidence {a.confidence:.0%}" for a in self.alerts]
        return "\n".join(lines)


@dataclass(slots=True)
class _FrameCounter:
    """Counts camera frames, keeps the latest stamp, and, for the overlay, the first frame the
    stabiliser placed: its image with the homography and region of its ground patch (with --start
    on a moving drive that is not the drive's own first-frame homography)."""

    n: int = 0
    valid: int = 0
    first_stamp: float | None = None
    last_stamp: float = 0.0
    latest: msgs.Image | None = None
    first: tuple[msgs.Image, msgs.GroundPatch] | None = None

    def __call__(self, msg: msgs.Image) -> None:
        self.n += 1
        self.valid += msg.valid
        if self.first_stamp is None:
            self.first_stamp = msg.stamp
        self.last_stamp = msg.stamp
        self.latest = msg

    def patch(self, msg: msgs.GroundPatch) -> None:
        if self.first is None and msg.valid and self.latest is not None and self.latest.seq == msg.seq:
            self.first = (self.latest, msg)


def _frames_in_span(n: int | None, fps: float | None, start: float, duration: float | None) -> int | None:
    """Of ``n`` frames at ``fps``, those stamped in ``[start, start + duration)`` (what the replay publishes)."""
    if n is None or fps is None:
        return n
    first = math.ceil(start * fps - 1e-6)
    end = n if duration is None else min(n, math.ceil((start + duration) * fps - 1e-6))
    return max(0, end - first)


def replay(drive_path: str | Path, *, can_log: str | Path | None = None, out: str | Path | None = None,
           realtime: bool = False, start: float = 0.0, duration: float | None = None,
           params: list[str] | tuple[str, ...] = (), progress: bool = False,
           launch_file: str | Path | None = None, keep_messages: bool = False) -> ReplayResult:
    """Run the replay graph over one drive; see the module docstring. ``keep_messages``: keep every
    Detection and BearingProfile in the result (memory grows with the drive; tests and benches)."""
    from vehicle_nlos.runtime import DeterministicExecutor, apply_overrides, build, load_launch

    d = drive_format.load(drive_path)
    duration_ok = duration is None or (math.isfinite(duration) and duration > 0)
    if not (math.isfinite(start) and start >= 0 and duration_ok):
        raise ConfigError(f"start {start} / duration {duration}", key="start/duration",
                          expected="start >= 0 and duration > 0 seconds, finite")
    if can_log and Path(can_log).suffix != ".log":
        raise ConfigError("the CAN log must be a candump -L file", file=can_log, key="--can-log",
                          expected="a path ending in .log")
    out_dir = Path(out) if out else None
    with_truth = out_dir is not None and d.truth_path.exists()  # drawn at the end, held against the drive first
    known = drive_format.frame_count(d) if start or progress or with_truth else None  # opens the video: once
    if start and known is not None and d.fps and start >= known / d.fps:  # before anything is opened or written
        raise ConfigError(f"no frame to replay from {start} s on", file=d.path, key="start",
                          expected=f"a start within the drive ({known} frames)")
    truth = None
    if out_dir:
        if with_truth:  # a malformed one is refused before the replay, not after
            truth = drive_format.load_truth(d.truth_path, drive=d, video_frames=known)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot make the output folder: {exc.strerror or exc}", file=out_dir, key="out",
                              expected="a folder that can be written") from None
    staged: dict[Path, Path] = {}  # output -> the file the run writes it to, renamed when the run has ended
    for final in ([Path(can_log).resolve()] if can_log else []) + ([out_dir / "recording.mcap", out_dir / "alerts.csv"]
                                                                   if out_dir else []):
        if final.is_dir():
            log = final.suffix == ".log"
            raise ConfigError(f"cannot write the {'CAN log' if log else 'recording'}: it is a folder", file=final,
                              key="--can-log" if log else "out", expected="a file path")
        staged[final] = partial_path(final)
    args = {"drive": str(d.path), "can_log": str(staged[Path(can_log).resolve()]) if can_log else ""}
    overrides = [f"camera_ingest.start_s:={start}"] if start else []
    if duration is not None:
        overrides.append(f"camera_ingest.duration_s:={duration}")
    specs = apply_overrides(load_launch(launch_file or project_share() / LAUNCH_FILE, args),
                            [*overrides, *params])
    executor = DeterministicExecutor()
    build(specs, executor)
    try:
        log = ReplayLog(out_dir, staged[out_dir / "alerts.csv"] if out_dir else None, keep_messages=keep_messages)
    except OSError as exc:
        raise ConfigError(f"cannot write alerts.csv: {exc.strerror or exc}", file=out_dir, key="out",
                          expected="a folder that can be written") from None
    try:  # every way out closes the log (its spill files, alerts.csv if a failure left it open)
        result = ReplayResult(drive=d, log=log)
        log.attach(executor)
        try:
            executor.start()  # the nodes' set-up (the drive's frames opened) before anything is written into --out
        except BaseException:
            _discard(staged)
            raise
        recording = None
        if out_dir:
            from vehicle_nlos.record import Recording

            try:
                recording = Recording(staged[out_dir / "recording.mcap"], background=True,  # on the second core
                                      camera_k=d.camera.K)
            except (OSError, RuntimeError) as exc:  # foxglove's own errors are RuntimeErrors
                executor.stop()
                _discard(staged)
                raise ConfigError(f"cannot write the recording: {exc}", file=out_dir / "recording.mcap",
                                  key="out", expected="a folder that can be written") from None
            recording.attach(executor)
        frames = _FrameCounter()
        executor.subscribe("/camera/image_raw", frames)
        executor.subscribe("/ground/patch", frames.patch)
        bar = None
        if progress:
            from vehicle_nlos.progress import ProgressBar

            bar = ProgressBar(f"replay {d.path.parent.name}")
        total = _frames_in_span(known, d.fps, start, duration) if bar else None
        drawn = 0
        wall0 = time.perf_counter()
        ended = False  # the drive's end or Ctrl-C, not a failure inside the run
        try:
            while executor.step():
                if realtime and frames.first_stamp is not None:
                    lag = (frames.last_stamp - frames.first_stamp) - (time.perf_counter() - wall0)
                    if lag > 0:
                        time.sleep(lag)
                if bar and frames.n % 10 == 0 and frames.n != drawn:  # each 10th frame once (a frame is many steps)
                    drawn = frames.n
                    bar(frames.n, total)
            ended = True
        except KeyboardInterrupt:  # Ctrl-C: stop here, and keep what was replayed (outputs, summary)
            result.interrupted = ended = True
        except BaseException as exc:
            with contextlib.suppress(OSError):  # a full disk fails alerts.csv's last flush too: closed quietly here
                log.close_csv()
            if staged:
                kept = ", ".join(str(part) for part in staged.values() if part.exists())
                exc.add_note(f"the outputs of an earlier run are kept; this run's, until it failed: {kept}")
            if isinstance(exc, OSError) and exc.errno in _WRITE_ERRORS:  # writing alerts.csv / the profiles' spill
                raise ConfigError(f"cannot write the outputs: {exc.strerror or exc} (an earlier run's are kept; "
                                  f"this run's, until it failed, under their .partial names)", file=out_dir or can_log,
                                  key="out" if out_dir else "--can-log",
                                  expected="a folder with room to write") from exc
            raise
        finally:
            executor.stop()
            result.wall_s = time.perf_counter() - wall0
            if recording:
                try:
                    recording.close()
                except (OSError, RuntimeError) as exc:  # a full disk: the rest is still written and reported
                    result.problems.append(f"{out_dir / 'recording.mcap'}: {exc.__cause__ or exc}")
                    staged[out_dir / "recording.mcap"].unlink(missing_ok=True)
            log.close_csv()
            if ended:
                _publish_staged(staged, result)
            if bar:
                bar(frames.n, frames.n)
                bar.close()
        # Ctrl-C can cut a frame short between the camera and the detector: the frames replayed are those decided
        n = min(frames.n, log.decided) if result.interrupted else frames.n
        result.frames, result.decoded = n, min(frames.valid, n)
        if not frames.n and not result.interrupted:
            raise ConfigError(f"no frame to replay from {start} s on" if start else "the drive has no frames",
                              file=d.path, key="start" if start else "video",
                              expected=f"a start within the drive ({known or 'its'} frames)"
                              if start else "a video with frames")
        result.drive_s = result.frames / d.fps if d.fps else frames.last_stamp - (frames.first_stamp or 0.0)
        result.report = executor.report()
        if out_dir:
            write_outputs(result, out_dir, frames.first, truth)
        return result
    finally:
        with contextlib.suppress(OSError):  # a full disk: the error that ended the run is the one to report
            log.close()


def partial_path(path: Path) -> Path:
    """Where a replay writes ``path`` while it runs (``can.log`` -> ``can.partial.log``): an output of an
    earlier run stays whole until this run has ended, and is kept if this one fails inside."""
    return path.with_name(f"{path.stem}.partial{path.suffix}")


_WRITE_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG}


def _discard(staged: dict[Path, Path]) -> None:
    """Remove what a run that never started wrote under the partial names (what cannot be removed, on
    a read-only filesystem, was not written either: the error that stopped the run is the one to report)."""
    for part in staged.values():
        with contextlib.suppress(OSError):
            part.unlink(missing_ok=True)


def _publish_staged(staged: dict[Path, Path], result: ReplayResult) -> None:
    """Move each output the run wrote under its partial name onto its own name."""
    for final, part in staged.items():
        if not part.exists():  # the recording that could not be closed; a CAN log never opened
            continue
        try:
            part.replace(final)
        except OSError as exc:
            result.problems.append(f"{final}: {exc.strerror or exc} (this run's is {part})")
            continue
        if final.suffix != ".log":  # the CAN log is named by --can-log, not listed with --out's files
            result.written.append(final)


def write_outputs(result: ReplayResult, out_dir: Path, first: tuple[msgs.Image, msgs.GroundPatch] | None,
                  truth: drive_format.Truth | None = None) -> None:
    """overlay.png (``first``: a frame and its patch), profiles.npz and spacetime.png (with ``truth``
    drawn in; from the profiles ``result.log`` spilled) beside the recording and alerts.csv. Each that is
    made goes into ``result.written``; one that cannot be (a full disk) into ``result.problems``, and the
    others are still made."""
    import cv2

    from vehicle_nlos import geometry, overlay, spacetime

    def attempt(name: str, make: Callable[[Path], object]) -> None:
        path = out_dir / name
        part = partial_path(path)  # a file cut short (a full disk) never takes the name
        try:
            if make(part) is False:  # cv2.imwrite says False
                raise OSError("could not be written")
            part.replace(path)
            result.written.append(path)
            return
        except ConfigError as exc:  # already names the file
            result.problems.append(str(exc).replace(part.name, path.name))
        except (OSError, ValueError, cv2.error) as exc:
            result.problems.append(f"{path}: {exc}")
        for stale in (part, path):  # nor is an earlier run's left beside this one's (as those not made, below)
            with contextlib.suppress(OSError):
                stale.unlink(missing_ok=True)

    if first is not None:
        image, patch = first
        region = geometry.Region(*patch.rho_range) if patch.rho_range else geometry.Region()
        attempt("overlay.png", lambda path: cv2.imwrite(str(path), overlay.draw(image.image, patch.H, region)))
    table = result.log.table()
    made = {"overlay.png": first is not None, "profiles.npz": table is not None, "spacetime.png": table is not None}
    for name in (n for n, ok in made.items() if not ok):  # not left from an earlier run beside this one's
        (out_dir / name).unlink(missing_ok=True)
    if table is None:
        return
    attempt("profiles.npz", lambda path: spacetime.save_profiles(
        path, table.t, table.bearings_deg, table.x, std=table.std, valid=table.valid, level=table.level))
    tracks, emerge = spacetime.truth_tracks(truth) if truth is not None else ([], [])
    attempt("spacetime.png", lambda path: spacetime.write_spacetime_png(
        path, table.t, table.bearings_deg, table.x, truth=tracks, emerge=emerge, level=table.level,
        title=f"{result.drive.path.parent.name}: hidden bearing profile"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("drive", type=Path, help="drive.yaml (shared/spec/drive-format.md)")
    p.add_argument("--can-log", type=Path, help="write every CAN frame sent to FILE.log (candump -L, drive time)")
    p.add_argument("--out", type=Path, help="write recording.mcap, spacetime.png, overlay.png, alerts.csv, "
                                            "profiles.npz here")
    p.add_argument("--realtime", action="store_true", help="pace frames at the drive's own rate")
    p.add_argument("--start", type=float, default=0.0,
                   help="begin at S seconds of drive (the stabiliser still tracks the frames before it: the "
                        "drive's image_to_ground is its first frame's)")
    p.add_argument("--duration", type=float, help="replay only D seconds")
    p.add_argument("--param", action="append", default=[], metavar="NODE.KEY:=VALUE",
                   help="override a node parameter (repeatable)")


def run(args: argparse.Namespace) -> int:
    result = replay(args.drive, can_log=args.can_log, out=args.out, realtime=args.realtime, start=args.start,
                    duration=args.duration, params=args.param, progress=sys.stderr.isatty())
    print(result.summary())
    if result.interrupted:
        print(f"interrupted (Ctrl-C) after {result.frames} frames: the outputs hold those")
    if args.out and result.written:
        names = ", ".join(p.name + (" (open in Foxglove)" if p.suffix == ".mcap" else "") for p in result.written)
        print(f"outputs in {args.out}/: {names}")
    if args.can_log:
        print(f"CAN log: {args.can_log} (decode with `vehicle-nlos listen --log {args.can_log}`)")
    if result.problems:
        raise ConfigError("could not write " + "; ".join(result.problems), key="out")
    if result.interrupted:
        return 130
    if not result.decoded:  # replayed, all UNAVAILABLE, outputs written: but the drive is not what it should be
        raise ConfigError(f"none of its {result.frames} frames could be decoded (the warnings above say why)",
                          file=result.drive.path, key="video", expected="frames the camera sources can read")
    return 0
