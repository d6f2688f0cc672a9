"""GroundRaster: the region sampled through texels fixed on the floor (vehicle_nlos/ground_raster.py)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from vehicle_nlos import drive as drive_format
from vehicle_nlos import geometry as g
from vehicle_nlos.errors import GeometryError
from vehicle_nlos.ground_raster import TEXEL_MAX_PIXELS, TEXEL_RANGE_M, GroundRaster

ROOT = Path(__file__).resolve().parents[1]
H0 = drive_format.load(ROOT / "sim_data" / "parked_approach" / "drive.yaml").image_to_ground
SHAPE = (360, 640)
REGION = g.Region()


def _floor_image(H: np.ndarray, floor, shape=SHAPE) -> np.ndarray:
    """The image of a floor whose brightness is ``floor(X, Y)``, sampled at each pixel's ground point."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    p = H @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    X, Y = (p[:2] / p[2]).reshape(2, *shape)
    return floor(X, Y).astype(np.float32)


def test_a_uniform_floor_gives_its_grey_and_about_the_pixels_of_the_pixel_sampler():
    raster, pixels = GroundRaster(REGION, SHAPE, H0), g.GroundSampler(REGION, SHAPE, H0)
    assert raster.grid == pixels.grid  # the same cells: everything downstream is unchanged
    values, mask, n = raster.sample(np.full(SHAPE, 117, np.uint8), H0)
    assert mask.any() and np.allclose(values[mask], 117.0, atol=1e-3) and not values[~mask].any()
    counts = raster.counts(H0)
    assert ((counts > 0) == mask).all() and counts.sum() >= n
    assert n == pytest.approx(pixels.counts(H0).sum(), rel=0.05)  # n_pixels: image pixels, not texels


def test_a_cell_weighs_the_pixels_its_texels_sample_a_bilinear_sample_at_most_per_texel_and_at_least_one():
    """Texels coarser than the pixels (5 cm against this view's 0.9-2.5 cm) each sample one interpolated
    point, worth 2.25 pixels: a cell weighs that per texel, and n_pixels still counts the region's pixels.
    Texels finer than the pixels share them: a cell weighs the pixels they cover, but never below 1."""
    pixels = g.GroundSampler(REGION, SHAPE, H0).counts(H0)
    coarse = GroundRaster(REGION, SHAPE, H0, texel_m=0.05)
    maps = coarse.compute_maps(H0)
    texels = np.bincount(maps.cell, minlength=maps.counts.size).reshape(maps.counts.shape)
    assert np.array_equal(maps.counts, np.where(texels > 0, np.maximum(np.rint(TEXEL_MAX_PIXELS * texels), 1), 0))
    assert maps.counts.sum() < pixels.sum() / 2
    assert maps.n_pixels == pytest.approx(pixels.sum(), rel=0.05)
    fine = GroundRaster(REGION, SHAPE, H0, texel_m=0.002).compute_maps(H0)
    seen = np.count_nonzero(fine.counts)
    assert fine.counts[fine.counts > 0].min() == 1 and fine.n_pixels == pytest.approx(pixels.sum(), rel=0.05)
    assert fine.n_pixels - seen / 2 <= fine.counts.sum() <= fine.n_pixels + seen  # each cell's cover, rounded, >= 1


def test_the_texel_is_the_finest_pixel_footprint_on_the_region_within_its_bounds():
    """``texel_m`` None: this 640x360 view's finest region pixel covers 0.9 cm of floor; a camera of twice
    the resolution halves it; the largest texel allowed and the 2 mm floor bound it; the grid is the one
    of a given texel, and a raster made with the texel found is the same raster."""
    (v0, _, u0, _), inside, *_ = g.GroundSampler(REGION, SHAPE, H0)._region_pixels(H0)
    pv, pu = np.nonzero(inside)
    finest = math.sqrt(g.footprint_area(H0, pu + u0 + 0.0, pv + v0 + 0.0).min())

    def texel(shape, H, largest):
        return GroundRaster(REGION, shape, H, texel_m=None, largest_texel_m=largest).texel_m

    found = GroundRaster(REGION, SHAPE, H0, texel_m=None, largest_texel_m=0.01)
    assert 0.008 < finest < 0.01 and found.texel_m == pytest.approx(finest)
    given = GroundRaster(REGION, SHAPE, H0, texel_m=found.texel_m)
    assert given.grid == found.grid and np.array_equal(given._cells, found._cells)
    half = np.diag([0.5, 0.5, 1.0])  # 1280x720 pixels of the same view: (u, v) -> (u / 2, v / 2)
    assert texel((720, 1280), H0 @ half, 0.01) == pytest.approx(finest / 2, rel=0.02)
    assert texel(SHAPE, H0, 0.005) == 0.005
    eighth = np.diag([0.125, 0.125, 1.0])
    assert texel((2880, 5120), H0 @ eighth, 0.01) == TEXEL_RANGE_M[0]
    with pytest.raises(GeometryError, match="texel size"):
        GroundRaster(REGION, SHAPE, H0, texel_m=None, largest_texel_m=0.5)


def test_cells_take_the_floor_under_them():
    """A floor brightness that varies with psi and rho comes out at each cell's centre."""
    def floor(X, Y):
        return 100.0 + 30.0 * np.cos(3.0 * np.arctan2(X, -Y)) + 10.0 * np.hypot(X, Y)

    raster = GroundRaster(REGION, SHAPE, H0)
    values, mask, _ = raster.sample(_floor_image(H0, floor), H0)
    grid = raster.grid
    psi, rho = np.meshgrid(g.psi_bin_centres(grid.n_psi),
                           np.linspace(REGION.rho_min, REGION.rho_max, 2 * grid.n_rho + 1)[1::2])
    expected = floor(rho * np.sin(psi), -rho * np.cos(psi))
    err = np.abs(values - expected)[mask]
    assert np.median(err) < 0.1 and np.percentile(err, 99) < 1.0


def test_a_right_hand_corner_samples_the_mirror_image_alike():
    """The reflection in a right-hand corner's homography (drive-format.md) is handled like the rest."""
    flip = np.array([[-1.0, 0.0, SHAPE[1] - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(3)
    image = rng.integers(40, 200, SHAPE, dtype=np.uint8)
    left, right = GroundRaster(REGION, SHAPE, H0), GroundRaster(REGION, SHAPE, H0 @ flip)
    a, ma, na = left.sample(image, H0)
    b, mb, nb = right.sample(np.ascontiguousarray(image[:, ::-1]), H0 @ flip)
    assert np.array_equal(ma, mb) and na == nb
    # remap interpolates at 1/32 px, and mirrored float32 positions can round to neighbouring 32nds: on this
    # white-noise image (std 46 grey) cells differ by up to ~0.01 grey (median 0.001); a wrong flip by tens
    np.testing.assert_allclose(a, b, atol=0.02)


def test_a_camera_sliding_over_a_textured_floor_keeps_its_cells_steady():
    """The point of the raster. A textured floor (8-25 cm wavelengths: band-limited at these pixels, as a
    lens and the simulator's footprint-filtered texture make it), seen by a camera whose view slides by
    a fraction of a pixel each frame: binned by pixel centres, a cell's mean jumps as pixels cross its
    edges; through texels it follows the floor. Over the cells both see in every frame, the temporal
    spread of a cell's value is several times lower, with the same homographies."""
    rng = np.random.default_rng(7)
    k = rng.uniform(2 * math.pi / 0.25, 2 * math.pi / 0.08, (24, 2)) * rng.choice([-1, 1], (24, 2))
    phase = rng.uniform(0, 2 * math.pi, 24)

    def floor(X, Y):
        return 120.0 + sum(2.0 * np.cos(kx * X + ky * Y + p) for (kx, ky), p in zip(k, phase))

    series = {}
    for name, make in (("pixels", g.GroundSampler), ("texels", GroundRaster)):
        sampler = make(REGION, SHAPE, H0)
        frames = []
        for step in range(12):
            S = np.array([[1.0, 0.0, 0.37 * step], [0.0, 1.0, 0.23 * step], [0.0, 0.0, 1.0]])
            H = H0 @ S  # the same floor, the pixel grid moved by (0.37, 0.23) px a frame
            image = np.clip(np.rint(_floor_image(H, floor)), 0, 255).astype(np.uint8)
            values, mask, _ = sampler.sample(image, H)
            frames.append(np.where(mask, values, np.nan))
        series[name] = np.array(frames)
    both = np.all(np.isfinite(series["pixels"]) & np.isfinite(series["texels"]), axis=0)
    assert both.sum() > 1000
    spread = {name: float(np.median(v[:, both].std(axis=0))) for name, v in series.items()}
    assert spread["texels"] < spread["pixels"] / 3, spread  # measured 0.15 against 1.40 grey


def test_a_repeated_homography_reuses_where_the_texels_fall():
    raster = GroundRaster(REGION, SHAPE, H0)
    raster.sample(np.zeros(SHAPE, np.uint8), H0)
    placed = raster._texels
    raster.sample(np.ones(SHAPE, np.uint8), H0.copy())
    assert raster._texels is placed


@pytest.mark.parametrize("shift_px", [0.0, 200.0])
def test_a_cell_is_the_mean_of_its_texels_in_view_whether_all_or_some_are(shift_px):
    """A region wholly in view (no shift) takes its texels per cell from construction, a region partly
    out of the frame (the image shifted 200 px) counts the ones it sees: both give each cell the mean
    of its texels' values in view and the pixel cover of those texels."""
    raster = GroundRaster(REGION, SHAPE, H0)
    H = H0 @ np.array([[1.0, 0.0, shift_px], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # pixel u -> ground of u + shift
    maps = raster.compute_maps(H)
    assert (maps.n == raster._X.size) == (shift_px == 0.0) and maps.n > 1000
    texels = np.bincount(maps.cell, minlength=maps.inv_texels.size)
    assert np.array_equal(maps.inv_texels, np.where(texels > 0, 1.0 / np.maximum(texels, 1), 0.0))
    assert np.array_equal(maps.counts.ravel() > 0, texels > 0)
    image = np.random.default_rng(5).integers(0, 255, SHAPE, dtype=np.uint8)
    raster.adopt(maps)
    values, mask, n = raster.sample(image, H)
    v0, _, u0, _ = maps.crop
    at = cv2.remap(image[v0:, u0:].astype(np.float32), maps.map_u, maps.map_v, cv2.INTER_LINEAR).ravel()[:maps.n]
    expected = np.bincount(maps.cell, weights=at, minlength=texels.size) / np.maximum(texels, 1)
    assert np.allclose(values.ravel()[texels > 0], expected[texels > 0], atol=1e-3) and n == maps.n_pixels


def test_a_region_out_of_view_is_all_masked_and_bad_settings_are_refused():
    raster = GroundRaster(REGION, SHAPE, H0)
    away = H0 @ np.array([[1.0, 0.0, 5000.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # region far off the frame
    values, mask, n = raster.sample(np.full(SHAPE, 50, np.uint8), away)
    assert n == 0 and not mask.any() and not values.any()
    with pytest.raises(GeometryError, match="texel size"):
        GroundRaster(REGION, SHAPE, H0, texel_m=0.5)
    with pytest.raises(GeometryError, match="texel size"):
        GroundRaster(REGION, SHAPE, H0, texel_m=0.001)  # millions of texels: finer than any pixel footprint there
    with pytest.raises(GeometryError, match="pixel blocks"):
        GroundRaster(REGION, SHAPE, H0, block=2)
    with pytest.raises(GeometryError, match="do not fit"):
        raster.adopt(g.GroundSampler(REGION, SHAPE, H0).compute_maps(H0))
    with pytest.raises(GeometryError, match="do not fit"):
        raster.adopt(GroundRaster(REGION, SHAPE, H0, psi_bins=90).compute_maps(H0))


@pytest.mark.parametrize("sampler", ["texels", "pixels"])
def test_the_reported_per_pixel_noise_is_the_pixels_noise_through_texels_as_binning_pixels(sampler):
    """White pixel noise of std 2 through the sampler, the background and the inference comes out as a
    per-pixel noise of ~2. Through texels most cells of this parked 640x360 view are smaller than a pixel
    and share its noise with their neighbours: the median the estimate takes is ~0.3 of the pixel variance,
    and without the maps' noise gain it reported 1.2."""
    from vehicle_nlos.background import GroundBackground
    from vehicle_nlos.cornercam import CornerInference

    s = GroundRaster(REGION, SHAPE, H0, texel_m=None, largest_texel_m=0.007) if sampler == "texels" \
        else g.GroundSampler(REGION, SHAPE, H0)
    gain = s.noise_gain(H0)
    assert (0.2 < gain < 0.5) if sampler == "texels" else gain == 1.0
    rng = np.random.default_rng(5)
    bg, inference = GroundBackground(), CornerInference()
    sigma = 2.0
    for k in range(90):
        image = np.clip(np.rint(120 + sigma * rng.standard_normal(SHAPE)), 0, 255).astype(np.uint8)
        values, mask, n = s.sample(image, H0)
        r = bg.update(values, mask, s.counts(H0), k / 30, n)
        if r.valid:
            p = inference.update(r.values, r.mask, r.counts, 1 / 30, r.n_pixels, s.noise_gain(H0))
    assert p.valid and p.noise == pytest.approx(math.hypot(sigma, math.sqrt(1 / 12)), rel=0.08)


def test_the_noise_gain_follows_the_texel_size_and_goes_with_the_maps():
    """Texels finer than the pixels share them (cells of a third of a pixel's noise variance at weight 1);
    coarser, each is an independent bilinear sample weighed as one: the gain rises with the texel size. The
    maps a tracker process sends carry it (to_parts); a region out of view has no cell to tell it."""
    from vehicle_nlos.ground_raster import TexelMaps

    gains = [GroundRaster(REGION, SHAPE, H0, texel_m=t).compute_maps(H0).noise_gain for t in (0.005, 0.02, 0.05)]
    assert 0.25 < gains[0] < gains[1] < gains[2] < 1.3, gains
    raster = GroundRaster(REGION, SHAPE, H0, texel_m=0.02)
    maps = raster.compute_maps(H0)
    assert TexelMaps.from_parts(*maps.to_parts()).noise_gain == maps.noise_gain
    away = np.array([[1.0, 0.0, 5000.0], [0.0, 1.0, 5000.0], [0.0, 0.0, 1.0]]) @ H0  # the region 5 km off
    assert raster.compute_maps(away).n == 0 and math.isnan(raster.compute_maps(away).noise_gain)
