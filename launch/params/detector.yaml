# detector: bearing profiles -> CLEAR / MOTION / APPROACHING / UNAVAILABLE (vehicle_nlos/detect.py explains
# the test, the track and the approach criterion). ONE set for every drive: nothing here is tuned per drive.
# Units: seconds, degrees of bearing, pixels. The values equal DetectorConfig's defaults (a test checks it).
detector:
  ros__parameters:
    # -- calibrated test ------------------------------------------------------------------------
    p_false_alarm: 1.0e-2       # probability per frame that noise alone leaves CLEAR (for MOTION; APPROACHING
                                # needs the track criteria too, which noise does not meet). The null scale of the
                                # statistic is measured online per bearing (compressed video makes the
                                # posterior std over-confident), and so is the number of independent
                                # bearings the per-frame maximum is taken over.
    exit_ratio: 0.75            # hysteresis: a detection is held while max|z| > 0.75 * entry threshold
    null_time_constant_s: 5.0   # running calibration of the null scale
    integration_s: 0.33         # Kalman random-walk time constant per bearing bin (thesis A.2)
                                # (0.1: committed 5/15 in time, reseeds 1000-4000 10/60 and 40/40 clean, but at
                                # 960x540 moving_walking_away APPROACHING as the car passes the corner, 36/40;
                                # 0.15 / 0.2: 4/15 / 3/15; this: 4/15, 6/60, 39/40, 40/40)
    match_guard_deg: 6.0        # matched filter (floor-brightness step across each bearing): target half-width;
                                # a lobe peaking this close to the wall measures a level, not a step: no track
    match_window_deg: 24.0      # ... and the width of the averages taken on either side of it
    # -- availability ---------------------------------------------------------------------------
    min_pixels: 10000           # fewer observation pixels: UNAVAILABLE (REGION_SMALL); the sim camera sees ~28000
    warmup_s: 1.5               # UNAVAILABLE (STARTUP) after start while the null scale is learnt (>= 25 frames)
    rewarm_s: 0.8               # UNAVAILABLE after an outage while the filter settles again (>= 2 integration_s)
    max_gap_s: 0.5              # a longer gap between profiles is an outage: evidence is reset
    # -- track of the strongest target ----------------------------------------------------------
    track_sigma: 2.0            # a track is fed by peaks above this calibrated score (started by the exit level)
    gate_deg: 10.0              # association gate around the predicted bearing
    track_timeout_s: 0.4        # coast this long without a candidate, then drop the track (a frame whose
                                # candidates are all outside the gate switches to the strongest at once)
    trend_window_s: 0.8         # window of the bearing-rate and amplitude-trend fits
    # -- approach criterion: bearing sweeps toward 0 while the signal does not fade --------------
    min_track_s: 0.4            # track age before APPROACHING may be declared (about the filter's
                                # time constant: a younger track has hardly one independent bearing)
    approach_rate_dps: 4.0      # the bearing must fall faster than 4 deg/s (~5 m out at walking speed) ...
    rate_sigma: 1.5             # ... and significantly: rate / standard error < -1.5 (2 before: committed 4/15
                                # in time -> 5/15, start runs 16/60 -> 20/60, --reseed 1000-4000 6/60 -> 11/60,
                                # 960x540 8/24 both; negatives 10/10, 40/40, 39/40, 40/40 both) ...
    max_tan_rate_per_s: 2.0     # ... but no faster than a walker: |d tan(b)/dt| = speed / distance from the wall
                                # (2/s: 1.4 m/s at 0.7 m, 2 m/s at 1 m)
    min_growth_per_s: 0.0       # amplitude trend d(ln A)/dt must not be significantly below 0 ...
    growth_sigma: 1.0           # ... i.e. d(ln A)/dt > 0 - 1.0 * standard error
    # -- state machine --------------------------------------------------------------------------
    motion_hold_s: 0.5          # minimum hold of MOTION and the delay before CLEAR again
    approach_hold_s: 1.0        # minimum hold of APPROACHING and the delay before leaving it
