"""stabilizer: camera frames in, ground patches with their homography out.

Subscribes ``camera/image_raw`` (`Image`, mono8 or bgr8), publishes ``ground/patch``
(`GroundPatch`) for every frame. The tracking is `vehicle_nlos.stabilize.Stabilizer`
(pure), the resampling of the observation region `vehicle_nlos.ground_raster.GroundRaster`
(texels as fine as the camera's finest pixel footprint on the region, at most
``sample_raster_m``) or, with ``sample_raster_m`` 0, `vehicle_nlos.geometry.GroundSampler`;
this shell maps parameters and messages. The first frame's homography is the
``image_to_ground`` parameter (9 floats) or, when that is empty, the ``drive``'s
``corner.image_to_ground``. An invalid image, a lost track or a region the camera
cannot see give an invalid patch (quality state LOST): never a silent "all clear".
With ``tracker_process`` the tracker and the sampler's maps run in a child process
(`vehicle_nlos.stabilize_process`), fed one frame ahead by the executor's lookahead.
"""

from __future__ import annotations

from collections import deque
from dataclasses import fields

import cv2
import numpy as np

from vehicle_nlos import drive as drive_format
from vehicle_nlos import msgs
from vehicle_nlos.camera import source_for_drive
from vehicle_nlos.errors import DriveFormatError, GeometryError, ParameterError
from vehicle_nlos.geometry import GroundSampler, Region, as_homography, block_for
from vehicle_nlos.ground_raster import TEXEL_RANGE_M, GroundRaster
from vehicle_nlos.runtime import Node, Param
from vehicle_nlos.stabilize import StabConfig, StabResult, Stabilizer as Tracker
from vehicle_nlos.stabilize_process import TrackerProcess

INVALID_FRAME = "invalid camera frame"  # the tracker's reason for a frame the camera could not give

_D = StabConfig()
_R = Region()

# StabConfig field -> (description, min, max); the values are StabConfig's defaults
_TRACKING = {
    "scale": ("processing scale of the tracker (1 = full resolution)", 0.1, 1.0),
    "max_width": ("the tracker's image is halved while wider than this (px; 0: no limit)", 0, 100000),
    "tracker": ("klt (pyramidal Lucas-Kanade) or orb (descriptor matching)", None, None),
    "method": ("robust homography estimator: magsac (cv2.USAC_MAGSAC) or ransac", None, None),
    "ransac_thresh_px": ("inlier threshold of the robust estimate (processing px)", 0.1, 20.0),
    "max_features": ("features per keyframe", 20, 5000),
    "grid": ("detection buckets (columns, rows) that spread features over the image", 1, 64),
    "quality_level": ("goodFeaturesToTrack relative corner quality", 1e-5, 1.0),
    "min_distance_px": ("minimum distance between features (processing px)", 1.0, 200.0),
    "win_size": ("KLT window (processing px)", 5, 61),
    "pyr_levels": ("KLT pyramid levels of the coarse pass", 0, 8),
    "coarse_features": ("features in the coarse pass", 8, 1000),
    "fine_levels": ("KLT pyramid levels of the fine pass", 0, 3),
    "retrack_px": ("fine pass repeated when it moves the estimate this far (full-res px)", 0.0, 100.0),
    "min_features": ("fewer tracked features: LOST", 8, 5000),
    "min_inliers": ("fewer homography inliers: LOST", 8, 5000),
    "min_inlier_ratio": ("inliers / tracked below this: LOST", 0.0, 1.0),
    "kf_min_fraction": ("top up, then re-key, below this fraction of the keyframe's initial features", 0.0, 1.0),
    "kf_max_deform": ("re-key when the view has stretched this much since the keyframe", 0.01, 5.0),
    "max_range_m": ("features only on ground within this distance of the corner (m)", 1.0, 1000.0),
    "mask_margin_px": ("features keep this far from the edge of the ground (processing px)", 0.0, 200.0),
    "mask_margin_moving_px": ("the same while the image moves (0 = mask_margin_px)", 0.0, 200.0),
    "mask_bottom_px": ("image rows hidden by the vehicle's bonnet (full-res px)", 0, 10000),
    "max_jump": ("largest corner-pixel motion per frame a vehicle can make (fraction of image width)", 0.001, 10.0),
    "max_scale_step": ("largest relative ground-scale change per frame", 0.001, 10.0),
    "max_gap_frames": ("cap on the frames-elapsed multiplier of the two limits above", 1, 100000),
    "black_max_mean": ("mean grey at or below this: black frame", 0.0, 255.0),
    "flat_min_std": ("grey std below this: flat frame", 0.0, 255.0),
    "max_duplicate_run": ("identical frames tolerated in a row before the image counts as frozen", 0, 1000),
    "blur_ratio": ("x or y sharpness below this fraction of its running level: blurred", 0.0, 1.0),
    "sharpness_alpha": ("EMA weight of the running sharpness level", 0.0, 1.0),
    "static_max_motion_px": ("image motion since the last tracked frame below this: STATIC, not tracked (full-res px)",
                             0.0, 10.0),
    "static_check_max_px": ("stillness checked only while the last tracked frame moved less than this (full-res px)",
                            0.0, 1000.0),
    "coarse_skip_max_px": ("last tracked frame moved less than this (full-res px): no coarse pass, still_features",
                           0.0, 1000.0),
    "reacquire_orb": ("after a loss, also try ORB matching against the keyframe", None, None),
    "orb_features": ("ORB keypoints for re-acquisition and the orb tracker", 50, 10000),
    "still_features": ("keyframe features tracked while nearly still (parked: the keyframe stays)", 8, 5000),
    "predict_velocity": ("fine pass first from the constant-velocity prediction (no coarse pass when it holds)",
                         None, None),
    "predict_max_px": ("the prediction holds when the fine pass lands within this of it (full-res px)", 0.0, 1000.0),
    "predict_retry_frames": ("tracked frames without a prediction after one failed (jolts, vibration)", 0, 100000),
    "predict_refine": ("a failed prediction: the fine pass once more from where it landed before the coarse pass",
                       None, None),
    "corner_anchor": ("while moving, measure the corner on its edges and re-anchor each new keyframe on it",
                      None, None),
    "anchor_search_px": ("corner edges searched this far either side of the prediction (full-res px)", 1, 100),
    "anchor_acquire_px": ("... and this far before the corner has been found (full-res px)", 1, 200),
    "anchor_length_px": ("length of each corner edge measured (full-res px)", 10.0, 2000.0),
    "anchor_max_wall_deg": ("a fitted wall base must run within this of the ground's -Y axis (deg)", 0.0, 90.0),
    "anchor_drift_m": ("anchor filter: random step of the keyframe chain per keyframe on the ground (m)", 0.0, 1.0),
    "anchor_drift_px": ("anchor filter: ... plus at the corner's pixel (px)", 0.0, 10.0),
    "anchor_noise_px": ("anchor filter: error of one corner measurement (px)", 1e-6, 10.0),
    "anchor_bias_px": ("anchor filter: part of that error averaging does not remove (px)", 0.0, 10.0),
    "anchor_min_samples": ("corner measurements a keyframe needs before it is re-anchored", 1, 1000),
    "anchor_recentre_m": ("the corner measured to this std in the keyframe chain's frame (m): the published frame "
                          "moves onto it, once, and the background starts over (0: never)", 0.0, 1.0),
}
assert set(_TRACKING) == {f.name for f in fields(StabConfig)}


def _param(name: str) -> Param:
    text, lo, hi = _TRACKING[name]
    default = getattr(_D, name)
    choices = {"tracker": ("klt", "orb"), "method": ("magsac", "ransac")}.get(name)
    if name == "grid":
        return Param(list(default), text, min=lo, max=hi, length=2)
    return Param(default, text, min=lo, max=hi, choices=choices)


class Stabilizer(Node):
    """Per-frame image-to-ground homography of a moving camera, and the ground patch it gives."""

    PARAMS = {
        "drive": Param("", "drive.yaml whose corner.image_to_ground is the first frame's homography"),
        "image_to_ground": Param([], "first frame's homography, 9 floats row-major (wins over drive)",
                                 type=list),
        "image_size": Param([], "[width, height] of the frames image_to_ground is for ([] = not checked; "
                            "vehicle-nlos calibrate --params writes it)", type=list),
        "rho_min": Param(_R.rho_min, "observation region: inner radius (m) around the corner", min=0.0),
        "rho_max": Param(_R.rho_max, "observation region: outer radius (m)", min=0.01),
        "sample_max_width": Param(0, "binning pixels, sample the ground in 2x2 pixel blocks (4x4, ...) while the "
                                     "image is wider than this (px; 0: pixel by pixel): a moving camera's maps cost "
                                     "a quarter, for some sensitivity (geometry.py, 'Pixel blocks')", min=0,
                                     max=100000),
        "sample_raster_m": Param(0.007, "sample the ground through texels fixed on the floor, as fine as the "
                                        "finest pixel footprint on the region and at most this (m; 0: bin image "
                                        "pixels by their centres): a moving camera's floor texture stays in its "
                                        "cells (ground_raster.py)", min=0.0, max=0.1),
        "tracker_process": Param(False, "track (and make each new homography's ground maps) in a child "
                                        "process; on the deterministic executor (replay) it works on the next "
                                        "frame while this one goes through the graph"),
        **{name: _param(name) for name in _TRACKING},
    }

    def check(self) -> None:
        self.H0 = self._first_homography()
        try:
            self.region = Region(self.param("rho_min"), self.param("rho_max"))
        except GeometryError:
            raise self.param_error("rho_min", f"{self.param('rho_min')} with rho_max {self.param('rho_max')}",
                                   "0 <= rho_min < rho_max (metres)") from None
        try:
            self.config = StabConfig.from_params({name: self.param(name) for name in _TRACKING})
        except ParameterError as exc:  # the values together (min_inliers and min_features, ...): name the node
            name = exc.key or "?"
            raise self.param_error(name, f"{self.param(name) if name in _TRACKING else ''} ({exc.message})",
                                   exc.expected or "a value consistent with the other parameters") from None
        raster, (lo, hi) = self.param("sample_raster_m"), TEXEL_RANGE_M
        if raster and not lo <= raster <= hi:
            raise self.param_error("sample_raster_m", f"{raster} m", f"0 (bin pixels) or a texel of {lo}-{hi} m")
        size = self.param("image_size")
        if size and not (len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise self.param_error("image_size", f"{size!r}", "[width, height] in pixels, or []")

    def on_start(self) -> None:
        self.check()
        self.tracker: Tracker | TrackerProcess | None = None
        self._blind = False  # live frames of another size than image_size: every patch invalid
        self.sampler: GroundSampler | None = None
        self.frames = 0
        # frames looked ahead, not yet delivered, and whether the tracker process has them (not those
        # before the first valid frame: there was no tracker yet, though there may be one by their delivery)
        self._ahead: deque[tuple[msgs.Image, bool]] = deque()
        self.pub = self.create_publisher("ground/patch")
        self.process = TrackerProcess() if self.param("tracker_process") else None  # starts now, set up later
        lookahead = self.on_next_image if self.process is not None else None
        self.create_subscription("camera/image_raw", self.on_image, lookahead=lookahead)

    def on_stop(self) -> None:
        if self.process is not None:
            self.process.close()

    def _first_homography(self) -> np.ndarray:
        h = self.param("image_to_ground")
        if h:
            expected = "9 finite numbers (3x3 row-major) of an invertible homography"
            if len(h) != 9:
                raise self.param_error("image_to_ground", f"{len(h)} numbers", expected)
            try:
                return as_homography(np.asarray(h, dtype=np.float64).reshape(3, 3))
            except GeometryError as exc:
                raise self.param_error("image_to_ground", str(exc), expected) from None
        if not self.param("drive"):
            raise ParameterError("no first-frame homography", key=f"{self.name}.image_to_ground",
                                 expected="9 floats, or a drive.yaml in 'drive'")
        return drive_format.load(self.param("drive")).image_to_ground

    def _setup(self, shape: tuple[int, int]) -> None:
        size = self.param("image_size")
        if size and list(size) != [shape[1], shape[0]]:  # the homography of another frame size: blind, never guessed
            why = (f"the frames are {shape[1]}x{shape[0]}, image_to_ground is for {size[0]}x{size[1]} "
                   "(calibrate again at this size)")
            if not self.executor_live:
                raise self.param_error("image_size", why, f"[{shape[1]}, {shape[0]}]")
            self.log.error("every ground patch is invalid: %s", why)
            self._blind = True
            return
        if self.process is None:
            self.tracker = Tracker(self.H0, shape, self.config)
        raster = self.param("sample_raster_m")
        try:
            if raster > 0:
                self.sampler = GroundRaster(self.region, shape, self.H0, texel_m=None, largest_texel_m=raster)
                self.log.info("ground sampled through %.1f mm texels", self.sampler.texel_m * 1000)
            else:
                block = block_for(shape[1], self.param("sample_max_width"))
                self.sampler = GroundSampler(self.region, shape, self.H0, block=block)
        except GeometryError as exc:
            if not self.executor_live:  # a replay of a drive that cannot show its corner: the drive is wrong
                if self.param("image_to_ground"):
                    raise self.param_error("image_to_ground", f"the observation region is not in the first frame: "
                                           f"{exc}", "a homography under which it is") from None
                raise DriveFormatError(f"the observation region is not in the first frame: {exc}",
                                       file=self.param("drive"), key="corner.image_to_ground") from None
            # live, the graph goes on saying UNAVAILABLE (a camera knocked out of place still has a heartbeat)
            self.log.error("observation region unusable, every ground patch is invalid: %s", exc)
        if self.process is not None:
            self.process.setup(self.H0, shape, self.config, self.sampler)
            self.tracker = self.process

    def on_next_image(self, msg: msgs.Image) -> None:
        """Lookahead: hand the frame after the one being delivered to the tracker process."""
        self._ahead.append((msg, self._submit(msg)))

    def on_image(self, msg: msgs.Image) -> None:
        if self._ahead:
            ahead, submitted = self._ahead.popleft()
            if ahead is not msg:
                raise RuntimeError(f"frame seq {msg.seq} is not the frame the tracker process was given ahead")
            r = self._result() if submitted else None
        elif self.process is not None:
            r = self._result() if self._submit(msg) else None
        else:
            r = self._track(msg)
        self._publish(msg, r)

    def _result(self) -> StabResult:
        """The tracker process's next result; its ground maps go to the sampler."""
        r, maps = self.process.result()
        if maps is not None:
            self.sampler.adopt(maps)
        return r

    def _grey(self, msg: msgs.Image) -> np.ndarray | None:
        """The frame to track (None: an invalid frame); the tracker is made on the first valid one."""
        if not msg.valid:
            return None
        if self.tracker is None:
            if not self._blind:
                self._setup(msg.image.shape[:2])
            if self._blind:  # frames of another size than the calibration's: nothing is tracked
                return None
            self._catch_up(msg.seq)
        img = msg.image
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img

    def _catch_up(self, seq: int) -> None:
        """Track the drive's frames before ``seq`` (a replay from ``--start``): the drive's
        image_to_ground is its first frame's, so a moving camera's first frame here needs the
        frames in between (the first patch was ~125 px off on moving_approach from 4 s)."""
        if seq <= 0 or self.param("image_to_ground") or not self.param("drive"):
            return  # the first frame here is the one H0 is for
        self.log.info("tracking the drive's frames before frame %d first (its image_to_ground is frame 0's)", seq)
        usable = 0
        with source_for_drive(drive_format.load(self.param("drive")), encoding="mono8") as src:
            while (frame := src.read()) is not None and frame.seq < seq:
                gray = frame.image if frame.valid else None
                usable += gray is not None
                if self.process is not None:
                    self.process.submit(gray, dropped=frame.dropped, reason=INVALID_FRAME)
                    self.process.result()
                else:
                    self._track_grey(gray, frame.dropped)
        if not usable:  # nothing carried the homography from frame 0 to here
            self.log.warning("none of the drive's frames before frame %d could be read: its image_to_ground, "
                             "frame 0's, is taken for frame %d (a moving camera's first patches are off until "
                             "the corner is measured)", seq, seq)

    def _submit(self, msg: msgs.Image) -> bool:
        """Queue the frame in the tracker process; False before the first valid frame (nothing to track)."""
        gray = self._grey(msg)
        if self.tracker is None:
            return False
        self.process.submit(gray, dropped=msg.dropped, reason=INVALID_FRAME)
        return True

    def _track(self, msg: msgs.Image) -> StabResult | None:
        """Track the frame here; None before the first valid frame."""
        gray = self._grey(msg)
        return None if self.tracker is None else self._track_grey(gray, msg.dropped)

    def _track_grey(self, gray: np.ndarray | None, dropped: int) -> StabResult:
        """The in-process tracker's result for one frame (``gray`` None: the camera gave no usable frame)."""
        return self.tracker.skip(INVALID_FRAME) if gray is None else self.tracker.update(gray, dropped=dropped)

    def _publish(self, msg: msgs.Image, r: StabResult | None) -> None:
        self.frames += 1
        if r is None:
            return self._publish_invalid(msg, self.H0, msgs.StabQuality(state=msgs.StabState.LOST))
        if not r.valid or self.sampler is None:
            if r.reason and self.frames % 30 == 1:
                self.log.debug("t=%.3f invalid: %s", msg.stamp, r.reason)
            return self._publish_invalid(msg, r.H, r.quality)
        self.pub.publish(self.sampler.patch(msg.image, r.H, stamp=msg.stamp, seq=msg.seq, quality=r.quality))
        if self.process is None:
            self.defer(self.tracker.maintain)  # after the patch's chain to the CAN alert: the next frame needs it

    def _publish_invalid(self, msg: msgs.Image, H: np.ndarray, quality: msgs.StabQuality) -> None:
        shape = self.sampler.grid.shape if self.sampler is not None else (0, 0)
        z = np.zeros(shape, np.float32)
        why = msgs.Fault.NONE if msg.valid else msg.faults or msgs.Fault.CORRUPT_FRAME
        self.pub.publish(msgs.GroundPatch(stamp=msg.stamp, seq=msg.seq, valid=False, values=z,
                                          mask=np.zeros(shape, bool), H=np.asarray(H, np.float64),
                                          counts=np.zeros(shape, np.int32), n_pixels=0,
                                          quality=msgs.StabQuality(state=msgs.StabState.LOST,
                                                                   features=quality.features),
                                          faults=why))


NODE = Stabilizer
