"""Replay throughput, per-node cost, frame-to-CAN latency and memory flatness (issue 8's targets).

One run, on the same drive per image size (960x540 and 1280x720 by default):

1. decode-only frames/s: the drive's video read through `vehicle_nlos.camera`
   (mono8), no graph: the ceiling for replay speed;
2. full replay frames/s: `vehicle_nlos.replay.replay` of the same drive
   (launch/replay.launch.yaml on the DeterministicExecutor), the ratio to (1)
   (each decode run is paired with the replay run right after it; the median of
   the pairs' ratios is the figure, since the machine's speed can change between
   runs and the best of each can come from different phases),
   the per-node processing time in ms/frame (the executor's monitor;
   camera_ingest's is the decode its read-ahead thread did not hide, the
   remainder is the executor's own; the stabiliser's is what it did not
   hand to its tracker process) and the peak RSS of the replay (the
   tracker process's peak added);
3. frame-to-CAN latency on the ThreadedExecutor: the replay graph with
   camera_ingest replaced by a bench source that publishes one frame of the same
   video every 1/30 s, decoding each at its tick (as a camera driver's grabber
   thread decodes a frame when it arrives, after the graph has finished the one
   before) and stamping it with CLOCK_MONOTONIC at publish, and can_alert
   by a subclass that timestamps, after each send returned, (a) every
   detection taken (the alert state that the next NLOS_ALERT carries; a
   level change is sent inside this call) and (b) the level-change
   NLOS_ALERT frames themselves; every processing node's message callbacks
   are timed per frame, so each latency splits into the nodes' own time for
   that frame and the time it waited (``--compare-queued``: the same with a
   thread hand-over per node, ``ThreadedExecutor(inline=False)``;
   ``--compare-decode-ahead``: the same with a read-ahead thread decoding
   frame k+1 as soon as frame k is taken, i.e. beside the graph's work on
   frame k, which a camera at 30 fps does not do (this bench's model before;
   ~2-3 ms more p50 at 960x540);
   ``--compare-predecoded``: the same with the camera's frames decoded before
   the run, i.e. without the host decoding at all, as with DepthAI);
4. memory flatness: the bench drive looped through the deterministic
   executor for 10 minutes of drive time, faster than real time (within the
   60-s video the ping-pong of the rendered frames has no jump, but the video
   ends at frame 19 of its 178-frame cycle, so each restart, once a drive
   minute, jumps back 19 frames, 0.63 s of camera motion at once); the RSS of
   the process and its children (the stabiliser's tracker process) is
   sampled at every drive-minute and minute 10 is compared with minute 1.
   The run is observed as ``replay --out`` observes it (`replay_log.ReplayLog`
   writing alerts.csv and spilling the profiles, the Foxglove recording), so
   what the command keeps for its outputs is in the figure
   (``--compare-kept-messages``: again, keeping every Detection and
   BearingProfile in memory, as the replay did before `replay_log`);

Drives: the scenario sim_data/scenarios/moving_approach.yaml is rendered
natively at each size (3 s of unique frames from t=3.5 s, the person
approaching and emerging, encoded with the scenario's codec as a ping-pong to
60 s; drive.yaml gets the exact first-frame homography) once into a cache
folder (~/.cache/vehicle_nlos/bench, or $VEHICLE_NLOS_BENCH_CACHE); a first
run spends ~2 min rendering. 60 s, not the sim drives' 12: a replay's fixed
start-up (imports, the graph, the tracker process, the first keyframe, ~0.4 s)
was 10-15% of a 12-s replay's wall time, which a recorded drive of minutes
does not pay per frame.

Also printed, as a diagnostic: the replay in a child process with
OPENBLAS_NUM_THREADS=1 (OpenBLAS's thread pool slows the nodes' small matrix
products down on 2 busy cores); with ``--compare-blocks``, the replay and the
latency with ``stabilizer.sample_max_width`` 640 (the ground sampled in 2x2
pixel blocks at these sizes: faster, but less sensitive, see geometry.py).

The machine is shared (2 cores, other jobs running): absolute figures are
noisy; the ratios measured in this one run are what the targets compare.

    python bench/throughput.py [--sizes 960x540,1280x720] [--repeat 2] [--skip-memory] [--skip-latency]
                               [--latency-s 20] [--compare-queued] [--compare-decode-ahead] [--compare-predecoded]
                               [--compare-blocks]
                               [--memory-minutes 10] [--memory-size 960x540] [--compare-kept-messages]

At the end, one summary table with the figures issue 8 names, then the targets.

Run time: decode + replay + 20 s of latency per size, plus the memory run,
which takes 18000 frames / (replay frames/s): 2.5 min at the 120 frames/s
target, much longer while the replay is slower (``--skip-memory``, or
``--sizes "" --skip-latency`` for the memory run alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from vehicle_nlos import drive as drive_format
from vehicle_nlos.camera import source_for_drive
from vehicle_nlos.camera.readahead import ReadAhead
from vehicle_nlos.msgs import Detection, Image
from vehicle_nlos.nodes.can_alert import CanAlert
from vehicle_nlos.runtime import (DeterministicExecutor, NodeSpec, Param, SourceNode, ThreadedExecutor, build,
                                  load_launch, registry)

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "sim_data" / "scenarios" / "moving_approach.yaml"
WINDOW_START_S = 3.5  # rendered window: the person approaches and emerges (t_emerge ~5.6 s)
UNIQUE_S = 3.0
DRIVE_S = 60.0
BENCH_PKG = "vehicle_nlos_bench"
WARMUP_S = 1.0  # latency: the first second (first keyframe, first allocations) is left out
TARGET_RATIO = 0.5
TARGET_FPS_960 = 120.0
BLOCKS_WIDTH = 640  # --compare-blocks: stabilizer.sample_max_width
TARGET_P99_MS = 20.0
TARGET_MEM = 0.10
NO_IMAGE = np.zeros((0, 0), np.uint8)  # an invalid frame's image, as camera_ingest publishes it


# ====================================================================== memory figures


def _status_kb(key: str, pid: str = "self") -> int:
    """A field of /proc/PID/status in kB (VmRSS: now, VmHWM: peak)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/{pid}/status")


def _children_rss_kb() -> int:
    """VmRSS (kB) of this process's live child processes (the stabiliser's tracker process)."""
    total = 0
    for task in Path("/proc/self/task").iterdir():
        try:
            pids = (task / "children").read_text().split()
        except OSError:  # the thread ended meanwhile
            continue
        for pid in pids:
            try:
                total += _status_kb("VmRSS", pid)
            except (OSError, RuntimeError):  # it ended meanwhile
                pass
    return total


def _children_cpu_s() -> float:
    """CPU seconds of this process's finished, reaped child processes."""
    t = os.times()
    return t.children_user + t.children_system


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux clear_refs 5), so the next peak is one phase's."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


# ====================================================================== the bench drive


def cache_dir() -> Path:
    env = os.environ.get("VEHICLE_NLOS_BENCH_CACHE")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "vehicle_nlos"
    return base / "bench"


def rendered(scenario, folder: Path) -> Path:
    """The drive.yaml of `vehicle_nlos.sim.scenario.Scenario` ``scenario`` rendered into the cache folder
    ``folder``, rendered now unless the folder has one. The render goes to a folder beside it, moved into
    place when complete, so an interrupted one is not taken for a drive."""
    import shutil

    from vehicle_nlos.sim.simulate import render_drive

    if not (folder / "drive.yaml").exists():
        partial = folder.with_name(folder.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        partial.parent.mkdir(parents=True, exist_ok=True)
        render_drive(scenario, partial)
        partial.replace(folder)
    return folder / "drive.yaml"


def pingpong(n: int, total: int) -> list[int]:
    """Frame order 0..n-1, n-2..1, 0.. of length ``total``: no jump, no repeated frame."""
    cycle = list(range(n)) + list(range(n - 2, 0, -1))
    return [cycle[k % len(cycle)] for k in range(total)]


def bench_drive(width: int, height: int) -> Path:
    """The cached bench drive at ``width`` x ``height`` (rendered now if absent); its drive.yaml."""
    from vehicle_nlos.sim.codec import VideoWriter
    from vehicle_nlos.sim.scenario import load_scenario
    from vehicle_nlos.sim.simulate import make_renderer

    text = SCENARIO.read_bytes()
    key = hashlib.sha256(text + f"{width}x{height} {WINDOW_START_S} {UNIQUE_S} {DRIVE_S} v1".encode()).hexdigest()
    folder = cache_dir() / f"{SCENARIO.stem}_{width}x{height}_{key[:10]}"
    yaml_path = folder / "drive.yaml"
    if yaml_path.exists():
        return yaml_path
    folder.mkdir(parents=True, exist_ok=True)
    sc = load_scenario(SCENARIO)
    sc = dataclasses.replace(sc, camera=dataclasses.replace(sc.camera, width=width, height=height))
    t0 = time.perf_counter()
    renderer, sensor = make_renderer(sc)
    frames, H0 = [], None
    for k in range(int(round(UNIQUE_S * sc.fps))):
        t = WINDOW_START_S + k / sc.fps
        f = renderer.render(t)
        frames.append(sensor.expose(f.radiance, t))
        if H0 is None:
            H0 = f.pose.image_to_ground(renderer.K)
    video = folder / f"video{sc.codec.suffix}"
    partial = folder / f".partial{sc.codec.suffix}"
    writer = VideoWriter(partial, sc.codec, width, height, sc.fps)
    for i in pingpong(len(frames), int(round(DRIVE_S * sc.fps))):
        writer.write(frames[i])
    writer.close()
    partial.replace(video)
    d = drive_format.Drive(path=yaml_path, video=video, fps=sc.fps, image_to_ground=H0,
                           camera=drive_format.CameraInfo(width=width, height=height, K=renderer.K))
    drive_format.save(d)
    print(f"  rendered {len(frames)} frames at {width}x{height} into {folder} ({time.perf_counter() - t0:.0f} s)")
    return yaml_path


# ====================================================================== 1. decode only


def decode_only(drive_yaml: Path) -> tuple[float, float, int]:
    """Reading the drive's whole video (mono8) through its camera source: frames per wall second,
    frames per CPU second of the process (less sensitive to other jobs), and the count."""
    with source_for_drive(drive_format.load(drive_yaml), encoding="mono8") as src:
        n = 0
        t0, c0 = time.perf_counter(), time.process_time()
        while src.read() is not None:
            n += 1
        return n / (time.perf_counter() - t0), n / (time.process_time() - c0), n


# ====================================================================== 2. full replay


@dataclasses.dataclass
class ReplayFigures:
    fps: float
    cpu_fps: float  # frames per CPU second of the whole replay() call (graph set-up included), child processes too
    frames: int
    wall_s: float
    node_ms: dict[str, float]  # node -> ms per frame
    peak_rss_mb: float  # this process's peak plus the largest child process's (the tracker process)
    base_rss_mb: float
    alerts: list[str]


def node_ms_per_frame(report: str, frames: int) -> dict[str, float]:
    """Per-node ms/frame from the monitor's report table (calls x mean / frames)."""
    out: dict[str, float] = {}
    in_nodes = False
    for line in report.splitlines():
        cols = line.split()
        if cols[:2] == ["node", "calls"]:
            in_nodes = True
        elif in_nodes and len(cols) >= 3:
            out[cols[0]] = int(cols[1]) * float(cols[2]) / max(frames, 1)
    return out


def full_replay(drive_yaml: Path, launch_file: Path | None, params: tuple[str, ...] = ()) -> ReplayFigures:
    from vehicle_nlos.replay import replay

    peak_ok = reset_peak_rss()
    base = _status_kb("VmRSS")
    child_peak = [0]
    done = threading.Event()

    def watch_children() -> None:  # the tracker process's peak RSS, sampled (it ends with the replay)
        while not done.wait(0.05):
            child_peak[0] = max(child_peak[0], _children_rss_kb())

    watcher = threading.Thread(target=watch_children, daemon=True)
    watcher.start()
    c0 = time.process_time() + _children_cpu_s()
    try:
        r = replay(drive_yaml, launch_file=launch_file, params=params)
    finally:
        done.set()
        watcher.join()
    cpu_s = time.process_time() + _children_cpu_s() - c0
    peak = _status_kb("VmHWM") + child_peak[0] if peak_ok else float("nan")
    alerts = [f"{a.level.name}@{a.t:.1f}s" for a in r.alerts]
    return ReplayFigures(r.fps, r.frames / cpu_s, r.frames, r.wall_s, node_ms_per_frame(r.report, r.frames),
                         peak / 1024, base / 1024, alerts)


def replay_fps_single_blas_thread(drive_yaml: Path, launch_file: Path | None) -> float:
    """Replay frames/s in a child process with OPENBLAS_NUM_THREADS=1 (must be set before numpy loads).

    Diagnostic: OpenBLAS's default thread pool makes small matrix products
    (45x45 inverses, 360x46 gains) far slower on 2 busy cores than on one thread.
    """
    code = ("import sys, logging; logging.basicConfig(level=logging.ERROR)\n"
            "from vehicle_nlos.replay import replay\n"
            "r = replay(sys.argv[1], launch_file=sys.argv[2] or None); print(r.fps)")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code, str(drive_yaml), str(launch_file or "")], env=env,
                         capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


# ====================================================================== 3. latency (threaded)


class PacedCamera(SourceNode):
    """Bench source: plays a drive's video (looping) at one frame per 1/fps s of wall time, stamped with
    CLOCK_MONOTONIC at publish (the live cameras' clock), like a camera driver would.

    ``predecoded_s`` 0: the video is decoded while the graph runs. By default (``decode_ahead`` false)
    frame k is decoded when its tick comes, in this source's thread, and published (stamped) once it is
    decoded: as a V4L2 driver's grabber thread decodes an MJPG frame when the frame arrives, 1/fps s after
    the one before, when the graph has finished that one. ``decode_ahead``: a read-ahead thread decodes the
    next frames as soon as one is taken, so frame k+1 is decoded while the graph works on frame k, which no
    camera at this rate does (the old model, a diagnostic). ``predecoded_s`` > 0: that many seconds of
    frames are decoded before the run and played back and forth (as a DepthAI camera hands over frames
    its own chip made): the graph's latency without the host decoding."""

    PARAMS = {
        "drive": Param("", "drive.yaml whose video is played"),
        "fps": Param(30.0, "publish rate (frames/s)", min=1.0, max=1000.0),
        "duration_s": Param(20.0, "stop after this many seconds", min=0.1),
        "predecoded_s": Param(0.0, "decode this many seconds up front and loop them (0: decode live)", min=0.0),
        "decode_ahead": Param(False, "decode live in a read-ahead thread, the next frame while the graph works on "
                                     "this one (false: each frame at its tick)"),
    }

    def on_start(self) -> None:
        self.pub = self.create_publisher("camera/image_raw")
        self.drive = drive_format.load(self.param("drive"))
        self.src = source_for_drive(self.drive, encoding="mono8")
        if self.param("decode_ahead") or self.param("predecoded_s"):
            self.src = ReadAhead(self.src, depth=2)
        self.src.open()
        self.frames = []
        if self.param("predecoded_s"):
            count = int(self.param("predecoded_s") * self.drive.fps)
            while len(self.frames) < count and (frame := self.src.read()) is not None:
                self.frames.append(frame)
            self.src.close()
        self.period = 1.0 / self.param("fps")
        self.n = int(self.param("duration_s") * self.param("fps"))
        self.seq = 0
        self.t0: float | None = None
        self.late = 0  # ticks missed because decoding + publishing took longer than a period

    def _next_frame(self):
        if self.frames:  # back and forth, as pingpong() orders the bench video
            n = len(self.frames)
            k = self.seq % max(2 * n - 2, 1)
            return self.frames[k if k < n else 2 * n - 2 - k]
        frame = self.src.read()
        if frame is None:  # loop the video
            self.src.close()
            self.src.open()
            frame = self.src.read()
        return frame

    def poll(self) -> bool:
        if self.seq >= self.n:
            return False
        if self.t0 is None:
            self.t0 = time.monotonic()
        wait = self.t0 + self.seq * self.period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        elif wait < -self.period:
            self.late += 1
        frame = self._next_frame()  # at the tick (from the read-ahead's queue with decode_ahead)
        stamp = time.monotonic()
        self.pub.publish(Image(stamp=stamp, seq=self.seq, valid=frame.valid,
                               image=frame.image if frame.valid else NO_IMAGE, encoding="mono8"))
        self.seq += 1
        return True

    def on_stop(self) -> None:
        self.src.close()


class TimedCanAlert(CanAlert):
    """can_alert, timing each detection and each NLOS_ALERT send against the camera frame's stamp."""

    def on_start(self) -> None:
        super().on_start()
        from vehicle_nlos.can.alerts import ALERT

        self.alert_id = self.logic.codec.frame_id(ALERT)
        self.det_latency: list[tuple[int, float, float]] = []  # (seq, frame stamp, s from publish to taken)
        self.event_latency: list[float] = []  # s from frame publish to its level-change NLOS_ALERT sent
        self.event_frames: list[tuple[float, str]] = []  # the frame stamp, and the frame and level, of each
        self.cyclic_age: list[float] = []  # age of the frame behind each periodic NLOS_ALERT when sent
        self._handling: float | None = None
        self._last_stamp: float | None = None

    def on_detection(self, msg: Detection) -> None:
        self._handling = msg.stamp
        sent = len(self.event_latency)
        super().on_detection(msg)
        if len(self.event_latency) > sent:
            self.event_frames.append((msg.stamp, f"frame {msg.seq} {msg.level.name}"))
        self._handling = None
        self._last_stamp = msg.stamp
        self.det_latency.append((msg.seq, msg.stamp, time.monotonic() - msg.stamp))

    def _transmit(self, frame, now: float) -> bool:
        ok = super()._transmit(frame, now)
        if ok and frame.arbitration_id == self.alert_id:
            t = time.monotonic()
            if self._handling is not None:
                self.event_latency.append(t - self._handling)
            elif self._last_stamp is not None:
                self.cyclic_age.append(t - self._last_stamp)
        return ok


def _swap(specs: list[NodeSpec], name: str, exec_name: str, params: dict | None = None) -> list[NodeSpec]:
    out = []
    for s in specs:
        if s.name == name:
            s = dataclasses.replace(s, pkg=BENCH_PKG, exec=exec_name,
                                    params=s.params if params is None else params,
                                    param_sources={} if params is not None else s.param_sources)
        out.append(s)
    return out


def _launch(drive_yaml: Path, launch_file: Path | None) -> list[NodeSpec]:
    from vehicle_nlos.replay import LAUNCH_FILE, project_share

    return load_launch(launch_file or project_share() / LAUNCH_FILE, {"drive": str(drive_yaml), "can_log": ""})


def pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))] if v else float("nan")


def with_callback_timing(cls: type, work: dict[int, float], mine: dict[int, float] | None = None) -> type:
    """A subclass of node class ``cls`` adding the time of each message callback to ``work[msg.seq]``,
    so a frame's latency splits into the nodes' own time for it and the time it waited (and, given
    ``mine``, to ``mine[msg.seq]``: this node's own part)."""

    class Timed(cls):
        def create_subscription(self, topic, callback, **kwargs):
            @functools.wraps(callback)
            def timed(msg) -> None:
                t0 = time.perf_counter()
                try:
                    callback(msg)
                finally:
                    dt = time.perf_counter() - t0
                    work[msg.seq] = work.get(msg.seq, 0.0) + dt
                    if mine is not None:
                        mine[msg.seq] = mine.get(msg.seq, 0.0) + dt

            return super().create_subscription(topic, timed, **kwargs)

    Timed.__name__ = Timed.__qualname__ = f"Timed{cls.__name__}"
    return Timed


@dataclasses.dataclass
class LatencyFigures:
    published: int
    detections: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    work_p50_ms: float  # the nodes' own callback time for one frame
    work_p99_ms: float
    wait_p50_ms: float  # latency minus that: queues, thread and GIL hand-overs, the OS scheduler
    wait_p99_ms: float
    events: list[float]  # level-change sends after the first WARMUP_S, as for p50 and p99
    event_frames: list[str]  # the frame and level of each
    start_events: list[str]  # the ones left out: latency, frame and level (the first frame pays the set-up)
    node_ms: dict[str, tuple[float, float]]  # per node, p50 and p99 of its own time for a frame (the frames kept)
    cyclic_p50_ms: float
    cyclic_p99_ms: float
    late_ticks: int
    dropped: int


def latency(drive_yaml: Path, launch_file: Path | None, seconds: float, inline: bool = True,
            predecoded_s: float = 0.0, stabilizer: dict | None = None, decode_ahead: bool = False) -> LatencyFigures:
    specs = _launch(drive_yaml, launch_file)
    specs = _swap(specs, "camera_ingest", "paced_camera", {"drive": str(drive_yaml), "fps": 30.0,
                                                           "duration_s": seconds, "predecoded_s": predecoded_s,
                                                           "decode_ahead": decode_ahead})
    work: dict[int, float] = {}
    by_node: dict[str, dict[int, float]] = {}
    timed_specs = []
    for spec in specs:
        if spec.name == "stabilizer":  # live, as in launch/vehicle.launch.yaml: no child process to wait for
            spec = dataclasses.replace(spec, params={**spec.params, "tracker_process": False, **(stabilizer or {})})
        cls = registry.resolve(spec.pkg, spec.exec)
        if not issubclass(cls, SourceNode):
            exec_name = f"timed_{spec.exec}"
            registry.register_node(BENCH_PKG, exec_name, with_callback_timing(
                TimedCanAlert if spec.name == "can_alert" else cls, work, by_node.setdefault(spec.name, {})))
            spec = dataclasses.replace(spec, pkg=BENCH_PKG, exec=exec_name)
        timed_specs.append(spec)
    ex = ThreadedExecutor(shutdown_timeout_s=2.0, inline=inline)
    build(timed_specs, ex)
    ex.run(until_sources_done=True, handle_signals=False, duration_s=seconds * 3 + 10)
    cam = next(n for n in ex.nodes if isinstance(n, PacedCamera))
    can_node = next(n for n in ex.nodes if isinstance(n, TimedCanAlert))
    t_start = cam.t0 + WARMUP_S
    kept = [(seq, dt) for seq, stamp, dt in can_node.det_latency if stamp >= t_start]
    lat = [dt for _, dt in kept]
    own = [work.get(seq, 0.0) for seq, _ in kept]
    wait = [dt - w for (_, dt), w in zip(kept, own)]
    dropped = sum(ex.topic_stats(t).dropped for t in ex.monitor.topics())
    ms = 1e3
    events = [(dt * ms, what) for dt, (stamp, what) in zip(can_node.event_latency, can_node.event_frames)
              if stamp >= t_start]
    start = [f"{dt * ms:.1f} ms ({what})" for dt, (stamp, what) in zip(can_node.event_latency, can_node.event_frames)
             if stamp < t_start]
    node_ms = {}
    for name, times in by_node.items():
        mine = [times.get(seq, 0.0) for seq, _ in kept]
        node_ms[name] = (pct(mine, 0.5) * ms, pct(mine, 0.99) * ms)
    return LatencyFigures(cam.seq, len(can_node.det_latency), pct(lat, 0.5) * ms, pct(lat, 0.99) * ms,
                          max(lat, default=float("nan")) * ms, pct(own, 0.5) * ms, pct(own, 0.99) * ms,
                          pct(wait, 0.5) * ms, pct(wait, 0.99) * ms, [e for e, _ in events],
                          [what for _, what in events], start, node_ms, pct(can_node.cyclic_age, 0.5) * ms,
                          pct(can_node.cyclic_age, 0.99) * ms, cam.late, dropped)


def print_latency(lat: LatencyFigures, seconds: float, label: str) -> None:
    print(f"  threaded executor ({label}), camera at 30 fps for {seconds:.0f} s ({lat.published} frames "
          f"published, {lat.detections} detections reached can_alert, {lat.dropped} dropped by keep-last "
          f"queues, {lat.late_ticks} late ticks):")
    print(f"    frame publish -> detection taken by can_alert (the alert state the next NLOS_ALERT sends; "
          f"first {WARMUP_S:.0f} s left out): p50 {lat.p50_ms:.1f} ms, p99 {lat.p99_ms:.1f} ms, "
          f"max {lat.max_ms:.1f} ms")
    print(f"      = the nodes' own time for the frame  p50 {lat.work_p50_ms:5.1f} ms, p99 {lat.work_p99_ms:5.1f} ms")
    print(f"      + waiting (queues, hand-overs, CPU)  p50 {lat.wait_p50_ms:5.1f} ms, p99 {lat.wait_p99_ms:5.1f} ms")
    nodes = sorted(lat.node_ms.items(), key=lambda kv: -kv[1][0])
    print("      the nodes' own time, p50 / p99 ms: " + ", ".join(f"{n} {a:.1f} / {b:.1f}" for n, (a, b) in nodes))
    ev = ", ".join(f"{e:.1f} ({what})" for e, what in zip(lat.events, lat.event_frames)) or "none"
    print(f"    frame publish -> level-change NLOS_ALERT sent (sent at once; first {WARMUP_S:.0f} s left out): "
          f"{len(lat.events)} frames: {ev} ms")
    if lat.start_events:
        print(f"      left out, in the first {WARMUP_S:.0f} s (frame 0 also sets the stabiliser up): "
              f"{', '.join(lat.start_events)}")
    print(f"    periodic NLOS_ALERT (10 Hz cycle): age of its frame when sent p50 {lat.cyclic_p50_ms:.1f} ms, "
          f"p99 {lat.cyclic_p99_ms:.1f} ms (bounded by the 100 ms cycle + the above)")


# ====================================================================== 4. memory flatness


class LoopedDrive(SourceNode):
    """Bench source: a drive's video looped for ``minutes`` of drive time (frame k at k/fps), with
    the RSS of the process and its children (the tracker process) sampled at every drive-minute.
    Not seamless: the bench video (`pingpong` of UNIQUE_S = 3 s of frames to DRIVE_S = 60 s) ends 19
    frames into a 178-frame cycle, so each restart jumps back from frame 19 to frame 0 (0.63 s of camera
    motion at once, once a drive minute)."""

    PARAMS = {
        "drive": Param("", "drive.yaml whose video is looped"),
        "minutes": Param(10.0, "drive time to run (min)", min=0.1),
    }

    def on_start(self) -> None:
        self.pub = self.create_publisher("camera/image_raw")
        self.drive = drive_format.load(self.param("drive"))
        self.src = ReadAhead(source_for_drive(self.drive, encoding="mono8"))  # as camera_ingest reads files
        self.src.open()
        self.n = int(self.param("minutes") * 60 * self.drive.fps)
        self.k = 0
        self.rss_mb: list[tuple[float, float, float]] = []  # (drive minute, RSS MB, wall s)
        self.wall0 = time.perf_counter()

    def poll(self) -> bool:
        if self.k >= self.n:
            return False
        frame = self.src.read()
        if frame is None:
            self.src.close()
            self.src.open()
            frame = self.src.read()
        stamp = self.k / self.drive.fps
        self.pub.publish(Image(stamp=stamp, seq=self.k, valid=frame.valid,
                               image=frame.image if frame.valid else NO_IMAGE, encoding="mono8"))
        self.k += 1
        if self.k % int(60 * self.drive.fps) == 0:
            self.rss_mb.append((self.k / self.drive.fps / 60, (_status_kb("VmRSS") + _children_rss_kb()) / 1024,
                                time.perf_counter() - self.wall0))
            print("  drive minute {:.0f}: RSS {:.0f} MB ({:.0f} s wall)".format(*self.rss_mb[-1]), flush=True)
        return True

    def on_stop(self) -> None:
        self.src.close()


def memory(drive_yaml: Path, launch_file: Path | None, minutes: float, keep_messages: bool = False) -> LoopedDrive:
    """The replay graph on the looped drive, observed as ``vehicle-nlos replay --out`` observes it: its
    `ReplayLog` (alerts.csv written as it goes, the profiles spilled) and its Foxglove recording, both
    into a temporary folder (``keep_messages``: as the replay kept every message before `replay_log`)."""
    from vehicle_nlos.record import Recording
    from vehicle_nlos.replay_log import ReplayLog

    specs = _swap(_launch(drive_yaml, launch_file), "camera_ingest", "looped_drive",
                  {"drive": str(drive_yaml), "minutes": minutes})
    ex = DeterministicExecutor()
    build(specs, ex)
    levels: dict[str, int] = {}
    ex.subscribe("/nlos/detection", lambda d: levels.__setitem__(d.level.name, levels.get(d.level.name, 0) + 1))
    with tempfile.TemporaryDirectory(prefix="nlos-memory-") as out:
        log = ReplayLog(Path(out), keep_messages=keep_messages)
        log.attach(ex)
        recording = Recording(Path(out) / "recording.mcap", background=True,
                              camera_k=drive_format.load(drive_yaml).camera.K)
        recording.attach(ex)
        try:
            ex.run()
        finally:
            recording.close()
            log.close()
    src = next(n for n in ex.nodes if isinstance(n, LoopedDrive))
    src.levels = levels
    return src


# ====================================================================== main


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


@dataclasses.dataclass
class SizeFigures:
    """One image size's row of the summary."""

    size: str
    decode_fps: float
    replay_fps: float
    peak_rss_mb: float
    paired_ratios: tuple[float, ...]  # replay / decode-only of each decode run and the replay run right after it
    latency: LatencyFigures | None = None

    @property
    def ratio(self) -> float:
        """The median paired ratio: the machine's speed can change between a best decode and a best replay."""
        return float(np.median(self.paired_ratios))


def print_memory(src: LoopedDrive, w: int, h: int, minutes: float) -> float | None:
    """Print a looped run's RSS series; its growth from the first sample to the last (None: < 2 samples)."""
    series = ", ".join(f"{m:.0f}:{r:.0f}" for m, r, _ in src.rss_mb)
    wall = src.rss_mb[-1][2] if src.rss_mb else float("nan")
    print(f"  {w}x{h} drive looped for {minutes:g} min of drive time on the "
          f"deterministic executor: {wall:.0f} s wall, {src.k / max(wall, 1e-9):.0f} frames/s")
    print(f"  RSS (MB) at drive minute: {series}")
    print(f"  detections: {src.levels}")
    if len(src.rss_mb) < 2:
        return None
    return src.rss_mb[-1][1] / src.rss_mb[0][1] - 1


def print_summary(rows: list[SizeFigures], memory_line: str | None) -> None:
    print("summary (issue 8's figures; noisy: 2 cores shared with other jobs)")
    print(f"  {'size':<10} {'decode-only':>11} {'full replay':>11} {'ratio':>6} {'x real':>6} {'peak RSS':>9}"
          f"   {'frame-to-CAN latency p50 / p99 (nodes own p99)':<40}")
    for r in rows:
        lat = (f"{r.latency.p50_ms:6.1f} / {r.latency.p99_ms:5.1f} ms ({r.latency.work_p99_ms:.1f} ms)"
               if r.latency else "not measured")
        print(f"  {r.size:<10} {r.decode_fps:7.1f} f/s {r.replay_fps:7.1f} f/s {r.ratio:6.2f} {r.replay_fps / 30:6.1f}"
              f" {r.peak_rss_mb:6.0f} MB   {lat}")
    if memory_line:
        print(f"  {memory_line}")
    print()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="960x540,1280x720", help="comma-separated WxH (default: %(default)s)")
    ap.add_argument("--repeat", type=int, default=2, help="decode and replay runs per size; the best is shown")
    ap.add_argument("--skip-blas-check", action="store_true", help="no replay with OPENBLAS_NUM_THREADS=1")
    ap.add_argument("--skip-latency", action="store_true", help="no threaded-executor latency run")
    ap.add_argument("--skip-memory", action="store_true", help="no 10-minute looped memory run")
    ap.add_argument("--latency-s", type=float, default=20.0, help="seconds of 30 fps frames per size")
    ap.add_argument("--compare-queued", action="store_true",
                    help="also measure the latency with every node taking its messages in its own thread")
    ap.add_argument("--compare-decode-ahead", action="store_true",
                    help="also measure the latency with the camera decoding the next frame while the graph works "
                         "on this one (a read-ahead thread, not a camera's timing)")
    ap.add_argument("--compare-predecoded", action="store_true",
                    help="also measure the latency with a camera whose frames cost no host CPU (decoded up front)")
    ap.add_argument("--compare-blocks", action="store_true",
                    help=f"also replay and measure the latency with stabilizer.sample_max_width {BLOCKS_WIDTH} "
                         "(2x2 pixel blocks: faster, less sensitive)")
    ap.add_argument("--memory-minutes", type=float, default=10.0, help="drive minutes of the looped run")
    ap.add_argument("--memory-size", default="960x540", help="image size of the looped run")
    ap.add_argument("--compare-kept-messages", action="store_true",
                    help="loop again keeping every Detection and BearingProfile in memory (the replay before "
                         "replay_log)")
    ap.add_argument("--launch", type=Path, help="graph to run (default: the replay command's launch file)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    registry.register_node(BENCH_PKG, "paced_camera", PacedCamera)
    registry.register_node(BENCH_PKG, "looped_drive", LoopedDrive)
    sizes = [tuple(map(int, s.split("x"))) for s in args.sizes.split(",") if s]
    print(f"bench/throughput.py: scenario {SCENARIO.name}, {UNIQUE_S:.0f} s from t={WINDOW_START_S} s rendered "
          f"natively per size, ping-pong to {DRIVE_S:.0f} s; cache {cache_dir()}; "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")
    print(f"figures are noisy (2 shared cores): decode and replay are the best of {args.repeat} runs, per-node times\n"
          "those of the best replay; the ratio is the median over the runs of each decode run and the replay\n"
          "run right after it (the machine's speed can change between runs); the targets compare these\n")
    drives = {s: bench_drive(*s) for s in sizes}
    verdicts: list[tuple[str, bool]] = []
    rows: list[SizeFigures] = []
    for (w, h), drive_yaml in drives.items():
        pairs = [(decode_only(drive_yaml), full_replay(drive_yaml, args.launch)) for _ in range(args.repeat)]
        dec_fps, dec_cpu_fps, n = max(d for d, _ in pairs)
        rep = max((r for _, r in pairs), key=lambda r: r.fps)
        row = SizeFigures(f"{w}x{h}", dec_fps, rep.fps, rep.peak_rss_mb, tuple(r.fps / d[0] for d, r in pairs))
        rows.append(row)
        cpu_ratio = rep.cpu_fps / dec_cpu_fps
        print(f"== {w}x{h}, {n} frames ({n / 30:.0f} s of drive), {drive_yaml.parent}")
        print(f"  decode only (camera source, mono8): {dec_fps:7.1f} frames/s   ({dec_cpu_fps:6.1f} per CPU-s)")
        print(f"  full replay:                        {rep.fps:7.1f} frames/s   ({rep.cpu_fps:6.1f} per CPU-s)"
              f" = {rep.fps / 30:.1f}x real time")
        print(f"  full replay / decode-only:          {row.ratio:7.2f}            ({cpu_ratio:6.2f} in CPU time;"
              f" median of the runs paired, {', '.join(f'{x:.2f}' for x in row.paired_ratios)})")
        if not args.skip_blas_check:
            one = replay_fps_single_blas_thread(drive_yaml, args.launch)
            print(f"  full replay, OPENBLAS_NUM_THREADS=1:  {one:7.1f} frames/s   (= {one / rep.fps:.2f} x the "
                  f"default; diagnostic, not used for the targets)")
        if args.compare_blocks:
            blocks = full_replay(drive_yaml, args.launch, (f"stabilizer.sample_max_width:={BLOCKS_WIDTH}",))
            print(f"  full replay, sample_max_width {BLOCKS_WIDTH}:  {blocks.fps:7.1f} frames/s   "
                  f"(= {blocks.fps / rep.fps:.2f} x the default, {blocks.fps / dec_fps:.2f} x decode-only; "
                  "diagnostic: pixel blocks, less sensitive)")
        print(f"  alerts: {', '.join(rep.alerts) or 'none'}")
        print("  per-node time in the replay (ms/frame; /camera_ingest: the decode the read-ahead did not hide):")
        total_ms = 1e3 * rep.wall_s / max(rep.frames, 1)
        for node, ms in sorted(rep.node_ms.items(), key=lambda kv: -kv[1]):
            print(f"    {node:<24} {ms:7.2f}   {ms / total_ms:5.1%}")
        rest = total_ms - sum(rep.node_ms.values())
        print(f"    {'(executor, observers)':<24} {rest:7.2f}   {rest / total_ms:5.1%}")
        print(f"    {'total':<24} {total_ms:7.2f}")
        print(f"  peak RSS during the replay: {rep.peak_rss_mb:.0f} MB, tracker process included "
              f"(process before it: {rep.base_rss_mb:.0f} MB)")
        verdicts.append((f"{w}x{h}: full replay >= {TARGET_RATIO} x decode-only ({row.ratio:.2f})",
                         row.ratio >= TARGET_RATIO))
        if (w, h) == (960, 540):
            verdicts.append((f"960x540: full replay >= {TARGET_FPS_960:.0f} frames/s ({rep.fps:.0f}, "
                             f"{rep.fps / TARGET_FPS_960:.2f} x target)", rep.fps >= TARGET_FPS_960))
        if not args.skip_latency:
            lat = row.latency = latency(drive_yaml, args.launch, args.latency_s)
            print_latency(lat, args.latency_s, "chains inline, the default")
            if args.compare_queued:
                print_latency(latency(drive_yaml, args.launch, args.latency_s, inline=False), args.latency_s,
                              "inline=False: a queue and a thread hand-over per node")
            if args.compare_blocks:
                print_latency(latency(drive_yaml, args.launch, args.latency_s,
                                      stabilizer={"sample_max_width": BLOCKS_WIDTH}),
                              args.latency_s, f"sample_max_width {BLOCKS_WIDTH}: 2x2 pixel blocks (diagnostic)")
            if args.compare_decode_ahead:
                print_latency(latency(drive_yaml, args.launch, args.latency_s, decode_ahead=True), args.latency_s,
                              "camera decoding ahead: frame k+1 while the graph works on frame k")
            if args.compare_predecoded:
                print_latency(latency(drive_yaml, args.launch, args.latency_s, predecoded_s=UNIQUE_S),
                              args.latency_s, f"camera frames decoded up front, {UNIQUE_S:.0f} s played back and forth")
            worst = max([lat.p99_ms, *lat.events])
            verdicts.append((f"{w}x{h}: frame-to-CAN p99 < {TARGET_P99_MS:.0f} ms (p99 {lat.p99_ms:.1f} ms, "
                             f"level-change sends max {max(lat.events, default=float('nan')):.1f} ms; "
                             f"{worst / TARGET_P99_MS:.2f} x target)", worst < TARGET_P99_MS))
        print()
    memory_line = None
    if not args.skip_memory:
        w, h = map(int, args.memory_size.split("x"))
        drive_yaml = drives.get((w, h)) or bench_drive(w, h)
        print(f"== memory: looping {drive_yaml.parent.name} for {args.memory_minutes:g} min of drive time "
              f"({int(args.memory_minutes * 1800)} frames; ~{args.memory_minutes * 1800 / TARGET_FPS_960 / 60:.1f} min "
              f"wall at the {TARGET_FPS_960:.0f} frames/s target)", flush=True)
        src = memory(drive_yaml, args.launch, args.memory_minutes)
        growth = print_memory(src, w, h, args.memory_minutes)
        if growth is not None:
            first, last = src.rss_mb[0][1], src.rss_mb[-1][1]
            memory_line = (f"memory, {w}x{h} looped: RSS {first:.0f} MB at minute {src.rss_mb[0][0]:.0f}, "
                           f"{last:.0f} MB at minute {src.rss_mb[-1][0]:.0f} ({growth:+.1%})")
            verdicts.append((f"memory flat within {TARGET_MEM:.0%} between minute {src.rss_mb[0][0]:.0f} and "
                             f"{src.rss_mb[-1][0]:.0f} ({first:.0f} -> {last:.0f} MB, {growth:+.1%})",
                             abs(growth) <= TARGET_MEM))
        if args.compare_kept_messages:
            print("  again, keeping every Detection and BearingProfile in memory (the replay before replay_log):",
                  flush=True)
            print_memory(memory(drive_yaml, args.launch, args.memory_minutes, keep_messages=True), w, h,
                         args.memory_minutes)
        print()
    print_summary(rows, memory_line)
    print("targets:")
    for text, ok in verdicts:
        print(f"  {verdict(ok)}  {text}")
    if memory_line is None:  # the issue names it: say it was not measured, rather than leave it out
        print("  ----  memory flat within 10% between minute 1 and 10: not measured in this run"
              + (" (--skip-memory)" if args.skip_memory else " (fewer than 2 samples)"))
    return 0 if all(ok for _, ok in verdicts) else 1


if __name__ == "__main__":
    raise SystemExit(main())
