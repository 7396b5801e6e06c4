"""Declarative parameters: one dataclass field per setting with its doc line, unit, range and default.

The style of PX4's parameter metadata (description, unit, min, max, default), used by every config in the
project (onboard, planners, mock autopilot): declare a field with :func:`param`, validate a mapping with
:func:`build_section`, document it with :func:`param_table` / :func:`dumps_toml_section`. Errors are
:class:`ParamError` (a ``ValueError``) naming the key, the value and what was expected.

Imports nothing but the standard library, so the math core and the adapters can both use it.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import field
from typing import Any

__all__ = ["ParamError", "param", "check_value", "build_section", "toml_value", "param_table",
           "dumps_toml_section"]


class ParamError(ValueError):
    """Invalid setting; the message names the key, the value and what was expected."""


def param(default: Any, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
          choices: tuple[Any, ...] | None = None, doc: str = "", unit: str = "") -> Any:
    """A dataclass field with its metadata: ``doc`` (one line), ``unit`` (``"m"``, ``"s"``, ``"m/s"``, ...),
    range ``[lo, hi]`` (``lo_open``: ``> lo``), allowed ``choices``. Lists, dicts and tuples of lists get a
    default factory (a fresh copy per instance)."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "doc": doc, "unit": unit}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


def _type_name(t: Any) -> str:
    return {str: "a string", int: "an integer", float: "a number", bool: "true/false", list: "an array",
            dict: "a table"}.get(t, str(t))


def check_value(key: str, value: Any, tp: Any, meta: dict[str, Any], error: type[Exception] = ParamError) -> Any:
    """``value`` checked against the type ``tp`` (float, int, str, bool, list of str, dict; other types pass
    unchecked) and ``meta`` (range, choices); ints become floats for float fields. Raises ``error``."""
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise error(f"{key}: expected {_type_name(float)}, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise error(f"{key}: expected a finite number, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise error(f"{key}: expected {_type_name(int)}, got {type(value).__name__} {value!r}")
    elif tp in (str, bool, list, dict):
        if not isinstance(value, tp) or (tp is not bool and isinstance(value, bool)):
            raise error(f"{key}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
        if tp is list and not all(isinstance(v, str) for v in value):
            raise error(f"{key}: expected an array of strings, got {value!r}")
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if choices is not None and value not in choices:
        raise error(f"{key}: {value!r} is not one of {', '.join(repr(c) for c in choices)}")
    if value is not None and lo is not None and (value < lo or (meta.get("lo_open") and value <= lo)):
        op = ">" if meta.get("lo_open") else ">="
        raise error(f"{key}: {value!r} out of range (expected {op} {lo})")
    if value is not None and hi is not None and value > hi:
        raise error(f"{key}: {value!r} out of range (expected <= {hi})")
    return value


def build_section(name: str, cls: type, table: Any, error: type[Exception] = ParamError) -> Any:
    """An instance of the dataclass ``cls`` from the mapping ``table`` (missing keys take their defaults);
    every key checked with :func:`check_value`; keys are reported as ``name.key``."""
    if not isinstance(table, dict):
        raise error(f"[{name}]: expected a table, got {type(table).__name__} {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            raise error(f"unknown key '{name}.{key}' (known keys in [{name}]: {', '.join(fields)})")
        kwargs[key] = check_value(f"{name}.{key}", value, hints[key], dict(fields[key].metadata), error)
    return cls(**kwargs)


def toml_value(v: Any) -> str:
    """``v`` as a TOML value (bool, str, int, float, list/tuple, dict). ``None`` has no TOML form: ValueError."""
    if v is None:
        raise ValueError("TOML has no null: leave the key out to keep its default")
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    return str(v)


def _range_text(meta: dict[str, Any]) -> str:
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if choices is not None:
        return "one of " + ", ".join(repr(c) for c in choices)
    parts = []
    if lo is not None:
        parts.append(f"{'>' if meta.get('lo_open') else '>='} {lo}")
    if hi is not None:
        parts.append(f"<= {hi}")
    return ", ".join(parts)


def param_table(cls: type) -> list[dict[str, Any]]:
    """One row per field of the dataclass ``cls``: name, default, unit, range, doc (for docs and tests)."""
    rows = []
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata)
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)  # type: ignore[misc]
        rows.append({"name": f.name, "default": default, "unit": meta.get("unit", ""),
                     "range": _range_text(meta), "doc": meta.get("doc", "")})
    return rows


def dumps_toml_section(name: str, obj: Any, *, comments: bool = True) -> str:
    """The dataclass instance ``obj`` as a TOML table ``[name]``; with ``comments`` each key is preceded by
    ``# doc (unit; range)``. Keys whose value is None are written as a comment (TOML has no null)."""
    lines = [f"[{name}]"]
    for f in dataclasses.fields(obj):
        meta = dict(f.metadata)
        v = getattr(obj, f.name)
        if comments:
            extra = "; ".join(x for x in (meta.get("unit", ""), _range_text(meta)) if x)
            text = meta.get("doc", "") + (f" ({extra})" if extra else "")
            if text:
                lines.append(f"# {text}")
        lines.append(f"# {f.name} = (unset)" if v is None else f"{f.name} = {toml_value(v)}")
    return "\n".join(lines) + "\n"
