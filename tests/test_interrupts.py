"""The operator interrupts a flight: each way ends in a defined state of every vehicle.

`swarm sim` and `swarm fly` run as processes and get real signals; a ground station on the
stub's GCS port (flightutil.Gcs) says what every vehicle did, also after the commander exited.
Ctrl-C twice: the landing the first started goes on, the commander stays until every vehicle is
down. Three times: every vehicle is handed to PX4's LAND and the commander exits at once, PX4
lands them. SIGTERM during take-off: as an interrupt (land, or hold then land with
``failsafe.interrupt: hold``). The dashboard's browser closing mid-flight changes nothing.
"""

from __future__ import annotations

import asyncio
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from flightutil import QUICK, ROOT, Sim, cli, fly_stub, quick, until, wait_log_event

from commander.flightlog import read_flight_log
from commander.runner import State

pytestmark = pytest.mark.flight

UP = 1.0  # m: a vehicle above this is in the air (the quick mission flies at 4 m)


def _mission(tmp_path: Path, **failsafe) -> Path:
    data = yaml.safe_load(QUICK.read_text())
    data["flight"]["phases"] = [{"name": "form", "duration": 30.0}]  # only the operator ends it
    data["failsafe"].update(failsafe)
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _fly(sim: Sim, mission: Path, tmp_path: Path, *extra: str, out: str = "fly.out") -> subprocess.Popen:
    log = open(tmp_path / out, "w")  # noqa: SIM115 - the process writes it; closed by the test's end
    return subprocess.Popen(cli("fly", str(mission), *sim.urls, "--log-dir", str(tmp_path / "logs"),
                                "--no-console", "--no-report", *extra),
                            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def _up(v) -> bool:
    return v.ned is not None and -v.ned[2] > UP


def _interrupt_in_the_mission(proc: subprocess.Popen, tmp_path: Path) -> Path:
    """3 s into the form phase, one Ctrl-C; back once the swarm is landing: the flight's log."""
    log = wait_log_event(tmp_path / "logs", "phase form", 120.0)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    wait_log_event(tmp_path / "logs", "mission -> land", 10.0)
    return log


def _finish(proc: subprocess.Popen, timeout: float) -> int:
    try:
        return proc.wait(timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_second_ctrl_c_during_the_landing_is_reported_and_the_landing_goes_on(tmp_path):
    """Ctrl-C in the mission lands the swarm; a second one while they descend is reported, and the
    commander stays until every vehicle is down and disarmed, then exits 130."""
    with Sim(4) as sim:
        gcs = sim.gcs
        proc = _fly(sim, _mission(tmp_path), tmp_path)
        try:
            log = _interrupt_in_the_mission(proc, tmp_path)
            assert any(_up(v) for v in gcs.vehicles.values()), gcs.describe()
            proc.send_signal(signal.SIGINT)
            wait_log_event(tmp_path / "logs", "second interrupt", 5.0)
            time.sleep(1.0)
            aloft = [s for s, v in gcs.vehicles.items() if _up(v)]
            still_running = proc.poll() is None
        finally:
            code = _finish(proc, 90)
        down_at_exit = {s: v.down for s, v in gcs.vehicles.items()}
    out = (tmp_path / "fly.out").read_text()
    assert aloft and still_running, "the commander left vehicles in the air after the second Ctrl-C"
    assert code == 130 and "interrupted" in out and "Traceback" not in out, out[-2000:]
    assert all(down_at_exit.values()), down_at_exit
    details = [e["detail"] for e in read_flight_log(log).events]
    assert any("second interrupt: the land goes on (vehicles" in d for d in details), details[-10:]
    assert "all reachable vehicles landed and disarmed" in details[-2]
    assert details[-1] == "land -> done: interrupted by the operator"


def test_third_ctrl_c_hands_every_vehicle_to_px4s_land_and_exits(tmp_path):
    """Three Ctrl-C: LAND to every vehicle at once, the commander exits while they descend (130),
    and PX4 (the stub) lands and disarms each with no commander; none is left hovering."""
    with Sim(4) as sim:
        gcs = sim.gcs
        proc = _fly(sim, _mission(tmp_path), tmp_path)
        try:
            log = _interrupt_in_the_mission(proc, tmp_path)
            for _ in range(2):
                proc.send_signal(signal.SIGINT)
                time.sleep(0.2)
            t_third = time.monotonic()
        finally:
            code = _finish(proc, 30)
        t_exit = time.monotonic()
        aloft_at_exit = [s for s, v in gcs.vehicles.items() if _up(v)]
        gcs.wait(gcs.all(4, lambda v: v.down), 30.0, "every vehicle landed and disarmed by PX4")
        after = {m for t, _, m, _, _, _ in gcs.history if t > t_exit}
    out = (tmp_path / "fly.out").read_text()
    assert code == 130 and "three times" in out and "Traceback" not in out, out[-2000:]
    print(f"third Ctrl-C to exit {t_exit - t_third:.2f} s, vehicles {aloft_at_exit} still in the air")
    assert t_exit - t_third < 7.0
    assert aloft_at_exit, "the commander waited for the whole landing"
    assert after <= {"AUTO.LAND", "AUTO.LOITER"} and "OFFBOARD" not in after, after
    # (AUTO.LOITER only as PX4's mode once landed and disarmed: never in the air)
    assert not [1 for t, _, m, a, ls, _ in gcs.history if t > t_exit + 1.5 and m != "AUTO.LAND" and ls != 1]
    details = [e["detail"] for e in read_flight_log(log).events]
    assert any(d.startswith("third interrupt: LAND to every vehicle") for d in details)
    assert "done: interrupted by the operator three times" in details[-1]


@pytest.mark.parametrize("action", ["land", "hold"])
def test_sigterm_during_take_off(tmp_path, action):
    """SIGTERM while PX4 takes off: ``failsafe.interrupt`` (land: staggered land at once; hold:
    each holds where it is, then lands after the hold's 10 s); never OFFBOARD, never the mission;
    every vehicle ends landed and disarmed, exit 130."""
    with Sim(4) as sim:
        gcs = sim.gcs
        proc = _fly(sim, _mission(tmp_path, interrupt=action), tmp_path)
        try:
            log = wait_log_event(tmp_path / "logs", "arm -> takeoff", 120.0)
            proc.send_signal(signal.SIGTERM)
            t_term = time.monotonic()
        finally:
            code = _finish(proc, 90)
        gcs.wait(gcs.all(4, lambda v: v.down), 5.0, "every vehicle landed and disarmed")
        modes = {m for t, _, m, _, _, _ in gcs.history if t > t_term}
        top = max(-p[2] for t, _, _, _, _, p in gcs.history if p is not None)
    out = (tmp_path / "fly.out").read_text()
    assert code == 130 and "interrupted" in out and "Traceback" not in out, out[-2000:]
    assert "OFFBOARD" not in modes and top < 3.5, (modes, top)
    details = [e["detail"] for e in read_flight_log(log).events]
    assert not any("-> offboard" in d or "-> mission" in d for d in details)
    if action == "hold":
        assert "takeoff -> hold: interrupted by the operator" in details
        assert "hold -> land: after hold" in details and "AUTO.LOITER" in modes
    else:
        assert "takeoff -> land: interrupted by the operator" in details
    assert details[-1].endswith("-> done: interrupted by the operator")


# ------------------------------------------------------------------ Ctrl-C while adopting
def test_ctrl_c_while_adopting_lands_the_swarm_it_took_back(tmp_path):
    """The commander is SIGKILLed in the mission; PX4 holds every vehicle. `swarm fly --adopt`
    takes them back into OFFBOARD and is interrupted (Ctrl-C) while its Net-MPC warms up: the
    interrupt's action (land) is taken as in any flight, every vehicle ends landed and
    disarmed, the mission is never resumed, and the exit is 130 naming the interrupt."""
    mission = _mission(tmp_path)
    with Sim(4) as sim:
        gcs = sim.gcs
        first = _fly(sim, mission, tmp_path)
        try:
            wait_log_event(tmp_path / "logs", "phase form", 120.0)
            time.sleep(2.0)
            first.send_signal(signal.SIGKILL)
            first.wait(10)
        finally:
            if first.poll() is None:
                first.kill()
        gcs.wait(gcs.all(4, lambda v: v.mode == "AUTO.LOITER"), 3.0, "PX4's offboard-loss hold")
        adopt = _fly(sim, mission, tmp_path, "--adopt", out="adopt.out")
        try:
            gcs.wait(gcs.all(4, lambda v: v.mode == "OFFBOARD"), 20.0, "every vehicle back in OFFBOARD")
            adopt.send_signal(signal.SIGINT)
            t_int = time.monotonic()
        finally:
            code = _finish(adopt, 90)
        gcs.wait(gcs.all(4, lambda v: v.down), 5.0, "every vehicle landed and disarmed")
        after = {m for t, _, m, _, _, _ in gcs.history if t > t_int}
    out = (tmp_path / "adopt.out").read_text()
    assert code == 130 and "interrupted" in out and "Traceback" not in out, out[-2000:]
    assert "AUTO.TAKEOFF" not in after, after
    (log,) = [p for p in (tmp_path / "logs").glob("*/flight.jsonl")
              if any("adopting" in e["detail"] for e in read_flight_log(p).events)]
    details = [e["detail"] for e in read_flight_log(log).events]
    assert not any("-> mission" in d for d in details), details
    assert any("-> land: interrupted by the operator" in d for d in details), details
    assert details[-1].endswith("-> done: interrupted by the operator"), details[-1]


# ------------------------------------------------------------------ the dashboard's browser goes away
def _free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _reset(s: socket.socket) -> None:
    """Close with a TCP RST, as a browser that crashed or lost its network."""
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()


async def test_the_dashboards_browser_closing_mid_flight_changes_nothing(tmp_path):
    """Mid-mission the page's WebSocket closes, another viewer's connection is reset mid-stream and
    a state request is reset before its answer: the ticks go on at Ts, nothing is logged as an
    error, and the mission completes."""
    import aiohttp

    port = _free_tcp_port()
    mission = quick(flight={"phases": [{"name": "form", "duration": 16.0}]})
    seen: dict = {}

    async def script(stub, runner):
        await until(lambda: runner.state == State.MISSION and runner.ticks >= 10, 60, "mission ticks")
        url = f"http://127.0.0.1:{port}"
        loop = asyncio.get_running_loop()
        async with aiohttp.ClientSession() as session:
            ws = await session.ws_connect(url + "/api/stream")
            frames = 0
            while frames < 10:
                msg = await ws.receive(timeout=5.0)
                frames += msg.type == aiohttp.WSMsgType.TEXT
            raw = socket.create_connection(("127.0.0.1", port))
            raw.setblocking(False)
            await loop.sock_sendall(raw, (f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                                          "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                                          "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                                          "Sec-WebSocket-Version: 13\r\n\r\n").encode())
            await loop.sock_recv(raw, 4096)  # the upgrade answer and the first frames
            poll = socket.create_connection(("127.0.0.1", port))
            poll.sendall(f"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
            seen["t"], seen["ticks"] = time.monotonic(), runner.ticks
            _reset(poll)
            _reset(raw)
            await ws.close()  # the tab closed
        await asyncio.sleep(4.0)
        seen["ticks_after"] = runner.ticks

    summary, watch, stub = await fly_stub(mission, tmp_path, script, dashboard=f"127.0.0.1:{port}")
    assert summary.state == "done" and summary.reason == "mission complete", summary.reason
    assert all(not v.armed and not v.in_air() for v in stub.vehicles)  # landed and disarmed
    ticks = seen["ticks_after"] - seen["ticks"]
    assert ticks >= 0.8 * 4.0 / mission.ts, f"{ticks} ticks in the 4 s after the browser went away"
    flight = read_flight_log(summary.flight_log)
    t = np.array([k["t"] for k in flight.ticks if k["phase"] == "form"])
    assert np.diff(t).max() < 2 * mission.ts, f"a {np.diff(t).max():.2f} s gap between ticks"
    assert watch.lag_by_state.get("mission", 0.0) < 0.3, watch.lag_by_state
    text = (tmp_path / "commander.log").read_text()
    assert "Traceback" not in text and " ERROR " not in text, text[-3000:]
