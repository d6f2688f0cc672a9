"""The observation region sampled through a raster of ground texels fixed in the corner frame.

`GroundRaster` is a `geometry.GroundSampler` (same polar grid, same ``sample`` /
``counts`` / ``patch``) that does not scatter image pixels by their centres. Each
frame is warped onto square texels of ``texel_m`` metres that cover the region
(bilinear, ``cv2.remap``), and a map made once bins the texels into the grid's
cells: a cell's value is the mean of its texels.

Why: on a moving camera the pixel grid slides over the floor texture, and which
pixels' centres fall in a cell changes from frame to frame. A cell's mean then
jumps with the texture (a floor texel of 12% contrast against a penumbra of
0.1%), and the background, an average per cell, keeps none of it steady. A
texel stays on the same piece of floor, so the frame's interpolated texture at
a texel is nearly the same from frame to frame and the background cancels it.
Measured on the committed drives, the temporal std of the background residual
(an EMA per cell, as `background`) per 2-deg psi group, median over groups:

- moving_empty (640x360): 0.48 grey binning pixels, 0.20 through 1 cm texels,
  with the true homographies and with the stabiliser's alike (so it is the
  sampling, not the tracking); 5 mm texels gave the same;
- parked_empty: 0.087 and 0.081.

(tests/test_ground_raster.py shows the mechanism on a synthetic floor: a cell's
spread 1.40 grey binning pixels, 0.15 through texels.) It is the stabiliser's
default (texels from the pixel footprint, at most ``sample_raster_m`` = 7 mm;
0 bins pixels). End to end, against binning pixels, it flags more approaches in
time (committed drives 4/15 against 1/15; 16/60 start runs against 6/60; at
960x540 8/24 both) with as many negatives clean or more (40/40 both at
640x360, 40/40 against 38/40 at 960x540; Texel size, below), at a bearing error
at the first alert of 2.1 deg median against 2.6. Part of
it is on parked drives, where nothing slides: near the corner the cells are
smaller than a pixel and binning leaves most of them empty, while every texel
gives its cell a value.

Not done: a Gaussian low-pass of the texels on the floor (so that a floor
point's value would not change as the camera's footprint there shrinks, which
the simulator's mip-mapped floor does): at 4 cm sigma it cut moving_empty's
residual a quarter, but lost an in-time detection and gave a false alarm on
a negative drive (1 cm texels, bench/detection).

Counts. A cell's count is its weight, the inverse noise variance of its value
in pixels (`msgs.GroundPatch`), not a number of pixels. Texels are not
independent samples: finer than the pixels, several share one; coarser, each is
one bilinear sample, whose noise variance is (2/3)^2 of a pixel's on average
over where it falls (``TEXEL_MAX_PIXELS`` = 2.25). So a texel is worth the
pixels it covers, ``texel_m^2`` over the pixel's ground footprint there
(``|det H| / w^3``), at most 2.25, and a cell's count is that sum over its texels,
rounded, but at least 1 for a cell with a texel in view. A cell smaller than
a pixel holds bilinear samples of the same few pixels: its value's noise
variance is about a third of a pixel's (0.34 measured), not more, but its
neighbours share those pixels, so a larger weight would count them again.
Neighbouring sub-pixel cells are still counted as independent; the inference's
noise per group of psi bins (`cornercam`, measured on the data) absorbs that.
The one figure it does not absorb is the per-pixel noise (`cornercam`'s
``lambda``, NOISE on NLOS_STATUS), a median over cells of the weight times the
squared residual: where most cells are sub-pixel (95% of a parked 640x360
view's) that median is ~0.3 of the pixel variance. So the maps also carry the
**noise gain**, what that median comes to per unit of pixel noise variance
through these texels: white noise of variance 1 (a fixed image, seeded, so a
replay repeats it) sampled through the maps on a fixed random sixteenth of the
cells, ~0.15 ms a new ``H`` (within ~6% of all cells' figure while most of the
region is in view, ~20% as it leaves the view). `cornercam` divides its median by it. Measured: white pixel
noise of std 2.02 reads 2.09 at 640x360 and 2.03 at 960x540 (1.21 and 1.23
without the gain; binning pixels 1.99, 1.98); on the drives (first 6 s),
parked_approach_lossless 1.61 (binning pixels 1.66; 0.94 without the gain),
parked_empty 1.28 (1.19), moving_approach 2.54 (1.87): a moving camera's
residual also holds floor-texture error that is smooth within a pixel, which
the gain, right for noise independent from pixel to pixel, scales up with it.
Restricting the median to cells of 2 or more pixels instead leaves too few
cells at 640x360 (none on moving_empty).
``n_pixels`` stays the image pixels the texels in view cover (uncapped), which
the background and the inference report and test against ``min_pixels``, so a
far, coarse view is not made available by its many sub-pixel cells (a moving
drive's first frame: 2.6k pixels in 18k cells). Two other weights, measured
(bench/detection_starts, 1 cm texels): each texel's share of its pixels (the
counts then add up to the pixels, fractional) 1/60 runs in time against 12/60
for this rule; a cap at 1 pixel per texel instead of 2.25 flagged
moving_walking_away APPROACHING as the car neared the corner (bench/detection),
which 2.25 did in one start run of four (the cap's only effect on those drives;
all at 1 cm texels). Texels outside the frame or behind the camera (the module
doc of `geometry`: the sign of ``w``) are left out, so a cell's value is the
mean of the texels seen.

Texel size (``texel_m`` None, what the stabiliser node uses): the side of the finest
ground footprint of a region pixel at the first homography, at most the node's
``sample_raster_m`` (7 mm) and at least 2 mm. Coarser than the pixels, texels
leave pixels unused (a texel is one bilinear sample); finer, they cost more and
add nothing a pixel does not have. A moving camera's footprint shrinks as it
nears the corner, so a texel fixed at its far first view ends up coarser than
the pixels: the bound of 7 mm is for that. On the sim's cameras: 7 mm parked
at 640x360 (finest footprint 9 mm) and on every moving drive, 6 mm parked at
960x540. Measured (bench/detection_starts, 4 start runs a drive: the committed
640x360 drives, and 16 of their scenarios rendered at 960x540 (the 8 moving
ones and 8 parked: approach, two_people and six negatives); with
corner_inference's 5-frame warm-up and ``detector.rate_sigma`` 2, before 1.5):

=====================  ==============  ==============  ================
texel                  640x360 in      640x360         960x540 in time
                       time / clean    reseeds         / clean
=====================  ==============  ==============  ================
binning pixels         6/60, 40/40     4/45, 30/30     8/24, 38/40
footprint, at most 1cm 13/60, 40/40    7/45, 30/30     8/24, 36/40
footprint, at most 7mm 16/60, 40/40    3/45, 29/30     8/24, 40/40
=====================  ==============  ==============  ================

(Reseeds: `bench/detection.py --reseed 1000/2000/3000`, one run each. The
false alarms: at 1 cm moving_walking_away at 960x540 from 6.7-6.9 s in all four
runs, as the car passes the corner; with 7 mm texels
parked_cheap_camera_empty_seed2113 at 3.13 s, a noise track; binning pixels
parked_cheap_camera_empty at 960x540 at 4.57 s in two runs. bench/detection's
committed drives: 4/15 in time through 7 mm texels, 1/15 binning pixels. A
fixed 1 cm texel, measured with the old 30-frame warm-up only, was no better
than the footprint at most 1 cm.)

Cost: for a new ``H`` (`compute_maps`, which the stabiliser's tracker process
runs, as it runs `GroundSampler.compute_maps`) the texels' pixel positions,
their validity and the counts; per frame (`sample`) one remap of the texels and
one weighted ``bincount``. A repeated ``H`` (a parked camera) reuses the first
part. One ``cv2.warpPerspective`` of the whole texel square instead of the maps
and the remap (the view's edge as per-row bounds on the square) gives nearly the
same cells (a frame's largest difference 0.005 grey in the median, up to 3 grey
in a few cells at the view's edge), but on one OpenCV thread it is slower: at
1280x720, 5.7 against 3.9 ms for a new ``H``. The warp costs as much as the
remap of the same texels, and the weights and the in-view test remain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vehicle_nlos.errors import GeometryError
from vehicle_nlos.geometry import GroundSampler, PolarGrid, as_homography, front_sign
from vehicle_nlos.stats import CHI2_1_MEDIAN, median

_ROW = 256  # texels per row of the remap maps (cv2.remap takes at most 32767 columns)
TEXEL_RANGE_M = (0.002, 0.1)  # finer: millions of texels over a 3 m region, for no pixel footprint that small
# a bilinear sample's noise variance is (2/3)^2 of a pixel's, averaged over where it falls between four pixels:
# a texel coarser than the pixels is worth 2.25 pixels however many it spans (module doc: Counts)
TEXEL_MAX_PIXELS = 2.25
NOISE_GAIN_SHARE = 1 / 16  # share of the cells whose texels measure the noise gain (module doc: Counts)
_NOISE_SEED = 20261218  # the white noise image of the noise gain: the same every run


def _rows(values: np.ndarray, offset: float = 0.0) -> np.ndarray:
    """float32 ``values - offset`` in rows of `_ROW` (zero-padded), as cv2.remap takes maps."""
    m = np.zeros(-(-values.size // _ROW) * _ROW, np.float32)
    np.subtract(values, np.float32(offset), out=m[:values.size])
    return m.reshape(-1, _ROW)


@dataclass(slots=True)
class TexelMaps:
    """Where the texels fall in the image for one homography: `GroundRaster.compute_maps` makes them,
    `GroundRaster.adopt` takes ones made elsewhere (the stabiliser's tracker process)."""

    H: np.ndarray
    map_u: np.ndarray  # (rows, _ROW) float32 image columns of the texels in view, crop coordinates
    map_v: np.ndarray
    crop: tuple[int, int, int, int]  # v0, v1, u0, u1 of the image rows and columns those texels read
    n: int  # texels in view
    cell: np.ndarray  # (n,) intp cell of each texel in view
    inv_texels: np.ndarray  # flat float64 1 / texels per cell (0 where none)
    counts: np.ndarray  # (n_rho, n_psi) int32 weights in pixels, at least 1 where a texel is seen (module doc)
    n_pixels: int  # image pixels the texels in view cover
    noise_gain: float  # median of counts x (cell mean of unit white noise)^2 per chi-square(1) median (module doc)

    def to_parts(self) -> tuple[dict[str, np.ndarray], dict[str, object]]:
        """``(arrays, meta)`` that `from_parts` makes these maps again from (the tracker process's ring)."""
        return ({"map_u": self.map_u, "map_v": self.map_v, "cell": self.cell, "inv_texels": self.inv_texels,
                 "counts": self.counts}, {"H": self.H, "crop": self.crop, "n": self.n, "n_pixels": self.n_pixels,
                                   "noise_gain": self.noise_gain})

    @classmethod
    def from_parts(cls, arrays: dict[str, np.ndarray], meta: dict[str, object]) -> TexelMaps:
        """The maps `to_parts` gave ``arrays`` and ``meta`` of, copied out of ``arrays`` (views of the tracker
        process's ring, which the next frames overwrite): one copy each, the cell's cast to intp being its copy."""
        return cls(map_u=arrays["map_u"].copy(), map_v=arrays["map_v"].copy(), cell=arrays["cell"].astype(np.intp),
                   inv_texels=arrays["inv_texels"].copy(), counts=arrays["counts"].copy(), **meta)


@dataclass
class GroundRaster(GroundSampler):
    """`GroundSampler` through ground texels of ``texel_m`` metres (module doc); ``texel_m`` None: the side of
    the finest ground footprint of a region pixel under ``H0``, at most ``largest_texel_m`` and at least
    ``TEXEL_RANGE_M[0]`` (module doc: Texel size), found in the pass over the region's pixels that chooses
    the grid (and then ``texel_m`` holds it)."""

    texel_m: float | None = 0.005
    largest_texel_m: float = TEXEL_RANGE_M[1]
    _X: np.ndarray = field(init=False, repr=False)  # (T,) ground X of the region's texel centres
    _Y: np.ndarray = field(init=False, repr=False)  # (T,) ground Y
    _cells: np.ndarray = field(init=False, repr=False)  # (T,) intp cell of each texel
    _all: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False)  # texels per cell and 1 / that, all in view
    # the noise gain's texels (indices into _X), their cell numbered among the measuring cells, and those cells'
    # flat indices
    _gain: tuple[np.ndarray, np.ndarray, np.ndarray] = field(init=False, repr=False)
    _noise: np.ndarray = field(init=False, repr=False)  # (h, w) float32 white noise of variance 1
    _texels: TexelMaps | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        lo, hi = TEXEL_RANGE_M
        for name in ("texel_m", "largest_texel_m"):
            size = getattr(self, name)
            if size is not None and not lo <= size <= hi:
                raise GeometryError(f"texel size {size!r} m: expected {lo}-{hi} m")
        if self.block != 1:
            raise GeometryError("a ground raster samples texels, not pixel blocks (block must be 1)")
        super().__post_init__()
        r = self.region
        n = int(np.ceil(r.rho_max / self.texel_m))
        centres = (np.arange(n) + 0.5) * self.texel_m
        X, Y = np.meshgrid(centres, -centres)  # the region's quadrant: X >= 0, Y <= 0
        rho = np.hypot(X, Y)
        inside = (rho >= r.rho_min) & (rho <= r.rho_max)
        psi = np.arctan2(X[inside], -Y[inside])
        self._cells = self.grid.cell_index(psi, rho[inside], inside=True)
        self._all = self._texels_per_cell(self._cells)
        self._X, self._Y = (np.ascontiguousarray(c[inside], dtype=np.float32) for c in (X, Y))
        rng = np.random.default_rng(_NOISE_SEED)
        share = np.flatnonzero((rng.random(self.grid.n_psi * self.grid.n_rho) < NOISE_GAIN_SHARE)[self._cells])
        cells, local = np.unique(self._cells[share], return_inverse=True)
        self._gain = (share, local, cells)
        self._noise = rng.standard_normal(self.image_shape[:2], dtype=np.float32)

    def _choose_grid(self, areas: np.ndarray | None = None) -> PolarGrid:
        if self.texel_m is None:
            areas = self.footprint_areas(self.H0)
            self.texel_m = float(np.clip(np.sqrt(areas.min()), TEXEL_RANGE_M[0], self.largest_texel_m))
        return super()._choose_grid(areas)

    def maps_parts(self) -> tuple[tuple[str, int, type], ...]:
        """``(name, most elements, dtype)`` of each array of `compute_maps`'s maps' `TexelMaps.to_parts`."""
        texels, cells = self._X.size, self.grid.n_psi * self.grid.n_rho
        padded = -(-texels // _ROW) * _ROW
        return (("map_u", padded, np.float32), ("map_v", padded, np.float32), ("cell", texels, np.int32),
                ("inv_texels", cells, np.float64), ("counts", cells, np.int32))

    def adopt(self, maps: TexelMaps) -> None:
        """Use ``maps`` (from `compute_maps` of a raster made alike) for the next sample of ``maps.H``;
        maps of the ``H`` already cached are ignored, as in `GroundSampler.adopt`."""
        if not isinstance(maps, TexelMaps) or maps.inv_texels.size != self.grid.n_psi * self.grid.n_rho:
            raise GeometryError(f"{type(maps).__name__} do not fit this raster's {self.grid.shape} grid of texels")
        if self._texels is None or not np.array_equal(self._texels.H, maps.H):
            self._texels = maps

    def counts(self, H: np.ndarray) -> np.ndarray:
        """Weight of each cell in pixels, ``(n_rho, n_psi)`` int32, for homography ``H`` (module doc: Counts)."""
        return self._texels_for(H).counts

    def noise_gain(self, H: np.ndarray) -> float:
        """The per-pixel noise estimate's gain through these texels under ``H`` (module doc: Counts)."""
        return self._texels_for(H).noise_gain

    def sample(self, image: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """``(values, mask, n_pixels)``: cell means (float32, 0 where masked) of ``image`` under ``H``."""
        self._check_size(image)
        t = self._texels_for(H)
        if t.n == 0:  # the region is out of view
            return np.zeros(self.grid.shape, np.float32), np.zeros(self.grid.shape, bool), 0
        v0, v1, u0, u1 = t.crop
        crop = image[v0:v1, u0:u1]
        if crop.ndim == 3:  # bgr8: the channels' equal-weight mean (geometry's module doc, Colour)
            crop = crop.mean(axis=2, dtype=np.float32)
        texels = cv2.remap(crop.astype(np.float32, copy=False), t.map_u, t.map_v, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE).ravel()[:t.n]
        sums = np.bincount(t.cell, weights=texels, minlength=t.inv_texels.size)
        mask = t.counts > 0
        values = np.where(mask, (sums * t.inv_texels).reshape(self.grid.shape), 0.0).astype(np.float32)
        return values, mask, t.n_pixels

    def _texels_for(self, H: np.ndarray) -> TexelMaps:
        H = np.asarray(H, dtype=np.float64)
        t = self._texels
        if t is not None and np.array_equal(t.H, H):
            return t
        self._texels = t = self.compute_maps(H)
        return t

    def compute_maps(self, H: np.ndarray) -> TexelMaps:
        """Pixel positions, validity and counts of the texels under ``H`` (what a new ``H`` costs), not cached."""
        H = as_homography(H)
        h, w = self.image_shape
        G = np.linalg.inv(H).astype(np.float32)  # float32: positions within 2e-4 px of float64, in 1/2-3/4 the time
        X, Y = self._X, self._Y
        wt = G[2, 0] * X + G[2, 1] * Y + G[2, 2]  # row by row: a (3, 3) @ (3, T) product was 8x slower
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (G[0, 0] * X + G[0, 1] * Y + G[0, 2]) / wt
            v = (G[1, 0] * X + G[1, 1] * Y + G[1, 2]) / wt
        front = front_sign(H, self.image_shape)
        box = u.min(), u.max(), v.min(), v.max()  # NaN (a texel on the horizon) fails every test below
        all_u, all_v, seen = u, v, None  # every texel's position, and which are in view (None: all)
        if (wt.min() > 0 if front > 0 else wt.max() < 0) and box[0] >= 0 and box[1] <= w - 1 and box[2] >= 0 \
                and box[3] <= h - 1:  # the whole region in view: no mask, no gather, no count
            cell, (texels, inv) = self._cells, self._all
        else:
            seen = (np.sign(wt) == front) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            idx = np.flatnonzero(seen)
            u, v, wt, cell = u.take(idx), v.take(idx), wt.take(idx), self._cells.take(idx)  # take: 2/3 of a[idx]'s time
            texels, inv = self._texels_per_cell(cell)
            box = (u.min(), u.max(), v.min(), v.max()) if idx.size else None
        n = cell.size
        if n:
            u0, v0 = int(np.floor(box[0])), int(np.floor(box[2]))
            u1, v1 = min(w, int(np.ceil(box[1])) + 2), min(h, int(np.ceil(box[3])) + 2)
        else:
            u0 = v0 = u1 = v1 = 0
        # pixels a texel covers: its area over the ground footprint of a pixel there, |det H| / w^3, where
        # w = H[2] . (u, v, 1) is 1 / wt for the pixel G maps the texel to
        r = np.abs(wt, dtype=np.float64)
        covered = r * r
        covered *= r
        np.divide(self.texel_m ** 2 / abs(np.linalg.det(H)), covered, out=covered)
        sampled = np.bincount(cell, weights=np.minimum(covered, TEXEL_MAX_PIXELS), minlength=texels.size)
        # a cell with texels has a weight of at least 1; one without has none (its sum is 0)
        counts = np.maximum(np.rint(sampled), texels > 0).astype(np.int32).reshape(self.grid.shape)
        gain = self._noise_gain(all_u, all_v, seen, counts)
        return TexelMaps(H=H.copy(), map_u=_rows(u, u0), map_v=_rows(v, v0), crop=(v0, v1, u0, u1), n=int(n),
                       cell=cell, inv_texels=inv, counts=counts, n_pixels=int(round(float(covered.sum()))),
                       noise_gain=gain)

    def _noise_gain(self, u: np.ndarray, v: np.ndarray, seen: np.ndarray | None, counts: np.ndarray) -> float:
        """Median over the measuring share of the cells in view of weight x (cell mean of the unit white noise
        image)^2, per chi-square(1) median: ``u``, ``v`` every texel's image position, ``seen`` which are in view
        (None: all), ``counts`` the cells' weights. NaN with fewer than 16 such cells in view."""
        share, cell, flat = self._gain
        if seen is not None:
            share, cell = share[seen.take(share)], cell[seen.take(share)]
        texels = np.bincount(cell, minlength=flat.size)
        has = texels > 0
        if np.count_nonzero(has) < 16:
            return math.nan
        noise = cv2.remap(self._noise, _rows(u.take(share)), _rows(v.take(share)), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE).ravel()[:cell.size]
        means = np.bincount(cell, weights=noise, minlength=flat.size)[has] / texels[has]
        return median(counts.ravel().take(flat[has]) * means * means) / CHI2_1_MEDIAN

    def _texels_per_cell(self, cell: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texels per cell (flat) of the texels in ``cell``, and float64 1 / that (0 where none)."""
        texels = np.bincount(cell, minlength=self.grid.n_psi * self.grid.n_rho)
        return texels, self._inverse_counts(texels, np.float64)
