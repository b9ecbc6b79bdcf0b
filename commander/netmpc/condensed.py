"""The default QP backend: the RTI QP of qp.py, condensed onto the inputs and solved in numpy.

Same linearisation (the exact DQ step in error coordinates e = 1 - x* x_d, model.py), same cost
and constraints; what differs is how the QP is solved. The state sequence is eliminated per
vehicle (e_k = S_k U + s_k, a recursion over the horizon batched over vehicles), leaving
n H m_free inputs whose Hessian is 2 S^T (W kron I8) S + 2 r I with W = Q_pin + gamma L. Input
boxes are hard, state constraints soft rows with an exact L1 penalty, solved by the
primal-dual active-set method of pdas.py, warm-started from the previous tick.

Why: an interior-point solver pays ~10 factorisations per tick whether or not anything is
active, and a sparse solver interface pays its own overhead per call; here a steady-state tick
is one preconditioned CG solve of a few iterations (cost linear in n per iteration), with the
linearisation and the condensing's loops compiled to C once per process when a compiler exists
(model.compiled, native.py).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from . import dense, native
from .config import MpcConfig
from .model import Batched, VehicleModel, error_on_side, error_state_linearisation, plan_state, point_function
from .pdas import KroneckerBasis, KroneckerSystem, Result, Rows, alike, column_stats, solve, warm_free
from .problem import Layout
from .qp import QpBackend
from .response import TickResponse

log = logging.getLogger(__name__)

_SCREEN_MARGIN = 0.5  # m: rows within this of active at the warm start are working from the start
# Up to this many vehicles a tick whose active-set iteration does not settle (a scramble with
# many separation rows at their bound, where the method can cycle) is re-solved by the sparse
# interior-point QP (qp.py, prebuilt): exact, at hpipm's cost, on those rare ticks only.
FALLBACK_MAX = 12
# Up to this many, such a tick is solved by DAQP on K formed instead (dense.py; the sparse QP stays
# the last resort while the solve budget lasts): at 6 vehicles a real-PX4 scramble tick 14 ms
# against hpipm's 51-141 ms; at 12 (K 720 x 720) a soak ring's rejoin tick 37-81 ms against
# 196-250 ms, a crossing scramble 1 tick over the deadline against 15 (docs/solvers.md)
DENSE_MAX = 12
# DAQP may run this many Ts from the start of a feedback (or a preparation), then the capped pdas
# iterate stands: a bound for the pathological QP (a 12-vehicle crossing from the ground took
# DAQP 2228 iterations, 1.4 s), not a deadline. Cut at the solve budget, or at one Ts, DAQP
# finished none of that crossing's QPs on the loaded machine (~100-400 ms each) and the swarm
# stayed 14-22 m from its slots: a late exact tick moves a scramble on, a capped one did not
_DENSE_TIME = 5.0
# Above it, rows held tight per active-set iteration; the others wait for the next iteration /
# tick. (When each was one more CG right-hand side, 49 made one iteration ~170 ms at n = 50;
# with the projected CG 48 cost little more, but the 50-vehicle bench's slowest tick went from
# 27 to 49 ms: more rows held tight per iteration did not settle the set sooner.)
_TIGHT_LARGE = 8
# Above it, active-set iterations per tick: the set is carried from tick to tick and changes
# by at most two iterations per tick (an online active-set strategy). More is worse, not
# better: in a 50-vehicle grid-to-circle scramble the capped iterate after 3, 4 or 12
# iterations (cycling among coupled separation rows) left the swarm stuck 2-4 m from its
# slots, while 1 or 2 iterations per tick formed up in ~80 ticks (docs/performance.md). The
# cap, not the clock, decides, so a tick's result does not depend on the machine's load
# unless the solve budget runs out first.
_ITER_LARGE = 2
# The CG tolerance (relative residual) of every linear solve: a real-time iteration is one
# Newton-type step of a problem that moves each tick, and the next tick starts from this one.
# At 6 vehicles 1e-6 instead of 1e-10 took a steady tick from 2 CG iterations to 1 and the climb
# from ~4 to ~2.5 per solve, with the same fallbacks and final error (docs/performance.md).
_CG_TOL = 1e-6
# ... and an absolute one: CG stops once the input plan is within this (m/s, rad/s, 2-norm over
# the plan) of the exact solution. A relative residual alone asks a settled hold, whose
# right-hand side is telemetry rounding, for 1e-20: 3 CG iterations a tick in flight for nothing.
_CG_U_TOL = 1e-6
_C0 = 9  # workspace columns before the inputs': the offset s_k and its sensitivity to e_0
# Up to this many vehicles CG runs in one call to condense.c (its preconditioner's products are
# plain loops); above, numpy's CG with BLAS products for the preconditioner is the faster. A
# 4-iteration solve: 151 / 639 / 1467 / 4509 us at n = 6 / 25 / 50 / 100, against 333 / 723 /
# 1338 / 3882 us.
_PCG_MAX = 32


@dataclass
class _Prepared:
    """What the preparation phase leaves for the feedback: views of the backend's workspace."""

    xref: np.ndarray
    uref: np.ndarray
    xbar: np.ndarray
    ubar: np.ndarray
    x0: np.ndarray  # (n, 8) the pose prepared around (the plan's next state)
    e0: np.ndarray  # (n, 8) its error
    aug: np.ndarray  # (n, H, 8, 9 + nb) [s_k | Phi_k | S_k] for k = 1..H
    pos: np.ndarray  # (n, H, 3, 9 + nb) the same for the positions
    phi: np.ndarray | None  # (n, 11 H, 8) [Phi_k; the positions' Phi_k], contiguous: one product per
    # feedback (None: only a feedback at x0)
    pb1: np.ndarray
    s_weighted: np.ndarray  # (n, 8H, nb) S with the stage weights
    system: KroneckerSystem
    normals: tuple
    u0: np.ndarray  # (n, nb) the warm start
    p0: np.ndarray  # (n, H, 3) the positions there (predicted pose) ...
    tops: list  # ... and the state-constraint rows' largest values (CondensedBackend._rows) ...
    peaks: list[float]  # ... and their largest, per group
    reach: np.ndarray  # (n,) max_k |T_k|_F: vehicle i's positions move by at most reach_i |du_i|
    ref_cost: tuple[np.ndarray, float] | None  # the input reference's gradient and constant
    response: bool = False  # the prediction is response-aware (no sparse fallback: it has none)
    # with a response, for a feedback from another response state: the free response prepared
    # around (n, H, mf) and the stage matrices (Ae, Be, Pa, Pb over the free inputs) its change
    # goes through
    free_response: np.ndarray | None = None
    stages: tuple[np.ndarray, ...] | None = None
    dense_factor: dense.Factor | None = None  # K's factors, when DAQP is expected to solve the tick ...
    dense_warm: dense.Warm | None = None  # ... and its QP solved at the predicted pose


ROW_KINDS = ("box", "range", "separation", "obstacle")  # CondensedQp.kind indexes these
_BOX = ROW_KINDS.index("box")


@dataclass
class CondensedQp:
    """One tick's condensed QP whole, U flattened (n nb,):

        min 1/2 U^T K U + g^T U + rho sum_r max(0, (A U - b)_r)   s.t.  lo <= U <= hi

    with every state-constraint row that can pass its bound inside the input boxes (the rest
    cannot matter), where pdas screens them lazily; for solvers that want the problem in one
    piece and for the corpus of benchmarks/qp_solvers.py. ``u0``, ``lam0``: the tick's warm
    start, (n, nb) as pdas takes them."""

    system: KroneckerSystem  # K, never formed unless asked (``k``)
    g: np.ndarray  # (n, nb)
    lo: np.ndarray  # (n, nb)
    hi: np.ndarray  # (n, nb)
    rows: Rows  # A U <= b
    kind: np.ndarray  # (R,) int, index into ROW_KINDS
    rho: float
    u0: np.ndarray
    lam0: np.ndarray | None

    def k(self, dense: bool = True) -> np.ndarray | sp.csr_matrix:
        return self.system.matrix(dense)

    def a(self) -> sp.csr_matrix:
        return self.rows.matrix(self.g.shape[0])


class _States:
    """The plan's states x_k = x_d,k (1 - e_k)*, e_k = S_k U + s_k, formed on the first call:
    the setpoints need only U, so this waits for the next preparation (the backend forms it
    before the workspace that S is a view of changes). ``errors()`` writes e_1..e_H into the
    compiled function's own input buffer (CondensedBackend._errors)."""

    def __init__(self, form: Batched, xref: np.ndarray, e0: np.ndarray, errors: Callable[[], None]) -> None:
        self._args: tuple | None = (form, xref, e0, errors)
        self._x: np.ndarray | None = None

    def __call__(self) -> np.ndarray:
        if self._args is not None:
            form, xref, e0, errors = self._args
            form.ins[1][:, 0] = e0
            errors()
            self._x, self._args = form(xref)[0].copy(), None  # model.plan_state, compiled
        return self._x


class _CholeskyJacobi:
    """pdas' block Jacobi by condense.c: each block Cholesky-factored on its free variables
    alone (``block_factor``), applied by two triangular solves."""

    def __init__(self, lib: Any, n: int, nb: int) -> None:
        self._lib, self.n, self.nb = lib, n, nb
        self._bufs = (np.empty((n, nb, nb)), np.empty((n, nb)), np.zeros((n, nb), np.int32),
                      np.zeros(n, np.int32))
        self._work = np.empty(nb)
        self._ptrs = tuple(map(native.ptr, self._bufs))  # (taken once: ~3 us each, per CG iteration)
        self._work_ptr = native.ptr(self._work)

    def factor(self, blocks: np.ndarray, free: np.ndarray, redo: np.ndarray) -> None:
        ptr = native.ptr
        fr, rd = np.ascontiguousarray(free).view(np.uint8), redo.astype(np.int32)
        bad = self._lib.block_factor(self.nb, ptr(blocks), ptr(fr), ptr(rd), len(rd), *self._ptrs)
        if bad >= 0:
            raise np.linalg.LinAlgError(f"vehicle {bad}'s block of K is not positive definite")

    def apply(self, v: np.ndarray) -> np.ndarray:
        v = np.ascontiguousarray(v)
        out = np.empty_like(v)
        self._lib.block_solve(self.n, self.nb, v.shape[2], *self._ptrs, native.ptr(v), native.ptr(out),
                              self._work_ptr)
        return out


def obstacle_normals(pb1: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, H, k, 3) unit directions from the obstacles' centres ``c`` (k, 3) to the positions
    ``pb1`` (n, H, 3) of the linearisation point: the half-spaces the obstacle rows keep."""
    d = pb1[:, :, None, :] - c
    return d / np.sqrt(np.vecdot(d, d) + 1e-12)[..., None]


def obstacle_values(p: np.ndarray, normals: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(n, H, k) the obstacle rows r - n.(p - c) <= 0 at the positions ``p`` (n, H, 3)."""
    return r - np.vecdot(normals, p[:, :, None, :] - c)


def _obstacles_of(normals: tuple) -> tuple | None:
    """The obstacle group of a rows' normals tuple ((a, b, n_hat) of the pairs, then (normals,
    centres, radii) of the obstacles when a tick has any: CondensedBackend._with_obstacles)."""
    return normals[3] if len(normals) > 3 else None


def finite(*arrays: np.ndarray) -> bool:
    """Every entry finite (a sum is finite iff every entry is: one reduction each)."""
    return all(math.isfinite(float(a.sum())) for a in arrays)


def formed(x: np.ndarray | _States) -> np.ndarray:
    """A solution's states ("x"), formed if they were left to be formed on demand."""
    return x() if callable(x) else x


def _point_functions(model: VehicleModel) -> tuple[Any, Any, Any]:
    """The linearisation, plan state and error-on-side Functions of ``model``, made once: every
    active subset's backend shares them and their compiled loops (VehicleModel.function)."""
    return (model.function("dq_lin_e", lambda: error_state_linearisation(model)),
            model.function("dq_plan_state", lambda: point_function("dq_plan_state", plan_state)),
            model.function("dq_error_on_side", lambda: point_function("dq_error_on_side", error_on_side)))


class CondensedBackend:
    """One condensed RTI QP for a fixed layout; ``solve`` has the signature of QpBackend's."""

    def __init__(self, cfg: MpcConfig, lay: Layout, model: VehicleModel, fallback: bool = True) -> None:
        """``fallback``: build the sparse fallback QP now (up to FALLBACK_MAX vehicles, ~0.8 s at
        6); False leaves it to ``build_fallback`` (a problem built inside a tick: until then an
        unsettled active set keeps its bounded-time iterate, as above FALLBACK_MAX)."""
        t0 = time.perf_counter()
        native.start_kernels()  # (compiling beside the point functions, which start below)
        if lay.n_nbr:
            raise ValueError("the condensed backend solves centralised layouts only")
        self.cfg, self.lay = cfg, lay
        H, n = cfg.horizon, lay.n_own
        self.n, self.H = n, H
        umax = np.array(cfg.u_max, float)
        free = np.flatnonzero(umax > 0)
        mf = free.size
        # the inputs with a nonzero bound; a slice when contiguous (the multirotor's w_z, v: 2-5):
        # views and slice assignments, not gathers and scatters
        contiguous = mf > 0 and free[-1] - free[0] == mf - 1
        self.free = slice(int(free[0]), int(free[-1]) + 1) if contiguous else free
        self.mf, self.nb = mf, H * mf
        # the condensing's workspace, columns [offset | d/d e_0 (8) | inputs], see _condense
        self._aug = np.zeros((n, H + 1, 8, _C0 + self.nb))
        self._aug[:, 0, :, 1:_C0] = np.eye(8)
        self._pos = np.zeros((n, H, 3, _C0 + self.nb))
        self._reach = np.zeros(n)
        self._phi = np.zeros((n, 11 * H, 8))  # [Phi_k; the positions' Phi_k] (_Prepared.phi)
        self._prep: _Prepared | None = None
        self._states: _States | None = None  # the last solution's, until formed
        lin, form, on_side = _point_functions(model)
        self._lin = Batched(lin, (n, H))
        self._out = self._lin.outs
        self._plan_state = Batched(form, (n, H + 1))
        self._on_side = Batched(on_side, (n,))
        pin = np.array(lay.pin if lay.pin else (1.0,) * n, float)
        w = np.diag(cfg.q * pin)
        for a, b, wt in lay.edges:
            g = cfg.formation_weight * wt
            w[a, a] += g
            w[b, b] += g
            w[a, b] -= g
            w[b, a] -= g
        self.w, self._w2 = w, 2.0 * w
        wk = np.ones(H)
        wk[-1] = cfg.terminal_weight
        # square roots of the stage weights, folded into S and s; None for the default all-ones
        self._wk_root = None if cfg.terminal_weight == 1.0 else np.sqrt(wk)
        # S with those folded in: the workspace's view, else a buffer of its own
        S = self._aug[:, 1:, :, _C0:]
        self._sw = S.reshape(n, 8 * H, self.nb) if self._wk_root is None else np.zeros((n, 8 * H, self.nb))
        self._stats = (np.zeros((n, self.nb)), np.zeros((8 * H, self.nb)), np.zeros(n))  # column_stats(sw)
        self._c = native.kernels()  # the condensing's loops compiled (None: numpy runs them)
        self._fr = np.arange(6, dtype=np.intc)[self.free]
        ptr = native.ptr  # (~3 us each: taken once, for memory that stays put)
        self._wroot = np.ones(H) if self._wk_root is None else self._wk_root
        self._c_args = (n, H, mf, ptr(self._fr), _C0 + self.nb,
                        *map(ptr, [*self._out[:6], self._aug, self._pos, self._reach, self._phi, self._wroot,
                                   *self._stats[:2]]))
        self._pb1_ptr = ptr(self._out[6])
        self._p0 = np.zeros((n, H, 3))  # the warm start's positions (_Prepared.p0)
        self._p0_ptr = ptr(self._p0)
        self._c_spread_args = (n, H, mf, ptr(self._sw), self._sw.strides[0] // 8, self._sw.strides[1] // 8,
                               ptr(self._stats[1]), ptr(self._stats[2]))
        nb = self.nb  # kron_matvec's v, workspace and K v:
        self._kv = [np.zeros((n, nb)), np.zeros((n, 8 * H)), np.zeros((n, 8 * H)), np.zeros((n, nb))]
        self._x_in = np.zeros((n, nb))  # offset_matvec's inputs: the states' errors and warm positions
        self._pcg_x, self._pcg_kx = np.zeros((n, nb)), np.zeros((n, nb))  # kron_pcg's x, K x and work
        self._pcg_work = np.zeros(6 * n * nb + 2 * n * 8 * H)
        self._c_pcg_out = tuple(map(ptr, (self._pcg_x, self._pcg_kx, self._pcg_work)))
        C, e_out = _C0 + nb, ptr(self._plan_state.ins[1]) + 8 * 8  # (from e_1 on)
        s1 = ptr(self._aug) + 8 * C * 8  # (stage 1's rows)
        self._c_errors_args = (n, H, mf, 8, s1, (H + 1) * 8 * C, C, ptr(self._x_in), e_out, (H + 1) * 8)
        self._c_p0_args = (n, H, mf, 3, ptr(self._pos), H * 3 * C, C, ptr(self._x_in), self._p0_ptr, 3 * H)
        self._c_kv_args = (*self._c_spread_args[:6], ptr(self._w2), 2.0 * cfg.r, *map(ptr, self._kv))
        self._w_op = w if n <= 256 else sp.csr_matrix(w)
        self._w_eig = np.linalg.eigh(w)  # fixed per graph: the preconditioner's vehicle basis ...
        self._basis: KroneckerBasis | None = None  # ... with S_bar's, refreshed (_input_basis)
        self._s_bar, self._s_bar2 = np.zeros((8 * H, self.nb)), 0.0  # the S_bar of the last refresh, |.|^2
        self._refresh = False
        self._c_system: dict[str, Any] = {}  # KroneckerSystem's product and pcg, by condense.c
        self.hi = np.tile(umax[self.free], H)[None].repeat(n, 0)
        self.lo = -self.hi
        box_lo, box_hi = np.full(3, -np.inf), np.full(3, np.inf)
        if cfg.geofence is not None:
            box_lo, box_hi = np.array(cfg.geofence[0], float), np.array(cfg.geofence[1], float)
        if cfg.z_min is not None:
            box_lo[2] = max(box_lo[2], cfg.z_min)
        # the finite box faces as rows sign * p[axis] <= sign * bound, one column each
        faces = [(ax, sign, bnd) for ax in range(3) for bnd, sign in ((box_lo[ax], -1.0), (box_hi[ax], 1.0))
                 if np.isfinite(bnd)]
        self.face_ax = np.array([f[0] for f in faces], int)
        self.face_sign = np.array([f[1] for f in faces], float)
        self.face_bound = np.array([f[2] for f in faces], float)
        self._box_top = np.zeros(n)  # each vehicle's largest box row at the warm start (_prepared_rows)
        self._face_ax = self.face_ax.astype(np.intc)
        box = [self._face_ax, self.face_sign, self.face_bound, self._p0, self._box_top]
        self._c_box_args = (n, H, self.face_ax.size, *map(native.ptr, box))
        # pair rows (a, b, sign, bound): sign * dist <= bound; separation pairs come per tick
        rng = sorted(lay.range_pairs) if cfg.d_max is not None else []
        self._range = np.array([(a, b, 1.0, cfg.d_max) for a, b in rng], float).reshape(-1, 4)
        self.pairs = self._range
        self._sep_pairs: np.ndarray | None = None  # the separation pairs of self.pairs (_set_pairs)
        # (P,) m added to d_min per separation pair (position uncertainty: NetMpc sets it before a
        # solve or a preparation, in the pairs' order; None: none)
        self.separation_margin: np.ndarray | None = None
        self._sep_margin: np.ndarray | None = None  # the margin of self.pairs
        # last tick's range multipliers (>= 0), shifted; None while all are zero (the usual case)
        self._range_mu: np.ndarray | None = None
        self._pair_buf: tuple | None = None  # _prepared_rows' normals, tops and their addresses, grown
        self.fallback: QpBackend | None = None
        self._model = model
        if fallback:
            self.build_fallback()
        self.fallbacks = 0  # ticks pdas did not solve: dense.solve (DAQP) did, or the sparse QP
        self.sparse_fallbacks = 0  # ... the sparse QP (DAQP failed)
        self._dense_next = False  # the next tick goes to DAQP directly (pair rows active: a scramble)
        # called with (CondensedQp, pdas' Result or None when the tick went to DAQP directly, pdas'
        # time in s) on each tick, before any sparse fallback (benchmarks/qp_solvers.py's corpus)
        self.observer: Callable[[CondensedQp, Result | None, float], None] | None = None
        self._lam: np.ndarray | None = None
        self._u: np.ndarray | None = None
        self._no_rows = Rows.empty(self.nb)
        self._still = np.zeros(n)  # a whole tick's moves from the pose prepared around
        self.cg_iterations = 0
        self.build_time = time.perf_counter() - t0

    def reset(self) -> None:
        """Forget the warm start (inputs, multipliers): a failed solve, or a problem not used for
        a while (its active set back after a dropout)."""
        self._lam = self._u = self._range_mu = None

    @property
    def fallback_pending(self) -> bool:
        """Whether this problem should have a sparse fallback QP that ``build_fallback`` has not built."""
        return self.fallback is None and self.n <= FALLBACK_MAX

    def build_fallback(self) -> None:
        """The sparse QP solving the ticks whose active set does not settle (up to FALLBACK_MAX
        vehicles; CasADi's symbolic build and hpipm's setup, ~0.8 s at 6 vehicles)."""
        if not self.fallback_pending:
            return
        cfg, lay, n = self.cfg, self.lay, self.n
        every = tuple((a, b) for a in range(n) for b in range(a + 1, n)) if cfg.d_min is not None else ()
        self.fallback = QpBackend(cfg, Layout(n, 0, lay.pin, lay.edges, lay.range_pairs, every), self._model,
                                  cfg.conic_solver)

    # ----------------------------------------------------------------- linearise + condense
    def _linearise(self, xref, xbar, ubar) -> None:
        """The compiled linearisation over all vehicles x stages, into ``self._out`` (Batched)."""
        H = self.H
        self._lin(xbar[:, :H], ubar, xbar[:, 1:], xref[:, :H], xref[:, 1:])

    def _condense(self, x0, xref, xbar, ubar, phi: bool = True,
                  response: TickResponse | None = None) -> tuple:
        """[s_k | Phi_k | S_k] as one (8, 9 + nb) matrix per vehicle and stage: the offset, its
        sensitivity to e_0 (for the feedback phase) and the inputs', and the same for the
        positions, with each vehicle's reach and the Phi_k stacked (``_Prepared``; None without
        ``phi``, for a whole tick: condense.c then skips them); by condense.c, or by numpy
        without a compiler (``_condense_numpy``). With a ``response`` the step is linearised at
        the commands' actual twist and condensed onto the commands by numpy (``_condense_numpy``)."""
        n, H = self.n, self.H
        self._linearise(xref, xbar, ubar if response is None else response.actual(ubar))
        e0 = self._on_side(x0, xref[:, 0])[1].copy()  # (x0 is on the references' side)
        self._aug[:, 0, :, 0] = e0
        if self._c is None:
            self._condense_numpy(response)
        elif response is None:
            self._c.condense(*self._c_args, phi, None, None)
        else:
            gt = np.ascontiguousarray(response.markov(n))
            fv = np.ascontiguousarray(response.f[..., self.free])
            self._c.condense(*self._c_args, phi, native.ptr(gt), native.ptr(fv))
        return e0, self._aug[:, 1:], self._pos, self._out[6].reshape(n, H, 3), self._reach, \
            self._phi if phi else None

    def _condense_numpy(self, response: TickResponse | None = None) -> None:
        """condense.c's ``condense`` in batched products over the vehicles. e_{k+1} = Ae_k e_k +
        Be_k u_k + ce_k is one product over the columns that can be nonzero before stage k (S is
        block lower triangular), with the B_k placed beforehand. The workspace is reused: above
        the block diagonal it stays zero, Phi_0 = I from its allocation.

        ``response``: the step's input is the actual twist ua = G U + f (response.py), so stage k
        adds Be_k (G_k U + f_k): G_k's row block has a column per earlier command (j <= k), per
        axis g(k - j); S keeps its block lower-triangular pattern, at about the same cost."""
        n, H, mf = self.n, self.H, self.mf
        if response is not None:
            return self._condense_response(response)

        ae, be, ce, pa, pb, pc, _ = self._out
        blocks = self._blocks
        ae, be, pa, pb = blocks(ae, 8, 8), blocks(be, 8, 6)[..., self.free], blocks(pa, 3, 8), \
            blocks(pb, 3, 6)[..., self.free]
        aug, pos = self._aug, self._pos
        kk = np.arange(H)
        aug[:, 1:, :, _C0:].reshape(n, H, 8, H, mf)[:, kk, :, kk] = be.transpose(1, 0, 2, 3)  # all B_k
        for k in range(H):
            c = _C0 + k * mf
            np.matmul(ae[:, k], aug[:, k, :, :c], out=aug[:, k + 1, :, :c])
            aug[:, k + 1, :, 0] += ce.reshape(n, H, 8)[:, k]
        # positions p_{k+1} = Pa_k e_k + Pb_k u_k + pc_k, all stages in one product
        np.matmul(pa, aug[:, :H], out=pos)
        pos[..., _C0:].reshape(n, H, 3, H, mf)[:, kk, :, kk] += pb.transpose(1, 0, 2, 3)
        pos[..., 0] += pc.reshape(n, H, 3)
        T = pos[..., _C0:]
        self._reach[:] = np.sqrt(np.einsum("nkab,nkab->nk", T, T).max(axis=1))
        np.concatenate([aug[:, 1:, :, 1:_C0].reshape(n, 8 * H, 8), pos[..., 1:_C0].reshape(n, 3 * H, 8)],
                       axis=1, out=self._phi)

    def _condense_response(self, response: TickResponse) -> None:
        """``_condense_numpy`` with the step driven by the actual twist ua = G U + f."""
        n, H, mf, nb = self.n, self.H, self.mf, self.nb

        ae, be, ce, pa, pb, pc, _ = self._out
        blocks = self._blocks
        ae, be, pa, pb = blocks(ae, 8, 8), blocks(be, 8, 6)[..., self.free], blocks(pa, 3, 8), \
            blocks(pb, 3, 6)[..., self.free]
        gt = response.markov(n)  # (n, H, H, mf): [i, k, j, a] = g_a(k - j), 0 for j > k
        f = response.f[..., self.free]  # (n, H, mf)
        bg = be[:, :, :, None, :] * gt[:, :, None]  # (n, H, 8, H, mf): Be_k G_k
        aug, pos = self._aug, self._pos
        cs = ce.reshape(n, H, 8) + (be @ f[..., None])[..., 0]
        for k in range(H):
            c = _C0 + k * mf
            np.matmul(ae[:, k], aug[:, k, :, :c], out=aug[:, k + 1, :, :c])
            aug[:, k + 1, :, c:] = 0.0
            aug[:, k + 1, :, _C0:c + mf] += bg[:, k, :, :k + 1].reshape(n, 8, (k + 1) * mf)
            aug[:, k + 1, :, 0] += cs[:, k]
        np.matmul(pa, aug[:, :H], out=pos)
        pos[..., _C0:] += (pb[:, :, :, None, :] * gt[:, :, None]).reshape(n, H, 3, nb)
        pos[..., 0] += pc.reshape(n, H, 3) + (pb @ f[..., None])[..., 0]
        T = pos[..., _C0:]
        self._reach[:] = np.sqrt(np.einsum("nkab,nkab->nk", T, T).max(axis=1))
        np.concatenate([aug[:, 1:, :, 1:_C0].reshape(n, 8 * H, 8), pos[..., 1:_C0].reshape(n, 3 * H, 8)],
                       axis=1, out=self._phi)

    # ------------------------------------------------------------------------- rows
    def whole_rows(self, normals: tuple, T: np.ndarray,
                   t: np.ndarray) -> tuple[Rows, np.ndarray, np.ndarray]:
        """Every candidate row (``_rows``' groups) that the input boxes let pass its bound,
        materialised, with its kind (ROW_KINDS) and its key: the same row has the same key at any
        positions ``t`` of one linearisation (ascending: the groups' entries in order). Each row's
        largest value in the boxes is bounded first from each vehicle's reach per axis, |T| hi,
        so that only rows that can pass are materialised (in a scramble ~1/3 of the ~900
        candidates at n = 6: most box faces are out of reach)."""
        reach = (np.abs(T) @ self.hi[:, None, :, None])[..., 0]  # (n, H, 3): max |p - t| per axis
        rows, kinds, keys, base = self._no_rows, [], [], 0
        for spec in self._specs(normals):
            may = self._reachable(spec, reach, t)
            flat = np.flatnonzero(may)
            got = self._materialise(spec, np.unravel_index(flat, may.shape), T, t)
            kind = {"box": 0, "obstacle": 3}.get(spec[0])
            kinds.append(np.full(len(got), kind) if kind is not None else
                         np.where(got.tag < len(self._range) * self.H, 1, 2))
            keys.append(base + flat)
            base += may.size
            rows = rows.extend(got)
        kind = np.concatenate(kinds) if kinds else np.zeros(0, int)
        key = np.concatenate(keys) if keys else np.zeros(0, int)
        if not len(rows):
            return rows, kind, key
        a = rows.matrix(self.n)
        top = abs(a) @ self.hi.ravel() - rows.b  # the row's largest value in the boxes (lo = -hi)
        keep = np.flatnonzero(top > 0)
        out = rows.subset(keep)
        out._a = a[keep]  # (Rows.matrix's cache)
        return out, kind[keep], key[keep]

    def _reachable(self, spec: tuple, reach: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Which rows of one candidate group (shaped as ``_rows``' values) may pass their bound
        somewhere in the input boxes: exact for a box face (its row is +-T's axis row), an upper
        bound from |n_x| reach_x for pair and obstacle rows (whole_rows then tests them exactly)."""
        if spec[0] == "box":  # sign (t + T U)_ax - bound <= 0
            f = self.face_ax
            return reach[..., f] + self.face_sign * (t[..., f] - self.face_bound) > 0
        if spec[0] == "obstacle":  # r - n.(t + T U - c) <= 0
            _, on, c, r = spec
            return np.einsum("ikoa,ika->iko", np.abs(on), reach) + obstacle_values(t, on, c, r) > 0
        _, a, b, nh = spec  # sg n.(p_a - p_b) <= bd
        sg, bd = self.pairs[:, 2:3], self.pairs[:, 3:4]
        spread = np.vecdot(np.abs(nh), reach[a] + reach[b])
        return spread + sg * np.vecdot(nh, t[a] - t[b]) - bd > 0

    def _positions(self, T, t, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The positions (n, H, 3) at the inputs ``u`` (into ``out``)."""
        n, H = self.n, self.H
        p = np.matmul(T.reshape(n, 3 * H, self.nb), u[..., None],
                      out=None if out is None else out.reshape(n, 3 * H, 1)).reshape(n, H, 3)
        p += t
        return p

    def _rows(self, p: np.ndarray, normals, since: tuple | None = None, above: float = 1e-9,
              moved: np.ndarray | None = None, peaks: list[float] | None = None) -> tuple[list, list, list]:
        """Every candidate state-constraint row's value a U - b at the positions ``p``, per group
        ((n, H, faces) for the box, (pairs, H) for the pairs), what it takes to materialise its
        rows, and per group an upper bound on the largest value of each moving unit (vehicle for
        the box, pair for the pairs; exact without ``since``; one for the whole group when a
        float).

        ``since`` = (positions, bounds) of an earlier evaluation, moved by how far the positions
        moved (``_moved``; ``moved`` (n,) when the caller knows it). Units whose rows cannot have
        passed ``above`` are not evaluated (-inf), a group none of whose can is None. ``peaks``:
        the bounds' largest per group, when the caller has them.
        A screen at the solution then costs O(n + pairs), not O(pairs H) gathers (at 50
        vehicles, 1275 pairs: 330 -> 90 us), and nothing per unit when no row can be near (the
        steady state)."""
        n, H = self.n, self.H
        specs = self._specs(normals)
        if since is not None:
            p0, tops = since
            if moved is None:
                moved = np.sqrt(np.vecdot(p - p0, p - p0).max(axis=1))  # (n,)
            clear = self._clear(tops, moved, above, normals, peaks)
            if clear is not None:
                return [None] * len(specs), specs, clear
            moved_tops = self._moved(tops, moved, normals)
        vals: list[np.ndarray | None] = []
        bounds: list = []
        if self.face_ax.size:
            if since is None:
                vals.append(self._box_values(p))
                bounds.append(vals[-1].reshape(n, -1).max(axis=1))
            else:
                bounds.append(moved_tops[0])
                sel = np.flatnonzero(bounds[-1] > above)
                bv = None
                if sel.size:
                    bv = np.full((n, H, self.face_ax.size), -np.inf)
                    bv[sel] = self._box_values(p[sel])
                vals.append(bv)
        if self.pairs.size:
            a, b, nh = normals[:3]

            def pair_values(sel):
                return self.pairs[sel, 2:3] * np.vecdot(nh[sel], p[a[sel]] - p[b[sel]]) \
                    - self.pairs[sel, 3:4]

            if since is None:
                vals.append(pair_values(slice(None)))
                bounds.append(vals[-1].max(axis=1))
            else:
                bounds.append(moved_tops[len(bounds)])
                sel = np.flatnonzero(bounds[-1] > above)
                pv = None
                if sel.size:
                    pv = np.full((len(self.pairs), H), -np.inf)
                    pv[sel] = pair_values(sel)
                vals.append(pv)
        if _obstacles_of(normals) is not None:
            if since is None:
                vals.append(obstacle_values(p, *_obstacles_of(normals)))
                bounds.append(vals[-1].reshape(n, -1).max(axis=1))
            else:
                bounds.append(moved_tops[len(bounds)])
                sel = np.flatnonzero(bounds[-1] > above)
                ov = None
                if sel.size:
                    on, c, r = _obstacles_of(normals)
                    ov = np.full(on.shape[:3], -np.inf)
                    ov[sel] = obstacle_values(p[sel], on[sel], c, r)
                vals.append(ov)
        return vals, specs, bounds

    def _box_values(self, p: np.ndarray) -> np.ndarray:
        """The box rows' values (..., H, faces) at the positions ``p`` (..., H, 3)."""
        return self.face_sign * (p[..., self.face_ax] - self.face_bound)

    def _prepared_rows(self, pb1: np.ndarray) -> tuple[tuple, list, list[float]]:
        """The pair rows' normals (``_pair_normals``), ``_rows``' bounds at the warm start's
        positions ``self._p0`` and their largest per group, by condense.c when it is compiled
        (at 50 vehicles, 1225 pairs x 15 stages: numpy's gathers and products took ~1 ms)."""
        if self._c is None:
            normals = self._pair_normals(pb1)
            tops = self._rows(self._p0, normals)[2]
            return normals, tops, [float(t.max()) for t in tops]
        tops, peaks = [], []
        if self.face_ax.size:
            peaks.append(self._c.box_rows(*self._c_box_args))
            tops.append(self._box_top)
        if not self.pairs.size:
            return self._pair_normals(pb1), tops, peaks
        n_pairs = len(self.pairs)
        if self._pair_buf is None or len(self._pair_buf[1]) < n_pairs:
            nh, top = np.zeros((n_pairs, self.H, 3)), np.zeros(n_pairs)
            self._pair_buf = (nh, top, native.ptr(nh), native.ptr(top))
        nh, top, nh_ptr, top_ptr = self._pair_buf
        bad = self._c.pair_rows(self.n, n_pairs, self.H, self._pairs_ptr, self._pb1_ptr,
                                self._p0_ptr, nh_ptr, top_ptr)
        if bad >= 0:
            raise IndexError(f"pair row {bad} names vehicles {self.pairs[bad, :2]} of {self.n}")
        nh, top = nh[:n_pairs], top[:n_pairs]
        return (*self._ends, nh), [*tops, top], [*peaks, float(top.max())]

    def _specs(self, normals: tuple) -> list[tuple]:
        """The candidate row groups present (``_rows``), with what materialising their rows takes."""
        return ([("box",)] if self.face_ax.size else []) + \
            ([("pair", *normals[:3])] if self.pairs.size else []) + \
            ([("obstacle", *_obstacles_of(normals))] if _obstacles_of(normals) is not None else [])

    def _with_obstacles(self, normals: tuple, tops: list, peaks: list[float], pb1: np.ndarray,
                        p0: np.ndarray, obstacles: np.ndarray | None) -> tuple[tuple, list, list[float]]:
        """The prepared rows (``_prepared_rows``) with this tick's obstacle rows added as a last
        group (normals from the linearisation point, values at the warm start ``p0``): obstacles
        arrive with the measured poses, so the preparation does not depend on them."""
        if obstacles is None:
            return normals, tops, peaks
        c, r = obstacles[:, :3], obstacles[:, 3]
        on = obstacle_normals(pb1, c)
        top = obstacle_values(p0, on, c, r).reshape(self.n, -1).max(axis=1)
        return (*normals[:3], (on, c, r)), [*tops, top], [*peaks, float(top.max())]

    def _clear(self, tops: list, moved: np.ndarray, above: float, normals: tuple,
               peaks: list[float] | None = None) -> list[float] | None:
        """Per group one bound on every row's value once each vehicle moved by at most ``moved``
        from where ``tops`` (``_rows``' bounds; ``peaks`` their largest) were, when none of them
        can exceed ``above`` (else None): the largest top plus the largest move (twice for a
        pair). A few scalar reductions, where ``_moved`` is a pass per unit."""
        far = float(moved.max())
        kinds = ([1.0] if self.face_ax.size else []) + ([2.0] if self.pairs.size else []) + \
            ([1.0] if _obstacles_of(normals) is not None else [])
        if peaks is None:
            peaks = [t if isinstance(t, float) else float(t.max()) for t in tops]
        out = [t + k * far for t, k in zip(peaks, kinds)]
        return out if all(v <= above for v in out) else None

    def _moved(self, tops: list, moved: np.ndarray, normals: tuple) -> list[np.ndarray]:
        """Per group (``_rows``), each unit's largest row value once each vehicle's positions
        moved by at most ``moved`` (n,) from where ``tops`` were: a row's normal is a unit
        vector, so a box or obstacle row moves by at most |dp| and a pair row by |dp_a| + |dp_b|."""
        out = [tops[0] + moved] if self.face_ax.size else []
        if self.pairs.size:
            a, b = normals[:2]
            out.append(tops[len(out)] + moved[a] + moved[b])
        if _obstacles_of(normals) is not None:
            out.append(tops[len(out)] + moved)
        return out

    def _may_pass(self, bounds: list, moved: np.ndarray, normals: tuple, above: float) -> bool:
        """Whether a row can exceed ``above`` once each vehicle's positions moved by at most
        ``moved`` (n,) from where ``bounds`` (``_rows``) were taken."""
        if self._clear(bounds, moved, above, normals) is not None:
            return False
        return any(bool((u > above).any()) for u in self._moved(bounds, moved, normals))

    def _set_pairs(self, sep_pairs: np.ndarray | None) -> None:
        """The pair rows: the range pairs', then a d_min row per separation pair, d_min plus its
        ``separation_margin`` (the same pairs and margins as the last tick's, the usual case,
        keep their rows)."""
        last, margin = self._sep_pairs, self.separation_margin
        if sep_pairs is not None:
            sep_pairs = np.asarray(sep_pairs)
            if margin is not None and margin.shape != (len(sep_pairs),):
                margin = None  # (set for another set of pairs)
        same_margin = margin is self._sep_margin or (margin is not None and self._sep_margin is not None
                                                     and np.array_equal(margin, self._sep_margin))
        if same_margin and (sep_pairs is last or (sep_pairs is not None and last is not None
                                                  and sep_pairs.shape == last.shape
                                                  and np.array_equal(sep_pairs, last))):
            return
        self._sep_pairs, self._sep_margin = sep_pairs, margin
        if sep_pairs is None or not len(sep_pairs):
            self.pairs = self._range
        else:
            sep = np.empty((len(sep_pairs), 4))
            sep[:, :2], sep[:, 2], sep[:, 3] = sep_pairs, -1.0, -self.cfg.d_min
            if margin is not None:
                sep[:, 3] -= margin
            self.pairs = np.concatenate([self._range, sep])

    @property
    def pairs(self) -> np.ndarray:
        """(P, 4) the pair rows (a, b, sign, bound): sign * dist <= bound."""
        return self._pairs

    @pairs.setter
    def pairs(self, pairs: np.ndarray) -> None:
        self._pairs = np.ascontiguousarray(pairs, dtype=float)
        self._ends = self._pairs[:, 0].astype(int), self._pairs[:, 1].astype(int)  # each row's vehicles
        self._pairs_ptr = native.ptr(self._pairs)

    def _pair_normals(self, pb1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a, b, n_hat): each pair row's direction, from the linearisation point (once a tick)."""
        a, b = self._ends
        db = pb1[a] - pb1[b]  # (P, H, 3)
        return a, b, db / np.sqrt(np.vecdot(db, db) + 1e-12)[..., None]

    def _materialise(self, spec, sel: tuple[np.ndarray, ...], T, t) -> Rows:
        """Rows for the entries ``sel`` (index arrays) of one candidate group."""
        if spec[0] == "box":
            i, k, f = sel
            ax, sign = self.face_ax[f], self.face_sign[f]
            ca = sign[:, None] * T[i, k, ax]
            none = np.full(i.size, -1)
            return Rows(i, ca, none, np.zeros(ca.shape), sign * (self.face_bound[f] - t[i, k, ax]), none)
        if spec[0] == "obstacle":  # r - n.(p - c) <= 0 with p = T U + t
            i, k, o = sel
            _, on, c, r = spec
            nk = on[i, k, o]
            ca = -np.einsum("ra,raj->rj", nk, T[i, k])
            none = np.full(i.size, -1)
            return Rows(i, ca, none, np.zeros(ca.shape), np.vecdot(nk, t[i, k] - c[o]) - r[o], none)
        i, k = sel
        _, a, b, nh = spec
        sg, bd = self.pairs[i, 2], self.pairs[i, 3]
        ai, bi, nk = a[i], b[i], nh[i, k]
        ca = sg[:, None] * np.einsum("ra,raj->rj", nk, T[ai, k])
        cb = -sg[:, None] * np.einsum("ra,raj->rj", nk, T[bi, k])
        off = sg * np.vecdot(nk, t[ai, k] - t[bi, k])
        return Rows(ai, ca, bi, cb, bd - off, i * self.H + k)  # tag: pair index x stage

    def _range_curvature(self, T, t, pb1) -> tuple[Rows, np.ndarray] | None:
        """The range constraints' curvature in the QP Hessian (SQP with the previous multipliers).

        |p_a - p_b| <= d_max is linearised as a half-space n.(p_a - p_b) <= d_max, an outer
        tangent plane of the ball: without the Lagrangian term mu (I - n n^T) / |d| a real-time
        iteration slides along the plane out of the ball, the next plane tilts the other way,
        and a binding range constraint oscillates with growing amplitude (1 um of asymmetry
        became 0.29 m in 80 ticks). As rows: two tangents per tight pair and stage, weight mu/|d|.
        """
        if self._range_mu is None:
            return None
        j, k = np.nonzero(self._range_mu > 0)
        a, b = self._range[j, 0].astype(int), self._range[j, 1].astype(int)
        db = pb1[a, k] - pb1[b, k]
        dist = np.linalg.norm(db, axis=1)
        nh = db / np.maximum(dist, 1e-9)[:, None]
        helper = np.where(np.abs(nh[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        t1 = np.cross(nh, helper)
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(nh, t1)
        rows = Rows.empty(self.nb)
        for tv in (t1, t2):
            ca = np.einsum("ra,raj->rj", tv, T[a, k])
            cb = -np.einsum("ra,raj->rj", tv, T[b, k])
            off = np.vecdot(tv, t[a, k] - t[b, k] - db)  # row value c U + off
            rows = rows.extend(Rows(a, ca, b, cb, -off, np.full(a.size, -1)))
        wt = np.tile(self._range_mu[j, k] / np.maximum(dist, 1e-9), 2)
        return rows, wt

    def _dense(self, system: KroneckerSystem, fac: dense.Factor | None, g: np.ndarray, rows: Rows,
               keys: np.ndarray, u: np.ndarray, lam: np.ndarray | None, deadline: float,
               warm: dense.Warm | None = None) -> tuple[Result | None, dense.Warm | None]:
        """The tick's QP with every row (``whole_rows``, named by ``keys``) solved exactly by DAQP
        (dense.py; K's factors ``fac`` from the preparation, else formed now): from ``warm``, the
        same QP solved in the preparation, when given (dense.resolve), else its working set started
        from the iterate ``u``, ``lam`` (bounds with a multiplier, rows at or past their bound
        there), DAQP stopped at the ``deadline``. None if DAQP fails; and the solved model, for
        ``warm``."""
        n, nb = self.n, self.nb
        nu = n * nb
        lo, hi, a, rho = self.lo.ravel(), self.hi.ravel(), rows.matrix(n), self.cfg.slack_weight
        try:
            r = None if warm is None else \
                dense.resolve(warm, g.ravel(), lo, hi, a, rows.b, keys, rho, deadline)
            if r is None:
                active, lower = np.zeros(nu + len(rows), bool), None
                if lam is not None:
                    active[:nu], lower = lam.ravel() != 0, lam.ravel() < 0
                working = None
                if len(rows):
                    val = rows.value(u)
                    active[nu:], working = val > -1e-6, val > -_SCREEN_MARGIN
                if active.sum() > nu // 2:  # (DAQP's setup factors the working set, ~|A|^2 N: at 513
                    # of a scramble's 635 constraints 15-50 ms; a cold start's iterations cost less)
                    active, lower = None, None
                fac = fac or dense.factor(system.matrix(dense=True))
                r = dense.solve(fac, g.ravel(), lo, hi, a, rows.b, rho, active, lower, working, keys=keys,
                                deadline=deadline)
        except np.linalg.LinAlgError as exc:
            log.warning("dense QP: %s", exc)
            return None, None
        if not r.ok or not finite(r.u):
            log.warning("dense QP: DAQP exit flag %d after %d iterations", r.flag, r.iterations)
            return None, None
        u_new = r.u.reshape(n, nb)
        return Result(u=u_new, lam=r.lam.reshape(n, nb), mu=r.mu, rows=rows, iterations=r.iterations,
                      converged=True, ku=system.matvec(u_new)), r.warm

    def _input_basis(self, sbar: np.ndarray) -> KroneckerBasis:
        """The preconditioner's basis, with S_bar^T S_bar's eigen-decomposition and the
        preconditioner's kind (pdas.alike, a pass over S) recomputed only when S_bar moved by
        more than 2.5 % (~5 % of the Gram matrix) or the last tick's CG needed more than 3
        iterations per solve (an eigh is ~0.3 ms: a third of a 6-vehicle tick, nothing at 100
        vehicles where CG iterations cost ~1 ms each; a kind gone stale costs CG iterations,
        which refresh it)."""
        d = (sbar - self._s_bar).ravel()
        if self._basis is None or d @ d > 0.025 ** 2 * self._s_bar2 or self._refresh:
            s_eig, uniform = np.linalg.eigh(sbar.T @ sbar), alike(self._spread(), sbar)
            self._basis = KroneckerBasis(self._w_op, self.cfg.r, s_eig, self._w_eig, uniform) \
                if self._basis is None else self._basis.refreshed(s_eig, uniform)
            self._s_bar = sbar.copy()  # (sbar: a buffer)
            if self._c is not None:  # the system's products by condense.c, on this basis
                self._c_system = {"product": self._product,
                                  "jacobi": functools.partial(_CholeskyJacobi, self._c)}
                if self.n <= _PCG_MAX:
                    b = self._basis
                    addresses = tuple(map(native.ptr, (b.vw, b.vs, b.vs_t, b.scale)))
                    self._c_system["pcg"] = functools.partial(self._pcg, addresses)
            self._s_bar2 = float(sbar.ravel() @ sbar.ravel())
        return self._basis

    def _column_stats(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """pdas.column_stats of the weighted sensitivities, in the backend's buffers: condense.c
        leaves the sums there, the spread waits for a refresh of the basis (``_spread``)."""
        if self._c is not None:
            return self._stats[0], self._stats[1], None
        for buf, v in zip(self._stats, column_stats(self._sw)):
            buf[:] = v
        return self._stats

    def _errors(self, U: np.ndarray, ds: np.ndarray | None) -> Callable[[], None]:
        """A function writing e_k = S_k U + s_k (k = 1..H), the workspace's offsets moved by
        ``ds`` (None: as prepared), into the plan states' input buffer (``_States``): by
        condense.c over S's nonzero half, while the workspace is this solution's."""
        def write() -> None:
            e = self._plan_state.ins[1][:, 1:]
            if self._c is not None:
                self._x_in[:] = U
                self._c.offset_matvec(*self._c_errors_args)
            else:
                S = self._aug[:, 1:, :, _C0:].reshape(self.n, 8 * self.H, self.nb)
                np.matmul(S, U[..., None], out=e.reshape(self.n, 8 * self.H, 1))
                e += self._aug[:, 1:, :, 0]
            if ds is not None:
                e += ds
        return write

    def _warm_positions(self, u0: np.ndarray) -> np.ndarray:
        """The positions at the warm start ``u0``, into ``self._p0`` (by condense.c over T's
        nonzero half)."""
        if self._c is None:
            return self._positions(self._pos[..., _C0:], self._pos[..., 0], u0, self._p0)
        self._x_in[:] = u0
        self._c.offset_matvec(*self._c_p0_args)
        return self._p0

    def _pcg(self, basis: tuple, b: np.ndarray, tol2: float, floor: float,
             max_iter: int) -> tuple[np.ndarray, np.ndarray, int]:
        """KroneckerSystem's pcg (every input free, no rows) by condense.c; ``basis``: the
        addresses of the KroneckerBasis' arrays (``_input_basis``)."""
        self._kv[0][:] = b
        it = self._c.kron_pcg(*self._c_kv_args[:8], *basis, self._c_kv_args[8], tol2, floor, max_iter,
                              *self._c_pcg_out)
        return self._pcg_x.copy(), self._pcg_kx.copy(), it

    def _product(self, v: np.ndarray) -> np.ndarray:
        """KroneckerSystem's K v (without its extra term) by condense.c."""
        self._kv[0][:] = v
        self._c.kron_matvec(*self._c_kv_args)
        return self._kv[3].copy()

    def _spread(self) -> np.ndarray:
        """The column statistics' spread, after ``_column_stats``."""
        if self._c is not None:
            self._c.column_spread(*self._c_spread_args)
        return self._stats[2]

    def _shift(self, a: np.ndarray) -> np.ndarray:
        """A plan (n, H mf) moved one stage on, the last stage repeated: the next warm start."""
        return np.concatenate([a[:, self.mf:], a[:, -self.mf:]], axis=1)

    # -------------------------------------------------------------------------- solve
    def solve(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray, xbar: np.ndarray,
              ubar: np.ndarray, sep_pairs: np.ndarray | None = None,
              obstacles: np.ndarray | None = None, response: TickResponse | None = None) -> dict[str, Any]:
        """One RTI step (arrays as QpBackend.solve: x0 on the references' side); ``sep_pairs``:
        (P, 2) pairs kept >= d_min apart this tick (rows are built per tick, so a changing set
        costs no rebuild); ``obstacles``: (k, 4) spheres [x, y, z, r] every vehicle's predicted
        positions stay out of (soft rows as the pairs', static over the horizon; None or k = 0:
        none). ``response``: the actual twist is G U + f, not U (response.py); ubar stays the
        commands' plan (the warm start), the linearisation is at its actual twist."""
        prep = self._prepare(x0, xref, uref, xbar, ubar, sep_pairs, phi=False, response=response)
        sol = self._feedback(prep, obstacles=obstacles)
        return dict(sol, x=formed(sol["x"]))

    def prepare(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray, xbar: np.ndarray,
                ubar: np.ndarray, sep_pairs: np.ndarray | None = None,
                response: TickResponse | None = None) -> None:
        """The preparation phase of a real-time iteration, before the pose is measured: all of
        ``solve`` around a predicted pose ``x0`` (the plan's next state) except the QP solve.
        ``response``: the response-aware prediction from the predicted response state."""
        self._prep = self._prepare(x0, xref, uref, xbar, ubar, sep_pairs, response=response)
        if self._dense_next and self.n <= DENSE_MAX:  # (DAQP solved the last tick: a scramble)
            self._prepare_dense(self._prep)

    def _prepare_dense(self, prep: _Prepared) -> None:
        """A scramble tick's DAQP work, done in the preparation: K's factors, and the QP solved at
        the predicted pose, which the feedback then moves to the measured one (dense.Warm)."""
        try:
            prep.dense_factor = dense.factor(prep.system.matrix(dense=True))
        except np.linalg.LinAlgError:  # (the feedback tries again, and says why)
            return
        t = prep.pos[..., 0]
        g, _ = self._gradient(prep, prep.aug[..., 0], t)
        rows, _, key = self.whole_rows(prep.normals, prep.pos[..., _C0:], t)
        deadline = time.perf_counter() + _DENSE_TIME * self.cfg.ts
        _, prep.dense_warm = self._dense(prep.system, prep.dense_factor, g, rows, key, prep.u0, self._lam,
                                         deadline)

    def feedback(self, x0: np.ndarray, obstacles: np.ndarray | None = None,
                 response: TickResponse | None = None) -> dict[str, Any] | None:
        """The feedback phase: the prepared QP solved from the measured poses ``x0`` (either sign:
        the one on the reference's side is taken), which enter it linearly; None when nothing
        is prepared. Its "x" may be a function forming the plan's states (not needed for the
        setpoints). ``obstacles`` as in ``solve``: they come with the poses, so the preparation
        does not need them. ``response``: the prediction from the measured response state (a
        preparation with a response); its free response enters linearly too."""
        prep, self._prep = self._prep, None
        return None if prep is None else self._feedback(prep, x0, obstacles, response)

    def _prepare(self, x0, xref, uref, xbar, ubar, sep_pairs, phi: bool = True,
                 response: TickResponse | None = None) -> _Prepared:
        """``phi``: for a feedback from another pose (``_condense``); ``response``: as in ``solve``."""
        cfg, n, nb = self.cfg, self.n, self.nb
        self._prep = None  # the workspace is about to change under any earlier preparation
        if self._states is not None:  # ... and under the last solution's states
            self._states()
            self._states = None
        self._set_pairs(sep_pairs if cfg.d_min is not None and sep_pairs is not None else None)
        e0, aug, pos, pb1, reach, phi = self._condense(x0, xref, xbar, ubar, phi, response)
        S = aug[..., _C0:]
        # the default needs no weighting pass over S: a view of the workspace
        Sw = self._sw
        if self._wk_root is not None:
            np.multiply(S, self._wk_root[None, :, None, None], out=Sw.reshape(S.shape))
        T = pos[..., _C0:]
        curvature = self._range_curvature(T, pos[..., 0], pb1)  # its b is the feedback's
        stats = self._column_stats()
        system = KroneckerSystem(Sw, self._input_basis(stats[1]), curvature, stats=stats, tol=_CG_TOL,
                                 u_tol=_CG_U_TOL, **self._c_system)
        # every row at the warm start, now: the feedback re-evaluates only those the measured
        # pose can have moved near their bound (at 50 vehicles, 1225 pairs x 15 stages)
        u0 = self._u if self._u is not None else ubar[..., self.free].reshape(n, nb)
        if not system.uniform:  # unlike vehicles: the block Jacobi of the warm start's sets, now,
            # before the pose (the feedback refactors only the vehicles whose sets it changes)
            system.factor(warm_free(system, self.lo, self.hi, u0, self._lam))
        p0 = self._warm_positions(u0)
        normals, tops, peaks = self._prepared_rows(pb1)
        ref_cost = self._ref_cost(uref, response)
        prep = _Prepared(xref, uref, xbar, ubar, x0, e0, aug, pos, phi, pb1, Sw, system, normals, u0, p0,
                         tops, peaks, reach, ref_cost, response is not None)
        if response is not None and phi is not None:  # (copies: the next linearisation reuses _out)
            ae, be, _, pa, pb, _, _ = self._out
            prep.free_response = response.f[..., self.free].copy()
            prep.stages = (self._blocks(ae, 8, 8).copy(), self._blocks(be, 8, 6)[..., self.free].copy(),
                           self._blocks(pa, 3, 8).copy(), self._blocks(pb, 3, 6)[..., self.free].copy())
        return prep

    def _ref_cost(self, uref: np.ndarray, response: TickResponse | None) -> tuple[np.ndarray, float] | None:
        """The "deviation" input cost's gradient and constant: r |U - target|^2, the target being
        the reference twist or, with a response, the commands that fly it (SwarmResponse.target)."""
        if self.cfg.input_cost != "deviation":
            return None
        target = uref if response is None or response.target is None else response.target
        return (-2.0 * self.cfg.r * target[..., self.free].reshape(self.n, self.nb),
                self.cfg.r * float(np.vdot(target, target)))

    def _blocks(self, m: np.ndarray, rows: int, width: int) -> np.ndarray:
        """CasADi's memory (cols, width, rows) of one linearisation output -> (n, H, rows, width)."""
        return m.reshape(self.n, self.H, width, rows).transpose(0, 1, 3, 2)

    def _free_response_change(self, prep: _Prepared, response: TickResponse) -> tuple[np.ndarray, np.ndarray]:
        """(ds (n, H, 8), dt (n, H, 3)): the errors' and positions' offsets moved by the free
        response's change since the preparation, through the prepared stages (the RTI's linear
        feedback, as for the pose): e_{k+1} += Ae_k de_k + Be_k df_k, p_{k+1} += Pa_k de_k + Pb_k df_k."""
        ae, be, pa, pb = prep.stages
        df = response.f[..., self.free] - prep.free_response  # (n, H, mf)
        n, H = self.n, self.H
        de = np.zeros((n, H + 1, 8))
        for k in range(H):
            de[:, k + 1] = (ae[:, k] @ de[:, k, :, None] + be[:, k] @ df[:, k, :, None])[..., 0]
        dt = (pa @ de[:, :H, :, None] + pb @ df[..., None])[..., 0]
        return de[:, 1:], dt

    def _gradient(self, prep: _Prepared, s: np.ndarray, t: np.ndarray,
                  response: TickResponse | None = None) -> tuple[np.ndarray, float]:
        """The QP's gradient (n, nb) and constant at the errors' offsets ``s`` (n, H, 8) and the
        positions' ``t`` (n, H, 3) of the prepared linearisation; ``response`` as in ``feedback``."""
        n, H = self.n, self.H
        sw = (s if self._wk_root is None else s * self._wk_root[None, :, None]).reshape(n, 8 * H)
        ws = self._w2 @ sw
        g = (ws[:, None] @ prep.s_weighted)[:, 0]
        c0 = 0.5 * float(np.vdot(sw, ws))
        ref_cost = prep.ref_cost if response is None or response.target is None else \
            self._ref_cost(prep.uref, response)  # (the measured response state moves the target)
        if ref_cost is not None:
            g += ref_cost[0]
            c0 += ref_cost[1]
        curvature = self._range_curvature(prep.pos[..., _C0:], t, prep.pb1)
        if curvature is not None:
            rows_c, wt = curvature
            g = g + rows_c.adjoint(-wt * rows_c.b, n)
            c0 += 0.5 * float((wt * rows_c.b ** 2).sum())
        return g, c0

    def _feedback(self, prep: _Prepared, x0: np.ndarray | None = None, obstacles: np.ndarray | None = None,
                  response: TickResponse | None = None) -> dict[str, Any]:
        """The QP from the measured poses ``x0``; None: at the pose prepared around (a whole
        tick: the offsets and rows as prepared). ``obstacles``: as in ``solve``; ``response``: as
        in ``feedback``."""
        cfg, n, H, mf, nb = self.cfg, self.n, self.H, self.mf, self.nb
        t_start = time.perf_counter()
        deadline = t_start + cfg.solve_budget * cfg.ts
        xref, uref, system = prep.xref, prep.uref, prep.system
        T = prep.pos[..., _C0:]
        if x0 is None:
            x0, e0, p0, moved = prep.x0, prep.e0, prep.p0, self._still
            s, t, ds = prep.aug[..., 0], prep.pos[..., 0], None
        else:  # the measured pose enters through e_0 alone: offsets move by Phi_k (e_0 - e_0 predicted)
            x0, e0 = (a.copy() for a in self._on_side(x0, xref[:, 0]))  # x0 on the references' side
            change = prep.phi @ (e0 - prep.e0)[..., None]  # (batched matmuls: half an einsum's time)
            ds = change[:, :8 * H].reshape(n, H, 8)
            dt = change[:, 8 * H:].reshape(n, H, 3)
            if prep.stages is not None and response is not None:
                ds_f, dt_f = self._free_response_change(prep, response)
                ds, dt = ds + ds_f, dt + dt_f
            s = prep.aug[..., 0] + ds
            t = prep.pos[..., 0] + dt
            # the rows at the warm start: the prepared positions moved by the measured pose
            p0 = prep.p0 + dt
            moved = np.sqrt(np.vecdot(dt, dt).max(axis=1))  # (n,) p0 - prep.p0 = dt
        g, c0 = self._gradient(prep, s, t, response)

        u0 = prep.u0
        if obstacles is not None and not len(obstacles):
            obstacles = None
        normals, tops, peaks = self._with_obstacles(prep.normals, prep.tops, prep.peaks, prep.pb1, prep.p0,
                                                    obstacles)
        vals, specs, bounds = self._rows(p0, normals, (prep.p0, tops), -_SCREEN_MARGIN, moved, peaks)
        since = (p0, bounds)
        seen: list[np.ndarray | None] = [None] * len(vals)  # working flags per candidate row

        def admit(values: list[np.ndarray | None], above: float) -> Rows:
            """Rows not yet working whose value exceeds ``above``, materialised and marked."""
            rows = self._no_rows
            for gi, v in enumerate(values):
                if v is None:
                    continue
                sel = v > above
                if seen[gi] is not None:
                    sel &= ~seen[gi]
                if sel.any():
                    seen[gi] = sel if seen[gi] is None else seen[gi] | sel
                    rows = rows.extend(self._materialise(specs[gi], np.nonzero(sel), T, t))
            return rows

        working = admit(vals, -_SCREEN_MARGIN)  # near their bound at the warm start

        def screen(u):  # violated at u (the positions only when a row can have come near)
            du = u - u0
            if not self._may_pass(bounds, prep.reach * np.sqrt(np.vecdot(du, du)), normals, 1e-9):
                return None
            return admit(self._rows(self._positions(T, t, u), normals, since)[0], 1e-9)

        # with an exact fallback at hand (n <= FALLBACK_MAX) pdas gives up early (6 iterations: a
        # settling tick takes 2-4); up to DENSE_MAX vehicles DAQP then solves the tick exactly on K
        # formed (dense.py), hot-started from pdas' last sets, and the ticks after it while rows
        # other than the box's stay active (separation, range: a scramble, where pdas cycles; the
        # climb's ground-floor rows go back to pdas); above FALLBACK_MAX a tick is pdas' iterate
        small, use_dense = n <= FALLBACK_MAX, n <= DENSE_MAX
        lam0 = self._lam

        def active_set() -> Result:
            return solve(system, g, self.lo, self.hi, working, cfg.slack_weight, lam0=lam0, u0=u0,
                         screen=screen, deadline=deadline, max_tight=48 if small else _TIGHT_LARGE,
                         max_iter=6 if small else _ITER_LARGE)

        t_solve = time.perf_counter()
        res = first = None if use_dense and self._dense_next else active_set()
        t_solve = time.perf_counter() - t_solve
        if use_dense and (res is None or not res.converged):
            rows, kind, key = self.whole_rows(normals, T, t)
            start = (u0, lam0) if res is None else (res.u, res.lam)
            exact, _ = self._dense(system, prep.dense_factor, g, rows, key, *start,
                                   t_start + _DENSE_TIME * cfg.ts, prep.dense_warm)
            self._dense_next = exact is not None and bool((exact.mu[kind != _BOX] > 0).any())
            if exact is not None:
                self.fallbacks += 1
                res = exact
            elif res is None:
                res = active_set()
        elif use_dense:
            self._dense_next = False
        if self.observer is not None:
            rows, kind, _ = self.whole_rows(normals, T, t)
            self.observer(CondensedQp(system, g, self.lo, self.hi, rows, kind, cfg.slack_weight, u0, lam0),
                          first, t_solve)
        fb = self.fallback is not None and obstacles is None and not prep.response
        if not res.converged and fb and time.perf_counter() < deadline:  # (DAQP failed, not for
            # time: not seen in any corpus QP, docs/solvers.md; past the budget pdas' iterate stands)
            sol = self.fallback.solve(x0, xref, uref, prep.xbar, prep.ubar)
            self.fallbacks += 1
            self.sparse_fallbacks += 1
            log.debug("active set did not settle in %d iterations: sparse QP fallback (%s)", res.iterations,
                      sol["status"])
            if sol["ok"]:
                u_fb = sol["u"][..., self.free].reshape(n, nb)
                self._u, self._lam = self._shift(u_fb), None
                return dict(sol, iterations=res.iterations + sol["iterations"])
        U = res.u
        ok = finite(U)
        self.cg_iterations = system.iterations
        self._refresh = system.iterations > 3 * max(res.iterations - 1, 1)
        viol = np.maximum(res.rows.value(U), 0.0) if len(res.rows) else np.zeros(0)
        if ok:  # (no multiplier: no input at a bound, the steady state; then None is the same warm start)
            self._u, self._lam = self._shift(U), self._shift(res.lam) if res.lam.any() else None
        if ok and len(self._range) and (len(res.rows) or self._range_mu is not None):
            mu = np.zeros(len(self._range) * H)
            rng = (res.rows.tag >= 0) & (res.rows.tag < mu.size)
            mu[res.rows.tag[rng]] = res.mu[rng]
            mu = mu.reshape(len(self._range), H)
            mu = np.concatenate([mu[:, 1:], mu[:, -1:]], axis=1)
            self._range_mu = mu if mu.any() else None
        if not ok:
            self.reset()
        u = np.zeros((n, H, 6))
        u[..., self.free] = U.reshape(n, H, mf)
        self._states = _States(self._plan_state, xref, e0, self._errors(U, ds))
        cost = 0.5 * float(np.vdot(U, res.ku)) + float(np.vdot(U, g)) + c0
        if viol.size:
            cost += cfg.slack_weight * float(viol.sum())
        status = "ok" if ok else "non-finite solution"
        if ok and not res.converged:
            log.debug("active-set iteration cap (%d): bounded-time RTI step", res.iterations)
        slack = float(viol.max()) if viol.size else 0.0
        return {"ok": ok, "status": status, "x": self._states, "u": u, "slack": slack,
                "cost": cost, "iterations": res.iterations}
