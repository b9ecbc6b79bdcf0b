"""The distributed Net-MPC flown for real: the stub and six `swarm agent` processes (each its own
MAVLink link over UDP and its own Zenoh peer on loopback) fly the paper's hexagon; compared on
the stub's ground truth with the central commander on the same mission, then with one agent
SIGKILLed mid-flight; and a moving formation (a short dynamic circle after an until_converged
phase) with 50 ms delay and 5 % loss on every agent's received plans, against the central
commander's flight of it."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
import yaml
from netutil import free_port_block

from commander.agent.demo import central_demo, distributed_demo
from commander.mission import load_mission

# alone: thirteen processes (six agents, their solvers, the stub) starved the flights beside them
# into deadline misses on two cores; they run after the others, in one process
pytestmark = [pytest.mark.flight, pytest.mark.slow, pytest.mark.alone, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parents[1]
HEXAGON = ROOT / "missions" / "hexagon.yaml"
CIRCLE = ROOT / "tests" / "data" / "missions" / "circle_short.yaml"
FAULTS = ROOT / "missions" / "faults" / "exchange-50ms-5pct.yaml"


def free_tcp_base(n: int) -> int:
    """A base port whose base+1 .. base+n and base+101 .. base+100+n are free TCP ports on
    127.0.0.1 (the agents' Zenoh sessions: solver and main processes)."""
    return free_port_block(n, offsets=[*range(1, n + 1), *range(101, 101 + n)], tcp=True)


@pytest.fixture(scope="module")
def central(tmp_path_factory):
    mission = load_mission(HEXAGON)
    out = tmp_path_factory.mktemp("central")
    return asyncio.run(central_demo(mission, out, base_port=free_port_block(6), report=False))


def test_six_agent_processes_fly_the_hexagon_like_the_central_commander(central, tmp_path):
    mission = load_mission(HEXAGON)
    res = asyncio.run(distributed_demo(mission, tmp_path, base_port=free_port_block(6), report=False,
                                       zenoh_port=free_tcp_base(6)))
    assert central["state"] == "done" and central["t_formed"] is not None
    assert all(code == 0 for code in res["exit_codes"].values()), res["exit_codes"]
    # every agent waited for the ground station's start over Zenoh and acknowledged it
    assert res["start_acks"] == {v: True for v in mission.ids}, res["start_acks"]
    assert res["t_formed"] is not None, "the swarm never came within 0.1 m of the hexagon"
    assert res["hold_error"] <= 2.0 * central["hold_error"], (res["hold_error"], central["hold_error"])
    assert res["separation_violations"] == 0 and central["separation_violations"] == 0
    assert res["min_separation"] >= mission.limits.d_min
    # the station gave the epoch once all were ready and ended form_hexagon for all; its
    # controller log is `swarm report`'s, within 2x of the central flight's on the same metric
    assert res["epoch_acks"] == {v: True for v in mission.ids}, res["epoch_acks"]
    assert res["station"]["acks"]["end form_hexagon"] == {v: True for v in mission.ids}
    assert res["metric"] == "steady_state_error" and res["report"]["deadline_misses"] == 0
    assert res["metric_value"] <= 2.0 * central["metric_value"], (res["metric_value"],
                                                                   central["metric_value"])
    # (a row that comes more than 3 ticks late is a missing vehicle: a loaded machine has a few)
    st = res["station"]
    assert st["log_ticks"] >= 60 and st["log_partial"] <= st["log_ticks"] // 10, st
    for v, numbers in res["agents"].items():
        assert numbers is not None and numbers["ticks"] >= 60, (v, numbers)
        assert numbers["solve_ms"]["median"] < 0.8 * 0.2 * 1e3 / 2  # well within the deadline
        assert numbers["rejected"] == 0


def test_an_agent_killed_mid_flight_leaves_the_others_in_formation(central, tmp_path):
    # with two Jacobi sweeps a tick: the killed agent's neighbours wait for its sweep plans, in
    # vain, until it leaves their coupling (the central commander's flight ignores sweeps)
    data = yaml.safe_load(HEXAGON.read_text(encoding="utf-8"))
    data["controller"]["sweeps"] = 2
    path = tmp_path / "hexagon_two_sweeps.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    mission = load_mission(path)
    res = asyncio.run(distributed_demo(mission, tmp_path, base_port=free_port_block(6), report=False,
                                       zenoh_port=free_tcp_base(6), kill=(3, 4.0)))
    assert res["t_kill"] is not None, "the swarm never formed, so nothing was killed"
    assert res["exit_codes"][3] == -9
    assert all(code == 0 for v, code in res["exit_codes"].items() if v != 3), res["exit_codes"]
    # the other five keep their slots within the central commander's error
    assert res["rest_error_after_kill"] <= 2.0 * central["hold_error"], res["rest_error_after_kill"]
    # its vehicle: PX4's offboard-loss failsafe (COM_OF_LOSS_T, then Hold) holds it where it was
    assert "HOLD" in res["killed_modes_after"], res["killed_modes_after"]
    assert res["killed_drift_after"] < 0.5
    assert res["separation_violations"] == 0
    # the survivors logged it leaving their coupling, and it never came back
    logs = [p.read_text() for p in tmp_path.glob("agent-[!3]/*/agent.log")]
    assert len(logs) == 5
    for v, numbers in res["agents"].items():
        if v != 3:  # (each waited for vehicle 3's sweep plans after the kill, and only then)
            assert 0 < numbers["sweep_plans_missing"] < numbers["ticks"], (v, numbers)
            assert numbers["solve_ms"]["median"] < 0.8 * 0.2 * 1e3 / 2, (v, numbers)
    for text in logs:
        said = [line for line in text.splitlines()
                if "vehicle 3 silent" in line or "vehicle 3 heard again" in line]
        assert said and "silent" in said[-1], said


def test_a_moving_formation_with_a_lossy_late_exchange_within_3x_of_the_central(tmp_path):
    """One flight for several things: the mission epoch (a reference that moves from mission time
    0), an until_converged phase ended by the station for all, the station's controller log
    (`swarm report`'s RMS after settling, against the ground truth) and the fault layer on every
    agent's receive path (50 ms, 5 %), counted in each agent's numbers."""
    mission = load_mission(CIRCLE)
    central = asyncio.run(central_demo(mission, tmp_path / "central", base_port=free_port_block(6),
                                       report=False))
    res = asyncio.run(distributed_demo(mission, tmp_path / "distributed", base_port=free_port_block(6),
                                       report=False,
                                       zenoh_port=free_tcp_base(6), exchange_faults=str(FAULTS)))
    assert central["state"] == "done" and central["metric"] == "rms_after_settling"
    assert all(code == 0 for code in res["exit_codes"].values()), res["exit_codes"]
    assert res["epoch_acks"] == {v: True for v in mission.ids}, res["epoch_acks"]
    assert res["station"]["acks"]["end form_circle"] == {v: True for v in mission.ids}, res["station"]
    assert res["metric_value"] <= 3.0 * central["metric_value"], (res["metric_value"],
                                                                   central["metric_value"])
    assert central["separation_violations"] == 0
    for v, numbers in res["agents"].items():
        f = numbers["faults"]
        # 5 plans a tick from the others, ~5 % of them lost, every other one 50 ms late
        assert f["received"] > 500 and 0.02 < f["lost"] / f["received"] < 0.09, (v, f)
        assert f["delayed"] == f["received"] - f["lost"] and f["cut"] == 0, (v, f)
    # (before the stale plans' spheres, tests/test_agent_stale_plans.py, one quiet run came 0.71 m
    # apart, d_min 1.0 m, two vehicles crossing 1.2 s after the epoch)
    assert res["separation_violations"] == 0, (
        f"separation: {res['separation_violations']} samples closer than d_min, closest pair "
        f"{res['min_separation']:.3f} m (d_min {mission.limits.d_min} m)")
