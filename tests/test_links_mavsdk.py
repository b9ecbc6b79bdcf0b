"""links/ mavsdk backend (mavsdk 4.x ctypes wrapper) flying the real stub behind the same interface."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from test_links_stub import STREAMS, stub_config, truth_positions, urls

import links
from links.mavsdk_link import MavsdkVehicle
from sim_stub import Stub

SPEED = 2.0


async def test_mavsdk_backend_arm_takeoff_offboard_velocity_land():
    cfg = stub_config(2, speed=SPEED, spawn=[(0.0, 0.0, 0.0), (20.0, -5.0, 0.0)])
    assert cfg.streams == STREAMS
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), backend="mavsdk", timeout=10)
        try:
            v1, v2 = swarm.vehicles
            assert isinstance(v1, MavsdkVehicle) and v1.backend == "mavsdk" and swarm.ids == [1, 2]
            # the same one-world-frame anchoring through MAVSDK's home / GPS origin
            np.testing.assert_allclose(
                [v.telemetry.position_enu for v in swarm.vehicles], truth_positions(stub), atol=0.05
            )
            await stub.sleep(cfg.boot_time)
            await v1.telemetry.wait_for(lambda s: s.health.armable, 5, "armable")
            await v1.action.arm()
            await v1.action.takeoff(3.0)
            await v1.telemetry.wait_for(
                lambda s: s.position_enu[2] > 2.8 and s.mode == "AUTO.LOITER", 20 / SPEED + 3, "takeoff"
            )
            assert v1.telemetry.armed and v1.telemetry.in_air

            await v1.offboard.start(prestream=0.8)
            await v1.telemetry.wait_for(lambda s: s.mode == "OFFBOARD", 3, "OFFBOARD")
            p0 = truth_positions(stub)[0]
            v1.offboard.set_velocity_enu([0.0, 1.0, 0.0], yaw_rate=0.0, ttl=1.0)
            await asyncio.sleep(1.0)
            d = truth_positions(stub)[0] - p0
            assert 1.2 < d[1] < 2.4 and abs(d[0]) < 0.15 and abs(d[2]) < 0.15, d
            await asyncio.sleep(0.4)  # past the TTL: hold
            assert v1.offboard.expired == 1 and v1.offboard.holds > 0
            pa = truth_positions(stub)[0]
            await asyncio.sleep(0.5)
            assert np.linalg.norm(truth_positions(stub)[0] - pa) < 0.05
            assert v1.telemetry.mode == "OFFBOARD"

            await v1.offboard.stop()
            await v1.action.land()
            await v1.telemetry.wait_for(lambda s: not s.armed, 30 / SPEED + 3, "landed and disarmed")
            assert truth_positions(stub)[0][2] < 0.1
            # MAVSDK's per-heartbeat callbacks keep the connection fresh after ~8 s of flight
            assert (
                v2.telemetry.connected and not v2.telemetry.stale(0.5) and v2.telemetry.age("heartbeat") < 1.5
            )
            # a refused command surfaces as the same error classes
            with pytest.raises(links.CommandError, match="vehicle 2: MAV_CMD_NAV_TAKEOFF"):
                await v2.action.takeoff(3.0)
        finally:
            await swarm.close()


async def test_mavsdk_attitude_setpoints_fly_the_commanded_acceleration_and_expire_to_a_velocity_hold():
    """Attitude output mode through a real MAVSDK client on the stub's thrust profile: 1 m/s^2
    east at heading north goes out as MAVSDK's Attitude with roll right by atan(1 / g) (PX4's
    conventions: FRD body in NED, ZYX degrees) and the hover thrust over cos(tilt); the vehicle
    accelerates east by that (less the drag) and holds its height; past the TTL the stream sends a
    velocity hold, never the stale attitude, and PX4's velocity loop brakes it in OFFBOARD."""
    from commander.attitude_mode import AttitudeMode
    from links.attitude import G

    cfg = stub_config(1, speed=1.0, spawn=[(0.0, 0.0, 0.0)], spawn_yaw=[np.pi / 2], profile="thrust")  # north
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), backend="mavsdk", timeout=10)
        try:
            (v,) = swarm.vehicles
            await stub.sleep(cfg.boot_time)
            await v.telemetry.wait_for(lambda s: s.health.armable, 5, "armable")
            await v.action.arm()
            await v.action.takeoff(3.0)
            await v.telemetry.wait_for(lambda s: s.position_enu[2] > 2.8 and s.mode == "AUTO.LOITER", 20,
                                       "takeoff")
            await v.offboard.start(prestream=0.8)
            await v.telemetry.wait_for(lambda s: s.mode == "OFFBOARD", 3, "OFFBOARD")
            lim = AttitudeMode().vehicle_limits(await v.offboard.attitude_limits())
            assert lim.hover == 0.5  # (the stub's MPC_THR_HOVER, read through MAVSDK's param plugin)
            v.offboard.configure_attitude(lim, drag=0.3)
            await asyncio.sleep(1.0)  # the hold settles
            sim = stub.vehicles[0]
            p0, v0 = truth_positions(stub)[0], stub.physics.v[0].copy()
            t0 = asyncio.get_running_loop().time()
            v.offboard.set_acceleration_enu([1.0, 0.0, 0.0], yaw_rate=0.0, ttl=5.0)
            for _ in range(12):  # fresh ones within the TTL, as the ticks send them
                await asyncio.sleep(0.1)
                v.offboard.set_acceleration_enu([1.0, 0.0, 0.0], yaw_rate=0.0, ttl=0.5)
            dt = asyncio.get_running_loop().time() - t0
            assert sim.sp_kind == "att" and v.offboard.attitude_sent > 0
            q, thrust = v.offboard.last_attitude
            from links.mavsdk_link import euler_zyx_deg

            roll, pitch, yaw = euler_zyx_deg(q)
            assert roll == pytest.approx(np.degrees(np.arctan(1.0 / G)), abs=0.3)  # +roll: body right = east
            assert abs(pitch) < 0.3 and abs(yaw) < 2.0
            assert thrust == pytest.approx(0.5 / np.cos(np.arctan(1.0 / G)), abs=0.01)
            dv = stub.physics.v[0] - v0
            d = truth_positions(stub)[0] - p0
            # 1 m/s^2 for dt less the attitude lag (0.1 s), less the drag (0.3 /s of the mean speed)
            want = (dt - 0.1) * (1.0 - 0.3 * 0.5 * dv[0])
            assert dv[0] == pytest.approx(want, rel=0.15), (dv, dt)
            assert abs(dv[1]) < 0.1 and abs(dv[2]) < 0.1 and abs(d[2]) < 0.1, (dv, d)
            # past the TTL: a velocity hold in OFFBOARD, never the stale attitude
            await asyncio.sleep(0.8)
            assert v.offboard.expired >= 1 and v.offboard.holds > 0 and sim.sp_kind == "vel"
            await asyncio.sleep(2.5)
            assert np.linalg.norm(stub.physics.v[0]) < 0.15 and v.telemetry.mode == "OFFBOARD"
            await v.offboard.stop()
        finally:
            await swarm.close()
