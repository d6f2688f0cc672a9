"""detector: bearing profiles in, alert decisions out.

Subscribes ``nlos/profile`` (`BearingProfile`), publishes ``nlos/detection``
(`Detection`) for every profile. The statistics, the target track and the
CLEAR / MOTION / APPROACHING / UNAVAILABLE state machine are
`vehicle_nlos.detect.Detector` (pure); this shell only maps parameters and
messages. A profile stream that stops is the CAN node's business: it says
UNAVAILABLE when detections stop arriving.
"""

from __future__ import annotations

from vehicle_nlos.detect import Detector as DetectorLogic
from vehicle_nlos.detect import DetectorConfig
from vehicle_nlos.errors import ParameterError
from vehicle_nlos.msgs import BearingProfile
from vehicle_nlos.runtime import Node, Param

_D = DetectorConfig()


class Detector(Node):
    """Calibrated, time-integrated test for hidden targets and the approach criterion (see detect.py)."""

    PARAMS = {
        "p_false_alarm": Param(_D.p_false_alarm, "probability per frame that noise alone leaves CLEAR",
                               min=1e-12, max=0.2),
        "exit_ratio": Param(_D.exit_ratio, "hysteresis: detection held while max|z| > exit_ratio * z_enter",
                            min=0.1, max=1.0),
        "min_pixels": Param(_D.min_pixels, "observation pixels below which the corner is UNAVAILABLE", min=0),
        "warmup_s": Param(_D.warmup_s, "UNAVAILABLE after start while the null scale is learnt (s)",
                          min=0.01, max=60.0),
        "rewarm_s": Param(_D.rewarm_s, "UNAVAILABLE after an outage while the filter settles (s)", min=0.01, max=60.0),
        "max_gap_s": Param(_D.max_gap_s, "a longer gap between profiles is an outage (s)", min=0.01, max=60.0),
        "integration_s": Param(_D.integration_s, "Kalman random-walk time constant per bearing bin (s)",
                               min=0.005, max=10.0),
        "match_guard_deg": Param(_D.match_guard_deg, "matched filter: half-width of the target lobe it expects "
                                 "(deg); a lobe peaking this close to the wall starts no track", min=0.0, max=45.0),
        "match_window_deg": Param(_D.match_window_deg, "matched filter: width of the floor-brightness averages "
                                  "either side (deg)", min=0.5, max=90.0),
        "null_time_constant_s": Param(_D.null_time_constant_s, "time constant of the null-scale calibration (s)",
                                      min=0.1, max=600.0),
        "track_sigma": Param(_D.track_sigma, "an existing track is fed by peaks above this calibrated score",
                             min=0.0, max=20.0),
        "gate_deg": Param(_D.gate_deg, "track association gate around the predicted bearing (deg)", min=0.5, max=90.0),
        "track_timeout_s": Param(_D.track_timeout_s, "drop the track after this long without a candidate (s)",
                                 min=0.01, max=10.0),
        "trend_window_s": Param(_D.trend_window_s, "window of the bearing-rate and amplitude-trend fits (s)",
                                min=0.1, max=10.0),
        "min_track_s": Param(_D.min_track_s, "track age before APPROACHING may be declared (s)", min=0.0, max=10.0),
        "approach_rate_dps": Param(_D.approach_rate_dps, "the bearing must fall faster than this (deg/s)",
                                   min=0.01, max=90.0),
        "rate_sigma": Param(_D.rate_sigma, "... and significantly: rate / standard error < -rate_sigma",
                            min=0.01, max=20.0),
        "max_tan_rate_per_s": Param(_D.max_tan_rate_per_s, "... but no faster than a walker: |d tan(bearing)/dt| = "
                                    "speed / distance from the wall <= this (1/s)", min=0.01, max=100.0),
        "min_growth_per_s": Param(_D.min_growth_per_s, "amplitude trend d(ln A)/dt must not be significantly "
                                  "below this (1/s)", min=-10.0, max=10.0),
        "growth_sigma": Param(_D.growth_sigma, "tolerance of the growth test in standard errors", min=0.0, max=20.0),
        "motion_hold_s": Param(_D.motion_hold_s, "minimum hold of MOTION and its exit delay (s)", min=0.0, max=60.0),
        "approach_hold_s": Param(_D.approach_hold_s, "minimum hold of APPROACHING and its exit delay (s)",
                                 min=0.0, max=60.0),
    }

    def check(self) -> None:
        try:
            self.config = DetectorConfig.from_mapping(dict(self.params))
        except ParameterError as exc:  # inconsistent values: say which node, and where the value came from
            raise self.param_error(exc.key or "", exc.message.removeprefix("detector: "),
                                   exc.expected or "a consistent detector configuration") from None

    def on_start(self) -> None:
        self.check()
        self.logic = DetectorLogic(self.config)
        self.pub = self.create_publisher("nlos/detection")
        self.create_subscription("nlos/profile", self.on_profile)

    def on_profile(self, msg: BearingProfile) -> None:
        det = self.logic.update(msg)
        self.log.debug("t=%.3f %s bearing=%.1f rate=%.1f snr=%.1f", det.stamp, det.level.name, det.bearing_deg,
                       det.bearing_rate_dps, det.snr)
        self.pub.publish(det)


NODE = Detector
