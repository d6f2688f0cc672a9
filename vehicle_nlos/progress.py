"""A one-line text progress bar on stderr for long commands (sim, replay).

While it is shown, a log line written to the same stream first clears the bar's line (so the two
are not glued together: "... 3 s left[INFO] [background]: ..."); the bar is redrawn below it at
its next update.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import TextIO


class ProgressBar:
    """``bar(done, total)`` redraws: frames done, frames/s, time left (total may be unknown: None)."""

    def __init__(self, label: str, stream: TextIO | None = None, width: int = 30) -> None:
        # sys.stderr when made, not when imported: a redirected stderr (contextlib, a test) gets the bar
        self.label, self.stream, self.width = label, stream or sys.stderr, width
        self.start = time.monotonic()
        self._shown = False
        self._handlers = [h for h in logging.getLogger().handlers if getattr(h, "stream", None) is self.stream]
        for h in self._handlers:
            h.addFilter(self._clear_line)

    def _clear_line(self, record: logging.LogRecord) -> bool:
        if self._shown:
            self.stream.write("\r\x1b[K")
            self._shown = False
        return True

    def __call__(self, done: int, total: int | None) -> None:
        elapsed = time.monotonic() - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        if total:
            left = (total - done) / rate if rate > 0 else 0.0
            fill = int(self.width * min(done, total) / total)
            text = f"[{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} {rate:5.1f} fps, {left:4.0f} s left"
        else:
            text = f"{done} frames {rate:5.1f} fps"
        self.stream.write(f"\r{self.label} {text}")
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        for h in self._handlers:
            h.removeFilter(self._clear_line)
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
        self._shown = False
