"""`swarm bench`: per-tick Net-MPC timing in closed loop, the QP backend against ipopt (issue 6).

Each configuration flies a hexagon-like formation (the paper's graph for n = 6, rings otherwise)
from perturbed starts on the ground, on the exact ``dq.step`` kinematics, so the climb with
saturated inputs (the transient) is part of the sample. Times are the wall time of
``NetMpc.tick``; the first ``warmup`` ticks (problem build) are excluded. All configurations
run in one process, so the QP/ipopt ratio is measured side by side on the same machine load.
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


def bench_tick(n: int, backend: str = "qp", ticks: int = 50, warmup: int = 2, seed: int = 0,
               budget_s: float | None = None, progress: Any = None, **overrides: Any) -> dict[str, Any]:
    """Closed-loop timing of one configuration; the hook other benchmarks extend.

    Returns median / p90 / max tick time (s), the ticks measured (fewer than ``ticks`` when
    ``budget_s`` ran out), failed ticks, the final max position error and the config used.
    """
    cfg = bench_config(n, backend, **overrides)
    adj, targets = scenario(n)
    mpc = NetMpc(cfg, adj, np.ones(n))
    xr, ur = static_reference(targets, cfg.horizon)
    x = ground_start(targets, seed)
    times: list[float] = []
    fails = 0
    t_start = time.perf_counter()
    for k in range(warmup + ticks):
        res = mpc.tick(x, xr, ur, k * cfg.ts)
        if k >= warmup:
            times.append(res.solve_time)
            fails += not res.ok
        x = dq.step(x, res.u, cfg.ts)
        if progress is not None:
            progress.update(1)
        if budget_s is not None and k >= warmup + 5 and time.perf_counter() - t_start > budget_s:
            break
    t = np.array(times)
    err = float(np.max(np.linalg.norm(dq.translation(x) - targets, axis=1)))
    fallbacks = sum(getattr(p, "fallbacks", 0) for p in mpc._problems.values())
    return {"n": n, "backend": backend, "solver": cfg.qp_solver if backend == "qp" else "ipopt",
            "mode": cfg.mode, "ticks": int(t.size), "median": float(np.median(t)),
            "p90": float(np.percentile(t, 90)), "max": float(t.max()), "fails": fails, "final_err_m": err,
            "fallbacks": fallbacks}


def fit_exponent(rows: list[dict[str, Any]]) -> float | None:
    """Least-squares slope of log(median) against log(n) (cost ~ n^slope)."""
    pts = [(r["n"], r["median"]) for r in rows if r["median"] > 0]
    if len(pts) < 2:
        return None
    ln, lt = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(ln, lt, 1)[0])


def run(qp_sizes: tuple[int, ...], ipopt_sizes: tuple[int, ...], ticks: int, budget_s: float | None,
        progress: bool = True, solvers: tuple[str, ...] = (), modes: tuple[str, ...] = ("central",),
        central_max_n: int | None = None, baseline_max_n: int = 12) -> dict[str, Any]:
    """All configurations in one process: QP sizes per solver and mode (interleaved per n, so
    all see the same machine load), then ipopt, then ratios and the fits. Solvers other than
    the default "pdas" (CasADi plugins on the sparse QP) run up to ``baseline_max_n`` only."""
    solvers = solvers or (MpcConfig().qp_solver,)
    plan = [(n, m, s) for n in qp_sizes for s in solvers for m in modes
            if not (m == "central" and central_max_n is not None and n > central_max_n)
            and not (s != "pdas" and n > baseline_max_n)]
    total = (len(plan) + len(ipopt_sizes)) * (ticks + 2)
    rows: list[dict[str, Any]] = []
    with tqdm(total=total, desc="swarm bench", unit="tick", file=sys.stderr, disable=not progress) as bar:
        for n, m, s in plan:
            bar.set_postfix_str(f"qp:{s} {m} n={n}")
            rows.append(bench_tick(n, "qp", ticks, budget_s=budget_s, progress=bar, mode=m, qp_solver=s))
        for n in ipopt_sizes:
            bar.set_postfix_str(f"ipopt n={n}")
            rows.append(bench_tick(n, "ipopt", ticks, budget_s=budget_s, progress=bar))
    ratios, exps = {}, {}
    for s in solvers:
        for m in modes:
            qp = [r for r in rows if r["backend"] == "qp" and r["mode"] == m and r["solver"] == s]
            exps[f"{s} {m}"] = fit_exponent(qp)
            for r in rows:
                if r["backend"] == "ipopt":
                    q = next((x for x in qp if x["n"] == r["n"]), None)
                    if q:
                        ratios[f"{r['n']} {s} {m}"] = r["median"] / q["median"]
    first = next(iter(exps.values()), None)
    return {"rows": rows, "ipopt_over_qp": ratios, "qp_exponent": first, "qp_exponent_by_mode": exps}


def _table(out: dict[str, Any]) -> str:
    lines = [f"{'n':>4} {'backend':>12} {'mode':>12} {'ticks':>5} {'median ms':>10} {'p90 ms':>8} "
             f"{'max ms':>8} {'fails':>5} {'fallbacks':>9} {'final err m':>11}"]
    for r in out["rows"]:
        lines.append(f"{r['n']:>4} {r['backend'] + ':' + r['solver']:>12} {r['mode']:>12} {r['ticks']:>5} "
                     f"{1e3 * r['median']:>10.2f} {1e3 * r['p90']:>8.2f} {1e3 * r['max']:>8.2f} "
                     f"{r['fails']:>5} {r.get('fallbacks', 0):>9} {r['final_err_m']:>11.2e}")
    for key, v in out["ipopt_over_qp"].items():
        n, _, rest = key.partition(" ")
        lines.append(f"n = {n}: ipopt / qp:{rest} median tick = {v:.1f}x (same run)")
    for key, e in out.get("qp_exponent_by_mode", {}).items():
        lines.append(f"qp:{key} cost ~ n^" + (f"{e:.2f}" if e is not None and math.isfinite(e) else "?"))
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.flight:
        from commander.bench_flight import bench_flight, table

        rows = [bench_flight(n, args.flight_seconds, mode=args.mode[0]) for n in args.flight]
        print(json.dumps(rows, indent=2) if args.json else table(rows))
        return 0
    out = run(tuple(args.n), tuple(args.ipopt_n), args.ticks, args.budget, progress=not args.no_progress,
              solvers=tuple(args.solver or ()), modes=tuple(args.mode), central_max_n=args.central_max_n,
              baseline_max_n=args.baseline_max_n)
    print(json.dumps(out, indent=2) if args.json else _table(out))
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("bench", help="per-tick Net-MPC timing, QP vs ipopt (closed loop, transients)",
                       description=__doc__)
    p.add_argument("--ticks", type=int, default=50, help="measured ticks per configuration (after 2 warm-up)")
    p.add_argument("--n", type=int, nargs="+", default=list(QP_SIZES), help="QP swarm sizes")
    p.add_argument("--ipopt-n", type=int, nargs="*", default=list(IPOPT_SIZES), help="ipopt swarm sizes")
    p.add_argument("--solver", nargs="+", default=None,
                   help="QP solvers, side by side: pdas (default) and/or CasADi conic plugins (hpipm, ...)")
    p.add_argument("--baseline-max-n", type=int, default=12,
                   help="run solvers other than pdas only up to this n (default 12)")
    p.add_argument("--mode", nargs="+", choices=("central", "distributed"), default=["central"],
                   help="Net-MPC mode(s) of the QP rows, side by side per n (default central)")
    p.add_argument("--central-max-n", type=int, default=None,
                   help="skip central QP rows above this n (they take seconds per tick)")
    p.add_argument("--budget", type=float, default=None,
                   help="seconds per configuration; stops early (the ticks column says how many ran)")
    p.add_argument("--flight", type=int, nargs="+", metavar="N", default=None,
                   help="instead: closed loop with N stub vehicles over UDP (latency, misses, CPU)")
    p.add_argument("--flight-seconds", type=float, default=60.0, help="mission phase length of --flight")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)
