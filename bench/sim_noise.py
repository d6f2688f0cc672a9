"""Noise of the committed parked drives as decoded: per-pixel noise two ways, and block correlation.

For each drive: decode with OpenCV, take the observation region (quarter disc of 3 m,
from the truth homography of frame 0; the camera is parked), and print, over the first
3 s (90 frames):

- the std of frame-to-frame differences / sqrt(2): the per-pixel noise if frames were
  independent; H.264 carries much of a frame's error into the next, so it understates it;
- the rms over pixels of each pixel's std about its own temporal mean (what a background
  averaged over seconds sees), and in brackets the same with each frame's region mean
  removed (a global exposure change taken out);
- the block correlation of each, std(8x8 block means) / (per-pixel std / 8), which is 1
  for independent pixels and larger when the codec correlates the noise within blocks;
- the std about the temporal mean over the whole drive (on a drive where a person
  emerges, the person is in it too).

These are the columns of sim_data/README.md's noise table.
Usage: python bench/sim_noise.py [DRIVE_DIR ...]
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos import drive as drive_format

ROOT = Path(__file__).resolve().parents[1] / "sim_data"
DEFAULT = ("parked_approach_lossless", "parked_empty", "parked_cheap_camera_empty", "parked_heavy_compression_empty")


@dataclass(frozen=True)
class Noise:
    grey: float  # mean grey level of the region
    diff: float  # frame difference / sqrt 2
    diff_blocks: float  # its block correlation
    about_mean: float  # std about each pixel's temporal mean
    about_mean_local: float  # ... with each frame's region mean removed
    mean_blocks: float  # block correlation of the deviations from the mean
    whole_drive: float  # std about the temporal mean over every frame
    frames: int  # frames of the whole drive


def _decode(d: drive_format.Drive) -> Iterator[np.ndarray]:
    """The drive's frames as float32 grey (the first channel), one at a time."""
    cap = cv2.VideoCapture(str(d.video))
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                return
            yield img[..., 0].astype(np.float32)
    finally:
        cap.release()


def _std_about_mean(values: np.ndarray) -> float:
    """rms over pixels of each pixel's std about its temporal mean (ddof 1); ``values`` (frames, pixels)."""
    dev = values - values.mean(axis=0, dtype=np.float64)
    return float(np.sqrt((dev * dev).mean() * len(values) / (len(values) - 1)))


def _about_mean(F: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, float]:
    """Deviations of each pixel from its temporal mean, and their rms over the region (per-pixel std, ddof 1)."""
    return F - F.mean(axis=0, dtype=np.float64), _std_about_mean(F[:, region])


def _block_ratio(A: np.ndarray, region: np.ndarray, pix: float) -> float:
    """std of the 8x8 block means of ``A`` inside ``region`` over (per-pixel std / 8)."""
    h, w = A.shape[1:]
    bh, bw = h // 8, w // 8
    blocks = A[:, :bh * 8, :bw * 8].reshape(len(A), bh, 8, bw, 8).mean(axis=(2, 4))
    inside = region[:bh * 8, :bw * 8].reshape(bh, 8, bw, 8).all(axis=(1, 3))
    return float(blocks[:, inside].std() / (pix / 8))


def measure(folder: Path, frames: int = 90) -> Noise:
    d = drive_format.load(folder / "drive.yaml")
    truth = drive_format.load_truth(d.truth_path, drive=d)
    decoded = _decode(d)
    F = np.array([f for _, f in zip(range(frames), decoded)])
    h, w = F.shape[1:]
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    g = np.stack([u, v, np.ones_like(u)], -1) @ truth.homography(0).T
    X, Y = g[..., 0] / g[..., 2], g[..., 1] / g[..., 2]
    region = (X >= 0) & (Y <= 0) & (np.hypot(X, Y) < 3.0) & (v > h // 4)
    diff = np.diff(F, axis=0) / np.sqrt(2)
    pix = float(diff[:, region].std())
    dev, about = _about_mean(F, region)
    local = F - (F[:, region].mean(axis=1) - F[:, region].mean())[:, None, None]
    _, about_local = _about_mean(local, region)
    # the whole drive: its region's pixels only (a drive's full frames as floats would be ~0.3 GB)
    every = np.concatenate([F[:, region], np.array([f[region] for f in decoded]).reshape(-1, int(region.sum()))])
    whole = _std_about_mean(every)
    return Noise(grey=float(F[:, region].mean()), diff=pix, diff_blocks=_block_ratio(diff, region, pix),
                 about_mean=about, about_mean_local=about_local, mean_blocks=_block_ratio(dev, region, about),
                 whole_drive=whole, frames=len(every))


def main() -> None:
    names = sys.argv[1:] or DEFAULT
    print("drive                              grey  diff/sqrt2 (block)  about the mean, 3 s (block)  "
          "[region mean removed]  whole drive")
    for name in names:
        folder = Path(name) if Path(name).is_dir() else ROOT / name
        n = measure(folder)
        print(f"{folder.name:<34} {n.grey:5.1f}  {n.diff:6.2f} ({n.diff_blocks:4.2f})     {n.about_mean:6.2f} "
              f"({n.mean_blocks:4.2f})              [{n.about_mean_local:4.2f}]                 "
              f"{n.whole_drive:5.2f} ({n.frames} frames)")


if __name__ == "__main__":
    main()
