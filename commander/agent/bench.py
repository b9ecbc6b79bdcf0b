"""`swarm bench --distributed`: what one vehicle agent's tick costs as the swarm grows.

Two modes, the same AgentMpc local problem in both (distributed.LocalProblem, the compiled QP
data of local_data.py, hpipm):

- **Processes** (``--agents``, default 6 12 25 50): one OS process per agent, each with its own
  Zenoh session on loopback, flying its own vehicle on the paper's kinematics (no MAVLink, no
  stub: 50 full agents would be 100 processes and the stub on 2 cores) and trading real plans
  (exchange.py's wire format) with the agents it hears. An agent subscribes to the plan keys of
  its graph neighbours and of the ``hear`` vehicles whose slots are nearest its own, not to
  every vehicle's (``swarm/<mission>/plan/*``): what it receives is bounded by its neighbourhood,
  as the k-d tree bounds it in process. The agents tick on the common clock; their phases are
  spread over 0.45 Ts so that 50 processes on 2 cores do not all solve at the same instant
  (each still uses the others' plans of the tick before: Jacobi).
- **In process** (``--sim``, default 100 1000): commander/agent/simulated.py, simulated time,
  who hears whom from a k-d tree over the true positions.

Measured per agent and tick (wall clock, perf_counter):
- the local solve: AgentMpc's ``solve_times`` (reading the exchange, filling the slots,
  linearisation and assembly, hpipm, unpacking), what flights log as "local solve";
- the tick: the whole ``AgentMpc.tick`` (the local solve, publishing the plan, NetMpc's
  separation filter and input clamp);
- the plan latency: publish to receive (processes: wall clock of one machine).

Not in it: MAVLink, telemetry, the runner, the stub. Every vehicle flies a grid formation
(grid.py) from the slots perturbed on the ground, as ``swarm bench`` flies its rings.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import socket
import sys
import time
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from commander import dq
from commander.netmpc.bench_tick import ground_start, static_reference
from commander.netmpc.distributed import LocalKey, LocalSolver

from .exchange import PlanExchange
from .grid import grid_formation, scattered_start
from .local import AgentMpc
from .simulated import HEAR, SimSwarm, nearest_others

log = logging.getLogger(__name__)

AGENT_SIZES = (6, 12, 25, 50)
SIM_SIZES = (100, 1000)
MISSION = "bench"
_STAGGER = 0.45  # of Ts: the spread of the agents' tick phases in the process mode
_WARMUP = 2  # ticks of each repeat not measured (a local problem's first build)
_GAP = 8  # ticks between repeats (longer than the timeout: the last repeat's plans are stale)


def bench_config(n: int) -> Any:
    from commander.bench import bench_config as cfg

    return cfg(n, mode="distributed")


def hearing_sets(adjacency: np.ndarray, slots: np.ndarray, hear: int = HEAR) -> list[np.ndarray]:
    """Per vehicle (index) the vehicles it subscribes to: graph neighbours and the ``hear``
    nearest slots (k-d tree)."""
    n = slots.shape[0]
    near = nearest_others(cKDTree(slots), slots, min(hear, n - 1)) if n > 1 else np.zeros((n, 0), int)
    return [np.union1d(np.flatnonzero(adjacency[i]), near[i][near[i] >= 0]) for i in range(n)]


# ---------------------------------------------------------------- the process mode
class _BenchAgent(AgentMpc):
    """AgentMpc on a PlanExchange opened by the bench process (subscribed to the vehicles it hears)."""

    def __init__(self, *args: Any, exchange: PlanExchange, solvers: dict[LocalKey, LocalSolver],
                 compiled: bool = False, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._exchange = exchange  # type: ignore[assignment]
        self._lsolvers = solvers
        self.compiled_data = compiled

    def open(self) -> Any:
        return self._exchange


def _agent_process(n: int, i: int, ports: list[int], heard: list[int], links: list[int], ticks: int,
                   repeats: int, seed: int, compiled: bool, ready: Any, go: Any, results: Any) -> None:
    """One agent: its session (listening on its port, connected to ``links``' ports), its vehicle,
    ``repeats`` flights of ``ticks`` from the start."""
    try:
        import zenoh

        from .exchange import zenoh_config

        logging.basicConfig(level=logging.WARNING)
        # (the gaps between repeats silence every vehicle on purpose: not worth a warning each)
        logging.getLogger("commander.agent.exchange").setLevel(logging.ERROR)
        cfg = bench_config(n)
        adj, slots = grid_formation(n)
        ids = tuple(range(1, n + 1))
        me = ids[i]
        peers = [f"tcp/127.0.0.1:{ports[j]}" for j in links]
        session = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{ports[i]}"], peers))
        ex = PlanExchange(session, MISSION, me, timeout=1.0, heard=[ids[j] for j in heard])
        solvers: dict[LocalKey, LocalSolver] = {}
        xr, ur = static_reference(slots, cfg.horizon)
        xr, ur = xr[i:i + 1], ur[i:i + 1]
        start = ground_start(slots, seed)[i:i + 1]
        warm = _BenchAgent(cfg, adj, np.ones(n), ids, me, MISSION, exchange=ex, solvers=solvers,
                           compiled=compiled)
        key = warm._structure([ids[j] for j in heard])[0]
        lp = warm.local_problem(key)  # (built and its kernel loaded before the clock starts)
        lp.data.native  # noqa: B018
        ready.put(i)
        epoch = go.get()
        out: dict[str, Any] = {"solve": [], "tick": [], "cpu": [], "split": [],
                               "native": bool(lp.data.native)}
        phase = _STAGGER * cfg.ts * i / n
        for r in range(repeats):
            agent = _BenchAgent(cfg, adj, np.ones(n), ids, me, MISSION, exchange=ex, solvers=solvers,
                                compiled=compiled)
            agent._lproblems = dict(warm._lproblems)
            x = start.copy()
            t_rep = epoch + r * (ticks + _GAP) * cfg.ts
            _sleep_until(t_rep - cfg.ts + phase)
            agent.announce(x, xr, ur)
            solve, whole, cpu, split = [], [], [], []
            for k in range(ticks):
                _sleep_until(t_rep + k * cfg.ts + phase)
                c0 = time.thread_time()
                res = agent.tick(x, xr, ur, k * cfg.ts)
                cpu.append(time.thread_time() - c0)
                solve.append(agent.solve_times[-1])
                split.append(agent.solve_split[-1])
                whole.append(res.solve_time)
                x = dq.step(x, res.u, cfg.ts)
            out["solve"].append(solve[_WARMUP:])
            out["split"].append(split[_WARMUP:])
            out["tick"].append(whole[_WARMUP:])
            out["cpu"].append(cpu[_WARMUP:])
        out["latency"] = list(ex.latencies)
        out["error"] = float(np.linalg.norm(dq.translation(x[0]) - slots[i]))
        ex.close()
        session.close()
        results.put((i, out))
    except Exception as exc:  # (the parent reports it; never a hang)
        results.put((i, {"error_text": f"{type(exc).__name__}: {exc}"}))


def _sleep_until(t: float) -> None:
    while True:
        left = t - time.time()
        if left <= 0:
            return
        time.sleep(min(left, 0.05))


def free_tcp_ports(n: int) -> list[int]:
    """n TCP ports free on loopback now (bound together, so they differ)."""
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def warm_kernels(n: int, hear: int = HEAR) -> int:
    """Compile (or find cached) the kernels of an n grid's local problems before any agent starts,
    one agent of each degree (every vehicle is pinned: the key is its degree and slots); without
    it every agent process would run the compiler for the same keys at once. The keys' count."""
    from commander.netmpc.local_data import LocalData

    cfg = bench_config(n)
    adj, slots = grid_formation(n)
    ids = tuple(range(1, n + 1))
    sets = hearing_sets(adj, slots, hear)
    seen: dict[LocalKey, int] = {}
    for i in range(n):
        deg = int(np.count_nonzero(adj[i]))
        if any(len(k.weights) == deg for k in seen):
            continue
        a = AgentMpc(cfg, adj, np.ones(n), ids, ids[i], MISSION)
        seen.setdefault(a._structure([ids[j] for j in sets[i]])[0], i)
    for key, i in seen.items():
        model = AgentMpc(cfg, adj, np.ones(n), ids, ids[i], MISSION).model
        data = LocalData(LocalSolver(cfg, key, model).fn, compiled=True)
        if data._native is not None and not data._native.compiled:  # (waits for the compiler)
            log.warning("no compiled kernel for %s: the virtual machine runs it", key)
    return len(seen)


def run_processes(n: int, ticks: int, repeats: int, seed: int = 0, progress: bool = False,
                  compiled: bool = False) -> dict[str, Any]:
    """The process mode at n agents: per agent and tick the local solve, the tick and the latency.
    ``compiled``: the QP data by the compiled kernels (warm_kernels first)."""
    if compiled:
        warm_kernels(n)
    adj, slots = grid_formation(n)
    sets = hearing_sets(adj, slots)
    ctx = mp.get_context("spawn")
    ready, go, results = ctx.Queue(), [ctx.Queue() for _ in range(n)], ctx.Queue()
    ports = free_tcp_ports(n)
    # a link serves both ways: i connects to the lower-numbered agents it hears or that hear it
    links = [sorted({j for j in range(i) if j in sets[i] or i in sets[j]}) for i in range(n)]
    procs = [ctx.Process(target=_agent_process, daemon=True,
                         args=(n, i, ports, [int(j) for j in sets[i]], links[i], ticks, repeats, seed,
                               compiled, ready, go[i], results))
             for i in range(n)]
    t0 = time.time()
    for p in procs:
        p.start()
    got = 0
    while got < n:
        try:
            ready.get(timeout=300)
        except Exception:
            break
        got += 1
    cfg = bench_config(n)
    if got < n:
        for p in procs:
            p.kill()
        raise RuntimeError(f"only {got} of {n} agent processes became ready")
    epoch = math.ceil((time.time() + 2.0) / cfg.ts) * cfg.ts
    for q in go:
        q.put(epoch)
    if progress:
        print(f"n = {n}: {n} agent processes ready after {time.time() - t0:.1f} s", file=sys.stderr)
    outs: dict[int, dict[str, Any]] = {}
    deadline = epoch + (repeats * (ticks + _GAP) + 30) * cfg.ts + 60
    while len(outs) < n and time.time() < deadline:
        try:
            i, out = results.get(timeout=5)
        except Exception:
            continue
        outs[i] = out
    for p in procs:
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
    bad = {i: o["error_text"] for i, o in outs.items() if "error_text" in o}
    if bad or not outs:
        raise RuntimeError(f"agent processes failed: {bad or 'none gave results'}")
    if len(outs) < n:  # (a machine too loaded for the schedule: the row says how many finished)
        log.warning("n = %d: %d of %d agent processes finished in time", n, len(outs), n)
    row = _row(n, "processes", [o["solve"] for o in outs.values()], [o["tick"] for o in outs.values()],
                [x for o in outs.values() for x in o["latency"]], repeats,
                errors=[o["error"] for o in outs.values()], cpu=[o["cpu"] for o in outs.values()],
                native=all(o["native"] for o in outs.values()), split=[o["split"] for o in outs.values()])
    row["agents_reported"] = len(outs)
    return row


def run_in_process(n: int, ticks: int, repeats: int, seed: int = 0, compiled: bool = False) -> dict[str, Any]:
    """The in-process mode at n agents (simulated exchange, no delay)."""
    if compiled:
        warm_kernels(n)
    cfg = bench_config(n)
    adj, slots = grid_formation(n)
    solve: list[list[list[float]]] = [[] for _ in range(n)]
    whole: list[list[list[float]]] = [[] for _ in range(n)]
    cpu: list[list[list[float]]] = [[] for _ in range(n)]
    split: list[list[list[tuple[float, float]]]] = [[] for _ in range(n)]
    sim = None
    for _ in range(repeats):
        sim = SimSwarm(cfg, adj, np.ones(n), slots, ground_start(slots, seed), compiled=compiled)
        for i in range(n):
            solve[i].append([])
            whole[i].append([])
            cpu[i].append([])
            split[i].append([])
        for k in range(ticks):
            sim.step()
            if k < _WARMUP:
                continue
            for i, a in enumerate(sim.agents):
                solve[i][-1].append(a.solve_times[-1])
                whole[i][-1].append(float(sim.last_ticks[i]))
                cpu[i][-1].append(float(sim.last_cpu[i]))
                split[i][-1].append(a.solve_split[-1])
    assert sim is not None
    natives = [lp.data.native for a in sim.agents for lp in a._lproblems.values()]
    return _row(n, "in process", solve, whole, [], repeats, errors=list(
        np.linalg.norm(dq.translation(sim.x) - slots, axis=1)), cpu=cpu, native=all(natives), split=split)


def _row(n: int, mode: str, solve: list[list[list[float]]], tick: list[list[list[float]]],
         latency: list[float], repeats: int, errors: list[float], cpu: list[list[list[float]]] | None = None,
         native: bool = True, split: list[list[list[tuple[float, float]]]] | None = None) -> dict[str, Any]:
    """Per n: medians / p90 over every agent and tick, the per-repeat medians (the spread)."""
    s = np.concatenate([np.ravel(r) for a in solve for r in a if len(r)]) if solve else np.zeros(0)
    t = np.concatenate([np.ravel(r) for a in tick for r in a if len(r)]) if tick else np.zeros(0)
    per_rep = [float(np.median(np.concatenate([np.ravel(a[r]) for a in solve if len(a[r])])))
               for r in range(repeats)]
    row: dict[str, Any] = {
        "n": n, "mode": mode, "samples": int(s.size),
        "solve_median": float(np.median(s)), "solve_p90": float(np.percentile(s, 90)),
        "solve_repeat_medians": per_rep,
        "tick_median": float(np.median(t)), "tick_p90": float(np.percentile(t, 90)),
        "latency_median": float(np.median(latency)) if latency else None,
        "latency_p90": float(np.percentile(latency, 90)) if latency else None,
        "final_error_max": float(np.max(errors)), "compiled": native,
        "load": os.getloadavg()[0],
    }
    if cpu:
        c = np.concatenate([np.ravel(r) for a in cpu for r in a if len(r)])
        row["tick_cpu_median"] = float(np.median(c))
    if split:  # the local solve's QP data and conic (LocalProblem.times)
        d = np.concatenate([np.reshape(r, (-1, 2)) for a in split for r in a if len(r)])
        row["data_median"], row["qp_median"] = (float(v) for v in np.median(d, axis=0))
    return row


def fit(rows: list[dict[str, Any]], key: str = "solve_median") -> float | None:
    """Least-squares slope of log(per-agent cost) against log(n); None without two sizes."""
    pts = [(r["n"], r[key]) for r in rows if r.get(key)]
    if len({n for n, _ in pts}) < 2:
        return None
    return float(np.polyfit(np.log([p[0] for p in pts]), np.log([p[1] for p in pts]), 1)[0])


def run(agents: tuple[int, ...], sim: tuple[int, ...], ticks: int, sim_ticks: int, repeats: int,
        progress: bool = True, compiled: bool = False) -> dict[str, Any]:
    rows = []
    for n in agents:
        rows.append(run_processes(n, ticks, repeats, progress=progress, compiled=compiled))
        if progress:
            print(_line(rows[-1]), file=sys.stderr)
    for n in sim:
        rows.append(run_in_process(n, sim_ticks, repeats, compiled=compiled))
        if progress:
            print(_line(rows[-1]), file=sys.stderr)
    lat = [r for r in rows if r["latency_median"] is not None]
    return {"rows": rows, "solve_exponent": fit(rows), "tick_exponent": fit(rows, "tick_median"),
            "tick_cpu_exponent": fit(rows, "tick_cpu_median"),
            "solve_exponent_processes": fit([r for r in rows if r["mode"] == "processes"]),
            "latency_median": float(np.median([r["latency_median"] for r in lat])) if lat else None,
            "repeats": repeats}


def _line(r: dict[str, Any]) -> str:
    per = r["solve_repeat_medians"]
    lat = "-" if r["latency_median"] is None else f"{1e3 * r['latency_median']:.3f}"
    lat90 = "-" if r["latency_p90"] is None else f"{1e3 * r['latency_p90']:.3f}"
    cpu = f"{1e3 * r['tick_cpu_median']:.3f}" if r.get("tick_cpu_median") is not None else "-"
    return (f"{r['n']:>5} {r['mode']:>10} {r['samples']:>7} {1e3 * r['solve_median']:>9.3f} "
            f"{1e3 * min(per):>6.3f}-{1e3 * max(per):<6.3f} {1e3 * r['solve_p90']:>7.3f} "
            f"{1e3 * r['tick_median']:>8.3f} {1e3 * r['tick_p90']:>7.3f} {lat:>8} {lat90:>7} "
            f"{cpu:>8} {_ms(r.get('data_median')):>7} {_ms(r.get('qp_median')):>7} "
            f"{r['final_error_max']:>8.3f} {r['load']:>5.1f}")


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{1e3 * v:.3f}"


def table(out: dict[str, Any]) -> str:
    lines = [f"{'n':>5} {'mode':>10} {'samples':>7} {'solve ms':>9} {'(repeats)':>13} {'p90':>7} "
             f"{'tick ms':>8} {'p90':>7} {'lat ms':>8} {'p90':>7} {'cpu ms':>8} {'data ms':>7} {'qp ms':>7} "
             f"{'err m':>8} {'load':>5}"]
    lines += [_line(r) for r in out["rows"]]

    def e(v: float | None) -> str:
        return "?" if v is None else f"{v:.3f}"

    lines.append(f"per-agent local solve ~ n^{e(out['solve_exponent'])} (all rows), "
                 f"n^{e(out['solve_exponent_processes'])} (processes); tick ~ n^{e(out['tick_exponent'])}, "
                 f"its CPU time ~ n^{e(out.get('tick_cpu_exponent'))}")
    if out["latency_median"] is not None:
        lines.append(f"plan publish-to-receive latency: median {1e3 * out['latency_median']:.3f} ms "
                     "(median of the process rows' medians)")
    return "\n".join(lines)


def formation(n: int, max_ticks: int, seed: int = 1, progress: bool = True, tol: float = 0.1,
              faults: Any = None, compiled: bool = False) -> dict[str, Any]:
    """n vehicles in process from scattered starts to the grid: when every vehicle is within
    ``tol`` of its slot (simulated s), the final error, violations and the closest pair."""
    if compiled:
        warm_kernels(n)
    cfg = bench_config(n)
    adj, slots = grid_formation(n)
    t0 = time.perf_counter()
    sim = SimSwarm(cfg, adj, np.ones(n), slots, scattered_start(slots, seed=seed), faults=faults,
                   compiled=compiled)
    built = time.perf_counter() - t0
    formed, closest, violations, failed, solve = None, math.inf, 0, 0, []
    for k in range(max_ticks):
        st = sim.step()
        closest, violations, failed = min(closest, st.closest), violations + st.violations, failed + st.failed
        solve.append(st.solve_median)
        if progress and k % 10 == 0:
            print(f"t = {st.t:6.1f} s  error {st.error:7.3f} m  closest {st.closest:.3f} m  violations "
                  f"{violations}  wall {time.perf_counter() - t0:6.0f} s", file=sys.stderr)
        if formed is None and st.error < tol:
            formed = st.t
        if formed is not None and st.t >= formed + 2.0:  # (2 s of hold after forming)
            break
    return {"n": n, "formed_s": formed, "final_error_m": sim.error, "closest_m": closest,
            "violation_samples": violations, "failed_ticks": failed, "ticks": sim.k,
            "solve_median_ms": 1e3 * float(np.median(solve)), "wall_s": time.perf_counter() - t0,
            "build_s": built, "per_agent": sim.per_agent(), "load": os.getloadavg()[0]}


__all__ = ["AGENT_SIZES", "SIM_SIZES", "fit", "formation", "hearing_sets", "run",
           "run_in_process", "run_processes", "table"]
