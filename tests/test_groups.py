"""Mission groups: the schema and its errors, the block-diagonal union graph, the grouped
reference, cross-group separation in the one Net-MPC, `swarm check`'s per-group report, the
operator's per-group commands, and missions/two_groups.yaml flown over UDP MAVLink against the stub."""

from __future__ import annotations

import asyncio
import io
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from commander import dq
from commander.console import ConsoleError, parse
from commander.graph import GraphError
from commander.mission import MISSIONS_DIR, MissionError, load_mission, parse_mission
from commander.reference import GroupedReference, Reference

ROOT = Path(__file__).resolve().parents[1]
TWO = MISSIONS_DIR / "two_groups.yaml"


def _data() -> dict:
    return yaml.safe_load(TWO.read_text())


def _with(**groups: dict) -> dict:
    """two_groups with other groups, and a top-level formation and trajectory they inherit."""
    d = _data()
    d["groups"] = groups
    d["formation"] = {"type": "line", "spacing": 2.0}
    d["trajectory"] = {"type": "hover", "point": [0.0, 0.0, 5.0]}
    return d


def _fails(data: dict, field: str, says: str) -> None:
    with pytest.raises(MissionError) as e:
        parse_mission(data, "g.yaml")
    msg = str(e.value)
    assert msg.startswith(f"g.yaml: {field}: "), msg
    assert says in msg, msg


# ------------------------------------------------------------------------------ schema
def test_two_groups_loads_with_each_group_its_own_graph_and_reference():
    m = load_mission(TWO)
    assert [(g.name, g.ids) for g in m.groups] == [("sweep", (1, 2, 3)), ("orbit", (4, 5, 6))]
    assert isinstance(m.reference_model, GroupedReference)
    assert m.groups[0].graph.edges == [(1, 2), (2, 3)]  # its own chain
    assert m.groups[1].graph.edges == [(4, 5), (4, 6), (5, 6)]  # the top level's ring, inherited
    assert m.group_of(5) is m.groups[1] and m.group("sweep") is m.groups[0]
    with pytest.raises(LookupError, match="unknown group 'nope' \\(groups: sweep, orbit\\)"):
        m.group("nope")


@pytest.mark.parametrize(("groups", "field", "says"), [
    ({"a": {"vehicles": [1, 2, 3]}, "b": {"vehicles": [3, 4, 5, 6]}}, "groups.b.vehicles[0]",
     "vehicle 3 is already in group a"),
    ({"a": {"vehicles": [1, 1, 2, 3]}, "b": {"vehicles": [4, 5, 6]}}, "groups.a.vehicles[1]",
     "already in this group"),
    ({"a": {"vehicles": [1, 2, 3]}, "b": {"vehicles": [4, 5]}}, "groups", "vehicle(s) [6] are in no group"),
    ({"a": {"vehicles": [1, 2, 3]}, "b": {"vehicles": [4, 5, 6, 9]}}, "groups.b.vehicles[3]",
     "unknown vehicle id 9"),
    ({"a": {"vehicles": [1, 2, 3, 4, 5, 6]}, "b": {"vehicles": []}}, "groups.b.vehicles", "is empty"),
    ({"a": {"vehicles": [1, 2, 3, 4, 5, 6]}, "b": {"formation": {"type": "line", "spacing": 2}}},
     "groups.b.vehicles", "missing required field"),
    ({"a": {"vehicles": [1, 2, 3], "graph": {"edges": [[1, 2]]}}, "b": {"vehicles": [4, 5, 6]}},
     "groups.a.graph", "graph is disconnected"),
    ({"a": {"vehicles": [1, 2, 3], "graph": {"edges": [[1, 2], [2, 3]], "leader": []}},
      "b": {"vehicles": [4, 5, 6]}}, "groups.a.graph.leader", "no vehicle is pinned"),
    ({"a": {"vehicles": [1, 2, 3], "graph": {"edges": [[1, 4]]}}, "b": {"vehicles": [4, 5, 6]}},
     "groups.a.graph.edges", "unknown vehicle id 4"),
    ({"a": {"vehicles": [1, 2, 3], "formation": {"type": "static", "slots": [[0, 0, 0]]}},
      "b": {"vehicles": [4, 5, 6]}}, "groups.a.formation.slots", "has 1 slots"),
    ({"a": {"vehicles": [1, 2, 3], "trajectory": {"type": "hover", "point": [0, 0]}},
      "b": {"vehicles": [4, 5, 6]}}, "groups.a.trajectory.point", "must have 3 numbers"),
    ({"a": {"vehicles": [1, 2, 3], "speed": 2}, "b": {"vehicles": [4, 5, 6]}}, "groups.a.speed",
     "unknown key"),
    ({"12": {"vehicles": [1, 2, 3]}, "b": {"vehicles": [4, 5, 6]}}, "groups.12", "not a number"),
])
def test_group_errors_name_the_field_and_the_problem(groups, field, says):
    _fails(_with(**groups), field, says)


def test_a_group_without_a_section_needs_the_top_level_one_to_inherit():
    d = _data()  # (two_groups has no top-level formation)
    d["groups"]["orbit"].pop("formation")
    _fails(d, "groups.orbit.formation", "missing (and no top-level formation to inherit)")
    d = _data()
    d["graph"] = {"edges": [[1, 2], [2, 3], [4, 5], [5, 6]]}
    _fails(d, "groups.orbit.graph", "top-level graph gives edges")


def test_other_group_errors():
    d = _data()
    d["groups"] = []
    _fails(d, "groups", "must be a mapping")
    d["groups"] = {}
    _fails(d, "groups", "names no group")
    d = _data()
    d["flight"]["phases"][1]["formation"] = {"type": "line", "spacing": 2.0}
    _fails(d, "flight.phases[1].formation", "not with groups")
    d = yaml.safe_load((MISSIONS_DIR / "hexagon.yaml").read_text())
    d.setdefault("failsafe", {})["scope"] = "group"
    _fails(d, "failsafe.scope", "group needs the mission's groups")


def test_inherited_leaders_are_the_group_members_of_the_top_level_ones():
    d = _data()
    d["graph"] = {"topology": "chain", "leader": [1, 4]}
    for g in d["groups"].values():
        g.pop("graph", None)
    m = parse_mission(d, "g.yaml")
    assert [g.graph.pinned_ids for g in m.groups] == [(1,), (4,)]
    d["graph"]["leader"] = [1]
    _fails(d, "groups.orbit.graph.leader", "no vehicle is pinned")


def test_a_mission_without_groups_has_no_groups_and_a_plain_reference():
    for f in sorted(MISSIONS_DIR.glob("*.yaml")):
        m = load_mission(f)
        assert (m.groups == ()) == (f.name != "two_groups.yaml"), f.name
        if not m.groups:
            assert isinstance(m.reference_model, Reference), f.name


# ---------------------------------------------------------------------- union graph
def test_the_swarm_graph_is_the_block_diagonal_union_of_the_groups():
    d = _data()
    d["vehicles"] = [4, 1, 5, 2, 6, 3]  # interleaved: the blocks are blocks after ordering by group
    m = parse_mission(d, "g.yaml")
    lap = m.graph.laplacian
    for g in m.groups:
        idx = [m.ids.index(i) for i in g.ids]
        np.testing.assert_array_equal(lap[np.ix_(idx, idx)], g.graph.laplacian)
        rest = [k for k in range(m.n) if k not in idx]
        assert not lap[np.ix_(idx, rest)].any() and not lap[np.ix_(rest, idx)].any()
        np.testing.assert_array_equal(m.graph.pinned[idx], g.graph.pinned)
        g.graph.validate()  # each block: connected and pinned
    order = [m.ids.index(i) for g in m.groups for i in g.ids]
    blocks = lap[np.ix_(order, order)]
    assert not blocks[:3, 3:].any() and not blocks[3:, :3].any()
    assert sorted(map(sorted, m.graph.components())) == [[1, 2, 3], [4, 5, 6]]
    with pytest.raises(GraphError, match="disconnected"):  # the union is disconnected by design
        m.graph.validate()
    assert np.linalg.eigvalsh(m.graph.pinned_laplacian).min() > 0  # but every vehicle is anchored


# ----------------------------------------------------------------------- reference
def _alone(name: str) -> dict:
    """The group ``name`` of two_groups as a mission of its own."""
    d = _data()
    g = d.pop("groups")[name]
    d["vehicles"] = g["vehicles"]
    d["graph"] = g.get("graph", d["graph"])
    d["formation"], d["trajectory"] = g["formation"], g["trajectory"]
    d["failsafe"].pop("scope")
    return d


def test_each_groups_reference_is_the_one_its_section_flies_alone_bit_identical():
    d = _data()
    d["vehicles"] = [4, 1, 5, 2, 6, 3]
    m = parse_mission(d, "g.yaml")
    t = np.linspace(-1.0, 30.0, 157)
    x, u = m.reference(7.3)
    for g in m.groups:
        alone = parse_mission(_alone(g.name), "alone.yaml")
        idx = [m.ids.index(i) for i in g.ids]
        assert np.array_equal(m.desired_poses(t)[:, idx], alone.desired_poses(t))
        assert np.array_equal(m.reference_model.velocities(t)[:, idx], alone.reference_model.velocities(t))
        xa, ua = alone.reference(7.3)
        assert np.array_equal(x[idx], xa) and np.array_equal(u[idx], ua)


# ------------------------------------------------------------------ the one Net-MPC
def test_the_one_net_mpc_keeps_d_min_across_groups():
    """A one-vehicle group whose straight path runs 1 m between the two vehicles of the other
    group (d_min 1.5): the union graph gives it no link to them, yet the one problem's separation
    rows keep every cross-group pair d_min apart (one Net-MPC per group would fly straight through)."""
    from commander.replicate import simulate

    d = {
        "name": "crossing", "vehicles": [{"id": 1, "initial": [0.0, 1.0, 5.0]},
                                         {"id": 2, "initial": [0.0, -1.0, 5.0]},
                                         {"id": 3, "initial": [-6.0, 0.0, 5.0]}],
        "groups": {
            "pair": {"vehicles": [1, 2], "formation": {"type": "static", "slots": [[0, 1, 0], [0, -1, 0]]},
                     "trajectory": {"type": "hover", "point": [0.0, 0.0, 5.0]},
                     "graph": {"topology": "chain"}},
            "one": {"vehicles": [3], "formation": {"type": "static", "slots": [[0, 0, 0]]},
                    "trajectory": {"type": "route", "speed": 1.0, "waypoints": [[-6, 0, 5], [6, 0, 5]]},
                    "graph": {"topology": "chain"}},
        },
        "controller": {"horizon": 15, "ts": 0.2, "q": 2.0, "r": 0.1, "backend": "qp"},
        "limits": {"v_max": [3.0, 3.0, 2.0], "d_min": 1.5, "d_max": 50.0},
        "simulation": {"duration": 18.0},
    }
    with pytest.raises(MissionError, match="vehicle 1 of group pair and vehicle 3 of group one"):
        parse_mission(d, "crossing.yaml")  # the references themselves cross: refused at load ...
    import dataclasses

    m = parse_mission({**d, "limits": {**d["limits"], "d_min": 0.9}}, "crossing.yaml")  # ... at 1 m
    # so fly it with d_min 1.5 in the controller: the separation can only come from the problem
    m15 = dataclasses.replace(m, limits=dataclasses.replace(m.limits, d_min=1.5))
    r = simulate(m15, ticks=90, progress=False)
    p = dq.translation(r.measured)
    cross = np.linalg.norm(p[:, 2:3] - p[:, :2], axis=-1).min()
    ref = np.linalg.norm(dq.translation(r.desired)[:, 2:3] - dq.translation(r.desired)[:, :2], axis=-1).min()
    print(f"crossing: closest cross-group pair {cross:.3f} m flown, {ref:.3f} m in the references")
    assert ref < 1.05 and cross >= 1.5 - 0.05, (cross, ref)
    assert p[-1, 2, 0] > 4.0  # and it got past


# ------------------------------------------------------------------------ swarm check
def test_swarm_check_reports_each_group_and_the_closest_pair_across():
    r = subprocess.run([sys.executable, "-m", "commander.cli", "check", str(TWO), "--no-sim"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "2 groups, each connected and pinned" in out
    assert "group sweep: vehicles [1, 2, 3], trajectory route, formation static" in out
    assert "group orbit: vehicles [4, 5, 6], trajectory hover, formation circle" in out
    assert out.count("    feasible") == 2 and "infeasible" not in out
    assert "closest pair across groups: vehicle 1 (sweep) and 6 (orbit) 1.86 m at t = 11.8 s" in out


def test_check_names_the_group_of_an_infeasible_part(capsys):
    from commander.check import group_report

    d = _data()
    d["groups"]["orbit"]["formation"]["rate"] = 1.2  # 3 m * 1.2 rad/s = 3.6 m/s > v_max 3
    d["groups"]["orbit"]["trajectory"]["point"] = [0.0, 6.0, 5.0]  # (away from the sweep)
    problems = group_report(parse_mission(d, "g.yaml"))
    assert problems and all(p.startswith("group orbit: reference speed along") for p in problems), problems
    assert "group sweep" in capsys.readouterr().out


# ----------------------------------------------------------------- operator commands
@pytest.mark.parametrize(("line", "want"), [
    ("land orbit", ("land_group", "orbit")), ("RTL sweep\n", ("rtl_group", "sweep")),
    ("hold orbit", ("hold_group", "orbit")), ("land 3", ("land", 3)), ("land", ("land_all", None)),
])
def test_console_parses_group_commands(line, want):
    assert parse(line) == want


def test_console_group_commands_take_one_name():
    with pytest.raises(ConsoleError, match="unknown command"):
        parse("hold orbit sweep")
    with pytest.raises(ConsoleError, match="land G"):
        parse("help")


def test_dashboard_api_takes_a_group_name():
    from commander.dashboard.api import ApiError, parse_command

    assert parse_command(b'{"command": "land_group", "group": "orbit"}') == ("land_group", "orbit")
    for body, says in ((b'{"command": "land_group"}', "needs a 'group' name"),
                       (b'{"command": "rtl_group", "group": 3}', "needs a 'group' name"),
                       (b'{"command": "land_all", "group": "orbit"}', "not for a group")):
        with pytest.raises(ApiError, match=says):
            parse_command(body)


# --------------------------------------------------------------------------- flights
def _cross_min(truth: np.ndarray, a: list[int], b: list[int]) -> float:
    return float(np.linalg.norm(truth[:, a][:, :, None] - truth[:, b][:, None], axis=-1).min())


@pytest.mark.flight
async def test_demo_flies_two_groups_and_keeps_d_min_between_every_pair(tmp_path):
    """`swarm demo`'s flight of two_groups (the stub over UDP MAVLink): every phase starts and the
    mission completes; the stub's true positions keep d_min between every pair, across groups too."""
    from flightutil import LANDING
    from netutil import free_port_block

    from commander.flight import demo
    from commander.flightlog import read_flight_log

    m = load_mission(TWO)
    t0 = time.monotonic()
    summary = await demo(m, report=False, log_dir=tmp_path, base_port=free_port_block(m.n), progress=False,
                         stub_overrides={"params": LANDING})
    took = time.monotonic() - t0
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    started = [e["detail"] for e in flight.events if e["event"] == "phase"]
    assert [f"phase {p.name}" for p in m.flight.phases] == started
    truth = dq.translation(flight.truth)
    closest = float(min(np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(m.n, 1)].min()
                        for p in truth))
    across = _cross_min(truth, [0, 1, 2], [3, 4, 5])
    err = np.linalg.norm(truth - dq.translation(flight.desired), axis=-1)
    late = flight.t > 8.0
    print(f"two_groups demo: {took:.1f} s, closest true pair {closest:.3f} m, across groups {across:.3f} m "
          f"(d_min {m.limits.d_min:g}), tracking error after 8 s max {err[late].max():.3f} m, "
          f"{summary.ticks} ticks, {summary.deadline_misses} deadline misses, tick ms {summary.tick_ms}")
    assert closest >= m.limits.d_min and across >= m.limits.d_min
    assert err[late].max() < 0.5


@pytest.mark.flight
async def test_land_group_from_the_console_lands_that_group_while_the_other_completes(tmp_path):
    """`land orbit` typed on the console (console.serve, the runner's one command path) mid-pass
    (after an unknown group, refused; and again, refused: none of it is left in the mission):
    the orbit's three vehicles land (LAND, then on the ground) while the sweep's stay in
    OFFBOARD, finish the pass to the last waypoint and the mission completes."""
    from flightutil import fly_stub, until

    from commander import console
    from commander.runner import State

    m = load_mission(TWO)
    said = io.StringIO()

    async def script(stub, runner) -> None:
        await until(lambda: runner.phase_name == "pass", 60.0, "phase pass")
        await asyncio.sleep(4.0)
        reader = asyncio.StreamReader()
        reader.feed_data(b"land nope\nland orbit\nland orbit\n")
        reader.feed_eof()
        await console.serve(runner, reader, out=said)
        assert runner.state == State.MISSION

    t0 = time.monotonic()
    summary, watch, stub = await fly_stub(m, tmp_path, script)
    took = time.monotonic() - t0
    assert summary.state == "done", summary.reason
    assert said.getvalue().splitlines() == [
        "refused: unknown group 'nope' (groups: sweep, orbit)",
        "ok: land for group orbit (vehicles [4, 5, 6])",
        "refused: no vehicle of group orbit is left in the mission"], said.getvalue()
    modes = watch.modes_while("mission")
    for s in (4, 5, 6):
        assert "LAND" in modes[s], (s, modes[s])  # (the stub says LAND for PX4's AUTO.LAND)
    for s in (1, 2, 3):
        assert modes[s] == {"OFFBOARD"}, (s, modes[s])
    from commander.flightlog import read_flight_log

    flight = read_flight_log(summary.flight_log)
    started = [e["detail"] for e in flight.events if e["event"] == "phase"]
    assert [f"phase {p.name}" for p in m.flight.phases] == started
    truth = np.array(watch.truth)
    states = [st for _, st, _ in watch.samples]
    last = max(k for k, st in enumerate(states) if st == "mission")
    # the orbit is down (or nearly) by the end of the mission; the sweep at its last waypoint
    assert truth[last, 3:, 2].max() < 1.5, truth[last, 3:, 2]
    end = m.reference_model.positions(np.asarray(m.groups[0].reference.trajectory.duration + 1.0))[:3]
    off = np.linalg.norm(truth[last, :3] - end, axis=-1).max()
    across = _cross_min(truth, [0, 1, 2], [3, 4, 5])
    print(f"land orbit: {took:.1f} s, sweep {off:.3f} m from its final slots at the mission's end, "
          f"orbit heights {np.round(truth[last, 3:, 2], 2).tolist()} m, closest across groups {across:.3f} m")
    assert off < 0.5
    assert across >= m.limits.d_min


@pytest.mark.flight
async def test_failsafe_scope_group_a_vehicle_lost_lands_its_whole_group(tmp_path):
    """two_groups' failsafe (vehicle_lost: land, scope: group): vehicle 5's link drops for 4 s
    mid-pass (lost after failsafe.lost_timeout, 3 s); the orbit's other two land with it while
    the sweep flies on in OFFBOARD and the mission completes."""
    from flightutil import fly_stub, until

    m = load_mission(TWO)

    async def script(stub, runner) -> None:
        await until(lambda: runner.phase_name == "pass", 60.0, "phase pass")
        t = stub.sim_time()
        stub.inject(5, link_drop=[(t, t + 4.0)])

    summary, watch, _ = await fly_stub(m, tmp_path, script)
    assert summary.state == "done", summary.reason
    modes = watch.modes_while("mission")
    for s in (4, 6):
        assert "LAND" in modes[s], (s, modes[s])
    for s in (1, 2, 3):
        assert modes[s] == {"OFFBOARD"}, (s, modes[s])
    said = [e for e in summary.events if "group orbit: vehicle 5: link lost: land for this vehicle" in e]
    assert len(said) == 2, summary.events  # one for each of 4 and 6
    truth = np.array(watch.truth)
    assert _cross_min(truth, [0, 1, 2], [3, 4, 5]) >= m.limits.d_min
