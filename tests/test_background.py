"""Background: EMA in ground coordinates, warm-up of new cells, reset on a sudden global change."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_nlos.background import GroundBackground
from vehicle_nlos.errors import ParameterError

SHAPE = (60, 180)
FPS = 30.0


def floor(rng) -> np.ndarray:
    """A textured floor: cell brightness 60..180 grey levels."""
    return (120 + 30 * rng.standard_normal(SHAPE)).clip(60, 180).astype(np.float32)


def frame(rng, base, counts, gain=1.0, noise=1.5):
    return (gain * base + noise * rng.standard_normal(SHAPE) / np.sqrt(np.maximum(counts, 1))).astype(np.float32)


@pytest.mark.parametrize("motion", [False, True])
def test_residual_is_noise_after_warm_up_and_follows_the_time_constant(motion):
    """(With the texture-motion fit on, as off: 8 coefficients over 10800 cells take nothing visible.)"""
    rng = np.random.default_rng(0)
    base = floor(rng)
    counts = rng.integers(1, 4, SHAPE)
    bg = GroundBackground(time_constant_s=2.0, warmup_frames=15, gain_compensation=False,  # the EMA alone
                          motion_compensation=motion)
    for k in range(90):
        r = bg.update(frame(rng, base, counts), counts > 0, counts, k / FPS)
    assert r.valid and r.mask.all()
    # residual noise per pixel: 1.5 (plus the background's own share, ~1/(2 * 60 frames))
    assert np.std(r.values * np.sqrt(counts)) == pytest.approx(1.5, rel=0.05)
    # a local step of +3 levels decays in the residual as exp(-t / tau)
    step = np.zeros(SHAPE, np.float32)
    step[10:40, 50:110] = 3.0
    seen = []
    for k in range(90, 90 + 61):
        r = bg.update(frame(rng, base + step, counts), counts > 0, counts, k / FPS)
        seen.append(float(r.values[10:40, 50:110].mean()))
    assert seen[0] == pytest.approx(3.0, abs=0.15)
    assert seen[60] == pytest.approx(3.0 * math.exp(-2.0 / 2.0), abs=0.15)  # 60 frames = 2 s = one tau


def test_new_cells_start_from_their_first_value_and_wait_for_warm_up():
    rng = np.random.default_rng(1)
    base = floor(rng)
    counts = np.ones(SHAPE, np.int32)
    left = np.zeros(SHAPE, bool)
    left[:, :90] = True
    bg = GroundBackground(warmup_frames=10)
    for k in range(30):  # only the left half is in view
        r = bg.update(frame(rng, base, counts), left, counts, k / FPS)
    assert r.valid and np.array_equal(r.mask, left)
    both = np.ones(SHAPE, bool)
    for j in range(12):  # the camera moves: the right half comes into view
        r = bg.update(frame(rng, base, counts), both, counts, (30 + j) / FPS)
        new_used = r.mask[:, 90:].any()
        assert new_used == (j >= 10), j  # used from the 11th observation, after 10 went into the background
        assert r.mask[:, :90].all()
    # and it started from its first value, not from 0: the residual of the new cells is noise-sized at once
    assert np.abs(r.values[:, 90:]).mean() < 2.0
    # half the observed pixels were not warm during the first frames: those residuals were invalid
    bg2 = GroundBackground(warmup_frames=10, min_warm_fraction=0.6)
    for k in range(30):
        bg2.update(frame(rng, base, counts), left, counts, k / FPS)
    assert not bg2.update(frame(rng, base, counts), both, counts, 31 / FPS).valid


def test_a_moved_corner_frame_starts_the_background_over():
    """The stabiliser moved its frame (``StabQuality.frame`` changed: the cells are other floor now):
    the background is that frame's and warms up again; the same frame number keeps it."""
    rng = np.random.default_rng(4)
    base, counts, mask = floor(rng), np.ones(SHAPE, np.int32), np.ones(SHAPE, bool)
    bg = GroundBackground(warmup_frames=10)
    for k in range(20):
        r = bg.update(frame(rng, base, counts), mask, counts, k / FPS, frame=0)
    assert r.valid
    other = floor(np.random.default_rng(5))  # the floor of the new frame's cells
    r = bg.update(frame(rng, other, counts), mask, counts, 20 / FPS, frame=1)
    assert not r.valid and r.reset and "corner frame moved" in r.reason
    for k in range(21, 31):
        r = bg.update(frame(rng, other, counts), mask, counts, k / FPS, frame=1)
        assert r.valid == (k == 30), k  # 10 more observations into the new background first
    assert np.abs(r.values).mean() < 2.0  # and it is the new floor's


def test_exposure_jump_reinitialises_instead_of_a_huge_residual():
    rng = np.random.default_rng(2)
    base = floor(rng)
    counts = rng.integers(1, 3, SHAPE)
    bg = GroundBackground(warmup_frames=15)
    for k in range(60):
        bg.update(frame(rng, base, counts), counts > 0, counts, k / FPS)
    results = [bg.update(frame(rng, base, counts, gain=1.25), counts > 0, counts, (60 + j) / FPS) for j in range(40)]
    assert results[0].reset and not results[0].valid and bg.resets == 1
    invalid = [not r.valid for r in results]
    assert invalid == [True] * 15 + [False] * 25  # invalid until the restarted background is warm again
    after = results[20]
    assert not after.reset
    assert np.std(after.values[after.mask] * np.sqrt(counts[after.mask])) == pytest.approx(1.5, rel=0.1)
    # without the reset the textured floor would leave a residual of 0.25 * 120 = 30 levels
    slow = GroundBackground(warmup_frames=15, jump_fraction=10.0, max_gain_change=10.0, gain_compensation=False)
    for k in range(60):
        slow.update(frame(rng, base, counts), counts > 0, counts, k / FPS)
    r = slow.update(frame(rng, base, counts, gain=1.25), counts > 0, counts, 60 / FPS)
    assert r.valid and np.abs(r.values[r.mask]).mean() > 20


def test_passing_clouds_are_compensated_not_reset():
    """Clouds of 5% rms on a 4 s time scale (the sim's parked_clouds drives): the 2 s average lags the light by
    ~7%, beyond jump_fraction, but never by 5% in one frame. No reset, and the gain leaves a noise-sized residual."""
    rng = np.random.default_rng(4)
    base = floor(rng)
    counts = rng.integers(1, 3, SHAPE)
    bg = GroundBackground()
    gains, stds = [], []
    for k in range(600):
        light = 1.0 + 0.07 * math.sin(2 * math.pi * k / FPS / 4.0) + 0.03 * math.sin(2 * math.pi * k / FPS / 1.7)
        r = bg.update(frame(rng, base, counts, gain=light), counts > 0, counts, k / FPS)
        if r.valid:
            gains.append(r.gain)
            stds.append(np.std(r.values[r.mask] * np.sqrt(counts[r.mask])))
    assert max(abs(g - 1.0) for g in gains) > bg.jump_fraction  # the old |g - 1| test would have reset
    assert bg.resets == 0 and len(stds) == 600 - bg.warmup_frames
    assert max(stds) < 1.5 * 1.15


def test_a_fast_ramp_beyond_max_gain_change_resets():
    """4% a frame (auto-exposure hunting) never trips the frame-to-frame test; 25% away from the background's light
    does."""
    rng = np.random.default_rng(5)
    base = floor(rng)
    counts = rng.integers(1, 3, SHAPE)
    bg = GroundBackground()
    for k in range(60):
        bg.update(frame(rng, base, counts), counts > 0, counts, k / FPS)
    results = [bg.update(frame(rng, base, counts, gain=1.04 ** (j + 1)), counts > 0, counts, (60 + j) / FPS)
               for j in range(12)]
    first = next(j for j, r in enumerate(results) if r.reset)
    assert bg.resets >= 1 and 1.04 ** (first + 1) > 1.0 + bg.max_gain_change - 0.05
    assert all(r.valid for r in results[:first])


@pytest.mark.parametrize("motion", [False, True])
def test_slow_illumination_drift_is_compensated_not_reset(motion):
    """A cloud dims the floor by 10% over 5 s: no reset, and the residual stays at the noise level."""
    rng = np.random.default_rng(3)
    base = floor(rng)
    counts = rng.integers(1, 3, SHAPE)
    bg = GroundBackground(motion_compensation=motion)
    stds = []
    for k in range(300):
        gain = 1.0 - 0.1 * min(k / 150, 1.0)
        r = bg.update(frame(rng, base, counts, gain=gain), counts > 0, counts, k / FPS)
        if r.valid:
            stds.append(np.std(r.values[r.mask] * np.sqrt(counts[r.mask])))
    assert bg.resets == 0
    assert max(stds) < 1.5 * 1.15  # texture x gain lag (up to ~1.3%: 1.6 levels) would show without compensation


# -- texture-motion compensation -------------------------------------------------------------------------------

POLAR = (120, 240)  # rho bins over 0.3..3 m by psi bins over 0..90 deg
RHO = (0.3, 3.0)


def polar_cells():
    edges = np.linspace(*RHO, POLAR[0] + 1)
    psi, rho = np.meshgrid((np.arange(POLAR[1]) + 0.5) * (math.pi / 2 / POLAR[1]), (edges[:-1] + edges[1:]) / 2)
    return psi, rho, rho * np.sin(psi), -rho * np.cos(psi)


def textured_floor(rng):
    """A floor texture T(X, Y) of random plane waves 12-60 cm long (>= 5 cells; contrast ~20 grey levels),
    analytic so that it can be sampled exactly at shifted points."""
    k = rng.uniform(2 * math.pi / 0.6, 2 * math.pi / 0.12, 40)
    theta = rng.uniform(0, 2 * math.pi, 40)
    phase = rng.uniform(0, 2 * math.pi, 40)
    amp = 20 / np.sqrt(20) * rng.uniform(0.5, 1.5, 40)

    def T(X, Y):
        arg = np.multiply.outer(X, k * np.cos(theta)) + np.multiply.outer(Y, k * np.sin(theta)) + phase
        return (120 + (amp * np.cos(arg)).sum(-1)).astype(np.float32)
    return T


def sparse_observation(rng, rho):
    """Pixels per cell as the corner camera scatters them: most cells near the corner are empty (~60% in all)."""
    occupied = rng.random(POLAR) < np.clip(0.05 + 0.3 * (rho - RHO[0]), 0, 0.9)
    return np.where(occupied, rng.integers(1, 3, POLAR), 0).astype(np.int32)


def vibrated(X, Y, dx=0.003, dy=-0.002, rot_deg=0.05, centre=(1.0, -1.5)):
    """Ground points displaced by a sub-pixel camera vibration: a 2-3 mm shift and a small rotation."""
    a = math.radians(rot_deg)
    return X + dx - a * (Y - centre[1]), Y + dy + a * (X - centre[0])


def step_statistic(values, counts, psi, bearing_deg=40.0):
    """Count-weighted mean of the cells that see past ``bearing_deg`` minus the mean of those that do not."""
    hi = psi > math.radians(bearing_deg)
    c = counts.astype(float)
    return (values * c)[hi].sum() / c[hi].sum() - (values * c)[~hi].sum() / c[~hi].sum()


@pytest.mark.parametrize("noise", [0.0, 1.5])
def test_motion_compensation_removes_a_subpixel_shift_and_keeps_a_person_step(noise):
    """A textured floor moved by 2-3 mm (a fifth of a cell) leaves a residual of ~grad(T) . d, several times a
    person's signal; the 8-field regression removes most of it, while a step of 0.1 grey levels in psi (what a
    hidden person adds) survives within 10%: random texture gradients are nearly orthogonal to a step."""
    rng = np.random.default_rng(10)
    psi, rho, X, Y = polar_cells()
    T = textured_floor(rng)
    counts = sparse_observation(rng, rho)
    assert 0.5 < np.mean(counts == 0) < 0.7
    person = np.where(psi > math.radians(40.0), 0.1, 0.0).astype(np.float32)
    runs = {}
    for comp in (False, True):
        bg = GroundBackground(warmup_frames=5, motion_compensation=comp, rho_min=RHO[0], rho_max=RHO[1])
        noise_rng = np.random.default_rng(11)  # the same noise for both runs
        for k in range(30):
            bg.update(T(X, Y) + noise * noise_rng.standard_normal(POLAR) / np.sqrt(np.maximum(counts, 1)),
                      counts > 0, counts, k / FPS)
        last = T(*vibrated(X, Y)) + noise * noise_rng.standard_normal(POLAR) / np.sqrt(np.maximum(counts, 1))
        state = (bg._bg.copy(), bg._k.copy(), bg._stamp)
        shift = bg.update(last, counts > 0, counts, 30 / FPS)
        bg._bg, bg._k, bg._stamp = state  # the same frame again, now with the person in it
        both = bg.update(last + person, counts > 0, counts, 30 / FPS)
        assert shift.valid and both.valid
        runs[comp] = shift, both
    m = counts > 0

    def rms(r):
        return float(np.sqrt(np.average(r.values[m] ** 2, weights=counts[m])))
    plain, comp = runs[False][0], runs[True][0]
    assert rms(plain) > 0.3  # the vibration residual dwarfs the person's 0.1 (noise alone: ~1.2)
    if noise == 0.0:
        assert rms(comp) < rms(plain) / 2 and plain.motion_rms == 0.0 and comp.motion_rms > 0.3
    else:  # with sensor noise: the vibration's share of the residual power drops by > 4, the noise stays
        expect = noise * math.sqrt(np.average(1 / counts[m], weights=counts[m]) * (1 + 1 / 30))
        assert expect < rms(comp) and (rms(comp) ** 2 - expect ** 2) < (rms(plain) ** 2 - expect ** 2) / 4
    for r_shift, r_both in (runs[True],):  # the fit is linear in the residual: what it does to the step alone
        seen = step_statistic(r_both.values - r_shift.values, counts * m, psi)
        assert seen == pytest.approx(0.1, rel=0.1)
        # and the step measured on the compensated frame is the person's, not the vibration's
        assert step_statistic(r_both.values, counts * m, psi) == pytest.approx(0.1, abs=0.03 + 0.02 * noise)


def test_motion_compensation_off_is_the_plain_residual():
    rng = np.random.default_rng(12)
    psi, rho, X, Y = polar_cells()
    T = textured_floor(rng)
    counts = sparse_observation(rng, rho)
    bg = GroundBackground(warmup_frames=5, motion_compensation=False)
    for k in range(10):
        bg.update(T(X, Y), counts > 0, counts, k / FPS)
    before = bg._bg.copy()
    y = T(*vibrated(X, Y))
    r = bg.update(y, counts > 0, counts, 10 / FPS)
    expect = (y - np.float32(r.gain) * before) * r.mask
    np.testing.assert_allclose(r.values, expect, atol=1e-4)
    assert r.motion_rms == 0.0


def test_bad_motion_parameters_are_one_clear_error():
    with pytest.raises(ParameterError, match="rho_min"):
        GroundBackground(rho_min=3.0, rho_max=0.3)
    with pytest.raises(ParameterError, match="motion_sigma_cells"):
        GroundBackground(motion_sigma_cells=0.0)


def test_node_takes_the_observation_region_from_the_patches():
    """The stabilizer owns the region: the background shell adopts the patches' rho range, so the two
    parameter files cannot disagree (the texture-motion fit needs it)."""
    from vehicle_nlos.msgs import GroundPatch
    from vehicle_nlos.nodes.background import Background
    from vehicle_nlos.runtime import DeterministicExecutor

    ex = DeterministicExecutor()
    node = ex.add_node(Background("background"))
    residuals = []
    ex.subscribe("/ground/residual", residuals.append)
    ex.start()
    assert (node.logic.rho_min, node.logic.rho_max) == (0.3, 3.0)  # the defaults until a patch says otherwise
    values = np.full((8, 12), 100.0, np.float32)
    mask = np.ones(values.shape, bool)
    for k in range(3):
        ex.publish("/ground/patch", GroundPatch(stamp=k / 30, seq=k, values=values, mask=mask, H=np.eye(3),
                                                rho_range=(0.5, 2.5)))
    ex.stop()
    assert (node.logic.rho_min, node.logic.rho_max) == (0.5, 2.5)
    assert len(residuals) == 3


def test_stabilizer_patches_carry_their_region():
    from pathlib import Path

    from vehicle_nlos import drive, geometry

    H = drive.load(Path(__file__).resolve().parents[1] / "sim_data" / "parked_empty" / "drive.yaml").image_to_ground
    sampler = geometry.GroundSampler(geometry.Region(0.4, 2.0), (360, 640), H)
    patch = sampler.patch(np.full((360, 640), 90, np.uint8), H, stamp=0.0, seq=0)
    assert patch.rho_range == (0.4, 2.0)


def test_the_image_pixels_are_reported_in_the_warm_cells_share_not_the_weights():
    """Counts are weights (a ground raster counts a sub-pixel cell as 1): the residual's n_pixels is the
    patch's image pixels in the warmed cells' share of the weight; without n_pixels, the weights' sum."""
    values = np.full((10, 20), 80.0, np.float32)
    weights = np.full(values.shape, 3, np.int32)
    late = np.zeros(values.shape, bool)
    late[:, 15:] = True  # a quarter of the cells come into view later and are still warming
    bg = GroundBackground()
    for k in range(bg.warmup_frames + 2):
        mask = ~late if k < 10 else np.ones(values.shape, bool)
        r = bg.update(values, mask, weights, k / 30, n_pixels=150 if k < 10 else 200)
    assert r.valid and r.mask.sum() == 150 and r.counts.sum() == 450
    assert r.n_pixels == 150  # 200 pixels, three quarters of the weight warm
    plain = GroundBackground()
    for k in range(plain.warmup_frames + 2):
        r = plain.update(values, np.ones(values.shape, bool), weights, k / 30)
    assert r.n_pixels == 600


def test_clipped_cells_are_not_observed_and_their_pixels_not_counted():
    """Glare clips part of the floor at 255 (or shadow at 0): such a cell's residual was exactly 0 once
    learnt, a floor where nothing moves. It is left out: no residual, no background, not in n_pixels; a
    floor clipped over most of its pixels is a valid residual with little in it (REGION_SMALL downstream),
    not a warm-up that never ends."""
    rng = np.random.default_rng(5)
    base = floor(rng)
    counts = np.full(SHAPE, 2, np.int32)
    bg = GroundBackground()
    for k in range(bg.warmup_frames + 5):
        r = bg.update(frame(rng, base, counts), counts > 0, counts, k / FPS, n_pixels=20000)
    assert r.valid and r.mask.all() and r.n_pixels == 20000
    glare = np.zeros(SHAPE, bool)
    glare[:, 120:] = True  # a third of the psi bins
    for k in range(40):  # long enough for a clipped cell's background to have learnt 255
        y = frame(rng, base, counts)
        y[glare] = 255.0
        y[:5, :10] = 0.0  # and a black corner
        r = bg.update(y, counts > 0, counts, (bg.warmup_frames + 5 + k) / FPS, n_pixels=20000)
    seen = ~glare
    seen[:5, :10] = False
    assert r.valid and np.array_equal(r.mask, seen) and not r.counts[~seen].any()
    assert r.n_pixels == round(20000 * seen.mean())
    assert np.std(r.values[seen] * np.sqrt(2)) == pytest.approx(1.5, rel=0.1)  # the rest: noise as before
    y = np.full(SHAPE, 255.0, np.float32)
    y[0, 0] = 100.0  # one cell left unclipped
    r = bg.update(y, counts > 0, counts, 2.0, n_pixels=20000)
    assert r.valid and r.n_pixels <= 2 and r.mask.sum() <= 1
