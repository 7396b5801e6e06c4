"""An independent MAVLink client (MAVSDK 4.x, ctypes binding) flies the mock PX4 autopilot process."""

from __future__ import annotations

import asyncio
import math
import socket

import pytest

from sim.autopilot import autopilot_process

mavsdk = pytest.importorskip("mavsdk.asyncio")
pytestmark = pytest.mark.sitl


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _until(fn, timeout_s: float, what: str):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while True:
        value = await fn()
        if value:
            return value
        if loop.time() > end:
            raise AssertionError(f"{what}: not reached within {timeout_s} s")
        await asyncio.sleep(0.1)


async def _fly(port: int) -> dict:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import OffboardError, PositionNedYaw
    from mavsdk.plugins.telemetry import FlightMode, LandedState

    out: dict = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mav:
        await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mav.first_autopilot(timeout_s=30.0)
        assert system is not None, "MAVSDK did not discover the autopilot"
        assert await system.autopilot_type() == Autopilot.PX4
        assert await system.vehicle_type() == Vehicle.MULTICOPTER
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        async def has_position():
            pv = await tel.position_velocity_ned()
            return pv if not math.isnan(pv.position.north_m) else None

        await _until(has_position, 5.0, "LOCAL_POSITION_NED in MAVSDK")
        assert await tel.flight_mode() == FlightMode.HOLD
        assert not await tel.armed()
        # the official example's pattern (MAVSDK-Python examples/offboard_position_ned.py): arm, set an initial
        # setpoint, offboard.start() at once, no wait; real PX4 SIH accepts it (6 of 6 runs, docs/px4-vs-mock.md)
        await act.arm()
        await off.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
        try:
            await off.start()
        except OffboardError as exc:
            raise AssertionError(f"offboard.start() refused right after the initial setpoint: {exc}") from None
        await _until(tel.armed, 3.0, "armed (shows with the next heartbeat, as on PX4)")
        # offboard: 2 m north, 1 m east, 1.5 m up (NED down = -1.5), facing east (NED yaw 90 deg)
        await off.set_position_ned(PositionNedYaw(2.0, 1.0, -1.5, 90.0))

        async def near_target():
            pv = await tel.position_velocity_ned()
            p = pv.position
            return math.dist((p.north_m, p.east_m, p.down_m), (2.0, 1.0, -1.5)) < 0.15

        await _until(near_target, 10.0, "offboard target")
        out["in_air"] = await tel.in_air()
        out["mode_offboard"] = await tel.flight_mode()
        out["heading_deg"] = (await tel.heading()).heading_deg
        out["quat"] = await tel.attitude_quaternion()
        await off.stop()

        async def left_offboard():
            return await tel.flight_mode() != FlightMode.OFFBOARD

        await _until(left_offboard, 3.0, "offboard stop")
        await act.land()

        async def disarmed():
            return not await tel.armed()

        await _until(disarmed, 15.0, "land and disarm")
        out["landed_state"] = await tel.landed_state()
        pv = await tel.position_velocity_ned()
        out["final_down_m"] = pv.position.down_m
        out["LandedState"] = LandedState
        out["FlightMode"] = FlightMode
    return out


def test_mavsdk_discovers_arms_flies_offboard_and_lands(tmp_path):
    p_client, p_ap = _free_udp_port(), _free_udp_port()
    with autopilot_process(p_ap, p_client, save_dir=tmp_path / "rec", log_path=tmp_path / "ap.log") as proc:
        out = asyncio.run(asyncio.wait_for(_fly(p_client), timeout=90.0))
        assert proc.poll() is None
    assert out["in_air"]
    assert out["mode_offboard"] == out["FlightMode"].OFFBOARD
    assert abs(out["heading_deg"] - 90.0) < 5.0
    assert out["landed_state"] == out["LandedState"].ON_GROUND
    assert abs(out["final_down_m"]) < 0.05
    assert (tmp_path / "rec" / "trajectory.npz").exists()
