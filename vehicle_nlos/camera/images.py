"""A folder of images, one frame per file, in name order; frame k is at k / fps.

Every file comes out 8-bit, as from the other sources: cv2.imread itself keeps the top 8 bits of 16-bit
PNG/TIFF/JPEG 2000 and 10/12-bit AVIF, and maps a Radiance .hdr's floats by 1.0 -> 255 (saturated); a PFM
and a floating-point TIFF (floats too, which imread refuses to read as 8-bit) are mapped here the same way
(a float TIFF that holds counts, 0-255, reads white: a fixed scale, as for an .hdr; said once in the log).
16-bit files of fewer data bits (a 12-bit camera's 0..4095) keep the top 8 of ``bits`` instead
(`base.to_8bit`). An animated GIF/APNG is one frame: its first.
"""

from __future__ import annotations

import struct
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos.camera.base import Frame, Source, check_bits, to_8bit
from vehicle_nlos.errors import SourceError

# What this OpenCV's imread decodes right in both encodings (checked against FFmpeg's decoders and lossless
# round trips). Not here: Sun raster .sr/.ras (a grey one reads as zeros with IMREAD_GRAYSCALE), .pam (a standard
# RGB one reads with red and blue swapped in colour), .exr (no OpenEXR in the wheel, and off unless an environment
# variable says otherwise).
IMAGE_SUFFIXES = frozenset({".png", ".apng", ".jpg", ".jpeg", ".jpe", ".bmp", ".dib", ".tif", ".tiff", ".pbm",
                            ".pgm", ".ppm", ".pnm", ".webp", ".jp2", ".j2k", ".avif", ".gif", ".hdr", ".pfm"})
# read as stored and, when floats, made 8-bit here: imread's own 8-bit read of a PFM is wrong, of a float TIFF
# nothing (libtiff: "can not handle images with 32-bit samples"); a TIFF only when its header says floats
FLOAT_SUFFIXES = frozenset({".pfm", ".tif", ".tiff"})
SIZE_PROBE = 5  # images read at open to find the folder's frame size


class ImageFolderSource(Source):
    """Every image file of a folder, sorted by name (drive-format.md); unreadable files are invalid frames.

    The frame size is the most common one among the readable files of the first `SIZE_PROBE` (the
    earliest on a tie), not simply the first image's: a stray first file of another size (a thumbnail, an
    export at the wrong scale) is then the one invalid frame, instead of every frame after it.
    """

    name = "images"

    def __init__(self, path: str | Path, *, encoding: str = "mono8", fps: float = 30.0, bits: int = 16) -> None:
        super().__init__(encoding=encoding)
        if not fps > 0:
            raise SourceError(f"images: fps must be positive, got {fps!r}")
        check_bits(bits)
        self.bits = bits  # of a 16-bit image's (`base.to_8bit`)
        self.path = Path(path)
        self.fps = float(fps)
        self._files: list[Path] = []
        self._probed: dict[int, np.ndarray | None] = {}  # the images read at open for the size, until read
        self._k = 0
        # JPEG decodes straight to luma with IMREAD_GRAYSCALE: no colour conversion for mono8
        self._flag = cv2.IMREAD_GRAYSCALE if encoding == "mono8" else cv2.IMREAD_COLOR
        self._warned_white = False  # a float image mostly above 1.0: said once

    def describe(self) -> str:
        return str(self.path)

    def _open(self) -> None:
        if not self.path.is_dir():
            raise SourceError(f"{self.path}: no such image folder")
        self._files = image_files(self.path)
        if not self._files:
            raise SourceError(f"{self.path}: the folder holds no images (expected files ending in "
                              f"{', '.join(sorted(IMAGE_SUFFIXES))}; a rosbag2 folder needs its metadata.yaml)")
        self._k = 0
        self._probed = {k: self._imread(f) for k, f in enumerate(self._files[:SIZE_PROBE])}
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
        image = self._probed.pop(k) if k in self._probed else self._imread(file)  # read at open
        if image is None:
            return Frame(None, k / self.fps, k, error=f"{file.name}: not a readable image")
        return Frame(image, k / self.fps, k)

    def _imread(self, file: Path) -> np.ndarray | None:
        """``file`` in the source's encoding, or None if it cannot be read.

        A PFM, or a TIFF that may hold floats, is read as stored: imread's IMREAD_COLOR truncates a PFM's
        floats to 0 and 1, its IMREAD_GRAYSCALE fails on a colour one, and both fail on a float TIFF. Floats then
        go the way imread takes a Radiance .hdr's, so that all come out alike: to 8-bit colour by 1.0 -> 255,
        then to grey. An integer TIFF (its first directory's SampleFormat, `tiff_sample_format`) is read by imread
        in the source's encoding, which also turns it as its EXIF orientation says (a read as stored does not).
        A 16-bit image keeps the top 8 of its ``bits`` (imread's own 8-bit read keeps the top byte, ``bits`` 16).
        """
        suffix = file.suffix.lower()
        if suffix not in FLOAT_SUFFIXES or (suffix != ".pfm" and tiff_sample_format(file) not in (None, 3)):
            return self._read_integer(file)  # not floats (a TIFF's header says so): one decode
        image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype.kind != "f":  # not floats: imread reads it by its content
            return None if image is None else self._read_integer(file)
        if image.ndim == 3 and image.shape[2] == 4:  # BGRA: the alpha is not the picture
            image = image[..., :3]
        if not self._warned_white and np.mean(image >= 1.0) > 0.5:
            self.log.warning("%s: most of the image is at or above 1.0, white: floats are read with 1.0 as white "
                             "(as a Radiance .hdr); an image of counts (0-255) reads white", file.name)
            self._warned_white = True
        image = float_to_8bit(image)
        if image.ndim == 2 and self.encoding == "bgr8":
            return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if image.ndim == 3 and self.encoding == "mono8":
            return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return image

    def _read_integer(self, file: Path) -> np.ndarray | None:
        """An integer image in the source's encoding, 16-bit ones by ``bits``."""
        if self.bits == 16:
            return cv2.imread(str(file), self._flag)
        image = cv2.imread(str(file), self._flag | cv2.IMREAD_ANYDEPTH)
        return to_8bit(image, self.bits) if image is not None and image.dtype == np.uint16 else image

    def _close(self) -> None:
        self._files = []
        self._probed = {}


def tiff_sample_format(path: Path) -> int | None:
    """The SampleFormat of a TIFF's first image (1 unsigned, 2 signed integers, 3 floats; 1 when the tag is
    absent, as the TIFF 6 standard says), from its header; None if ``path`` is not a TIFF this can parse."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
            order = {b"II": "<", b"MM": ">"}.get(head[:2])
            if order is None or len(head) < 8:
                return None
            magic = struct.unpack(order + "H", head[2:4])[0]
            if magic == 42:  # classic TIFF: 2-byte count, 12-byte entries with a 4-byte value field
                count_fmt, entry, value_at, offset = "H", "HHI", 8, struct.unpack(order + "I", head[4:8])[0]
            elif magic == 43 and len(head) == 16:  # BigTIFF: 8-byte count, 20-byte entries with an 8-byte value
                count_fmt, entry, value_at, offset = "Q", "HHQ", 12, struct.unpack(order + "Q", head[8:16])[0]
            else:
                return None
            f.seek(offset)
            size = struct.calcsize(order + count_fmt)
            (n,) = struct.unpack(order + count_fmt, f.read(size))
            width = value_at + (4 if magic == 42 else 8)
            table = f.read(n * width)
            for i in range(min(n, len(table) // width)):
                e = table[i * width:(i + 1) * width]
                tag, kind, count = struct.unpack(order + entry, e[:value_at])
                if tag == 339 and kind == 3 and count >= 1:  # SampleFormat, SHORTs, one per channel: the first
                    if 2 * count > width - value_at:  # more than the entry holds: the field is where they are
                        f.seek(struct.unpack(order + ("I" if magic == 42 else "Q"), e[value_at:])[0])
                        return struct.unpack(order + "H", f.read(2))[0]
                    return struct.unpack(order + "H", e[value_at:value_at + 2])[0]
            return 1
    except (OSError, struct.error):
        return None


def image_files(folder: Path) -> list[Path]:
    """The frames of an image folder: its entries with an image suffix (in any case), sorted by name. Hidden
    names are not frames (macOS's ``._0001.png`` beside each file a Mac copied, editors' ``.~lock``): each
    took a slot, one frame time, in the timeline. An entry that is not a readable file (a dangling symlink)
    keeps its slot and is an invalid frame there, so the frames after it stay at their times."""
    return sorted((p for p in Path(folder).iterdir()
                   if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and not p.is_dir()),
                  key=lambda p: p.name)


def float_to_8bit(image: np.ndarray) -> np.ndarray:
    """A float image (1.0 white) as uint8, as OpenCV's ``convertTo(CV_8U, 255)`` makes a Radiance .hdr's: rounded,
    saturated (what an HDR holds above 1.0 is white), NaN black. A fixed scale, never one per frame: the detector
    compares the brightness of one frame with the next."""
    scaled = np.nan_to_num(np.asarray(image, dtype=np.float32) * np.float32(255.0), nan=0.0, posinf=255.0,
                           neginf=0.0)
    return np.rint(np.clip(scaled, 0.0, 255.0)).astype(np.uint8)
