"""Corner-camera inference: hidden 1-D image x(bearing) from one residual frame.

Model (thesis ch. 2-3). A floor point at angle psi sees hidden bearings
``0..psi``, so its background-subtracted brightness is
``y(psi) = L_v + integral_0^psi L_h(b) db + noise``. ``L_h`` is written with N
triangle functions (eq. 3.1) centred at ``b_n = (n + 1/2) * 90deg / N``, of
half-width ``90deg / N`` (so ``L_h`` interpolates linearly between centres);
row ``a(psi)`` of the transport matrix ``A`` is the integral of each triangle
from 0 to psi (closed form below), and the constant column for the visible
light ``L_v`` gives ``A~ = [1 A]`` (eq. 3.3). Units: y in grey levels, psi in
radians, so x is grey levels per radian of bearing.

Prior: L2 smoothness of adjacent bins with std ``sigma`` (eq. 3.4); no prior
on ``L_v``. Posterior (eq. 3.5): ``Sigma = [F + P]^-1`` with the data
information ``F = A~^T W A~`` and ``theta = Sigma A~^T W m`` for the bin means
``m``, ``theta = [L_v, x]``; with i.i.d. pixel noise ``W = diag(c) / lambda``.

Sufficient statistics. The model depends on a pixel's psi only, and the
ground grid (`geometry.PolarGrid`) puts every pixel in a psi bin, so all
pixels of a bin share the row ``a(psi_j)``: the normal equations need only the
per-bin pixel count ``c_j`` and the per-bin sum ``s_j`` of pixel residuals.
That is *exactly* the weighted least-squares solution over every pixel (tested
to 1e-9; snapping a pixel's psi to its 0.25-deg bin centre biases x by < 0.02
std, tested), at O(pixels) per frame for the two sums plus O(N * n_psi) for
the gain ``K = Sigma A~^T diag(1 / v)`` (``theta = K s``). ``K`` depends on
the bin weights only, so it is recomputed only when they move by more than
``gain_tolerance`` (L1, relative): a parked camera recomputes it as the noise
estimates settle, then rarely; a moving camera every frame, which costs
~0.25 ms (N = 45, 360 psi bins) because `StaircaseRows` forms the two
products with ``A~`` from its structure instead of BLAS.

Noise, from the data (thesis 3.3). Real video is not i.i.d.: H.264 makes the
noise correlated within blocks and frames (on the sim's drives a 2-deg group
of psi bins varies 2-5x more than its pixel count predicts, most where the
far floor is covered by a few macroblocks) and ringing at edges adds more.
Three estimates, each robust to a target:

- ``lambda``, the per-pixel variance: the median over cells of ``n (r - m)^2``
  (n pixels, mean residual r, bin mean m removes any psi-only signal) over
  the chi-square(1) median 0.4549 and the sampler's noise gain (what that
  median gives for white pixel noise of variance 1: ground texels smaller than
  a pixel share pixels, `ground_raster`), on a rotating subset of
  ``noise_cells`` cells, averaged over ``noise_time_constant_s``. Reported as
  ``noise``.
- ``v_j``, the variance per pixel-equivalent of each psi bin, used as the
  weights ``W = diag(c / v)``: for groups of psi bins 1, 2 and 4 bearing bins
  wide, ``C (M - mean)^2`` of the group's mean residual M (C pixels), clipped
  at 3 std and averaged over ``bin_time_constant_s``; each bin takes the
  largest of its groups' values (x is a derivative at the scale of a few
  bearing bins: white noise at that level is never below what those scales
  show), shrunk toward the typical group's while its history is short.
- the null scale ``kappa_n`` of each bearing bin: what remains (correlation
  between bins and frames) is measured on the output, as the root of the time
  average of ``(x / std_model)^2``, clipped at 3 scales so a passing target
  does not inflate it, over ``calibration_time_constant_s``.

Profiles are invalid for the first ``warmup_frames`` (5), until each estimate
exists and has left its first frames' transient. Not until they have settled:
the detector does not decide before its own warm-up (``detector.warmup_s``,
1.5 s), in which it learns its null scale from these profiles while they go on
settling, so a longer warm-up here only delays the detector's by as much (they
ran one after the other). Measured (``bench/detection.py``, 30 frames -> 5):
committed drives 3/15 -> 4/15 approaches flagged in time, median lead 0.23 ->
0.40 s, 10/10 negatives clean, mean fraction UNAVAILABLE 0.41 -> 0.33; four
start times each (``bench/detection_starts.py``) 12/60 -> 16/60 in time,
40/40 clean; drives rendered with new seeds (``--reseed`` 1000, 2000, 3000,
4000) 3/60 -> 6/60 in time, 39/40 clean either way (the false APPROACHING moved
from parked_cheap_camera_empty_seed3113 at 7.47 s to its seed2113 twin at
3.13 s, 1 s after the detector's warm-up: a noise track); 16 scenarios rendered
at 960x540 (8 parked, 8 moving), four starts each: 40/40 negative runs clean
and 8/24 in time either way. Other lengths (committed, starts, ``--reseed
4000``): 2 frames 4/15, 15/60, 4/15; 10 frames 3/15, 12/60, 3/15; against 5
frames' 4/15, 16/60, 3/15 and 30 frames' 3/15, 12/60, 1/15 (all clean): the
shorter, the more in time on the whole, with one run's noise on top.

A profile is also invalid when the frame's own per-pixel noise estimate is
below ``MIN_FRAME_NOISE_VAR``, a hundredth of an 8-bit pixel's rounding noise:
more than half of the cells carry no live pixel noise, so the floor is clipped
(glare at 255 while the rest of the image is tracked), black or frozen. The
background learns such a floor and its residual is exactly 0, a profile of
zeros that read CLEAR through a pedestrian's emergence (tests/test_replay.py).
No camera's pixels are that quiet; every committed drive decides as before.
And a profile is invalid when fewer than ``min_psi_coverage`` (half) of the
psi bins have pixels: a floor point at psi sees the bearings below psi, and
x(b) is the change of the floor's light across psi = b, so the bearings of
psi bins without pixels (the floor there out of view, or clipped: the
background leaves clipped cells out) are not seen at all, and a person there
would be missed while the rest said CLEAR. On the committed drives fewer than
half the psi bins have pixels only while too few pixels are left anyway (a
moving car next to the corner, the region leaving the view).

Two standard deviations. ``std = kappa sqrt(diag(Sigma F Sigma))`` is the
spread the noise gives the MAP estimate itself; ``posterior_std = kappa
sqrt(diag Sigma)`` is the Bayesian one (eq. 3.5), calibrated when hidden
scenes are drawn from the prior (a random walk of step sigma; tested). The
difference, ``Sigma P Sigma``, is the prior's own spread: for a fixed, smooth
target (a person) the posterior bound over-covers (error / posterior_std has
std ~0.55) and a per-bin test on it would be deaf. With ``std`` the z-scores
of the error are N(0, 1) (tested: narrow, two and broad targets; on the sim's
empty parked H.264 drive rms z 0.91, one |z| of 4.04 in 255 frames x 45 bins;
crf 30 video is worse: its I-frames refresh the compression noise the
background learnt, and for ~0.5 s every bin's |z| is 1.3-3x larger -- a
per-frame spread across bins, as the detector measures, catches that).
``std`` is what a detector or a Kalman filter over time needs as measurement
noise, so `msgs.BearingProfile.std` carries it.

sigma. A person in the sim 1.5-3 m from the corner changes the floor by
0.1-0.27 grey levels over 10-20 deg of bearing: x of only 0.3-1.5 levels/rad
(0.6-0.8 for a near, wide one or a far, narrow one: farther people are fainter
as well as narrower) spread over 5-10 bins.
The per-bin SNR of such a target comes from pooling bins, which is what the
prior does: at 47k pixels and 1.5 levels of noise, std per bin is 0.71 at
sigma = 2.5, 0.35 at sigma = 1 and 0.21 at sigma = 0.5 levels/rad. The price
is the smoothing bias ``-Sigma P x``, proportional to the target's amplitude
over sigma^2: at sigma = 1 it peaks at 1.2 std on a 1-level/rad target 2 deg
wide (pooled z std 1.03) and vanishes on wide ones; at sigma = 0.5 the same
target's z std is 1.15. Default sigma = 1 level/rad per 2-deg bin.

"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vehicle_nlos.geometry import HALF_PI, psi_bin_centres
from vehicle_nlos.stats import CHI2_1_MEDIAN, median

QUANTISATION_VAR = 1.0 / 12.0  # an 8-bit pixel's rounding noise: no camera's noise variance is below it
# a frame whose per-pixel noise estimate is below this has no live pixel noise in most of its cells: the floor
# is clipped (glare at 255, black at 0) or painted over, and a penumbra of ~0.1% cannot show there
MIN_FRAME_NOISE_VAR = QUANTISATION_VAR / 100.0
NOISE_SCALES = (1, 2, 4)  # widths, in bearing bins, at which the noise of the psi bins is measured


def bearing_centres(n_bearings: int) -> np.ndarray:
    """Triangle centres ``(n + 1/2) * (pi/2) / N`` in radians (eq. 3.1)."""
    return (np.arange(n_bearings) + 0.5) * (HALF_PI / n_bearings)


def _triangle_cdf(t: np.ndarray, half_width: float) -> np.ndarray:
    """Integral from -inf to t of ``max(1 - |s| / half_width, 0)``."""
    d = half_width
    t = np.clip(t, -d, d)
    return np.where(t <= 0, (t + d) ** 2 / (2 * d), d - (d - t) ** 2 / (2 * d))


def transport_matrix(psi: np.ndarray, n_bearings: int) -> np.ndarray:
    """``A[i, n] = integral_0^psi_i tri_n(b) db`` for the triangle basis of eq. 3.1 (radians)."""
    d = HALF_PI / n_bearings
    c = bearing_centres(n_bearings)
    psi = np.asarray(psi, dtype=np.float64)[:, None]
    return _triangle_cdf(psi - c, d) - _triangle_cdf(-c, d)


def augmented_matrix(psi: np.ndarray, n_bearings: int) -> np.ndarray:
    """``A~ = [1 A]``: the constant column for the visible light L_v, then A (eq. 3.3)."""
    A = transport_matrix(psi, n_bearings)
    return np.hstack([np.ones((A.shape[0], 1)), A])


def prior_precision(n_bearings: int, sigma: float) -> np.ndarray:
    """``blockdiag(0, G^T G / sigma^2)`` with G the first differences (eq. 3.4); L_v is free."""
    G = np.diff(np.eye(n_bearings), axis=0)
    P = np.zeros((n_bearings + 1, n_bearings + 1))
    P[1:, 1:] = G.T @ G / sigma ** 2
    return P


def map_estimate(A_tilde: np.ndarray, y: np.ndarray, lam: float, sigma: float,
                 weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reference MAP ``(theta, Sigma)`` of eq. 3.5 from explicit rows (one per observation).

    ``weights`` (pixel counts) make row i count as ``weights[i]`` pixels with
    ``y[i]`` their mean. This is the slow direct form; `CornerInference` gets
    the same numbers from per-bin sums.
    """
    w = np.ones(len(y)) if weights is None else np.asarray(weights, dtype=np.float64)
    n = A_tilde.shape[1] - 1
    M = (A_tilde.T * w) @ A_tilde / lam + prior_precision(n, sigma)
    Sigma = np.linalg.inv(M)
    theta = Sigma @ (A_tilde.T @ (w * y)) / lam
    return theta, Sigma


class StaircaseRows:
    """The rows of ``A~`` for fixed psi bins, stored by their structure, for the gain's two products.

    A triangle is either wholly below a bin's psi (its column holds the
    triangle's full integral ``f_n``, the same in every such row), straddles
    it, or lies above (0). So row j is ``f * [n < L_j] + r_j`` with ``r_j``
    non-zero only on the few columns ``L_j .. L_j + W - 1`` of the straddling
    triangles (W = 2 for the triangle basis). Then ``A~^T diag(w) A~`` is
    ``f f^T`` times suffix sums of ``w`` over ``L``, plus two sums over the
    ``r`` entries, and ``S A~^T`` is a cumulative sum of ``S f`` plus W
    gathers: O(N^2 + N n_psi) element operations instead of two
    ``N^2 n_psi`` matrix products -- which OpenBLAS splits across threads,
    and on a busy 2-core machine that made the gain 20-30x slower (measured
    in the replay). Equal to the dense products up to float rounding (tested).
    """

    def __init__(self, A: np.ndarray, full: np.ndarray) -> None:
        n_rows, n = A.shape
        is_full = A == full  # bit-equal: the triangle integral saturates to the same expression
        lead = np.where(is_full.all(axis=1), n, np.argmin(is_full, axis=1))
        R = np.where(np.arange(n) < lead[:, None], 0.0, A)  # exact for any A; narrow for a staircase
        last = np.where(R.any(axis=1), n - 1 - np.argmax(R[:, ::-1] != 0, axis=1), lead)
        self.width = W = int(max(1, (last - lead + 1).max()))
        R = np.hstack([R, np.zeros((n_rows, W))])
        cols = lead[:, None] + np.arange(W)  # (rows, W): the columns of the straddling entries
        self.n, self.full, self.lead = n, full, lead
        self.r = np.take_along_axis(R, cols, axis=1)  # (rows, W) those entries
        self.rr = self.r[:, :, None] * self.r[:, None, :]
        m = n + W
        self._cross_index = (lead[:, None] * m + cols).ravel()  # into (n + 1) x m: group L, column
        self._rr_index = (cols[:, :, None] * m + cols[:, None, :]).ravel()  # into m x m
        self._gather = np.hstack([lead[:, None], n + 1 + cols]).ravel()  # row j: cum[L_j], S[:, straddling]
        self._gather_weights = np.hstack([np.ones((n_rows, 1)), self.r])
        k = np.arange(n)
        self._suffix_of_pair = np.maximum.outer(k, k) + 1  # f_n f_m needs the rows with L > max(n, m)
        self._ff = np.outer(full, full)

    def gram(self, w: np.ndarray) -> np.ndarray:
        """``A~^T diag(w) A~``."""
        n, W = self.n, self.width
        m = n + W
        suffix = np.cumsum(np.bincount(self.lead, w, minlength=n + 1)[::-1])[::-1]  # rows with L >= q
        F = self._ff * np.append(suffix, 0.0)[self._suffix_of_pair]
        G = np.bincount(self._cross_index, (w[:, None] * self.r).ravel(), minlength=(n + 1) * m).reshape(n + 1, m)
        G = np.cumsum(G[::-1], axis=0)[::-1]  # G[q, c]: sum over rows with L >= q of w r at column c
        cross = self.full[:, None] * G[1:, :n]  # [i, c]: full part at i < L, straddling part at c >= L
        F += cross + cross.T
        F += np.bincount(self._rr_index, (w[:, None, None] * self.rr).ravel(), minlength=m * m).reshape(m, m)[:n, :n]
        return F

    def right_times(self, S: np.ndarray) -> np.ndarray:
        """``S @ A~^T`` for ``S`` with as many columns as ``A~``."""
        n, W = self.n, self.width
        M = np.zeros((S.shape[0], 2 * n + 1 + W))  # [0, cumulative sums of S f | S | 0 past the last column]
        np.cumsum(S * self.full, axis=1, out=M[:, 1:n + 1])
        M[:, n + 1:2 * n + 1] = S
        return np.einsum("ijk,jk->ij", M[:, self._gather].reshape(S.shape[0], -1, W + 1), self._gather_weights)


@dataclass(slots=True)
class Profile:
    """One frame's estimate per bearing bin: MAP ``x``, its spread under the noise ``std`` (the module
    doc) and the posterior std, and what it rests on."""

    bearings_deg: np.ndarray
    x: np.ndarray
    std: np.ndarray  # sampling std of the MAP x, calibrated on the data (module doc)
    posterior_std: np.ndarray  # sqrt(diag Sigma) of eq. 3.5, same calibration
    scale: np.ndarray  # the calibration: std / the model's sqrt(diag(Sigma F Sigma))
    visible: float
    noise: float  # per-pixel noise std, sqrt(lambda)
    n_pixels: int
    valid: bool
    reason: str = ""  # why not valid


@dataclass
class CornerInference:
    """MAP bearing profile from ground-grid residuals (see module doc).

    ``update(values, mask, counts, dt)`` takes one `msgs.Residual`'s arrays
    (``(n_rho, n_psi)`` over a `geometry.PolarGrid`: column j is psi bin j of
    ``n_psi`` equal bins over 0..90 deg) and the time since the previous frame,
    and returns a `Profile`. ``counts`` None means one pixel per masked cell.
    """

    n_bearings: int = 45
    sigma: float = 1.0  # prior std of adjacent-bin differences (grey levels / rad)
    noise_time_constant_s: float = 5.0
    gain_tolerance: float = 0.01
    min_pixels: int = 2000
    min_psi_coverage: float = 0.5  # fewer psi bins with pixels (a share of all): invalid (module doc)
    noise_cells: int = 8192  # cells sampled per frame for the noise median (rotating subset)
    bin_time_constant_s: float = 10.0  # averaging time of the per-psi-bin noise variance
    bin_prior_frames: float = 30.0  # a bin's variance is shrunk toward the typical bin's with this weight
    calibration_time_constant_s: float = 30.0  # averaging time of each bearing bin's null scale
    warmup_frames: int = 5  # profiles are invalid until the noise has been watched this long (module doc)
    calibrate: bool = True  # scale std by each bin's measured null scale (off: the model's std as is)

    def __post_init__(self) -> None:
        self.bearings_deg = np.degrees(bearing_centres(self.n_bearings))
        self.lam: float | None = None  # per-pixel noise variance estimate
        self.gain_updates = 0  # how often K was recomputed (for tests and the bench)
        self._n_psi: int | None = None
        self._A: np.ndarray | None = None
        self._rows_by_structure: StaircaseRows | None = None
        self._P = prior_precision(self.n_bearings, self.sigma)
        self._gain_counts: np.ndarray | None = None  # the bin weights the gain was computed for
        self._K: np.ndarray | None = None
        self._std: np.ndarray | None = None
        self._post_std: np.ndarray | None = None
        self._frames = 0
        self._noise_n = 0  # frames that contributed to lam
        self._q: list[np.ndarray] = []  # per scale, per group: noise variance (per-pixel equivalent)
        self._qn: list[np.ndarray] = []  # frames each group was observed
        self._pooled: float | None = None  # the typical group's variance (robust, averaged)
        self._noise_frames = 0
        self._pooled_n = 0
        self._qm: list[np.ndarray] = []  # per scale, per group: running mean of the group's deviation
        self._z1 = np.zeros(self.n_bearings)  # per bearing bin: running mean of z = x / model std
        self._z2 = np.zeros(self.n_bearings)  # ... and of z^2 (clipped): the null scale^2 is their variance
        self._zn = 0
        self._zz_pooled = 1.0

    def _rows(self, n_psi: int) -> np.ndarray:
        if self._n_psi != n_psi:
            self._n_psi = n_psi
            self._A = augmented_matrix(psi_bin_centres(n_psi), self.n_bearings)
            self._rows_by_structure = StaircaseRows(self._A, augmented_matrix(np.array([math.pi]), self.n_bearings)[0])
            self._gain_counts = None
            self._q = [np.zeros(len(self._groups(scale))) for scale in NOISE_SCALES]
            self._qn = [np.zeros_like(q) for q in self._q]
            self._qm = [np.zeros_like(q) for q in self._q]
        return self._A

    def _update_noise(self, values: np.ndarray, w: np.ndarray, c: np.ndarray, s: np.ndarray, dt: float,
                      gain: float) -> float | None:
        """Update ``lam`` from this frame; return the frame's own estimate (None: too few cells to tell)."""
        # a rotating strided subset of at most noise_cells cells: O(1) per frame, every cell in turn
        size = values.size
        stride = max(1, -(-size // self.noise_cells))
        idx = np.arange(self._frames % stride, size, stride)
        self._frames += 1
        col = idx % values.shape[1]
        wi = w.ravel()[idx]
        ci = c[col]
        usable = (wi > 0) & (wi < ci)  # a cell alone in its psi bin has no deviation from the bin mean
        if np.count_nonzero(usable) < 16:
            return None
        wi, ci, col = wi[usable], ci[usable], col[usable]
        d = values.ravel()[idx[usable]] - s[col] / ci  # the model depends on psi only: the bin mean removes it
        # E[w d^2] = lambda (1 - w / c): the bin mean contains the cell itself
        lam_t = median(wi * d * d / (1.0 - wi / ci)) / CHI2_1_MEDIAN / gain
        if not (lam_t > 0 and math.isfinite(lam_t)):
            return lam_t
        # running mean of the first estimates, then an exponential average (no weight stuck on frame 1)
        self._noise_n += 1
        a = max(1.0 - math.exp(-max(dt, 0.0) / self.noise_time_constant_s), 1.0 / self._noise_n)
        self.lam = lam_t if self.lam is None else self.lam + a * (lam_t - self.lam)
        return lam_t

    def _groups(self, scale: int) -> np.ndarray:
        """Start index of each group of psi bins ``scale`` bearing bins wide."""
        per = max(1, self._n_psi // self.n_bearings) * scale
        return np.arange(0, self._n_psi, per)

    def _update_bin_noise(self, c: np.ndarray, s: np.ndarray, dt: float) -> None:
        """Noise of the psi bins measured where it matters: per group of psi bins 1, 2 and 4 bearing bins
        wide, the variance of the group's mean residual times its pixel count, averaged over time.

        That is lambda at every scale where pixels are independent, and more
        where they are not: block compression correlates the pixels of a bin
        and of its neighbours, so a group does not average down (on the sim's
        H.264 drives, 6 deg of far floor covered by ~5 macroblocks move as
        one). x is a derivative of y over psi at the scale of a few bearing
        bins, so each psi bin takes the largest of its groups' values: white
        noise at that level is never less than what those scales show. The
        frame's pixel-weighted mean is removed first (the visible light L_v);
        squared deviations beyond 3 std are clipped once a group has history,
        so a target does not inflate its own noise.
        """
        a = 1.0 - math.exp(-max(dt, 0.0) / self.bin_time_constant_s)
        self._noise_frames += 1
        pooled = []
        for k, scale in enumerate(NOISE_SCALES):
            starts = self._groups(scale)
            cg, sg = np.add.reduceat(c, starts), np.add.reduceat(s, starts)
            has = cg > 0
            if np.count_nonzero(has) < 2:
                return
            ch = cg[has]
            d = sg[has] / ch - sg[has].sum() / ch.sum()
            old, n, mean = self._q[k][has], self._qn[k][has], self._qm[k][has]
            step = np.maximum(a, 1.0 / (n + 1.0))
            # deviation from the group's running mean (what stays is not noise), made unbiased
            q = ch * (d - mean) ** 2 / (1.0 + np.maximum(1.0 / np.maximum(n, 1.0), a / (2.0 - a)))
            pooled.append(median(q[n > 0]) / CHI2_1_MEDIAN if np.any(n > 0) else math.nan)
            q = np.where(n >= 10, np.minimum(q, 9.0 * old), q)
            seen = n > 0  # the first frame of a group only starts its mean
            self._q[k][has] = np.where(seen, old + step * (q - old), old)
            self._qn[k][has] = n + 1.0
            self._qm[k][has] = mean + step * (d - mean)
        pooled_t = pooled[0]  # the typical bin, at the finest scale (most groups: the most robust median)
        if math.isfinite(pooled_t):
            self._pooled_n += 1
            step = max(a, 1.0 / self._pooled_n)
            self._pooled = pooled_t if self._pooled is None else self._pooled + step * (pooled_t - self._pooled)

    def bin_variance(self) -> np.ndarray:
        """Per-pixel noise variance to use for each psi bin: the largest over its groups (see above),
        each shrunk toward the typical bin's while it has little history."""
        k0 = self.bin_prior_frames
        out = np.zeros(self._n_psi)
        for k, scale in enumerate(NOISE_SCALES):
            n = self._qn[k] + k0
            # a group never observed has no history of its own: the typical bin's (0 / 0 with k0 = 0)
            v = np.where(n > 0, (self._qn[k] * self._q[k] + k0 * self._pooled) / np.maximum(n, 1e-300), self._pooled)
            np.maximum(out, np.repeat(v, np.diff(np.r_[self._groups(scale), self._n_psi])), out=out)
        return np.maximum(out, QUANTISATION_VAR)  # frozen or duplicated frames must not give infinite weight

    def _gain(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = self.bin_variance()
        wt = c / v  # inverse variance of each bin's sum of pixel residuals, times c^2
        ref = self._gain_counts
        if ref is None or np.abs(wt - ref).sum() > self.gain_tolerance * ref.sum():
            rows = self._rows_by_structure
            F = rows.gram(wt)  # A~^T diag(wt) A~
            Sigma = np.linalg.inv(F + self._P)
            self._K = rows.right_times(Sigma) / v  # Sigma A~^T diag(1 / v)
            self._post_std = np.sqrt(np.clip(np.diag(Sigma), 0.0, None))
            self._std = np.sqrt(np.clip(((Sigma @ F) * Sigma.T).sum(axis=1), 0.0, None))  # diag(Sigma F Sigma)
            self._gain_counts = wt
            self.gain_updates += 1
        return self._K, self._std, self._post_std

    def update(self, values: np.ndarray, mask: np.ndarray, counts: np.ndarray | None = None,
               dt: float = 1 / 30, n_pixels: int | None = None, noise_gain: float = 1.0) -> Profile:
        """The profile of one residual frame; invalid (with a reason) if too little was seen.
        ``n_pixels``: the residual's image pixels (None: the counts' sum), for ``min_pixels``; ``noise_gain``:
        the sampler's (`msgs.GroundPatch.noise_gain`), which the per-pixel noise estimate is divided by."""
        self._rows(values.shape[1])
        w = mask.astype(np.float32) if counts is None else np.multiply(counts, mask, dtype=np.float32)
        c = w.sum(axis=0, dtype=np.float64)  # pixels per psi bin
        if n_pixels is None:
            n_pixels = int(c.sum())
        s = np.einsum("ij,ij->j", w, values).astype(np.float64)  # per-bin sums of pixel residuals
        lam_t = self._update_noise(values, w, c, s, dt, noise_gain)
        if lam_t is not None and not lam_t >= MIN_FRAME_NOISE_VAR and math.isfinite(noise_gain) and noise_gain > 0:
            # most cells carry no pixel noise (saturated, black or painted-over floor): blind, not "nothing there"
            return self.invalid(n_pixels, f"no pixel noise in the region (per-pixel variance {lam_t:.2g}): "
                                "saturated, black or frozen floor")
        self._update_bin_noise(c, s, dt)
        if n_pixels < self.min_pixels or self.lam is None or self._pooled is None:
            reason = f"only {n_pixels} pixels" if n_pixels < self.min_pixels else "noise not estimated yet"
            return self.invalid(n_pixels, reason)
        covered = np.count_nonzero(c)
        if covered < max(2, math.ceil(self.min_psi_coverage * c.size)):
            return self.invalid(n_pixels, f"pixels in only {covered} of {c.size} psi bins")
        K, std, post = self._gain(c)
        theta = K @ s
        x, std, post = theta[1:], std[1:], post[1:]
        scale = self._calibrate(x / std, dt)
        if self._noise_frames <= self.warmup_frames:
            return self.invalid(n_pixels, "noise still being learnt")
        return Profile(bearings_deg=self.bearings_deg, x=x, std=std * scale, posterior_std=post * scale,
                       scale=scale, visible=float(theta[0]), noise=math.sqrt(self.lam), n_pixels=n_pixels,
                       valid=True)

    def _calibrate(self, z: np.ndarray, dt: float) -> np.ndarray:
        """Null scale per bearing bin: the temporal std of z = x / model std about its own running mean
        (a target that stays is not noise; one that passes is clipped at 3 scales), shrunk toward the
        typical bin's (per-frame median of z^2 / 0.4549, averaged) while the history is short."""
        if not self.calibrate:
            return np.ones_like(z)
        a = 1.0 - math.exp(-max(dt, 0.0) / self.calibration_time_constant_s)
        self._zn += 1
        step = max(a, 1.0 / self._zn)
        if self._zn > 1:  # deviation from the running mean of the previous frames, made unbiased
            inflation = 1.0 + max(1.0 / (self._zn - 1), a / (2.0 - a))
            pooled_t = median((z - self._z1) ** 2) / CHI2_1_MEDIAN / inflation
            self._zz_pooled = pooled_t if self._zn == 2 else self._zz_pooled + step * (pooled_t - self._zz_pooled)
        if self._zn > 10:
            lim = 3.0 * np.sqrt(self._scale2())
            z = self._z1 + np.clip(z - self._z1, -lim, lim)
        self._z1 += step * (z - self._z1)
        self._z2 += step * (z * z - self._z2)
        return np.sqrt(self._scale2())

    def _scale2(self) -> np.ndarray:
        n, k0 = float(self._zn), self.bin_prior_frames
        var = np.maximum(self._z2 - self._z1 ** 2, 0.0)
        return (n * var + k0 * self._zz_pooled) / (n + k0)

    def invalid(self, n_pixels: int, reason: str) -> Profile:
        """An invalid profile (NaN values) that says why."""
        nan = np.full(self.n_bearings, np.nan)
        noise = math.sqrt(self.lam) if self.lam else math.nan
        return Profile(bearings_deg=self.bearings_deg, x=nan, std=nan.copy(), posterior_std=nan.copy(),
                       scale=nan.copy(), visible=math.nan, noise=noise, n_pixels=n_pixels, valid=False,
                       reason=reason)
