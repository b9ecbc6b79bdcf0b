"""The condensed QP solved exactly by DAQP (dual active set, Arnstroem et al. 2022) on K formed.

    min_U  1/2 U^T K U + g^T U + rho sum_r max(0, a_r U - b_r)   s.t.  lo <= U <= hi

For the ticks whose pdas active set does not settle (a scramble: many separation rows at their
bound, where pdas cycles): up to condensed.DENSE_MAX vehicles K is small (n nb = 360 at 6)
and a dense Cholesky is ~1 ms. DAQP's own setup factors K and forms A R^-1 in plain C loops
(~25 ms at n nb = 360 here), so the transformation to its least-distance form is done here
with LAPACK / BLAS: K = L L^T, v = L^T U + L^-1 g turns the cost into 1/2 |v|^2 and every
constraint into a row of [L^-T; A L^-T], and DAQP gets H = I (diagonal: no factorisation).
The rows are soft with a linear weight rho (DAQP's w_soft; its quadratic soft weight is made
negligible): the exact L1 penalty of pdas, so the two agree on every solved QP
(benchmarks/qp_solvers.py, docs/solvers.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sl
import scipy.sparse as sp

# DAQP's sense flags (daqp.solve's docstring)
_ACTIVE, _LOWER, _SOFT = 1, 2, 8
_NO_BOUND = 1e30
# reciprocal quadratic weight of the soft rows' slack: large, so the penalty is rho |s| alone
# (smaller values let DAQP leave violated rows with no multiplier: not the L1 problem)
_RHO_SOFT = 1e12
ITER_LIMIT = 2000
# DAQP's exit flags 1 (optimal) and 2 (optimal, soft constraints violated)
_SOLVED = (1, 2)
# iterations without progress before DAQP gives up as cycling (its default 10): at 10 it gave up
# (exit flag -2) on 5 of the 40 scramble QPs of a loaded square_chain flight on the px4 stub;
# at 1000 it solves all 40 (the QPs kept from that flight: median 20 ms, p99 125 ms with the
# backend's cold start rule, condensed._dense)
_CYCLE_TOL = 1000


@dataclass(frozen=True)
class Factor:
    """K's factors for the least-distance form: K = L L^T and L^-T. They depend on K alone, so a
    real-time iteration forms them in its preparation phase, off the feedback's path."""

    chol: np.ndarray  # L, lower
    linv_t: np.ndarray  # L^-T


def factor(k: np.ndarray) -> Factor:
    chol = np.linalg.cholesky(k)
    return Factor(chol, sl.lapack.dtrtri(chol, lower=1)[0].T)


def _run(model: Any, iter_limit: int, deadline: float | None) -> tuple[np.ndarray, int, dict, int]:
    """DAQP's solve bounded by ``iter_limit`` iterations and the ``deadline`` (perf_counter;
    DAQP's own time limit, exit flag -7): a 12-vehicle crossing QP took 2228 iterations, 1.4 s.
    (x, exit flag, info, iterations)."""
    left = 0.0 if deadline is None else max(deadline - time.perf_counter(), 1e-4)  # (0: no limit)
    model.settings = {"iter_limit": iter_limit, "time_limit": left}
    v, _, flag, info = model.solve()
    return np.asarray(v), int(flag), info, int(info["iterations"])


@dataclass
class Warm:
    """A solved least-distance model, to solve again at other bounds. Its constraint matrix
    [L^-T; A_w L^-T] depends on K and the rows' coefficients alone, and the pose of a real-time
    iteration's feedback moves only the bounds: DAQP's update keeps the working set and its
    factorisation, so the feedback of a QP solved in the preparation at the predicted pose takes
    ~2 iterations and no setup (a setup with a hot start, ~1-2 ms, then 30-60 iterations)."""

    model: Any  # daqp.Model
    fac: Factor
    keys: np.ndarray  # (R_w,) ascending: the caller's keys of the rows it holds
    rows: np.ndarray  # (R_w, N) A_w L^-T
    active: np.ndarray  # (R_w,) bool: the rows with a multiplier at its solution


@dataclass
class DenseResult:
    u: np.ndarray  # (N,)
    lam: np.ndarray  # (N,) bound multipliers (> 0 at hi, < 0 at lo)
    mu: np.ndarray  # (R,) row multipliers in [0, rho]
    iterations: int
    ok: bool
    flag: int  # DAQP's exit flag
    warm: Warm | None = None  # the solved model (``solve`` with ``keys``)


def solve(k: np.ndarray | Factor, g: np.ndarray, lo: np.ndarray, hi: np.ndarray,
          a: sp.csr_matrix | np.ndarray, b: np.ndarray, rho: float, active: np.ndarray | None = None,
          lower: np.ndarray | None = None, working: np.ndarray | None = None,
          iter_limit: int = ITER_LIMIT, max_rounds: int = 8, keys: np.ndarray | None = None,
          deadline: float | None = None) -> DenseResult:
    """The QP above, U flattened (N,), rows a (R, N), K (or its ``factor``). ``active`` (N + R,)
    bool: the working set to start from (the bounds, then the rows: a hot start, e.g. pdas' last
    sets), ``lower`` (N,) bool: which of the active bounds are lower ones; DAQP corrects a wrong
    guess in its own iterations. ``working`` (R,) bool: the rows given to DAQP first (those near their bound;
    None: all); rows found violated at its solution join them and DAQP starts again from that
    solution's active set (at most ``max_rounds`` rounds: then not ok), K factored once.
    ``keys`` (R,) ascending: the rows' names, to keep the solved model (``DenseResult.warm``).
    ``deadline`` (perf_counter): DAQP stops there, not ok (_run)."""
    import daqp

    n, r = g.size, len(b)
    fac = k if isinstance(k, Factor) else factor(k)
    chol, linv_t = fac.chol, fac.linv_t  # K = L L^T; U = L^-T (v - w)
    w = sl.solve_triangular(chol, g, lower=True)  # L^-1 g
    bound_shift = linv_t @ w  # each constraint row's value at v = 0 is -shift
    ad = a.toarray() if sp.issparse(a) else np.asarray(a)
    sel = np.ones(r, bool) if working is None else working.copy()
    act = np.zeros(n + r, bool) if active is None else active.copy()
    low = np.zeros(n, bool) if lower is None else lower & act[:n]
    iterations, flag, u, y = 0, 0, np.zeros(n), np.zeros(n)
    for _ in range(max_rounds):
        idx = np.flatnonzero(sel)
        m = np.empty((n + idx.size, n))
        m[:n] = linv_t
        np.matmul(ad[idx], linv_t, out=m[n:])
        shift = np.concatenate([bound_shift, m[n:] @ w])
        bu = np.concatenate([hi, b[idx]]) + shift
        bl = np.concatenate([lo + bound_shift, np.full(idx.size, -_NO_BOUND)])
        sense = np.zeros(n + idx.size, np.int32)
        sense[n:] = _SOFT
        sense[np.flatnonzero(np.concatenate([act[:n], act[n:][idx]]))] |= _ACTIVE
        sense[:n][low] |= _LOWER
        model = daqp.Model()
        model.settings = {"rho_soft": _RHO_SOFT, "w_soft": rho, "eq_reduction": -1, "cycle_tol": _CYCLE_TOL}
        model.setup(np.eye(n), np.zeros(n), m, bu, bl, sense)
        v, flag, info, done = _run(model, iter_limit - iterations, deadline)
        iterations += done
        u = linv_t @ (v - w)
        y = np.asarray(info["lam"])  # (the LDP rows' multipliers are the QP's: DAQP undoes its scaling)
        if flag not in _SOLVED:
            break
        new = (ad @ u - b > 1e-9) & ~sel
        if not new.any():
            mu = np.zeros(r)
            mu[idx] = np.clip(y[n:], 0.0, rho)
            warm = None if keys is None else Warm(model, fac, keys[idx], m[n:], y[n:] != 0)
            return DenseResult(u, y[:n], mu, iterations, True, int(flag), warm)
        act[:] = False  # the next round starts from this solution's active set and the new rows
        act[:n], low = y[:n] != 0, y[:n] < 0
        act[n + idx] = y[n:] != 0
        act[n:][new] = True
        sel |= new
    return DenseResult(u, y[:n], np.zeros(r), iterations, False, int(flag))


def resolve(warm: Warm, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: sp.csr_matrix | np.ndarray,
            b: np.ndarray, keys: np.ndarray, rho: float, deadline: float | None = None) -> DenseResult | None:
    """``solve``'s QP with the gradient ``g`` and the rows' bounds ``b`` moved, from a model
    ``warm`` solved with the same K, boxes and row coefficients (rows named by ``keys``, as
    there): its bounds are updated and DAQP goes on from its working set. Rows it lacks join as
    in ``solve``'s rounds when violated at its solution. None when a row active there is gone
    (or DAQP does not finish by the ``deadline``)."""
    n, r = g.size, len(b)
    chol, linv_t = warm.fac.chol, warm.fac.linv_t
    pos = np.searchsorted(keys, warm.keys).clip(max=max(r - 1, 0))
    found = keys[pos] == warm.keys if r else np.zeros(len(warm.keys), bool)
    if (warm.active & ~found).any():
        return None
    w = sl.solve_triangular(chol, g, lower=True)
    bound_shift = linv_t @ w
    b_w = np.where(found, b[pos] if r else 0.0, _NO_BOUND)  # (a row out of reach now: never active)
    warm.model.update(bupper=np.concatenate([hi + bound_shift, b_w + warm.rows @ w]),
                      blower=np.concatenate([lo + bound_shift, np.full(b_w.size, -_NO_BOUND)]))
    v, flag, info, done = _run(warm.model, ITER_LIMIT, deadline)
    if flag not in _SOLVED:
        return None
    u = linv_t @ (v - w)
    y = np.asarray(info["lam"])
    held = np.zeros(r, bool)
    held[pos[found]] = True
    ad = a.toarray() if sp.issparse(a) else np.asarray(a)
    over = ad @ u - b > 1e-9
    if (over & held).any():  # (a soft row left violated: DAQP's slack bookkeeping does not always
        # survive an update of the bounds, seen 2 of 96 replayed scramble ticks worse than a fresh
        # solve; solve's own rounds then start from this solution's active set)
        new = over
        held &= ~over
    else:
        new = over & ~held
    if new.any():  # rounds as in solve, from this solution's active set
        act = np.zeros(n + r, bool)
        act[:n] = y[:n] != 0
        act[n + pos[found]] = y[n:][found] != 0
        act[n:][new] = True
        res = solve(warm.fac, g, lo, hi, ad, b, rho, act, y[:n] < 0, held | new, deadline=deadline)
        res.iterations += done
        return res
    mu = np.zeros(r)
    mu[pos[found]] = np.clip(y[n:][found], 0.0, rho)
    return DenseResult(u, y[:n], mu, done, True, flag)
