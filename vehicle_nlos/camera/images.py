"""A folder of images, one frame per file, in name order; frame k is at k / fps."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos.camera.base import Frame, Source
from vehicle_nlos.errors import SourceError

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm",
                            ".webp"})
SIZE_PROBE = 5  # images read at open to find the folder's frame size


class ImageFolderSource(Source):
    """Every image file of a folder, sorted by name (drive-format.md); unreadable files are invalid frames.

    The frame size is the most common one among the readable files of the first `SIZE_PROBE` (the
    earliest on a tie), not simply the first image's: a stray first file of another size (a thumbnail, an
    export at the wrong scale) is then the one invalid frame, instead of every frame after it.
    """

    name = "images"

    def __init__(self, path: str | Path, *, encoding: str = "mono8", fps: float = 30.0) -> None:
        super().__init__(encoding=encoding)
        if not fps > 0:
            raise SourceError(f"images: fps must be positive, got {fps!r}")
        self.path = Path(path)
        self.fps = float(fps)
        self._files: list[Path] = []
        self._probed: dict[int, np.ndarray | None] = {}  # the images read at open for the size, until read
        self._k = 0
        # JPEG decodes straight to luma with IMREAD_GRAYSCALE: no colour conversion for mono8
        self._flag = cv2.IMREAD_GRAYSCALE if encoding == "mono8" else cv2.IMREAD_COLOR

    def describe(self) -> str:
        return str(self.path)

    def _open(self) -> None:
        if not self.path.is_dir():
            raise SourceError(f"{self.path}: no such image folder")
        self._files = sorted((p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                             key=lambda p: p.name)
        if not self._files:
            raise SourceError(f"{self.path}: the folder holds no images (expected files ending in "
                              f"{', '.join(sorted(IMAGE_SUFFIXES))}; a rosbag2 folder needs its metadata.yaml)")
        self._k = 0
        self._probed = {k: cv2.imread(str(f), self._flag) for k, f in enumerate(self._files[:SIZE_PROBE])}
        shapes = [im.shape for im in self._probed.values() if im is not None]
        if shapes:
            counts = Counter(shapes)
            self._shape = max(shapes, key=lambda shape: counts[shape])  # max keeps the earliest of a tie
            self._shape_of = f"the folder's (most of its first {SIZE_PROBE} images)"

    def _read(self) -> Frame | None:
        if self._k >= len(self._files):
            return None
        k, file = self._k, self._files[self._k]
        self._k += 1
        image = self._probed.pop(k) if k in self._probed else cv2.imread(str(file), self._flag)  # read at open
        if image is None:
            return Frame(None, k / self.fps, k, error=f"{file.name}: not a readable image")
        return Frame(image, k / self.fps, k)

    def _close(self) -> None:
        self._files = []
        self._probed = {}
