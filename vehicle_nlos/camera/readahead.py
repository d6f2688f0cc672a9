"""Read a file source a few frames ahead in a thread, so decoding overlaps the nodes' work.

In replay the deterministic executor processes one frame completely before it
polls for the next, so decoding (2-3 ms a frame at 960x540 with PyAV) would
sit on the critical path. FFmpeg decodes with the GIL released, so a reader
thread can decode frame k+1 on the second core while the graph works on
frame k. The output does not change: the thread reads the wrapped source's
frames strictly in order and hands them over through a bounded queue, so
``read()`` returns exactly the frames, stamps and errors the wrapped source
would, and an exception it raises comes out of the ``read()`` that would
have raised it. Statistics and warnings are those of the frames actually
read (not of the ones decoded ahead), as for the bare source.

For files only: live sources already grab in their own threads and keep
only the newest frame (`LatestSlot`).
"""

from __future__ import annotations

import queue
import threading

from vehicle_nlos.camera.base import Frame, Source

_END = object()  # the wrapped source returned None: end of the file


class ReadAhead(Source):
    """``source`` read up to ``depth`` frames ahead by one background thread (see the module docstring)."""

    live = False

    def __init__(self, source: Source, depth: int = 4) -> None:
        if source.live:
            raise ValueError(f"{source.describe()}: read-ahead is for file sources, not live cameras")
        if depth < 1:
            raise ValueError(f"read-ahead depth must be >= 1, got {depth}")
        self.name = source.name
        super().__init__(encoding=source.encoding)
        self.source = source
        self.depth = depth
        self.log = source.log
        self._queue: queue.Queue[object] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ended = False

    def describe(self) -> str:
        return self.source.describe()

    def _open(self) -> None:
        self.source.open()
        self._shape, self._shape_of = self.source._shape, self.source._shape_of  # a size found at open
        self._stop.clear()
        self._ended = False
        self._queue = queue.Queue(maxsize=self.depth)
        self._thread = threading.Thread(target=self._fill, name=f"read-ahead {self.describe()}", daemon=True)
        self._thread.start()

    def _fill(self) -> None:
        """The reader thread: the wrapped source's frames in order, then the end (or its exception)."""
        try:
            while not self._stop.is_set():
                frame = self.source._read()  # the bookkeeping of read() is done on our side, per frame taken
                self._put(_END if frame is None else frame)
                if frame is None:
                    return
        except BaseException as exc:  # handed to the reader, in sequence
            self._put(exc)

    def _put(self, item: object) -> None:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _read(self) -> Frame | None:
        if self._ended:
            return None
        item = self._queue.get()
        if item is _END:
            self._ended = True
            return None
        if isinstance(item, BaseException):
            self._ended = True
            raise item
        return item  # type: ignore[return-value]

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            while self._thread.is_alive():  # unblock a put() waiting on a full queue
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    pass
                self._thread.join(0.05)
            self._thread = None
        self.source.close()
