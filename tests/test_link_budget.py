"""links/budget.py: a link's capacity, the stream plan that fits its vehicles at a tick, the
gap-filling setpoint stream, `swarm check`'s budget and the mission's link fields; and the stub's
radio pacing (sim_stub/stream_link.py): bytes take the time the radio takes."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from commander.mission import MissionError, parse_mission
from links import budget
from links.streamer import SetpointStreamer
from links.transport import parse_address

ROOT = Path(__file__).resolve().parents[1]
HEXAGON = ROOT / "missions" / "hexagon.yaml"
RADIO = parse_address("serial:///dev/ttyUSB0:57600")


def test_capacity_of_each_kind_of_link():
    c = budget.capacity(RADIO)
    assert (c.up, c.down) == (5760, 5760)  # 8N1
    assert c.shared == pytest.approx(6800)  # SiK: 64 kbit/s air, 85 % of it for MAVLink
    assert budget.capacity(parse_address("udpin://0.0.0.0:14540")) is None
    assert budget.capacity(parse_address("tcp://127.0.0.1:5760")) is None
    assert budget.capacity(parse_address("tcp://127.0.0.1:5760"), bandwidth=2000).shared == 2000
    uart = budget.capacity(parse_address("/dev/ttyS1:921600"), bandwidth=184320)
    assert (uart.up, uart.shared) == (92160, 184320)


def test_six_vehicles_fit_a_57600_baud_radio_at_ts_0_2_and_seven_do_not():
    six = budget.plan(RADIO, 6, 0.2)
    assert six.fits and six.pose_hz == 5.0 and six.setpoint_hz == 5.0
    assert six.streams[budget.POSE[0]] == 5.0 and budget.M.MAVLINK_MSG_ID_ODOMETRY not in six.streams
    assert six.total <= 0.8 * six.capacity.shared and six.down == 3336 and six.up == 1999
    seven = budget.plan(RADIO, 7, 0.2)
    assert not seven.fits and "1/Ts = 5 Hz" in seven.problem
    assert budget.max_vehicles(RADIO, 0.2) == 6
    assert budget.max_vehicles(RADIO, 0.1) == 3
    assert budget.max_vehicles(RADIO, 0.2, margin=0.0) == 7


def test_a_roomy_link_gets_a_faster_pose_up_to_px4s():
    assert budget.plan(RADIO, 1, 0.2).pose_hz == 30.0
    p = budget.plan(RADIO, 3, 0.2)
    assert p.fits and 5.0 < p.pose_hz < 30.0 and p.pose_hz % 5.0 == 0
    assert p.total <= 0.8 * p.capacity.shared


def test_plan_lines_and_the_tlog_rate():
    p = budget.plan(RADIO, 6, 0.2)
    text = "\n".join(p.lines())
    assert "LOCAL_POSITION_NED 5" in text and "(78%)" in text and ".tlog" in text
    assert "PX4's MISSION_CURRENT 1 Hz" in text  # (counted: no request stops it)
    # every frame is a record: the streams, MISSION_CURRENT, setpoints and one TIMESYNC answer per
    # vehicle, then the link's GCS heartbeat and TIMESYNC request
    frames = 6 * (sum(p.streams.values()) + 1 + p.setpoint_hz + 1) + 1 + 1
    assert p.records == pytest.approx(frames) and p.tlog == pytest.approx(p.total + 8 * frames)
    assert "no capacity bound" in budget.plan(parse_address("udpin://:14540"), 6, 0.2).lines()[0]


def test_rtk_corrections_keep_the_gps_fix_in_the_plan():
    # with corrections the fix type (RTK fixed / float) must keep coming: GPS_RAW_INT at 0.5 Hz,
    # counted; 1 kB/s of corrections still leaves room for 4 vehicles (5 with a 10 % margin)
    gps = budget.M.MAVLINK_MSG_ID_GPS_RAW_INT
    plain, rtk = budget.plan(RADIO, 4, 0.2), budget.plan(RADIO, 4, 0.2, rtcm=1000)
    assert gps not in plain.streams and rtk.streams[gps] == 0.5
    assert budget.plan(RADIO, 4, 0.2, rtk=True).streams[gps] == 0.5  # (--rtcm with no rate given)
    assert rtk.fits and rtk.pose_hz == 5.0
    per_vehicle = (sum(hz * budget.frame_bytes(m) for m, hz in {**budget.FIXED, **budget.UNASKED}.items())
                   + budget.frame_bytes(budget.M.MAVLINK_MSG_ID_TIMESYNC) + 5 * 80)
    assert rtk.down == pytest.approx(4 * (per_vehicle + 0.5 * budget.frame_bytes(gps)))  # 32 B/s more each
    assert "GPS_RAW_INT 0.5" in "\n".join(rtk.lines())
    assert budget.max_vehicles(RADIO, 0.2, rtcm=1000) == 4
    assert budget.max_vehicles(RADIO, 0.2, rtcm=1000, margin=0.1) == 5


def test_setpoints_once_a_tick_on_a_budgeted_link():
    # a tick every 0.2 s sets a new setpoint (sent at once); the gap-filling stream at 5 Hz adds
    # none while the tick runs, and keeps > 2 Hz going when it stops
    async def run(fill_gaps: bool) -> tuple[int, int]:
        sent: list[float] = []
        s = SetpointStreamer(lambda m: sent.append(time.monotonic()), 1, lambda: None, 5.0,
                             fill_gaps=fill_gaps)
        s.start()
        for _ in range(10):
            s.set_velocity_enu((1.0, 0.0, 0.0), ttl=1.0)
            await asyncio.sleep(0.2)
        ticking = len(sent)
        await asyncio.sleep(1.0)
        await s.stop()
        return ticking, len(sent) - ticking

    ticking, idle = asyncio.run(run(True))
    assert 10 <= ticking <= 12 and idle >= 3
    ticking_fixed, _ = asyncio.run(run(False))
    assert ticking_fixed >= 18  # (a fixed-phase stream beside the tick: about two a tick)


def _hexagon(**link) -> dict:
    data = yaml.safe_load(HEXAGON.read_text())
    data["link"] = link
    return data


def test_mission_link_fields_and_their_errors():
    m = parse_mission(_hexagon(connection="serial:///dev/ttyUSB0:57600", bandwidth=4000, margin=0.1),
                      "m.yaml")
    assert m.link["connection"] == "serial:///dev/ttyUSB0:57600" and m.link["bandwidth"] == 4000
    for link, why in [({"connection": "serial:///dev/ttyUSB0:fast"}, "bad baud rate 'fast'"),
                      ({"bandwidth": 0}, "link.bandwidth: must be > 0"),
                      ({"margin": 0.95}, "must be below 0.9"),
                      ({"bandwidth": "fast"}, "must be a number")]:
        with pytest.raises(MissionError, match=why):
            parse_mission(_hexagon(**link), "m.yaml")
    data = _hexagon()
    data["vehicles"] = [{"id": 1, "connection": "tcp://host"}, 2, 3, 4, 5, 6]
    with pytest.raises(MissionError, match=r"vehicles\[0\].connection.*missing port"):
        parse_mission(data, "m.yaml")


def _check(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "commander.cli", "check", *args, "--no-sim"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)


def test_check_prints_the_budget_and_refuses_a_link_too_slow(tmp_path):
    r = _check(str(HEXAGON), "--connect", "serial:///dev/ttyUSB0:57600")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "link serial:///dev/ttyUSB0:57600: 6 vehicles" in r.stdout and "(78%)" in r.stdout
    r = _check(str(HEXAGON), "--connect", "/dev/ttyUSB0:38400")
    assert r.returncode == 1
    assert "infeasible: link serial:///dev/ttyUSB0:38400 cannot carry 6 vehicles at Ts = 0.2 s" in r.stdout
    slow = tmp_path / "slow.yaml"
    slow.write_text(yaml.safe_dump(_hexagon(connection="tcp://127.0.0.1:5760", bandwidth=3000)))
    r = _check(str(slow))
    assert r.returncode == 1 and "cannot carry 6 vehicles" in r.stdout
    r = _check(str(HEXAGON), "--connect", "serial:///dev/ttyUSB0:fast")
    assert r.returncode == 1 and "bad baud rate 'fast'" in r.stdout


# ------------------------------------------------------------------------------ the stub's radio
def test_pacer_takes_the_radios_time():
    from sim_stub.stream_link import Pacer

    async def run() -> tuple[float, list[float], int]:
        loop = asyncio.get_running_loop()
        got: list[float] = []
        p = Pacer(loop, lambda f: got.append(loop.time()), 57600, None, buffer=100_000)
        t0 = loop.time()
        for _ in range(100):
            p.send(bytes(100))  # 10 kB: 1.74 s at 5760 B/s
        await asyncio.sleep(2.0)
        return t0, got, p.dropped

    t0, got, dropped = asyncio.run(run())
    assert len(got) == 100 and dropped == 0
    assert got[0] - t0 == pytest.approx(100 / 5760, abs=0.01)
    assert got[-1] - t0 == pytest.approx(10_000 / 5760, rel=0.03)


def test_pacer_shares_the_air_and_drops_what_its_buffer_cannot_hold():
    from sim_stub.stream_link import Pacer

    async def run() -> tuple[float, Pacer]:
        loop = asyncio.get_running_loop()
        got: list[float] = []
        p = Pacer(loop, lambda f: got.append(loop.time()), 57600, 64000, buffer=2048)
        t0 = loop.time()
        p.uplink(3400)  # half a second of air taken by the ground
        for _ in range(30):
            p.send(bytes(100))  # 3 kB into a 2 kB buffer
        await asyncio.sleep(1.0)
        return got[0] - t0, p

    first, p = asyncio.run(run())
    assert first == pytest.approx(0.5 + 100 / 6800, abs=0.02)
    assert p.dropped == 10 and p.sent == 20


def test_a_stalled_loop_does_not_fill_the_radios_buffer():
    """Frames that crossed the air while the event loop was blocked left the radio's buffer then,
    not when the late timer delivers them: a stall is latency, never a drop (CI dropped 7 frames
    of a hexagon whose plan fits, after a stall of the loop the stub shares)."""
    import time

    from sim_stub.stream_link import Pacer

    async def run() -> Pacer:
        loop = asyncio.get_running_loop()
        p = Pacer(loop, lambda f: None, 57600, None, buffer=2048)
        for _ in range(3):
            for _ in range(20):
                p.send(bytes(100))  # 2 kB: the buffer is full
            time.sleep(0.4)  # the loop is blocked while the radio sends them (0.35 s)
        await asyncio.sleep(0.5)
        return p

    p = asyncio.run(run())
    assert p.dropped == 0 and p.sent == 60


def test_stub_serves_a_radio_at_its_path_and_the_cli_rejects_bad_options(tmp_path):
    r = subprocess.run([sys.executable, "-m", "commander.cli", "sim", "--serial", str(tmp_path / "r"),
                        "--tcp", "127.0.0.1:5760"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "--serial and --tcp: choose one" in r.stderr
    r = subprocess.run([sys.executable, "-m", "commander.cli", "sim", "--tcp", "nowhere"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "expected HOST:PORT" in r.stderr
    r = subprocess.run([sys.executable, "-m", "commander.cli", "sim", "--serial", str(tmp_path / "r"),
                        "--baud", "0"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "--baud 0" in r.stderr
    assert not os.path.exists(tmp_path / "r")


async def test_a_radio_flights_tlog_is_what_the_plan_counts(tmp_path):
    # four stub vehicles on one 57600-baud pty: one TIMESYNC request a second for the link, and
    # each vehicle answers it (PX4 answers every request it hears, whatever its target: one
    # request per vehicle brought n * n answers); the .tlog's frames and bytes as the plan counts
    import links
    from links.tlog import frame_ids, read_records
    from sim_stub.config import StubConfig
    from sim_stub.stub import Stub

    n, url = 4, f"serial://{tmp_path / 'radio'}:57600"
    p = budget.plan(parse_address(url), n, 0.2)
    log = tmp_path / "flight.tlog"
    async with Stub(StubConfig(vehicles=n, serial=str(tmp_path / "radio"))):
        swarm = await links.connect_swarm([url], sysids=list(range(1, n + 1)), ts=0.2, timeout=20,
                                          tlog=str(log))
        try:
            await asyncio.sleep(7.0)  # anchored, the plan applied and the other streams stopped
            t_end = time.time()
            await asyncio.sleep(0.1)
            assert all(v.state.timesync.samples >= 3 for v in swarm.vehicles)  # every clock mapped
        finally:
            await swarm.close()
    window = [(t, f) for t, f in read_records(log.read_bytes()) if t_end - 3.0 <= t < t_end]
    sync = budget.M.MAVLINK_MSG_ID_TIMESYNC
    ups = [f for _, f in window if frame_ids(f)[1] == 255]
    downs = [f for _, f in window if frame_ids(f)[1] != 255]
    up_sync = sum(frame_ids(f)[0] == sync for f in ups) / 3.0
    down_sync = sum(frame_ids(f)[0] == sync for f in downs) / 3.0
    assert up_sync == pytest.approx(1.0, abs=0.4), up_sync
    assert down_sync == pytest.approx(n, abs=1.0), down_sync
    current = sum(frame_ids(f)[0] == budget.M.MAVLINK_MSG_ID_MISSION_CURRENT for f in downs) / 3.0
    assert current == pytest.approx(n, abs=1.0)  # PX4's, counted in the plan
    # what the vehicles send: the plan's streams, MISSION_CURRENT and the TIMESYNC answers
    planned = n * (sum(p.streams.values()) + sum(budget.UNASKED.values()) + budget.TIMESYNC_HZ)
    assert len(downs) / 3.0 == pytest.approx(planned, rel=0.15), (len(downs) / 3.0, planned)
    down_bytes = sum(8 + len(f) for f in downs) / 3.0
    assert down_bytes <= p.down + 8 * planned  # (the plan counts every frame at its largest)


def test_real_px4_frames_fit_the_budgets_sizes():
    # 3 s of the real PX4 v1.16 hexagon recording (tests/data/README.md): a .tlog is records of an
    # 8-byte stamp and a frame, nothing else; every frame of what the plan counts is at most the
    # size the budget gives it (MAVLink 2 trims trailing zeros); PX4 sends MISSION_CURRENT at
    # 1 Hz per vehicle though nothing asked for it
    import gzip
    from collections import Counter

    from links.tlog import frame_ids, read_records

    raw = gzip.decompress((ROOT / "tests" / "data" / "px4_sih_hexagon_3s.tlog.gz").read_bytes())
    records = read_records(raw)
    assert len(records) == 3595 and sum(8 + len(f) for _, f in records) == len(raw)
    M = budget.M
    counted = {*budget.FIXED, *budget.RTK_STATUS, *budget.UNASKED, *budget.POSE, M.MAVLINK_MSG_ID_TIMESYNC,
               budget.SETPOINT}
    seen: Counter[int] = Counter()
    for _, f in records:
        mid, _ = frame_ids(f)
        if mid in counted:
            seen[mid] += 1
            assert len(f) <= budget.frame_bytes(mid), (budget.name(mid), len(f))
    assert {budget.name(m) for m in seen} >= {"HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "TIMESYNC",
                                              "MISSION_CURRENT", "SET_POSITION_TARGET_LOCAL_NED"}
    span = records[-1][0] - records[0][0]
    assert seen[M.MAVLINK_MSG_ID_MISSION_CURRENT] / span / 6 == pytest.approx(1.0, abs=0.15)
