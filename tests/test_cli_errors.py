"""Bad input at the command line: one clear line naming the problem, a non-zero exit, no traceback."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from netutil import free_ports

ROOT = Path(__file__).resolve().parents[1]
QUICK = str(ROOT / "tests" / "data" / "missions" / "quick_square4.yaml")
BAD = ROOT / "tests" / "data" / "missions_bad"


def swarm(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """`swarm ARGS` from a scratch directory (a failed flight still leaves its logs in ./logs)."""
    scratch = tempfile.mkdtemp(prefix="swarm-cli-")
    try:
        return subprocess.run([sys.executable, "-m", "commander.cli", *args], capture_output=True, text=True,
                              timeout=timeout, cwd=scratch, env={**os.environ, "PYTHONPATH": str(ROOT)})
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def one_line_error(r: subprocess.CompletedProcess, *needles: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("job", [["fly"], ["check"], ["demo"], ["replicate", "--scenario"],
                                 ["bench", "--n", "6", "--mission"]])
def test_missing_mission_file(job):
    line = one_line_error(swarm(*job, "no/such/mission.yaml"), "no/such/mission.yaml")
    assert "hexagon" in line  # the names it would have taken instead


@pytest.mark.parametrize("bad, field", [("unknown_key.yaml", "unknown"), ("shape_size.yaml", "formation"),
                                        ("invalid_yaml.yaml", "yaml"), ("dmin_ge_dmax.yaml", "d_min")])
def test_malformed_mission_names_file_and_field(bad, field):
    line = one_line_error(swarm("fly", str(BAD / bad)), bad)
    assert field in line.lower()


@pytest.mark.parametrize("url, needle", [("udpin://999.1.1.1:14540", "999.1.1.1"),
                                         ("bogus://x", "bogus"), ("udpin://127.0.0.1:notaport", "notaport")])
def test_unreachable_or_malformed_connection_string(url, needle):
    one_line_error(swarm("fly", QUICK, "--connect", url, "--connect-timeout", "1"), needle)


def test_vehicle_that_never_answers():
    port = free_ports(1)[0]
    line = one_line_error(swarm("fly", QUICK, "--connect", f"udpin://127.0.0.1:{port}",
                                "--connect-timeout", "1.5"))
    assert "vehicle" in line and ("1.5" in line or "timed out" in line or "within" in line)


def test_report_of_missing_or_garbage_log(tmp_path):
    one_line_error(swarm("report", str(tmp_path / "none.jsonl")), "none.jsonl")
    junk = tmp_path / "junk.jsonl"
    junk.write_bytes(b"\x00\xffnot json\n{}\n")
    one_line_error(swarm("report", str(junk)), "junk.jsonl")


def test_bad_dashboard_address(tmp_path):
    one_line_error(swarm("demo", QUICK, "--dashboard", "nowhere", "--base-port", str(free_ports(1)[0]),
                         "--log-dir", str(tmp_path)), "nowhere")
    assert not list(tmp_path.iterdir())  # refused before any log was opened (the last flight's stay)


def test_signing_key_problems(tmp_path):
    one_line_error(swarm("fly", QUICK, "--signing-key", str(tmp_path / "nokey")), "nokey")
    key = tmp_path / "key"
    key.write_text("correct horse battery staple")
    # MAVSDK cannot sign: refused up front rather than flying unsigned
    one_line_error(swarm("fly", QUICK, "--link", "mavsdk", "--signing-key", str(key),
                         "--connect", f"udpin://127.0.0.1:{free_ports(1)[0]}"), "signing")


@pytest.mark.parametrize(("state", "failsafe", "word", "code"), [
    ("done", "", "done", 0),
    ("done", "5 consecutive deadline misses", "ended by a failsafe", 1),
    ("done", "interrupted by the operator", "interrupted", 130),
    ("aborted", "", "aborted", 1),
])
def test_the_summary_and_exit_status_name_how_the_flight_ended(capsys, state, failsafe, word, code) -> None:
    """A mission a failsafe ended is not reported "done" (nor exits 0)."""
    from commander.flight import _print_summary, exit_status
    from commander.status import Summary

    s = Summary("hexagon", state, failsafe or "mission complete", 82, 15, 0, "flight.jsonl", None,
                failsafe=failsafe)
    _print_summary(s)
    assert capsys.readouterr().out.splitlines()[0] == f"mission hexagon: {word} ({s.reason})"
    assert exit_status(s) == code
