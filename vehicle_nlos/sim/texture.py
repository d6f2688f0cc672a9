"""Floor albedo: a multi-scale procedural texture with a mip-map, sampled per pixel footprint.

A camera pixel integrates the floor over its footprint. Point-sampling a fine
texture aliases as the vehicle moves (flicker no real camera shows), so the
texture is kept as a Gaussian pyramid and each pixel reads the level whose texel
matches the largest axis of its footprint (trilinear: two levels, blended).
The texels under the building are never seen; they carry the sidewalk's paving,
because the coarse levels average across the wall base: with the road's albedo
there the floor next to the wall was 6-8% darker at 8-32 cm footprints and
brightened as a car drove up (a signal at bearings ~0 that no real floor makes).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class FloorSpec:
    """What the floor looks like (albedos are fractions of incident light reflected)."""

    albedo: float = 0.25            # mean albedo of the road
    contrast: float = 0.12          # relative std of the multi-scale variation
    grain: float = 0.06             # relative std of fine (1-3 texel) grain
    sidewalk_width: float = 2.0     # m of paving along both building faces
    sidewalk_albedo: float = 0.30
    joint_spacing: float = 0.5      # m between paving joints (0 = none)
    lane_line_x: float = 0.0        # X of a dashed white lane line (0 = none)
    texel: float = 0.01             # m per texel of the finest level
    extent: tuple[float, float, float, float] = (-12.0, 12.0, -24.0, 16.0)  # X0, X1, Y0, Y1 (m)


def _octave_noise(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> np.ndarray:
    """Unit-variance smooth noise with features of ~``cell`` texels (white noise, cubic upsampled)."""
    small = (max(2, shape[0] // cell + 3), max(2, shape[1] // cell + 3))
    coarse = rng.standard_normal(small).astype(np.float32)
    big = cv2.resize(coarse, (small[1] * cell, small[0] * cell), interpolation=cv2.INTER_CUBIC)
    out = big[cell:cell + shape[0], cell:cell + shape[1]]
    return out / max(float(out.std()), 1e-6)


class FloorTexture:
    """Albedo pyramid over the rectangle ``spec.extent`` of the corner frame."""

    def __init__(self, spec: FloorSpec, seed: int) -> None:
        self.spec = spec
        rng = np.random.default_rng(seed)
        x0, x1, y0, y1 = spec.extent
        w_tex = int(round((x1 - x0) / spec.texel))
        h = int(round((y1 - y0) / spec.texel))
        shape = (h, w_tex)
        var = np.zeros(shape, np.float32)
        for cell, weight in ((400, 0.5), (100, 0.5), (25, 0.5), (6, 0.4)):
            var += weight * _octave_noise(rng, shape, cell)
        var *= spec.contrast / max(float(var.std()), 1e-6)
        var += spec.grain * rng.standard_normal(shape).astype(np.float32)
        X = (x0 + (np.arange(w_tex, dtype=np.float32) + 0.5) * spec.texel)[None, :]
        Y = (y0 + (np.arange(h, dtype=np.float32) + 0.5) * spec.texel)[:, None]
        # the paving also runs on under the building (X < 0, Y < 0), which nobody sees: the pyramid's
        # coarse levels average texels across the wall base, and a road albedo there darkened the floor
        # next to the wall by how coarse a level the pixel read, so it brightened as a car drove up
        w = spec.sidewalk_width
        walk = (X < w) & (Y < w) if w > 0 else np.zeros((h, w_tex), bool)  # both faces' paving, and under the building
        base = np.where(walk, spec.sidewalk_albedo, spec.albedo).astype(np.float32)
        if spec.joint_spacing > 0:
            half_joint = 0.006
            jx = np.abs(((X + spec.joint_spacing / 2) % spec.joint_spacing) - spec.joint_spacing / 2) < half_joint
            jy = np.abs(((Y + spec.joint_spacing / 2) % spec.joint_spacing) - spec.joint_spacing / 2) < half_joint
            base = np.where(walk & (jx | jy), base * 0.55, base)
        if spec.lane_line_x > 0:
            line = (np.abs(X - spec.lane_line_x) < 0.06) & ((Y % 6.0) < 3.0)
            base = np.where(line, 0.65, base)
        albedo = np.clip(base * (1.0 + var), 0.02, 0.95).astype(np.float32)
        self.levels = [albedo]
        while min(self.levels[-1].shape) > 8:
            self.levels.append(cv2.pyrDown(self.levels[-1], borderType=cv2.BORDER_REFLECT101))

    def sample(self, X: np.ndarray, Y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Albedo at ground points averaged over footprints (m, the longest axis), float32."""
        spec = self.spec
        col0 = ((X - spec.extent[0]) / spec.texel - 0.5).astype(np.float32)
        row0 = ((Y - spec.extent[2]) / spec.texel - 0.5).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.log2(np.maximum(footprint / spec.texel, 1.0)).astype(np.float32)
        top = len(self.levels) - 1
        lam = np.nan_to_num(np.clip(lam, 0.0, top), nan=float(top))
        lo = np.floor(lam).astype(np.int32)
        frac = lam - lo
        lo2 = lo.reshape(lo.shape[0], -1)
        row_min, row_max = lo2.min(axis=1), lo2.max(axis=1) + 1  # levels each row reads
        out = np.zeros(X.shape, np.float32)
        for i in range(top + 1):
            used = np.flatnonzero((row_min <= i) & (row_max >= i))
            if used.size == 0:
                continue
            r0, r1 = used[0], used[-1] + 1
            sl_lo, sl_f = lo[r0:r1], frac[r0:r1]
            weight = np.where(sl_lo == i, 1.0 - sl_f, np.where(sl_lo == i - 1, sl_f, 0.0)).astype(np.float32)
            scale = 0.5 ** i
            # cv2.pyrDown centres texel j of level i on texel j * 2**i of level 0 (not on
            # (j + 0.5) * 2**i - 0.5): with that offset the floor pattern slid across the ground
            # as the mip level changed with distance (~1 cm/s at 1.5 m/s), a motion no real
            # floor has, which biased every tracker against the true homographies.
            mx = col0[r0:r1] * scale
            my = row0[r0:r1] * scale
            val = cv2.remap(self.levels[i], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
            out[r0:r1] += weight * val
        return out
