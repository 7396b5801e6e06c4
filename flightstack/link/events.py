"""PX4's EVENT messages (MAVLink 410): decoded by name, with their arguments, for the onboard log.

PX4 reports arming refusals, mode-switch refusals, failsafes, takeoff and landing as EVENT messages (beside or
instead of STATUSTEXT; measured on PX4 SITL, tools/results/px4_sitl/behaviour.md). pymavlink 2.4.50 has no EVENT
class, so the frame arrives as ``UNKNOWN_410`` and its payload is unpacked here (MAVLink 2 trims trailing zeros).

An event id is ``component << 24 | sub id``; PX4's build lists the sub ids per component in
``build/<target>/events/all_events.json`` (names, message templates, argument types, enums). The package data
``px4_events.json`` is a trimmed copy of it (no descriptions, no translations), made by::

    python -m flightstack.link.events --write flightstack/link/px4_events.json \\
        --from $PX4_SITL_DIR/PX4/build/px4_sitl_default/events/all_events.json --px4-commit <sha>

Its ``_source`` entry says where it came from (PX4 is BSD-3-Clause, (c) the PX4 Development Team). An id that is
not in it is logged and counted by id.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

MSGID_EVENT = 410
EVENTS_FILE = Path(__file__).with_name("px4_events.json")
PAYLOAD_LEN = 53  # id, event_time_boot_ms (u32), sequence (u16), destination component/system, log_levels, args[40]
HEADER_LEN_V2 = 10  # STX, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
_BASE = {"uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I", "int32_t": "i",
         "uint64_t": "Q", "int64_t": "q", "float": "f"}
# the events protocol's log levels (log_levels: internal << 4 | external); 8: not shown (the report groups)
LOG_LEVELS = ("emergency", "alert", "critical", "error", "warning", "notice", "info", "debug", "disabled")
REPORT_GROUPS = ("arming_check/", "health/")  # PX4 re-sends these groups every ~2 s
_PLACEHOLDER = re.compile(r"\{(\d+)(?::([^}]*))?\}")


def source_ids(m: Any) -> tuple[int, int]:
    """(system, component) of a pymavlink message; for ``UNKNOWN_<id>`` (header not parsed: 0, 0) from its frame."""
    data = getattr(m, "data", None)
    if m.get_type().startswith("UNKNOWN_") and isinstance(data, (bytes, bytearray)) and len(data) >= HEADER_LEN_V2 \
            and data[0] == 0xFD:
        return int(data[5]), int(data[6])
    return int(m.get_srcSystem()), int(m.get_srcComponent())


@dataclass(frozen=True)
class EventFrame:
    """One EVENT as received (raw)."""

    id: int
    event_time_boot_ms: int
    sequence: int
    destination_component: int
    destination_system: int
    log_levels: int
    arguments: bytes

    @classmethod
    def from_payload(cls, payload: bytes) -> EventFrame:
        p = bytes(payload)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\0")
        eid, t_ms, seq, dcomp, dsys, levels = struct.unpack_from("<IIHBBB", p)
        return cls(eid, t_ms, seq, dcomp, dsys, levels, p[13:PAYLOAD_LEN])

    @classmethod
    def from_unknown(cls, m: Any) -> EventFrame:
        """From pymavlink's ``UNKNOWN_410`` message (its ``data`` is the whole MAVLink 2 frame)."""
        buf = bytes(m.data)
        if len(buf) < HEADER_LEN_V2 or buf[0] != 0xFD:
            raise ValueError(f"EVENT frame: {len(buf)} bytes, first byte {buf[:1].hex()}: expected a MAVLink 2 frame")
        return cls.from_payload(buf[HEADER_LEN_V2:HEADER_LEN_V2 + buf[1]])

    @property
    def external_level(self) -> str:
        return LOG_LEVELS[self.log_levels & 0x0F] if (self.log_levels & 0x0F) < len(LOG_LEVELS) else "?"


@dataclass(frozen=True)
class DecodedEvent:
    """An event with its name (``group/name``; ``""`` when the id is unknown), text and arguments."""

    id: int
    name: str
    text: str
    args: tuple[Any, ...]
    level: str

    @property
    def known(self) -> bool:
        return bool(self.name)

    def log_line(self) -> str:
        if not self.known:
            return f"PX4 event: unknown id 0x{self.id:08x} (args {self.args[0] if self.args else ''})"
        args = ("args " + ", ".join(repr(a) for a in self.args)) if self.args else "no args"
        return f"PX4 event: {self.name}: {self.text} ({args}; {self.level})"


class EventDecoder:
    """Decodes EVENT frames with the trimmed metadata (``px4_events.json`` by default) and counts them."""

    def __init__(self, metadata: dict[str, Any] | None = None) -> None:
        if metadata is None:
            try:
                metadata = json.loads(EVENTS_FILE.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:  # never fail the link over the log's metadata
                logger.warning("PX4 event metadata %s unreadable (%s): events are logged by id", EVENTS_FILE, exc)
                metadata = {}
        self.events: dict[str, dict[str, Any]] = metadata.get("events", {})
        self.enums: dict[str, dict[str, Any]] = metadata.get("enums", {})
        self.counts: Counter[str] = Counter()
        self.n_unknown = 0
        self.n_errors = 0
        self._last: tuple[int, int] | None = None  # (sequence, id) of the previous event
        self._reports: dict[int, bytes] = {}  # id -> arguments of the last arming/health report event

    def decode(self, frame: EventFrame) -> DecodedEvent:
        meta = self.events.get(f"0x{frame.id:08x}")
        if meta is None:
            return DecodedEvent(frame.id, "", "", (frame.arguments.rstrip(b"\0").hex(),), frame.external_level)
        args = self._unpack(meta.get("args", []), frame.arguments)
        text = _PLACEHOLDER.sub(lambda mt: self._fmt(mt, args, meta.get("args", [])), meta.get("message", ""))
        return DecodedEvent(frame.id, meta["name"], text.replace("\\", ""), tuple(args), frame.external_level)

    def handle(self, frame: EventFrame) -> DecodedEvent:
        """Decode, count (by name, unknown ids as ``0x...``) and log one event; a duplicate (same sequence,
        re-sent) is decoded but not counted again."""
        ev = self.decode(frame)
        dup = self._last == (frame.sequence, frame.id)
        self._last = (frame.sequence, frame.id)
        if not dup:
            self.counts[ev.name or f"0x{ev.id:08x}"] += 1
            self.n_unknown += 0 if ev.known else 1
        level = logging.WARNING if ev.level in LOG_LEVELS[:5] else logging.INFO
        if ev.name.startswith(REPORT_GROUPS):  # re-sent every ~2 s while it holds: log a change only
            key = frame.arguments
            level = level if self._reports.get(frame.id) != key else logging.DEBUG
            self._reports[frame.id] = key
        logger.log(level, "%s", ev.log_line())
        return ev

    def handle_unknown(self, m: Any) -> DecodedEvent | None:
        """:meth:`handle` for pymavlink's ``UNKNOWN_410`` message; a malformed frame is counted, never raised."""
        try:
            return self.handle(EventFrame.from_unknown(m))
        except (ValueError, TypeError, IndexError, struct.error) as exc:
            self.n_errors += 1
            logger.debug("PX4 event frame not decoded: %s", exc)
            return None

    def summary(self) -> dict[str, Any]:
        return {"n": int(sum(self.counts.values())), "unknown": self.n_unknown, "errors": self.n_errors,
                "by_name": dict(self.counts.most_common())}

    def _unpack(self, specs: list[list[str]], raw: bytes) -> list[Any]:
        out: list[Any] = []
        off = 0
        for _name, typ in specs:
            base = self.enums.get(typ, {}).get("type", typ)
            code = _BASE.get(base)
            if code is None or off + struct.calcsize(code) > len(raw):
                break
            (v,) = struct.unpack_from("<" + code, raw, off)
            off += struct.calcsize(code)
            out.append(round(v, 6) if isinstance(v, float) else v)
        return out

    def _fmt(self, mt: re.Match[str], args: list[Any], specs: list[list[str]]) -> str:
        i = int(mt.group(1)) - 1
        if not 0 <= i < len(args):
            return mt.group(0)
        v = args[i]
        enum = self.enums.get(specs[i][1]) if i < len(specs) else None
        if enum is not None:
            entries = enum.get("entries", {})
            if enum.get("bitfield"):
                names = [n for k, n in entries.items() if int(k) and int(v) & int(k) == int(k)]
                return "|".join(names) if names else str(v)
            return entries.get(str(int(v)), str(v))
        spec = mt.group(2) or ""
        m = re.match(r"\.(\d+)", spec)
        if isinstance(v, float) and m:
            return f"{v:.{int(m.group(1))}f}" + spec[m.end():].lstrip("_v")
        return str(v) + (spec[m.end():] if m else spec).replace("_v", "")


def trim_metadata(all_events: dict[str, Any], source: str) -> dict[str, Any]:
    """The trimmed metadata from PX4's ``all_events.json``: ``events`` (``0x<id>`` -> name ``group/name``, message,
    args ``[name, type]``) and ``enums`` (type -> base type, bitfield, value -> short text), both components."""
    events: dict[str, Any] = {}
    enums: dict[str, Any] = {}
    for comp_key, comp in sorted(all_events.get("components", {}).items(), key=lambda kv: int(kv[0])):
        ns = comp.get("namespace", "")
        for ename, e in comp.get("enums", {}).items():
            texts = {k: (v.get("description") or v.get("name", k)) for k, v in e.get("entries", {}).items()}
            entry = {"type": e["type"], "bitfield": bool(e.get("is_bitfield", False)), "entries": texts}
            enums[ename] = entry
            enums[f"{ns}::{ename}"] = entry
        for group, g in comp.get("event_groups", {}).items():
            for sub_id, ev in g.get("events", {}).items():
                eid = (int(comp_key) << 24) | int(sub_id)
                events[f"0x{eid:08x}"] = {"name": f"{group}/{ev['name']}", "message": ev.get("message", ""),
                                          "args": [[a.get("name", ""), a["type"]] for a in ev.get("arguments", [])]}
    used = {t for ev in events.values() for _n, t in ev["args"]}
    return {"_source": source, "events": dict(sorted(events.items())),
            "enums": {k: v for k, v in sorted(enums.items()) if k in used}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Write the trimmed PX4 event metadata (package data) from PX4's build")
    ap.add_argument("--write", required=True, help="output JSON (flightstack/link/px4_events.json)")
    ap.add_argument("--from", dest="src", required=True, help="PX4 build/<target>/events/all_events.json")
    ap.add_argument("--px4-commit", required=True, help="the PX4 commit the build is from")
    a = ap.parse_args(argv)
    src = json.loads(Path(a.src).read_text(encoding="utf-8"))
    source = (f"Trimmed from PX4's build events/all_events.json (PX4-Autopilot commit {a.px4_commit}; PX4 is "
              "BSD-3-Clause, Copyright (c) the PX4 Development Team): event names, message templates, argument "
              "types and enums only. Regenerate: python -m flightstack.link.events --write "
              "flightstack/link/px4_events.json --from <PX4>/build/px4_sitl_default/events/all_events.json "
              "--px4-commit <sha>")
    out = trim_metadata(src, source)
    lines = ["{", f'"_source": {json.dumps(out["_source"])},']
    for key in ("events", "enums"):  # one entry a line: diffs stay readable
        items = [f"{json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}" for k, v in out[key].items()]
        lines += [f'"{key}": {{', ",\n".join(items), "}" + ("," if key == "events" else "")]
    Path(a.write).write_text("\n".join(lines + ["}"]) + "\n", encoding="utf-8")
    logger.info("wrote %d events, %d enums to %s", len(out["events"]), len(out["enums"]), a.write)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
