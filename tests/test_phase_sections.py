"""A phase's own graph, limits and trajectory: the Net-MPC's prebuilt structures, the blended
trajectory, validation, `swarm check`, and the example mission flown over UDP MAVLink."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from commander import dq
from commander.check import feasibility, phase_report
from commander.mission import MISSIONS_DIR, MissionError, load_mission, parse_mission
from commander.netmpc import MpcConfig, NetMpc
from commander.phase_sections import TrajectorySchedule, graph_at, limits_at, netmpc_phases
from commander.reference import Hover
from commander.route import Route

ROOT = Path(__file__).resolve().parents[1]
NAME = "phase_graphs"


def _data() -> dict:
    return yaml.safe_load((MISSIONS_DIR / f"{NAME}.yaml").read_text())


def _min_pair(p: np.ndarray) -> float:
    d = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)
    n = p.shape[-2]
    d[..., np.arange(n), np.arange(n)] = np.inf
    return float(d.min())


# ------------------------------------------------------------------ the Net-MPC's structures
def _chain(n: int) -> np.ndarray:
    a = np.zeros((n, n))
    for i in range(n - 1):
        a[i, i + 1] = a[i + 1, i] = 1.0
    return a


def test_prebuild_builds_every_phase_structure_so_a_change_builds_nothing_in_flight():
    m = load_mission(MISSIONS_DIR / f"{NAME}.yaml")
    mpc = NetMpc(m.mpc_config(), m.graph.adjacency, m.graph.pinned, m.ids, phases=netmpc_phases(m))
    x_ref, u_ref = m.reference(0.0)
    assert mpc.tick(x_ref[:, 0], x_ref, u_ref, 0.0).ok and mpc.structure == 0
    assert mpc.prebuild()
    built = mpc.builds
    start = m.segments[0].start
    x = x_ref[:, 0]
    prepared = []
    for t in np.arange(start - 1.0, start + 1.0, m.ts):  # across the change, prepared as the runner does
        xr, ur = m.reference(float(t))
        res = mpc.tick(x, xr, ur, float(t))
        assert res.ok, res.status
        prepared.append((round(float(t), 6), mpc.structure, res.prepared))
        x = dq.step(x, res.u, m.ts, exact=True)
        nxt = m.reference(float(t) + m.ts)
        mpc.prepare(*nxt, float(t) + m.ts)
    # the tick at the change runs on a preparation made on the new structure (its feedback phase only)
    assert (start, 1, True) in prepared and all(p for _, _, p in prepared[1:]), prepared
    assert mpc.structure == 1 and mpc.cfg.d_min == 1.5 and mpc.cfg.v_max == (1.5, 1.5, 1.0)
    np.testing.assert_array_equal(mpc.adjacency, graph_at(m, start).adjacency)
    assert mpc.builds == built  # every problem came from the warm-up's prebuild


def test_a_phase_structure_may_change_only_the_graph_and_the_per_phase_limits():
    cfg = MpcConfig(d_min=1.0)
    a = _chain(3)
    with pytest.raises(ValueError, match="not horizon"):
        NetMpc(cfg, a, np.ones(3), phases=[(5.0, MpcConfig(d_min=1.0, horizon=10), a, np.ones(3))])
    with pytest.raises(ValueError, match="symmetric"):
        NetMpc(cfg, a, np.ones(3), phases=[(5.0, cfg, np.ones((2, 2)), np.ones(3))])
    mpc = NetMpc(cfg, a, np.ones(3), phases=[(5.0, MpcConfig(d_min=2.0), a, np.array([1.0, 0, 0]))])
    assert mpc.structure == 0


def test_the_new_d_min_holds_on_the_exact_kinematics_after_the_change():
    """The closed loop (swarm check's dry run) flies the example: the structure changes at the
    phase's start, and from the end of the blend the vehicles keep the new, wider d_min."""
    from commander.replicate import simulate

    m = load_mission(MISSIONS_DIR / f"{NAME}.yaml")
    run = simulate(m, ticks=int(20.0 / m.ts), progress=False)
    assert run.ok.all()
    p = dq.translation(run.measured)
    after = run.times >= m.segments[0].start
    assert _min_pair(p[after]) >= 1.5 - 1e-3
    err = np.linalg.norm(p - dq.translation(run.desired), axis=-1).max(axis=1)
    assert err[-1] < 0.01, err[-1]


# --------------------------------------------------------------------- the trajectory blend
def test_trajectory_blend_is_continuous_in_position_and_velocity():
    route = Route(((0.0, 0.0, 5.0), (6.0, 0.0, 5.0)), (1.0,), (0.0, 0.0), 1.0)
    sched = TrajectorySchedule((Hover((1.0, -2.0, 4.0)), route), (-math.inf, 6.0), (1.0, 3.0), ("a", "b"))
    for t0 in (6.0, 9.0):  # the blend's start and end
        eps = 1e-6
        before, after = np.asarray(t0 - eps), np.asarray(t0 + eps)
        np.testing.assert_allclose(sched.position(before), sched.position(after), atol=1e-5)
        np.testing.assert_allclose(sched.velocity(before), sched.velocity(after), atol=1e-4)
    t = np.linspace(0.0, 20.0, 20001)
    v_num = np.gradient(sched.position(t), t, axis=0)
    np.testing.assert_allclose(sched.velocity(t)[1:-1], v_num[1:-1], atol=2e-3)
    np.testing.assert_allclose(sched.position(np.asarray(3.0)), (1.0, -2.0, 4.0))
    np.testing.assert_allclose(sched.position(np.asarray(30.0)), (6.0, 0.0, 5.0))  # the route's end
    np.testing.assert_allclose(sched.velocity(np.asarray(6.0)), 0.0, atol=1e-12)


def test_the_example_blends_onto_its_route_on_the_phase_clock():
    m = load_mission(MISSIONS_DIR / f"{NAME}.yaml")
    traj = m.reference_model.trajectory
    assert isinstance(traj, TrajectorySchedule) and traj.transitions() == [("square", "chain", 6.0, 5.0)]
    route = m.flight.phases[1].trajectory
    assert isinstance(route, Route)
    np.testing.assert_allclose(traj.position(np.asarray(6.0 + route.duration + 1.0)), (6.0, 0.0, 5.0))
    assert limits_at(m, 5.9).d_min == 1.0 and limits_at(m, 6.0).d_min == 1.5


# ------------------------------------------------------------------------------- validation
def _phase(d: dict, **kw) -> None:
    d["flight"]["phases"][1].update(kw)


@pytest.mark.parametrize("change, field, problem", [
    (lambda d: _phase(d, limits={"z_min": 1.0}), "flight.phases[1].limits.z_min", "unknown key"),
    (lambda d: _phase(d, limits={"d_min": 40.0}), "flight.phases[1].limits.d_min", "must be < limits.d_max"),
    (lambda d: _phase(d, limits={"d_min": None}), "flight.phases[1].limits.d_min", "held throughout"),
    (lambda d: _phase(d, limits={"v_max": [1.0, 0.0, 1.0]}), "flight.phases[1].limits.v_max", "must be > 0"),
    (lambda d: _phase(d, limits={"d_min": 3.0}), "flight.phases[1].limits.d_min",
     "closer than the d_min 3 of phase 'chain'"),
    (lambda d: _phase(d, limits={"d_max": 6.0}, graph={"topology": "complete"}),
     "flight.phases[1].limits.d_max", "beyond the d_max 6 of phase 'chain'"),
    (lambda d: _phase(d, limits="tight"), "flight.phases[1].limits", "must be a mapping"),
    (lambda d: _phase(d, graph={"edges": [[1, 2], [3, 4]]}), "flight.phases[1].graph", "disconnected"),
    (lambda d: _phase(d, graph={"topology": "chain", "leader": []}), "flight.phases[1].graph.leader",
     "pinned"),
    (lambda d: _phase(d, graph={"topology": "tree"}), "flight.phases[1].graph.topology", "must be one of"),
    (lambda d: _phase(d, trajectory={"type": "hover", "point": [0, 0]}), "flight.phases[1].trajectory.point",
     "3"),
    (lambda d: _phase(d, trajectory={"type": "hover", "speed": 2}), "flight.phases[1].trajectory.speed",
     "unknown key"),
    (lambda d: _phase(d, trajectory={"type": "hover", "point": [40.0, 0.0, 5.0]}),
     "flight.phases[1].transition", "trajectory's blend takes"),
    (lambda d: _phase(d, transition={"duration": 30.0}), "flight.phases[1].transition", "longer than"),
    (lambda d: d["flight"].update(phases=[{"name": "square", "until_converged": True},
                                          {"name": "chain", "duration": 5.0, "graph": {"topology": "ring"}}]),
     "flight.phases[1].graph", "needs every earlier phase to have a duration"),
])
def test_bad_phase_sections_name_the_field(change, field, problem):
    data = copy.deepcopy(_data())
    change(data)
    if field == "flight.phases[1].transition" and "trajectory" in data["flight"]["phases"][1] and \
            data["flight"]["phases"][1]["trajectory"].get("type") == "hover":
        data["flight"]["phases"][1].pop("transition")  # (the default blend: from the jump)
        data["flight"]["phases"][1].pop("formation")
    with pytest.raises(MissionError) as e:
        parse_mission(data, "bad.yaml")
    msg = str(e.value)
    assert msg.startswith(f"bad.yaml: {field}: "), msg
    assert problem in msg, msg


def test_groups_refuse_a_phase_graph_or_trajectory_but_take_phase_limits():
    data = yaml.safe_load((MISSIONS_DIR / "two_groups.yaml").read_text())
    ph = data["flight"]["phases"][-1]
    for key, sec in (("graph", {"topology": "ring"}), ("trajectory", {"type": "hover"})):
        bad = copy.deepcopy(data)
        bad["flight"]["phases"][-1][key] = sec
        with pytest.raises(MissionError, match=rf"bad.yaml: flight.phases\[\d\]\.{key}: not with groups"):
            parse_mission(bad, "bad.yaml")
    ph["limits"] = {"v_max": [2.5, 2.5, 2.0]}
    m = parse_mission(data, "ok.yaml")
    assert len(m.segments) == 1 and m.segments[0].limits.v_max == (2.5, 2.5, 2.0)


def test_a_vehicle_agent_refuses_a_mission_whose_phases_change_the_structure():
    from commander.agent.cli import AgentError, make_agent_mpc

    m = load_mission(MISSIONS_DIR / f"{NAME}.yaml")
    with pytest.raises(AgentError, match="phase 'chain' sets its own: fly this mission with `swarm fly`"):
        make_agent_mpc(m, 1, listen=[], connect=[], zenoh_file=None, timeout=1.0)


def test_missions_without_phase_sections_have_no_segments():
    for path in sorted(MISSIONS_DIR.glob("*.yaml")):
        m = load_mission(path)
        assert bool(m.segments) == (path.stem == NAME), path.stem
        assert netmpc_phases(m) == [] or path.stem == NAME


# ------------------------------------------------------------------------------ swarm check
def test_check_reports_each_phase_structure_and_its_infeasible_speed(capsys):
    m = load_mission(MISSIONS_DIR / f"{NAME}.yaml")
    assert phase_report(m) == [] and feasibility(m) == []
    out = capsys.readouterr().out
    assert "phase chain: from t = 6.0 s, graph chain 3 edges (connected, pinned [1]" in out, out
    assert "d_min 1.5" in out and "trajectory square -> chain: t = 6.0 s, blended over 5.00 s" in out
    data = _data()
    data["flight"]["phases"][1]["limits"]["v_max"] = [1.1, 1.1, 1.0]  # the blend needs 1.21 along x
    problems = feasibility(parse_mission(data, "slow.yaml"))
    assert problems and all(p.startswith("phase chain: reference speed along") for p in problems), problems


def test_swarm_check_passes_the_example():
    r = subprocess.run([sys.executable, "-m", "commander.cli", "check", str(MISSIONS_DIR / f"{NAME}.yaml")],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "phase chain: from t = 6.0 s" in r.stdout and "infeasible" not in r.stdout
    assert "solver failures 0" in r.stdout


# ----------------------------------------------------------------------------------- flight
@pytest.mark.flight
async def test_demo_changes_graph_and_limits_between_phases_without_a_deadline_miss(tmp_path):
    """`swarm demo`'s flight (the stub over UDP MAVLink): every phase, the mission completes with
    0 deadline misses (every structure built at warm-up); the true positions keep the new d_min
    from the change on, and the swarm ends on the route's last point."""
    from flightutil import LANDING
    from netutil import free_port_block

    from commander.flight import demo
    from commander.flightlog import read_flight_log

    m = load_mission(MISSIONS_DIR / f"{NAME}.yaml")
    summary = await demo(m, report=False, log_dir=tmp_path, base_port=free_port_block(m.n), progress=False,
                         stub_overrides={"params": LANDING})
    assert summary.state == "done", summary.reason
    assert summary.deadline_misses == 0
    flight = read_flight_log(summary.flight_log)
    assert [e["detail"] for e in flight.events if e["event"] == "phase"] == [f"phase {p.name}"
                                                                          for p in m.flight.phases]
    assert any(e["event"] == "structure" for e in flight.events)
    assert any("1 phase structure(s)" in e["detail"] for e in flight.events if e["event"] == "warmup")
    start = m.segments[0].start
    truth = dq.translation(flight.truth)
    after = flight.t >= start
    closest = _min_pair(truth[after])
    solve = np.array([np.nan if k.get("solve_time") is None else k["solve_time"] for k in flight.ticks])
    near = np.abs(flight.t - start) <= 1.0
    print(f"{NAME}: {len(flight.t)} ticks, 0 deadline misses; tick wall time within 1 s of the change: max "
          f"{1e3 * np.nanmax(solve[near]):.1f} ms, elsewhere max {1e3 * np.nanmax(solve[~near]):.1f} ms, "
          f"median {1e3 * np.nanmedian(solve):.1f} ms; closest true pair after the change {closest:.3f} m")
    assert closest >= 1.5
    err = np.linalg.norm(truth[-1] - dq.translation(flight.desired[-1]), axis=-1).max()
    assert err < 0.1, err
