"""Who changes which floor point, line of sight, texture filtering and sensor noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_nlos.sim.irradiance import Cylinder, Lighting, person_irradiance, visible_fraction
from vehicle_nlos.sim.sensor import Sensor, SensorSpec
from vehicle_nlos.sim.texture import FloorSpec, FloorTexture

LIGHT = Lighting()


def _observation_grid(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    r, a = np.meshgrid(np.linspace(0.2, 3.0, n), np.radians(np.linspace(0.5, 89.5, n)))
    return r * np.sin(a), -r * np.cos(a)  # X >= 0, Y <= 0; psi = a


def test_hidden_person_changes_only_points_that_see_past_the_edge():
    X, Y = _observation_grid()
    psi = np.degrees(np.arctan2(X, -Y))
    person = Cylinder(x=-3.0, y=1.5, radius=0.25, height=1.7, radiance=0.08)
    bearing = math.degrees(math.atan2(-person.x, person.y))
    dE = person_irradiance(X, Y, person, LIGHT)
    seen = np.vectorize(lambda x, y: visible_fraction(x, y, person))(X, Y) > 0
    assert np.all(dE[~seen] == 0.0)
    assert np.all(dE[seen] < 0.0)          # darker than the sky it hides
    # far field: the boundary between the two is the psi = bearing line (within the person's width)
    far = np.hypot(X, Y) < 1.0
    assert np.all(psi[far & seen] > bearing - 6.0)
    assert np.all(psi[far & ~seen] < bearing + 6.0)
    assert seen.any() and (~seen).any()


def test_person_in_the_open_changes_every_floor_point():
    X, Y = _observation_grid()
    person = Cylinder(x=1.5, y=2.0, radius=0.25, height=1.7, radiance=0.08)
    dE = person_irradiance(X, Y, person, LIGHT)
    assert np.all(dE < 0.0)


def test_float32_agrees_with_float64():
    X, Y = _observation_grid(30)
    person = Cylinder(x=-2.0, y=1.0)
    d64 = person_irradiance(X, Y, person, LIGHT)
    d32 = person_irradiance(X.astype(np.float32), Y.astype(np.float32), person, LIGHT)
    assert d32.dtype == np.float32
    np.testing.assert_allclose(d32, d64, atol=1e-4 * np.abs(d64).max())


def _segments_blocked(cx, cy, qx, qy, n=1500):
    """For each target (qx[i], qy[i]): does the straight segment from the camera cross the building?"""
    s = np.linspace(0.0, 1.0, n)[None, :]
    x, y = cx + s * (qx[:, None] - cx), cy + s * (qy[:, None] - cy)
    return np.any((x < 0) & (y < 0), axis=1)


def test_line_of_sight_against_direct_ray_test():
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(150):
        cam = (rng.uniform(0.5, 6.0), rng.uniform(-12.0, 2.0))
        p = Cylinder(x=rng.uniform(-6.0, 3.0), y=rng.uniform(0.4, 5.0), radius=0.25)
        frac = visible_fraction(cam[0], cam[1], p)
        a = np.linspace(0, 2 * np.pi, 240, endpoint=False)
        clear = ~_segments_blocked(cam[0], cam[1], p.x + p.radius * np.cos(a), p.y + p.radius * np.sin(a))
        if 0 < frac < 0.02:
            continue  # grazing: the ray test's sampling cannot resolve it
        assert (frac > 0) == bool(clear.any()), (cam, p, frac)
        checked += 1
    assert checked > 120


def test_mip_mapped_floor_matches_supersampling_and_point_sampling_aliases():
    spec = FloorSpec(extent=(-2.0, 2.0, -2.0, 2.0), texel=0.01)
    tex = FloorTexture(spec, seed=3)
    rng = np.random.default_rng(0)
    centres = rng.uniform(-1.0, 1.0, size=(400, 2)).astype(np.float32)
    foot = 0.16  # a distant pixel: 16 texels
    # reference: average of 16 x 16 point samples over the (square) footprint
    g = (np.arange(16) + 0.5) / 16 - 0.5
    ox, oy = np.meshgrid(g * foot, g * foot)
    X = (centres[:, 0, None] + ox.ravel()[None, :]).astype(np.float32)
    Y = (centres[:, 1, None] + oy.ravel()[None, :]).astype(np.float32)
    ref = tex.sample(X, Y, np.zeros_like(X)).mean(axis=1)
    mip = tex.sample(centres[:, :1], centres[:, 1:], np.full((400, 1), foot, np.float32))[:, 0]
    point = tex.sample(centres[:, :1], centres[:, 1:], np.zeros((400, 1), np.float32))[:, 0]
    err_mip = np.sqrt(np.mean((mip - ref) ** 2))
    err_point = np.sqrt(np.mean((point - ref) ** 2))
    assert err_mip < 0.5 * err_point
    # a camera moving by a quarter of a footprint: the mip-mapped pixel hardly changes
    shifted = tex.sample(centres[:, :1] + foot / 4, centres[:, 1:], np.full((400, 1), foot, np.float32))[:, 0]
    shifted_point = tex.sample(centres[:, :1] + foot / 4, centres[:, 1:], np.zeros((400, 1), np.float32))[:, 0]
    assert np.std(shifted - mip) < 0.5 * np.std(shifted_point - point)



def test_the_floor_next_to_the_wall_keeps_its_albedo_at_every_pyramid_level():
    """A pixel's pyramid level follows its footprint, which shrinks as a car drives up. Texels under
    the building are never seen, but the coarse levels average across the wall base: with the road's
    albedo there, the sidewalk next to the wall was darker the coarser the level (6-8% at 8-32 cm
    footprints) and brightened as the car came closer, a motion-made signal at bearings ~0 that the
    detector took for a person on the moving drives. Plain floor (no texture), just outside both faces."""
    spec = FloorSpec(extent=(-4.0, 4.0, -4.0, 4.0), contrast=0.0, grain=0.0, joint_spacing=0.0)
    tex = FloorTexture(spec, seed=1)
    along = np.linspace(-2.0, -0.2, 10)
    X = np.concatenate([np.full(10, 0.02), along]).astype(np.float32)[:, None]  # 2 cm off the face X = 0, Y < 0
    Y = np.concatenate([along, np.full(10, 0.02)]).astype(np.float32)[:, None]  # ... and off Y = 0, X < 0
    for foot in (0.01, 0.08, 0.32):
        a = tex.sample(X, Y, np.full((20, 1), foot, np.float32))[:, 0]
        assert np.allclose(a, spec.sidewalk_albedo, rtol=2e-3), foot

def test_sensor_noise_and_quantisation():
    spec = SensorSpec(full_well=7000, read_noise=5, exposure=1.0, gamma=2.2)
    sensor = Sensor(spec, seed=1)
    radiance = np.full((200, 200), 0.2, np.float32)
    img = sensor.expose(radiance, 0.0)
    assert img.dtype == np.uint8
    expected_grey = 255 * 0.2 ** (1 / 2.2)
    assert img.mean() == pytest.approx(expected_grey, abs=0.2)
    assert img.std() == pytest.approx(sensor.grey_noise(expected_grey), rel=0.08)
    assert 1.0 < img.std() < 2.0
