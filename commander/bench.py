"""`swarm bench`: per-tick Net-MPC timing in closed loop, the QP backend against ipopt; with
``--replay LOG``, every tick of a flight's controller log solved again (commander/replay.py).

Each configuration flies a hexagon-like formation (the paper's graph for n = 6, rings otherwise)
from perturbed starts on the ground, on the exact ``dq.step`` kinematics, so the climb with
saturated inputs (the transient) is part of the sample. Times are the wall time of
``NetMpc.tick``; the first ``warmup`` ticks (problem build) are excluded. All configurations
run in one process, those of one n alternating over repeated runs (``side_by_side``), so the
QP/ipopt ratio is measured side by side under the same machine load.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from typing import Any

import numpy as np
from tqdm import tqdm

from commander import dq
from commander.identify import AxisModel
from commander.mission import Mission, MissionError, load_mission
from commander.netmpc import MpcConfig, NetMpc
from commander.netmpc.bench_tick import ground_start, scenario, static_reference

log = logging.getLogger(__name__)

QP_SIZES = (6, 12, 25, 50, 100)
IPOPT_SIZES = (6, 12)


def bench_config(n: int, backend: str = "qp", **overrides: Any) -> MpcConfig:
    """The benchmark's MPC: paper H = 15, Ts = 0.2, with the missions' constraint set
    (communication range, 1 m separation, ground floor, geofence)."""
    half = 30.0 + max(2.0, n / 3.0)
    kw: dict[str, Any] = dict(horizon=15, ts=0.2, backend=backend, d_min=1.0, z_min=0.0,
                              geofence=((-half, -half, -0.5), (half, half, 30.0)))
    kw.update(overrides)
    return MpcConfig(**kw)


def response_models(name: str) -> tuple[AxisModel, AxisModel, AxisModel, AxisModel]:
    """The four ENU column models (east, north, up, yaw rate) of a RESPONSES name."""
    if name != "px4":
        raise ValueError(f"unknown response {name!r} (known: {', '.join(RESPONSES)})")
    from sim_stub.config import PX4_XY, PX4_YAW, PX4_Z  # (the fit of real PX4 v1.16 SIH, docs/stub.md)

    return PX4_XY, PX4_XY, PX4_Z, PX4_YAW


RESPONSES = ("px4",)


class ClosedLoop:
    """One configuration flying the benchmark scenario on the exact kinematics, a tick per ``step``."""

    def __init__(self, n: int, backend: str = "qp", warmup: int = 2, seed: int = 0, rti: bool = False,
                 response: str | None = None, **overrides: Any) -> None:
        """``response``: a RESPONSES name: the vehicles answer through those models (simulated
        exactly, the state known to the MPC as a perfect estimator's), which the MPC predicts."""
        self.n, self.backend, self.warmup, self.rti = n, backend, warmup, rti
        self.cfg = bench_config(n, backend, **overrides)
        adj, self.targets = scenario(n)
        models = None if response is None else [response_models(response)] * n
        self.mpc = NetMpc(self.cfg, adj, np.ones(n), response=models)
        self.resp = self.mpc.response
        self.resp_x = None if self.resp is None else self.resp.rest()
        self.xr, self.ur = static_reference(self.targets, self.cfg.horizon)
        self.x = ground_start(self.targets, seed)
        self.k = 0
        self.times: list[float] = []
        self.prep_times: list[float] = []  # rti: the preparation after each tick
        self.fails = 0

    def step(self) -> None:
        t = self.k * self.cfg.ts
        # rti: as the runner's solver process is asked (control.py), the poses alone on the
        # references of the last preparation
        if self.rti and self.k:
            res = self.mpc.tick_prepared(self.x, t, response_state=self.resp_x)
        else:
            res = self.mpc.tick(self.x, self.xr, self.ur, t, response_state=self.resp_x)
        if self.k >= self.warmup:
            self.times.append(res.solve_time)
            self.fails += not res.ok
        if self.resp is None:
            self.x = dq.step(self.x, res.u, self.cfg.ts)
        else:  # the pose moves by the actual twist's period mean
            still = np.zeros((self.n, 4))
            self.x = dq.step(self.x, self.resp.mean_twist(self.resp_x, res.u, still), self.cfg.ts)
            self.resp_x = self.resp.step(self.resp_x, res.u, still)
        if self.rti and self.mpc.prepare(self.xr, self.ur) and self.k >= self.warmup:
            # as a flight runs it (runner): the next tick is only the QP's feedback phase
            self.prep_times.append(self.mpc.prepare_time)
        self.k += 1

    def fly(self, ticks: int, budget_s: float | None = None, progress: Any = None) -> ClosedLoop:
        """``warmup + ticks`` ticks, or fewer when ``budget_s`` runs out (at least 5 measured)."""
        t_start = time.perf_counter()
        for k in range(self.warmup + ticks):
            self.step()
            if progress is not None:
                progress.update(1)
            if budget_s is not None and k >= self.warmup + 5 and time.perf_counter() - t_start > budget_s:
                break
        return self

    @property
    def final_error(self) -> float:
        return float(np.max(np.linalg.norm(dq.translation(self.x) - self.targets, axis=1)))

    @property
    def fallbacks(self) -> int:
        return sum(getattr(p, "fallbacks", 0) for p in self.mpc._problems.values())


class MissionLoop:
    """A mission file's closed loop (as ``swarm replicate`` flies it) behind ClosedLoop's interface."""

    def __init__(self, mission: Any, backend: str = "qp", warmup: int = 2) -> None:
        self.mission, self.backend, self.warmup = mission, backend, warmup
        self.cfg = mission.mpc_config(backend=backend)
        self.times: list[float] = []
        self.prep_times: list[float] = []  # replicate's loop prepares nothing
        self.fails, self.final_error, self.fallbacks = 0, float("nan"), 0

    def fly(self, ticks: int, budget_s: float | None = None, progress: Any = None) -> MissionLoop:
        from commander.replicate import simulate

        run = simulate(self.mission, self.backend, ticks=self.warmup + ticks, progress=False)
        self.times = list(run.solve_times[self.warmup:])
        self.fails = int(np.sum(~run.ok[self.warmup:]))
        p, pd = dq.translation(run.measured[-1]), dq.translation(run.desired[-1])
        self.final_error = float(np.max(np.linalg.norm(p - pd, axis=1)))
        self.fallbacks = run.fallbacks
        if progress is not None:
            progress.update(self.warmup + ticks)
        return self


def side_by_side(configs: list[tuple[int, str, dict[str, Any]]], ticks: int, repeats: int = 1,
                 budget_s: float | None = None, progress: Any = None) -> list[dict[str, Any]]:
    """Each configuration (n, backend, overrides) flown ``repeats`` times from the same start,
    the configurations alternating (A B B A A B ...): this VM's speed drifts by ~30 % over
    minutes, which one run after another would read as a ratio; alternating spreads the drift
    over all of them, and each still runs as it would in its own solver process. (Lockstep,
    one tick of each in turn, was tried: ipopt's cache footprint then costs the 1-2 ms QP tick
    ~0.4 ms, an effect of the benchmark, not of the solver.)

    Per configuration: median / p90 / max tick time (s) over all measured ticks, the median of
    each repeat, ticks measured, failed ticks, the worst final position error, fallbacks."""
    flown: list[list[ClosedLoop]] = [[] for _ in configs]
    for r in range(repeats):
        order = list(range(len(configs)))
        for i in order if r % 2 == 0 else order[::-1]:
            n, backend, overrides = configs[i]
            loop = (MissionLoop(overrides["mission"], backend) if "mission" in overrides
                    else ClosedLoop(n, backend, **overrides))
            flown[i].append(loop.fly(ticks, budget_s, progress))
    rows = []
    for (n, backend, overrides), loops in zip(configs, flown):
        t = np.concatenate([lp.times for lp in loops])
        cfg = loops[0].cfg
        mode = f"mission:{overrides['mission'].name}" if "mission" in overrides else cfg.mode
        mode += " rti" if overrides.get("rti") else ""
        mode += f" +{overrides['response']}" if overrides.get("response") else ""
        prep = [x for lp in loops for x in lp.prep_times]
        rows.append({"n": n, "backend": backend, "solver": cfg.qp_solver if backend == "qp" else "ipopt",
                     "prep_median": float(np.median(prep)) if prep else None,
                     "mode": mode, "ticks": int(t.size), "median": float(np.median(t)),
                     "p90": float(np.percentile(t, 90)), "max": float(t.max()),
                     "repeat_medians": [float(np.median(lp.times)) for lp in loops],
                     "fails": sum(lp.fails for lp in loops),
                     "final_err_m": max(lp.final_error for lp in loops),
                     "fallbacks": sum(lp.fallbacks for lp in loops)})
    return rows


def bench_tick(n: int, backend: str = "qp", ticks: int = 50, budget_s: float | None = None,
               progress: Any = None, **overrides: Any) -> dict[str, Any]:
    """Closed-loop timing of one configuration alone, one run (see ``side_by_side``)."""
    return side_by_side([(n, backend, overrides)], ticks, 1, budget_s, progress)[0]


def fit_exponent(rows: list[dict[str, Any]]) -> float | None:
    """Least-squares slope of log(median) against log(n) (cost ~ n^slope)."""
    pts = [(r["n"], r["median"]) for r in rows if r["median"] > 0]
    if len(pts) < 2:
        return None
    ln, lt = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(ln, lt, 1)[0])


def run(qp_sizes: tuple[int, ...], ipopt_sizes: tuple[int, ...], ticks: int, budget_s: float | None,
        progress: bool = True, solvers: tuple[str, ...] = (), modes: tuple[str, ...] = ("central",),
        central_max_n: int | None = None, baseline_max_n: int = 12, repeats: int = 3,
        missions: tuple[Mission, ...] = (), rti: bool = True, response: str | None = None) -> dict[str, Any]:
    """All configurations in one process, those of one n side by side (``side_by_side``): the
    QP per solver and mode, and ipopt where asked; then the ratios (per repeat) and the fits.
    Solvers other than the default "pdas" (CasADi plugins on the sparse QP) run up to
    ``baseline_max_n`` only. ``missions``: loaded missions (``load_mission``) flown as in
    ``swarm replicate``, the default QP against ipopt side by side. ``rti``: also the default QP
    as flights run it, ``prepare`` after each tick (mode "central rti": the tick column is then
    the feedback phase between telemetry and setpoint, "prep ms" the preparation after it).
    ``response`` (a RESPONSES name): every QP and ipopt row (not the rti one) again, predicting
    that response (mode e.g. "central +px4"); ipopt's ratios pair rows of the same response."""

    solvers = solvers or (MpcConfig().qp_solver,)
    groups: dict[int | str, list[tuple[int, str, dict[str, Any]]]] = {}
    for n in sorted(set(qp_sizes) | set(ipopt_sizes)):
        big = central_max_n is not None and n > central_max_n
        groups[n] = [(n, "qp", {"mode": m, "qp_solver": s}) for s in solvers for m in modes
                     if n in qp_sizes and not (m == "central" and big)
                     and not (s != "pdas" and n > baseline_max_n)]
        if rti and n in qp_sizes and "central" in modes and not big and "pdas" in solvers:
            groups[n].append((n, "qp", {"mode": "central", "qp_solver": "pdas", "rti": True}))
        if n in ipopt_sizes:
            groups[n].append((n, "ipopt", {}))
        if response:  # each row again, predicting the response and flying vehicles that answer through it
            groups[n] += [(n, b, {**o, "response": response}) for _, b, o in groups[n] if not o.get("rti")]
    for m in missions:
        groups[f"mission:{m.name}"] = [(m.n, b, {"mission": m}) for b in ("qp", "ipopt")]
    total = sum(len(g) for g in groups.values()) * (ticks + 2) * repeats
    rows: list[dict[str, Any]] = []
    with tqdm(total=total, desc="swarm bench", unit="tick", file=sys.stderr, disable=not progress) as bar:
        for n, group in groups.items():
            names = [(b if b == "ipopt" or "mission" in o else f"qp:{o['qp_solver']} {o['mode']}")
                     + (f" +{o['response']}" if o.get("response") else "") for _, b, o in group]
            bar.set_postfix_str(f"n={n}: " + ", ".join(names))
            rows += side_by_side(group, ticks, repeats, budget_s, bar)
    ratios, exps = {}, {}
    for s in solvers:
        split = ("central rti",) if rti and s == "pdas" else ()
        split += tuple(f"{m} +{response}" for m in modes) if response else ()
        for m in modes + split + tuple(str(k) for k in groups if isinstance(k, str)):
            qp = [r for r in rows if r["backend"] == "qp" and r["mode"] == m and r["solver"] == s]
            if not m.startswith("mission:"):
                exps[f"{s} {m}"] = fit_exponent(qp)
            for r in rows:  # ipopt beside the QP rows of the same n (the same mission, the same response)
                if r["backend"] == "ipopt" and _mission_of(r["mode"]) == _mission_of(m) and \
                        _response_of(r["mode"]) == _response_of(m):
                    q = next((x for x in qp if x["n"] == r["n"]), None)
                    if q:
                        per = [a / b for a, b in zip(r["repeat_medians"], q["repeat_medians"])]
                        ratios[f"{r['n']} {s} {m}"] = {"pooled": r["median"] / q["median"], "per_repeat": per}
    first = next(iter(exps.values()), None)
    return {"rows": rows, "ipopt_over_qp": ratios, "qp_exponent": first, "qp_exponent_by_mode": exps,
            "repeats": repeats}


def _mission_of(mode: str) -> str:
    return mode if mode.startswith("mission:") else ""


def _response_of(mode: str) -> str:
    """The response a row's vehicles fly ("" for none): its mode's " +NAME"."""
    return mode.partition(" +")[2]


def _table(out: dict[str, Any]) -> str:
    lines = [f"{'n':>4} {'backend':>12} {'mode':>16} {'ticks':>5} {'median ms':>10} {'p90 ms':>8} "
             f"{'max ms':>8} {'prep ms':>8} {'fails':>5} {'fallbacks':>9} {'final err m':>11}"]
    for r in out["rows"]:
        prep = f"{1e3 * r['prep_median']:.2f}" if r.get("prep_median") is not None else "-"
        lines.append(f"{r['n']:>4} {r['backend'] + ':' + r['solver']:>12} {r['mode']:>16} {r['ticks']:>5} "
                     f"{1e3 * r['median']:>10.2f} {1e3 * r['p90']:>8.2f} {1e3 * r['max']:>8.2f} {prep:>8} "
                     f"{r['fails']:>5} {r.get('fallbacks', 0):>9} {r['final_err_m']:>11.2e}")
    for key, v in out["ipopt_over_qp"].items():
        n, _, rest = key.partition(" ")
        per = v["per_repeat"]
        lines.append(f"n = {n}: ipopt / qp:{rest} median tick = {v['pooled']:.1f}x (same run; "
                     f"per repeat {min(per):.1f}-{max(per):.1f}x over {len(per)})")
    for key, e in out.get("qp_exponent_by_mode", {}).items():
        lines.append(f"qp:{key} cost ~ n^" + (f"{e:.2f}" if e is not None and math.isfinite(e) else "?"))
    return "\n".join(lines)


def replay_main(args: argparse.Namespace) -> int:
    """``--replay LOG``: the log's ticks re-solved per solver (commander.replay)."""
    from commander.flightlog import FlightLogError
    from commander.replay import DEFAULT_SOLVERS, find_mission, read_log, replay, table

    if args.mission is not None and len(args.mission) > 1:
        print(f"swarm bench: --replay takes one --mission, got {len(args.mission)}", file=sys.stderr)
        return 2
    try:
        flight = read_log(args.replay)
        mission = find_mission(flight, args.mission[0] if args.mission else None)
        solvers = tuple(args.solver or DEFAULT_SOLVERS)
        rti = "never" if args.no_rti else args.replay_rti
        with tqdm(total=len(flight.ticks) * len(solvers) * max(1, args.repeats), desc="swarm bench --replay",
                  unit="tick", file=sys.stderr, disable=args.no_progress) as bar:
            out = replay(flight, mission, solvers, args.repeats, rti=rti, progress=bar)
    except (FlightLogError, MissionError, ValueError, OSError) as exc:
        print(f"swarm bench: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2) if args.json else table(out))
    return 0


def distributed_main(args: argparse.Namespace) -> int:
    """``--distributed``: per-agent tick time of the vehicle agents (commander/agent/bench.py), or
    with ``--formation N`` N vehicles flying the grid in process from scattered starts."""
    from commander.agent import bench as agent_bench

    sizes = [*(args.agents or ()), *(args.sim or ()), *([args.formation] if args.formation else [])]
    if any(n < 2 for n in sizes) or args.ticks < 3 or args.repeats < 1:
        print("swarm bench --distributed: want at least 2 agents, 3 ticks and 1 repeat", file=sys.stderr)
        return 2
    if args.formation:
        out = agent_bench.formation(args.formation, args.max_ticks, progress=not args.no_progress,
                                    compiled=args.compiled)
        print(json.dumps(out, indent=2))
        return 0
    try:
        out = agent_bench.run(tuple(args.agents), tuple(args.sim), args.ticks, args.sim_ticks, args.repeats,
                              progress=not args.no_progress, compiled=args.compiled)
    except RuntimeError as exc:
        print(f"swarm bench --distributed: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(out, indent=2) if args.json else agent_bench.table(out))
    return 0


def main(args: argparse.Namespace) -> int:
    if args.distributed:
        return distributed_main(args)
    if args.replay:
        return replay_main(args)
    if args.flight:
        from commander.bench_flight import bench_flight, table

        rows = [bench_flight(n, args.flight_seconds, mode=args.mode[0]) for n in args.flight]
        print(json.dumps(rows, indent=2) if args.json else table(rows))
        return 0
    try:
        names = ["hexagon"] if args.mission is None else args.mission
        missions = tuple(load_mission(name) for name in names)
    except MissionError as exc:
        print(f"swarm bench: {exc}", file=sys.stderr)
        return 2
    out = run(tuple(args.n), tuple(args.ipopt_n), args.ticks, args.budget, progress=not args.no_progress,
              solvers=tuple(args.solver or ()), modes=tuple(args.mode), central_max_n=args.central_max_n,
              baseline_max_n=args.baseline_max_n, repeats=args.repeats, missions=missions,
              rti=not args.no_rti, response=args.response)
    print(json.dumps(out, indent=2) if args.json else _table(out))
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("bench", help="per-tick Net-MPC timing, QP vs ipopt (closed loop, transients)",
                       description=__doc__)
    p.add_argument("--ticks", type=int, default=50, help="measured ticks per run (after 2 warm-up)")
    p.add_argument("--repeats", "--repeat", type=int, default=3,
                   help="runs per configuration, alternating with the others of the same n (default 3)")
    p.add_argument("--n", type=int, nargs="+", default=list(QP_SIZES), help="QP swarm sizes")
    p.add_argument("--ipopt-n", type=int, nargs="*", default=list(IPOPT_SIZES), help="ipopt swarm sizes")
    p.add_argument("--solver", nargs="+", default=None,
                   help="QP solvers, side by side: pdas (default) and/or CasADi conic plugins (hpipm, ...)")
    p.add_argument("--mission", nargs="*", default=None, metavar="NAME",
                   help="mission files / scenario names flown as in `swarm replicate`, QP against ipopt "
                        "(default: hexagon, the paper's scenario 1; none: --mission); with --replay: "
                        "the log's mission (default: the log header's source, or mission.yaml beside it)")
    p.add_argument("--baseline-max-n", type=int, default=12,
                   help="run solvers other than pdas only up to this n (default 12)")
    p.add_argument("--mode", nargs="+", choices=("central", "distributed"), default=["central"],
                   help="Net-MPC mode(s) of the QP rows, side by side per n (default central)")
    p.add_argument("--central-max-n", type=int, default=None,
                   help="skip central QP rows above this n (they take seconds per tick)")
    p.add_argument("--budget", type=float, default=None,
                   help="seconds per configuration; stops early (the ticks column says how many ran)")
    p.add_argument("--replay", metavar="LOG", default=None,
                   help="instead: re-solve every tick of a controller log (flight.jsonl[.gz]) with each "
                        "--solver (pdas, ipopt, CasADi conic plugins), --repeats times")
    p.add_argument("--replay-rti", choices=("flown", "always", "never"), default="flown",
                   help="with --replay: which ticks run only the RTI feedback phase on a preparation made "
                        "the tick before: those the flight ran so (default), every one after an ok tick "
                        "(as if the flight had been on time), none (as --no-rti)")
    p.add_argument("--flight", type=int, nargs="+", metavar="N", default=None,
                   help="instead: closed loop with N stub vehicles over UDP (latency, misses, CPU)")
    p.add_argument("--flight-seconds", type=float, default=60.0, help="mission phase length of --flight")
    p.add_argument("--no-rti", action="store_true",
                   help="no 'central rti' rows (the default QP with prepare after each tick, as flown); "
                        "with --replay: every tick solved in full, not as flown")
    p.add_argument("--response", choices=RESPONSES, default=None,
                   help="also every QP and ipopt row predicting this velocity response (mode e.g. 'central "
                        "+px4'), flying vehicles that answer through it")
    p.add_argument("--distributed", action="store_true",
                   help="instead: per-agent tick time of the vehicle agents, as processes over Zenoh "
                        "(--agents) and in process (--sim); docs/distributed.md")
    p.add_argument("--agents", type=int, nargs="*", default=[6, 12, 25, 50],
                   help="with --distributed: agent process counts (default 6 12 25 50)")
    p.add_argument("--sim", type=int, nargs="*", default=[100, 1000],
                   help="with --distributed: in-process swarm sizes (default 100 1000)")
    p.add_argument("--sim-ticks", type=int, default=12,
                   help="with --distributed: in-process ticks a repeat (default 12)")
    p.add_argument("--formation", type=int, default=None, metavar="N",
                   help="with --distributed: instead N vehicles in process flying the grid from scattered "
                        "starts (time to form, final error, violations)")
    p.add_argument("--max-ticks", type=int, default=600, help="with --formation: at most this many ticks")
    p.add_argument("--compiled", action="store_true",
                   help="with --distributed: the local QP data by compiled kernels (about a minute of "
                        "compiling per new local structure, then cached)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)
