"""A real MAVSDK client (mavsdk 4.x, the C++ MAVLink stack through ctypes) flies stub vehicles."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402
from netutil import free_ports

from commander import dq
from sim_stub import Stub, StubConfig

SPEED = 2.0  # faster than real time, still well inside MAVSDK's real-time timeouts


async def _first(gen, cond, timeout: float):
    async def run():
        async for x in gen:
            if cond(x):
                return x

    return await asyncio.wait_for(run(), timeout)


async def _fly(stub: Stub, idx: int, port: int, vel_ned: tuple[float, float, float]) -> None:
    veh = stub.vehicles[idx]
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=10.0)
        assert system is not None and await system.get_system_id() == veh.sysid
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await _first(tel.subscribe_health_all_ok(), bool, 10)
        health = await tel.health()
        assert health.is_armable and health.is_home_position_ok and health.is_local_position_ok
        pos = await tel.position()
        assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.05)
        lat, lon, _ = stub.enu_to_geo(stub.spawn[idx : idx + 1])[0]
        assert pos.latitude_deg == pytest.approx(lat, abs=1e-6) and pos.longitude_deg == pytest.approx(
            lon, abs=1e-6
        )
        att = await tel.attitude_euler()
        assert att.yaw_deg == pytest.approx(90.0, abs=1.0)  # spawn heading ENU 0 = east = NED 90 deg
        await act.arm()
        await act.takeoff()  # NaN altitude -> MIS_TAKEOFF_ALT
        await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 2.9, 15)
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10)
        # offboard: stream a setpoint for > 1 s (PX4: stream before switching), then start
        target = VelocityNedYaw(vel_ned[0], vel_ned[1], vel_ned[2], 90.0)
        await off.set_velocity_ned(target)
        await stub.sleep(1.2)
        await off.start()
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5)
        await stub.sleep(0.5)  # let it settle at the commanded velocity
        p0 = (await tel.position_velocity_ned()).position
        t0 = stub.sim_time()
        await stub.sleep(3.0)
        pv = await tel.position_velocity_ned()
        t1 = stub.sim_time()
        d = np.array(
            [pv.position.north_m - p0.north_m, pv.position.east_m - p0.east_m, pv.position.down_m - p0.down_m]
        )
        v_meas = d / (t1 - t0)
        v_cmd = np.array(vel_ned)
        assert np.linalg.norm(v_meas - v_cmd) <= 0.05 * np.linalg.norm(v_cmd), (v_meas, v_cmd)
        rep = pv.velocity
        assert np.allclose(
            [rep.north_m_s, rep.east_m_s, rep.down_m_s], v_cmd, atol=0.05 * np.linalg.norm(v_cmd)
        )
        # the stub's ground truth (world ENU) agrees with what MAVSDK saw (local NED)
        truth = dq.translation(veh.truth_pose()) - stub.spawn[idx]
        assert truth[0] == pytest.approx(pv.position.east_m, abs=0.3)
        assert truth[1] == pytest.approx(pv.position.north_m, abs=0.3)
        await off.stop()
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5)
        await act.land()
        await _first(tel.subscribe_armed(), lambda a: not a, 30)
        assert not await tel.in_air()
        assert veh.landed_state == 1 and not veh.armed
    finally:
        drone.destroy()


def _stub_for(n: int) -> tuple[Stub, list[int]]:
    ports = free_ports(n)
    cfg = StubConfig(
        vehicles=n, api_ports=ports, local_ports=[0] * n, speed=SPEED, params={"MIS_TAKEOFF_ALT": 3.0}
    )
    return Stub(cfg), ports


async def test_mavsdk_connects_arms_takes_off_flies_offboard_lands():
    stub, ports = _stub_for(1)
    async with stub:
        await asyncio.wait_for(_fly(stub, 0, ports[0], (1.5, -0.5, 0.0)), 60)
    assert stub.tick_errors == 0


async def test_mavsdk_three_vehicles_at_once():
    stub, ports = _stub_for(3)
    vels = [(1.0, 0.0, 0.0), (0.0, 2.0, 0.0), (-1.0, 1.0, -0.5)]
    async with stub:
        await asyncio.wait_for(asyncio.gather(*[_fly(stub, i, ports[i], vels[i]) for i in range(3)]), 90)
    assert stub.tick_errors == 0
    assert np.isfinite(stub.truth_poses()).all()
