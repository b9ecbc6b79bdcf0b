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
