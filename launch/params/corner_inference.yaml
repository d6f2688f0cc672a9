# corner_inference: residual -> bearing profile (vehicle_nlos/cornercam.py explains the model, the prior,
# the two standard deviations and the noise estimates). The values equal CornerInference's defaults (a test
# checks it). Units: grey levels, radians of bearing, seconds, pixels.
corner_inference:
  ros__parameters:
    n_bearings: 45            # 2-deg bearing bins over 0..90 deg (triangle basis, thesis eq. 3.1)
    sigma: 1.0                # smoothness prior: std of adjacent-bin differences of x (grey levels/rad);
                              # a person 1.5-3 m out is 0.3-0.6 levels/rad over 10-20 deg (cornercam.py)
    noise_time_constant_s: 5.0  # averaging time of lambda (median per-pixel variance, thesis 3.3)
    noise_cells: 8192         # cells sampled per frame (rotating) for that median
    bin_time_constant_s: 10.0 # averaging time of the noise of each bearing bin's psi bins (the weights)
    bin_prior_frames: 30.0    # a young bin's noise is shrunk toward the typical bin's with this weight
    calibration_time_constant_s: 30.0  # averaging time of each bearing bin's null scale (x/std)^2
    warmup_frames: 5          # profiles invalid for the first 5 frames, until every noise estimate exists; they
                              # settle during the detector's own warm-up (warmup_s), which learns from them
                              # (cornercam.py: 30 frames delayed the detector by 1 s, for fewer in-time alerts)
    gain_tolerance: 0.01      # recompute the gain when the bin weights move by 1% (L1)
    min_pixels: 2000          # fewer usable pixels: invalid profile (the detector says UNAVAILABLE)
    min_psi_coverage: 0.5     # fewer psi bins with pixels (share): invalid profile, their bearings unseen
    calibrate: true           # scale std by each bin's null scale measured on the data
