"""Space-time images of bearing profiles (thesis figs. 3-3, 3-4), and the ``spacetime`` command.

Time runs left to right, bearing 0 (just behind the wall edge) at the bottom
to 90 deg at the top; each column is one frame (or the mean of the frames
that share a column when there are more frames than ``max_width``). The
colour scale is symmetric about 0 (blue darker, red brighter than the
background, white 0) so a person darker or brighter than what they hide shows
as a blue or red trail; invalid frames are grey. Labelled axes, a colour bar,
optional true bearings (black lines), emergence times (dashed) and an alert
level strip under the time axis. Drawn with OpenCV (no plotting dependency).

Input of the command: an ``.npz`` of profiles as `save_profiles` writes it
(the replay's ``--out`` can write one beside its recording)::

    t             (T,)   frame stamps (s)
    bearings_deg  (N,)   bin centres
    x             (T, N) MAP profile (grey levels / rad), NaN where invalid
    std           (T, N) its standard deviation          [optional]
    valid         (T,)   bool                            [optional]
    level         (T,)   AlertLevel ints                 [optional]

``vehicle-nlos spacetime PROFILES.npz OUT.png [--z] [--scale S] [--truth truth.json]``
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from vehicle_nlos.drive import Truth
from vehicle_nlos.errors import ConfigError

GREY = (160, 160, 160)
LEVEL_COLOURS = {0: (90, 170, 60), 1: (0, 200, 255), 2: (0, 0, 230), 3: (150, 150, 150)}  # BGR
LEVEL_NAMES = {0: "CLEAR", 1: "MOTION", 2: "APPROACHING", 3: "UNAVAILABLE"}
FONT = cv2.FONT_HERSHEY_SIMPLEX
TRUTH_COLOURS = ((0, 0, 0), (0, 110, 0), (130, 0, 130))  # BGR, one per person of the truth: black, green, purple


def diverging(v: np.ndarray) -> np.ndarray:
    """BGR uint8 colours of ``v`` in [-1, 1]: blue (-1) - white (0) - red (+1); NaN grey."""
    v = np.asarray(v, dtype=np.float64)
    a = np.clip(np.abs(np.nan_to_num(v)), 0.0, 1.0)
    fade = (255 * (1.0 - a)).astype(np.uint8)
    out = np.empty(v.shape + (3,), np.uint8)
    out[...] = 255
    neg = v < 0
    pos = v > 0
    out[..., 1] = fade  # green fades on both sides
    out[..., 2] = np.where(neg, fade, 255)  # red channel fades toward blue
    out[..., 0] = np.where(pos, fade, 255)  # blue channel fades toward red
    out[~np.isfinite(v)] = GREY
    return out


def _columns(t: np.ndarray, values: np.ndarray, max_width: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames -> at most ``max_width`` columns (the mean of the frames of a column; NaN frames skipped)."""
    T = len(t)
    if T <= max_width:
        return t, values
    edges = np.linspace(0, T, max_width + 1).astype(int)
    finite = np.isfinite(values)
    sums = np.add.reduceat(np.where(finite, values, 0.0), edges[:-1], axis=0)
    n = np.add.reduceat(finite.astype(np.int64), edges[:-1], axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cols = np.where(n > 0, sums / n, np.nan)
    return t[edges[:-1]], cols


def spacetime_image(t: np.ndarray, bearings_deg: np.ndarray, values: np.ndarray, *, scale: float | None = None,
                    label: str = "x (grey levels / rad)", title: str = "",
                    truth: Sequence[tuple[np.ndarray, np.ndarray]] = (), emerge: Sequence[float] = (),
                    level: np.ndarray | None = None, max_width: int = 1200, height: int = 360) -> np.ndarray:
    """The space-time picture (BGR uint8) of ``values`` (T, N) at stamps ``t`` over ``bearings_deg``.

    ``scale``: the colour range is ``[-scale, +scale]`` (default: the 99th
    percentile of |values|). ``truth``: (times, bearings) per person;
    ``emerge``: emergence times; ``level``: AlertLevel per frame.
    """
    t = np.asarray(t, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    b = np.asarray(bearings_deg, dtype=np.float64)
    if values.ndim != 2 or values.shape != (len(t), len(b)) or len(t) == 0:
        raise ValueError(f"values must be (T, N) = ({len(t)}, {len(b)}), got {values.shape}")
    finite = np.abs(values[np.isfinite(values)])
    if scale is None:
        scale = float(np.percentile(finite, 99)) if finite.size else 1.0
    scale = scale if scale > 0 else 1.0
    ct, cols = _columns(t, values, max_width)
    width = max(len(ct), 300)
    # bearing 0 at the bottom: rows top->bottom are bearings high->low
    plot = diverging(cols.T[::-1] / scale)
    plot = cv2.resize(plot, (width, height), interpolation=cv2.INTER_NEAREST)
    keyed = max(len(truth), len(emerge))  # a row of the truth's key per person, under the alert key
    left, right, top = 70, 110, 40 if title else 20
    bottom = (70 if level is not None else 50) + 16 * keyed
    H, W = top + height + bottom, left + width + right
    img = np.full((H, W, 3), 255, np.uint8)
    img[top:top + height, left:left + width] = plot
    t0, t1 = float(t[0]), float(t[-1]) if len(t) > 1 else float(t[0]) + 1.0
    span = max(t1 - t0, 1e-9)

    def tx(tt: float) -> int:
        return int(round(left + (tt - t0) / span * (width - 1)))

    def by(bb: float) -> int:
        return int(round(top + (90.0 - bb) / 90.0 * (height - 1)))

    for person, (times, bearings) in enumerate(truth):  # contiguous runs of hidden bearings inside the plot
        colour = TRUTH_COLOURS[person % len(TRUTH_COLOURS)]
        times, bearings = np.asarray(times, np.float64), np.asarray(bearings, np.float64)
        inside = np.isfinite(bearings) & (bearings >= 0) & (bearings <= 90) & (times >= t0) & (times <= t1)
        breaks = np.flatnonzero(np.diff(inside.astype(np.int8))) + 1
        for run in np.split(np.arange(len(times)), breaks):
            if run.size > 1 and inside[run[0]]:
                pts = np.array([[tx(times[i]), by(bearings[i])] for i in run], np.int32)
                cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA)
    for person, te in enumerate(emerge):
        if te is not None and t0 <= te <= t1:
            x = tx(te)
            for y in range(top, top + height, 8):
                cv2.line(img, (x, y), (x, min(y + 4, top + height)), TRUTH_COLOURS[person % len(TRUTH_COLOURS)], 1)
    cv2.rectangle(img, (left - 1, top - 1), (left + width, top + height), (0, 0, 0), 1)
    for bb in range(0, 91, 15):  # bearing axis
        y = by(bb)
        cv2.line(img, (left - 5, y), (left - 1, y), (0, 0, 0), 1)
        cv2.putText(img, f"{bb}", (left - 35, y + 4), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    _vertical_text(img, "bearing (deg)", (12, top + height // 2))
    step = _nice_step(span)
    k = np.ceil(t0 / step)
    while k * step <= t1 + 1e-9:  # time axis
        x = tx(k * step)
        cv2.line(img, (x, top + height), (x, top + height + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{k * step:g}", (x - 10, top + height + 18), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        k += 1
    cv2.putText(img, "time (s)", (left + width // 2 - 25, top + height + 36), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    y0, x = top + height + 44, left
    if level is not None:  # the level strip along time, and its key
        lv = np.asarray(level).astype(int)
        for i in range(len(lv)):
            x_a, x_b = tx(t[i]), tx(t[i + 1]) if i + 1 < len(t) else left + width
            cv2.rectangle(img, (x_a, y0), (max(x_b, x_a + 1), y0 + 8), LEVEL_COLOURS.get(lv[i], GREY), -1)
        cv2.putText(img, "alert:", (x, y0 + 22), FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        x += 40
        for code, name in LEVEL_NAMES.items():
            cv2.rectangle(img, (x, y0 + 14), (x + 8, y0 + 22), LEVEL_COLOURS[code], -1)
            cv2.putText(img, name, (x + 11, y0 + 22), FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
            x += 14 + 8 * len(name)
    for person in range(keyed):  # the truth's key: its line, then the dashed emergence
        colour = TRUTH_COLOURS[person % len(TRUTH_COLOURS)]
        y = y0 + (38 if level is not None else 14) + 16 * person
        cv2.line(img, (left, y - 4), (left + 14, y - 4), colour, 1, cv2.LINE_AA)
        for xd in (left + 20, left + 26):
            cv2.line(img, (xd, y - 8), (xd, y), colour, 1)
        cv2.putText(img, f"person {person + 1}: true bearing (while hidden) and emergence (dashed)", (left + 34, y),
                    FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    # colour bar
    bx = left + width + 20
    bar = diverging(np.linspace(1, -1, height)[:, None] * np.ones((1, 14)))
    img[top:top + height, bx:bx + 14] = bar
    cv2.rectangle(img, (bx - 1, top - 1), (bx + 14, top + height), (0, 0, 0), 1)
    for frac, text in ((0.0, f"+{scale:.3g}"), (0.5, "0"), (1.0, f"-{scale:.3g}")):
        y = int(top + frac * (height - 1))
        cv2.putText(img, text, (bx + 18, y + 4), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    _vertical_text(img, label, (W - 12, top + height // 2))
    if title:
        cv2.putText(img, title, (left, 25), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _nice_step(span: float) -> float:
    raw = span / 8
    mag = 10 ** np.floor(np.log10(raw))
    return float(min((m * mag for m in (1, 2, 5, 10) if m * mag >= raw), default=10 * mag))


def _vertical_text(img: np.ndarray, text: str, centre: tuple[int, int]) -> None:
    (w, h), _ = cv2.getTextSize(text, FONT, 0.45, 1)
    patch = np.full((h + 6, w + 4, 3), 255, np.uint8)
    cv2.putText(patch, text, (2, h + 2), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    patch = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    y0 = max(centre[1] - patch.shape[0] // 2, 0)
    x0 = max(centre[0] - patch.shape[1] // 2, 0)
    region = img[y0:y0 + patch.shape[0], x0:x0 + patch.shape[1]]
    img[y0:y0 + region.shape[0], x0:x0 + region.shape[1]] = patch[:region.shape[0], :region.shape[1]]


def write_spacetime_png(path: str | Path, t: np.ndarray, bearings_deg: np.ndarray, values: np.ndarray,
                        **kwargs) -> Path:
    """`spacetime_image` written to ``path`` (PNG)."""
    path = Path(path)
    if not cv2.haveImageWriter(str(path)):  # cv2.imwrite raises on an unknown extension
        raise ConfigError("no image writer for this file type", file=path, expected="a .png path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        written = cv2.imwrite(str(path), spacetime_image(t, bearings_deg, values, **kwargs))
    except OSError:
        written = False
    if not written:
        raise ConfigError("cannot write the image", file=path, expected="a writable .png path")
    return path


def save_profiles(path: str | Path, t: np.ndarray, bearings_deg: np.ndarray, x: np.ndarray,
                  std: np.ndarray | None = None, valid: np.ndarray | None = None,
                  level: np.ndarray | None = None) -> Path:
    """Write the ``.npz`` the ``spacetime`` command reads (module doc)."""
    arrays = {"t": np.asarray(t, np.float64), "bearings_deg": np.asarray(bearings_deg, np.float64),
              "x": np.asarray(x, np.float32)}
    for key, val in (("std", std), ("valid", valid), ("level", level)):
        if val is not None:
            arrays[key] = np.asarray(val)
    path = Path(path)
    np.savez_compressed(path, **arrays)
    return path


def load_profiles(path: str | Path) -> dict[str, np.ndarray]:
    """Read and check a profiles ``.npz``; errors name the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("no such profiles file", file=path, expected="an .npz written by save_profiles")
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"not an .npz archive ({exc})", file=path) from None
    for key in ("t", "bearings_deg", "x"):
        if key not in data:
            raise ConfigError("missing array", file=path, key=key, expected="t, bearings_deg and x")
    T, N = len(data["t"]), len(data["bearings_deg"])
    for key, shape in (("x", (T, N)), ("std", (T, N)), ("valid", (T,)), ("level", (T,))):
        if key in data and data[key].shape != shape:
            raise ConfigError(f"shape {data[key].shape}", file=path, key=key, expected=f"shape {shape}")
    if T == 0:
        raise ConfigError("no frames", file=path, key="t", expected="at least one frame")
    return data


def truth_tracks(truth: Truth) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[float | None]]:
    """The ``truth`` and ``emerge`` arguments of `spacetime_image` from a drive's truth.json: each
    person's bearing while hidden (NaN while in line of sight: a person in plain view has no place
    in the hidden scene's image; moving_approach's standing person was drawn along bearing 0)."""
    tracks, emerge = [], []
    for person in truth.people:
        rows = person.get("rows", [])
        bearing = np.array([np.nan if r.get("los", False) else r["bearing"] for r in rows], np.float64)
        tracks.append((np.array([r["t"] for r in rows], np.float64), bearing))
        emerge.append(person.get("t_emerge"))
    return tracks, emerge


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profiles", type=Path, help="profiles .npz (t, bearings_deg, x[, std, valid, level])")
    parser.add_argument("out", type=Path, help="PNG to write")
    parser.add_argument("--z", action="store_true", help="draw x / std (needs std) instead of x")
    parser.add_argument("--scale", type=float, default=None, help="colour range +-SCALE (default: 99th pct)")
    parser.add_argument("--truth", type=Path, default=None, help="truth.json of a simulated drive: true bearings")
    parser.add_argument("--title", default="", help="title line")


def run(args: argparse.Namespace) -> int:
    from vehicle_nlos.drive import load_truth

    data = load_profiles(args.profiles)
    x = data["x"].astype(np.float64)
    label = "x (grey levels / rad)"
    if args.z:
        if "std" not in data:
            raise ConfigError("--z needs the standard deviations", file=args.profiles, key="std")
        with np.errstate(invalid="ignore", divide="ignore"):
            x = x / data["std"]
        label = "x / std"
    if "valid" in data:
        x[~data["valid"].astype(bool)] = np.nan
    truth, emerge = truth_tracks(load_truth(args.truth)) if args.truth is not None else ([], [])
    if args.scale is not None and not args.scale > 0:
        raise ConfigError(f"--scale {args.scale}", expected="a positive number")
    out = write_spacetime_png(args.out, data["t"], data["bearings_deg"], x, scale=args.scale, label=label,
                              title=args.title, truth=truth, emerge=emerge, level=data.get("level"))
    print(out)
    return 0
