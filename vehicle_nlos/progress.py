"""A one-line text progress bar on stderr for long commands (sim, replay)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """``bar(done, total)`` redraws: frames done, frames/s, time left (total may be unknown: None)."""

    def __init__(self, label: str, stream: TextIO | None = None, width: int = 30) -> None:
        # sys.stderr when made, not when imported: a redirected stderr (contextlib, a test) gets the bar
        self.label, self.stream, self.width = label, stream or sys.stderr, width
        self.start = time.monotonic()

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

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()
