"""Make a drive's ``corner.image_to_ground`` homography, and the ``calibrate`` command.

Two ways, as a user on a vehicle has them:

* **Mounting**: camera intrinsics ``K`` and its mounting (height above the
  floor, pitch down, roll, yaw) give the homography from image pixels to the
  vehicle's ground frame; the corner pixel (foot of the vertical edge) and one
  pixel on the base of the visible wall then fix the corner frame of
  ``shared/spec/drive-format.md``: origin at the corner, ``-Y`` along the wall
  base, ``+X`` toward the camera. A corner on the right-hand side comes out as
  the mirror image (negative determinant), as the spec says.
* **Four or more ground points** with known corner-frame positions (tape
  marks, paving joints): a direct homography fit (least squares over all
  points with more than four).

The vehicle ground frame: origin on the floor below the camera, ``x`` forward,
``y`` left, ``z`` up. Camera axes: ``x`` right, ``y`` down, ``z`` optical axis.
Pitch is positive nose-down, yaw positive to the left, roll positive clockwise
as seen from behind the camera.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import cv2
import numpy as np
import yaml

from vehicle_nlos.errors import ConfigError, GeometryError
from vehicle_nlos.geometry import is_singular

# Camera axes expressed in the vehicle frame for zero pitch, yaw and roll.
_CAMERA_FROM_VEHICLE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def rotation(pitch_deg: float, yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Rotation taking vehicle-frame vectors into camera coordinates."""
    p, y, r = np.radians([pitch_deg, yaw_deg, roll_deg])
    yaw = np.array([[np.cos(y), -np.sin(y), 0.0], [np.sin(y), np.cos(y), 0.0], [0.0, 0.0, 1.0]])
    # Pitching down turns the optical axis toward -z: a rotation about camera x.
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
    roll = np.array([[np.cos(r), -np.sin(r), 0.0], [np.sin(r), np.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return roll @ pitch @ _CAMERA_FROM_VEHICLE @ yaw.T


def vehicle_ground_to_image(K: np.ndarray, height_m: float, pitch_deg: float, yaw_deg: float = 0.0,
                            roll_deg: float = 0.0) -> np.ndarray:
    """Homography mapping vehicle-frame floor points (x, y, 1) to pixels."""
    if height_m <= 0:
        raise GeometryError(f"camera height must be positive, got {height_m} m")
    R = rotation(pitch_deg, yaw_deg, roll_deg)
    t = -R @ np.array([0.0, 0.0, height_m])
    return np.asarray(K, dtype=np.float64) @ np.column_stack([R[:, 0], R[:, 1], t])


def corner_camera_homography(K: np.ndarray, position_xy: tuple[float, float], height_m: float,
                             yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """image_to_ground of a pinhole camera placed directly in the corner frame (tests, benches).

    The camera stands at ``position_xy`` (corner frame, m), ``height_m`` above
    the floor, looking along +Y turned by ``yaw_deg`` toward +X (negative: toward
    the corner) and pitched down by ``pitch_deg``; no roll.
    """
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    fwd = np.array([np.sin(yaw), np.cos(yaw), 0.0]) * np.cos(pitch) + np.array([0.0, 0.0, -np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    t = -R @ np.array([position_xy[0], position_xy[1], height_m])
    H = np.linalg.inv(np.asarray(K, dtype=np.float64) @ np.column_stack([R[:, 0], R[:, 1], t]))
    return H / H[2, 2]


def from_mounting(K: np.ndarray, height_m: float, pitch_deg: float, corner_px: tuple[float, float],
                  wall_px: tuple[float, float], yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """image_to_ground from intrinsics, mounting, the corner pixel and a wall-base pixel."""
    try:
        image_to_vehicle = np.linalg.inv(vehicle_ground_to_image(K, height_m, pitch_deg, yaw_deg, roll_deg))
    except np.linalg.LinAlgError:
        raise GeometryError("the intrinsics and mounting give a singular ground homography "
                            "(is K invertible?)") from None
    rays = image_to_vehicle @ np.array([[*corner_px, 1.0], [*wall_px, 1.0]]).T
    if np.any(rays[2] <= 0):
        raise GeometryError("the corner or wall pixel is above the horizon: it does not see the floor")
    corner, wall = (rays[:2] / rays[2]).T
    along = wall - corner
    if np.linalg.norm(along) < 1e-6:
        raise GeometryError("the corner and wall pixels map to the same floor point")
    ey = -along / np.linalg.norm(along)  # +Y points away from the wall, past the corner
    ex = np.array([ey[1], -ey[0]])  # right-handed choice
    if np.dot(-corner, ex) < 0:  # the camera (vehicle origin) must be on the X > 0 side
        ex = -ex  # mirror: a corner on the right-hand side of the road
    M = np.array([[ex[0], ex[1], -ex @ corner], [ey[0], ey[1], -ey @ corner], [0.0, 0.0, 1.0]])
    H = M @ image_to_vehicle
    return H / H[2, 2]


def from_points(pixels: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """image_to_ground from >= 4 pixel / corner-frame point pairs (least squares)."""
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    ground = np.asarray(ground, dtype=np.float64).reshape(-1, 2)
    if len(pixels) < 4 or len(pixels) != len(ground):
        raise GeometryError(f"need at least 4 pixel/ground pairs, got {len(pixels)}")
    H, _ = cv2.findHomography(pixels, ground, 0)
    if H is None or abs(np.linalg.det(H)) < 1e-15:
        raise GeometryError("the points are degenerate (three or more on a line?)")
    return H / H[2, 2]


def param_file_text(H: np.ndarray, size: tuple[int, int] | None = None) -> str:
    """The text of a ROS 2 parameter file giving the stabilizer this first-frame homography, and the
    ``(width, height)`` of the frames it is for (the stabilizer refuses frames of another size)."""
    params: dict[str, list] = {"image_to_ground": [float(v) for v in np.ravel(H)]}
    if size is not None:
        params["image_size"] = [int(size[0]), int(size[1])]
    doc = {"stabilizer": {"ros__parameters": params}}
    return ("# made by vehicle-nlos calibrate: the corner's image_to_ground (row-major) and the frame size it is for\n"
            + yaml.safe_dump(doc, default_flow_style=None))


def _numbers(text: str, key: str, expected: str, count: int) -> tuple[float, ...]:
    """``text``'s ``count`` comma-separated finite numbers (a NaN or an infinity would reach
    drive.yaml as a matrix of ``.nan`` that nothing can use)."""
    try:
        values = tuple(float(s) for s in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or not all(map(math.isfinite, values)):
        raise ConfigError(f"malformed value '{text}'", key=key, expected=expected)
    return values


def _pair(text: str, name: str) -> tuple[float, float]:
    u, v = _numbers(text, f"--{name}", "U,V: two finite numbers", 2)
    return u, v


def _intrinsics(text: str) -> np.ndarray:
    """The 3x3 K of ``--K fx,fy,cx,cy`` (focal lengths positive: a zero one makes K singular)."""
    expected = "fx,fy,cx,cy: four finite numbers, fx and fy > 0"
    fx, fy, cx, cy = _numbers(text, "--K", expected, 4)
    if fx <= 0 or fy <= 0:
        raise ConfigError(f"malformed value '{text}'", key="--K", expected=expected)
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


def _check_output(path: Path, key: str) -> None:
    """Refuse an output path that cannot be written, before anything is written: a folder,
    a file standing where a folder is needed, an unwritable folder; then make its folder."""
    if path.is_dir():
        raise ConfigError("is a directory", file=path, key=key, expected="a file path")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write into {folder}", file=path, key=key, expected="a writable folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create {path.parent}: {exc.strerror or exc}", file=path, key=key) from None


def _write(path: Path, data: bytes, key: str) -> None:
    try:
        path.write_bytes(data)
    except OSError as exc:
        raise ConfigError(f"cannot write: {exc.strerror or exc}", file=path, key=key) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("drive", type=Path, help="drive.yaml to update (its camera.K and video are used)")
    p.add_argument("--K", help="intrinsics fx,fy,cx,cy (default: the drive's camera.K)")
    p.add_argument("--height", type=float, help="camera height above the floor (m)")
    p.add_argument("--pitch", type=float, help="pitch down (deg)")
    p.add_argument("--yaw", type=float, default=0.0, help="yaw left (deg)")
    p.add_argument("--roll", type=float, default=0.0, help="roll (deg)")
    p.add_argument("--corner", help="pixel U,V of the foot of the corner edge")
    p.add_argument("--wall", help="pixel U,V on the base of the visible wall")
    p.add_argument("--point", action="append", default=[], metavar="U,V,X,Y",
                   help="a pixel and its corner-frame floor position (m); give four or more "
                        "(a value starting with '-' is written --point=-1,2,3,4, as for any option)")
    p.add_argument("--overlay", type=Path, help="write the first frame with the region drawn in")
    p.add_argument("--params", type=Path, help="also write a stabilizer parameter file for launch/vehicle.launch.yaml")


def _check_in_view(pixels: list[tuple[float, float]], key: str, shape: tuple[int, ...], video: str,
                   H: np.ndarray) -> None:
    """The ``pixels`` given (with ``key``) lie in the drive's frames of ``shape``, and the observation
    region is in the first frame under ``H`` (what the replay requires): a calibration the replay would
    refuse is refused here."""
    from vehicle_nlos import geometry

    h, w = shape[:2]
    for u, v in pixels:
        if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
            raise ConfigError(f"pixel {u:g},{v:g} is outside the {w}x{h} frames of {video}", key=key,
                              expected=f"0..{w - 1}, 0..{h - 1}")
    try:
        geometry.validate_homography(H, geometry.Region(), (h, w))
    except GeometryError as exc:
        raise ConfigError(f"the calibration does not show the observation region: {exc}", key=key) from None


def run(args: argparse.Namespace) -> int:
    """Compute the homography and check every output before writing any: a bad argument or
    path never leaves drive.yaml rewritten with a parameter file or overlay missing."""
    from vehicle_nlos import drive as drive_mod

    d = drive_mod.load(args.drive)
    for name in ("height", "pitch", "yaw", "roll"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and (name != "height" or value > 0)):
            raise ConfigError(f"malformed value {value}", key=f"--{name}",
                              expected="a positive number (m)" if name == "height" else "a finite number (deg)")
    if args.point:
        rows = np.array([_numbers(p, "--point", "U,V,X,Y: four finite numbers", 4) for p in args.point])
        H = from_points(rows[:, :2], rows[:, 2:])
        pixels, key = [tuple(r) for r in rows[:, :2]], "--point"
    else:
        missing = [n for n in ("height", "pitch", "corner", "wall") if getattr(args, n) is None]
        if missing:
            raise ConfigError("mounting calibration needs --" + ", --".join(missing), key=f"--{missing[0]}")
        if args.K:
            K = _intrinsics(args.K)
        elif d.camera.K is not None:
            K = d.camera.K
        else:
            raise ConfigError("no intrinsics: give --K or camera.K in the drive", file=d.path, key="camera.K")
        pixels, key = [_pair(args.corner, "corner"), _pair(args.wall, "wall")], "--corner"
        H = from_mounting(K, args.height, args.pitch, *pixels, args.yaw, args.roll)
    if not np.all(np.isfinite(H)) or is_singular(H):
        raise GeometryError("the calibration gives no usable homography (not finite or singular)")
    from vehicle_nlos import geometry, overlay

    frame = overlay.first_frame(d)
    _check_in_view(pixels, key, frame.shape, d.video.name, H)
    if not os.access(d.path, os.W_OK):
        raise ConfigError("cannot write the drive file", file=d.path)
    if args.params:
        _check_output(args.params, "--params")
    overlay_image = None
    if args.overlay:
        if not cv2.haveImageWriter(str(args.overlay)):
            raise ConfigError("OpenCV cannot write this image type", file=args.overlay, key="--overlay",
                              expected="a name ending in .png, .jpg, .bmp, .tif, ...")
        _check_output(args.overlay, "--overlay")
        ok, buf = cv2.imencode(args.overlay.suffix, overlay.draw(frame, H, geometry.Region()))
        if not ok:
            raise ConfigError("OpenCV could not encode the overlay", file=args.overlay, key="--overlay")
        overlay_image = buf.tobytes()
    # every output is known good: write them, the drive last (a failure leaves it as it was)
    if args.params:
        _write(args.params, param_file_text(H, (frame.shape[1], frame.shape[0])).encode(), "--params")
    if overlay_image is not None:
        _write(args.overlay, overlay_image, "--overlay")
    try:
        kept = drive_mod.save_homography(d.path, H)
    except OSError as exc:
        raise ConfigError(f"cannot write: {exc.strerror or exc}", file=d.path) from None
    print(f"wrote corner.image_to_ground to {d.path}"
          + ("" if kept else " (written anew from its keys: its comments and layout are not kept)"))
    print(f"  it was {yaml.safe_dump(d.image_to_ground.tolist(), default_flow_style=True, width=10**6).strip()}")
    if args.params:
        print(f"parameter file: {args.params} "
              f"(vehicle-nlos launch launch/vehicle.launch.yaml calibration:={args.params})")
    if args.overlay:
        print(f"overlay: {args.overlay}")
    return 0
