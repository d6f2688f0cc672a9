"""Declared node parameters and ROS 2 parameter files.

A node class declares ``PARAMS = {"name": Param(default, "what it is", ...)}``;
the runtime validates the values given by launch files, parameter files and
``node.key:=value`` overrides against these declarations before ``on_start``,
so a node never sees an unknown, ill-typed or out-of-range value. Errors name
the node, the parameter and the file the value came from.

Parameter files follow the ROS 2 format::

    /**:                      # every node
      ros__parameters: {log_every: 10}
    background:               # a node of this name, in any namespace
      ros__parameters: {time_constant_s: 2.0}
    /front/background:        # exactly this node
      ros__parameters: {time_constant_s: 1.0}

Keys may also use ``*`` (one name token) and ``**`` (any number of tokens).
Values for a node are merged from the least to the most specific key
(``/**`` first, exact fully qualified names last); nested mappings under
``ros__parameters`` become dotted names (``a: {b: 1}`` -> ``a.b``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from vehicle_nlos import yamlio
from vehicle_nlos.errors import ConfigError, ParameterError

_SCALARS = (bool, int, float, str)


@dataclass(frozen=True, slots=True, init=False)
class Param:
    """One declared parameter: default, description and the rules its value must obey.

    ``type`` is inferred from ``default`` (``bool``, ``int``, ``float``, ``str``
    or ``list``); an ``int`` value is accepted for a ``float`` parameter. A list
    parameter holds scalars of one type (e.g. a 3x3 homography as 9 floats);
    ``min``/``max`` then apply to every element and ``length`` fixes its size.
    A default of ``None`` (with an explicit ``type``) means "unset" is allowed.
    """

    default: Any
    description: str
    min: float | None
    max: float | None
    choices: tuple[Any, ...] | None
    type: type
    length: int | None

    def __init__(self, default: Any, description: str, *, min: float | None = None,
                 max: float | None = None, choices: Sequence[Any] | None = None,
                 type: type | None = None, length: int | None = None) -> None:
        if type is None:
            if default is None:
                raise TypeError("Param(None, ...) needs an explicit type=")
            type = list if isinstance(default, (list, tuple)) else default.__class__
        if type is tuple:
            type = list
        if type not in (*_SCALARS, list):
            raise TypeError(f"unsupported parameter type {type.__name__}")
        object.__setattr__(self, "default", list(default) if isinstance(default, tuple) else default)
        object.__setattr__(self, "description", description)
        object.__setattr__(self, "min", min)
        object.__setattr__(self, "max", max)
        object.__setattr__(self, "choices", tuple(choices) if choices is not None else None)
        object.__setattr__(self, "type", type)
        object.__setattr__(self, "length", length)
        if default is not None:  # a bad default is a bug in the node: fail at class definition
            object.__setattr__(self, "default", self.coerce(self.default))

    def expected(self) -> str:
        """Human-readable description of an acceptable value, for error messages."""
        text = {bool: "a bool", int: "an int", float: "a number", str: "a string",
                list: "a list"}[self.type]
        if self.length is not None:
            text += f" of {self.length} items"
        if self.choices is not None:
            text = f"one of {', '.join(map(repr, self.choices))}"
        if self.min is not None or self.max is not None:
            lo = "-inf" if self.min is None else f"{self.min:g}"
            hi = "inf" if self.max is None else f"{self.max:g}"
            text += f" in [{lo}, {hi}]"
        if self.default is None:
            text += " or null"
        return text

    def coerce(self, value: Any) -> Any:
        """The validated value, or ``ValueError`` with what is wrong.

        A string given for a non-string parameter (launch file ``value: "$(var x)"``
        or a ``:=`` override) is parsed as YAML first, as ROS 2 does.
        """
        if isinstance(value, str) and self.type is not str:
            value = _parse_text(value)
        if value is None:
            if self.default is None:
                return None
            raise ValueError("null is not allowed")
        if self.type is list:
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"got {type(value).__name__} {value!r}")
            items = [self._scalar(v, self._item_type(value)) for v in value]
            if self.length is not None and len(items) != self.length:
                raise ValueError(f"got {len(items)} items")
            value = items
        else:
            value = self._scalar(value, self.type)
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"got {value!r}")
        return value

    def _item_type(self, value: Sequence[Any]) -> type:
        if self.default:  # the declared items' type: a float anywhere in the default makes a float list
            return float if any(isinstance(v, float) for v in self.default) else self.default[0].__class__
        if any(isinstance(v, str) for v in value):
            return str
        if any(isinstance(v, float) for v in value):
            return float
        if value and all(isinstance(v, bool) for v in value):
            return bool
        return int

    def _scalar(self, value: Any, kind: type) -> Any:
        ok = (isinstance(value, kind) and not (kind in (int, float) and isinstance(value, bool))) or (
            kind is float and isinstance(value, int) and not isinstance(value, bool))
        if not ok:
            raise ValueError(f"got {type(value).__name__} {value!r}")
        if kind is float:
            value = float(value)
            if math.isnan(value):
                raise ValueError("got NaN")
        if kind in (int, float):
            if (self.min is not None and value < self.min) or (self.max is not None and value > self.max):
                raise ValueError(f"got {value!r}")
        return value


def _parse_text(text: str) -> Any:
    """A string value as ROS 2 reads it: YAML scalar or flow list, else the string itself."""
    try:
        return yamlio.safe_load(text) if text.strip() else text
    except yaml.YAMLError:
        return text


def resolve_params(node: str, declared: Mapping[str, Param], given: Mapping[str, Any],
                   sources: Mapping[str, str] | None = None) -> dict[str, Any]:
    """All parameters of ``node``: declared defaults overlaid with ``given``, validated.

    ``sources`` maps a parameter name to the file (or "command line") it came
    from, so the error can name it.
    """
    sources = sources or {}
    values = {name: p.default for name, p in declared.items()}
    for key, value in given.items():
        where = sources.get(key)
        if key not in declared:
            known = ", ".join(sorted(declared)) or "none"
            raise ParameterError(f"node '{node}' has no parameter '{key}'", file=where, key=key,
                                 expected=f"one of: {known}")
        try:
            values[key] = declared[key].coerce(value)
        except ValueError as exc:
            raise ParameterError(f"node '{node}': bad value for parameter '{key}': {exc}", file=where,
                                 key=key, expected=declared[key].expected()) from None
    return values


# ---------------------------------------------------------------- parameter files

def load_param_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """A ROS 2 parameter file: node key (``/**``, ``name``, ``/ns/name``) -> flat parameters."""
    path = Path(path)
    # a node key given twice: rcl merges the two blocks, a plain YAML load kept only the last one (silently);
    # refused, naming the line, as a parameter given twice in one block is
    data = read_yaml(path, ParameterError, "parameter file", unique_keys=True)
    if not isinstance(data, dict):
        raise ParameterError("a parameter file is a mapping of node names", file=path,
                             expected="'<node>: {ros__parameters: {...}}'")
    out: dict[str, dict[str, Any]] = {}
    entries = [(str(key), body) for key, body in data.items()]
    while entries:
        key, body = entries.pop(0)
        _pattern(key, path)  # validates the key
        if isinstance(body, dict) and body and "ros__parameters" not in body \
                and all(isinstance(v, dict) for v in body.values()):
            # a namespace level, as rcl reads it: front: {detector: {ros__parameters: ...}} is front/detector
            entries[:0] = [(f"{key.rstrip('/')}/{sub}", inner) for sub, inner in body.items()]
            continue
        if not isinstance(body, dict) or set(body) != {"ros__parameters"}:
            raise ParameterError("each node entry holds exactly 'ros__parameters'", file=path, key=key,
                                 expected="'ros__parameters: {name: value, ...}', or namespaces nesting such entries")
        params = body["ros__parameters"] or {}
        if not isinstance(params, dict):
            raise ParameterError("'ros__parameters' must be a mapping", file=path,
                                 key=f"{key}.ros__parameters", expected="name: value pairs")
        out[key] = _flatten(params, path, key)
    return out


def entries_for(file_params: Mapping[str, Mapping[str, Any]], fqn: str, file: str | Path) -> list[str]:
    """The node keys of a loaded parameter file that match the node ``fqn``."""
    return [key for key in file_params if _pattern(key, file)[0].fullmatch(fqn)]


def params_for(file_params: Mapping[str, Mapping[str, Any]], fqn: str, file: str | Path,
               declared: Mapping[str, Param] | None = None) -> dict[str, Any]:
    """The parameters a loaded parameter file gives the node with fully qualified name ``fqn``.

    An entry whose key ends in a wildcard (``/**``, ``/front/*``) serves several kinds of node: of
    it, a node takes only the parameters it ``declared``, as in ROS 2 (a shared ``/**:
    {use_sim_time: ...}`` must not fail the nodes without it). An entry naming the node
    (``detector``, ``/front/detector``) gives all its keys, so a misspelt one is still an error.
    """
    matches = []
    for order, (key, params) in enumerate(file_params.items()):
        regex, specificity = _pattern(key, file)
        if regex.fullmatch(fqn):
            if declared is not None and key.rstrip("/").rsplit("/", 1)[-1] in ("*", "**"):
                params = {k: v for k, v in params.items() if k in declared}
            matches.append((specificity, order, params))
    merged: dict[str, Any] = {}
    for _, _, params in sorted(matches, key=lambda m: (m[0], m[1])):
        merged.update(params)
    return merged


_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*|\*\*?")


def _pattern(key: str, file: str | Path) -> tuple[re.Pattern[str], int]:
    """Regex for a parameter-file node key and its specificity (0 = ``/**`` ... 2 = exact)."""
    full = key if key.startswith("/") else "/**/" + key
    tokens = full.strip("/").split("/")
    if not all(_TOKEN.fullmatch(t) for t in tokens):
        raise ParameterError("bad node name in parameter file", file=file, key=key,
                             expected="'/**', 'node', '/ns/node' (ROS names, '*' and '**' wildcards)")
    parts = []
    for t in tokens:
        parts.append({"**": r"(/[^/]+)*", "*": r"/[^/]+"}.get(t, "/" + re.escape(t)))
    specificity = 0 if full == "/**" else (2 if "*" not in full else 1)
    return re.compile("".join(parts)), specificity


def _flatten(params: Mapping[Any, Any], file: str | Path, node_key: str, prefix: str = ""
             ) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in params.items():
        full = f"{prefix}{name}"
        if isinstance(value, dict):
            out.update(_flatten(value, file, node_key, full + "."))
        elif isinstance(value, list) and not all(isinstance(v, _SCALARS) for v in value):
            raise ParameterError("a list parameter holds scalars only", file=file,
                                 key=f"{node_key}.{full}", expected="[number, ...] or [string, ...]")
        else:
            out[full] = value
    return out


def read_yaml(path: Path, error: type[ConfigError], what: str, *, unique_keys: bool = False) -> Any:
    """`yamlio.safe_load` of a file; any failure is one ``error`` naming the file (what = 'launch file' ...)."""
    try:
        return yamlio.safe_load(path.read_text(), unique_keys=unique_keys)
    except FileNotFoundError:
        raise error(f"{what} not found", file=path) from None
    except OSError as exc:
        raise error(f"cannot read {what}: {exc.strerror}", file=path) from None
    except UnicodeDecodeError:
        raise error("not a text file", file=path, expected=f"a YAML {what}") from None
    except yaml.YAMLError as exc:
        raise error(f"not valid YAML: {yamlio.where(exc)}", file=path) from None

