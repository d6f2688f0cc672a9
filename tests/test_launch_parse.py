"""Launch files: args and defaults, := overrides, substitutions, namespaces, remaps, includes, param files."""

from __future__ import annotations

import textwrap
from pathlib import Path

import graph_nodes
import pytest

from vehicle_nlos.errors import ParameterError
from vehicle_nlos.runtime import (DeterministicExecutor, apply_overrides, build, declared_args, load_launch,
                                  parse_assignments, registry)

graph_nodes.register()


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


MAIN = """
launch:
- arg: {name: gain, default: "2.5", description: "a gain"}
- arg: {name: mode}
- let: {name: label, value: "g=$(var gain)"}
- node:
    pkg: nlos_test
    exec: idle
    name: first
    namespace: front
    param:
    - {name: gain, value: "$(var gain)"}
    - {name: mode, value: "$(var mode)"}
    - {name: label, value: "$(var label)"}
    - {name: H, value: [2, 0, 0, 0, 2, 0, 0, 0, 1]}
    remap:
    - {from: camera/image_raw, to: /cams/$(var mode)}
    respawn: "true"
    respawn_delay: 0.25
    output: log
"""


def test_args_defaults_let_params_remaps(tmp_path):
    f = write(tmp_path, "main.launch.yaml", MAIN)
    (spec,) = load_launch(f, ["mode:=fixed"])
    assert (spec.pkg, spec.exec, spec.name, spec.namespace, spec.fqn) == ("nlos_test", "idle", "first", "/front",
                                                                         "/front/first")
    assert spec.params == {"gain": "2.5", "mode": "fixed", "label": "g=2.5", "H": [2, 0, 0, 0, 2, 0, 0, 0, 1]}
    assert spec.param_sources["gain"] == str(f.resolve())
    assert spec.remaps == (("camera/image_raw", "/cams/fixed"),)
    assert spec.respawn is True and spec.respawn_delay == 0.25 and spec.output == "log"
    (spec,) = load_launch(f, {"mode": "auto", "gain": "7"})
    assert spec.params["gain"] == "7" and spec.params["label"] == "g=7"

    ex = DeterministicExecutor()
    (node,) = build(load_launch(f, ["mode:=fixed"]), ex)
    assert node.param("gain") == 2.5 and node.param("H")[0] == 2.0 and node.param("mode") == "fixed"
    assert node.resolve_topic("camera/image_raw") == "/cams/fixed"
    assert node.log.name == "front.first"


def test_declared_args_for_show_args(tmp_path):
    f = write(tmp_path, "main.launch.yaml", MAIN)
    args = declared_args(f)
    assert [(a.name, a.default, a.description) for a in args] == [("gain", "2.5", "a gain"), ("mode", None, "")]
    grouped = write(tmp_path, "g.launch.yaml", "launch:\n- arg: {name: a}\n- group:\n  - arg: {name: b, default: '1'}\n")
    assert [(a.name, a.default) for a in declared_args(grouped)] == [("a", None), ("b", "1")]  # b was left out
    scoped = write(tmp_path, "s.launch.yaml", "launch:\n- group:\n    scoped: true\n    children:\n"
                   "    - arg: {name: c, default: '2'}\n")  # the group's mapping form (ROS 2 Jazzy's)
    assert [(a.name, a.default) for a in declared_args(scoped)] == [("c", "2")]


def test_parameter_overrides_from_the_command_line(tmp_path):
    f = write(tmp_path, "main.launch.yaml", MAIN)
    args, overrides = parse_assignments(["mode:=auto", "first.gain:=9.5", "/front/first.count:=4"])
    assert args == {"mode": "auto"} and overrides == {"first.gain": "9.5", "/front/first.count": "4"}
    (spec,) = apply_overrides(load_launch(f, args), overrides)
    assert spec.params["gain"] == "9.5" and spec.params["count"] == "4"
    assert spec.param_sources["gain"] == "command line"
    ex = DeterministicExecutor()
    (node,) = build([spec], ex)
    assert node.param("gain") == 9.5 and node.param("count") == 4

    (bad,) = apply_overrides(load_launch(f, args), ["first.gain:=99"])
    with pytest.raises(ParameterError, match=r"command line.*'gain'.*in \[0, 10\]"):
        build([bad], DeterministicExecutor())
    with pytest.raises(ParameterError, match="names no node"):
        apply_overrides(load_launch(f, args), ["second.gain:=1"])


def test_substitutions_env_find_pkg_share_dirname_nesting_quotes(tmp_path, monkeypatch):
    monkeypatch.setenv("NLOS_TEST_LABEL", "from env")
    monkeypatch.delenv("NLOS_TEST_UNSET", raising=False)
    f = write(tmp_path, "sub/s.launch.yaml", """
    launch:
    - arg: {name: which, default: gain}
    - let: {name: gain, value: "1.25"}
    - node:
        pkg: nlos_test
        exec: idle
        param:
        - {name: label, value: "$(env NLOS_TEST_LABEL)|$(env NLOS_TEST_UNSET 'two words')|$(dirname)"}
        - {name: mode, value: "$(find-pkg-share vehicle_nlos)"}
        - {name: gain, value: "$(var $(var which))"}
    """)
    (spec,) = load_launch(f)
    assert spec.params["label"] == f"from env|two words|{f.parent.resolve()}"
    root = Path(spec.params["mode"])
    assert (root / "launch").is_dir() and (root / "vehicle_nlos" / "runtime" / "launch.py").is_file()
    assert spec.params["gain"] == "1.25"
    assert registry.package_share("nlos_test") == Path(graph_nodes.__file__).resolve().parent


def test_groups_push_namespaces_and_scope_variables(tmp_path):
    f = write(tmp_path, "g.launch.yaml", """
    launch:
    - let: {name: where, value: outer}
    - push_ros_namespace: {namespace: car}
    - group:
      - push_ros_namespace: {namespace: front}
      - let: {name: where, value: inner}
      - node: {pkg: nlos_test, exec: idle, name: a, param: [{name: label, value: "$(var where)"}]}
      - node: {pkg: nlos_test, exec: idle, name: b, namespace: cam}
      - node: {pkg: nlos_test, exec: idle, name: c, namespace: /abs}
      - group:
          scoped: false
          children:
          - push-ros-namespace: {namespace: deeper}
      - node: {pkg: nlos_test, exec: idle, name: d}
    - node: {pkg: nlos_test, exec: idle, name: e, param: [{name: label, value: "$(var where)"}]}
    """)
    specs = {s.name: s for s in load_launch(f)}
    assert {k: s.fqn for k, s in specs.items()} == {
        "a": "/car/front/a", "b": "/car/front/cam/b", "c": "/abs/c", "d": "/car/front/deeper/d", "e": "/car/e"}
    assert specs["a"].params["label"] == "inner" and specs["e"].params["label"] == "outer"


def test_includes_pass_args_and_namespaces(tmp_path):
    write(tmp_path, "parts/camera.launch.yaml", """
    launch:
    - arg: {name: cam_name, default: camera}
    - arg: {name: fps, default: "30"}
    - node:
        pkg: nlos_test
        exec: fake_camera
        name: $(var cam_name)
        param: [{name: fps, value: "$(var fps)"}, {from: "$(dirname)/cam.params.yaml"}]
    """)
    write(tmp_path, "parts/cam.params.yaml", """
    /**:
      ros__parameters: {seed: 1, frames: 5}
    front_cam:
      ros__parameters: {seed: 2}
    /rear/front_cam:
      ros__parameters: {frames: 9}
    """)
    f = write(tmp_path, "top.launch.yaml", """
    launch:
    - arg: {name: fps, default: "15"}
    - group:
      - push_ros_namespace: {namespace: rear}
      - include:
          file: parts/camera.launch.yaml
          arg: [{name: cam_name, value: front_cam}]
    - include: {file: "$(dirname)/parts/camera.launch.yaml"}
    """)
    specs = load_launch(f, ["fps:=12"])
    assert [s.fqn for s in specs] == ["/rear/front_cam", "/camera"]
    rear, plain = specs
    assert rear.params == {"fps": "12", "seed": 2, "frames": 9}  # parent arg forwarded, file keys by specificity
    assert plain.params == {"fps": "12", "seed": 1, "frames": 5}
    pfile = str((tmp_path / "parts/cam.params.yaml").resolve())
    assert rear.param_sources == {"fps": str((tmp_path / "parts/camera.launch.yaml").resolve()), "seed": pfile,
                                  "frames": pfile}
    assert [s.source for s in specs] == [str((tmp_path / "parts/camera.launch.yaml").resolve())] * 2
    nodes = build(specs, DeterministicExecutor())
    assert [n.param("frames") for n in nodes] == [9, 5] and nodes[0].param("fps") == 12.0


def test_later_params_override_earlier_ones(tmp_path):
    write(tmp_path, "p.yaml", "idle:\n  ros__parameters: {gain: 3.0, count: 2}\n")
    f = write(tmp_path, "o.launch.yaml", """
    launch:
    - node:
        pkg: nlos_test
        exec: idle
        param: [{name: gain, value: 1.0}, {from: p.yaml}, {name: count, value: 8}]
    """)
    (spec,) = load_launch(f)
    assert spec.params == {"gain": 3.0, "count": 8}


def test_bad_value_from_a_param_file_names_that_file(tmp_path):
    pfile = write(tmp_path, "p.yaml", "idle:\n  ros__parameters: {mode: sideways}\n")
    f = write(tmp_path, "o.launch.yaml", "launch:\n- node: {pkg: nlos_test, exec: idle, param: [{from: p.yaml}]}\n")
    with pytest.raises(ParameterError) as err:
        build(load_launch(f), DeterministicExecutor())
    assert err.value.file == str(pfile.resolve()) and err.value.key == "mode" and "'/idle'" in str(err.value)
