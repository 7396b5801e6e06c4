"""ArduCopter's command handling for the mock autopilot: COMMAND_LONG / COMMAND_INT (arm, mode, takeoff, land,
message intervals and requests), REQUEST_DATA_STREAM; a part of
:class:`sim.autopilot_ardupilot.ArduCopterPersonality` (see that module for the ArduPilot semantics)."""

from __future__ import annotations

import functools
import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from flightstack.link.commander import FORCE_DISARM_MAGIC
from sim.autopilot_ardupilot_modes import (
    ALT_HOLD,
    ARDUCOPTER_VERSION,
    ARMABLE_MODES,
    CAPABILITIES,
    DEFAULT_STREAM_RATES_HZ,
    GUIDED,
    INTERVAL_MESSAGES,
    LAND,
    LOITER,
    MODE_NAMES,
    RTL,
    SIMULATED_MODES,
    STREAM_GROUPS,
    USER_TAKEOFF_NAV,
    Takeoff,
)


class ArduCopterCommands:
    """The commands part of the ArduCopter personality (a mixin: ``ap``, the mode and takeoff state and the
    helpers ``_hold_here``, ``_flight_mode``, ``_send_heartbeat`` are the personality's)."""

    def _on_command(self, m: Any) -> None:
        ap = self.ap
        cmd = int(m.command)
        p = [float(v) for v in (m.param1, m.param2, m.param3, m.param4,
                                getattr(m, "param5", getattr(m, "x", 0)), getattr(m, "param6", getattr(m, "y", 0)),
                                getattr(m, "param7", getattr(m, "z", 0)))]
        post = None
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._cmd_arm(p)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            result = self._set_mode_common(int(p[0]), int(p[1]), "command")
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = self._cmd_takeoff(p)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = self._set_mode(LAND, "land command")
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self._set_mode(RTL, "rtl command")
        elif cmd == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            result = self._set_mode(LOITER, "loiter command")
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._cmd_message_interval(p)
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result, post = self._cmd_request_message(int(p[0]))
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            result, post = mavlink.MAV_RESULT_ACCEPTED, ap._send_home_position
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, post = mavlink.MAV_RESULT_ACCEPTED, self._send_autopilot_version
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        ap._send("command_ack", cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if post is not None:
            post()
        ap._event("command", command=cmd, result=result)

    def _cmd_arm(self, p: list[float]) -> int:
        ap = self.ap
        if p[0] >= 0.5:
            if ap.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if ap.faults.deny_arm:
                ap._statustext(mavlink.MAV_SEVERITY_WARNING, "PreArm: simulated pre-arm check failure")
                ap._event("arm_denied", reason="pre-arm checks")
                return mavlink.MAV_RESULT_FAILED
            if self.copter_mode not in ARMABLE_MODES:
                ap._statustext(mavlink.MAV_SEVERITY_WARNING, "Arm: Mode not armable")
                ap._event("arm_denied", reason=f"mode {self.mode_name} not armable")
                return mavlink.MAV_RESULT_FAILED
            if not self.land_complete:
                ap._event("arm_denied", reason="not landed")
                return mavlink.MAV_RESULT_FAILED
            self._set_armed(True, "gcs")
            return mavlink.MAV_RESULT_ACCEPTED
        if not ap.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.land_complete and int(round(p[1])) != FORCE_DISARM_MAGIC:
            ap._event("disarm_denied", reason="in air")
            return mavlink.MAV_RESULT_FAILED
        self._set_armed(False, "gcs")
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_armed(self, armed: bool, why: str) -> None:
        ap = self.ap
        if armed == ap.armed:
            return
        ap.armed = armed
        ap.plant.set_armed(armed)
        ap._armed_since = ap.t_s if armed else None
        self._disarm_timer_s = ap.t_s if armed else None
        if not armed:
            self.takeoff = None
        self._hold_here()
        ap._event("armed" if armed else "disarmed", mode=self.mode_name, reason=why)
        self._next_heartbeat = ap.t_s  # announce at once

    def _set_mode_common(self, base_mode: int, custom_mode: int, source: str) -> int:
        """GCS_MAVLINK::_set_mode_common: the custom-mode flag selects a copter mode number."""
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.ap._reject("set mode", "no custom-mode flag")
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self._set_mode(custom_mode, source)

    def _set_mode(self, number: int, source: str) -> int:
        ap = self.ap
        if number not in MODE_NAMES or number not in SIMULATED_MODES:
            ap._statustext(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {MODE_NAMES.get(number, number)} failed")
            ap._event("mode_denied", mode=number, reason="unknown or not simulated")
            return mavlink.MAV_RESULT_FAILED
        if number == self.copter_mode:
            return mavlink.MAV_RESULT_ACCEPTED
        old = self.mode_name
        self.copter_mode = number
        ap.mode = self._flight_mode(number)
        ap._mode_entered_s = ap.t_s
        self._rtl_landing = False
        self.takeoff = None  # a mode change ends a takeoff (still landed: the vehicle stays on the ground)
        if number == GUIDED:
            self.submode = "stop"  # ModeGuided::init: velaccel with zero targets
            self.target, self.angle = None, None
            self.target_s = ap.t_s
        self._hold_here()
        ap._event("mode", old=old, new=self.mode_name, source=source)
        self._next_heartbeat = ap.t_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, p: list[float]) -> int:
        ap = self.ap
        alt_rel = p[6]
        must_navigate = p[2] == 0.0
        allowed = USER_TAKEOFF_NAV | (set() if must_navigate else {ALT_HOLD})
        reason = None
        if ap.faults.deny_takeoff:
            reason = "deny-takeoff fault"
        elif not ap.armed:
            reason = "not armed"
        elif not self.land_complete:
            reason = "already flying"
        elif self.copter_mode not in allowed:
            reason = f"mode {self.mode_name} has no user takeoff"
        elif not (math.isfinite(alt_rel) and ap.home_enu_m[2] + alt_rel > ap.plant.state.pos_enu_m[2]):
            reason = f"altitude {alt_rel} m above home is not above the vehicle"
        if reason:
            ap._event("takeoff_denied", reason=reason)
            return mavlink.MAV_RESULT_FAILED
        st = ap.plant.state
        self.takeoff = Takeoff(target_z=float(ap.home_enu_m[2] + alt_rel), start_s=ap.t_s,
                                ramp_z=float(st.pos_enu_m[2]))
        if self.copter_mode == GUIDED:
            self.submode = "takeoff"
        self._hold_here()
        self._disarm_timer_s = None
        ap._event("takeoff", alt_rel_m=alt_rel)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_message_interval(self, p: list[float]) -> int:
        name = self.ap._message_name(int(p[0]))
        if name == "HEARTBEAT":
            return mavlink.MAV_RESULT_ACCEPTED
        if name not in self.streams:
            return mavlink.MAV_RESULT_UNSUPPORTED
        interval_us = p[1]
        if interval_us < 0:
            rate = 0.0
        elif interval_us == 0:  # default rate: the SRx group's, 0 for messages in no group
            rate = next((DEFAULT_STREAM_RATES_HZ[g] for g, ns in STREAM_GROUPS.values() if name in ns), 0.0)
        else:
            rate = min(1e6 / interval_us, 400.0)
        self.streams[name].rate_hz = rate
        self.streams[name].next_s = self.ap.t_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, stream_id: int, rate_hz: float, start: int) -> None:
        groups = STREAM_GROUPS.values() if stream_id == 0 else [STREAM_GROUPS[stream_id]] \
            if stream_id in STREAM_GROUPS else []
        for _g, names in groups:
            for n in names:
                self.streams[n].rate_hz = min(max(rate_hz, 0.0), 50.0) if start else 0.0
                self.streams[n].next_s = self.ap.t_s
        self.ap._event("request_data_stream", stream=stream_id, rate_hz=rate_hz, start=start)

    def _cmd_request_message(self, msg_id: int) -> tuple[int, Any]:
        ap = self.ap
        name = ap._message_name(msg_id)
        senders = {"AUTOPILOT_VERSION": self._send_autopilot_version, "HEARTBEAT": self._send_heartbeat}
        fn = senders.get(name or "")
        if fn is None and name in INTERVAL_MESSAGES:
            fn = functools.partial(ap._send_stream, name)
        if fn is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, None
        return mavlink.MAV_RESULT_ACCEPTED, fn

    def _send_autopilot_version(self) -> None:
        self.ap._send("autopilot_version", CAPABILITIES, ARDUCOPTER_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209,
                      0x5741, 0x4D4F434B41503435, [0] * 18)
