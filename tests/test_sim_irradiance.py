"""The floor irradiance of people and walls against brute-force ray casting over the hemisphere."""

from __future__ import annotations

import numpy as np
import pytest

from vehicle_nlos.sim.irradiance import (Cylinder, Lighting, background_irradiance, building_distance,
                                         person_irradiance, visible_fraction)

LIGHT = Lighting(sky=1.0, horizon=0.3, skyline_deg=25.0, wall=0.4, wall_height=6.0)


def _radiance(px, py, alpha, elev, light, person):
    """Radiance seen from floor point (px, py) along (alpha, elev) by direct ray casting."""
    ux, uy, tan_e = np.cos(alpha), np.sin(alpha), np.tan(elev)
    out = np.where(elev < np.radians(light.skyline_deg), light.horizon, light.sky)
    s_b = building_distance(np.full_like(ux, px), np.full_like(uy, py), ux, uy)
    hit_b = s_b * tan_e <= light.wall_height
    dist = np.where(hit_b, s_b, np.inf)
    out = np.where(hit_b, light.wall, out)
    if person is not None:
        ox, oy = px - person.x, py - person.y
        b = ox * ux + oy * uy
        disc = b * b - (ox * ox + oy * oy - person.radius ** 2)
        s1 = -b - np.sqrt(np.maximum(disc, 0.0))
        hit_p = (disc > 0) & (s1 > 0) & (s1 * tan_e <= person.height) & (s1 < dist)
        out = np.where(hit_p, person.radiance, out)
    return out


def brute_force_delta(px, py, person, light, n=1500):
    """Delta E by midpoint integration over an azimuth window around the person x elevation."""
    d = np.hypot(person.x - px, person.y - py)
    half = np.arcsin(person.radius / d) * 1.02
    ac = np.arctan2(person.y - py, person.x - px)
    da, de = 2 * half / n, (np.pi / 2) / n
    alpha = ac - half + (np.arange(n) + 0.5) * da
    elev = (np.arange(n) + 0.5) * de
    A, Ee = np.meshgrid(alpha, elev, indexing="ij")
    diff = _radiance(px, py, A, Ee, light, person) - _radiance(px, py, A, Ee, light, None)
    return float(np.sum(diff * np.sin(Ee) * np.cos(Ee)) * da * de)


def brute_force_background(px, py, light, n=1200):
    da, de = 2 * np.pi / n, (np.pi / 2) / n
    A, Ee = np.meshgrid((np.arange(n) + 0.5) * da, (np.arange(n) + 0.5) * de, indexing="ij")
    return float(np.sum(_radiance(px, py, A, Ee, light, None) * np.sin(Ee) * np.cos(Ee)) * da * de)


PERSON = Cylinder(x=-2.5, y=1.3, radius=0.25, height=1.7, radiance=0.15)


@pytest.mark.parametrize("point", [(2.5, -0.3), (1.5, -0.2), (0.5, 0.5), (1.0, 1.0), (-3.0, 3.5), (-2.5, 0.4),
                                   (-2.5, 3.0)])
def test_person_irradiance_matches_brute_force(point):
    """Unclipped views, including (-2.5, 3.0) which sees the person in front of the wall Y=0."""
    px, py = point
    exact = float(person_irradiance(np.array([px]), np.array([py]), PERSON, LIGHT)[0])
    brute = brute_force_delta(px, py, PERSON, LIGHT)
    assert abs(exact) > 1e-4
    assert exact == pytest.approx(brute, rel=0.01)


def test_partially_hidden_person_matches_brute_force():
    # a floor point whose line to the person grazes the corner edge: the silhouette is clipped
    px, py = 1.0, -0.45
    exact = float(person_irradiance(np.array([px]), np.array([py]), PERSON, LIGHT)[0])
    assert 0.05 < visible_fraction(px, py, PERSON) < 0.95
    brute = brute_force_delta(px, py, PERSON, LIGHT)
    assert exact == pytest.approx(brute, rel=0.01)


def test_background_matches_brute_force():
    pts = [(1.0, -1.0), (0.2, -3.0), (3.0, 2.0), (-2.0, 1.5)]
    exact = background_irradiance(np.array([p[0] for p in pts]), np.array([p[1] for p in pts]), LIGHT)
    for (px, py), e in zip(pts, exact):
        assert e == pytest.approx(brute_force_background(px, py, LIGHT), rel=0.005)
