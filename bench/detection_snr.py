"""Why detection comes late: the person's step at the true bearing against the per-frame null noise.

Each drive is replayed through the whole graph (`vehicle_nlos.replay.replay`)
and its bearing profiles are analysed offline:

1. Null noise, on each empty parked drive: the temporal spread per bearing bin
   of the detector's matched-filter output ``D`` (`detect.step_filter`, default
   guard and window), median over bins, in grey levels. For scale: on a
   re-render of parked_empty with lossless video and no camera vibration it is
   0.034 (sensor noise only), with vibration 0.047, as committed (H.264) 0.071.
2. Signal, on each approaching parked drive, 1 and 0.5 s before emergence: the
   per-frame SNR at the TRUE bearing (the strongest of the +-2 bins around it,
   averaged over +-0.1 s) of three linear tests, each normalised by its own null
   spread on the first empty drive: (a) D as the detector uses it; (b) D with
   that drive's top three cross-bearing modes (93-95% of D's null variance)
   projected out of both; (c) the whitened step test on the cumulative profile
   ``C(b) = integral_0^b x``: ``u^T S^-1 c / sqrt(u^T S^-1 u)`` for a step u at
   the bearing (softened over +-2 bins), S the empty drive's covariance of C
   shrunk 5% toward its diagonal: the most powerful linear test of a step in
   that noise. Those modes are mostly the overlap of D's sliding windows (they
   are as strong on the lossless, still render), and a person's response lies in
   them too: (b) and (c) gain nothing over (a), so the per-frame SNR is set by
   the signal and the video, not by the choice of linear statistic.
3. The best any detector of D could do, on every approaching parked drive: an
   oracle that knows the person's true bearing at every frame (and the sign of
   their step) sums the per-frame D along it over the last w frames, 1.5, 1.0
   and 0.5 s before emergence; the sum is divided by the spread (1.4826 MAD,
   median over bins) of w-frame sums of D on the drive's empty twin (same
   camera and video), so the temporal correlation of the noise is counted. A
   real detector does not know the trajectory: it searches bearings and
   speeds, so it needs about 4 where the oracle needs 1. Where the oracle is
   below 4 no detector of D can flag the person that early. (The moving drives
   are left out: as the region grows, D's mean drifts on the empty drive, and
   its spread is no null for them.)

    python bench/detection_snr.py [--empty parked_empty ...] [--drives parked_approach ...] [--oracle NAME:EMPTY ...]
"""

from __future__ import annotations

import argparse
import functools
import math
from pathlib import Path

import numpy as np

from vehicle_nlos import drive as drive_format
from vehicle_nlos.detect import DetectorConfig, step_filter
from vehicle_nlos.replay import replay

ROOT = Path(__file__).resolve().parents[1]
MODES = 3
LEADS = (1.0, 0.5)
ORACLE_LEADS = (1.5, 1.0, 0.5)
ORACLE_WINDOWS = (1, 10, 20, 40)  # frames summed along the true trajectory
ORACLE_DRIVES = ("parked_approach:parked_empty", "parked_approach_bright:parked_empty",
                 "parked_approach_far_lane:parked_empty", "parked_approach_fast:parked_empty",
                 "parked_approach_lossless:parked_empty", "parked_approach_slow_near:parked_empty",
                 "parked_two_people:parked_empty", "parked_cheap_camera_approach:parked_cheap_camera_empty",
                 "parked_clouds_approach:parked_clouds_empty",
                 "parked_heavy_compression_approach:parked_heavy_compression_empty")


@functools.cache
def profiles(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps, bearings, x) of the drive's valid profiles."""
    res = replay(ROOT / "sim_data" / name / "drive.yaml", keep_messages=True)
    ok = [p for p in res.profiles if p.valid]
    return np.array([p.stamp for p in ok]), np.asarray(ok[0].bearings_deg), np.stack([p.x for p in ok])


def step_statistic(x: np.ndarray, bearings: np.ndarray) -> np.ndarray:
    """The detector's matched-filter output D of every profile (rows of x), default guard and window."""
    cfg = DetectorConfig()
    bin_deg = float(np.median(np.diff(bearings)))
    guard, window = round(cfg.match_guard_deg / bin_deg), round(cfg.match_window_deg / bin_deg)
    return np.stack([step_filter(xi, math.radians(bin_deg), guard, window) for xi in x])


class Tests:
    """The three per-frame tests of the module docstring, with their null statistics from an empty drive."""

    def __init__(self, bearings: np.ndarray, x_empty: np.ndarray) -> None:
        self.bearings = bearings
        self.bin_rad = math.radians(float(np.median(np.diff(bearings))))
        D = step_statistic(x_empty, bearings)
        self.D_mean = D.mean(axis=0)
        _, V = np.linalg.eigh(np.cov((D - self.D_mean).T))
        self.V = V[:, -MODES:]
        C = self.C(x_empty)
        self.C_mean = C.mean(axis=0)
        S = np.cov((C - self.C_mean).T)
        S = 0.95 * S + 0.05 * np.diag(np.diag(S))
        n = bearings.size
        j = np.arange(n)
        U = np.clip((j[None, :] - j[:, None] + 2.5) / 5.0, 0.0, 1.0)  # row k: a step at bin k
        SiU = np.linalg.solve(S, U.T)
        self.W = SiU / np.sqrt(np.einsum("jk,kj->j", U, SiU))  # column k: the whitened test of a step at k
        self.scales = [self._raw(D).std(axis=0), self._projected(D).std(axis=0), self._white(C).std(axis=0)]

    def C(self, x: np.ndarray) -> np.ndarray:
        return np.cumsum(x, axis=1) * self.bin_rad

    def _raw(self, D: np.ndarray) -> np.ndarray:
        return D - self.D_mean

    def _projected(self, D: np.ndarray) -> np.ndarray:
        r = D - self.D_mean
        return r - (r @ self.V) @ self.V.T

    def _white(self, C: np.ndarray) -> np.ndarray:
        return (C - self.C_mean) @ self.W

    def snr(self, x: np.ndarray) -> list[np.ndarray]:
        """Per-frame, per-bin z of the three tests (the empty drive's mean removed, its spread divided out)."""
        D, C = step_statistic(x, self.bearings), self.C(x)
        return [f(a) / s for f, a, s in zip((self._raw, self._projected, self._white), (D, D, C), self.scales)]


def first_person(truth: drive_format.Truth) -> tuple[float, np.ndarray, np.ndarray]:
    """(t_emerge, row times, row bearings) of the first person to emerge."""
    person = min((p for p in truth.people if p.get("t_emerge") is not None), key=lambda p: p["t_emerge"])
    return (float(person["t_emerge"]), np.array([r["t"] for r in person["rows"]]),
            np.array([r["bearing"] for r in person["rows"]]))


def snr_at_truth(t: np.ndarray, bearings: np.ndarray, z: np.ndarray, truth: drive_format.Truth) -> dict:
    """|z| at the true bearing (strongest of +-2 bins, mean over +-0.1 s), LEADS s before the first emergence."""
    te, tt, bb = first_person(truth)
    out = {}
    for lead in LEADS:
        sel = np.abs(t - (te - lead)) <= 0.1
        if sel.any():
            j = int(np.argmin(np.abs(bearings - np.interp(te - lead, tt, bb))))
            out[lead] = float(np.mean(np.abs(z[sel, max(j - 2, 0):j + 3]).max(axis=1)))
    return out


def window_sums(D: np.ndarray, w: int) -> np.ndarray:
    """Sums of w consecutive rows of D (frames), every start."""
    cs = np.concatenate([np.zeros((1, D.shape[1])), np.cumsum(D, axis=0)])
    return cs[w:] - cs[:-w]


def null_sum_spread(D_empty: np.ndarray, w: int) -> float:
    """Robust spread of w-frame sums of D at a fixed bin under "nobody there" (median over bins)."""
    S = window_sums(D_empty - np.median(D_empty, axis=0), w)
    return float(np.median(1.4826 * np.median(np.abs(S - np.median(S, axis=0)), axis=0)))


def along_truth(t: np.ndarray, bearings: np.ndarray, D: np.ndarray, tt: np.ndarray, bb: np.ndarray) -> np.ndarray:
    """D at the person's true bearing (rows ``tt`` / ``bb`` of `first_person`), frame by frame."""
    return np.array([np.interp(np.interp(ti, tt, bb), bearings, Di) for ti, Di in zip(t, D)])


def null_spread(D: np.ndarray) -> float:
    """Median over bearing bins of D's spread in time."""
    return float(np.median(D.std(axis=0)))


def oracle_snr(t: np.ndarray, bearings: np.ndarray, D: np.ndarray, truth: drive_format.Truth,
               spreads: dict[int, float]) -> dict[float, list[float]]:
    """Per lead: |sum of D along the true bearing over the last w frames| / its null spread, per window w."""
    te, tt, bb = first_person(truth)
    along = along_truth(t, bearings, D, tt, bb)
    out = {}
    for lead in ORACLE_LEADS:
        k = int(np.searchsorted(t, te - lead, side="right"))  # frames up to te - lead
        out[lead] = [abs(float(along[max(k - w, 0):k].sum())) / spreads[w] if k >= w else math.nan
                     for w in ORACLE_WINDOWS]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--empty", nargs="+", default=["parked_empty", "parked_cheap_camera_empty",
                                                   "parked_heavy_compression_empty"])
    ap.add_argument("--drives", nargs="+", default=["parked_approach", "parked_approach_lossless",
                                                    "parked_approach_fast", "parked_two_people"])
    ap.add_argument("--oracle", nargs="*", default=list(ORACLE_DRIVES), metavar="NAME:EMPTY",
                    help="approaching drive and its empty twin for the trajectory oracle (none: skip it)")
    args = ap.parse_args()

    print("null noise of the step statistic D (grey levels, median over bearing bins of its spread in time):")
    empty = {name: profiles(name) for name in args.empty}
    for name, (_, b, x) in empty.items():
        print(f"  {name:34s} {null_spread(step_statistic(x, b)):.3f}")
    _, b, x_empty = empty[args.empty[0]]
    tests = Tests(b, x_empty)
    print(f"\nper-frame SNR at the true bearing, nulls from {args.empty[0]}: "
          "D / D without the modes / whitened step in C")
    for name in args.drives:
        t, b, x = profiles(name)
        truth = drive_format.load_truth(ROOT / "sim_data" / name / "truth.json")
        per_test = [snr_at_truth(t, b, z, truth) for z in tests.snr(x)]
        cells = "   ".join(f"-{lead:.1f} s: " + " / ".join(f"{r[lead]:4.1f}" for r in per_test) for lead in per_test[0])
        print(f"{name:34s} {cells}")

    if args.oracle:
        windows = "/".join(map(str, ORACLE_WINDOWS))
        print(f"\noracle SNR: D summed along the TRUE bearing over the last {windows} frames, over its null spread "
              "on the empty twin (a searching detector needs ~4)")
        for pair in args.oracle:
            name, _, empty_name = pair.partition(":")
            _, be, xe = profiles(empty_name or "parked_empty")
            spreads = {w: null_sum_spread(step_statistic(xe, be), w) for w in ORACLE_WINDOWS}
            t, b, x = profiles(name)
            truth = drive_format.load_truth(ROOT / "sim_data" / name / "truth.json")
            snr = oracle_snr(t, b, step_statistic(x, b), truth, spreads)
            cells = "   ".join(f"-{lead:.1f} s: " + " ".join(f"{v:4.1f}" for v in vals) for lead, vals in snr.items())
            print(f"{name:34s} {cells}")


if __name__ == "__main__":
    main()
