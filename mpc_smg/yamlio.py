"""Reading the YAML (or JSON) files users write: scenarios, controller parameters, search spaces.

PyYAML implements YAML 1.1, which differs from what people expect in two ways that matter here:
a key given twice in one mapping silently keeps the last value, and ``1e-1`` (no dot) is the
*string* ``'1e-1'``. :func:`read_yaml` refuses the first and reads the second as a number, as
YAML 1.2 does, and turns every problem into one error that names the file (and the line).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from yaml.constructor import ConstructorError
from yaml.nodes import MappingNode

from mpc_smg.errors import SmgError

__all__ = ["StrictLoader", "read_yaml"]


class StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses duplicate keys and reads ``1e-1`` as a float."""

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: the base class reports it
                break
            if duplicate:
                raise ConstructorError("while reading a mapping", node.start_mark,
                                       f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


StrictLoader.add_implicit_resolver(  # YAML 1.2 floats without a dot: 1e-1, -2E+3
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def read_yaml(path: str | Path, error: type[SmgError], label: str | None = None) -> Any:
    """The data of a YAML or JSON file; ``error(message)`` for any problem, the message starting
    with ``label`` (default: the path)."""
    path = Path(path)
    where = label or str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{where}: not a valid YAML file (not UTF-8 text)") from exc
    except OSError as exc:
        reason = "a folder, not a file" if path.is_dir() else exc.strerror
        raise error(f"{where}: cannot read the file ({reason})") from exc
    try:
        return yaml.load(text, Loader=StrictLoader)  # a SafeLoader: plain data only
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" (line {mark.line + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None)
        why = f": {problem}" if problem else ""
        raise error(f"{where}: not a valid YAML file{at}{why}") from exc
