"""Every kind of malformed launch file gives one LaunchError naming the file and what is wrong."""

from __future__ import annotations


import graph_nodes
import pytest

from vehicle_nlos.errors import ConfigError, LaunchError
from vehicle_nlos.runtime import load_launch, parse_assignments

graph_nodes.register()

NODE = "- node: {pkg: nlos_test, exec: idle}\n"

CASES = {
    "yaml syntax": ("launch:\n- node: {pkg: nlos_test, exec: idle\n", None, "not valid YAML.*line"),
    "not a mapping": ("- node: {pkg: nlos_test, exec: idle}\n", None, "mapping with the key 'launch'"),
    "empty file": ("", None, "mapping with the key 'launch'"),
    "extra top-level key": ("launch: []\nnodes: []\n", "nodes", "unknown top-level key 'nodes'"),
    "launch not a list": ("launch: {node: {pkg: a}}\n", "launch", "must be a list"),
    "action with two keys": ("launch:\n- {arg: {name: a}, let: {name: b, value: c}}\n", "launch[0]", "one key"),
    "unknown action": ("launch:\n- executable: {cmd: ls}\n", "launch[0].executable", "unknown action"),
    "unknown node key": ("launch:\n- node: {pkg: nlos_test, exec: idle, parameters: []}\n",
                         "launch[0].node.parameters", "unknown key 'parameters'"),
    "missing exec": ("launch:\n- node: {pkg: nlos_test}\n", "launch[0].node.exec", "needs 'exec'"),
    "undefined var": ("launch:\n- node: {pkg: nlos_test, exec: idle, name: $(var who)}\n", "launch[0].node.name",
                      "undefined launch variable 'who'"),
    "unset env": ("launch:\n- let: {name: x, value: $(env NLOS_SURELY_UNSET_VAR)}\n", "launch[0].let.value",
                  "'NLOS_SURELY_UNSET_VAR' is not set"),
    "code substitution": ("launch:\n- let: {name: x, value: \"$(eval '1+1')\"}\n", "launch[0].let.value",
                          "unsupported substitution.*cannot run code"),
    "command substitution": ("launch:\n- let: {name: x, value: \"$(command ls)\"}\n", "launch[0].let.value",
                             "unsupported substitution"),
    "unterminated substitution": ("launch:\n- let: {name: x, value: \"$(var x\"}\n", "launch[0].let.value",
                                  "unterminated substitution"),
    "unknown find-pkg-share": ("launch:\n- let: {name: x, value: $(find-pkg-share nope_pkg)}\n",
                               "launch[0].let.value", "unknown package 'nope_pkg'"),
    "unknown package": ("launch:\n- node: {pkg: nope_pkg, exec: idle}\n", "launch[0].node.exec",
                        "unknown package 'nope_pkg'"),
    "unknown executable": ("launch:\n- node: {pkg: nlos_test, exec: idel}\n", "launch[0].node.exec",
                           "no executable 'idel'.*idle"),
    "product executable that does not exist": ("launch:\n- node: {pkg: vehicle_nlos, exec: no_such_node}\n",
                                               "launch[0].node.exec", "no executable 'no_such_node'"),
    "executable as a path": ("launch:\n- node: {pkg: vehicle_nlos, exec: ../../etc/evil}\n",
                             "launch[0].node.exec", "no executable"),
    "required arg": ("launch:\n- arg: {name: drive}\n", "launch[0].arg.name", "'drive' is required"),
    "bad node name": ("launch:\n- node: {pkg: nlos_test, exec: idle, name: 2fast}\n", "launch[0].node.name",
                      "bad node name '2fast'"),
    "bad namespace": ("launch:\n- node: {pkg: nlos_test, exec: idle, namespace: 'a b'}\n",
                      "launch[0].node.namespace", "bad namespace"),
    "duplicate node": ("launch:\n" + NODE + NODE, "launch[1].node.name", "two nodes are named '/idle'"),
    "bad respawn": ("launch:\n- node: {pkg: nlos_test, exec: idle, respawn: maybe}\n", "launch[0].node.respawn",
                    "bad boolean 'maybe'"),
    "bad respawn_delay": ("launch:\n- node: {pkg: nlos_test, exec: idle, respawn_delay: -1}\n",
                          "launch[0].node.respawn_delay", "bad respawn_delay"),
    # inf or 1e10 s: the node's thread died of an OverflowError waiting for it, the node never respawned
    "endless respawn_delay": ("launch:\n- node: {pkg: nlos_test, exec: idle, respawn_delay: .inf}\n",
                              "launch[0].node.respawn_delay",
                              r"bad respawn_delay .inf. \(expected seconds in \[0, 3600"),
    "bad output": ("launch:\n- node: {pkg: nlos_test, exec: idle, output: printer}\n", "launch[0].node.output",
                   "bad output 'printer'"),
    "bad param entry": ("launch:\n- node: {pkg: nlos_test, exec: idle, param: [{name: gain}]}\n",
                        "launch[0].node.param[0]", "bad entry"),
    "param not a list": ("launch:\n- node: {pkg: nlos_test, exec: idle, param: {gain: 1}}\n",
                         "launch[0].node.param", "expected a list"),
    "dict param value": ("launch:\n- node: {pkg: nlos_test, exec: idle, param: [{name: g, value: {a: 1}}]}\n",
                         "launch[0].node.param[0].value", "bad parameter value"),
    "bad remap": ("launch:\n- node: {pkg: nlos_test, exec: idle, remap: [{from: a, to: 'b c'}]}\n",
                  "launch[0].node.remap[0].to", "bad topic name"),
    "include missing": ("launch:\n- include: {file: nope.launch.yaml}\n", "launch[0].include.file", "not found"),
    "include python": ("launch:\n- include: {file: x_launch.py}\n", "launch[0].include.file",
                       "cannot include.*YAML launch file"),
    "group mapping without children": ("launch:\n- group: {push_ros_namespace: {namespace: a}}\n",
                                       "launch[0].group.push_ros_namespace", "unknown key 'push_ros_namespace'"),
    "group of a scalar": ("launch:\n- group: front\n", "launch[0].group", "a group holds a list of actions"),
    "list where a value belongs": ("launch:\n- arg: {name: [a, b]}\n", "launch[0].arg.name",
                                   "expected a single value"),
    "action body not a mapping": ("launch:\n- node: idle\n", "launch[0].node", "'node' needs a mapping"),
    "empty substitution": ("launch:\n- let: {name: x, value: $()}\n", "launch[0].let.value", "empty substitution"),
    "substitution with too many words": ("launch:\n- let: {name: x, value: $(var a b)}\n", "launch[0].let.value",
                                         "bad substitution"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_malformed_launch_file(tmp_path, case):
    text, key, message = CASES[case]
    f = tmp_path / "bad.launch.yaml"
    f.write_text(text)
    with pytest.raises(LaunchError, match=message) as err:
        load_launch(f)
    assert err.value.file == str(f.resolve())
    assert err.value.key == key
    assert str(f.resolve()) in str(err.value) and "\n" not in str(err.value)


def test_unknown_command_line_argument(tmp_path):
    f = tmp_path / "a.launch.yaml"
    f.write_text("launch:\n- arg: {name: fps, default: '30'}\n")
    with pytest.raises(LaunchError, match="unknown launch argument 'fsp'.*one of: fps"):
        load_launch(f, ["fsp:=10"])


def test_overrides_and_arguments_are_not_taken_for_each_other(tmp_path):
    """``node.key:=v`` among launch arguments, or ``name:=v`` among parameter overrides, names itself."""
    from vehicle_nlos.runtime import apply_overrides

    f = tmp_path / "a.launch.yaml"
    f.write_text("launch:\n- arg: {name: fps, default: '30'}\n" + NODE)
    with pytest.raises(LaunchError, match="'idle.gain' is a parameter override, not a launch argument"):
        load_launch(f, ["idle.gain:=2"])
    with pytest.raises(LaunchError, match="'fps:=...' is not a parameter override"):
        apply_overrides(load_launch(f), ["fps:=10"])


def test_an_empty_launch_list_launches_nothing(tmp_path):
    f = tmp_path / "a.launch.yaml"
    f.write_text("launch:\n")
    assert load_launch(f) == []


def test_bad_assignment_syntax():
    with pytest.raises(LaunchError, match="bad assignment 'fps=10'"):
        parse_assignments(["fps=10"])


def test_missing_launch_file(tmp_path):
    with pytest.raises(LaunchError, match="launch file not found"):
        load_launch(tmp_path / "missing.launch.yaml")


def test_include_cycle_names_the_chain(tmp_path):
    (tmp_path / "a.launch.yaml").write_text("launch:\n- include: {file: b.launch.yaml}\n")
    (tmp_path / "b.launch.yaml").write_text("launch:\n- include: {file: a.launch.yaml}\n")
    with pytest.raises(LaunchError, match="include cycle: .*a.launch.yaml -> .*b.launch.yaml -> .*a.launch.yaml"):
        load_launch(tmp_path / "a.launch.yaml")


def test_error_in_an_included_file_names_that_file(tmp_path):
    (tmp_path / "inner.launch.yaml").write_text("launch:\n- node: {pkg: nlos_test, exec: idle, nmae: x}\n")
    (tmp_path / "outer.launch.yaml").write_text("launch:\n- include: {file: inner.launch.yaml}\n")
    with pytest.raises(LaunchError) as err:
        load_launch(tmp_path / "outer.launch.yaml")
    assert err.value.file == str((tmp_path / "inner.launch.yaml").resolve()) and err.value.key.endswith(".nmae")


def test_missing_param_file_named_by_from(tmp_path):
    """Named with the launch file and its key (it named only the missing file)."""
    f = tmp_path / "a.launch.yaml"
    f.write_text("launch:\n- node: {pkg: nlos_test, exec: idle, param: [{from: nope.yaml}]}\n")
    with pytest.raises(LaunchError, match="parameter file 'nope.yaml' not found.*nor beside a.launch.yaml") as err:
        load_launch(f)
    assert err.value.file == str(f) and err.value.key == "launch[0].node.param[0].from"
    assert isinstance(err.value, ConfigError)


def test_a_relative_path_is_read_from_the_working_directory_first(tmp_path, monkeypatch):
    """As ROS reads it: `launch launch/vehicle.launch.yaml calibration:=cal.yaml` means ./cal.yaml (it
    looked beside the launch file only, and the README's own command failed)."""
    (tmp_path / "launch").mkdir()
    f = tmp_path / "launch" / "a.launch.yaml"
    f.write_text("launch:\n- arg: {name: cal}\n- node: {pkg: nlos_test, exec: idle, param: [{from: $(var cal)}]}\n")
    (tmp_path / "cal.yaml").write_text("idle:\n  ros__parameters: {gain: 3.0}\n")
    (tmp_path / "launch" / "cal.yaml").write_text("idle:\n  ros__parameters: {gain: 1.0}\n")
    monkeypatch.chdir(tmp_path)
    assert load_launch(f, {"cal": "cal.yaml"})[0].params == {"gain": 3.0}
    (tmp_path / "cal.yaml").unlink()  # nothing here: beside the launch file, as before
    assert load_launch(f, {"cal": "cal.yaml"})[0].params == {"gain": 1.0}


def test_a_param_file_without_an_entry_for_the_node_is_an_error(tmp_path):
    """A calibration file with a misspelt node key ('stabiliser:') gave the node nothing, silently;
    the error came later and named no file."""
    (tmp_path / "cal.yaml").write_text("idel:\n  ros__parameters: {gain: 2.0}\n")
    f = tmp_path / "a.launch.yaml"
    f.write_text("launch:\n- node: {pkg: nlos_test, exec: idle, param: [{from: cal.yaml}]}\n")
    with pytest.raises(LaunchError, match="no entry of .*cal.yaml is for node '/idle'.*the file has: idel") as err:
        load_launch(f)
    assert err.value.file == str(f) and err.value.key == "launch[0].node.param[0].from"
    (tmp_path / "cal.yaml").write_text("/**:\n  ros__parameters: {gain: 2.0}\n")  # a wildcard serves every node
    assert load_launch(f)[0].params == {"gain": 2.0}
