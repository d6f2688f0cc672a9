"""Why detection comes late: the person's step against the null noise of the profile, and that noise's shape.

Each drive is replayed through the whole graph (`vehicle_nlos.replay.replay`)
and its bearing profiles are analysed offline:

1. Null noise, on each empty parked drive: the per-frame step statistic ``D``
   of the detector's matched filter (`detect.step_filter`, default guard and
   window) has a temporal spread per bearing bin (printed: the median over bins,
   grey levels). Its covariance across bearings is decomposed: the fraction of
   the variance carried by the top three modes, and the spread left once they
   are projected out. A spread near the sensor bound after removing a few
   smooth modes means the excess is structured (shared by all bearings), so a
   whitened test could gain that factor; a spread that stays high would mean
   noise at the scale of a person, which no test removes.
2. Signal, on each approaching parked drive: the person's step in the cumulative
   profile ``C(b) = integral_0^b x`` at the TRUE bearing (mean of C above the
   person minus below, against the first valid second) at 2, 1 and 0.5 s before
   emergence, in grey levels, and its ratio to the null spread of (1) with and
   without the modes: the per-frame SNR a detector can work with.

The sensor bound printed beside it is ``noise * sqrt(2 / (n_pixels / 2))``: two
halves of the observation region, each averaged over its pixels.

    python bench/null_modes.py [--empty parked_empty parked_standing] [--drives parked_approach ...]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from vehicle_nlos import drive as drive_format
from vehicle_nlos.detect import DetectorConfig, step_filter
from vehicle_nlos.replay import replay

ROOT = Path(__file__).resolve().parents[1]
MODES = 3
LEADS = (2.0, 1.0, 0.5)


def profiles(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(stamps, bearings, x of the valid frames, median per-pixel noise, median pixel count)."""
    res = replay(ROOT / "sim_data" / name / "drive.yaml")
    ok = [p for p in res.profiles if p.valid]
    return (np.array([p.stamp for p in ok]), np.asarray(ok[0].bearings_deg), np.stack([p.x for p in ok]),
            float(np.median([p.noise for p in ok])), float(np.median([p.n_pixels for p in ok])))


def null_spread(x: np.ndarray, bearings: np.ndarray) -> tuple[float, float, float]:
    """(median per-bin std of D, fraction of its variance in the top modes, median std with them removed)."""
    cfg = DetectorConfig()
    bin_deg = float(np.median(np.diff(bearings)))
    D = np.stack([step_filter(xi, math.radians(bin_deg), round(cfg.match_guard_deg / bin_deg),
                              round(cfg.match_window_deg / bin_deg)) for xi in x])
    D -= D.mean(axis=0)
    w, V = np.linalg.eigh(np.cov(D.T))
    top = V[:, -MODES:]
    rest = D - (D @ top) @ top.T
    return float(np.median(D.std(axis=0))), float(w[-MODES:].sum() / w.sum()), float(np.median(rest.std(axis=0)))


def step_at_truth(t: np.ndarray, bearings: np.ndarray, x: np.ndarray, truth: drive_format.Truth) -> dict:
    """The person's step in C at the true bearing, LEADS seconds before the first emergence (grey levels)."""
    person = min((p for p in truth.people if p.get("t_emerge") is not None), key=lambda p: p["t_emerge"])
    rows = person["rows"]
    tt, bb = np.array([r["t"] for r in rows]), np.array([r["bearing"] for r in rows])
    C = np.cumsum(x, axis=1) * math.radians(float(np.median(np.diff(bearings))))
    C -= C[t < t[0] + 1.0].mean(axis=0)
    out = {}
    for lead in LEADS:
        sel = np.abs(t - (person["t_emerge"] - lead)) <= 0.1
        if not sel.any():
            continue
        j = int(np.argmin(np.abs(bearings - np.interp(person["t_emerge"] - lead, tt, bb))))
        lo, hi = max(j - 3, 1), min(j + 4, len(bearings) - 1)
        out[lead] = float(np.mean(C[sel, hi:].mean(axis=1) - C[sel, :lo].mean(axis=1)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--empty", nargs="+", default=["parked_empty", "parked_cheap_camera_empty",
                                                   "parked_heavy_compression_empty"])
    ap.add_argument("--drives", nargs="+", default=["parked_approach", "parked_approach_lossless",
                                                    "parked_approach_fast", "parked_two_people"])
    args = ap.parse_args()

    print(f"null noise of the step statistic D (grey levels), top {MODES} cross-bearing modes:")
    print(f"{'drive':34s} {'std D':>7s} {'modes':>6s} {'std rest':>9s} {'sensor':>7s}")
    nulls = []
    for name in args.empty:
        _, b, x, noise, npx = profiles(name)
        raw, frac, rest = null_spread(x, b)
        nulls.append((raw, rest))
        print(f"{name:34s} {raw:7.3f} {frac:6.0%} {rest:9.3f} {noise * math.sqrt(4.0 / npx):7.3f}")
    raw0, rest0 = nulls[0]

    print(f"\nperson's step at the true bearing (grey levels) and per-frame SNR against {args.empty[0]}'s "
          f"null (raw / modes removed):")
    for name in args.drives:
        t, b, x, _, _ = profiles(name)
        steps = step_at_truth(t, b, x, drive_format.load_truth(ROOT / "sim_data" / name / "truth.json"))
        cells = "  ".join(f"-{lead:.1f} s: {s:+.3f} ({abs(s) / raw0:4.1f} / {abs(s) / rest0:4.1f})"
                          for lead, s in steps.items())
        print(f"{name:34s} {cells}")


if __name__ == "__main__":
    main()
