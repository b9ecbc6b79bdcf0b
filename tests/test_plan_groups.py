"""`swarm plan export` for a mission flown as groups: one plan per group that flies a route (or
the one named by --group), each that group's waypoints; every refusal one line."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest
import yaml

from commander.mission import MISSIONS_DIR, MissionError, load_mission, parse_mission
from commander.plan_convert import mission_plan

ROOT = Path(__file__).resolve().parents[1]
ORIGIN = {"lat": 47.397742, "lon": 8.545594, "alt": 488.0}


def _grouped(tmp_path: Path) -> Path:
    data = yaml.safe_load((MISSIONS_DIR / "two_groups.yaml").read_text())
    data["origin"] = dict(ORIGIN)  # (a plan is geodetic)
    path = tmp_path / "two.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _swarm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "commander.cli", *args], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)


def test_export_writes_a_plan_for_each_group_with_a_route(tmp_path):
    mission = _grouped(tmp_path)
    r = _swarm("plan", "export", str(mission), "-o", str(tmp_path / "out.plan"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "out-sweep.plan: QGroundControl plan" in r.stdout and "group sweep's route" in r.stdout
    assert "group orbit: no route (hover), no plan" in r.stdout
    assert sorted(p.name for p in tmp_path.glob("*.plan")) == ["out-sweep.plan"]
    doc = json.loads((tmp_path / "out-sweep.plan").read_text())
    wps = [it["params"][4:7] for it in doc["mission"]["items"] if it["command"] in (22, 16)]
    m = load_mission(mission)
    sweep = np.asarray(m.group("sweep").reference.trajectory.points)
    got = np.array([pymap3d.geodetic2enu(lat, lon, ORIGIN["alt"] + rel, *ORIGIN.values())
                    for lat, lon, rel in wps])
    np.testing.assert_allclose(got, sweep, atol=1e-3)  # (the take-off at the first waypoint, then each)


def test_export_of_one_named_group(tmp_path, capsys):
    from commander.plan_cli import run_export

    mission = _grouped(tmp_path)
    args = argparse.Namespace(mission=str(mission), output=str(tmp_path / "s.plan"), group="sweep")
    assert run_export(args) == 0
    assert "s.plan: QGroundControl plan" in capsys.readouterr().out and (tmp_path / "s.plan").exists()


@pytest.mark.parametrize(("group", "says"), [
    ("orbit", "groups.orbit.trajectory: a plan exports a route (type: route), this one is hover"),
    ("nope", "groups: unknown group 'nope' (groups: sweep, orbit)"),
])
def test_export_of_a_group_without_a_route_or_unknown_is_one_line(tmp_path, capsys, group, says):
    from commander.plan_cli import run_export

    mission = _grouped(tmp_path)
    rc = run_export(argparse.Namespace(mission=str(mission), output=str(tmp_path / "x.plan"), group=group))
    err = capsys.readouterr().err
    assert rc == 2 and err.strip() == f"swarm plan export: {mission}: {says}", err
    assert not (tmp_path / "x.plan").exists()


def test_mission_plan_needs_a_group_with_groups_and_none_without():
    data = yaml.safe_load((MISSIONS_DIR / "two_groups.yaml").read_text())
    data["origin"] = dict(ORIGIN)
    m = parse_mission(data, "two.yaml")
    with pytest.raises(MissionError, match=r"^two.yaml: groups: a plan carries one route .* sweep, orbit"):
        mission_plan(m)
    assert mission_plan(m, "sweep")["mission"]["items"]
    with pytest.raises(MissionError, match=r"groups: the mission has no groups"):
        mission_plan(load_mission(MISSIONS_DIR / "route.yaml"), "sweep")
