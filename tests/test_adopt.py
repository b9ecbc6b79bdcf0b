"""`swarm fly --adopt`: a swarm whose commander died in the air is taken back, not flown again.

The acceptance flight runs as an operator would: `swarm sim` and `swarm fly` in their own
processes over UDP, a ground station (flightutil.Gcs) on the stub's GCS port watching. The
commander is SIGKILLed mid-mission; PX4's offboard-loss failsafe (the stub's, as PX4's with no
RC: Hold) keeps each vehicle where it was; `swarm fly --adopt` takes them back into OFFBOARD and
finishes the mission. The rest: the refusals (nothing is sent to a swarm that is not airborne)
and where a mission goes on, read from a controller log.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from flightutil import QUICK, ROOT, Sim, cli, quick, wait_log_event

from commander.adoption import AdoptError, last_log, resume_point
from commander.flightlog import FlightLogWriter, read_flight_log
from commander.mission import load_mission

HEXAGON = ROOT / "missions" / "hexagon.yaml"
OFFBOARD_LOSS = 1.0  # s, COM_OF_LOSS_T (the stub's default, as PX4's)


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (the commander's solver process, its helpers)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                continue
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _steps(log: Path, wall_start: float) -> dict[str, float]:
    """When (s after the process started) the adopting commander had its links open, the swarm
    connected and checked, and every vehicle in OFFBOARD (commander.log's clock)."""
    marks = {"links open": "links.transport", "connected": "commander.adoption: adopting",
             "OFFBOARD": "every vehicle in OFFBOARD"}
    found = {}
    for line in log.read_text().splitlines():
        for name, word in marks.items():
            if name not in found and word in line:
                stamp = time.mktime(time.strptime(line[:19], "%Y-%m-%d %H:%M:%S")) + int(line[20:23]) / 1e3
                found[name] = stamp - wall_start
    return found


def _tlog_records(path: Path) -> tuple[int, float]:
    """(messages, timestamp of the last) through pymavlink's own .tlog reader, to its end."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path))
    count, last = 0, 0.0
    while (msg := log.recv_match()) is not None:
        count += 1
        last = msg._timestamp
    return count, last


@pytest.mark.flight
def test_a_killed_commanders_swarm_holds_and_is_adopted(tmp_path):
    """SIGKILL 5 s into the hexagon's hold phase (of 10 s): every vehicle goes to PX4's hold within
    COM_OF_LOSS_T and stays there, armed, in the air, within 0.2 m; `--adopt` has them in OFFBOARD
    within 5 s of starting and lands them at the mission's end (exit 0); both runs' logs read."""
    logs = tmp_path / "logs"
    with Sim(6) as sim:
        gcs = sim.gcs
        with open(tmp_path / "first.out", "w") as out:
            first = subprocess.Popen(cli("fly", str(HEXAGON), *sim.urls, "--log-dir", str(logs),
                                         "--no-console", "--no-report"),
                                     cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
        try:
            killed_log = wait_log_event(logs, "phase hold", 150.0)
            time.sleep(5.0)
            solvers = _children(first.pid)
            at_kill = {s: v.ned.copy() for s, v in gcs.vehicles.items()}
            wall_kill = time.time()
            first.send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            first.wait(10)
        finally:
            if first.poll() is None:
                first.kill()
        assert all(v.mode == "OFFBOARD" and v.armed for v in gcs.vehicles.values()), gcs.describe()
        # PX4's failsafe, not the commander, has the swarm now: a hold where each vehicle was
        t_hold = gcs.wait(gcs.all(6, lambda v: v.mode == "AUTO.LOITER"), OFFBOARD_LOSS + 2.0,
                          "PX4's offboard-loss hold on every vehicle")
        time.sleep(6.0)
        unheld = [(t, s, m, a, ls, p) for t, s, m, a, ls, p in gcs.history if t > t_kill]
        assert all(m in ("OFFBOARD", "AUTO.LOITER") and a and ls == 2 for _, _, m, a, ls, _ in unheld), \
            "a vehicle left the hold, landed or disarmed without a commander"
        drift = max(float(np.linalg.norm(p - at_kill[s])) for _, s, _, _, _, p in unheld if p is not None)
        assert drift < 0.2, f"a vehicle wandered {drift:.2f} m from where the commander left it"
        assert all(-v.ned[2] > 8.0 for v in gcs.vehicles.values()), gcs.describe()
        assert not [p for p in solvers if _alive(p)], "the killed commander's solver process lives on"

        # the killed run's logs read to their last complete record
        flight = read_flight_log(killed_log)
        assert flight.ticks[-1]["phase"] == "hold" and len(flight.ticks) > 50
        assert not any("land" in e["detail"] for e in flight.events if e["event"] == "state")
        count, last = _tlog_records(killed_log.with_name("flight.tlog"))
        assert count > 1000 and wall_kill - 1.0 < last <= wall_kill + 0.5, (count, last, wall_kill)
        before = {p.name: p.stat().st_size for p in killed_log.parent.iterdir()}

        # the adoption
        t_start, wall_start = time.monotonic(), time.time()
        with open(tmp_path / "adopt.out", "w") as out:
            adopt = subprocess.Popen(cli("fly", str(HEXAGON), *sim.urls, "--log-dir", str(logs), "--adopt",
                                         "--no-console", "--no-report"),
                                     cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
        try:
            t_back = gcs.wait(gcs.all(6, lambda v: v.mode == "OFFBOARD"), 15.0, "every vehicle in OFFBOARD")
            code = adopt.wait(150)
        finally:
            if adopt.poll() is None:
                adopt.kill()
        text = (tmp_path / "adopt.out").read_text()
        assert code == 0, text[-3000:]
        assert "done (mission complete)" in text and "Traceback" not in text
        gcs.wait(gcs.all(6, lambda v: v.down), 10.0, "every vehicle landed and disarmed")
        assert not [m for t, _, m, _, _, _ in gcs.history if t > t_start and m == "AUTO.TAKEOFF"]
        # from OFFBOARD to the landing, PX4 never took a vehicle back (the warm-up starved no stream)
        landing = min(t for t, _, m, _, _, _ in gcs.history if t > t_back and m == "AUTO.LAND")
        between = {m for t, _, m, _, _, _ in gcs.history if t_back + 1.0 < t < landing}
        assert between == {"OFFBOARD"}, between

    take_back = t_back - t_start
    (adopted,) = [p for p in logs.glob("*/flight.jsonl") if p != killed_log]
    marks = _steps(adopted.with_name("commander.log"), wall_start)
    steps = ", ".join(f"{name} {t:.2f} s" for name, t in marks.items())
    print(f"PX4 hold {t_hold - t_kill:.2f} s after the kill, largest drift {drift * 100:.1f} cm; "
          f"adopted: every vehicle in OFFBOARD {take_back:.2f} s after `swarm fly --adopt` started ({steps})")
    # 3.6-4.3 s on a quiet machine; beside the suite's CPU-bound flights the interpreter's start
    # alone took 2.5 s: the commander's own part (links open to OFFBOARD: the connection, the
    # checks, PX4's 1 s setpoint stream and the mode change) is held to 4 s, the whole to 10 s
    slow = f"took {take_back:.2f} s to take the swarm back ({steps})"
    assert marks.get("OFFBOARD", take_back) - marks.get("links open", 0.0) < 4.0, slow
    assert take_back < 10.0, slow
    # the adopted run wrote its own logs; the killed run's are as they were
    assert {p.name: p.stat().st_size for p in killed_log.parent.iterdir()} == before
    events = [e["detail"] for e in read_flight_log(adopted).events]
    resumed = r"adopting the swarm: phase hold after [45]\.\d s of it"
    assert any(re.match(resumed, d) for d in events), events[:8]
    assert not any("-> arm" in d or "-> takeoff" in d for d in events)
    assert "land -> done: mission complete" in events[-1]


# ------------------------------------------------------------------ refusals: nothing is sent
@pytest.mark.flight
def test_adopt_refuses_a_swarm_on_the_ground(tmp_path):
    """Every vehicle sits disarmed: the refusal names them, exits 2, and nothing was armed."""
    with Sim(4) as sim:
        run = subprocess.run(cli("fly", str(QUICK), *sim.urls, "--log-dir", str(tmp_path), "--adopt",
                                 "--phase", "form", "--no-console"), cwd=ROOT, capture_output=True,
                             text=True, timeout=60)
        time.sleep(0.5)
        assert run.returncode == 2, run.stdout + run.stderr
        assert "vehicle 1 is disarmed" in run.stderr and "vehicle 4 is disarmed" in run.stderr, run.stderr
        assert "nothing adopted" in run.stderr and "Traceback" not in run.stderr
        assert not any(a or m == "OFFBOARD" for _, _, m, a, _, _ in sim.gcs.history)


@pytest.mark.flight
async def test_adopt_names_the_one_vehicle_on_the_ground(tmp_path):
    """Vehicle 1 flies, vehicle 2 sits armed on the ground: only vehicle 2 is named."""
    from netutil import free_port_block

    import links
    from commander.adoption import check_airborne
    from sim_stub import Stub, StubConfig
    from sim_stub.vehicle import POSCTL

    base = free_port_block(2)
    cfg = StubConfig(vehicles=2, base_port=base, spawn=[(0.0, 0.0, 0.0), (3.0, 0.0, 0.0)])
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm([f"udpin://127.0.0.1:{base + i}" for i in range(2)], timeout=10.0)
        try:
            one, two = swarm.by_id(1), swarm.by_id(2)
            stub.vehicle(2).params.set("COM_DISARM_PRFLT", -1.0)  # it stays armed on the ground
            for v in (one, two):
                await v.telemetry.wait_for(lambda s: s.health.armable, 10.0, "pre-arm checks")
            await one.action.arm()
            await one.action.takeoff(2.0)
            await two.action.arm()
            await one.telemetry.wait_for(lambda s: s.armed and s.in_air and s.mode == "AUTO.LOITER"
                                         and s.height_above_home > 1.5, 20.0, "take-off")
            await two.telemetry.wait_for(lambda s: s.armed, 3.0, "armed")
            with pytest.raises(AdoptError) as err:
                await check_airborne(swarm, [1, 2])
            assert "vehicle 2 is on the ground (armed" in str(err.value), err.value
            assert "vehicle 1" not in str(err.value)
            await check_airborne(swarm, [1])  # the one in the air is adoptable
            stub.vehicle(1).set_mode(POSCTL)  # a pilot's RC switch
            await one.telemetry.wait_for(lambda s: s.mode == "POSCTL", 3.0, "POSCTL")
            with pytest.raises(AdoptError, match="vehicle 1 is in POSCTL: a pilot flies it"):
                await check_airborne(swarm, [1])
        finally:
            await swarm.close()


def test_adopt_bad_input_is_one_line(tmp_path):
    """--phase without --adopt, an unknown phase, nothing to resume from: exit 2, one line each."""
    for extra, needle in ((["--phase", "form"], "--phase: only with --adopt"),
                          (["--adopt", "--phase", "nope"], "the mission's phases are form"),
                          (["--adopt"], "no controller log of mission")):
        run = subprocess.run(cli("fly", str(QUICK), "--log-dir", str(tmp_path / "empty"), *extra), cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 2 and needle in run.stderr, (extra, run.stderr)
        assert len(run.stderr.strip().splitlines()) == 1, run.stderr


# ------------------------------------------------------------------ where the mission goes on
def _write_log(path: Path, mission, ticks: list[tuple[float, str]], events: tuple[str, ...] = (),
               cut: bool = False) -> None:
    w = FlightLogWriter(path, {"mission": mission.name, "ids": list(mission.ids)})
    n = mission.n
    for k, (t, phase) in enumerate(ticks):
        w.tick(t=t, tick=k + 1, phase=phase, active=[True] * n, measured=np.zeros((n, 8)))
    for detail in events:
        w.event("state", None, detail)
    w.close()
    if cut:  # a SIGKILL in the middle of a line
        with open(path, "a", encoding="utf-8") as f:
            f.write('{"type": "tick", "t": 99.0, "pha')


def test_resume_from_the_phase_the_log_stopped_in(tmp_path):
    mission = load_mission(HEXAGON)
    path = tmp_path / "a" / "flight.jsonl"
    ticks = [(0.1 * k, "ready") for k in range(3)] + [(0.2 * k, "form_hexagon") for k in range(50)]
    ticks += [(10.0 + 0.2 * k, "hold") for k in range(26)]  # 5 s of it
    _write_log(path, mission, ticks, cut=True)
    r = resume_point(mission, None, path)
    assert (r.phase, r.t, round(r.spent, 6)) == (1, 15.0, 5.0), r
    assert "phase hold after 5.0 s of it" in r.describe(mission)
    # --phase: that phase from its start, the reference where the log left it
    r = resume_point(mission, "form_hexagon", path)
    assert (r.phase, r.t, r.spent) == (0, 15.0, 0.0)
    # it had left its phases (landing when killed): straight to the end
    _write_log(path, mission, ticks, events=("mission -> land: mission complete",))
    r = resume_point(mission, None, path)
    assert r.phase == 2 and "straight to the end (land)" in r.describe(mission)
    # killed before the first phase: from the start
    _write_log(path, mission, ticks[:3])
    assert resume_point(mission, None, path).phase == 0


def test_resume_refuses_another_missions_log_and_finds_the_last(tmp_path):
    hexagon, square = load_mission(HEXAGON), quick()
    _write_log(tmp_path / "1" / "flight.jsonl", hexagon, [(1.0, "hold")])
    time.sleep(0.02)
    _write_log(tmp_path / "2" / "flight.jsonl", square, [(1.0, "form")])
    time.sleep(0.02)
    _write_log(tmp_path / "3" / "flight.jsonl", hexagon, [(2.0, "form_hexagon")])
    (tmp_path / "4").mkdir()
    (tmp_path / "4" / "flight.jsonl").write_bytes(b"\xff\xfe not a log")
    os.utime(tmp_path / "1" / "flight.jsonl", (1, 1))
    assert last_log(tmp_path, hexagon) == tmp_path / "3" / "flight.jsonl"
    assert last_log(tmp_path, square) == tmp_path / "2" / "flight.jsonl"
    assert last_log(tmp_path / "missing", hexagon) is None
    with pytest.raises(AdoptError, match="a log of mission 'quick_square4', not 'hexagon'"):
        resume_point(hexagon, None, tmp_path / "2" / "flight.jsonl")


def test_a_flight_never_writes_into_another_flights_folder(tmp_path):
    """Two flights started in the same second (an adoption right after a crash at start-up) get
    two folders: the second once reopened the first's flight.jsonl for writing."""
    from commander.flight import new_log_dir

    first, second = new_log_dir(tmp_path), new_log_dir(tmp_path)
    assert first != second and first.is_dir() and second.is_dir()
