"""Stabilisation accuracy and speed on the moving sim drives (true per-frame homographies).

For every drive under ``sim_data/`` whose truth.json has per-frame homographies (a
parked camera shakes, so those are scored too), prints (default settings, then the measured alternatives):

- corner pixel error: median and 95th percentile over the frames where the corner is
  inside the image (px), and at the last frame ("drift" after 10 s, or at the last frame with the corner in view of
  a shorter drive);
- ground error over the observation region (rho 0.3-3 m, psi 0-90 deg): the ground
  distance between where the estimate and the truth put the pixels of the region,
  RMS over the region per frame, then median and p95 over frames (cm); and the
  median over frames of the worst point of the region ("max");
- fraction of frames valid.

Errors score the tracking, not the drive's deliberate calibration error: the
reference of frame t is the drive's H0 moved by the true motion,
``H0 @ inv(T_0) @ T_t`` (once the stabiliser has moved its frame onto the measured corner,
``anchor_recentre_m``, that moved onto the true corner: the tracking and the corner's measurement
are scored, the calibration's scale error is not). Alternatives: USAC_MAGSAC vs RANSAC, KLT vs ORB matching,
full vs half resolution, the ground-edge margin (4 px also while moving, or 12 px always),
the corner as a landmark (``corner_anchor``), and the frame kept on the calibration instead of moved
onto the measured corner (``anchor_recentre_m`` 0).

One run is one sample: the keyframe chain is a random walk, and a change of 1e-4 px
in one estimate can move a keyframe by a frame and a drive's p95 by 2-3x. So the
default, and the default with ``corner_anchor`` off, are also scored from start frames
0, 3, 7, 10, 14 and 17 (the start homography moved by the true motion) on the drives
whose camera moves; their summary lines are the geometric mean over those drives of
each figure's mean over the start frames: compare settings on it, not on one drive's run. (Even that moves by ~10%
with the choice of start frames: 0, 7, 14 gave 0.57 px where 0..17 give 0.63.)

Speed: the first moving drive's video, and the first parked one's, are upscaled to
960x540 and 1280x720 and re-encoded (H.264 CRF 18, PyAV); printed are decode-only
frames/s of that video (OpenCV) and stabiliser-only frames/s (process CPU time,
OpenCV on one thread) on its frames, with how many frames were tracked (the others
were STATIC: the image had not moved). The machine is shared with other jobs:
figures are noisy; the ratio is taken in one run.

    python bench/stabilize.py [--render] [--drives NAME ...] [--native 960x540 1280x720]

``--render`` re-renders each drive's scenario with the current simulator into a
temporary folder first (the committed videos may predate a simulator fix).
``--native WxH`` also renders each moving drive's scenario at that size (cached
with bench/throughput.py's drives; ~1 min a drive at 960x540, ~2 at 1280x720 the
first time) and scores it from the same start frames: the default, which tracks
a frame wider than ``max_width`` (640 px) at half size, against full resolution.
Measured: 960x540 corner median / p95 0.23 / 0.82 px, ground 0.68 cm (re-centred on the
first keyframe only, before 2026-12-18: 0.27 / 1.00 px, 0.72 cm; full
resolution 0.31 / 1.27 px, 0.92 cm; before the re-centring on the measured corner 0.35 /
1.33 px, 0.76 cm); 1280x720, before the re-centring, 0.33 / 1.24 px, 0.59 cm (full 0.38 /
1.66 px, 0.72 cm): the targets below are met at both sizes.

The committed 640x360 moving drives (summary lines): default 0.25 / 0.97 px, ground 1.25 cm;
not re-centred on the measured corner (``anchor_recentre_m`` 0; stabilize.py, ``_recentre``) 0.37 /
1.56 px, 1.48 cm -- the first keyframe's corner fixes the calibration's offset on 5 of the 8
(moving_approach p95 3.39 -> 0.42 px); the other 3 start far away and measure it to 3 cm only at
2.0-3.0 s (re-centred on the first keyframe only: 0.30 / 1.19 px, 1.35 cm).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos import drive as drive_format
from vehicle_nlos.stabilize import StabConfig, Stabilizer

ROOT = Path(__file__).resolve().parents[1]
REGION = np.array([[r * math.sin(p), -r * math.cos(p)] for r in np.linspace(0.3, 3.0, 12)
                   for p in np.linspace(0, math.pi / 2, 12)])
VARIANTS = {
    "default (klt, magsac, scale 1)": {},
    "ransac": {"method": "ransac"},
    "orb matching": {"tracker": "orb"},
    "scale 0.5": {"scale": 0.5},
    "mask margin 4 px while moving too": {"mask_margin_moving_px": 0.0},
    "mask margin 12 px always": {"mask_margin_px": 12.0},
    "corner anchor off": {"corner_anchor": False},
    "not re-centred (anchor_recentre_m 0)": {"anchor_recentre_m": 0.0},
}


def decode(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) if f.ndim == 3 else f)
    return frames


def corner(H: np.ndarray) -> np.ndarray:
    c = np.linalg.solve(H, [0.0, 0.0, 1.0])
    return c[:2] / c[2]


def score(frames, truth, H0, cfg: StabConfig, fps: float) -> dict:
    M = H0 @ np.linalg.inv(truth[0])
    g = M @ [0.0, 0.0, 1.0]  # the true corner under the drive's calibration: a re-centred frame's origin
    recentred = np.array([[1.0, 0.0, -g[0] / g[2]], [0.0, 1.0, -g[1] / g[2]], [0.0, 0.0, 1.0]]) @ M
    st = Stabilizer(H0, frames[0].shape, cfg)
    h, w = frames[0].shape
    ce, ge, gmax, valid, inview = [], [], [], [], []
    for f, T in zip(frames, truth):
        r = st.update(f)
        ref = (recentred if r.quality.frame else M) @ T
        c = corner(ref)
        ce.append(float(np.hypot(*(corner(r.H) - c))))
        pix = cv2.perspectiveTransform(REGION[None], np.linalg.inv(ref))[0]
        est = cv2.perspectiveTransform(pix[None], r.H)[0]
        d = np.hypot(*(est - REGION).T) * 100
        ge.append(float(np.sqrt(np.mean(d * d))))
        gmax.append(float(d.max()))
        valid.append(r.valid)
        inview.append(0 <= c[0] < w and 0 <= c[1] < h)
    ce, ge, iv = np.array(ce), np.array(ge), np.array(inview)
    # drift: at 10 s, or at the last frame before it where the corner is in the image (the moving drives
    # last 7-9 s, and on some the corner has left the image by the end: 372 px there meant nothing)
    k10 = min(len(frames), int(round(10 * fps))) - 1
    seen = np.flatnonzero(iv[: k10 + 1])
    k_drift = int(seen[-1]) if seen.size else k10
    return {"corner_med": np.median(ce[iv]), "corner_p95": np.percentile(ce[iv], 95),
            "ground_med": np.median(ge), "ground_p95": np.percentile(ge, 95), "ground_max": np.median(gmax),
            "drift": ce[k_drift], "drift_t": k_drift / fps, "valid": np.mean(valid), "inview": iv.mean(),
            "corner_errors": ce[iv]}


START_FRAMES = (0, 3, 7, 10, 14, 17)
SPREAD = {"default": StabConfig(), "corner anchor off": StabConfig(corner_anchor=False),  # scored over START_FRAMES
          "not re-centred (anchor_recentre_m 0)": StabConfig(anchor_recentre_m=0.0)}


def spread(frames, truth, H0, fps: float, cfg: StabConfig) -> dict:
    """Settings scored from several start frames: figure -> list over START_FRAMES."""
    M = H0 @ np.linalg.inv(truth[0])
    runs = [score(frames[k:], truth[k:], M @ truth[k], cfg, fps) for k in START_FRAMES]
    out = {key: [r[key] for r in runs] for key in ("corner_med", "corner_p95", "ground_med")}
    out["corner_errors"] = np.concatenate([r["corner_errors"] for r in runs])
    return out


def sim_drives(names: list[str] | None) -> list[Path]:
    """Every sim drive with per-frame homographies in its truth.json."""
    out = []
    for yml in sorted(ROOT.glob("sim_data/*/drive.yaml")):
        if names and yml.parent.name not in names:
            continue
        if drive_format.load_truth(yml.parent / "truth.json").camera:
            out.append(yml)
    return out


def moves(truth: list[np.ndarray]) -> bool:
    """The vehicle moves: the true corner pixel travels more than 5 px (a parked one shakes ~0.5 px)."""
    return float(np.max([np.hypot(*(corner(T) - corner(truth[0]))) for T in truth])) > 5.0


def rerender(yml: Path, tmp: Path) -> Path:
    from vehicle_nlos.sim.scenario import load_scenario
    from vehicle_nlos.sim.simulate import render_drive

    return render_drive(load_scenario(ROOT / "sim_data/scenarios" / f"{yml.parent.name}.yaml"), tmp / yml.parent.name)


def native(yml: Path, size: tuple[int, int]) -> Path:
    """The drive's scenario rendered at ``size`` (W, H), from the bench cache or rendered into it now."""
    import dataclasses
    import hashlib

    from throughput import cache_dir, rendered

    from vehicle_nlos.sim.scenario import load_scenario

    scenario = ROOT / "sim_data/scenarios" / f"{yml.parent.name}.yaml"
    key = hashlib.sha256(scenario.read_bytes() + f"{size[0]}x{size[1]} native v1".encode()).hexdigest()[:10]
    folder = cache_dir() / f"{yml.parent.name}_{size[0]}x{size[1]}_{key}"
    if (folder / "drive.yaml").exists():
        return folder / "drive.yaml"
    sc = load_scenario(scenario)
    sc = dataclasses.replace(sc, camera=dataclasses.replace(sc.camera, width=size[0], height=size[1]))
    t = time.perf_counter()
    path = rendered(sc, folder)
    print(f"  rendered {yml.parent.name} at {size[0]}x{size[1]} into {folder} ({time.perf_counter() - t:.0f} s)")
    return path


NATIVE = {"default (max_width 640)": StabConfig(), "full resolution": StabConfig(max_width=0)}


def native_summary(drives: list[Path], size: tuple[int, int]) -> None:
    """The moving drives rendered at ``size``: NATIVE's settings from START_FRAMES, summarised as above."""
    spreads: dict[str, list[dict]] = {}
    for yml in drives:
        committed = drive_format.load_truth(yml.parent / "truth.json")
        if not moves([committed.homography(k) for k in range(committed.frames)]):
            continue  # the same scenario at another size moves alike: a parked one is not rendered
        d = drive_format.load(native(yml, size))
        frames = decode(d.video)
        tr = drive_format.load_truth(d.truth_path)
        truth = [tr.homography(k) for k in range(len(frames))]
        for label, cfg in NATIVE.items():
            spreads.setdefault(label, []).append(spread(frames, truth, d.image_to_ground, d.fps, cfg))
    for label, sps in spreads.items():
        print(f"{size[0]}x{size[1]} rendered natively, {label} over {len(sps)} moving drives x {len(START_FRAMES)} "
              f"start frames: {summary(sps)}")


def summary(sps: list[dict]) -> str:
    """Geometric mean over drives of each figure's mean over the start frames; and the corner error's
    median and p95 over every frame of every drive and start pooled (the issue's "median and 95th
    percentile", read over frames: a drive's p95 over 1.5 px can hide in the geometric mean)."""
    def gmean(key: str) -> float:
        return float(np.exp(np.mean([np.log(max(np.mean(sp[key]), 1e-3)) for sp in sps])))
    pooled = np.concatenate([sp["corner_errors"] for sp in sps])
    return (f"corner px median {gmean('corner_med'):.2f} p95 {gmean('corner_p95'):.2f} | "
            f"ground cm rms median {gmean('ground_med'):.2f} | corner px over all frames pooled: median "
            f"{np.median(pooled):.2f} p95 {np.percentile(pooled, 95):.2f}")


def upscale_video(frames: list[np.ndarray], size: tuple[int, int], fps: float, path: Path) -> None:
    import av

    with av.open(str(path), "w") as out:
        s = out.add_stream("libx264", rate=int(round(fps)))
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        s.options = {"crf": "18"}
        for f in frames:
            big = cv2.resize(f, size, interpolation=cv2.INTER_LINEAR)
            frame = av.VideoFrame.from_ndarray(cv2.cvtColor(big, cv2.COLOR_GRAY2BGR), format="bgr24")
            for p in s.encode(frame):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def speed(frames, H0, fps: float, tmp: Path, name: str) -> None:
    h, w = frames[0].shape
    for size in ((960, 540), (1280, 720)):
        path = tmp / f"up_{name}_{size[0]}.mp4"
        upscale_video(frames, size, fps, path)
        t = time.perf_counter()
        big = decode(path)
        dec = len(big) / (time.perf_counter() - t)
        sx, sy = size[0] / w, size[1] / h
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
        for label, kw in (("default", {}), ("scale 0.5", {"scale": 0.5})):
            st = Stabilizer(H0 @ np.linalg.inv(S), big[0].shape, StabConfig(**kw))
            t = time.process_time()
            for f in big:
                st.update(f)
            fps_stab = len(big) / (time.process_time() - t)
            print(f"  {size[0]}x{size[1]} {label:9s}: stabiliser {fps_stab:6.0f} frames/s, "
                  f"decode-only {dec:6.0f} frames/s (ratio {fps_stab / dec:.2f}), {st.tracked}/{len(big)} tracked")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--render", action="store_true", help="re-render the scenarios with the current simulator")
    ap.add_argument("--drives", nargs="*", help="drive folder names (default: every sim drive with per-frame truth)")
    ap.add_argument("--native", nargs="*", default=[], metavar="WxH",
                    help="also score the moving drives rendered natively at these sizes (cached)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        drives = sim_drives(args.drives)
        first: dict[str, tuple] = {}
        spreads: dict[str, list[dict]] = {}
        for yml in drives:
            if args.render:
                yml = rerender(yml, tmp)
            d = drive_format.load(yml)
            frames = decode(d.video)
            tr = drive_format.load_truth(d.truth_path)
            truth = [tr.homography(k) for k in range(len(frames))]
            print(f"{yml.parent.name}: {len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]}"
                  f"{' (re-rendered)' if args.render else ''}")
            for name, kw in VARIANTS.items():
                s = score(frames, truth, d.image_to_ground, StabConfig(**kw), d.fps)
                print(f"  {name:31s} corner px median {s['corner_med']:5.2f} p95 {s['corner_p95']:5.2f} "
                      f"({s['inview']:.0%} of frames in view) | ground cm rms median {s['ground_med']:5.2f} "
                      f"p95 {s['ground_p95']:5.2f} max {s['ground_max']:5.2f} | drift at {s['drift_t']:.1f} s {s['drift']:5.2f} px "
                      f"| valid {s['valid']:.0%}")
            moving = moves(truth)
            if moving:
                for label, cfg in SPREAD.items():
                    sp = spread(frames, truth, d.image_to_ground, d.fps, cfg)
                    spreads.setdefault(label, []).append(sp)
                    print(f"  {label + ' from frames ' + ','.join(map(str, START_FRAMES)):31s} corner px median "
                          f"{' '.join(f'{v:.2f}' for v in sp['corner_med'])} p95 "
                          f"{' '.join(f'{v:.2f}' for v in sp['corner_p95'])} | ground cm rms median "
                          f"{' '.join(f'{v:.2f}' for v in sp['ground_med'])}")
            first.setdefault("moving" if moving else "parked", (frames, d.image_to_ground, d.fps, yml.parent.name))
        for label, sps in spreads.items():
            print(f"{label} over {len(sps)} moving drives x {len(START_FRAMES)} start frames (geometric mean of "
                  f"the means): {summary(sps)}")
        for size in args.native:
            native_summary(drives, tuple(int(v) for v in size.split("x")))
        print("targets: corner median < 0.5 px, p95 < 1.5 px; ground < 1 cm within 3 m; >= 150 frames/s at 960x540")
        for kind, (frames, H0, fps, name) in first.items():
            print(f"speed, {kind} ({name}; one OpenCV thread; noisy, shared machine):")
            speed(frames, H0, fps, tmp, name)


if __name__ == "__main__":
    main()
