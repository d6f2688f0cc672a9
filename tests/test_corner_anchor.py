"""The corner as a landmark: its pixel measured on its edges, and the filter that bounds the chain's drift.

The measurement is checked on an anti-aliased synthetic corner (8x8 supersampled, sensor noise)
whose sub-pixel position is known; the filter on a simulated keyframe chain seen from 20 m down
to 2 m; the stabiliser with it on a committed moving sim drive against its true homographies.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from videos import read_video

from vehicle_nlos import drive as drive_format
from vehicle_nlos.corner_anchor import AnchorFilter, ground_jacobian, measure_corner, vertical_direction
from vehicle_nlos.errors import ParameterError
from vehicle_nlos.stabilize import StabConfig, Stabilizer

ROOT = Path(__file__).resolve().parents[1]
W, H = 320, 200
WALL_DIR = np.array([-math.cos(math.radians(25)), math.sin(math.radians(25))])  # wall base, toward the camera
SLANT = math.radians(4)
VERTICAL = np.array([math.sin(SLANT), -math.cos(SLANT)])  # the vertical edge, upward


def corner_image(corner, rng: np.random.Generator, wall=150.0, street=125.0, floor=110.0, person=None,
                 ss: int = 8, noise: float = 1.5) -> np.ndarray:
    """A building corner at sub-pixel ``corner``: wall left of the vertical edge and above the wall base,
    the street behind it, a textured floor below; pixel centres at integer coordinates."""
    ys, xs = np.mgrid[0:H * ss, 0:W * ss]
    u = (xs + 0.5) / ss - 0.5 - corner[0]
    v = (ys + 0.5) / ss - 0.5 - corner[1]
    across = u * math.cos(SLANT) + v * math.sin(SLANT)  # signed distance from the vertical edge
    right_of_edge = across > 0
    below_base = u * WALL_DIR[1] - v * WALL_DIR[0] > 0
    img = np.where(right_of_edge, np.where(v > 0, floor, street), np.where(below_base, floor, wall))
    if person is not None:  # a figure in the street just past the edge: (offset, width, height, grey)
        px, pw, ph, grey = person
        img = np.where((across > px) & (across < px + pw) & (v < 0) & (v > -ph), grey, img)
    img = cv2.resize(img.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    texture = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 2.0) * 6
    floor_mask = cv2.resize((np.where(right_of_edge, v > 0, below_base)).astype(np.float32), (W, H),
                            interpolation=cv2.INTER_AREA)
    img = img + floor_mask * texture + rng.normal(0, noise, (H, W))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def measure(img, predicted, **kw):
    return measure_corner(img, predicted, WALL_DIR, np.array([0.0, -1.0]), search_px=kw.pop("search_px", 4),
                          length_px=60, **kw)


def measured(centre, n: int, miss_px: float, seed: int) -> list:
    """``n`` corners within 1 px of ``centre``, each measured from a prediction up to ``miss_px`` off:
    (measurement, true corner) pairs; every one must be found."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        c = np.asarray(centre, dtype=np.float64) + rng.uniform(-1, 1, 2)
        m = measure(corner_image(c, rng), c + rng.uniform(-miss_px, miss_px, 2))
        assert m is not None
        out.append((m, c))
    return out


def test_the_corner_is_found_to_a_tenth_of_a_pixel_from_a_prediction_off_by_pixels():
    found = measured((180.0, 90.0), 12, 2.5, seed=1)
    errors = [np.hypot(*(m.corner - c)) for m, c in found]
    for m, _ in found:
        assert m.signs == (1.0, -1.0)  # the wall is brighter than the floor below it and the street beside it
        assert abs(math.atan2(m.vertical_dir[0], -m.vertical_dir[1]) - SLANT) < math.radians(1)
    assert np.median(errors) < 0.1 and max(errors) < 0.2


def test_no_corner_no_measurement():
    rng = np.random.default_rng(2)
    c = np.array([180.0, 90.0])
    flat = np.full((H, W), 120, np.uint8)
    assert measure(flat, c) is None
    img = corner_image(c, rng)
    assert measure(img, c + (9.0, 0.0)) is None  # the edges are beyond the search: refused, not guessed
    # the steps' signs learnt on this corner: a corner whose wall is darker than the floor is not it
    dark_wall = corner_image(c, rng, wall=80.0)
    assert measure(dark_wall, c, signs=(-1.0, -1.0)) is None
    assert measure(dark_wall, c) is not None


def test_a_person_stepping_out_past_the_edge_is_refused_or_bounded():
    """2.5 px past the edge, within the search, once the corner has been measured: a person brighter
    than the street is refused by the learnt sign of the step; a darker one makes a step of the edge's
    sign at its foot and can pull the corner, but never beyond the search (the gate)."""
    rng = np.random.default_rng(3)
    c = np.array([180.3, 90.6])
    first = measure(corner_image(c, rng), c)
    bright = measure(corner_image(c, rng, person=(2.5, 8.0, 40.0, 200.0)), c + (1.0, -1.0), signs=first.signs)
    assert bright is not None and np.hypot(*(bright.corner - c)) < 0.35
    for offset in (2.5, 6.0):
        dark = measure(corner_image(c, rng, person=(offset, 8.0, 40.0, 40.0)), c + (1.0, -1.0), signs=first.signs)
        assert dark is None or np.hypot(*(dark.corner - (c + (1.0, -1.0)))) <= 4.0


def test_an_edge_that_runs_out_of_the_frame_is_fitted_on_the_part_in_view():
    """The wall base leaves the image 35-45 px from the corner: only its points in view may count
    (the samples beyond the border read as black: fitted, they pull the line off by pixels)."""
    found = measured((38.0, 90.0), 6, 1.5, seed=4)
    assert max(np.hypot(*(m.corner - c)) for m, c in found) < 0.2
    for m, _ in found:
        assert abs(math.atan2(m.wall_dir[1], m.wall_dir[0]) - math.atan2(WALL_DIR[1], WALL_DIR[0])) < math.radians(1)
    # with under 3 of the wall base's points in view there is nothing to fit
    c = np.array([8.0, 90.0])
    assert measure(corner_image(c, np.random.default_rng(5)), c) is None


def test_ground_jacobian_is_the_derivative_of_the_homography():
    Hm = np.array([[0.02, -0.003, -4.0], [0.001, 0.05, -9.0], [1e-4, 2e-3, 1.0]])
    p = np.array([300.0, 200.0])

    def g(q):
        r = Hm @ np.array([q[0], q[1], 1.0])
        return r[:2] / r[2]

    num = np.column_stack([(g(p + e) - g(p - e)) / 2e-3 for e in (np.array([1e-3, 0]), np.array([0, 1e-3]))])
    assert np.allclose(ground_jacobian(Hm, p), num, rtol=1e-6)


def _chain(use_filter: bool, seed: int) -> np.ndarray:
    """A keyframe chain approaching the corner from 20 m to 2 m: pixel error of the corner per keyframe."""
    rng = np.random.default_rng(seed)
    f = AnchorFilter(drift_m=0.003, drift_px=0.05, noise_px=0.3, bias_px=0.1)
    g = np.array([0.1, 0.4])  # where the calibration puts the corner
    bias = rng.normal(0, 0.05, 2)  # the measurement's constant pixel offset
    e = np.zeros(2)
    out = []
    for k, dist in enumerate(np.linspace(20.0, 2.0, 40)):
        J = np.diag([0.002 * dist, 0.002 * dist ** 2 / 1.3])  # m/px across the view, and along it (grazing)
        if k:
            e = e + rng.normal(0, 0.003, 2) + J @ rng.normal(0, 0.05, 2)
        seen = g + e + J @ bias + J @ rng.normal(0, 0.3, (10, 2)).mean(axis=0)
        if use_filter:
            e = e + f.update(seen, J, 10, 1 if k else 0)
        out.append(np.hypot(*np.linalg.solve(J, e)))
    return np.array(out)


@pytest.mark.parametrize("pitch_deg, yaw_deg, roll_deg", [(12.0, 10.0, 0.0), (5.0, -30.0, 2.0), (25.0, 45.0, -1.0)])
def test_the_vertical_direction_follows_from_the_ground_homography(pitch_deg, yaw_deg, roll_deg):
    """For a camera with square pixels and the principal point at the centre, the image direction of a
    vertical line through a ground point is found from the image-to-ground homography alone."""
    w, h, f = 640, 360, 457.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    yaw, pitch, roll = map(math.radians, (yaw_deg, pitch_deg, roll_deg))
    d = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # camera x right, y down, z forward (as the sim)
    z = math.cos(pitch) * d + math.sin(pitch) * np.array([0, 0, -1.0])
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y = np.cross(z, x)
    x, y = math.cos(roll) * x + math.sin(roll) * y, -math.sin(roll) * x + math.cos(roll) * y
    R = np.stack([x, y, z])
    t = -R @ np.array([2.5, -12.0, 1.4])
    P = K @ np.column_stack([R, t])  # world -> image
    H = np.linalg.inv(P[:, [0, 1, 3]])  # image -> ground (Z = 0)
    for ground in ((0.0, 0.0), (1.0, -3.0), (-0.5, -6.0)):
        a, b = P @ [*ground, 0.0, 1.0], P @ [*ground, 1.0, 1.0]  # the foot and a point 1 m above it
        pixel = a[:2] / a[2]
        up = b[:2] / b[2] - pixel
        found = vertical_direction(H, pixel, (h, w))
        assert found is not None and abs(abs(float(found @ up)) / np.hypot(*up) - 1.0) < 1e-9
    assert vertical_direction(np.diag([1.0, 1.0, 1.0]), np.zeros(2), (h, w)) is None  # no camera gives that


def test_the_filter_bounds_the_chain_where_it_drifts_and_starts_with_no_shift():
    f = AnchorFilter(drift_m=0.003, drift_px=0.05, noise_px=0.3, bias_px=0.1)
    J = np.diag([0.04, 0.6])
    assert np.array_equal(f.update(np.array([0.2, 0.5]), J, 8, 0), np.zeros(2))
    assert np.allclose(f.x[:2], [0.2, 0.5])
    free = np.array([_chain(False, s)[-10:] for s in range(20)])
    anchored = np.array([_chain(True, s)[-10:] for s in range(20)])
    # the last quarter of the approach, where a keyframe's millimetres are pixels
    assert np.sqrt(np.mean(anchored ** 2)) < 0.5 * np.sqrt(np.mean(free ** 2))


def _committed(name: str):
    d = drive_format.load(ROOT / "sim_data" / name / "drive.yaml")
    truth = drive_format.load_truth(d.truth_path)
    frames = read_video(d.video, grey=True)
    Ht = [truth.homography(k) for k in range(len(frames))]
    M = d.image_to_ground @ np.linalg.inv(Ht[0])
    return d, frames, [M @ h for h in Ht]


def _corner_errors(frames, ref, H0, config: StabConfig) -> np.ndarray:
    st = Stabilizer(H0, frames[0].shape, config)
    out = []
    for f, h in zip(frames, ref):
        r = st.update(f)
        c_est, c_ref = (np.linalg.solve(m, [0.0, 0.0, 1.0]) for m in (r.H, h))
        out.append(np.hypot(*(c_est[:2] / c_est[2] - c_ref[:2] / c_ref[2])))
    return np.array(out)


def _mirrored(frames, ref):
    """The same drive at a right-hand corner: frames flipped left to right, homographies holding the
    reflection (drive-format.md), as the simulator's ``side: right`` renders it."""
    w = frames[0].shape[1]
    flip = np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return [np.ascontiguousarray(f[:, ::-1]) for f in frames], [h @ flip for h in ref]


@pytest.mark.parametrize("side", ["left", "right"])
def test_the_anchor_holds_a_fast_approach_to_the_corner(side):
    """moving_fast_approach (3 m/s from 21 m): the chain's drift, 1-2 px by the time the car is near,
    is pulled back by the anchor (frames in view, start frames 0 and 7); at a right-hand corner too,
    whose vertical edge and wall base are the mirror image (the wall runs the other way in the image).
    The frame is kept on the calibration (``anchor_recentre_m`` 0): moved onto the corner it measured at
    ~3 s, it is 26-28 px from this reference by design (test_stabilize checks that move)."""
    d, frames, ref = _committed("moving_fast_approach")
    frames, ref = frames[:185], ref[:185]  # the car stops at ~frame 190; the corner is in view throughout
    if side == "right":
        frames, ref = _mirrored(frames, ref)
    free, anchored = [], []
    for start in (0, 7):
        free.append(_corner_errors(frames[start:], ref[start:], ref[start], StabConfig(corner_anchor=False)))
        anchored.append(_corner_errors(frames[start:], ref[start:], ref[start],
                                       StabConfig(corner_anchor=True, anchor_recentre_m=0.0)))
    free, anchored = np.concatenate(free), np.concatenate(anchored)
    assert np.median(anchored) < 0.7 * np.median(free)
    assert np.median(anchored) < 1.0


def test_a_parked_car_never_engages_it():
    d, frames, ref = _committed("parked_approach")
    frames = frames[:90]
    outs = []
    for on in (False, True):
        st = Stabilizer(d.image_to_ground, frames[0].shape, StabConfig(corner_anchor=on))
        outs.append(np.stack([st.update(f).H for f in frames]))
        assert not st._anchor_obs and st._anchor.x is None
    assert np.array_equal(outs[0], outs[1])


@pytest.mark.parametrize("key, value", [("anchor_search_px", 20), ("anchor_noise_px", 0.0),
                                        ("anchor_length_px", 5.0), ("anchor_bias_px", -0.1)])
def test_anchor_settings_out_of_range_name_the_key(key, value):
    with pytest.raises(ParameterError) as e:
        StabConfig(**{key: value})
    assert key in str(e.value)


def test_a_keyframe_whose_corner_is_not_the_landmark_is_refused():
    f = AnchorFilter(drift_m=0.003, drift_px=0.05, noise_px=0.3, bias_px=0.1)
    J = np.diag([0.01, 0.05])
    for _ in range(4):
        f.update(np.array([0.1, 0.4]), J, 10, 1)
    x = f.x.copy()
    assert np.array_equal(f.update(np.array([0.1, 0.4]) + J @ [3.0, 3.0], J, 10, 1), np.zeros(2))  # ~8 sigma off
    assert np.array_equal(f.x, x)
    assert np.any(f.update(np.array([0.1, 0.4]) + J @ [0.2, 0.0], J, 10, 1) != 0)  # within the noise: taken


def test_a_textured_wall_that_misleads_the_search_leaves_the_tracker_as_it_was():
    """The synthetic scene of test_stabilize has a textured wall as bright as the floor: the acquisition
    finds a 'corner' 2.4 m off the landmark; its wall base does not run along -Y or its later keyframes
    are refused by the gate, so the anchored output is the unanchored one, not 2.7 px off as it was
    before those checks."""
    from test_stabilize import drive, errors, run

    frames, Hs = drive(75)
    outs = [np.stack([r.H for r in run(frames, Hs, StabConfig(corner_anchor=on))[1]]) for on in (False, True)]
    assert np.array_equal(outs[0], outs[1])
    assert max(errors(h, t)[0] for h, t in zip(outs[1], Hs)) < 0.3
