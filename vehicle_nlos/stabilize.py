"""Ground-plane stabilisation: the image-to-ground homography of every frame.

A camera on a moving vehicle sees the corner's floor slide through the image
(thesis 4.1.1). The drive gives the homography ``H0`` of the first frame only;
this module tracks the ground plane and returns, per frame, ``H_t`` (pixel of
frame t -> corner-frame ground, metres) with a quality record and ``valid``.

Method (alternatives measured by ``bench/stabilize.py`` on the moving sim drives
and by ``tests/test_stabilize.py`` on exact synthetic warps):

- **Keyframe tracking, pre-warped.** Features live on a keyframe and are
  tracked *from the keyframe* to every later frame, never chained frame to
  frame, so the error does not random-walk with the frame count. Two passes:
  a coarse pass (a subset of ``coarse_features`` on the half-size images, full
  KLT pyramid, started from the previous estimate) absorbs the jolt of
  vibration; the fine pass warps the keyframe by that estimate
  (``cv2.warpPerspective``) and runs ``cv2.calcOpticalFlowPyrLK`` between the
  warped keyframe and the frame. What is left is a small translation, which is
  what KLT's translational window measures well even when the view has
  stretched a lot since the keyframe (pre-warping took the synthetic median
  corner error from 0.9 to 0.09 px). The keyframe is matched to the frame's
  mean brightness first (clouds, auto-exposure: 0.56 -> 0.11 px on
  ``parked_clouds_approach``). The fine pass needs no pyramid (``fine_levels``
  0: the pre-warp leaves a few px at most; one level when re-acquiring, where
  the prediction is ORB's) and works in the box around the features only (the
  top of the frame is sky and wall); its result differs from a whole-frame pass
  by < 0.004 px. It is repeated once from its own result when that moved more
  than ``retrack_px``. (The coarse pass's RANSAC is ~0.7 ms of a 960x540 frame;
  ``cv2.USAC_MAGSAC`` there was 4x cheaper and as accurate, but its estimates,
  within 0.07 px of RANSAC's on a parked drive, turned
  ``parked_heavy_compression_empty`` into a false alert in ``bench/detection.py``:
  the detector reacts to such differences, so it was not taken.)
- **Constant-velocity prediction** (``predict_velocity``). A driving car's
  frame-to-frame motion changes little, so the last one applied again predicts
  the next view better than the coarse pass does (moving sim drives: median
  1.8-2.6 px from the final estimate against 2.5-4.7 px, whose long tail also
  forced the repeat of the fine pass on 35-50% of frames). The fine pass starts
  from it and the coarse pass is skipped, unless it fails or lands more than
  ``predict_max_px`` away (a jolt, a reversal): then the fine pass is repeated
  once from where it landed (``predict_refine``), which is kept if it stays
  within ``retrack_px``, and otherwise the coarse pass runs as before; after
  such a failure ``predict_retry_frames`` frames go straight to the coarse pass
  (vibration breaks constant velocity on nearly every frame). Measured over the
  8 moving drives x 6 start frames: corner median / p95 0.69 / 2.93 -> 0.63 /
  2.65 px, ground 2.00 -> 1.87 cm, with 26% less stabiliser CPU. The repeat
  instead of the coarse pass: 0.630 / 2.648 / 1.867 -> 0.631 / 2.690 / 1.852
  (noise), and the slowest frames of the bench video, at its ping-pong's
  turns, 10 -> 6.5 ms (p99 of ``update``).
- **Keyframes bound drift.** Each new keyframe passes its own error on. So
  when features leave the view the keyframe is *kept* and topped up from its
  own candidate corners that are in view now; a new keyframe is made only when
  too few remain (``kf_min_fraction`` of its initial count) or the view has
  stretched by ``kf_max_deform``. Re-keying on every loss of features, as
  first written, drifted ~5x more on the sim drives.
- **Many features.** The chain of keyframes is a random walk whose step is the
  fit error of G when a keyframe is made (~0.1 px with ~150 features on the sim
  drives, whose features are 2-3x noisier than on the synthetic scene), so
  ``max_features`` matters: geometric mean over the 8 moving sim drives x 3 start
  frames of the median / p95 corner error and the median ground error, for
  240 / 480 / 720 / 960 features: 1.06 / 0.89 / 0.71 / 0.69 px, 4.1 / 3.7 / 2.9 /
  2.7 px, 2.6 / 2.1 / 1.9 / 1.9 cm. 720 is the default (~400 in view).
- **The corner as a landmark** (``corner_anchor``). The chain's
  random walk cannot be bounded by the features, which leave the view, but the
  corner stays in it: `corner_anchor.measure_corner` finds its pixel on the wall
  base and the vertical edge on every tracked frame while the image moves, and at
  each new keyframe `corner_anchor.AnchorFilter` (a Kalman filter of the corner's
  ground position under the calibration, the chain's offset from it and the
  measurement's constant bias) shifts the new keyframe on the ground by the
  offset it estimates. The corner's ground position is only as well known as the
  first, distant measurements make it (a pixel is ~70 cm of depth at 20 m): the
  filter weighs them with the homography's Jacobian there. Measured over the 8
  moving drives x 6 start frames (0, 7, ... 35): corner median / p95 0.59 / 2.38
  -> 0.37 / 1.41 px, ground 1.69 -> 1.31 cm (from starts 2, 9, ... 37, a second
  sample: 0.39 / 1.56 px, 1.38 cm). The filter's noise figures are within what was
  measured: 0.2 px a measurement (0.2-0.3 px rms against the truth) and 0.065 px
  of depth drift a keyframe (~0.1 px); the first choice, 0.3 and 0.05, gave 0.41 /
  1.73 px, 1.25 cm and 0.41 / 1.72 px, 1.38 cm on the two samples. It costs ~0.7 ms
  a moving frame, in `maintain` (off the frame's path to CAN). A measured wall base
  that does not run along the ground's -Y axis (``anchor_max_wall_deg``) is
  dropped, and the filter refuses a keyframe whose corner is 3.7 sigma from its
  own: on ``tests/test_stabilize.py``'s synthetic
  scene, whose textured wall is as bright as the floor, the search locks onto a
  point 2.4 m off, and the output stays exactly the unanchored one (2.7 px off
  before those checks). A parked car never engages it (its image does not move): those
  outputs are unchanged. (Before the simulator's near-wall fix of 2026-12-17 it
  was off: the moving drives then had a near-wall artefact as the car passed the
  corner, which the anchored realisations turned into false alerts on 2 of 16
  moving negative runs; with the fix, 16 of 16 are clean with it.)
- **The frame moved onto the measured corner** (``anchor_recentre_m``, `_recentre`).
  The filter's corner, under the drive's calibration, is the calibration's error
  at the corner: the sim's 2 cm of camera height puts the true corner 11-72 cm
  from the origin on the committed moving drives (1.8 m on the two vibrating ones,
  whose calibration caught a pitch), a constant offset on the ground that grows to tens
  of pixels as the car nears the corner. Once the corner's position in the
  keyframe chain's frame is known to 3 cm, the published frame moves onto it,
  once, and the background starts over (`StabQuality.frame`). On 5 of the 8
  committed moving drives the first keyframe's measurements know it that well
  (~0.5 s); the other 3 start 16-21 m away, where a pixel is 50-70 cm of depth,
  and get there at 2.0-3.0 s (moving_fast_approach: 72 cm off until then, 30 px
  at the corner by the end). Over the 8 drives x 6 start frames
  (``bench/stabilize.py``, against the truth moved onto the true corner): 0.37 /
  1.56 px, ground 1.48 cm never moved; 0.30 / 1.19 px, 1.35 cm moved on the first
  keyframe only; 0.25 / 0.97 px, 1.25 cm moved later too (start frames 1, 5, ...
  19: 0.30 / 1.17 px, 1.30 cm -> 0.26 / 1.05 px, 1.34 cm: the corner gains, the
  ground, which the far frames before the move dominate, does not); the corner
  found is 0.4-5 cm from the truth (the late ones measured at 10-25 cm of depth
  a pixel). The late move restarts the background while the region is still
  small: those 3 drives say CLEAR 0.4-0.9 s later or 0.1 s earlier
  (moving_fast_approach 4.53 -> 4.97 s, moving_vibration_empty 4.23 -> 5.10,
  moving_empty 4.67 -> 4.60), and no alert changes on them. Of the 32 moving
  drives rendered with new seeds (``bench/detection.py --reseed`` 1000-4000) one
  changes: moving_vibration_approach_seed1124, UNAVAILABLE 66% -> 44% of the
  time, says APPROACHING 1.17 s after emergence, 63 deg from the person. The end-of-drive false
  alarm of moving_walking_away at 960x540 through 1 cm texels came from that
  offset and is gone with it; the committed drives' detection figures are
  unchanged. A corner whose vertical edge does not point at the camera's vertical
  vanishing point is not moved onto (the synthetic scene's: 43 deg).
- **One run is one sample.** A change that moves an estimate by 1e-4 px can move
  a keyframe by a frame, and then the chain is another realisation of the same
  random walk: one drive's p95 varies 2-3x between start frames 0, 7 and 14. The
  single-run figures below are therefore indicative only; compare settings over
  several start frames (``bench/stabilize.py`` prints the default's spread).
- **KLT vs ORB.** Descriptor matching (``tracker="orb"``) was measured 5-20x
  less accurate (keypoints are not sub-pixel) and slower; ORB is kept for
  re-acquisition after a loss, where its search range matters.
- **MAGSAC vs RANSAC** (``method``): mixed on the re-rendered moving sim drives
  (median corner error MAGSAC/RANSAC: moving_approach 0.19/1.66 px, standing
  0.28/0.44, empty 2.8/3.8; but fast 4.8/2.8, slow_bright 0.85/0.50, vibration
  1.6/0.9). MAGSAC is the default: it wins on the drive closest to the corner
  and its threshold is a bound on sigma rather than a tuned cut.
- **Scale** 0.5 vs 1: full resolution is better on most moving drives
  (moving_approach 0.19 vs 0.83 px) but half resolution on the noisiest ones
  (parked cheap camera, slow_bright); full resolution is the default.
- **Features only on the ground.** With the current ``H_t``, image points whose
  ground projection is behind the camera (sky, beyond the horizon), inside the
  building quadrant ``X<0, Y<0`` (the wall: a ray that meets the wall would meet
  the ground behind it), farther than ``max_range_m`` from the corner or in the
  bottom ``mask_bottom_px`` rows (the vehicle's bonnet) are masked: points off
  the plane break a homography. Features keep ``mask_margin_px`` from the edge
  of that mask (at least one step of its 4 px grid). A KLT window that reaches
  over the wall base mixes the wall's parallax into the feature's motion: on
  ``moving_fast_approach`` (3 m/s) every keyframe hop then adds ~0.1 px of the
  same sign and the corner drifts to 14 px. A 12 px margin cuts that drive's
  median corner error 4.1 -> 2.4 px and the geometric mean over the 8 moving
  drives x 3 start frames 0.78 -> 0.62 px (p95 2.94 -> 2.40 px, ground 1.90 ->
  1.77 cm), but the drives that end near the corner lose the features next to
  it (moving_standing 0.43 -> 0.66 px, moving_approach 0.27 -> 0.43 px) and
  the detector's negatives moved (``parked_heavy_compression_empty`` alerted in
  ``bench/detection.py``), so the default stays at the minimum, 4 px. The bias
  is parallax, which needs the camera to move: ``mask_margin_moving_px`` 12
  applies the wide margin only while the image moves (parked drives stay
  bit-identical) and keeps the near-corner features once the car stops:
  0.62 / 2.44 px, 1.77 cm, with moving_standing 0.43 and moving_approach
  0.31 px: the default. (It first raised a false APPROACHING on
  ``moving_walking_away``: a noise track that coasted over a gap, whose bearing
  rate the detector then over-trusted; fixed there.) Detections are bucketed on
  a ``grid`` so they cover the image.
- **Robust estimate.** ``cv2.findHomography`` composed onto the keyframe's
  homography: ``H_t = H_key @ inv(G)``, ``G`` mapping keyframe to frame pixels.
- **Downscaling.** Tracking can run on an image downscaled by ``scale``, halved
  again while wider than ``max_width`` (640 px); homographies are converted back
  exactly (pixel centres: ``x' = s (x + 0.5) - 0.5``), so every output is in
  full-resolution pixels. The sim's moving drives rendered natively at 960x540
  (8 drives x 6 starts) track better downscaled: corner median / p95 0.37 / 1.60
  px, ground 1.03 cm at full size, 0.34 / 1.31 px, 0.79 cm at 640 px wide, 0.33 /
  1.15 px, 0.70 cm at half size (480); the committed 640x360 drives track best at
  full size (at 480 px: 0.40 / 1.48 px, 1.45 cm against 0.37 / 1.41 px, 1.31 cm).
  Halving, not an arbitrary width, because the half image is made anyway and an
  area resize by a non-integer factor costs more than the smaller image saves.
- **Failure is detected, not hidden.** A frame is invalid (state LOST) when it is
  black or flat, frozen (more than ``max_duplicate_run`` identical frames in a
  row), blurred (x or y sharpness per grey level of the frame below ``blur_ratio``
  of its running level: a global gain, an exposure step, scales the gradients
  with the mean and is not blur, which it was for ever after), has too few
  tracked features or inliers, gives a degenerate homography, or implies a jump
  of the corner pixel or of the ground scale no vehicle can make (``max_jump`` of
  the image width, ``max_scale_step``, per frame elapsed). The keyframe and the
  last good estimate are kept; every later frame tries to re-acquire against
  that keyframe (KLT from the last frame-to-frame motion carried on over the
  frames lost, a driving car having driven on; then from the last good estimate,
  the car stopped; then ORB matching), and the output turns valid again by
  itself. A valid output always has a homography that fits the frame's own
  features. The motion is carried on at ``COAST_FACTORS`` of its speed in turn.
  Not yet good enough: a moving car blind for more than ~0.7-1 s
  (moving_fast_approach 20 black frames are found again, 30 are not;
  moving_approach 25, not 35) stays lost, as ORB finds no matches on the sim's
  faint floor texture.
- **Parked vehicle.** While the last tracked frame moved less than
  ``static_check_max_px``, each frame's quarter-size thumbnail is compared with
  the last tracked frame's by one Gauss-Newton step of an affine motion fit
  (`_StillnessCheck`, ~0.1 ms). If its corners moved less than
  ``static_max_motion_px`` the image has not moved: the last tracked ``H`` is
  returned unchanged with state STATIC (the ground sampler's map cache then
  hits) and nothing is tracked. Comparing with the last *tracked* frame, not the
  previous one, bounds the error by the threshold and lets a slow creep add up
  until it is tracked. Otherwise, while the last tracked frame moved less than
  ``coarse_skip_max_px``, the coarse pass is skipped (the last estimate is as
  close as it would get) and only ``still_features`` of the keyframe's features
  are tracked (a standing car keeps its keyframe: no chain to feed). The sim's parked drives shake by
  0.2-0.5 px (idle vibration), which is motion: a threshold of 0.3 or 0.5 px
  made ~40-70% of their frames STATIC with a corner error still ~0.1 px, but the
  unstabilised shake then reached the ground patch and ``parked_standing``
  raised a false APPROACHING; at 0.15 px only a still image is STATIC. (KLT
  straight from the un-warped keyframe when nearly still was as accurate,
  0.05 px, but also made ``parked_standing`` alert: the pre-warp stays.)
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, fields

import cv2
import numpy as np
from scipy.linalg import fractional_matrix_power

from vehicle_nlos import msgs
from vehicle_nlos.corner_anchor import (AnchorFilter, ground_jacobian, jacobian_entries, measure_corner,
                                        vertical_direction)
from vehicle_nlos.errors import GeometryError, ParameterError
from vehicle_nlos.geometry import block_for, is_singular
from vehicle_nlos.stats import median

StabState = msgs.StabState

_METHODS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}
# after a loss, KLT starts from the last frame-to-frame motion carried over the frames lost times these, in turn:
# black gaps found again with 1 alone / with these (/work/scratch/s31/stab/repro_recovery.py): moving_fast_approach
# 10 frames / 20 (not 30), moving_standing not 30 / 30, moving_approach 25 / 25 (not 35)
COAST_FACTORS = (1.0, 0.8, 1.25, 0.6, 1.5)
# corner measurements kept between keyframes (the newest): a shaking standing car measures one a frame and
# makes no keyframe, and each frame averages them (20 s at 30 fps; the committed drives never hold as many)
ANCHOR_MAX_OBS = 600
RECENTRE_MAX_VERTICAL_DEG = 5.0  # a corner's vertical edge this far from the camera's vertical: not re-centred on


@dataclass(frozen=True, slots=True)
class StabConfig:
    """Every threshold of the stabiliser (documented again in launch/params/stabilizer.yaml)."""

    scale: float = 1.0  # processing scale (1 = full resolution, 0.5 = half) ...
    max_width: int = 640  # ... halved while wider than this (px; 0: no limit): 960x540 is tracked at 480x270
    tracker: str = "klt"  # "klt" (pyramidal Lucas-Kanade) or "orb" (descriptor matching)
    method: str = "magsac"  # robust homography estimator: "magsac" or "ransac"
    ransac_thresh_px: float = 1.5  # inlier threshold (MAGSAC: max sigma), processing px
    max_features: int = 720  # features per keyframe
    grid: tuple[int, int] = (8, 6)  # detection buckets (columns, rows) over the image
    quality_level: float = 0.005  # goodFeaturesToTrack relative corner quality
    min_distance_px: float = 8.0  # minimum distance between detections, processing px
    win_size: int = 15  # KLT window (processing px)
    pyr_levels: int = 3  # KLT pyramid levels above the base (coarse pass)
    coarse_features: int = 48  # features of the coarse pass (full pyramid, no pre-warp)
    fine_levels: int = 0  # pyramid levels of the fine pass (after the pre-warp)
    retrack_px: float = 4.0  # estimate this far (full-res px) from the prediction: track once more from it
    min_features: int = 30  # fewer tracked features -> LOST
    min_inliers: int = 20  # fewer homography inliers -> LOST
    min_inlier_ratio: float = 0.35  # inliers / tracked below this -> LOST
    kf_min_fraction: float = 0.6  # top up (then if need be re-key) below this fraction of the keyframe's features
    kf_max_deform: float = 0.5  # new keyframe when G's local scale/shear departs from 1 by this
    max_range_m: float = 25.0  # features only on ground within this distance of the corner
    mask_margin_px: float = 4.0  # features keep at least this far (processing px) from the edge of the ground
    mask_margin_moving_px: float = 12.0  # ... while the image moves (>= coarse_skip_max_px a frame); 0 = the same
    mask_bottom_px: int = 0  # image rows hidden by the vehicle (bonnet), full-res px
    max_jump: float = 0.06  # max corner-pixel motion per frame, as a fraction of the image width
    max_scale_step: float = 0.08  # max relative change of ground scale at the corner per frame
    max_gap_frames: int = 60  # cap on the frames-elapsed multiplier of the two limits above
    black_max_mean: float = 8.0  # mean grey level at or below this: black frame
    flat_min_std: float = 2.0  # grey-level std below this: flat (covered lens, blank frame)
    max_duplicate_run: int = 2  # identical frames tolerated in a row (codec skip frames)
    blur_ratio: float = 0.8  # x or y sharpness below this fraction of its running level: blurred
    sharpness_alpha: float = 0.05  # EMA weight of the running sharpness level
    static_max_motion_px: float = 0.15  # thumbnail motion since the last tracked frame below this (full-res px): STATIC
    static_check_max_px: float = 0.3  # stillness checked only while the last tracked frame moved less than this
    coarse_skip_max_px: float = 2.0  # last tracked frame moved less than this: no coarse pass, still_features only
    reacquire_orb: bool = True  # after a loss, also try ORB matching against the keyframe
    orb_features: int = 800  # ORB keypoints for re-acquisition / the ORB tracker
    still_features: int = 240  # features tracked while nearly still (the keyframe stays: fewer suffice)
    predict_velocity: bool = True  # fine pass first from the constant-velocity prediction
    predict_max_px: float = 6.0  # ... kept if it lands within this (full-res px) of it, else the coarse pass
    predict_retry_frames: int = 15  # after a prediction failed (jolts, vibration), this many frames without one
    predict_refine: bool = True  # a failed prediction's fine estimate is tracked from once more before the coarse pass
    corner_anchor: bool = True  # measure the corner on its edges while moving; re-anchor each new keyframe on it
    anchor_search_px: int = 4  # edge search either side of the predicted corner (full-res px) ...
    anchor_acquire_px: int = 12  # ... and before the corner has been found (the drive's calibration error)
    anchor_length_px: float = 60.0  # length of each edge used (full-res px)
    anchor_max_wall_deg: float = 5.0  # the fitted wall base must run within this of the ground's -Y axis
    anchor_drift_m: float = 0.003  # the keyframe chain's random step per keyframe: on the ground (m) ...
    anchor_drift_px: float = 0.065  # ... plus at the corner's pixel (px: the depth of a distant corner), for the filter
    anchor_noise_px: float = 0.2  # error of one corner measurement (px): edges quantised to the pixel grid
    anchor_bias_px: float = 0.1  # ... and its constant part, which averaging over frames does not remove (px)
    anchor_min_samples: int = 3  # corner measurements a keyframe's frames need before it is corrected
    anchor_recentre_m: float = 0.03  # the corner known this well in the chain's frame (m): frame moved to it (0: no)

    def __post_init__(self) -> None:
        if not 0.1 <= self.scale <= 1.0:
            raise ParameterError("out of range", key="scale", expected="0.1..1.0")
        if not (self.max_width == 0 or self.max_width >= 64):
            raise ParameterError(f"{self.max_width!r} out of range", key="max_width",
                                 expected="0 (no limit) or >= 64 px")
        if self.tracker not in ("klt", "orb"):
            raise ParameterError(f"unknown tracker {self.tracker!r}", key="tracker", expected="klt or orb")
        if self.method not in _METHODS:
            raise ParameterError(f"unknown method {self.method!r}", key="method", expected="magsac or ransac")
        if self.min_inliers < 8 or self.min_features < self.min_inliers:
            raise ParameterError("min_inliers must be >= 8 and <= min_features", key="min_inliers")
        acquire = f"1..anchor_acquire_px ({self.anchor_acquire_px})"
        anchor_ranges = {"anchor_search_px": (1, self.anchor_acquire_px, acquire),
                         "anchor_length_px": (10, math.inf, ">= 10 px"), "anchor_max_wall_deg": (0, 90, "0..90 deg"),
                         "anchor_min_samples": (1, math.inf, ">= 1"), "anchor_recentre_m": (0, 1, "0..1 m"),
                         "anchor_drift_m": (0, math.inf, ">= 0 m"), "anchor_drift_px": (0, math.inf, ">= 0 px"),
                         "anchor_noise_px": (1e-6, math.inf, "> 0 px"), "anchor_bias_px": (0, math.inf, ">= 0 px")}
        for name, (lo, hi, expected) in anchor_ranges.items():
            if not lo <= getattr(self, name) <= hi:
                raise ParameterError(f"{getattr(self, name)!r} out of range", key=name, expected=expected)

    @classmethod
    def from_params(cls, params: dict) -> "StabConfig":
        """Build from a parameter mapping, ignoring keys that are not stabiliser settings."""
        names = {f.name for f in fields(cls)}
        kw = {k: v for k, v in params.items() if k in names}
        if "grid" in kw:
            kw["grid"] = tuple(int(g) for g in kw["grid"])
        return cls(**kw)


@dataclass(slots=True)
class StabResult:
    """One frame's homography (full-resolution pixels -> ground metres) and how far to trust it."""

    H: np.ndarray
    quality: msgs.StabQuality
    valid: bool
    reason: str = ""  # why the frame is invalid ("" when valid)


@dataclass(slots=True)
class _Keyframe:
    image: np.ndarray  # processing-scale grey image
    small: np.ndarray  # its half-size copy (coarse pass)
    pts: np.ndarray  # (N, 1, 2) float32 active feature positions, processing px
    H: np.ndarray  # image-to-ground of this keyframe, processing px
    cands: np.ndarray  # (M, 2) candidate features (best first), processing px
    used: np.ndarray  # (M,) bool: candidate already taken (active, lost or rejected)
    n0: int = 0  # active features when the keyframe was made
    orb: tuple | None = None  # (keypoint positions (N,2), descriptors), computed lazily


def _proj(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a homography to (N, 2) points."""
    p = pts @ H[:2, :2].T + H[:2, 2]
    w = pts @ H[2, :2] + H[2, 2]
    return p / w[:, None]


def _pixel_scale(dst: tuple[int, int], src: tuple[int, int]) -> np.ndarray:
    """Pixel map of an area resize from shape src to dst: centres map as s (x + 0.5) - 0.5."""
    sy, sx = dst[0] / src[0], dst[1] / src[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def _match_gain(ref: np.ndarray, img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``ref`` scaled to the brightness of ``img`` around the ground features ``pts`` (N, 2).

    KLT assumes constant brightness; clouds or auto-exposure change the gain between
    the keyframe and the frame, which biases it. The gain is the median over the
    features of the ratio of 7x7 patch sums: the features are on the floor, and the
    median ignores the few on a passer-by. (A whole-image mean ratio was measured to
    hurt a moving camera: off-plane wall and sky warp wrongly and skew it.)
    """
    h, w = img.shape
    c = np.clip(np.rint(pts).astype(np.intp), 3, [w - 4, h - 4])
    centre = c[:, 1] * w + c[:, 0]  # flat indices: one gather per image instead of a 2-D fancy index
    d = np.arange(-3, 4)
    idx = centre[:, None] + (d[:, None] * w + d).ravel()
    num = img.ravel().take(idx).sum(axis=1, dtype=np.float64)  # integer sums: exact in any order
    den = ref.ravel().take(idx).sum(axis=1, dtype=np.float64)
    ok = (den > 0) & (ref.ravel().take(centre) > 0)
    gain = median(num[ok] / den[ok]) if ok.sum() >= 8 else 1.0
    return ref if abs(gain - 1.0) < 0.002 else cv2.convertScaleAbs(ref, alpha=gain)


class _StillnessCheck:
    """How far a thumbnail has moved from a reference thumbnail: one Gauss-Newton step of an affine fit.

    For sub-pixel motion, ``img - ref`` is ``-grad(ref) . d(x)`` with ``d`` affine in the pixel
    position (vibration is a shift, a small rotation and a small scale). The normal equations of
    that least-squares fit are made once per reference, so a check is one (6 x N) product: about
    0.1 ms on a 240x135 thumbnail. Returned is the largest displacement of the thumbnail's
    corners in thumbnail pixels: valid for motion well under one thumbnail pixel, and large
    (or meaningless, which the caller treats as "moved") beyond.
    """

    def __init__(self, ref: np.ndarray, coords: tuple[np.ndarray, np.ndarray]) -> None:
        """``coords``: `_StillnessCheck.coords` of the thumbnail's shape (made once per stabiliser)."""
        h, w = ref.shape
        f = ref.astype(np.float32)
        gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)[1:-1, 1:-1].ravel()
        gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)[1:-1, 1:-1].ravel()
        xx, yy = coords
        self.J = np.stack([gx, gx * xx, gx * yy, gy, gy * xx, gy * yy])  # (6, N)
        A = (self.J @ self.J.T).astype(np.float64)
        self.Ainv = np.linalg.inv(A) if np.linalg.cond(A) < 1e8 else None
        self.ref = f[1:-1, 1:-1].ravel()
        self.corners = np.array([[1, cx, cy] for cx in (-1.0, 1.0) for cy in (-h / w, h / w)])

    @staticmethod
    def coords(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Interior pixel coordinates of a thumbnail, centred and scaled by half its width (float32)."""
        h, w = shape
        yy, xx = np.mgrid[1:h - 1, 1:w - 1].astype(np.float32)
        return (xx.ravel() - w / 2) / (w / 2), (yy.ravel() - h / 2) / (w / 2)  # a well-conditioned system

    def moved(self, img: np.ndarray) -> float:
        """Largest corner displacement of ``img`` relative to the reference, in its pixels (inf: no estimate)."""
        if self.Ainv is None:
            return math.inf
        diff = img[1:-1, 1:-1].astype(np.float32).ravel() - self.ref
        p = self.Ainv @ (self.J @ diff).astype(np.float64)
        d = np.stack([self.corners @ p[:3], self.corners @ p[3:]], axis=1)
        return float(np.max(np.hypot(d[:, 0], d[:, 1])))


def _sharpness(img: np.ndarray) -> np.ndarray:
    """Mean |d/dx| and |d/dy| (Sobel) of an image: blur along any direction lowers one of them."""
    gx = cv2.Sobel(img, cv2.CV_16S, 1, 0)
    gy = cv2.Sobel(img, cv2.CV_16S, 0, 1)
    return np.array([cv2.norm(gx, cv2.NORM_L1), cv2.norm(gy, cv2.NORM_L1)]) / img.size


def _local_scale(H: np.ndarray, pt: np.ndarray) -> tuple[float, float]:
    """Singular values of the Jacobian of H at pt (local stretch of the map), larger first."""
    a, b, c, d = jacobian_entries(H, float(pt[0]), float(pt[1]))
    q = a * a + b * b + c * c + d * d
    det = abs(a * d - b * c)
    s1 = math.sqrt(0.5 * (q + math.sqrt(max(q * q - 4.0 * det * det, 0.0))))
    return s1, (det / s1 if s1 > 0 else 0.0)


def _area_scale(H: np.ndarray, pt: np.ndarray) -> float:
    """Geometric mean of `_local_scale` (metres per px, when H maps to the ground)."""
    a, b, c, d = jacobian_entries(H, float(pt[0]), float(pt[1]))
    return math.sqrt(abs(a * d - b * c))


class Stabilizer:
    """Tracks the ground plane of a video and returns each frame's image-to-ground homography.

    ``H0`` is the first frame's homography (full-resolution pixels -> ground, the drive's
    ``corner.image_to_ground``); ``image_shape`` is (height, width) of the frames. Feed
    grey uint8 frames in order to `update`; the cost per frame does not grow with the
    drive's length.
    """

    def __init__(self, H0: np.ndarray, image_shape: tuple[int, ...], config: StabConfig | None = None) -> None:
        self.cfg = cfg = config or StabConfig()
        H0 = np.asarray(H0, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(H0)) or is_singular(H0):
            raise GeometryError("image_to_ground is singular or not finite")
        if H0[2, 2] == 0.0:
            raise GeometryError("image_to_ground puts pixel (0, 0) on the horizon (H[2][2] = 0): it cannot be "
                                "normalised as the stabiliser's homographies are")
        # a homography is known up to scale and sign (-H is H): every tracked one is given H[2][2] = 1, so the
        # first is too, or the sign of w in front of the camera would flip after the first frame
        H0 = H0 / H0[2, 2]
        self.shape = (int(image_shape[0]), int(image_shape[1]))
        h, w = self.shape
        # processing px / full px, halved while wider than max_width (the half image is made anyway)
        self.scale = cfg.scale / block_for(w * cfg.scale, cfg.max_width)
        self._pshape = (max(8, round(h * self.scale)), max(8, round(w * self.scale)))
        self._sshape = (self._pshape[0] // 2, self._pshape[1] // 2)  # coarse pass and detection
        self._S = _pixel_scale(self._pshape, self.shape)  # full px -> processing px
        self._Sinv = np.linalg.inv(self._S)
        self._D = _pixel_scale(self._sshape, self._pshape)  # processing px -> coarse px
        self._Dinv = np.linalg.inv(self._D)
        self._method = _METHODS[cfg.method]
        self._H0p = H0 @ self._Sinv
        corner = np.linalg.solve(H0, [0.0, 0.0, 1.0])
        if abs(corner[2]) < 1e-12:
            raise GeometryError("the corner (ground origin) projects to infinity in the image")
        self._front_sign = float(np.sign(corner[2]))  # sign of w for points in front of the camera
        self._lk = dict(winSize=(cfg.win_size, cfg.win_size), maxLevel=cfg.pyr_levels,
                        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        self._lk_fine = dict(self._lk, maxLevel=cfg.fine_levels)
        # re-acquiring (after a loss the prediction is only ORB's or a stale one): one level more
        self._lk_recover = dict(self._lk, maxLevel=max(1, cfg.fine_levels))
        self._lk = dict(self._lk, maxLevel=max(0, cfg.pyr_levels - 1))  # coarse pass: on half-size images
        self._orb: cv2.ORB | None = None
        self._kf: _Keyframe | None = None
        self._G = np.eye(3)  # keyframe px -> current px (processing scale), last good estimate
        self._H = H0.copy()  # last valid output (full px)
        self._last_corner: np.ndarray | None = None
        self._last_scale = float("nan")
        self._since_valid = 0  # frames since the last valid one
        self._ref_thumb: np.ndarray | None = None  # thumbnail of the last tracked frame
        self._still_check: _StillnessCheck | None = None  # motion of a thumbnail from _ref_thumb (made lazily)
        self._still_coords: tuple[np.ndarray, np.ndarray] | None = None  # its pixel coordinates (made once)
        self._motion_px = math.inf  # largest feature motion between the last two tracked frames (full px)
        self._last_Hp: np.ndarray | None = None  # image-to-ground (processing px) of the last tracked frame
        self._last_tracked_at = -1  # its frame number (self.frames)
        self._velocity: np.ndarray | None = None  # pixel motion between the last two tracked frames, if consecutive
        self._predict_pause = 0  # tracked frames left without a prediction after one failed
        self._prev_thumb: np.ndarray | None = None
        self._dup_run = 0
        self._sharp_ref: np.ndarray | None = None  # running (x, y) sharpness of accepted frames
        self._last_quality = msgs.StabQuality()
        # (G, H, image, half image, inlier positions, full-resolution frame to measure the corner on or None)
        # of the last tracked frame, not yet maintained
        self._upkeep: tuple | None = None
        self._anchor = AnchorFilter(cfg.anchor_drift_m, cfg.anchor_drift_px, cfg.anchor_noise_px, cfg.anchor_bias_px)
        self._anchor_hops = 0  # keyframes made since the one whose measurements last updated the filter
        # ground positions of the corner measured since the last keyframe (the newest ANCHOR_MAX_OBS)
        self._anchor_obs: deque[np.ndarray] = deque(maxlen=ANCHOR_MAX_OBS)
        self._anchor_vertical = np.array([0.0, -1.0])  # image direction of the vertical edge (last fit)
        self._anchor_signs = (0.0, 0.0)  # grey-level step signs of (wall base, vertical edge), once learnt
        self._anchor_hit = False  # the last measurement found the corner (the next may search its edges at once)
        self._moved: np.ndarray | None = None  # drive's ground frame -> published frame, once moved (`_recentre`)
        self.frames = 0  # frames seen
        self.tracked = 0  # frames on which the tracker ran (not skipped as STATIC or rejected early)

    # ------------------------------------------------------------------ public
    @property
    def state(self) -> StabState:
        return self._last_quality.state

    def skip(self, reason: str = "no usable image") -> StabResult:
        """A frame that could not be used (corrupt, missing): invalid, and counts as elapsed time."""
        self.maintain()
        self.frames += 1
        return self._invalid(reason)

    def update(self, gray: np.ndarray, dropped: int = 0) -> StabResult:
        """Process the next frame (HxW uint8) and return its homography and quality.

        ``dropped`` is how many frames the source lost before this one: they widen the
        motion allowed since the last valid frame.
        """
        self.maintain()
        self.frames += 1
        if dropped > 0:
            self._since_valid += int(dropped)
        if gray.ndim != 2 or gray.shape != self.shape:
            raise GeometryError(f"frame shape {gray.shape} differs from the configured {self.shape} (grey HxW)")
        cfg = self.cfg
        h, w = self.shape
        half = cv2.resize(gray, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        thumb = cv2.resize(half, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
        mean, std = cv2.meanStdDev(thumb)
        if mean[0, 0] <= cfg.black_max_mean or std[0, 0] < cfg.flat_min_std:
            return self._invalid("black or flat frame")
        dup = self._prev_thumb is not None and np.array_equal(thumb, self._prev_thumb)
        self._prev_thumb = thumb
        self._dup_run = self._dup_run + 1 if dup else 0
        if self._dup_run > cfg.max_duplicate_run:
            return self._invalid("frozen image (duplicated frames)")
        # per grey level of the frame: a global gain (auto-exposure, a cloud, shade) scales the gradients as it
        # scales the mean, blur lowers the gradients only; else a lasting exposure drop is 'blur' for ever (the
        # running level follows accepted frames only)
        sharp = _sharpness(half) / max(float(mean[0, 0]), 1.0)
        if self._sharp_ref is not None and np.min(sharp / self._sharp_ref) < cfg.blur_ratio:
            return self._invalid("motion blur")
        if self._kf is None:
            return self._initialise(*self._pyramid(gray, half), thumb, sharp)
        if self._is_still(thumb):
            return self._static()

        img, small = self._pyramid(gray, half)
        self.tracked += 1
        res = None
        for coasted in self._coasted():  # after a loss: where the car would be had it kept its speed, or near it
            res = self._track(img, small, coasted)
            if isinstance(res, tuple):
                break
        if not isinstance(res, tuple):  # no loss; or the car stopped during it: where it was
            res = self._track(img, small, self._G)
        if not isinstance(res, tuple) and self._since_valid > 0 and cfg.reacquire_orb and cfg.tracker == "klt":
            G0 = self._orb_guess(img)
            if G0 is not None:
                res = self._track(img, small, G0)
        if not isinstance(res, tuple):
            return self._invalid(res)
        G, n_feat, src, dst, inl, keep = res
        H = self._kf.H @ np.linalg.inv(G) @ self._S
        H /= H[2, 2]
        why = self._implausible(H)
        if why:
            return self._invalid(why, n_feat)
        self._accept(G, H, src[inl], thumb, sharp)
        quality = self._quality(H, G, n_feat, src, dst, inl)
        self._last_quality = quality
        self._kf.pts = np.ascontiguousarray((src[inl] if keep is None else self._kf.pts[keep]).reshape(-1, 1, 2),
                                            dtype=np.float32)
        measure = cfg.corner_anchor and cfg.coarse_skip_max_px <= self._motion_px < math.inf
        self._upkeep = (G, H, img, small, dst[inl], gray if measure else None)
        return self._result(H, quality, True)

    def maintain(self) -> None:
        """The keyframe upkeep of the last tracked frame: the corner measured on it (`corner_anchor`,
        while the image moves), its features topped up, or a new keyframe.

        The next frame needs it, the last frame's result does not, so a caller with a deadline runs
        it after using that result (the stabiliser node: `Node.defer`, after the ground patch's
        chain to the CAN alert has run; a new keyframe is ~3 ms at 960x540, a corner ~0.7 ms).
        `update` and `skip` run it first if the caller did not: the results are the same either way.
        """
        if self._upkeep is None:
            return
        G, H, img, small, inlier_dst, gray = self._upkeep
        self._upkeep = None
        if gray is not None:
            self._measure_anchor(gray, H)
        if len(self._kf.pts) < self.cfg.kf_min_fraction * self._kf.n0:
            self._replenish(G, H)
        if self._needs_keyframe(G):
            self._make_keyframe(img, small, inlier_dst)

    def _accept(self, G: np.ndarray, H: np.ndarray, src_inl: np.ndarray, thumb: np.ndarray,
                sharp: np.ndarray) -> None:
        """Adopt a tracked frame: remember its pose, and whether the image moved since the last one."""
        cfg = self.cfg
        self._motion_px = self._moved_px(G, self._G, src_inl) if self._since_valid == 0 else math.inf
        Hp = H @ self._Sinv
        consecutive = self._last_Hp is not None and self.frames - self._last_tracked_at == 1
        self._velocity = np.linalg.solve(Hp, self._last_Hp) if consecutive else None
        if self._velocity is not None:
            self._velocity /= self._velocity[2, 2]
        self._last_Hp, self._last_tracked_at = Hp, self.frames
        self._G, self._H = G, H
        self._remember_corner(H)
        self._since_valid = 0
        self._ref_thumb = thumb
        self._still_check = None
        a = cfg.sharpness_alpha
        self._sharp_ref = (1 - a) * self._sharp_ref + a * sharp

    def _moved_px(self, G: np.ndarray, G_ref: np.ndarray, pts: np.ndarray) -> float:
        """Largest displacement (full-res px) between where G and G_ref put the points."""
        return float(np.max(np.hypot(*(_proj(G, pts) - _proj(G_ref, pts)).T))) / self.scale

    def _is_still(self, thumb: np.ndarray) -> bool:
        """The image has moved less than ``static_max_motion_px`` since the last tracked frame.

        Checked only right after valid frames and while the last tracked frame moved less than
        ``static_check_max_px`` (a driving or shaking car does not pay for it: ~0.8 ms per
        tracked frame to set the check up). The comparison is with the last *tracked* frame, whose
        homography a STATIC frame repeats: the error is bounded by the threshold, and a slow
        creep adds up until it triggers tracking.
        """
        cfg = self.cfg
        if self._since_valid or self._motion_px >= cfg.static_check_max_px or self._ref_thumb is None:
            return False
        if self._still_check is None:
            if self._still_coords is None:
                self._still_coords = _StillnessCheck.coords(self._ref_thumb.shape)
            self._still_check = _StillnessCheck(self._ref_thumb, self._still_coords)
        return self._still_check.moved(thumb) * (self.shape[1] / thumb.shape[1]) < cfg.static_max_motion_px

    def _static(self) -> StabResult:
        """The image has not moved since the last tracked frame: keep its homography, skip the work."""
        self._last_quality = dataclasses.replace(self._last_quality, state=StabState.STATIC)
        return self._result(self._H, self._last_quality, True)

    # ----------------------------------------------------------------- helpers
    def _pyramid(self, gray: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The processing image and its half-size copy (coarse pass, detection)."""
        ph, pw = self._pshape
        sh, sw = self._sshape
        img = gray if (ph, pw) == self.shape else (
            half if (ph, pw) == half.shape else cv2.resize(gray, (pw, ph), interpolation=cv2.INTER_AREA))
        small = half if (sh, sw) == half.shape else cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)
        return img, small

    def _invalid(self, reason: str, features: int = 0) -> StabResult:
        self._since_valid += 1
        q = msgs.StabQuality(state=StabState.LOST, features=features)
        self._last_quality = q
        return self._result(self._H, q, False, reason)

    def _initialise(self, img: np.ndarray, small: np.ndarray, thumb: np.ndarray, sharp: np.ndarray) -> StabResult:
        self._kf = self._new_keyframe(img, small, self._H0p.copy(), np.empty((0, 2)))
        if len(self._kf.pts) < self.cfg.min_features:
            self._kf = None
            return self._invalid("too few ground features to start", features=0)
        self._G = np.eye(3)
        self._H = self._H0p @ self._S
        self._last_Hp, self._last_tracked_at, self._velocity = self._H0p.copy(), self.frames, None
        self._ref_thumb = thumb
        self._still_check = None
        self._sharp_ref = sharp
        self._since_valid = 0
        self._remember_corner(self._H)
        n = len(self._kf.pts)
        self._last_quality = msgs.StabQuality(state=StabState.TRACKING, features=n, inliers=n, inlier_ratio=1.0,
                                              reproj_px=0.0, reproj_cm=0.0, corner_px=self._corner_tuple(self._H))
        return self._result(self._H, self._last_quality, True)

    def ground_mask(self, Hp: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """uint8 mask of the pixels of an image of ``shape`` that see the ground plane by ``Hp``."""
        cfg = self.cfg
        ph, pw = shape
        step = 4
        vs = np.arange(step / 2, ph, step)[:, None]  # the grid's rows and columns, broadcast against each other
        us = np.arange(step / 2, pw, step)
        (a, b, c), (d, e, f), (g, h, i) = Hp.tolist()
        wz = g * us + (h * vs + i)
        front = wz * self._front_sign > 1e-12
        wz[~front] = 1.0
        X = (a * us + (b * vs + c)) / wz
        Y = (d * us + (e * vs + f)) / wz
        ok = front & ~((X < 0) & (Y < 0)) & (X * X + Y * Y < cfg.max_range_m ** 2)
        ok &= vs < ph * (1.0 - cfg.mask_bottom_px / self.shape[0])
        r = max(1, math.ceil(self._margin() * pw / self._pshape[1] / step))  # the margin, in grid steps
        coarse = cv2.erode(ok.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        return cv2.resize(coarse, (pw, ph), interpolation=cv2.INTER_NEAREST)

    def _margin(self) -> float:
        """Margin (processing px) of the ground mask: ``mask_margin_moving_px`` while the image moves
        (the last tracked frame moved at least ``coarse_skip_max_px``), else ``mask_margin_px``."""
        cfg = self.cfg
        moving = cfg.coarse_skip_max_px <= self._motion_px < math.inf
        return cfg.mask_margin_moving_px if moving and cfg.mask_margin_moving_px > 0 else cfg.mask_margin_px

    def _new_keyframe(self, img: np.ndarray, small: np.ndarray, Hp: np.ndarray, keep: np.ndarray) -> _Keyframe:
        """A keyframe: candidate ground corners (kept points first) and a bucketed active subset.

        Corners are found on the half-size image (four times cheaper; a feature need not sit
        on an exact corner for KLT, only on texture) where ``Hp`` says the ground is.
        """
        cfg = self.cfg
        mask = self.ground_mask(Hp @ self._Dinv, self._sshape)
        corners = cv2.goodFeaturesToTrack(small, maxCorners=cfg.max_features * 4, qualityLevel=cfg.quality_level,
                                          minDistance=cfg.min_distance_px / 2, mask=mask, blockSize=3)
        found = np.empty((0, 2)) if corners is None else _proj(self._Dinv, corners.reshape(-1, 2).astype(np.float64))
        cands = np.concatenate([keep.reshape(-1, 2), found])
        used = self._select(cands, np.empty((0, 2)))
        pts = np.ascontiguousarray(cands[used].reshape(-1, 1, 2), dtype=np.float32)
        return _Keyframe(image=img, small=small, pts=pts, H=Hp, cands=cands, used=used, n0=len(pts))

    def _select(self, cands: np.ndarray, have: np.ndarray) -> np.ndarray:
        """Which candidates (image positions, best first) to add so each grid cell gets its quota."""
        cfg = self.cfg
        ph, pw = self._pshape
        gx, gy = cfg.grid
        quota = math.ceil(cfg.max_features / (gx * gy))

        def cell(p: np.ndarray) -> np.ndarray:
            cx = np.clip((p[:, 0] * gx / pw).astype(int), 0, gx - 1)
            cy = np.clip((p[:, 1] * gy / ph).astype(int), 0, gy - 1)
            return cy * gx + cx

        count = np.bincount(cell(have), minlength=gx * gy) if len(have) else np.zeros(gx * gy, int)
        if not len(cands):
            return np.zeros(0, bool)
        ids = cell(cands)
        order = np.argsort(ids, kind="stable")  # keeps the quality order within a cell
        sid = ids[order]
        rank = np.empty(len(cands), int)
        rank[order] = np.arange(len(cands)) - np.searchsorted(sid, sid, side="left")
        return rank < np.maximum(quota - count[ids], 0)

    def _replenish(self, G: np.ndarray, H: np.ndarray) -> None:
        """Top the keyframe's features up with candidates that are in view now, where cells are empty.

        The keyframe itself stays: its error is not passed on, which is what bounds drift.
        """
        kf = self._kf
        ph, pw = self._pshape
        m = self.cfg.win_size
        free = np.flatnonzero(~kf.used)
        cur = _proj(G, kf.cands[free])
        inside = (cur[:, 0] >= m) & (cur[:, 0] < pw - m) & (cur[:, 1] >= m) & (cur[:, 1] < ph - m)
        mask = self.ground_mask(H @ self._Sinv, self._pshape)
        ci = np.clip(cur.astype(int), 0, [pw - 1, ph - 1])
        inside &= mask[ci[:, 1], ci[:, 0]] > 0
        free, cur = free[inside], cur[inside]
        add = free[self._select(cur, _proj(G, kf.pts.reshape(-1, 2).astype(np.float64)))]
        kf.used[add] = True
        kf.pts = np.ascontiguousarray(np.concatenate([kf.pts.reshape(-1, 2), kf.cands[add]]).reshape(-1, 1, 2),
                                      dtype=np.float32)

    def _track(self, img: np.ndarray, small: np.ndarray, G_pred: np.ndarray):
        """Homography keyframe -> img with its correspondences, or the reason it failed.

        KLT: the fine pass from the constant-velocity prediction when there is one and it holds
        (`_from_prediction`), else a coarse estimate and the fine pass from that; when the fine
        estimate lands more than ``retrack_px`` from where it started (re-acquisition, a jolt the
        coarse pass missed), the pre-warp was poor and the fine pass is repeated once from the new
        estimate.
        """
        rows = None
        res = None
        if self.cfg.tracker == "klt" and self._nearly_still():
            n = len(self._kf.pts)
            rows = np.arange(0, n, max(1, math.ceil(n / self.cfg.still_features)))
        elif self.cfg.tracker == "klt":
            found = self._from_prediction(img)
            if found is not None:
                res, G_pred = found
            else:
                G_pred = self._coarse(small, G_pred)
        if res is None:
            res = self._measure(img, G_pred, rows)
        klt = self.cfg.tracker == "klt"
        if klt and isinstance(res, tuple) and not self._landed_near(res, G_pred, self.cfg.retrack_px):
            res = self._measure(img, res[0], rows)
        return res

    def _from_prediction(self, img: np.ndarray) -> tuple[tuple, np.ndarray] | None:
        """The fine pass from the constant-velocity prediction and where it started, if it holds.

        It holds when it lands within ``predict_max_px`` of the prediction, or (``predict_refine``)
        when a second fine pass from where it landed stays within ``retrack_px`` of that. A failure
        pauses the prediction for ``predict_retry_frames``; None then (and with no prediction).
        """
        predicted = self._predicted()
        if predicted is None:
            return None
        res = self._measure(img, predicted)
        if self._landed_near(res, predicted, self.cfg.predict_max_px):
            return res, predicted
        self._predict_pause = self.cfg.predict_retry_frames
        if self.cfg.predict_refine and isinstance(res, tuple):
            again = self._measure(img, res[0])
            if self._landed_near(again, res[0], self.cfg.retrack_px):
                return again, res[0]
        return None

    def _landed_near(self, res, start: np.ndarray, limit_px: float) -> bool:
        """A `_measure` result whose estimate moved the inliers at most ``limit_px`` from ``start``."""
        return isinstance(res, tuple) and self._moved_px(res[0], start, res[2][res[4]]) <= limit_px

    def _predicted(self) -> np.ndarray | None:
        """Keyframe -> this frame by constant velocity: the last frame-to-frame motion applied again.

        Only right after two consecutive tracked frames (no gap, loss or STATIC run between).
        """
        if self._predict_pause > 0:
            self._predict_pause -= 1
            return None
        if not self.cfg.predict_velocity or self._velocity is None or self._since_valid:
            return None
        if self.frames - self._last_tracked_at != 1:
            return None
        return self._velocity @ self._G

    def _coasted(self) -> Iterator[np.ndarray]:
        """After a loss: keyframe -> this frame by the last frame-to-frame motion applied once per frame
        elapsed since the last valid one, and by ``COAST_FACTORS`` of that, each made when asked for (a
        driving car goes on driving while the image is unusable, a little faster or slower; the last good
        estimate alone is a view it left long ago). None when there was no loss or no motion."""
        if not self._since_valid or self._velocity is None or self.cfg.tracker != "klt":
            return
        n = min(self._since_valid + 1, self.cfg.max_gap_frames)
        for factor in COAST_FACTORS:
            G = np.real(fractional_matrix_power(self._velocity, n * factor)) @ self._G
            if np.all(np.isfinite(G)) and G[2, 2] != 0:
                yield G / G[2, 2]

    def _nearly_still(self) -> bool:
        """The last tracked frame moved less than ``coarse_skip_max_px``: the last estimate is
        within a pixel or two, as close as the coarse pass would bring it (a parked car's idle
        vibration), so the fine pass starts from it directly, with ``still_features`` of the
        keyframe's features (the keyframe stays while the car stands: no chain to feed)."""
        return self._since_valid == 0 and self._motion_px < self.cfg.coarse_skip_max_px

    def _measure(self, img: np.ndarray, G_pred: np.ndarray, rows: np.ndarray | None = None):
        """Correspondences keyframe -> img and the robust homography G, or a reason string.

        KLT tracks the keyframe's features ``rows`` (all when None); the result's last item says
        which keyframe features to keep: those not tracked, and the inliers (None for ORB).
        """
        cfg = self.cfg
        kf = self._kf
        ph, pw = self._pshape
        if cfg.tracker == "klt":
            # Fine pass: KLT between the keyframe warped by the prediction and the frame. The
            # residual motion is then a small translation even when the view has deformed a
            # lot since the keyframe, which is what KLT's translational window measures well.
            rows = np.arange(len(kf.pts)) if rows is None else rows
            src = kf.pts[rows]
            init = cv2.perspectiveTransform(src, G_pred).astype(np.float32)
            # only the box around the features is warped and tracked in (its corner aligned to the
            # pyramid, so the KLT levels are those of the whole frame): the frame's top is sky and wall
            lk = self._lk_fine if self._since_valid == 0 else self._lk_recover
            a = 2 ** lk["maxLevel"]
            m = cfg.win_size * a + 4
            lo = np.floor(init.reshape(-1, 2).min(axis=0)).astype(int) - m
            hi = np.ceil(init.reshape(-1, 2).max(axis=0)).astype(int) + m
            x0, y0 = max(0, int(lo[0]) // a * a), max(0, int(lo[1]) // a * a)
            x1, y1 = min(pw, int(hi[0])), min(ph, int(hi[1]))
            if x1 - x0 < 2 * m or y1 - y0 < 2 * m:
                return "features out of view"
            off = np.float32([x0, y0])
            T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
            warped = cv2.warpPerspective(kf.image, T @ G_pred, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
            crop = img[y0:y1, x0:x1]
            init = init - off
            warped = _match_gain(warped, crop, init.reshape(-1, 2))
            dst, st, _ = cv2.calcOpticalFlowPyrLK(warped, crop, init, init.copy(), **lk)
            dst = dst + off
            src, dst = src.reshape(-1, 2), dst.reshape(-1, 2)
            ok = st.ravel() == 1
        else:
            src, dst = self._orb_matches(img)
            ok = np.ones(len(src), bool)
        ok &= (dst[:, 0] >= 0) & (dst[:, 0] <= pw - 1) & (dst[:, 1] >= 0) & (dst[:, 1] <= ph - 1)
        src, dst = src[ok], dst[ok]
        n = len(src)
        if n < cfg.min_features:
            return f"too few features ({n})"
        G, inl = cv2.findHomography(src, dst, self._method, cfg.ransac_thresh_px, maxIters=2000, confidence=0.999)
        if G is None or not np.all(np.isfinite(G)):
            return "degenerate homography"
        inl = inl.ravel().astype(bool)
        k = int(inl.sum())
        if k < cfg.min_inliers or k < cfg.min_inlier_ratio * n:
            return f"too few inliers ({k}/{n})"
        s1, s2 = _local_scale(G, src[inl].mean(axis=0))
        if not (0.125 < s2 <= s1 < 8.0) or np.linalg.det(G[:2, :2]) <= 0:  # folded or collapsed
            return "degenerate homography"
        keep = None
        if cfg.tracker == "klt":
            keep = np.ones(len(kf.pts), bool)
            keep[rows] = False
            keep[rows[ok][inl]] = True
        return G, n, src, dst, inl, keep

    def _coarse(self, small: np.ndarray, G_pred: np.ndarray) -> np.ndarray:
        """Cheap first estimate: a subset of features tracked on the half-size images.

        It absorbs the frame-to-frame jolt (vibration, a gap) so that the fine pass starts
        within a pixel or two; when it fails, the fine pass starts from ``G_pred``.
        """
        cfg = self.cfg
        pts = self._kf.pts.reshape(-1, 2)[:: max(1, len(self._kf.pts) // cfg.coarse_features)]
        Gs = self._D @ G_pred @ self._Dinv
        src = _proj(self._D, pts).astype(np.float32)
        init = _proj(Gs, src).astype(np.float32)
        dst, st, _ = cv2.calcOpticalFlowPyrLK(self._kf.small, small, src, init, **self._lk)
        ok = st.ravel() == 1
        if ok.sum() < 8:
            return G_pred
        Gs, inl = cv2.findHomography(src[ok], dst[ok], cv2.RANSAC, 1.5)
        if Gs is None or not np.all(np.isfinite(Gs)) or int(inl.sum()) < 8:
            return G_pred
        return self._Dinv @ Gs @ self._D

    def _orb_detector(self) -> cv2.ORB:
        if self._orb is None:
            self._orb = cv2.ORB_create(nfeatures=self.cfg.orb_features, fastThreshold=5)
        return self._orb

    def _orb_matches(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ratio-test ORB matches between the keyframe and img: (src, dst) (N, 2) float32."""
        kf = self._kf
        orb = self._orb_detector()
        if kf.orb is None:
            kp, des = orb.detectAndCompute(kf.image, self.ground_mask(kf.H, self._pshape))
            kf.orb = (np.float32([k.pt for k in kp]).reshape(-1, 2), des)
        kp, des = orb.detectAndCompute(img, self.ground_mask(self._H @ self._Sinv, self._pshape))
        empty = np.empty((0, 2), np.float32)
        if des is None or kf.orb[1] is None or len(kp) < 2 or len(kf.orb[0]) < 2:
            return empty, empty
        pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(kf.orb[1], des, k=2)
        good = [(m.queryIdx, m.trainIdx) for m, *rest in (p for p in pairs if p)
                if not rest or m.distance < 0.8 * rest[0].distance]
        if not good:
            return empty, empty
        qi, ti = np.array(good).T
        cur = np.float32([k.pt for k in kp])
        return kf.orb[0][qi], cur[ti]

    def _orb_guess(self, img: np.ndarray) -> np.ndarray | None:
        """A coarse keyframe->img homography from ORB matches (re-acquisition), or None.

        It only seeds KLT, whose result must pass every test of a valid frame, so half of
        ``min_inliers`` consistent matches (at least 8) are enough: after a long gap the
        keyframe may be seen at a very different scale and few descriptors match.
        """
        need = max(8, self.cfg.min_inliers // 2)
        src, dst = self._orb_matches(img)
        if len(src) < need:
            return None
        G, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0, maxIters=2000, confidence=0.999)
        if G is None or int(inl.sum()) < need:
            return None
        return G

    def _implausible(self, H: np.ndarray) -> str:
        """Reason the new homography is a jump no vehicle can make, or ''."""
        cfg = self.cfg
        c = np.linalg.solve(H, [0.0, 0.0, 1.0])
        g_corner = H @ (c / c[2])
        if abs(c[2]) < 1e-12 or g_corner[2] * self._front_sign <= 0:
            return "corner behind the camera"
        corner = c[:2] / c[2]
        n = min(self._since_valid + 1, cfg.max_gap_frames)
        if self._last_corner is not None:
            jump = float(np.hypot(*(corner - self._last_corner)))
            if jump > cfg.max_jump * self.shape[1] * n:
                return f"implausible jump of the corner ({jump:.0f} px)"
            scale = _area_scale(H, corner)
            step = abs(math.log(scale / self._last_scale))
            if step > math.log1p(cfg.max_scale_step) * n:
                return f"implausible scale change ({math.expm1(step) * 100:.0f}%)"
        return ""

    def _remember_corner(self, H: np.ndarray) -> None:
        """The corner pixel and ground scale of an accepted frame (for the plausibility test)."""
        c = np.linalg.solve(H, [0.0, 0.0, 1.0])
        corner = c[:2] / c[2]
        self._last_corner = corner
        self._last_scale = _area_scale(H, corner)

    def _corner_tuple(self, H: np.ndarray) -> tuple[float, float]:
        c = np.linalg.solve(H, [0.0, 0.0, 1.0])
        return float(c[0] / c[2]), float(c[1] / c[2])

    def _quality(self, H, G, n_feat, src, dst, inl) -> msgs.StabQuality:
        """Inlier RMS reprojection error in full-res px, and in cm on the ground at the corner."""
        k = int(inl.sum())
        r = _proj(G, src[inl]) - dst[inl]
        rms_px = float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) / self.scale
        corner, m_per_px = self._last_corner, self._last_scale  # of H: `_accept` has just remembered them
        return msgs.StabQuality(state=StabState.TRACKING, features=n_feat, inliers=k, inlier_ratio=k / n_feat,
                                reproj_px=rms_px, reproj_cm=rms_px * m_per_px * 100.0,
                                corner_px=(float(corner[0]), float(corner[1])))

    def _needs_keyframe(self, G: np.ndarray) -> bool:
        """Too few features in view even after topping up, or the view has deformed too much."""
        cfg = self.cfg
        pts = self._kf.pts.reshape(-1, 2)
        if len(pts) < cfg.kf_min_fraction * self._kf.n0:
            return True
        s1, s2 = _local_scale(G, pts.mean(axis=0))
        return max(abs(math.log(s1)), abs(math.log(s2))) > math.log1p(cfg.kf_max_deform)

    def _measure_anchor(self, gray: np.ndarray, H: np.ndarray) -> None:
        """Measure the corner on its edges in this frame (see `corner_anchor`) and keep its ground position."""
        cfg = self.cfg
        if self._anchor.x is not None:
            g = self._anchor.x[:2]
        else:  # not found yet: the drive's corner, then where the first measurements put it
            g = np.mean(self._anchor_obs, axis=0) if self._anchor_obs else np.zeros(2)
        Hinv = np.linalg.inv(H)
        pred, along = _proj(Hinv, np.array([g, g + (0.0, -0.5)]))
        search = cfg.anchor_search_px if self._anchor_obs or self._anchor.x is not None else cfg.anchor_acquire_px
        m = measure_corner(gray, pred, along - pred, self._anchor_vertical, search_px=search,
                           length_px=cfg.anchor_length_px, signs=self._anchor_signs, near_first=not self._anchor_hit)
        if m is not None:
            # the wall base must run along the ground's -Y axis, as the contract says the visible face does
            g0, g1 = _proj(H, np.array([m.corner, m.corner + 20.0 * m.wall_dir]))
            if math.degrees(abs(math.atan2(g1[0] - g0[0], g0[1] - g1[1]))) > cfg.anchor_max_wall_deg:
                m = None
        self._anchor_hit = m is not None
        if m is None:
            return
        self._anchor_vertical, self._anchor_signs = m.vertical_dir, m.signs
        self._anchor_obs.append(_proj(H, m.corner[None])[0])

    def _reanchor(self) -> None:
        """At a new keyframe: fold the corner measured on the old keyframe's frames into the anchor filter
        (`corner_anchor.AnchorFilter`) and shift the current estimate on the ground by its correction:
        the keyframe chain's random walk is pulled back to a landmark that does not drift.

        The filter starts only from the first keyframe's measurements, whose homography is the drive's
        calibration (the chain's offset is zero there by definition): a drive whose first keyframe gives
        fewer than ``anchor_min_samples`` of them is not anchored at all."""
        obs, self._anchor_obs = self._anchor_obs, deque(maxlen=ANCHOR_MAX_OBS)
        if len(obs) < self.cfg.anchor_min_samples or (self._anchor.x is None and self._anchor_hops > 0):
            return
        seen = np.mean(obs, axis=0)
        Hinv = np.linalg.inv(self._H)
        J = ground_jacobian(self._H, _proj(Hinv, seen[None])[0])
        dx, dy = self._anchor.update(seen, J, len(obs), self._anchor_hops)
        self._anchor_hops = 0
        C = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])
        self._H = C @ self._H
        self._H /= self._H[2, 2]
        self._last_Hp = self._H @ self._Sinv
        self._remember_corner(self._H)
        self._recentre()

    def _recentre(self) -> None:
        """Once an anchor update puts the corner in the (re-anchored) keyframe chain's frame to within
        ``anchor_recentre_m`` (`corner_anchor.AnchorFilter.corner_std`), move the published
        frame onto it, once: the contract puts the origin at the corner, and a calibration error (the sim's
        2 cm of camera height: 22 cm at the corner from 13 m) otherwise stays in every homography and grows
        in pixels as the car nears the corner. On the first update (the first keyframe's measurements,
        ~0.5 s into a moving drive) the chain's offset ``e`` is 0, so that is the corner's own std; a car
        that starts far from the corner gets there later, as its measurements come nearer (module doc).
        Only then: the published quality's ``frame`` counts the move and the background starts over (its
        cells are other floor now), which costs little while it is warming up or the region is still small,
        and would blind it later. The tracker itself stays in the drive's frame. A parked camera does not
        measure the corner: it never moves.

        Only a corner whose measured vertical edge points at the camera's vertical vanishing point (within
        ``RECENTRE_MAX_VERTICAL_DEG``, `corner_anchor.vertical_direction`): a search that locked onto some
        other edge would otherwise move the frame by up to the acquisition window. On the sim's moving
        drives the two agree to 0.01-1.1 deg; test_stabilize's synthetic scene, whose wall has no vertical
        corner edge, is 43 deg off (its "corner" 1.45 m from the true one)."""
        limit = self.cfg.anchor_recentre_m
        a = self._anchor
        if not limit > 0 or self._moved is not None or a.updates == 0 or a.corner_std() > limit:
            return
        corner = _proj(np.linalg.inv(self._H), a.x[None, :2])[0]
        up = vertical_direction(self._H, corner, self.shape)
        if up is None or math.degrees(math.acos(min(1.0, abs(float(up @ self._anchor_vertical))))) > \
                RECENTRE_MAX_VERTICAL_DEG:
            return
        self._moved = np.array([[1.0, 0.0, -a.x[0]], [0.0, 1.0, -a.x[1]], [0.0, 0.0, 1.0]])

    def _result(self, H: np.ndarray, quality: msgs.StabQuality, valid: bool, reason: str = "") -> StabResult:
        """The result in the published frame (`_recentre`): ``H`` and the corner pixel moved, ``frame`` 1."""
        if self._moved is None:
            return StabResult(H.copy(), quality, valid, reason)
        out = self._moved @ H
        out /= out[2, 2]
        q = dataclasses.replace(quality, frame=1)
        if valid:
            q.corner_px = self._corner_tuple(out)
        return StabResult(out, q, valid, reason)

    def _make_keyframe(self, img: np.ndarray, small: np.ndarray, keep: np.ndarray) -> None:
        """The current frame becomes the keyframe: keep the tracked ground points, top up the rest."""
        if self.cfg.corner_anchor:
            self._reanchor()
            self._anchor_hops += 1
        Hp = self._H @ self._Sinv
        mask = self.ground_mask(Hp, self._pshape)
        keep = keep.reshape(-1, 2)
        xi = np.clip(keep[:, 0].astype(int), 0, mask.shape[1] - 1)
        yi = np.clip(keep[:, 1].astype(int), 0, mask.shape[0] - 1)
        self._kf = self._new_keyframe(img, small, Hp, keep[mask[yi, xi] > 0])
        self._G = np.eye(3)
