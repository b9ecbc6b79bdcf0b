"""Typed fields of YAML files, checked: every problem is one MissionError naming the file, the
field (dotted path, e.g. ``limits.d_min``) and the problem, so the CLI prints one line and exits.

The kit every section parser reads with (missions, their groups and phases, soak schedules);
YAML is read strictly (a duplicate key is an error, not PyYAML's silent last one wins).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml


class MissionError(Exception):
    """A mission file problem: ``<file>: <field>: <problem>``."""


MISSING = object()


class Fields:
    """Reads typed fields from nested mappings, raising MissionError with file + field path."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, path: str, problem: str) -> MissionError:
        return MissionError(f"{self.source}: {path or '<top>'}: {problem}")

    def section(self, data: Any, path: str, keys: Sequence[str], required: Sequence[str] = ()) -> dict:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise self.fail(path, f"must be a mapping, got {type_name(data)}")
        for k in data:
            if not isinstance(k, str) or k not in keys:
                known = ", ".join(keys)
                raise self.fail(join_path(path, str(k)), f"unknown key (known keys: {known})")
        for k in required:
            if k not in data:
                raise self.fail(join_path(path, k), "missing required field")
        return dict(data)

    def _default(self, p: str, default: Any) -> Any:
        """An absent field's value: its default, or a MissionError when it has none."""
        if default is MISSING:
            raise self.fail(p, "missing required field")
        return default

    def number(self, d: Mapping, key: str, path: str, default: Any = MISSING, *, gt: float | None = None,
               ge: float | None = None, allow_none: bool = False) -> Any:
        p = join_path(path, key)
        if key not in d:
            return self._default(p, default)
        v = d[key]
        if v is None and allow_none:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(p, f"must be a number, got {type_name(v)} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(p, f"must be finite, got {v}")
        if gt is not None and not v > gt:
            raise self.fail(p, f"must be > {gt:g}, got {v:g}")
        if ge is not None and not v >= ge:
            raise self.fail(p, f"must be >= {ge:g}, got {v:g}")
        return v

    def integer(self, d: Mapping, key: str, path: str, default: Any = MISSING, *,
                ge: int | None = None) -> Any:
        p = join_path(path, key)
        if key not in d:
            return self._default(p, default)
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(p, f"must be an integer, got {type_name(v)} {v!r}")
        if ge is not None and v < ge:
            raise self.fail(p, f"must be >= {ge}, got {v}")
        return v

    def string(self, d: Mapping, key: str, path: str, default: Any = MISSING,
               choices: Sequence[str] | None = None) -> Any:
        p = join_path(path, key)
        if key not in d:
            return self._default(p, default)
        v = d[key]
        if v is None and default is None:
            return None
        if not isinstance(v, str):
            raise self.fail(p, f"must be a string, got {type_name(v)} {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(p, f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def boolean(self, d: Mapping, key: str, path: str, default: bool) -> bool:
        v = d.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(join_path(path, key), f"must be true or false, got {type_name(v)} {v!r}")
        return v

    def vector(self, v: Any, path: str, size: int | None = 3) -> tuple[float, ...]:
        if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Sequence):
            raise self.fail(path, f"must be a list of {size or 'some'} numbers, got {type_name(v)}")
        if size is not None and len(v) != size:
            raise self.fail(path, f"must have {size} numbers, got {len(v)}")
        out = []
        for k, a in enumerate(v):
            if isinstance(a, bool) or not isinstance(a, (int, float)) or not math.isfinite(a):
                raise self.fail(f"{path}[{k}]", f"must be a finite number, got {type_name(a)} {a!r}")
            out.append(float(a))
        return tuple(out)

    def listof(self, v: Any, path: str) -> list:
        if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Sequence):
            raise self.fail(path, f"must be a list, got {type_name(v)}")
        return list(v)


def join_path(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def type_name(v: Any) -> str:
    return {dict: "mapping", list: "list", str: "string", type(None): "null", bool: "boolean",
            int: "integer", float: "number"}.get(type(v), type(v).__name__)


class _DuplicateKey(yaml.YAMLError):
    def __init__(self, key: Any, mark: Any) -> None:
        super().__init__(f"duplicate key {key!r}")
        self.problem = f"duplicate key {key!r}"
        self.problem_mark = mark


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys (PyYAML silently keeps the last one)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                dup = key in seen
            except TypeError:
                dup = False
            if dup:
                raise _DuplicateKey(key, key_node.start_mark)
            try:
                seen.add(key)
            except TypeError:
                pass
        return super().construct_mapping(node, deep=deep)


def read_yaml(p: Path, names: Callable[[], str] = lambda: "") -> Any:
    source = str(p)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissionError(f"{source}: file not found (a path{names()})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise MissionError(f"{source}: cannot read: {e}") from None
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise MissionError(f"{source}: <yaml>: {where}invalid YAML ({problem})") from None


def vehicle_id(ctx: Fields, v: Any, p: str, ids: tuple[int, ...]) -> None:
    """One of the mission's vehicles, by its MAVLink system id."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise ctx.fail(p, f"must be a vehicle's MAVLink system id (an integer), got {type_name(v)} {v!r}")
    if v not in ids:
        known = ", ".join(map(str, ids))
        raise ctx.fail(p, f"unknown vehicle id {v} (the mission's vehicles: {known})")


class Within(Fields):
    """A Fields whose errors in ``section`` (e.g. ``trajectory.speed``) are named under ``prefix``
    (``groups.sweep.trajectory.speed``): a group's own section parsed by the top level's parser."""

    def __init__(self, source: str, prefix: str, section: str) -> None:
        super().__init__(source)
        self.prefix, self.key = prefix, section

    def fail(self, path: str, problem: str) -> MissionError:
        if path == self.key or path.startswith((f"{self.key}.", f"{self.key}[")):
            path = f"{self.prefix}.{path}"
        return super().fail(path, problem)
