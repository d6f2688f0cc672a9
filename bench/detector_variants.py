"""Detector settings compared in seconds: the detector re-run on cached bearing profiles of every drive.

    python bench/detector_variants.py [--reseed OFFSET ...] [--set key=value,key=value ...]

The detector is the last step before the CAN node, and nothing it decides flows back up the
graph: so each drive is replayed once through the full graph (`vehicle_nlos.replay.replay`)
and its ``/nlos/profile`` messages cached; each setting is then `vehicle_nlos.detect.Detector`
run on those profiles alone, scored as `bench/detection.py` scores a replay's CAN log
(`vehicle_nlos.evaluate.score_drive`: the first APPROACHING is sent at once, so its time and
bearing are the detection's). A full `bench/detection.py` run is minutes per setting; this is
seconds, so a setting can be held against the committed drives *and* the reseeded, held-out
ones (``--reseed``, rendered and cached as `bench/detection.py --reseed` renders them) before
any full replay. The first row is the parameter file's settings, checked level for level
against what the graph decided (the offline detector is the graph's detector).

The cache key is the drive's files and the source of everything upstream of the detector
(vehicle_nlos/ and nodes/ but detect.py, the detector node and the CAN and output modules,
and the launch and parameter files but detector.yaml): a change upstream replays again.
Printed per setting and drive set: approaching drives in time (lead >= 0.5 s) and at >= 1 s,
median lead over all of them (one never flagged below every lead) and over those flagged,
negatives clean, the bearing error at the first APPROACHING (median over those before
emergence), and how many of those first alerts were more than 20 deg from every approaching
person: a gain that comes from such alerts is a noise track called an approach.

Measured with it (2026-12-18, `--reseed` 1000 2000 3000 4000): approaching drives in time of
15 per set (committed, then the four reseeds), negatives clean of 50 in all, and first alerts more
than 20 deg off in all:

====================================  ===================  =========  ==========
setting                               in time              clean      off 20 deg
====================================  ===================  =========  ==========
the parameter file                    5, 0, 2, 6, 3 = 16   49/50      2
exit_ratio 0.65                       7, 2, 2, 5, 4 = 20   49/50      4
p_false_alarm 0.02                    5, 2, 2, 7, 4 = 20   49/50      3
exit_ratio 0.65, p_false_alarm 0.02   7, 2, 3, 7, 4 = 23   47/50      4
min_track_s 0.3                       8, 1, 2, 7, 3 = 21   48/50      5
integration_s 0.25                    5, 4, 3, 5, 3 = 20   48/50      3
null_time_constant_s 20               5, 0, 2, 7, 3 = 17   49/50      2
rate_sigma 2.0                        4, 0, 2, 1, 3 = 10   49/50      2
====================================  ===================  =========  ==========

None was taken. The gains are a few drives of 75 and come with first alerts on noise tracks
(exit_ratio 0.65's two new committed drives in time: parked_cheap_camera_approach 61 deg off the
person, moving_vibration_approach 13 deg off), with a false APPROACHING, or, for p_false_alarm,
with twice the per-frame chance that noise alone says MOTION, which no figure here counts.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import pickle
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

from detection import ROOT, drives, reseeded
from throughput import cache_dir

from vehicle_nlos import evaluate
from vehicle_nlos.detect import Detector, DetectorConfig
from vehicle_nlos.drive import Truth, load_truth
from vehicle_nlos.msgs import BearingProfile, Detection
from vehicle_nlos.runtime import load_param_file

DOWNSTREAM = {"vehicle_nlos/detect.py", "nodes/detector.py", "nodes/can_alert.py", "launch/params/detector.yaml",
              "vehicle_nlos/evaluate.py", "vehicle_nlos/record.py", "vehicle_nlos/spacetime.py",
              "vehicle_nlos/overlay.py"}
WRONG_DEG = 20.0  # a first APPROACHING this far from every approaching person is on something else


def upstream_hash() -> str:
    """Hash of the sources whose change changes the profiles the detector is fed."""
    h = hashlib.sha256()
    files = [*ROOT.glob("vehicle_nlos/**/*.py"), *ROOT.glob("nodes/*.py"), *ROOT.glob("launch/**/*.yaml")]
    for f in sorted(files):
        rel = f.relative_to(ROOT).as_posix()
        if rel in DOWNSTREAM or rel.startswith(("vehicle_nlos/can/", "vehicle_nlos/sim/")):
            continue
        h.update(rel.encode() + f.read_bytes())
    return h.hexdigest()[:12]


def _drive_key(path: Path) -> str:
    h = hashlib.sha256(path.read_bytes())
    for f in sorted(path.parent.iterdir()):
        if f.is_file():
            st = f.stat()
            h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:12]


@dataclass
class Replayed:
    name: str
    truth: Truth  # read once: each setting is scored against it
    expect: str | None  # truth.json's "expect" (approach / negative)
    profiles: list[BearingProfile]
    detections: list[Detection]  # what the graph decided, for the check of the parameter file's row


def replayed(path: Path, code: str) -> Replayed:
    """The drive's profiles and detections from one replay, cached by drive and upstream code."""
    from vehicle_nlos.replay import replay

    cache = cache_dir() / "profiles" / code / f"{path.parent.name}_{_drive_key(path)}.pkl"
    if not cache.exists():
        result = replay(path, keep_messages=True)
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".partial")
        tmp.write_bytes(pickle.dumps((result.profiles, result.detections)))
        tmp.replace(cache)
    profiles, detections = pickle.loads(cache.read_bytes())
    truth_path = path.parent / "truth.json"
    return Replayed(path.parent.name, load_truth(truth_path), evaluate.load_expect(truth_path), profiles, detections)


def parameter_file_config() -> dict:
    return dict(load_param_file(ROOT / "launch/params/detector.yaml")["detector"])


def parse_setting(text: str) -> dict:
    """``key=value,key=value`` over the parameter file's settings (values as numbers)."""
    base = parameter_file_config()
    out = dict(base)
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, sep, value = item.partition("=")
        if not sep or key not in base:
            raise SystemExit(f"--set {text!r}: {item!r} is not key=value of a detector parameter "
                             f"({', '.join(sorted(base))})")
        out[key] = type(base[key])(float(value)) if not isinstance(base[key], bool) else value == "true"
    return out


def run(drive: Replayed, config: dict) -> list[Detection]:
    det = Detector(DetectorConfig.from_mapping(config))
    return [det.update(p) for p in drive.profiles]


def score(drive: Replayed, dets: list[Detection]) -> evaluate.DriveScore:
    alerts = [evaluate.Alert(t=d.stamp, level=d.level, bearing_deg=d.bearing_deg,
                             bearing_rate_dps=d.bearing_rate_dps, confidence_pct=100.0 * d.confidence) for d in dets]
    return evaluate.score_drive(alerts, drive.truth, drive.name, drive.expect)


def summary(scores: list[evaluate.DriveScore]) -> str:
    app = [s for s in scores if s.approaching]
    neg = [s for s in scores if not s.approaching]
    leads = [s.lead_s if s.lead_s is not None else -math.inf for s in app]
    flagged = [s.lead_s for s in app if s.lead_s is not None]
    before = [s.bearing_error_deg for s in app if s.lead_s is not None and s.lead_s > 0]
    wrong = sum(1 for s in app if s.bearing_error_deg is not None and s.bearing_error_deg > WRONG_DEG)
    med = statistics.median(leads) if leads else math.nan
    med_flagged = statistics.median(flagged) if flagged else math.nan
    return (f"in time {sum(evaluate.in_time(s.lead_s) for s in app if s.lead_s is not None)}/{len(app)}, "
            f">=1 s {sum(1 for v in flagged if evaluate.in_time(v, 1.0))}, median lead "
            f"{'-' if math.isinf(med) else f'{med:+.2f}'} (flagged {med_flagged:+.2f}),"
            f" clean {sum(1 for s in neg if s.approach_episodes == 0)}/{len(neg)}, bearing error "
            f"{statistics.median(before) if before else math.nan:.1f} deg, off >{WRONG_DEG:g} deg {wrong}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reseed", type=int, action="append", default=[], metavar="OFFSET",
                    help="also the drives rendered with every scenario's seed + OFFSET (repeatable)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE,...",
                    help="a detector setting to compare, over the parameter file's (repeatable)")
    args = ap.parse_args(argv)
    code = upstream_hash()
    sets = {"committed": drives([])} | {f"reseed {o}": reseeded(o) for o in args.reseed}
    data = {name: [replayed(p, code) for p in paths] for name, paths in sets.items()}
    settings = {"the parameter file": parameter_file_config()} | {s: parse_setting(s) for s in args.set}
    for label, config in settings.items():
        print(label)
        for name, group in data.items():
            results = [run(d, config) for d in group]
            if label == "the parameter file":
                differ = [d.name for d, r in zip(group, results)
                          if [x.level for x in r] != [x.level for x in d.detections]]
                if differ:
                    print(f"  the offline detector differs from the graph's on {', '.join(differ)}", file=sys.stderr)
                    return 1
            print(f"  {name:12s} {summary([score(d, r) for d, r in zip(group, results)])}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
