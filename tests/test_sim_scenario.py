"""Scenario files: every number has a physically sensible range, refused with the file, the key and the range.

A value outside what a street, a camera or a vehicle can have (a negative mount height, a negative cloud
amplitude that silently meant none, a reversed gamma) used to render something else without a word, or
fail deep in numpy / the muxer with a traceback (a negative seed, a drive shorter than one frame).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from vehicle_nlos.cli import main
from vehicle_nlos.errors import ConfigError
from vehicle_nlos.sim.camera import CameraSpec, VehiclePath, Vibration
from vehicle_nlos.sim.codec import CodecSpec
from vehicle_nlos.sim.irradiance import Lighting
from vehicle_nlos.sim.scenario import RANGES, CalibrationError, Scenario, Span, load_scenario
from vehicle_nlos.sim.scene import PersonSpec, Scene
from vehicle_nlos.sim.sensor import SensorSpec
from vehicle_nlos.sim.texture import FloorSpec

SCENARIOS = sorted((Path(__file__).resolve().parents[1] / "sim_data" / "scenarios").glob("*.yaml"))
# the scenario file's sections and the dataclass each one builds
SECTIONS: dict[str, type] = {"camera": CameraSpec, "vehicle": VehiclePath, "vibration": Vibration,
                             "lighting": Lighting, "floor": FloorSpec, "people": PersonSpec, "sensor": SensorSpec,
                             "codec": CodecSpec, "calibration_error": CalibrationError}
TABLES = {"vehicle.speed", "people.path", "floor.extent", "vibration.freqs"}  # checked by column, or not a key
# keys outside the sections, with their defaults
_SCENARIO = {f.name: f.default for f in dataclasses.fields(Scenario)}
OTHER_DEFAULTS = {"clouds.amplitude": Scene().clouds, "clouds.period_s": Scene().cloud_period_s,
                  "seed": _SCENARIO["seed"], "duration_s": _SCENARIO["duration_s"]}
PERSON = "path: [[0, -5, 2], [5, 0, 2]]"


def _numeric_fields(cls: type) -> dict[str, object]:
    return {f.name: f.default for f in dataclasses.fields(cls)
            if isinstance(f.default, (int, float)) and not isinstance(f.default, bool)}


def _write(tmp_path: Path, key: str, value: object) -> tuple[Path, str]:
    """A scenario setting ``key`` (RANGES' spelling) to ``value``; also the key the error should name."""
    path = tmp_path / "scenario.yaml"
    section, _, name = key.partition(".")
    if not name:
        body, named = f"{key}: {value!r}\n", key
    elif section == "people":
        body, named = f"people: [{{{PERSON}, {name}: {value!r}}}]\n", f"people[0].{name}"
    else:
        body, named = f"{section}: {{{name}: {value!r}}}\n", key
    path.write_text("expect: negative\n" + body)
    return path, named


def _outside(span: Span) -> list[object]:
    """A value just below and one just above the range (the end itself where it is exclusive)."""
    if isinstance(span.lo, int) and isinstance(span.hi, int):
        return [span.lo - 1, span.hi + 1]
    step = 0.01 * (span.hi - span.lo)
    return [span.lo if span.open_lo else span.lo - step, span.hi if span.open_hi else span.hi + step]


def test_every_numeric_key_has_a_range_and_its_default_is_inside():
    """A numeric key added to a section without a range would again take any value: the table must name it."""
    keys = {f"{s}.{name}": default for s, cls in SECTIONS.items() for name, default in _numeric_fields(cls).items()}
    keys = {k: v for k, v in keys.items() if k not in TABLES} | OTHER_DEFAULTS
    assert set(RANGES) == set(keys)
    for key, default in keys.items():
        assert default in RANGES[key], key


@pytest.mark.parametrize("key", sorted(RANGES))
def test_a_value_outside_its_range_is_refused_naming_file_key_and_range(tmp_path, key):
    span = RANGES[key]
    for value in _outside(span):
        path, named = _write(tmp_path, key, value)
        with pytest.raises(ConfigError) as exc:
            load_scenario(path)
        assert exc.value.key == named, (value, str(exc.value))
        assert exc.value.expected == span.expected()
        assert str(path) in str(exc.value) and repr(value) in str(exc.value)


@pytest.mark.parametrize("text, key, expected", [
    ("vehicle: {speed: [[-1, 1.0]]}", "vehicle.speed[0]", "t 0 to 3600 s"),
    ("vehicle: {speed: [[0, 1.0], [2, -1.5]]}", "vehicle.speed[1]", "v 0 to 20 m/s; forward"),
    ("vehicle: {speed: [[0, 40.0]]}", "vehicle.speed[0]", "v 0 to 20"),
    ("vehicle: {speed: [[2, 1.0], [1, 0.0]]}", "vehicle.speed", "[[t, v], ...]"),
    ("people: [{path: [[-1, -5, 2], [5, 0, 2]]}]", "people[0].path[0]", "t 0 to 3600 s"),
    ("people: [{path: [[0, -500, 2], [5, 0, 2]]}]", "people[0].path[0]", "x -100 to 100 m"),
    ("people: [{path: [[0, -5, 2], [5, 0, 200]]}]", "people[0].path[1]", "y -100 to 100 m"),
    ("people: [{path: [[0, -50, 2], [2, 0, 2]]}]", "people[0].path", "at most 10 m/s between waypoints"),
    ("floor: {extent: [1, 12, -24, 16]}", "floor.extent", "the corner inside"),
    ("floor: {extent: [-12, 12, -24, -1]}", "floor.extent", "the corner inside"),
    ("floor: {extent: [-500, 12, -24, 16]}", "floor.extent", "each -200 to 200 m"),
    ("floor: {texel: 0.002}", "floor.texel", "at most 5e+07 texels"),  # the default extent at 2 mm: 2.4e8
    ("floor: {lane_line_x: 20.0}", "floor.lane_line_x", "0 < value < 12 m"),  # beyond the floor: never drawn
    ("seed: -1", "seed", "0 to 9223372036854775807"),  # was numpy's ValueError
    ("duration_s: 0.01", "duration_s", "at least one frame"),  # no frames: was a FileNotFoundError
])
def test_tables_extent_and_cross_checks(tmp_path, text, key, expected):
    path = tmp_path / "scenario.yaml"
    path.write_text(f"expect: negative\n{text}\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert exc.value.key == key and expected in (exc.value.expected or ""), str(exc.value)
    assert str(path) in str(exc.value)


def test_values_at_the_ends_of_the_ranges_load(tmp_path):
    """The ranges are inclusive where they say so: a scenario at the edges is still a scenario."""
    path = tmp_path / "edges.yaml"
    path.write_text("expect: approach\nseed: 0\ncamera: {mount_height: 3.0, yaw_deg: 90, pitch_deg: 0, roll_deg: -45}\n"
                    "vehicle: {x: 20, y0: -100, speed: [[0, 0], [3600, 20]]}\nclouds: {amplitude: 0.5, period_s: 0.5}\n"
                    "floor: {joint_spacing: 0, lane_line_x: 0, texel: 0.1}\nsensor: {gamma: 1, exposure_drift: 0.5}\n"
                    "people: [{path: [[0, -100, 1.1], [10, 0, 1.1]], radius: 1.0, height: 2.5, radiance: 0}]\n")
    sc = load_scenario(path)
    assert sc.camera.mount_height == 3.0 and sc.scene.clouds == 0.5 and sc.seed == 0


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_every_committed_scenario_is_inside_the_ranges(scenario):
    load_scenario(scenario)


def test_the_command_line_prints_one_line_with_the_range(tmp_path, capsys):
    """A gamma written the other way round (0.45 for 2.2) rendered a washed-out drive; now one line, no drive."""
    bad = tmp_path / "reversed_gamma.yaml"
    bad.write_text("expect: negative\nsensor: {gamma: 0.45}\n")
    assert main(["sim", str(bad), str(tmp_path / "out"), "--quiet", "--frames", "1"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1
    assert "reversed_gamma.yaml" in err and "sensor.gamma" in err and "1 to 3" in err
    assert not (tmp_path / "out").exists()
