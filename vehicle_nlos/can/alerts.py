"""What the NLOS_ALERT and NLOS_STATUS frames say, and when they are sent.

`CanAlertLogic` is the pure core of the ``can_alert`` node (no threads, no
bus, no files): it is fed detections and clock ticks and hands finished
frames (`can.Message`, counter and CRC applied) to a ``transmit`` callable
that reports whether the frame went out.

Rules (shared/spec/can-alerts.md):

- NLOS_ALERT goes out on every alert tick (10 Hz) whatever the level, and at
  once when the level changes, so a consumer can detect a dead sender by
  timeout and gets a level change without waiting for the next tick.
- The system never says CLEAR when blind: the level is UNAVAILABLE before the
  first detection, when the last detection is older than the timeout (the
  larger of ``detection_timeout_s`` and `FRAME_GAPS` times the shortest of the
  recent frame spacings, the nominal period: a 3 fps drive's frames are 0.33 s
  apart, and between them the system is not blind, while a stalling camera's
  gaps do not lengthen it), and when it is invalid or carries any fault bit
  (but FAULT_RATE_LOW, below). The timeout is 0.2 s by default, the longest a
  consumer may go without NLOS_ALERT (shared/spec/evaluation.md): a silent
  camera's last level stands no longer than that (at 0.3 s, CLEAR went on for
  two more ticks after the last frame).
- A send failure is reported on the next frames that do go out (FAULT_CAN_SEND
  on NLOS_STATUS) and held for ``fault_hold_s`` after the last failure, so a
  consumer sees it. Meanwhile NLOS_ALERT says UNAVAILABLE instead of CLEAR (the
  consumer may have missed frames: nothing reassuring is said), but MOTION and
  APPROACHING go out as they are: the camera still sees, and a lost frame must
  not hide a pedestrian (measured before: one failed frame held a true
  APPROACHING back for 0.5 s).
- Every frame is stamped with the drive time of the camera frame it reports
  (shared/spec/can-alerts.md, Replay logs): the last detection's stamp
  (``Detection.stamp``) when that frame came within the last half alert
  cycle, so a frame sent on a level change carries the stamp of the camera
  frame whose detection changed it, and a periodic one that of the latest
  frame at or before its tick (the deterministic executor holds a tick due at
  a frame's stamp until that frame has been through; at 25 fps a tick at 0.1 s
  reports the frame of 0.08 s). When no frame came within that half cycle (a
  camera that stalled or dropped frames, a drive below 20 fps between its
  frames, startup) the frame is a heartbeat of the state at its tick and
  carries the tick time ``now``, so that the stamps of consecutive NLOS_ALERT
  frames are less than 1.5 cycles apart, the window within which a consumer
  (`listen`) expects the next frame; within a whole cycle they could be two
  cycles apart, and a log sent on every tick read as timed out. ``now`` is the
  executor clock: drive time in replay, live the monotonic clock, the live
  cameras' time base. Nothing here reads a clock of its own, so two replays
  give identical frames and stamps.
- COUNTER advances once per frame that went out (per message); a frame that
  failed is dropped, not queued.
- FRAME_RATE is the frames processed in the last ``rate_window_s`` per second
  (over the span of their stamps while they cover the window; frames that
  resume after a gap are counted over the whole window, so the second after an
  outage does not read as the full rate).
- FAULT_RATE_LOW is set on NLOS_STATUS while frames arrive (not stale) but the
  frame rate over a full ``rate_window_s`` is below ``rate_low_fraction`` of
  the nominal rate: ``nominal_rate_hz``, or, if that is 0, the highest rate
  measured over a full window since the start (a camera that delivered 30
  frames/s and now delivers 12 is dropping frames). It is a diagnosis, not
  blindness: NLOS_ALERT keeps the detector's level, since every frame that
  does arrive is still seen.
- While the camera is silent (stale), NLOS_STATUS says STAB_STATE LOST,
  PIXEL_COUNT 0 and NOISE UNKNOWN: the last frame's figures no longer hold.
- NLOS_STATUS covers the frames since the one before it, not only the last:
  its fault bits are every bit a detection of the period had (a corrupt frame
  between two status frames, then UNAVAILABLE with STARTUP while the detector
  warms again, was told only as STARTUP), and STAB_STATE is the period's worst
  (LOST, then INIT, then TRACKING, then STATIC: a parked car's idle shake made
  it flip STATIC / TRACKING with whichever frame the tick fell on). A frame the
  camera did not give (CORRUPT_FRAME, NO_FRAMES) says so by its own bit: the
  stabiliser's LOST for it (it had no image, it did not lose track) and the
  STAB_LOST the detector derives from that are left out. A period whose
  NLOS_STATUS could not be sent is carried into the next.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import can

from vehicle_nlos.can.codec import Codec, next_counter
from vehicle_nlos.msgs import TARGET_LEVELS, AlertLevel, CanStatus, Detection, Fault, StabState

ALERT = "NLOS_ALERT"
STATUS = "NLOS_STATUS"
NOISE_UNKNOWN = "UNKNOWN"  # NOISE value-table entry for "no estimate"

Transmit = Callable[[can.Message, float], bool]  # (frame, now) -> went out?
# how much a stabiliser state says is wrong: NLOS_STATUS reports the worst of its period's (module doc)
_STATE_RANK = {StabState.STATIC: 0, StabState.TRACKING: 1, StabState.INIT: 2, StabState.LOST: 3}
_NO_IMAGE = Fault.CORRUPT_FRAME | Fault.NO_FRAMES  # the camera gave no usable image: the stabiliser saw nothing
FRAME_GAPS = 2.5  # the detection timeout is at least this many of the recent frame spacings


@dataclass(frozen=True, slots=True)
class AlertConfig:
    """Timing of the alert logic (seconds of executor clock)."""

    detection_timeout_s: float = 0.2  # older detection -> UNAVAILABLE + FAULT_NO_FRAMES (or FRAME_GAPS spacings)
    fault_hold_s: float = 0.5  # FAULT_CAN_SEND stays set this long after the last failure
    rate_window_s: float = 1.0  # FRAME_RATE is measured over this window
    nominal_rate_hz: float = 0.0  # expected frame rate (0: the highest measured over a full window)
    rate_low_fraction: float = 0.7  # FAULT_RATE_LOW below this fraction of the nominal rate


def _finite(value: float, default: float = 0.0) -> float:
    return float(value) if math.isfinite(value) else default


class CanAlertLogic:
    """Turns detections into NLOS_ALERT / NLOS_STATUS frames for ``transmit``.

    Call `on_detection` for every ``nlos/detection`` message, `on_alert_tick`
    at the alert rate (10 Hz) and `on_status_tick` at the status rate
    (1..10 Hz); `status` gives the ``nlos/can_status`` message.
    """

    def __init__(self, codec: Codec, transmit: Transmit, config: AlertConfig = AlertConfig()) -> None:
        self.codec = codec
        self.config = config
        self._transmit = transmit
        self._counters = {ALERT: 0, STATUS: 0}
        self._cycle_s = codec.message(ALERT).cycle_time / 1000.0
        self._limits = {(m, s.name): (s.minimum, s.maximum, s.scale)
                        for m in (ALERT, STATUS) for s in codec.message(m).signals}
        self._det: Detection | None = None
        self._det_arrival = -math.inf
        self._stamps: deque[float] = deque()
        self._spacings: deque[float] = deque(maxlen=9)  # between the last detections' stamps
        self._best_rate = 0.0  # highest frame rate measured over a full window
        self._first_stamp: float | None = None  # of the first frame counted
        self._fault_until = -math.inf
        self._unreported = {ALERT: False, STATUS: False}  # a failure not yet told on this message
        self._tried_level: AlertLevel | None = None  # level of the last NLOS_ALERT attempted
        self._period_faults = Fault.NONE  # the detections' fault bits since the last NLOS_STATUS
        self._period_state: StabState | None = None  # their worst stabiliser state
        self.frames_sent = 0
        self.send_errors = 0

    # ------------------------------------------------------------ inputs

    def on_detection(self, det: Detection, now: float) -> None:
        """Take a detection; send NLOS_ALERT at once if the level changes."""
        if self._det is not None and det.stamp > self._det.stamp:
            self._spacings.append(det.stamp - self._det.stamp)
        if self._stamps and det.stamp < self._stamps[-1]:  # time went back (a new drive): count afresh
            self._stamps.clear()
            self._first_stamp = None
        self._det = det
        self._det_arrival = now
        self._period_faults |= self._own_faults(det)
        state = StabState(int(det.stab_state))
        if not det.faults & _NO_IMAGE and (self._period_state is None
                                            or _STATE_RANK[state] > _STATE_RANK[self._period_state]):
            self._period_state = state
        if not det.faults & Fault.NO_FRAMES:  # a silent camera's placeholder is not a processed frame
            self._stamps.append(det.stamp)
            if self._first_stamp is None:
                self._first_stamp = det.stamp
        while self._stamps and self._stamps[0] < det.stamp - self.config.rate_window_s:
            self._stamps.popleft()
        if self._window_full():
            self._best_rate = max(self._best_rate, self.frame_rate(now))
        if self.assess(now, ALERT)[0] != self._tried_level:
            self._send_alert(now)

    def on_alert_tick(self, now: float) -> None:
        """The periodic NLOS_ALERT."""
        self._send_alert(now)

    def on_status_tick(self, now: float) -> None:
        """The periodic NLOS_STATUS."""
        _, faults = self.assess(now, STATUS)
        faults |= self._period_faults
        state, pixels, noise = self._health(now)
        signals: dict[str, float | int | str] = {
            "STAB_STATE": int(state),
            "FRAME_RATE": self._clip(STATUS, "FRAME_RATE", self.frame_rate(now)),
            "PIXEL_COUNT": self._clip(STATUS, "PIXEL_COUNT", pixels),
            "NOISE": self._noise(noise),
            "SEND_ERRORS": int(self._clip(STATUS, "SEND_ERRORS", self.send_errors)),
        }
        for bit in Fault:  # single bits only; the DBC has one signal per bit
            signals[f"FAULT_{bit.name}"] = int(bool(faults & bit))
        if self._send(STATUS, signals, now):  # a period not told is told by the next frame
            self._period_faults, self._period_state = Fault.NONE, None

    # ------------------------------------------------------------ state

    def assess(self, now: float, message: str = ALERT) -> tuple[AlertLevel, Fault]:
        """The level to send and the fault bits, as ``message`` should report them at ``now``."""
        det = self._det
        faults = Fault.NONE
        if det is None:
            faults |= Fault.STARTUP
        else:
            faults |= self._own_faults(det)
            if self._stale(now):
                faults |= Fault.NO_FRAMES
            elif self._rate_low(now):
                faults |= Fault.RATE_LOW
        if now < self._fault_until or self._unreported[message]:
            faults |= Fault.CAN_SEND
        if det is None or not det.valid or faults & ~(Fault.RATE_LOW | Fault.CAN_SEND):  # a low rate is not blindness
            return AlertLevel.UNAVAILABLE, faults
        level = AlertLevel(int(det.level))
        if faults & Fault.CAN_SEND and level == AlertLevel.CLEAR:  # frames were lost: nothing reassuring
            return AlertLevel.UNAVAILABLE, faults
        return level, faults

    @staticmethod
    def _own_faults(det: Detection) -> Fault:
        """The detection's fault bits, but STAB_LOST on a frame the camera did not give (module doc)."""
        faults = Fault(int(det.faults))
        return faults & ~Fault.STAB_LOST if faults & _NO_IMAGE else faults

    def frame_rate(self, now: float) -> float:
        """Detections per second over the last window (0 once they stopped): over the span of their stamps
        while they cover the window (or, at the start, all there is), else their number over the window."""
        n = len(self._stamps)
        if n == 0 or self._stale(now):
            return 0.0
        span = self._stamps[-1] - self._stamps[0]
        window = self.config.rate_window_s
        full = self._window_full()
        if n >= 2 and (span >= 0.9 * window or not full):
            return (n - 1) / span if span > 0 else 0.0
        return n / window if full else 0.0  # frames resumed after a gap inside the window

    def _window_full(self) -> bool:
        """Frames have been counted for (nearly) a whole rate window: FRAME_RATE is a measurement."""
        return bool(self._stamps) and self._stamps[-1] - self._first_stamp >= 0.9 * self.config.rate_window_s

    def _rate_low(self, now: float) -> bool:
        nominal = self.config.nominal_rate_hz or self._best_rate
        return nominal > 0 and self._window_full() and self.frame_rate(now) < self.config.rate_low_fraction * nominal

    def detection_timeout(self) -> float:
        """How old the last detection may be before the system counts as blind (s)."""
        spacing = min(self._spacings, default=0.0)  # the nominal period: lost frames only lengthen spacings
        return max(self.config.detection_timeout_s, FRAME_GAPS * spacing)

    def _stale(self, now: float) -> bool:
        return now - self._det_arrival > self.detection_timeout()

    def _health(self, now: float) -> tuple[StabState, int, float]:
        """Stabiliser state, pixel count and noise as NLOS_STATUS reports them: the period's worst state and
        the last detection's figures while frames come, LOST / 0 / unknown once the camera is silent (INIT
        before any)."""
        det = self._det
        if det is None:
            return StabState.INIT, 0, math.nan
        if self._stale(now):
            return StabState.LOST, 0, math.nan
        state = self._period_state if self._period_state is not None else StabState(int(det.stab_state))
        return state, int(det.n_pixels), float(det.noise)

    def status(self, now: float) -> CanStatus:
        """The ``nlos/can_status`` message: what was sent, how the bus is doing, and NLOS_STATUS's health
        figures (the recording's one place for them)."""
        level, faults = self.assess(now, ALERT)
        det = self._det
        state, pixels, noise = self._health(now)
        faults |= self._period_faults
        return CanStatus(stamp=now, seq=det.seq if det is not None else 0, valid=level != AlertLevel.UNAVAILABLE,
                         level=level, frames_sent=self.frames_sent, send_errors=self.send_errors,
                         faults=faults, frame_rate=self.frame_rate(now), stab_state=state, n_pixels=pixels,
                         noise=noise)

    # ------------------------------------------------------------ frames

    def _send_alert(self, now: float) -> None:
        level, _ = self.assess(now, ALERT)
        det = self._det
        bearing = rate = confidence = 0.0
        if level != AlertLevel.UNAVAILABLE and det is not None:
            confidence = self._clip(ALERT, "CONFIDENCE", 100.0 * _finite(det.confidence))
            if level in TARGET_LEVELS:  # the DBC: BEARING is meaningful only with a target, 0 otherwise
                bearing = self._clip(ALERT, "BEARING", _finite(det.bearing_deg))
                rate = self._clip(ALERT, "BEARING_RATE", _finite(det.bearing_rate_dps))
        signals = {"ALERT_LEVEL": int(level), "BEARING": bearing, "BEARING_RATE": rate, "CONFIDENCE": confidence}
        self._tried_level = level  # a failed change is not retried per detection: the next tick sends it
        self._send(ALERT, signals, now)

    def _stamp(self, now: float) -> float:
        """The drive time of the camera frame a frame sent at ``now`` reports (module doc)."""
        det = self._det
        if det is not None and now - self._cycle_s / 2 < det.stamp <= now:
            return det.stamp
        return now

    def _send(self, name: str, signals: dict[str, float | int | str], now: float) -> bool:
        data = self.codec.encode(name, signals, self._counters[name])
        frame = can.Message(timestamp=self._stamp(now), arbitration_id=self.codec.frame_id(name), data=data,
                            is_extended_id=False, is_rx=False)
        if self._transmit(frame, now):
            self.frames_sent += 1
            self._counters[name] = next_counter(self._counters[name])
            self._unreported[name] = False  # this frame carried FAULT_CAN_SEND / UNAVAILABLE
            return True
        self.send_errors += 1
        self._fault_until = now + self.config.fault_hold_s
        self._unreported = {ALERT: True, STATUS: True}
        return False

    def _clip(self, name: str, signal: str, value: float) -> float:
        lo, hi, _ = self._limits[(name, signal)]
        return min(max(float(value), lo), hi)

    def _noise(self, noise: float) -> float | str:
        if not math.isfinite(noise):
            return NOISE_UNKNOWN
        lo, hi, scale = self._limits[(STATUS, "NOISE")]
        return min(max(noise, lo), hi - scale)  # the top raw value means "unknown"
