"""Formation changes between phases: shapes, slot assignment, the blend, validation, `swarm check`,
and the example missions flown over UDP MAVLink against the stub."""

from __future__ import annotations

import copy
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from commander import formations
from commander.check import feasibility, transition_report
from commander.mission import MISSIONS_DIR, MissionError, load_mission, parse_mission
from commander.reference import CircleFormation, Hover, Reference, StaticFormation
from commander.transition import Schedule, assign, build, permuted, smoothstep

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "reference_golden.npz"
EXAMPLES = ("transitions", "sweep", "orbit")


def _data(name: str = "transitions") -> dict:
    return yaml.safe_load((MISSIONS_DIR / f"{name}.yaml").read_text())


def _min_along(a: np.ndarray, b: np.ndarray, steps: int = 2001) -> float:
    """The closest two of the straight synchronous paths a_i -> b_i come (sampled in s)."""
    s = np.linspace(0.0, 1.0, steps)[:, None, None]
    p = (1 - s) * a[None] + s * b[None]
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    d[:, np.arange(len(a)), np.arange(len(a))] = np.inf
    return float(d.min())


def _min_pair(p: np.ndarray) -> float:
    d = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)
    n = p.shape[-2]
    d[..., np.arange(n), np.arange(n)] = np.inf
    return float(d.min())


# ----------------------------------------------------------------- existing missions
def test_missions_without_phase_formations_keep_their_reference_bit_identical():
    """Golden arrays written by the code before per-phase formations (tests/data/reference_golden.npz)."""
    gold = np.load(GOLDEN)
    names = sorted({k.split("/")[0] for k in gold.files})
    assert len(names) >= 6
    t = np.linspace(-1.0, 200.0, 97)
    for name in names:
        m = load_mission(MISSIONS_DIR / f"{name}.yaml")
        assert isinstance(m.reference_model.formation, (StaticFormation, CircleFormation)), name
        x, u = m.reference(3.7)
        for key, got in (("poses", m.desired_poses(t)), ("vel", m.reference_model.velocities(t)),
                         ("x_ref", x), ("u_ref", u)):
            assert np.array_equal(got, gold[f"{name}/{key}"]), (name, key)


# ---------------------------------------------------------------------------- shapes
def test_line_stands_abreast_across_the_heading_centred():
    p = formations.line(4, 2.0, heading=0.0)  # facing east: the line runs north-south
    np.testing.assert_allclose(p.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(p[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(p[:, 1]), -2.0)  # left (north) to right
    q = formations.line(3, 1.5, heading=math.pi / 2, z_offset=1.0)  # facing north: along east
    np.testing.assert_allclose(q, [[-1.5, 0, 1], [0, 0, 1], [1.5, 0, 1]], atol=1e-12)


def test_column_files_along_the_heading_front_first():
    p = formations.column(3, 2.0, heading=math.pi / 2)
    np.testing.assert_allclose(p, [[0, 2, 0], [0, 0, 0], [0, -2, 0]], atol=1e-12)


def test_grid_fills_ranks_and_is_centred():
    p = formations.grid(5, rows=2, cols=3, spacing=2.0, heading=0.0)
    np.testing.assert_allclose(p.mean(axis=0), 0.0, atol=1e-12)
    assert _min_pair(p) == pytest.approx(2.0)
    ranks = np.round(p[:, 0] - p[:, 0].max(), 9)  # along the heading: front rank 0, the next -2
    assert sorted(ranks) == [-2.0, -2.0, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="fewer than 5"):
        formations.grid(5, 2, 2, 1.0)
    with pytest.raises(ValueError, match="spacing"):
        formations.line(3, -1.0)


def test_travel_heading_is_the_main_axis_of_a_lawnmower():
    v = np.array([[0, 3, 0]] * 10 + [[3, 0, 0]] * 3 + [[0, -3, 0]] * 10 + [[3, 0, 0]] * 3, float)
    assert formations.travel_heading(v) == pytest.approx(math.pi / 2)
    assert formations.travel_heading(np.zeros((5, 3))) == 0.0
    assert abs(formations.travel_heading(np.array([[-1.0, 0, 0]] * 3))) == pytest.approx(math.pi)


# ------------------------------------------------------------------------ assignment
def test_assignment_uncrosses_a_listed_order_that_crosses():
    """A line moving 4 m north, its new slots listed in reverse: the listed paths all meet in the
    middle; the assigned ones translate the line and keep its 2 m spacing all the way."""
    old = formations.line(4, 2.0, heading=math.pi / 2)  # along east at y = 0
    new = old[::-1] + [0.0, 4.0, 0.0]
    assert _min_along(old, new) < 1e-6  # the listed order: collisions on the way
    perm = assign(old, new)
    assert sorted(perm) == [0, 1, 2, 3] and list(perm) != [0, 1, 2, 3]
    assert _min_along(old, new[perm]) == pytest.approx(2.0)  # as close as before and after, no closer


def test_assigned_straight_paths_keep_the_bound_and_never_cross():
    """Random changes: the least-squares assignment's synchronous straight paths never come closer
    than min(start, end separation) / sqrt(2) (transition.py's docstring), never cross; a
    random order does (on most)."""
    rng = np.random.default_rng(7)
    worse = 0
    for _ in range(60):
        n = int(rng.integers(3, 8))
        old = rng.uniform(-5, 5, (n, 3)) * [1, 1, 0.2]
        new = rng.uniform(-5, 5, (n, 3)) * [1, 1, 0.2]
        ends = min(_min_pair(old), _min_pair(new))
        best = _min_along(old, new[assign(old, new)])
        assert best >= ends / math.sqrt(2) - 1e-9
        worse += _min_along(old, new[rng.permutation(n)]) < ends / math.sqrt(2)
    assert worse > 20


def test_permuted_moves_slots_and_their_headings():
    f = StaticFormation(np.arange(9.0).reshape(3, 3), np.array([0.0, 1.0, 2.0]))
    g = permuted(f, np.array([2, 0, 1]))
    np.testing.assert_array_equal(g.offsets[0], f.offsets[2])
    np.testing.assert_array_equal(g.yaws, [2.0, 0.0, 1.0])
    c = CircleFormation(3, 4.0, phases=np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(permuted(c, np.array([1, 2, 0])).offset(np.asarray(0.3)),
                               c.offset(np.asarray(0.3))[[1, 2, 0]])


# ----------------------------------------------------------------------------- blend
def test_smoothstep_ends_at_rest():
    s, ds = smoothstep(np.array([-1.0, 0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(s, [0, 0, 0.5, 1, 1])
    np.testing.assert_allclose(ds, [0, 0, 15 / 8, 0, 0])


@pytest.mark.parametrize("target", ["static", "circle"])
def test_blend_is_position_and_velocity_continuous_at_both_ends(target):
    old = StaticFormation(formations.line(4, 2.0), np.zeros(4))
    new = (StaticFormation(formations.grid(4, 2, 2, 3.0, 0.7), np.full(4, 0.5)) if target == "static"
           else CircleFormation(4, 6.0, rate=0.3))
    sched = build(old, [("next", new, 5.0, 3.0, True)], (3.0, 3.0, 2.0))
    assert isinstance(sched, Schedule)
    f_new = sched.formations[1]
    eps = 1e-6
    for t_end in (5.0, 8.0):
        lo, hi = np.asarray(t_end - eps), np.asarray(t_end + eps)
        np.testing.assert_allclose(sched.offset(lo), sched.offset(hi), atol=1e-5)
        np.testing.assert_allclose(sched.offset_rate(lo), sched.offset_rate(hi), atol=1e-5)
    np.testing.assert_array_equal(sched.offset(np.asarray(4.0)), old.offset(np.asarray(4.0)))
    np.testing.assert_array_equal(sched.offset(np.asarray(9.0)), f_new.offset(np.asarray(9.0)))
    # inside: the analytic rate is the derivative (the Net-MPC's feed-forward is the secant)
    t = np.linspace(5.01, 7.99, 50)
    fd = (sched.offset(t + 1e-6) - sched.offset(t - 1e-6)) / 2e-6
    np.testing.assert_allclose(sched.offset_rate(t), fd, atol=1e-5)
    ref = Reference(sched, Hover((0.0, 0.0, 5.0)))
    yaw = ref.yaws(np.array([4.0, 6.5, 9.0]))
    assert np.all(np.isfinite(yaw))


def test_default_duration_holds_half_v_max():
    m = load_mission(MISSIONS_DIR / "transitions.yaml")
    sched = m.reference_model.formation
    (_, _, t0, dur), _ = sched.transitions()
    t = np.linspace(t0, t0 + dur, 2001)
    v = np.abs(m.reference_model.velocities(t)).max(axis=(0, 1))
    assert np.all(v <= 0.5 * np.asarray(m.limits.v_max) + 1e-6), v
    assert v.max() == pytest.approx(0.5 * max(m.limits.v_max), rel=1e-3)  # and uses it


# ------------------------------------------------------------------------ validation
@pytest.mark.parametrize("change, field, problem", [
    (lambda d: d["flight"]["phases"][1]["formation"].update(type="wedge"),
     "flight.phases[1].formation.type", "must be one of"),
    (lambda d: d["flight"]["phases"][1].update(formation={"type": "grid", "rows": 2, "cols": 2,
                                                          "spacing": 2}),
     "flight.phases[1].formation.rows", "fewer than the mission's 6 vehicles"),
    (lambda d: d["flight"]["phases"][1]["formation"].update(spacing=-1.0),
     "flight.phases[1].formation.spacing", "must be > 0"),
    (lambda d: d["flight"]["phases"][1]["formation"].pop("spacing"),
     "flight.phases[1].formation.spacing", "missing"),
    (lambda d: d["flight"]["phases"][2].update(transition={"duration": 0.0}),
     "flight.phases[2].transition.duration", "must be > 0"),
    (lambda d: d["flight"]["phases"][2].update(transition={"duration": -2.0}),
     "flight.phases[2].transition.duration", "must be > 0"),
    (lambda d: d["flight"]["phases"][2].update(transition={"duration": 20.0}),
     "flight.phases[2].transition", "longer than the phase's duration 12"),
    (lambda d: d["flight"]["phases"][2].update(transition={"assign": "random"}),
     "flight.phases[2].transition.assign", "must be one of optimal, listed"),
    (lambda d: d["flight"]["phases"][0].update(transition={"duration": 2.0}),
     "flight.phases[0].transition", "only with a formation"),
    (lambda d: d["flight"]["phases"][1]["formation"].update(slots=[[0, 0, 0]] * 6),
     "flight.phases[1].formation.slots", "only for type: static"),
    (lambda d: d["flight"]["phases"][2]["formation"].update(spacing=2.0),
     "flight.phases[2].formation.spacing", "only for type: line | column | grid"),
    (lambda d: d["flight"]["phases"][1]["formation"].update(heading="north"),
     "flight.phases[1].formation.heading", "must be a number"),
    (lambda d: d["flight"]["phases"].__setitem__(0, {"name": "hexagon", "until_converged": True,
                                                     "timeout": 20.0}),
     "flight.phases[1].formation", "needs every earlier phase to have a duration"),
    (lambda d: d["flight"]["phases"][1]["formation"].update(spacing=0.5),
     "flight.phases[1].transition", "closer than limits.d_min"),
    (lambda d: d["flight"]["phases"][2]["formation"].update(diameter=1.5),
     "flight.phases[2].transition", "closer than limits.d_min"),  # (on the way to it)
    (lambda d: d["flight"]["phases"][2].update(duration=3.0),
     "flight.phases[2].transition", "longer than the phase's duration 3"),
])
def test_bad_phase_formations_name_the_field(change, field, problem):
    data = copy.deepcopy(_data())
    change(data)
    with pytest.raises(MissionError) as e:
        parse_mission(data, "bad.yaml")
    msg = str(e.value)
    assert msg.startswith(f"bad.yaml: {field}: "), msg
    assert problem in msg, msg


def test_top_level_shapes_and_listed_assignment():
    data = _data()
    data["formation"] = {"type": "grid", "cols": 3, "spacing": 2.5}
    sched = parse_mission(data, "grid.yaml").reference_model.formation
    np.testing.assert_allclose(sched.formations[0].offsets, formations.grid(6, 2, 3, 2.5))
    line = formations.line(6, 2.0, 0.0)
    got = sched.formations[1].offsets
    assert sorted(map(tuple, np.round(got, 9))) == sorted(map(tuple, np.round(line, 9)))  # a permutation
    assert not np.allclose(got, line)  # (the optimum is not the listed order here)
    data["flight"]["phases"][1]["transition"] = {"assign": "listed"}
    data["formation"] = {"type": "column", "spacing": 2.0, "heading": math.pi / 2}  # the line, listed alike
    data["flight"]["phases"][1]["formation"]["spacing"] = 2.5
    sched = parse_mission(data, "listed.yaml").reference_model.formation
    np.testing.assert_allclose(sched.formations[1].offsets, formations.line(6, 2.5, 0.0))


def test_net_mpc_keeps_d_min_through_a_transition_whose_reference_collides():
    """The separation constraints stay on during a blend: six vehicles in a line swap ends as
    listed (every reference path through the centre, the reference pairs 0 m apart); the closed
    loop on the exact kinematics keeps them d_min apart and still ends in the swapped line."""
    from commander import dq
    from commander.replicate import simulate

    m = load_mission(MISSIONS_DIR / "transitions.yaml")
    line = formations.line(6, 2.0, 0.0)
    swapped = StaticFormation(line[::-1].copy(), np.zeros(6))
    sched = build(StaticFormation(line, np.zeros(6)), [("swap", swapped, 2.0, 4.0, False)], m.limits.v_max)
    ref = Reference(sched, m.reference_model.trajectory)
    assert _min_pair(ref.positions(np.linspace(2.0, 6.0, 401))) < 1e-9
    run = simulate(dataclasses.replace(m, reference_model=ref), ticks=60, progress=False,
                   initial=dq.from_position_yaw(ref.positions(np.asarray(0.0)), np.zeros(6)))
    p = dq.translation(run.measured)
    assert run.ok.all()
    assert _min_pair(p) >= m.limits.d_min - 1e-3, _min_pair(p)
    np.testing.assert_allclose(p[-1], ref.positions(np.asarray(run.times[-1])), atol=0.01)


# -------------------------------------------------------------------------- swarm check
def test_check_prints_each_transition_and_reports_the_infeasible(capsys):
    m = load_mission(MISSIONS_DIR / "transitions.yaml")
    assert transition_report(m) == [] and feasibility(m) == []
    out = capsys.readouterr().out
    assert out.count("transition ") == 2 and "hexagon -> line" in out and "line -> circle" in out
    assert "closest pair" in out and "peak slot speed" in out and "inside the geofence" in out
    tight = dataclasses.replace(m, limits=dataclasses.replace(m.limits, d_min=1.45, v_max=(1.0, 1.0, 1.0),
                                                              geofence=((-4.0, -4.0, 0.0), (4.0, 4.0, 10.0))))
    problems = transition_report(tight)
    assert any("hexagon -> line: slots come 1.41 m close < d_min 1.45" in p for p in problems), problems
    assert any("slot speed along y reaches 1.50 m/s > v_max 1" in p for p in problems), problems
    assert any("line -> circle: slots leave the geofence" in p for p in problems), problems
    assert transition_report(load_mission(MISSIONS_DIR / "hexagon.yaml")) == []


@pytest.mark.parametrize("name", EXAMPLES)
def test_swarm_check_passes_the_examples(name):
    r = subprocess.run([sys.executable, "-m", "commander.cli", "check", str(MISSIONS_DIR / f"{name}.yaml"),
                        "--max-seconds", "40"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "transition " in r.stdout and "infeasible" not in r.stdout and "solver failures 0" in r.stdout


# ---------------------------------------------------------------------------- flights
def _transition_windows(m) -> list[tuple[str, float, float]]:
    return [(f"{a} -> {b}", t0, t0 + d) for a, b, t0, d in m.reference_model.formation.transitions()]


@pytest.mark.flight
@pytest.mark.parametrize("name", EXAMPLES)
async def test_demo_flies_every_phase_and_keeps_d_min_through_the_transitions(name, tmp_path):
    """`swarm demo`'s flight (the stub over UDP MAVLink): every phase starts and the mission
    completes; the stub's true positions at every tick of each transition stay d_min apart."""
    from flightutil import LANDING
    from netutil import free_port_block

    from commander import dq
    from commander.flight import demo
    from commander.flightlog import read_flight_log

    m = load_mission(MISSIONS_DIR / f"{name}.yaml")
    summary = await demo(m, report=False, log_dir=tmp_path, base_port=free_port_block(m.n), progress=False,
                         stub_overrides={"params": LANDING})
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    started = [e["detail"] for e in flight.events if e["event"] == "phase"]
    assert [f"phase {p.name}" for p in m.flight.phases] == started
    truth = dq.translation(flight.truth)
    for what, t0, t1 in _transition_windows(m):
        inside = (flight.t >= t0) & (flight.t <= t1)
        assert inside.sum() >= int((t1 - t0) / m.ts) - 1, what
        closest = _min_pair(truth[inside])
        print(f"{name}: {what} [{t0:.1f}, {t1:.1f}] s: closest true pair {closest:.3f} m "
              f"(d_min {m.limits.d_min:g})")
        assert closest >= m.limits.d_min, (what, closest)
    # and the swarm followed: the tracking error at the end of each blend is small
    err = np.linalg.norm(truth - dq.translation(flight.desired), axis=-1).max(axis=1)
    for what, _, t1 in _transition_windows(m):
        k = int(np.argmin(np.abs(flight.t - t1)))
        assert err[k] < 0.3, (what, err[k])
