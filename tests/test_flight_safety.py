"""Flight safety: the commander never makes a situation worse (DESIGN section 7).

Each test flies the stub over real UDP MAVLink with the runner in this process, and reaches in
the way the world would: it kills or stops the solver process, interrupts at a given state,
fills the disk under the controller log, takes a vehicle over like a pilot on RC, or breaks
one vehicle's link, GPS or battery.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket

import numpy as np
import pytest
from flightutil import fly_stub, quick, until

from commander import dq
from commander.flightlog import read_flight_log
from commander.runner import State
from sim_stub.vehicle import LOITER, POSCTL

pytestmark = pytest.mark.flight


def final_errors(flight, rows) -> np.ndarray:
    last = flight.truth[-1]
    return np.linalg.norm(dq.translation(last) - dq.translation(flight.desired[-1]), axis=-1)[rows]


def events(flight, vehicle=None, word=""):
    return [e for e in flight.events if (vehicle is None or e["vehicle"] == vehicle) and word in e["detail"]]


def all_down(stub, sysids=None) -> bool:
    vs = [v for v in stub.vehicles if sysids is None or v.sysid in sysids]
    return all(not v.armed and not v.in_air() for v in vs)


async def in_mission(runner, ticks: int = 5) -> None:
    await until(lambda: runner.state == State.MISSION and runner.ticks >= ticks, 60, "mission ticks")


# ------------------------------------------------------------------ the solver process
@pytest.mark.parametrize("how", [pytest.param(signal.SIGKILL, marks=pytest.mark.check), signal.SIGSTOP],
                         ids=["killed", "stopped"])
async def test_solver_lost_mid_mission_keeps_offboard(tmp_path, how):
    """A dead or hung solver is replaced off the event loop while holds keep streaming: no vehicle
    leaves OFFBOARD, and the mission goes on once the new solver answers."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 22.0}]})
    seen = {}

    async def script(stub, runner):
        await in_mission(runner, 10)
        pid = runner.control.worker_pid
        seen["pid"], seen["tick"] = pid, runner.ticks
        os.kill(pid, how)
        await until(lambda: runner.control.worker_pid != pid, 20, "a new solver process")
        seen["restarted"] = runner.ticks

    try:
        summary, watch, stub = await fly_stub(mission, tmp_path, script)
    finally:
        if "pid" in seen and how == signal.SIGSTOP:
            try:  # never leave a stopped process behind, whatever the outcome
                os.kill(seen["pid"], signal.SIGKILL)
            except ProcessLookupError:
                pass
    assert summary.state == "done" and summary.reason == "mission complete", summary.reason
    modes = watch.modes_while("mission")
    assert all(m == {"OFFBOARD"} for m in modes.values()), modes
    flight = read_flight_log(summary.flight_log)
    after = [t for t in flight.ticks if t["tick"] > seen["restarted"]]
    assert sum(t["ok"] for t in after) >= 10, "the mission did not continue on the new solver"
    assert np.all(final_errors(flight, slice(None)) < 0.05)
    holds = sum(1 for t in flight.ticks if seen["tick"] < t["tick"] and not t["ok"])
    print(f"solver {signal.Signals(how).name}: largest event-loop stall {watch.max_lag * 1e3:.1f} ms, "
          f"{holds} held ticks; by state (ms): "
          + ", ".join(f"{k} {v * 1e3:.0f}" for k, v in watch.lag_by_state.items()))
    # PX4 leaves OFFBOARD after COM_OF_LOSS_T = 1 s without setpoints; the loop must never come close
    assert watch.max_lag < 0.5, f"event loop stalled {watch.max_lag:.3f} s"


# ------------------------------------------------------------------ interrupts
ON_GROUND = ("preflight", "warmup", "arm")


@pytest.mark.parametrize("state", [*(pytest.param(s, marks=pytest.mark.check) for s in ON_GROUND), "takeoff",
                                   "offboard", pytest.param("mission", marks=pytest.mark.check), "land"])
async def test_interrupt_at_every_state(tmp_path, state):
    """Ctrl-C / SIGTERM at each state: before take-off every vehicle stays disarmed on the ground;
    from take-off on, the swarm lands (the default ``failsafe.interrupt: land``)."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 3.0}]})

    def hook(runner):
        loop = asyncio.get_running_loop()
        plain = runner.transition

        def hooked(new, detail=""):
            plain(new, detail)
            if new.value == state:
                loop.call_soon(runner.interrupt)  # while that state's first await is pending

        runner.transition = hooked

    summary, watch, stub = await fly_stub(mission, tmp_path, hook=hook)
    if state != "land":  # (interrupted while landing: the landing goes on, the mission was complete)
        assert "interrupted" in summary.reason, summary.reason
    assert all_down(stub)
    top = max(float(p[:, 2].max()) for p in watch.truth)
    if state in ON_GROUND:
        assert top < 0.2, f"the swarm climbed to {top:.2f} m after an interrupt in {state}"
        assert summary.ticks == 0
    flight = read_flight_log(summary.flight_log)
    assert any("interrupted" in e["detail"] for e in flight.events)


# ------------------------------------------------------------------ unexpected exceptions
async def test_unexpected_exception_ends_in_the_safe_stop(tmp_path):
    """The disk fills up under the controller log mid-mission: the swarm lands, the log keeps what
    it had, the traceback is in commander.log and the summary names the problem."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 30.0}]})
    written = {}

    async def script(stub, runner):
        await in_mission(runner, 8)
        written["ticks"] = runner.ticks
        runner.flog._file = open("/dev/full", "w", encoding="utf-8")  # noqa: SIM115 - ENOSPC on flush

    summary, watch, stub = await fly_stub(mission, tmp_path, script)
    assert summary.state == "aborted"
    assert "No space left on device" in summary.reason, summary.reason
    assert all_down(stub)
    flight = read_flight_log(summary.flight_log)
    assert len(flight.ticks) >= written["ticks"] - 1
    text = (tmp_path / "commander.log").read_text()
    assert "Traceback" in text and "No space left on device" in text


# ------------------------------------------------------------------ pilots and PX4 failsafes
async def test_a_pilots_vehicle_is_never_taken_back(tmp_path):
    """Vehicle 2's link drops; PX4 leaves OFFBOARD, a pilot takes it in POSCTL; when its data is
    fresh again the commander neither re-enters OFFBOARD nor lands it at the end."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 14.0}]})

    async def script(stub, runner):
        await in_mission(runner, 10)
        t = stub.sim_time()
        stub.inject(2, link_drop=[(t, t + 2.5)])
        await asyncio.sleep(1.5)
        stub.vehicle(2).set_mode(POSCTL)  # the pilot's RC switch

    summary, watch, stub = await fly_stub(mission, tmp_path, script)
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    assert not events(flight, 2, "re-entering OFFBOARD")
    v2 = stub.vehicle(2)
    assert v2.mode == "POSCTL" and v2.in_air(), (v2.mode, v2.in_air())
    assert all_down(stub, {1, 3, 4})
    assert not any(m == "LAND" for _, _, ms in watch.samples for s, m in ms.items() if s == 2)


async def test_px4_failsafe_vehicle_rejoins_only_on_the_operators_word(tmp_path):
    """A link drop longer than COM_OF_LOSS_T: PX4 holds the vehicle in AUTO.LOITER. The commander
    leaves it there until the operator asks, then takes it back into the formation."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 24.0}]})
    said = {}

    async def script(stub, runner):
        await in_mission(runner, 10)
        t = stub.sim_time()
        stub.inject(2, link_drop=[(t, t + 2.5)])
        await asyncio.sleep(6.0)
        said["mode_before"] = stub.vehicle(2).mode
        said["answer"] = await runner.command("rejoin", 2)

    summary, watch, stub = await fly_stub(mission, tmp_path, script)
    assert summary.state == "done", summary.reason
    assert said["mode_before"] == "HOLD", said  # (the stub's name for AUTO.LOITER)
    assert said["answer"][0], said["answer"]
    flight = read_flight_log(summary.flight_log)
    assert flight.ticks[-1]["active"][1], "vehicle 2 did not rejoin the problem"
    assert final_errors(flight, 1) < 0.05


# ------------------------------------------------------------------ per-vehicle events
async def test_per_vehicle_failsafes_act_on_that_vehicle(tmp_path):
    """Vehicle 2's telemetry goes stale (stale_telemetry: land), vehicle 3 leaves the geofence
    (geofence: land), vehicle 4's battery runs low (low_battery: rtl): each one alone does
    what its setting says, and vehicle 1 completes the mission."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 18.0}]},
                    failsafe={"stale_telemetry": "land", "geofence": "land", "low_battery": "rtl"})

    async def script(stub, runner):
        stub.vehicle(4).params.set("RTL_RETURN_ALT", 5.0)
        await in_mission(runner, 10)
        t = stub.sim_time()
        stub.inject(2, link_drop=[(t, t + 1.5)])
        stub.inject(3, gps_drift={"start": t, "rate": [8.0, 0.0, 0.0]})
        stub.vehicle(4).battery = 0.1

    summary, watch, stub = await fly_stub(mission, tmp_path, script)
    assert summary.state == "done" and summary.reason == "mission complete", summary.reason
    flight = read_flight_log(summary.flight_log)
    assert events(flight, 2, "stale") and events(flight, 3, "geofence") and events(flight, 4, "battery")
    seen = {s: set() for s in (1, 2, 3, 4)}
    for _, _, modes in watch.samples:
        for s, m in modes.items():
            seen[s].add(m)
    assert "LAND" in seen[2] and "LAND" in seen[3] and "RTL" in seen[4], seen
    assert "RTL" not in seen[1]
    assert flight.ticks[-1]["active"][0]
    assert final_errors(flight, 0) < 0.05


async def test_swarm_rtl_keeps_the_vehicles_apart(tmp_path):
    """Homes diagonally opposite their slots: PX4's RTL alone would fly all four through the
    middle at one altitude. The commander staggers them and they keep d_min apart."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 4.0}], "end": "rtl"})
    spawn = [(3.0, 3.0, 0.0), (-3.0, 3.0, 0.0), (-3.0, -3.0, 0.0), (3.0, -3.0, 0.0)]

    async def script(stub, runner):
        for v in stub.vehicles:
            v.params.set("RTL_RETURN_ALT", 5.0)

    summary, watch, stub = await fly_stub(mission, tmp_path, script, spawn=spawn)
    assert summary.state == "done", summary.reason
    assert all_down(stub)
    rtl = [k for k, (_, st, _) in enumerate(watch.samples) if st == "rtl"]
    assert rtl, "no RTL"
    closest = min(
        float(np.min(np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(4, 1)]))
        for p in (watch.truth[k] for k in rtl))
    assert closest >= mission.limits.d_min, f"two vehicles came {closest:.2f} m apart during the RTL"
    # each vehicle came home
    for v in stub.vehicles:
        assert np.linalg.norm(v.position_enu()[:2] - v.home_enu[:2]) < 0.5


async def test_a_vehicle_outside_the_problem_stays_an_obstacle(tmp_path):
    """Three vehicles in a line fly +x; a pilot stops the front one. The two behind must not fly
    through it."""
    line = {"type": "polygon", "vertices": [[0.0, 0.0, 4.0], [14.0, 0.0, 4.0]], "period": 40.0,
            "laps": 0.5, "blend": 2.0, "start_time": 4.0}
    mission = quick(vehicles=[1, 2, 3], graph={"topology": "complete", "leader": "all"},
                    replace={"trajectory": line, "formation": {
                        "type": "static", "yaw": 0.0, "slots": [[4.0, 0, 0], [2.0, 0, 0], [0.0, 0, 0]]}},
                    flight={"phases": [{"name": "go", "duration": 26.0}]},
                    limits={"geofence": {"min": [-20.0, -20.0, -0.5], "max": [30.0, 20.0, 15.0]}})

    async def script(stub, runner):
        await in_mission(runner, 35)  # 7 s: the line is under way
        stub.vehicle(1).set_mode(POSCTL)

    summary, watch, stub = await fly_stub(mission, tmp_path, script,
                                          spawn=[(4.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 0.0, 0.0)])
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    assert events(flight, 1, "POSCTL")
    mission_samples = [k for k, (_, st, _) in enumerate(watch.samples) if st == "mission"]
    late = mission_samples[len(mission_samples) // 3:]
    closest = min(float(np.linalg.norm(watch.truth[k][0] - watch.truth[k][j])) for k in late for j in (1, 2))
    assert closest >= 0.9 * mission.limits.d_min, f"flew within {closest:.2f} m of the pilot's vehicle"


# ------------------------------------------------------------------ every failsafe setting takes effect
async def test_vehicle_lost_and_offboard_lost_settings(tmp_path):
    """vehicle_lost: land for vehicle 2 (its link drops past lost_timeout; LAND reaches it once the
    link is back); offboard_lost: rtl for vehicle 3 (PX4 switches it to its hold)."""
    mission = quick(flight={"phases": [{"name": "form", "duration": 16.0}]},
                    failsafe={"vehicle_lost": "land", "offboard_lost": "rtl"})

    async def script(stub, runner):
        stub.vehicle(3).params.set("RTL_RETURN_ALT", 5.0)
        await in_mission(runner, 10)
        t = stub.sim_time()
        stub.inject(2, link_drop=[(t, t + 3.0)])
        stub.vehicle(3).set_mode(LOITER)  # as PX4 does on a failsafe of its own

    summary, watch, stub = await fly_stub(mission, tmp_path, script)
    assert summary.state == "done" and summary.reason == "mission complete", summary.reason
    flight = read_flight_log(summary.flight_log)
    assert events(flight, 2, "link lost") and events(flight, 3, "PX4 has it")
    seen = {s: {m for _, _, ms in watch.samples for v, m in ms.items() if v == s} for s in (1, 2, 3, 4)}
    assert "LAND" in seen[2] and "RTL" in seen[3], seen
    assert flight.ticks[-1]["active"][0] and flight.ticks[-1]["active"][3]


@pytest.mark.parametrize("event", ["deadline_miss", "solver_failure"])
async def test_swarm_events_take_their_setting(tmp_path, event):
    """deadline_miss: land (every tick misses once the deadline is cut mid-mission) and
    solver_failure: rtl (every solve fails: the obstacles handed to it are malformed)."""
    action = {"deadline_miss": "land", "solver_failure": "rtl"}[event]
    mission = quick(flight={"phases": [{"name": "form", "duration": 30.0}]}, failsafe={event: action})

    async def script(stub, runner):
        for v in stub.vehicles:
            v.params.set("RTL_RETURN_ALT", 5.0)
        await in_mission(runner, 10)
        if event == "deadline_miss":
            runner.control.deadline = 1e-4
        else:
            runner.dispatch.obstacles = lambda: np.full((1, 4), np.nan)

    summary, watch, stub = await fly_stub(mission, tmp_path, script)
    assert summary.state == "done", summary.reason
    assert summary.failsafe and ("deadline" if event == "deadline_miss" else "solver") in summary.failsafe
    assert summary.state == "done" and all_down(stub)
    seen = {m for _, st, ms in watch.samples if st != "mission" for m in ms.values()}
    assert ("LAND" if action == "land" else "RTL") in seen, seen


async def test_interrupt_hold_holds_then_lands(tmp_path):
    mission = quick(flight={"phases": [{"name": "form", "duration": 30.0}]}, failsafe={"interrupt": "hold"})

    async def script(stub, runner):
        runner.hold_timeout = 3.0
        await in_mission(runner, 10)
        runner.interrupt()

    summary, watch, stub = await fly_stub(mission, tmp_path, script)
    assert "interrupted" in summary.reason and all_down(stub)
    states = [st for _, st, _ in watch.samples]
    assert "hold" in states and "land" in states and states.index("hold") < states.index("land")
    held = watch.modes_while("hold")
    assert all("HOLD" in m for m in held.values()) and len(held) == 4, held


# ------------------------------------------------------------------ spoofed vehicle ids
async def test_a_spoofed_system_id_neither_takes_the_vehicle_nor_gets_an_answer(tmp_path):
    """Another source sends MAVLink 1 HEARTBEATs with vehicle 2's system id and custom mode 0
    (which once made vehicle 2 "leave OFFBOARD" and landed the whole swarm): the flight goes on,
    vehicle 2 stays in the mission, the dashboard's status names the source, and nothing is
    sent to it."""
    from pymavlink.dialects.v20 import common as mavlink

    mission = quick(flight={"phases": [{"name": "form", "duration": 10.0}]})
    spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoofer.bind(("127.0.0.1", 0))
    spoofer.setblocking(False)
    port = spoofer.getsockname()[1]
    seen: dict[str, list] = {}

    async def script(stub, runner):
        await in_mission(runner, 5)
        mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
        target = ("127.0.0.1", stub.config.base_port + 1)  # vehicle 2's link on the commander
        for _ in range(25):
            spoofer.sendto(bytes(mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3)
                                 .pack(mav, force_mavlink1=True)), target)
            await asyncio.sleep(0.04)
        await asyncio.sleep(0.5)
        seen["status"] = runner.status()["vehicles"]

    try:
        summary, watch, stub = await fly_stub(mission, tmp_path, script)
        answered = 0
        while True:
            try:
                spoofer.recv(4096)
            except BlockingIOError:
                break
            answered += 1
    finally:
        spoofer.close()
    assert summary.state == "done" and summary.reason == "mission complete", summary.reason
    v2 = next(v for v in seen["status"] if v["id"] == 2)
    assert v2["mode"] == "OFFBOARD" and v2["state"] == "ok", v2
    assert v2["spoofers"] == [f"127.0.0.1:{port}"], v2["spoofers"]
    assert all(not v["spoofers"] for v in seen["status"] if v["id"] != 2)
    assert answered == 0
    flight = read_flight_log(summary.flight_log)
    assert not events(flight, 2, "left OFFBOARD")
