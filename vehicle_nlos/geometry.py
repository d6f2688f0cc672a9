"""Corner-frame geometry: the observation region, homographies, the ground grid.

Conventions are those of ``shared/spec/drive-format.md``: ground points are
metres in the corner frame (origin at the foot of the corner edge, building in
``X < 0, Y < 0``), the image-to-ground homography maps a pixel ``[u, v, 1]`` to
``ground ~ H @ [u, v, 1]``, the floor angle of a point is ``psi = atan2(X, -Y)``
(0 along the wall, pi/2 along +X) and ``rho`` its distance from the corner.
Angles are radians in code; ``*_deg`` names say when they are degrees.

Front and back of the camera. ``H`` is only known up to scale (and sign), so
the sign of the third homogeneous coordinate ``w`` of ``H @ [u, v, 1]`` does not
say on its own which side of the horizon is real ground. We fix it with one
assumption that holds for any camera that sees the floor and is not rolled by
more than 90 deg: the bottom-centre pixel of the image sees the ground in front
of the camera. A ground point is in front when its ``w`` has that pixel's sign
(for ground-to-image mapping with ``inv(H)`` the same sign rule holds, because
``w_pixel = s / depth`` and ``w_ground = depth / s`` share the sign of ``s``).

The ground grid (`PolarGrid`, `GroundSampler`). The corner-camera model depends
on psi only, so the grid is polar: ``n_psi`` equal psi bins over 0..90 deg
(columns) by ``n_rho`` equal rho bins over ``rho_min..rho_max`` (rows); values
are ``(n_rho, n_psi)`` float32 arrays, the ground patch as a picture with the
wall on the left. The grid is FIXED in the corner frame (chosen once from the
first homography ``H0``), so a moving camera keeps its background in ground
coordinates. Every image pixel whose centre falls in the region is scattered
into the one cell that contains its ground point; a cell's value is the mean of
its pixels and ``counts`` says how many there were. Nothing is interpolated and
nothing is dropped: the number of independent samples is exactly the number of
region pixels (``counts.sum() == n_pixels``), and a cell mean of ``n`` pixels
has noise variance ``lambda / n``, which the inference uses as its weight.
Cells without a pixel are masked. Cell size: the side of the median ground
footprint of a region pixel at ``H0`` in rho, and at least ``min_psi_bins``
(default 360, 0.25 deg) psi bins, so snapping a pixel's psi to its bin centre
moves it by at most 0.125 deg (biasing x by < 0.02 std, tested). Measured for
rho 0.3-3 m: 960x540 -> 41.8k pixels in 79.6k cells (221 x 360), 1280x720 ->
74.3k pixels in 106k cells; 57-63% of the cells are empty, mostly near the
corner where 0.25 deg is a millimetre: they cost memory passes (the background
is O(cells)), not information. A moving camera recomputes the pixel -> cell
maps each frame (bench/cornercam.py, one core: ~1.1 ms at 960x540, ~1.8 ms at
1280x720, maps and scatter together; 2x that when the other core is busy); a
parked one reuses them and then scatters with one sparse mat-vec (~0.1-0.2 ms).

Pixel blocks (``GroundSampler(block=k)``, k a power of two; off by default).
The image is sampled in ``k x k`` pixel blocks: each block's sum (exact, in
uint16) is scattered as one sample by its centre, and ``counts`` /
``n_pixels`` still count pixels (a block adds ``k^2``), so a cell's value is
the mean of its pixels with noise variance ``lambda / n``. The cells are
chosen from the block's footprint (``k`` times the pixel's side), and a block
on a cell edge goes whole to one side. The per-frame maps of a moving or
vibrating camera then cost O(blocks): a 960x540 replay went from 58 to 74
frames/s (tracker process CPU 15.9 -> 10.6 ms a frame). Every pixel is still
summed, but sensitivity is lost all the same. On parked drives rendered at
960x540, 2x2 blocks raised the null spread of the detector's step statistic
from 0.053 to 0.060 grey. They also lowered the per-frame SNR at the true
bearing: 2.38 -> 2.06 at 1 s before emergence, and 3.40 -> 2.80 at 0.5 s.
Pixels on the blocks' coarser grid lose nothing (0.055; 2.37 / 3.36), so the
loss comes from the blocks themselves. The likely cause: a vibrating
camera's texture hops between cells four pixels at a time. Hence
`block_for` (the stabiliser node's ``sample_max_width``) is opt-in, for a
computer that cannot otherwise keep up.

Colour. ``mono8`` images are used as they are. For ``bgr8`` the three channels
are averaged with equal weights before scattering. With independent channel
noise of std s, the equal-weight mean has noise variance s^2/3 = 0.333 s^2
while Rec.601 luma (0.299 R + 0.587 G + 0.114 B) has 0.447 s^2: luma would
need 34% more pixels for the same SNR on a grey penumbra. Per-channel
inference would cost three ground patches, backgrounds and inversions (3x the
time) to recover a colour the warning does not need; its three profiles
combined optimally for an achromatic target are again the channel mean.
Where channels are fully correlated (a video decoded from a grey Y plane) both
weightings give the same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import cv2
import numpy as np

from vehicle_nlos import msgs
from vehicle_nlos.errors import GeometryError

if TYPE_CHECKING:
    import scipy.sparse

HALF_PI = math.pi / 2
PHASE_ERROR = 2.5e-4  # rad: bound on cv2.phase's error (its polynomial atan2: 1.67e-4 measured; a test checks)


@dataclass(frozen=True, slots=True)
class Region:
    """Observation region: the quarter annulus ``rho_min <= rho <= rho_max``, psi 0..90 deg."""

    rho_min: float = 0.3
    rho_max: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rho_min) and math.isfinite(self.rho_max)
                and 0.0 <= self.rho_min < self.rho_max):
            raise GeometryError(f"observation region rho_min={self.rho_min}, rho_max={self.rho_max}: "
                                "expected 0 <= rho_min < rho_max (metres)")

    @property
    def area(self) -> float:
        """Ground area in m^2."""
        return math.pi / 4 * (self.rho_max ** 2 - self.rho_min ** 2)

    def contains(self, psi: np.ndarray, rho: np.ndarray) -> np.ndarray:
        return (psi >= 0.0) & (psi <= HALF_PI) & (rho >= self.rho_min) & (rho <= self.rho_max)


def as_homography(H: np.ndarray) -> np.ndarray:
    """``H`` as a finite, invertible float64 3x3 array, or GeometryError."""
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise GeometryError(f"homography must be a finite 3x3 matrix, got shape {H.shape}")
    if is_singular(H):
        raise GeometryError("homography is singular")
    return H


def is_singular(H: np.ndarray) -> bool:
    """``H`` (3x3) is singular to working precision, whatever its scale (a homography is only known up to one)."""
    scale = float(np.abs(H).max())
    return not scale > 0 or abs(float(np.linalg.det(H / scale))) <= 1e-15


def apply_homography(H: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x', y', w)`` with ``[x'w, y'w, w] = H @ [x, y, 1]``; ``w`` keeps the sign (front/back)."""
    dtype = np.result_type(x, y, np.float32)
    h = np.asarray(H, dtype=dtype)
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / w
        xp = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) * inv
        yp = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) * inv
    return xp, yp, w


def pixels_to_ground(H: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground ``(X, Y, w)`` of pixels ``(u, v)`` under the image-to-ground homography ``H``."""
    return apply_homography(H, u, v)


def ground_to_pixels(H: np.ndarray, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel ``(u, v, w)`` of ground points under the image-to-ground homography ``H`` (uses its inverse)."""
    return apply_homography(np.linalg.inv(as_homography(H)), X, Y)


def ground_to_polar(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(psi, rho)``: ``psi = atan2(X, -Y)`` (radians, 0 along the wall), ``rho = hypot(X, Y)``."""
    return np.arctan2(X, -Y), np.hypot(X, Y)


def polar_to_ground(psi: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `ground_to_polar`: ``X = rho sin psi``, ``Y = -rho cos psi``."""
    return rho * np.sin(psi), -rho * np.cos(psi)


def front_sign(H: np.ndarray, image_shape: tuple[int, ...]) -> float:
    """Sign of ``w`` for ground in front of the camera (from the bottom-centre pixel, see module doc)."""
    h, wdt = image_shape[:2]
    w = H[2, 0] * (wdt - 1) / 2.0 + H[2, 1] * (h - 1) + H[2, 2]
    if w == 0.0:
        raise GeometryError("the horizon of the homography passes through the bottom of the image")
    return math.copysign(1.0, w)


def region_outline_ground(region: Region, n: int = 64) -> np.ndarray:
    """Closed outline of the quarter annulus, ``(2n + 1, 2)`` ground points (outer arc, then inner)."""
    psi = np.linspace(0.0, HALF_PI, n)
    rho = np.concatenate([np.full(n, region.rho_max), np.full(n, region.rho_min)])
    psis = np.concatenate([psi, psi[::-1]])
    X, Y = polar_to_ground(psis, rho)
    pts = np.stack([X, Y], axis=1)
    return np.vstack([pts, pts[:1]])


def region_hull(region: Region, n: int = 16) -> list[tuple[float, float]]:
    """Ground polygon (open, ``2n + 2`` vertices) that contains the whole quarter annulus: the outer arc
    by its circumscribed polygon, the inner one by chords (they cut into the disc inside it)."""
    psi = np.linspace(0.0, HALF_PI, n + 1)
    outer = polar_to_ground(psi, np.full(n + 1, region.rho_max / math.cos(HALF_PI / n / 2)))
    inner = polar_to_ground(psi[::-1], np.full(n + 1, region.rho_min))
    return list(zip(np.concatenate([outer[0], inner[0]]).tolist(), np.concatenate([outer[1], inner[1]]).tolist()))


def clip_polygon(polygon: list[tuple[float, float]], planes: list[tuple[float, float, float]]
                 ) -> list[tuple[float, float]]:
    """The polygon ``polygon`` (vertices in order, closed implicitly) cut to ``a x + b y + c >= 0`` for
    each ``(a, b, c)`` of ``planes`` (Sutherland-Hodgman); empty when nothing is left.

    Plain Python on purpose: a few dozen vertices, where each numpy call would cost more than the loop.
    """
    for a, b, c in planes:
        d = [a * x + b * y + c for x, y in polygon]
        if not d or min(d) >= 0:
            continue
        cut = []
        for (p, dp), (q, dq) in zip(zip(polygon, d), zip(polygon[1:] + polygon[:1], d[1:] + d[:1])):
            if dp >= 0:
                cut.append(p)
            if (dp >= 0) != (dq >= 0):
                t = dp / (dp - dq)
                cut.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        polygon = cut
    return polygon


def region_outline_px(H: np.ndarray, region: Region, n: int = 64) -> np.ndarray:
    """The region's outline projected into the image: ``(2n + 1, 2)`` float pixels ``(u, v)`` (for overlays)."""
    g = region_outline_ground(region, n)
    u, v, _ = ground_to_pixels(H, g[:, 0], g[:, 1])
    return np.stack([u, v], axis=1)


def _region_samples(region: Region, n_psi: int = 91, n_rho: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground points on a polar lattice over the region with their area weights."""
    psi = (np.arange(n_psi) + 0.5) * HALF_PI / n_psi
    rho = region.rho_min + (np.arange(n_rho) + 0.5) * (region.rho_max - region.rho_min) / n_rho
    P, R = np.meshgrid(psi, rho)
    X, Y = polar_to_ground(P, R)
    return X.ravel(), Y.ravel(), R.ravel() / R.sum()


def visible_fraction(H: np.ndarray, region: Region, image_shape: tuple[int, ...]) -> tuple[float, float]:
    """``(in_frame, behind)``: area fractions of the region that land inside the frame / behind the camera."""
    H = as_homography(H)
    X, Y, wgt = _region_samples(region)
    u, v, w = ground_to_pixels(H, X, Y)
    front = np.sign(w) == front_sign(H, image_shape)
    h, wdt = image_shape[:2]
    inside = front & (u >= -0.5) & (u <= wdt - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    return float(wgt[inside].sum()), float(wgt[~front].sum())


def validate_homography(H: np.ndarray, region: Region, image_shape: tuple[int, ...], *,
                        min_visible: float = 0.5) -> float:
    """Check that ``H`` shows the region in front of the camera and mostly in the frame.

    Returns the fraction of the region's area inside the frame. Raises
    GeometryError with the reason when part of the region is behind the
    camera (the horizon crosses it, or the ground is on the wrong side), or
    when less than ``min_visible`` of it falls in the ``image_shape`` frame.
    """
    inside, behind = visible_fraction(H, region, image_shape)
    h, w = image_shape[:2]
    if behind > 0.0:
        raise GeometryError(f"{behind:.0%} of the observation region (rho {region.rho_min}-{region.rho_max} m) "
                            "is behind the camera: the homography's horizon crosses the region or the ground "
                            "is above the horizon")
    if inside < min_visible:
        raise GeometryError(f"only {inside:.0%} of the observation region (rho {region.rho_min}-{region.rho_max} m) "
                            f"falls inside the {w}x{h} frame (expected at least {min_visible:.0%})")
    return inside


@dataclass(frozen=True, slots=True)
class PolarGrid:
    """Fixed ground grid over the region: ``n_rho`` rows (rho bins) by ``n_psi`` columns (psi bins)."""

    region: Region
    n_psi: int
    n_rho: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n_rho, self.n_psi)

    @property
    def psi_centres(self) -> np.ndarray:
        return psi_bin_centres(self.n_psi)

    def cell_index(self, psi: np.ndarray, rho: np.ndarray, *, inside: bool = False) -> np.ndarray:
        """Flat cell index (``intp``, row-major ``rho_bin * n_psi + psi_bin``) of each point; -1 outside the region.

        ``inside=True``: the caller has already kept only points in the region
        (float rounding right on an edge then goes to the edge's cell).
        """
        r = self.region
        ip = (psi * (self.n_psi / HALF_PI)).astype(np.intp)  # truncation = floor for the points inside
        ir = ((rho - r.rho_min) * (self.n_rho / (r.rho_max - r.rho_min))).astype(np.intp)
        np.clip(ip, 0, self.n_psi - 1, out=ip)  # psi == 90 deg and rho == rho_max belong to the last bin
        np.clip(ir, 0, self.n_rho - 1, out=ir)
        cell = ir
        cell *= self.n_psi
        cell += ip
        if not inside:
            cell[~r.contains(psi, rho)] = -1
        return cell


def binned_angle(a: np.ndarray, b: np.ndarray, n_bins: int) -> np.ndarray:
    """float32 ``arctan2(a, b)`` (radians) of first-quadrant points, as numpy's float32 arctan2 bins it.

    The result falls in the same one of ``n_bins`` equal bins over 0..90 deg (`PolarGrid.cell_index`)
    as ``np.arctan2(a, b)`` would, at a fraction of its cost: numpy's float32 arctan2 (scalar libm,
    ~15-25 ns a point) was most of the per-frame maps of a moving camera, while ``cv2.phase`` (a SIMD
    polynomial, ~0.5 ns) is within `PHASE_ERROR` of it. The points that leaves within that of a bin
    edge (2 PHASE_ERROR / bin width of them: ~11% at 0.25 deg bins) get numpy's arctan2.
    """
    psi = cv2.phase(b, a)
    scale = np.float32(n_bins / HALF_PI)
    f = psi * scale
    off = np.subtract(f, np.rint(f), out=f)
    near = np.flatnonzero(np.abs(off, out=off) < np.float32(PHASE_ERROR * n_bins / HALF_PI))
    psi[near] = np.arctan2(a[near], b[near])
    return psi


def psi_bin_centres(n_psi: int) -> np.ndarray:
    """Centres (radians) of ``n_psi`` equal psi bins over 0..90 deg: the psi of a grid column."""
    return (np.arange(n_psi) + 0.5) * (HALF_PI / n_psi)


def block_for(width: float, max_width: int) -> int:
    """The power of two ``k`` that brings ``width / k`` down to at most ``max_width`` (1 when 0: no limit).

    Halving, not an arbitrary factor: an image (or its region's crop) halves exactly and cheaply
    (an area resize by 2, a 2x2 block sum), and the halves nest."""
    k = 1
    while max_width and width / k > max_width:
        k *= 2
    return k


def channel_sums(a: np.ndarray) -> np.ndarray:
    """uint16 sums of uint8 ``a`` over its last axis (the channels): exact up to 257 channels."""
    return sum((a[..., c] for c in range(1, a.shape[-1])), a[..., 0].astype(np.uint16))


def block_sums(image: np.ndarray, block: int) -> np.ndarray:
    """uint16 sums of ``image`` (uint8, HxW or HxWxC with H and W multiples of ``block``) over
    ``block x block`` pixel blocks and its channels: exact up to 257 pixels x channels a block."""
    s = image.astype(np.uint16) if image.ndim == 2 else channel_sums(image)
    while block > 1:
        s = s[0::2] + s[1::2]
        s = s[:, 0::2] + s[:, 1::2]
        block //= 2
    return s


def footprint_area(H: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ground area (m^2) of the pixel at ``(u, v)``: the Jacobian determinant ``|det H| / |w|^3``."""
    Hn = H / np.cbrt(np.linalg.det(H))  # det 1 (sign kept in w): the formula needs a normalised H
    w = Hn[2, 0] * u + Hn[2, 1] * v + Hn[2, 2]
    return 1.0 / np.abs(w) ** 3


@dataclass(slots=True)
class PixelMaps:
    """Where each region pixel of one homography goes: pixels of the bounding box crop -> cells.

    `GroundSampler.compute_maps` makes them; `GroundSampler.adopt` takes ones made elsewhere
    (the stabiliser's tracker process).
    """

    H: np.ndarray
    box: tuple[int, int, int, int]  # v0, v1, u0, u1 (crop rows, columns)
    inside: np.ndarray  # bool, the crop's shape: which crop pixels are region pixels
    cell: np.ndarray  # intp flat cell index of each region pixel (crop raster order)
    counts: np.ndarray  # int32 (n_rho, n_psi)
    inv_counts: np.ndarray  # float32 flat 1/counts, 0 where a cell has no pixel
    uses: int = 1
    scatter: scipy.sparse.csc_matrix | None = None  # cells x crop pixels, built once H repeats
    block: int = 1  # the crop's pixels are blocks of block x block image pixels (inside, cell: per block)

    @property
    def n_pixels(self) -> int:
        """Image pixels in the region (``counts.sum()``)."""
        return int(self.cell.size) * self.block ** 2

    def to_parts(self) -> tuple[dict[str, np.ndarray], dict[str, object]]:
        """``(arrays, meta)`` that `from_parts` makes these maps again from (the tracker process's ring)."""
        return ({"inside": self.inside, "cell": self.cell, "counts": self.counts, "inv_counts": self.inv_counts},
                {"H": self.H, "box": self.box, "block": self.block})

    @classmethod
    def from_parts(cls, arrays: dict[str, np.ndarray], meta: dict[str, object]) -> PixelMaps:
        """The maps `to_parts` gave ``arrays`` and ``meta`` of, copied out of ``arrays`` (views of the tracker
        process's ring, which the next frames overwrite): one copy each, the cell's cast to intp being its copy."""
        return cls(inside=arrays["inside"].copy(), cell=arrays["cell"].astype(np.intp), counts=arrays["counts"].copy(),
                   inv_counts=arrays["inv_counts"].copy(), **meta)


@dataclass
class GroundSampler:
    """Scatter the region's image pixels into a fixed polar ground grid (see module doc).

    ``GroundSampler(region, image_shape, H0)`` validates ``H0`` (GeometryError
    if the region is behind the camera or mostly off the frame) and chooses the
    grid from its pixel density, unless ``cell_size`` (m) or ``psi_bins`` are
    given; ``block=k`` samples in ``k x k`` pixel blocks (module doc), and then
    everything below works on the image of blocks (``H @ B`` on ``block_shape``,
    crop boxes in block rows and columns). ``sample(image, H)`` returns
    ``(values, mask, n_pixels)`` for one frame and its own homography (pixels
    of a moving camera that fall off the frame or behind the horizon are simply
    absent); ``counts(H)`` the pixels per cell for that homography. Index
    maps are cached for the last ``H``: a parked camera pays the geometry once
    and then ~1 sparse mat-vec/frame.

    Cost of a new ``H`` (a moving camera): the ground point of every pixel of
    the region's bounding box in float32, computed into preallocated buffers
    (allocating and page-faulting fresh temporaries cost as much as the
    arithmetic); the angle (`binned_angle`: cv2.phase, numpy's arctan2 only
    next to a bin edge) and radius only for the pixels that pass the
    trigonometry-free region test; cell indices as ``intp`` (what ``bincount``
    and indexing want, no conversion) and ``1 / counts`` by table look-up.
    The ground points are the same float32 operations in the same order as
    the plain per-pixel formula, so the cells are bit-identical to it (tested).
    The buffers make a sampler single-caller (one node's thread), as its
    map cache already did.
    """

    region: Region
    image_shape: tuple[int, ...]
    H0: np.ndarray
    cell_size: float | None = None
    psi_bins: int | None = None
    min_psi_bins: int = 360
    min_visible: float = 0.5
    block: int = 1
    grid: PolarGrid = field(init=False)
    block_shape: tuple[int, int] = field(init=False)
    _B: np.ndarray = field(init=False, repr=False)  # block (u, v) -> image pixel of the block's centre
    _maps: PixelMaps | None = field(init=False, default=None, repr=False)
    _hull: list[tuple[float, float]] = field(init=False, repr=False)
    _u: np.ndarray = field(init=False, repr=False)  # float32 column coordinates 0..w-1
    _v: np.ndarray = field(init=False, repr=False)  # float32 row coordinates 0..h-1, as a column
    _scratch: dict[str, np.ndarray] = field(init=False, default_factory=dict, repr=False)
    _inv_tables: dict[type, np.ndarray] = field(init=False, default_factory=dict, repr=False)  # `_inverse_counts`

    def __post_init__(self) -> None:
        self.image_shape = tuple(int(s) for s in self.image_shape[:2])
        self.H0 = as_homography(self.H0)
        validate_homography(self.H0, self.region, self.image_shape, min_visible=self.min_visible)
        self._hull = region_hull(self.region)
        k = self.block
        if k not in (1, 2, 4, 8):
            raise GeometryError(f"pixel block {k!r}: expected 1, 2, 4 or 8")
        self.block_shape = h, w = self.image_shape[0] // k, self.image_shape[1] // k
        c = (k - 1) / 2
        self._B = np.array([[k, 0.0, c], [0.0, k, c], [0.0, 0.0, 1.0]])
        self._u = np.arange(w, dtype=np.float32)
        self._v = np.arange(h, dtype=np.float32)[:, None]
        self.grid = self._choose_grid()

    def _choose_grid(self, areas: np.ndarray | None = None) -> PolarGrid:
        """The grid of ``cell_size``, or of the median footprint of the region pixels under ``H0``
        (``areas``: those footprints, when the caller has them)."""
        r = self.region
        size = self.cell_size
        if size is None:
            size = float(np.sqrt(np.median(self.footprint_areas(self.H0) if areas is None else areas)))
        if not (size > 0 and math.isfinite(size)):
            raise GeometryError(f"ground cell size {size!r}: expected a positive number of metres")
        n_rho = max(1, int(round((r.rho_max - r.rho_min) / size)))
        n_psi = self.psi_bins or max(self.min_psi_bins, int(round(HALF_PI * (r.rho_min + r.rho_max) / 2 / size)))
        return PolarGrid(r, int(n_psi), n_rho)

    def footprint_areas(self, H: np.ndarray) -> np.ndarray:
        """Ground area (m^2) of each region pixel (or block) under ``H``; GeometryError if none is in view."""
        (v0, _, u0, _), inside, *_ = self._region_pixels(H)
        if not inside.any():
            raise GeometryError("no image pixel falls in the observation region")
        pv, pu = np.nonzero(inside)
        return footprint_area(H @ self._B, (pu + u0).astype(np.float64), (pv + v0).astype(np.float64))

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape

    def _buffer(self, name: str, shape: tuple[int, int]) -> np.ndarray:
        """A reusable float32 work array of ``shape`` (grown when a larger box needs it)."""
        n = shape[0] * shape[1]
        buf = self._scratch.get(name)
        if buf is None or buf.size < n:
            buf = self._scratch[name] = np.empty(n, np.float32)
        return buf[:n].reshape(shape)

    def _box(self, H: np.ndarray, sign: float) -> tuple[int, int, int, int]:
        """Crop ``(v0, v1, u0, u1)`` holding every region pixel (of ``H`` of blocks); empty when none is seen.

        The box of a polygon around the region (`region_hull`) cut on the ground (`clip_polygon`) to
        the part in front of the camera and in the frame (to one pixel beyond its pixel centres): a
        polygon in front of the camera images to the polygon of its vertices' images (a homography
        keeps lines), so nothing in the region and the frame is left out. Where the horizon crossed
        the region (a camera standing in it) the whole frame used to be taken: 4-10 ms of maps for the
        20-35k region pixels of a 960x540 frame. The frame's edges take up to 40% off the box of a
        region that reaches out of the picture.
        """
        h, w = self.block_shape
        G = sign * np.linalg.inv(H)  # H is checked; w > 0 in front
        g0, g1, g2 = G.tolist()
        planes = [(g2[0], g2[1], g2[2] - 1e-12 * max(map(abs, g2))),  # in front (on the line: at infinity)
                  tuple(a + b for a, b in zip(g0, g2)), tuple(w * b - a for a, b in zip(g0, g2)),  # -1 <= u <= w
                  tuple(a + b for a, b in zip(g1, g2)), tuple(h * b - a for a, b in zip(g1, g2))]  # -1 <= v <= h
        seen = clip_polygon(self._hull, planes)
        if not seen:
            return 0, 0, 0, 0
        wv = [1.0 / (g2[0] * x + g2[1] * y + g2[2]) for x, y in seen]
        u = [(g0[0] * x + g0[1] * y + g0[2]) * r for (x, y), r in zip(seen, wv)]
        v = [(g1[0] * x + g1[1] * y + g1[2]) * r for (x, y), r in zip(seen, wv)]
        u0, u1 = (min(max(x, 0), w) for x in (math.floor(min(u)), math.ceil(max(u)) + 1))
        v0, v1 = (min(max(x, 0), h) for x in (math.floor(min(v)), math.ceil(max(v)) + 1))
        return v0, v1, u0, u1

    def _region_pixels(self, H: np.ndarray) -> tuple[tuple[int, int, int, int], np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
        """Crop box ``(v0, v1, u0, u1)``, the crop's region-pixel mask, and those pixels' ``X``, ``-Y``, ``rho^2``.

        Exactly `pixels_to_ground` in float32 on the crop (same operations in
        the same order), written into reused buffers. In blocks (``H`` of image pixels).
        """
        if self.block > 1:
            H = H @ self._B
        sign = front_sign(H, self.block_shape)
        v0, v1, u0, u1 = box = self._box(H, sign)
        shape = (v1 - v0, u1 - u0)
        uu, vv = self._u[u0:u1], self._v[v0:v1]
        h = H.astype(np.float32)
        wg, inv = self._buffer("w", shape), self._buffer("inv", shape)
        X, Y = self._buffer("x", shape), self._buffer("y", shape)
        np.add(h[2, 0] * uu, h[2, 1] * vv, out=wg)
        wg += h[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(1.0, wg, out=inv)
            np.add(h[0, 0] * uu, h[0, 1] * vv, out=X)
            X += h[0, 2]
            X *= inv
            np.add(h[1, 0] * uu, h[1, 1] * vv, out=Y)
            Y += h[1, 2]
            Y *= inv
        # region test without trigonometry: in front (w has the sign of the front), 0 <= psi <= 90 deg
        # is X >= 0, Y <= 0, and rho_min <= rho <= rho_max on rho^2
        inside = wg > 0 if sign > 0 else wg < 0
        test = np.empty_like(inside)
        r2, sq = inv, wg  # w and 1/w are spent
        np.multiply(X, X, out=r2)
        r2 += np.multiply(Y, Y, out=sq)
        r = self.region
        for op, a, bound in ((np.greater_equal, X, 0), (np.less_equal, Y, 0),
                             (np.greater_equal, r2, r.rho_min ** 2), (np.less_equal, r2, r.rho_max ** 2)):
            inside &= op(a, bound, out=test)
        Yi = Y[inside]
        return box, inside, X[inside], np.negative(Yi, out=Yi), r2[inside]

    def _inverse_counts(self, counts: np.ndarray, dtype: type = np.float32) -> np.ndarray:
        """``1 / counts`` in ``dtype`` (0 where a count is 0), looked up in a table of ``dtype(1.0 / k)``: a third
        of the time of the division and the select."""
        top = int(counts.max(initial=0))
        table = self._inv_tables.get(dtype)
        if table is None or top >= table.size:
            k = np.arange(max(top + 1, 2 * (1 if table is None else table.size)))
            table = self._inv_tables[dtype] = (1.0 / np.maximum(k, 1)).astype(dtype) * (k > 0)
        return table[counts]

    def compute_maps(self, H: np.ndarray) -> PixelMaps:
        """The pixel-to-cell maps of homography ``H`` (what a new ``H`` costs `sample`), not cached."""
        H = as_homography(H)
        box, inside, X, Yneg, r2 = self._region_pixels(H)
        cell = self.grid.cell_index(binned_angle(X, Yneg, self.grid.n_psi), np.sqrt(r2, out=r2), inside=True)
        counts = np.bincount(cell, minlength=self.grid.n_psi * self.grid.n_rho)
        if self.block > 1:
            counts *= self.block ** 2
        return PixelMaps(H=H, box=box, inside=inside, cell=cell, block=self.block,
                         counts=counts.astype(np.int32).reshape(self.grid.shape), inv_counts=self._inverse_counts(counts))

    def _maps_for(self, H: np.ndarray) -> PixelMaps:
        H = np.asarray(H, dtype=np.float64)
        m = self._maps
        if m is not None and np.array_equal(m.H, H):
            m.uses += 1
            if m.scatter is None and m.uses >= 2:  # the camera is still: a sparse scatter matrix pays off
                import scipy.sparse  # here: a tracker process, which never samples, starts 0.2 s sooner without it

                m.scatter = scipy.sparse.csc_matrix(
                    (np.ones(m.cell.size, np.float32), (m.cell, np.flatnonzero(m.inside))),
                    shape=(m.counts.size, m.inside.size))
            return m
        self._maps = m = self.compute_maps(H)
        return m

    def maps_parts(self) -> tuple[tuple[str, int, type], ...]:
        """``(name, most elements, dtype)`` of each array of `compute_maps`'s maps' `PixelMaps.to_parts`."""
        crop, cells = self.block_shape[0] * self.block_shape[1], self.grid.n_psi * self.grid.n_rho
        return (("inside", crop, np.bool_), ("cell", crop, np.int32), ("counts", cells, np.int32),
                ("inv_counts", cells, np.float32))

    def adopt(self, maps: PixelMaps) -> None:
        """Use ``maps`` (from `compute_maps` of a sampler made alike) for the next sample of ``maps.H``.

        They replace the cached maps, as a new ``H`` would (a sampler keeps one); maps of the
        ``H`` already cached are ignored, so the samples are those of a sampler left to itself.
        """
        if maps.inv_counts.size != self.grid.n_psi * self.grid.n_rho or maps.block != self.block:
            raise GeometryError(f"maps of {maps.inv_counts.size} cells in {maps.block} px blocks, this sampler's "
                                f"grid has {self.grid.n_psi * self.grid.n_rho} in {self.block} px blocks")
        if self._maps is None or not np.array_equal(self._maps.H, maps.H):
            self._maps = replace(maps, uses=0, scatter=None)  # not yet used by this sampler

    def counts(self, H: np.ndarray) -> np.ndarray:
        """Image pixels per cell, ``(n_rho, n_psi)`` int32, for homography ``H``."""
        return self._maps_for_peek(H).counts

    def noise_gain(self, H: np.ndarray) -> float:
        """What a median over cells of count x squared value comes to per unit of pixel noise variance (per
        chi-square(1) median), for white pixel noise: 1, a cell's value being the mean of its count of pixels
        (`ground_raster.GroundRaster.noise_gain` is not 1)."""
        return 1.0

    def _maps_for_peek(self, H: np.ndarray) -> PixelMaps:
        m = self._maps
        if m is not None and np.array_equal(m.H, np.asarray(H, dtype=np.float64)):
            return m
        return self._maps_for(H)

    def sample(self, image: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """``(values, mask, n_pixels)``: cell means (float32, 0 where masked) of ``image`` under ``H``."""
        self._check_size(image)
        m = self._maps_for(H)
        v0, v1, u0, u1 = m.box
        k = self.block
        crop = image[v0 * k:v1 * k, u0 * k:u1 * k]
        scale = m.inv_counts
        if k > 1:  # block sums of the channel sums: counts are pixels, so only the channels are left to divide
            if crop.ndim == 3:
                scale = scale / crop.shape[2]
            crop = block_sums(crop, k)
        if m.scatter is not None:
            pixels = crop.reshape(-1, *crop.shape[2:])  # every crop pixel: the matrix picks the region's
        else:
            pixels = crop[m.inside]  # the region's pixels only, in the order of m.cell
        if pixels.ndim == 2:  # bgr8: equal-weight channel mean (module doc), summed exactly in uint16
            scale = scale / pixels.shape[1]
            pixels = channel_sums(pixels)
        if m.scatter is not None:
            sums = m.scatter @ pixels
        else:
            sums = np.bincount(m.cell, weights=pixels, minlength=m.counts.size)
        values = np.multiply(sums, scale, out=sums if sums.dtype == np.float64 else None)
        return values.astype(np.float32, copy=False).reshape(self.grid.shape), m.counts > 0, m.n_pixels

    def _check_size(self, image: np.ndarray) -> None:
        if image.shape[:2] != self.image_shape:
            raise GeometryError(f"image is {image.shape[1]}x{image.shape[0]}, the sampler was made for "
                                f"{self.image_shape[1]}x{self.image_shape[0]}")

    def patch(self, image: np.ndarray, H: np.ndarray, *, stamp: float, seq: int,
              quality: msgs.StabQuality | None = None, valid: bool = True) -> msgs.GroundPatch:
        """The `msgs.GroundPatch` of one frame (values, mask, counts, n_pixels) — what a stabiliser publishes."""
        values, mask, n = self.sample(image, H)
        return msgs.GroundPatch(stamp=stamp, seq=seq, valid=valid, values=values, mask=mask,
                                H=np.asarray(H, dtype=np.float64), counts=self.counts(H),
                                noise_gain=self.noise_gain(H), quality=quality or msgs.StabQuality(), n_pixels=n,
                                rho_range=(self.region.rho_min, self.region.rho_max))
