"""Background of the ground patch: exponential average in ground coordinates.

Thesis 4.1.1: on a moving camera the floor's appearance drifts (viewing angle,
clouds, exposure), so the background is an exponentially decaying average of
recent frames rather than the whole video's mean; and because the average is
kept over the FIXED ground grid of `geometry.PolarGrid`, a cell keeps its
background while the camera moves and the cell slides through the image.

Per cell, with ``a = 1 - exp(-dt / time_constant_s)`` (so dropped frames
weigh correctly): ``bg += max(a, 1/(k+1)) * (y - bg)`` where k is the number of
frames that cell has been observed. A new cell therefore starts from its first
value and is the running mean of its first ``1/a`` frames (no bias toward an
arbitrary start) before becoming an EMA. A cell is used (residual mask) only
once it has ``warmup_frames`` observations: a running mean of k frames adds
``1/k`` to the residual variance and partly contains the current frame.

The residual is ``y - g * bg`` with the background *before* this frame's
update (so the frame is not subtracted from itself) and ``g`` the frame's
global gain, the count-weighted ``sum(y) / sum(bg)`` over the cells that have a
background (seen at least once before): a slow exposure or cloud change scales
the textured floor and would otherwise leave a texture-shaped residual; ``g`` removes it and the constant column of the
inference absorbs what is left. A hidden person changes the floor by ~0.1%,
so ``g`` takes from them only their mean over the region.

Reset. When the gain jumps from one frame to the next, ``|g / g_prev - 1| >
jump_fraction`` (default 5%: 50x a person's signal; a cloud changes the light
by a fraction of a percent a frame), the change is too sudden for an average:
the background restarts from this frame (``reset``), and frames are invalid
until at least ``min_warm_fraction`` of the observed pixels lie in warmed cells
again. The test is on the frame-to-frame change, not on ``|g - 1|``: the
average lags a changing light by about ``time_constant_s``, and clouds of 5%
rms on a 4 s time scale (the sim's parked_clouds drives) took ``g`` 5-7% away
from 1 every 1.5-2 s. Measured on parked_clouds_approach: three resets, each
followed by the background's and the detector's warm-ups, left it unavailable
until 8.7 s of its 10 s; ``g`` itself cancels such a change (above). A light
that has drifted more than ``max_gain_change`` from the background
(``|g - 1|``, default 25%) also resets it: that much change is rarely a pure
scaling of the floor.

Texture motion (``motion_compensation``). A camera that vibrates by a
fraction of a pixel (or a homography that is off by as much) moves the
textured floor under the cells: ``y(p) = T(p + d(p))``, so the residual is
``grad T . d`` -- on the sim's parked drives (0.02 deg rms idle vibration)
several times the sensor noise of a step statistic. For a plane floor any
small camera motion changes the image-to-ground homography, so ``d`` is a
first-order homography change of the ground: ``dX = a + bX + cY + X(gX + hY)``,
``dY = e + fX + iY + Y(gX + hY)``, 8 coefficients. The residual is thus, to
first order, a linear combination of 8 known fields: ``T_X, T_Y, T_X X, T_X Y,
T_Y X, T_Y Y, rT_r X, rT_r Y`` (``T_X, T_Y`` the ground gradient,
``r T_r = X T_X + Y T_Y``). Each frame they are fitted to the residual by
least squares over the warmed cells, weighted by pixel counts (the residual's
variance is ``lambda / n``), and the fit is subtracted. The gradient is the
background's, in the fixed polar grid: up to 60% of the cells are empty
(mostly near the corner), so it is a normalised differential convolution
(``d(G*(bg m)) / (G*m)`` with a Gaussian of ``motion_sigma_cells``, m the
cells that have a background), converted from per-row / per-column steps to
metres with ``rho_min``/``rho_max`` (the stabilizer's region). A hidden person
adds a step in psi that random texture gradients are nearly orthogonal to: 8
coefficients fitted over ~30k cells take a fraction of a percent of it (a
test checks it survives within 10%). Measured (``bench/texture_motion.py``,
parked_approach vs parked_empty): the null spread of the ideal step at the
true bearing falls from 0.044-0.099 to 0.036-0.057 grey levels, z 1 s before
emergence from -2.1 to -3.3. Cost: three image filters of the grid and one
9 x cells product per frame (what depends only on the masks is cached).

It is OFF by default: end to end (``bench/detection.py``, all 24 sim drives,
detector parameters unchanged and in a sweep of them) it did not bring an
approaching pedestrian forward -- the detector's warm-up and its bearing-rate
test, not the per-frame SNR, decide the lead there -- and it made the
parked standing-person drive raise one APPROACHING (a weak noise track whose
bearing jumps) that the plain residual does not. Switch it on where the
downstream statistic is the per-frame step (the module's test and bench show
what it buys).

Clipped cells. A cell whose value is within half a grey level of 0 or 255
(``CLIPPED``: the floor there saturated by glare, or black) holds no light
that can change: it is not observed (no background, no residual, not in the
gain), and its pixels no longer count in ``n_pixels``, so a floor clipped
over most of the region is too small to see with (REGION_SMALL downstream)
and one clipped over part of the bearings is seen as that part missing
(`cornercam`'s ``min_psi_coverage``), not as a floor where nothing moves: a
clipped cell's residual was exactly 0 once the background had learnt it. A
frame clipped over at least ``min_warm_fraction`` of its pixels is a valid
residual with (nearly) nothing in it, not a warm-up: its few other cells
would otherwise warm up for ever.
None of the committed drives has a clipped cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vehicle_nlos.errors import ParameterError
from vehicle_nlos.geometry import psi_bin_centres

CLIPPED = (0.5, 254.5)  # a cell value at or beyond these is clipped (black, saturated): not observed


def _weighted_gram(A: np.ndarray, w: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """``(A * w) @ A.T`` in float64, summed over column blocks: a few rows by many columns is 3-4x faster
    in cache-sized blocks than in one BLAS call, and the float32 partial sums stay short."""
    out = np.zeros((A.shape[0], A.shape[0]))
    for s in range(0, A.shape[1], chunk):
        a = A[:, s:s + chunk]
        out += (a * w[s:s + chunk]) @ a.T
    return out


class TextureMotion:
    """Least-squares fit of the residual a small ground displacement leaves on the background's texture.

    ``TextureMotion(shape, rho_min, rho_max, sigma_cells)`` for the polar grid
    of `geometry.PolarGrid` (rows = rho bins over ``rho_min..rho_max``, columns
    = psi bins over 0..90 deg). ``fit(residual, background, have, weights)``
    returns the fitted field (0 where ``weights`` is 0), its 8 coefficients and
    its weighted power ``sum(weights * fitted^2)``:
    the regressors are the first-order fields of a ground homography change
    (see module doc) acting on the gradient of ``background``, taken by
    normalised differential convolution at ``sigma_cells`` over the cells in
    ``have`` (empty cells neither count as dark nor make edges). Everything
    that depends only on the two masks and the weights is cached: a parked
    camera pays three image filters and a 9 x cells product per frame.
    """

    N_REGRESSORS = 8

    def __init__(self, shape: tuple[int, int], rho_min: float, rho_max: float, sigma_cells: float) -> None:
        self.shape = n_rho, n_psi = shape
        edges = np.linspace(rho_min, rho_max, n_rho + 1)
        psi, rho = np.meshgrid(psi_bin_centres(n_psi), (edges[:-1] + edges[1:]) / 2)
        s, c = np.sin(psi), np.cos(psi)
        d_rho, d_psi = (rho_max - rho_min) / n_rho, (math.pi / 2) / n_psi
        # ground coordinates, and d/dX = sin(psi) d/drho + cos(psi)/rho d/dpsi,
        # d/dY = -cos(psi) d/drho + sin(psi)/rho d/dpsi with d/drho, d/dpsi per row / column step
        self._geometry = np.stack([rho * s, -rho * c, s / d_rho, c / (rho * d_psi), -c / d_rho,
                                   s / (rho * d_psi)]).reshape(6, -1).astype(np.float32)
        half = max(1, int(math.ceil(3 * sigma_cells)))
        j = np.arange(-half, half + 1, dtype=np.float64)
        g = np.exp(-0.5 * (j / sigma_cells) ** 2)
        self._g = (g / g.sum()).astype(np.float32)
        self._dg = (j * g / np.sum(j * j * g)).astype(np.float32)  # correlation with a unit ramp gives 1
        self._key: tuple[np.ndarray, np.ndarray] | None = None

    def _filter(self, img: np.ndarray, along_psi: np.ndarray, along_rho: np.ndarray) -> np.ndarray:
        return cv2.sepFilter2D(img, cv2.CV_32F, along_psi, along_rho, borderType=cv2.BORDER_CONSTANT)

    def _prepare(self, have: np.ndarray, weights: np.ndarray) -> None:
        """The fitted cells, their geometry and weights, and the mask's filters there (cached)."""
        if self._key is not None and np.array_equal(have, self._key[0]) and np.array_equal(weights, self._key[1]):
            return
        self._key = (have.copy(), weights.copy())
        self._idx = np.flatnonzero(weights)
        m = have.astype(np.float32)
        g, dg = self._g, self._dg
        inv = 1.0 / np.maximum(self._filter(m, g, g).ravel()[self._idx], 1e-6)
        m_psi = self._filter(m, dg, g).ravel()[self._idx] * inv
        m_rho = self._filter(m, g, dg).ravel()[self._idx] * inv
        X, Y, rx, px, ry, py = self._geometry[:, self._idx]
        # with the normalised convolution f = N / D: df = (dN - f dD) / D, so d/dX = a_x . (N_rho, N_psi, f)
        # and d/dY = a_y . (N_rho, N_psi, f) with these per-cell factors (and f = inv N)
        self._xy = np.stack([X, Y])
        self._a = np.stack([rx * inv, px * inv, -(rx * m_rho + px * m_psi), ry * inv, py * inv,
                            -(ry * m_rho + py * m_psi)]).astype(np.float32)
        self._inv_den = inv.astype(np.float32)
        self._w = weights.ravel()[self._idx].astype(np.float32)
        self._A = np.empty((self.N_REGRESSORS + 1, self._idx.size), np.float32)

    def gradients(self, background: np.ndarray, have: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground gradient (d/dX, d/dY per metre) of ``background`` at the cells where ``weights > 0``."""
        self._prepare(have, weights)
        bm = background * have
        g, dg, idx = self._g, self._dg, self._idx
        smooth = self._filter(bm, g, g).ravel()[idx] * self._inv_den
        n_psi = self._filter(bm, dg, g).ravel()[idx]
        n_rho = self._filter(bm, g, dg).ravel()[idx]
        a = self._a
        gx = a[0] * n_rho + a[1] * n_psi + a[2] * smooth
        gy = a[3] * n_rho + a[4] * n_psi + a[5] * smooth
        return gx, gy

    def fit(self, residual: np.ndarray, background: np.ndarray, have: np.ndarray,
            weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        gx, gy = self.gradients(background, have, weights)
        X, Y = self._xy
        A = self._A
        A[0], A[1] = gx, gy
        np.multiply(gx, X, out=A[2])
        np.multiply(gx, Y, out=A[3])
        np.multiply(gy, X, out=A[4])
        np.multiply(gy, Y, out=A[5])
        radial = gx * X + gy * Y  # rho d/drho: the scale change, and with X, Y the projective terms
        np.multiply(radial, X, out=A[6])
        np.multiply(radial, Y, out=A[7])
        A[8] = residual.ravel()[self._idx]
        normal = _weighted_gram(A, self._w)  # [gram | rhs] in one product
        n = self.N_REGRESSORS
        gram, rhs = normal[:n, :n], normal[:n, n]
        coef = np.zeros(n)
        scale = np.sqrt(np.diag(gram))
        ok = scale > 0
        if ok.any():
            sc = scale[ok]
            sol, *_ = np.linalg.lstsq(gram[np.ix_(ok, ok)] / np.outer(sc, sc), rhs[ok] / sc, rcond=1e-6)
            coef[ok] = sol / sc
        fitted = np.zeros(residual.size, np.float32)
        fitted[self._idx] = coef.astype(np.float32) @ A[:n]
        power = float(coef @ gram @ coef)  # sum of weights * fitted^2
        return fitted.reshape(residual.shape), coef, power


@dataclass(slots=True)
class BackgroundResult:
    values: np.ndarray  # float32 residual, 0 outside mask
    mask: np.ndarray  # bool: observed this frame and warmed up
    counts: np.ndarray  # int32 weight of each cell (the patch's counts), 0 outside mask
    n_pixels: int  # image pixels in mask cells
    gain: float  # frame / background global gain
    valid: bool
    reset: bool
    reason: str = ""
    motion_rms: float = 0.0  # count-weighted rms of the texture-motion fit removed from the residual


@dataclass
class GroundBackground:
    """Exponential-average background over a fixed ground grid (see module doc).

    ``update(values, mask, counts, stamp, n_pixels)`` takes one ground patch and
    returns its `BackgroundResult`; ``counts`` None means one pixel per masked
    cell. ``n_pixels`` is the patch's image pixels, reported in the warmed
    cells' share (the counts are weights: `msgs.GroundPatch`); None: the
    counts' sum.
    """

    time_constant_s: float = 2.0
    warmup_frames: int = 15
    jump_fraction: float = 0.05
    max_gain_change: float = 0.25
    min_warm_fraction: float = 0.5
    gain_compensation: bool = True
    motion_compensation: bool = False  # off: see the module doc (end to end it did not help the detector)
    motion_sigma_cells: float = 1.0
    rho_min: float = 0.3
    rho_max: float = 3.0
    resets: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.rho_min < self.rho_max:
            raise ParameterError(f"background: rho_min={self.rho_min}, rho_max={self.rho_max}", key="rho_min/rho_max",
                                 expected="0 <= rho_min < rho_max (metres, the stabilizer's region)")
        if not self.motion_sigma_cells > 0:
            raise ParameterError(f"background: motion_sigma_cells={self.motion_sigma_cells}",
                                 key="motion_sigma_cells", expected="> 0 cells")
        self._bg: np.ndarray | None = None
        self._k: np.ndarray | None = None  # observations per cell (float32, saturates at warm-up scale)
        self._stamp: float | None = None
        self._gain = 1.0  # the last frame's global gain (1 right after a restart: the background is that frame)
        self._motion: TextureMotion | None = None
        self._frame = 0  # the corner frame's epoch of the background (msgs.StabQuality.frame)

    def _restart(self, y: np.ndarray, obs: np.ndarray) -> None:
        self._bg = np.where(obs, y, 0.0).astype(np.float32)
        self._k = obs.astype(np.float32)
        self._gain = 1.0

    def update(self, values: np.ndarray, mask: np.ndarray, counts: np.ndarray | None, stamp: float,
               n_pixels: int | None = None, frame: int = 0) -> BackgroundResult:
        y = np.asarray(values, dtype=np.float32)
        n = mask.astype(np.int32) if counts is None else np.multiply(counts, mask, dtype=np.int32)
        w_seen = int(n.sum())  # clipped cells included: the pixels the patch had
        obs = (n > 0) & (y > CLIPPED[0]) & (y < CLIPPED[1])  # clipped cells carry nothing (module doc)
        n *= obs
        dt = 1 / 30 if self._stamp is None else max(stamp - self._stamp, 0.0)
        self._stamp = stamp
        if self._bg is None or self._bg.shape != y.shape or frame != self._frame:  # first frame, new grid or frame
            reset = self._bg is not None
            why = "corner frame moved: background restarted" if frame != self._frame and reset else "starting"
            self._frame = frame
            self._restart(y, obs)
            return self._invalid(y, reset=reset, reason=why)
        bg, k = self._bg, self._k
        w = np.multiply(n, k > 0, dtype=np.float32).ravel()  # observed cells that have a background
        wsum_bg = float(np.dot(w, bg.ravel()))
        gain = float(np.dot(w, y.ravel())) / wsum_bg if wsum_bg > 0 else 1.0
        jump = gain / self._gain - 1.0
        if abs(jump) > self.jump_fraction or abs(gain - 1.0) > self.max_gain_change:
            self.resets += 1
            self._restart(y, obs)
            return self._invalid(y, reset=True, reason=f"global change x{gain:.3f} ({jump:+.1%} in one frame): "
                                 "background reset")
        self._gain = gain
        warm = obs & (k >= self.warmup_frames)
        resid = y - np.float32(gain if self.gain_compensation else 1.0) * bg
        resid *= warm
        counts_out = n * warm
        motion_rms = self._compensate_motion(resid, bg, k > 0, counts_out) if self.motion_compensation else 0.0
        a = 1.0 - math.exp(-dt / self.time_constant_s)
        step = 1.0 / (k + 1.0)  # running mean of a new cell's first 1/a frames, then the EMA
        np.maximum(step, np.float32(a), out=step)
        step *= obs
        bg += step * (y - bg)
        k += obs
        np.minimum(k, 1e6, out=k)
        w_warm, w_obs = int(counts_out.sum()), int(n.sum())
        # most of what was seen is clipped: valid, with (nearly) nothing in it to use, not a warm-up
        clipped = w_seen > 0 and w_seen - w_obs >= self.min_warm_fraction * w_seen
        ok = clipped or (w_obs > 0 and w_warm >= self.min_warm_fraction * w_obs)
        n_warm = w_warm if n_pixels is None or w_seen == 0 else round(n_pixels * w_warm / w_seen)
        return BackgroundResult(values=resid, mask=warm, counts=counts_out, n_pixels=n_warm, gain=gain,
                                valid=ok, reset=False, reason="" if ok else "warming up", motion_rms=motion_rms)

    def _compensate_motion(self, resid: np.ndarray, bg: np.ndarray, have: np.ndarray, counts: np.ndarray) -> float:
        """Subtract the texture-motion fit from ``resid`` in place; return its rms (grey levels)."""
        total = int(counts.sum())
        if total == 0:
            return 0.0
        if self._motion is None or self._motion.shape != resid.shape:
            self._motion = TextureMotion(resid.shape, self.rho_min, self.rho_max, self.motion_sigma_cells)
        fitted, _, power = self._motion.fit(resid, bg, have, counts)
        resid -= fitted
        return math.sqrt(max(power, 0.0) / total)

    def _invalid(self, y: np.ndarray, *, reset: bool, reason: str) -> BackgroundResult:
        z = np.zeros(y.shape, bool)
        return BackgroundResult(values=np.zeros(y.shape, np.float32), mask=z, counts=np.zeros(y.shape, np.int32),
                                n_pixels=0, gain=math.nan, valid=False, reset=reset, reason=reason)
