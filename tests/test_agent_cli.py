"""`swarm agent`'s bad invocations: one line naming the problem, exit 2, nothing opened."""

from __future__ import annotations

from pathlib import Path

import pytest

from commander.cli import main

HEXAGON = str(Path(__file__).resolve().parents[1] / "missions" / "hexagon.yaml")


@pytest.mark.parametrize("args, why", [
    (["--id", "9"], "--id 9: not a vehicle of mission hexagon"),
    (["--id", "1"], "every agent needs the same world origin"),
    (["--id", "1", "--origin", "1,2"], "expected LAT,LON,ALT"),
    (["--id", "1", "--origin", "95,8,400"], "out of range"),
    (["--id", "1", "--origin", "47,8,400", "--zenoh", "/nonexistent.json5"], "no such file"),
    (["--id", "1", "--origin", "47,8,400", "--timeout", "0"], "must be > 0"),
])
def test_bad_agent_arguments_are_named(args, why, capsys, tmp_path):
    assert main(["agent", HEXAGON, *args, "--log-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert why in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())  # no flight folder for a flight that never started


def test_a_bad_zenoh_config_is_one_line(capsys, tmp_path):
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: [ 42 ] ")
    logs = tmp_path / "logs"
    for args in (["agent", HEXAGON, "--id", "1", "--origin", "47,8,400", "--zenoh", str(bad),
                  "--log-dir", str(logs)],
                 ["fly", HEXAGON, "--distributed", "--zenoh", str(bad)]):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "--zenoh: zenoh config" in err and "Traceback" not in err, err


def test_a_bad_zenoh_endpoint_is_one_line(capsys, tmp_path):
    args = ["--peer", "carrier-pigeon/nowhere", "--log-dir", str(tmp_path / "logs")]
    assert main(["fly", HEXAGON, "--distributed", *args]) == 2
    err = capsys.readouterr().err
    assert "zenoh:" in err and "Traceback" not in err, err
    assert not (tmp_path / "logs").exists()  # (no flight folder for a station that never opened)


def test_demo_kill_needs_distributed(capsys):
    assert main(["demo", "--kill", "3", "--no-dashboard"]) == 2
    assert "--kill: only with --distributed" in capsys.readouterr().err


def test_a_mission_name_that_reaches_into_other_keys_is_refused(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(Path(HEXAGON).read_text().replace("name: hexagon", "name: hexagon/plan", 1))
    for args in (["agent", str(bad), "--id", "1", "--origin", "47,8,400", "--log-dir", str(tmp_path / "l")],
                 ["fly", str(bad), "--distributed"]):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "mission name 'hexagon/plan' contains '/'" in err and "Traceback" not in err, err
