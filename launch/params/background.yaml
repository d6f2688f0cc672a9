# background: ground patch -> residual (vehicle_nlos/background.py explains the average, the warm-up and the
# reset). The values equal GroundBackground's defaults (a test checks it). Units: seconds, frames, fractions.
background:
  ros__parameters:
    time_constant_s: 2.0      # EMA time constant (thesis 4.1.1); a walking person sweeps ~30 deg of bearing
                              # in 2 s, so the average keeps up with the floor but not with the person
    warmup_frames: 15         # a ground cell is used after 15 observations (0.5 s): its running-mean background
                              # then adds <= 1/15 to the residual variance
    jump_fraction: 0.05       # the global gain changing by 5% from one frame to the next (50x a person's signal;
                              # a cloud is a fraction of a percent a frame) resets the background
    max_gain_change: 0.25     # ... and so does |global gain - 1| above 25% (the light has changed that much
                              # since the background was learnt)
    min_warm_fraction: 0.5    # the residual is invalid while under half the observed pixels are warmed up
    gain_compensation: true   # residual = frame - gain * background: slow exposure/cloud changes cancel
    motion_compensation: false # regress out the residual sub-pixel camera vibration leaves on the floor texture
                              # (8 first-order homography fields x the background's gradient; module doc): the
                              # step statistic's null spread falls ~1.5x on the parked sim drives, but end to end
                              # the detector gained no lead and one negative drive alerted, so it is off
    motion_sigma_cells: 1.0   # scale of the background's gradient for that fit (Gaussian, cells)
