"""Distributed real-time Jacobi Net-MPC (DESIGN section 8), all local problems solved in one call.

Vehicle i owns e_i (its DQ error over the horizon, the same coordinates as the centralised RTI
QP) and u_i. Its local problem is ``build_linear_problem`` with one own vehicle and its graph
neighbours as *parameter* slots (their predicted errors and positions: the previous tick's plan
shifted by one step, i.e. one exchange per tick). The formation term gamma a_ij |e_i - e_hat_j|^2
has the gradient 2 gamma a_ij (e_i - e_hat_j), the same as the Laplacian term of the centralised
cost, so a fixed point of the Jacobi iteration is the centralised optimum of the same RTI QP.
Range |p_i - p_hat_j| <= d_max to graph neighbours and separation >= d_min to the nearest other
vehicles are linearised half-spaces around the predictions, soft with an L1 slack.

Speed: vehicles with the same local structure (pin weight, edge weights, number of separation
slots) form a group; a group's whole tick - linearisation (CasADi AD of the exact step, mapped
over the horizon), QP assembly and the local QP solve (hpipm: a tiny OCP, nx = 8, nu = 4) - is
ONE CasADi Function mapped over the group's vehicles, so the cost is O(n) and one call per group
per sweep. Separation slots that have no vehicle within reach point at a dummy 1 km away
(never binding), so the sparsity never changes with the geometry.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from commander import dq

from .config import MpcConfig
from .model import VehicleModel
from .problem import Layout
from .qp import SOLVER_OPTIONS, QpBackend

log = logging.getLogger(__name__)

SEP_SLOTS = 4  # separation slots per vehicle beyond its graph neighbours (nearest vehicles first)
_DUMMY_OFFSET = np.array([1e3, 0.0, 0.0])  # an unused separation slot: a vehicle 1 km away
_FEAS_TOL = 1e-4  # max constraint residual of a local solution accepted as a real-time step
_COLD = ("hpipm", "piqp")


@dataclass(frozen=True)
class LocalKey:
    """What fixes a local problem's structure: pin weight, neighbour edge weights, extra slots."""

    pin: float
    weights: tuple[float, ...]
    extra: int


class LocalSolver:
    """One vehicle's RTI QP (n_own = 1, neighbour slots as parameters) and its mapped solve."""

    def __init__(self, cfg: MpcConfig, key: LocalKey, model: VehicleModel, solver: str) -> None:
        t0 = time.perf_counter()
        deg, S = len(key.weights), len(key.weights) + key.extra
        lay = Layout(n_own=1, n_nbr=S, pin=(key.pin,),
                     edges=tuple((0, 1 + j, w) for j, w in enumerate(key.weights)),
                     range_pairs=tuple((0, 1 + j) for j in range(deg)),
                     sep_pairs=tuple((0, 1 + j) for j in range(S)))
        qp = QpBackend(cfg, lay, model, solver)
        self.prob, self.slots, self.solver_name = qp.prob, S, solver
        H, W = cfg.horizon, cfg.horizon + 1
        names = ["xbar", "ubar", "xref", "uref", "nbr_e", "nbr_p", "e0"]
        shapes = [(8, W), (6, H), (8, W), (6, H), (8, S * W), (3, S * W), (8, 1)]
        args = [ca.MX.sym(nm, *sh) for nm, sh in zip(names, shapes)]
        z0 = ca.MX.sym("z0", qp.nz)
        h, g, a, lba, uba, c0 = qp.data(*args)
        kw: dict[str, Any] = dict(h=h, g=g, a=a, lba=lba, uba=uba, lbx=ca.DM(self.prob.lbz),
                                  ubx=ca.DM(self.prob.ubz))
        if solver not in _COLD:
            kw["x0"] = z0
        sol = qp.conic.call(kw)
        z = sol["x"]
        az = ca.mtimes(a, z)
        viol = ca.mmax(ca.vertcat(ca.fmax(lba - az, az - uba), ca.DM(self.prob.lbz) - z, z - ca.DM(self.prob.ubz)))
        self.fn = ca.Function("local_rti", args + [z0], [z, sol["cost"] + c0, viol], names + ["z0"],
                              ["z", "cost", "viol"])
        self._maps: dict[int, ca.Function] = {}
        self.build_time = time.perf_counter() - t0

    def mapped(self, count: int) -> ca.Function:
        if count not in self._maps:
            self._maps[count] = self.fn.map(count, "serial")
        return self._maps[count]


class DistributedBackend:
    """Jacobi sweeps over the local problems of an active vehicle set (one layout per set)."""

    def __init__(self, cfg: MpcConfig, adjacency: np.ndarray, pin: np.ndarray, model: VehicleModel,
                 cache: dict[LocalKey, LocalSolver], solver: str | None = None) -> None:
        t0 = time.perf_counter()
        self.cfg, self.model = cfg, model
        self.solver_name = solver or cfg.qp_solver
        n = adjacency.shape[0]
        self.n = n
        self.nbrs = [np.flatnonzero(adjacency[i]) for i in range(n)]
        sep = cfg.d_min is not None
        extra = [min(SEP_SLOTS, n - 1 - len(nb)) if sep else 0 for nb in self.nbrs]
        keys = [LocalKey(float(pin[i]), tuple(float(adjacency[i, j]) for j in self.nbrs[i]), extra[i])
                for i in range(n)]
        groups: dict[LocalKey, list[int]] = {}
        for i, k in enumerate(keys):
            groups.setdefault(k, []).append(i)
        self.groups = []
        for k, members in groups.items():
            if k not in cache:
                cache[k] = LocalSolver(cfg, k, model, self.solver_name)
            self.groups.append((k, np.array(members), cache[k]))
        self.extra = np.array(extra)
        self.z: np.ndarray | None = None
        self._zs: dict[LocalKey, np.ndarray] = {}
        self.reach = (cfg.d_min or 0.0) + 2.0 * float(np.linalg.norm(cfg.v_max)) * cfg.ts * cfg.horizon
        self.build_time = time.perf_counter() - t0

    def reset(self) -> None:
        self._zs.clear()

    def _extra_slots(self, pos: np.ndarray) -> list[np.ndarray]:
        """Per vehicle the nearest non-neighbours within reach (-1 = dummy), ``extra[i]`` each."""
        n = self.n
        if not self.extra.any():
            return [np.zeros(0, int)] * n
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        d[np.arange(n), np.arange(n)] = np.inf
        out = []
        for i in range(n):
            k = self.extra[i]
            if k == 0:
                out.append(np.zeros(0, int))
                continue
            di = d[i].copy()
            di[self.nbrs[i]] = np.inf
            idx = np.argpartition(di, k - 1)[:k] if k < n else np.argsort(di)[:k]
            idx = idx[np.argsort(di[idx])]
            out.append(np.where(di[idx] < self.reach, idx, -1))
        return out

    def solve(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray, xbar: np.ndarray,
              ubar: np.ndarray, sweeps: int = 1, damping: float = 1.0) -> dict[str, Any]:
        """``sweeps`` Jacobi sweeps around the linearisation (xbar, ubar); the first sweep's
        neighbour predictions are xbar itself (the shifted previous plans)."""
        n, H = self.n, self.cfg.horizon
        W = H + 1
        e0 = dq.error(x0, xref[:, 0])
        e_hat = dq.error(xbar, xref)
        p_hat = dq.translation(xbar)
        e_hat[:, 0] = e0
        extra = self._extra_slots(dq.translation(x0))
        slots = [np.concatenate([self.nbrs[i], extra[i]]).astype(int) for i in range(n)]
        E = np.empty((n, W, 8))
        U = np.zeros((n, H, 6))
        cost, slack, worst = 0.0, 0.0, 0.0
        bad: list[int] = []
        for s in range(sweeps):
            cost, slack, worst, bad = 0.0, 0.0, 0.0, []
            for key, mem, loc in self.groups:
                c = mem.size
                sl = np.array([slots[i] for i in mem]).reshape(c, loc.slots)
                dummy = sl < 0
                ne = e_hat[np.where(dummy, 0, sl)]  # (c, S, W, 8)
                npos = p_hat[np.where(dummy, 0, sl)]  # (c, S, W, 3)
                if dummy.any():
                    ne[dummy] = 0.0
                    npos[dummy] = (p_hat[mem][:, None] + _DUMMY_OFFSET)[dummy]
                zprev = self._zs.get(key)
                z0 = (zprev[loc.prob.shift] if zprev is not None and zprev.shape[0] == c
                      else np.zeros((c, loc.prob.z.shape[0])))
                f = loc.mapped(c)
                zs, cs, vs = f(xbar[mem].reshape(-1, 8).T, ubar[mem].reshape(-1, 6).T,
                               xref[mem].reshape(-1, 8).T, uref[mem].reshape(-1, 6).T,
                               ne.reshape(-1, 8).T, npos.reshape(-1, 3).T, e0[mem].T, z0.T)
                zs = np.asarray(zs).T  # (c, nz)
                vs = np.asarray(vs).ravel()
                fin = np.all(np.isfinite(zs), axis=1) & np.isfinite(vs)
                okv = fin & (vs <= _FEAS_TOL)
                bad.extend(int(i) for i in mem[~okv])
                worst = max(worst, float(np.max(np.where(fin, vs, np.inf))))
                zs = np.where(fin[:, None], zs, 0.0)
                self._zs[key] = zs
                prob = loc.prob
                e = zs[:, prob.ix[0]]
                e[:, 0] = e0[mem]
                E[mem] = e
                free = prob.iu[0] >= 0
                u = np.zeros((c, H, 6))
                u[:, free] = zs[:, prob.iu[0][free]]
                U[mem] = u
                cost += float(np.sum(cs))
                if prob.islack.size:
                    slack = max(slack, float(zs[:, prob.islack].max()))
            if s + 1 < sweeps:  # the next sweep sees this sweep's plans (same time, unshifted)
                xs = dq.mul(xref, dq.conj(dq.IDENTITY - E))
                e_hat = damping * E + (1.0 - damping) * e_hat
                p_hat = damping * dq.translation(xs) + (1.0 - damping) * p_hat
        if bad:
            self.reset()
        x = dq.mul(xref, dq.conj(dq.IDENTITY - E))
        ok = not bad
        status = "ok" if ok else (f"local solve failed for {len(bad)} vehicle(s) (slots {bad[:8]}), "
                                  f"max residual {worst:.2e}")
        return {"ok": ok, "status": status, "x": x, "u": U, "slack": slack, "cost": cost,
                "iterations": sweeps}


__all__ = ["DistributedBackend", "LocalSolver", "LocalKey", "SEP_SLOTS", "SOLVER_OPTIONS"]
