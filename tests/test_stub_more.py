"""More of the stub on the wire (real UDP on 127.0.0.1, real pymavlink): the GCS link, telemetry
latency, packet loss both ways, GPS drift, SET_ATTITUDE_TARGET in OFFBOARD and the RTL flow.

Timing is judged in the vehicle's own simulated clock (time_boot_ms) wherever possible, so the
assertions hold on a loaded machine; wall-clock measurements are only compared between two
vehicles of the same stub.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Any

import numpy as np
import pytest
from netutil import free_port_block
from pymavlink.dialects.v20 import common as mavlink
from test_stub_support import Gcs, close_stub, open_stub

from commander import dq

log = logging.getLogger(__name__)
SPEED = 2.0
OFFBOARD_MODE = 6 << 16
RTL_MODE = (4 << 16) | (5 << 24)


class MultiGcs(Gcs):
    """One socket every vehicle streams to (the 14550 ground station); remembers each sysid's
    source address so it can command one vehicle among many over that link."""

    def __init__(self) -> None:
        super().__init__()
        self.addrs: dict[int, tuple[str, int]] = {}

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        n = len(self.msgs)
        super().datagram_received(data, addr)
        for _, m in self.msgs[n:]:
            self.addrs[m.get_srcSystem()] = addr

    def send_to(self, sysid: int, msg: Any) -> None:
        self.vehicle_addr = self.addrs[sysid]
        self.send(msg)

    def from_sys(self, sysid: int, name: str, since: float = 0.0) -> list[Any]:
        return [m for m in self.of_type(name, since) if m.get_srcSystem() == sysid]


_stub, _close = open_stub, close_stub


def _sim_rate(msgs: list[Any]) -> float:
    """Stream rate in the vehicle's own clock: messages per simulated second of time_boot_ms."""
    t = sorted(m.time_boot_ms for m in msgs)
    return (len(t) - 1) / ((t[-1] - t[0]) / 1e3)


def _q_ned(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


# --------------------------------------------------------------------------- 1. GCS link
async def test_gcs_link_sees_every_vehicle_capped_and_commands_over_it():
    gcs = await MultiGcs.open()
    gbase = free_port_block(3)
    stub, api = await _stub(3, speed=SPEED, gcs_port=gcs.port, gcs_local_port_base=gbase)
    try:
        await asyncio.sleep(0.2)
        t0 = time.monotonic()
        await asyncio.sleep(2.0)  # 4 s simulated
        t1 = time.monotonic()
        hb = {m.get_srcSystem() for m in gcs.of_type("HEARTBEAT", t0)}
        assert hb == {1, 2, 3}
        # each vehicle talks to the GCS from its own local port (PX4: 18570+i), not its API port
        assert {s: a[1] for s, a in gcs.addrs.items()} == {1: gbase, 2: gbase + 1, 3: gbase + 2}
        assert not set(stub.ports()) & {gbase, gbase + 1, gbase + 2}
        for sysid in (1, 2, 3):
            for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                rate = _sim_rate(gcs.from_sys(sysid, name, t0))
                log.info("GCS link vehicle %d %s %.2f Hz (sim)", sysid, name, rate)
                assert rate == pytest.approx(10.0, rel=0.15), (sysid, name)  # capped from 25..50 Hz
            # slower streams keep their own rate (per simulated second of the window)
            n_sys = len(gcs.from_sys(sysid, "SYS_STATUS", t0)) / ((t1 - t0) * SPEED)
            assert n_sys == pytest.approx(5.0, rel=0.3)
        # within a burst (one snapshot: one time_boot_ms) every vehicle's pose goes out before
        # anyone's slower streams, as from vehicles that each send their own estimate at once
        pose = {"ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"}
        seq = [m for t, m in gcs.msgs if t >= t0]
        late, burst, slow_seen = 0, None, False
        for m in seq:
            if m.get_type() in pose:
                if m.time_boot_ms != burst:
                    burst, slow_seen = m.time_boot_ms, False
                late += slow_seen
            elif m.get_type() != "HEARTBEAT":
                slow_seen = True
        assert late == 0 and len(seq) > 100
        # the API link is not capped: far above the 10 Hz cap, never above its own 50 Hz. A stall of
        # the shared event loop longer than the stub's catch-up (4 periods, 40 ms wall here) drops
        # messages as PX4 does, so a loaded machine may see fewer (42 Hz on one CI run).
        api_rate = _sim_rate([m for t, m in api[0].msgs if t >= t0 and m.get_type() == "ATTITUDE"])
        assert 30.0 <= api_rate <= 50.0 * 1.15, api_rate
        # command vehicle 2 over the GCS link: the ACK comes back there, not on its API link
        await stub.sleep(max(0.0, 2.3 - stub.sim_time()))  # boot: pre-arm checks pass
        since = time.monotonic()
        gcs.send_to(2, mavlink.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        ack = await gcs.wait_for(
            "COMMAND_ACK", lambda m: m.get_srcSystem() == 2 and m.command == 400, since=since
        )
        assert ack.result == 0 and ack.target_system == 255 and stub.vehicle(2).armed
        assert not stub.vehicle(1).armed and not stub.vehicle(3).armed
        hb2 = await gcs.wait_for(
            "HEARTBEAT", lambda m: m.get_srcSystem() == 2 and m.base_mode & 128, since=since
        )
        assert hb2.base_mode & 128
        await asyncio.sleep(0.2)
        assert not api[1].of_type("COMMAND_ACK", since)
        # a command for sysid 3 sent to vehicle 2's GCS port is not vehicle 2's business
        since = time.monotonic()
        gcs.send_to(2, mavlink.MAVLink_command_long_message(3, 1, 178, 0, 1, 2, 0, 0, 0, 0, 0))
        await asyncio.sleep(0.3)
        assert not gcs.of_type("COMMAND_ACK", since)
        # PING over the GCS link
        since = time.monotonic()
        gcs.send_to(3, mavlink.MAVLink_ping_message(5, 77, 0, 0))
        pong = await gcs.wait_for("PING", lambda m: m.seq == 77, since=since)
        assert pong.get_srcSystem() == 3
    finally:
        await _close(stub, api)
        gcs.close()


# ----------------------------------------------------------------------- 2. latency
async def test_telemetry_latency_relative_to_a_clean_vehicle():
    lat = 0.3
    stub, gcs = await _stub(2, speed=SPEED, faults={"vehicles": {2: {"latency": lat}}})
    try:
        await asyncio.sleep(0.3)
        t0 = time.monotonic()
        await asyncio.sleep(1.5)
        # arrival (wall, scaled to sim s) minus the vehicle's own stamp: equal clocks for both
        off = []
        for g in gcs:
            d = [
                SPEED * (t - t0) - m.time_boot_ms / 1e3
                for t, m in g.msgs
                if t >= t0 and m.get_type() == "ATTITUDE"
            ]
            off.append((float(np.median(d)), float(np.min(d))))
        d_med, d_min = off[1][0] - off[0][0], off[1][1] - off[0][1]
        log.info("ATTITUDE extra delay of vehicle 2: median %.3f, min %.3f sim s", d_med, d_min)
        assert d_med == pytest.approx(lat, abs=0.06) and d_min == pytest.approx(lat, abs=0.06)
        # PING round trips and a COMMAND_ACK are late by the same amount
        rtt: list[list[float]] = [[], []]
        for k in range(6):
            for i, g in enumerate(gcs):
                sent = time.monotonic()
                g.send(mavlink.MAVLink_ping_message(k, 100 + k, 0, 0))
                pong = await g.wait_for("PING", lambda m, k=k: m.seq == 100 + k, timeout=2, since=sent)
                arr = next(t for t, m in reversed(g.msgs) if m is pong)
                rtt[i].append(SPEED * (arr - sent))
        log.info("PING rtt sim s: clean %s, latency %s", np.round(rtt[0], 3), np.round(rtt[1], 3))
        assert min(rtt[0]) < 0.05
        assert min(rtt[1]) - min(rtt[0]) == pytest.approx(lat, abs=0.06)
        acks: list[list[float]] = [[], []]
        for _ in range(3):
            for i, g in enumerate(gcs):
                sent = time.monotonic()
                await g.command(i + 1, 178, 1, 2)
                arr = next(t for t, m in reversed(g.msgs) if m.get_type() == "COMMAND_ACK")
                acks[i].append(SPEED * (arr - sent))
        log.info("COMMAND_ACK delay sim s: clean %s, latency %s", np.round(acks[0], 3), np.round(acks[1], 3))
        assert min(acks[1]) - min(acks[0]) == pytest.approx(lat, abs=0.06)
    finally:
        await _close(stub, gcs)


# ---------------------------------------------------------------------- 3. packet loss
async def test_packet_loss_tx_and_rx():
    faults = {"vehicles": {2: {"loss_tx": 0.5}, 3: {"loss_rx": 0.5}}}
    stub, gcs = await _stub(3, speed=SPEED, faults=faults)
    try:
        await asyncio.sleep(0.2)
        t0 = time.monotonic()
        await asyncio.sleep(2.0)
        # telemetry of vehicle 2 against vehicle 1's in the same simulated window
        stamps = [
            np.array([m.time_boot_ms for t, m in g.msgs if t >= t0 and m.get_type() == "ATTITUDE"])
            for g in gcs
        ]
        a, b = stamps[0].min() + 100, stamps[0].max() - 100
        n = [int(((s >= a) & (s <= b)).sum()) for s in stamps]
        expected = 50.0 * (b - a) / 1e3
        ratio = [k / expected for k in n]
        log.info(
            "ATTITUDE received / nominal 50 Hz: %s (n=%s, nominal %.0f)", np.round(ratio, 3), n, expected
        )
        # the clean vehicle is the reference: a starved event loop thins every stream alike
        assert ratio[0] > 0.7
        assert n[2] == pytest.approx(n[0], abs=2)  # loss_rx does not touch telemetry
        assert n[1] / n[0] == pytest.approx(0.5, abs=0.12)  # loss_tx 0.5
        # PINGs and commands: loss_rx 0.5 leaves about half unanswered, loss_tx eats half the answers
        since = time.monotonic()
        for k in range(100):
            for g in gcs:
                g.send(mavlink.MAVLink_ping_message(k, 1000 + k, 0, 0))
            if k % 10 == 9:
                await asyncio.sleep(0.01)
        for k in range(60):
            for i, g in enumerate(gcs):
                g.send(mavlink.MAVLink_command_long_message(i + 1, 1, 178, 0, 1, 2, 0, 0, 0, 0, 0))
            if k % 10 == 9:
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.5)
        pongs = [len({m.seq for m in g.of_type("PING", since) if m.seq >= 1000}) for g in gcs]
        acks = [len([m for m in g.of_type("COMMAND_ACK", since) if m.command == 178]) for g in gcs]
        log.info("PINGs answered of 100: %s; COMMAND_ACKs of 60: %s", pongs, acks)
        assert pongs[0] == 100 and acks[0] == 60
        assert 35 <= pongs[1] <= 65 and 18 <= acks[1] <= 42
        assert 35 <= pongs[2] <= 65 and 18 <= acks[2] <= 42
        c2, c3 = stub.vehicle(2).counters, stub.vehicle(3).counters
        assert c2["tx_dropped"] > 0 and c2["rx_dropped"] == 0
        assert c3["rx_dropped"] > 0 and c3["tx_dropped"] == 0
    finally:
        await _close(stub, gcs)


# ------------------------------------------------------------------------ 4. GPS drift
async def test_gps_drift_in_reported_position_not_in_truth():
    start, rate = 1.0, (0.5, -0.25, 0.1)  # world ENU m/s
    faults = {"vehicles": {1: {"gps_drift": {"start": start, "rate": list(rate)}}}}
    stub, gcs = await _stub(2, speed=SPEED, faults=faults)
    try:
        await stub.sleep(max(0.0, 3.5 - stub.sim_time()))
        lp = gcs[0].of_type("LOCAL_POSITION_NED")
        assert lp[-1].time_boot_ms > 3000
        worst = 0.0
        for m in lp:
            d = max(0.0, m.time_boot_ms / 1e3 - start)
            exp = np.array([rate[1], rate[0], -rate[2]]) * d  # NED
            err = float(np.abs(np.array([m.x, m.y, m.z]) - exp).max())
            worst = max(worst, err)
        log.info(
            "LOCAL_POSITION_NED drift: last %s at t=%.2f, worst error %.4f m",
            (lp[-1].x, lp[-1].y, lp[-1].z),
            lp[-1].time_boot_ms / 1e3,
            worst,
        )
        assert worst < 2e-3
        assert math.hypot(lp[-1].x, lp[-1].y) > 1.0  # it really drifted (> 2.5 s at 0.56 m/s)
        # the geodetic position drifts the same way, relative altitude too
        spawn = stub.spawn[0]
        for m in gcs[0].of_type("GLOBAL_POSITION_INT")[-10:]:
            d = max(0.0, m.time_boot_ms / 1e3 - start)
            e, n, u = stub.geo_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
            assert np.allclose([e, n, u], spawn + np.array(rate) * d, atol=0.02), (e, n, u)
            assert m.relative_alt * 1e-3 == pytest.approx(rate[2] * d, abs=0.005)
        raw = gcs[0].of_type("GPS_RAW_INT")[-1]
        e, n, _ = stub.geo_to_enu(raw.lat * 1e-7, raw.lon * 1e-7, raw.alt * 1e-3)
        d = raw.time_usec / 1e6 - start
        assert e - spawn[0] == pytest.approx(rate[0] * d, abs=0.03) and n - spawn[1] == pytest.approx(
            rate[1] * d, abs=0.03
        )
        # truth does not drift, and the clean vehicle reports its spawn point
        assert np.allclose(dq.translation(stub.vehicles[0].truth_pose()), spawn, atol=1e-9)
        lp2 = gcs[1].of_type("LOCAL_POSITION_NED")[-1]
        assert abs(lp2.x) < 1e-6 and abs(lp2.y) < 1e-6 and abs(lp2.z) < 1e-6
    finally:
        await _close(stub, gcs)


# -------------------------------------------------------------- 5. SET_ATTITUDE_TARGET
async def _stream_attitude(g: Gcs, sp: dict, stop: asyncio.Event) -> None:
    while not stop.is_set():
        r = sp.get("rates", (0.0, 0.0, 0.0))
        g.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, sp["mask"], sp["q"], *r, sp["thrust"]))
        await asyncio.sleep(0.05)


def _fit_slope(msgs: list[Any], field: str) -> float:
    t = np.array([m.time_boot_ms / 1e3 for m in msgs])
    y = np.unwrap(np.array([getattr(m, field) for m in msgs]))
    return float(np.polyfit(t, y, 1)[0])


async def test_set_attitude_target_attitude_and_rates_in_offboard():
    stub, (g,) = await _stub(1, speed=SPEED)
    v = stub.vehicles[0]
    yaw = math.pi / 2  # spawn heading: east
    stop = asyncio.Event()
    sp = {"mask": 0x07, "q": _q_ned(0, 0, yaw), "thrust": 0.65}  # attitude + thrust, above hover 0.5
    task = asyncio.create_task(_stream_attitude(g, sp, stop))
    try:
        await stub.sleep(max(0.0, 2.3 - stub.sim_time()))
        assert (await g.command(1, 400, 1)).result == 0
        await stub.sleep(1.2)  # > offboard_warmup of stream
        assert (await g.command(1, 176, 1, 6, 0)).result == 0
        assert v.mode == "OFFBOARD"
        # thrust above hover: climbs
        s = time.monotonic()
        await stub.sleep(2.0)
        lp = g.of_type("LOCAL_POSITION_NED", s)
        log.info("thrust 0.65: z %.2f -> %.2f, vz %.2f", lp[0].z, lp[-1].z, lp[-1].vz)
        assert lp[-1].z < -2.5 and lp[-1].vz < -2.0 and v.landed_state == 2
        # a 0.3 rad roll: ATTITUDE shows it, the vehicle slides to its right (south)
        sp.update(thrust=0.6, q=_q_ned(0.3, 0.0, yaw))
        s = time.monotonic()
        await stub.sleep(1.0)
        att = g.of_type("ATTITUDE", s)[-1]
        lp = g.of_type("LOCAL_POSITION_NED", s)[-1]
        log.info(
            "roll sp 0.3: ATTITUDE roll %.4f pitch %.4f yaw %.4f, vx %.2f vy %.2f, agl %.1f",
            att.roll,
            att.pitch,
            att.yaw,
            lp.vx,
            lp.vy,
            stub.physics.agl()[0],
        )
        assert att.roll == pytest.approx(0.3, abs=0.01) and abs(att.pitch) < 0.01
        assert att.yaw == pytest.approx(yaw, abs=0.02)
        assert lp.vx < -0.5 and abs(lp.vy) < 0.3
        # body rates + thrust (attitude ignored): roll, pitch, yaw integrate at the commanded rates
        sp.update(mask=0x80, q=[1.0, 0.0, 0.0, 0.0], rates=(-0.3, 0.2, 0.4), thrust=0.55)
        s = time.monotonic()
        await stub.sleep(1.0)
        att = g.of_type("ATTITUDE", s)
        msgs = att[len(att) // 5 :]
        r_rate, p_rate, y_rate = (_fit_slope(msgs, f) for f in ("roll", "pitch", "yaw"))
        log.info(
            "rates sp (-0.3, 0.2, 0.4): fitted %.3f %.3f %.3f rad/s, yawspeed %.3f, agl %.1f",
            r_rate,
            p_rate,
            y_rate,
            att[-1].yawspeed,
            stub.physics.agl()[0],
        )
        assert r_rate == pytest.approx(-0.3, abs=0.03)
        assert p_rate == pytest.approx(0.2, abs=0.03) and y_rate == pytest.approx(0.4, abs=0.03)
        assert att[-1].yawspeed == pytest.approx(0.4, abs=0.02)
        # level, thrust below hover: decelerates and descends
        sp.update(mask=0x07, q=_q_ned(0.0, 0.0, yaw), rates=(0.0, 0.0, 0.0), thrust=0.35)
        s = time.monotonic()
        await stub.sleep(2.5)
        lp = g.of_type("LOCAL_POSITION_NED", s)
        peak = min(m.z for m in lp)
        log.info("thrust 0.35: peak z %.2f, end z %.2f, vz %.2f", peak, lp[-1].z, lp[-1].vz)
        assert lp[-1].vz > 0.5 and lp[-1].z > peak + 0.3  # NED: moving down
        assert stub.physics.agl()[0] > 1.0 and v.landed_state == 2
        # a NaN quaternion is refused: the state stays finite, the attitude does not jump
        sp.update(thrust=0.5)
        await stub.sleep(0.3)
        refused = v.counters["setpoints_refused"]
        stop.set()
        await task
        nan, level = math.nan, _q_ned(0.0, 0.0, yaw)
        bad = [
            (0x07, [nan, 1.0, 0.0, 0.0], (0, 0, 0), 0.5),  # NaN w: must not become a 180 deg roll
            (0x07, [nan] * 4, (0, 0, 0), 0.5),
            (0x07, [0.0, math.inf, 0.0, 0.0], (0, 0, 0), 0.5),
            (0x07, [0.0, 0.0, 0.0, 0.0], (0, 0, 0), 0.5),
            (0x07, level, (0, 0, 0), nan),  # NaN thrust
            (0x80, [1.0, 0.0, 0.0, 0.0], (nan, 0.1, 0.0), 0.5),  # NaN body rate
        ]
        thrust0 = v.sp_thrust
        for mask, q, r, thr in bad:
            for _ in range(5):
                g.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, *r, thr))
            await stub.sleep(0.05)
        await stub.sleep(0.1)
        assert v.counters["setpoints_refused"] - refused == 5 * len(bad)
        assert v.sp_kind == "att" and v.sp_thrust == thrust0
        assert np.isfinite(stub.physics.x).all() and np.isfinite(stub.physics.v).all()
        assert np.isfinite(v.sp_rp).all() and abs(v.sp_rp).max() < 0.02  # still the level setpoint
        s = time.monotonic()
        att = await g.wait_for("ATTITUDE", since=s)
        assert abs(att.roll) < 0.02 and abs(att.pitch) < 0.02
    finally:
        stop.set()
        await task
        await _close(stub, [g])


# ----------------------------------------------------------------------------- 6. RTL
async def test_rtl_returns_above_home_lands_and_disarms():
    params = {"RTL_RETURN_ALT": 5.0, "MIS_TAKEOFF_ALT": 3.0, "MPC_LAND_SPEED": 2.0, "COM_DISARM_LAND": 1.0}
    stub, gcs = await _stub(2, speed=SPEED, params=params, spawn=[(0.0, 0.0, 0.0), (4.0, 0.0, 0.0)])
    home_alt = stub.config.home[2]
    try:
        await stub.sleep(max(0.0, 2.3 - stub.sim_time()))
        assert (await gcs[0].command(1, 20)).result == 1  # not armed: nothing to return from
        # vehicle 1 takes off below RTL_RETURN_ALT (3 m), vehicle 2 above it (7 m)
        for i, alt in ((0, math.nan), (1, home_alt + 7.0)):
            assert (await gcs[i].command(i + 1, 400, 1)).result == 0
            assert (await gcs[i].command(i + 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, alt)).result == 0
        for i, alt in ((0, 3.0), (1, 7.0)):
            await gcs[i].wait_for(
                "GLOBAL_POSITION_INT", lambda m, a=alt: m.relative_alt > (a - 0.1) * 1e3, 10
            )
        # fly both away from home: DO_REPOSITION (COMMAND_INT, degE7)
        for i, off in ((0, (8.0, 6.0)), (1, (-6.0, 8.0))):
            e, n = stub.spawn[i][0] + off[0], stub.spawn[i][1] + off[1]
            lat, lon, _ = stub.enu_to_geo(np.array([[e, n, 0.0]]))[0]
            gcs[i].send(
                mavlink.MAVLink_command_int_message(
                    i + 1, 1, 0, 192, 0, 0, -1, 0, 0, math.nan, int(lat * 1e7), int(lon * 1e7), math.nan
                )
            )
            await gcs[i].wait_for("COMMAND_ACK", lambda m: m.command == 192 and m.result == 0)
        for i in range(2):
            await gcs[i].wait_for("LOCAL_POSITION_NED", lambda m: math.hypot(m.x, m.y) > 7.0, 10)
        since = time.monotonic()
        for i in range(2):
            assert (await gcs[i].command(i + 1, 20)).result == 0
            assert stub.vehicles[i].mode == "RTL"
        for i in range(2):
            await gcs[i].wait_for(
                "HEARTBEAT", lambda m: m.custom_mode == RTL_MODE and m.base_mode & 128, since=since
            )
        for i in range(2):
            await gcs[i].wait_for("HEARTBEAT", lambda m: not m.base_mode & 128, timeout=20, since=since)
        for i in range(2):
            v = stub.vehicles[i]
            lp = gcs[i].of_type("LOCAL_POSITION_NED", since)
            gp = gcs[i].of_type("GLOBAL_POSITION_INT", since)
            # PX4: climb to RTL_RETURN_ALT, or keep the current altitude if already higher
            ret = max(5.0, -lp[0].z)
            rel = np.array([m.relative_alt / 1e3 for m in gp])
            dist = np.array([math.hypot(m.x, m.y) for m in lp])
            z = -np.array([m.z for m in lp])
            first = int(np.argmax(z >= ret - 0.2))  # return altitude reached
            leg = z[first:][dist[first:] > 1.0]  # altitude on the way home
            low = np.zeros(len(z), dtype=bool)
            low[first:] = z[first:] < ret - 1.0  # coming down
            log.info(
                "RTL vehicle %d: entry alt %.2f, return alt %.2f, max rel alt %.2f, altitude on the way"
                " home %.2f..%.2f, max dist from home while descending %.2f, final local %s, %.1f sim s",
                i + 1,
                -lp[0].z,
                ret,
                rel.max(),
                leg.min(),
                leg.max(),
                dist[low].max(),
                v.local_ned().round(3),
                (lp[-1].time_boot_ms - lp[0].time_boot_ms) / 1e3,
            )
            assert rel.max() == pytest.approx(ret, abs=0.15)
            assert len(leg) > 10 and np.all(np.abs(leg - ret) < 0.25)
            # it comes down above home, not on the way
            assert low.any() and dist[low].max() < 0.5
            assert not v.armed and v.landed_state == 1
            assert np.linalg.norm(v.position_enu()[:2] - stub.spawn[i][:2]) < 0.3
            assert abs(v.position_enu()[2] - stub.spawn[i][2]) < 0.02
            ext = gcs[i].of_type("EXTENDED_SYS_STATE")[-1]
            assert ext.landed_state == 1
        assert -gcs[1].of_type("LOCAL_POSITION_NED", since)[0].z > 6.5  # vehicle 2 was above 5 m
        # the return altitude is climbed to before the vehicle heads home (vehicle 1)
        lp = gcs[0].of_type("LOCAL_POSITION_NED", since)
        first = next(k for k, m in enumerate(lp) if -m.z >= 4.8)
        assert math.hypot(lp[first].x, lp[first].y) > 6.0
    finally:
        await _close(stub, gcs)
