"""One builder for the Net-MPC problem, shared by both backends and by future local solvers.

``build_problem`` writes the cost and constraints of DESIGN section 4 symbolically (SX) for a
set of *own* vehicles, with optional *neighbour* vehicles whose predicted trajectories enter as
parameters (DESIGN section 8: the centralised problem is the case without neighbours; one
vehicle's local problem in a Jacobi / ADMM scheme is the case with one own vehicle).

mode "exact": dynamics dq.step and positions dq.translation as they are (the ipopt NLP).
mode "linear": both linearised around a given trajectory (xbar, ubar) using the Jacobians of the
model Functions (the real-time-iteration QP); the result is then a QP in z.

Decision vector, stage-major (hpipm order): [x_0 u_0 | x_1 u_1 s_1 | ... | x_H s_H], with x_k,
u_k stacked over own vehicles and s_k the state-constraint slacks of stage k. Constraint rows in
the same stage order: [gap_0 | gap_1 con_1 | ... | con_H].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from commander import dq

from .config import MpcConfig
from .model import VehicleModel
from .response import StageModel, TickResponse

INF = np.inf
# the compatibility rows' L1 weight as a share of slack_weight: softer than separation, the
# geofence and the obstacles, which keep the full weight, so they win a conflict
COMPAT_WEIGHT = 0.5


@dataclass(frozen=True)
class Layout:
    """Which vehicles a problem owns and how they are coupled.

    Vehicle references inside a layout are *slots*: 0..n_own-1 are own vehicles,
    n_own..n_own+n_nbr-1 neighbours (fixed, predicted trajectories as parameters).
    """

    n_own: int
    n_nbr: int = 0
    pin: tuple[float, ...] = ()  # tracking-weight multiplier per own vehicle
    edges: tuple[tuple[int, int, float], ...] = ()  # (a, b, weight) formation edges, a own
    range_pairs: tuple[tuple[int, int], ...] = ()  # |p_a - p_b| <= d_max, a own
    sep_pairs: tuple[tuple[int, int], ...] = ()  # |p_a - p_b| >= d_min, a own
    n_obs: int = 0  # obstacle slots per own vehicle: |p_i - c| >= r, (c, r) a parameter per slot
    # stages 1..compat of each own vehicle kept within a per-axis radius of its previously
    # published plan at the same times (parameters prev_p, prev_r; soft): a vehicle agent's
    # compatibility constraint (commander.agent.compat). 0: none (the centralised problem)
    compat: int = 0


@dataclass
class Problem:
    """Symbolic problem plus the index maps the backends need to read a solution."""

    z: ca.SX
    params: dict[str, ca.SX]
    cost: ca.SX
    g: ca.SX
    lbg: np.ndarray
    ubg: np.ndarray
    lbz: np.ndarray
    ubz: np.ndarray
    ix: np.ndarray  # (n_own, H+1, 8) indices of the states in z
    iu: np.ndarray  # (n_own, H, 6) indices of the inputs in z
    islack: np.ndarray  # indices of all slacks in z
    shift: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # z index of the next stage
    ocp: dict[str, list[int]] | None = None  # stage dimensions N, nx, nu, ng (hpipm structure)
    # with a response: per own vehicle the (H - 1, nr) indices of its response states xi_1..xi_{H-1}
    ixi: tuple[np.ndarray, ...] = ()
    icompat: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # the compatibility slacks


def _col(i: int, k: int, width: int) -> int:
    return i * width + k


class _Variables:
    """Symbols stacked in the order added (decision variables or constraint rows), with their
    bounds and their indices in the stacked vector."""

    def __init__(self) -> None:
        self.syms: list = []
        self.lb: list[float] = []
        self.ub: list[float] = []
        self.count = 0

    def add(self, sym: Any, lo: Any, hi: Any) -> np.ndarray:
        size = sym.shape[0]
        self.syms.append(sym)
        self.lb.extend(np.broadcast_to(lo, size))
        self.ub.extend(np.broadcast_to(hi, size))
        idx = np.arange(self.count, self.count + size)
        self.count += size
        return idx


class ActualTwist:
    """The own vehicles' twist that drives their DQ step, in a stage-wise problem.

    Without a response, the command itself (the paper's kinematics: the problem as it always
    was). With one, each vehicle's actual twist ua = G U + f (response.py) through its StageModel:
    ua_k = C xi_k + D u_k + f_k, with the response states xi_1..xi_{H-1} decision variables of
    their stage and xi_{k+1} = A xi_k + B u_k rows after its DQ gaps (xi_0 = 0: the response
    state's and the disturbance's part is the free response, parameter "fa" (6, n H), free
    components only). The condensed backend eliminates the same map as G (condensed.py); here
    each stage couples only the next, as hpipm's Riccati recursion wants."""

    def __init__(self, stages: Sequence[StageModel] | None, n: int, H: int, free: np.ndarray,
                 params: dict[str, ca.SX]) -> None:
        self.stages, self.free = stages, [int(c) for c in free]
        self.xi: list[list[Any]] = []
        if stages is None:
            return
        if len(stages) != n:
            raise ValueError(f"response stage models for {len(stages)} vehicles, want {n}")
        for st in stages:
            if st.b.shape[1] != len(self.free):
                raise ValueError(f"a response stage model over {st.b.shape[1]} inputs, want {len(self.free)}")
        params["fa"] = self._fa = ca.SX.sym("fa", 6, n * H)
        self.H = H
        self.xi = [[None] + [ca.SX.sym(f"xi{i}_{k}", st.nr) if st.nr else None for k in range(1, H)]
                   for i, st in enumerate(stages)]

    @property
    def states(self) -> int:
        """Response states per stage 1..H-1, all own vehicles."""
        return 0 if self.stages is None else sum(st.nr for st in self.stages)

    def variables(self, i: int, k: int) -> Any:
        """Vehicle i's response state at stage k (None: none, xi_0, or past H - 1)."""
        return self.xi[i][k] if self.stages is not None and 0 < k < self.H else None

    def twist(self, i: int, k: int, uf: Any) -> Any:
        """(6,) the actual twist of vehicle i over period k under the free commands uf (mf,) (with a
        response; without one the builders keep their command as it was)."""
        free = self.free
        st = self.stages[i]
        ua = ca.DM(st.d) * uf + self._fa[free, i * self.H + k]
        if k and st.nr:
            ua += ca.mtimes(ca.DM(st.c), self.xi[i][k])
        return ca.vertcat(*[ua[free.index(c)] if c in free else ca.SX(0) for c in range(6)])

    def gap(self, i: int, k: int, uf: Any) -> Any:
        """A xi_k + B u_k - xi_{k+1} of vehicle i (None: no state at k + 1)."""
        nxt = self.variables(i, k + 1)
        if nxt is None:
            return None
        st = self.stages[i]
        out = ca.mtimes(ca.DM(st.b), uf) - nxt
        return out if k == 0 else out + ca.mtimes(ca.DM(st.a), self.xi[i][k])


def response_inputs(stages: Sequence[StageModel] | None, response: TickResponse | None, ubar: np.ndarray,
                    uref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(the linearisation's inputs, the input cost's reference, the free response fa or None),
    each (n, H, 6), of a sparse problem built with ``stages`` (None: without a response) for the
    tick's ``response``: with one, the actual twist of the commands' plan ubar, the input target
    (TickResponse.target; uref when the input cost has none) and the free response."""
    if (stages is None) != (response is None):
        raise ValueError("a problem built with a response needs the tick's response, and one built "
                         "without cannot take it")
    if response is None:
        return ubar, uref, None
    return response.actual(ubar), uref if response.target is None else response.target, response.f


def warm_response_states(z: np.ndarray, prob: Problem, stages: Sequence[StageModel] | None,
                         free: np.ndarray) -> None:
    """A start ``z`` of ``prob`` (shifted or formed) made consistent in the response states: each
    vehicle's forced by the start's own commands (components ``free``). (A shifted xi is not: each
    tick's xi start at 0, the last tick's first command is in the free response now.)"""
    if stages is None:
        return
    for i, (idx, st) in enumerate(zip(prob.ixi, stages)):
        if idx.size:
            z[idx] = st.forced(z[prob.iu[i][:, free]])[1:]


def build_problem(cfg: MpcConfig, lay: Layout, model: VehicleModel, mode: str,
                  response: Sequence[StageModel] | None = None) -> Problem:
    """Cost and constraints for ``lay`` (see module docstring). Parameters, by name:

    x0 (8, n_own), xref (8, n_own (H+1)), uref (6, n_own H), nbr_x and nbr_xref (8, n_nbr (H+1)),
    obs (4, n_own n_obs) the obstacle slots (as build_linear_problem's);
    in "linear" mode also xbar (8, n_own (H+1)), ubar (6, n_own H), f (8, n_own H),
    A (8, 8 n_own H), B (8, 6 n_own H). Columns are vehicle-major: column i (H+1) + k.
    ``response``: per own vehicle its StageModel: the step is driven by the actual twist
    (ActualTwist, parameter fa; in "linear" mode ubar is then the actual twist's plan).
    """
    H, n, m, K = cfg.horizon, lay.n_own, lay.n_nbr, lay.n_obs
    W = H + 1
    linear = mode == "linear"
    P = {
        "x0": ca.SX.sym("x0", 8, n),
        "xref": ca.SX.sym("xref", 8, n * W),
        "uref": ca.SX.sym("uref", 6, n * H),
        "nbr_x": ca.SX.sym("nbr_x", 8, m * W),
        "nbr_xref": ca.SX.sym("nbr_xref", 8, m * W),
        "obs": ca.SX.sym("obs", 4, n * K),
    }
    if linear:
        P.update(
            xbar=ca.SX.sym("xbar", 8, n * W),
            ubar=ca.SX.sym("ubar", 6, n * H),
            f=ca.SX.sym("f", 8, n * H),
            A=ca.SX.sym("A", 8, 8 * n * H),
            B=ca.SX.sym("B", 8, 6 * n * H),
        )
    box = cfg.z_min is not None or cfg.geofence is not None
    pairs = sorted(set(lay.range_pairs if cfg.d_max is not None else ()) |
                   set(lay.sep_pairs if cfg.d_min is not None else ()))
    rng, sep = set(lay.range_pairs), set(lay.sep_pairs)

    # ---- decision variables, stage-major
    X = [[ca.SX.sym(f"x{i}_{k}", 8) for k in range(W)] for i in range(n)]
    U = [[ca.SX.sym(f"u{i}_{k}", 6) for k in range(H)] for i in range(n)]
    Sb = [[ca.SX.sym(f"sb{i}_{k}") for k in range(W)] for i in range(n)] if box else None
    Sp = [[ca.SX.sym(f"sp{j}_{k}") for k in range(W)] for j in range(len(pairs))]
    So = [[ca.SX.sym(f"so{j}_{k}") for k in range(W)] for j in range(n * K)]
    zv = _Variables()
    add = zv.add
    ix = np.zeros((n, W, 8), int)
    iu = np.zeros((n, H, 6), int)
    isl: list[int] = []
    umax = np.array(cfg.u_max, float)
    free = np.flatnonzero(umax > 0)
    tw = ActualTwist(response, n, H, free, P)
    ixi: list[list[np.ndarray]] = [[] for _ in range(n)]

    for k in range(W):
        for i in range(n):
            ix[i, k] = add(X[i][k], -INF, INF)  # x_0 is fixed per tick through its bounds
        for i in range(n):
            if tw.variables(i, k) is not None:
                ixi[i].append(add(tw.variables(i, k), -INF, INF))
        if k < H:
            for i in range(n):
                iu[i, k] = add(U[i][k], -umax, umax)
        if k >= 1:
            if box:
                for i in range(n):
                    isl.extend(add(Sb[i][k], 0.0, INF))
            for j in range(len(pairs)):
                isl.extend(add(Sp[j][k], 0.0, INF))
            for j in range(n * K):
                isl.extend(add(So[j][k], 0.0, INF))
    z = ca.vertcat(*zv.syms)

    # ---- helpers on own / neighbour slots
    def xref_of(a, k):
        return P["xref"][:, _col(a, k, W)] if a < n else P["nbr_xref"][:, _col(a - n, k, W)]

    def err(a, k):
        if a < n:
            return dq.error(X[a][k], xref_of(a, k))
        return dq.error(P["nbr_x"][:, _col(a - n, k, W)], xref_of(a, k))

    def pos(a, k):
        if a >= n:
            return dq.translation(P["nbr_x"][:, _col(a - n, k, W)])
        if not linear:
            return dq.translation(X[a][k])
        xb = P["xbar"][:, _col(a, k, W)]
        pb, J = model.pos(xb)
        return pb + ca.mtimes(J, X[a][k] - xb)

    def pos_bar(a, k):
        if a >= n:
            return dq.translation(P["nbr_x"][:, _col(a - n, k, W)])
        return model.pos(P["xbar"][:, _col(a, k, W)])[0]

    # ---- cost
    J = 0
    for k in range(1, W):
        wk = cfg.terminal_weight if k == H else 1.0
        E = [err(a, k) for a in range(n + m)]
        for i in range(n):
            w = cfg.q * lay.pin[i] if lay.pin else cfg.q
            if w:
                J += wk * w * ca.sumsqr(E[i])
        for a, b, w in lay.edges:
            J += wk * cfg.formation_weight * w * ca.sumsqr(E[a] - E[b])
    for i in range(n):
        for k in range(H):
            du = U[i][k] - P["uref"][:, _col(i, k, H)] if cfg.input_cost == "deviation" else U[i][k]
            J += cfg.r * ca.sumsqr(du)
    slacks = [Sb[i][k] for i in range(n) for k in range(1, W)] if box else []
    slacks += [Sp[j][k] for j in range(len(pairs)) for k in range(1, W)]
    slacks += [So[j][k] for j in range(n * K) for k in range(1, W)]
    if slacks:
        s = ca.vertcat(*slacks)
        J += cfg.slack_weight * ca.sum1(s) + 1e-6 * ca.sumsqr(s)  # tiny quadratic keeps H PD

    # ---- constraints, stage order [gap_k con_k]
    gv = _Variables()  # constraint rows stack exactly like variables: expression + bounds
    con = gv.add

    lo_box = np.full(3, -INF)
    hi_box = np.full(3, INF)
    if cfg.geofence is not None:
        lo_box, hi_box = np.array(cfg.geofence[0], float), np.array(cfg.geofence[1], float)
    if cfg.z_min is not None:
        lo_box[2] = max(lo_box[2], cfg.z_min)
    for k in range(W):
        if k < H:
            ua = [U[i][k] if response is None else tw.twist(i, k, U[i][k][list(free)]) for i in range(n)]
            for i in range(n):
                if linear:
                    c = _col(i, k, H)
                    A = P["A"][:, 8 * c:8 * c + 8]
                    B = P["B"][:, 6 * c:6 * c + 6]
                    nxt = (P["f"][:, c] + ca.mtimes(A, X[i][k] - P["xbar"][:, _col(i, k, W)])
                           + ca.mtimes(B, ua[i] - P["ubar"][:, c]))
                else:
                    nxt = model.step(X[i][k], ua[i])
                con(X[i][k + 1] - nxt, 0.0, 0.0)
            for i in range(n):
                gap = tw.gap(i, k, U[i][k][list(free)])
                if gap is not None:
                    con(gap, 0.0, 0.0)
        if k < 1:
            continue
        if box:
            for i in range(n):
                p = pos(i, k)
                for ax in range(3):
                    if np.isfinite(lo_box[ax]):
                        con(p[ax] + Sb[i][k], lo_box[ax], INF)
                    if np.isfinite(hi_box[ax]):
                        con(p[ax] - Sb[i][k], -INF, hi_box[ax])
        for j, (a, b) in enumerate(pairs):
            d = pos(a, k) - pos(b, k)
            if linear:  # half-space around the linearisation trajectory
                db = pos_bar(a, k) - pos_bar(b, k)
                dist = ca.dot(db, d) / ca.sqrt(ca.sumsqr(db) + 1e-12)
            else:
                dist = ca.sqrt(ca.sumsqr(d) + 1e-12)
            if (a, b) in rng and cfg.d_max is not None:
                con(dist - Sp[j][k], -INF, cfg.d_max)
            if (a, b) in sep and cfg.d_min is not None:
                con(dist + Sp[j][k], cfg.d_min, INF)
        for i in range(n):
            for j in range(K):
                c, r = P["obs"][:3, i * K + j], P["obs"][3, i * K + j]
                d = pos(i, k) - c
                if linear:
                    db = pos_bar(i, k) - c
                    dist = ca.dot(db, d) / ca.sqrt(ca.sumsqr(db) + 1e-12)
                else:
                    dist = ca.sqrt(ca.sumsqr(d) + 1e-12)
                con(dist - r + So[i * K + j][k], 0.0, INF)
    g = ca.vertcat(*gv.syms) if gv.syms else ca.SX(0, 1)

    # ---- shift map: variable of stage k <- same variable of stage k+1 (last stage repeated)
    shift = np.arange(zv.count)
    for i in range(n):
        shift[ix[i, :-1].ravel()] = ix[i, 1:].ravel()
        shift[ix[i, -1]] = ix[i, -1]
        shift[iu[i, :-1].ravel()] = iu[i, 1:].ravel()
        shift[iu[i, -1]] = iu[i, -1]
    iresp = _response_indices(ixi, tw)
    return Problem(z, P, J, g, np.array(gv.lb, float), np.array(gv.ub, float), np.array(zv.lb, float),
                   np.array(zv.ub, float), ix, iu, np.array(isl, int), shift, ixi=iresp)


def _response_indices(ixi: list[list[np.ndarray]], tw: ActualTwist) -> tuple[np.ndarray, ...]:
    """Per own vehicle the (H - 1, nr) z indices of its response states (empty without a response;
    not shifted: a warm start forms them, warm_response_states)."""
    if tw.stages is None:
        return ()
    return tuple(np.array(rows, int).reshape(tw.H - 1, st.nr) for rows, st in zip(ixi, tw.stages))


def layout_for(adjacency: np.ndarray, pin: np.ndarray, sep_pairs: tuple[tuple[int, int], ...] = (),
               n_obs: int = 0) -> Layout:
    """Centralised layout (no neighbours) from a (sub)graph's adjacency and pin weights."""
    n = adjacency.shape[0]
    edges = tuple((a, b, float(adjacency[a, b])) for a in range(n) for b in range(a + 1, n)
                  if adjacency[a, b] != 0)
    return Layout(n_own=n, pin=tuple(float(p) for p in pin), edges=edges,
                  range_pairs=tuple((a, b) for a, b, _ in edges), sep_pairs=tuple(sep_pairs), n_obs=n_obs)


DUMMY_OBSTACLE = np.array([1e3, 0.0, 0.0, 0.0])  # an unused obstacle slot: a point 1 km from its vehicle


def obstacle_slots(pos: np.ndarray, obstacles: np.ndarray | None, slots: int,
                   reach: float) -> tuple[np.ndarray, int]:
    """(m, slots, 4) per vehicle (positions ``pos`` (m, 3)) the nearest ``slots`` obstacles [x,
    y, z, r] whose surface is within ``reach``, nearest first, unused slots a point 1 km away
    (never binding: the sparsity stays fixed); and how many within reach had no slot."""
    out = np.broadcast_to(DUMMY_OBSTACLE, (len(pos), slots, 4)).copy()
    out[..., :3] += pos[:, None]
    if obstacles is None or not len(obstacles):
        return out, 0
    d = pos[:, None] - obstacles[None, :, :3]
    gap = np.sqrt(np.vecdot(d, d)) - obstacles[:, 3]  # (m, k) to each surface
    near = gap < reach
    left = int(np.maximum(near.sum(axis=1) - slots, 0).sum())
    order = np.argsort(np.where(near, gap, np.inf), axis=1)[:, :slots]
    take = np.take_along_axis(near, order, axis=1)  # (m, <= slots)
    i, j = np.nonzero(take)
    out[i, j] = obstacles[order[i, j]]
    return out, left


def build_linear_problem(cfg: MpcConfig, lay: Layout,
                         response: Sequence[StageModel] | None = None) -> Problem:
    """The RTI QP in error coordinates e = 1 - x* x_d (see model.error_state_linearisation).

    In e the stage cost is e^T (Q_pin + gamma L (x) I8) e: a *constant*, block-sparse Hessian
    (I8 blocks), instead of dense G_i^T G_j blocks in x. Variables, stage-major (hpipm order):
    [e_0 u_0 s_0 | ... | e_{H-1} u_{H-1} s_{H-1} | e_H] with s_k the slacks of the state
    constraints at k+1, which are written through stage k (p_{k+1} = Pa e_k + Pb u_k + pc). Rows:
    [gap_0 con_0 | ... | gap_{H-1} con_{H-1}], gap_k: Ae e_k + Be u_k + ce - e_{k+1} = 0.
    Parameters (columns i H + k): Ae, Be, ce, Pa, Pb, pc, pb1, uref; neighbours: nbr_e (8, m (H+1))
    their predicted errors, nbr_p (3, m (H+1)) their predicted positions; obstacles: obs (4,
    n n_obs), column i n_obs + j vehicle i's slot j [c; r] (kept out of: a half-space from the
    linearisation point's position, like the pairs', with a slack per stage of its own).
    With ``lay.compat`` = C > 0: prev_p (3, n C) and prev_r (1, n C), column i C + k the point
    vehicle i's stage k + 1 must stay near and the radius: |p_{k+1} - prev_p|_inf <= prev_r + s
    per axis (box rows, linear: the QP stays a QP), one slack per stage at COMPAT_WEIGHT of the
    L1 weight, so a conflict with separation or the geofence gives way here first.

    ``response``: per own vehicle its StageModel: Be and Pb then act on the actual twist
    (ActualTwist; parameter fa, the linearisation at the actual twist's plan), each stage's
    states [e_k xi_k] and its gap rows [e gaps, xi gaps] (the QP of the condensed backend with
    a response, in stage form).
    """
    H, n, m, K = cfg.horizon, lay.n_own, lay.n_nbr, lay.n_obs
    W = H + 1
    P = {
        "Ae": ca.SX.sym("Ae", 8, 8 * n * H), "Be": ca.SX.sym("Be", 8, 6 * n * H),
        "ce": ca.SX.sym("ce", 8, n * H), "Pa": ca.SX.sym("Pa", 3, 8 * n * H),
        "Pb": ca.SX.sym("Pb", 3, 6 * n * H), "pc": ca.SX.sym("pc", 3, n * H),
        "pb1": ca.SX.sym("pb1", 3, n * H), "uref": ca.SX.sym("uref", 6, n * H),
        "nbr_e": ca.SX.sym("nbr_e", 8, m * W), "nbr_p": ca.SX.sym("nbr_p", 3, m * W),
        "e0": ca.SX.sym("e0", 8, n), "obs": ca.SX.sym("obs", 4, n * K),
    }
    C = min(lay.compat, H)
    if C:
        P.update(prev_p=ca.SX.sym("prev_p", 3, n * C), prev_r=ca.SX.sym("prev_r", 1, n * C))
    box = cfg.z_min is not None or cfg.geofence is not None
    pairs = sorted(set(lay.range_pairs if cfg.d_max is not None else ()) |
                   set(lay.sep_pairs if cfg.d_min is not None else ()))
    rng, sep = set(lay.range_pairs), set(lay.sep_pairs)
    # e_0 is the measured error: a parameter, not a variable (a variable fixed by lb = ub bounds
    # is degenerate for interior-point QP solvers and costs them many iterations)
    E = [[P["e0"][:, i]] + [ca.SX.sym(f"e{i}_{k}", 8) for k in range(1, W)] for i in range(n)]
    umax = np.array(cfg.u_max, float)
    # inputs bounded to 0 (roll/pitch rates of a multirotor) are not variables at all: fewer
    # variables, and no lb = ub rows that interior-point solvers handle badly
    free = np.flatnonzero(umax > 0)
    Uf = [[ca.SX.sym(f"u{i}_{k}", free.size) for k in range(H)] for i in range(n)]
    U = [[ca.vertcat(*[Uf[i][k][list(free).index(c)] if c in free else ca.SX(0) for c in range(6)])
          for k in range(H)] for i in range(n)]
    tw = ActualTwist(response, n, H, free, P)
    ixi: list[list[np.ndarray]] = [[] for _ in range(n)]
    # one slack per stage and constraint kind, shared by all its rows: the L1 penalty stays exact
    # (zero slack whenever the linearised constraints can be met) and the stage keeps 4 n + 2
    # variables instead of 5 n + n_pairs, which is what the Riccati cost of hpipm grows with
    sbk = [ca.SX.sym(f"sb_{k}") for k in range(H)]
    spk = [ca.SX.sym(f"sp_{k}") for k in range(H)]
    sok = [ca.SX.sym(f"so_{k}") for k in range(H)]
    sck = [ca.SX.sym(f"sc_{k}") for k in range(C)]
    Sb = [sbk for _ in range(n)] if box else None
    Sp = [spk for _ in range(len(pairs))]
    zv = _Variables()
    add = zv.add
    ix = np.full((n, W, 8), -1, int)  # -1: e_0 (not in z)
    iu = np.full((n, H, 6), -1, int)  # -1: input fixed to 0 (not in z)
    isl: list[int] = []
    icompat: list[int] = []

    for k in range(W):
        for i in range(n):
            if k >= 1:
                ix[i, k] = add(E[i][k], -INF, INF)
        for i in range(n):
            if tw.variables(i, k) is not None:
                ixi[i].append(add(tw.variables(i, k), -INF, INF))
        if k < H:
            for i in range(n):
                iu[i, k, free] = add(Uf[i][k], -umax[free], umax[free])
            if box:
                isl.extend(add(sbk[k], 0.0, INF))
            if pairs:
                isl.extend(add(spk[k], 0.0, INF))
            if K:
                isl.extend(add(sok[k], 0.0, INF))
            if k < C:
                icompat.extend(add(sck[k], 0.0, INF))
    z = ca.vertcat(*zv.syms)

    def err(a, k):
        return E[a][k] if a < n else P["nbr_e"][:, _col(a - n, k, W)]

    # ---- cost (constant Hessian)
    J = 0
    for k in range(1, W):
        wk = cfg.terminal_weight if k == H else 1.0
        for i in range(n):
            w = cfg.q * lay.pin[i] if lay.pin else cfg.q
            if w:
                J += wk * w * ca.sumsqr(E[i][k])
        for a, b, w in lay.edges:
            J += wk * cfg.formation_weight * w * ca.sumsqr(err(a, k) - err(b, k))
    for i in range(n):
        for k in range(H):
            du = U[i][k] - P["uref"][:, _col(i, k, H)] if cfg.input_cost == "deviation" else U[i][k]
            J += cfg.r * ca.sumsqr(du)
    slacks = (sbk if box else []) + (spk if pairs else []) + (sok if K else [])
    if slacks:
        s = ca.vertcat(*slacks)
        J += cfg.slack_weight * ca.sum1(s) + 1e-6 * ca.sumsqr(s)  # tiny quadratic keeps H PD
    if C:
        sc = ca.vertcat(*sck)
        J += COMPAT_WEIGHT * cfg.slack_weight * ca.sum1(sc) + 1e-6 * ca.sumsqr(sc)

    # ---- rows [gap_k con_k]
    gv = _Variables()  # constraint rows stack exactly like variables: expression + bounds
    con = gv.add

    lo_box, hi_box = np.full(3, -INF), np.full(3, INF)
    if cfg.geofence is not None:
        lo_box, hi_box = np.array(cfg.geofence[0], float), np.array(cfg.geofence[1], float)
    if cfg.z_min is not None:
        lo_box[2] = max(lo_box[2], cfg.z_min)

    def blk(name, c, w):
        return P[name][:, w * c:w * c + w]

    rows_at: list[int] = []
    for k in range(H):
        rows_at.append(gv.count)
        pos1, pbar1 = [], []
        ua = [U[i][k] if response is None else tw.twist(i, k, Uf[i][k]) for i in range(n)]
        for i in range(n):
            c = _col(i, k, H)
            con(ca.mtimes(blk("Ae", c, 8), E[i][k]) + ca.mtimes(blk("Be", c, 6), ua[i]) + P["ce"][:, c]
                - E[i][k + 1], 0.0, 0.0)
            pos1.append(ca.mtimes(blk("Pa", c, 8), E[i][k]) + ca.mtimes(blk("Pb", c, 6), ua[i])
                        + P["pc"][:, c])
            pbar1.append(P["pb1"][:, c])
        for i in range(n):
            gap = tw.gap(i, k, Uf[i][k])
            if gap is not None:
                con(gap, 0.0, 0.0)
        for j in range(m):
            pos1.append(P["nbr_p"][:, _col(j, k + 1, W)])
            pbar1.append(P["nbr_p"][:, _col(j, k + 1, W)])
        if box:
            for i in range(n):
                for ax in range(3):
                    if np.isfinite(lo_box[ax]):
                        con(pos1[i][ax] + Sb[i][k], lo_box[ax], INF)
                    if np.isfinite(hi_box[ax]):
                        con(pos1[i][ax] - Sb[i][k], -INF, hi_box[ax])
        for j, (a, b) in enumerate(pairs):
            db = pbar1[a] - pbar1[b]
            dist = ca.dot(db, pos1[a] - pos1[b]) / ca.sqrt(ca.sumsqr(db) + 1e-12)
            if (a, b) in rng and cfg.d_max is not None:
                con(dist - Sp[j][k], -INF, cfg.d_max)
            if (a, b) in sep and cfg.d_min is not None:
                con(dist + Sp[j][k], cfg.d_min, INF)
        for i in range(n):
            for j in range(K):
                c, r = P["obs"][:3, i * K + j], P["obs"][3, i * K + j]
                nb = pbar1[i] - c
                con(ca.dot(nb, pos1[i] - c) / ca.sqrt(ca.sumsqr(nb) + 1e-12) - r + sok[k], 0.0, INF)
        if k < C:
            for i in range(n):
                off = pos1[i] - P["prev_p"][:, i * C + k]
                r = P["prev_r"][0, i * C + k]
                con(off + r + sck[k], 0.0, INF)
                con(off - r - sck[k], -INF, 0.0)
    g = ca.vertcat(*gv.syms)
    shift = np.arange(zv.count)
    for i in range(n):
        shift[ix[i, 1:-1].ravel()] = ix[i, 2:].ravel()
        shift[iu[i, :-1][:, free].ravel()] = iu[i, 1:][:, free].ravel()
    iresp = _response_indices(ixi, tw)
    rows_at.append(gv.count)
    nsl = int(box) + int(bool(pairs)) + int(K > 0)
    nx = [0] + [8 * n + (tw.states if k < H else 0) for k in range(1, W)]
    ocp = {"N": [H], "nx": nx, "nu": [n * free.size + nsl + int(k < C) for k in range(H)] + [0],
           "ng": [rows_at[k + 1] - rows_at[k] - nx[k + 1] for k in range(H)] + [0]}
    return Problem(z, P, J, g, np.array(gv.lb, float), np.array(gv.ub, float), np.array(zv.lb, float),
                   np.array(zv.ub, float), ix, iu, np.array(isl, int), shift, ocp, iresp,
                   np.array(icompat, int))
