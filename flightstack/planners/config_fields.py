"""Validation of the planners' config dataclasses from their :func:`flightstack.params.param` metadata.

Every field declared with ``param(default, doc=, unit=, lo=, hi=, lo_open=, choices=)`` is checked in the
dataclass's ``__post_init__`` by :func:`validate_fields`: the type of the annotation (``int``, ``float``, ``bool``,
``str``; ``X | None`` also allows None; ``tuple[float, ...]`` checks every entry against the range) and the range
or choices. Errors are :class:`~flightstack.params.ParamError` (a ``ValueError``) naming ``Class.field``, the value
and what was expected. :func:`config_from_dict` builds a config from a mapping (unknown keys refused).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from functools import cache
from typing import Any, TypeVar

from flightstack.params import ParamError

__all__ = ["config_from_dict", "validate_fields"]

C = TypeVar("C")


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _split_optional(tp: Any) -> tuple[Any, bool]:
    """``(X, True)`` for ``X | None``, else ``(tp, False)``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _expect(tp: Any, meta: dict[str, Any], optional: bool) -> str:
    """What a field expects, in words: "an int >= 1", "None or a finite number >= 0", "one of 'a', 'b'"."""
    if meta.get("choices") is not None:
        text = "one of " + ", ".join(repr(c) for c in meta["choices"])
    else:
        text = {int: "an int", float: "a finite number", bool: "true/false", str: "a string"}.get(tp, "a value")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and hi is not None:
            text += f" in {'(' if meta.get('lo_open') else '['}{lo:g}, {hi:g}]"
        elif lo is not None:
            text += f" {'>' if meta.get('lo_open') else '>='} {lo:g}"
        elif hi is not None:
            text += f" <= {hi:g}"
    return f"None or {text}" if optional else text


def _ok(v: Any, tp: Any, meta: dict[str, Any]) -> bool:
    if tp is int and (isinstance(v, bool) or not isinstance(v, int)):
        return False
    if tp is float and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
        return False
    if tp in (bool, str) and not isinstance(v, tp):
        return False
    if meta.get("choices") is not None:
        return v in meta["choices"]
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (v < lo or (meta.get("lo_open") and v <= lo)):
        return False
    return not (hi is not None and v > hi)


def validate_fields(obj: Any) -> None:
    """Check every field of the dataclass instance ``obj`` that has param metadata (module docstring)."""
    cls = type(obj)
    hints = _hints(cls)
    for f in dataclasses.fields(obj):
        meta = dict(f.metadata)
        if not meta:
            continue
        key = f"{cls.__name__}.{f.name}"
        value = getattr(obj, f.name)
        tp, optional = _split_optional(hints[f.name])
        if value is None and optional:
            continue
        if typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            elem = args[0] if args and args[0] in (int, float) else float
            n = None if len(args) == 2 and args[1] is Ellipsis else len(args)
            each = _expect(elem, meta, False)
            expect = f"{n} entries, each {each}" if n is not None else f"a tuple, each entry {each}"
            if optional:
                expect = f"None or {expect}"
            if (not isinstance(value, (tuple, list)) or (n is not None and len(value) != n)
                    or not all(_ok(v, elem, meta) for v in value)):
                raise ParamError(f"{key}: {value!r}, expected {expect}")
            continue
        if value is None or not _ok(value, tp, meta):
            raise ParamError(f"{key}: {value!r}, expected {_expect(tp, meta, optional)}")


def config_from_dict(cls: type[C], d: dict[str, Any]) -> C:
    """``cls(**d)`` for a config dataclass; lists become tuples; unknown keys raise ``ValueError`` naming them."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ParamError(f"{cls.__name__}: unknown option(s) {unknown}; known: {sorted(known)}")
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})
