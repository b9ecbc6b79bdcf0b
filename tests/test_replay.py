"""`swarm bench --replay`: a controller log's ticks solved again reproduce the flight's inputs,
and bad logs or missions give one clear line.

The log is the runner's own format (FlightLogWriter) of a short closed loop of the real NetMpc on
a tests/data mission, driven as the runner drives it: a warm-up tick, then each tick prepared
by the one before (RTI), a vehicle missing for two ticks (a new active set, its problem built
mid-flight, full solves around it).
"""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from commander import dq
from commander.flightlog import FlightLogError, FlightLogWriter
from commander.mission import Mission, MissionError, load_mission
from commander.netmpc import NetMpc
from commander.replay import find_mission, input_error, read_log, replay, replay_run, table, tick_inputs

# one worker runs this module (--dist loadgroup): its module-scoped fixture is built once, not per worker
pytestmark = pytest.mark.xdist_group("replay_flown")

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "tests" / "data" / "missions" / "quick_square4.yaml"
TICKS = 14
DROPPED = (6, 7)  # ticks (0-based) on which vehicle 4 is missing


def fly(mission: Mission, path: Path, ticks: int = TICKS) -> list[dict]:
    """A short closed loop logged as the runner logs it; returns the tick records written."""
    mpc = NetMpc(mission.mpc_config(), mission.graph.adjacency, mission.graph.pinned, mission.ids)
    ts, H = mission.ts, mission.horizon
    header = {"mission": mission.name, "source": mission.source, "ids": list(mission.ids), "ts": ts,
              "horizon": H, "adjacency": mission.graph.adjacency.tolist(),
              "pinned": mission.graph.pinned.tolist(), "origin": None, "d_max": mission.limits.d_max,
              "d_min": mission.limits.d_min, "v_max": list(mission.limits.v_max),
              "yaw_rate_max": mission.limits.yaw_rate_max}
    flog = FlightLogWriter(path, header)
    x = dq.from_position_yaw(mission.initial_positions() + [0.0, 0.0, 2.5], np.zeros(mission.n))  # taken off
    mpc.tick(x, *mission.reference(0.0, H, ts), 0.0)  # the runner's warm_up
    records, prepared = [], False
    t = 0.03
    for k in range(ticks):
        poses = x.copy()
        if k in DROPPED:
            poses[3] = np.nan
        x_ref, u_ref = mission.reference(t, H, ts)
        res = mpc.tick_prepared(poses, t) if prepared else mpc.tick(poses, x_ref, u_ref, t)
        rec = dict(t=t, tick=k + 1, phase="form", active=np.isfinite(poses[:, 0]), measured=poses,
                   desired=x_ref[:, 0], u=res.u, status=res.status, ok=res.ok, solve_time=res.solve_time,
                   deadline_miss=False, prepared=res.prepared, mpc_time=res.solve_time)
        flog.tick(**rec)
        records.append(rec)
        x = dq.step(x, res.u, ts)
        t += ts
        prepared = res.ok
        if prepared:
            mpc.prepare(*mission.reference(t, H, ts))
    flog.event("phase", None, "done", t=t)
    flog.close()
    return records


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    path = tmp_path_factory.mktemp("flight") / "flight.jsonl"
    records = fly(load_mission(QUICK), path)
    return path, records


def swarm(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "commander.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def one_line_error(r: subprocess.CompletedProcess, *needles: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def test_replay_resolves_every_tick_and_reproduces_the_flight(flown):
    path, records = flown
    flight = read_log(path)
    assert len(flight.ticks) == TICKS and flight.bad_lines == 0
    assert [np.isnan(tk.poses[3]).all() for tk in flight.ticks] == [k in DROPPED for k in range(TICKS)]
    mission = find_mission(flight)  # through the header's source
    inputs = tick_inputs(flight, mission)
    run = replay_run(inputs, mission, "pdas")
    assert run.ok.all() and (run.times > 0).all()
    # prepared exactly where the flight was: not after the drop and the rejoin (new active sets)
    assert run.prepared.tolist() == [r["prepared"] for r in records]
    assert not run.prepared[[DROPPED[0], DROPPED[-1] + 1]].any() and run.prepared.sum() >= TICKS - 3
    assert run.built[DROPPED[0]] and not run.built[0]  # the 3-vehicle problem is built on the drop
    err = input_error(run, inputs)
    assert np.isfinite(err).all()
    assert err.max() < 1e-6, err
    # every row, the missing vehicle's zeros too
    moved = float(np.max(np.abs(run.u - np.stack([r["u"] for r in records]))))
    assert moved < 1e-6


def test_replay_table_and_json(flown):
    path, _ = flown
    flight = read_log(path)
    mission = find_mission(flight)
    out = replay(flight, mission, ("pdas", "hpipm"), repeats=2)
    pdas, hpipm = out["rows"]
    assert pdas["ticks"] == hpipm["ticks"] == TICKS
    assert len(pdas["repeat_medians"]) == 2 and pdas["ratio"] == pytest.approx(1.0)
    assert pdas["median"] <= pdas["p90"] <= pdas["p99"] <= pdas["max"]
    assert pdas["fails"] == 0 and pdas["du_max"] < 1e-6 and pdas["du_match"] == 1.0
    assert pdas["feedback_ticks"] > 0 and hpipm["feedback_ticks"] == 0  # only the condensed QP prepares
    # hpipm solves each tick in full, the flight the RTI split: the two differ in the transient
    assert hpipm["fails"] == 0 and hpipm["du_max"] is not None
    assert out["deadline"] == pytest.approx(mission.failsafe.deadline * mission.ts)
    text = table(out)
    assert "pdas" in text and "hpipm" in text and "slowest ticks" in text and "fallbacks" in text
    assert len(pdas["per_tick"]["time"]) == TICKS and pdas["fallbacks"] == sum(pdas["per_tick"]["fallback"])
    json.dumps(out)  # --json's


def test_replay_rti_modes_change_what_is_timed(flown):
    path, _ = flown
    flight = read_log(path)
    mission = find_mission(flight)
    inputs = tick_inputs(flight, mission)
    never = replay_run(inputs, mission, "pdas", rti="never")
    always = replay_run(inputs, mission, "pdas", rti="always")
    assert not never.prepared.any() and not never.prep_times
    assert always.prepared.sum() >= never.prepared.sum() and len(always.prep_times) == TICKS - 1
    # in full, the condensed QP and a CasADi plugin on the sparse QP agree, to their tolerances
    hpipm = replay_run(inputs, mission, "hpipm")
    assert hpipm.ok.all() and float(np.max(np.abs(hpipm.u - never.u))) < 1e-4
    assert float(np.max(np.abs(always.u - never.u))) > 1e-3  # the RTI split is another step in the transient


def test_cli_replays_a_gzipped_log(flown, tmp_path):
    path, _ = flown
    gz = tmp_path / "flight.jsonl.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    plain, packed = read_log(path), read_log(gz)
    assert len(packed.ticks) == len(plain.ticks)
    assert all(np.array_equal(a.poses, b.poses, equal_nan=True) for a, b in zip(plain.ticks, packed.ticks))
    r = swarm("bench", "--replay", str(gz), "--mission", str(QUICK), "--repeat", "1", "--no-progress")
    assert r.returncode == 0, r.stderr
    row = next(ln.split() for ln in r.stdout.splitlines() if ln.split()[:1] == ["pdas"])
    assert int(row[1]) == TICKS
    assert f"n = 4, {TICKS} ticks" in r.stdout


def test_unreadable_lines_are_skipped_and_counted(flown, tmp_path):
    path, _ = flown
    lines = path.read_text().splitlines(keepends=True)
    bad = tmp_path / "flight.jsonl"
    bad.write_text("".join(lines[:4]) + "{not json\n" + "".join(lines[4:-1]) + lines[-1][:15])
    flight = read_log(bad)
    assert flight.bad_lines == 2 and len(flight.ticks) == TICKS
    cut = tmp_path / "cut.jsonl.gz"  # a gzip copy broken off mid-stream: the ticks before it
    data = gzip.compress(path.read_bytes())
    cut.write_bytes(data[: len(data) // 2])
    short = read_log(cut)
    assert 0 < len(short.ticks) < TICKS


def test_mission_beside_the_log_when_the_source_is_gone(flown, tmp_path):
    path, _ = flown
    lines = path.read_text().splitlines(keepends=True)
    header = json.loads(lines[0])
    header["source"] = "/no/such/dir/mission_of_another_machine.yaml"
    log = tmp_path / "flight.jsonl"
    log.write_text(json.dumps(header) + "\n" + "".join(lines[1:]))
    with pytest.raises(MissionError, match="mission file not found"):
        find_mission(read_log(log))
    shutil.copy(QUICK, tmp_path / "mission.yaml")
    assert find_mission(read_log(log)).name == "quick_square4"


def test_read_log_errors_name_the_file(tmp_path):
    with pytest.raises(FlightLogError, match="no such log file"):
        read_log(tmp_path / "none.jsonl")
    (tmp_path / "header_only.jsonl").write_text(json.dumps({"type": "header", "ids": [1], "ts": 0.2,
                                                            "horizon": 15}) + "\n")
    with pytest.raises(FlightLogError, match="header_only.jsonl: log has no ticks"):
        read_log(tmp_path / "header_only.jsonl")


@pytest.mark.parametrize("case", ["missing", "yaml", "binary", "count", "solver"])
def test_bad_input_one_line_error(flown, tmp_path, case):
    path, _ = flown
    args = ["bench", "--replay", str(path), "--no-progress"]
    if case == "missing":
        args[2] = str(tmp_path / "none.jsonl")
        needles = ["none.jsonl", "no such log file"]
    elif case == "yaml":
        args[2] = str(QUICK)
        needles = ["quick_square4.yaml", "not a controller log"]
    elif case == "binary":
        junk = tmp_path / "junk.jsonl"
        junk.write_bytes(bytes(range(256)) * 4)
        args[2] = str(junk)
        needles = ["junk.jsonl", "not a controller log"]
    elif case == "count":
        args += ["--mission", str(ROOT / "missions" / "hexagon.yaml")]
        needles = ["hexagon.yaml", "6 vehicles", "the log 4"]
    else:
        args += ["--solver", "pdas", "nosuchsolver"]
        needles = ["nosuchsolver"]
    one_line_error(swarm(*args), *needles)
