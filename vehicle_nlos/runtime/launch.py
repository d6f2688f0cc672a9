"""ROS 2 YAML launch files, without ROS.

Supported (the subset of the ROS 2 YAML front end this project uses)::

    launch:
    - arg: {name: drive, default: "$(find-pkg-share vehicle_nlos)/sim_data/a/drive.yaml",
            description: "..."}
    - let: {name: params, value: "$(dirname)/params/default.yaml"}
    - node:
        pkg: vehicle_nlos          # registered package (see registry.py)
        exec: background           # module vehicle_nlos.nodes.background, exporting NODE
        name: background           # default: exec
        namespace: front           # relative: pushed under the group's namespace
        param:
        - {name: time_constant_s, value: 2.0}
        - {from: "$(var params)"}  # ROS 2 parameter file
        remap:
        - {from: ground/patch, to: /front/ground/patch}
        respawn: true              # re-create the node if a callback raises
        respawn_delay: 0.5         # seconds (threaded executor)
        output: screen             # screen | log | both (accepted; nodes log via Python logging)
    - group:                       # scoped: let/arg/namespace changes stay inside
      - push_ros_namespace: {namespace: rear}
      - include: {file: "$(dirname)/camera.launch.yaml", arg: [{name: device, value: "1"}]}

Substitutions: ``$(var x)``, ``$(env X)``, ``$(env X default)``,
``$(find-pkg-share pkg)`` (for ``vehicle_nlos``: the project root, the folder
holding ``launch/``), ``$(dirname)`` (folder of the current file); they nest
and may be quoted. Command-line ``name:=value`` sets launch arguments;
``node.key:=value`` (node name or fully qualified name) overrides a node
parameter (`apply_overrides`). Relative ``include`` and ``from`` paths are
read from the working directory, as ROS does (``calibration:=cal.yaml``), or,
if nothing is there, from the folder of the file that names them.

Safety: YAML is read with a safe loader (`vehicle_nlos.yamlio`); only YAML files can be included;
executables are looked up by name in registered packages, never imported from
a path; there is no ``$(eval)`` or ``$(command)``. Every problem raises one
`LaunchError` (or `ParameterError` for parameter files) naming the file and
the key.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any


from vehicle_nlos.errors import LaunchError, ParameterError
from vehicle_nlos.runtime import registry
from vehicle_nlos.runtime.names import expand, fully_qualified, join_namespace, valid_node_name
from vehicle_nlos.runtime.params import entries_for, load_param_file, params_for, read_yaml

if TYPE_CHECKING:
    from vehicle_nlos.runtime.executor import Executor
    from vehicle_nlos.runtime.node import Node


@dataclass(frozen=True)
class NodeSpec:
    """One node of a launch description: everything needed to build it."""

    pkg: str
    exec: str
    name: str
    namespace: str = "/"
    params: dict[str, Any] = field(default_factory=dict)
    param_sources: dict[str, str] = field(default_factory=dict)  # parameter -> file it came from
    remaps: tuple[tuple[str, str], ...] = ()
    respawn: bool = False
    respawn_delay: float = 0.0
    output: str = "screen"
    source: str = ""  # the launch file that declared the node

    @property
    def fqn(self) -> str:
        return fully_qualified(self.namespace, self.name)


@dataclass(frozen=True)
class ArgSpec:
    """A declared launch argument (for ``vehicle-nlos launch FILE --show-args``)."""

    name: str
    default: str | None
    description: str


_OUTPUTS = ("screen", "log", "both")
_MAX_RESPAWN_DELAY_S = 3600.0  # longer is no respawn (and Event.wait overflows beyond ~9e9 s)
_KEYS = {
    "arg": ({"name"}, {"default", "description"}),
    "let": ({"name", "value"}, set()),
    "node": ({"pkg", "exec"}, {"name", "namespace", "param", "remap", "respawn", "respawn_delay", "output"}),
    "include": ({"file"}, {"arg"}),
    "push_ros_namespace": ({"namespace"}, set()),
}
_ALIASES = {"push-ros-namespace": "push_ros_namespace"}


@dataclass
class _Scope:
    file: Path
    vars: dict[str, str]
    namespace: str


@dataclass
class _Loader:
    used_args: set[str] = field(default_factory=set)
    specs: list[NodeSpec] = field(default_factory=list)
    stack: list[Path] = field(default_factory=list)

    # ---------------------------------------------------------------- files

    def load_file(self, path: Path, scope_vars: dict[str, str], namespace: str) -> None:
        path = path.resolve()
        if path in self.stack:
            raise LaunchError("include cycle: " + " -> ".join(str(p) for p in (*self.stack, path)),
                              file=self.stack[-1], key="include")
        actions = _read(path)
        self.stack.append(path)
        try:
            self.actions(actions, _Scope(path, scope_vars, namespace), "launch")
        finally:
            self.stack.pop()

    def actions(self, actions: list[Any], scope: _Scope, where: str) -> None:
        for i, item in enumerate(actions):
            key = f"{where}[{i}]"
            if not isinstance(item, dict) or len(item) != 1:
                raise LaunchError("each action is a mapping with one key", file=scope.file, key=key,
                                  expected="one of arg, let, node, group, include, push_ros_namespace")
            (kind, body), = item.items()
            kind = _ALIASES.get(kind, kind)
            key = f"{key}.{kind}"
            if kind == "group":
                self.group(body, scope, key)
                continue
            if kind not in _KEYS:
                raise LaunchError(f"unknown action '{kind}'", file=scope.file, key=key,
                                  expected="one of arg, let, node, group, include, push_ros_namespace")
            body = _fields(body, kind, scope.file, key)
            getattr(self, kind)(body, scope, key)

    # ---------------------------------------------------------------- actions

    def arg(self, body: dict[str, Any], scope: _Scope, key: str) -> None:
        name = _text(body["name"], scope, f"{key}.name")
        self.used_args.add(name)
        if name in scope.vars:
            return
        if "default" not in body:
            raise LaunchError(f"launch argument '{name}' is required (no default)", file=scope.file,
                              key=f"{key}.name", expected=f"'{name}:=VALUE' on the command line")
        scope.vars[name] = _text(body["default"], scope, f"{key}.default")

    def let(self, body: dict[str, Any], scope: _Scope, key: str) -> None:
        name = _text(body["name"], scope, f"{key}.name")
        scope.vars[name] = _text(body["value"], scope, f"{key}.value")

    def push_ros_namespace(self, body: dict[str, Any], scope: _Scope, key: str) -> None:
        ns = _text(body["namespace"], scope, f"{key}.namespace")
        scope.namespace = _namespace(scope.namespace, ns, scope.file, f"{key}.namespace")

    def group(self, body: Any, scope: _Scope, key: str) -> None:
        scoped = True
        if isinstance(body, dict):
            unknown = sorted(set(body) - {"children", "scoped"})
            if unknown or "children" not in body:
                problem = f"unknown key '{unknown[0]}' in group" if unknown else "group needs 'children'"
                raise LaunchError(problem, file=scope.file, key=f"{key}.{unknown[0]}" if unknown else key,
                                  expected="a list of actions, or {children: [...], scoped: true|false}")
            scoped = _bool(_text(body.get("scoped", True), scope, f"{key}.scoped"), scope.file,
                           f"{key}.scoped")
            body = body["children"]
        if not isinstance(body, list):
            raise LaunchError("a group holds a list of actions", file=scope.file, key=key,
                              expected="'- group:' followed by a list of actions")
        inner = _Scope(scope.file, dict(scope.vars), scope.namespace) if scoped else scope
        self.actions(body, inner, key)

    def include(self, body: dict[str, Any], scope: _Scope, key: str) -> None:
        file = _path(_text(body["file"], scope, f"{key}.file"), scope.file)
        if file.suffix not in (".yaml", ".yml"):
            raise LaunchError(f"cannot include '{file}'", file=scope.file, key=f"{key}.file",
                              expected="a YAML launch file (*.launch.yaml)")
        child_vars = dict(scope.vars)
        for j, pair in enumerate(_list(body.get("arg", []), scope.file, f"{key}.arg")):
            k = f"{key}.arg[{j}]"
            pair = _pair(pair, ("name", "value"), scope.file, k)
            child_vars[_text(pair["name"], scope, f"{k}.name")] = _text(pair["value"], scope, f"{k}.value")
        if not file.is_file():
            raise LaunchError(f"included file '{file}' not found", file=scope.file, key=f"{key}.file")
        self.load_file(file, child_vars, scope.namespace)

    def node(self, body: dict[str, Any], scope: _Scope, key: str) -> None:
        f = scope.file
        pkg = _text(body["pkg"], scope, f"{key}.pkg")
        exe = _text(body["exec"], scope, f"{key}.exec")
        if not registry.exists(pkg, exe):
            try:
                registry.resolve(pkg, exe)
                problem = f"cannot load executable '{exe}' of package '{pkg}'"
            except LookupError as exc:
                problem = str(exc)
            raise LaunchError(problem, file=f, key=f"{key}.exec")
        name = _text(body.get("name", exe), scope, f"{key}.name")
        if not valid_node_name(name):
            raise LaunchError(f"bad node name '{name}'", file=f, key=f"{key}.name",
                              expected="letters, digits and '_', not starting with a digit")
        namespace = _namespace(scope.namespace, _text(body.get("namespace", ""), scope, f"{key}.namespace"),
                               f, f"{key}.namespace")
        fqn = fully_qualified(namespace, name)
        params: dict[str, Any] = {}
        sources: dict[str, str] = {}
        for j, item in enumerate(_list(body.get("param", []), f, f"{key}.param")):
            k = f"{key}.param[{j}]"
            if isinstance(item, dict) and set(item) == {"from"}:
                text = _text(item["from"], scope, f"{k}.from")
                pfile = _path(text, f)
                if not pfile.is_file():
                    where = "" if Path(text).is_absolute() else f" (nor beside {f.name})"
                    raise LaunchError(f"parameter file '{text}' not found: {pfile} is not a file{where}", file=f,
                                      key=f"{k}.from")
                loaded = load_param_file(pfile)
                if loaded and not entries_for(loaded, fqn, pfile):  # a misspelt node name gave nothing, silently
                    raise LaunchError(f"no entry of {pfile} is for node '{fqn}'", file=f, key=f"{k}.from",
                                      expected=f"an entry '{name}', '{fqn}' or '/**' (the file has: "
                                               f"{', '.join(map(str, loaded))})")
                file_params = params_for(loaded, fqn, pfile, registry.resolve(pkg, exe).PARAMS)
                params.update(file_params)
                sources.update(dict.fromkeys(file_params, str(pfile)))
                continue
            item = _pair(item, ("name", "value"), f, k, alt="or {from: FILE}")
            pname = _text(item["name"], scope, f"{k}.name")
            params[pname] = _value(item["value"], scope, f"{k}.value")
            sources[pname] = str(f)
        remaps = []
        for j, item in enumerate(_list(body.get("remap", []), f, f"{key}.remap")):
            k = f"{key}.remap[{j}]"
            item = _pair(item, ("from", "to"), f, k)
            src, dst = _text(item["from"], scope, f"{k}.from"), _text(item["to"], scope, f"{k}.to")
            for end, value in (("from", src), ("to", dst)):
                try:
                    expand(value, namespace, name)
                except ValueError as exc:
                    raise LaunchError(str(exc), file=f, key=f"{k}.{end}", expected="a ROS topic name") from None
            remaps.append((src, dst))
        respawn = _bool(_text(body.get("respawn", False), scope, f"{key}.respawn"), f, f"{key}.respawn")
        delay_text = _text(body.get("respawn_delay", 0.0), scope, f"{key}.respawn_delay")
        try:
            delay = float(delay_text)
            if not 0 <= delay <= _MAX_RESPAWN_DELAY_S:  # inf, 1e10 s: an OverflowError in the node's thread
                raise ValueError
        except ValueError:
            raise LaunchError(f"bad respawn_delay '{delay_text}'", file=f, key=f"{key}.respawn_delay",
                              expected=f"seconds in [0, {_MAX_RESPAWN_DELAY_S:g}]") from None
        output = _text(body.get("output", "screen"), scope, f"{key}.output")
        if output not in _OUTPUTS:
            raise LaunchError(f"bad output '{output}'", file=f, key=f"{key}.output", expected=" | ".join(_OUTPUTS))
        if any(s.fqn == fqn for s in self.specs):
            raise LaunchError(f"two nodes are named '{fqn}'", file=f, key=f"{key}.name",
                              expected="unique node names (use name: or namespace:)")
        self.specs.append(NodeSpec(pkg, exe, name, namespace, params, sources, tuple(remaps), respawn, delay,
                                   output, str(f)))


# -------------------------------------------------------------------- public API


def load_launch(path: str | Path, args: Mapping[str, str] | Iterable[str] | None = None) -> list[NodeSpec]:
    """The nodes a launch file describes, with launch arguments ``args``.

    ``args`` is a mapping ``{name: value}`` or ``name:=value`` strings. Every
    given argument must be declared by an ``arg`` somewhere in the file or its
    includes.
    """
    path = Path(path)
    if args is None:
        given: dict[str, str] = {}
    elif isinstance(args, Mapping):
        given = {str(k): str(v) for k, v in args.items()}
    else:
        given, overrides = parse_assignments(args)
        if overrides:
            raise LaunchError(f"'{next(iter(overrides))}' is a parameter override, not a launch argument",
                              file=path, expected="apply_overrides() for node.key:=value")
    if not path.is_file():
        raise LaunchError("launch file not found", file=path)
    loader = _Loader()
    loader.load_file(path, dict(given), "/")
    unknown = sorted(set(given) - loader.used_args)
    if unknown:
        raise LaunchError(f"unknown launch argument '{unknown[0]}'", file=path,
                          expected=f"one of: {', '.join(sorted(loader.used_args)) or 'none declared'}")
    return loader.specs


def declared_args(path: str | Path) -> list[ArgSpec]:
    """The ``arg`` actions of a launch file, at its top level and in its groups (defaults unsubstituted;
    not those of included files, whose paths may depend on the arguments)."""
    path = Path(path)
    out: list[ArgSpec] = []

    def walk(actions: list[Any], where: str) -> None:
        for i, item in enumerate(actions):
            if isinstance(item, dict) and list(item) == ["arg"]:
                body = _fields(item["arg"], "arg", path, f"{where}[{i}].arg")
                default = body.get("default")
                out.append(ArgSpec(str(body["name"]), None if default is None else str(default),
                                   str(body.get("description", ""))))
            elif isinstance(item, dict) and list(item) == ["group"]:
                body = item["group"]
                if isinstance(body, dict) and isinstance(body.get("children"), list):  # {children: [...], scoped: ...}
                    walk(body["children"], f"{where}[{i}].group.children")
                elif isinstance(body, list):
                    walk(body, f"{where}[{i}].group")

    walk(_read(path.resolve()), "launch")
    return out


def parse_assignments(items: Iterable[str]) -> tuple[dict[str, str], dict[str, str]]:
    """Split ``name:=value`` (launch arguments) from ``node.key:=value`` (parameter overrides)."""
    args: dict[str, str] = {}
    overrides: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition(":=")
        if not sep or not name:
            raise LaunchError(f"bad assignment '{item}'", key=item, expected="name:=value or node.param:=value")
        (overrides if "." in name else args)[name] = value
    return args, overrides


def apply_overrides(specs: Iterable[NodeSpec], overrides: Mapping[str, Any] | Iterable[str]) -> list[NodeSpec]:
    """Specs with ``node.key:=value`` overrides applied (node = name or fully qualified name).

    String values are parsed by the parameter's declared type when the node is
    built; errors then name "command line" as the source.
    """
    specs = list(specs)
    if not isinstance(overrides, Mapping):
        args, overrides = parse_assignments(overrides)
        if args:
            raise LaunchError(f"'{next(iter(args))}:=...' is not a parameter override",
                              key=next(iter(args)), expected="node.param:=value")
    for target, value in overrides.items():
        node, _, key = target.partition(".")
        hits = [i for i, s in enumerate(specs) if node in (s.name, s.fqn)]
        if not hits or not key:
            names = ", ".join(s.fqn for s in specs) or "none"
            raise ParameterError(f"override '{target}' names no node" if key else f"bad override '{target}'",
                                 file="command line", key=target, expected=f"NODE.PARAM with NODE one of: {names}")
        for i in hits:
            s = specs[i]
            specs[i] = replace(s, params={**s.params, key: value},
                               param_sources={**s.param_sources, key: "command line"})
    return specs


def build(specs: Iterable[NodeSpec], executor: Executor) -> list[Node]:
    """Build every node of ``specs`` into ``executor`` (parameters validated here). Returns the nodes."""
    return [executor.add_spec(spec) for spec in specs]


# -------------------------------------------------------------------- helpers


def _read(path: Path) -> list[Any]:
    data = read_yaml(path, LaunchError, "launch file")
    if not isinstance(data, dict) or "launch" not in data:
        raise LaunchError("a launch file is a mapping with the key 'launch'", file=path,
                          expected="'launch:' followed by a list of actions")
    extra = sorted(set(data) - {"launch"})
    if extra:
        raise LaunchError(f"unknown top-level key '{extra[0]}'", file=path, key=str(extra[0]),
                          expected="only 'launch'")
    actions = data["launch"]
    if actions is None:
        return []
    if not isinstance(actions, list):
        raise LaunchError("'launch' must be a list of actions", file=path, key="launch",
                          expected="'- node: ...', '- arg: ...' items")
    return actions


def _fields(body: Any, kind: str, file: Path, key: str) -> dict[str, Any]:
    required, optional = _KEYS[kind]
    if not isinstance(body, dict):
        raise LaunchError(f"'{kind}' needs a mapping", file=file, key=key,
                          expected=f"keys {', '.join(sorted(required | optional))}")
    unknown = sorted(set(body) - required - optional)
    if unknown:
        raise LaunchError(f"unknown key '{unknown[0]}' in {kind}", file=file, key=f"{key}.{unknown[0]}",
                          expected=f"one of {', '.join(sorted(required | optional))}")
    missing = sorted(required - set(body))
    if missing:
        raise LaunchError(f"{kind} needs '{missing[0]}'", file=file, key=f"{key}.{missing[0]}")
    return body


def _list(value: Any, file: Path, key: str) -> list[Any]:
    if not isinstance(value, list):
        raise LaunchError("expected a list", file=file, key=key, expected="'- {...}' items")
    return value


def _pair(item: Any, keys: tuple[str, str], file: Path, key: str, alt: str = "") -> dict[str, Any]:
    if not isinstance(item, dict) or set(item) != set(keys):
        got = sorted(item) if isinstance(item, dict) else type(item).__name__
        raise LaunchError(f"bad entry {got}", file=file, key=key,
                          expected=f"{{{keys[0]}: ..., {keys[1]}: ...}} {alt}".strip())
    return item


def _bool(text: str, file: Path, key: str) -> bool:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    raise LaunchError(f"bad boolean '{text}'", file=file, key=key, expected="true or false")


def _namespace(outer: str, inner: str, file: Path, key: str) -> str:
    try:
        return join_namespace(outer, inner)
    except ValueError as exc:
        raise LaunchError(str(exc), file=file, key=key, expected="a ROS namespace like 'front' or '/front'") from None


def _path(text: str, relative_to: Path) -> Path:
    """A relative path as ROS reads it, from the working directory (``calibration:=cal.yaml`` on the command
    line); failing that, from the folder of the file that names it; neither: the working directory's."""
    p = Path(text).expanduser()
    if p.is_absolute():
        return p
    here = Path.cwd() / p
    beside = relative_to.parent / p
    return beside if not here.exists() and beside.exists() else here


def _scalar_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _text(value: Any, scope: _Scope, key: str) -> str:
    """A scalar field as text, substitutions applied."""
    if isinstance(value, (dict, list)) or value is None:
        raise LaunchError(f"expected a single value, got {type(value).__name__}", file=scope.file, key=key,
                          expected="a string or number")
    return _substitute(_scalar_text(value), scope, key)


def _value(value: Any, scope: _Scope, key: str) -> Any:
    """A parameter value: strings substituted (parsed later by the declared type), lists item by item."""
    if isinstance(value, str):
        return _substitute(value, scope, key)
    if isinstance(value, list):
        return [_value(v, scope, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict) or value is None:
        raise LaunchError(f"bad parameter value {value!r}", file=scope.file, key=key,
                          expected="a number, string, bool or list of them")
    return value


# -------------------------------------------------------------------- substitutions


def _substitute(text: str, scope: _Scope, key: str) -> str:
    out = []
    i = 0
    while True:
        j = text.find("$(", i)
        if j < 0:
            out.append(text[i:])
            return "".join(out)
        out.append(text[i:j])
        value, i = _parse_sub(text, j + 2, scope, key)
        out.append(value)


def _parse_sub(text: str, i: int, scope: _Scope, key: str) -> tuple[str, int]:
    """Parse ``name arg ...)`` starting at ``i``; returns the value and the index after ``)``."""
    tokens: list[str] = []
    cur: list[str] = []
    have = False
    while i < len(text):
        c = text[i]
        if text.startswith("$(", i):
            value, i = _parse_sub(text, i + 2, scope, key)
            cur.append(value)
            have = True
        elif c == ")":
            if have:
                tokens.append("".join(cur))
            return _evaluate(tokens, scope, key), i + 1
        elif c in " \t":
            if have:
                tokens.append("".join(cur))
            cur, have = [], False
            i += 1
        elif c in "'\"":
            end = text.find(c, i + 1)
            if end < 0:
                break
            cur.append(_substitute(text[i + 1:end], scope, key))
            have = True
            i = end + 1
        else:
            cur.append(c)
            have = True
            i += 1
    raise LaunchError(f"unterminated substitution in '{text}'", file=scope.file, key=key,
                      expected="'$(name args)' with a closing ')'")


def _evaluate(tokens: list[str], scope: _Scope, key: str) -> str:
    if not tokens:
        raise LaunchError("empty substitution '$()'", file=scope.file, key=key)
    name, args = tokens[0], tokens[1:]

    def arity(lo: int, hi: int, usage: str) -> None:
        if not lo <= len(args) <= hi:
            raise LaunchError(f"bad substitution $({' '.join(tokens)})", file=scope.file, key=key,
                              expected=usage)

    if name == "var":
        arity(1, 1, "$(var NAME)")
        if args[0] not in scope.vars:
            known = ", ".join(sorted(scope.vars)) or "none"
            raise LaunchError(f"undefined launch variable '{args[0]}' in $(var {args[0]})", file=scope.file,
                              key=key, expected=f"an arg or let defined before use (defined: {known})")
        return scope.vars[args[0]]
    if name == "env":
        arity(1, 2, "$(env NAME) or $(env NAME DEFAULT)")
        value = os.environ.get(args[0], args[1] if len(args) == 2 else None)
        if value is None:
            raise LaunchError(f"environment variable '{args[0]}' is not set", file=scope.file, key=key,
                              expected=f"set {args[0]} or use $(env {args[0]} DEFAULT)")
        return value
    if name == "find-pkg-share":
        arity(1, 1, "$(find-pkg-share PACKAGE)")
        try:
            return str(registry.package_share(args[0]))
        except KeyError:
            raise LaunchError(f"unknown package '{args[0]}' in $(find-pkg-share)", file=scope.file, key=key,
                              expected=f"one of: {', '.join(registry.packages())}") from None
    if name == "dirname":
        arity(0, 0, "$(dirname)")
        return str(scope.file.parent)
    raise LaunchError(f"unsupported substitution '$({name} ...)'", file=scope.file, key=key,
                      expected="var, env, find-pkg-share or dirname (launch files cannot run code)")


def run_launch(path: str | Path, assignments: Iterable[str] = (), *, deterministic: bool = False,
               stats_period_s: float | None = None) -> Executor:
    """Load ``path`` with ``name:=value`` / ``node.key:=value`` assignments, build and run it.

    Deterministic: until the sources end. Threaded: until SIGINT/SIGTERM.
    Returns the (finished) executor, e.g. for ``executor.report()``.
    """
    from vehicle_nlos.runtime.executor import DeterministicExecutor, ThreadedExecutor

    args, overrides = parse_assignments(assignments)
    specs = apply_overrides(load_launch(path, args), overrides)
    executor: Executor = (DeterministicExecutor() if deterministic
                          else ThreadedExecutor(stats_period_s=stats_period_s))
    build(specs, executor)
    executor.run()
    return executor
