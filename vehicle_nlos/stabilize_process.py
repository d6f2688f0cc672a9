"""`TrackerProcess`: the stabiliser's tracking, and the ground maps of what it finds, in a child process.

Why: in replay the stabiliser's tracking (`stabilize.Stabilizer`) and the ground sampler's maps of
each new homography (`geometry.GroundSampler.compute_maps`, or the texels of
`ground_raster.GroundRaster.compute_maps`) are two thirds of the CPU time per
frame, and everything else waits for them. With the executor's lookahead
(`Node.create_subscription(..., lookahead=)`), the stabiliser node hands frame k+1 to this
process as soon as it is decoded, and samples frame k with its maps and runs the rest of the
graph on it meanwhile: two cores instead of one. A thread cannot do this: the tracker is Python
between its OpenCV calls, and the GIL serialised it with the rest of the graph (measured: no gain).

The results are the in-process ones, bit for bit (tested): the child runs the same `Stabilizer`
on the same frames in the same order, with its `maintain` after each reply is sent (before the
next `update`, which would do it first otherwise; after the reply, the keyframe upkeep overlaps
the caller's work on that frame instead of delaying it), and the same `compute_maps` of a
sampler made alike;
a homography equal to the previous one sends no maps (the caller's sampler has them and goes on
to its still-camera path, as in-process).

The child is ``python -m vehicle_nlos.stabilize_process``, not a multiprocessing child: spawn
would re-import the caller's main module (a script without a ``__main__`` guard would replay
itself) and fork is unsafe in a process with threads (read-ahead, OpenCV's pool). Frames go
through a ring of `SLOTS` slots in an anonymous shared file, each a grey image and room for
its maps (the child copies its frame out, the parent the maps, so a slot is free again once its
result has been taken); commands and
results through a socket pair. At most `SLOTS` frames may be outstanding. A failure in the
child comes back as `RuntimeError` with its traceback, a dead child as `RuntimeError` with its
exit code; when the parent goes, the child sees the socket close and exits.
"""

from __future__ import annotations

import mmap
import os
import signal
import socket
import subprocess
import sys
import tempfile
import traceback
from collections import deque
from dataclasses import dataclass, fields
from multiprocessing.connection import Connection

import cv2
import numpy as np

from vehicle_nlos.geometry import GroundSampler, PixelMaps
from vehicle_nlos.ground_raster import TexelMaps
from vehicle_nlos.heap import keep_freed_memory
from vehicle_nlos.stabilize import StabConfig, StabResult, Stabilizer

SLOTS = 3  # frames in flight: the replay has two outstanding (the one delivered, the one looked ahead)
_START_TIMEOUT_S = 60.0  # a new interpreter imports numpy and OpenCV first
_RESULT_TIMEOUT_S = 30.0  # a frame takes milliseconds: a child silent this long is hung (stopped, deadlocked)
_ALIGN = 64
Maps = PixelMaps | TexelMaps  # what a sampler's compute_maps makes


@dataclass(frozen=True)
class _Layout:
    """Byte layout of the shared ring: per slot a frame and the maps of its homography (their maxima)."""

    shape: tuple[int, int]
    maps: tuple[tuple[str, int, type], ...]  # the sampler's `maps_parts` (none: no sampler, no maps)

    @property
    def parts(self) -> tuple[tuple[str, int, type], ...]:
        """(name, elements, dtype) of each part of a slot."""
        return (("frame", self.shape[0] * self.shape[1], np.uint8), *self.maps)

    @property
    def slot_bytes(self) -> int:
        return sum(_aligned(k * np.dtype(t).itemsize) for _, k, t in self.parts)

    def views(self, buf: memoryview | mmap.mmap) -> list[dict[str, np.ndarray]]:
        """Per slot, the flat array of each part, over ``buf``."""
        out = []
        for slot in range(SLOTS):
            offset, views = slot * self.slot_bytes, {}
            for name, k, t in self.parts:
                views[name] = np.ndarray((k,), t, buf, offset)
                offset += _aligned(k * np.dtype(t).itemsize)
            out.append(views)
        return out


def _aligned(nbytes: int) -> int:
    return -(-nbytes // _ALIGN) * _ALIGN


def _shared_file() -> int:
    """File descriptor of an empty anonymous file that a child can map once it has a size."""
    if hasattr(os, "memfd_create"):
        return os.memfd_create("vehicle_nlos-frames", 0)
    with tempfile.TemporaryFile() as f:
        return os.dup(f.fileno())


class TrackerProcess:
    """A `Stabilizer` and a `GroundSampler`'s maps in a child process: `setup`, `submit`, `result`.

    The child starts at once (its imports overlap the caller's start-up) and waits for `setup`.
    """

    def __init__(self) -> None:
        self._fd = _shared_file()
        parent, child = socket.socketpair()
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", __name__, str(child.fileno()), str(self._fd)],
                                          pass_fds=(child.fileno(), self._fd), stdin=subprocess.DEVNULL)
        finally:
            child.close()
        self._conn = Connection(parent.detach())
        self._map: mmap.mmap | None = None
        self._slots: list[dict[str, np.ndarray]] = []
        self._outstanding: deque[int] = deque()
        self._ready = False
        self.layout: _Layout | None = None
        self.frames = 0  # frames submitted

    def setup(self, H0: np.ndarray, image_shape: tuple[int, ...], config: StabConfig | None = None,
              sampler: GroundSampler | None = None) -> None:
        """Make the child's ``Stabilizer(H0, image_shape, config)`` and, given the caller's ``sampler``
        (a `GroundSampler` or a subclass, e.g. `ground_raster.GroundRaster`), one made alike whose
        maps (its `compute_maps`) come back with each result."""
        if self.layout is not None:
            raise RuntimeError("tracker process: already set up")
        parts = sampler.maps_parts() if sampler is not None else ()
        self.layout = layout = _Layout((int(image_shape[0]), int(image_shape[1])), parts)
        made_like = None if sampler is None else (type(sampler), {  # its constructor's arguments but H0, shape
            f.name: getattr(sampler, f.name) for f in fields(sampler) if f.init and f.name not in ("image_shape", "H0")})
        size = SLOTS * layout.slot_bytes
        os.ftruncate(self._fd, size)
        self._map = mmap.mmap(self._fd, size)
        self._slots = layout.views(self._map)
        self._conn.send((np.asarray(H0, np.float64), layout, config, made_like))

    @property
    def outstanding(self) -> int:
        """Frames submitted whose result has not been taken."""
        return len(self._outstanding)

    def submit(self, gray: np.ndarray | None, *, dropped: int = 0, reason: str = "") -> None:
        """Queue ``update(gray, dropped)``, or ``skip(reason)`` when ``gray`` is None."""
        if self.layout is None:
            raise RuntimeError("tracker process: setup() first")
        if len(self._outstanding) >= SLOTS:
            raise RuntimeError(f"tracker process: {SLOTS} frames outstanding, take a result first")
        slot = self.frames % SLOTS
        if gray is not None:
            if gray.shape != self.layout.shape or gray.dtype != np.uint8:
                raise ValueError(f"frame {gray.shape} {gray.dtype}: expected {self.layout.shape} uint8 grey")
            self._slots[slot]["frame"].reshape(self.layout.shape)[:] = gray
        try:
            self._conn.send((slot, gray is not None, int(dropped), reason))
        except OSError:
            raise RuntimeError(f"tracker process died (exit code {self._proc.wait(5.0)})") from None
        self._outstanding.append(slot)
        self.frames += 1

    def result(self) -> tuple[StabResult, Maps | None]:
        """The oldest outstanding frame's result and the sampler maps of its homography (waits for them).

        The maps are None when the result is invalid, when there is no sampler, or when the
        homography is that of the last maps sent (a still camera: the caller's sampler has them).
        """
        if not self._outstanding:
            raise RuntimeError("tracker process: no frame outstanding")
        if not self._ready:
            self._take(_START_TIMEOUT_S)
            self._ready = True
        slot = self._outstanding[0]
        try:
            r, maps = self._take(_RESULT_TIMEOUT_S, started=True)
        finally:
            self._outstanding.popleft()
        if maps is None:
            return r, None
        kind, meta, shapes = maps  # the arrays are in the slot: from_parts copies them out (the next frame's slot)
        v = self._slots[slot]
        return r, kind.from_parts({name: v[name][:int(np.prod(shape))].reshape(shape) for name, shape in shapes.items()},
                                  meta)

    def _take(self, timeout_s: float, started: bool = False) -> object:
        try:
            if not self._conn.poll(timeout_s):
                self._proc.kill()  # hung: it would never answer, and the replay must not wait for ever
                self._proc.wait()
                self._conn.close()
                what = "did not answer a frame" if started else "did not start"
                raise RuntimeError(f"tracker process {what} within {timeout_s:.0f} s (killed)")
            kind, value = self._conn.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"tracker process died (exit code {self._proc.wait(5.0)})") from None
        if kind == "error":
            raise RuntimeError(f"tracker process failed:\n{value}")
        return value

    def close(self) -> None:
        """Stop the child and free the ring. Idempotent."""
        if self._conn.closed:
            return
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._conn.close()
        try:
            self._proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        os.close(self._fd)
        self._slots = []
        if self._map is not None:
            self._map.close()


class _Child:
    """The child's side: the tracker, the sampler, and the ring they read and write."""

    def __init__(self, conn: Connection, fd: int) -> None:
        H0, self.layout, config, made_like = conn.recv()
        self.ring = mmap.mmap(fd, SLOTS * self.layout.slot_bytes)
        self.slots = self.layout.views(self.ring)
        self.tracker = Stabilizer(H0, self.layout.shape, config)
        self.sampler = None
        if made_like is not None:
            kind, kwargs = made_like
            self.sampler = kind(image_shape=self.layout.shape, H0=H0, **kwargs)
            if self.sampler.maps_parts() != self.layout.maps:
                raise RuntimeError(f"the child's maps are {self.sampler.maps_parts()}, the parent's {self.layout.maps}")
        self.last_H: np.ndarray | None = None

    def answer(self, slot: int, has_frame: bool, dropped: int, reason: str) -> tuple:
        if has_frame:
            frame = self.slots[slot]["frame"].reshape(self.layout.shape).copy()  # the tracker may keep it
            r = self.tracker.update(frame, dropped=dropped)
        else:
            r = self.tracker.skip(reason)
        if not r.valid or self.sampler is None or (self.last_H is not None and np.array_equal(r.H, self.last_H)):
            return r, None
        self.last_H = r.H
        m = self.sampler.compute_maps(r.H)
        arrays, meta = m.to_parts()
        v = self.slots[slot]
        for name, a in arrays.items():
            v[name][:a.size] = a.reshape(-1)
        return r, (type(m), meta, {name: a.shape for name, a in arrays.items()})


def _serve(conn: Connection, fd: int) -> None:
    """Answer ``(slot, has_frame, dropped, reason)`` commands in order until ``None`` or EOF."""
    try:
        child = _Child(conn, fd)
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ready", None))
    failed = ""  # the keyframe upkeep's traceback: the next command is answered with it
    while (cmd := conn.recv()) is not None:
        if failed:
            conn.send(("error", failed))
            continue
        try:
            conn.send(("ok", child.answer(*cmd)))
        except Exception:
            conn.send(("error", traceback.format_exc()))
            continue
        try:
            child.tracker.maintain()  # after the reply: a new keyframe (~3 ms) is not on the frame's path to CAN
        except Exception:
            failed = traceback.format_exc()


def main(argv: list[str]) -> int:
    """Child entry point: ``python -m vehicle_nlos.stabilize_process SOCKET_FD RING_FD``.

    OpenCV runs on one thread here: this process is one of the two cores the replay pipelines
    over, and OpenCV's pool could only take the other from the caller's work (measured on the
    960x540 bench drive: 12% less CPU in this process, replay 9-23% faster, latency unchanged)."""
    cv2.setNumThreads(1)
    keep_freed_memory()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides, then closes
    try:
        _serve(Connection(int(argv[0])), int(argv[1]))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass  # the parent went away
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
