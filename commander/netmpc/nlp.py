"""The paper-faithful backend: the NLP with the exact DQ exponential, solved by ipopt.

Built once per layout as a parametric nlpsol (multiple shooting; parameters: initial poses and
references), warm-started from the previous solution shifted by one step.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import casadi as ca
import numpy as np

from commander import dq

from .config import MpcConfig
from .model import VehicleModel
from .problem import Layout, build_problem, obstacle_slots

log = logging.getLogger(__name__)

IPOPT_OPTIONS: dict[str, Any] = {
    "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-10,
    "ipopt.acceptable_tol": 1e-8, "ipopt.max_iter": 500, "error_on_fail": False,
}

_PARAMS = ["x0", "xref", "uref", "nbr_x", "nbr_xref", "obs"]


class NlpBackend:
    """One prebuilt ipopt NLP for a fixed layout."""

    def __init__(self, cfg: MpcConfig, lay: Layout, model: VehicleModel) -> None:
        t0 = time.perf_counter()
        self.cfg, self.lay = cfg, lay
        prob = build_problem(cfg, lay, model, "exact")
        self.prob = prob
        p = ca.vertcat(*[ca.vec(prob.params[k]) for k in _PARAMS])
        self.solver = ca.nlpsol("netmpc_nlp", "ipopt", {"x": prob.z, "p": p, "f": prob.cost, "g": prob.g},
                                IPOPT_OPTIONS)
        self.nz = prob.z.shape[0]
        self.ix0 = prob.ix[:, 0].ravel()
        self.z: np.ndarray | None = None
        self.build_time = time.perf_counter() - t0

    def reset(self) -> None:
        self.z = None

    def solve(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray, xbar: np.ndarray,
              ubar: np.ndarray, nbr_x: np.ndarray | None = None,
              nbr_xref: np.ndarray | None = None, obstacles: np.ndarray | None = None) -> dict[str, Any]:
        """Solve from a warm start (previous solution shifted, else xbar/ubar); ``obstacles``
        (n, n_obs, 4) each vehicle's obstacle slots (problem.obstacle_slots; None: all unused)."""
        m, K = self.lay.n_nbr, self.lay.n_obs
        if K and obstacles is None:
            obstacles = obstacle_slots(dq.translation(x0), None, K, 0.0)[0]
        parts = [x0.T, xref.reshape(-1, 8).T, uref.reshape(-1, 6).T,
                 np.zeros((8, 0)) if not m else nbr_x.reshape(-1, 8).T,
                 np.zeros((8, 0)) if not m else nbr_xref.reshape(-1, 8).T,
                 np.zeros((4, 0)) if not K else obstacles.reshape(-1, 4).T]
        p = np.concatenate([np.asarray(a).ravel(order="F") for a in parts])
        lbx = self.prob.lbz.copy()
        ubx = self.prob.ubz.copy()
        lbx[self.ix0] = ubx[self.ix0] = x0.ravel()
        if self.z is not None:
            zw = self.z[self.prob.shift]
        else:
            zw = np.zeros(self.nz)
            zw[self.prob.ix] = xbar
            zw[self.prob.iu] = ubar
        zw[self.ix0] = x0.ravel()
        sol = self.solver(x0=zw, p=p, lbx=lbx, ubx=ubx, lbg=self.prob.lbg, ubg=self.prob.ubg)
        st = self.solver.stats()
        zs = np.asarray(sol["x"]).ravel()
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(zs)))
        if ok:
            self.z = zs
        else:
            self.reset()
        return {
            "ok": ok, "status": "ok" if ok else str(st.get("return_status", "unknown")),
            "x": zs[self.prob.ix], "u": zs[self.prob.iu],
            "slack": float(zs[self.prob.islack].max()) if self.prob.islack.size else 0.0,
            "cost": float(sol["f"]), "iterations": int(st.get("iter_count", -1)),
        }
