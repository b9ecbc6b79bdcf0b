"""The fast backend: real-time iteration on a sparse QP built once with fixed sparsity.

Per tick: one call of a CasADi Function that linearises the exact DQ step around the shifted
previous plan (the model Jacobians mapped over vehicles x horizon) and assembles the QP numbers
(H, g, A, bounds), then one call of the prebuilt conic solver, warm-started. No symbolic work
and no Python loop over vehicles in the hot path.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import casadi as ca
import numpy as np

from .config import MpcConfig
from .model import VehicleModel
from .problem import Layout, Problem, build_problem

log = logging.getLogger(__name__)

# Options per conic plugin: tight tolerances (the paper's steady state is 8.95e-5 m, so a
# 1e-3 ADMM tolerance would leave ~1e-4 m of input noise), quiet, never raise on failure.
SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "osqp": {"osqp": {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 20000, "polish": True,
                      "verbose": False, "adaptive_rho": True},
             "warm_start_primal": True, "warm_start_dual": True},
    "proxqp": {"proxqp": {"eps_abs": 1e-9, "max_iter": 1000}, "warm_start_primal": True,
               "warm_start_dual": True},
    "piqp": {"piqp": {"eps_abs": 1e-9, "eps_rel": 1e-10, "verbose": False}},
    "hpipm": {"hpipm": {"tol_stat": 1e-9, "tol_eq": 1e-10, "tol_ineq": 1e-10, "tol_comp": 1e-10,
                        "iter_max": 100, "warm_start": 0}},
    "daqp": {},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 2000},
    "highs": {"highs": {"output_flag": False}},
    "qpoases": {"printLevel": "none", "sparse": True},
}


class QpBackend:
    """One prebuilt RTI QP for a fixed layout (vehicle subset, pairs)."""

    def __init__(self, cfg: MpcConfig, lay: Layout, model: VehicleModel, solver: str | None = None) -> None:
        t0 = time.perf_counter()
        self.cfg, self.lay, self.model = cfg, lay, model
        self.solver_name = solver or cfg.qp_solver
        prob: Problem = build_problem(cfg, lay, model, "linear")
        self.prob = prob
        H, n, W = cfg.horizon, lay.n_own, cfg.horizon + 1
        z, P = prob.z, prob.params
        zero = ca.DM.zeros(z.shape)
        hess, grad = ca.hessian(prob.cost, z)
        Acon = ca.jacobian(prob.g, z)
        g0 = ca.substitute(prob.g, z, zero)
        names = ["x0", "xref", "uref", "nbr_x", "nbr_xref", "xbar", "ubar", "f", "A", "B"]
        outs = [hess, ca.substitute(grad, z, zero), Acon, prob.lbg - g0, prob.ubg - g0,
                ca.substitute(prob.cost, z, zero)]
        assemble = ca.Function("qp_assemble", [P[k] for k in names], outs, names,
                               ["h", "g", "a", "lba", "uba", "c0"], {"cse": True})
        # MX wrapper: linearise (mapped model Jacobians) then assemble, one call per tick.
        mx = {k: ca.MX.sym(k, *P[k].shape) for k in names[:7]}
        dyn_cols = [i * W + k for i in range(n) for k in range(H)]
        f, A, B = model.mapped("lin", n * H)(mx["xbar"][:, dyn_cols], mx["ubar"])
        res = assemble(mx["x0"], mx["xref"], mx["uref"], mx["nbr_x"], mx["nbr_xref"], mx["xbar"],
                       mx["ubar"], f, A, B)
        self.data = ca.Function("qp_data", [mx[k] for k in names[:7]], list(res), names[:7],
                                ["h", "g", "a", "lba", "uba", "c0"])
        opts = dict(SOLVER_OPTIONS.get(self.solver_name, {}))
        opts["error_on_fail"] = False
        self.conic = ca.conic("netmpc_qp", self.solver_name, {"h": hess.sparsity(), "a": Acon.sparsity()},
                              opts)
        self.nz, self.ng = z.shape[0], prob.g.shape[0]
        self.ix0 = prob.ix[:, 0].ravel()
        self.z = None  # warm start (previous solution), lam_x, lam_a
        self.lam_x = np.zeros(self.nz)
        self.lam_a = np.zeros(self.ng)
        self.build_time = time.perf_counter() - t0
        log.debug("qp backend %s: %d vars, %d rows, built in %.3f s", self.solver_name, self.nz, self.ng,
                  self.build_time)

    def reset(self) -> None:
        self.z = None
        self.lam_x[:] = 0
        self.lam_a[:] = 0

    def solve(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray, xbar: np.ndarray,
              ubar: np.ndarray, nbr_x: np.ndarray | None = None,
              nbr_xref: np.ndarray | None = None) -> dict[str, Any]:
        """One RTI step. Arrays are (n, H+1, 8) / (n, H, 6) / (n, 8); returns plan and stats."""
        m = self.lay.n_nbr
        nb = np.zeros((8, 0)) if not m else nbr_x.reshape(-1, 8).T
        nbr = np.zeros((8, 0)) if not m else nbr_xref.reshape(-1, 8).T
        h, g, a, lba, uba, c0 = self.data(x0.T, xref.reshape(-1, 8).T, uref.reshape(-1, 6).T, nb, nbr,
                                          xbar.reshape(-1, 8).T, ubar.reshape(-1, 6).T)
        lbx = self.prob.lbz.copy()
        ubx = self.prob.ubz.copy()
        lbx[self.ix0] = ubx[self.ix0] = x0.ravel()
        zw = self.z[self.prob.shift] if self.z is not None else np.zeros(self.nz)
        if self.z is None:
            zw[self.prob.ix] = xbar
            zw[self.prob.iu] = ubar
        zw[self.ix0] = x0.ravel()
        sol = self.conic(h=h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx, x0=zw,
                         lam_x0=self.lam_x, lam_a0=self.lam_a)
        st = self.conic.stats()
        zs = np.asarray(sol["x"]).ravel()
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(zs)))
        status = str(st.get("return_status", "unknown"))
        if ok:
            self.z = zs
            self.lam_x = np.asarray(sol["lam_x"]).ravel()
            self.lam_a = np.asarray(sol["lam_a"]).ravel()
        else:
            self.reset()
        it = st.get("iter_count", st.get("iterations", st.get("n_iter", -1)))
        return {
            "ok": ok, "status": "ok" if ok else status,
            "x": zs[self.prob.ix], "u": zs[self.prob.iu],
            "slack": float(zs[self.prob.islack].max()) if self.prob.islack.size else 0.0,
            "cost": float(sol["cost"]) + float(c0), "iterations": int(it) if it is not None else -1,
        }
