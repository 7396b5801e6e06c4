"""Validation of bus messages before anything reaches the planner.

Every failure raises :class:`BusMessageError` carrying a machine-readable ``reason`` (one of
:data:`REJECT_REASONS`, used as the key of the rejection counters), the offending ``field``, the
``value`` seen and what was ``expected``. The helpers here are shared by all message schemas.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Every reason a message can be rejected for (keys of the per-reason rejection counters).
REJECT_REASONS: tuple[str, ...] = (
    "payload_size",  # payload larger than BusLimits.max_payload_bytes
    "encoding",  # Zenoh encoding is not application/json
    "json",  # not UTF-8 / not JSON / not a JSON object / duplicate keys
    "schema",  # missing or different "schema" field
    "version",  # unsupported schema "version"
    "field",  # missing field, wrong type, bad string
    "non_finite",  # NaN or Inf in a numeric field
    "shape",  # array with the wrong shape
    "range",  # number outside its allowed range (negative ttl, non-unit quaternion, ...)
    "too_many_obstacles",
    "too_many_faces",
    "geometry",  # empty or unbounded polytope (rejected by flightstack.geometry.Polytope)
    "duplicate_id",
    "vehicle",  # vehicle name differs from the key / the subscriber's vehicle
    "frame",  # unsupported frame
    "stamp_future",  # stamp ahead of the receiver's clock by more than max_future_s
    "stamp_past",  # stamp older than max_past_s
    "out_of_order",  # stamp older than the last accepted snapshot's
)

_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class BusMessageError(ValueError):
    """A bus message failed validation.

    Attributes: ``reason`` (one of :data:`REJECT_REASONS`), ``field`` (dotted path into the message),
    ``value`` (what was found, abbreviated), ``expected`` (what was expected).
    """

    def __init__(self, reason: str, field: str, value: Any, expected: str) -> None:
        if reason not in REJECT_REASONS:
            raise AssertionError(f"unknown reject reason {reason!r}")
        self.reason = reason
        self.field = field
        self.value = value
        self.expected = expected
        super().__init__(f"{field}: got {_short(value)}, expected {expected} [{reason}]")


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class BusLimits:
    """Bounds enforced on every received message (all times in seconds)."""

    max_payload_bytes: int = 256 * 1024
    max_obstacles: int = 64
    max_faces: int = 32  # per H-rep polytope
    max_plan_steps: int = 201  # states in a plan message
    max_future_s: float = 0.5  # tolerated clock skew into the future
    max_past_s: float = 5.0  # oldest stamp accepted
    max_abs_coord_m: float = 1.0e4  # any position / offset
    max_speed_mps: float = 100.0  # obstacle / vehicle velocity norm
    max_text_chars: int = 256


def parse_json(payload: bytes | bytearray | memoryview | str, limits: BusLimits) -> dict[str, Any]:
    """Size-check and parse a JSON object; rejects NaN/Infinity literals and duplicate keys."""
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if len(raw) > limits.max_payload_bytes:
        raise BusMessageError("payload_size", "payload", f"{len(raw)} bytes", f"<= {limits.max_payload_bytes} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BusMessageError("json", "payload", raw[:40], f"UTF-8 text ({exc.reason})") from None

    def _no_constants(name: str) -> Any:
        raise BusMessageError("non_finite", "payload", name, "finite JSON numbers (no NaN/Infinity literals)")

    def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in pairs:
            if k in out:
                raise BusMessageError("json", k, "duplicate key", "each key once per object")
            out[k] = v
        return out

    try:
        obj = json.loads(text, parse_constant=_no_constants, object_pairs_hook=_no_duplicates)
    except BusMessageError:
        raise
    except (ValueError, RecursionError) as exc:
        raise BusMessageError("json", "payload", text[:40], f"valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise BusMessageError("json", "payload", type(obj).__name__, "a JSON object")
    return obj


def check_header(obj: dict[str, Any], schema: str, version: int) -> None:
    """``schema`` and ``version`` fields."""
    got = obj.get("schema")
    if got != schema:
        raise BusMessageError("schema", "schema", got, repr(schema))
    ver = obj.get("version")
    if isinstance(ver, bool) or not isinstance(ver, int) or ver != version:
        raise BusMessageError("version", "version", ver, f"{version}")


def get_field(obj: dict[str, Any], name: str, prefix: str = "", *, optional: bool = False) -> Any:
    if name not in obj or obj[name] is None:
        if optional:
            return None
        raise BusMessageError("field", prefix + name, "missing", "a value")
    return obj[name]


def get_name(obj: dict[str, Any], name: str, prefix: str = "", *, id_like: bool = False) -> str:
    """A vehicle name (``[A-Za-z0-9_-]``, used in Zenoh keys) or an obstacle id (also ``.``)."""
    v = get_field(obj, name, prefix)
    pattern = _ID_RE if id_like else _NAME_RE
    if not isinstance(v, str) or not pattern.match(v):
        raise BusMessageError("field", prefix + name, v, f"a string matching {pattern.pattern}")
    return v


def get_text(obj: dict[str, Any], name: str, limits: BusLimits, prefix: str = "", *, optional: bool = False,
             default: str = "") -> str:
    v = get_field(obj, name, prefix, optional=optional)
    if v is None:
        return default
    if not isinstance(v, str) or len(v) > limits.max_text_chars:
        raise BusMessageError("field", prefix + name, v, f"a string of <= {limits.max_text_chars} characters")
    return v


def get_bool(obj: dict[str, Any], name: str, prefix: str = "", *, optional: bool = False,
             default: bool = False) -> bool:
    v = get_field(obj, name, prefix, optional=optional)
    if v is None:
        return default
    if not isinstance(v, bool):
        raise BusMessageError("field", prefix + name, v, "true or false")
    return v


def get_int(obj: dict[str, Any], name: str, prefix: str = "", *, lo: int = 0, hi: int = 2**63 - 1) -> int:
    v = get_field(obj, name, prefix)
    if isinstance(v, bool) or not isinstance(v, int):
        raise BusMessageError("field", prefix + name, v, "an integer")
    if not lo <= v <= hi:
        raise BusMessageError("range", prefix + name, v, f"an integer in [{lo}, {hi}]")
    return v


def get_float(obj: dict[str, Any], name: str, prefix: str = "", *, optional: bool = False,
              lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False) -> float | None:
    v = get_field(obj, name, prefix, optional=optional)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BusMessageError("field", prefix + name, v, "a number")
    x = float(v)
    if not math.isfinite(x):
        raise BusMessageError("non_finite", prefix + name, v, "a finite number")
    if x < lo or x > hi or (lo_open and x <= lo):
        lo_b = "(" if lo_open else "["
        raise BusMessageError("range", prefix + name, v, f"a number in {lo_b}{lo}, {hi}]")
    return x


def get_array(obj: dict[str, Any], name: str, shape: tuple[int | None, ...], prefix: str = "", *,
              optional: bool = False, max_abs: float | None = None) -> np.ndarray | None:
    """A finite float64 array; ``None`` in ``shape`` is a free dimension (at least 1)."""
    v = get_field(obj, name, prefix, optional=optional)
    if v is None:
        return None
    field = prefix + name
    if not isinstance(v, list):
        raise BusMessageError("field", field, type(v).__name__, f"a JSON array of shape {_shape_str(shape)}")
    _check_nested_numbers(v, field, len(shape))
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (ValueError, TypeError):
        raise BusMessageError("shape", field, "ragged array", f"shape {_shape_str(shape)}") from None
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape, strict=False)) \
            or any(a == 0 for a in arr.shape):
        raise BusMessageError("shape", field, arr.shape, f"shape {_shape_str(shape)}")
    if not np.all(np.isfinite(arr)):
        raise BusMessageError("non_finite", field, "NaN/Inf entries", "finite numbers")
    if max_abs is not None and np.any(np.abs(arr) > max_abs):
        raise BusMessageError("range", field, float(np.max(np.abs(arr))), f"|x| <= {max_abs}")
    return arr


def _check_nested_numbers(v: Any, field: str, depth: int) -> None:
    """Reject strings/bools/objects inside numeric arrays (numpy would coerce some of them)."""
    stack = [(v, depth)]
    while stack:
        item, d = stack.pop()
        if d == 0:
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise BusMessageError("field", field, item, "numbers only")
        elif isinstance(item, list):
            stack.extend((x, d - 1) for x in item)
        else:
            raise BusMessageError("shape", field, item, f"a nested array of depth {depth}")


def _shape_str(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"


def check_stamp(stamp_s: float, now_s: float | None, limits: BusLimits, field: str = "stamp_s") -> None:
    """Reject stamps from the future (beyond clock skew) or the far past; skipped when ``now_s`` is None."""
    if now_s is None:
        return
    if stamp_s > now_s + limits.max_future_s:
        raise BusMessageError("stamp_future", field, stamp_s,
                              f"<= now + {limits.max_future_s} s (now = {now_s:.3f})")
    if stamp_s < now_s - limits.max_past_s:
        raise BusMessageError("stamp_past", field, stamp_s, f">= now - {limits.max_past_s} s (now = {now_s:.3f})")


def check_encoding(encoding: str | None) -> None:
    """Zenoh sample encoding must be application/json (optionally with a ``;schema`` suffix)."""
    if encoding is None:
        return
    if encoding.split(";", 1)[0].strip() != "application/json":
        raise BusMessageError("encoding", "encoding", encoding, "application/json")
