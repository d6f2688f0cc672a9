"""Scenario files (YAML): everything a simulated drive depends on, with defaults.

```yaml
name: parked_approach          # default: the file's stem
expect: approach               # approach (a person emerges: must warn) | negative (must not)
description: one line
seed: 1
duration_s: 10.0
fps: 30.0
side: left                     # the corner's side of the road; right: the mirror image (see below)
camera:    {width: 640, height: 360, hfov_deg: 70, mount_height: 1.3, yaw_deg: 30, pitch_deg: 14, roll_deg: 0}
vehicle:   {x: 2.5, y0: -5.0, speed: [[0, 0.0]]}         # [t, v] knots, v linear between
vibration: {angle_deg: 0.02, height: 0.0005, speed_gain: 0.3}
lighting:  {sky: 1.0, horizon: 0.2, skyline_deg: 12, wall: 0.3, wall_height: 12}
floor:     {albedo: 0.25, contrast: 0.12, grain: 0.06, sidewalk_width: 2.0, sidewalk_albedo: 0.3,
            joint_spacing: 0.5, lane_line_x: 0, texel: 0.01, extent: [-12, 12, -24, 16]}
clouds:    {amplitude: 0.0, period_s: 6.0}
people:    [{path: [[0, -9.8, 1.3], [10, 4.2, 1.3]], radius: 0.22, height: 1.7, radiance: 0.1}]
sensor:    {full_well: 7000, read_noise: 5, exposure: 1.0, gamma: 2.2, exposure_drift: 0, drift_period_s: 4}
codec:     {name: h264, crf: 20, preset: medium}                 # or {name: ffv1} (lossless)
calibration_error: {angle_deg: 0.15, height: 0.02}               # error of drive.yaml's homography
```

Every section and key is optional (a person's ``path`` excepted); an unknown key, a value of
the wrong kind or one the renderer cannot use is a `ConfigError` naming the file and the key.
Every number has a physically sensible range (`RANGES`, and the columns of the ``speed`` and
``path`` tables): a negative mount height, a negative cloud amplitude or a reversed gamma is
refused with the range it should be in, instead of rendering something else without a word.

``side: right`` renders the mirror image of the same scene: a corner on the right of
the road, the camera yawed right toward it. Every frame is the left-hand frame flipped
left to right, and every homography (the truth's and drive.yaml's) maps a pixel of the
flipped frame to the same corner-frame point as before, so it holds the reflection
(a negative determinant), as drive-format.md says a right-hand corner's does; the
people's positions and bearings in the corner frame are unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vehicle_nlos import yamlio
from vehicle_nlos.drive import MAX_FPS, MIN_FPS
from vehicle_nlos.errors import ConfigError
from vehicle_nlos.sim.camera import CameraSpec, VehiclePath, Vibration
from vehicle_nlos.sim.codec import CODECS, CodecSpec
from vehicle_nlos.sim.irradiance import Lighting
from vehicle_nlos.sim.scene import PersonSpec, Scene
from vehicle_nlos.sim.sensor import SensorSpec
from vehicle_nlos.sim.texture import FloorSpec

EXPECT = ("approach", "negative")
SIDES = ("left", "right")


@dataclass(frozen=True, slots=True)
class CalibrationError:
    """Standard deviations of the pose error behind drive.yaml's first-frame homography."""

    angle_deg: float = 0.15
    height: float = 0.02


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    expect: str
    seed: int = 1
    duration_s: float = 10.0
    fps: float = 30.0
    description: str = ""
    side: str = "left"  # the corner's side of the road (right: the mirror image)
    camera: CameraSpec = field(default_factory=CameraSpec)
    vehicle: VehiclePath = field(default_factory=VehiclePath)
    vibration: Vibration = field(default_factory=Vibration)
    scene: Scene = field(default_factory=Scene)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    codec: CodecSpec = field(default_factory=CodecSpec)
    calibration_error: CalibrationError = field(default_factory=CalibrationError)
    source: Path | None = None

    @property
    def frames(self) -> int:
        return int(round(self.duration_s * self.fps))


@dataclass(frozen=True, slots=True)
class Span:
    """A scenario key's physically sensible range: ``lo`` to ``hi``, either end exclusive if ``open_lo`` /
    ``open_hi``, and with ``zero`` also exactly 0 (the key's "none"); ``note`` says why, in the error."""

    lo: float
    hi: float
    unit: str = ""
    open_lo: bool = False
    open_hi: bool = False
    zero: bool = False
    note: str = ""

    def __contains__(self, value: float) -> bool:
        if self.zero and value == 0:
            return True
        above = value > self.lo if self.open_lo else value >= self.lo
        below = value < self.hi if self.open_hi else value <= self.hi
        return above and below

    def expected(self) -> str:
        """The range as the error states it, e.g. ``0.1 to 3 m`` or ``0 <= value < 90 deg``."""
        unit = f" {self.unit}" if self.unit else ""
        if self.open_lo or self.open_hi:
            text = f"{_fmt(self.lo)} {'<' if self.open_lo else '<='} value {'<' if self.open_hi else '<='} " \
                   f"{_fmt(self.hi)}{unit}"
        else:
            text = f"{_fmt(self.lo)} to {_fmt(self.hi)}{unit}"
        if self.zero:
            text = f"0 (none) or {text}"
        return f"{text}; {self.note}" if self.note else text

    def check(self, value: float, file: Path, key: str) -> None:
        """Raise the `ConfigError` naming ``file``, ``key`` and the range if ``value`` is outside it."""
        if value not in self:
            raise ConfigError(f"value {value!r} out of range", file=file, key=key, expected=self.expected())


def _fmt(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


RADIANCE = Span(0.0, 10.0, note="relative radiance, the sky ~1")
TIME_SCALE = Span(0.5, 600.0, "s")
# Every numeric key of a section, by "section.key" ("people.radius" for every person's): what a real street,
# camera and vehicle can have. Each committed scenario is well inside; the tests check that every numeric
# field of a section has an entry here and that the defaults are inside.
RANGES: dict[str, Span] = {
    "camera.width": Span(16, 4096, "px"),
    "camera.height": Span(16, 4096, "px"),
    "camera.hfov_deg": Span(1.0, 170.0, "deg", note="a pinhole lens"),
    "camera.mount_height": Span(0.1, 3.0, "m", note="on a vehicle, below the lowest wall"),
    "camera.yaw_deg": Span(0.0, 90.0, "deg", note="left, toward the corner; a right-hand corner is side: right"),
    "camera.pitch_deg": Span(0.0, 90.0, "deg", note="down; 0 = level"),
    "camera.roll_deg": Span(-45.0, 45.0, "deg"),
    "vehicle.x": Span(0.0, 20.0, "m", open_lo=True, note="the vehicle drives on the X > 0 side"),
    "vehicle.y0": Span(-100.0, 0.0, "m", note="the start, before the corner's line Y = 0"),
    "vibration.angle_deg": Span(0.0, 5.0, "deg"),
    "vibration.height": Span(0.0, 0.05, "m"),
    "vibration.speed_gain": Span(0.0, 5.0, "per m/s"),
    "lighting.sky": RADIANCE,
    "lighting.horizon": RADIANCE,
    "lighting.skyline_deg": Span(0.0, 90.0, "deg", open_hi=True),
    "lighting.wall": RADIANCE,
    "lighting.wall_height": Span(3.0, 300.0, "m", note="taller than people and camera"),
    "floor.albedo": Span(0.0, 1.0),
    "floor.contrast": Span(0.0, 1.0, note="relative std"),
    "floor.grain": Span(0.0, 1.0, note="relative std"),
    "floor.sidewalk_width": Span(0.0, 10.0, "m"),
    "floor.sidewalk_albedo": Span(0.0, 1.0),
    "floor.joint_spacing": Span(0.05, 5.0, "m", zero=True),
    "floor.lane_line_x": Span(0.0, 50.0, "m", note="0 = none; a line on the vehicle's side, X > 0"),
    "floor.texel": Span(0.002, 0.1, "m"),
    "people.radius": Span(0.05, 1.0, "m"),
    "people.height": Span(0.3, 2.5, "m"),
    "people.radiance": RADIANCE,
    "sensor.full_well": Span(100.0, 1e6, "electrons"),
    "sensor.read_noise": Span(0.0, 1000.0, "electrons"),
    "sensor.exposure": Span(0.0, 100.0, open_lo=True, note="linear signal per unit radiance"),
    "sensor.gamma": Span(1.0, 3.0, note="the encoding is v ** (1/gamma)"),
    "sensor.exposure_drift": Span(0.0, 0.5, note="relative rms"),
    "sensor.drift_period_s": TIME_SCALE,
    "codec.crf": Span(0, 51),
    "calibration_error.angle_deg": Span(0.0, 5.0, "deg"),
    "calibration_error.height": Span(0.0, 0.5, "m"),
    "clouds.amplitude": Span(0.0, 0.5, note="relative rms change of the illumination"),
    "clouds.period_s": TIME_SCALE,
    "seed": Span(0, 2 ** 63 - 1),
    "duration_s": Span(0.0, 3600.0, "s", open_lo=True),
}
# the columns of the tables, in order
SPEED_COLUMNS: tuple[tuple[str, Span], ...] = (("t", Span(0.0, 3600.0, "s")),
                                               ("v", Span(0.0, 20.0, "m/s", note="forward")))
PATH_COLUMNS: tuple[tuple[str, Span], ...] = (("t", Span(0.0, 3600.0, "s")), ("x", Span(-100.0, 100.0, "m")),
                                              ("y", Span(-100.0, 100.0, "m")))
EXTENT = Span(-200.0, 200.0, "m")
MAX_TEXELS = 5e7        # texels of the floor's finest level (float32, plus the pyramid and temporaries)
MAX_WALK_SPEED = 10.0   # m/s between a person's waypoints (a sprint)


def _number(value: Any, file: Path, key: str, *, integer: bool = False, positive: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (not integer or isinstance(value, int)) \
        and math.isfinite(value)
    if ok and positive and value <= 0:
        ok = False
    if not ok:
        kind = "integer" if integer else "number"
        raise ConfigError(f"malformed value {value!r}", file=file, key=key,
                          expected=f"a positive {kind}" if positive else f"a {kind}")
    return int(value) if integer else float(value)


X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow",
                "placebo")


def _ranges(file: Path, checks: list[tuple[str, bool, str]]) -> None:
    """The first ``(key, ok, expected)`` not ok, as the one error (a zero texel was a ZeroDivisionError)."""
    for key, ok, expected in checks:
        if not ok:
            raise ConfigError("value out of range", file=file, key=key, expected=expected)


def _table(value: Any, width: int, file: Path, key: str,
           columns: tuple[tuple[str, Span], ...] = ()) -> tuple[tuple[float, ...], ...]:
    """Rows of ``width`` numbers; with ``columns`` (name, range), each value in its column's range."""
    if not isinstance(value, list) or not value:
        raise ConfigError("malformed value", file=file, key=key, expected=f"a list of [{width} numbers]")
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, list) or len(row) != width:
            raise ConfigError(f"malformed row {row!r}", file=file, key=f"{key}[{i}]", expected=f"{width} numbers")
        rows.append(tuple(_number(v, file, f"{key}[{i}]") for v in row))
        for (name, span), v in zip(columns, rows[-1]):
            if v not in span:
                raise ConfigError(f"{name} = {v!r} out of range", file=file, key=f"{key}[{i}]",
                                  expected=f"{name} {span.expected()}")
    return tuple(rows)


def _section(doc: dict, key: str, cls: type, file: Path, special: dict[str, Any] | None = None,
             ranges: str | None = None) -> Any:
    """Build dataclass ``cls`` from mapping ``doc[key]``: numeric fields, plus ``special`` converters.

    A numeric field is checked against ``RANGES["<ranges>.<field>"]`` (``ranges`` defaults to ``key``;
    the people's sections share ``people``)."""
    raw = doc.get(key, {})
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError("malformed section", file=file, key=key, expected="a mapping")
    special = special or {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for k, v in raw.items():
        name = str(k)
        if name not in fields or name == "freqs":
            raise ConfigError(f"unknown key {k!r}", file=file, key=f"{key}.{k}",
                              expected="one of " + ", ".join(sorted(set(fields) - {"freqs"})))
        if name in special:
            kwargs[name] = special[name](v, f"{key}.{k}")
        else:
            default = fields[name].default
            if isinstance(default, str):
                if not isinstance(v, str):
                    raise ConfigError(f"malformed value {v!r}", file=file, key=f"{key}.{k}", expected="a string")
                kwargs[name] = v
            else:
                kwargs[name] = _number(v, file, f"{key}.{k}", integer=isinstance(default, int) and
                                       not isinstance(default, bool))
                span = RANGES.get(f"{ranges or key}.{name}")
                if span is not None:
                    span.check(kwargs[name], file, f"{key}.{k}")
    missing = [f.name for f in fields.values() if f.init and f.name not in kwargs
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError("missing required key", file=file, key=f"{key}.{missing[0]}")
    return cls(**kwargs)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file."""
    file = Path(path)
    try:
        doc = yamlio.safe_load(file.read_text(encoding="utf-8"), unique_keys=True)
    except FileNotFoundError:
        raise ConfigError("no such scenario file", file=file) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read it: {exc}", file=file) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML: {yamlio.where(exc)}", file=file) from None
    if not isinstance(doc, dict):
        raise ConfigError("top level is not a mapping", file=file, expected="a scenario mapping")
    known = {"name", "expect", "description", "seed", "duration_s", "fps", "side", "camera", "vehicle", "vibration",
             "lighting", "floor", "clouds", "people", "sensor", "codec", "calibration_error"}
    for k in doc:
        if k not in known:
            raise ConfigError(f"unknown key {k!r}", file=file, key=str(k),
                              expected="one of " + ", ".join(sorted(known)))
    expect = doc.get("expect")
    if expect not in EXPECT:
        raise ConfigError(f"malformed value {expect!r}", file=file, key="expect", expected=" or ".join(EXPECT))
    side = doc.get("side", "left")
    if side not in SIDES:
        raise ConfigError(f"malformed value {side!r}", file=file, key="side", expected=" or ".join(SIDES))
    name = doc.get("name", file.stem)
    if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
        raise ConfigError(f"malformed value {name!r}", file=file, key="name", expected="a file-name-safe string")

    camera = _section(doc, "camera", CameraSpec, file)
    if camera.width % 8 or camera.height % 8:
        raise ConfigError("unsupported image size", file=file, key="camera.width/height",
                          expected="multiples of 8, at least 16")
    vehicle = _section(doc, "vehicle", VehiclePath, file,
                       special={"speed": lambda v, k: _table(v, 2, file, k, SPEED_COLUMNS)})
    if any(b[0] <= a[0] for a, b in zip(vehicle.speed, vehicle.speed[1:])):
        raise ConfigError("speed times must increase", file=file, key="vehicle.speed", expected="[[t, v], ...]")
    vibration = _section(doc, "vibration", Vibration, file)
    lighting = _section(doc, "lighting", Lighting, file)
    floor = _section(doc, "floor", FloorSpec, file,
                     special={"extent": lambda v, k: _table([v], 4, file, k)[0]})
    x0, x1, y0, y1 = floor.extent
    if not all(v in EXTENT for v in floor.extent) or not (x0 < 0 < x1 and y0 < 0 < y1):
        # the background grid and the paving under the building are laid out from the corner
        raise ConfigError(f"extent {list(floor.extent)!r} out of range", file=file, key="floor.extent",
                          expected=f"[X0, X1, Y0, Y1] with X0 < 0 < X1 and Y0 < 0 < Y1 (the corner inside), "
                                   f"each {EXTENT.expected()}")
    if (x1 - x0) * (y1 - y0) / floor.texel ** 2 > MAX_TEXELS:
        raise ConfigError("floor texture too large", file=file, key="floor.texel",
                          expected=f"at most {MAX_TEXELS:.0e} texels over floor.extent: a coarser texel or a "
                                   "smaller extent")
    if floor.lane_line_x >= x1:
        raise ConfigError("lane line outside the floor", file=file, key="floor.lane_line_x",
                          expected=f"0 (none) or 0 < value < {x1:g} m (floor.extent's X1)")
    clouds_raw = doc.get("clouds", {}) or {}
    if not isinstance(clouds_raw, dict) or set(clouds_raw) - {"amplitude", "period_s"}:
        raise ConfigError("malformed section", file=file, key="clouds", expected="{amplitude, period_s}")
    clouds = {k: _number(clouds_raw.get(k, default), file, f"clouds.{k}")
              for k, default in (("amplitude", 0.0), ("period_s", 6.0))}
    for k, v in clouds.items():
        RANGES[f"clouds.{k}"].check(v, file, f"clouds.{k}")
    people_raw = doc.get("people", []) or []
    if not isinstance(people_raw, list):
        raise ConfigError("malformed section", file=file, key="people", expected="a list of people")
    people = []
    for i, raw in enumerate(people_raw):
        key = f"people[{i}].path"
        person = _section({f"people[{i}]": raw}, f"people[{i}]", PersonSpec, file, ranges="people",
                          special={"path": lambda v, k, key=key: _table(v, 3, file, key, PATH_COLUMNS)})
        if not person.path:
            raise ConfigError("missing path", file=file, key=key, expected="[[t, x, y], ...]")
        if any(b[0] <= a[0] for a, b in zip(person.path, person.path[1:])):
            raise ConfigError("path times must increase", file=file, key=key)
        if any(y <= person.radius for _, _, y in person.path):
            raise ConfigError("people must stay in Y > radius (hidden street or crossing)", file=file,
                              key=key, expected=f"every y > {person.radius}")
        for a, b in zip(person.path, person.path[1:]):
            speed = math.hypot(b[1] - a[1], b[2] - a[2]) / (b[0] - a[0])
            if speed > MAX_WALK_SPEED:
                raise ConfigError(f"{speed:.3g} m/s from t = {a[0]:g} to {b[0]:g} s", file=file, key=key,
                                  expected=f"at most {MAX_WALK_SPEED:g} m/s between waypoints")
        people.append(person)
    scene = Scene(lighting=lighting, floor=floor, people=tuple(people), clouds=clouds["amplitude"],
                  cloud_period_s=clouds["period_s"])
    sensor = _section(doc, "sensor", SensorSpec, file)
    codec = _section(doc, "codec", CodecSpec, file)
    if codec.name not in CODECS:
        raise ConfigError(f"unknown codec {codec.name!r}", file=file, key="codec.name", expected=" or ".join(CODECS))
    if codec.name == "h264" and camera.width % 64:
        # libx264's SIMD chroma copy reads past the end of 4:2:0 chroma rows whose width is not a
        # multiple of 32: uninitialised memory gets in and the bytes are no longer repeatable
        raise ConfigError(f"width {camera.width} with H.264", file=file, key="camera.width",
                          expected="a multiple of 64 for H.264 (or codec ffv1)")
    calib = _section(doc, "calibration_error", CalibrationError, file)
    fps = _number(doc.get("fps", 30.0), file, "fps", positive=True)
    seed = int(_number(doc.get("seed", 1), file, "seed", integer=True))
    duration_s = _number(doc.get("duration_s", 10.0), file, "duration_s")
    RANGES["seed"].check(seed, file, "seed")
    RANGES["duration_s"].check(duration_s, file, "duration_s")
    _ranges(file, [
        ("fps", MIN_FPS <= fps <= MAX_FPS, f"{MIN_FPS:g} to {MAX_FPS:g} frames/s, as a drive may have"),
        # a drive without frames wrote no video and failed on renaming it
        ("duration_s", round(duration_s * fps) >= 1, f"at least one frame: >= {1 / fps:.3g} s at {fps:g} frames/s"),
        ("codec.preset", codec.preset in X264_PRESETS, " or ".join(X264_PRESETS)),
    ])
    return Scenario(name=name, expect=expect, description=str(doc.get("description", "")), side=side,
                    seed=seed, duration_s=duration_s, fps=fps,
                    camera=camera, vehicle=vehicle, vibration=vibration, scene=scene, sensor=sensor,
                    codec=codec, calibration_error=calib, source=file)
