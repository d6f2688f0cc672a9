"""`TrackerProcess`: a `stabilize.Stabilizer` in a child process, fed frames in order, answering in order.

Why: in replay the stabiliser's tracking is half of the CPU time per frame, and everything else
waits for it. With the executor's lookahead (`Node.create_subscription(..., lookahead=)`), the
stabiliser node hands frame k+1 to this process as soon as it is decoded, and samples frame k
and runs the rest of the graph on it meanwhile: two cores instead of one. A thread cannot do
this: the tracker is Python between its OpenCV calls, and the GIL serialised it with the rest
of the graph (measured: no gain).

The results are the in-process tracker's, bit for bit (tested): the child runs the same
`Stabilizer` on the same frames in the same order, and its `maintain` right after each
`update`, which is what `update` would do first otherwise.

The child is ``python -m vehicle_nlos.stabilize_process``, not a multiprocessing child: spawn
would re-import the caller's main module (a script without a ``__main__`` guard would replay
itself) and fork is unsafe in a process with threads (read-ahead, OpenCV's pool). Frames go
through a ring of `SLOTS` grey images in an anonymous shared file (the child copies its frame
out before answering, so a slot is free again once its result has been taken); commands and
results through a socket pair. At most `SLOTS` frames may be outstanding. A failure in the
child comes back as `RuntimeError` with its traceback, a dead child as `RuntimeError` with its
exit code; when the parent goes, the child sees the socket close and exits.
"""

from __future__ import annotations

import mmap
import os
import socket
import subprocess
import sys
import tempfile
import traceback
from collections import deque
from multiprocessing.connection import Connection

import numpy as np

from vehicle_nlos.stabilize import StabConfig, StabResult, Stabilizer

SLOTS = 4
_START_TIMEOUT_S = 60.0  # a new interpreter imports numpy and OpenCV first


def _shared_file(size: int) -> int:
    """File descriptor of an anonymous file of ``size`` bytes that a child can map."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("vehicle_nlos-frames", 0)  # inheritable once passed in pass_fds
    else:
        with tempfile.TemporaryFile() as f:
            fd = os.dup(f.fileno())
    os.ftruncate(fd, size)
    return fd


class TrackerProcess:
    """``Stabilizer(H0, image_shape, config)`` in a child process: `submit` frames, take `result`s in order."""

    def __init__(self, H0: np.ndarray, image_shape: tuple[int, ...], config: StabConfig | None = None) -> None:
        self.shape = (int(image_shape[0]), int(image_shape[1]))
        size = SLOTS * self.shape[0] * self.shape[1]
        fd = _shared_file(size)
        parent, child = socket.socketpair()
        try:
            self._map = mmap.mmap(fd, size)
            self._proc = subprocess.Popen([sys.executable, "-m", __name__, str(child.fileno()), str(fd)],
                                          pass_fds=(child.fileno(), fd), stdin=subprocess.DEVNULL)
        finally:
            os.close(fd)
            child.close()
        self._conn = Connection(parent.detach())
        self._ring = np.ndarray((SLOTS, *self.shape), np.uint8, self._map)
        self._conn.send((np.asarray(H0, np.float64), self.shape, config))
        self._outstanding: deque[int] = deque()
        self._next = 0
        self._ready = False
        self.frames = 0  # frames submitted

    @property
    def outstanding(self) -> int:
        """Frames submitted whose result has not been taken."""
        return len(self._outstanding)

    def submit(self, gray: np.ndarray | None, *, dropped: int = 0, reason: str = "") -> None:
        """Queue ``update(gray, dropped)``, or ``skip(reason)`` when ``gray`` is None."""
        if len(self._outstanding) >= SLOTS:
            raise RuntimeError(f"tracker process: {SLOTS} frames outstanding, take a result first")
        slot = None
        if gray is not None:
            if gray.shape != self.shape or gray.dtype != np.uint8:
                raise ValueError(f"frame {gray.shape} {gray.dtype}: expected {self.shape} uint8 grey")
            slot = self._next
            self._next = (self._next + 1) % SLOTS
            self._ring[slot] = gray
        self._conn.send((slot, int(dropped), reason))
        self._outstanding.append(self.frames)
        self.frames += 1

    def result(self) -> StabResult:
        """The oldest outstanding frame's result (waits for it)."""
        if not self._outstanding:
            raise RuntimeError("tracker process: no frame outstanding")
        if not self._ready:
            self._take(_START_TIMEOUT_S)
            self._ready = True
        try:
            return self._take(None)
        finally:
            self._outstanding.popleft()

    def _take(self, timeout_s: float | None) -> object:
        try:
            if timeout_s is not None and not self._conn.poll(timeout_s):
                raise RuntimeError(f"tracker process did not start within {timeout_s:.0f} s")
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
        del self._ring
        self._map.close()


def _serve(conn: Connection, ring: np.ndarray) -> None:
    """The child: a `Stabilizer` answering ``(slot, dropped, reason)`` commands until ``None`` or EOF."""
    H0, shape, config = conn.recv()
    try:
        tracker = Stabilizer(H0, shape, config)
        frames = ring.reshape(SLOTS, *shape)
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ready", None))
    while (cmd := conn.recv()) is not None:
        slot, dropped, reason = cmd
        try:
            if slot is None:
                r = tracker.skip(reason)
            else:
                r = tracker.update(frames[slot].copy(), dropped=dropped)  # the tracker may keep it (keyframe)
            tracker.maintain()
            conn.send(("ok", r))
        except Exception:
            conn.send(("error", traceback.format_exc()))


def main(argv: list[str]) -> int:
    """Child entry point: ``python -m vehicle_nlos.stabilize_process SOCKET_FD RING_FD``."""
    conn = Connection(int(argv[0]))
    fd = int(argv[1])
    ring = mmap.mmap(fd, os.fstat(fd).st_size)
    os.close(fd)
    try:
        _serve(conn, np.frombuffer(ring, np.uint8))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass  # the parent went away
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
