"""The mock PX4's command and parameter handling (COMMAND_LONG / COMMAND_INT, PARAM_*), a part of
:class:`sim.autopilot.MockAutopilot`."""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import profiles as pf
from flightstack.link.commander import FORCE_DISARM_MAGIC
from sim.autopilot_config import DEFAULT_RATES_HZ

FM = pf.FlightMode
LS = pf.LandedState


class Px4Commands:
    """COMMAND_LONG / COMMAND_INT (each answered with COMMAND_ACK) and the parameter protocol, PX4 semantics.
    A mixin of :class:`sim.autopilot.MockAutopilot`: the vehicle state and the ``_send`` / ``_event`` /
    ``_set_mode`` / ``_set_armed`` helpers it uses are the mock's."""

    def _handle_command(self, m: Any) -> None:
        cmd = int(m.command)
        p = [m.param1, m.param2, m.param3, m.param4,
             getattr(m, "param5", getattr(m, "x", 0)), getattr(m, "param6", getattr(m, "y", 0)),
             getattr(m, "param7", getattr(m, "z", 0))]
        p = [float(v) for v in p]
        if m.get_type() == "COMMAND_INT":
            p[4], p[5] = float(m.x) * 1e-7, float(m.y) * 1e-7
        handler = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: lambda p: self._request_mode(FM.HOLD, "loiter command"),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p: self._request_mode(FM.RTL, "rtl command"),
        }.get(cmd)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE and self.cfg.mode_ack_twice:
            # PX4's MAVLink receiver acks DO_SET_MODE itself (ACCEPTED) before the commander's verdict (measured)
            self._send("command_ack", cmd, mavlink.MAV_RESULT_ACCEPTED, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if handler is None:
            result, post = mavlink.MAV_RESULT_UNSUPPORTED, None
        else:
            out = handler(p)
            result, post = out if isinstance(out, tuple) else (out, None)
        self._send("command_ack", cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if post is not None:
            post()
        self._event("command", command=cmd, result=result)

    def _cmd_arm(self, p: list[float]) -> int:
        if p[0] >= 0.5:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            reason = self._arm_denied_reason()
            if reason:
                self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Arming denied: {reason}")
                self._event("arm_denied", reason=reason)
                return mavlink.MAV_RESULT_DENIED
            self._set_armed(True)
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.landed_state != LS.ON_GROUND and int(round(p[1])) != FORCE_DISARM_MAGIC:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Disarming denied: not landed")
            self._event("disarm_denied", reason="in air")
            return mavlink.MAV_RESULT_DENIED
        self._set_armed(False)
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm_denied_reason(self) -> str | None:
        if self.faults.deny_arm:
            return "preflight checks failed"
        if self.mode in (FM.LAND, FM.RTL):
            return f"not in an armable mode ({self.mode.name})"
        if self.mode == FM.OFFBOARD and not self._stream_ok():
            return "offboard setpoints not streaming"
        if self.landed_state != LS.ON_GROUND:
            return "not landed"
        return None

    def _cmd_set_mode(self, p: list[float]) -> int:
        base, main, sub = int(p[0]), int(p[1]), int(p[2])
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._reject("COMMAND_LONG", "set mode without custom mode flag")
            return mavlink.MAV_RESULT_DENIED
        mode = self.profile.decode_mode(pf.px4_custom_mode(main & 0xFF, sub & 0xFF))
        if mode == FM.UNKNOWN:
            return mavlink.MAV_RESULT_DENIED
        return self._request_mode(mode, "command")

    def _request_mode(self, mode: pf.FlightMode, source: str) -> int:
        """PX4's rule (measured): disarmed, every mode change is accepted; armed, OFFBOARD needs a setpoint within
        COM_OF_LOSS_T (one is enough)."""
        if mode == self.mode:
            return mavlink.MAV_RESULT_ACCEPTED
        if mode == FM.OFFBOARD and self.armed and not self._stream_ok():
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Switching to Offboard is currently not available")
            self._event("mode_denied", mode=mode.name, reason="no offboard setpoint stream")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode not in (FM.HOLD, FM.POSCTL, FM.OFFBOARD, FM.LAND, FM.TAKEOFF, FM.RTL, FM.ALTCTL, FM.MANUAL,
                        FM.STABILIZED):
            return mavlink.MAV_RESULT_DENIED
        self._set_mode(mode, source)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, p: list[float]) -> int:
        if self.faults.deny_takeoff:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Takeoff denied: simulated check failure")
            self._event("takeoff_denied", reason="deny-takeoff fault")
            return mavlink.MAV_RESULT_FAILED
        alt_amsl = p[6]
        rel = self.cfg.takeoff_alt_m if math.isnan(alt_amsl) else alt_amsl - self.cfg.home_alt_amsl_m
        if not (0.1 <= rel <= 500.0):
            return mavlink.MAV_RESULT_DENIED
        self._takeoff_request_z = self.home_enu_m[2] + rel
        if self.mode == FM.TAKEOFF:  # already taking off: new target altitude
            self._takeoff_target_z = self._takeoff_request_z
            self._takeoff_request_z = None
        else:
            self._set_mode(FM.TAKEOFF, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, p: list[float]) -> int:
        self._set_mode(FM.LAND, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _message_name(self, msg_id: int) -> str | None:
        from flightstack.link.connection import mavlink_dialect

        cls = mavlink_dialect().mavlink_map.get(int(msg_id))
        return None if cls is None else cls.msgname

    def _cmd_message_interval(self, p: list[float]) -> int:
        name = self._message_name(int(p[0]))
        if name not in self.streams:
            return mavlink.MAV_RESULT_UNSUPPORTED if name != "HEARTBEAT" else mavlink.MAV_RESULT_ACCEPTED
        interval_us = p[1]
        if interval_us < 0:
            rate = 0.0
        elif interval_us == 0:
            rate = DEFAULT_RATES_HZ[name]
        else:
            rate = min(1e6 / interval_us, 250.0)
        self.streams[name].rate_hz = rate
        self.streams[name].next_s = self.t_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float]) -> Any:
        name = self._message_name(int(p[0]))
        senders = {
            "AUTOPILOT_VERSION": self._send_autopilot_version,
            "HOME_POSITION": self._send_home_position,
            "EXTENDED_SYS_STATE": self._send_extended_sys_state,
            "SYS_STATUS": self._send_sys_status,
            "LOCAL_POSITION_NED": lambda: self._send_stream("LOCAL_POSITION_NED"),
            "ATTITUDE_QUATERNION": lambda: self._send_stream("ATTITUDE_QUATERNION"),
            "ODOMETRY": lambda: self._send_stream("ODOMETRY"),
            "GLOBAL_POSITION_INT": lambda: self._send_stream("GLOBAL_POSITION_INT"),
            "HEARTBEAT": self._send_heartbeat,
        }
        if name in self.streams and name not in senders:
            senders[name] = lambda: self._send_stream(name)
        fn = senders.get(name or "")
        if fn is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_ACCEPTED, fn

    def _cmd_capabilities(self, p: list[float]) -> Any:
        return mavlink.MAV_RESULT_ACCEPTED, self._send_autopilot_version

    # ------------------------------------------------------------------ parameters
    def _send_param(self, name: str, index: int) -> None:
        self._send("param_value", name.encode(), float(self.params[name]), mavlink.MAV_PARAM_TYPE_REAL32,
                   len(self.params), index)

    def _param_read(self, m: Any) -> None:
        names = list(self.params)
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if 0 <= m.param_index < len(names):
            self._send_param(names[m.param_index], m.param_index)
        elif pid in self.params:
            self._send_param(pid, names.index(pid))
        else:
            self._reject("PARAM_REQUEST_READ", f"unknown parameter {pid}")

    def _param_set(self, m: Any) -> None:
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if pid not in self.params or not math.isfinite(m.param_value):
            self._reject("PARAM_SET", f"unknown parameter or bad value {pid}")
            return
        self.params[pid] = float(m.param_value)
        self._send_param(pid, list(self.params).index(pid))
