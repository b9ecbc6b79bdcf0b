"""The condensed Net-MPC QP of real ticks, solved by pdas and by maintained QP solvers side by side.

    python benchmarks/qp_solvers.py extract [--out DIR]     # the corpus (npz, one file per tick)
    python benchmarks/qp_solvers.py run [--corpus DIR] [--repeats 3] [--solvers ...] [--sources ...]

``extract`` replays the real-PX4 hexagon flight (every tick, the mission beside the log) and
flies `swarm bench`'s closed loops (the climb from perturbed ground starts at n = 6, 50, 100,
and a crossing start, each vehicle on the ground under the opposite slot, at n = 6 and, as
``cross25`` / ``cross50`` / ``cross100``, above condensed.DENSE_MAX), and keeps
every tick's condensed QP as the default backend posed it (CondensedBackend.observer): the
sensitivities S and the graph (K is rebuilt from them exactly), g, the boxes, every row the boxes
let pass its bound, the warm start, and what pdas did in the flight's process (time, iterations,
settled or not, the sparse hpipm fallback's time).

``run`` solves each QP with every solver in one process, the solvers alternating per repeat,
and prints per source and solver: median / p99 time (median over repeats, with the spread of
the repeats' medians), the ratio to pdas, iterations, KKT residuals, objective gap to the best
solver, failures and iteration-cap hits. Every solver is warm- or hot-started from the same
information pdas has: the previous tick's shifted plan u0 and bound multipliers lam0.

Problem, U flattened:  min 1/2 U'KU + g'U + rho sum max(0, AU - b)  s.t.  lo <= U <= hi.
Solvers without an exact L1 penalty get slacks s >= 0: A U - s <= b, cost rho 1's.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from commander.netmpc import condensed as cd  # noqa: E402
from commander.netmpc import dense, pdas  # noqa: E402
from sim_stub import fit_response as fr  # noqa: E402

log = logging.getLogger("qp_solvers")

FLIGHT = str(fr.DATA / "hexagon-flight" / "flight.jsonl.gz")
CORPUS = "/tmp/qp_corpus"
_ROW_FIELDS = ("ia", "ca", "ib", "cb", "b", "tag")
# a QP is solved when (inf-norms) its KKT residuals are below these and its objective is within
# OBJ_TOL (relative) of the best solver's; rows count as violated above ROW_TOL (m)
KKT_TOL, OBJ_TOL, ROW_TOL = 1e-5, 1e-6, 1e-6


# ------------------------------------------------------------------------------ corpus
def _entry(qp: cd.CondensedQp, res: Any, t_solve: float) -> dict[str, np.ndarray]:
    """A QP as arrays (copies: S is a view of the backend's workspace)."""
    sysm = qp.system
    w2 = sysm._w2.toarray() if sp.issparse(sysm._w2) else np.asarray(sysm._w2)
    out = {"s": np.array(sysm.s), "w": 0.5 * w2, "r": np.float64(sysm.r), "g": qp.g.copy(),
           "lo": qp.lo.copy(), "hi": qp.hi.copy(), "kind": qp.kind.copy(), "rho": np.float64(qp.rho),
           "u0": qp.u0.copy(), "lam0": qp.lam0.copy() if qp.lam0 is not None else np.zeros(0),
           "pdas_time": np.float64(t_solve if res is not None else np.nan),
           "pdas_iterations": np.int64(res.iterations if res is not None else -1),
           "pdas_converged": np.bool_(res is not None and res.converged), "fallback_time": np.float64(np.nan)}
    for f in _ROW_FIELDS:
        out["rows_" + f] = getattr(qp.rows, f).copy()
    if sysm.extra is not None:
        rows, wt = sysm.extra
        for f in _ROW_FIELDS:
            out["extra_" + f] = getattr(rows, f).copy()
        out["extra_wt"] = wt.copy()
    return out


class Collector:
    """Observes every CondensedBackend built while active (and times the sparse fallback)."""

    def __init__(self) -> None:
        self.entries: list[dict[str, np.ndarray]] = []

    def __enter__(self) -> Collector:
        from commander.netmpc import qp as qpmod

        self._init, self._fb = cd.CondensedBackend.__init__, qpmod.QpBackend.solve
        init, fb, entries = self._init, self._fb, self.entries

        def patched_init(backend, *a, **kw):
            init(backend, *a, **kw)
            backend.observer = lambda qp, res, t: entries.append(_entry(qp, res, t))

        def timed_fallback(backend, *a, **kw):
            t0 = time.perf_counter()
            out = fb(backend, *a, **kw)
            if entries:
                entries[-1]["fallback_time"] = np.float64(time.perf_counter() - t0)
            return out

        cd.CondensedBackend.__init__ = patched_init
        qpmod.QpBackend.solve = timed_fallback
        return self

    def __exit__(self, *exc: Any) -> None:
        from commander.netmpc import qp as qpmod

        cd.CondensedBackend.__init__, qpmod.QpBackend.solve = self._init, self._fb


def _save(entries: list[dict[str, np.ndarray]], folder: Path, first: int = 0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for k, e in enumerate(entries[first:]):
        np.savez_compressed(folder / f"{k:04d}.npz", **e)
    log.info("%s: %d QPs, %d unsettled", folder, len(entries) - first,
             sum(not e["pdas_converged"] for e in entries[first:]))


def extract_replay(out: Path, flight: str) -> None:
    from commander.replay import find_mission, read_log, replay_run, tick_inputs

    lg = read_log(flight)
    mission = find_mission(lg)
    with Collector() as col:
        replay_run(tick_inputs(lg, mission), mission, "pdas")
    _save(col.entries, out / "replay6", first=1)  # (the first is the runner's warm-up on the ground)


def crossing_start(targets: np.ndarray) -> np.ndarray:
    """Each vehicle on the ground below the slot opposite its own (through the centre): every
    path crosses the others', so separation rows bind along the horizon."""
    from commander import dq

    p = targets[(np.arange(len(targets)) + len(targets) // 2) % len(targets)].copy()
    p[:, 2] = 0.0
    return dq.from_position_yaw(p, np.zeros(len(p)))


def extract_bench(out: Path, n: int, ticks: int, name: str, crossing: bool = False) -> None:
    from commander.bench import ClosedLoop

    with Collector() as col:
        loop = ClosedLoop(n, warmup=0)
        if crossing:
            loop.x = crossing_start(loop.targets)
        loop.fly(ticks)
    _save(col.entries, out / name)


@dataclass
class Qp:
    """A corpus QP, loaded: pdas' system rebuilt, K and A formed on demand."""

    name: str
    system: pdas.KroneckerSystem
    g: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    rows: pdas.Rows
    kind: np.ndarray
    rho: float
    u0: np.ndarray
    lam0: np.ndarray | None
    meta: dict[str, float]
    _k: Any = None
    _a: Any = None

    @property
    def n(self) -> int:
        return self.g.shape[0]

    def k(self) -> np.ndarray | sp.csr_matrix:
        if self._k is None:
            self._k = self.system.matrix(dense=self.n <= cd.FALLBACK_MAX)
        return self._k

    def a(self) -> sp.csr_matrix:
        if self._a is None:
            self._a = self.rows.matrix(self.n).tocsr()
        return self._a


def load(path: Path) -> Qp:
    z = np.load(path)
    s = z["s"]
    sbar = s.mean(axis=0)
    extra = None
    if "extra_wt" in z:
        extra = (pdas.Rows(*(z["extra_" + f] for f in _ROW_FIELDS)), z["extra_wt"])
    basis = pdas.KroneckerBasis(z["w"], float(z["r"]), np.linalg.eigh(sbar.T @ sbar))
    system = pdas.KroneckerSystem(s, basis, extra, tol=cd._CG_TOL, u_tol=cd._CG_U_TOL)
    lam0 = z["lam0"] if z["lam0"].size else None
    meta = {k: float(z[k]) for k in ("pdas_time", "pdas_iterations", "pdas_converged", "fallback_time")}
    return Qp(f"{path.parent.name}/{path.stem}", system, z["g"], z["lo"], z["hi"],
              pdas.Rows(*(z["rows_" + f] for f in _ROW_FIELDS)), z["kind"], float(z["rho"]), z["u0"], lam0,
              meta)


# ------------------------------------------------------------------------------ checks
@dataclass
class Outcome:
    u: np.ndarray  # (N,)
    mu: np.ndarray | None  # (R,) row multipliers in [0, rho] when the solver gives them
    iterations: int
    ok: bool  # the solver says solved
    capped: bool = False  # stopped by an iteration cap


def objective(qp: Qp, u: np.ndarray) -> float:
    k = qp.k()
    v = qp.a() @ u - qp.rows.b
    return float(0.5 * u @ (k @ u) + qp.g.ravel() @ u + qp.rho * np.maximum(v, 0).sum())


def kkt(qp: Qp, out: Outcome) -> dict[str, float]:
    """Residuals of the L1 problem's KKT conditions at (u, mu): stationarity (projected on the
    boxes), primal (box violation; the largest row value, the separation rows' apart) and
    complementarity of the rows' multipliers with their values. Without multipliers, mu is the
    best split for u: rho on violated rows, 0 on inactive ones, the least-squares fit on the
    rows at their bound."""
    u, a, b, rho = out.u, qp.a(), qp.rows.b, qp.rho
    v = a @ u - b if len(b) else np.zeros(0)
    lo, hi = qp.lo.ravel(), qp.hi.ravel()
    mu = np.clip(out.mu, 0.0, rho) if out.mu is not None else _best_mu(qp, u, v)
    r = qp.k() @ u + qp.g.ravel() + (a.T @ mu if len(b) else 0.0)
    scale = max(1.0, float(np.abs(qp.g).max()))
    at_hi, at_lo = u >= hi - 1e-7, u <= lo + 1e-7
    dual = np.where(at_hi, np.maximum(r, 0.0), np.where(at_lo, np.maximum(-r, 0.0), np.abs(r)))
    sep = qp.kind == 2
    comp = np.maximum(mu * np.maximum(-v, 0.0), (rho - mu) * np.maximum(v, 0.0)) if len(b) else np.zeros(1)
    return {"dual": float(dual.max()) / scale,
            "primal": float(max(np.maximum(u - hi, 0).max(), np.maximum(lo - u, 0).max())),
            "rows": float(max(v.max(), 0.0)) if len(b) else 0.0,
            "sep": float(max(v[sep].max(), 0.0)) if sep.any() else 0.0,
            "comp": float(comp.max()) / max(rho, 1.0)}


def _best_mu(qp: Qp, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    mu = np.where(v > 1e-7, qp.rho, 0.0)
    near = np.flatnonzero(np.abs(v) <= 1e-7)
    if near.size:
        a = qp.a()
        r = qp.k() @ u + qp.g.ravel() + a.T @ mu
        free = (u < qp.hi.ravel() - 1e-7) & (u > qp.lo.ravel() + 1e-7)
        an = a[near][:, free].toarray().T
        sol = np.linalg.lstsq(an, -r[free], rcond=None)[0]
        mu[near] = np.clip(sol, 0.0, qp.rho)
    return mu


# ------------------------------------------------------------------------------ solvers
def _screened(qp: Qp, margin: float = cd._SCREEN_MARGIN) -> tuple[pdas.Rows, Callable]:
    """pdas' working rows at the warm start and its screen, as CondensedBackend._feedback has them."""
    a, b = qp.a(), qp.rows.b
    seen = (a @ qp.u0.ravel() - b > -margin) if len(b) else np.zeros(0, bool)
    working = qp.rows.subset(np.flatnonzero(seen))

    def screen(u: np.ndarray) -> pdas.Rows | None:
        if not len(b):
            return None
        sel = (a @ u.ravel() - b > 1e-9) & ~seen
        if not sel.any():
            return None
        seen[sel] = True
        return qp.rows.subset(np.flatnonzero(sel))

    return working, screen


def _row_index(qp: Qp, rows: pdas.Rows) -> np.ndarray:
    """Positions of ``rows`` (pdas' final working rows) in qp.rows, by their coefficients."""
    mine = zip(qp.rows.ia, qp.rows.tag, qp.rows.b)
    key = {(int(i), int(t), float(bb)): j for j, (i, t, bb) in enumerate(mine)}
    return np.array([key.get((int(i), int(t), float(bb)), -1) for i, t, bb in zip(rows.ia, rows.tag, rows.b)],
                    int)


def run_pdas(qp: Qp, max_iter: int | None = None, max_tight: int | None = None) -> Outcome:
    small = qp.n <= cd.FALLBACK_MAX
    working, screen = _screened(qp)
    res = pdas.solve(qp.system, qp.g, qp.lo, qp.hi, working, qp.rho, lam0=qp.lam0, u0=qp.u0, screen=screen,
                     max_iter=max_iter or (6 if small else cd._ITER_LARGE),
                     max_tight=max_tight or (48 if small else cd._TIGHT_LARGE))
    mu = np.zeros(len(qp.rows.b))
    idx = _row_index(qp, res.rows)
    mu[idx[idx >= 0]] = res.mu[idx >= 0]
    return Outcome(res.u.ravel(), mu, res.iterations, res.converged, capped=not res.converged)


def _soft_form(qp: Qp) -> tuple[Any, np.ndarray, Any, np.ndarray, np.ndarray, np.ndarray]:
    """(P, c, G, h, x_lo, x_hi) of the slack form: x = [U; s], G x <= h is A U - s <= b."""
    nr = len(qp.rows.b)
    k = qp.k()
    ks = sp.csc_matrix(k) if not sp.issparse(k) else k.tocsc()
    p = sp.block_diag([ks, sp.csc_matrix((nr, nr))], format="csc")
    c = np.concatenate([qp.g.ravel(), np.full(nr, qp.rho)])
    gm = sp.hstack([qp.a(), -sp.identity(nr)], format="csc")
    return p, c, gm, qp.rows.b.copy(), np.concatenate([qp.lo.ravel(), np.zeros(nr)]), \
        np.concatenate([qp.hi.ravel(), np.full(nr, np.inf)])


def run_daqp(qp: Qp, start: str = "warm", rows_only: str = "all") -> Outcome:
    """DAQP with the rows as soft constraints (linear weight rho: the exact L1 penalty; the
    quadratic one off). ``start``: "cold"; "warm": the bounds with a nonzero lam0 and the rows
    active at u0 as the starting working set."""
    import daqp

    nu = qp.g.size
    k = qp.k()
    k = k.toarray() if sp.issparse(k) else k
    a = qp.a().toarray()
    nr = a.shape[0]
    bu = np.concatenate([qp.hi.ravel(), qp.rows.b])
    bl = np.concatenate([qp.lo.ravel(), np.full(nr, -1e30)])
    sense = np.concatenate([np.zeros(nu, np.int32), np.full(nr, 8, np.int32)])
    if start == "warm" and qp.lam0 is not None:
        sense[:nu][qp.lam0.ravel() != 0] |= 1
    m = daqp.Model()
    m.settings = {"iter_limit": 2000, "rho_soft": 1e12, "w_soft": qp.rho}
    m.setup(k, qp.g.ravel().copy(), a, bu, bl, sense,
            primal_start=qp.u0.ravel().copy() if start == "warm" else None)
    x, _, flag, info = m.solve()
    lam = np.asarray(info["lam"])
    return Outcome(np.asarray(x), np.abs(lam[nu:]) if lam.size > nu else None, int(info["iterations"]),
                   flag > 0, capped=flag == -4)


def _dense(qp: Qp, active: np.ndarray | None) -> Outcome:
    k = qp.k()
    r = dense.solve(k.toarray() if sp.issparse(k) else k, qp.g.ravel(), qp.lo.ravel(), qp.hi.ravel(), qp.a(),
                    qp.rows.b, qp.rho, active)
    return Outcome(r.u, r.mu, r.iterations, r.ok, capped=r.flag == -4)


def run_daqp_ldp(qp: Qp, start: str = "warm") -> Outcome:
    """commander.netmpc.dense (DAQP on the least-distance form made with LAPACK): "cold", or
    "warm" from the bounds with a nonzero lam0 and the rows at their bound at u0."""
    active = None
    if start == "warm":
        active = np.zeros(qp.g.size + len(qp.rows.b), bool)
        if qp.lam0 is not None:
            active[:qp.g.size] = qp.lam0.ravel() != 0
        if len(qp.rows.b):
            active[qp.g.size:] = qp.a() @ qp.u0.ravel() - qp.rows.b > -1e-6
    return _dense(qp, active)


def run_pdas_daqp(qp: Qp) -> Outcome:
    """pdas as is; an unsettled tick re-solved by dense.solve, hot-started from pdas' last sets."""
    small = qp.n <= cd.FALLBACK_MAX
    working, screen = _screened(qp)
    res = pdas.solve(qp.system, qp.g, qp.lo, qp.hi, working, qp.rho, lam0=qp.lam0, u0=qp.u0, screen=screen,
                     max_iter=6 if small else cd._ITER_LARGE, max_tight=48 if small else cd._TIGHT_LARGE)
    if res.converged:
        mu = np.zeros(len(qp.rows.b))
        idx = _row_index(qp, res.rows)
        mu[idx[idx >= 0]] = res.mu[idx >= 0]
        return Outcome(res.u.ravel(), mu, res.iterations, True)
    active = np.zeros(qp.g.size + len(qp.rows.b), bool)
    active[:qp.g.size] = res.lam.ravel() != 0
    idx = _row_index(qp, res.rows)
    active[qp.g.size + idx[(idx >= 0) & (res.mu > 0)]] = True
    out = _dense(qp, active)
    out.iterations += res.iterations
    return out


def run_piqp(qp: Qp) -> Outcome:
    import piqp

    p, c, gm, h, xl, xu = _soft_form(qp)
    dense = qp.n <= cd.FALLBACK_MAX
    s = piqp.DenseSolver() if dense else piqp.SparseSolver()
    s.settings.eps_abs, s.settings.eps_rel, s.settings.verbose = 1e-9, 1e-10, False
    if dense:
        s.setup(p.toarray(), c, None, None, gm.toarray(), np.full(len(h), -np.inf), h, xl, xu)
    else:
        s.setup(p, c, None, None, gm, np.full(len(h), -np.inf), h, xl, xu)
    status = s.solve()
    nu = qp.g.size
    return Outcome(np.asarray(s.result.x)[:nu], np.abs(np.asarray(s.result.z_u)), int(s.result.info.iter),
                   status == piqp.PIQP_SOLVED, capped=status == piqp.PIQP_MAX_ITER_REACHED)


def run_proxsuite(qp: Qp) -> Outcome:
    import proxsuite

    p, c, gm, h, xl, xu = _soft_form(qp)
    nx, nr = c.size, len(h)
    dense = qp.n <= cd.FALLBACK_MAX
    xu = np.where(np.isfinite(xu), xu, 1e20)
    if dense:
        q = proxsuite.proxqp.dense.QP(nx, 0, nr, True)
        q.settings.eps_abs, q.settings.verbose = 1e-9, False
        q.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
        q.init(p.toarray(), c, None, None, gm.toarray(), np.full(nr, -1e20), h, xl, xu)
        x0 = np.concatenate([qp.u0.ravel(), np.maximum(qp.a() @ qp.u0.ravel() - h, 0.0)])
        q.solve(x0, None, None)
    else:
        q = proxsuite.proxqp.sparse.QP(nx, 0, nr + nx)
        q.settings.eps_abs, q.settings.verbose = 1e-9, False
        cc = sp.vstack([gm, sp.identity(nx)], format="csc")
        q.init(p, c, None, None, cc, np.concatenate([np.full(nr, -1e20), xl]), np.concatenate([h, xu]))
        q.solve()
    ok = q.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
    nu = qp.g.size
    capped = q.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED
    return Outcome(np.asarray(q.results.x)[:nu], np.abs(np.asarray(q.results.z)[:nr]),
                   int(q.results.info.iter), ok, capped=capped)


def run_osqp(qp: Qp) -> Outcome:
    import osqp

    p, c, gm, h, xl, xu = _soft_form(qp)
    nx, nr = c.size, len(h)
    a = sp.vstack([gm, sp.identity(nx)], format="csc")
    lo = np.concatenate([np.full(nr, -np.inf), xl])
    up = np.concatenate([h, xu])
    s = osqp.OSQP()
    s.setup(sp.triu(p, format="csc"), c, a, lo, up, eps_abs=1e-6, eps_rel=1e-6, max_iter=20000,
            polishing=True, verbose=False)
    x0 = np.concatenate([qp.u0.ravel(), np.maximum(qp.a() @ qp.u0.ravel() - h, 0.0)])
    s.warm_start(x=x0)
    r = s.solve()
    nu = qp.g.size
    ok = r.info.status_val in (osqp.SolverStatus.OSQP_SOLVED, )
    return Outcome(np.asarray(r.x)[:nu], np.abs(np.asarray(r.y)[:nr]), int(r.info.iter), ok,
                   capped=r.info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED)


def run_hpipm(qp: Qp) -> Outcome:
    """hpipm through CasADi's conic interface on the slack form (no stage structure: one dense stage)."""
    import casadi as ca

    p, c, gm, h, xl, xu = _soft_form(qp)
    nx = c.size
    key = ("hpipm", nx, len(h), p.nnz, gm.nnz)
    solver = _CASADI.get(key)
    if solver is None:
        def pattern(m):
            m = m.tocsc()
            return ca.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist())
        solver = ca.conic("q", "hpipm", {"h": pattern(p), "a": pattern(gm)},
                          {"error_on_fail": False, "inf": 1e4, "hpipm": {"iter_max": 100, "mode": "balance"}})
        _CASADI.clear()
        _CASADI[key] = solver
    res = solver(h=ca.DM(p), g=c, a=ca.DM(gm), lbx=xl, ubx=np.minimum(xu, 1e4), lba=np.full(len(h), -1e4),
                 uba=h)
    st = solver.stats()
    nu = qp.g.size
    return Outcome(np.asarray(res["x"]).ravel()[:nu], np.abs(np.asarray(res["lam_a"]).ravel()),
                   int(st.get("iter_count", 0)), bool(st.get("success", False)))


_CASADI: dict[tuple, Any] = {}
_DENSE_ONLY = ("pdas+daqp", "daqp-ldp", "daqp-ldp-cold", "daqp", "daqp-cold", "hpipm")

SOLVERS: dict[str, Callable[[Qp], Outcome]] = {
    "pdas": run_pdas,
    "pdas-50": lambda qp: run_pdas(qp, max_iter=50, max_tight=10 ** 6),
    "pdas+daqp": run_pdas_daqp,
    "daqp-ldp": run_daqp_ldp,
    "daqp-ldp-cold": lambda qp: run_daqp_ldp(qp, start="cold"),
    "daqp": run_daqp,
    "daqp-cold": lambda qp: run_daqp(qp, start="cold"),
    "piqp": run_piqp,
    "proxsuite": run_proxsuite,
    "osqp": run_osqp,
    "hpipm": run_hpipm,
}


# ------------------------------------------------------------------------------ run
def _have(solver: str) -> bool:
    """Whether the solver's package is installed (piqp, proxsuite, osqp are not dependencies)."""
    import importlib.util

    module = {"piqp": "piqp", "proxsuite": "proxsuite", "osqp": "osqp", "hpipm": "casadi"}.get(solver, "daqp")
    if importlib.util.find_spec(module) is None:
        print(f"{solver}: not installed (pip install {module})")
        return False
    return True


def measure(qps: list[Qp], solvers: list[str], repeats: int) -> dict[str, dict[str, Any]]:
    """Per solver: times (repeats x QPs), and the last repeat's outcomes and residuals."""
    out: dict[str, dict[str, Any]] = {s: {"times": np.zeros((repeats, len(qps)))} for s in solvers}
    for r in range(repeats):
        for s in solvers if r % 2 == 0 else solvers[::-1]:
            fn = SOLVERS[s]
            outcomes = []
            for j, qp in enumerate(qps):
                qp.k(), qp.a()  # (formed once, outside the timing: see the "form" column)
                t0 = time.perf_counter()
                try:
                    o = fn(qp)
                except Exception as exc:  # a solver's failure is a result of this benchmark
                    log.debug("%s on %s: %s", s, qp.name, exc)
                    o = Outcome(qp.u0.ravel(), None, 0, False)
                out[s]["times"][r, j] = time.perf_counter() - t0
                outcomes.append(o)
            out[s]["outcomes"] = outcomes
    return out


def summarise(qps: list[Qp], res: dict[str, dict[str, Any]], base: str = "pdas") -> list[dict[str, Any]]:
    objs = {s: [objective(qp, o.u) for qp, o in zip(qps, r["outcomes"])] for s, r in res.items()}
    best = np.min(np.array(list(objs.values())), axis=0)
    rows = []
    base_med = np.median(res[base]["times"], axis=1) if base in res else None
    for s, r in res.items():
        t = r["times"]
        meds, p99s = np.median(t, axis=1), np.percentile(t, 99, axis=1)
        checks = [kkt(qp, o) for qp, o in zip(qps, r["outcomes"])]
        gap = np.array(objs[s]) - best
        rel = gap / np.maximum(1.0, np.abs(best))
        solved = [o.ok and c["dual"] <= KKT_TOL and c["comp"] <= KKT_TOL and c["primal"] <= 1e-9
                  and g <= OBJ_TOL for o, c, g in zip(r["outcomes"], checks, rel)]
        rows.append({
            "solver": s, "qps": len(qps), "median_ms": 1e3 * float(np.median(meds)),
            "spread_ms": (1e3 * float(meds.min()), 1e3 * float(meds.max())),
            "p99_ms": 1e3 * float(np.median(p99s)),
            "max_ms": 1e3 * float(np.median(t.max(axis=1))),
            "ratio": float(np.median(meds / base_med)) if base_med is not None else float("nan"),
            "iterations": float(np.median([o.iterations for o in r["outcomes"]])),
            "iter_max": int(max(o.iterations for o in r["outcomes"])),
            "dual": max(c["dual"] for c in checks), "comp": max(c["comp"] for c in checks),
            "sep": max(c["sep"] for c in checks), "gap": float(rel.max()),
            "fails": int(sum(not o.ok for o in r["outcomes"])),
            "capped": int(sum(o.capped for o in r["outcomes"])),
            "unsolved": int(sum(not x for x in solved))})
    return rows


def table(title: str, rows: list[dict[str, Any]]) -> str:
    head = (f"{title}\n| solver | QPs | median ms | spread ms | p99 ms | max ms | ratio to pdas "
            "| iters med/max | dual res | compl res | sep viol m | obj gap | fails | cap hits "
            "| not solved |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        lines.append(f"| {r['solver']} | {r['qps']} | {r['median_ms']:.3f} | {r['spread_ms'][0]:.3f}-"
                     f"{r['spread_ms'][1]:.3f} | {r['p99_ms']:.2f} | {r['max_ms']:.2f} | {r['ratio']:.2f} | "
                     f"{r['iterations']:.0f}/{r['iter_max']} | {r['dual']:.1e} | {r['comp']:.1e} | "
                     f"{r['sep']:.1e} | {r['gap']:.1e} | {r['fails']} | {r['capped']} | {r['unsolved']} |")
    return "\n".join(lines)


def in_situ(qps: list[Qp]) -> str:
    """What the flight's process measured at extraction: pdas and the hpipm fallback."""
    t = np.array([q.meta["pdas_time"] for q in qps]) * 1e3
    fb = np.array([q.meta["fallback_time"] for q in qps]) * 1e3
    fb = fb[np.isfinite(fb)]
    s = f"in situ (extraction run): pdas median {np.median(t):.3f} ms, p99 {np.percentile(t, 99):.2f} ms; " \
        f"unsettled {sum(q.meta['pdas_converged'] == 0 for q in qps)}"
    if fb.size:
        s += f"; hpipm fallback (sparse QP) median {np.median(fb):.1f} ms, max {fb.max():.1f} ms, " \
            f"{fb.size} ticks"
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("extract")
    ex.add_argument("--out", default=CORPUS)
    ex.add_argument("--flight", default=FLIGHT)
    ex.add_argument("--only", nargs="*", default=None, help="sources to extract (default all)")
    rn = sub.add_parser("run")
    rn.add_argument("--corpus", default=CORPUS)
    rn.add_argument("--repeats", type=int, default=3)
    rn.add_argument("--solvers", nargs="+", default=list(SOLVERS))
    rn.add_argument("--sources", nargs="+", default=None)
    rn.add_argument("--unsettled", action="store_true", help="only the QPs pdas did not settle in situ")
    rn.add_argument("--limit", type=int, default=None,
                    help="at most this many QPs per source (evenly spaced)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.cmd == "extract":
        out = Path(args.out)
        jobs = {"replay6": lambda: extract_replay(out, args.flight),
                "bench6": lambda: extract_bench(out, 6, 40, "bench6"),
                "cross6": lambda: extract_bench(out, 6, 40, "cross6", crossing=True),
                "bench50": lambda: extract_bench(out, 50, 25, "bench50"),
                "bench100": lambda: extract_bench(out, 100, 12, "bench100"),
                # scrambles above DENSE_MAX: the crossing start, the first ticks (every path
                # crosses the others', inputs saturated over the horizon)
                "cross25": lambda: extract_bench(out, 25, 12, "cross25", crossing=True),
                "cross50": lambda: extract_bench(out, 50, 10, "cross50", crossing=True),
                "cross100": lambda: extract_bench(out, 100, 8, "cross100", crossing=True)}
        for name, job in jobs.items():
            if args.only is None or name in args.only:
                job()
        return 0
    corpus = Path(args.corpus)
    sources = args.sources or sorted(p.name for p in corpus.iterdir() if p.is_dir())
    for src in sources:
        files = sorted((corpus / src).glob("*.npz"))
        qps = [load(f) for f in files]
        if args.unsettled:
            qps = [q for q in qps if not q.meta["pdas_converged"]]
        if args.limit and len(qps) > args.limit:
            qps = [qps[i] for i in np.linspace(0, len(qps) - 1, args.limit).astype(int)]
        if not qps:
            continue
        # dense K (DAQP, hpipm's one stage) only up to FALLBACK_MAX vehicles: at 50, K is 3000^2
        dense_ok = qps[0].n <= cd.FALLBACK_MAX
        solvers = [s for s in args.solvers if (dense_ok or s not in _DENSE_ONLY) and _have(s)]
        t0 = time.perf_counter()
        res = measure(qps, solvers, args.repeats)
        rows = sum(len(q.rows.b) for q in qps) / len(qps)
        print(table(f"\n{src}: n = {qps[0].n}, {len(qps)} QPs ({rows:.0f} rows each on average), "
                    f"{args.repeats} repeats, {time.perf_counter() - t0:.0f} s",
                    summarise(qps, res)))
        print(in_situ(qps))
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
