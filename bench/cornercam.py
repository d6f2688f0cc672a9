"""Per-frame cost of the corner-camera core: ground patch + background + inference.

Prints, for 960x540 and 1280x720 frames with the whole observation region
(rho 0.3-3 m) in view: the time of each stage and of the three together
(median over frames), as a fraction of the 33.3 ms frame period at 30 fps,
and as a ratio to a plain ``cv2.warpPerspective`` of the same region onto a
ground raster with as many cells as the region has pixels (bilinear) -- the
obvious rectification, which throws no pixel away only if its raster is that
fine. Each size is measured pixel by pixel (the default) and in the pixel
blocks the stabiliser node's ``sample_max_width: 640`` would sample it in
(`geometry.block_for`: 2x2 blocks at these sizes; geometry.py "Pixel blocks"
says what they cost in sensitivity). Parked camera (one homography, cached index maps) and moving camera
(a new homography every frame) are both measured; a moving camera also
recomputes the inference's gain every frame (its pixels per psi bin change),
measured as "inference, new gain". One thread (OpenCV, BLAS) unless
``OPENBLAS_NUM_THREADS`` is set (e.g. ``OPENBLAS_NUM_THREADS=2`` to see what
BLAS threads do to the small products under load). The machine is shared:
figures are noisy; ratios are taken in the same run.

    python bench/cornercam.py [--frames 300]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from vehicle_nlos import geometry as g  # noqa: E402
from vehicle_nlos.background import GroundBackground  # noqa: E402
from vehicle_nlos.calibrate import corner_camera_homography  # noqa: E402
from vehicle_nlos.cornercam import CornerInference  # noqa: E402

PERIOD_MS = 1000.0 / 30.0


def camera_H(w: int, h: int, *, cam=(2.2, -6.0), height=1.4, yaw_deg=-14.0, pitch_deg=24.0) -> np.ndarray:
    """Image-to-ground homography of a pinhole camera (focal length scaled with the width)."""
    f = 680.0 * w / 960.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return corner_camera_homography(K, cam, height, yaw_deg, pitch_deg)


def frames(w: int, h: int, n: int = 16) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    base = rng.integers(60, 180, (h, w)).astype(np.int16)
    return [np.clip(base + rng.normal(0, 1.5, (h, w)), 0, 255).astype(np.uint8) for _ in range(n)]


def median_ms(fn, reps: int) -> float:
    """Median time of ``fn(i)`` in ms (the 10th percentile goes to LOW: the figure under less contention)."""
    times = []
    for i in range(reps):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    LOW.append(1e3 * float(np.percentile(times, 10)))
    return 1e3 * float(np.median(times))


LOW: list[float] = []


def bench(w: int, h: int, reps: int, block: int) -> None:
    region = g.Region(0.3, 3.0)
    H = camera_H(w, h)
    imgs = frames(w, h)
    sampler = g.GroundSampler(region, (h, w), H, block=block)
    bg = GroundBackground()
    inf = CornerInference()
    moving_inf = CornerInference(gain_tolerance=0.0)  # recomputes the gain every frame, as a moving camera does
    counts = sampler.counts(H)
    n_px = int(counts.sum())
    state = {}

    def patch(i):
        state["p"] = sampler.sample(imgs[i % len(imgs)], H)

    def background(i):
        v, m, _ = state["p"]
        state["r"] = bg.update(v, m, counts, i / 30)

    def inference(i):
        r = state["r"]
        state["x"] = inf.update(r.values, r.mask, r.counts)

    def moving_inference(i):
        r = state["r"]
        state["x"] = moving_inf.update(r.values, r.mask, r.counts)

    for i in range(300):  # warm up caches, background and the noise estimates (10 s: steady state)
        patch(i), background(i), inference(i), moving_inference(i)
    updates = inf.gain_updates
    LOW.clear()
    t_patch = median_ms(patch, reps)
    t_bg = median_ms(lambda i: (patch(i), background(i)), reps) - t_patch
    t_all = median_ms(lambda i: (patch(i), background(i), inference(i)), reps)
    t_inf = t_all - t_patch - t_bg
    low_all = LOW[-1]
    t_inf_moving = median_ms(lambda i: (patch(i), background(i), moving_inference(i)), reps) - t_patch - t_bg

    # the plain rectification: warpPerspective onto a Cartesian ground raster of ~n_px cells
    cell = math.sqrt(region.rho_max ** 2 * math.pi / 4 / n_px)  # quarter disc at that cell size
    size = int(math.ceil(region.rho_max / cell))
    ground_to_raster = np.array([[1 / cell, 0, 0], [0, 1 / cell, region.rho_max / cell], [0, 0, 1.0]])
    M = ground_to_raster @ H  # image -> raster
    t_warp = median_ms(lambda i: cv2.warpPerspective(imgs[i % len(imgs)], M, (size, size), flags=cv2.INTER_LINEAR),
                       reps)

    # a moving camera: a new homography every frame (index maps recomputed)
    Hs = [camera_H(w, h, cam=(2.2, -6.0 + 0.002 * k), yaw_deg=-14.0 + 0.01 * k) for k in range(reps)]
    t_move = median_ms(lambda i: sampler.sample(imgs[i % len(imgs)], Hs[i]), reps)

    how = "pixel by pixel" if block == 1 else f"in {block}x{block} blocks (sample_max_width 640)"
    print(f"{w}x{h} {how}: {n_px} region pixels -> {counts.size} ground cells ({sampler.grid.n_rho} rho x "
          f"{sampler.grid.n_psi} psi), {inf.n_bearings} bearings; gain recomputed "
          f"{inf.gain_updates - updates}x in {reps} steady-state frames")
    print(f"  parked camera  patch {t_patch:6.3f} ms  background {t_bg:6.3f} ms  inference {t_inf:6.3f} ms")
    print(f"  total          {t_all:6.3f} ms/frame = {t_all / PERIOD_MS:6.1%} of the 30 fps period; "
          f"{t_all / t_warp:4.2f}x a warpPerspective of the region ({t_warp:.3f} ms, {size}x{size} raster); "
          f"10th percentile {low_all:.3f} ms")
    t_moving = t_move + t_bg + t_inf_moving
    print(f"  moving camera  patch {t_move:6.3f} ms (new H each frame)  inference, new gain {t_inf_moving:6.3f} ms "
          f"-> total ~{t_moving:6.3f} ms = {t_moving / PERIOD_MS:5.1%} of the period")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="timed frames per figure")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print(f"corner-camera core, OpenCV one thread, OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}; "
          "figures are medians over frames on a shared machine (noisy)")
    for w, h in ((960, 540), (1280, 720)):
        for block in sorted({1, g.block_for(w, 640)}):
            bench(w, h, args.frames, block)


if __name__ == "__main__":
    main()
