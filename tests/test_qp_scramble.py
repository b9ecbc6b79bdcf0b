"""Scramble QPs (many separation rows at their bound, where pdas' active set cycles) solved
exactly by dense.solve (DAQP): KKT residuals at a stated tolerance and no separation row
violated; the backend hands such ticks to it. The QPs are real ticks: a crossing start of the
hexagon flown here on the exact kinematics, and one tick of the real-PX4 hexagon flight
(tests/data/qp_px4_scramble.npz: its worst hpipm-fallback tick, S stored in float32)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from commander import dq
from commander.bench import ClosedLoop
from commander.netmpc import condensed, dense, pdas

# one worker runs this module (--dist loadgroup): its module-scoped fixture is built once, not per worker
pytestmark = pytest.mark.xdist_group("qp_scramble_crossing")

DATA = Path(__file__).parent / "data" / "qp_px4_scramble.npz"
STAT_TOL, COMP_TOL, ROW_TOL = 1e-7, 1e-7, 1e-7  # relative stationarity, complementarity, m
_SEP = condensed.ROW_KINDS.index("separation")


def kkt(k, g, lo, hi, a, b, rho, u, mu, lam) -> dict[str, float]:
    """The L1 problem's KKT residuals at (u, mu, lam): K u + g + A^T mu + lam = 0, lam >= 0 at
    hi, <= 0 at lo, 0 between; mu in [0, rho], rho on violated rows, 0 on inactive ones."""
    v = a @ u - b
    r = k @ u + g + a.T @ mu + lam
    at_hi, at_lo = u >= hi - 1e-9, u <= lo + 1e-9
    wrong_sign = np.where(at_hi, np.maximum(-lam, 0), np.where(at_lo, np.maximum(lam, 0), np.abs(lam)))
    comp = np.maximum(mu * np.maximum(-v, 0), (rho - mu) * np.maximum(v, 0))
    scale = max(1.0, float(np.abs(g).max()))
    return {"stat": float(max(np.abs(r).max(), wrong_sign.max())) / scale, "comp": float(comp.max()) / rho,
            "box": float(max((u - hi).max(), (lo - u).max(), 0.0)),
            "mu": float(max(-mu.min(), mu.max() - rho, 0))}


def check(k, g, lo, hi, a, b, rho, kind, res: dense.DenseResult) -> None:
    assert res.ok, res.flag
    out = kkt(k, g, lo, hi, a, b, rho, res.u, res.mu, res.lam)
    assert out["stat"] <= STAT_TOL and out["comp"] <= COMP_TOL, out
    assert out["box"] <= 1e-12 and out["mu"] == 0.0, out
    sep = kind == _SEP
    assert (a[sep] @ res.u - b[sep]).max(initial=0.0) <= ROW_TOL  # no separation row violated


def crossing_start(targets: np.ndarray) -> np.ndarray:
    p = targets[(np.arange(len(targets)) + len(targets) // 2) % len(targets)].copy()
    p[:, 2] = 0.0
    return dq.from_position_yaw(p, np.zeros(len(p)))


@pytest.fixture(scope="module")
def crossing() -> tuple[ClosedLoop, list]:
    """12 ticks of the hexagon from the crossing start, every tick's QP and pdas' own result."""
    loop = ClosedLoop(6, warmup=0)
    loop.x = crossing_start(loop.targets)
    got: list = []
    loop.step()  # (builds the problem)
    prob = next(iter(loop.mpc._problems.values()))
    prob.observer = lambda qp, res, t: got.append((*_arrays(qp), res))
    for _ in range(12):
        loop.step()
    return loop, got


def test_crossing_scramble_every_qp_solved_to_tolerance(crossing):
    loop, got = crossing
    prob = next(iter(loop.mpc._problems.values()))
    unsettled = [res for *_, res in got if res is None or not res.converged]
    assert len(unsettled) >= 5  # a scramble: pdas' 6 iterations do not settle these
    assert prob.fallbacks >= len(unsettled) and prob.sparse_fallbacks == 0
    for k, g, lo, hi, a, b, rho, kind, _ in got:
        assert (kind == _SEP).sum() > 0
        check(k, g, lo, hi, a, b, rho, kind, dense.solve(k, g, lo, hi, a, b, rho))


def test_crossing_ticks_keep_separation(crossing):
    loop, _ = crossing
    p = dq.translation(loop.x)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(6, 1)]
    assert d.min() >= loop.cfg.d_min - 1e-6


def _stored() -> tuple:
    z = np.load(DATA)
    s = z["s"].astype(float)
    sbar = s.mean(axis=0)
    extra = None
    fields = ("ia", "ca", "ib", "cb", "b", "tag")
    if "extra_wt" in z:
        extra = (pdas.Rows(*(z["extra_" + f] for f in fields)), z["extra_wt"])
    basis = pdas.KroneckerBasis(z["w"], float(z["r"]), np.linalg.eigh(sbar.T @ sbar))
    system = pdas.KroneckerSystem(s, basis, extra, tol=1e-10)
    rows = pdas.Rows(*(z["rows_" + f] for f in fields))
    return system, z["g"], z["lo"], z["hi"], rows, z["kind"], float(z["rho"]), z["u0"], z["lam0"]


def test_real_px4_scramble_tick():
    system, g, lo, hi, rows, kind, rho, u0, lam0 = _stored()
    n = g.shape[0]
    k, a = system.matrix(dense=True), rows.matrix(n)
    assert sp.issparse(a) and (kind == _SEP).sum() > 100
    # pdas as the backend runs it (6 iterations) does not settle this tick
    working = rows.subset(np.flatnonzero(rows.value(u0) > -condensed._SCREEN_MARGIN))
    res = pdas.solve(system, g, lo, hi, working, rho, lam0=lam0 if lam0.size else None, u0=u0, max_iter=6)
    assert not res.converged
    cold = dense.solve(k, g.ravel(), lo.ravel(), hi.ravel(), a, rows.b, rho)
    check(k, g.ravel(), lo.ravel(), hi.ravel(), a, rows.b, rho, kind, cold)
    # hot-started from pdas' last sets, screened rows first: the same solution
    nu = g.size
    active = np.concatenate([res.lam.ravel() != 0, rows.value(res.u) > -1e-6])
    hot = dense.solve(k, g.ravel(), lo.ravel(), hi.ravel(), a, rows.b, rho, active, res.lam.ravel() < 0,
                      rows.value(res.u) > -condensed._SCREEN_MARGIN)
    check(k, g.ravel(), lo.ravel(), hi.ravel(), a, rows.b, rho, kind, hot)
    assert np.abs(hot.u - cold.u).max() <= 1e-8 * max(1.0, np.abs(cold.u).max())
    assert hot.u.size == nu


@pytest.mark.parametrize("shift", [0.02, 6.0])  # a pose moved; rows that can no longer all hold
def test_resolve_moves_a_solved_model_to_other_bounds(shift):
    # the RTI feedback of a scramble tick: the model solved at one pose (dense.Warm) moved to
    # the bounds of another; the KKT conditions hold there as for a fresh solve. At shift 6 m
    # the rows conflict: rows violated at the optimum (where DAQP's slack bookkeeping does not
    # survive an update) take solve's rounds
    system, g, lo, hi, rows, _, rho, _, _ = _stored()
    k, a = system.matrix(dense=True), rows.matrix(g.shape[0])
    g, lo, hi = g.ravel(), lo.ravel(), hi.ravel()
    keys = 3 * np.arange(len(rows)) + 1  # (any ascending names)
    fac = dense.factor(k)
    rng = np.random.default_rng(2)
    g2 = g + rng.normal(scale=0.002 * np.abs(g).max(), size=g.size)
    b2 = rows.b - shift * rng.random(len(rows))
    warm = dense.solve(fac, g, lo, hi, a, rows.b, rho, keys=keys).warm
    assert warm is not None and warm.active.any()
    moved = dense.resolve(warm, g2, lo, hi, a, b2, keys, rho)
    fresh = dense.solve(fac, g2, lo, hi, a, b2, rho)
    assert np.abs(moved.u - fresh.u).max() <= 1e-7 * max(1.0, np.abs(fresh.u).max())
    if shift < 0.1:
        check(k, g2, lo, hi, a, b2, rho, np.full(len(rows), -1), moved)
        assert moved.iterations < fresh.iterations / 3
    else:  # (DAQP's multipliers are not the L1 problem's on violated rows: the cost instead)
        assert (a @ fresh.u - b2).max() > 1e-3  # (the case meant: rows violated at the optimum)
        cost = lambda u: 0.5 * u @ k @ u + g2 @ u + rho * np.maximum(a @ u - b2, 0).sum()  # noqa: E731
        assert cost(moved.u) <= cost(fresh.u) + 1e-9 * abs(cost(fresh.u))
    # a row the model held active is gone from the tick: resolve declines, the caller solves afresh
    warm = dense.solve(fac, g, lo, hi, a, rows.b, rho, keys=keys).warm
    keep = keys != warm.keys[warm.active][0]
    assert dense.resolve(warm, g2, lo, hi, a[keep], b2[keep], keys[keep], rho) is None


def _arrays(qp: condensed.CondensedQp) -> tuple:
    """The QP's arrays, taken at once: its S is a view of the backend's workspace."""
    return (qp.k(), qp.g.ravel().copy(), qp.lo.ravel().copy(), qp.hi.ravel().copy(), qp.a(), qp.rows.b.copy(),
            qp.rho, qp.kind.copy())


def test_dense_result_matches_pdas_where_pdas_settles():
    # the bench climb: where pdas converges, DAQP's solution is the same point (pdas' CG to 1e-6)
    loop = ClosedLoop(6, warmup=0)
    got: list = []
    loop.step()
    prob = next(iter(loop.mpc._problems.values()))
    prob.observer = lambda qp, res, t: got.append((_arrays(qp), res.u.ravel().copy())) \
        if res is not None and res.converged else None
    for _ in range(20):
        loop.step()
    assert len(got) >= 10
    for (k, g, lo, hi, a, b, rho, kind), u in got:
        r = dense.solve(k, g, lo, hi, a, b, rho)
        check(k, g, lo, hi, a, b, rho, kind, r)
        assert np.abs(r.u - u).max() <= 1e-5 * max(1.0, np.abs(u).max())


def _whole_mu(rows: pdas.Rows, working: pdas.Rows, mu: np.ndarray) -> np.ndarray:
    """pdas' multipliers of its working rows placed on the QP's whole rows (matched by vehicle,
    tag and bound), 0 on the rows it never held."""
    key = {(int(i), int(t), float(b)): j for j, (i, t, b) in enumerate(zip(rows.ia, rows.tag, rows.b))}
    out = np.zeros(len(rows))
    for (i, t, b), m in zip(zip(working.ia, working.tag, working.b), mu):
        j = key.get((int(i), int(t), float(b)))
        if j is not None:
            out[j] = m
    return out


@pytest.mark.xfail(strict=True, reason="above condensed.DENSE_MAX a scramble tick is pdas' capped "
                   "iterate (docs/performance.md, known limits of the fast path)")
def test_first_crossing_tick_at_25_vehicles_solved_to_tolerance(monkeypatch):
    # the first tick of 25 vehicles from the crossing start (the QP is feasible with every row
    # hard: its optimum violates no separation row), the safety filter off: the default path's
    # solution must be a KKT point at the stated tolerance with no separation row violated
    got: list = []
    init = condensed.CondensedBackend.__init__

    def observed(backend, *a, **kw):
        init(backend, *a, **kw)
        backend.observer = lambda qp, res, t: got.append((qp, _arrays(qp), res))

    monkeypatch.setattr(condensed.CondensedBackend, "__init__", observed)
    loop = ClosedLoop(25, warmup=0, barrier_rate=0.0)
    loop.x = crossing_start(loop.targets)
    loop.step()
    qp, (k, g, lo, hi, a, b, rho, kind), res = got[0]
    assert (kind == _SEP).sum() > 1000
    sep = kind == _SEP
    assert (a[sep] @ res.u.ravel() - b[sep]).max(initial=0.0) <= ROW_TOL  # no separation row violated
    assert res.converged
    out = kkt(k, g, lo, hi, a, b, rho, res.u.ravel(), _whole_mu(qp.rows, res.rows, res.mu), res.lam.ravel())
    assert out["stat"] <= 1e-5 and out["comp"] <= 1e-5 and out["box"] <= 1e-9, out
