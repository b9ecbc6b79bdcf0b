"""`swarm fly` against the stub as PX4 v1.16 behaved, on a loaded machine.

The stub runs in its own process (`swarm sim --profile px4`, as PX4 SITL instances do): take-off
stops near, not at, the altitude asked and switches to LOITER, the vertical estimate drifts on the
ground, the velocity answers as PX4's did. Six CPU-busy processes run beside it. The commander
must take off by PX4's rules, be ready before the first phase, and miss no deadline after it;
a second flight compiles nothing (the native code cache).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from netutil import free_port_block

pytestmark = pytest.mark.flight

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "tests" / "data" / "missions" / "quick_square4.yaml"


def _events(log: Path) -> list[dict]:
    return [r for r in map(json.loads, log.read_text().splitlines()) if r["type"] == "event"]


def _vehicles_share() -> None:
    """One stub process plays four PX4 processes: the scheduler's weight of about four (nice -6,
    1.25x a step), where allowed; CPU-busy neighbours then take from it what they would take
    from PX4 SITL."""
    try:
        os.nice(-6)
    except OSError:
        pass


def _fly(mission: Path, base: int, log_dir: Path, env: dict) -> tuple[int, str, Path]:
    sim = subprocess.Popen([sys.executable, "-m", "commander.cli", "sim", "-n", "4", "--profile", "px4",
                            "--base-port", str(base), "--gcs-port", str(base + 10), "--spacing", "3"],
                           cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                           preexec_fn=_vehicles_share)
    try:
        urls = [a for i in range(4) for a in ("--connect", f"udpin://127.0.0.1:{base + i}")]
        fly = subprocess.run([sys.executable, "-m", "commander.cli", "fly", str(mission), *urls,
                              "--log-dir", str(log_dir), "--no-report"], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=600)
    finally:
        sim.terminate()
        sim.wait(10)
    (flight,) = log_dir.glob("*/flight.jsonl")
    return fly.returncode, fly.stdout + fly.stderr, flight


@pytest.mark.alone  # (its six CPU-busy processes would starve the flights beside it)
def test_px4_like_stub_on_a_loaded_machine(tmp_path):
    data = yaml.safe_load(QUICK.read_text())
    data["flight"]["phases"] = [{"name": "form", "duration": 10.0}]
    mission = tmp_path / "mission.yaml"
    mission.write_text(yaml.safe_dump(data))
    env = {**os.environ, "DQ_NET_MPC_CACHE": str(tmp_path / "cache")}
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(6)]
    try:
        runs = []
        for k in range(2):
            code, out, flight = _fly(mission, free_port_block(12), tmp_path / f"run{k}", env)
            runs.append((code, out, flight, {p.name: p.stat().st_mtime_ns
                                             for p in (tmp_path / "cache").rglob("*") if p.is_file()}))
    finally:
        for p in busy:
            p.kill()
    for code, out, flight, _ in runs:
        assert code == 0, out[-2000:]
        events = _events(flight)
        details = [e["detail"] for e in events]
        assert "done: mission complete" in details[-1], details[-5:]
        ready = [e for e in events if e["event"] == "ready" and "answered on time" in e["detail"]]
        assert ready, details
        after = float(ready[0]["detail"].split(" s after")[0].rsplit(" ", 1)[1])
        print(f"OFFBOARD to the first solved tick: {after:.2f} s")
        assert after <= 2.0
        ticks = [json.loads(line) for line in flight.read_text().splitlines() if '"type": "tick"' in line]
        mission_ticks = [t for t in ticks if t["phase"] != "ready"]
        assert mission_ticks and not any(t["deadline_miss"] for t in mission_ticks), \
            [t["solve_time"] for t in mission_ticks if t["deadline_miss"]]
    # the second flight compiled nothing: the cache holds the same files, untouched
    assert runs[0][3] and runs[1][3] == runs[0][3]
