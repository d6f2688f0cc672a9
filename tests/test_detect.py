"""Detector on synthetic bearing-profile sequences made with the corner-camera forward physics.

The generator follows the model the inversion inverts, ``y(psi) = L_v + integral_0^psi x``:
a person (0.45 m wide, 1.7 m tall) at hidden position (X, Y) sits at bearing
b = atan2(-X, Y), distance d; their lobe in x has angular width ~w/d and total
(integrated) contrast ``STEP * s(d) / s(3 m)`` with s(d) = (w/d)(1 - d/sqrt(d^2 + h^2))
(thesis eq. A.16). The profile is that hidden image minus an exponential-average
background (time constant 2 s, as the background node keeps). The noise is made
where it arises, on the floor brightness per floor angle: white across angle,
correlated in time like compressed video (AR(1), rho = 0.8 per frame); x's noise
is its angular derivative (large, anti-correlated between neighbour bins), plus a
small white part. The profile *reports* a std half the actual one (over-confident
posterior, as on compressed video).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vehicle_nlos.detect import Detector, DetectorConfig, _Track, _wall_lobe_end, lasted, z_threshold
from vehicle_nlos.errors import ParameterError
from vehicle_nlos.msgs import AlertLevel, BearingProfile, Fault, StabQuality, StabState

FPS = 30.0
BEARINGS = np.linspace(1.0, 89.0, 45)
BIN = math.radians(2.0)
SIGMA_Y = 0.02  # floor-brightness noise per floor-angle bin (grey levels)
STEP = -0.1  # a (dark) person's penumbra step at 3 m (grey levels)
L, A_, M, U = AlertLevel.CLEAR, AlertLevel.APPROACHING, AlertLevel.MOTION, AlertLevel.UNAVAILABLE


def _strength(d: float, w: float = 0.45, h: float = 1.7) -> float:
    return (w / d) * (1.0 - d / math.hypot(d, h))


def _lobe(b: float, d: float) -> np.ndarray:
    half = max(math.degrees(0.225 / d), 2.0)
    g = np.exp(-0.5 * ((BEARINGS - b) / half) ** 2)
    return g / (g.sum() * BIN)  # unit integral over bearing


def make_profiles(path, n: int, *, appear: float = 0.0, seed: int = 0, step: float = STEP,
                  glob=None, rho: float = 0.8) -> list[BearingProfile]:
    """Profiles of a person following ``path(t) -> (X, Y)`` (present from ``appear``)."""
    rng = np.random.default_rng(seed)
    ema = np.zeros_like(BEARINGS)
    floor_noise = np.zeros(BEARINGS.size + 1)
    actual = SIGMA_Y * math.sqrt(2.0) / BIN  # per-bin std of x's noise
    out = []
    for k in range(n):
        t = k / FPS
        hidden = np.zeros_like(BEARINGS)
        if path is not None and t >= appear:
            X, Y = path(t)
            if X < 0 and Y > 0:
                d = math.hypot(X, Y)
                hidden = step * _strength(d) / _strength(3.0) * _lobe(math.degrees(math.atan2(-X, Y)), d)
        if glob is not None:  # lighting: the hidden light of every bearing scales together
            hidden = hidden + glob(t) * (1.0 + 0.3 * np.cos(np.radians(BEARINGS)))
        resid = hidden - ema
        ema += (hidden - ema) / (FPS * 2.0)
        floor_noise = rho * floor_noise + math.sqrt(1 - rho ** 2) * SIGMA_Y * rng.standard_normal(floor_noise.size)
        noise = np.diff(floor_noise) / BIN + 0.05 * actual * rng.standard_normal(BEARINGS.size)
        out.append(BearingProfile(stamp=t, seq=k, bearings_deg=BEARINGS, x=resid + noise,
                                  std=np.full_like(BEARINGS, actual / 2.0), noise=1.5, n_pixels=20000,
                                  quality=StabQuality(state=StabState.TRACKING)))
    return out


def approach(t):  # along the cross street toward the corner at 1.4 m/s; reaches X = 0 at 5.7 s
    return -8.0 + 1.4 * t, 1.3


def recede(t):  # steps out near the corner at 2.5 s and walks away
    return -0.7 - 1.4 * max(t - 2.5, 0.0), 1.3


def stand(t):  # steps out at 2.5 s, 2.5 m from the corner, and stands
    return -2.0, 1.5


def run(profiles, config=None):
    det = Detector(config)
    return [det.update(p) for p in profiles]


def first(dets, level):
    return next((d.stamp for d in dets if d.level == level), None)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_approaching_pedestrian_is_flagged_before_the_corner_with_its_bearing(seed):
    dets = run(make_profiles(approach, 200, seed=seed))
    t_app = first(dets, A_)
    # evaluation.md's success: at least 0.5 s before they reach the wall edge (X = 0 at 5.7 s)
    assert t_app is not None and t_app < 5.7 - 0.5, t_app
    d = next(d for d in dets if d.level == A_)
    X, Y = approach(d.stamp)
    # the moving-average background keeps a trail of the person's recent bearings, of the
    # opposite sign, which pulls the matched filter's peak a few degrees toward the corner
    assert abs(d.bearing_deg - math.degrees(math.atan2(-X, Y))) < 12.0
    assert d.bearing_rate_dps < -4.0 and 0.0 < d.confidence <= 1.0 and d.snr > 0
    assert d.amplitude > 0 and math.isfinite(d.amplitude_trend_per_s)
    assert all(x.level != A_ for x in dets if x.stamp < 3.0)  # nothing before the person is detectable
    # hysteresis: the alert holds while the person keeps coming, up to the wall edge
    assert all(x.level == A_ for x in dets if t_app <= x.stamp <= 5.7)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_walking_away_is_motion_but_never_approaching(seed):
    dets = run(make_profiles(recede, 270, appear=2.5, seed=seed))
    levels = {d.level for d in dets}
    assert M in levels and A_ not in levels
    moving = [d for d in dets if d.level == M and d.stamp > 3.2]
    assert moving and np.median([d.bearing_rate_dps for d in moving]) > 0  # sweeping away from the corner


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_standing_still_is_motion_then_clear_never_approaching(seed):
    dets = run(make_profiles(stand, 300, appear=2.5, seed=seed))
    levels = [d.level for d in dets]
    assert M in levels and A_ not in levels
    assert levels[-1] == L  # absorbed into the background: back to CLEAR through the hysteresis
    # the minimum hold: once MOTION, at least motion_hold_s before CLEAR again
    k = levels.index(M)
    back = next(j for j in range(k, len(levels)) if levels[j] == L)
    assert dets[back].stamp - dets[k].stamp >= DetectorConfig().motion_hold_s - 1e-9


@pytest.mark.parametrize("glob", [
    lambda t: 0.0 if t < 3.0 else 1.0 * min(1.0, (t - 3.0) / 0.3),  # a cloud: 0.3 s ramp
    lambda t: 0.2 * math.sin(2 * math.pi * 1.5 * t),  # flicker
], ids=["step", "flicker"])
def test_global_lighting_change_is_never_approaching(glob):
    dets = run(make_profiles(None, 270, glob=glob))
    assert A_ not in {d.level for d in dets}


def test_pure_noise_false_alarm_rate_is_calibrated_on_over_confident_correlated_noise():
    p_fa = 0.01
    profiles = make_profiles(None, 2400, seed=7)
    raw = np.concatenate([p.x / p.std for p in profiles])
    assert np.std(raw) > 1.8  # the reported std is over-confident by ~2x ...
    det = Detector(DetectorConfig(p_false_alarm=p_fa))
    fired = []
    for p in profiles:
        z_enter = det.z_enter  # the threshold this frame is held against
        d = det.update(p)
        if d.level != U:
            fired.append(d.snr > z_enter)
    assert p_fa / 5 <= np.mean(fired) <= 2.5 * p_fa  # ... yet the calibrated test fires at about the nominal rate


@pytest.mark.parametrize("factor", [2.5, 0.4])
def test_the_null_scale_follows_a_change_of_the_pixel_count_at_once(factor):
    """A region that leaves the view (a car passing the corner: a sixth of the pixels, noise and reported
    std x2.5) or grows into it (x0.4) changes the noise within frames, faster than the null calibration's
    time constant. z is measured against the spread the Kalman variances predict for the matched filter,
    times a calibrated ratio, so the per-frame peak |z| keeps its level: noise x2.5 took it to ~1.5x
    (false MOTION) and x0.4 to ~0.4x (a deaf detector for seconds) when the scale of D itself was learnt."""
    profiles = make_profiles(None, 900, seed=3)
    change = 600  # 20 s in
    for p in profiles[change:]:
        p.x, p.std = p.x * factor, p.std * factor
    dets = run(profiles)
    before = np.median([d.snr for d in dets[change - 90:change]])
    after = np.median([d.snr for d in dets[change + 3:change + 48]])  # the 1.5 s after it
    assert after == pytest.approx(before, rel=0.25), (before, after)
    assert all(d.level != A_ for d in dets)
    if factor > 1:
        assert all(d.level in (L, U) for d in dets[change:change + 60])



def test_a_bin_whose_filter_reaches_only_left_out_bins_gets_a_floor_not_a_zero_spread():
    """The narrow localising filter at the last bins spans only bins left out of the matched filter (noisy
    ones, zeroed): its model spread is rounding (3e-17 against 0.02), and D there is rounding too, so
    their ratio could be any z (parked_approach_right once localised a target at 83 instead of 54 deg)."""
    from vehicle_nlos.detect import _LOCALIZE

    spread = Detector()._model_spread(np.where(np.arange(45) < 36, 0.04, 0.0), BIN, *_LOCALIZE)
    assert spread[:36].min() > 1e-3 and spread.min() >= 1e-6 * spread.max()

def approach_episodes(dets) -> int:
    levels = [d.level for d in dets]
    return sum(a == A_ and b != A_ for a, b in zip(levels[1:], levels[:-1]))


def test_noise_alone_is_rarely_taken_for_an_approach():
    """Ten 80-s runs of the over-confident correlated noise above: a noise track that happens to
    drift toward the corner fast enough is an APPROACHING episode. Measured over twenty runs: 4
    episodes in 27 min with ``rate_sigma`` 1.5, the default (3 of them here), 2 with 2 (2 here).
    Earlier, before the detector's later changes: feeding the track the wide filter's peaks
    instead of the localised bearings gave 5 in 27 min, as the default did then. Switching
    a track that missed a frame to the strongest candidate gave 5 (3 here); keeping two tracks
    and declaring on either gave 10 (6 here); ``min_track_s`` 0.4 instead of 0.3 gives 3 (3 here)."""
    episodes = [approach_episodes(run(make_profiles(None, 2400, seed=seed))) for seed in range(10)]
    assert sum(episodes) <= 4, episodes


def test_wall_lobe_end_covers_a_lobe_that_peaks_at_the_wall_and_only_the_rising_flank_of_one_beyond():
    az = np.array([3.0, 3.2, 2.5, 1.0, 0.4, 0.6, 2.0, 0.1])
    assert _wall_lobe_end(az, 3) == 5  # peak in bin 1, falling to bin 4; bin 5 rises again
    assert _wall_lobe_end(np.array([0.5, 1.0, 1.5, 3.0, 1.0]), 3) == 3  # the peak is further out: bins 0-2
    assert _wall_lobe_end(np.array([4.0, 3.0, 2.0, 1.0]), 2) == 4  # falling all the way
    assert _wall_lobe_end(az, 0) == 0


@pytest.mark.parametrize("where, starts", [(3.0, False), (7.0, True), (40.0, True)])
def test_a_lobe_that_peaks_within_the_guard_of_the_wall_starts_no_track(where, starts):
    """Within match_guard_deg of the wall the wide filter's left window lies below bearing 0, so it
    measures a level, not a step: a lobe of z peaking there (drift near the wall's edge) starts no
    track; the same lobe peaking just beyond the guard, or further out, does."""
    det = Detector()
    for p in make_profiles(None, 120, seed=3):
        det.update(p)
    det._track = None
    z = -6.0 * np.exp(-0.5 * ((BEARINGS - where) / 8.0) ** 2)
    det._zn = z.copy()
    det._associate(4.0, z, det.cfg.exit_ratio * det.z_enter)
    assert (det._track is not None) == starts


def test_invalid_profiles_from_a_pipeline_still_warming_up_are_startup():
    profiles = make_profiles(None, 120)
    for p in profiles[:20]:
        p.valid = False
        p.x = np.full_like(p.x, np.nan)  # cornercam's invalid profile: no noise estimate yet
    dets = run(profiles)
    assert all(d.level == U and d.faults & Fault.STARTUP for d in dets[:20])
    assert dets[-1].level == L


def test_profiles_of_another_number_of_bins_restart_the_detector():
    """The bins changed mid-run (another corner_inference on the topic): the detector kept a per-bin array
    of the old size, and a ValueError escaped the node; it warms up again on the new bins."""
    first = make_profiles(None, 90)
    det = Detector(DetectorConfig())
    assert [det.update(p) for p in first][-1].level == L
    coarse = np.linspace(BEARINGS[0], BEARINGS[-1], 30)
    later = [BearingProfile(stamp=p.stamp + 3.0, seq=p.seq + 90, bearings_deg=coarse,
                            x=np.interp(coarse, BEARINGS, p.x), std=np.interp(coarse, BEARINGS, p.std),
                            noise=p.noise, n_pixels=p.n_pixels, quality=p.quality)
             for p in make_profiles(None, 90, seed=1)]
    dets = [det.update(p) for p in later]
    assert dets[0].level == U and dets[0].faults & Fault.STARTUP
    assert dets[-1].level == L


def test_startup_is_unavailable_then_clear():
    cfg = DetectorConfig()
    dets = run(make_profiles(None, 60), cfg)
    for d in dets:
        if d.stamp < cfg.warmup_s - 1e-9:
            assert d.level == U and d.faults & Fault.STARTUP and not d.valid
        else:
            assert d.level == L and d.faults == Fault.NONE and d.valid


def _broken(p: BearingProfile, how: str) -> BearingProfile:
    q = BearingProfile(stamp=p.stamp, seq=p.seq, bearings_deg=p.bearings_deg, x=p.x.copy(), std=p.std,
                       noise=p.noise, n_pixels=p.n_pixels, quality=StabQuality(state=StabState.TRACKING))
    if how == "invalid":
        q.valid = False
    elif how == "nan":
        q.x[3] = np.nan
    elif how == "small":
        q.n_pixels = 100
    elif how == "lost":
        q.quality = StabQuality(state=StabState.LOST)
    return q


@pytest.mark.parametrize("how,fault", [("invalid", Fault.NONE), ("nan", Fault.CORRUPT_FRAME),
                                       ("lost", Fault.STAB_LOST)])
def test_invalid_input_is_unavailable_never_clear_and_rewarms(how, fault):
    cfg = DetectorConfig()
    profiles = make_profiles(approach, 150, seed=1)
    bad = range(60, 75)
    det = Detector(cfg)
    out = [det.update(_broken(p, how) if k in bad else p) for k, p in enumerate(profiles)]
    for k in bad:
        assert out[k].level == U and out[k].faults & fault == fault and not out[k].valid
    t_back = profiles[bad[-1] + 1].stamp
    for d in out[bad[-1] + 1:]:
        if d.stamp < t_back + cfg.rewarm_s - 1e-9:
            assert d.level == U and d.faults & Fault.STARTUP
    assert out[-1].level != U


def test_a_small_region_is_unavailable_while_the_detector_keeps_learning_from_its_valid_profiles():
    """A car driving toward the corner first sees a region too small to decide on: UNAVAILABLE with
    REGION_SMALL, never CLEAR; the profiles are valid, so the filter and the null scale learn from them
    and the detector is warm (no STARTUP) once the region is large enough."""
    cfg = DetectorConfig()
    profiles = make_profiles(None, 120)
    small = [_broken(p, "small") if k < 60 else p for k, p in enumerate(profiles)]
    out = run(small, cfg)
    assert all(d.level == U and d.faults == Fault.REGION_SMALL and not d.valid for d in out[:60])
    assert all(d.level == L for d in out[60:])
    # an invalid spell of the same length (no profile to learn from) warms up from scratch afterwards
    invalid = run([_broken(p, "invalid") if k < 60 else p for k, p in enumerate(profiles)], cfg)
    assert invalid[60].level == U and invalid[60].faults & Fault.STARTUP


@pytest.mark.parametrize("upstream", [Fault.NONE, Fault.BACKGROUND_RESET, Fault.CORRUPT_FRAME, Fault.NO_FRAMES])
def test_a_frame_lost_upstream_says_why_not_that_the_region_is_small(upstream):
    """An invalid frame, homography or residual reaches the detector with 0 pixels: that says nothing
    about the region, so the fault bits are the upstream ones (STAB_LOST for a lost homography), not
    REGION_SMALL, which a consumer would read as "the floor is out of view"."""
    profiles = make_profiles(None, 120)
    bad = range(70, 80)
    for k in bad:
        p = profiles[k]
        p.valid, p.x, p.n_pixels, p.faults = False, np.full_like(p.x, np.nan), 0, upstream
        if upstream == Fault.NONE:
            p.quality = StabQuality(state=StabState.LOST)
    dets = run(profiles)
    expected = Fault.STAB_LOST if upstream == Fault.NONE else upstream
    assert all(dets[k].level == U and dets[k].faults == expected for k in bad)


def test_a_gap_in_the_stream_resets_and_rewarms():
    cfg = DetectorConfig()
    profiles = [p for p in make_profiles(None, 150) if not 2.0 <= p.stamp < 2.8]
    dets = run(profiles, cfg)
    after = [d for d in dets if d.stamp >= 2.8]
    assert after[0].level == U and after[0].faults & Fault.STARTUP
    assert all(d.level == L for d in after if d.stamp >= 2.8 + cfg.rewarm_s)


def test_health_is_passed_through():
    p = make_profiles(None, 40)[-1]
    d = run(make_profiles(None, 40))[-1]
    assert (d.noise, d.n_pixels, d.stab_state, d.stamp, d.seq) == (p.noise, p.n_pixels, StabState.TRACKING, p.stamp, p.seq)


def test_threshold_follows_the_false_alarm_probability():
    assert z_threshold(1e-4, 45) > z_threshold(1e-2, 45) > z_threshold(1e-2, 1)
    assert z_threshold(0.05, 1) == pytest.approx(1.959964, abs=1e-5)


def test_a_track_that_coasted_over_a_gap_is_not_a_significant_sweep():
    """Two bursts of consecutive frames 0.37 s apart (a noise track of moving_walking_away with a 12 px
    stabiliser margin: t, bearing, ln amplitude, z^2 as the detector had them) falling 3.6 deg: each
    burst is as correlated within itself as any run of frames, so the slope's standard error is set by
    the spacing of neighbouring samples, not by the mean spacing that the gap stretches (which made
    this -6.4 +- 2.7 deg/s, 'significant', and a false APPROACHING)."""
    hist = [(4.867, 53.125, -2.508, 9.613), (4.9, 54.142, -2.443, 8.107), (4.933, 54.415, -2.412, 7.626),
            (5.3, 51.405, -2.595, 7.368), (5.333, 51.112, -2.515, 7.827), (5.367, 50.509, -2.432, 8.383),
            (5.4, 50.54, -2.327, 9.403)]
    cfg = DetectorConfig()
    track = _Track(-1.0)
    for t, b, ln_a, z2 in hist:
        track.add(t, b, math.exp(ln_a), math.sqrt(z2), cfg.trend_window_s)
    b_fit, _ = track.fits(cfg.integration_s)
    assert b_fit.slope < -cfg.approach_rate_dps  # it does fall ...
    assert b_fit.slope > -cfg.rate_sigma * b_fit.slope_se  # ... but not significantly


def test_durations_count_whole_frames_despite_float_stamps():
    """A track, hold or warm-up of N frame intervals lasts N / fps even though 150/30 - 141/30 < 0.3 in floats
    (the 10th frame of a parked_approach track was refused APPROACHING by a rounding error)."""
    fps = 30.0
    assert 150 / fps - 141 / fps < 0.3
    assert lasted(141 / fps, 150 / fps, 0.3) and not lasted(142 / fps, 150 / fps, 0.3)
    assert all(lasted(k / fps, (k + 15) / fps, 0.5) for k in range(3000))
    assert not any(lasted(k / fps, (k + 14) / fps, 0.5) for k in range(3000))


@pytest.mark.parametrize("key,value", [("p_false_alarm", 0.0), ("p_false_alarm", 0.7), ("integration_s", 0.0),
                                       ("exit_ratio", 1.5)])
def test_bad_config_is_refused(key, value):
    with pytest.raises(ParameterError, match=key):
        DetectorConfig(**{key: value})


def test_node_shell_publishes_a_detection_per_profile_with_parameters_from_the_file():
    from pathlib import Path

    from vehicle_nlos.nodes.detector import Detector as DetectorNode
    from vehicle_nlos.runtime import DeterministicExecutor, load_param_file
    from vehicle_nlos.runtime.params import params_for

    path = Path(__file__).resolve().parents[1] / "launch" / "params" / "detector.yaml"
    params = load_param_file(path)
    ex = DeterministicExecutor()
    node = ex.add_node(DetectorNode("detector", params=params_for(params, "/detector", path)))
    seen = []
    ex.subscribe("/nlos/detection", seen.append)
    ex.start()
    profiles = make_profiles(approach, 180, seed=0)
    for p in profiles:
        ex.publish("/nlos/profile", p)
        ex.spin_until_quiescent()
    ex.stop()
    assert [d.seq for d in seen] == [p.seq for p in profiles]
    assert node.logic.cfg == DetectorConfig()  # the file documents the defaults: one set for every drive
    assert seen[0].level == U and any(d.level == A_ for d in seen)


def _replay_sim_drive(name: str, tmp_path):
    """Replay ``sim_data/<name>`` camera -> CAN; its decoded NLOS_ALERT frames and their evaluation.md score."""
    from pathlib import Path

    from vehicle_nlos import evaluate
    from vehicle_nlos.drive import load_truth
    from vehicle_nlos.replay import replay

    drive = Path(__file__).resolve().parents[1] / "sim_data" / name / "drive.yaml"
    if not drive.exists():
        pytest.skip(f"sim_data/{name} is not rendered in this checkout")
    log = tmp_path / "can.log"
    replay(drive, can_log=log)
    alerts = evaluate.read_alerts(log)
    truth = drive.parent / "truth.json"
    return alerts, evaluate.score_drive(alerts, load_truth(truth), name, evaluate.load_expect(truth))


def test_negative_sim_drive_through_the_whole_graph_never_approaches(tmp_path):
    """parked_empty replayed camera -> CAN: the decoded NLOS_ALERT log never says APPROACHING,
    says UNAVAILABLE (not CLEAR) while warming up, then CLEAR, with no heartbeat gap."""
    from vehicle_nlos import evaluate

    alerts, score = _replay_sim_drive("parked_empty", tmp_path)
    assert not score.approaching and score.clean and score.rejected == 0
    assert evaluate.gap_ok(score.max_gap_s)
    assert alerts[0].level == U
    assert alerts[-1].level == L and score.frac_unavailable < 0.5


def test_approaching_sim_drive_through_the_whole_graph_is_flagged_and_held(tmp_path):
    """parked_approach replayed camera -> CAN: the approaching person is flagged APPROACHING before they
    step out, and once raised the alert is held without a gap for approach_hold_s. Issue 6 asks for
    >= 1 s before t_emerge; on these drives the signal does not give it (bench/detection_starts.py). The
    lead here is 0.50 s; it was 0.00 while a track that missed a frame coasted on (detect.py, step 5:
    it sat on a flicker near 87 deg while the person swept past 60 deg), which this test catches."""
    alerts, score = _replay_sim_drive("parked_approach", tmp_path)
    assert score.approaching and score.rejected == 0
    assert score.lead_s is not None and score.lead_s >= 0.3, score.lead_s
    t0 = score.t_first_approach
    assert all(a.level == A_ for a in alerts if t0 < a.t <= t0 + DetectorConfig().approach_hold_s)


def test_a_right_hand_corner_sees_the_same_hidden_scene(tmp_path):
    """parked_approach_right is parked_approach mirrored (the simulator's ``side: right``: a corner on the
    right of the road, drive.yaml's homography holding the reflection). Replayed camera -> CAN it sees the
    same hidden scene at the same bearings: once the person is strong in the profile (after emergence)
    the two drives' bearing profiles match (1-s means: r > 0.9, and r < 0 with the bearings reversed),
    and the person is flagged APPROACHING at their bearing. Before emergence the profiles are mostly
    noise, which the codec makes differently for the mirrored video, so the leads differ (0.5 s, and
    0.1 s late on the mirror): the lead is left to bench/detection.py."""
    from pathlib import Path

    from scipy.ndimage import uniform_filter1d

    from vehicle_nlos import evaluate
    from vehicle_nlos.drive import load_truth
    from vehicle_nlos.replay import replay

    root = Path(__file__).resolve().parents[1] / "sim_data"
    profiles, t_emerge = {}, None
    for name in ("parked_approach", "parked_approach_right"):
        drive = root / name / "drive.yaml"
        replay(drive, can_log=tmp_path / f"{name}.log", out=tmp_path / name)
        truth = load_truth(drive.parent / "truth.json")
        score = evaluate.score_drive(evaluate.read_alerts(tmp_path / f"{name}.log"), truth, name,
                                     evaluate.load_expect(drive.parent / "truth.json"))
        assert score.approaching and score.bearing_error_deg < 10.0, (name, score)
        profiles[name] = np.load(tmp_path / name / "profiles.npz")
        t_emerge = score.t_emerge
    left, right = profiles["parked_approach"], profiles["parked_approach_right"]
    assert np.array_equal(left["bearings_deg"], right["bearings_deg"])
    after = left["valid"] & right["valid"] & (left["t"] > t_emerge)
    xl, xr = (uniform_filter1d(p["x"][after], 15, axis=0) for p in (left, right))
    assert np.corrcoef(xl.ravel(), xr.ravel())[0, 1] > 0.9
    assert np.corrcoef(xl.ravel(), xr[:, ::-1].ravel())[0, 1] < 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_stamp_is_unavailable_and_the_detector_recovers(bad):
    """A NaN stamp entered every bin's filter and the last stamp, which no later gap or backwards check could
    reset: CLEAR for the rest of the drive, with snr and confidence NaN. It is a corrupt frame and a restart."""
    cfg = DetectorConfig()
    ps = make_profiles(None, 200, seed=1)
    ps[100] = dataclasses.replace(ps[100], stamp=bad)
    out = run(ps, cfg)
    assert out[100].level == U and not out[100].valid and out[100].faults & Fault.CORRUPT_FRAME
    for d in out:
        assert math.isfinite(d.snr) and 0.0 <= d.confidence <= 1.0, (d.stamp, d.snr, d.confidence)
    assert all(d.level == U for d in out[101:101 + int(cfg.rewarm_s * 30) - 1])  # warms up again
    assert out[-1].level != U


@pytest.mark.parametrize("kw", [{"motion_hold_s": 0.0}, {"approach_hold_s": 0.0},
                                {"motion_hold_s": 0.0, "approach_hold_s": 0.0}])
def test_zero_holds_neither_clear_a_detection_nor_flicker_approaching(kw):
    """The holds may be 0: a detected frame was then CLEAR (MOTION never shown), and APPROACHING alternated
    with MOTION or CLEAR every frame. A state is left only on a frame that no longer meets it."""
    det = Detector(DetectorConfig(**kw))
    levels = []
    for p in make_profiles(approach, 200, seed=0):
        z_enter = det.z_enter
        d = det.update(p)
        levels.append(d.level)
        assert not (d.level == L and d.snr > z_enter), (d.stamp, d.snr, z_enter)
    flips = sum(a == A_ and b != A_ for a, b in zip(levels[1:], levels[:-1]))
    assert flips <= 2, flips


def test_a_rewarm_longer_than_the_warmup_does_not_reopen_the_startup():
    """rewarm_s above warmup_s (both allowed): one CLEAR frame at warmup_s, then STARTUP again until rewarm_s."""
    cfg = DetectorConfig(rewarm_s=2.0)
    out = run(make_profiles(None, 150, seed=0), cfg)
    first_ok = next(k for k, d in enumerate(out) if d.level != U)
    assert abs(out[first_ok].stamp - cfg.warmup_s) < 1e-6
    assert all(d.level == L for d in out[first_ok:])


@pytest.mark.parametrize("timeout", [0.01, 0.03])
def test_a_short_track_timeout_keeps_a_track_that_is_fed_every_frame(timeout):
    """track_timeout_s below the frame interval (allowed down to 0.01 s) ended every track at its second
    frame, before its candidate was looked at: APPROACHING was impossible. The timeout counts frames without one."""
    out = run(make_profiles(approach, 200, seed=0), DetectorConfig(track_timeout_s=timeout))
    assert any(d.level == A_ for d in out)
