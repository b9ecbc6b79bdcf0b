"""The stub on the wire, seen by a plain pymavlink ground station over real UDP."""

from __future__ import annotations

import asyncio
import math
import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_stub_support import Gcs, close_stub, open_stub

from commander import dq
from sim_stub import Stub
from sim_stub.config import DEFAULT_STREAMS

OFFBOARD_MODE = 6 << 16
HOLD_MODE = (4 << 16) | (3 << 24)


_stub, _close = open_stub, close_stub


async def test_every_stream_at_its_rate_and_message_interval():
    stub, (g,) = await _stub(1, speed=1.0)
    try:
        await asyncio.sleep(0.5)
        t0 = time.monotonic()
        await asyncio.sleep(4.0)
        t1 = time.monotonic()
        names = {
            0: "HEARTBEAT",
            1: "SYS_STATUS",
            24: "GPS_RAW_INT",
            30: "ATTITUDE",
            31: "ATTITUDE_QUATERNION",
            32: "LOCAL_POSITION_NED",
            331: "ODOMETRY",
            33: "GLOBAL_POSITION_INT",
            147: "BATTERY_STATUS",
            245: "EXTENDED_SYS_STATE",
            242: "HOME_POSITION",
            49: "GPS_GLOBAL_ORIGIN",
        }
        for mid, rate in DEFAULT_STREAMS.items():
            stamps = [t for t, m in g.msgs if t0 <= t < t1 and m.get_msgId() == mid]
            if rate * (t1 - t0) >= 3:
                measured = len(stamps) / (t1 - t0)
                assert measured == pytest.approx(rate, rel=0.2), names[mid]
        # ODOMETRY as PX4 v1.14+ sends it: the same pose and velocity, both in LOCAL_NED
        od, lp, aq = (g.of_type(k)[-1] for k in ("ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"))
        assert (od.frame_id, od.child_frame_id) == (1, 1) and math.isnan(od.pose_covariance[0])
        state = [lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz]
        assert [od.x, od.y, od.z, od.vx, od.vy, od.vz] == pytest.approx(state, abs=1e-4)
        assert od.q == pytest.approx([aq.q1, aq.q2, aq.q3, aq.q4], abs=1e-6)
        # slow streams: present, and SET_MESSAGE_INTERVAL makes them fast / slows others
        assert g.of_type("HOME_POSITION") and g.of_type("GPS_GLOBAL_ORIGIN")
        ack = await g.command(1, 511, 242, 1e6 / 10)  # HOME_POSITION at 10 Hz
        assert ack.result == 0
        ack = await g.command(1, 511, 30, 1e6 / 10)  # ATTITUDE 50 -> 10 Hz
        assert ack.result == 0
        await asyncio.sleep(0.3)
        t0 = time.monotonic()
        await asyncio.sleep(2.0)
        n_home = len(g.of_type("HOME_POSITION", t0))
        n_att = len([1 for t, m in g.msgs if t0 <= t < t0 + 2.0 and m.get_type() == "ATTITUDE"])
        assert n_home == pytest.approx(20, rel=0.2)
        assert n_att == pytest.approx(20, rel=0.2)
        ack = await g.command(1, 511, 31, -1)  # disable ATTITUDE_QUATERNION
        await asyncio.sleep(0.2)
        t0 = time.monotonic()
        await asyncio.sleep(0.5)
        assert not g.of_type("ATTITUDE_QUATERNION", t0)
        # REQUEST_MESSAGE AUTOPILOT_VERSION, PX4 bytewise parameter capability bit
        ack = await g.command(1, 512, 148)
        av = await g.wait_for("AUTOPILOT_VERSION", since=t0)
        assert ack.result == 0 and av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    finally:
        await _close(stub, [g])


async def test_parameters_round_trip_px4_bytewise():
    stub, (g,) = await _stub(1, speed=4.0)
    try:
        since = time.monotonic()
        g.send(mavlink.MAVLink_param_request_list_message(1, 1))
        await asyncio.sleep(0.5)
        names = {m.param_id for m in g.of_type("PARAM_VALUE", since)}
        for n in (
            "COM_OF_LOSS_T",
            "COM_OBL_RC_ACT",
            "MIS_TAKEOFF_ALT",
            "MPC_XY_VEL_MAX",
            "MPC_Z_VEL_MAX_UP",
            "MPC_Z_VEL_MAX_DN",
            "MPC_YAWRAUTO_MAX",
            "COM_DISARM_LAND",
            "COM_DISARM_PRFLT",
        ):
            assert n in names
        since = time.monotonic()
        g.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.5, 9))
        m = await g.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=since)
        assert m.param_value == pytest.approx(7.5) and m.param_type == 9
        # INT32 travels bytewise in the float field, as PX4 does it
        wire = struct.unpack("<f", struct.pack("<i", 4))[0]
        since = time.monotonic()
        g.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", wire, 6))
        m = await g.wait_for("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT", since=since)
        assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 4 and m.param_type == 6
        since = time.monotonic()
        g.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
        m = await g.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=since)
        assert m.param_value == pytest.approx(7.5)
        assert stub.vehicles[0].params["COM_OBL_RC_ACT"] == 4
    finally:
        await _close(stub, [g])


async def _stream_velocity(
    g: Gcs,
    stop: asyncio.Event,
    vz_ned: float = -1.0,
    hz_wall: float = 20.0,
    sent: list | None = None,
    stub: Stub | None = None,
) -> None:
    while not stop.is_set():
        if sent is not None:
            sent.append(stub.sim_time())
        g.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0x5C7, 0, 0, 0, 0.0, 0.0, vz_ned, 0, 0, 0, 0, 0
            )
        )
        await asyncio.sleep(1.0 / hz_wall)


async def test_offboard_refused_without_stream_then_loss_failsafe():
    stub, (g,) = await _stub(1, speed=2.0, params={"COM_OF_LOSS_T": 0.5})
    v = stub.vehicles[0]
    try:
        await stub.sleep(2.2)  # boot: pre-arm checks pass
        assert (await g.command(1, 400, 1)).result == 0
        ack = await g.command(1, 176, 1, 6, 0)
        assert ack.result == 1 and v.mode == "HOLD"  # TEMPORARILY_REJECTED without a setpoint stream
        stop = asyncio.Event()
        sent: list[float] = []
        task = asyncio.create_task(_stream_velocity(g, stop, sent=sent, stub=stub))
        await stub.sleep(0.3)
        assert (await g.command(1, 176, 1, 6, 0)).result == 1  # stream too young (< 1 s)
        await stub.sleep(1.0)
        assert (await g.command(1, 176, 1, 6, 0)).result == 0
        hb = await g.wait_for("HEARTBEAT", lambda m: m.custom_mode == OFFBOARD_MODE)
        assert hb.base_mode & 128
        await stub.sleep(1.5)
        assert v.mode == "OFFBOARD" and v.position_enu()[2] > 0.5  # climbing at 1 m/s
        stop.set()
        await task
        t_last = sent[-1]
        while v.mode == "OFFBOARD":
            await asyncio.sleep(0.005)
        dt = stub.sim_time() - t_last
        assert 0.5 <= dt <= 0.5 + 0.2, dt  # COM_OF_LOSS_T, then COM_OBL_RC_ACT (0: hold)
        assert v.mode == "HOLD"
        await g.wait_for("HEARTBEAT", lambda m: m.custom_mode == HOLD_MODE)
        st = await g.wait_for("STATUSTEXT", lambda m: "lost" in m.text.lower(), since=0)
        assert "Failsafe" in st.text
    finally:
        await _close(stub, [g])


async def test_land_after_offboard_lands_where_it_is():
    """PX4's LAND descends in place: not back to where the vehicle last held (its take-off point)."""
    stub, (g,) = await _stub(1, speed=4.0, params={"MPC_LAND_SPEED": 2.0})
    v = stub.vehicles[0]
    try:
        await stub.sleep(2.2)
        assert (await g.command(1, 400, 1)).result == 0
        stop = asyncio.Event()
        task = asyncio.create_task(_stream_velocity(g, stop, vz_ned=-1.0))
        await stub.sleep(1.2)
        assert (await g.command(1, 176, 1, 6, 0)).result == 0
        await stub.sleep(2.0)
        stop.set()
        await task
        east = asyncio.Event()  # then 2 m/s east (NED y) for 2 s
        task = asyncio.create_task(_stream_east(g, east))
        await stub.sleep(2.0)
        at_land = v.position_enu().copy()
        assert at_land[0] > 2.0 and at_land[2] > 1.0
        assert (await g.command(1, 21)).result == 0
        east.set()
        await task
        await g.wait_for("HEARTBEAT", lambda m: not m.base_mode & 128, timeout=30)
        assert np.hypot(*(v.position_enu()[:2] - at_land[:2])) < 1.0, (v.position_enu(), at_land)
    finally:
        await _close(stub, [g])


async def _stream_east(g: Gcs, stop: asyncio.Event) -> None:
    while not stop.is_set():
        g.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0x5C7, 0, 0, 0, 0.0, 2.0, 0.0, 0, 0, 0, 0, 0))
        await asyncio.sleep(0.05)


async def test_garbage_foreign_and_insane_setpoints_leave_it_running():
    stub, (g,) = await _stub(1, speed=4.0)
    v = stub.vehicles[0]
    try:
        await stub.sleep(2.2)
        good = mavlink.MAVLink_ping_message(1, 7, 0, 0).pack(g.mav)
        for junk in (
            b"",
            b"\x00" * 3,
            b"\xfd" * 300,
            bytes(range(256)) * 4,
            good[:7],
            good[:-3],
            good[:-1] + bytes([good[-1] ^ 0xFF]),
            b"\xfe\x09" + b"\xff" * 20,
        ):
            g.send_raw(junk)
        # arm for another system id and another component: ignored, no ACK
        since = time.monotonic()
        g.send(mavlink.MAVLink_command_long_message(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        g.send(mavlink.MAVLink_command_long_message(1, 99, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        await asyncio.sleep(0.3)
        assert not g.of_type("COMMAND_ACK", since) and not v.armed
        assert v.counters["rx_bad"] >= 5 and v.counters["rx_foreign"] >= 2
        # unsupported command -> UNSUPPORTED
        assert (await g.command(1, 31000)).result == 3
        # offboard with NaN / huge / inf setpoints
        assert (await g.command(1, 400, 1)).result == 0
        nan, inf = float("nan"), float("inf")
        bad = [
            (0x5C7, nan, nan, nan),
            (0x5C7, 1e30, -1e30, 1e30),
            (0x5C7, inf, -inf, nan),
            (0x9F8, 1e30, nan, -1e30),
            (0xDF8, nan, nan, nan),
        ]  # velocity and position masks
        for k in range(40):
            mask, a, b, c = bad[k % len(bad)]
            pos = mask == 0x9F8 or mask == 0xDF8
            g.send(
                mavlink.MAVLink_set_position_target_local_ned_message(
                    0,
                    1,
                    1,
                    1,
                    mask,
                    a if pos else 0,
                    b if pos else 0,
                    c if pos else 0,
                    0 if pos else a,
                    0 if pos else b,
                    0 if pos else c,
                    0,
                    0,
                    0,
                    nan,
                    nan,
                )
            )
            g.send(
                mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0x07, [nan, 1e30, 0, 0], 0, 0, 0, nan)
            )
            g.send(
                mavlink.MAVLink_set_position_target_local_ned_message(  # unsupported frame: refused
                    0, 1, 1, 6, 0x5C7, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
                )
            )
            if k == 25:
                g.send(mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
            await stub.sleep(0.05)
        await stub.sleep(1.0)
        assert v.counters["setpoints_refused"] >= 40
        assert np.all(np.isfinite(stub.physics.x)) and np.all(np.isfinite(stub.physics.v))
        assert np.all(np.abs(stub.physics.v) <= 12.0 + 1e-6)
        assert stub.tick_errors == 0
        # still answering
        since = time.monotonic()
        g.send(mavlink.MAVLink_ping_message(123, 9, 0, 0))
        pong = await g.wait_for("PING", lambda m: m.seq == 9, since=since)
        assert pong.target_system == 255
        await g.wait_for("HEARTBEAT", since=time.monotonic())
        assert g.of_type("ATTITUDE", since)
    finally:
        await _close(stub, [g])


async def test_own_local_frames_and_consistent_geodesy():
    spawn = [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (0.0, 20.0, 0.0)]
    stub, gcs = await _stub(3, speed=4.0, spawn=spawn)
    try:
        await asyncio.sleep(0.3)
        lat = []
        for i, g in enumerate(gcs):
            lp = g.of_type("LOCAL_POSITION_NED")[-1]
            assert abs(lp.x) < 1e-6 and abs(lp.y) < 1e-6  # each vehicle's own origin at its spawn
            gp = g.of_type("GLOBAL_POSITION_INT")[-1]
            lat.append((gp.lat * 1e-7, gp.lon * 1e-7))
            assert g.of_type("HEARTBEAT")[-1].get_srcSystem() == i + 1
            assert np.allclose(dq.translation(stub.vehicles[i].truth_pose()), spawn[i], atol=1e-9)
        import pymap3d

        for i in range(3):
            e, n, _ = pymap3d.geodetic2enu(lat[i][0], lat[i][1], 488.0, *stub.config.home)
            assert e == pytest.approx(spawn[i][0], abs=0.03) and n == pytest.approx(spawn[i][1], abs=0.03)
    finally:
        await _close(stub, gcs)


async def test_faults_death_link_drop_refuse_arm_low_battery(tmp_path):
    f = tmp_path / "faults.yaml"
    f.write_text(
        "vehicles:\n  1: {refuse_arm: true}\n  2: {link_drop: [[1.0, 2.0]]}\n"
        "  3: {death: 1.0}\n  4: {battery: 0.1}\n"
    )
    stub, gcs = await _stub(4, speed=2.0, faults=str(f))
    try:
        await stub.sleep(2.4)
        assert (await gcs[0].command(1, 400, 1)).result == 1  # refused: pre-arm fails
        assert not gcs[0].of_type("SYS_STATUS")[-1].onboard_control_sensors_health & (1 << 28)
        assert (await gcs[3].command(4, 400, 1)).result == 1  # low battery
        assert gcs[3].of_type("BATTERY_STATUS")[-1].charge_state >= 2
        t = time.monotonic()
        await asyncio.sleep(0.3)
        assert not gcs[2].of_type("HEARTBEAT", t) and not gcs[2].of_type("ATTITUDE", t)  # dead
        # vehicle 2 was silent during [1, 2) s sim and is back
        stamps = [stub.config.speed * (ts - t) for ts, m in gcs[1].msgs if m.get_type() == "ATTITUDE"]
        assert stamps and gcs[1].of_type("ATTITUDE", t)
        # the gap in the vehicle's own (simulated) clock: wall-clock arrival jitters under load,
        # and a stalled event loop sends the first stream after the gap late (CI: 1.17 s)
        boot = np.array(sorted(m.time_boot_ms for _, m in gcs[1].msgs if m.get_type() == "ATTITUDE")) / 1e3
        assert not ((boot >= 1.0) & (boot < 2.0)).any()  # silent all through [1, 2) s
        assert 0.8 < boot[boot < 1.0].max() and boot[boot >= 2.0].min() < 2.5  # and streaming either side
        stub.inject(2, loss_tx=1.0)
        await asyncio.sleep(0.05)
        t = time.monotonic()
        await asyncio.sleep(0.2)
        assert not gcs[1].of_type("ATTITUDE", t)
    finally:
        await _close(stub, gcs)


async def test_a_sample_taken_while_the_link_was_down_is_never_sent(tmp_path):
    """The physics of a loaded machine ends its step after the drop ended: what it sampled in the
    drop stays unsent, as a radio that was off when the estimate was made (CI sent a 1.99 s
    ATTITUDE after a [1, 2) s drop)."""
    f = tmp_path / "faults.yaml"
    f.write_text("vehicles:\n  1: {link_drop: [[1.0, 2.0]]}\n")
    stub, gcs = await _stub(1, speed=1.0, faults=str(f))
    step, slowed = stub.physics.step, []

    def slow_step(dt: float) -> None:  # a busy machine: one step near the drop's end takes 60 ms
        step(dt)
        if 1.95 <= stub.physics_time < 2.0 and not slowed:
            slowed.append(stub.physics_time)
            time.sleep(0.06)

    stub.physics.step = slow_step
    try:
        await stub.sleep(2.6)
        boot = np.array([m.time_boot_ms for _, m in gcs[0].msgs if m.get_type() == "ATTITUDE"]) / 1e3
        assert slowed and not ((boot >= 1.0) & (boot < 2.0)).any()
        assert boot.max() > 2.0
    finally:
        await _close(stub, gcs)


async def test_a_radio_delays_both_ways():
    """``latency`` delays what the vehicle sends, ``latency_rx`` what it hears: a TIMESYNC round
    trip then takes both, as over a real radio, and the vehicle answers when the request lands."""
    stub, (g,) = await _stub(1, speed=1.0)
    try:
        stub.inject(1, latency=0.06, latency_rx=0.04)
        await asyncio.sleep(0.2)
        rtts, heard = [], []
        for _ in range(5):
            t_send = time.monotonic()
            ts1 = int(t_send * 1e9)
            g.send(mavlink.MAVLink_timesync_message(0, ts1))
            m = await g.wait_for("TIMESYNC", lambda m, ts1=ts1: m.ts1 == ts1, timeout=2.0)
            t_back = max(t for t, x in g.msgs if x is m)
            rtts.append(t_back - t_send)
            heard.append(m.tc1 / 1e9 - (t_send - stub._t0))  # its clock: loop time since start
        assert min(rtts) == pytest.approx(0.10, abs=0.015)
        assert min(heard) == pytest.approx(0.04, abs=0.01)
    finally:
        await _close(stub, gcs=[g])


def test_the_shipped_radio_faults_delay_and_lose_both_ways():
    from pathlib import Path

    from sim_stub import load_faults

    faults = load_faults(str(Path(__file__).parents[1] / "missions" / "faults" / "radio.yaml"), 6)
    assert len(faults) == 6
    for f in faults:
        assert (f.latency, f.latency_rx, f.loss_tx, f.loss_rx) == (0.05, 0.05, 0.05, 0.05)


def test_fault_file_errors_name_the_field(tmp_path):
    from sim_stub import FaultError, load_faults

    f = tmp_path / "bad.yaml"
    f.write_text("vehicles:\n  2: {loss: 1.5}\n")
    with pytest.raises(FaultError, match=r"bad.yaml.*vehicles.2.*loss"):
        load_faults(str(f), 3)
    with pytest.raises(FaultError, match="outside 1..3"):
        load_faults({"vehicles": {7: {"death": 1}}}, 3)
    with pytest.raises(FaultError, match="unknown fault"):
        load_faults({"vehicles": {"all": {"explode": 1}}}, 3)


def test_realistic_profile_lags_and_tilts():
    from sim_stub.config import PROFILES
    from sim_stub.physics import Physics

    ph = Physics(np.zeros((2, 3)) + [0, 0, 5], np.zeros(2), PROFILES["realistic"], seed=1)
    ph.ground[:] = 0.0
    ph.frozen[:] = False
    ph.v_cmd[:] = [3.0, 0.0, 0.0]
    ph.step(0.01)
    ph.step(0.01)
    assert 0.0 < ph.v[0, 0] < 0.2  # acceleration-limited first-order response
    q = ph.attitude()[0]
    pitch_flu = math.asin(2 * (q[0] * q[2] - q[3] * q[1]))
    assert pitch_flu > 0.1  # nose down towards +x east (FLU: positive pitch)
    for _ in range(300):
        ph.step(0.01)
    assert ph.v[0, 0] == pytest.approx(3.0, abs=0.3)
    ideal = Physics(np.zeros((1, 3)), np.zeros(1), PROFILES["ideal"])
    ideal.frozen[:] = False
    ideal.v_cmd[:] = [1.0, -2.0, 0.5]
    for _ in range(100):
        ideal.step(0.01)
    assert np.allclose(ideal.pos[0], [1.0, -2.0, 0.5], atol=1e-9)


async def test_a_taken_local_port_falls_back_to_a_free_one(caplog):
    """The port a vehicle sends from is PX4's look, not its address: another program on it (a
    parallel test's socket) must not stop the stub, and the operator is told."""
    import socket

    from test_stub_support import Gcs

    from sim_stub import StubConfig

    g = await Gcs.open()
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    stub = await Stub(StubConfig(vehicles=1, api_ports=[g.port], local_ports=[port])).start()
    try:
        hb = await g.wait_for("HEARTBEAT", timeout=3, since=0.0)
        assert hb.get_srcSystem() == 1
        assert stub.io.links[0][0].local_port not in (0, port)
        assert f"local port 127.0.0.1:{port} is in use" in caplog.text
    finally:
        taken.close()
        await close_stub(stub, [g])
