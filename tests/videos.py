"""Whole-video decoding with OpenCV, for tests that check what a drive's video holds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def read_video(path: str | Path, *, grey: bool = False) -> list[np.ndarray]:
    """Every frame of the video at ``path`` (BGR, or grey with ``grey=True``), in order."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if grey else img)
    return frames
