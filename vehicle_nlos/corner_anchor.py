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
  vertical vanishing direction, which the homography gives only for an assumed
  camera, square pixels about the image centre (`vertical_direction`, which
  `stabilize` uses to check a measured corner): it is measured, and each fit
  starts the next search),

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
(0.5 px on the heavily compressed parked one). Both edges are measured in one
pass (one remap, one batched line fit from the points' moments): ~0.4 ms a call
on its own, ~0.7 ms inside the stabiliser's loop (colder caches), twice that after
a miss, when each edge's near end is fitted first. The error changes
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

from vehicle_nlos.stats import median


@dataclass(frozen=True, slots=True)
class CornerMeasurement:
    """The corner pixel and what was fitted to find it."""

    corner: np.ndarray  # (2,) full-resolution pixel
    wall_dir: np.ndarray  # (2,) unit direction of the wall base in the image, leaving the corner
    vertical_dir: np.ndarray  # (2,) unit direction of the vertical edge, upward in the image
    signs: tuple[float, float]  # sign of the grey-level step across (wall base, vertical edge)


_NEAR_PX = 25.0  # length of the first, short fit of each edge (px from the corner)
_GATE_CHI2 = 13.8  # a keyframe's corner this many squared sigmas from the filter's: refused (chi2, 2 dof, p = 1e-3)


def _edge_points(img: np.ndarray, starts: np.ndarray, dirs: np.ndarray, length: float, search: int,
                 signs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Sub-pixel points of the strongest step along normals of E rays (both edges in one pass).

    Ray ``e`` starts at ``starts[e]`` along the unit ``dirs[e]``; its step is of sign ``signs[e]``
    (0 = either: the median's is taken and returned). Returns the points (E, K, 2), their step
    strengths (E, K; grey levels per px, of the chosen sign), which of them are in view (E, K;
    only those are valid) and the signs (E,); None when an edge has fewer than 3 points in view.
    """
    h, w = img.shape
    normals = dirs[:, ::-1] * (-1.0, 1.0)
    t = np.arange(3.0, length)
    base = starts[:, None, :] + t[None, :, None] * dirs[:, None, :]
    pad = search + 2
    bx, by = base[..., 0], base[..., 1]
    inside = (bx >= pad) & (bx < w - 1 - pad) & (by >= pad) & (by < h - 1 - pad)
    if inside.sum(axis=1).min() < 3:
        return None
    s = np.arange(-search - 1, search + 2, dtype=np.float64)
    P = base[:, :, None, :] + s[None, None, :, None] * normals[:, None, None, :]  # (E, K, S, 2)
    ends = P[:, [0, -1]][:, :, [0, -1]].reshape(-1, 2)  # the corners of each edge's band of samples
    x0, y0 = np.maximum(np.floor(ends.min(axis=0)).astype(int), 0)
    x1, y1 = np.ceil(ends.max(axis=0)).astype(int) + 2
    roi = img[y0:y1, x0:x1].astype(np.float32)  # only the pixels sampled: the frame stays uint8
    E, K, S = P.shape[:3]
    grid = (P - (x0, y0)).astype(np.float32).reshape(E * K, S, 2)
    v = cv2.remap(roi, grid, None, cv2.INTER_LINEAR)  # out of view: 0, and those points are not valid
    g = (0.5 * (v[:, 2:] - v[:, :-2]).astype(np.float64)).reshape(E, K, S - 2)  # d grey / d s at s[1:-1]
    signs = signs.copy()
    for e in [e for e, sign in enumerate(signs.tolist()) if sign == 0]:
        ge = g[e][inside[e]]
        signs[e] = float(np.sign(median(ge[np.arange(len(ge)), np.argmax(np.abs(ge), axis=1)]))) or 1.0
    g *= signs[:, None, None]
    i = np.argmax(g[..., 1:-1], axis=2) + 1
    at = (np.arange(E * K) * (S - 2)).reshape(E, K) + i  # the peak's index in g.ravel()
    flat = g.ravel()
    a, b, c = flat[at - 1], flat[at], flat[at + 1]
    den = a - 2.0 * b + c
    off = np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0)
    pos = s[1:-1][i] + np.clip(off, -0.5, 0.5)
    return base + pos[..., None] * normals[:, None, :], b, inside, signs


def _fit_lines(pts: np.ndarray, valid: np.ndarray, min_inliers: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Total-least-squares lines (points (E, 2), unit directions (E, 2)) through the valid points of
    each of E edges, points > max(1 px, 2.5 sigma) off dropped; None when an edge keeps too few.

    Each pass needs only the kept points' moments, taken about each edge's first point so that
    they stay small."""
    d = pts - pts[:, :1, :]
    dd = d[..., :, None] * d[..., None, :]
    keep = valid
    for k in range(3):
        w = keep.astype(np.float64)
        n = w.sum(axis=1)
        if n.min() < 2:
            return None
        m = np.einsum("ek,eki->ei", w, d) / n[:, None]
        C = np.einsum("ek,ekij->eij", w, dd) - n[:, None, None] * m[:, :, None] * m[:, None, :]  # scatter
        theta = 0.5 * np.arctan2(2.0 * C[:, 0, 1], C[:, 0, 0] - C[:, 1, 1])  # the principal axis
        u = np.cos(theta[:, None] - (0.0, 0.5 * math.pi))  # (cos, sin)
        res = np.einsum("eki,ei->ek", d - m[:, None, :], u[:, ::-1] * (-1.0, 1.0))  # along the normal
        sigma = np.sqrt((w * res * res).sum(axis=1) / n)
        kept, keep = keep, valid & (np.abs(res) < np.maximum(1.0, 2.5 * sigma)[:, None])
        if k < 2 and np.array_equal(keep, kept):
            break  # the same points again: the same fit
    w = keep.astype(np.float64)
    n = w.sum(axis=1)
    if (n / valid.sum(axis=1)).min() < min_inliers or n.min() == 0:
        return None
    return pts[:, 0, :] + np.einsum("ek,eki->ei", w, d) / n[:, None], u


def _intersect(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> np.ndarray | None:
    det = float(d2[0] * d1[1] - d1[0] * d2[1])  # of [d1, -d2]
    if abs(det) < 0.3:  # the two edges within ~17 deg of parallel: no sharp intersection
        return None
    rx, ry = p2 - p1
    return p1 + float(d2[0] * ry - d2[1] * rx) / det * d1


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
    dirs = np.array([wall_dir, vertical_dir], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    starts = np.array([predicted, predicted])
    found = np.array(signs, dtype=np.float64)
    # near_first: the edges' near ends first, whose offset from the prediction the search covers even
    # where the direction is a few degrees off (a vertical edge's slant is not known at first), then
    # their whole length from where that put each edge and along the direction it gave
    for length in (min(length_px, _NEAR_PX), length_px) if near_first else (length_px,):
        edges = _edge_points(img, starts, dirs, length, int(search_px), found)
        if edges is None:
            return None
        pts, step, valid, found = edges
        if valid.sum(axis=1).min() < min(min_points, length - 3):
            return None
        if min(median(b[v]) for b, v in zip(step, valid)) < min_step:
            return None
        fit = _fit_lines(pts, valid, min_inliers)
        if fit is None:
            return None
        centre, u = fit
        dirs = np.where(((u * dirs).sum(axis=1) > 0)[:, None], u, -u)
        starts = centre + ((predicted - centre) * dirs).sum(axis=1)[:, None] * dirs  # the prediction, onto each line
    corner = _intersect(centre[0], dirs[0], centre[1], dirs[1])
    if corner is None or math.hypot(*(corner - predicted)) > search_px:
        return None
    return CornerMeasurement(corner=corner, wall_dir=dirs[0], vertical_dir=dirs[1],
                             signs=(float(found[0]), float(found[1])))


def ground_jacobian(H: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """d(ground)/d(pixel) (2x2, metres per px) of the homography ``H`` at ``pixel``."""
    return np.array(jacobian_entries(H, float(pixel[0]), float(pixel[1]))).reshape(2, 2)


def jacobian_entries(H: np.ndarray, x: float, y: float) -> tuple[float, float, float, float]:
    """`ground_jacobian` row by row as plain floats (the stabiliser asks for it several times a frame)."""
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = H.tolist()
    w = h20 * x + h21 * y + h22
    qx, qy = (h00 * x + h01 * y + h02) / w, (h10 * x + h11 * y + h12) / w
    return (h00 - qx * h20) / w, (h01 - qx * h21) / w, (h10 - qy * h20) / w, (h11 - qy * h21) / w


def vertical_direction(H: np.ndarray, pixel: np.ndarray, image_shape: tuple[int, ...]) -> np.ndarray | None:
    """Unit image direction at ``pixel`` toward the vertical vanishing point of the camera whose ground
    homography (image -> ground) is ``H``, for square pixels and the principal point at the image's
    centre; None when ``H`` gives no such camera.

    ``inv(H) = K [r1 r2 t]`` up to scale: with ``K = diag(f, f, 1)`` about the centre, the ground axes
    ``r1 _|_ r2`` give ``f^2``, their cross product the vertical ``r3``, and ``K r3`` its vanishing point.
    (On the sim drives this ``f`` is the drive's K to 0.5%.)"""
    h, w = image_shape[:2]
    centre = np.array([[1.0, 0.0, -(w - 1) / 2], [0.0, 1.0, -(h - 1) / 2], [0.0, 0.0, 1.0]])
    G = centre @ np.linalg.inv(H)
    g1, g2 = G[:, 0], G[:, 1]
    if g1[2] * g2[2] == 0:
        return None
    f2 = -(g1[0] * g2[0] + g1[1] * g2[1]) / (g1[2] * g2[2])
    if not f2 > 0:
        return None
    f = math.sqrt(f2)
    r3 = np.cross(np.array([g1[0] / f, g1[1] / f, g1[2]]), np.array([g2[0] / f, g2[1] / f, g2[2]]))
    v = np.array([f * r3[0], f * r3[1], r3[2]])  # the vanishing point about the centre, homogeneous
    c = np.asarray(pixel, float) - ((w - 1) / 2, (h - 1) / 2)
    d = v[:2] / v[2] - c if abs(v[2]) > 1e-12 * np.linalg.norm(v) else v[:2]
    n = float(np.hypot(*d))
    return d / n if n > 0 else None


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

    def corner_std(self) -> float:
        """The larger axis' std (m) of the corner in the re-anchored chain's frame, ``g + e``: after an update
        the chain is shifted by ``-e``, so where it puts the corner is known this well (on the first keyframe
        ``e`` is 0 with no uncertainty: that is g's own std)."""
        P = self.P[:2, :2] + self.P[2:4, 2:4] + self.P[:2, 2:4] + self.P[2:4, :2]
        return math.sqrt(max(P[0, 0], P[1, 1]))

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
