"""Corner-camera inference: transport matrix, calibrated posterior, sufficient statistics, noise, gain reuse."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from vehicle_nlos import cornercam as cc
from vehicle_nlos import drive
from vehicle_nlos import geometry as g
from vehicle_nlos.background import GroundBackground

N = 45
N_PSI, N_RHO = 360, 110
LAM = 1.6 ** 2  # per-pixel noise variance (grey levels^2)


def triangle(n: int, theta: np.ndarray, n_bearings: int) -> np.ndarray:
    """Eq. 3.1 as printed in the thesis."""
    return np.maximum(1 - 2 * n_bearings / np.pi * np.abs(np.pi * (2 * n + 1) / (4 * n_bearings) - theta), 0)


def test_transport_matrix_integrates_the_triangle_basis():
    psi = np.array([0.0, 0.1, 0.5, 1.0, np.pi / 2])
    A = cc.transport_matrix(psi, 12)
    fine = np.linspace(0, np.pi / 2, 200001)
    for i, p in enumerate(psi):
        for n in range(12):
            t = np.r_[fine[fine < p], p]
            ref = np.trapezoid(triangle(n, t, 12), t)
            assert A[i, n] == pytest.approx(ref, abs=1e-8)
    # the triangles interpolate linearly between their centres: they sum to 1 inside
    inner = np.linspace(np.pi / 48, np.pi / 2 - np.pi / 48, 7)
    assert np.allclose(sum(triangle(n, inner, 12) for n in range(12)), 1.0)
    np.testing.assert_allclose(np.degrees(cc.bearing_centres(12)), (np.arange(12) + 0.5) * 7.5)


def observation_counts(rng) -> np.ndarray:
    """Pixels per cell like a real grid: 0, 1 or 2 over most of the region, more near the camera."""
    lam = np.linspace(0.4, 2.0, N_RHO)[:, None] * np.ones((1, N_PSI))
    return rng.poisson(lam).astype(np.int32)


def synthetic_residual(rng, counts, x, visible=0.0):
    """Cell means of pixels y = L_v + A x + noise (the far-field model of eq. 3.2)."""
    y = cc.augmented_matrix(g.psi_bin_centres(N_PSI), N) @ np.r_[visible, x]
    noise = rng.standard_normal(counts.shape) * np.sqrt(LAM / np.maximum(counts, 1))
    return (y[None, :] + noise).astype(np.float32), counts > 0


BEARINGS = np.degrees(cc.bearing_centres(N))
TARGETS = {  # x in grey levels / rad; a person 1.5-3 m out in the sim is 0.3-0.6 over 10-20 deg
    "narrow": 1.0 * np.exp(-0.5 * ((BEARINGS - 37.0) / 2.0) ** 2),
    "two": 0.8 * np.exp(-0.5 * ((BEARINGS - 22.0) / 3.0) ** 2) - 0.6 * np.exp(-0.5 * ((BEARINGS - 61.0) / 3.0) ** 2),
    "broad": 0.6 * np.exp(-0.5 * ((BEARINGS - 50.0) / 8.0) ** 2),
}


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_inversion_error_is_calibrated(name):
    """Known profile, Gaussian noise, default prior: z = (x_hat - x) / std ~ N(0, 1)."""
    rng = np.random.default_rng(sorted(TARGETS).index(name))
    counts = observation_counts(rng)
    x = TARGETS[name]
    inf = cc.CornerInference(n_bearings=N)
    z, zp = [], []
    for k in range(150):
        values, mask = synthetic_residual(rng, counts, x, visible=rng.normal(0, 0.5))
        p = inf.update(values, mask, counts)
        assert p.valid == (k >= inf.warmup_frames)
        if p.valid:
            z.append((p.x - x) / p.std)
            zp.append((p.x - x) / p.posterior_std)
    z, zp = np.array(z), np.array(zp)
    assert abs(z.mean()) < 0.1
    assert 0.9 < z.std() < 1.1
    # the Bayesian bound (eq. 3.5) also holds the prior's spread: it over-covers a fixed target
    assert zp.std() < 0.8
    assert inf.lam == pytest.approx(LAM, rel=0.03)


def test_posterior_is_calibrated_for_scenes_drawn_from_the_prior():
    """Eq. 3.5 itself (the reference `map_estimate`, which the next test ties `CornerInference` to):
    x drawn from the smoothness prior (a random walk of step sigma), known lambda -> z ~ N(0, 1)."""
    rng = np.random.default_rng(5)
    counts = observation_counts(rng).sum(axis=0)  # pixels per psi bin
    A = cc.augmented_matrix(g.psi_bin_centres(N_PSI), N)
    sigma = cc.CornerInference().sigma
    z = []
    for _ in range(150):
        x = rng.normal(0, 3.0) + np.r_[0.0, np.cumsum(rng.normal(0, sigma, N - 1))]
        means = A @ np.r_[rng.normal(0, 1), x] + rng.standard_normal(N_PSI) * np.sqrt(LAM / counts)
        theta, Sigma = cc.map_estimate(A, means, LAM, sigma, weights=counts)
        z.append((theta[1:] - x) / np.sqrt(np.diag(Sigma))[1:])
    z = np.array(z)
    assert abs(z.mean()) < 0.1
    assert 0.9 < z.std() < 1.1


@pytest.mark.parametrize("n_psi, n_bearings", [(360, 45), (1000, 45), (45, 45), (30, 45), (361, 20)])
def test_staircase_rows_give_the_dense_products(n_psi, n_bearings):
    """The gain's ``A~^T diag(w) A~`` and ``S A~^T`` from the rows' structure equal the dense products
    (to rounding), with empty psi bins, for psi bins finer and coarser than the bearing bins."""
    rng = np.random.default_rng(n_psi)
    A = cc.augmented_matrix(g.psi_bin_centres(n_psi), n_bearings)
    rows = cc.StaircaseRows(A, cc.augmented_matrix(np.array([math.pi]), n_bearings)[0])
    assert rows.width == 2  # two triangles straddle any psi
    w = rng.uniform(0.0, 300.0, n_psi) * (rng.random(n_psi) > 0.2)
    S = rng.standard_normal((n_bearings + 1, n_bearings + 1))
    F = (A.T * w) @ A
    np.testing.assert_allclose(rows.gram(w), F, rtol=0, atol=1e-13 * np.abs(F).max())
    np.testing.assert_allclose(rows.right_times(S), S @ A.T, rtol=0, atol=1e-13 * np.abs(S @ A.T).max())


def test_sufficient_statistics_equal_least_squares_over_every_pixel():
    rng = np.random.default_rng(11)
    counts = observation_counts(rng)[::4]  # a quarter of the rings: ~12k pixels keep the brute force quick
    n_px = int(counts.sum())
    cell = np.repeat(np.arange(counts.size), counts.ravel())  # the cell of every pixel
    psi_bin = cell % N_PSI
    A_px = cc.augmented_matrix(g.psi_bin_centres(N_PSI)[psi_bin], N)
    x = TARGETS["two"]
    pixels = A_px @ np.r_[0.7, x] + rng.standard_normal(n_px) * math.sqrt(LAM)
    sums = np.bincount(cell, weights=pixels, minlength=counts.size)
    means = np.divide(sums, counts.ravel(), out=np.zeros(counts.size), where=counts.ravel() > 0)
    inf = cc.CornerInference(n_bearings=N, warmup_frames=3, gain_tolerance=0.0)  # gain of this frame's weights
    for _ in range(4):  # some frames for the noise estimates, then the frame under test
        inf.update(*synthetic_residual(rng, counts, x), counts)
    p = inf.update(means.reshape(counts.shape), counts > 0, counts)
    assert p.valid
    v, sigma = inf.bin_variance()[psi_bin], inf.sigma  # the noise variance the weights used, per pixel
    # brute force: stack one weighted row per pixel and the prior rows, solve by least squares
    G = np.diff(np.eye(N), axis=0)
    rows = np.vstack([A_px / np.sqrt(v)[:, None], np.hstack([np.zeros((N - 1, 1)), G / sigma])])
    rhs = np.r_[pixels / np.sqrt(v), np.zeros(N - 1)]
    theta, *_ = np.linalg.lstsq(rows, rhs, rcond=None)
    Sigma = np.linalg.inv(rows.T @ rows)
    F = (A_px.T / v) @ A_px
    scale = np.abs(theta).max()
    np.testing.assert_allclose(p.x, theta[1:], rtol=1e-9, atol=1e-9 * scale)
    assert p.visible == pytest.approx(theta[0], rel=1e-9, abs=1e-9 * scale)
    np.testing.assert_allclose(p.posterior_std / p.scale, np.sqrt(np.diag(Sigma))[1:], rtol=1e-9)
    np.testing.assert_allclose(p.std / p.scale, np.sqrt(np.diag(Sigma @ F @ Sigma))[1:], rtol=1e-9)
    assert p.n_pixels == n_px
    # and snapping each pixel's psi to its 0.25-deg bin centre biases the answer by far less than its std:
    # noise-free pixels at their exact psi, solved with exact rows and with the binned statistics
    psi_exact = g.psi_bin_centres(N_PSI)[psi_bin] + rng.uniform(-0.5, 0.5, n_px) * (np.pi / 2 / N_PSI)
    A_exact = cc.augmented_matrix(psi_exact, N)
    clean = A_exact @ np.r_[0.7, x]
    theta_exact, *_ = np.linalg.lstsq(np.vstack([A_exact / np.sqrt(v)[:, None], rows[n_px:]]),
                                      np.r_[clean / np.sqrt(v), np.zeros(N - 1)], rcond=None)
    binned = np.bincount(cell, weights=clean, minlength=counts.size) / np.maximum(counts.ravel(), 1)
    theta_binned = np.linalg.solve(rows.T @ rows, (A_px.T / v) @ binned[cell])
    assert np.max(np.abs(theta_binned[1:] - theta_exact[1:]) / p.std) < 0.02


def test_noise_estimate_ignores_the_signal_and_the_visible_light():
    rng = np.random.default_rng(3)
    counts = observation_counts(rng)
    inf = cc.CornerInference(n_bearings=N)
    for _ in range(30):
        values, mask = synthetic_residual(rng, counts, 40 * TARGETS["narrow"], visible=rng.normal(0, 5))
        p = inf.update(values, mask, counts)
    assert inf.lam == pytest.approx(LAM, rel=0.03)
    assert p.noise == pytest.approx(math.sqrt(inf.lam))


def test_gain_is_recomputed_only_when_counts_change_materially():
    rng = np.random.default_rng(4)
    counts = observation_counts(rng)
    inf = cc.CornerInference(n_bearings=N, gain_tolerance=0.03)
    for _ in range(150):  # the noise estimates settle (running means: per-frame changes ~1/n)
        inf.update(*synthetic_residual(rng, counts, TARGETS["broad"]), counts)
    before = inf.gain_updates
    for _ in range(20):
        inf.update(*synthetic_residual(rng, counts, TARGETS["broad"]), counts)
    assert inf.gain_updates - before <= 2  # settled: the gain is reused frame after frame
    before = inf.gain_updates
    few = counts.copy()
    few[:, :2] = 0  # 0.6% of the pixels gone: the same gain is still right
    inf.update(*synthetic_residual(rng, few, TARGETS["broad"]), few)
    assert inf.gain_updates == before
    many = counts.copy()
    many[:, :40] = 0  # 11% gone
    p = inf.update(*synthetic_residual(rng, many, TARGETS["broad"]), many)
    assert inf.gain_updates == before + 1 and p.valid


def test_too_little_to_see_is_invalid_not_clear():
    rng = np.random.default_rng(6)
    inf = cc.CornerInference(n_bearings=N, min_pixels=2000)
    full = observation_counts(rng)
    for k in range(inf.warmup_frames + 1):
        p = inf.update(*synthetic_residual(rng, full, TARGETS["broad"]), full)
        assert p.valid == (k >= inf.warmup_frames), p.reason
    counts = np.zeros((N_RHO, N_PSI), np.int32)
    counts[:5, 100:110] = 1  # 50 pixels
    p = inf.update(*synthetic_residual(rng, counts, TARGETS["broad"]), counts)
    assert not p.valid and np.all(np.isnan(p.x)) and "50 pixels" in p.reason
    one_bin = np.zeros_like(counts)
    one_bin[:, 200] = 50  # plenty of pixels, but all at one psi: no derivative to take
    p = inf.update(*synthetic_residual(rng, one_bin, TARGETS["broad"]), one_bin)
    assert not p.valid and "psi" in p.reason
    # counts are weights (a ground raster's sub-pixel cells count 1 each): the image pixels decide
    p = inf.update(*synthetic_residual(rng, full, TARGETS["broad"]), full, n_pixels=1500)
    assert not p.valid and "1500 pixels" in p.reason and p.n_pixels == 1500
    p = inf.update(*synthetic_residual(rng, full, TARGETS["broad"]), full, n_pixels=2500)
    assert p.valid and p.n_pixels == 2500
    fresh = cc.CornerInference(n_bearings=N)
    p = fresh.update(*synthetic_residual(rng, counts, TARGETS["broad"]), counts)
    assert not p.valid and "pixels" in p.reason
    assert "learnt" in fresh.update(*synthetic_residual(rng, full, TARGETS["broad"]), full).reason


def warmed_up(rng) -> tuple[cc.CornerInference, np.ndarray]:
    """An inference past its warm-up on a full region of synthetic frames, and that region's counts."""
    inf = cc.CornerInference(n_bearings=N)
    full = observation_counts(rng)
    for _ in range(inf.warmup_frames + 1):
        p = inf.update(*synthetic_residual(rng, full, TARGETS["broad"]), full)
    assert p.valid
    return inf, full


def test_a_region_without_pixel_noise_is_blind_not_clear():
    """A floor clipped at 255 by glare (or at 0, or frozen) while the rest of the image is tracked: the
    background learns the clipped values, the residual is exactly 0, and a profile of zeros was valid (a
    replay said CLEAR through a pedestrian's emergence). A frame whose own per-pixel noise is far below an
    8-bit pixel's rounding noise is invalid, saying why; live noise makes it valid again at once."""
    rng = np.random.default_rng(8)
    inf, full = warmed_up(rng)
    clipped = np.zeros((N_RHO, N_PSI), np.float32)
    p = inf.update(clipped, full > 0, full)
    assert not p.valid and np.all(np.isnan(p.x)) and "no pixel noise" in p.reason, p.reason
    half = clipped.copy()  # a quarter of the rows clipped: the rest still has noise
    values, mask = synthetic_residual(rng, full, TARGETS["broad"])
    half[N_RHO // 4:] = values[N_RHO // 4:]
    assert inf.update(half, mask, full).valid
    assert inf.update(*synthetic_residual(rng, full, TARGETS["broad"]), full).valid


def test_bearings_with_no_floor_seen_beyond_them_make_the_profile_invalid():
    """Pixels in fewer than ``min_psi_coverage`` (half) of the psi bins (the rest out of view or clipped): the
    bearings of the empty bins are not seen, and their x was the prior's 0, a CLEAR there."""
    rng = np.random.default_rng(10)
    inf, full = warmed_up(rng)
    for share, valid in ((0.4, False), (0.6, True)):
        part = full.copy()
        part[:, int(share * N_PSI):] = 0
        p = inf.update(*synthetic_residual(rng, part, TARGETS["broad"]), part)
        assert p.valid == valid and (valid or f"of {N_PSI} psi bins" in p.reason), (share, p.reason)


def test_without_a_prior_on_the_bin_noise_unseen_bins_take_the_typical_bins():
    """``bin_prior_frames`` 0 (allowed): a psi group never seen had 0 / 0 for its noise, the profile was
    NaN and marked valid, and every later one NaN (the gain is kept while the counts stay)."""
    rng = np.random.default_rng(9)
    inf = cc.CornerInference(n_bearings=N, bin_prior_frames=0)
    full = observation_counts(rng)
    part = full.copy()
    part[:, N_PSI // 2:] = 0  # half the bearings' floor not seen yet
    for _ in range(inf.warmup_frames + 1):
        p = inf.update(*synthetic_residual(rng, part, TARGETS["broad"]), part)
    assert p.valid and np.all(np.isfinite(p.x)) and np.all(np.isfinite(p.std))
    for _ in range(3):
        p = inf.update(*synthetic_residual(rng, full, TARGETS["broad"]), full)
    assert p.valid and np.all(np.isfinite(p.x))


def test_node_shells_chain_patch_to_profile_and_pass_invalid_on():
    """background -> corner_inference on the real executor, parameters from launch/params (= the defaults)."""
    from pathlib import Path

    from vehicle_nlos.msgs import GroundPatch
    from vehicle_nlos.nodes.background import Background
    from vehicle_nlos.nodes.corner_inference import CornerInference
    from vehicle_nlos.runtime import DeterministicExecutor, load_param_file
    from vehicle_nlos.runtime.params import params_for

    params_dir = Path(__file__).resolve().parents[1] / "launch" / "params"
    ex = DeterministicExecutor()
    nodes = {}
    for cls, name in ((Background, "background"), (CornerInference, "corner_inference")):
        path = params_dir / f"{name}.yaml"
        nodes[name] = ex.add_node(cls(name, params=params_for(load_param_file(path), f"/{name}", path)))
    residuals, profiles = [], []
    ex.subscribe("/ground/residual", residuals.append)
    ex.subscribe("/nlos/profile", profiles.append)
    ex.start()
    # the parameter files document the defaults: one set for every drive
    for name, default in (("background", GroundBackground()), ("corner_inference", cc.CornerInference())):
        for key in nodes[name].PARAMS:
            assert getattr(nodes[name].logic, key) == getattr(default, key), (name, key)
    rng = np.random.default_rng(8)
    counts = observation_counts(rng)
    floor = (100 + 20 * rng.standard_normal(counts.shape)).astype(np.float32)
    x = 4 * TARGETS["narrow"]  # strong enough to be found in one frame
    for k in range(70):
        values, mask = synthetic_residual(rng, counts, x if k >= 60 else 0 * x)
        ok = k != 63  # one frame the stabiliser could not place
        ex.publish("/ground/patch", GroundPatch(stamp=k / 30, seq=k, valid=ok, values=floor + values, mask=mask,
                                                H=np.eye(3), counts=counts, n_pixels=int(counts.sum())))
    ex.stop()
    assert [p.seq for p in profiles] == list(range(70)) == [r.seq for r in residuals]
    valid = [p.valid for p in profiles]
    warm = GroundBackground().warmup_frames + cc.CornerInference().warmup_frames
    assert valid == [False] * warm + [True] * (63 - warm) + [False] + [True] * 6
    assert not residuals[63].valid and np.all(np.isnan(profiles[63].x))
    assert residuals[-1].counts is not None and residuals[-1].n_pixels == int(counts.sum()) == profiles[-1].n_pixels
    # the target appeared at frame 60 against a background that had not seen it: the profile finds it
    p = profiles[-1]
    assert abs(p.bearings_deg[np.argmax(p.x / p.std)] - 37.0) <= 4.0
    assert p.noise == pytest.approx(math.sqrt(LAM), rel=0.1)


SIM_DATA = Path(__file__).resolve().parents[1] / "sim_data"


@functools.lru_cache(maxsize=None)
def profiles_of_parked_drive(name: str):
    """The committed sim drive decoded with OpenCV (as a mono8 camera: luma) through the core, frame by frame."""
    d = drive.load(SIM_DATA / name / "drive.yaml")
    truth = drive.load_truth(d.truth_path)
    cap = cv2.VideoCapture(str(d.video))
    sampler = bg = None
    inf = cc.CornerInference()
    out = []
    k = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if sampler is None:
            sampler = g.GroundSampler(g.Region(), grey.shape, d.image_to_ground)
            counts = sampler.counts(d.image_to_ground)
            bg = GroundBackground()
        values, mask, _ = sampler.sample(grey, d.image_to_ground)
        r = bg.update(values, mask, counts, k / d.fps)
        if r.valid:
            p = inf.update(r.values, r.mask, r.counts, 1 / d.fps)
            if p.valid:
                out.append((k, p))
        k += 1
    cap.release()
    assert k == truth.frames
    return truth, out


def test_parked_empty_drive_stays_within_noise():
    """Nobody there: the z-scores are calibrated (std ~1: the H.264 noise is in the std, not in z) and stay
    within |z| < 4. Over ~255 frames x 45 bins even exact N(0, 1) scores pass 4 about 0.7 times (p = 6e-5
    each): up to 3 excursions (a Poisson count of mean 0.7 exceeds 3 with p < 1%; one allowed, as first
    written, failed exact N(0, 1) scores 17% of the time, and the re-render of 2026-12-17 has 2), none
    beyond 4.8 (p ~2% for the largest of 11.5k); a miscalibrated std shows dozens (before the per-bin
    noise weights and null scale, z had a std of 2-44 across bins on this drive)."""
    truth, profiles = profiles_of_parked_drive("parked_empty")
    assert not truth.people
    assert len(profiles) >= truth.frames - 60  # valid after the background and noise warm-up (1.5 s)
    z = np.abs(np.array([p.x / p.std for _, p in profiles]))
    assert np.count_nonzero(z >= 4.0) <= 3 and z.max() < 4.8
    assert 0.8 < np.sqrt(np.mean(z ** 2)) < 1.2


@pytest.mark.parametrize("name", ["parked_approach", "parked_approach_lossless"])
def test_parked_approach_bearing_tracks_the_truth_and_the_person_is_seen(name):
    """The person (dark clothing) is in the profile before emerging, at their bearing: over the last second
    the single frame's deepest dip lies within 7 deg of the true bearing at the median frame (measured 4.1
    H.264, 3.2 lossless; the empty drive's dips at those frames 10.2 and 16.5, the bearings reversed 20 and
    15); over the last 0.5 s the z-scores within 6 deg of the true bearing average below -0.6 (measured -1.1
    H.264, -1.5 lossless; the mean of 15 correlated frames has a null std of ~0.2), the empty drive at the
    same bearings within +-0.4.

    One frame of these 640x360 drives never reaches SNR 5 while the person is hidden (at most 3.6 and 4.9
    here; this test once checked the bearing only where it did, which was never) -- a person 2 m out is
    0.3-0.6 levels/rad spread over 5-10 bins against a per-bin std of ~0.35 -- which is why the detector
    integrates over time; these checks are what a single-frame profile must already carry.
    """
    if not (SIM_DATA / name).is_dir():
        pytest.skip(f"sim_data/{name} is not rendered in this checkout")
    truth, profiles = profiles_of_parked_drive(name)
    _, empty = profiles_of_parked_drive("parked_empty")
    empty = dict(empty)
    person = truth.people[0]
    rows, t_emerge = person["rows"], person["t_emerge"]
    dip_error, near_truth, near_empty = [], [], []
    for k, p in profiles:
        row = rows[k]
        if row["los"] or not 0.0 <= row["bearing"] <= 90.0:
            continue  # in the open, or not behind this corner: no hidden bearing to find
        z = p.x / p.std
        if t_emerge - 1.0 <= row["t"] < t_emerge:
            dip_error.append(abs(p.bearings_deg[int(np.argmin(z))] - row["bearing"]))
        if t_emerge - 0.5 <= row["t"] < t_emerge and k in empty:
            near = np.abs(p.bearings_deg - row["bearing"]) <= 6.0
            near_truth.append(z[near].mean())
            near_empty.append((empty[k].x / empty[k].std)[near].mean())
    assert len(dip_error) >= 20 and np.median(dip_error) < 7.0, dip_error
    assert len(near_truth) >= 10
    assert np.mean(near_truth) < -0.6, near_truth
    assert abs(np.mean(near_empty)) < 0.4, near_empty


def test_a_background_reset_reaches_the_detector_as_its_fault_not_as_a_bare_outage():
    """A sudden global change resets the background: until it is warm again every residual and profile says
    BACKGROUND_RESET (the first warm-up says STARTUP), and the detector reports that bit while UNAVAILABLE."""
    from vehicle_nlos.detect import Detector
    from vehicle_nlos.msgs import AlertLevel, Fault, GroundPatch
    from vehicle_nlos.nodes.background import Background
    from vehicle_nlos.nodes.corner_inference import CornerInference
    from vehicle_nlos.runtime import DeterministicExecutor

    ex = DeterministicExecutor()
    ex.add_node(Background("background"))
    ex.add_node(CornerInference("corner_inference"))
    residuals, detections = [], []
    detector = Detector()
    ex.subscribe("/ground/residual", residuals.append)
    ex.subscribe("/nlos/profile", lambda p: detections.append(detector.update(p)))
    ex.start()
    rng = np.random.default_rng(9)
    counts = observation_counts(rng)
    floor = (100 + 20 * rng.standard_normal(counts.shape)).astype(np.float32)
    jump = 120
    for k in range(200):
        values, mask = synthetic_residual(rng, counts, 0 * TARGETS["narrow"])
        gain = 1.3 if k >= jump else 1.0  # the sun comes out: far beyond jump_fraction
        ex.publish("/ground/patch", GroundPatch(stamp=k / 30, seq=k, values=gain * floor + values, mask=mask,
                                                H=np.eye(3), counts=counts, n_pixels=int(counts.sum())))
    ex.stop()
    first_valid = next(k for k, r in enumerate(residuals) if r.valid)
    assert all(r.faults == Fault.STARTUP for r in residuals[:first_valid])
    assert residuals[jump].reset and not residuals[jump].valid
    back = next(k for k in range(jump, 200) if residuals[k].valid)
    assert back > jump + 1
    assert all(r.faults == Fault.BACKGROUND_RESET for r in residuals[jump:back])
    assert all(r.faults == Fault.NONE for r in residuals[back:])
    during = detections[jump:back]
    assert all(d.level == AlertLevel.UNAVAILABLE and d.faults & Fault.BACKGROUND_RESET for d in during)
    assert all(d.level == AlertLevel.UNAVAILABLE and d.faults & Fault.STARTUP for d in detections[:first_valid])
