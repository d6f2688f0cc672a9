"""Detection: bearing profiles in, CLEAR / MOTION / APPROACHING / UNAVAILABLE out.

`Detector(config).update(profile) -> Detection` is pure (no I/O, no clock):
everything it knows comes from the stamps and values of the profiles it is fed.
Per-frame cost is O(N bins + trend window), independent of drive length.

Pipeline for one profile
------------------------
1. **Availability.** An invalid profile, non-finite values, stabilisation
   ``LOST``, too few observation pixels (``min_pixels``), a gap in the stamps
   longer than ``max_gap_s``, or the warm-up after start (``warmup_s``) or after
   an outage (``rewarm_s``) give ``UNAVAILABLE`` with the matching fault bit.
   The detector never turns "could not see" into ``CLEAR``; an outage resets the
   temporal filter, so stale evidence is never carried over a blind spell. A
   region that is only too small (``REGION_SMALL``) on a valid profile is not an
   outage: the filter and the null scales go on learning from it (a car driving
   toward the corner sees the region grow), so the detector is warm once the
   region is large enough to decide on.

2. **Temporal integration (thesis A.2).** Each bearing bin b is a linear
   dynamic system with F = I (random walk): ``x_t = x_{t-1} + w``, measured by
   the profile's MAP value with variance ``std_t(b)^2``. A scalar Kalman filter
   per bin gives the filtered value m(b) and its variance P(b): the thesis's
   Kalman filter with the posterior covariance replaced by its diagonal (the
   cross-bin correlation is taken care of by the calibration below). The
   process noise is q = S / tau^2 with S a running mean of ``std^2 * dt``, so
   the filter behaves like an exponential average of time constant
   ``integration_s`` at nominal noise while noisier frames weigh less.

3. **Matched filter.** x is the angular derivative of the floor brightness
   (``y(psi) = L_v + integral_0^psi x``), so its per-bin noise is large and
   anti-correlated between neighbours, while a person is a compact lobe: a step
   in the cumulative ``C(b) = integral_0^b x``. `step_filter` estimates that
   step at every bearing, ``D(b) = mean C over (b + g, b + g + W] - mean C over
   [b - g - W, b - g)`` (g = ``match_guard_deg``, W = ``match_window_deg``), in
   grey levels: the person's total penumbra contrast. Its noise is several
   times lower than any single bin's. Bins whose calibrated noise is more than
   twice the median bin's (the wall edge at psi ~ 0, the prior's ends) are left
   out of C.

4. **Calibrated test.** Compressed video makes the pixel noise correlated
   within blocks and from frame to frame, so the posterior std is over-confident
   and no formula gives the null distribution of D. It is *measured on the
   data, online*, relative to what the model predicts: ``s(b) = sqrt(sum_j
   S_bj^2 P_j)`` is the spread D would have from the Kalman variances alone
   with independent bins (S the matched filter), and per bin the running mean
   square of ``D / s`` winsorised at 2.5x its current scale (so a passing
   target barely moves it; pooled over +-1 bin) gives ``kappa(b)``, so that
   ``z(b) = D(b) / (kappa(b) s(b)) ~ N(0, 1)`` under "nobody there". kappa is
   what the model misses (the correlations) and changes slowly; s follows the
   profile's std, and so the region's pixel count, from one frame to the next.
   A region leaving the view (a sixth of the pixels in the last second of a
   drive past the corner) or growing into it changes the noise faster than any
   calibration time constant: learnt on D itself, the scale lagged, and z rose
   1.7x (false MOTION, and APPROACHING on a noise track) or fell 0.65x
   (tested). If the whole profile's spread jumps at once (a lighting change, a
   stabilisation slip: all bins alike) z is divided by that jump. A frame is a
   detection if ``max_b |z(b)| > z_enter``; z_enter comes from ``p_false_alarm`` (the
   probability per frame that noise alone leaves CLEAR) by the Sidak rule over
   K independent bins, where K is measured too: the median m of the recent
   per-frame maxima satisfies ``(2 Phi(m) - 1)^K = 1/2`` (D's bins are strongly
   correlated, so K is a handful, not N). Hysteresis: a detection is held while
   ``max |z| > exit_ratio * z_enter``.

5. **Track of the strongest target.** Candidates are the local maxima of |z|
   (above the exit level to start a track, above ``track_sigma`` to feed one).
   The track keeps the sign of its target (a person darker or brighter than
   what it hides) and takes the strongest candidate of that sign inside
   ``gate_deg`` of its prediction. A frame without one ends the track at once if
   some other candidate could start a track (the strongest such one does), and
   otherwise after ``track_timeout_s`` of such frames. A track that locked onto
   a blob of noise would else hide the person for as long as the blob comes back
   within the timeout: on parked_approach the track sat on a flicker at 75-87
   deg for 0.8 s while the person swept from 67 to 59 deg, and APPROACHING came
   0.5 s later than with the switch. Each associated frame adds (t, bearing,
   ln amplitude |D|) to a window of ``trend_window_s``; weighted least-squares
   lines give the bearing, the bearing rate (deg/s, with a standard error
   inflated by sqrt(2 tau / dt) for the filter's serial correlation, dt the
   median spacing of neighbouring samples) and the amplitude trend d(ln A)/dt.
   A candidate's bearing is not the wide filter's peak. That peak is pulled
   toward the corner by the opposite-sign trail that the moving-average
   background keeps of a walker's recent bearings, and the pull grows as the
   walker sweeps faster. On parked_approach the wide peak sat at 31 deg, with
   no rate, while the person swept from 50 to 34 deg in the 0.5 s before
   emerging. So a candidate's bearing is the sharpest step of its sign within
   the wide filter's reach, found with a narrow step filter (guard 2 bins,
   windows 6 bins) calibrated the same way, and refined to sub-bin by a
   parabola. The bearing reported is the same search around the track's fitted
   bearing. A lobe of |z| that peaks within ``match_guard_deg`` of the wall
   neither starts nor feeds a track (it may still raise MOTION): there the wide
   filter's left window lies wholly below bearing 0, where C is 0, so it
   measures the level of C over the next ~30 deg, not a step. Any slow drift of
   the low bearings shows there, such as the floor-texture residual of a moving
   camera or compression near the wall's edge. On drives rendered with new seeds
   (``bench/detection.py --reseed``) such lobes made two false tracks that went
   to APPROACHING: at 7.5-12 deg, growing and sweeping toward 0, once on a
   negative drive (moving_standing) and once 1.4 s before a person emerged at
   65 deg. A person that close to the wall is within ~0.1-0.3 s of emerging,
   later than any lead that counts.

Approach criterion (the physics)
--------------------------------
A floor point at angle psi sees hidden bearings 0..psi; a person at hidden
position (X, Y) sits at bearing b = atan2(-X, Y). Walking along the cross
street toward the corner (X rising to 0 at roughly constant Y) b falls toward
0, ever faster (db/dt = -v Y / (X^2 + Y^2)), while the distance to the corner
falls, so the penumbra step grows (the person subtends a wider angle, ~1/d,
and their light arrives less grazing, the 1 - d/sqrt(d^2 + h^2) factor of
thesis eq. A.16: ~1/d^2 to 1/d^4 overall). Hence ``APPROACHING`` requires, on
the tracked target:

* a bearing rate below ``-approach_rate_dps`` and significant: rate / se <
  ``-rate_sigma`` (the sweep toward the corner edge; 1.5: at 2 the approaches
  flagged in time were 4/15 committed, 16/60 start runs and 6/60 reseeded
  drives against 5/15, 20/60 and 11/60, with the same negatives clean, and
  offline over the 125 committed and reseeded drives every extra one is at the
  person's bearing, within 15 deg; the price is on the synthetic over-confident
  noise of tests/test_detect.py, 4 approach episodes in 27 min against 2), and
  possible for a walker:
  along the street ``tan b = -X / Y`` falls linearly at ``v / Y``, so the
  track's tan-space slope (fitted) must not exceed ``max_tan_rate_per_s`` (2/s:
  1.4 m/s at 0.7 m from the wall, 2 m/s at 1 m); a noise blob sliding across
  the far bearings (71 to 61 deg in 0.3 s: tan falls at ~2.1/s and faster at
  first) is not a person;
* an amplitude that does not fade: d(ln A)/dt > ``min_growth_per_s`` -
  ``growth_sigma`` * se (the trend over a fraction of a second is noisy, so the
  test rejects a clear fade rather than demanding a clear rise; the bearing
  sweep carries most of the evidence);
* a track at least ``min_track_s`` long with at least 6 associated frames, and
  the target still detected. Its bearings come through the Kalman filter
  (time constant ``integration_s``), so a track younger than about that has
  hardly one independent bearing, and the filter settling onto a blob that
  has just appeared looks like a smooth slow sweep with a tiny residual: at
  0.3 s, a blob appearing at 68 deg in the last 0.3 s of moving_walking_away
  (started at 0.3 s) was APPROACHING at -6 deg/s; 0.4 s leaves it MOTION.

What this rejects: walking away sweeps toward 90 deg (rate > 0) while fading;
standing still has no bearing rate (and the moving-average background absorbs
it, so it fades); a global lighting change or camera shake moves the visible
term and all bins alike: the L_v column of the inversion takes the uniform
part, the step filter ignores what is uniform across bearing, and the
all-bins-alike inflation of z takes the rest. The rate threshold (4 deg/s, ~5 m
from the corner at walking speed) is above the wander of a noisy bearing
estimate over the trend window. A person crossing the cross street away from
the wall (along +Y) also sweeps toward 0 while the distance grows slowly; they
do come into the camera's view once their bearing is below the camera's own
line-of-sight bearing, so flagging them is not a false alarm.

State machine
-------------
``CLEAR -> MOTION`` when a frame is a detection; ``MOTION -> CLEAR`` after
``motion_hold_s`` below the exit level (and at least ``motion_hold_s`` after
entering). ``MOTION -> APPROACHING`` when the approach criterion holds (this
may happen in the frame that enters MOTION); ``APPROACHING`` is held at least
``approach_hold_s`` and left only after the criterion has failed for
``approach_hold_s`` (to ``MOTION`` or, if nothing is detected any more,
``CLEAR``). Its exit is looser than its entry: while APPROACHING, a target that
is still detected and whose fitted bearing rate is still negative counts as
the criterion holding (parked_approach otherwise fell back to MOTION for the
last 0.4 s before the person emerged, when one window's sweep was not
significant). Any unavailable frame goes to ``UNAVAILABLE`` at once; after it
the detector warms up again.

``confidence`` is a monotone 0..1 score for the reported level, not a
calibrated probability: with ``c_det = Phi(max|z| - z_enter)`` and
``c_app = Phi(-rate/se - rate_sigma)``, CLEAR reports ``1 - c_det``, MOTION
``c_det`` and APPROACHING ``sqrt(c_det * c_app)``; UNAVAILABLE reports 0.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np
from scipy.special import ndtr, ndtri

from vehicle_nlos.errors import ParameterError
from vehicle_nlos.msgs import AlertLevel, BearingProfile, Detection, Fault, StabState
from vehicle_nlos.stats import median

_MAD_TO_SIGMA = 1.0 / 0.6744897501960817  # median |N(0,1)| = 0.6745
_CLIP = 2.5  # per-bin null variance: T^2 is winsorised at (2.5 x the current scale)^2 ...
_CLIP_MEAN = float(1.0 - 2.0 * _CLIP * np.exp(-_CLIP ** 2 / 2) / math.sqrt(2 * math.pi)
                   - (1.0 - _CLIP ** 2) * 2.0 * ndtr(-_CLIP))  # ... and E[min(Z^2, c^2)] undoes the bias
_INFLATION_SLACK = 1.5  # the cross-bin spread of one frame wanders ~+-30% under the null; beyond that it inflates z
_SETTLE = 2.0  # the Kalman filter is used (and calibrated) from 2 time constants after a (re)start
_UNRELIABLE = 2.0  # a bin whose calibrated noise exceeds 2x the median bin's is left out of the matched filter
_MAXIMA, _MIN_MAXIMA = 300, 15  # frames of per-frame maxima kept for the threshold, and needed
_LOCALIZE = (2, 6)  # guard and window (bins) of the narrow step filter that places a detected target
_MAX_TAN_DEG = 88.0  # bearings are capped here before taking tan (tan 88 deg = 29)
_MIN_TRACK_POINTS = 6  # associated frames a track needs before it may extrapolate or declare APPROACHING
_SMOOTH_BINS = 1  # the null variance of D is pooled over +-1 neighbouring bin
_SLACK_S = 1e-9  # slack of `lasted` (stamps are floats: 5.0 - 4.7 = 0.29999999999999982)


@dataclass(frozen=True, slots=True)
class DetectorConfig:
    """Parameters (one set for every drive; see launch/params/detector.yaml)."""

    p_false_alarm: float = 1e-2  # probability per frame that noise alone leaves CLEAR
    exit_ratio: float = 0.75  # hysteresis: detection held while max|z| > exit_ratio * z_enter
    min_pixels: int = 10000  # observation pixels below which the corner is UNAVAILABLE
    warmup_s: float = 1.5  # UNAVAILABLE after start while the null scale is learnt
    rewarm_s: float = 0.8  # UNAVAILABLE after an outage while the filter settles
    max_gap_s: float = 0.5  # a longer gap between profiles is an outage
    integration_s: float = 0.33  # Kalman (random-walk) time constant per bin
    match_guard_deg: float = 6.0  # matched filter: half-width of the target lobe it expects
    match_window_deg: float = 24.0  # matched filter: width of the floor-brightness averages either side
    null_time_constant_s: float = 5.0  # running calibration of the null scale
    track_sigma: float = 2.0  # an existing track is fed by peaks above this (a new one needs the exit level)
    gate_deg: float = 10.0  # track association gate around the predicted bearing
    track_timeout_s: float = 0.4  # coast this long while no candidate could start a track, then drop
    trend_window_s: float = 0.8  # window of the bearing-rate and amplitude-trend fits
    min_track_s: float = 0.4  # track age before APPROACHING may be declared
    approach_rate_dps: float = 4.0  # bearing must fall faster than this (deg/s)
    rate_sigma: float = 1.5  # ... and significantly: rate / se < -rate_sigma
    max_tan_rate_per_s: float = 2.0  # ... but no faster than a walker can: |d tan(b)/dt| = v / Y <= this (1/s)
    min_growth_per_s: float = 0.0  # amplitude trend d(ln A)/dt must not be significantly below this (1/s)
    growth_sigma: float = 1.0  # ... i.e. d(ln A)/dt > min_growth_per_s - growth_sigma * se
    motion_hold_s: float = 0.5  # minimum hold of MOTION and its exit delay
    approach_hold_s: float = 1.0  # minimum hold of APPROACHING and its exit delay

    def __post_init__(self) -> None:
        positive = ("warmup_s", "rewarm_s", "max_gap_s", "integration_s", "null_time_constant_s", "gate_deg",
                    "track_timeout_s", "trend_window_s", "approach_rate_dps", "rate_sigma",
                    "max_tan_rate_per_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ParameterError(f"detector: {getattr(self, name)!r} out of range", key=name, expected="> 0")
        if not 0 < self.p_false_alarm < 0.5:
            raise ParameterError(f"detector: {self.p_false_alarm!r} out of range", key="p_false_alarm",
                                 expected="a probability in (0, 0.5)")
        for name in ("warmup_s", "rewarm_s"):
            if getattr(self, name) < _SETTLE * self.integration_s:
                raise ParameterError(f"detector: {getattr(self, name)!r} is shorter than the filter's settling time",
                                     key=name, expected=f">= {_SETTLE} * integration_s = {_SETTLE * self.integration_s}")
        if not 0 < self.exit_ratio <= 1:
            raise ParameterError(f"detector: {self.exit_ratio!r} out of range", key="exit_ratio", expected="(0, 1]")

    @classmethod
    def from_mapping(cls, values: dict) -> DetectorConfig:
        """A config from a parameter mapping (unknown keys are the caller's business)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})


def lasted(start: float, t: float, duration: float) -> bool:
    """``t - start >= duration`` for float stamps (k / fps): 9 frames at 30 fps last 0.3 s, not 0.2999..."""
    return t - start >= duration - _SLACK_S


def z_threshold(p_false_alarm: float, n_bins: float) -> float:
    """|z| above which one of ``n_bins`` independent N(0,1) bins fires with probability p_false_alarm (Sidak)."""
    p_bin = -math.expm1(math.log1p(-p_false_alarm) / max(n_bins, 1.0))
    return float(-ndtri(p_bin / 2.0))


def step_filter(x: np.ndarray, bin_rad: float, guard: int, window: int) -> np.ndarray:
    """Matched filter for a compact hidden target: the floor-brightness step across each bearing.

    ``C[j] = sum_{j' <= j} x[j'] * bin`` is the hidden light reaching floor angles up to the upper
    edge of bin j (grey levels); a target of angular width <= 2 * guard + 1 bins is a step in C,
    and ``D[i] = mean(C[i+guard+1 : i+guard+1+window]) - mean(C[i-guard-window : i-guard])``
    estimates its height. The gap between the windows holds bins i-guard .. i+guard+1, so a
    symmetric target peaks D half a bin (1 deg) toward the wall from its bearing: windows
    symmetric about bin i (the right one from ``C[i+guard]``) remove that bias, but measured on the
    replayed profiles of 100 reseeded drives (bench/detection.py --reseed 1000-4000) they also
    turned 2 more of 40 negatives into a false APPROACHING (13/60 approaches in time against
    11/60), with the thresholds tuned on these windows; so they stay until a re-tuning is checked
    on new held-out drives. C is 0 below bearing 0 (the wall) and constant above 90 deg.
    Because x is a derivative of the floor brightness, its noise nearly cancels in C's
    differences: D is far less noisy than any single bin of x.
    """
    n = x.shape[-1]
    pad = guard + window + 1
    C = np.cumsum(x) * bin_rad
    Cp = np.concatenate([np.zeros(pad), C, np.full(pad, C[-1])])
    cs = np.concatenate([[0.0], np.cumsum(Cp)])
    i = np.arange(n) + pad
    right = (cs[i + guard + 1 + window] - cs[i + guard + 1]) / window
    left = (cs[i - guard] - cs[i - guard - window]) / window
    return right - left


def _smooth_bins(v: np.ndarray, half: int) -> np.ndarray:
    """Moving average over +-half bins (fewer at the ends)."""
    cs = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(v.size)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, v.size)
    return (cs[hi] - cs[lo]) / (hi - lo)


def _wall_lobe_end(az: np.ndarray, n_edge: int) -> int:
    """End (exclusive) of the lobe of ``az`` whose peak lies among its first ``n_edge`` bins: from bin 0
    through that peak and down its falling side (only the rising flank, when the peak is further out)."""
    if n_edge <= 0:
        return 0
    peak = int(np.argmax(az[:n_edge]))
    rises = np.flatnonzero(np.diff(az[peak:]) >= 0)
    return peak + 1 + (int(rises[0]) if rises.size else az.size - peak - 1)


class _NullScale:
    """Online robust scale of a statistic under "nobody there", per bin.

    The per-bin variance is an exponential average (time constant ``tau``; a running
    mean while younger than that) of T^2 winsorised at ``_CLIP`` x the current scale, so
    a passing target barely moves it, divided by E[min(Z^2, c^2)] so that it is unbiased
    for Gaussian noise. The noise level of neighbouring bins is alike (it follows the
    geometry: pixels per floor angle, the matched filter's reach), so the scale can be
    pooled over +-``pool`` bins, triple the samples of one bin. ``inst`` is this frame's
    cross-bin ``median |T| / 0.6745`` and ``log_global`` its running mean (log).
    A target that lingers in the same bins for seconds does raise its own yardstick (the
    background absorbs such a target too); one that sweeps across bearings does not.
    """

    def __init__(self, tau: float, pool: int) -> None:
        self.tau = tau
        self.pool = pool
        self.n = 0
        self.log_global: np.ndarray | None = None
        self.var: np.ndarray | None = None

    def update(self, T: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(per-bin scale before this frame, this frame's cross-bin robust spread)."""
        self.n += 1
        alpha = max(min(1.0, dt / self.tau), 1.0 / self.n)
        inst = max(median(np.abs(T)) * _MAD_TO_SIGMA, 1e-12)
        lg = np.log(inst)
        self.log_global = lg if self.log_global is None else self.log_global + alpha * (lg - self.log_global)
        if self.var is None:
            self.var = T * T
        pooled = _smooth_bins(self.var, self.pool) if self.pool else self.var
        scale = np.sqrt(np.maximum(pooled, 1e-24))
        self.var += alpha * (np.minimum(T * T, (_CLIP * scale) ** 2) / _CLIP_MEAN - self.var)
        return scale, inst


@dataclass(slots=True)
class _Fit:
    """Weighted least-squares line over the track window, evaluated at the newest time."""

    value: float
    slope: float
    slope_se: float


def _line_fit(t: np.ndarray, y: np.ndarray, w: np.ndarray, se_factor: float) -> _Fit | None:
    """Weighted least-squares line; ``se_factor`` inflates the slope's standard error for
    serially correlated samples (the residual scatter alone would be over-confident)."""
    if len(t) < 3:
        return None
    sw = w.sum()
    tm = (w * t).sum() / sw
    ym = (w * y).sum() / sw
    stt = (w * (t - tm) ** 2).sum()
    if stt <= 1e-12:
        return None
    slope = (w * (t - tm) * (y - ym)).sum() / stt
    resid = y - (ym + slope * (t - tm))
    se = se_factor * math.sqrt((w * resid ** 2).sum() / (max(len(t) - 2, 1) * stt))
    return _Fit(value=float(ym + slope * (t[-1] - tm)), slope=float(slope), slope_se=se)


class _Track:
    """The strongest hidden target: sign, recent (t, bearing, ln amplitude, weight)."""

    def __init__(self, sign: float) -> None:
        self.sign = sign
        self.t0: float | None = None
        self.last_hit = -math.inf
        self.hist: deque[tuple[float, float, float, float]] = deque()

    def add(self, t: float, bearing: float, amplitude: float, z: float, window: float) -> None:
        if self.t0 is None:
            self.t0 = t
        self.last_hit = t
        self.hist.append((t, bearing, math.log(max(amplitude, 1e-12)), z * z))
        while self.hist and self.hist[0][0] < t - window:
            self.hist.popleft()

    def fits(self, tau: float) -> tuple[_Fit | None, _Fit | None]:
        """(bearing fit, ln-amplitude fit) over the window; weights = z^2 (inverse variance).

        Samples come from a filter of time constant ``tau``: neighbours within ~2 tau are
        correlated, so the standard errors are inflated by sqrt(2 tau / dt) (AR(1) variance
        inflation (1 + rho) / (1 - rho) ~ 2 tau / dt), with dt the median spacing of neighbouring
        samples: a track that coasted over a gap has bursts of consecutive frames, as correlated
        as ever, and the mean spacing would count the gap as independent evidence."""
        if len(self.hist) < 3:
            return None, None
        a = np.asarray(self.hist)
        t = a[:, 0] - a[-1, 0]
        w = a[:, 3]
        dt = median(np.diff(a[:, 0]))
        factor = math.sqrt(max(1.0, 2.0 * tau / max(dt, 1e-6)))
        return _line_fit(t, a[:, 1], w, factor), _line_fit(t, a[:, 2], w, factor)

    def tan_rate(self, tau: float) -> float:
        """-d tan(bearing)/dt over the window (1/s): a walker along the street has tan b = -X / Y
        falling linearly at speed / distance-from-the-wall. Fitted in tan space, weighted by
        z^2 cos^4 b (a bearing error db is a tan error db / cos^2 b)."""
        a = np.asarray(self.hist)
        b = np.radians(np.minimum(a[:, 1], _MAX_TAN_DEG))
        fit = _line_fit(a[:, 0] - a[-1, 0], np.tan(b), a[:, 3] * np.cos(b) ** 4, 1.0)
        return -fit.slope if fit else 0.0

    def predict(self, t: float, tau: float) -> float:
        """Expected bearing at t: the last one until the track has ``_MIN_TRACK_POINTS`` (a line
        through a few noisy points extrapolates anywhere), then the fitted line."""
        b_fit, _ = self.fits(tau) if len(self.hist) >= _MIN_TRACK_POINTS else (None, None)
        if b_fit is None:
            return self.hist[-1][1]
        return b_fit.value + b_fit.slope * (t - self.hist[-1][0])


class Detector:
    """Per-frame hidden-target detector and alert state machine (see the module docstring)."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.cfg = config or DetectorConfig()
        self.level = AlertLevel.UNAVAILABLE
        self._null_x = _NullScale(self.cfg.null_time_constant_s, 0)  # of the per-bin filtered profile
        self._null_d = _NullScale(self.cfg.null_time_constant_s, _SMOOTH_BINS)  # of D over its model spread
        self._null_n = _NullScale(self.cfg.null_time_constant_s, _SMOOTH_BINS)  # of the localising filter, alike
        self._D: np.ndarray | None = None
        self._reliable: np.ndarray | None = None  # bins used by the matched filter
        self._maxima: deque[float] = deque(maxlen=_MAXIMA)  # recent per-frame max |z|, for z_enter
        self._bearings: np.ndarray | None = None
        self._S2: dict[tuple, np.ndarray] = {}  # `_model_spread`'s squared filter matrices, by filter
        self._reset_filter(startup=True)

    # -- state ---------------------------------------------------------------------------
    def _reset_filter(self, startup: bool) -> None:
        self._m: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._S: np.ndarray | None = None  # running noise spectral density std^2 * dt per bin
        self._last_t: float | None = None
        self._filter_t0 = math.nan  # when the filter (re)started
        self._avail_since: float | None = None
        self._warm = False  # the warm-up since this (re)start is over
        self._startup = startup
        self._track: _Track | None = None
        self._entered = -math.inf  # time the current level was entered
        self._last_det = -math.inf  # last frame with max|z| above the exit level
        self._last_ok = -math.inf  # last frame the approach criterion held
        self.level = AlertLevel.UNAVAILABLE

    # -- public --------------------------------------------------------------------------
    @property
    def z_enter(self) -> float:
        """Entry threshold on max_b |z(b)| for the false-alarm probability per frame.

        The bins of the matched-filter output are strongly correlated (its windows span
        tens of degrees), so the max over N bins behaves like the max over fewer, K,
        independent ones. K is measured on the data: the median of the recent per-frame
        maxima m satisfies (2 Phi(m) - 1)^K = 1/2. The threshold is then Sidak over K
        (over all N bins until enough frames were seen)."""
        n = 1 if self._bearings is None else len(self._bearings)
        if len(self._maxima) >= _MIN_MAXIMA:
            m = median(np.fromiter(self._maxima, float, len(self._maxima)))
            inside = 2.0 * float(ndtr(m)) - 1.0
            if 0.0 < inside < 1.0:
                n = min(n, max(1.0, math.log(0.5) / math.log(inside)))
        return z_threshold(self.cfg.p_false_alarm, n)

    def update(self, profile: BearingProfile) -> Detection:
        t = float(profile.stamp)
        faults = self._input_faults(profile)
        if not math.isfinite(t):  # a nan stamp would enter every bin's filter and defeat every later gap check
            self._reset_filter(startup=self._startup)
            return self._out(profile, AlertLevel.UNAVAILABLE, faults | Fault.CORRUPT_FRAME)
        if self._last_t is not None and (t - self._last_t > self.cfg.max_gap_s or t < self._last_t):
            self._reset_filter(startup=self._startup)  # outage or time jump: old evidence is stale
        if (faults and faults != Fault.REGION_SMALL) or not profile.valid:
            self._reset_filter(startup=self._startup)
            return self._out(profile, AlertLevel.UNAVAILABLE, faults)
        z = self._integrate(profile, t)
        if self._avail_since is None:
            self._avail_since = t
        if faults:  # REGION_SMALL alone: learn from the valid profile (the region grows as a car nears the corner)
            self._track = None  # but decide nothing
            return self._out(profile, AlertLevel.UNAVAILABLE, faults)
        if not self._warm:  # the warm-up is decided once per (re)start: _startup flips when it ends
            if not lasted(self._avail_since, t, self.cfg.warmup_s if self._startup else self.cfg.rewarm_s):
                return self._out(profile, AlertLevel.UNAVAILABLE, Fault.STARTUP)
            self._warm = True
        self._startup = False
        return self._decide(profile, t, z)

    # -- steps ---------------------------------------------------------------------------
    def _input_faults(self, p: BearingProfile) -> Fault:
        faults = Fault.NONE
        if p.quality.state == StabState.LOST:
            faults |= Fault.STAB_LOST
        # the pixel count is a measurement only if the frame got as far as the inference: an invalid frame,
        # homography or residual upstream carries 0, which says nothing about the region's size
        if p.n_pixels < self.cfg.min_pixels and (p.valid or not (faults or p.faults)):
            faults |= Fault.REGION_SMALL
        x, std, b = (np.asarray(a, dtype=np.float64) for a in (p.x, p.std, p.bearings_deg))
        shapes_ok = x.ndim == 1 and x.shape == std.shape == b.shape and x.size >= 3
        if not p.valid:  # invalid profiles carry NaN by design; say why if we can
            faults |= p.faults
            if not faults:  # the inference's own reason: its noise not learnt yet, or too little seen
                faults |= Fault.STARTUP if self._startup else Fault.REGION_SMALL
        elif not shapes_ok or not (np.all(np.isfinite(x)) and np.all(np.isfinite(std)) and np.all(std > 0)):
            faults |= Fault.CORRUPT_FRAME
        if shapes_ok and (self._bearings is None or self._bearings.shape != b.shape):
            self._bearings = b.copy()
            self._reset_filter(startup=True)
            self._reliable = None  # per bin of the old profile: the new one's are learnt again
            self._maxima.clear()
            self._track = None
            self._null_x = _NullScale(self.cfg.null_time_constant_s, 0)
            self._null_d = _NullScale(self.cfg.null_time_constant_s, _SMOOTH_BINS)
            self._null_n = _NullScale(self.cfg.null_time_constant_s, _SMOOTH_BINS)
        return faults

    def _integrate(self, p: BearingProfile, t: float) -> np.ndarray:
        """Kalman-filter every bin in time, matched-filter the result, return the calibrated z(b)."""
        cfg = self.cfg
        x = np.asarray(p.x, dtype=np.float64)
        R = np.asarray(p.std, dtype=np.float64) ** 2
        if self._m is None:
            self._m, self._P, self._S = x.copy(), R.copy(), R / 30.0
            self._filter_t0 = t
            dt = 1.0 / 30.0
        else:
            dt = max(t - self._last_t, 1e-3)
            self._S += min(1.0, dt / cfg.null_time_constant_s) * (R * dt - self._S)
            self._P = self._P + self._S / cfg.integration_s ** 2 * dt
            gain = self._P / (self._P + R)
            self._m = self._m + gain * (x - self._m)
            self._P = (1.0 - gain) * self._P
        self._last_t = t
        bin_deg = median(np.diff(self._bearings))
        settling = not lasted(self._filter_t0, t, _SETTLE * cfg.integration_s)
        if not settling:
            scale_x, inst_x = self._null_x.update(self._m / np.sqrt(self._P), dt)
            # a bin far noisier than its peers (the wall edge, the prior's ends) would carry its noise
            # into every step across it: leave it out of the matched filter
            self._reliable = scale_x <= _UNRELIABLE * median(scale_x)
        x_used = np.where(self._reliable, self._m, 0.0) if self._reliable is not None else self._m
        guard, window = round(cfg.match_guard_deg / bin_deg), max(1, round(cfg.match_window_deg / bin_deg))
        self._reach = guard + window // 2
        bin_rad = math.radians(bin_deg)
        self._D = D = step_filter(x_used, bin_rad, guard, window)
        Dn = step_filter(x_used, bin_rad, *_LOCALIZE)
        if settling:
            return np.zeros_like(D)  # the filter is still settling: neither learn from it nor decide on it
        inflation = max(1.0, float(inst_x / np.exp(self._null_x.log_global)) / _INFLATION_SLACK)  # all bins rose
        P_used = np.where(self._reliable, self._P, 0.0)  # settled: the bins in use are known
        T = D / self._model_spread(P_used, bin_rad, guard, window)
        scale_t, _ = self._null_d.update(T, dt)
        Tn = Dn / self._model_spread(P_used, bin_rad, *_LOCALIZE)
        self._zn = Tn / self._null_n.update(Tn, dt)[0]
        return T / (scale_t * inflation)

    def _model_spread(self, P: np.ndarray, bin_rad: float, guard: int, window: int) -> np.ndarray:
        """Per bin, the spread `step_filter` would have from the Kalman variances ``P`` alone (0 for a bin
        left out), bins independent: ``sqrt(sum_j S_ij^2 P_j)`` (module doc, step 4)."""
        n = len(P)
        key = (n, bin_rad, guard, window)
        S2 = self._S2.get(key)
        if S2 is None:  # the filter's matrix, column j its response to bin j (a bin left out: column 0)
            S = np.stack([step_filter(e, bin_rad, guard, window) for e in np.eye(n)], axis=1)
            S2 = self._S2[key] = S * S
        spread = np.sqrt(S2 @ P)
        # a bin whose filter spans only bins left out has D = 0 up to the rounding of C's prefix sums:
        # a floor keeps that rounding from becoming a z of 1e100
        return np.maximum(spread, 1e-6 * float(spread.max(initial=0.0)) + 1e-300)

    def _decide(self, p: BearingProfile, t: float, z: np.ndarray) -> Detection:
        cfg = self.cfg
        z_enter = self.z_enter
        z_exit = cfg.exit_ratio * z_enter
        az = np.abs(z)
        peak = float(az.max())
        self._maxima.append(peak)
        detected = peak > (z_exit if self.level in (AlertLevel.MOTION, AlertLevel.APPROACHING) else z_enter)
        if detected:
            self._last_det = t
        self._associate(t, z, z_exit)

        b_fit = a_fit = None
        if self._track is not None:
            b_fit, a_fit = self._track.fits(cfg.integration_s)
        approach = (detected and self._track is not None and b_fit is not None and a_fit is not None
                    and lasted(self._track.t0, t, cfg.min_track_s) and len(self._track.hist) >= _MIN_TRACK_POINTS
                    and b_fit.slope < -cfg.approach_rate_dps
                    and b_fit.slope < -cfg.rate_sigma * b_fit.slope_se
                    and self._track.tan_rate(cfg.integration_s) <= cfg.max_tan_rate_per_s
                    and a_fit.slope > cfg.min_growth_per_s - cfg.growth_sigma * a_fit.slope_se)
        # hysteresis: once APPROACHING, a target that is still detected and whose bearing still falls
        # (not necessarily significantly) keeps it
        keeps = (self.level == AlertLevel.APPROACHING and detected and b_fit is not None and b_fit.slope < 0.0)
        if approach or keeps:
            self._last_ok = t

        level = self.level
        if level == AlertLevel.UNAVAILABLE:
            level = AlertLevel.CLEAR
        if level == AlertLevel.CLEAR and detected:
            level = AlertLevel.MOTION
        if level == AlertLevel.MOTION:
            if approach:
                level = AlertLevel.APPROACHING
            elif (not detected and lasted(self._last_det, t, cfg.motion_hold_s)
                  and lasted(self._entered, t, cfg.motion_hold_s)):
                level = AlertLevel.CLEAR
        elif level == AlertLevel.APPROACHING:
            # a frame whose criterion holds (or that is detected) is not part of the delay before leaving
            # (or before CLEAR), even with a zero hold
            if (not (approach or keeps) and lasted(self._last_ok, t, cfg.approach_hold_s)
                    and lasted(self._entered, t, cfg.approach_hold_s)):
                level = (AlertLevel.CLEAR if not detected and lasted(self._last_det, t, cfg.motion_hold_s)
                         else AlertLevel.MOTION)
        if level != self.level:
            self._entered = t
        self.level = level

        c_det = float(ndtr(peak - z_enter))
        det = self._out(p, level, Fault.NONE)
        det.snr = peak
        if level == AlertLevel.CLEAR:
            det.confidence = 1.0 - c_det
            return det
        if self._track is not None and self._track.hist:
            det.bearing_deg = self._localize(b_fit.value if b_fit else self._track.hist[-1][1], self._track.sign)
            det.bearing_rate_dps = b_fit.slope if b_fit else 0.0
            det.amplitude = math.exp(a_fit.value if a_fit else self._track.hist[-1][2])
            det.amplitude_trend_per_s = a_fit.slope if a_fit else 0.0
        if level == AlertLevel.APPROACHING and b_fit is not None:
            c_app = float(ndtr(-b_fit.slope / max(b_fit.slope_se, 1e-9) - cfg.rate_sigma))
            det.confidence = math.sqrt(c_det * c_app)
        else:
            det.confidence = c_det
        return det

    def _associate(self, t: float, z: np.ndarray, z_start: float) -> None:
        """Update the strongest-target track with this frame's candidates (local maxima of |z| above
        ``track_sigma`` to feed the track, above ``z_start``, the exit level, to start one), leaving
        out the lobe of |z| that peaks within ``match_guard_deg`` of the wall (module doc, step 5)."""
        cfg = self.cfg
        az = np.abs(z)
        eligible = az.copy()
        eligible[:_wall_lobe_end(az, int(np.searchsorted(self._bearings, cfg.match_guard_deg)))] = 0.0
        pad = np.concatenate(([-np.inf], eligible, [-np.inf]))
        is_max = (eligible >= pad[:-2]) & (eligible >= pad[2:]) & (eligible > min(z_start, cfg.track_sigma))
        cand = np.flatnonzero(is_max)
        tr = self._track
        # the timeout counts frames *without* a candidate for the track: tested only when this one has none
        # (tested first, a timeout below the frame interval killed every track at its second frame)
        timed_out = tr is not None and t - tr.last_hit > cfg.track_timeout_s
        if cand.size == 0:
            if timed_out:
                self._track = None
            return
        sign = np.sign(z[cand])

        def bearing(j: int) -> float:
            return self._localize(self._peak_bearing(az, cand[j], self._bearings), sign[j])

        if tr is not None:
            pred = tr.predict(t, cfg.integration_s)
            same = np.flatnonzero(sign == tr.sign)  # only these can feed the track: only these are placed
            bear = np.array([bearing(j) for j in same])
            near = np.abs(bear - pred) <= cfg.gate_deg
            if near.any():
                k = int(np.argmax(np.where(near, az[cand[same]], -np.inf)))
                j, b = same[k], float(bear[k])
            else:
                tr = None
        if tr is None:
            # no track, or none of this frame's candidates continues it: the strongest candidate that could
            # start a track replaces it (a track locked onto a noise blob must not hide a target for its timeout)
            j = int(np.argmax(az[cand]))
            if az[cand[j]] <= z_start:
                if timed_out:
                    self._track = None
                return  # nothing to switch to: an existing track coasts
            tr = self._track = _Track(float(sign[j]))
            b = bearing(j)
        tr.add(t, b, abs(float(self._D[cand[j]])), float(az[cand[j]]), cfg.trend_window_s)

    def _localize(self, bearing: float, sign: float) -> float:
        """The bearing of a target the wide filter places at ``bearing``: the sharpest step of its sign nearby.

        The wide matched filter that detects a target also sees the opposite-sign trail that
        the moving-average background keeps of its recent bearings, which pulls its peak toward
        the corner (module doc, step 5). A narrow step filter (``_LOCALIZE``: guard and windows in
        bins), calibrated like the wide one, finds the target's own step within the wide
        filter's reach: the bearing of a track's candidates, and of its report."""
        i = int(np.argmin(np.abs(self._bearings - bearing)))
        lo, hi = max(i - self._reach, 0), min(i + self._reach + 1, self._zn.size)
        local = sign * self._zn[lo:hi]
        return float(np.clip(self._peak_bearing(local, int(np.argmax(local)), self._bearings[lo:hi]), 0.0, 90.0))

    @staticmethod
    def _peak_bearing(az: np.ndarray, i: int, b: np.ndarray) -> float:
        """Bearing of a peak of the score ``az`` at bin i, refined by a parabola through its neighbours."""
        if 0 < i < len(az) - 1:
            den = az[i - 1] - 2 * az[i] + az[i + 1]
            off = 0.5 * (az[i - 1] - az[i + 1]) / den if den < 0 else 0.0
            step = b[i + 1] - b[i] if off > 0 else b[i] - b[i - 1]
            return float(b[i] + np.clip(off, -0.5, 0.5) * step)
        return float(b[i])

    def _out(self, p: BearingProfile, level: AlertLevel, faults: Fault) -> Detection:
        if level == AlertLevel.UNAVAILABLE:
            self.level = AlertLevel.UNAVAILABLE
        return Detection(stamp=p.stamp, seq=p.seq, valid=level != AlertLevel.UNAVAILABLE, level=level,
                         faults=faults, noise=p.noise, n_pixels=p.n_pixels, stab_state=p.quality.state)
