"""Score a replay's CAN log against a simulated drive's truth (shared/spec/evaluation.md).

Pure scoring: `read_alerts` decodes every ``NLOS_ALERT`` of a candump ``-L``
log with the product's DBC (`vehicle_nlos.can.codec.Codec`: the same
decoding a consumer does, CRC included); `score_drive` holds the alerts
against ``truth.json``; `summarize` gives the summary figures.

Definitions (one drive, times are drive time, first frame = 0.0 s):

- *Approaching drive*: the truth's ``expect`` says ``approach`` (the simulator
  writes it); without that key, some person starts hidden (first truth row not
  in line of sight) and emerges (``t_emerge`` not null). Every other drive is a
  *negative* (nobody; standing still; walking away).
- *Lead time* = ``t_emerge`` of the first person to emerge minus the time of
  the first ``APPROACHING`` frame of the whole drive (negative or missing if
  the alert came late or never). Success: lead >= 0.5 s (`LEAD_OK_S`), to the
  log's 1 us resolution (`STAMP_TOL_S`: 4.1 - 3.6 is 0.49999999999999956).
- *Bearing error* = |BEARING of that first APPROACHING frame - the true
  bearing at that time| of the nearest approaching person (truth row of the
  frame at or before that time).
- *False alerts per minute* (negatives): number of entries into
  ``APPROACHING`` (episodes) per minute of drive. Success: no APPROACHING
  frame at all.
- *Max heartbeat gap*: longest time without a valid NLOS_ALERT over the drive,
  counting from 0.0 s to the first frame and from the last frame to the drive's
  last camera frame. Success: <= 0.2 s (to 1 us). A frame whose CRC fails, or
  that repeats the last received frame's COUNTER (a stuck sender), counts as
  not received: a consumer drops it (the DBC's comment,
  `vehicle_nlos.can.receiver`).
- *Fraction UNAVAILABLE*: share of the drive's time during which the last
  received level was UNAVAILABLE (no frame yet counts as UNAVAILABLE).
"""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import dataclass
from pathlib import Path

from vehicle_nlos.can.codec import Codec
from vehicle_nlos.can.listen import is_data_frame, read_log
from vehicle_nlos.drive import Truth
from vehicle_nlos.errors import CanError
from vehicle_nlos.msgs import AlertLevel

ALERT = "NLOS_ALERT"
LEAD_OK_S = 0.5  # evaluation.md: first APPROACHING at least 0.5 s before t_emerge
MAX_GAP_S = 0.2  # evaluation.md: no heartbeat gap over 0.2 s
STAMP_TOL_S = 1e-6  # candump -L stamps have 1 us resolution: the limits hold to that


def in_time(lead_s: float, required_s: float = LEAD_OK_S) -> bool:
    """A lead time that meets ``required_s`` (evaluation.md's 0.5 s unless said) to the log's resolution."""
    return lead_s >= required_s - STAMP_TOL_S


def gap_ok(gap_s: float) -> bool:
    """A heartbeat gap within evaluation.md's 0.2 s (to the log's resolution)."""
    return gap_s <= MAX_GAP_S + STAMP_TOL_S


@dataclass(frozen=True, slots=True)
class Alert:
    """One decoded NLOS_ALERT frame."""

    t: float
    level: AlertLevel
    bearing_deg: float
    bearing_rate_dps: float
    confidence_pct: float
    crc_ok: bool = True
    counter_ok: bool = True  # not a repeat of the last received frame's COUNTER

    @property
    def received(self) -> bool:
        """A consumer applies this frame (CRC good, COUNTER new)."""
        return self.crc_ok and self.counter_ok


def read_alerts(log_path: str | Path, codec: Codec | None = None) -> list[Alert]:
    """Every NLOS_ALERT frame of a candump ``-L`` log, in log order (other IDs are skipped)."""
    log_path = Path(log_path)
    codec = codec or Codec()
    alert_id = codec.frame_id(ALERT)
    alerts: list[Alert] = []
    last_counter: int | None = None  # of the last frame received
    for msg in read_log(log_path):  # the package's candump parser: errors name the file and line
        if msg.arbitration_id != alert_id or msg.is_extended_id or not is_data_frame(msg):
            continue
        try:
            frame = codec.decode(msg.arbitration_id, bytes(msg.data))
        except CanError:
            alerts.append(Alert(msg.timestamp, AlertLevel.UNAVAILABLE, 0.0, 0.0, 0.0, crc_ok=False))
            continue
        s = frame.signals
        level = AlertLevel.__members__.get(str(s["ALERT_LEVEL"]), AlertLevel.UNAVAILABLE)  # unknown: blind
        counter_ok = frame.counter != last_counter
        if frame.crc_ok and counter_ok:
            last_counter = frame.counter
        alerts.append(Alert(t=float(msg.timestamp), level=level,
                            bearing_deg=float(s["BEARING"]), bearing_rate_dps=float(s["BEARING_RATE"]),
                            confidence_pct=float(s["CONFIDENCE"]), crc_ok=frame.crc_ok, counter_ok=counter_ok))
    return alerts


@dataclass(slots=True)
class DriveScore:
    """The evaluation.md figures of one drive."""

    name: str
    approaching: bool  # an approaching-pedestrian drive (else a negative)
    duration_s: float
    t_emerge: float | None
    t_first_approach: float | None
    lead_s: float | None  # t_emerge - first APPROACHING (None: never flagged, or a negative)
    bearing_error_deg: float | None
    approach_episodes: int
    approaching_frames: int
    false_alerts_per_min: float | None  # negatives only
    max_gap_s: float
    frac_unavailable: float
    frames: int
    rejected: int  # frames a consumer drops (bad CRC, repeated COUNTER)

    @property
    def detected_in_time(self) -> bool:
        return self.lead_s is not None and in_time(self.lead_s)

    @property
    def clean(self) -> bool:
        return self.approaching_frames == 0

    @property
    def success(self) -> bool:
        ok = self.detected_in_time if self.approaching else self.clean
        return ok and gap_ok(self.max_gap_s)


def _approaching_people(truth: Truth) -> list[dict]:
    return [p for p in truth.people
            if p.get("t_emerge") is not None and p.get("rows") and not p["rows"][0].get("los", False)]


def _true_bearing(person: dict, t: float, fps: float) -> float:
    rows = person["rows"]
    # the frame at or before ``t`` to the log's 1 us: frame 205 at 30 fps is logged as 6.833333 s
    # (204.99999 frames), and is frame 205, not 204
    k = min(max(int(math.floor(t * fps + STAMP_TOL_S * fps + 1e-9)), 0), len(rows) - 1)
    return float(rows[k]["bearing"])


def load_expect(truth_path: str | Path) -> str | None:
    """The ``expect`` key of a truth.json (``approach`` / ``negative``), if it has one."""
    try:
        value = json.loads(Path(truth_path).read_text()).get("expect")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return value if value in ("approach", "negative") else None


def score_drive(alerts: list[Alert], truth: Truth, name: str = "", expect: str | None = None) -> DriveScore:
    """Hold one drive's decoded alerts against its truth (``expect`` as `load_expect` gives it)."""
    t_end = max(truth.frames - 1, 0) / truth.fps
    good = sorted((a for a in alerts if a.received), key=lambda a: a.t)
    times = [a.t for a in good]

    edges = [0.0, *times, t_end] if times else [0.0, t_end]
    max_gap = max(b - a for a, b in zip(edges[:-1], edges[1:])) if t_end > 0 else 0.0

    unavailable = min(times[0], t_end) if times else t_end
    for a, nxt in zip(good, [*times[1:], t_end]):
        if a.level == AlertLevel.UNAVAILABLE:
            unavailable += max(0.0, min(nxt, t_end) - min(a.t, t_end))
    frac_unavailable = unavailable / t_end if t_end > 0 else 1.0

    app = [a for a in good if a.level == AlertLevel.APPROACHING]
    episodes = sum(1 for prev, a in zip([None, *good[:-1]], good)
                   if a.level == AlertLevel.APPROACHING and (prev is None or prev.level != AlertLevel.APPROACHING))
    people = _approaching_people(truth)
    approaching = bool(people) if expect is None else expect == "approach"
    t_emerge = min(p["t_emerge"] for p in people) if people else None
    first = app[0] if app else None
    lead = bearing_err = None
    if approaching and first is not None and people:
        lead = float(t_emerge - first.t)
        bearing_err = min(abs(first.bearing_deg - _true_bearing(p, first.t, truth.fps)) for p in people)
    fa = None if approaching else (episodes / (t_end / 60.0) if t_end > 0 else 0.0)
    return DriveScore(name=name, approaching=approaching, duration_s=t_end, t_emerge=t_emerge,
                      t_first_approach=first.t if first else None, lead_s=lead, bearing_error_deg=bearing_err,
                      approach_episodes=episodes, approaching_frames=len(app), false_alerts_per_min=fa,
                      max_gap_s=max_gap, frac_unavailable=frac_unavailable, frames=len(good),
                      rejected=len(alerts) - len(good))


@dataclass(slots=True)
class Summary:
    """The summary figures of evaluation.md over a set of drives."""

    approaching_in_time: int
    approaching_total: int
    median_lead_s: float | None  # over the approaching drives flagged at all
    median_lead_all_s: float | None  # over all of them, a drive never flagged below every lead (None: over half)
    negatives_clean: int
    negatives_total: int
    false_alerts_per_min: float  # over all negative drive time
    median_bearing_error_deg: float | None
    max_bearing_error_deg: float | None
    max_gap_s: float
    mean_frac_unavailable: float


def summarize(scores: list[DriveScore]) -> Summary:
    app = [s for s in scores if s.approaching]
    neg = [s for s in scores if not s.approaching]
    leads = [s.lead_s for s in app if s.lead_s is not None]
    errs = [s.bearing_error_deg for s in app if s.bearing_error_deg is not None]
    neg_min = sum(s.duration_s for s in neg) / 60.0
    return Summary(
        approaching_in_time=sum(s.detected_in_time for s in app), approaching_total=len(app),
        median_lead_s=statistics.median(leads) if leads else None,
        median_lead_all_s=_median_counting_misses(leads, len(app)),
        negatives_clean=sum(s.clean for s in neg), negatives_total=len(neg),
        false_alerts_per_min=sum(s.approach_episodes for s in neg) / neg_min if neg_min > 0 else 0.0,
        median_bearing_error_deg=statistics.median(errs) if errs else None,
        max_bearing_error_deg=max(errs) if errs else None,
        max_gap_s=max((s.max_gap_s for s in scores), default=0.0),
        mean_frac_unavailable=statistics.fmean([s.frac_unavailable for s in scores]) if scores else 0.0)


def _median_counting_misses(leads: list[float], total: int) -> float | None:
    """The median lead of ``total`` drives of which those not in ``leads`` were never flagged (a lead
    below every other): None when that median is one of those."""
    if not total:
        return None
    ranked = [-math.inf] * (total - len(leads)) + sorted(leads)
    mid = ranked[(total - 1) // 2], ranked[total // 2]
    return None if -math.inf in mid else (mid[0] + mid[1]) / 2.0
