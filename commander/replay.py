"""`swarm bench --replay LOG`: every tick of a flight's controller log solved again, per solver.

A flight's tick times mix the solver with the machine it ran on (PX4 instances, telemetry
parsing, the solver process's scheduling). Replaying the logged inputs (the poses the solver
was fed, the active set, the references the mission gives for the tick's time) in order, on a
fresh NetMpc per solver so that warm starts chain as they did in flight, separates the two:
the solver's own time on the very problems the flight posed. Where the flight ran the RTI split
(a tick logged ``prepared``), the replay prepares that tick after the one before and times its
feedback phase apart from the preparation, as the runner does.
"""

from __future__ import annotations

import gzip
import json
import logging
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from commander.flightlog import FlightLogError
from commander.mission import Mission, MissionError, load_mission
from commander.netmpc import MpcConfig, NetMpc

log = logging.getLogger(__name__)

DEFAULT_SOLVERS = ("pdas",)
RTI_MODES = ("flown", "always", "never")  # which ticks are prepared the tick before: replay_run
# a replayed input "reproduces" the flight's within this (m/s, rad/s): the solver's tolerances
MATCH_TOL = 1e-3
_GZIP_MAGIC = b"\x1f\x8b"


@dataclass(frozen=True)
class LoggedTick:
    """One tick as flown: the solver's inputs and what the flight sent."""

    tick: int  # the flight's tick number
    t: float  # mission time the tick's references are for
    poses: np.ndarray  # (n, 8) the poses fed to the solver, NaN rows: vehicles not in the problem
    u: np.ndarray  # (n, 6) the inputs sent (zeros on a hold), NaN where unlogged
    prepared: bool  # the flight ran only the feedback phase, on the preparation of the tick before
    on_time: bool  # the flight's own solve answered ok within the deadline (its u is a solution)

    @property
    def active(self) -> np.ndarray:
        return np.isfinite(self.poses).all(axis=1)


@dataclass
class ReplayLog:
    """A controller log read for replay: its header and the ticks the flight's solver was given."""

    path: Path
    header: dict[str, Any]
    ticks: list[LoggedTick]
    bad_lines: int = 0  # unreadable lines skipped (garbage, a cut-off end)
    idle_ticks: int = 0  # ticks with no vehicle in the problem (the flight solved nothing)

    @property
    def n(self) -> int:
        return len(self.header["ids"])


# ------------------------------------------------------------------------------ reading
def _lines(path: Path) -> Iterator[str]:
    """The log's text lines, gzip or plain (told by the magic number, not the name); a gzip
    stream cut short ends the lines where it breaks (the last one is then dropped as cut)."""
    try:
        with open(path, "rb") as f:
            gz = f.read(2) == _GZIP_MAGIC
    except OSError as exc:
        raise FlightLogError(f"{path}: cannot read ({exc.strerror or exc})") from None
    opener = gzip.open if gz else open
    try:
        with opener(path, "rt", encoding="utf-8") as f:  # type: ignore[operator]
            yield from f
    except UnicodeDecodeError:
        raise FlightLogError(f"{path}: not a controller log (not UTF-8 text)") from None
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        log.warning("%s: compressed stream ends early (%s): the ticks before are replayed", path, exc)


def _matrix(rows: Any, n: int, width: int) -> np.ndarray:
    """A logged per-vehicle array (null rows for missing vehicles) as (n, width), NaN where missing."""
    out = np.full((n, width), np.nan)
    if rows is None:
        return out
    if not isinstance(rows, list) or len(rows) != n:
        raise ValueError(f"expected {n} rows")
    for i, row in enumerate(rows):
        if row is not None:
            out[i] = np.asarray(row, dtype=float).reshape(width)
    return out


def _tick(rec: dict[str, Any], n: int) -> LoggedTick:
    """A tick record's replay inputs; raises ValueError/TypeError/KeyError on a malformed one."""
    poses = _matrix(rec["measured"], n, 8)
    t = float(rec["t"])
    if not np.isfinite(t):
        raise ValueError("t is not finite")
    u = _matrix(rec.get("u"), n, 6)
    return LoggedTick(tick=int(rec.get("tick", 0)), t=t, poses=poses, u=u, prepared=bool(rec.get("prepared")),
                      on_time=bool(rec.get("ok")) and not rec.get("deadline_miss"))


def read_log(path: str | Path) -> ReplayLog:
    """A controller log (flight.jsonl, or gzipped): header and ticks. Lines that do not parse
    (a crash's cut-off last line, garbage) and malformed tick records are skipped and counted;
    a file without a header, or without ticks, is an error (FlightLogError naming the file)."""
    path = Path(path)
    if not path.is_file():
        raise FlightLogError(f"{path}: no such log file")
    header: dict[str, Any] | None = None
    ticks: list[LoggedTick] = []
    bad = idle = 0
    for i, line in enumerate(_lines(path)):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if header is None:
                raise FlightLogError(f"{path}: not a controller log (line {i + 1} is not JSON)") from None
            bad += 1
            continue
        if header is None:
            if not isinstance(rec, dict) or rec.get("type") != "header":
                raise FlightLogError(f"{path}: not a controller log (no header line)")
            header = _checked_header(path, rec)
            continue
        if not isinstance(rec, dict) or rec.get("type") != "tick":
            bad += not isinstance(rec, dict)
            continue
        try:
            tk = _tick(rec, len(header["ids"]))
        except (KeyError, TypeError, ValueError):
            bad += 1
            continue
        if tk.active.any():
            ticks.append(tk)
        else:
            idle += 1
    if header is None:
        raise FlightLogError(f"{path}: not a controller log (empty)")
    if not ticks:
        raise FlightLogError(f"{path}: log has no ticks to replay")
    if bad:
        log.warning("%s: skipped %d unreadable line(s)", path, bad)
    return ReplayLog(path, header, ticks, bad, idle)


def _checked_header(path: Path, rec: dict[str, Any]) -> dict[str, Any]:
    ids = rec.get("ids")
    if not isinstance(ids, list) or not ids:
        raise FlightLogError(f"{path}: not a controller log (header has no vehicle ids)")
    for key in ("ts", "horizon"):
        if not isinstance(rec.get(key), (int, float)):
            raise FlightLogError(f"{path}: not a controller log (header has no {key})")
    return rec


# ------------------------------------------------------------------------------ mission
def mission_candidates(log_path: Path, header: dict[str, Any]) -> list[Path]:
    """Where a log's mission may be, in order: its header's source (as given: relative to the
    working directory, then beside the log, by path and by name), then mission.yaml beside it
    (a recording copied with its mission, whose source path was on another machine)."""
    out: list[Path] = []
    src = header.get("source")
    if isinstance(src, str) and src and not src.startswith("<"):
        s = Path(src)
        out += [s, log_path.parent / s, log_path.parent / s.name]
    out.append(log_path.parent / "mission.yaml")
    seen: list[Path] = []
    for p in out:
        if p not in seen:
            seen.append(p)
    return seen


def find_mission(log: ReplayLog, explicit: str | None = None) -> Mission:
    """The mission to take references from: ``explicit`` (a path or scenario name), else the
    first of ``mission_candidates`` that exists; checked against the log (``check_mission``)."""
    if explicit is not None:
        mission = load_mission(explicit)
    else:
        found = next((p for p in mission_candidates(log.path, log.header) if p.is_file()), None)
        if found is None:
            src = log.header.get("source")
            raise MissionError(f"{log.path}: mission file not found (header source {src!r}, nor "
                               f"mission.yaml beside the log): give it with --mission")
        mission = load_mission(found)
    check_mission(mission, log)
    return mission


def check_mission(mission: Mission, log: ReplayLog) -> None:
    """The mission must be the one flown: same vehicles, Ts, horizon and graph (else its
    references would pose other problems than the flight's)."""
    h = log.header
    ids = list(h["ids"])
    where = f"{mission.source}"

    def fail(problem: str) -> MissionError:
        return MissionError(f"{where}: {problem} (log {log.path})")

    if mission.n != len(ids):
        raise fail(f"mission has {mission.n} vehicles, the log {len(ids)}")
    if list(mission.ids) != ids:
        raise fail(f"mission vehicles {list(mission.ids)} are not the log's {ids}")
    if abs(mission.ts - float(h["ts"])) > 1e-9 or mission.horizon != int(h["horizon"]):
        raise fail(f"mission Ts {mission.ts:g} s / horizon {mission.horizon} differ from the log's "
                   f"{float(h['ts']):g} s / {int(h['horizon'])}")
    for key, mine in (("adjacency", mission.graph.adjacency), ("pinned", mission.graph.pinned)):
        if key in h and not np.allclose(np.asarray(h[key], float), mine):
            raise fail(f"mission graph ({key}) differs from the log's")
    lim = mission.limits
    for key in ("d_max", "d_min", "yaw_rate_max"):
        if key in h and h[key] != getattr(lim, key):
            log.warning("%s: %s %s differs from the log's %s: replayed with the mission's", where, key,
                        getattr(lim, key), h[key])


# ------------------------------------------------------------------------------ solvers
def solver_overrides(name: str) -> dict[str, Any]:
    """MpcConfig fields for a solver name of `swarm bench --solver`: "ipopt" (the NLP
    backend), "pdas" (the default condensed QP) or a CasADi conic plugin on the sparse QP."""
    if name == "ipopt":
        return {"backend": "ipopt"}
    if name != "pdas":
        import casadi

        if not casadi.has_conic(name):
            raise ValueError(f"unknown solver {name!r}: pdas, ipopt or a CasADi conic plugin "
                             "(hpipm, osqp, ...)")
    return {"backend": "qp", "qp_solver": name}


def solver_config(mission: Mission, name: str) -> MpcConfig:
    """The flight's MPC (the mission's controller and limits) with the solver swapped."""
    return mission.mpc_config(**solver_overrides(name))


# ------------------------------------------------------------------------------ replay
@dataclass(frozen=True)
class TickInput:
    """A tick rebuilt for the solver: the logged tick and its references from the mission."""

    logged: LoggedTick
    x_ref: np.ndarray  # (n, H+1, 8)
    u_ref: np.ndarray  # (n, H, 6)


def tick_inputs(log: ReplayLog, mission: Mission) -> list[TickInput]:
    """Each tick's references at its logged time, as the runner asked them of the mission."""
    H, ts = int(log.header["horizon"]), float(log.header["ts"])
    return [TickInput(tk, *mission.reference(tk.t, H, ts)) for tk in log.ticks]


@dataclass
class Run:
    """One replay of every tick with one solver."""

    solver: str
    times: np.ndarray  # (T,) s, NetMpc's own wall time of each tick (the feedback phase if prepared)
    ok: np.ndarray  # (T,) bool
    prepared: np.ndarray  # (T,) bool, only the feedback phase ran
    built: np.ndarray  # (T,) bool, the tick built (and compiled) a problem or function first
    fallback: np.ndarray  # (T,) bool, the active set did not settle: DAQP or the sparse QP solved it
    u: np.ndarray  # (T, n, 6)
    status: list[str]
    iterations: np.ndarray  # (T,)
    prep_times: list[float] = field(default_factory=list)  # s, the preparations made
    build_time: float = 0.0  # s, the warm-up tick before the first (the runner's warm_up)


def _cache_size(mpc: NetMpc) -> int:
    """Problems and compiled functions NetMpc has built so far (a growth: a build in the tick)."""
    return sum(len(s.problems) + len(s.filters) for s in mpc._structures) + len(mpc._hold)


def _fallbacks(mpc: NetMpc) -> int:
    """Ticks the condensed problems handed to their fallback (DAQP or the sparse QP) so far."""
    return sum(getattr(p, "fallbacks", 0) for s in mpc._structures for p in s.problems.values())


def replay_run(inputs: Sequence[TickInput], mission: Mission, solver: str, rti: str = "flown",
               progress: Any = None) -> Run:
    """Every tick solved in order on a fresh NetMpc, as the runner drives its own: a warm-up
    tick first (the runner's, untimed: the build), then each tick. ``rti`` (RTI_MODES): "flown",
    a tick the flight ran prepared is prepared after the tick before (when that one was ok, as
    the runner does) and solved from its poses alone (``tick_prepared``); "always", every tick
    after an ok one (the runner's flight had every tick been on time); "never", all in full."""
    if rti not in RTI_MODES:
        raise ValueError(f"rti must be one of {RTI_MODES}, got {rti!r}")
    from commander.phase_sections import netmpc_phases

    mission_cfg = solver_config(mission, solver)
    mpc = NetMpc(mission_cfg, mission.graph.adjacency, mission.graph.pinned, mission.ids,
                 phases=netmpc_phases(mission, **solver_overrides(solver)))
    T, n = len(inputs), mpc.n
    run = Run(solver, np.zeros(T), np.zeros(T, bool), np.zeros(T, bool), np.zeros(T, bool), np.zeros(T, bool),
              np.zeros((T, n, 6)), [""] * T, np.zeros(T, int))
    first = inputs[0]
    x0, u0 = mission.reference(0.0, mission_cfg.horizon, mission_cfg.ts)
    t0 = time.perf_counter()
    mpc.tick(first.logged.poses, x0, u0, 0.0)  # the runner's warm_up: on the ground, before the first
    run.build_time = time.perf_counter() - t0
    prepared_next = False
    for k, inp in enumerate(inputs):
        size, fell = _cache_size(mpc), _fallbacks(mpc)
        if prepared_next:
            res = mpc.tick_prepared(inp.logged.poses, inp.logged.t)
        else:
            res = mpc.tick(inp.logged.poses, inp.x_ref, inp.u_ref, inp.logged.t)
        run.times[k], run.ok[k], run.prepared[k] = res.solve_time, res.ok, res.prepared
        run.built[k], run.fallback[k] = _cache_size(mpc) > size, _fallbacks(mpc) > fell
        run.u[k], run.status[k], run.iterations[k] = res.u, res.status, res.iterations
        nxt = inputs[k + 1] if k + 1 < T else None
        prepared_next = bool(res.ok and nxt is not None and (rti == "always" or rti == "flown"
                                                              and nxt.logged.prepared))
        if prepared_next and mpc.prepare(nxt.x_ref, nxt.u_ref, nxt.logged.t):  # type: ignore[union-attr]
            run.prep_times.append(mpc.prepare_time)
        if progress is not None:
            progress.update(1)
    return run


def input_error(run: Run, inputs: Sequence[TickInput]) -> np.ndarray:
    """(T,) max |u - u_logged| over the vehicles in the problem, on the ticks where both the
    flight's solve and the replay's were ok (NaN elsewhere): the flight's inputs are a solution
    of the same problem only where its solver answered on time."""
    err = np.full(len(inputs), np.nan)
    for k, inp in enumerate(inputs):
        lg = inp.logged
        if not (lg.on_time and run.ok[k]):
            continue
        rows = lg.active & np.isfinite(lg.u).all(axis=1)
        if rows.any():
            err[k] = float(np.max(np.abs(run.u[k][rows] - lg.u[rows])))
    return err


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else float("nan")


def run_stats(run: Run, inputs: Sequence[TickInput], deadline: float) -> dict[str, Any]:
    """One run's tick-time distribution (s), deadline overruns, failures and input error."""
    t = run.times
    err = input_error(run, inputs)
    cmp = err[np.isfinite(err)]
    return {"ticks": int(t.size), "median": float(np.median(t)), "p90": _pct(t, 90), "p99": _pct(t, 99),
            "max": float(t.max()), "over_deadline": int(np.sum(t > deadline)), "fails": int(np.sum(~run.ok)),
            "feedback_ticks": int(run.prepared.sum()), "built_ticks": int(run.built.sum()),
            "fallbacks": int(run.fallback.sum()),
            "prep_median": float(np.median(run.prep_times)) if run.prep_times else None,
            "build_s": run.build_time, "compared": int(cmp.size),
            "du_max": float(cmp.max()) if cmp.size else None,
            "du_match": float(np.mean(cmp <= MATCH_TOL)) if cmp.size else None}


def slowest(run: Run, inputs: Sequence[TickInput], count: int = 8) -> list[dict[str, Any]]:
    """The slowest ticks with what sets them apart: the first ticks, a full solve (not the
    feedback phase), a build, the fallback (DAQP or the sparse QP), a change of the active set, the flight's
    own tick."""
    order = np.argsort(run.times)[::-1][:count]
    out = []
    for k in order.tolist():
        lg = inputs[k].logged
        changed = k > 0 and not np.array_equal(lg.active, inputs[k - 1].logged.active)
        out.append({"index": k, "tick": lg.tick, "t": lg.t, "time": float(run.times[k]),
                    "phase": "feedback" if run.prepared[k] else "full", "built": bool(run.built[k]),
                    "fallback": bool(run.fallback[k]),
                    "active": int(lg.active.sum()), "active_changed": bool(changed),
                    "iterations": int(run.iterations[k]), "status": run.status[k],
                    "flight_prepared": lg.prepared, "flight_on_time": lg.on_time})
    return out


def replay(log: ReplayLog, mission: Mission, solvers: Sequence[str] = DEFAULT_SOLVERS, repeats: int = 1,
           rti: str = "flown", progress: Any = None) -> dict[str, Any]:
    """Every solver over every tick, ``repeats`` times, the solvers alternating (A B B A ...)
    as `swarm bench` runs them, so that the machine's drift is shared. Per solver: the median
    over repeats of each statistic (``run_stats``), the spread of the repeats' medians, the
    ratio of its median to the first solver's (per repeat, then the median), the slowest
    ticks of the run whose median is the median."""
    for s in solvers:
        solver_overrides(s)  # an unknown name fails before any solving
    inputs = tick_inputs(log, mission)
    deadline = mission.failsafe.deadline * mission.ts
    runs: dict[str, list[Run]] = {s: [] for s in solvers}
    for r in range(max(1, repeats)):
        for s in solvers if r % 2 == 0 else solvers[::-1]:
            runs[s].append(replay_run(inputs, mission, s, rti, progress))
    stats = {s: [run_stats(run, inputs, deadline) for run in runs[s]] for s in solvers}
    base = [st["median"] for st in stats[solvers[0]]]
    rows = []
    for s in solvers:
        st = stats[s]
        meds = [x["median"] for x in st]
        mid = int(np.argsort(meds)[len(meds) // 2])
        row: dict[str, Any] = {"solver": s}
        counts = ("ticks", "over_deadline", "fails", "feedback_ticks", "built_ticks", "fallbacks", "compared")
        for key in ("median", "p90", "p99", "max", "build_s", *counts):
            row[key] = _median([x[key] for x in st])
        for key in counts:
            row[key] = int(round(row[key]))
        row["prep_median"] = _median([x["prep_median"] for x in st if x["prep_median"] is not None])
        row["du_max"] = max((x["du_max"] for x in st if x["du_max"] is not None), default=None)
        row["du_match"] = min((x["du_match"] for x in st if x["du_match"] is not None), default=None)
        row["ratio"] = _median([a / b for a, b in zip(meds, base)])
        row["repeat_medians"], row["repeat_p99"] = meds, [x["p99"] for x in st]
        row["repeat_max"] = [x["max"] for x in st]
        row["slowest"] = slowest(runs[s][mid], inputs)
        med = runs[s][mid]  # its ticks, for a look at where the time goes (--json)
        row["per_tick"] = {"tick": [inp.logged.tick for inp in inputs], "time": med.times.tolist(),
                           "feedback": med.prepared.tolist(), "fallback": med.fallback.tolist(),
                           "iterations": med.iterations.tolist(),
                           "ok": med.ok.tolist()}
        rows.append(row)
    lg = log.ticks
    return {"log": str(log.path), "mission": mission.name, "mission_source": mission.source, "n": log.n,
            "ts": mission.ts, "deadline": deadline, "rti": rti, "repeats": max(1, repeats),
            "ticks": len(lg), "flight_prepared": int(sum(tk.prepared for tk in lg)),
            "flight_on_time": int(sum(tk.on_time for tk in lg)), "bad_lines": log.bad_lines,
            "idle_ticks": log.idle_ticks, "rows": rows}


def _median(xs: Sequence[float]) -> float | None:
    return float(np.median(xs)) if len(xs) else None


def _ms(x: float | None, width: int, digits: int = 2) -> str:
    return f"{'-':>{width}}" if x is None else f"{1e3 * x:>{width}.{digits}f}"


def table(out: dict[str, Any]) -> str:
    """`swarm bench`'s table style: one row per solver, then the slowest ticks of the first."""
    rti = {"flown": "RTI as flown (prepared ticks: their feedback phase)",
           "always": "RTI on every tick after an ok one (feedback phase)",
           "never": "every tick in full"}[out["rti"]]
    lines = [f"replay of {out['log']}: mission {out['mission']} ({out['mission_source']}), n = {out['n']}, "
             f"{out['ticks']} ticks ({out['flight_prepared']} prepared, {out['flight_on_time']} on time in "
             f"flight), deadline {1e3 * out['deadline']:.0f} ms, {rti}, {out['repeats']} repeat(s)"]
    if out["bad_lines"] or out["idle_ticks"]:
        lines.append(f"skipped: {out['bad_lines']} unreadable line(s), {out['idle_ticks']} tick(s) with no "
                     "vehicle in the problem")
    lines.append(f"{'solver':>8} {'ticks':>5} {'median ms':>9} {'spread ms':>13} {'p90 ms':>8} {'p99 ms':>8} "
                 f"{'max ms':>8} {'>deadline':>9} {'fails':>5} {'fallbacks':>9} {'ratio':>6} {'prep ms':>7} "
                 f"{'build s':>7} {'max|du|':>8} {'match':>6}")
    for r in out["rows"]:
        meds = r["repeat_medians"]
        spread = f"{1e3 * min(meds):.2f}-{1e3 * max(meds):.2f}"
        du = "-" if r["du_max"] is None else f"{r['du_max']:.1e}"
        match = "-" if r["du_match"] is None else f"{100 * r['du_match']:.0f}%"
        lines.append(f"{r['solver']:>8} {r['ticks']:>5} {_ms(r['median'], 9)} {spread:>13} "
                     f"{_ms(r['p90'], 8)} {_ms(r['p99'], 8)} {_ms(r['max'], 8)} {r['over_deadline']:>9} "
                     f"{r['fails']:>5} {r['fallbacks']:>9} {r['ratio']:>5.1f}x {_ms(r['prep_median'], 7)} "
                     f"{r['build_s']:>7.2f} {du:>8} {match:>6}")
    first = out["rows"][0]
    lines.append(f"(median over repeats; spread: the repeats' medians; ratio: median / {first['solver']}'s; "
                 f"max|du|: worst |u - u_logged| on the {first['compared']} ticks the flight solved on time; "
                 f"match: share within {MATCH_TOL:g})")
    for r in out["rows"]:
        lines.append(f"slowest ticks, {r['solver']}:")
        for s in r["slowest"][:5]:
            tags = [s["phase"]] + ["build"] * s["built"] + ["fallback"] * s["fallback"] \
                + ["active set changed"] * s["active_changed"]
            if s["index"] < 3:
                tags.append(f"tick {s['index'] + 1} of the replay")
            tags.append("flight " + ("on time" if s["flight_on_time"] else "late/failed"))
            lines.append(f"  tick {s['tick']:>4} t={s['t']:7.2f} s {1e3 * s['time']:8.2f} ms  "
                         f"{s['iterations']:>3} it  {s['status']}; {', '.join(tags)}")
    return "\n".join(lines)
