"""Formation changes inside a group: a phase's `groups.NAME.formation` blends that group into a new
formation while the other keeps its reference bit for bit; validation, `swarm check`, and the
closed loop on the exact kinematics keeping d_min across groups through the change."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from commander import dq, formations
from commander.check import group_report
from commander.mission import MISSIONS_DIR, MissionError, parse_mission
from commander.transition import Schedule

LINE = {"type": "line", "spacing": 2.0, "heading": 1.5707963267948966}  # east-west, across north


def changed() -> dict:
    """two_groups with the orbit changing into a line abreast at the pass's start."""
    data = yaml.safe_load((MISSIONS_DIR / "two_groups.yaml").read_text())
    data["flight"]["phases"][1]["groups"] = {"orbit": {"formation": dict(LINE),
                                                       "transition": {"duration": 4.0}}}
    return data


def test_the_group_blends_into_its_new_formation_and_the_other_keeps_its_reference():
    base = parse_mission(yaml.safe_load((MISSIONS_DIR / "two_groups.yaml").read_text()), "two.yaml")
    m = parse_mission(changed(), "changed.yaml")
    sweep, orbit = m.groups
    assert isinstance(orbit.reference.formation, Schedule)
    assert not isinstance(sweep.reference.formation, Schedule)
    assert orbit.reference.formation.transitions() == [("form", "pass", 6.0, 4.0)]
    t = np.linspace(0.0, 20.0, 401)
    np.testing.assert_array_equal(m.groups[0].reference.positions(t), base.groups[0].reference.positions(t))
    before = t <= 6.0
    np.testing.assert_array_equal(orbit.reference.positions(t[before]),
                                  base.groups[1].reference.positions(t[before]))
    end = orbit.reference.positions(np.asarray(10.0))  # after the blend: the line, slots assigned optimally
    want = formations.line(3, 2.0, LINE["heading"]) + np.array([0.0, 0.0, 4.0])
    assert sorted(map(tuple, np.round(end, 6))) == sorted(map(tuple, np.round(want, 6)))
    v = orbit.reference.velocities(np.array([6.0, 10.0]))
    np.testing.assert_allclose(v[0], base.groups[1].reference.velocities(np.asarray(6.0)), atol=1e-9)
    np.testing.assert_allclose(v[1], 0.0, atol=1e-9)  # at rest in the line (continuous at both ends)


def test_the_closed_loop_keeps_d_min_through_the_groups_change():
    from commander.replicate import simulate

    m = parse_mission(changed(), "changed.yaml")
    run = simulate(m, ticks=int(16.0 / m.ts), progress=False,
                   initial=m.desired_poses(np.asarray(0.0)))
    assert run.ok.all()
    p = dq.translation(run.measured)
    iu = np.triu_indices(m.n, 1)
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)[:, iu[0], iu[1]]
    assert d.min() >= m.limits.d_min - 1e-3, d.min()
    err = np.linalg.norm(p[-1] - dq.translation(run.desired[-1]), axis=-1)
    assert err.max() < 0.05, err


def test_check_prints_a_groups_transition_under_the_group(capsys):
    assert group_report(parse_mission(changed(), "changed.yaml")) == []
    out = capsys.readouterr().out
    orbit = out[out.index("group orbit"):]
    assert "transition form -> pass: t = 6.0 s, 4.00 s, closest pair" in orbit, out


def _with(change) -> dict:
    data = copy.deepcopy(changed())
    change(data)
    return data


P1 = "flight.phases[1]"


@pytest.mark.parametrize(("change", "field", "problem"), [
    (lambda d: d["flight"]["phases"][1]["groups"].update(nope={"formation": LINE}), f"{P1}.groups.nope",
     "unknown group 'nope' (groups: sweep, orbit)"),
    (lambda d: d["flight"]["phases"][1]["groups"]["orbit"].pop("formation"), f"{P1}.groups.orbit.formation",
     "missing"),
    (lambda d: d["flight"]["phases"][1]["groups"]["orbit"].update(slots=[]), f"{P1}.groups.orbit.slots",
     "unknown key"),
    (lambda d: d["flight"]["phases"][1]["groups"]["orbit"]["formation"].update(spacing=-1.0),
     f"{P1}.groups.orbit.formation.spacing", "must be > 0"),
    (lambda d: d["flight"]["phases"][1]["groups"]["orbit"]["transition"].update(duration=20.0),
     f"{P1}.groups.orbit.transition", "longer than the phase's duration 11"),
    (lambda d: d["flight"]["phases"][1]["groups"]["orbit"]["transition"].update(assign="random"),
     f"{P1}.groups.orbit.transition.assign", "must be one of optimal, listed"),
    (lambda d: d["flight"]["phases"][1].update(groups="orbit"), f"{P1}.groups", "must map a group's name"),
    (lambda d: d["flight"]["phases"].__setitem__(0, {"name": "form", "until_converged": True}),
     f"{P1}.groups.orbit.formation", "needs every earlier phase to have a duration"),
    (lambda d: d["flight"]["phases"][1].update(formation=LINE), f"{P1}.formation",
     "change it in flight.phases[1].groups.NAME.formation"),
    (lambda d: d["flight"]["phases"][1]["groups"]["orbit"]["formation"].update(spacing=0.5),
     "formation", "closer than limits.d_min"),
])
def test_bad_group_changes_name_the_field(change, field, problem):
    with pytest.raises(MissionError) as e:
        parse_mission(_with(change), "bad.yaml")
    msg = str(e.value)
    assert msg.startswith(f"bad.yaml: {field}: "), msg
    assert problem in msg and "\n" not in msg, msg


def test_a_phase_groups_section_needs_the_missions_groups():
    data = yaml.safe_load((MISSIONS_DIR / "transitions.yaml").read_text())
    data["flight"]["phases"][1]["groups"] = {"a": {"formation": LINE}}
    with pytest.raises(MissionError, match=r"^bad.yaml: flight.phases\[1\].groups: only with the mission's"):
        parse_mission(data, "bad.yaml")
