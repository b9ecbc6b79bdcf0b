"""links/ flying the real sim_stub over UDP on 127.0.0.1 (pymavlink backend).

Three vehicles spawned apart, each with its own local NED origin at its spawn point (as PX4
multi-vehicle SITL): the test checks that telemetry lands in ONE world ENU frame that agrees
with the stub's ground truth, then flies arm / take-off / offboard velocity / land with ACKs,
a denied command, a silent port, the TTL hold, and garbage on the link.
"""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Any

import numpy as np
import pytest
from netutil import eventually, free_port_block

import links
from commander import dq
from links import CommandDenied, CommandTimeout
from sim_stub import Stub, StubConfig

SPEED = 4.0
# The flight test runs slower: the stub (like PX4) drops out of a setpoint stream after a 0.5 s
# (sim) gap, i.e. 125 ms wall at 4x, which a loaded 2-core CI box does hit now and then.
FLIGHT_SPEED = 2.0
SPAWN = [(0.0, 0.0, 0.0), (25.0, 10.0, 0.0), (-12.0, 30.0, 0.0)]




# Lighter telemetry than PX4's (sim Hz) so that the stub at SPEED x and the links stay cheap on a
# loaded 2-core machine; ids: HEARTBEAT 0, SYS_STATUS 1, GPS_RAW_INT 24, ATTITUDE 30,
# ATTITUDE_QUATERNION 31, LOCAL_POSITION_NED 32, GLOBAL_POSITION_INT 33, GPS_GLOBAL_ORIGIN 49,
# BATTERY_STATUS 147, HOME_POSITION 242, EXTENDED_SYS_STATE 245.
STREAMS = {
    0: 1.0,
    1: 2.0,
    24: 1.0,
    30: 5.0,
    31: 15.0,
    32: 15.0,
    33: 5.0,
    49: 0.5,
    147: 0.5,
    242: 0.5,
    245: 5.0,
}


def stub_config(n: int, **kw) -> StubConfig:
    # the vehicles' own ports from the same free block, not ephemeral: an ephemeral bind may be
    # handed one of the API ports the links are about to open (CI: "Address already in use")
    base = free_port_block(2 * n)
    return StubConfig(
        vehicles=n,
        base_port=base,
        speed=kw.pop("speed", SPEED),
        local_ports=list(range(base + n, base + 2 * n)),
        spawn=kw.pop("spawn", SPAWN[:n]),
        streams=kw.pop("streams", dict(STREAMS)),
        **kw,
    )


def urls(cfg: StubConfig) -> list[str]:
    return [f"udpin://127.0.0.1:{cfg.base_port + i}" for i in range(cfg.vehicles)]


def truth_positions(stub: Stub) -> np.ndarray:
    return np.array([dq.translation(x) for x in stub.truth_poses()])


async def test_three_vehicles_in_one_world_frame_match_truth():
    cfg = stub_config(3)
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), timeout=5)
        try:
            assert swarm.ids == [1, 2, 3]
            # every vehicle reads ~(0,0,0) in its own local frame ...
            for v in swarm.vehicles:
                assert np.linalg.norm(v.state.p_ned[:2]) < 0.05
                assert v.state.origin_source in ("gps_global_origin", "home_position")
            # ... but the world frame puts them where the stub spawned them (origin = vehicle 1's home)
            p = np.array([v.telemetry.position_enu for v in swarm.vehicles])
            truth = truth_positions(stub)
            np.testing.assert_allclose(p, truth, atol=0.03)
            np.testing.assert_allclose(p[:, :2], np.array(SPAWN)[:, :2], atol=0.03)
            for v, x_true in zip(swarm.vehicles, stub.truth_poses()):
                x = v.telemetry.pose
                assert abs(float(dq.norm(x)[0]) - 1) < 1e-9
                e = dq.error(dq.canonicalize(x, x_true), x_true)
                assert np.linalg.norm(e) < 0.03
                assert not v.telemetry.stale(0.5)
                assert v.telemetry.age("local_position") < 0.2 and v.telemetry.health.sensors_ok
                # (connected within a HEARTBEAT of the stub's start: pre-arm passes at its boot_time)
                await v.telemetry.wait_for(lambda s: s.health.armable, 5.0, "pre-arm checks")
                assert v.telemetry.mode == "AUTO.LOITER" and not v.telemetry.armed
            # a mistaken "one shared frame" reading (raw local NED) would be metres off for 2 and 3
            raw = np.array([links.frames.ned_to_enu(v.state.p_ned) for v in swarm.vehicles])
            assert np.linalg.norm(raw[1:] - truth[1:], axis=1).min() > 20
        finally:
            await swarm.close()


async def test_connect_starts_from_the_heartbeat_that_found_the_vehicle(tmp_path):
    """The HEARTBEAT that discovers a vehicle is its state's first: connecting waits for one
    HEARTBEAT (PX4 sends one a second), not for the next after it. Counted in the .tlog."""
    from pymavlink import mavutil

    cfg = stub_config(2, speed=1.0)
    async with Stub(cfg):
        await asyncio.sleep(0.3)
        swarm = await links.connect_swarm(urls(cfg), timeout=5, tlog=str(tmp_path / "c.tlog"))
        heard = {v.sysid: v.state.mode for v in swarm.vehicles}
        await swarm.close()
    log = mavutil.mavlink_connection(str(tmp_path / "c.tlog"))
    beats = {1: 0, 2: 0}
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcSystem() in beats:
            beats[m.get_srcSystem()] += 1
    assert beats == {1: 1, 2: 1}, beats
    assert heard == {1: "AUTO.LOITER", 2: "AUTO.LOITER"}


async def test_offboard_rejected_at_first_is_retried_at_once():
    """PX4 wants the stream for a while before OFFBOARD (here 1.3 s against a 1 s prestream): the
    TEMPORARILY_REJECTED is retried every 0.2 s, not a whole prestream later (OFFBOARD at 2 s)."""
    cfg = stub_config(1, speed=1.0, offboard_warmup=1.3)
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), timeout=5)
        try:
            v = swarm.vehicles[0]
            t0 = time.monotonic()
            switched: list[float] = []

            async def watch() -> None:
                while stub.vehicles[0].mode != "OFFBOARD":
                    await asyncio.sleep(0.01)
                switched.append(time.monotonic() - t0)

            seen = asyncio.create_task(watch())
            await v.offboard.start(prestream=1.0)
            await asyncio.wait_for(seen, 1.0)
            assert 1.3 <= switched[0] < 1.7, switched
        finally:
            await swarm.close()


async def test_offboard_confirmed_by_the_first_heartbeat_after_the_ack_however_late():
    """A lossy link can lose the HEARTBEATs after the mode's ACK (1 Hz, 5 % loss: two in a row in
    a flight of six vehicles now and then). The mode is confirmed by the first HEARTBEAT after the
    ACK, not refused because none came within 2.5 s: here they come every 4 s, the ACK about 1 s
    after one, so the next shows OFFBOARD about 3 s after the ACK."""
    cfg = stub_config(1, speed=1.0, streams={**STREAMS, 0: 0.25})
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), timeout=10)
        try:
            v = swarm.vehicles[0]
            while v.state.age("heartbeat") > 0.02:  # just after one
                await asyncio.sleep(0.005)
            t0 = time.monotonic()
            await v.offboard.start(prestream=1.0)
            took = time.monotonic() - t0
            assert stub.vehicles[0].mode == "OFFBOARD" and v.state.mode == "OFFBOARD"
            assert 3.5 < took < 4.6, took  # the prestream, then the 4 s HEARTBEAT after the ACK
        finally:
            await swarm.close()


@pytest.mark.parametrize(("heartbeat_hz", "refused_after", "why"), [
    pytest.param(1.0, (2.5, 3.3), "shows another mode", id="heard"),
    pytest.param(0.1, (5.5, 5.8), "no HEARTBEAT since the ACK", id="silent"),
])
async def test_a_mode_acked_and_not_flown_is_refused(heartbeat_hz, refused_after, why):
    """PX4 takes ALTCTL and flies POSCTL without sticks (the stub as well): once a HEARTBEAT after
    the ACK shows another mode, ``confirm`` s after the ACK refuse it; with none since the ACK
    (every 10 s here), ``confirm`` + LOST_AFTER s do."""
    cfg = stub_config(1, speed=1.0, streams={**STREAMS, 0: heartbeat_hz})
    async with Stub(cfg):
        swarm = await links.connect_swarm(urls(cfg), timeout=12)
        try:
            v = swarm.vehicles[0]
            t0 = time.monotonic()
            with pytest.raises(links.VehicleTimeout, match="mode ALTCTL after ACK not reached") as err:
                await v.action.set_mode("ALTCTL")
            took = time.monotonic() - t0
            assert refused_after[0] <= took <= refused_after[1], took
            assert ("no HEARTBEAT" in str(err.value)) == (why == "no HEARTBEAT since the ACK"), err.value
        finally:
            await swarm.close()


async def _stream_counts(cfg: StubConfig, settle: float) -> tuple[dict[str, int], Any, Any]:
    """Messages of vehicle 1 over 1 s (4 s of sim time), ``settle`` s after connecting; the
    vehicle's telemetry and the stub's truth at the end."""
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), timeout=5)
        try:
            v = swarm.vehicles[0]
            counts: dict[str, int] = {}

            def count(msg, addr):
                counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1

            await asyncio.sleep(settle)  # the commands and their ACKs
            unsubscribe = v.link.endpoint.subscribe(1, count)
            await asyncio.sleep(1.0)
            unsubscribe()
            return counts, v.telemetry, truth_positions(stub)[0]
        finally:
            await swarm.close()


async def test_the_commander_reads_the_pose_from_odometry_and_trims_what_repeats_it():
    # ODOMETRY (PX4 v1.14+) carries position, velocity and attitude of one estimator sample: the
    # link turns off LOCAL_POSITION_NED, ATTITUDE_QUATERNION and ATTITUDE, and GLOBAL_POSITION_INT
    # (it only anchors) goes to 5 Hz (SET_MESSAGE_INTERVAL)
    cfg = stub_config(1, streams={**STREAMS, 30: 25.0, 33: 25.0, 331: 15.0})
    counts, tel, truth = await _stream_counts(cfg, 1.5)
    assert counts.get("ATTITUDE", 0) == counts.get("ATTITUDE_QUATERNION", 0) == 0
    assert counts.get("LOCAL_POSITION_NED", 0) == 0 and counts.get("ODOMETRY", 0) >= 40  # 15 Hz sim
    assert 14 <= counts.get("GLOBAL_POSITION_INT", 0) <= 26  # 5 Hz sim (25 before)
    assert tel.state.odometry and tel.age("local_position") < 0.2 and tel.age("attitude") < 0.2
    np.testing.assert_allclose(tel.position_enu, truth, atol=1e-3)


async def test_without_odometry_the_pose_comes_from_two_streams():
    # no ODOMETRY within ODOMETRY_WAIT: LOCAL_POSITION_NED and ATTITUDE_QUATERNION stay, and only
    # ATTITUDE (which repeats ATTITUDE_QUATERNION) is turned off
    cfg = stub_config(1, streams={**STREAMS, 30: 25.0, 33: 25.0})
    counts, tel, truth = await _stream_counts(cfg, links.vehicle.ODOMETRY_WAIT + 1.0)
    assert counts.get("ATTITUDE", 0) == counts.get("ODOMETRY", 0) == 0
    assert 14 <= counts.get("GLOBAL_POSITION_INT", 0) <= 26
    assert counts.get("ATTITUDE_QUATERNION", 0) >= 40 and counts.get("LOCAL_POSITION_NED", 0) >= 40
    assert not tel.state.odometry and tel.state.quaternion_attitude and tel.age("attitude") < 0.2
    np.testing.assert_allclose(tel.position_enu, truth, atol=1e-3)


async def test_arm_takeoff_offboard_velocity_ttl_hold_land():
    cfg = stub_config(2, speed=FLIGHT_SPEED)
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), timeout=5, setpoint_rate=25.0)
        try:
            v1, v2 = swarm.vehicles
            await stub.sleep(cfg.boot_time)
            await asyncio.gather(v1.action.arm(), v2.action.arm())
            await asyncio.gather(v1.action.takeoff(3.0), v2.action.takeoff(3.0))
            await asyncio.gather(
                *(
                    v.telemetry.wait_for(
                        lambda s: (
                            s.position_enu is not None and s.position_enu[2] > 2.8 and s.mode == "AUTO.LOITER"
                        ),
                        15 / FLIGHT_SPEED + 3,
                        "takeoff to 3 m",
                    )
                    for v in (v1, v2)
                )
            )
            assert v1.telemetry.armed and v1.telemetry.in_air
            z_truth = truth_positions(stub)[:, 2]
            assert np.all(np.abs(z_truth - 3.0) < 0.3), z_truth

            # offboard: east 1 m/s for vehicle 1, north 1 m/s for vehicle 2, ttl 1 s (wall)
            await asyncio.gather(v1.offboard.start(prestream=0.5), v2.offboard.start(prestream=0.5))
            assert v1.telemetry.mode == "OFFBOARD" and v2.offboard.active
            sv1 = stub.vehicles[0]
            p0 = truth_positions(stub)
            n_rx0, t0 = sv1.counters["setpoints"], time.monotonic()
            v1.offboard.set_velocity_enu([1.0, 0.0, 0.0], yaw_rate=0.0, ttl=1.0)
            v2.offboard.set_velocity_enu([0.0, 1.0, 0.0], yaw_rate=0.0, ttl=1.0)
            await asyncio.sleep(1.0)
            p1 = truth_positions(stub)
            d = p1 - p0
            rate_rx = (sv1.counters["setpoints"] - n_rx0) / (time.monotonic() - t0)
            # 1 s wall at speed 2 = 2 s sim at 1 m/s (minus the TTL's share); the other axes stay put
            assert 1.5 < d[0, 0] < 2.3 and abs(d[0, 1]) < 0.1 and abs(d[0, 2]) < 0.1, d
            assert 1.5 < d[1, 1] < 2.3 and abs(d[1, 0]) < 0.1, d
            assert 20 <= rate_rx <= 27, rate_rx  # configured 25 Hz, counted by the stub
            # setpoints expired: the stream keeps going with zero velocity, the vehicles stop
            await asyncio.sleep(0.3)
            assert v1.streamer.expired == 1 and v1.streamer.holding
            p2 = truth_positions(stub)
            await asyncio.sleep(0.5)
            p3 = truth_positions(stub)
            assert np.linalg.norm(p3 - p2, axis=1).max() < 0.05
            assert v1.telemetry.mode == "OFFBOARD"  # still streaming (hold), never fell out
            # the measured world-frame telemetry follows the truth while moving
            np.testing.assert_allclose(v1.telemetry.position_enu, p3[0], atol=0.1)

            # a world-ENU position setpoint lands where asked although vehicle 2's frame is elsewhere
            target = p3[1] + np.array([-1.5, 0.0, 0.5])
            v2.offboard.set_position_enu(target, yaw=0.0, ttl=3.0)
            await v2.telemetry.wait_for(
                lambda s: np.linalg.norm(s.position_enu - target) < 0.1, 4, "position"
            )
            np.testing.assert_allclose(truth_positions(stub)[1], target, atol=0.12)

            await asyncio.gather(v1.offboard.stop(), v2.offboard.stop())
            assert v1.telemetry.mode == "AUTO.LOITER"
            await asyncio.gather(v1.action.land(), v2.action.land())
            await asyncio.gather(
                *(
                    v.telemetry.wait_for(lambda s: not s.armed, 30 / FLIGHT_SPEED + 3, "landed+disarmed")
                    for v in (v1, v2)
                )
            )
            assert truth_positions(stub)[:, 2].max() < 0.1
        finally:
            await swarm.close()


async def test_denied_command_and_silent_port_timeout_and_garbage():
    cfg = stub_config(1)
    async with Stub(cfg) as stub:
        v = await links.connect(urls(cfg)[0], timeout=5)
        try:
            # takeoff while disarmed: temporarily rejected; a mode PX4 does not offer: denied
            with pytest.raises(
                links.CommandRejected, match=r"vehicle 1: MAV_CMD_NAV_TAKEOFF \(22\) temporarily"
            ):
                await v.action.takeoff(5.0)
            with pytest.raises(CommandDenied) as ei:
                await v.action.set_mode("AUTO.FOLLOW_TARGET")
            assert str(ei.value) == "vehicle 1: MAV_CMD_DO_SET_MODE (176) denied (MAV_RESULT_DENIED)"
            assert ei.value.vehicle == 1 and ei.value.command == 176 and ei.value.result == 2

            # garbage straight at our endpoint, from the vehicle's own address and from elsewhere
            ep = v.link.endpoint
            before = ep.stats.rx_bad + ep.stats.rx_truncated
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rng = np.random.default_rng(0)
            for _ in range(50):
                s.sendto(
                    bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)), ep.local_address
                )
            s.sendto(b"\xfd\x09\x00\x00", ep.local_address)  # truncated v2 header
            await asyncio.sleep(0.3)
            assert ep.stats.rx_bad + ep.stats.rx_truncated > before + 40
            assert not v.telemetry.stale(0.3)
            await stub.sleep(cfg.boot_time)
            await v.action.arm()  # still commanding fine
            assert await eventually(lambda: v.telemetry.armed and stub.vehicles[0].armed)
            await v.action.disarm()
            assert await eventually(lambda: not v.telemetry.armed and not stub.vehicles[0].armed)
        finally:
            await v.close()
        s.close()

    # a port nobody answers on: udpout to a silent socket, the command times out after the retries
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    link = await links.MavlinkLink.open(f"udpout://127.0.0.1:{silent.getsockname()[1]}")
    try:
        v = link.vehicle(7)
        t0 = time.monotonic()
        with pytest.raises(
            CommandTimeout, match=r"vehicle 7: MAV_CMD_COMPONENT_ARM_DISARM \(400\) timed out"
        ):
            await v.action.arm()
        assert 1.9 < time.monotonic() - t0 < 2.6
        silent.settimeout(0.5)
        got = 0
        try:
            while True:
                silent.recv(600)
                got += 1
        except TimeoutError:
            pass
        assert got >= 4  # 4 COMMAND_LONG tries (+ GCS heartbeats)
    finally:
        await link.close()
        silent.close()


async def test_shared_gcs_endpoint_demultiplexed_by_sysid():
    """All vehicles also stream to one GCS port (the 14550 convention): one endpoint, 3 vehicles."""
    gcs = free_port_block(1)
    cfg = stub_config(3, gcs_port=gcs)
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(f"udpin://127.0.0.1:{gcs}", count=3, timeout=5)
        try:
            assert sorted(swarm.ids) == [1, 2, 3]
            link = swarm.vehicles[0].link
            assert all(v.link is link for v in swarm.vehicles) and len(link.endpoint.peers) == 3
            truth = truth_positions(stub)
            for v in swarm.vehicles:
                np.testing.assert_allclose(v.telemetry.position_enu, truth[v.sysid - 1], atol=0.03)
            # commands go to the right vehicle through the shared socket
            await stub.sleep(cfg.boot_time)
            v3 = swarm.by_id(3)
            await v3.action.arm()
            assert await eventually(lambda: stub.vehicles[2].armed and v3.telemetry.armed)
            assert not stub.vehicles[0].armed and not stub.vehicles[1].armed
            await v3.action.disarm()
        finally:
            await swarm.close()
