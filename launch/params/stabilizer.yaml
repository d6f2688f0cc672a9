# stabilizer: camera frame -> ground patch + per-frame image-to-ground homography
# (vehicle_nlos/stabilize.py explains the method and the measurements behind the choices).
# The values equal StabConfig's defaults and geometry.Region's (a test checks it).
# Units: px are full-resolution pixels unless "processing px" is said; m are metres.
stabilizer:
  ros__parameters:
    # first frame's homography: image_to_ground (9 floats) wins; otherwise the drive's
    # corner.image_to_ground (the launch files pass `drive`)
    drive: ""
    image_to_ground: []
    image_size: []            # [width, height] image_to_ground is for ([] = not checked; calibrate --params writes it)
    # observation region (geometry.Region): quarter annulus around the corner
    rho_min: 0.3
    rho_max: 3.0
    # sample through square texels fixed on the floor, warped from each frame (bilinear), instead of binning
    # image pixels by their centres (vehicle_nlos/ground_raster.py): on a moving camera the pixel grid slides over
    # the floor texture and the cells' means jump with it (moving_empty: residual per 2-deg psi group 0.48 -> 0.20
    # grey at 1 cm texels), and every cell, however small, gets a value. The texel is the finest pixel footprint
    # on the region at the first homography (9 mm parked at 640x360, 6 mm at 960x540), at most this: a moving
    # camera's footprint shrinks as it nears the corner. Against binning pixels (0), with corner_inference's
    # 5-frame warm-up and detector.rate_sigma 2: bench/detection 4/15 in time (1/15), bearing error median 2.1 deg
    # (2.6); bench/detection_starts
    # 16/60 (6/60), 40/40 clean (40/40); 16 scenarios rendered at 960x540 8/24 (8/24), 40/40 (38/40);
    # --reseed 1000/2000/3000 3/45 (4/45), 29/30 (30/30). At most 1 cm instead: 13/60, 7/45, and 960x540
    # 36/40 clean (moving_walking_away, as the car passes the corner). Cost: a new homography's texels are placed in the
    # tracker process (~1.5 ms for the 140k texels of 7 mm, ~3 ms for the 185k of a 1280x720 camera's 6 mm);
    # bench/throughput's 960x540 replay runs at about the rate of binning pixels or of 1 cm texels (interleaved
    # runs, a slow phase of the machine: 95 / 100 frames/s against 96 / 103 and 90 / 109)
    sample_raster_m: 0.007  # 0: bin pixels
    # binning pixels, sample the region in 2x2 pixel blocks (4x4 ...) while the image is wider than this
    # (geometry.py, "Pixel blocks"): the maps a vibrating or moving camera makes each frame cost a quarter
    # (960x540 replay 58 -> 74 frames/s), but the 960x540 renders' step SNR at the true bearing falls by 10-18%
    sample_max_width: 0     # 0: pixel by pixel
    # track, and make the ground maps (pixels or texels) of each new homography, in a child process
    # (vehicle_nlos/stabilize_process.py): launch/replay.launch.yaml sets it, so the deterministic
    # executor's lookahead tracks frame k+1 there while frame k goes through the graph (same outputs);
    # live it would only add a round trip per frame
    tracker_process: false

    # --- tracking ---
    scale: 1.0              # full resolution: 0.5 drifts more on the 640x360 moving sim drives (bench/stabilize.py) ...
    max_width: 640          # ... halved while wider than 640 px: the moving scenarios rendered at 960x540 track
                            # better at half size (corner p95 1.60 -> 1.15 px, ground 1.03 -> 0.70 cm; 0: no limit)
    tracker: klt            # Lucas-Kanade from the pre-warped keyframe; orb matching measured 5-40x worse
    method: magsac          # cv2.USAC_MAGSAC or ransac: mixed on the sim drives, see stabilize.py
    ransac_thresh_px: 1.5   # inlier threshold (MAGSAC: max sigma), processing px; features are tracked to ~0.3 px
    max_features: 720       # features per keyframe (~400 in view): the keyframe chain's random walk shrinks with
                            # the fit error (8 moving drives x 3 starts, median corner: 240 -> 1.06 px, 720 -> 0.71)
    grid: [8, 6]            # buckets (columns, rows): each gets max_features/48 features, so they cover the view
    quality_level: 0.005    # low: the floor is faint texture; KLT needs texture, not perfect corners
    min_distance_px: 8.0    # between features, processing px
    win_size: 15            # KLT window, processing px
    pyr_levels: 3           # coarse pass pyramid (on the half-size image): absorbs jolts of ~60 px
    coarse_features: 48     # features in the coarse pass (a cheap first estimate)
    fine_levels: 0          # fine pass pyramid (0-3): it starts from the coarse estimate, within a few px (at
                            # least one level while re-acquiring)
    retrack_px: 4.0         # fine pass moved the estimate this far from its start: repeat it once
    predict_velocity: true  # start the fine pass from the last frame-to-frame motion applied again (constant
                            # velocity); the coarse pass runs only when that fails or lands > predict_max_px away
    predict_max_px: 6.0     # (the 0-level fine pass converges from about half its 15 px window)
    predict_retry_frames: 15 # after a failed prediction (a jolt; vibration breaks constant velocity on every
                            # frame) 15 tracked frames go straight to the coarse pass: no wasted fine pass
    predict_refine: true    # a failed prediction: the fine pass once more from where it landed, kept if it stays
                            # within retrack_px (a reversal, a jolt: 10 -> 6.5 ms on such frames, as accurate)
    # --- keyframes (drift) ---
    kf_min_fraction: 0.6    # features below 60% of the keyframe's initial count: top up from its candidates in
                            # view, and only if that fails make a new keyframe (each new keyframe adds its error)
    kf_max_deform: 0.5      # re-key when the view has stretched 50% since the keyframe (pre-warped KLT copes)
    # --- the corner as a landmark (vehicle_nlos/corner_anchor.py): bounds the keyframe chain's drift ---
    corner_anchor: true     # while the image moves, measure the corner pixel on the wall base and the vertical
                            # edge; each new keyframe is shifted on the ground by a Kalman filter's estimate of
                            # the chain's offset from it (8 moving drives x 6 starts: corner median / p95
                            # 0.59 / 2.38 -> 0.37 / 1.41 px, ground 1.69 -> 1.31 cm; parked: never engaged)
    anchor_search_px: 4     # edges searched +-4 px around the predicted corner ...
    anchor_acquire_px: 12   # ... +-12 px until the corner is first found (the drive's calibration error)
    anchor_length_px: 60.0  # px of each edge fitted, from the corner
    anchor_max_wall_deg: 5.0 # a fitted wall base must run within 5 deg of the ground's -Y axis (the visible face)
    anchor_drift_m: 0.003   # filter model: the chain's random step per keyframe, 3 mm on the ground ...
    anchor_drift_px: 0.065  # ... plus 0.065 px at the corner (measured on the sim drives: 3-8 mm across the
                            # view, 0.1 px along a distant corner's depth)
    anchor_noise_px: 0.2    # one corner measurement's error (sim: 0.2-0.3 px rms; its edges are not anti-aliased)
                            # (0.05 / 0.3, the first choice, gave corner p95 1.73 / 1.72 px on two samples of
                            # start frames, against 1.41 / 1.56 px; ground 1.25 / 1.38 cm against 1.31 / 1.38)
    anchor_bias_px: 0.1     # ... of which this much is a constant offset that averaging does not remove
    anchor_min_samples: 3   # a keyframe is re-anchored once its frames gave 3 corner measurements
    anchor_recentre_m: 0.03 # the corner measured to 3 cm (a moving car's first keyframe; later if it starts far
                            # away): the published frame moves onto it, once
    # --- where features may be (points off the ground plane break a homography) ---
    max_range_m: 25.0       # ground within 25 m of the corner; beyond, pixels are metres long and texture smears
    mask_margin_px: 4.0     # features keep >= 4 px from the ground's edge (wall base, horizon)
    mask_margin_moving_px: 12.0 # ... and >= 12 px while the image moves: the KLT windows stay off the wall's
                            # parallax (moving drives 0.78 -> 0.62 px; a parked car keeps 4 px, bit-identical)
    mask_bottom_px: 0       # rows hidden by the vehicle's bonnet
    # --- failure detection: the output is invalid (LOST) until it re-acquires ---
    min_features: 30        # fewer features tracked
    min_inliers: 20         # fewer homography inliers
    min_inlier_ratio: 0.35  # inliers / tracked below this
    max_jump: 0.06          # the corner moved more than 6% of the image width per frame (a vibrating car at
                            # 3 m/s moves it <2%): implausible; the allowance grows with the frames since the
                            # last valid one, so a real bump is accepted again within a few frames
    max_scale_step: 0.08    # ground scale at the corner changed more than 8% per frame (1-3 m/s: <3%)
    max_gap_frames: 60      # cap on that growth (2 s)
    black_max_mean: 8.0     # mean grey <= 8: black frame
    flat_min_std: 2.0       # grey std < 2: flat (lens covered, blank frame)
    max_duplicate_run: 2    # a codec may repeat a frame of a still scene; more than 2 in a row: frozen camera
    blur_ratio: 0.8         # x or y sharpness under 80% of its running level: blurred (a 5-7 px smear;
                            # frame-to-frame sharpness varies by ~1%)
    sharpness_alpha: 0.05   # running sharpness level follows the scene over ~20 frames
    reacquire_orb: true     # after a loss, ORB matching against the keyframe when KLT cannot re-acquire
    orb_features: 800
    # --- parked vehicle ---
    static_max_motion_px: 0.15  # a thumbnail (1/4 size) moved less than 0.15 px (full-res, affine fit) from the
                                # last tracked frame: STATIC, that frame's H is repeated and nothing is tracked
    static_check_max_px: 0.3    # the check runs only while the last tracked frame moved less than 0.3 px (a car that
                                # shakes more does not pay the ~0.8 ms of setting it up on every tracked frame)
    coarse_skip_max_px: 2.0     # last tracked frame moved less than 2 px: its estimate is as close as the coarse pass
                                # would get, so the coarse pass is skipped, and only still_features are tracked
    still_features: 240         # (a standing car keeps its keyframe: no keyframe chain whose random walk more
                                # features would shrink)
