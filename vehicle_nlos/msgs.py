"""Messages: the data that flows between nodes.

Every message carries ``stamp`` (time of the source camera frame in seconds:
drive time in replay, sensor time live), ``seq`` (the source frame number) and
``valid``. ``valid`` flows downstream: a node that receives an invalid input
publishes an invalid output, and the CAN node then says UNAVAILABLE. Arrays are
held by reference: the in-process path never copies them, so a receiver must
treat them as read-only.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np


class AlertLevel(enum.IntEnum):
    """Values of the DBC's ALERT_LEVEL signal (shared/spec/can-alerts.md)."""

    CLEAR = 0
    MOTION = 1
    APPROACHING = 2
    UNAVAILABLE = 3


class StabState(enum.IntEnum):
    """Stabiliser state, sent in NLOS_STATUS."""

    INIT = 0
    TRACKING = 1
    STATIC = 2  # the image does not move; tracking skipped
    LOST = 3


class Fault(enum.IntFlag):
    """Fault bits of NLOS_STATUS; any bit set means the alert is not trustworthy."""

    NONE = 0
    NO_FRAMES = 1 << 0  # camera dropped or stalled
    CORRUPT_FRAME = 1 << 1
    STAB_LOST = 1 << 2
    REGION_SMALL = 1 << 3  # too few usable observation pixels (clipped cells not counted), pixels in under
    # min_psi_coverage of the psi bins, or most without pixel noise (clipped, black, frozen)
    BACKGROUND_RESET = 1 << 4  # global change, background re-initialising
    CAN_SEND = 1 << 5  # frames could not be sent
    STARTUP = 1 << 6  # warming up
    RATE_LOW = 1 << 7  # frame rate over the last second below can_alert's rate_low_fraction of its nominal rate


def flag_names(flags: enum.Flag) -> list[str]:
    """The names of the bits set in ``flags`` (a `Fault` mask as NLOS_STATUS's FAULT_* signals name them)."""
    return [bit.name for bit in type(flags) if bit.value and bit in flags]


TARGET_LEVELS = (AlertLevel.MOTION, AlertLevel.APPROACHING)  # the levels with a target (a bearing to report)


@dataclass(slots=True, kw_only=True)
class Message:
    """Fields every message has."""

    stamp: float
    seq: int
    valid: bool = True


@dataclass(slots=True, kw_only=True)
class Image(Message):
    """A camera frame as decoded: HxW (mono8) or HxWx3 (bgr8) uint8."""

    image: np.ndarray
    encoding: str = "bgr8"
    frame_id: str = "camera"
    dropped: int = 0  # frames the source dropped since the previous message (newest wins)
    faults: Fault = Fault.NONE  # why an invalid frame is invalid: NO_FRAMES for a silent or lost camera's
    # placeholder (its empty image), else a damaged frame (CORRUPT_FRAME downstream)


@dataclass(slots=True, kw_only=True)
class StabQuality:
    """How well the frame's image-to-ground homography is known."""

    state: StabState = StabState.INIT
    features: int = 0
    inliers: int = 0
    inlier_ratio: float = 0.0
    reproj_px: float = float("nan")
    reproj_cm: float = float("nan")
    corner_px: tuple[float, float] = (float("nan"), float("nan"))
    frame: int = 0  # the corner frame's epoch: it changes when the stabiliser moves the frame (cells are other floor)


class _CellWeights:
    """What the messages over the ground grid, whose cells may carry weights (``counts``), share."""

    __slots__ = ()
    counts: np.ndarray | None
    n_pixels: int

    @property
    def counted_pixels(self) -> int | None:
        """``n_pixels`` where the cells carry ``counts``; None without them: a pixel per mask cell, which the
        receiver counts (such a message's ``n_pixels`` is usually left at 0)."""
        return None if self.counts is None else self.n_pixels


@dataclass(slots=True, kw_only=True)
class GroundPatch(_CellWeights, Message):
    """The observation region of one frame resampled into ground coordinates.

    ``values`` is a float32 array over the cells of a fixed ground grid in the
    corner frame (layout owned by ``vehicle_nlos.geometry``); ``mask`` marks
    the cells that this frame observed. ``H`` is the frame's image-to-ground
    homography (3x3, ground ~ H @ [u, v, 1]).
    """

    values: np.ndarray
    mask: np.ndarray
    H: np.ndarray
    quality: StabQuality = field(default_factory=StabQuality)
    n_pixels: int = 0  # image pixels that fell in the observation region
    # int32 weight of each cell: the inverse noise variance of its value, in pixels. Binning pixels, the pixels in
    # it (the counts add up to n_pixels); through texels, the pixels they cover, at least 1 (ground_raster.py).
    # None: 1 per mask cell
    counts: np.ndarray | None = None
    # what cornercam's per-pixel noise estimate (a median over cells of counts x squared value) comes to per unit
    # of pixel noise variance: 1 binning pixels; through texels ~0.3 where most cells are sub-pixel, up to ~1.3
    # for texels much coarser than the pixels (ground_raster.py)
    noise_gain: float = 1.0
    rho_range: tuple[float, float] | None = None  # (rho_min, rho_max) of the grid's observation region (m)
    faults: Fault = Fault.NONE  # why an invalid patch is invalid, where the camera said (CORRUPT_FRAME)


@dataclass(slots=True, kw_only=True)
class Residual(_CellWeights, Message):
    """Frame minus background over the ground grid; only ``mask`` cells are usable."""

    values: np.ndarray
    mask: np.ndarray
    quality: StabQuality = field(default_factory=StabQuality)
    n_pixels: int = 0  # image pixels in the mask cells
    reset: bool = False  # the background was re-initialised at this frame
    counts: np.ndarray | None = None  # int32 weight of each cell, as `GroundPatch.counts`; None: 1 per mask cell
    noise_gain: float = 1.0  # the patch's (`GroundPatch.noise_gain`)
    faults: Fault = Fault.NONE  # why an invalid residual is invalid (STARTUP, BACKGROUND_RESET; the patch's)


@dataclass(slots=True, kw_only=True)
class BearingProfile(Message):
    """MAP estimate of the hidden 1-D image x(b), per bin with its spread under the noise (``std``) and
    its posterior std."""

    bearings_deg: np.ndarray  # (N,) bin centres, 0..90
    x: np.ndarray  # (N,) MAP estimate (grey levels per radian of bearing)
    std: np.ndarray  # (N,) standard deviation of the MAP x under the noise (cornercam module doc)
    posterior_std: np.ndarray | None = None  # (N,) sqrt(diag) of the eq. 3.5 posterior covariance
    visible: float = 0.0  # MAP estimate of L_v (the constant column)
    noise: float = float("nan")  # per-pixel noise std estimate (sqrt(lambda))
    n_pixels: int = 0
    quality: StabQuality = field(default_factory=StabQuality)
    faults: Fault = Fault.NONE  # upstream reasons an invalid profile is invalid (from the residual)


@dataclass(slots=True, kw_only=True)
class Detection(Message):
    """The detector's decision for one frame, plus the health the CAN status reports."""

    level: AlertLevel = AlertLevel.UNAVAILABLE
    bearing_deg: float = 0.0
    bearing_rate_dps: float = 0.0
    confidence: float = 0.0  # 0..1
    amplitude: float = 0.0  # the target's penumbra step (grey levels)
    amplitude_trend_per_s: float = 0.0  # d(ln amplitude)/dt: > 0 while the target gets closer
    snr: float = 0.0
    faults: Fault = Fault.NONE
    noise: float = float("nan")
    n_pixels: int = 0
    stab_state: StabState = StabState.INIT


@dataclass(slots=True, kw_only=True)
class CanStatus(Message):
    """What the CAN node sent and how the bus is doing (for recording and tests)."""

    level: AlertLevel = AlertLevel.UNAVAILABLE
    frames_sent: int = 0
    send_errors: int = 0
    faults: Fault = Fault.NONE
    frame_rate: float = 0.0
    stab_state: StabState = StabState.INIT  # as NLOS_STATUS says them (LOST, 0, NaN while the camera is silent)
    n_pixels: int = 0
    noise: float = math.nan
