"""Ground-plane stabilisation against exact homographies: synthetic warps and the simulator.

The synthetic scene is a textured floor plus a textured building wall (X = 0, Y < 0)
rendered with cv2.warpPerspective from known camera poses (2x2 supersampled, so a
pixel integrates its footprint), with sensor noise: every frame's true
image-to-ground homography is exact. The sim test renders a short drive of the
committed ``moving_approach`` scenario with the physical simulator at its own size and decodes its
H.264 video with OpenCV, as replay does.
"""

from __future__ import annotations

import functools
import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from videos import read_video

from vehicle_nlos import drive as drive_format
from vehicle_nlos import msgs
from vehicle_nlos.errors import GeometryError, ParameterError
from vehicle_nlos.stabilize import StabConfig, Stabilizer

ROOT = Path(__file__).resolve().parents[1]
W, H = 640, 360
FPS = 30.0


# ---------------------------------------------------------------- synthetic scene
def _texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    acc = np.zeros(shape, np.float32)
    for sigma, amp in ((1.0, 1.0), (3.0, 1.5), (10.0, 2.0), (40.0, 2.0)):
        n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma)
        acc += amp * n / n.std()
    return np.clip(120 + 18 * acc / acc.std(), 0, 255).astype(np.float32)


class Scene:
    """Floor texture over X -15..15, Y -25..15 m (2 cm texels) and a wall texture on X = 0."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.floor = _texture(rng, (2000, 1500))
        self.wall = _texture(rng, (600, 1500)) * 0.7 + 40  # rows: Z 12..0 m, columns: Y -30..0 m
        self.T_floor = np.array([[0.02, 0, -15.0], [0, 0.02, -25.0], [0, 0, 1.0]])
        self.T_wall = np.array([[0.02, 0, -30.0], [0, -0.02, 12.0], [0, 0, 1.0]])
        self.building = np.zeros(self.floor.shape, np.uint8)  # the quadrant X < 0, Y < 0 of the floor texture
        self.building[:1250, :750] = 1


def pose(C, yaw: float, pitch: float, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera rotation and translation (camera x right, y down, z forward)."""
    d = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    z = math.cos(pitch) * d + math.sin(pitch) * np.array([0, 0, -1.0])
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y = np.cross(z, x)
    x, y = math.cos(roll) * x + math.sin(roll) * y, -math.sin(roll) * x + math.cos(roll) * y
    R = np.stack([x, y, z])
    return R, -R @ np.asarray(C, float)


def render(scene: Scene, R: np.ndarray, t: np.ndarray, rng: np.random.Generator, ss: int = 2,
           noise: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """One frame (uint8) and its exact image-to-ground homography."""
    f = 680.0 * W / 960

    def K(s):
        return np.array([[f * s, 0, s * ((W - 1) / 2 + 0.5) - 0.5], [0, f * s, s * ((H - 1) / 2 + 0.5) - 0.5],
                         [0, 0, 1.0]])

    Ks = K(ss)
    g2i = Ks @ np.column_stack([R[:, 0], R[:, 1], t])
    w2i = Ks @ np.column_stack([R[:, 1], R[:, 2], t])
    size = (W * ss, H * ss)
    img = cv2.warpPerspective(scene.floor, g2i @ scene.T_floor, size, flags=cv2.INTER_LINEAR, borderValue=120)
    wall = cv2.warpPerspective(scene.wall, w2i @ scene.T_wall, size, flags=cv2.INTER_LINEAR, borderValue=90)
    building = cv2.warpPerspective(scene.building, g2i @ scene.T_floor, size, flags=cv2.INTER_NEAREST)
    i2g = np.linalg.inv(g2i)  # w = i2g[2] . (u, v, 1) > 0 in front of the camera (below the horizon)
    w = np.add.outer(i2g[2, 1] * np.arange(size[1]), i2g[2, 0] * np.arange(size[0])) + i2g[2, 2]
    front = w * np.sign(np.linalg.solve(i2g, [0, 0, 1.0])[2]) > 0
    img = np.where(front & (building > 0), wall, img)
    img = np.where(front, img, 200.0).astype(np.float32)
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA) + rng.normal(0, noise, (H, W))
    Hi = np.linalg.inv(K(1) @ np.column_stack([R[:, 0], R[:, 1], t]))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), Hi / Hi[2, 2]


@functools.lru_cache(maxsize=2)
def scene(seed: int) -> Scene:
    return Scene(seed)


def drive(n: int, speed: float = 2.0, vib_deg: float = 0.3, seed: int = 0, yaw_kick_from: int | None = None):
    """Frames and true homographies of a vehicle driving toward the corner at ``speed`` m/s."""
    sc = scene(seed)
    rng = np.random.default_rng(seed + 7)
    frames, Hs = [], []
    for k in range(n):
        C = (2.5, -12.0 + speed * k / FPS, 1.4)
        yaw = math.atan2(C[0], -C[1]) + (math.radians(6) if yaw_kick_from is not None and k >= yaw_kick_from else 0)
        vib = np.radians(vib_deg) * rng.standard_normal(2)
        img, Hk = render(sc, *pose(C, yaw, math.radians(12) + vib[0], vib[1]), rng)
        frames.append(img)
        Hs.append(Hk)
    return frames, Hs


@pytest.fixture(scope="module")
def moving():
    return drive(75)


# ------------------------------------------------------------------ error measures
def corner_px(Hm: np.ndarray) -> np.ndarray:
    c = np.linalg.solve(Hm, [0.0, 0.0, 1.0])
    return c[:2] / c[2]


REGION = np.array([[r * math.sin(p), -r * math.cos(p)] for r in np.linspace(0.3, 3.0, 10)
                   for p in np.linspace(0, math.pi / 2, 10)])


def errors(H_est: np.ndarray, H_true: np.ndarray, rms: bool = False) -> tuple[float, float]:
    """Corner pixel error (px) and ground error over the observation region (cm): worst point, or RMS."""
    pix = cv2.perspectiveTransform(REGION[None], np.linalg.inv(H_true))[0]
    ground = cv2.perspectiveTransform(pix[None], H_est)[0]
    d = np.hypot(*(ground - REGION).T) * 100
    return (float(np.hypot(*(corner_px(H_est) - corner_px(H_true)))),
            float(np.sqrt(np.mean(d * d)) if rms else np.max(d)))


def run(frames, H_true, config: StabConfig | None = None, H0: np.ndarray | None = None):
    st = Stabilizer(H_true[0] if H0 is None else H0, frames[0].shape, config)
    out = [st.update(f) for f in frames]
    return st, out


# ------------------------------------------------------------------------ tests
def test_moving_camera_is_tracked_to_a_tenth_of_a_pixel(moving):
    frames, Ht = moving
    _, res = run(frames, Ht)
    assert all(r.valid for r in res)
    err = np.array([errors(r.H, h) for r, h in zip(res, Ht)])
    assert np.median(err[:, 0]) < 0.3 and np.max(err[:, 0]) < 0.6
    assert np.max(err[:, 1]) < 1.0  # cm, everywhere within 3 m of the corner
    q = res[-1].quality
    assert q.state == msgs.StabState.TRACKING and q.inliers >= 20 and 0 < q.reproj_px < 1.0
    assert np.hypot(*(np.array(q.corner_px) - corner_px(Ht[-1]))) < 1.0


@pytest.mark.parametrize("factor", [-1.0, -0.5, 5e-5, 1e-6, 1000.0])
def test_a_first_homography_at_any_scale_or_sign_is_the_same_homography(moving, factor):
    """ground ~ H @ [u, v, 1] is homogeneous: -H (every frame was LOST: the sign of w in front of the
    camera flipped after the first frame) and 5e-5 H (refused as singular) track as H does."""
    frames, Ht = moving
    _, ref = run(frames[:20], Ht)
    _, res = run(frames[:20], Ht, H0=factor * Ht[0])
    assert all(r.valid for r in res)
    for a, b in zip(ref, res):
        np.testing.assert_allclose(b.H / b.H[2, 2], a.H / a.H[2, 2], rtol=1e-6, atol=1e-9)


def test_keyframe_upkeep_can_wait_until_after_the_result_is_used(moving):
    """`maintain` (topping up features, new keyframes) may run after the frame's result was used or
    be left to the next `update`: the homographies are the same to the bit either way."""
    frames, Ht = moving
    eager = Stabilizer(Ht[0], frames[0].shape)
    lazy = Stabilizer(Ht[0], frames[0].shape)
    made = 0
    for k, f in enumerate(frames):
        before = eager._kf
        a = eager.skip() if k == 40 else eager.update(f)  # and across a skipped frame
        eager.maintain()
        made += eager._kf is not before and k > 0
        b = lazy.skip() if k == 40 else lazy.update(f)
        assert a.valid == b.valid and np.array_equal(a.H, b.H)
    assert made >= 2  # the drive re-keys, so the upkeep was exercised


def test_a_driving_car_is_predicted_and_a_shaking_one_goes_to_the_coarse_pass(monkeypatch):
    """Constant velocity predicts a smoothly driving car's next view within a pixel or two, so the
    coarse pass is skipped on every frame once the velocity is known, as accurately. Vibration breaks
    the prediction; after a failed one the next ``predict_retry_frames`` go straight to the coarse pass
    (no fine pass wasted on a prediction that keeps failing), and every frame is still tracked."""
    coarse, predicted = [], []
    orig_coarse, orig_predicted = Stabilizer._coarse, Stabilizer._predicted
    monkeypatch.setattr(Stabilizer, "_coarse", lambda self, *a: coarse.append(self.frames) or orig_coarse(self, *a))

    def spy(self):
        G = orig_predicted(self)
        if G is not None:
            predicted.append(self.frames)
        return G

    monkeypatch.setattr(Stabilizer, "_predicted", spy)
    frames, Ht = drive(60, speed=2.0, vib_deg=0.0)
    _, res = run(frames, Ht)
    err = [errors(r.H, h)[0] for r, h in zip(res, Ht)]
    assert all(r.valid for r in res) and np.median(err) < 0.1
    assert coarse == [2] and predicted == list(range(3, 61))  # frame 1 starts, 2 has no velocity yet
    coarse.clear(), predicted.clear()
    frames, Ht = drive(60, speed=2.0, vib_deg=0.3)
    _, res = run(frames, Ht)
    assert all(r.valid for r in res) and np.median([errors(r.H, h)[0] for r, h in zip(res, Ht)]) < 0.1
    retry = StabConfig().predict_retry_frames
    gaps = np.diff(predicted)  # 1 after a prediction that held; after one that failed, a pause
    assert set(gaps) - {1} and all(g == 1 or g == retry + 1 for g in gaps)
    assert len(coarse) >= 59 - len(predicted)


def test_a_reversal_is_refined_from_the_failed_prediction_without_the_coarse_pass(monkeypatch):
    """The motion reverses within a frame (the bench video's ping-pong; a jolt): the prediction fails,
    and the fine pass repeated from where it landed is as good as the coarse pass and a fine pass."""
    frames, Ht = drive(40, speed=2.0, vib_deg=0.0)
    frames, Ht = frames + frames[-2::-1], np.concatenate([Ht, Ht[-2::-1]])  # back the way it came from frame 40
    coarse: list[int] = []
    orig = Stabilizer._coarse
    monkeypatch.setattr(Stabilizer, "_coarse", lambda self, *a: coarse.append(self.frames) or orig(self, *a))
    for refine in (True, False):
        coarse.clear()
        _, res = run(frames, Ht, StabConfig(predict_refine=refine))
        err = [errors(r.H, h)[0] for r, h in zip(res, Ht)]
        assert all(r.valid for r in res) and max(err[38:44]) < 0.3  # through the turn
        retry = list(range(42, 42 + StabConfig().predict_retry_frames))  # after a failed prediction, as ever
        assert coarse == ([2, *retry] if refine else [2, 41, *retry])  # frame 41 is the first one back


def test_ransac_and_half_scale_also_track(moving):
    frames, Ht = moving
    for cfg in (StabConfig(method="ransac"), StabConfig(scale=0.5)):
        _, res = run(frames[:40], Ht[:40], cfg)
        err = [errors(r.H, h)[0] for r, h in zip(res, Ht)]
        assert all(r.valid for r in res) and np.median(err) < 0.5, cfg


def test_features_only_where_the_ground_is(moving):
    frames, Ht = moving
    st = Stabilizer(Ht[0], frames[0].shape)
    mask = st.ground_mask(Ht[0], (H, W))
    c = corner_px(Ht[0])
    g2i = np.linalg.inv(Ht[0])

    def px(X, Y):
        p = g2i @ [X, Y, 1.0]
        return int(p[0] / p[2]), int(p[1] / p[2])

    assert mask[H - 5, W // 2] == 1  # floor in front of the camera
    u, v = px(-2.0, -6.0)  # behind the wall base: the image shows the wall there
    assert mask[v, u] == 0
    assert mask[5, W // 2] == 0  # sky above the horizon
    u, v = px(3.0, 40.0)  # floor, but 40 m from the corner
    assert not (0 <= v < H and 0 <= u < W) or mask[v, u] == 0
    assert mask[int(c[1]) + 25, int(c[0]) + 20] == 1  # the observation region itself
    st.update(frames[0])
    pts = st._kf.pts.reshape(-1, 2).astype(int)
    assert len(pts) > 100 and np.all(mask[pts[:, 1], pts[:, 0]] == 1)
    assert np.max(np.bincount(pts[:, 0] * 4 // W)) < 0.5 * len(pts)  # spread across the image


def _off_ground_distance(Hg: np.ndarray) -> np.ndarray:
    """Per pixel, the distance (px) to the nearest pixel that does not see the ground near the corner."""
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    g = np.tensordot(Hg, np.stack([uu, vv, np.ones_like(uu)]), axes=1)
    front = g[2] * np.sign(np.linalg.solve(Hg, [0.0, 0.0, 1.0])[2]) > 0
    X, Y = g[0] / g[2], g[1] / g[2]
    ground = front & ~((X < 0) & (Y < 0)) & (np.hypot(X, Y) < StabConfig().max_range_m)
    return cv2.distanceTransform(ground.astype(np.uint8), cv2.DIST_L2, 5)


def test_features_keep_the_margin_from_the_edge_of_the_ground(moving):
    """A KLT window that reaches over the wall base or the horizon mixes in what is off the plane."""
    frames, Ht = moving
    dist = _off_ground_distance(Ht[0])
    nearest = {}
    for margin in (4.0, 12.0):
        st = Stabilizer(Ht[0], frames[0].shape, StabConfig(mask_margin_px=margin))
        st.update(frames[0])
        pts = st._kf.pts.reshape(-1, 2).astype(int)
        assert len(pts) > 100
        nearest[margin] = float(dist[pts[:, 1], pts[:, 0]].min())
    assert nearest[12.0] >= 8.0 > nearest[4.0]  # the mask's 4 px grid: within one step of the margin


def test_the_moving_margin_applies_to_keyframes_made_while_the_image_moves(moving):
    """``mask_margin_moving_px``: the wall's parallax needs a moving camera, so a parked one keeps
    the narrow margin (and the features next to the corner)."""
    frames, Ht = moving
    st = Stabilizer(Ht[0], frames[0].shape, StabConfig(mask_margin_moving_px=12.0))
    st.update(frames[0])
    first = st._kf
    pts = first.pts.reshape(-1, 2).astype(int)
    assert _off_ground_distance(Ht[0])[pts[:, 1], pts[:, 0]].min() < 8.0  # made before any motion
    for k in range(1, len(frames)):
        assert st.update(frames[k]).valid
        st.maintain()  # the keyframe upkeep of frame k (update runs it at the next frame otherwise)
        if st._kf is not first:
            break
    assert st._kf is not first, "the drive never made a second keyframe"
    pts = st._kf.pts.reshape(-1, 2)
    assert _off_ground_distance(Ht[k])[pts[:, 1].astype(int), pts[:, 0].astype(int)].min() >= 8.0


def _inject(kind: str, frames, Ht, at: int = 20, n: int = 8):
    f, h = list(frames), list(Ht)
    if kind == "black":
        f[at:at + n] = [np.zeros_like(frames[0])] * n
    elif kind == "duplicate":
        f[at:at + n] = [frames[at - 1]] * n
        h[at:at + n] = [Ht[at - 1]] * n
    elif kind == "jump":  # frames from 1.4 s later: the vehicle cannot have got there
        f[at:at + n] = frames[at + 42:at + 42 + n]
        h[at:at + n] = Ht[at + 42:at + 42 + n]
    elif kind == "blur":
        kern = np.full((1, 9), 1 / 9, np.float32)
        f[at:at + n] = [cv2.filter2D(x, -1, kern) for x in frames[at:at + n]]
    return f, h


@pytest.mark.parametrize("kind", ["black", "duplicate", "jump", "blur"])
def test_injected_failure_is_flagged_and_recovered_within_a_second(moving, kind):
    frames, Ht = moving
    at, n = 20, 8
    f, h = _inject(kind, frames, Ht, at, n)
    _, res = run(f, h)
    assert all(r.valid for r in res[:at])
    tolerated = StabConfig().max_duplicate_run if kind == "duplicate" else 0
    first_bad = res[at + tolerated]
    assert not first_bad.valid and first_bad.quality.state == msgs.StabState.LOST and first_bad.reason
    if kind != "jump":  # spliced frames may be followed once the jump is old enough (their H is then right)
        assert not any(r.valid for r in res[at + tolerated:at + n])
    after = res[at + n:]
    first = next(i for i, r in enumerate(after) if r.valid)
    assert first < FPS  # recovered within 1 s of clean frames
    assert all(r.valid for r in after[first:])
    # never a valid frame with a wrong homography: it re-acquired against the keyframe
    assert all(errors(r.H, x)[0] < 0.6 for r, x in zip(res, h) if r.valid)


def test_camera_knocked_on_its_mount_is_flagged_then_followed():
    frames, Ht = drive(40, speed=2.0, vib_deg=0.1, yaw_kick_from=15)
    _, res = run(frames, Ht)
    assert all(r.valid for r in res[:15])
    assert not res[15].valid and "jump" in res[15].reason  # a 6 deg yaw in 1/30 s: implausible
    first = next(i for i, r in enumerate(res[15:]) if r.valid) + 15
    assert first < 15 + FPS
    assert all(errors(r.H, x)[0] < 0.6 for r, x in zip(res[first:], Ht[first:]))


def test_long_gap_is_reacquired_with_orb(monkeypatch):
    frames, Ht = drive(70, speed=3.0, vib_deg=0.3)
    f = list(frames)
    f[15:45] = [np.zeros_like(frames[0])] * 30  # 1 s blind at 3 m/s: KLT's prediction is 3 m stale
    st = Stabilizer(Ht[0], f[0].shape)
    calls = []
    guess = st._orb_guess
    monkeypatch.setattr(st, "_orb_guess", lambda img: calls.append(1) or guess(img))
    res = [st.update(x) for x in f]
    first = next(i for i, r in enumerate(res[45:]) if r.valid) + 45
    assert calls and first < 45 + FPS
    assert all(errors(r.H, x)[0] < 0.6 for r, x in zip(res[first:], Ht[first:]))


def test_parked_vehicle_is_static_and_skips_the_tracker():
    frames, Ht = drive(40, speed=0.0, vib_deg=0.0)
    st, res = run(frames, Ht)
    assert all(r.valid for r in res)
    states = [r.quality.state for r in res]
    assert states[0] == msgs.StabState.TRACKING and states[-30:] == [msgs.StabState.STATIC] * 30
    assert st.tracked <= 5  # the other frames cost a thumbnail
    assert max(errors(r.H, h)[0] for r, h in zip(res, Ht)) < 0.05


def test_idle_vibration_is_static_only_while_the_image_has_not_moved():
    """Sub-pixel vibration: a frame is STATIC (and repeats the last H bit for bit, so the ground
    sampler's map cache hits) only while the image moved less than ``static_max_motion_px``."""
    frames, Ht = drive(60, speed=0.0, vib_deg=0.01)  # ~0.1 px of shake
    st, res = run(frames, Ht)
    assert all(r.valid for r in res)
    static = [k for k, r in enumerate(res) if r.quality.state == msgs.StabState.STATIC]
    assert 5 <= len(static) <= 55 and st.tracked + len(static) == len(frames) - 1
    assert all(np.array_equal(res[k].H, res[k - 1].H) for k in static)
    assert max(errors(r.H, h)[0] for r, h in zip(res, Ht)) < StabConfig().static_max_motion_px


def test_slow_creep_is_not_mistaken_for_parked():
    frames, Ht = drive(60, speed=0.03, vib_deg=0.0)  # 1 mm per frame
    _, res = run(frames, Ht)
    assert all(r.valid for r in res)
    assert max(errors(r.H, h)[0] for r, h in zip(res, Ht)) < 0.1


def test_dropped_frames_widen_the_allowed_motion(moving):
    frames, Ht = moving
    st = Stabilizer(Ht[0], frames[0].shape)
    for f in frames[:10]:
        st.update(f)
    res = [st.update(frames[40], dropped=29), st.update(frames[41]), st.update(frames[42])]
    # a source that lost 29 frames: a long but possible move, picked up again at once
    assert res[-1].valid and all(errors(r.H, h)[0] < 0.6 for r, h in zip(res, Ht[40:43]) if r.valid)
    r = st.skip("corrupt")
    assert not r.valid and r.quality.state == msgs.StabState.LOST


def test_a_wide_camera_is_tracked_halved_to_max_width_and_answers_in_its_own_pixels(moving):
    """The moving scene upscaled to 960x540 is tracked at half size (wider than ``max_width``), and
    the homographies come back in 960x540 pixels."""
    frames, Ht = moving
    up = 1.5
    U = np.array([[1 / up, 0.0, 0.5 / up - 0.5], [0.0, 1 / up, 0.5 / up - 0.5], [0.0, 0.0, 1.0]])  # 960 px -> 640 px
    big = [cv2.resize(f, (int(W * up), int(H * up)), interpolation=cv2.INTER_CUBIC) for f in frames[:40]]
    st = Stabilizer(Ht[0] @ U, big[0].shape)
    assert st.scale == 0.5  # 960 > 640: halved once
    assert Stabilizer(Ht[0] @ U, (1080, 1920)).scale == 0.25
    assert Stabilizer(Ht[0] @ U, big[0].shape, StabConfig(max_width=0)).scale == 1.0
    assert Stabilizer(Ht[0], (H, W)).scale == 1.0  # 640 wide: full resolution
    err = []
    for f, T in zip(big, Ht):
        r = st.update(f)
        assert r.valid
        err.append(np.hypot(*(corner_px(r.H) - corner_px(T @ U))))
    assert np.median(err) < 0.2 and max(err) < 0.5  # px of the 960x540 frame (measured: 0.03, 0.10)


def test_bad_input_is_a_clear_error(moving):
    frames, Ht = moving
    with pytest.raises(GeometryError, match="singular"):
        Stabilizer(np.zeros((3, 3)), (H, W))
    with pytest.raises(ParameterError, match="method"):
        StabConfig(method="lmeds")
    with pytest.raises(ParameterError, match="scale"):
        StabConfig(scale=2.0)
    with pytest.raises(ParameterError, match="max_width"):
        StabConfig(max_width=10)
    st = Stabilizer(Ht[0], (H, W))
    with pytest.raises(GeometryError, match="shape"):
        st.update(np.zeros((H, W, 3), np.uint8))


# ------------------------------------------------------------- the simulator
def test_sim_drive_against_its_true_homographies(tmp_path):
    """A short fresh render of the committed moving_approach scenario (H.264, 640x360), decoded with OpenCV.

    The render is at the scenario's own size: libx264's bytes repeat run to run only when the
    width is a multiple of 64 (`scenario.load_scenario` enforces it; a smaller view set through
    ``dataclasses.replace`` bypassed that check and made this test fail about one run in ten).
    The limits are the issue's targets: corner median < 0.5 px and p95 < 1.5 px, and ground
    error over the observation region (RMS) < 1 cm at the median frame. Without tracking
    (H0 kept) the corner is 11 px off at the median frame and the ground a metre.
    """
    from vehicle_nlos.sim.scenario import load_scenario
    from vehicle_nlos.sim.simulate import render_drive

    sc = load_scenario(ROOT / "sim_data/scenarios/moving_approach.yaml")
    path = render_drive(sc, tmp_path, max_frames=36)
    d = drive_format.load(path)
    frames, Ht, M = _decoded(d)
    assert len(frames) == 36 and frames[0].shape == (360, 640)
    st, res = run(frames, Ht, H0=d.image_to_ground)
    assert all(r.valid for r in res)
    err = np.array([errors(r.H, reference(r, M, h), rms=True) for r, h in zip(res, Ht)])
    assert np.median(err[:, 0]) < 0.5 and np.percentile(err[:, 0], 95) < 1.5
    assert np.median(err[:, 1]) < 1.0  # cm, RMS over the region within 3 m of the corner


def test_parameter_file_equals_the_defaults():
    from vehicle_nlos.geometry import Region
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node

    doc = yaml.safe_load((ROOT / "launch/params/stabilizer.yaml").read_text())["stabilizer"]["ros__parameters"]
    assert set(doc) == set(Node.PARAMS)
    cfg = StabConfig.from_params(doc)
    assert cfg == StabConfig()
    assert (doc["rho_min"], doc["rho_max"]) == (Region().rho_min, Region().rho_max)
    for key in ("sample_max_width", "sample_raster_m", "tracker_process"):  # the node's own
        assert doc[key] == Node.PARAMS[key].default, key


# ------------------------------------------------------------------ the node
def test_node_publishes_ground_patches_and_flags_bad_frames(moving):
    from vehicle_nlos.ground_raster import GroundRaster
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor

    frames, Ht = moving
    ex = DeterministicExecutor()
    node = Node("stabilizer", params={"image_to_ground": Ht[0].ravel().tolist(), "rho_max": 2.5})
    ex.add_node(node)
    seen: list[msgs.GroundPatch] = []
    ex.subscribe("/ground/patch", seen.append)
    ex.start()
    for k, f in enumerate(frames[:12]):
        img = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if k % 2 else f  # bgr8 and mono8 both accepted
        ex.publish("camera/image_raw", msgs.Image(stamp=k / FPS, seq=k, image=img, valid=k != 6,
                                                  encoding="bgr8" if k % 2 else "mono8"))
    ex.stop()
    assert [p.seq for p in seen] == list(range(12))
    assert [p.valid for p in seen] == [k != 6 for k in range(12)]
    good, bad = seen[11], seen[6]
    assert good.n_pixels > 1000 and good.mask.any() and np.array_equal(good.counts > 0, good.mask)
    # by default through texels as fine as the finest pixel footprint on the region, at most 7 mm
    finest = GroundRaster(node.region, frames[0].shape, Ht[0], texel_m=None, largest_texel_m=0.1).texel_m
    assert node.sampler.texel_m == min(finest, 0.007)
    assert node.param("sample_raster_m") == 0.007
    assert good.quality.state == msgs.StabState.TRACKING and errors(good.H, Ht[11])[0] < 0.6
    assert bad.quality.state == msgs.StabState.LOST and not bad.mask.any() and bad.values.shape == good.values.shape


def test_node_samples_a_wide_camera_in_pixel_blocks(moving):
    """Binning pixels (``sample_raster_m: 0``), 960x540 frames (wider than ``sample_max_width``) are
    sampled in 2x2 blocks on a grid half as fine in rho, with the same pixels and the same mean grey;
    ``sample_max_width: 0`` samples pixel by pixel."""
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor

    frames, Ht = moving
    up = 1.5
    U = np.array([[1 / up, 0.0, 0.5 / up - 0.5], [0.0, 1 / up, 0.5 / up - 0.5], [0.0, 0.0, 1.0]])
    big = [cv2.resize(f, (int(W * up), int(H * up)), interpolation=cv2.INTER_CUBIC) for f in frames[:3]]
    patches = {}
    for width in (640, 0):
        ex = DeterministicExecutor()
        node = Node("stabilizer", params={"image_to_ground": (Ht[0] @ U).ravel().tolist(), "sample_max_width": width,
                                          "sample_raster_m": 0.0})
        ex.add_node(node)
        seen: list[msgs.GroundPatch] = []
        ex.subscribe("/ground/patch", seen.append)
        ex.start()
        for k, f in enumerate(big):
            ex.publish("camera/image_raw", msgs.Image(stamp=k / FPS, seq=k, image=f, encoding="mono8"))
        ex.stop()
        assert node.sampler.block == (2 if width else 1)
        assert all(p.valid and p.counts.sum() == p.n_pixels for p in seen)
        patches[width] = seen[-1]
    blocks, pixels = patches[640], patches[0]
    assert blocks.values.shape[0] == pytest.approx(pixels.values.shape[0] / 2, rel=0.1)
    assert blocks.n_pixels == pytest.approx(pixels.n_pixels, rel=0.01)
    mean = [float((p.values * p.counts).sum() / p.n_pixels) for p in (blocks, pixels)]
    assert mean[0] == pytest.approx(mean[1], abs=0.5)


def test_node_samples_through_a_ground_raster_alike_in_the_tracker_process_and_here(moving):
    """``sample_raster_m`` > 0: patches through fixed ground texels (vehicle_nlos/ground_raster.py); the
    tracker process places them and sends their maps, and the patches are the in-process ones to the bit."""
    from vehicle_nlos.ground_raster import GroundRaster
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor

    frames, Ht = moving
    runs = []
    for process in (False, True):
        ex = DeterministicExecutor()
        node = Node("stabilizer", params={"image_to_ground": Ht[0].ravel().tolist(), "sample_raster_m": 0.005,
                                          "tracker_process": process})
        ex.add_node(node)
        seen: list[msgs.GroundPatch] = []
        ex.subscribe("/ground/patch", seen.append)
        ex.start()
        for k, f in enumerate(frames[:8]):
            ex.publish("camera/image_raw", msgs.Image(stamp=k / FPS, seq=k, image=f, encoding="mono8"))
        ex.stop()
        assert isinstance(node.sampler, GroundRaster) and all(p.valid and p.mask.any() for p in seen)
        assert [p.seq for p in seen] == list(range(8))  # (an empty run compared nothing below)
        runs.append(seen)
    for a, b in zip(*runs):
        assert np.array_equal(a.values, b.values) and np.array_equal(a.counts, b.counts) and a.n_pixels == b.n_pixels


def test_node_needs_a_first_homography():
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor

    ex = DeterministicExecutor()
    ex.add_node(Node("stabilizer", params={}))
    with pytest.raises(ParameterError, match="image_to_ground"):
        ex.start()
    ex = DeterministicExecutor()
    ex.add_node(Node("stabilizer", params={"image_to_ground": [1.0, 2.0]}))
    with pytest.raises(ParameterError, match="9 finite numbers"):
        ex.start()


def test_a_first_homography_that_misses_the_region_fails_a_replay_and_blinds_a_live_graph(moving):
    """A replay of a drive whose image_to_ground does not show the region is refused, naming the key
    (it ran on, 100% UNAVAILABLE, exit 0); live, the graph goes on with invalid patches (UNAVAILABLE
    on the bus) and says why in the log: a knocked camera must not silence the heartbeat."""
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor, ThreadedExecutor

    frames, Ht = moving
    away = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]) @ Ht[0] @ np.array([[1, 0, 5000.0], [0, 1, 0], [0, 0, 1]])
    image = msgs.Image(stamp=0.0, seq=0, image=frames[0], encoding="mono8")
    ex = DeterministicExecutor()
    ex.add_node(Node("stabilizer", params={"image_to_ground": away.ravel().tolist(), "tracker_process": False}))
    ex.start()
    with pytest.raises(ParameterError, match="image_to_ground.*not in the first frame"):
        ex.publish("camera/image_raw", image)
    ex.stop()
    live = ThreadedExecutor()
    seen: list[msgs.GroundPatch] = []
    live.subscribe("/ground/patch", seen.append)
    live.add_node(Node("stabilizer", params={"image_to_ground": away.ravel().tolist()}))
    live.start()
    try:
        live.publish("camera/image_raw", image)
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        live.shutdown()
    assert seen and not seen[0].valid


def test_frames_of_another_size_than_the_calibration_are_never_tracked(moving):
    """A calibration made at 640x360 and a camera delivering 1280x720 (the live default): the patches
    were sampled on the wrong floor, and CLEAR / APPROACHING went out. Now a replay is refused and a
    live graph publishes invalid patches (UNAVAILABLE), once the calibration says its frame size."""
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor, ThreadedExecutor

    frames, Ht = moving
    params = {"image_to_ground": Ht[0].ravel().tolist(), "image_size": [W // 2, H // 2], "tracker_process": False}
    image = msgs.Image(stamp=0.0, seq=0, image=frames[0], encoding="mono8")
    ex = DeterministicExecutor()
    ex.add_node(Node("stabilizer", params=params))
    ex.start()
    with pytest.raises(ParameterError, match=f"image_size.*frames are {W}x{H}, image_to_ground is for {W // 2}x"):
        ex.publish("camera/image_raw", image)
    ex.stop()
    live = ThreadedExecutor()
    seen: list[msgs.GroundPatch] = []
    live.subscribe("/ground/patch", seen.append)
    live.add_node(Node("stabilizer", params=params))
    live.start()
    try:
        for k in range(3):  # one at a time: a keep-last queue would drop the ones in between
            live.publish("camera/image_raw", msgs.Image(stamp=k / FPS, seq=k, image=frames[k], encoding="mono8"))
            deadline = time.monotonic() + 10
            while len(seen) <= k and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        live.shutdown()
    assert len(seen) == 3 and not any(p.valid for p in seen)
    ok = dict(params, image_size=[W, H])  # the right size: tracked as without the check
    ex = DeterministicExecutor()
    ex.add_node(Node("stabilizer", params=ok))
    got: list[msgs.GroundPatch] = []
    ex.subscribe("/ground/patch", got.append)
    ex.start()
    ex.publish("camera/image_raw", image)
    ex.stop()
    assert got and got[0].valid


def test_node_refuses_a_texel_too_fine_to_sample_at_start():
    """``sample_raster_m`` between 0 and 2 mm: a parameter error at start naming the key and the range
    (it was refused at the first frame, as an unusable observation region, in the log only)."""
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor

    ex = DeterministicExecutor()
    ex.add_node(Node("stabilizer", params={"image_to_ground": np.eye(3).ravel().tolist(), "sample_raster_m": 0.001}))
    with pytest.raises(ParameterError, match="sample_raster_m.*0 \\(bin pixels\\) or a texel of 0.002-0.1 m"):
        ex.start()


def _decoded(d: drive_format.Drive) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Grey frames (OpenCV decode), true homographies, and M taking them to the drive's calibrated H0.

    The drive's H0 has a calibration error: scoring against ``M @ H_true`` scores the tracking only.
    """
    truth = drive_format.load_truth(d.truth_path)
    frames = read_video(d.video, grey=True)
    Ht = [truth.homography(k) for k in range(len(frames))]
    return frames, Ht, d.image_to_ground @ np.linalg.inv(Ht[0])


def recentred(M: np.ndarray) -> np.ndarray:
    """``M`` (true ground -> the drive's calibrated ground) moved so that the true corner is the origin:
    the reference of a frame the stabiliser has re-centred on the corner it measured (``quality.frame``)."""
    g = M @ [0.0, 0.0, 1.0]
    return np.array([[1.0, 0.0, -g[0] / g[2]], [0.0, 1.0, -g[1] / g[2]], [0.0, 0.0, 1.0]]) @ M


def reference(r, M: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The reference homography of result ``r`` of a frame whose true homography is ``h``."""
    return (recentred(M) if r.quality.frame else M) @ h


def _committed(name: str):
    d = drive_format.load(ROOT / "sim_data" / name / "drive.yaml")
    frames, Ht, M = _decoded(d)
    return d, frames, [M @ h for h in Ht], [recentred(M) @ h for h in Ht]


@pytest.mark.parametrize("name", ["moving_approach", "moving_standing"])
def test_committed_moving_drive_per_frame_errors(name):
    """Per-frame errors on a committed drive, pooled over three start frames.

    The keyframe chain is a random walk (each new keyframe passes its ~0.1 px error on), so one
    run is one sample: a change that moves the estimate by 1e-4 px moves a keyframe by a frame
    and the p95 of one run by a factor of 2-3. Pooled over start frames 0, 7 and 14: the median
    corner error is held to the issue's target (0.5 px), the p95 and the ground error, which the
    chain's late frames dominate, to twice theirs (3 px, 2 cm RMS over the region). Without
    tracking (H0 kept) the corner is 10+ px off at the median frame and the ground a metre.
    """
    d, frames, ref, moved = _committed(name)
    corner, ground = [], []
    for start in (0, 7, 14):
        _, res = run(frames[start:], ref[start:], H0=ref[start])
        assert all(r.valid for r in res)
        err = np.array([errors(r.H, m if r.quality.frame else h, rms=True)
                        for r, h, m in zip(res, ref[start:], moved[start:])])
        inview = np.array([0 <= c[0] < frames[0].shape[1] and 0 <= c[1] < frames[0].shape[0]
                           for c in map(corner_px, ref[start:])])
        corner.append(err[inview, 0])
        ground.append(err[:, 1])
    corner, ground = np.concatenate(corner), np.concatenate(ground)
    assert np.median(corner) < 0.5 and np.percentile(corner, 95) < 3.0
    assert np.median(ground) < 2.0  # cm, RMS over the observation region


def test_recentring_moves_the_published_frame_onto_the_measured_corner_once():
    """moving_walking_away's calibration (the sim's 2 cm of camera height) puts the true corner 20 cm
    from the origin: kept (``anchor_recentre_m`` 0), that is 3-4 px at the corner after 3 s and grows
    as the car nears it. By default the first keyframe's corner measurements move the published frame
    onto the corner at ~0.5 s, once (``quality.frame`` 0 -> 1); the tracker's own estimate is unchanged.
    The synthetic scene's corner has no vertical edge: it is not re-centred on."""
    d = drive_format.load(ROOT / "sim_data/moving_walking_away/drive.yaml")
    frames, Ht, _ = _decoded(d)
    frames, Ht = frames[:90], Ht[:90]
    _, kept = run(frames, Ht, StabConfig(anchor_recentre_m=0.0), H0=d.image_to_ground)
    _, moved = run(frames, Ht, H0=d.image_to_ground)
    epochs = [r.quality.frame for r in moved]
    first = epochs.index(1)
    assert 5 < first < 30 and epochs == [0] * first + [1] * (len(epochs) - first)
    assert all(r.quality.frame == 0 for r in kept)
    kept_px = [errors(r.H, h)[0] for r, h in zip(kept, Ht)]
    moved_px = [errors(r.H, h)[0] for r, h in zip(moved, Ht)]
    assert kept_px[-1] > 3.0 and max(moved_px[first:]) < 1.0, (kept_px[-1], max(moved_px[first:]))
    for r in moved[first:]:  # the corner pixel reported is the published frame's origin
        assert np.allclose(r.quality.corner_px, corner_px(r.H))
    shift = moved[-1].H @ np.linalg.inv(kept[-1].H)  # published = shift @ tracked: a translation on the ground
    shift /= shift[2, 2]
    assert np.allclose(shift[:2, :2], np.eye(2), atol=1e-9) and np.allclose(shift[2, :2], 0, atol=1e-12)
    assert 0.1 < np.hypot(*shift[:2, 2]) < 0.4  # the calibration's corner offset, ~0.2 m
    synthetic, truth = drive(40, speed=2.0, vib_deg=0.0)  # its anchor found a "corner" 1.45 m off, 43 deg askew
    _, res = run(synthetic, truth)
    assert all(r.quality.frame == 0 for r in res) and np.median([errors(r.H, h)[0] for r, h in zip(res, truth)]) < 0.1


def test_a_corner_first_measured_far_away_is_moved_onto_once_it_is_known():
    """moving_fast_approach starts 21 m from the corner: its first keyframe knows the corner only to ~8 cm
    in depth, so the frame is not moved then, and the calibration puts the true corner 72 cm from the
    origin, 30 px at the corner by the end if it is kept (``anchor_recentre_m`` 0). Once the corner in the
    keyframe chain's frame is known to ``anchor_recentre_m`` (~3 s), the frame moves onto it, once: from
    then on the published corner is within a pixel of the true one."""
    d = drive_format.load(ROOT / "sim_data/moving_fast_approach/drive.yaml")
    frames, Ht, M = _decoded(d)
    at_corner = [recentred(M) @ h for h in Ht]
    _, kept = run(frames, Ht, StabConfig(anchor_recentre_m=0.0), H0=d.image_to_ground)
    _, moved = run(frames, Ht, H0=d.image_to_ground)
    epochs = [r.quality.frame for r in moved]
    first = epochs.index(1)
    assert 30 < first < 150 and epochs == [0] * first + [1] * (len(epochs) - first)
    assert all(r.quality.frame == 0 for r in kept) and errors(kept[-1].H, at_corner[-1])[0] > 10.0
    assert max(errors(r.H, h)[0] for r, h in zip(moved[first:], at_corner[first:])) < 1.5


def test_committed_drive_black_run_is_flagged_and_recovered():
    d, frames, ref, moved = _committed("moving_approach")
    f = list(frames[:120])
    f[60:75] = [np.zeros_like(frames[0])] * 15  # half a second blind at 1.5 m/s
    _, res = run(f, ref, H0=d.image_to_ground)
    assert all(r.valid for r in res[:60]) and not any(r.valid for r in res[60:75])
    first = next(i for i, r in enumerate(res[75:]) if r.valid) + 75
    assert first < 75 + FPS and all(r.valid for r in res[first:])
    assert max(errors(r.H, m if r.quality.frame else h)[0]
               for r, h, m in zip(res[first:], ref[first:], moved[first:])) < 1.0


def test_node_says_why_a_frame_was_invalid(moving):
    """A damaged frame's patch carries CORRUPT_FRAME; a silent camera's placeholder (Image.faults
    NO_FRAMES) carries NO_FRAMES, which it was once taken for a corrupt frame."""
    from vehicle_nlos.nodes.stabilizer import Stabilizer as Node
    from vehicle_nlos.runtime import DeterministicExecutor

    frames, Ht = moving
    ex = DeterministicExecutor()
    ex.add_node(Node("stabilizer", params={"image_to_ground": Ht[0].ravel().tolist()}))
    seen: list[msgs.GroundPatch] = []
    ex.subscribe("/ground/patch", seen.append)
    ex.start()
    empty = np.zeros((0, 0), np.uint8)
    ex.publish("camera/image_raw", msgs.Image(stamp=0.0, seq=0, image=frames[0], encoding="mono8"))
    ex.publish("camera/image_raw", msgs.Image(stamp=1 / FPS, seq=1, image=empty, valid=False, encoding="mono8"))
    ex.publish("camera/image_raw", msgs.Image(stamp=2 / FPS, seq=2, image=empty, valid=False, encoding="mono8",
                                              faults=msgs.Fault.NO_FRAMES))
    ex.stop()
    assert [p.faults for p in seen] == [msgs.Fault.NONE, msgs.Fault.CORRUPT_FRAME, msgs.Fault.NO_FRAMES]


def test_a_lasting_exposure_drop_is_not_motion_blur():
    """An auto-exposure step, a cloud, shade: the image at 0.75 of its brightness from frame 30 on. The blur
    test compared the gradients with a level that only accepted frames update, so every later frame was
    'motion blur', a parked car lost for the rest of the drive; sharpness per grey level of the frame is
    what blur lowers and a gain does not."""
    d, frames, ref, _ = _committed("parked_empty")
    f = [frames[k] if k < 30 else np.clip(frames[k] * 0.75, 0, 255).astype(np.uint8) for k in range(90)]
    _, res = run(f, ref, H0=d.image_to_ground)
    assert all(r.valid for r in res[:30]) and sum(r.valid for r in res[30:]) >= 55, \
        sorted({r.reason for r in res[30:] if not r.valid})
    blurred = [cv2.GaussianBlur(x, (0, 0), 3.0) for x in frames[30:40]]
    _, res = run(list(frames[:30]) + blurred, ref, H0=d.image_to_ground)
    assert not any(r.valid for r in res[30:]) and {r.reason for r in res[30:]} == {"motion blur"}


@pytest.mark.parametrize("gap", [10, 20])
def test_a_moving_car_blind_for_up_to_two_thirds_of_a_second_is_found_again_where_it_drove_on(gap):
    """After 10 black frames at ~4 m/s the tracker started from the last good view, which the car had
    left: it never found the floor again (the ORB fallback finds no match on the faint texture), and the
    system was blind for the rest of the drive. It now starts from the last frame-to-frame motion carried
    on over the gap, at a few speeds around the last (20 frames need 0.8 or 1.25 of it)."""
    d, frames, ref, moved = _committed("moving_fast_approach")
    f = list(frames[:110])
    f[40:40 + gap] = [np.zeros_like(frames[0])] * gap
    _, res = run(f, ref, H0=d.image_to_ground)
    assert not any(r.valid for r in res[40:40 + gap])
    first = next(i for i, r in enumerate(res[40 + gap:]) if r.valid) + 40 + gap
    assert first < 40 + gap + FPS // 2 and sum(r.valid for r in res[first:]) >= 0.95 * len(res[first:])
    assert np.median([errors(r.H, m if r.quality.frame else h)[0]
                      for r, h, m in zip(res[first:], ref[first:], moved[first:]) if r.valid]) < 1.0


def test_a_standing_car_that_shakes_keeps_a_bounded_number_of_corner_measurements():
    """Shaking by a few pixels a frame (an idling truck, a loose mount), the corner is measured on every frame
    and no keyframe is made: the measurements piled up without bound and each frame averaged them all (a
    frame's cost grew with the drive: 0.6 -> 1 ms after 3000 frames, ~16 ms after 45 minutes)."""
    from vehicle_nlos.stabilize import ANCHOR_MAX_OBS

    d, frames, _, _ = _committed("parked_empty")
    rng = np.random.default_rng(0)
    st = Stabilizer(d.image_to_ground, frames[0].shape)
    held = []
    for k in range(ANCHOR_MAX_OBS + 400):
        dx, dy = rng.uniform(-3, 3, 2)
        f = cv2.warpAffine(frames[k % 60], np.float32([[1, 0, dx], [0, 1, dy]]), frames[0].shape[::-1],
                           borderMode=cv2.BORDER_REFLECT)
        st.update(f)
        held.append(len(st._anchor_obs))
    assert max(held) == ANCHOR_MAX_OBS  # they were measured on (nearly) every frame, and are capped
