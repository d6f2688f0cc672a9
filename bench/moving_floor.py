"""Why no moving drive is flagged in time: the textured floor's own residual under a moving camera.

Every in-time APPROACHING so far is on a parked drive (issue 6's figures). This
bench measures what a detector of the moving drives is up against, with an
exact empty twin of each moving approach scenario: the same scenario, seed and
vehicle path rendered without the people. Both the approach drive and its twin
are rendered with the current simulator (cached, ~1 min each the first time)
and replayed through the whole graph (`vehicle_nlos.replay.replay`); on the
profiles, the detector's matched-filter output ``D`` (`detect.step_filter`,
as in bench/detection_snr.py) gives:

1. the twin's null: the temporal spread per bearing bin of D where nobody is
   there, median over bins, against parked_empty's (grey levels);
2. the oracle of bench/detection_snr.py, 1.5 / 1.0 / 0.5 s before emergence:
   D summed along the TRUE bearing over the last 10 / 20 / 40 frames, over the
   spread of such sums on the twin (a searching detector needs ~4);
3. the person alone: the same sums of D(approach) - D(twin), over the spread
   of those differences >= 20 deg from the person (the two renders' noise
   only): what the person's signal would be worth if the floor left nothing.

Then the mechanism, on moving_approach's twin, without the stabiliser: the
frames sampled through the TRUE homographies (`ground_raster.GroundRaster`,
`background.GroundBackground` and `cornercam.CornerInference` at their
defaults, as the nodes run them) and D's null spread, for (a) the twin as
rendered, (b) its frames blurred by 1.5 px before sampling, (c) the twin
re-rendered with an untextured floor (no multi-scale contrast, grain, paving
joints, or sidewalk of its own albedo).

Measured (2026-12-18; 640x360, the committed scenarios; the renders are
those of sim_data/, bit for bit):

- The twins' null of D is 0.12-0.27 grey, against 0.072 on parked_empty.
- The person alone, at -0.5 s (best window): moving_approach 4.8,
  moving_vibration_approach 1.2, moving_fast_approach 0.3 (3 m/s from 21 m:
  the region is small and far until late; valid only from 3.47 s, after its
  frame moved onto the corner at 2.97 s), moving_slow_approach_bright 2.8.
  Even with nothing left of the floor, only moving_approach would be in reach
  0.5 s before emergence. (Before the stabiliser moved a far-starting car's
  frame onto the corner late, moving_fast_approach's frame stayed 71 cm from
  it, valid from 3.0 s and 0.6 alone; through the true homographies, centred
  on the corner, 1.0-1.9: the offset was not what kept it out of reach;
  measured separately.)
- The oracle over the twin's null at -0.5 s: 2.2, 1.0, 2.9 and 0.7. The floor's
  residual at the person's bearing is as large as the person's signal, of
  either sign: moving_fast_approach's 2.9 is the floor, the person there is 0.3
  (before the late move: 4.0 and 0.6).
- At 960x540 (``--size 960x540``) it is no better: the twins' null is 0.10-0.39
  against parked_empty's 0.055 (moving_approach 0.39, seven times), and the
  person alone at -0.5 s 3.4 / 1.3 / 1.6 / 2.2 (the same order; moving_fast_approach
  3.5 before its frame moved onto the corner late, at 2.03 s here, which restarts
  the background). Finer pixels see less sensor noise, and more of the floor's
  texture change.
- Through the true homographies the twin's null is 0.31 as rendered, 0.34 with
  the blur, 0.105 untextured (measured separately: with paving joints only
  off 0.31, contrast only off 0.32, grain only off 0.34; a lossless twin
  through the graph 0.26 against 0.29; bicubic instead of bilinear texels
  0.33). So it is neither the tracking nor the codec nor the joints: it is the
  texture seen through a pixel footprint that shrinks as the car nears the
  corner. The simulator reads the floor from a mip-map at each pixel's
  footprint, as a camera's pixels integrate it, so a fixed floor point's grey
  level drifts as the car approaches (per ground cell 0.87 grey/s median over
  3-6 s, against 0.20 parked) and the 2 s background lags it; blurring the
  image makes the drift larger, not smaller.
- Tried against it, with this bench's twins, none kept:
  - a per-cell drift rate in the background (a local linear trend, Holt's
    method) with a time constant of 0.5-4 s: the twins' null goes 0.27 ->
    0.23-0.27 (moving_approach), 0.27 -> 0.16-0.23 (slow_approach_bright),
    0.12 -> 0.14-0.17 (vibration_approach), and the person alone at -0.5 s
    falls (moving_approach 4.6 -> 0.3-2.6 over 20 frames): a penumbra that
    grows is a drift as well;
  - ``background.time_constant_s`` 1 / 0.5 s: the null falls to 0.19 / 0.14
    on moving_approach and its oracle at -0.5 s rises 2.2 -> 2.8 / 3.6, but
    not on the other two drives scored (0.4-0.8), and on the committed drives
    1 s flags 4/15 in time against 5/15 (bench/detection.py: the parked
    drives lose signal); 1.5 s 5/15, median lead 0.50 s (0.52), bearing error
    at the first alert 4.7 deg median (2.5);
  - each cell's weight divided by its own excess residual variance (a 2 s
    average of n r^2 over its median across cells, at least 1): the twins'
    null 0.27 / 0.12 / 0.27 -> 0.33 / 0.09 / 0.19, and on the committed drives
    3/15 in time against 5/15, still no moving drive;
  - the residual winsorised at 3 robust sigmas per frame (the moving twin's
    residuals are heavy-tailed: 5.6% beyond 3 robust sigmas, 1.5% parked):
    the twins' null 0.31 / 0.14 / 0.26, and on the committed drives 5/15 in
    time, median lead 0.53 s, a different set; with new seeds (--reseed
    1000-4000) 12/60 against 11/60, the extra one a noise track 23 deg from
    the person.

    python bench/moving_floor.py [--drives moving_approach ...] [--skip-mechanism] [--size 960x540]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
from pathlib import Path

import cv2
import numpy as np
from detection_snr import ORACLE_LEADS, along_truth, first_person, null_spread, null_sum_spread, step_statistic
from throughput import cache_dir, rendered

from vehicle_nlos import drive as drive_format
from vehicle_nlos.background import GroundBackground
from vehicle_nlos.camera import source_for_drive
from vehicle_nlos.cornercam import CornerInference
from vehicle_nlos.geometry import Region
from vehicle_nlos.ground_raster import GroundRaster
from vehicle_nlos.replay import replay
from vehicle_nlos.sim.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
DRIVES = ("moving_approach", "moving_vibration_approach", "moving_fast_approach", "moving_slow_approach_bright")
WINDOWS = (10, 20, 40)  # frames summed along the true bearing
AWAY_DEG = 20.0  # bins this far from the person measure the two renders' noise
TEXEL_M = 0.007  # the stabiliser's default sample_raster_m
FLAT_FLOOR = {"contrast": 0.0, "grain": 0.0, "joint_spacing": 0.0}


def scenario(name: str, size: tuple[int, int] | None) -> Scenario:
    """The committed scenario ``name``, its camera at ``size`` (W, H) if given."""
    sc = load_scenario(ROOT / "sim_data/scenarios" / f"{name}.yaml")
    if size:
        if sc.codec.name == "h264" and size[0] % 64:  # as load_scenario says: libx264 is not repeatable there
            raise SystemExit(f"--size {size[0]}x{size[1]}: {name} is H.264, whose width must be a multiple of 64")
        sc = dataclasses.replace(sc, camera=dataclasses.replace(sc.camera, width=size[0], height=size[1]))
    return sc


def variant(sc: Scenario, tag: str, *, people: bool = True, flat: bool = False) -> Path:
    """``sc`` (optionally without people, on an untextured floor) rendered into the bench cache."""
    scene = sc.scene if people else dataclasses.replace(sc.scene, people=())
    if flat:
        floor = dataclasses.replace(scene.floor, sidewalk_albedo=scene.floor.albedo, **FLAT_FLOOR)
        scene = dataclasses.replace(scene, floor=floor)
    sc = dataclasses.replace(sc, name=f"{sc.name}_{tag}", scene=scene, expect=sc.expect if people else "negative")
    size = f"{sc.camera.width}x{sc.camera.height}"
    key = hashlib.sha256(sc.source.read_bytes() + f"moving_floor {tag} {size} v1".encode()).hexdigest()[:10]
    return rendered(sc, cache_dir() / f"{sc.name}_{key}")


def profiles(yml: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(stamps, bearings, x, valid) of every profile of the replay of ``yml``."""
    ps = replay(yml, keep_messages=True).profiles
    x = np.stack([np.nan_to_num(np.asarray(p.x, float)) for p in ps])
    return np.array([p.stamp for p in ps]), np.asarray(ps[0].bearings_deg), x, np.array([p.valid for p in ps])


def report(name: str, approach: Path, twin: Path, parked_null: float) -> None:
    t, b, xa, va = profiles(approach)
    tw, _, xt, vt = profiles(twin)
    if tw.shape != t.shape:
        raise SystemExit(f"{name}: the twin has {tw.size} profiles, the approach drive {t.size}")
    truth = drive_format.load_truth(drive_format.load(approach).truth_path)
    te, tt, bb = first_person(truth)
    Da, Dt = step_statistic(xa, b), step_statistic(xt, b)
    ok = va & vt
    twin_null = null_spread(Dt[vt])
    sums = {w: null_sum_spread(Dt[vt], w) for w in WINDOWS}
    diff = Da - Dt
    away = np.abs(b[None, :] - np.interp(t, tt, bb)[:, None]) > AWAY_DEG
    before = ok & (t < te)
    diff_noise = float(1.4826 * np.median(np.abs(diff[before][away[before]])))
    sig, alone = along_truth(t, b, Da, tt, bb), along_truth(t, b, diff, tt, bb)
    print(f"{name}: emerges at {te:.2f} s, valid from {t[ok][0]:.2f} s; twin's null of D {twin_null:.3f} "
          f"(parked_empty {parked_null:.3f}); the two renders' difference {diff_noise:.3f}")
    for lead in ORACLE_LEADS:
        k = int(np.searchsorted(t, te - lead, side="right"))
        cells = []
        for w in WINDOWS:
            if k < w or not ok[k - w:k].all():
                cells.append("   -   ")
                continue
            oracle = abs(float(sig[k - w:k].sum())) / sums[w]
            person = abs(float(alone[k - w:k].sum())) / (diff_noise * math.sqrt(w))
            cells.append(f"{oracle:4.1f}/{person:4.1f}")
        print(f"   -{lead:.1f} s (true bearing {np.interp(te - lead, tt, bb):5.1f} deg): " + "  ".join(cells))


def true_h_null(yml: Path, blur_px: float = 0.0) -> float:
    """D's null spread of the drive sampled through its true homographies (no stabiliser), nodes' defaults."""
    d = drive_format.load(yml)
    truth = drive_format.load_truth(d.truth_path)
    background, inference = GroundBackground(), CornerInference()
    sampler, rows, last = None, [], None
    with source_for_drive(d) as src:
        for k in range(truth.frames):
            f = src.read()
            if f is None:
                break
            image = f.image if not blur_px else cv2.GaussianBlur(f.image, (0, 0), blur_px)
            if sampler is None:
                sampler = GroundRaster(Region(), image.shape, d.image_to_ground, texel_m=None, largest_texel_m=TEXEL_M)
            patch = sampler.patch(image, truth.homography(k), stamp=f.stamp, seq=k)
            r = background.update(patch.values, patch.mask, patch.counts, f.stamp, patch.counted_pixels)
            dt = 1 / d.fps if last is None else f.stamp - last
            last = f.stamp
            if r.valid:
                p = inference.update(r.values, r.mask, r.counts, dt, r.n_pixels)
                if p.valid:
                    rows.append((np.nan_to_num(np.asarray(p.x, float)), np.asarray(p.bearings_deg)))
    if not rows:
        return math.nan
    return null_spread(step_statistic(np.stack([x for x, _ in rows]), rows[0][1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", nargs="+", default=list(DRIVES), help="moving approach scenarios")
    ap.add_argument("--skip-mechanism", action="store_true", help="only the twins' oracle, not the true-H runs")
    ap.add_argument("--size", metavar="WxH", help="render every drive at this size (default: the scenarios')")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x")) if args.size else None
    empty = variant(scenario("parked_empty", size), "sized") if size else ROOT / "sim_data/parked_empty/drive.yaml"
    _, b, x, v = profiles(empty)
    parked_null = null_spread(step_statistic(x[v], b))
    windows = "/".join(map(str, WINDOWS))
    print(f"per lead before emergence and window ({windows} frames): oracle over the twin's null / the person alone "
          "over the renders' noise (a searching detector needs ~4)")
    scenarios = {name: scenario(name, size) for name in args.drives}
    for name, sc in scenarios.items():
        report(name, variant(sc, "approach"), variant(sc, "twin", people=False), parked_null)
    if args.skip_mechanism:
        return
    sc = scenarios.get("moving_approach") or scenario("moving_approach", size)
    twin, flat = variant(sc, "twin", people=False), variant(sc, "flat_twin", people=False, flat=True)
    print(f"\n{sc.name}'s twin through its TRUE homographies, null of D (parked_empty through the graph "
          f"{parked_null:.3f}):")
    print(f"  as rendered                      {true_h_null(twin):.3f}")
    print(f"  frames blurred by 1.5 px first   {true_h_null(twin, blur_px=1.5):.3f}")
    print(f"  untextured floor                 {true_h_null(flat):.3f}")


if __name__ == "__main__":
    main()
