"""The mission runner flying the stub over real UDP MAVLink: a nominal flight and faults (the
safety-critical ones are in test_flight_safety.py)."""

from __future__ import annotations

import asyncio
import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from flightutil import LANDING, fly_stub, until
from netutil import free_port_block

from commander import dq
from commander.flight import demo
from commander.flightlog import read_flight_log
from commander.mission import load_mission, parse_mission
from commander.runner import State

pytestmark = pytest.mark.flight

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "tests" / "data" / "missions" / "quick_square4.yaml"


def quick(**changes):
    data = yaml.safe_load(QUICK.read_text())
    for section, values in changes.items():
        data.setdefault(section, {}).update(values)
    return parse_mission(data, str(QUICK))


def failsafe_events(flight, vehicle: int, word: str) -> list:
    return [e for e in flight.events if e["event"] == "failsafe" and e["vehicle"] == vehicle
            and word in e["detail"]]


def final_errors(flight) -> np.ndarray:
    last = flight.truth[-1]
    return np.linalg.norm(dq.translation(last) - dq.translation(flight.desired[-1]), axis=-1)


@pytest.mark.check
async def test_nominal_flight_survives_garbage_and_logs(tmp_path):
    mission = load_mission(QUICK)
    base = free_port_block(mission.n)

    async def garbage():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(200):
            s.sendto(os.urandom(random.randint(1, 300)) if k % 3 else b"\xfd\x09\x00", ("127.0.0.1", base))
            await asyncio.sleep(0.05)
        s.close()

    junk = asyncio.create_task(garbage())
    summary = await demo(mission, log_dir=tmp_path, base_port=base, progress=False,
                         stub_overrides={"params": LANDING})
    await junk
    assert summary.state == "done", summary.reason
    assert summary.deadline_misses == 0
    flight = read_flight_log(summary.flight_log)
    assert len(flight.t) >= 30
    # the formation is reached: against the commander's estimate and the stub's ground truth
    assert np.all(final_errors(flight) < 0.05)
    events = [e["detail"] for e in flight.events]
    assert any("landed and disarmed" in e for e in events)
    assert (tmp_path / "report" / "metrics.json").exists()
    # the .tlog holds both directions and reads with pymavlink's own log reader
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    seen = set()
    while (msg := tlog.recv_match()) is not None:
        seen.add(msg.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_ACK"} <= seen


async def test_vehicle_death_others_complete(tmp_path):
    """Vehicle 4 dies (silent for good, frozen) hovering in the formation: the others complete.
    (Injected then, not at a fixed stub time: how long the commander takes to get there varies,
    and one that died moving fast is an obstacle metres wide, which the square cannot fly beside.)"""
    mission = quick(flight={"phases": [{"name": "form", "duration": 16.0}]})

    async def script(stub, runner):
        def formed() -> bool:
            err = runner.last_tick.get("tracking_error")
            return runner.state == State.MISSION and err is not None and err < 0.1

        await until(formed, 60, "the square formed")
        stub.inject(4, death=stub.sim_time())

    summary, _, _ = await fly_stub(mission, tmp_path, script)
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    dropped = [e for e in flight.events if e["event"] == "vehicle_dropped" and e["vehicle"] == 4]
    assert dropped, "vehicle 4 was never dropped"
    assert not flight.ticks[-1]["active"][3] and all(flight.ticks[-1]["active"][:3])
    assert np.all(final_errors(flight)[:3] < 0.05)


async def test_refusal_to_arm_aborts_cleanly(tmp_path):
    mission = load_mission(QUICK)
    summary = await demo(mission, log_dir=tmp_path, base_port=free_port_block(4), progress=False,
                         report=False, faults={"vehicles": {3: {"refuse_arm": True}}})
    assert summary.state == "aborted"
    assert "vehicle 3" in summary.reason
    assert summary.ticks == 0


async def test_solver_that_cannot_meet_its_deadline_never_flies_the_mission(tmp_path):
    """Every tick misses (a 0.1 ms deadline): the swarm hovers in OFFBOARD on holds, the first
    phase never starts, and after failsafe.ready_timeout the flight aborts and lands."""
    mission = quick(failsafe={"deadline": 0.0005, "ready_timeout": 3.0})
    summary = await demo(mission, log_dir=tmp_path, base_port=free_port_block(4), progress=False,
                         report=False)
    assert summary.state == "aborted"
    assert "not ready" in summary.reason and "deadline" in summary.reason, summary.reason
    assert summary.deadline_misses == 0  # the warm-up's misses are not the mission's
    flight = read_flight_log(summary.flight_log)
    assert flight.ticks and all(t["phase"] == "ready" for t in flight.ticks)
    # every tick commanded a hold (zero velocity), never a stale input
    assert all(np.allclose(np.nan_to_num(np.array(t["u"], float)), 0.0) for t in flight.ticks)
    assert any("landed and disarmed" in e["detail"] for e in flight.events)
    assert not (tmp_path / "report").exists()  # report=False: no figures drawn after landing


def test_ctrl_c_mid_flight_lands_everyone(tmp_path):
    """`swarm demo` in a subprocess: an operator types commands on its console (one vehicle landed,
    a typo answered), then Ctrl-C lands the rest and the exit status says interrupted."""
    base = free_port_block(4)
    proc = subprocess.Popen(
        [sys.executable, "-m", "commander.cli", "demo", str(QUICK), "--no-dashboard", "--console",
         "--base-port", str(base), "--log-dir", str(tmp_path), "--no-report"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )
    seen = []
    try:
        for line in proc.stderr:
            seen.append(line)
            if "s] form " in line:  # the progress line shows the mission phase
                break
        proc.stdin.write("land 2\nbogus\n")
        proc.stdin.flush()
        for line in proc.stderr:
            seen.append(line)
            if "unknown command" in line:
                break
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=90)
    finally:
        proc.kill()
    err = "".join(seen) + err
    assert "Traceback" not in err
    assert "ok: vehicle 2 landing" in err and "unknown command 'bogus'" in err
    assert "interrupted" in out and proc.returncode == 130
    flight = read_flight_log(tmp_path / "flight.jsonl")
    details = [e["detail"] for e in flight.events]
    assert any("interrupted" in d for d in details)
    assert any("operator: land" in d for d in details)
    assert any("landed and disarmed" in d for d in details)


async def test_same_mission_over_the_mavsdk_link(tmp_path):
    mission = load_mission(QUICK)
    summary = await demo(mission, report=False, link="mavsdk", log_dir=tmp_path, base_port=free_port_block(4),
                         progress=False, stub_overrides={"params": LANDING})
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    assert len(flight.t) >= 30 and all(flight.ticks[-1]["active"])
    assert np.all(final_errors(flight) < 0.05)


async def test_pilot_taking_a_vehicle_out_of_offboard(tmp_path):
    """A second ground station on PX4's GCS port (like QGroundControl on 14550) switches vehicle 2
    to HOLD mid-mission: the commander respects it and flies the rest without it."""
    from pymavlink.dialects.v20 import common as mavlink

    gcs_port = free_port_block(1)
    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", gcs_port))
    sock.setblocking(False)
    loop = asyncio.get_running_loop()

    async def pilot() -> bool:
        offboard_since = None
        while True:
            data, addr = await loop.sock_recvfrom(sock, 4096)
            for m in mav.parse_buffer(data) or []:
                if m.get_type() != "HEARTBEAT" or m.get_srcSystem() != 2:
                    continue
                if (m.custom_mode >> 16) & 0xFF == 6:  # OFFBOARD
                    offboard_since = offboard_since or loop.time()
                    if loop.time() - offboard_since > 3.0:
                        hold = mavlink.MAVLink_command_long_message(2, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)
                        sock.sendto(hold.pack(mav), addr)
                        return True

    task = asyncio.create_task(pilot())
    mission = quick(flight={"phases": [{"name": "form", "duration": 14.0}]})
    try:
        summary = await demo(mission, log_dir=tmp_path, base_port=free_port_block(4), progress=False,
                             report=False, stub_overrides={"gcs_port": gcs_port, "params": LANDING})
    finally:
        sent = task.done() and task.result()
        task.cancel()
        sock.close()
    assert sent, "the pilot never saw vehicle 2 in OFFBOARD"
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    assert any(e["vehicle"] == 2 and "left OFFBOARD" in e["detail"] for e in flight.events)
    last = flight.ticks[-1]["active"]
    assert not last[1] and last[0] and last[2] and last[3]
    assert np.all(final_errors(flight)[[0, 2, 3]] < 0.05)
    assert any("landed and disarmed" in e["detail"] for e in flight.events)


async def test_px4_take_off_over_the_mavsdk_link(tmp_path):
    """The px4 stub profile stops its take-off near, not at, the altitude asked, and its vertical
    estimate drifted on the ground: the MAVSDK backend counts the take-off by PX4's rules too."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 3.0}]})
    summary = await demo(mission, report=False, link="mavsdk", profile="px4", log_dir=tmp_path,
                         base_port=free_port_block(4), progress=False, stub_overrides={"params": LANDING})
    assert summary.state == "done" and summary.reason == "mission complete", summary.reason
    flight = read_flight_log(summary.flight_log)
    assert [e for e in flight.events if "offboard -> mission" in e["detail"]]
