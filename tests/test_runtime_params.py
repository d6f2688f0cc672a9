"""Declared parameters: validation at construction, errors naming node/parameter/file; parameter files."""

from __future__ import annotations

import pytest
from graph_nodes import Idle

from vehicle_nlos.errors import ParameterError
from vehicle_nlos.runtime import Param, load_param_file
from vehicle_nlos.runtime.params import params_for


def test_defaults_and_given_values_are_validated_and_typed():
    node = Idle("idle", params={"gain": 2, "count": "7", "mode": "fixed", "H": [2, 0, 0, 0, 2, 0, 0, 0, 1],
                                "enabled": "false"})
    assert node.param("gain") == 2.0 and isinstance(node.param("gain"), float)  # int accepted for float
    assert node.param("count") == 7  # text (launch value, := override) parsed by declared type
    assert node.param("mode") == "fixed"
    assert node.param("enabled") is False
    assert node.param("H") == [2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 1.0]
    assert all(isinstance(v, float) for v in node.param("H"))
    assert node.param("label") == "x"


def test_string_parameter_keeps_numeric_looking_text():
    assert Idle(params={"label": "0042"}).param("label") == "0042"


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("gain", 11.0, "a number in [0, 10]"),
    ("gain", -0.1, "a number in [0, 10]"),
    ("gain", True, "a number in [0, 10]"),
    ("gain", "fast", "a number in [0, 10]"),
    ("count", 1.5, "an int in [0, inf]"),
    ("count", -1, "an int in [0, inf]"),
    ("mode", "manual", "one of 'auto', 'fixed'"),
    ("enabled", 1, "a bool"),
    ("H", [1.0, 0.0], "a list of 9 items"),
    ("H", 3.0, "a list of 9 items"),
    ("H", [1, 0, 0, 0, 1, 0, 0, 0, "x"], "a list of 9 items"),
    ("label", 3, "a string"),
])
def test_bad_values_name_node_parameter_file_and_expectation(key, value, expected):
    with pytest.raises(ParameterError) as err:
        Idle("cam_idle", namespace="front", params={key: value}, param_sources={key: "params/front.yaml"})
    text = str(err.value)
    assert "params/front.yaml" in text and f"'{key}'" in text and "/front/cam_idle" in text
    assert f"(expected {expected})" in text
    assert err.value.file == "params/front.yaml" and err.value.key == key


def test_unknown_parameter_lists_the_declared_ones():
    with pytest.raises(ParameterError) as err:
        Idle("idle", params={"gian": 1.0}, param_sources={"gian": "x.launch.yaml"})
    assert "has no parameter 'gian'" in str(err.value) and "x.launch.yaml" in str(err.value)
    assert "gain" in err.value.expected and "mode" in err.value.expected


def test_reading_an_undeclared_parameter_is_an_error():
    with pytest.raises(ParameterError, match="no parameter 'nope'"):
        Idle().param("nope")


def test_param_declaration_errors():
    with pytest.raises(TypeError, match="needs an explicit type"):
        Param(None, "needs a type")
    with pytest.raises(ValueError, match="got 5"):
        Param(5, "default outside its range", min=10)
    assert Param(None, "optional path", type=str).coerce(None) is None
    assert Param((1, 2), "tuple default is a list").type is list


def test_param_file_node_keys_and_precedence(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("""
/**:
  ros__parameters: {gain: 1.0, count: 1}
idle:
  ros__parameters: {gain: 2.0, nested: {a: 1, b: [1, 2]}}
/front/idle:
  ros__parameters: {gain: 3.0}
/front/*:
  ros__parameters: {count: 5}
""")
    loaded = load_param_file(f)
    assert params_for(loaded, "/front/idle", f) == {"gain": 3.0, "count": 5, "nested.a": 1, "nested.b": [1, 2]}
    assert params_for(loaded, "/idle", f) == {"gain": 2.0, "count": 1, "nested.a": 1, "nested.b": [1, 2]}
    assert params_for(loaded, "/rear/other", f) == {"gain": 1.0, "count": 1}
    assert params_for(loaded, "/front/deep/x", f) == {"gain": 1.0, "count": 1}  # '*' is one token


def test_namespaces_may_nest_node_entries_as_rcl_reads_them(tmp_path):
    """front: {idle: {ros__parameters: ...}} is /front/idle's entry (it was refused)."""
    f = tmp_path / "p.yaml"
    f.write_text("/front:\n  idle:\n    ros__parameters: {gain: 3.0}\n  deep:\n    x:\n      ros__parameters: {count: 2}\n")
    loaded = load_param_file(f)
    assert params_for(loaded, "/front/idle", f) == {"gain": 3.0}
    assert params_for(loaded, "/front/deep/x", f) == {"count": 2} and params_for(loaded, "/idle", f) == {}


def test_a_wildcard_entry_gives_a_node_only_what_it_declares(tmp_path):
    """As in ROS 2, a '/**' or '/ns/*' entry shared by several kinds of node gives each node the
    parameters it declares (a shared use_sim_time once failed every node without it); an entry
    naming the node still refuses a key it does not declare (a typo)."""
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters: {use_sim_time: true, gain: 4.0}\n"
                 "/front/*:\n  ros__parameters: {qos_depth: 3, count: 2}\n"
                 "idle:\n  ros__parameters: {gian: 1.0}\n")
    loaded = load_param_file(f)
    declared = Idle.PARAMS
    assert params_for(loaded, "/front/other", f, declared) == {"gain": 4.0, "count": 2}
    given = params_for(loaded, "/idle", f, declared)
    assert given == {"gain": 4.0, "gian": 1.0}
    with pytest.raises(ParameterError, match="gian"):
        Idle("idle", params=given)


@pytest.mark.parametrize(("text", "message"), [
    ("idle: [1, 2", "not valid YAML"),
    ("- a\n- b\n", "mapping of node names"),
    ("idle:\n  gain: 1.0\n", "exactly 'ros__parameters'"),
    ("idle:\n  ros__parameters: [1, 2]\n", "'ros__parameters' must be a mapping"),
    ("'bad name!':\n  ros__parameters: {a: 1}\n", "bad node name"),
    ("idle:\n  ros__parameters: {a: [{x: 1}]}\n", "scalars only"),
    # two files run together: the first block was lost without a word (rcl merges them)
    ("idle:\n  ros__parameters: {gain: 1.0}\nidle:\n  ros__parameters: {count: 2}\n",
     "key 'idle' twice at line 3"),
])
def test_malformed_param_files_are_one_clear_error(tmp_path, text, message):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ParameterError, match=message) as err:
        load_param_file(f)
    assert str(f) in str(err.value)


def test_an_integer_list_takes_integers_only_as_an_integer_does():
    """stabilizer.grid [8, 6] took [8.5, 6] (printed so, and the node truncated it to 8) while an int scalar
    refuses 720.0; a list declared with a float anywhere is a float list."""
    grid = Param([8, 6], "cells", type=list, length=2)
    assert grid.coerce([9, 7]) == [9, 7]
    for bad in ([8.5, 6], [8.0, 6]):
        with pytest.raises(ValueError, match="got float"):
            grid.coerce(bad)
    assert Param([0, 1.5], "mixed", type=list).coerce([1, 2]) == [1.0, 2.0]


def test_missing_param_file(tmp_path):
    with pytest.raises(ParameterError, match="not found"):
        load_param_file(tmp_path / "nope.yaml")


def test_exponent_floats_are_numbers_as_in_ros2(tmp_path):
    """YAML 1.2 (ROS 2) reads 1e-3 as a double; PyYAML's YAML 1.1 read it as the string '1e-3',
    which failed as 'got str' in parameter files, launch values and := overrides alike."""
    path = tmp_path / "p.yaml"
    path.write_text("idle:\n  ros__parameters:\n    gain: 5e-1\n    H: [2E+0, 0, 0, 0, 2e0, 0, 0, 0, 1]\n"
                    "    label: 1e\n")
    given = load_param_file(path)["idle"]
    node = Idle("idle", params=given)
    assert node.param("gain") == 0.5 and node.param("H")[:5] == [2.0, 0.0, 0.0, 0.0, 2.0]
    assert node.param("label") == "1e"  # not a number: still text
    assert Idle(params={"gain": "1e-1"}).param("gain") == 0.1  # a launch value or --param gain:=1e-1


def test_an_unusable_first_homography_names_its_file_and_key():
    """A singular (or non-finite, or short) stabilizer.image_to_ground is refused when the node
    starts, naming the parameter file, not raised as a GeometryError from the tracker process."""
    from vehicle_nlos.runtime import DeterministicExecutor
    from vehicle_nlos.runtime.registry import resolve

    stabilizer = resolve("vehicle_nlos", "stabilizer")
    for H, why in (([1, 2, 3, 2, 4, 6, 0, 0, 1], "singular"), ([1e300, 0, 0, 0, 1, 0, 0, 0, 1], "singular"),
                   ([1, 0, 0], "3 numbers")):
        ex = DeterministicExecutor()
        ex.add_node(stabilizer(params={"image_to_ground": H, "tracker_process": False},
                               param_sources={"image_to_ground": "params/cal.yaml"}))
        with pytest.raises(ParameterError) as err:
            ex.start()
        assert err.value.file == "params/cal.yaml" and err.value.key == "image_to_ground" and why in str(err.value)
