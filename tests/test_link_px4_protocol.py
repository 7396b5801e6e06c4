"""What real PX4 does on the link that our mock did not (tools/results/px4_sitl/behaviour.md): two COMMAND_ACKs per
mode change (ACCEPTED, then the real verdict) and EVENT messages (msgid 410). A small pymavlink peer plays PX4 on
127.0.0.1 against a real :class:`Commander`; every wait is bounded."""

from __future__ import annotations

import json
import logging
import os
import struct
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import events as ev
from flightstack.link import profiles as pf
from flightstack.link.commander import Commander, MavResult
from flightstack.link.connection import MavlinkConnection, mavutil_module

ROOT = Path(__file__).resolve().parents[1]
BEHAVIOUR = ROOT / "tools" / "results" / "px4_sitl" / "behaviour.json"
PX4_EVENTS = Path(os.environ.get("PX4_SITL_DIR", "/nonexistent")) / "PX4/build/px4_sitl_default/events/all_events.json"


class EventMessage(mavlink.MAVLink_message):
    """MAVLink EVENT (410) as common.xml defines it (pymavlink 2.4.50 lacks it): packed by pymavlink with its
    CRC extra (160, as PX4's generated mavlink_msg_event.h) and MAVLink 2's trailing-zero truncation."""

    id = ev.MSGID_EVENT
    msgname = "EVENT"
    crc_extra = 160
    unpacker = struct.Struct("<IIHBBB40s")

    def __init__(self, event_id: int, t_ms: int, sequence: int, log_levels: int, arguments: bytes) -> None:
        super().__init__(self.id, self.msgname)
        self._fieldnames = ["id", "event_time_boot_ms", "sequence", "destination_component", "destination_system",
                            "log_levels", "arguments"]
        self._instance_field = None
        self.fields = (event_id, t_ms, sequence, 0, 0, log_levels, arguments.ljust(40, b"\0"))

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:  # noqa: ANN001 - pymavlink's signature
        return self._pack(mav, self.crc_extra, self.unpacker.pack(*self.fields), force_mavlink1=force_mavlink1)


class Px4Peer:
    """Plays PX4 on a udpout socket: 1 Hz heartbeats (AUTO.LOITER), DO_SET_MODE answered by two ACKs (ACCEPTED
    after ``first_ms``, then ``verdict`` after ``verdict_ms``, as PX4's MAVLink receiver and commander do)."""

    def __init__(self, port: int, verdict: int, first_ms: float = 2.0, verdict_ms: float = 12.0) -> None:
        mavutil = mavutil_module()
        self.m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.verdict, self.first_ms, self.verdict_ms = verdict, first_ms, verdict_ms
        self.n_mode_commands = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True)

    def send(self, msg) -> None:  # noqa: ANN001
        with self._lock:
            self.m.mav.send(msg)

    def _heartbeat(self) -> None:
        with self._lock:
            self.m.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 29, (3 << 24) | (4 << 16),
                                      mavlink.MAV_STATE_STANDBY)

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                self._heartbeat()
                next_hb = time.monotonic() + 1.0
            m = self.m.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.05)
            if m is None or m.command != mavlink.MAV_CMD_DO_SET_MODE:
                continue
            self.n_mode_commands += 1
            t0 = time.monotonic()
            time.sleep(self.first_ms / 1e3)
            with self._lock:
                self.m.mav.command_ack_send(m.command, mavlink.MAV_RESULT_ACCEPTED)
            time.sleep(max(0.0, (self.verdict_ms / 1e3) - (time.monotonic() - t0)))
            if self.verdict is not None:
                with self._lock:
                    self.m.mav.command_ack_send(m.command, self.verdict)

    def __enter__(self) -> Px4Peer:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join(timeout=2.0)
        self.m.close()


@pytest.mark.parametrize(("verdict", "expected"), [
    (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, MavResult.TEMPORARILY_REJECTED),  # armed, no setpoint: PX4 refuses
    (mavlink.MAV_RESULT_ACCEPTED, MavResult.ACCEPTED),
    (None, MavResult.ACCEPTED),  # one ack only (ArduPilot, the mock): the settle window just passes
])
def test_set_mode_takes_px4s_last_ack_not_the_first_accepted(free_udp_port, verdict, expected):
    with MavlinkConnection(f"udpin://127.0.0.1:{free_udp_port}") as conn, \
            Commander(conn, heartbeat_hz=0, timesync_hz=0) as cmd, Px4Peer(free_udp_port, verdict) as peer:
        cmd.wait_heartbeat(timeout_s=5.0)
        assert isinstance(cmd.profile, pf.PX4Profile)
        r = cmd.set_mode(pf.FlightMode.OFFBOARD, timeout_s=1.0)
        assert r.result == expected, r
        assert r.attempts == 1 and peer.n_mode_commands == 1
        assert r.accepted == (expected == MavResult.ACCEPTED)


def test_set_mode_verdict_late_under_load_within_the_window(free_udp_port):
    """The verdict 18 ms after ACCEPTED plus scheduling delay (measured 3-18 ms after sending): still taken."""
    with MavlinkConnection(f"udpin://127.0.0.1:{free_udp_port}") as conn, \
            Commander(conn, heartbeat_hz=0, timesync_hz=0) as cmd, \
            Px4Peer(free_udp_port, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, first_ms=14.0, verdict_ms=80.0):
        cmd.wait_heartbeat(timeout_s=5.0)
        assert cmd.set_mode(pf.FlightMode.OFFBOARD).result == MavResult.TEMPORARILY_REJECTED


def _real_events() -> list[dict]:
    return json.loads(BEHAVIOUR.read_text())["runs"][0]["pymavlink"]["events"]


def test_shipped_metadata_names_every_event_real_px4_sent():
    meta = json.loads(ev.EVENTS_FILE.read_text(encoding="utf-8"))
    assert "a70a5583931d3294018417afe59dfa3b0e23b07d" in meta["_source"] and "BSD-3-Clause" in meta["_source"]
    dec = ev.EventDecoder()
    for e in _real_events():
        frame = ev.EventFrame(e["id"], e["event_time_boot_ms"], e["sequence"], 0, 0, e["log_levels"],
                              bytes.fromhex(e["arguments_hex"]).ljust(40, b"\0"))
        d = dec.decode(frame)
        assert d.known and e["name"].startswith(d.name + ": "), (e, d)
    by_id = {e["id_hex"]: e for e in _real_events()}
    d = dec.decode(ev.EventFrame(0x01dedbd0, 0, 0, 0, 0, by_id["0x01dedbd0"]["log_levels"],
                                 bytes.fromhex(by_id["0x01dedbd0"]["arguments_hex"]).ljust(40, b"\0")))
    assert d.text == "Failsafe activated: switching to Position mode" and d.args == (393216, 2)
    assert d.level == "critical"
    d = dec.decode(ev.EventFrame(0x0190caf3, 0, 0, 0, 0, 102, b"\x04".ljust(40, b"\0")))
    assert d.name == "default/commander_armed_by" and d.text == "Armed by external command" and d.level == "info"


@pytest.mark.skipif(not PX4_EVENTS.is_file(), reason=f"no PX4 build at {PX4_EVENTS} (set PX4_SITL_DIR)")
def test_shipped_metadata_is_what_the_script_makes_from_px4s_build(tmp_path):
    out = tmp_path / "px4_events.json"
    assert ev.main(["--write", str(out), "--from", str(PX4_EVENTS),
                    "--px4-commit", "a70a5583931d3294018417afe59dfa3b0e23b07d"]) == 0
    assert out.read_text(encoding="utf-8") == ev.EVENTS_FILE.read_text(encoding="utf-8"), \
        "stale: python -m flightstack.link.events --write flightstack/link/px4_events.json --from ... --px4-commit ..."


def test_real_event_frames_over_udp_are_logged_by_name_and_counted(free_udp_port, caplog):
    """PX4's EVENT frames (ids and arguments as real PX4 SITL sent them), packed by pymavlink and sent over
    loopback UDP, reach the Commander as pymavlink's UNKNOWN_410, are logged by name with their arguments, and
    counted; an unknown id is logged and counted by id; a malformed frame neither raises nor counts."""
    by_id = {e["id_hex"]: e for e in _real_events()}
    sent = [by_id[h] for h in ("0x0190caf3", "0x01a04397", "0x01dedbd0", "0x01414569", "0x012f1dc7")]
    caplog.set_level(logging.INFO, logger="flightstack.link.events")
    with MavlinkConnection(f"udpin://127.0.0.1:{free_udp_port}") as conn, \
            Commander(conn, heartbeat_hz=0, timesync_hz=0) as cmd, \
            Px4Peer(free_udp_port, mavlink.MAV_RESULT_ACCEPTED) as peer:
        cmd.wait_heartbeat(timeout_s=5.0)
        for seq, e in enumerate(sent):
            peer.send(EventMessage(e["id"], 1000 + seq, seq, e["log_levels"], bytes.fromhex(e["arguments_hex"])))
        peer.send(EventMessage(0x01abcdef, 2000, 7, 0x66, b"\x01\x02"))  # not in PX4's metadata
        peer.send(EventMessage(0x01abcdef, 2000, 7, 0x66, b"\x01\x02"))  # the same event re-sent: counted once
        deadline = time.monotonic() + 5.0
        while cmd.events.summary()["n"] < len(sent) + 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        s = cmd.events.summary()
    assert s["n"] == len(sent) + 1 and s["unknown"] == 1 and s["errors"] == 0, s
    assert s["by_name"]["default/commander_failsafe_enter_generic"] == 1 and s["by_name"]["0x01abcdef"] == 1
    text = caplog.text
    assert "PX4 event: default/commander_armed_by: Armed by external command (args 4; info)" in text
    assert "PX4 event: default/commander_modeswitch_not_avail: Switching to mode 'Offboard' is currently not " \
           "possible (args 393216, 7; critical)" in text
    assert "PX4 event: default/commander_failsafe_enter_generic: Failsafe activated: switching to Position mode " \
           "(args 393216, 2; critical)" in text
    assert "PX4 event: default/commander_takeoff_detected: Takeoff detected (no args; info)" in text
    assert "PX4 event: unknown id 0x01abcdef (args 0102)" in text
    failsafe = [r for r in caplog.records if "commander_failsafe_enter_generic" in r.getMessage()]
    assert failsafe and failsafe[0].levelno == logging.WARNING


def test_malformed_event_frame_is_counted_not_raised():
    class Raw:
        data = b"\x00\x01"

    dec = ev.EventDecoder()
    assert dec.handle_unknown(Raw()) is None and dec.summary()["errors"] == 1 and dec.summary()["n"] == 0
    dec = ev.EventDecoder(metadata={})  # no metadata at all: every event by id
    d = dec.handle(ev.EventFrame(0x01dedbd0, 0, 0, 0, 0, 0x42, b"\x00" * 40))
    assert not d.known and dec.summary()["by_name"] == {"0x01dedbd0": 1}
