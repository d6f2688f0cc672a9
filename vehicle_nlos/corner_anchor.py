"""The building corner as a landmark: its pixel measured on its two edges, to bound the tracker's drift.

A moving car's keyframe chain (`stabilize`) is a random walk: every new keyframe
passes its error on (~0.1-0.2 px at the corner per keyframe on the sim's 3 m/s
drive, 2-8 px after 200 frames). The corner itself stays in view through an
approach and is the origin of the corner frame by contract (`drive-format.md`: the foot
of the vertical corner edge; the visible face runs along ``X = 0, Y < 0``), so
its pixel can be *measured* on every frame, and that measurement does not drift:

- the **wall base**, the image of the ground line ``X = 0, Y < 0`` (its
  direction comes from the current homography), and
- the **vertical edge** above the corner (its direction is the camera's
  vertical vanishing direction, which the homography does not give: it is
  measured, and each fit starts the next search),

are each located by the strongest grey-level step of the expected sign along
normals at 1-px steps (``search_px`` either side of the prediction, sub-pixel
by a parabola through the gradient peak), fitted with a total-least-squares
line with outliers dropped, and intersected. The step's sign is learnt on the
first measurement, so a person coming out at the corner does not capture the
search if they are brighter than the street behind them; a darker one makes a
step of the edge's own sign at the foot of the vertical edge and can pull the
corner by up to ``search_px`` (the gate) while they stand there. A measurement
is refused when either edge is weak (median step below ``min_step``), has too
few points or inliers, or lies far from the prediction; the stabiliser then
simply goes without it.

Accuracy on the sim's drives (the true homography plus 1.5 px of prediction
error): the edges are rendered without anti-aliasing, so a near-vertical edge
is quantised to the pixel grid; the intersection is within 0.2-0.3 px rms of
the true corner on every moving drive, with a constant offset of 0.05-0.1 px
(0.5 px on the heavily compressed parked one). About 1 ms a frame on this
machine (two edges of 60 points; twice that after a miss, when each edge's near
end is fitted first). The error changes
from frame to frame as the corner moves, so `stabilize` averages a keyframe's
measurements and `AnchorFilter` carries the constant part as a state.

How the measurements correct the tracker, and why the drive's calibration
limits it: `AnchorFilter`. `stabilize` uses it behind ``corner_anchor``
(on by default; ``bench/stabilize.py`` prints it on and off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class CornerMeasurement:
    """The corner pixel and what was fitted to find it."""

    corner: np.ndarray  # (2,) full-resolution pixel
    wall_dir: np.ndarray  # (2,) unit direction of the wall base in the image, leaving the corner
    vertical_dir: np.ndarray  # (2,) unit direction of the vertical edge, upward in the image
    signs: tuple[float, float]  # sign of the grey-level step across (wall base, vertical edge)


_NEAR_PX = 25.0  # length of the first, short fit of each edge (px from the corner)
_GATE_CHI2 = 13.8  # a keyframe's corner this many squared sigmas from the filter's: refused (chi2, 2 dof, p = 1e-3)


def _perp(d: np.ndarray) -> np.ndarray:
    return np.array([-d[1], d[0]])


def _edge_points(img: np.ndarray, start: np.ndarray, direction: np.ndarray, length: float, search: int,
                 sign: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Sub-pixel points of the strongest step (of ``sign``; 0 = either) along normals of a ray.

    Returns the points (K, 2), their step strengths (grey levels per px, of the chosen sign)
    and the sign found (the median's when ``sign`` is 0).
    """
    h, w = img.shape
    normal = _perp(direction)
    t = np.arange(3.0, length)
    base = start[None, :] + t[:, None] * direction[None, :]
    pad = search + 2
    inside = (base[:, 0] >= pad) & (base[:, 0] < w - 1 - pad) & (base[:, 1] >= pad) & (base[:, 1] < h - 1 - pad)
    base = base[inside]
    if len(base) < 3:
        return np.empty((0, 2)), np.empty(0), sign
    s = np.arange(-search - 1, search + 2, dtype=np.float64)
    P = base[:, None, :] + s[None, :, None] * normal[None, None, :]
    x0, y0 = np.floor(P.reshape(-1, 2).min(axis=0)).astype(int)
    x1, y1 = np.ceil(P.reshape(-1, 2).max(axis=0)).astype(int) + 2
    x0, y0 = max(x0, 0), max(y0, 0)
    roi = img[y0:y1, x0:x1].astype(np.float32)  # only the pixels sampled: the frame stays uint8
    v = cv2.remap(roi, (P[..., 0] - x0).astype(np.float32), (P[..., 1] - y0).astype(np.float32), cv2.INTER_LINEAR)
    g = 0.5 * (v[:, 2:] - v[:, :-2]).astype(np.float64)  # d grey / d s at s[1:-1]
    if sign == 0:
        sign = float(np.sign(np.median(g[np.arange(len(g)), np.argmax(np.abs(g), axis=1)]))) or 1.0
    g = g * sign
    i = np.clip(np.argmax(g[:, 1:-1], axis=1) + 1, 1, g.shape[1] - 2)
    rows = np.arange(len(i))
    a, b, c = g[rows, i - 1], g[rows, i], g[rows, i + 1]
    den = a - 2.0 * b + c
    off = np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0)
    pos = s[1:-1][i] + np.clip(off, -0.5, 0.5)
    return base + pos[:, None] * normal[None, :], b, sign


def _fit_line(pts: np.ndarray, min_inliers: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Total-least-squares line (point, unit direction) with points > max(1 px, 2.5 sigma) off dropped."""
    keep = np.ones(len(pts), bool)
    for _ in range(3):
        q = pts[keep]
        if len(q) < 2:
            return None
        m = q.mean(axis=0)
        dx, dy = (q - m).T
        theta = 0.5 * math.atan2(2.0 * float(dx @ dy), float(dx @ dx - dy @ dy))  # principal axis
        d = np.array([math.cos(theta), math.sin(theta)])
        res = (pts - m) @ _perp(d)
        keep = np.abs(res) < max(1.0, 2.5 * math.sqrt(float(np.mean(res[keep] ** 2))))
    if keep.mean() < min_inliers:
        return None
    return pts[keep].mean(axis=0), d


def _intersect(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> np.ndarray | None:
    A = np.column_stack([d1, -d2])
    if abs(np.linalg.det(A)) < 0.3:  # the two edges within ~17 deg of parallel: no sharp intersection
        return None
    t = np.linalg.solve(A, p2 - p1)
    return p1 + t[0] * d1


def measure_corner(img: np.ndarray, predicted: np.ndarray, wall_dir: np.ndarray, vertical_dir: np.ndarray,
                   *, search_px: int, length_px: float, signs: tuple[float, float] = (0.0, 0.0),
                   min_step: float = 3.0, min_points: int = 12, min_inliers: float = 0.6,
                   near_first: bool = True) -> CornerMeasurement | None:
    """The corner pixel from the wall base and the vertical edge near ``predicted``, or None.

    ``img`` is the full-resolution grey frame, ``wall_dir`` the image direction of the wall
    base leaving the corner (toward the camera), ``vertical_dir`` that of the vertical edge
    (upward); ``signs`` the steps' signs learnt before (0: take the stronger). A corner
    farther than ``search_px`` from ``predicted`` is refused (the gate).
    ``near_first`` fits each edge's near end before its whole length (for a prediction or a
    direction that may be off: the first measurement, one after a miss); without it the whole
    length is searched along the given directions at once, at half the cost.
    """
    predicted = np.asarray(predicted, dtype=np.float64)
    lines = []
    found_signs = []
    for d, sign in ((wall_dir, signs[0]), (vertical_dir, signs[1])):
        d = np.asarray(d, dtype=np.float64)
        d = d / np.linalg.norm(d)
        start, fit, sgn = predicted, None, sign
        # near_first: the edge's near end first, whose offset from the prediction the search covers even
        # where the direction is a few degrees off (a vertical edge's slant is not known at first), then
        # its whole length from where that put the edge and along the direction it gave
        for length in (min(length_px, _NEAR_PX), length_px) if near_first else (length_px,):
            pts, step, sgn = _edge_points(img, start, d, length, int(search_px), sgn)
            if len(pts) < min(min_points, length - 3) or float(np.median(step)) < min_step:
                return None
            fit = _fit_line(pts, min_inliers)
            if fit is None:
                return None
            p, u = fit
            d = u if u @ d > 0 else -u
            start = p + ((predicted - p) @ d) * d  # the prediction moved onto the line
        lines.append((fit[0], d))
        found_signs.append(sgn)
    corner = _intersect(*lines[0], *lines[1])
    if corner is None or math.hypot(*(corner - predicted)) > search_px:
        return None
    return CornerMeasurement(corner=corner, wall_dir=lines[0][1], vertical_dir=lines[1][1],
                             signs=(found_signs[0], found_signs[1]))


def ground_jacobian(H: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """d(ground)/d(pixel) (2x2, metres per px) of the homography ``H`` at ``pixel``."""
    x, y = float(pixel[0]), float(pixel[1])
    pt = np.array([[x, y]])
    q = ((pt @ H[:2, :2].T + H[:2, 2]) / (pt @ H[2, :2] + H[2, 2])[:, None])[0]  # as stabilize._proj does it
    return (H[:2, :2] - np.outer(q, H[2, :2])) / (H[2, 0] * x + H[2, 1] * y + H[2, 2])


class AnchorFilter:
    """Where the corner lies on the ground, and the keyframe chain's drift from it (a Kalman filter).

    State ``[g, e, b]``: the corner's ground position ``g`` under the drive's calibration (fixed,
    unknown); the chain's offset ``e`` (ground metres: the error of the current keyframe's
    homography at the corner), ``e = 0`` on the first keyframe, whose homography *is* the
    calibration; and the measurement's own constant pixel bias ``b`` (the edges' sub-pixel offset
    from the true corner, ``bias_px`` a priori), which no averaging removes. Each keyframe adds a
    random step to ``e`` of ``drift_m`` metres (a keyframe's homography is fitted to features on the
    near floor, so its error is a small ground-to-ground motion, a few mm wherever the corner is in
    the image) plus ``drift_px`` pixels at the corner (the depth of a distant corner, which those
    features fix poorly; measured on the sim drives without the anchor: 3-8 mm across the view and
    ~0.1 px along a distant corner's depth per keyframe). Each keyframe's frames measure ``g + e + J b``
    with ``noise_px`` of independent error per measurement, ``J`` the homography's Jacobian at the
    corner (metres per px). ``J`` is what
    makes this work: seen from 20 m a pixel is ~70 cm of depth, from 3 m a few cm, so the distant
    measurements pin the chain across the view and leave depth to the chain, and as the corner
    comes closer they fix ``g`` (and ``b``) along it. After each update the chain is shifted by
    ``-e`` (the returned shift). A keyframe whose corner is more than 3.7 sigma (chi-square, 2
    degrees of freedom, p = 0.001) from where the filter expects it is refused: what was measured
    is not the landmark the filter holds (a feature off the ground moves with parallax).
    """

    _OBS = np.hstack([np.eye(2), np.eye(2), np.zeros((2, 2))])

    def __init__(self, drift_m: float, drift_px: float, noise_px: float, bias_px: float) -> None:
        self.drift_m, self.drift_px, self.noise_px = drift_m, drift_px, noise_px
        self.x: np.ndarray | None = None  # [g (2), e (2), b (2)]
        self.updates = 0  # keyframes folded in
        self.P = np.diag([1e4, 1e4, 0.0, 0.0, bias_px ** 2, bias_px ** 2])

    def update(self, seen: np.ndarray, J: np.ndarray, n: int, hops: int) -> np.ndarray:
        """Fold in the mean ground position ``seen`` of ``n`` corner measurements made with Jacobian ``J``
        on the keyframe ``hops`` keyframes after the last update's (the first update: on the first
        keyframe). Returns the ground shift (metres) to apply to the chain."""
        if self.x is None:
            self.x = np.concatenate([seen, np.zeros(4)])
        self.P[2:4, 2:4] += hops * (self.drift_m ** 2 * np.eye(2) + self.drift_px ** 2 * (J @ J.T))
        A = self._OBS.copy()
        A[:, 4:] = J
        S = A @ self.P @ A.T + (self.noise_px ** 2 / max(n, 1)) * (J @ J.T)
        innovation = seen - A @ self.x
        if self.updates and float(innovation @ np.linalg.solve(S, innovation)) > _GATE_CHI2:
            return np.zeros(2)  # not the landmark the filter knows (something else found, or parallax)
        self.updates += 1
        K = self.P @ A.T @ np.linalg.inv(S)
        self.x = self.x + K @ innovation
        self.P = (np.eye(6) - K @ A) @ self.P
        self.P = 0.5 * (self.P + self.P.T)
        shift = -self.x[2:4].copy()
        self.x[2:4] = 0.0  # the chain is moved by the shift: its offset is now zero (its uncertainty stays)
        return shift
