"""The fast backend: real-time iteration on a sparse QP built once with fixed sparsity.

Per tick: one call of a CasADi Function that linearises the exact DQ step around the shifted
previous plan (the model Jacobians mapped over vehicles x horizon) and assembles the QP numbers
(H, g, A, bounds), then one call of the prebuilt conic solver, warm-started. No symbolic work
and no Python loop over vehicles in the hot path.

Default solver hpipm (Riccati-based interior point on the stage structure [u_0 s_0 | e_1 u_1 s_1
| ... | e_H], dimensions from ``Problem.ocp``): its iteration count stays ~7-14 whether or not
input bounds are active, where osqp (ADMM) needed thousands of iterations in transients at the
1e-8 tolerance the paper's steady state needs (docs/performance.md).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from commander import dq

from .config import MpcConfig
from .model import VehicleModel, error_state_linearisation
from .problem import (
    Layout,
    Problem,
    build_linear_problem,
    obstacle_slots,
    response_inputs,
    warm_response_states,
)
from .response import StageModel, TickResponse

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
    # inf -> 1e4 (default 1e8): with 1e8 pseudo-bounds hpipm never meets its exit test (status 1,
    # max iterations, at an already exact solution); 1e4 m / 1e4 slack is never binding
    "hpipm": {"inf": 1e4, "hpipm": {"mode": "balance", "iter_max": 25, "res_g_max": 1e-7, "res_b_max": 1e-8,
                                    "res_d_max": 1e-8, "res_m_max": 1e-8}},
    "daqp": {},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 2000},
    "highs": {"highs": {"output_flag": False}},
    "qpoases": {"printLevel": "none", "sparse": True},
}

_COLD = ("hpipm", "piqp")


class QpBackend:
    """One prebuilt RTI QP for a fixed layout (vehicle subset, pairs), in error coordinates."""

    def __init__(self, cfg: MpcConfig, lay: Layout, model: VehicleModel, solver: str | None = None,
                 response: Sequence[StageModel] | None = None) -> None:
        """``response``: per own vehicle its StageModel (response.py): the QP predicts through the
        vehicles' response (problem.ActualTwist), ``solve`` then needs the tick's TickResponse."""
        t0 = time.perf_counter()
        self.cfg, self.lay, self.model = cfg, lay, model
        self.solver_name = solver or cfg.conic_solver
        self.response = None if response is None else tuple(response)
        prob: Problem = build_linear_problem(cfg, lay, self.response)
        self.prob = prob
        H, n, m, W = cfg.horizon, lay.n_own, lay.n_nbr, cfg.horizon + 1
        z, P = prob.z, prob.params
        zero = ca.DM.zeros(z.shape)
        hess, grad = ca.hessian(prob.cost, z)
        Acon = ca.jacobian(prob.g, z)
        g0 = ca.substitute(prob.g, z, zero)
        names = ["Ae", "Be", "ce", "Pa", "Pb", "pc", "pb1", "uref", "nbr_e", "nbr_p", "e0", "obs"]
        names += ["fa"] if self.response is not None else []
        names += ["prev_p", "prev_r"] if "prev_p" in P else []
        outs = [hess, ca.substitute(grad, z, zero), Acon, prob.lbg - g0, prob.ubg - g0,
                ca.substitute(prob.cost, z, zero)]
        assemble = ca.Function("qp_assemble", [P[k] for k in names], outs, names,
                               ["h", "g", "a", "lba", "uba", "c0"], {"cse": True})
        # MX wrapper: linearise (model Jacobians mapped over vehicles x horizon), then assemble.
        xbar, ubar = ca.MX.sym("xbar", 8, n * W), ca.MX.sym("ubar", 6, n * H)
        xref, uref = ca.MX.sym("xref", 8, n * W), ca.MX.sym("uref", 6, n * H)
        nbr_e, nbr_p = ca.MX.sym("nbr_e", 8, m * W), ca.MX.sym("nbr_p", 3, m * W)
        e0 = ca.MX.sym("e0", 8, n)
        obs = ca.MX.sym("obs", 4, n * lay.n_obs)
        # with a response: ubar is the actual twist's plan (the linearisation point) and uref the
        # input target (TickResponse.target), fa the free response
        fa = [ca.MX.sym("fa", 6, n * H)] if self.response is not None else []
        # with compatibility rows (Layout.compat): the previous plan's points and the radii
        compat = [ca.MX.sym(k, *P[k].shape) for k in ("prev_p", "prev_r")] if "prev_p" in P else []
        now = [i * W + k for i in range(n) for k in range(H)]
        nxt = [i * W + k + 1 for i in range(n) for k in range(H)]
        lin = model.mapped_fn(error_state_linearisation(model), n * H)
        res = lin(xbar[:, now], ubar, xbar[:, nxt], xref[:, now], xref[:, nxt])
        out = assemble(*res, uref, nbr_e, nbr_p, e0, obs, *fa, *compat)
        self.data = ca.Function("qp_data", [xbar, ubar, xref, uref, nbr_e, nbr_p, e0, obs, *fa, *compat],
                                list(out), ["xbar", "ubar", "xref", "uref", "nbr_e", "nbr_p", "e0", "obs"]
                                + (["fa"] if fa else []) + (["prev_p", "prev_r"] if compat else []),
                                ["h", "g", "a", "lba", "uba", "c0"])
        opts = dict(SOLVER_OPTIONS.get(self.solver_name, {}))
        if self.solver_name == "hpipm":
            opts.update({k: (v[0] if k == "N" else v) for k, v in prob.ocp.items()})
        opts["error_on_fail"] = False
        self.conic = ca.conic("netmpc_qp", self.solver_name, {"h": hess.sparsity(), "a": Acon.sparsity()},
                              opts)
        self.nz, self.ng = z.shape[0], prob.g.shape[0]
        self._free = np.flatnonzero(np.array(cfg.u_max) > 0)
        self.z: np.ndarray | None = None  # warm start (previous solution), lam_x, lam_a
        self.lam_x = np.zeros(self.nz)
        self.lam_a = np.zeros(self.ng)
        self._empty8, self._empty3, self._empty4 = np.zeros((8, 0)), np.zeros((3, 0)), np.zeros((4, 0))
        self.build_time = time.perf_counter() - t0
        log.debug("qp backend %s: %d vars, %d rows, built in %.3f s", self.solver_name, self.nz, self.ng,
                  self.build_time)

    def reset(self) -> None:
        self.z = None
        self.lam_x[:] = 0
        self.lam_a[:] = 0

    def solve(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray, xbar: np.ndarray,
              ubar: np.ndarray, nbr_e: np.ndarray | None = None,
              nbr_p: np.ndarray | None = None, obstacles: np.ndarray | None = None,
              response: TickResponse | None = None) -> dict[str, Any]:
        """One RTI step. Arrays (n, H+1, 8) / (n, H, 6) / (n, 8); neighbours' predicted errors
        (m, H+1, 8) and positions (m, H+1, 3); ``obstacles`` (n, n_obs, 4) each vehicle's
        obstacle slots (problem.obstacle_slots; None: all unused). Returns the plan (poses) and
        stats. ``response`` (a backend built with one): the tick's prediction; ubar stays the
        commands' plan (the warm start), the linearisation is at its actual twist (as the
        condensed backend's)."""
        ne = self._empty8 if not self.lay.n_nbr else nbr_e.reshape(-1, 8).T
        npos = self._empty3 if not self.lay.n_nbr else nbr_p.reshape(-1, 3).T
        K = self.lay.n_obs
        if K and obstacles is None:
            obstacles = obstacle_slots(dq.translation(x0), None, K, 0.0)[0]
        obs = obstacles.reshape(-1, 4).T if K else self._empty4
        e0 = dq.error(x0, xref[:, 0])
        lin_u, cost_u, fa = response_inputs(self.response, response, ubar, uref)
        extra = [] if fa is None else [fa.reshape(-1, 6).T]
        h, g, a, lba, uba, c0 = self.data(xbar.reshape(-1, 8).T, lin_u.reshape(-1, 6).T,
                                          xref.reshape(-1, 8).T, cost_u.reshape(-1, 6).T, ne, npos, e0.T, obs,
                                          *extra)
        if self.solver_name in _COLD:  # interior point: a primal-dual warm start only hurts
            sol = self.conic(h=h, g=g, a=a, lba=lba, uba=uba, lbx=self.prob.lbz, ubx=self.prob.ubz)
        else:
            if self.z is not None:
                zw = self.z[self.prob.shift]
            else:
                zw = np.zeros(self.nz)
                free = self.prob.iu >= 0
                zw[self.prob.iu[free]] = ubar[free]
            warm_response_states(zw, self.prob, self.response, self._free)
            sol = self.conic(h=h, g=g, a=a, lba=lba, uba=uba, lbx=self.prob.lbz, ubx=self.prob.ubz, x0=zw,
                             lam_x0=self.lam_x, lam_a0=self.lam_a)
        st = self.conic.stats()
        zs = np.asarray(sol["x"]).ravel()
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(zs)))
        capped = self.solver_name == "hpipm" and st.get("return_status") == 1
        if not ok and capped and np.all(np.isfinite(zs)):
            # hpipm status 1 = iteration cap: a bounded-time interior-point iterate, as real-time
            # iteration wants (the next tick refines it); min-step / NaN stay failures
            ok = True
        status = str(st.get("return_status", "unknown"))
        if ok:
            self.z = zs
            self.lam_x = np.asarray(sol["lam_x"]).ravel()
            self.lam_a = np.asarray(sol["lam_a"]).ravel()
        else:
            self.reset()
        it = st.get("iter_count", st.get("iter", st.get("n_iter", -1)))
        u = np.zeros(self.prob.iu.shape)
        free = self.prob.iu >= 0
        u[free] = zs[self.prob.iu[free]]
        e = zs[self.prob.ix]
        e[:, 0] = e0
        x = dq.mul(xref, dq.conj(dq.IDENTITY - e))  # e = 1 - x* xd  <=>  x = xd (1 - e)*
        return {
            "ok": ok, "status": "ok" if ok else status, "x": x, "u": u,
            "slack": float(zs[self.prob.islack].max()) if self.prob.islack.size else 0.0,
            "cost": float(sol["cost"]) + float(c0), "iterations": int(it) if it is not None else -1,
        }
