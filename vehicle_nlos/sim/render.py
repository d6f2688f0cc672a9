"""Ray-cast renderer: floor, building, people and environment as seen by the vehicle camera.

Each pixel's ray is intersected with the floor (z = 0), the building box
(X < 0, Y < 0, z <= H_b) and every person's cylinder; the nearest hit decides the
radiance. Floor radiance is ``albedo / pi * E``: the albedo is read from the
mip-mapped texture over the pixel's footprint (`texture.FloorTexture.sample`),
``E`` is the static background irradiance (precomputed on a 12.5 cm grid) plus each
person's exact ``Delta E`` (`irradiance.person_irradiance`), evaluated at every
pixel within `NEAR_CORNER` of the corner (where the penumbra fans out over few
pixels) and elsewhere on a grid of ``person_step`` x ``person_step`` pixel blocks,
interpolated (it is smooth there). Walls, facades and sky have the radiances of `irradiance.Lighting`.
Everything is scaled by the scene's global illumination factor (clouds).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vehicle_nlos.sim.camera import CameraSpec, Pose, Rig
from vehicle_nlos.sim.irradiance import Cylinder, background_irradiance, building_distance, person_irradiance, \
    visible_fraction
from vehicle_nlos.sim.scene import Scene
from vehicle_nlos.sim.texture import FloorTexture

BG_CELL = 0.125  # m, grid of the precomputed background irradiance
NEAR_CORNER = 4.0  # m: within this radius of the corner people's irradiance is evaluated at every pixel


@dataclass(slots=True)
class Frame:
    """Linear radiance image and what the camera saw of each person."""

    radiance: np.ndarray             # float32 (H, W)
    pose: Pose
    person_pixels: list[int]         # pixels showing each person
    person_los: list[bool]           # direct line of sight from the camera centre


def _pixel_rays(K: np.ndarray, width: int, height: int, step: int = 1) -> np.ndarray:
    """Camera-frame ray directions K^-1 [u, v, 1] at block centres of ``step`` pixels, (h, w, 3)."""
    us = (np.arange(width // step) + 0.5) * step - 0.5
    vs = (np.arange(height // step) + 0.5) * step - 0.5
    U, V = np.meshgrid(us, vs)
    pix = np.stack([U, V, np.ones_like(U)], axis=-1)
    return (pix @ np.linalg.inv(K).T).astype(np.float32)


class Renderer:
    """Renders frames of one scenario; all randomness comes from ``seed``."""

    def __init__(self, scene: Scene, cam: CameraSpec, rig: Rig, seed: int, person_step: int = 2) -> None:
        self.scene, self.cam, self.rig, self.seed = scene, cam, rig, seed
        self.K = cam.K
        self.step = person_step
        self.rays = _pixel_rays(self.K, cam.width, cam.height)
        self.rays_small = _pixel_rays(self.K, cam.width, cam.height, person_step)
        self.floor = FloorTexture(scene.floor, seed)
        x0, x1, y0, y1 = scene.floor.extent
        gx = np.round(x0 + BG_CELL * np.arange(int(round((x1 - x0) / BG_CELL)) + 1), 9)
        gy = np.round(y0 + BG_CELL * np.arange(int(round((y1 - y0) / BG_CELL)) + 1), 9)
        GX, GY = np.meshgrid(gx, gy)
        self.e_bg = background_irradiance(GX, GY, scene.lighting).astype(np.float32)
        rng = np.random.default_rng([seed, 3])
        self._wall_k = rng.uniform(0.2, 1.5, size=(4, 2))
        self._wall_p = rng.uniform(0, 2 * np.pi, size=4)

    # --- pieces -------------------------------------------------------------------------------

    def _background(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        x0, _, y0, _ = self.scene.floor.extent
        # grid nodes inside the building hold 0: never interpolate across a face toward them
        gx = (X - x0) / BG_CELL
        gy = (Y - y0) / BG_CELL
        ix0, iy0 = -x0 / BG_CELL, -y0 / BG_CELL
        gx = np.where((X >= 0) & (Y < 0), np.maximum(gx, ix0 + 1e-3), gx)
        gy = np.where((Y >= 0) & (X < 0), np.maximum(gy, iy0 + 1e-3), gy)
        return cv2.remap(self.e_bg, gx.astype(np.float32), gy.astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def _wall_pattern(self, along: np.ndarray, z: np.ndarray) -> np.ndarray:
        k, p = self._wall_k, self._wall_p
        s = sum(np.sin(k[i, 0] * along + k[i, 1] * z + p[i]) for i in range(4)) * (0.5 / np.sqrt(2))
        return 1.0 + self.scene.wall_albedo_var * s

    def _ground(self, pose: Pose, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World rays and floor hits: (D, t_ground (inf = no hit), X, Y)."""
        D = rays @ pose.R.astype(np.float32)
        dz = D[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):  # no hit: t = inf, and inf * 0 is discarded
            tg = np.where(dz < -1e-6, -pose.c[2] / dz, np.inf).astype(np.float32)
            fin = np.isfinite(tg)
            X = np.where(fin, pose.c[0] + tg * D[..., 0], 0.0).astype(np.float32)
            Y = np.where(fin, pose.c[1] + tg * D[..., 1], 0.0).astype(np.float32)
        return D, tg, np.clip(X, -1e4, 1e4), np.clip(Y, -1e4, 1e4)

    def _footprint(self, pose: Pose, D: np.ndarray) -> np.ndarray:
        """Longest axis (m) of each pixel's footprint on the floor (singular value of d(X,Y)/d(u,v))."""
        f = self.K[0, 0]
        du, dv = pose.R[0] / f, pose.R[1] / f
        dz = np.minimum(D[..., 2], -1e-6)
        cz = pose.c[2]
        cols = []
        for dd in (du, dv):
            g = (-cz / dz ** 2)[..., None] * (dd[None, None, :2] * dz[..., None] - D[..., :2] * dd[2])
            cols.append(g)
        a = (cols[0] ** 2).sum(-1) + (cols[1] ** 2).sum(-1)
        det = cols[0][..., 0] * cols[1][..., 1] - cols[0][..., 1] * cols[1][..., 0]
        return np.sqrt(0.5 * (a + np.sqrt(np.maximum(a * a - 4 * det * det, 0.0))))

    def _person_hit(self, pose: Pose, D: np.ndarray, p: Cylinder) -> np.ndarray:
        """Ray parameter of the first hit on a person (inf if none), tested inside its image bounding box."""
        out = np.full(D.shape[:2], np.inf, np.float32)
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        r = p.radius * 1.1
        pts = np.array([[p.x + r * np.cos(a), p.y + r * np.sin(a), z] for a in ang for z in (0.0, p.height)])
        cam = (pts - pose.c) @ pose.R.T
        if np.all(cam[:, 2] <= 0.05):
            return out
        if np.any(cam[:, 2] <= 0.05):  # straddles the image plane: test everything
            box = (0, D.shape[0], 0, D.shape[1])
        else:
            uv = cam @ self.K.T
            u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
            box = (max(0, int(np.floor(v.min())) - 1), min(D.shape[0], int(np.ceil(v.max())) + 2),
                   max(0, int(np.floor(u.min())) - 1), min(D.shape[1], int(np.ceil(u.max())) + 2))
        if box[0] < box[1] and box[2] < box[3]:
            out[box[0]:box[1], box[2]:box[3]] = self._cylinder_hit(pose.c, D[box[0]:box[1], box[2]:box[3]], p)
        return out

    @staticmethod
    def _cylinder_hit(c: np.ndarray, D: np.ndarray, p: Cylinder) -> np.ndarray:
        """Ray parameter of the first hit on a person's cylinder (inf if none)."""
        ox, oy = c[0] - p.x, c[1] - p.y
        dx, dy, dz = D[..., 0], D[..., 1], D[..., 2]
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        disc = b * b - a * (ox * ox + oy * oy - p.radius ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            t1 = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            z1 = c[2] + t1 * dz
            side = (disc > 0) & (t1 > 0) & (z1 >= 0) & (z1 <= p.height)
            t_cap = (p.height - c[2]) / dz
            cx, cy = ox + t_cap * dx, oy + t_cap * dy
            cap = (dz < 0) & (c[2] > p.height) & (t_cap > 0) & (cx * cx + cy * cy <= p.radius ** 2)
        return np.where(side, t1, np.where(cap, t_cap, np.inf)).astype(np.float32)

    # --- frame --------------------------------------------------------------------------------

    def render(self, t: float) -> Frame:
        scene, light = self.scene, self.scene.lighting
        pose = self.rig.pose(t)
        c = pose.c
        g = scene.illumination(t, self.seed)
        people = [p.at(t) for p in scene.people]
        D, tg, X, Y = self._ground(pose, self.rays)

        # building: entry through a face below the roof
        tb = building_distance(np.float32(c[0]), np.float32(c[1]), D[..., 0], D[..., 1]).astype(np.float32)
        fin_b = np.isfinite(tb)
        zb = c[2] + np.where(fin_b, tb, 0.0) * D[..., 2]
        tb = np.where(fin_b & (zb >= 0) & (zb <= light.wall_height), tb, np.float32(np.inf))

        # smooth per-pixel quantities on the coarse grid: people's irradiance and the footprint
        size = (self.cam.width, self.cam.height)
        Ds, tgs, Xs, Ys = self._ground(pose, self.rays_small)
        on_floor = np.isfinite(tgs)
        E = self._background(X, Y)
        if people:
            dE = np.zeros(Xs.shape, np.float32)
            for p in people:
                dE[on_floor] += person_irradiance(Xs[on_floor], Ys[on_floor], p, light)
            dE = cv2.resize(dE, size, interpolation=cv2.INTER_LINEAR)
            # near the corner the penumbra fans out over few pixels: evaluate every pixel exactly
            near = np.isfinite(tg) & (X * X + Y * Y < NEAR_CORNER ** 2)
            if np.any(near):
                exact = np.zeros(int(near.sum()), np.float32)
                for p in people:
                    exact += person_irradiance(X[near], Y[near], p, light)
                dE[near] = exact
            E = E + dE
        foot = cv2.resize(self._footprint(pose, Ds).astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
        albedo = self.floor.sample(X, Y, foot)
        L = albedo * E * np.float32(1 / np.pi)

        # environment where the floor is not hit
        elev_sin = D[..., 2] / np.linalg.norm(D, axis=-1)
        sky = np.where(elev_sin > np.sin(np.radians(light.skyline_deg)), light.sky, light.horizon)
        L = np.where(np.isfinite(tg), L, sky.astype(np.float32))

        # walls in front of floor/sky
        wall = tb < tg
        if np.any(wall):
            tw, Dw = tb[wall], D[wall]
            hx, hy, hz = c[0] + tw * Dw[:, 0], c[1] + tw * Dw[:, 1], c[2] + tw * Dw[:, 2]
            along = np.where(np.abs(hx) < np.abs(hy), hy, hx)
            L[wall] = (light.wall * self._wall_pattern(along, hz)).astype(np.float32)
        nearest = np.minimum(tg, tb)

        hits = [self._person_hit(pose, D, p) for p in people]
        for tp in hits:
            nearest = np.minimum(nearest, tp)
        pixels, los = [], []
        for p, tp in zip(people, hits):
            shown = np.isfinite(tp) & (tp <= nearest)
            L = np.where(shown, np.float32(p.radiance), L)
            pixels.append(int(shown.sum()))
            los.append(visible_fraction(float(c[0]), float(c[1]), p) > 0.0)
        return Frame(radiance=(L * np.float32(g)).astype(np.float32), pose=pose, person_pixels=pixels,
                     person_los=los)
