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

With a vehicle response each local problem predicts its own vehicle through that vehicle's
response (the centralised sparse QP's formulation, problem.ActualTwist, with one own vehicle):
its response model is part of the local structure, the free response and the input target
parameters of its local problem; the neighbours' predictions are their plans, which flew theirs.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from commander import dq

from .config import MpcConfig
from .conic_buffer import ConicBuffer
from .local_data import LocalData
from .model import VehicleModel
from .problem import Layout, obstacle_slots, response_inputs
from .qp import SOLVER_OPTIONS, QpBackend
from .response import StageModel, TickResponse

log = logging.getLogger(__name__)

SEP_SLOTS = 4  # separation slots per vehicle beyond its graph neighbours (nearest vehicles first)
_DUMMY_OFFSET = np.array([1e3, 0.0, 0.0])  # an unused separation slot: a vehicle 1 km away
_COLD = ("hpipm", "piqp")
COMPAT_OFF = 1e3  # m: the compatibility rows' radius when they are off (no previous plan)
# hpipm's mode on the chained OCP. speed_abs: 1.8x faster than balance (n = 25: 16.6 vs 29.2 ms),
# same iteration count, absolute residuals 1e-8 as in qp.py. With a response balance (the central
# QP's): on a 6-vehicle tick with saturated inputs speed_abs reported success 8.9e-3 m/s from the
# central QP's first input at the Jacobi fixed point, balance 3.8e-6
HPIPM_MODE = "speed_abs"
HPIPM_MODE_RESPONSE = "balance"


@dataclass(frozen=True)
class LocalKey:
    """What fixes a local problem's structure: pin weight, neighbour edge weights, extra slots,
    the own vehicle's response (None: the paper's kinematics; StageModel compares by identity)."""

    pin: float
    weights: tuple[float, ...]
    extra: int
    response: StageModel | None = None
    compat: int = 0  # stages under the compatibility rows (Layout.compat; a vehicle agent's)


class LocalSolver:
    """One vehicle's RTI QP (n_own = 1, neighbour slots as parameters): its symbolic problem and
    the data Function (linearisation + assembly) mapped over a group, outputs as nonzero vectors."""

    def __init__(self, cfg: MpcConfig, key: LocalKey, model: VehicleModel) -> None:
        t0 = time.perf_counter()
        deg, S = len(key.weights), len(key.weights) + key.extra
        lay = Layout(n_own=1, n_nbr=S, pin=(key.pin,),
                     edges=tuple((0, 1 + j, w) for j, w in enumerate(key.weights)),
                     range_pairs=tuple((0, 1 + j) for j in range(deg)),
                     sep_pairs=tuple((0, 1 + j) for j in range(S)), n_obs=cfg.obstacle_slots,
                     compat=key.compat)
        # only its data Function is used (qrqp: cheap to build)
        qp = QpBackend(cfg, lay, model, "qrqp", None if key.response is None else (key.response,))
        self.prob, self.slots = qp.prob, S
        self.h_sp, self.a_sp = qp.conic.sparsity_in("h"), qp.conic.sparsity_in("a")
        self.nz, self.ng = qp.nz, qp.ng
        H, W = cfg.horizon, cfg.horizon + 1
        names = ["xbar", "ubar", "xref", "uref", "nbr_e", "nbr_p", "e0", "obs"]
        shapes = [(8, W), (6, H), (8, W), (6, H), (8, S * W), (3, S * W), (8, 1), (4, cfg.obstacle_slots)]
        if key.response is not None:  # (ubar: the actual twist's plan, uref: the input target)
            names, shapes = names + ["fa"], shapes + [(6, H)]
        if key.compat:  # the previous plan's points and the radii (Layout.compat)
            names, shapes = names + ["prev_p", "prev_r"], shapes + [(3, key.compat), (1, key.compat)]
        args = [ca.MX.sym(nm, *sh) for nm, sh in zip(names, shapes)]
        h, g, a, lba, uba, c0 = qp.data(*args)
        # expanded to SX: one flat instruction list per vehicle, no MX virtual-machine overhead
        self.fn = ca.Function("local_data", args, [h.nz[:], g, a.nz[:], lba, uba, c0], names,
                              ["h", "g", "a", "lba", "uba", "c0"]).expand()
        self._maps: dict[int, ca.Function] = {}
        self.build_time = time.perf_counter() - t0

    def mapped(self, count: int) -> ca.Function:
        if count not in self._maps:
            self._maps[count] = self.fn.map(count, "serial")
        return self._maps[count]


def _chained_ocp(locs: list[LocalSolver]) -> dict[str, list[int]]:
    """hpipm stage dimensions of the stacked local problems: vehicle i's last stage (e_H, nu = 0)
    merges with vehicle i+1's first stage (nx = 0), so the block-diagonal QP is one OCP of n H
    stages of 8 states / ~6 inputs each - a Riccati recursion linear in n."""
    nx, nu, ng = [0], [], []
    for loc in locs:
        o = loc.prob.ocp
        H = o["N"][0]
        nx += o["nx"][1:]  # stages 1..H of this vehicle; stage 0 merges
        nu += o["nu"][:H]
        ng += o["ng"][:H]
    nu.append(0)
    ng.append(0)
    nx = nx[:len(nu)]
    return {"N": len(nu) - 1, "nx": nx, "nu": nu, "ng": ng}


def slot_predictions(ne: np.ndarray, npos: np.ndarray, dummy: np.ndarray,
                     own_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The neighbour-slot parameters of local problems: ``ne`` (..., S, W, 8) and ``npos`` (...,
    S, W, 3) the slots' predicted errors and positions, where ``dummy`` (..., S) an unused
    separation slot, which gets a zero error and a point 1 km from the own predicted positions
    ``own_p`` (..., W, 3): never binding, so the structure stays fixed."""
    if dummy.any():
        ne, npos = ne.copy(), npos.copy()
        ne[dummy] = 0.0
        npos[dummy] = np.broadcast_to(own_p[..., None, :, :] + _DUMMY_OFFSET, npos.shape)[dummy]
    return ne, npos


def unpack_local(zg: np.ndarray, prob: Any, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(E (c, W, 8), U (c, H, 6), the largest slack) of ``c`` local solutions ``zg`` (c, nz) of
    ``prob``; stage 0 of E is the measured error ``e0`` (c, 8)."""
    e = zg[:, prob.ix[0]]
    e[:, 0] = e0
    free = prob.iu[0] >= 0
    u = np.zeros((zg.shape[0], prob.iu.shape[1], 6))
    u[:, free] = zg[:, prob.iu[0][free]]
    slack = float(zg[:, prob.islack].max()) if prob.islack.size else 0.0
    return e, u, slack


def compat_slack(z: np.ndarray, prob: Any) -> float:
    """m: the largest compatibility slack of a local solution ``z`` (0 without the rows)."""
    return float(z[prob.icompat].max()) if prob.icompat.size else 0.0


def local_conic(locs: list[LocalSolver], solver: str, response: bool, name: str) -> Any:
    """The conic of the block-diagonal stack of ``locs`` (one of them: a vehicle's own QP),
    hpipm's stages chained (_chained_ocp)."""
    h_sp = ca.diagcat(*[loc.h_sp for loc in locs])
    a_sp = ca.diagcat(*[loc.a_sp for loc in locs])
    opts = dict(SOLVER_OPTIONS.get(solver, {}))
    if solver == "hpipm":
        opts["hpipm"] = dict(opts["hpipm"], mode=HPIPM_MODE_RESPONSE if response else HPIPM_MODE)
        opts.update(_chained_ocp(locs))
    opts["error_on_fail"] = False
    return ca.conic(name, solver, {"h": h_sp, "a": a_sp}, opts), h_sp, a_sp


def conic_ok(conic: Any, solver: str, zs: np.ndarray) -> tuple[bool, int, str]:
    """(success, iterations, status) of ``conic``'s last solve with solution ``zs``; hpipm's
    iteration cap counts as a bounded-time interior-point iterate (as in qp.py)."""
    st = conic.stats()
    fin = bool(np.all(np.isfinite(zs)))
    ok = bool(st.get("success", False)) and fin
    if not ok and fin and solver == "hpipm" and st.get("return_status") == 1:
        ok = True
    it = int(st.get("iter_count", st.get("iter", st.get("n_iter", 0))) or 0)
    return ok, it, "ok" if ok else str(st.get("return_status", "unknown"))


class LocalProblem:
    """One vehicle's local RTI QP solved on its own, from its own state and its neighbours'
    predictions (a vehicle agent: commander.agent). The very LocalSolver DistributedBackend
    stacks, its own conic: a DistributedBackend tick is these QPs solved side by side."""

    def __init__(self, cfg: MpcConfig, key: LocalKey, model: VehicleModel,
                 cache: dict[LocalKey, LocalSolver], solver: str | None = None,
                 compiled: bool = False) -> None:
        """``compiled``: the QP data by the compiled kernel once the compiler is done
        (local_data.LocalData; a minute of compiling per key the first time, then cached)."""
        t0 = time.perf_counter()
        if key.response is not None:
            raise ValueError("a vehicle agent's local problem has no response model yet")
        if key not in cache:
            cache[key] = LocalSolver(cfg, key, model)
        self.cfg, self.key, self.loc = cfg, key, cache[key]
        self.solver_name = solver or cfg.conic_solver
        self.conic, self.h_sp, self.a_sp = local_conic([self.loc], self.solver_name, False, "netmpc_local")
        self.qp = ConicBuffer(self.conic)  # (its solutions are the conic's, without the conversions)
        self.slots = self.loc.slots
        self.data = LocalData(self.loc.fn, compiled)
        self.z: np.ndarray | None = None
        self.lam_x = np.zeros(self.loc.nz)
        self.lam_a = np.zeros(self.loc.ng)
        self.times = (0.0, 0.0)  # s, the last solve's QP data and its conic (swarm bench's split)
        self.build_time = time.perf_counter() - t0

    def reset(self) -> None:
        self.z = None
        self.lam_x[:] = 0
        self.lam_a[:] = 0

    def solve(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray, xbar: np.ndarray,
              ubar: np.ndarray, nbr_e: np.ndarray, nbr_p: np.ndarray, dummy: np.ndarray,
              obstacles: np.ndarray, compat: tuple[np.ndarray, np.ndarray] | None = None,
              again: bool = False) -> dict[str, Any]:
        """One vehicle's tick: ``x0`` (8,), ``xref``/``xbar`` (W, 8), ``uref``/``ubar`` (H, 6),
        its slots' predictions ``nbr_e`` (S, W, 8), ``nbr_p`` (S, W, 3) (graph neighbours first,
        in the key's order, then the separation slots; ``dummy`` (S,) the unused ones) and its
        ``obstacles`` slots (n_obs, 4). ``compat`` (a key with compatibility rows): the points
        (C, 3) stages 1..C stay near and the radii (C,). ``again``: a later sweep of the same
        tick (warm-started from the last solution as it is, not shifted a stage). Returns
        DistributedBackend.solve's dict for one vehicle, with "e" (1, W, 8) the predicted errors
        and "compat_slack" (m) the largest compatibility slack."""
        loc, prob = self.loc, self.loc.prob
        e0 = dq.error(x0, xref[0])
        ne, npos = slot_predictions(nbr_e, nbr_p, dummy, dq.translation(xbar))
        t0 = time.perf_counter()
        h, g, a, lba, uba, c0 = self.data(xbar.T, ubar.T, xref.T, uref.T, ne.reshape(-1, 8).T,
                                          npos.reshape(-1, 3).T, e0[:, None], obstacles.reshape(-1, 4).T,
                                          *self._compat_args(compat))
        kw: dict[str, Any] = dict(h=h, g=g, a=a, lba=lba, uba=uba, lbx=prob.lbz, ubx=prob.ubz)
        if self.solver_name not in _COLD:
            warm = np.zeros(loc.nz) if self.z is None else (self.z if again else self.z[prob.shift])
            kw.update(x0=warm, lam_x0=self.lam_x, lam_a0=self.lam_a)
        t1 = time.perf_counter()
        sol = self.qp(**kw)
        self.times = (t1 - t0, time.perf_counter() - t1)
        zs = sol["x"].copy()
        ok, it, status = conic_ok(self.qp, self.solver_name, zs)
        if not ok:
            self.reset()
            return {"ok": False, "status": status, "iterations": it}
        self.z = zs
        self.lam_x = sol["lam_x"].copy()
        self.lam_a = sol["lam_a"].copy()
        E, U, slack = unpack_local(zs[None], prob, e0[None])
        x = dq.mul(xref[None], dq.conj(dq.IDENTITY - E))
        return {"ok": True, "status": "ok", "x": x, "u": U, "e": E, "slack": slack,
                "compat_slack": compat_slack(zs, prob),
                "cost": float(sol["cost"][0]) + float(np.sum(c0)), "iterations": it}

    def _compat_args(self, compat: tuple[np.ndarray, np.ndarray] | None) -> list[np.ndarray]:
        """The compatibility parameters (prev_p (3, C), prev_r (1, C)) of a key with the rows;
        without ``compat`` the rows are off (a radius no plan reaches)."""
        C = self.key.compat
        if not C:
            if compat is not None:
                raise ValueError("compatibility points for a local problem without the rows")
            return []
        if compat is None:
            return [np.zeros((3, C)), np.full((1, C), COMPAT_OFF)]
        pts, radii = compat
        return [np.asarray(pts, float).T, np.asarray(radii, float)[None]]


class DistributedBackend:
    """Jacobi sweeps over the local problems of an active vehicle set: all local QPs stacked
    into one block-diagonal QP (fixed sparsity, built once) and solved by ONE conic call."""

    def __init__(self, cfg: MpcConfig, adjacency: np.ndarray, pin: np.ndarray, model: VehicleModel,
                 cache: dict[LocalKey, LocalSolver], solver: str | None = None,
                 response: Sequence[StageModel] | None = None) -> None:
        """``response``: per vehicle its StageModel (response.py); ``solve`` then needs the tick's
        TickResponse."""
        t0 = time.perf_counter()
        self.cfg, self.model = cfg, model
        self.solver_name = solver or cfg.conic_solver
        n = adjacency.shape[0]
        self.n = n
        self.nbrs = [np.flatnonzero(adjacency[i]) for i in range(n)]
        sep = cfg.d_min is not None
        extra = [min(SEP_SLOTS, n - 1 - len(nb)) if sep else 0 for nb in self.nbrs]
        if response is not None and len(response) != n:
            raise ValueError(f"response stage models for {len(response)} vehicles, want {n}")
        self.response = None if response is None else tuple(response)
        keys = [LocalKey(float(pin[i]), tuple(float(adjacency[i, j]) for j in self.nbrs[i]), extra[i],
                         None if response is None else response[i]) for i in range(n)]
        groups: dict[LocalKey, list[int]] = {}
        for i, k in enumerate(keys):
            groups.setdefault(k, []).append(i)
        self.groups = []  # (members, local solver, z offset of the group, offsets into h/a/g nz)
        locs: list[LocalSolver] = []
        off = np.zeros(3, int)
        for k, members in groups.items():
            if k not in cache:
                cache[k] = LocalSolver(cfg, k, model)
            loc = cache[k]
            c = len(members)
            self.groups.append((np.array(members), loc, int(off[0]), int(off[1])))
            off += c * np.array([loc.nz, loc.ng, 0])
            locs += [loc] * c
        self.nz, self.ng = int(off[0]), int(off[1])
        self.extra = np.array(extra)
        self.conic, self.h_sp, self.a_sp = local_conic(locs, self.solver_name, response is not None,
                                                       "netmpc_dmpc")
        self.lbz = np.concatenate([loc.prob.lbz for loc in locs])
        self.ubz = np.concatenate([loc.prob.ubz for loc in locs])
        # one data Function for all groups: one call per sweep
        ins, outs = [], [[] for _ in range(6)]
        for mem, loc, _, _ in self.groups:
            f = loc.mapped(mem.size)
            a_in = [ca.MX.sym(f"{nm}_{len(ins)}", f.size1_in(j), f.size2_in(j))
                    for j, nm in enumerate(f.name_in())]
            ins += a_in
            res = f(*a_in)
            for j in range(6):
                outs[j].append(ca.vec(res[j]))
        self.data = ca.Function("dmpc_data", ins, [ca.vertcat(*o) for o in outs])
        self.z: np.ndarray | None = None
        self.lam_x = np.zeros(self.nz)
        self.lam_a = np.zeros(self.ng)
        self.shift = np.concatenate([off_z + np.arange(mem.size)[:, None] * loc.nz + loc.prob.shift[None]
                                     for mem, loc, off_z, _ in self.groups], axis=None).ravel()
        self.reach = (cfg.d_min or 0.0) + 2.0 * float(np.linalg.norm(cfg.v_max)) * cfg.ts * cfg.horizon
        self.obstacle_reach = float(np.linalg.norm(cfg.v_max)) * cfg.ts * cfg.horizon  # (static obstacles)
        self.build_time = time.perf_counter() - t0
        log.debug("distributed backend: %d vehicles in %d groups, %d vars, built in %.3f s", n,
                  len(self.groups), self.nz, self.build_time)

    def reset(self) -> None:
        self.z = None
        self.lam_x[:] = 0
        self.lam_a[:] = 0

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
              ubar: np.ndarray, sweeps: int = 1, damping: float = 1.0,
              obstacles: np.ndarray | None = None, response: TickResponse | None = None,
              held: np.ndarray | None = None) -> dict[str, Any]:
        """``sweeps`` Jacobi sweeps around the linearisation (xbar, ubar); the first sweep's
        neighbour predictions are xbar itself (the shifted previous plans), and for the vehicles
        ``held`` (n bools: no plan yet, xbar their pose) their current error. ``obstacles`` (k, 4):
        each vehicle's nearest cfg.obstacle_slots within reach enter its local problem (how many
        more were within reach: the result's "obstacles_left"). ``response``: the tick's
        prediction (a backend built with one; ubar the commands' plan, as QpBackend.solve's)."""
        n, H = self.n, self.cfg.horizon
        lin_u, cost_u, fa = response_inputs(self.response, response, ubar, uref)
        W = H + 1
        e0, here = dq.error(x0, xref[:, 0]), dq.translation(x0)
        e_hat = dq.error(xbar, xref)
        p_hat = dq.translation(xbar)
        e_hat[:, 0] = e0
        # The neighbours' predictions as the agents shift a plan (exchange.Plan.shifted): the last
        # *error* repeated, not the last pose, which would have each neighbour stop at the horizon
        # while its reference flies on and hold a moving chain's followers back; a vehicle without
        # a plan at its current error (an agent's announce; its xbar already holds its position)
        e_hat[:, -1] = e_hat[:, -2]
        if held is not None:
            e_hat[held] = e0[held, None]
        obs, left = obstacle_slots(here, obstacles, self.cfg.obstacle_slots, self.obstacle_reach)
        extra = self._extra_slots(here)
        slots = [np.concatenate([self.nbrs[i], extra[i]]).astype(int) for i in range(n)]
        fixed = []
        for mem, loc, _, _ in self.groups:
            sl = np.array([slots[i] for i in mem]).reshape(mem.size, loc.slots)
            fixed.append((sl, sl < 0, [xbar[mem].reshape(-1, 8).T, lin_u[mem].reshape(-1, 6).T,
                                       xref[mem].reshape(-1, 8).T, cost_u[mem].reshape(-1, 6).T],
                          [] if fa is None else [fa[mem].reshape(-1, 6).T]))
        E = np.empty((n, W, 8))
        U = np.zeros((n, H, 6))
        cost, slack, it, ok, status = 0.0, 0.0, 0, True, "ok"
        for s in range(sweeps):
            args = []
            for (mem, _, _, _), (sl, dummy, base, free_resp) in zip(self.groups, fixed):
                ne, npos = slot_predictions(e_hat[np.where(dummy, 0, sl)], p_hat[np.where(dummy, 0, sl)],
                                            dummy, p_hat[mem])
                args += base + [ne.reshape(-1, 8).T, npos.reshape(-1, 3).T, e0[mem].T,
                                obs[mem].reshape(-1, 4).T] + free_resp
            h, g, a, lba, uba, c0 = self.data(*args)
            kw: dict[str, Any] = dict(h=ca.DM(self.h_sp, h), g=g, a=ca.DM(self.a_sp, a), lba=lba, uba=uba,
                                      lbx=self.lbz, ubx=self.ubz)
            if self.solver_name not in _COLD:
                kw.update(x0=self.z[self.shift] if self.z is not None else np.zeros(self.nz),
                          lam_x0=self.lam_x, lam_a0=self.lam_a)
            sol = self.conic(**kw)
            zs = np.asarray(sol["x"]).ravel()
            ok, its, status = conic_ok(self.conic, self.solver_name, zs)
            it += its
            if not ok:
                break
            self.z = zs
            self.lam_x = np.asarray(sol["lam_x"]).ravel()
            self.lam_a = np.asarray(sol["lam_a"]).ravel()
            cost = float(sol["cost"]) + float(np.sum(np.asarray(c0)))
            for mem, loc, off_z, _ in self.groups:
                zg = zs[off_z:off_z + mem.size * loc.nz].reshape(mem.size, loc.nz)
                E[mem], U[mem], sl_max = unpack_local(zg, loc.prob, e0[mem])
                slack = max(slack, sl_max)
            if s + 1 < sweeps:  # the next sweep sees this sweep's plans (same time, unshifted)
                xs = dq.mul(xref, dq.conj(dq.IDENTITY - E))
                e_hat = damping * E + (1.0 - damping) * e_hat
                p_hat = damping * dq.translation(xs) + (1.0 - damping) * p_hat
        if not ok:
            self.reset()
        x = dq.mul(xref, dq.conj(dq.IDENTITY - E))
        return {"ok": ok, "status": status, "x": x, "u": U, "slack": slack, "cost": cost, "iterations": it,
                "obstacles_left": left}


__all__ = ["COMPAT_OFF", "DistributedBackend", "LocalProblem", "LocalSolver", "LocalKey", "SEP_SLOTS",
           "compat_slack", "slot_predictions", "unpack_local"]
