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


def safe_load(text: str) -> Any:
    """``yaml.safe_load(text)``, reading ``1e-3`` as the float 0.001 (YAML 1.2, ROS 2)."""
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
