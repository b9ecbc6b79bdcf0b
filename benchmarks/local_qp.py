"""An agent's local QP (distributed.LocalProblem) solved by hpipm, as the agents do, against the
same QP condensed onto its inputs and slacks and solved by DAQP, on the same ticks.

    python benchmarks/local_qp.py [--n 25] [--ticks 40] [--repeats 5]
    python benchmarks/local_qp.py --paths [--n 6] [--ticks 20] [--repeats 3]
    python benchmarks/local_qp.py --options [--n 6] [--ticks 20]

``--paths``: the conic on bound buffers (conic_buffer.ConicBuffer, the agents' path) against
CasADi's converted Function call, side by side in one process: each QP solved by both,
alternating, and whole agents' local solves (AgentMpc's ``solve_times``) of a swarm flown in
process whose ticks alternate between the two (their solutions are equal bit for bit, so both
fly the same ticks). ``--options``: hpipm's options on the same QPs (iterations, time, the
inputs' and rows' differences from the agents' options).

The QPs are every agent's of a grid formation flown in process (commander/agent/simulated.py)
from scattered starts: the climb with saturated inputs and separation rows as well as the hold.
Each QP is solved by both, alternating in one process; printed: the median time of each (and
its p90), their ratio, and the largest difference of the solutions' inputs. The condensing is
generic (from the assembled h, g, a and bounds; the gap rows eliminate the states), so the QP
is the very one hpipm solves: one formulation, two solvers. The slacks' zero curvature gets
1e-9 (their L1 cost keeps them at their bound: the solution does not move).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import casadi as ca
import numpy as np
import scipy.linalg as sl
import scipy.sparse as sp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from commander.netmpc import distributed  # noqa: E402

_INF = 1e9


class Condensed:
    """A local problem's QP data as a dense QP in (inputs, slacks): the states eliminated."""

    def __init__(self, lp: distributed.LocalProblem) -> None:
        prob = lp.loc.prob
        self.lp, self.nz = lp, lp.loc.nz
        self.xcol = np.sort(prob.ix[0][1:].ravel())  # e_1 .. e_H, in z order (stage-major)
        self.wcol = np.setdiff1d(np.arange(self.nz), self.xcol)
        # the sparsities as scipy's (CasADi's DM to numpy goes through a Python list: 7 ms)
        self.h_ccs = (lp.h_sp.get_ccs(), lp.h_sp.shape)
        self.a_ccs = (lp.a_sp.get_ccs(), lp.a_sp.shape)

    @staticmethod
    def _dense(ccs, nz) -> np.ndarray:
        (colind, row), shape = ccs
        return sp.csc_matrix((np.asarray(nz, float).ravel(), row, colind), shape=shape).toarray()

    def solve(self, h, g, a, lba, uba, lbz, ubz) -> tuple[np.ndarray, int]:
        import daqp

        H = self._dense(self.h_ccs, h)
        A = self._dense(self.a_ccs, a)
        g = np.asarray(g, float).ravel()
        lba, uba = np.asarray(lba, float).ravel(), np.asarray(uba, float).ravel()
        eq = lba == uba
        X, Wm = A[np.ix_(eq, self.xcol)], A[np.ix_(eq, self.wcol)]
        # X is lower triangular in stage order (each gap row: e_k's block, -I on e_{k+1})
        T = sl.solve_triangular(X, np.column_stack([lba[eq], -Wm]), lower=True, check_finite=False)
        Z = np.zeros((self.nz, self.wcol.size + 1))  # z = Z [1; w]
        Z[self.xcol] = T
        Z[self.wcol, 1 + np.arange(self.wcol.size)] = 1.0
        Zw, z0 = Z[:, 1:], Z[:, 0]
        HZ = H @ Zw
        Hr = Zw.T @ HZ
        Hr[np.diag_indices_from(Hr)] += 1e-9
        fr = Zw.T @ (H @ z0 + g)
        ineq = ~eq
        Ai = A[ineq] @ Zw
        ai0 = A[ineq] @ z0
        lbz, ubz = np.asarray(lbz, float), np.asarray(ubz, float)
        # state bounds on eliminated columns as rows; the inputs' and slacks' as DAQP's bounds
        xb = np.flatnonzero((lbz[self.xcol] > -1e3) | (ubz[self.xcol] < 1e3))
        rows = np.vstack([Ai, Zw[self.xcol[xb]]])
        bu = np.concatenate([ubz[self.wcol], np.minimum(uba[ineq] - ai0, _INF),
                             np.minimum(ubz[self.xcol[xb]] - z0[self.xcol[xb]], _INF)])
        bl = np.concatenate([lbz[self.wcol], np.maximum(lba[ineq] - ai0, -_INF),
                             np.maximum(lbz[self.xcol[xb]] - z0[self.xcol[xb]], -_INF)])
        bu[:self.wcol.size] = np.minimum(bu[:self.wcol.size], _INF)
        bl[:self.wcol.size] = np.maximum(bl[:self.wcol.size], -_INF)
        # DAQP's least-distance form (as dense.py): Hr = L L^T, v = L^T w + L^-1 fr, cost |v|^2 / 2
        L = np.linalg.cholesky(Hr)
        Lit = sl.lapack.dtrtri(L, lower=1)[0].T  # L^-T
        c = sl.solve_triangular(L, fr, lower=True)
        shift = Lit @ c  # w = L^-T (v - c): a bound on w is one on v shifted by L^-T c
        m = np.vstack([Lit, rows @ Lit])
        sh = np.concatenate([shift, rows @ shift])
        v, _, flag, _ = daqp.solve(np.eye(Hr.shape[0]), np.zeros(Hr.shape[0]), m, bu + sh, bl + sh)
        w = Lit @ (np.asarray(v) - c)
        return z0 + Zw @ w, int(flag)


def collect(n: int, ticks: int) -> list[tuple[distributed.LocalProblem, tuple]]:
    """Every agent's QP data of ``ticks`` ticks of an n-vehicle grid flown in process."""
    from commander.agent.grid import grid_formation, scattered_start
    from commander.agent.simulated import SimSwarm
    from commander.bench import bench_config

    adj, slots = grid_formation(n)
    cfg = bench_config(n, mode="distributed")
    sim = SimSwarm(cfg, adj, np.ones(n), slots, scattered_start(slots, seed=1), compiled=False)
    out: list[tuple[distributed.LocalProblem, tuple]] = []
    orig = distributed.LocalData.__call__

    def spy(self, *args):
        res = orig(self, *args)
        out.append((self, tuple(np.array(r) for r in res)))
        return res

    distributed.LocalData.__call__ = spy
    try:
        for _ in range(ticks):
            sim.step()
    finally:
        distributed.LocalData.__call__ = orig
    owner = {id(lp.data): lp for a in sim.agents for lp in a._lproblems.values()}
    return [(owner[id(d)], data) for d, data in out]


class ConvertedCall:
    """ConicBuffer's interface on the conic's Function call, CasADi converting each argument and
    result (``DM(sparsity, nonzeros)`` for h and a)."""

    def __init__(self, lp: distributed.LocalProblem) -> None:
        self.lp = lp

    def __call__(self, **kw: np.ndarray) -> dict[str, np.ndarray]:
        lp = self.lp
        kw = dict(kw, h=ca.DM(lp.h_sp, kw["h"]), a=ca.DM(lp.a_sp, kw["a"]))
        return {k: np.asarray(v).ravel() for k, v in lp.conic(**kw).items()}

    def stats(self) -> dict:
        return self.lp.conic.stats()


def _spread(t: list[list[float]]) -> str:
    """median (the per-repeat medians' range) p90, ms"""
    a = np.concatenate(t) * 1e3
    per = [np.median(r) * 1e3 for r in t]
    return f"median {np.median(a):.3f} ms ({min(per):.3f}-{max(per):.3f}), p90 {np.percentile(a, 90):.3f} ms"


def paths(n: int, ticks: int, repeats: int) -> None:
    """The two conic paths side by side (module docstring)."""
    qps = collect(n, ticks)
    conv: dict[int, ConvertedCall] = {}
    t = {"converted": [[] for _ in range(repeats)], "buffered": [[] for _ in range(repeats)]}
    diff = 0.0
    for r in range(repeats):
        for lp, (h, g, a, lba, uba, _) in qps:
            prob = lp.loc.prob
            kw = dict(h=h, g=g, a=a, lba=lba, uba=uba, lbx=prob.lbz, ubx=prob.ubz)
            z = {}
            for which in (("converted", "buffered") if r % 2 == 0 else ("buffered", "converted")):
                qp = lp.qp if which == "buffered" else conv.setdefault(id(lp), ConvertedCall(lp))
                t0 = time.perf_counter()
                z[which] = qp(**kw)["x"].copy()
                t[which][r].append(time.perf_counter() - t0)
            diff = max(diff, float(np.abs(z["converted"] - z["buffered"]).max()))
    _side_by_side(f"{len(qps)} local QPs of a {n}-vehicle grid, {ticks} ticks, {repeats} repeats", t,
                  f"; solutions differ by at most {diff:.1e}")
    from commander.agent.grid import grid_formation
    from commander.agent.simulated import SimSwarm
    from commander.bench import bench_config
    from commander.netmpc.bench_tick import ground_start

    adj, slots = grid_formation(n)
    s = {"converted": [[] for _ in range(repeats)], "buffered": [[] for _ in range(repeats)]}
    own: dict[int, object] = {}  # each local problem's ConicBuffer
    for r in range(repeats):
        sim = SimSwarm(bench_config(n, mode="distributed"), adj, np.ones(n), slots, ground_start(slots, r),
                       compiled=False)
        for k in range(ticks):
            which = ("converted", "buffered")[(k + r) % 2]
            for a in sim.agents:
                for lp in a._lproblems.values():
                    buffered = own.setdefault(id(lp), lp.qp)
                    lp.qp = ConvertedCall(lp) if which == "converted" else buffered
            sim.step()
            if k >= 2:  # (the first builds)
                s[which][r] += [a.solve_times[-1] for a in sim.agents]
    _side_by_side(f"agents' local solve (AgentMpc solve_times), {n} agents in process, {ticks} ticks, "
                  "ticks alternating", s)


def _side_by_side(title: str, t: dict[str, list[list[float]]], tail: str = "") -> None:
    """Print both calls' times (per repeat) and their ratio of medians."""
    print(f"{title} (load average {os.getloadavg()[0]:.2f})")
    for k in t:
        print(f"  conic {k:9s} {_spread(t[k])}")
    ratio = np.median(np.concatenate(t["converted"])) / np.median(np.concatenate(t["buffered"]))
    print(f"  ratio converted / buffered {ratio:.2f}x{tail}")


# hpipm's options tried on the agents' QPs (each beside the agents' own: qp.SOLVER_OPTIONS, mode speed_abs)
OPTIONS: dict[str, dict] = {
    "the agents'": {}, "warm start (primal)": {"warm_start": 1}, "mode speed": {"mode": "speed"},
    "mode balance": {"mode": "balance"}, "mu0 100": {"mu0": 100.0},
    "no predictor-corrector": {"pred_corr": 0},
    "residuals 1e-6": {"res_g_max": 1e-6, "res_b_max": 1e-6, "res_d_max": 1e-6, "res_m_max": 1e-6},
}


def options(n: int, ticks: int) -> None:
    """hpipm's options on the same QPs (module docstring); the warm start is each agent's
    previous solution shifted a stage."""
    from commander.netmpc.conic_buffer import ConicBuffer
    from commander.netmpc.qp import SOLVER_OPTIONS

    qps, starts = [], []
    orig = distributed.LocalProblem.solve

    def spy(self, *args):
        starts.append(None if self.z is None else self.z[self.loc.prob.shift])
        return orig(self, *args)

    distributed.LocalProblem.solve = spy
    try:
        qps = collect(n, ticks)
    finally:
        distributed.LocalProblem.solve = orig
    print(f"{len(qps)} local QPs of a {n}-vehicle grid, {ticks} ticks "
          f"(load average {os.getloadavg()[0]:.2f})")
    conics: dict[tuple, ConicBuffer] = {}
    dense: dict[int, Condensed] = {}
    for name, extra in OPTIONS.items():
        its, ts, du, viol = [], [], [], []
        for (lp, (h, g, a, lba, uba, _)), z0 in zip(qps, starts):
            prob = lp.loc.prob
            key = (id(lp), name)
            if key not in conics:
                o = dict(SOLVER_OPTIONS["hpipm"], error_on_fail=False, **distributed._chained_ocp([lp.loc]))
                o["hpipm"] = {**o["hpipm"], "mode": distributed.HPIPM_MODE, **extra}
                conics[key] = ConicBuffer(ca.conic("v", "hpipm", {"h": lp.h_sp, "a": lp.a_sp}, o))
            kw = dict(h=h, g=g, a=a, lba=lba, uba=uba, lbx=prob.lbz, ubx=prob.ubz)
            want = lp.qp(**kw)["x"].copy()
            if "warm_start" in extra:
                kw["x0"] = np.zeros(lp.loc.nz) if z0 is None else z0
            t0 = time.perf_counter()
            z = conics[key](**kw)["x"].copy()
            ts.append(time.perf_counter() - t0)
            its.append(conics[key].stats()["iter_count"])
            iu = prob.iu[0][prob.iu[0] >= 0]
            du.append(float(np.abs(z[iu] - want[iu]).max()))
            az = Condensed._dense(dense.setdefault(id(lp), Condensed(lp)).a_ccs, a) @ z
            viol.append(max(0.0, float(np.max(lba - az)), float(np.max(az - uba))))
        print(f"  {name:24s} iterations median {np.median(its):.0f} (max {max(its)}), "
              f"median {np.median(ts) * 1e3:.3f} ms, inputs differ by {max(du):.1e} at most, "
              f"rows violated by {max(viol):.1e} at most")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=25)
    p.add_argument("--ticks", type=int, default=40)
    p.add_argument("--repeats", type=int, default=5, help="solves of each QP by each solver, alternating")
    p.add_argument("--paths", action="store_true",
                   help="the conic on buffers against CasADi's converted call")
    p.add_argument("--options", action="store_true", help="hpipm's options on the same QPs")
    args = p.parse_args()
    if args.paths:
        paths(args.n, args.ticks, args.repeats)
        return 0
    if args.options:
        options(args.n, args.ticks)
        return 0
    qps = collect(args.n, args.ticks)
    conds: dict[int, Condensed] = {}
    t_hp, t_dq, diffs, fails = [], [], [], 0
    for lp, (h, g, a, lba, uba, _) in qps:
        prob = lp.loc.prob
        cd = conds.setdefault(id(lp), Condensed(lp))
        for r in range(args.repeats):
            for which in ((0, 1) if r % 2 == 0 else (1, 0)):
                t0 = time.perf_counter()
                if which == 0:
                    sol = lp.conic(h=ca.DM(lp.h_sp, h), g=g, a=ca.DM(lp.a_sp, a), lba=lba, uba=uba,
                                   lbx=prob.lbz, ubx=prob.ubz)
                    z_hp = np.asarray(sol["x"]).ravel()
                    t_hp.append(time.perf_counter() - t0)
                else:
                    z_dq, flag = cd.solve(h, g, a, lba, uba, prob.lbz, prob.ubz)
                    t_dq.append(time.perf_counter() - t0)
                    fails += flag not in (1, 2)
        iu = prob.iu[0][prob.iu[0] >= 0]
        diffs.append(float(np.abs(z_hp[iu] - z_dq[iu]).max()))
    hp, dqp = np.array(t_hp) * 1e3, np.array(t_dq) * 1e3
    print(f"{len(qps)} local QPs of a {args.n}-vehicle grid, {args.ticks} ticks, {args.repeats} solves each "
          f"(load average {os.getloadavg()[0]:.2f})")
    print(f"hpipm (CasADi conic)   median {np.median(hp):.3f} ms  p90 {np.percentile(hp, 90):.3f} ms")
    print(f"condensed + DAQP       median {np.median(dqp):.3f} ms  p90 {np.percentile(dqp, 90):.3f} ms  "
          f"({fails} not solved)")
    print(f"ratio hpipm / DAQP median {np.median(hp) / np.median(dqp):.2f}x; inputs differ by at most "
          f"{max(diffs):.2e} (median {np.median(diffs):.2e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
