"""YAML as ROS 2 reads it: `safe_load` is ``yaml.safe_load`` with YAML 1.2's floats.

PyYAML implements YAML 1.1, whose floats need a dot and a signed exponent:
``1e-3``, ``1e3`` and ``3.0e1`` are strings there, while ROS 2 (yaml-cpp, YAML
1.2) reads them as doubles, so a parameter file or ``--param
detector.p_false_alarm:=1e-3`` written for ROS would be refused as "got str".
Everything else is PyYAML's safe loader.
"""

from __future__ import annotations

import re
from typing import Any

import yaml


class _Loader(yaml.SafeLoader):
    """SafeLoader plus YAML 1.2's exponent floats (``1e-3``, ``-2E+5``, ``3.0e1``, ``.5e2``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"), list("-+.0123456789"))


class _UniqueKeysLoader(_Loader):
    """`_Loader` that refuses a key given twice in one mapping (merge keys ``<<`` aside)."""

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            seen: set = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                if isinstance(key, (str, int, float, bool)) and key in seen:
                    raise yaml.constructor.ConstructorError("while constructing a mapping", node.start_mark,
                                                            f"found key {key!r} twice", key_node.start_mark)
                seen.add(key)
        return super().construct_mapping(node, deep)


def safe_load(text: str, *, unique_keys: bool = False) -> Any:
    """``yaml.safe_load(text)``, reading ``1e-3`` as the float 0.001 (YAML 1.2, ROS 2).

    ``unique_keys``: a key given twice in a mapping is an error (YAML 1.2 forbids it; PyYAML, and so
    ROS 2's launch and parameter files, let the last one win, which keeps those as they are)."""
    return yaml.load(text, Loader=_UniqueKeysLoader if unique_keys else _Loader)  # noqa: S506 - SafeLoader subclasses


def where(exc: yaml.YAMLError) -> str:
    """One line for a YAML error: the problem and its line and column (PyYAML's text spans several)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    return f"{problem} at line {mark.line + 1}, column {mark.column + 1}" if mark else problem
