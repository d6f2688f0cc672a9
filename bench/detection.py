"""Detection benchmark: replay every committed sim drive through the full node graph and print
the figures of shared/spec/evaluation.md per drive and in summary.

    python bench/detection.py [sim_data/NAME ...] [--keep DIR] [--param node.key:=value ...] [--reseed OFFSET]

Each drive (``sim_data/<name>/drive.yaml`` with its ``truth.json``) is replayed by
`vehicle_nlos.replay.replay` (camera_ingest -> stabilizer -> background ->
corner_inference -> detector -> can_alert, deterministic executor) into a candump
``-L`` log; `vehicle_nlos.evaluate` decodes NLOS_ALERT from that log with the DBC and
holds it against the truth. Timing is wall-clock of one run on a shared machine: noisy.

``--reseed OFFSET`` scores drives the detector was not tuned on, as evaluation.md's unseen
drives will be: every scenario of ``sim_data/scenarios`` rendered with its seed + OFFSET (new
sensor noise, floor texture, vibration and clouds; the same motion, people and camera), cached
with bench/throughput.py's drives (~25 s a drive the first time, two at a time). Measured:

=================  =======  =========  ==========================  =======================
drives             in time  negatives  bearing error median / max  before: in time, clean
=================  =======  =========  ==========================  =======================
committed          5/15     10/10      2.4 / 123 deg               4/15, 10/10
``--reseed 1000``  0/15     10/10      5.7 / 63.0 deg              0/15, 10/10
``--reseed 2000``  2/15     9/10       7.5 / 16.8 deg              2/15, 9/10
``--reseed 3000``  6/15     10/10      1.1 / 10.0 deg              1/15, 10/10
``--reseed 4000``  3/15     10/10      3.6 / 12.3 deg              3/15, 10/10
=================  =======  =========  ==========================  =======================

(Bearing errors as measured on 2026-12-18, each alert against its own frame's truth row; earlier runs
had given medians of 2.5, 4.6, 6.7, 1.1, 3.9 deg. "Before": with ``detector.rate_sigma`` 2 instead
of 1.5, detect.py; before that, corner_inference's
warm-up of 30 frames instead of 5 had given 3/15, 0/15, 1/15, 1/15, 1/15 in time.)
Through the stabiliser's default ground texels, ground_raster.py. Bearing errors over 90 deg are
first alerts after emergence: the committed parked_heavy_compression_approach's 1.7 s after. At 2000
parked_cheap_camera_empty_seed2113 went to APPROACHING at 3.13 s, a noise track 1 s after the
detector's warm-up (before: its seed3113 twin at 7.47 s). Binning pixels instead (with rate_sigma
2), ``--param stabilizer.sample_raster_m:=0``: committed 1/15, 10/10, 2.6 / 10.2 deg; reseeds
1000/2000/3000 0/15, 2/15, 2/15 in time and 10/10 clean each (ground_raster.py's table).)

Before the detector left out lobes that peak at the wall (detect.py, step 5), two held-out drives
went to APPROACHING on a darker blob near the wall sweeping toward 0: moving_standing_seed2122 (a
negative: 9/10 clean) and parked_heavy_compression_approach_seed1116, 1.4 s before a person
emerged at 65 deg (counted in time, at 57 deg of bearing error). The committed drives' figures
are better than what unseen drives of the same kinds get.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from vehicle_nlos import evaluate
from vehicle_nlos.drive import load_truth
from vehicle_nlos.replay import replay

ROOT = Path(__file__).resolve().parents[1]
TARGET_LEAD_S, TARGET_MEDIAN_LEAD_S, TARGET_BEARING_DEG = 1.0, 2.0, 5.0


def _at_target_lead(lead_s: float | None) -> bool:
    """A lead that meets the issue's 1.0 s (to the log's resolution, as the spec's 0.5 s)."""
    return lead_s is not None and evaluate.in_time(lead_s, TARGET_LEAD_S)


def verdict(s: evaluate.DriveScore) -> str:
    """The result column of one drive. An approaching drive that fails says how: flagged too late
    (``late (lead 0.47 s < 0.5)``), only at or after the emergence, never flagged, or in time but with a
    heartbeat gap; one that passes says whether it also meets this bench's targets (lead, bearing)."""
    if not s.approaching:
        return "clean" if s.success else "FALSE ALERT" if not s.clean else "GAP"
    if s.lead_s is None:
        return "MISSED (never)"
    if s.lead_s <= 0:
        return f"after emergence ({-s.lead_s:.2f} s after)"
    if not evaluate.in_time(s.lead_s):
        lead = f"{s.lead_s:.2f}"
        if float(lead) >= evaluate.LEAD_OK_S:  # 0.496 s is short of 0.5 s: not "0.50 s < 0.5"
            lead = f"{s.lead_s:.3f}"
        return f"late (lead {lead} s < {evaluate.LEAD_OK_S:g})"
    if not evaluate.gap_ok(s.max_gap_s):
        return f"in time, but a heartbeat GAP of {s.max_gap_s:.3f} s"
    if _at_target_lead(s.lead_s) and (s.bearing_error_deg or 0) < TARGET_BEARING_DEG:
        return "ok"
    return "in time (spec), short of target"


def _f(value: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if value is None else fmt.format(value)


def drives(args: list[str]) -> list[Path]:
    if args:
        paths = [Path(a) / "drive.yaml" if Path(a).is_dir() else Path(a) for a in args]
        for p in paths:
            if not (p.parent / "truth.json").is_file():
                raise SystemExit(f"{p.parent}: no truth.json next to the drive (this bench scores against it)")
        return paths
    return sorted(p for p in (ROOT / "sim_data").glob("*/drive.yaml") if (p.parent / "truth.json").exists())


def _render(scenario: Path, offset: int) -> Path:
    """``scenario`` rendered with its seed + ``offset`` (from the bench cache when it is there)."""
    import dataclasses
    import hashlib

    from throughput import cache_dir, rendered

    from vehicle_nlos.sim.scenario import load_scenario

    sc = load_scenario(scenario)
    sc = dataclasses.replace(sc, seed=sc.seed + offset)
    key = hashlib.sha256(scenario.read_bytes()).hexdigest()[:10]  # a changed scenario is rendered again
    return rendered(sc, cache_dir() / f"reseed{offset}" / key / f"{scenario.stem}_seed{sc.seed}")


def reseeded(offset: int) -> list[Path]:
    """Every committed scenario rendered with its seed + ``offset``, two renders at a time."""
    from concurrent.futures import ProcessPoolExecutor

    scenarios = sorted((ROOT / "sim_data" / "scenarios").glob("*.yaml"))
    with ProcessPoolExecutor(2) as pool:
        return list(pool.map(_render, scenarios, [offset] * len(scenarios)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("drives", nargs="*", help="drive folders or drive.yaml files (default: sim_data/*)")
    ap.add_argument("--keep", type=Path, help="keep the CAN logs in this folder")
    ap.add_argument("--param", action="append", default=[], metavar="NODE.KEY:=VALUE",
                    help="parameter override for every replay, as `vehicle-nlos replay --param` (repeatable)")
    ap.add_argument("--reseed", type=int, metavar="OFFSET",
                    help="score every scenario rendered with its seed + OFFSET instead (held-out drives, cached)")
    args = ap.parse_args(argv)
    paths = reseeded(args.reseed) if args.reseed is not None else drives(args.drives)
    if not paths:
        print("no sim drives with truth.json found", file=sys.stderr)
        return 1
    out_dir = args.keep or Path(tempfile.mkdtemp(prefix="nlos-bench-"))
    out_dir.mkdir(parents=True, exist_ok=True)

    scores: list[evaluate.DriveScore] = []
    frames = wall = drive_time = 0.0
    width = max(30, *(len(p.parent.name) for p in paths))
    head = (f"{'drive':{width}s} {'kind':8s} {'t_emerge':>8s} {'1st APP':>7s} {'lead s':>6s} {'brg err':>7s} "
            f"{'FA/min':>6s} {'max gap':>7s} {'unavail':>7s} {'fps':>6s}  result")
    print(head)
    print("-" * len(head))
    for path in paths:
        name = path.parent.name
        truth = load_truth(path.parent / "truth.json")
        log = out_dir / f"{name}.log"
        result = replay(path, can_log=log, params=args.param)
        dt = result.wall_s
        frames += truth.frames
        wall += dt
        drive_time += truth.frames / truth.fps
        s = evaluate.score_drive(evaluate.read_alerts(log), truth, name,
                                 evaluate.load_expect(path.parent / "truth.json"))
        scores.append(s)
        print(f"{name:{width}s} {'approach' if s.approaching else 'negative':8s} {_f(s.t_emerge):>8s} "
              f"{_f(s.t_first_approach):>7s} {_f(s.lead_s):>6s} {_f(s.bearing_error_deg, '{:.1f}'):>7s} "
              f"{_f(s.false_alerts_per_min, '{:.1f}'):>6s} {s.max_gap_s:7.3f} {s.frac_unavailable:7.2f} "
              f"{truth.frames / dt:6.1f}  {verdict(s)}")

    m = evaluate.summarize(scores)
    print()
    print(f"approaching drives detected in time (lead >= {evaluate.LEAD_OK_S} s): "
          f"{m.approaching_in_time}/{m.approaching_total}; with lead >= {TARGET_LEAD_S} s: "
          f"{sum(1 for s in scores if s.approaching and _at_target_lead(s.lead_s))}/{m.approaching_total}")
    flagged = sum(1 for s in scores if s.approaching and s.lead_s is not None)
    print(f"median lead time: {_f(m.median_lead_all_s)} s over all {m.approaching_total} approaching drives, "
          f"one never flagged counted below every lead ('-': more than half never flagged; target >= "
          f"{TARGET_MEDIAN_LEAD_S} s); {_f(m.median_lead_s)} s over the {flagged} flagged at all")
    print(f"negative drives clean: {m.negatives_clean}/{m.negatives_total}; "
          f"false alerts: {m.false_alerts_per_min:.2f} /min")
    print(f"bearing error at first alert: median {_f(m.median_bearing_error_deg, '{:.1f}')} deg, "
          f"max {_f(m.max_bearing_error_deg, '{:.1f}')} deg (target < {TARGET_BEARING_DEG} deg)")
    print(f"max heartbeat gap: {m.max_gap_s:.3f} s (limit {evaluate.MAX_GAP_S} s); "
          f"mean fraction UNAVAILABLE: {m.mean_frac_unavailable:.2f}")
    print(f"processing speed: {frames / wall:.1f} frames/s = {drive_time / wall:.2f} x real time "
          f"(wall clock, shared 2-core machine: noisy)")
    print(f"CAN logs: {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
