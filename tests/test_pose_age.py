"""A pose is as old as its sample, not its datagram: the TIMESYNC clock map and the pose-age rule.

The estimator (links/timesync.py) on synthetic round trips with jitter, outliers, a clock that
runs at another rate and one that jumps; on PX4 v1.16's own clock (the recorded hexagon flight);
then the rule in VehicleState, the stub answering and stamping as PX4 does, and a flight whose
telemetry the stub delays: the commander sees the delay and takes the vehicle out of the problem.
"""

from __future__ import annotations

import asyncio
import gzip
import math
from pathlib import Path

import numpy as np
import pytest
from flightutil import fly_stub, quick, until
from netutil import eventually, free_ports
from pymavlink.dialects.v20 import common as mavlink

import links
from commander.flightlog import read_flight_log
from commander.runner import State
from links import frames
from links.timesync import RESET_AFTER, RTT_OK, ClockSync
from sim_stub import Stub
from sim_stub import fit_response as fr

HOME = (47.397742, 8.545594, 488.0)
TLOG = fr.DATA / fr.TLOG


def round_trips(sync: ClockSync, n: int, *, offset: float, rate: float = 1.0, period: float = 0.2,
                t0: float = 100.0, seed: int = 1, outliers: float = 0.0) -> list[float]:
    """``n`` requests ``period`` s apart to a clock reading ``offset + rate * ours``; each leg
    delayed 0.2-3 ms, a fraction ``outliers`` of answers 0.3-1 s late on the way back only.
    Returns the estimator's error (s) in mapping the vehicle's clock now, after each one."""
    rng = np.random.default_rng(seed)
    errs = []
    for k in range(n):
        sent = t0 + k * period
        up, down = rng.uniform(2e-4, 3e-3, 2)
        if rng.random() < outliers:
            down += rng.uniform(0.3, 1.0)
        theirs = offset + rate * (sent + up)
        sync.add_sample(sent, theirs, sent + up + down)
        now = sent + up + down
        mapped = sync.to_local(offset + rate * now, now)
        errs.append(math.nan if mapped is None else mapped - now)
    return errs


def worst(errs: list[float]) -> float:
    """The largest error once the map is known (NaN before); inf if it never was."""
    known = [abs(e) for e in errs if not math.isnan(e)]
    return max(known) if known else math.inf


def test_the_offset_of_a_clock_from_jittered_round_trips():
    sync = ClockSync("v")
    errs = round_trips(sync, 50, offset=-73.25)
    assert all(math.isnan(e) for e in errs[:3])  # (0.4 s of round trips: no rate yet)
    assert worst(errs) < 2e-3, errs  # half the round trip at most
    assert abs(sync.offset - 73.25) < 2e-3 and sync.rate == pytest.approx(1.0, abs=5e-3)


def test_a_late_answer_is_not_a_measurement():
    """One leg 0.3-1 s late (a loaded ground station reads the answer late): its round trip is
    too long to say when the vehicle answered, so it is not used; it never moves the offset."""
    sync = ClockSync("v")
    errs = round_trips(sync, 200, offset=5.0, outliers=0.2)
    assert sync.rejected_rtt > 20
    assert worst(errs) < 2e-3


def test_a_radio_link_s_own_latency_is_used_and_a_spike_on_it_is_not():
    """A telemetry radio's round trip is its latency, 60-140 ms, every time: those round trips
    are the link's shortest, so they are used (the map is known, to half their legs'
    difference); one leg 0.15 s later than the link's own is a queue, and is not."""
    for latency in (0.03, 0.07):  # each way
        sync = ClockSync("v")
        rng = np.random.default_rng(2)
        for k in range(60):
            sent = 100.0 + 0.2 * k
            up, down = latency + rng.uniform(0.0, 3e-3, 2)
            late = k % 7 == 6
            down += 0.15 if late else 0.0
            taken = sync.add_sample(sent, 5.0 + sent + up, sent + up + down)
            assert taken != late or k < 1, (latency, k, taken)
        now = sent + up + down
        mapped = sync.to_local(5.0 + now, now)
        assert mapped is not None and abs(mapped - now) < 3e-3, (latency, mapped)
    sync = ClockSync("v")  # over MAX_RTT: never, however steady
    for k in range(20):
        assert not sync.add_sample(100.0 + 0.2 * k, 5.0 + 100.0 + 0.2 * k + 0.11, 100.0 + 0.2 * k + 0.22)


def test_a_clock_at_another_rate_is_fitted():
    """A PX4 SITL on a loaded machine runs its clock at 0.8-1.0 of real time, a stub at its
    speed: an offset alone would be off by a tenth of every second since the last sample."""
    for rate in (0.81, 4.0):
        sync = ClockSync("v")
        errs = round_trips(sync, 60, offset=-3.0, rate=rate)
        assert sync.rate == pytest.approx(rate, rel=0.01)
        assert worst(errs[10:]) < 3e-3, (rate, errs)


def test_a_clock_jump_resets_after_a_few_answers():
    """The vehicle rebooted (its clock starts again): the first answers off the estimate are
    outliers, then the estimate starts again on the new clock; no pose maps to nonsense meanwhile
    beyond the answers it took to decide."""
    sync = ClockSync("v")
    round_trips(sync, 20, offset=-50.0)
    errs = round_trips(sync, 20, offset=-150.0, t0=104.0)  # 100 s back
    assert sync.resets == 1 and sync.rejected_outliers == RESET_AFTER
    assert all(math.isnan(e) for e in errs[RESET_AFTER - 1:RESET_AFTER + 2])  # (starting again)
    assert worst(errs[RESET_AFTER:]) < 2e-3


def test_only_answers_to_our_own_requests_count():
    now = [10.0]
    sync = ClockSync("v", clock=lambda: now[0])
    ts1 = sync.request()
    assert not sync.on_reply(123_000_000_000, ts1 + 1)  # echoes no request of ours
    assert not sync.on_reply(-5, ts1)  # a negative clock
    now[0] += 0.002
    assert sync.on_reply(50_000_000_000, ts1)
    assert not sync.on_reply(50_000_000_000, ts1)  # the same answer again
    assert sync.unmatched == 3 and sync.samples == 1
    assert not sync.known  # (one round trip says no rate yet)
    for k in range(1, 4):
        now[0] = 10.0 + 0.2 * k
        ts1 = sync.request()
        now[0] += 0.002
        assert sync.on_reply(int((50.0 + 0.2 * k) * 1e9), ts1)
    assert sync.offset == pytest.approx(10.001 - 50.0, abs=1e-6)


def test_an_old_estimate_is_not_used():
    now = [0.0]
    sync = ClockSync("v", clock=lambda: now[0])
    for k in range(4):
        sync.add_sample(0.2 * k, 7.0 + 0.2 * k, 0.2 * k + 0.001)
    now[0] = 0.7
    assert sync.known
    now[0] = 11.0
    assert not sync.known and sync.to_local(18.0) is None


# ------------------------------------------------------------------ PX4 v1.16's own clock
def _tlog_records(tmp: Path) -> list[tuple[float, object]]:
    from pymavlink import mavutil

    path = tmp / "flight.tlog"
    path.write_bytes(gzip.decompress(TLOG.read_bytes()))
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while (m := conn.recv_match(blocking=False)) is not None:
        out.append((m._timestamp, m))
    conn.close()
    return out


def test_px4_v116_clock_in_the_recorded_hexagon_flight(tmp_path):
    """What PX4 v1.16 (SIH, six instances) sent: TIMESYNC requests (tc1 = 0) at 10 Hz of its
    boot clock, the clock of its ODOMETRY stamps; that clock ran at 0.81-1.0 of the host's. The
    recording has no round trips (the commander of the time sent no TIMESYNC), so PX4's own
    requests stand in for answers: arrival = both ends of a round trip of 0, i.e. the estimate
    includes their one-way delay. Mapped with it, ODOMETRY arrives a few ms after its sample, and
    the poses the commander's loop read a second late show a second old (their arrival said
    fresh)."""
    recs = _tlog_records(tmp_path)
    ts = [(t, m) for t, m in recs if m.get_type() == "TIMESYNC"]
    assert ts and all(m.tc1 == 0 for _, m in ts)
    assert {m.get_srcSystem() for _, m in ts} == set(range(1, 7))
    now = [0.0]
    syncs = {s: ClockSync(f"vehicle {s}", clock=lambda: now[0]) for s in range(1, 7)}
    delays: dict[int, list[float]] = {s: [] for s in syncs}
    last_odometry: dict[int, int] = {}
    lead = []
    for t, m in recs:
        kind, s = m.get_type(), m.get_srcSystem()
        now[0] = t
        if kind == "TIMESYNC":
            if s in last_odometry:
                lead.append(m.ts1 * 1e-9 - last_odometry[s] * 1e-6)
            syncs[s].add_sample(t, m.ts1 * 1e-9, t)
        elif kind == "ODOMETRY" and s in syncs:
            last_odometry[s] = m.time_usec
            mapped = syncs[s].to_local(m.time_usec * 1e-6)
            if mapped is not None:
                delays[s].append(t - mapped)
    # the same clock: a request is stamped 0-100 ms after the newest ODOMETRY sample before it
    assert 0.0 < float(np.percentile(lead, 1)) and float(np.percentile(lead, 99)) < 0.1
    for s, sync in syncs.items():
        d = np.array(delays[s])
        assert len(d) > 3000
        assert 0.0 < float(np.median(d)) < 0.015, (s, np.median(d))
        assert float(np.percentile(d, 99)) < 0.1
        assert 10 <= int((d > 0.5).sum()) <= 20  # the commander's stalls: late, and now seen so
        assert 0.8 < sync.rate < 1.0
        assert sync.resets <= 3  # (one-way samples: a sustained late delivery looks like a jump)


# ------------------------------------------------------------------ the rule in VehicleState
def _state(now: list[float]) -> links.VehicleState:
    return links.VehicleState(1, links.SwarmOrigin(frames.GeoPoint(*HOME)), clock=lambda: now[0])


def _odometry(ms: int) -> object:
    return mavlink.MAVLink_odometry_message(
        ms * 1000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, 1.0, 2.0, -3.0,
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [math.nan] + [0.0] * 20,
        [math.nan] + [0.0] * 20, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT)


def _synced(now: list[float], boot_at: float = 40.0) -> links.VehicleState:
    """A state whose vehicle booted at our ``boot_at`` (its clock = ours - boot_at): four
    round trips over the 0.6 s before ``now``."""
    st, end = _state(now), now[0]
    for k in range(4):
        now[0] = end - 0.6 + 0.2 * k
        ts1 = st.timesync.request()
        st.timesync.on_reply(int((now[0] - boot_at) * 1e9), ts1)
    now[0] = end
    return st


def test_a_late_pose_is_as_old_as_its_sample():
    now = [100.0]
    st = _synced(now)
    st.apply_mavlink(_odometry(int((100.0 - 40.0 - 0.8) * 1e3)))  # sampled 0.8 s ago
    assert st.age("local_position") == pytest.approx(0.8, abs=2e-3)
    assert st.age("attitude") == pytest.approx(0.8, abs=2e-3)
    assert st.pose_delay == pytest.approx(0.8, abs=2e-3)
    assert st.summary()["pose_delay"] == pytest.approx(0.8, abs=2e-3)
    assert st.summary()["clock"]["known"]


def test_a_pose_stamped_in_the_future_is_as_old_as_its_arrival():
    now = [100.0]
    st = _synced(now)
    st.apply_mavlink(_odometry(int((100.0 - 40.0 + 5.0) * 1e3)))  # the clock ran ahead
    assert st.age("local_position") == 0.0 and st.future_stamps == 1
    now[0] += 0.3
    assert st.age("local_position") == pytest.approx(0.3)


def test_without_timesync_the_age_counts_from_arrival(caplog):
    now = [100.0]
    st = _state(now)
    now[0] += 4.0
    with caplog.at_level("INFO", logger="links.state"):
        st.apply_mavlink(_odometry(1_000))
        st.apply_mavlink(_odometry(1_020))
    assert st.age("local_position") == 0.0 and math.isnan(st.pose_delay)
    assert sum("no clock offset" in r.getMessage() for r in caplog.records) == 1


def test_a_reboot_forgets_the_offset():
    now = [100.0]
    st = _synced(now)
    st.apply_mavlink(_odometry(int(60.0 * 1e3)))
    st.apply_mavlink(_odometry(300))  # the clock started again: 60 s back
    assert not st.timesync.known and st.timesync.resets == 1
    assert st.age("local_position") == 0.0  # fresh (by arrival) until the next round trip


# ------------------------------------------------------------------ the stub, over UDP
async def test_stub_delay_shows_in_the_pose_age():
    """The stub delays vehicle 2's telemetry by 0.8 s: its pose ages, mapped by TIMESYNC, say
    0.8 s; by arrival they said a few ms (the old rule). Vehicle 1 stays fresh."""
    from test_links_stub import stub_config, urls

    cfg = stub_config(2, speed=2.0)
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), timeout=5)
        try:
            v1, v2 = swarm.vehicles
            await asyncio.sleep(2.0)  # (a few round trips: the map is known)
            assert v2.state.age("local_position") < 0.15
            stub.inject(2, latency=1.6)  # sim s: 0.8 s of ours at speed 2
            await asyncio.sleep(2.0)
            ages2, ages1 = [], []
            for _ in range(20):
                await asyncio.sleep(0.05)
                ages2.append(v2.state.age("local_position"))
                ages1.append(v1.state.age("local_position"))
            assert 0.75 < min(ages2) and max(ages2) < 0.95, ages2
            assert max(ages1) < 0.15, ages1
            assert 0.75 < v2.state.pose_delay < 0.85
            sync = v2.state.timesync
            assert sync.rate == pytest.approx(2.0, rel=0.02)  # the stub's speed
            assert sync.rejected_rtt > 0  # its answers come 0.8 s late: not used
            assert v2.state.summary()["clock"]["known"]
        finally:
            await swarm.close()


async def test_stub_answers_timesync_with_its_boot_clock():
    """As PX4 v1.16: tc1 = its boot clock in ns (the clock of its pose stamps), ts1 echoed."""
    from test_links_stub import stub_config, urls

    cfg = stub_config(1, speed=1.0)
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls(cfg), timeout=5)
        v = swarm.vehicles[0]
        try:
            await eventually(lambda: v.state.timesync.known, 5.0)
            sync = v.state.timesync
            boot = sync.to_local(0.0)  # when the stub's clock read 0, in ours
            # to half the longest round trip it takes on loopback (RTT_OK), and the two clocks read here
            truth = asyncio.get_running_loop().time() - stub.sim_time()
            assert boot == pytest.approx(truth, abs=RTT_OK / 2 + 0.005)
            assert sync.last_rtt < RTT_OK
        finally:
            await swarm.close()


async def test_stub_stamps_telemetry_with_its_physics_time():
    """A pose is stamped with when its physics state was, as PX4 stamps an estimate with its
    sample's time: the stub's loop starved for 0.3 s between its physics step and the send
    (or a REQUEST_MESSAGE answered between steps) sends the old state with its old stamp."""
    import time

    from test_links_stub import stub_config

    cfg = stub_config(1, speed=1.0)
    async with Stub(cfg) as stub:
        await asyncio.sleep(0.5)
        time.sleep(0.3)  # (the loop blocked: physics stands still, the clock does not)
        stub.io.snapshot()
        odo = stub.io.build(mavlink.MAVLINK_MSG_ID_ODOMETRY, stub.vehicle(1))
        assert stub.sim_time() - odo.time_usec * 1e-6 > 0.29
        assert odo.time_usec * 1e-6 == pytest.approx(stub.physics_time, abs=1e-6)


# ------------------------------------------------------------------ a flight on late telemetry
async def test_a_vehicle_flying_on_late_telemetry_leaves_the_problem(tmp_path):
    """Vehicle 2's telemetry arrives 2 s late for 3 s (the stub's latency fault): its poses
    arrive steadily and looked fresh by arrival, so it was flown on them. Now they are 2 s old:
    past the drop age (telemetry_timeout + predict_time, 1.5 s) it leaves the problem and comes
    back when its data is fresh; the mission completes."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 16.0}]})
    seen: dict[str, float] = {}

    async def script(stub, runner):
        await until(lambda: runner.state == State.MISSION and runner.ticks >= 10, 60, "mission ticks")
        stub.inject(2, latency=2.0)
        await asyncio.sleep(2.5)
        seen["age"] = runner.vehicles[2].telemetry.age("local_position")
        await asyncio.sleep(0.5)
        stub.inject(2, latency=0.0)

    summary, _, _ = await fly_stub(mission, tmp_path, script)
    assert summary.state == "done", summary.reason
    assert seen["age"] > 1.5, seen
    flight = read_flight_log(summary.flight_log)
    words = [e["detail"] for e in flight.events if e["vehicle"] == 2]
    assert any("telemetry stale" in w for w in words), words
    assert any("back in the problem" in w for w in words), words
    assert flight.ticks[-1]["active"][1], "vehicle 2 did not come back into the problem"


# ------------------------------------------------------------------ a spoofer's clock
def timed_peer(sysid: int, gcs_port: int):
    """test_link_spoofing's PX4-like peer, its poses stamped with a boot clock (started 30 s
    before it) that it answers TIMESYNC with, as PX4 does."""
    from test_link_spoofing import Peer

    class TimedPeer(Peer):
        def __init__(self) -> None:
            super().__init__(sysid, gcs_port)
            self.boot = asyncio.get_running_loop().time() - 30.0
            self.dec = mavlink.MAVLink(None)
            self.dec.robust_parsing = True

        def clock_ns(self) -> int:
            return int((asyncio.get_running_loop().time() - self.boot) * 1e9)

        def datagram_received(self, data: bytes, addr) -> None:
            self.received += 1
            for m in self.dec.parse_buffer(data) or []:
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    self.send(mavlink.MAVLink_timesync_message(self.clock_ns(), m.ts1))

        async def _stream(self) -> None:
            lat, lon, alt = HOME
            while True:
                ms = self.clock_ns() // 1_000_000
                self.send(mavlink.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3))
                self.send(mavlink.MAVLink_local_position_ned_message(ms, *self.p_ned, 0.0, 0.0, 0.0))
                self.send(mavlink.MAVLink_attitude_quaternion_message(ms, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))
                self.send(mavlink.MAVLink_home_position_message(
                    int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
                await asyncio.sleep(0.04)

    return TimedPeer()


async def test_a_spoofers_timesync_moves_no_clock_and_gets_no_answer():
    """A second source with the vehicle's system id answers our pending requests with a clock
    100 s off, and asks for ours: the offset stays the vehicle's, nothing goes to the spoofer."""
    from test_link_spoofing import LOOPBACK, Spoofer, connected

    gcs, vport, sport = free_ports(3)
    peer = timed_peer(2, gcs)
    await peer.start(vport)
    spoofer = Spoofer(sport, 2, gcs)
    link = await connected(f"udpin://{LOOPBACK}:{gcs}", [2])
    v = link.vehicle(2)
    try:
        sync = v.state.timesync
        assert await eventually(lambda: sync.known, 5.0)
        boot = sync.to_local(0.0)
        assert boot == pytest.approx(peer.boot, abs=RTT_OK / 2 + 0.005)
        taken = sync.samples
        for _ in range(30):
            for ts1 in list(sync._pending):  # (the spoofer knows our requests: the worst case)
                spoofer.send(mavlink.MAVLink_timesync_message(peer.clock_ns() + 100_000_000_000, ts1))
            spoofer.send(mavlink.MAVLink_timesync_message(0, 12345))
            await asyncio.sleep(0.04)
        assert sync.to_local(0.0) == pytest.approx(boot, abs=RTT_OK / 2)
        assert sync.rejected_outliers == 0 and sync.resets == 0 and sync.samples > taken
        assert v.state.age("local_position") < 0.1
        assert spoofer.received() == 0
        assert link.endpoint.stats.rx_spoofed == spoofer.sent
    finally:
        await link.close()
        peer.close()
        spoofer.close()
