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


def _table(value: Any, width: int, file: Path, key: str) -> tuple[tuple[float, ...], ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError("malformed value", file=file, key=key, expected=f"a list of [{width} numbers]")
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, list) or len(row) != width:
            raise ConfigError(f"malformed row {row!r}", file=file, key=f"{key}[{i}]", expected=f"{width} numbers")
        rows.append(tuple(_number(v, file, f"{key}[{i}]") for v in row))
    return tuple(rows)


def _section(doc: dict, key: str, cls: type, file: Path, special: dict[str, Any] | None = None) -> Any:
    """Build dataclass ``cls`` from mapping ``doc[key]``: numeric fields, plus ``special`` converters."""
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
            raise ConfigError(f"unknown key {k!r}", file=file, key=str(k), expected="one of " + ", ".join(sorted(known)))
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
    if camera.width % 8 or camera.height % 8 or camera.width < 16 or camera.height < 16:
        raise ConfigError("unsupported image size", file=file, key="camera.width/height",
                          expected="multiples of 8, at least 16")
    vehicle = _section(doc, "vehicle", VehiclePath, file,
                       special={"speed": lambda v, k: _table(v, 2, file, k)})
    if vehicle.x <= 0:
        raise ConfigError("the vehicle must drive on the X > 0 side", file=file, key="vehicle.x", expected="> 0")
    vibration = _section(doc, "vibration", Vibration, file)
    lighting = _section(doc, "lighting", Lighting, file)
    if lighting.wall_height < 3.0:
        raise ConfigError("wall too low", file=file, key="lighting.wall_height", expected=">= 3 m (taller than people and camera)")
    floor = _section(doc, "floor", FloorSpec, file,
                     special={"extent": lambda v, k: _table([v], 4, file, k)[0]})
    clouds = doc.get("clouds", {}) or {}
    if not isinstance(clouds, dict) or set(clouds) - {"amplitude", "period_s"}:
        raise ConfigError("malformed section", file=file, key="clouds", expected="{amplitude, period_s}")
    people_raw = doc.get("people", []) or []
    if not isinstance(people_raw, list):
        raise ConfigError("malformed section", file=file, key="people", expected="a list of people")
    people = []
    for i, raw in enumerate(people_raw):
        person = _section({f"people[{i}]": raw}, f"people[{i}]", PersonSpec, file,
                          special={"path": lambda v, k, i=i: _table(v, 3, file, f"people[{i}].path")})
        if not person.path:
            raise ConfigError("missing path", file=file, key=f"people[{i}].path", expected="[[t, x, y], ...]")
        if any(b[0] <= a[0] for a, b in zip(person.path, person.path[1:])):
            raise ConfigError("path times must increase", file=file, key=f"people[{i}].path")
        if any(y <= person.radius for _, _, y in person.path):
            raise ConfigError("people must stay in Y > radius (hidden street or crossing)", file=file,
                              key=f"people[{i}].path", expected=f"every y > {person.radius}")
        people.append(person)
    scene = Scene(lighting=lighting, floor=floor, people=tuple(people),
                  clouds=_number(clouds.get("amplitude", 0.0), file, "clouds.amplitude"),
                  cloud_period_s=_number(clouds.get("period_s", 6.0), file, "clouds.period_s", positive=True))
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
    _ranges(file, [
        ("fps", MIN_FPS <= fps <= MAX_FPS, f"{MIN_FPS:g} to {MAX_FPS:g} frames/s, as a drive may have"),
        ("camera.hfov_deg", 0 < camera.hfov_deg < 180, "0 < deg < 180"),
        ("camera.mount_height", camera.mount_height > 0, "> 0 m"),
        ("floor.texel", floor.texel > 0, "> 0 m"),
        ("floor.extent", floor.extent[0] < floor.extent[1] and floor.extent[2] < floor.extent[3],
         "[X0, X1, Y0, Y1] with X0 < X1 and Y0 < Y1"),
        ("clouds.amplitude", scene.clouds >= 0, ">= 0"),
        *[(f"people[{i}].{k}", getattr(person, k) > 0, "> 0 m") for i, person in enumerate(people)
          for k in ("radius", "height")],
        ("sensor.full_well", sensor.full_well > 0, "> 0 electrons"),
        ("sensor.gamma", sensor.gamma > 0, "> 0"),
        ("sensor.read_noise", sensor.read_noise >= 0, ">= 0 electrons"),
        ("sensor.drift_period_s", sensor.drift_period_s > 0, "> 0 s"),
        ("codec.crf", 0 <= codec.crf <= 51, "0..51"),
        ("codec.preset", codec.preset in X264_PRESETS, " or ".join(X264_PRESETS)),
        ("calibration_error.angle_deg", calib.angle_deg >= 0, ">= 0 deg"),
        ("calibration_error.height", calib.height >= 0, ">= 0 m"),
    ])
    return Scenario(name=name, expect=expect, description=str(doc.get("description", "")), side=side,
                    seed=int(_number(doc.get("seed", 1), file, "seed", integer=True)),
                    duration_s=_number(doc.get("duration_s", 10.0), file, "duration_s", positive=True),
                    fps=fps,
                    camera=camera, vehicle=vehicle, vibration=vibration, scene=scene, sensor=sensor,
                    codec=codec, calibration_error=calib, source=file)
