"""`swarm check`: validation plus a feasibility check of the desired motion and a dry run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from commander.check import feasibility
from commander.mission import load_mission, parse_mission

ROOT = Path(__file__).resolve().parents[1]


def test_paper_missions_are_feasible():
    for name in ("hexagon", "square_chain", "dynamic_circle"):
        assert feasibility(load_mission(ROOT / "missions" / f"{name}.yaml")) == []


def test_too_fast_reference_is_reported():
    data = yaml.safe_load((ROOT / "missions" / "square_chain.yaml").read_text())
    data["limits"]["v_max"] = [0.5, 0.5, 0.5]  # the 20 m square in 100 s needs 0.8 m/s
    problems = feasibility(parse_mission(data, "fast.yaml"))
    assert any("reference speed" in p and "v_max" in p for p in problems), problems


def test_check_dry_run_prints_metrics():
    hexagon = str(ROOT / "missions" / "hexagon.yaml")
    r = subprocess.run([sys.executable, "-m", "commander.cli", "check", hexagon, "--max-seconds", "8"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "valid mission 'hexagon'" in r.stdout and "dry run (40 ticks" in r.stdout
    assert "solver failures 0" in r.stdout
