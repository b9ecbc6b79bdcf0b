"""A primal-dual active-set QP solver for the condensed Net-MPC (pure numpy, no symbolic work).

    min_U  1/2 U^T K U + g^T U + rho sum_r max(0, a_r U - b_r)   s.t.  lo <= U <= hi

Input boxes are hard, the state-constraint rows a_r U <= b_r soft with an exact L1 penalty
(zero violation whenever the rows can be met; the multiplier mu_r lives in [0, rho]). This is
the semismooth Newton method of Hintermueller, Ito and Kunisch (2002) on the KKT conditions

    K U + g + lam + A^T mu = 0,   lam in N_box(U),   mu = clip(mu + kappa (A U - b), 0, rho):

each iteration guesses which bounds hold and which rows are inactive / tight / saturated, solves
one linear system for that guess, and stops when the guess reproduces itself (an exact KKT
point, up to the linear solver's accuracy). Warm-started from the previous tick's sets, a
steady-state tick is one linear solve; a transient with saturated inputs typically 2-4.

The linear algebra is behind ``System`` (``solve`` on the free variables, ``matvec``), here
``KroneckerSystem``: preconditioned conjugate gradients, cost linear in the number of vehicles
per iteration (it beat a dense Cholesky already at n = 6, docs/performance.md). Tight rows
are equality constraints of that solve (projected CG: one right-hand side whatever their
number).

Bounded time: at most ``max_tight`` rows are held tight per iteration (the most violated; a
swarm converging from a scramble can have hundreds of separation rows at their bound) and at
most ``max_iter`` iterations; an iterate cut off there is a real-time-iteration step (input
boxes met, rows soft), refined by the next tick.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp


class System(Protocol):
    """K for vectors shaped (n, nb[, k]): n vehicle blocks of nb inputs each."""

    diag: np.ndarray  # (n, nb), the diagonal of K

    def matvec(self, v: np.ndarray) -> np.ndarray: ...

    def solve(self, free: np.ndarray, rhs: np.ndarray, cols: np.ndarray | None = None,
              d: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, K x, mu) with K_FF x_F = rhs_F - (cols mu)_F, x = 0 off F, and cols_F^T x = d
        (free: (n, nb) bool; rhs: (n, nb, 1); cols: (n, nb, t) or None, then mu is empty).
        K x on every variable, not only the free ones: the fixed ones' multipliers need it."""
        ...


# Largest relative spread |S_i - S_bar| / |S_bar| for which the Kronecker preconditioner is
# used; above it, block Jacobi. Where they cross, CG iterations to 1e-6 (one right-hand side):
# 100-vehicle climb, spread 0.13-0.16: Kronecker 7 (12-15 with the tick's bounds masked), block
# Jacobi 11; 50-vehicle scramble, spread 0.37 / 1.39 / 3.0: Kronecker 13 / 32 / 130, block
# Jacobi 11. Below the crossover the Kronecker one also saves the blocks' inverses (at 100
# vehicles ~20 ms a tick).
_ALIKE = 0.25


class Jacobi(Protocol):
    """Block Jacobi's M^-1: ``factor(blocks, free, redo)`` takes the listed vehicles' blocks
    (n, nb, nb) on their free variables (free (n, nb) bool, the whole current set); ``apply(v)``
    is M^-1 v for v (n, nb, k), zero off the free variables."""

    def factor(self, blocks: np.ndarray, free: np.ndarray, redo: np.ndarray) -> None: ...

    def apply(self, v: np.ndarray) -> np.ndarray: ...


class InverseJacobi:
    """numpy's block Jacobi: each masked block inverted whole, its fixed rows and columns
    made identity (then masked: LU may leave rounding where the fixed blocks are exact zeros)."""

    def __init__(self, n: int, nb: int) -> None:
        self._inv = np.empty((n, nb, nb))
        self._mask: np.ndarray | None = None

    def factor(self, blocks: np.ndarray, free: np.ndarray, redo: np.ndarray) -> None:
        f = free[redo].astype(float)
        blk = blocks[redo] * (f[:, :, None] * f[:, None, :])
        i, j = np.nonzero(~free[redo])
        blk[i, j, j] = 1.0
        self._inv[redo] = np.linalg.inv(blk)
        self._mask = None if free.all() else free[..., None].astype(float)

    def apply(self, v: np.ndarray) -> np.ndarray:
        return self._inv @ v if self._mask is None else self._inv @ v * self._mask


def column_stats(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ss, sbar, spread) of s (n, R, nb): each vehicle's column sums of squares (n, nb), the
    mean over vehicles (R, nb) and |S_i - S_bar|_F^2 (n,), without a copy of s (as condense.c's
    ``column_stats``)."""
    n = s.shape[0]
    ss = np.einsum("nij,nij->nj", s, s)
    sbar = np.einsum("nij->ij", s) / n  # (a strided mean is twice as slow)
    spread = ss.sum(axis=1) - 2 * np.einsum("nij,ij->n", s, sbar) + float((sbar ** 2).sum())
    return ss, sbar, spread


def alike(spread: np.ndarray, sbar: np.ndarray) -> bool:
    """Whether the Kronecker preconditioner fits vehicles of this ``column_stats`` spread and
    mean: it assumes S_i ~ S_bar, and far from the references (a formation change of tens of
    metres) the yaw columns differ with each vehicle's offset."""
    return bool(spread.max() <= _ALIKE ** 2 * float(np.vdot(sbar, sbar)))


class KroneckerBasis:
    """What K and its preconditioner take from the graph W (fixed) and from S_bar^T S_bar's
    spectrum (refreshed now and then, ``KroneckerSystem``): made once per refresh, not per tick.
    ``w_eig``: W's eigen-decomposition when the caller has it; ``uniform``: the preconditioner's
    kind (``alike``) decided with the spectrum, else by each system from its own statistics."""

    def __init__(self, w: np.ndarray | sp.csr_matrix, r: float, s_eig: tuple[np.ndarray, np.ndarray],
                 w_eig: tuple[np.ndarray, np.ndarray] | None = None, uniform: bool | None = None) -> None:
        # (w dense for small swarms: a sparse product's call overhead is ~10 us)
        self.w, self.r, self.uniform = w, r, uniform
        self.w2, self.w2_diag = 2.0 * w, 2.0 * w.diagonal()
        self.w_eig = w_eig if w_eig is not None else np.linalg.eigh(w.toarray() if sp.issparse(w) else w)
        (lam_w, vw), (lam_s, vs) = self.w_eig, s_eig
        # row-major, and V_S^T too (for loops along rows: condense.c's kron_pcg)
        self.vw, self.vs, self.vs_t = (np.ascontiguousarray(a) for a in (vw, vs, vs.T))
        self.scale = 1.0 / (2.0 * lam_w[:, None] * np.maximum(lam_s, 0.0)[None] + 2.0 * r)  # (n, nb)

    def refreshed(self, s_eig: tuple[np.ndarray, np.ndarray], uniform: bool | None = None) -> KroneckerBasis:
        """The same graph with a new S_bar spectrum."""
        return KroneckerBasis(self.w, self.r, s_eig, self.w_eig, uniform)


class KroneckerSystem:
    """K = 2 S^T (W kron I8) S + 2 r I with S block-diagonal over vehicles, never formed.

    Solved by conjugate gradients on the free variables, all right-hand sides at once. The
    preconditioner is K exactly when every vehicle has the same sensitivity S_i = S_bar:
    (W kron 2 S_bar^T S_bar + 2 r I)^-1, applied through the eigenvectors of W (fixed per graph)
    and of S_bar^T S_bar, O(n^2 nb + n nb^2). In error coordinates the inputs act through each
    vehicle's own body frame, so near the references the S_i differ only by the headings: CG
    needs a handful of iterations, whatever the graph's conditioning (far from them, the yaw
    columns grow with each vehicle's offset: see ``alike``).
    ``basis`` may hold an older tick's spectrum (it only has to be close: CG corrects the rest);
    ``stats`` are ``column_stats(s)`` when the caller has them (the spread may be None when
    ``basis`` decides the preconditioner's kind).
    ``extra`` = (rows C, weights c): a low-rank term C^T diag(c) C added to K (the constraint
    curvature of an SQP Hessian), left to CG. When the S_i are unlike, the preconditioner is
    each vehicle's masked diagonal block instead (block Jacobi). ``product``: K v without
    ``extra`` for one v (n, nb), when the caller has a faster one (condensed.py: over S's
    nonzero half, in C); ``pcg(b, tol^2, floor, max_iter) -> (x, K x, iterations)``: ``solve``'s
    CG with the Kronecker preconditioner, every variable free and no rows, likewise; ``jacobi(n,
    nb)``: the block Jacobi's implementation (``Jacobi``; numpy's by default).
    """

    def __init__(self, s: np.ndarray, basis: KroneckerBasis, extra: tuple[Rows, np.ndarray] | None = None,
                 tol: float = 1e-10, max_iter: int = 300,
                 stats: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None,
                 u_tol: float = 0.0, product: Callable[[np.ndarray], np.ndarray] | None = None,
                 pcg: Callable[..., tuple[np.ndarray, np.ndarray, int]] | None = None,
                 jacobi: Callable[[int, int], Jacobi] = InverseJacobi) -> None:
        self._product, self._pcg, self._make_jacobi = product, pcg, jacobi
        self.extra = extra if extra is not None and len(extra[0]) else None
        self.s = s  # (n, 8H, nb), weights already folded in
        self.n, _, self.nb = s.shape
        self._w2, self._w2_diag, self.r = basis.w2, basis.w2_diag, basis.r
        self.vw, self.vs, self.scale = basis.vw, basis.vs, basis.scale
        self.tol, self.max_iter = tol, max_iter
        # K >= 2 r I (also on the tight rows' null space), so a residual below 2 r u_tol puts the
        # solution within u_tol (2-norm over the whole plan) of the exact one, however small
        self._floor = (2.0 * self.r * u_tol) ** 2
        ss, sbar, spread = column_stats(s) if stats is None else stats
        self.diag = self._w2_diag[:, None] * ss
        self.diag += 2.0 * self.r
        self.uniform = basis.uniform if basis.uniform is not None else alike(spread, sbar)
        self.iterations = 0
        self._blocks: np.ndarray | None = None  # block Jacobi: each vehicle's 2 w_ii S^T S + 2 r I
        self._jacobi: Jacobi | None = None  # ... factored for the free set _factored
        self._factored = np.zeros(0, bool)

    def matvec(self, v: np.ndarray) -> np.ndarray:
        squeeze = v.ndim == 2
        v3 = v[..., None] if squeeze else v
        if self._product is not None and v3.shape[2] == 1:
            out = self._product(v3[..., 0])[..., None]
        else:
            y = self.s @ v3  # (n, 8H, k)
            z = (self._w2 @ y.reshape(self.n, -1)).reshape(y.shape)
            out = (z.transpose(0, 2, 1) @ self.s).transpose(0, 2, 1)  # S^T z as (z^T S)^T
            out += (2.0 * self.r) * v3
        if self.extra is not None:
            c, wt = self.extra
            out += c.transpose_times(wt[:, None] * c.times(v3), self.n)
        return out[..., 0] if squeeze else out

    def matrix(self, dense: bool = True) -> np.ndarray | sp.csr_matrix:
        """K itself, (n nb, n nb): dense, or sparse with the blocks of W's nonzeros (for a solver
        that factors K, and the corpus of benchmarks/qp_solvers.py)."""
        n, nb = self.n, self.nb
        w2 = self._w2.toarray() if sp.issparse(self._w2) else np.asarray(self._w2)
        i, j = np.nonzero(w2)
        blocks = w2[i, j, None, None] * (self.s[i].transpose(0, 2, 1) @ self.s[j])  # (nnz, nb, nb)
        if dense:
            k = np.zeros((n, nb, n, nb))
            k[i, :, j, :] = blocks
            k = k.reshape(n * nb, n * nb)
            k[np.diag_indices(n * nb)] += 2.0 * self.r
        else:
            rows = (i[:, None, None] * nb + np.arange(nb)[None, :, None]).repeat(nb, axis=2)
            cols = (j[:, None, None] * nb + np.arange(nb)[None, None, :]).repeat(nb, axis=1)
            k = sp.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(n * nb, n * nb))
            k = k + sp.identity(n * nb, format="csr") * (2.0 * self.r)
        if self.extra is not None:
            c, wt = self.extra
            a = c.matrix(n)
            ck = a.T @ sp.diags(wt) @ a
            k = k + (ck.toarray() if dense else ck)
        return k

    def _precondition(self, v: np.ndarray) -> np.ndarray:
        """(V_W kron V_S) diag(scale) (V_W kron V_S)^T v, the input basis applied to each
        vehicle's right-hand sides as rows of one matrix: one product, where a batch of (nb, nb)
        x (nb, k) products is one BLAS call per vehicle (3 right-hand sides at 6 vehicles: 65 ->
        46 us; one: the same)."""
        n, nb, k = v.shape
        y = self.vw.T @ v.reshape(n, nb * k)
        if k == 1:
            y = ((y @ self.vs) * self.scale) @ self.vs.T
        else:
            y = y.reshape(n, nb, k).transpose(0, 2, 1).reshape(n * k, nb) @ self.vs
            y = (y.reshape(n, k, nb) * self.scale[:, None]).reshape(n * k, nb) @ self.vs.T
            y = y.reshape(n, k, nb).transpose(0, 2, 1).reshape(n, nb * k)
        return (self.vw @ y).reshape(n, nb, k)

    def factor(self, free: np.ndarray) -> None:
        """The block Jacobi preconditioner (unlike vehicles) of this free set, ahead of
        ``solve`` when the caller knows the set (a preparation phase: the warm start's); only
        the vehicles whose free set changed since are factored again. Nothing to do for the
        Kronecker preconditioner."""
        if self.uniform:
            return
        if self._jacobi is None:
            self._blocks = self._w2_diag[:, None, None] * (self.s.transpose(0, 2, 1) @ self.s)
            self._blocks[:, np.arange(self.nb), np.arange(self.nb)] += 2.0 * self.r
            self._jacobi, redo = self._make_jacobi(self.n, self.nb), np.arange(self.n)
        else:
            redo = np.flatnonzero((free != self._factored).any(axis=1))
            if not redo.size:
                return
        self._jacobi.factor(self._blocks, free, redo)
        self._factored = free.copy()

    def _preconditioner(self, free: np.ndarray, m: np.ndarray | None) -> Callable[[np.ndarray], np.ndarray]:
        """M^-1 on vectors (n, nb, k), zero off F (``m``: F's mask, None: every variable free)."""
        if self.uniform:  # masked Kronecker: still close while the vehicles are alike
            def prec(v):
                return self._precondition(v) if m is None else self._precondition(v) * m
        else:
            # unlike vehicles (far from their references, each with its own active bounds) break
            # the Kronecker structure: solve with each vehicle's masked block exactly and leave only
            # the graph coupling to CG (CG iterations per solve in a 50-vehicle scramble: 300+
            # (unconverged) -> ~13-20)
            self.factor(free)
            prec = self._jacobi.apply
        return prec

    def solve(self, free: np.ndarray, rhs: np.ndarray, cols: np.ndarray | None = None,
              d: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """min 1/2 x^T K x - rhs^T x on F, subject to C x = d when rows are given (C = cols^T,
        cols (n, nb, t): the tight rows): (x, K x, mu) with K x - rhs + C^T mu = 0 on F.

        Preconditioned CG on one right-hand side; with rows, projected CG (Gould, Hribar &
        Nocedal 2001) with the residual update that keeps it stable, where their Schur
        complement would need one right-hand side per row (at 50 vehicles with 8 tight rows
        ~4x the time per iteration). The projection is taken in the preconditioner's metric,
        from G = C M^-1 C^T (t x t, set up once); the multipliers are what the projections
        took out of the residual. Dependent rows (or rows with every variable fixed) get G's
        pseudo-inverse: the least-squares split. The search directions stay zero off F, so
        K p is the whole product K_.F p_F: accumulated, it gives K x with no product of its
        own."""
        m = None if free.all() else free[..., None].astype(float)
        b = rhs if m is None else rhs * m
        t = 0 if cols is None else cols.shape[2]
        if not t and m is None and self._pcg is not None and self.extra is None and self.uniform and \
                rhs.shape[2] == 1:  # (the steady state: the caller's CG in one call)
            x, kx, it = self._pcg(rhs[..., 0], self.tol ** 2, self._floor, self.max_iter)
            self.iterations += it
            return x[..., None], kx[..., None], np.zeros(0)
        # (built on first use: a settled tick's right-hand side is below the floor, no iteration)
        prec = self._preconditioner(free, m) if t else None

        def dot(a, v):
            return float(np.vdot(a, v))

        if t:
            c = cols if m is None else cols * m
            z_c = prec(c)  # M^-1 C^T, (n, nb, t)
            c2 = c.reshape(-1, t)  # (a BLAS product: einsum's loop took seconds at ~1600 rows)
            g = c2.T @ z_c.reshape(-1, t)
            ev, vec = np.linalg.eigh(0.5 * (g + g.T))
            keep = ev > 1e-12 * max(float(ev[-1]), 1e-300)
            g_pinv = (vec[:, keep] / ev[keep]) @ vec[:, keep].T
            x = z_c @ (g_pinv @ d)[:, None]  # C x = d (on the rows' range): a feasible start
            kx = self.matvec(x)
            res = b - (kx if m is None else kx * m)
        else:
            x, kx, res = np.zeros(b.shape), np.zeros(b.shape), b.copy()
        mu = np.zeros(t)

        def project(res):  # the rows' part of res in the M^-1 metric, taken out: M^-1 res then
            z = prec(res)
            lam = g_pinv @ (z.reshape(1, -1) @ c2)[0]
            res -= c @ lam[:, None]
            z -= z_c @ lam[:, None]
            mu[:] += lam
            return z

        # with rows the residual means something only once their part is out (which takes the
        # preconditioner); without, the next direction's preconditioning waits for the test
        z = project(res) if t else None
        # relative to what the rows leave of the residual: the reduced problem's right-hand side
        # (b itself is mostly C^T mu when the rows carry the load); and the absolute floor
        rr = dot(res, res)
        stop = max(self.tol ** 2 * max(rr, 1e-300), self._floor)
        it, p, rz = 0, None, 1.0
        while it < self.max_iter and rr > stop:  # (none: x = 0 is within it, a settled hold)
            it += 1
            if prec is None:
                prec = self._preconditioner(free, m)
            z = prec(res) if z is None else z
            rz_new = dot(res, z)
            p = z if p is None else z + (rz_new / max(rz, 1e-300)) * p
            rz = rz_new
            kp = self.matvec(p)
            ap = kp if m is None else kp * m
            # K is positive definite: p^T K p and r^T z vanish only with r (then so does the step)
            alpha = rz / max(dot(p, ap), 1e-300)
            x += alpha * p
            kx += alpha * kp
            res -= alpha * ap
            z = project(res) if t else None
            rr = dot(res, res)
        self.iterations += it + (1 if t else 0)  # (with rows, the feasible start's product)
        return x, kx, mu


@dataclass
class Rows:
    """Rows a_r U (<= b_r), each touching one or two vehicle blocks (ib = -1: one); ``tag``
    is the caller's name for a row (e.g. which constraint and stage), carried along."""

    ia: np.ndarray  # (R,) int
    ca: np.ndarray  # (R, nb)
    ib: np.ndarray  # (R,) int
    cb: np.ndarray  # (R, nb), zeros where ib = -1
    b: np.ndarray  # (R,)
    tag: np.ndarray  # (R,) int

    _FIELDS = ("ia", "ca", "ib", "cb", "b", "tag")

    @staticmethod
    def empty(nb: int) -> Rows:
        z = np.zeros(0, int)
        return Rows(z, np.zeros((0, nb)), z.copy(), np.zeros((0, nb)), np.zeros(0), z.copy())

    def __len__(self) -> int:
        return self.b.size

    def extend(self, other: Rows) -> Rows:
        return Rows(*(np.concatenate([getattr(self, f), getattr(other, f)]) for f in self._FIELDS))

    def subset(self, sel: np.ndarray) -> Rows:
        return Rows(*(getattr(self, f)[sel] for f in self._FIELDS))

    def matrix(self, n: int) -> sp.csr_matrix:
        """A as a sparse (R, n nb) matrix, built once per row set: the products below are then
        single sparse calls (np.add.at over thousands of rows cost tens of ms a tick)."""
        if getattr(self, "_a", None) is None or self._a.shape[1] != n * self.ca.shape[1]:
            nb = self.ca.shape[1]
            two = np.flatnonzero(self.ib >= 0)
            j = np.arange(nb)
            rows = np.concatenate([np.repeat(np.arange(len(self)), nb), np.repeat(two, nb)])
            cols = np.concatenate([(self.ia[:, None] * nb + j).ravel(),
                                   (self.ib[two][:, None] * nb + j).ravel()])
            data = np.concatenate([self.ca.ravel(), self.cb[two].ravel()])
            keep = data != 0
            self._a = sp.csr_matrix((data[keep], (rows[keep], cols[keep])), shape=(len(self), n * nb))
        return self._a

    # Few rows (the usual case): dense einsums beat building a sparse matrix. Many rows (a
    # scramble): one sparse product beats numpy's scatter-add by far.
    _SPARSE_FROM = 64

    def value(self, u: np.ndarray) -> np.ndarray:
        """A U - b."""
        if not len(self):
            return self.b
        if len(self) >= self._SPARSE_FROM:
            return self.matrix(u.shape[0]) @ u.ravel() - self.b
        ib = np.maximum(self.ib, 0)
        return np.vecdot(self.ca, u[self.ia]) + np.vecdot(self.cb, u[ib]) - self.b

    def adjoint(self, mu: np.ndarray, n: int) -> np.ndarray:
        """A^T mu as (n, nb)."""
        return self.transpose_times(mu[:, None], n)[..., 0]

    def columns(self, sel: np.ndarray, n: int) -> np.ndarray:
        """A_sel^T as (n, nb, |sel|)."""
        idx = np.flatnonzero(sel)
        if len(self) >= self._SPARSE_FROM:
            return self.matrix(n)[idx].T.toarray().reshape(n, self.ca.shape[1], -1)
        out = np.zeros((n, self.ca.shape[1], idx.size))
        cols = np.arange(idx.size)
        out[self.ia[idx], :, cols] = self.ca[idx]
        two = self.ib[idx] >= 0
        out[self.ib[idx][two], :, cols[two]] += self.cb[idx][two]
        return out

    def times(self, v: np.ndarray) -> np.ndarray:
        """A v for v (n, nb, k): (R, k)."""
        n, nb, k = v.shape
        if len(self) >= self._SPARSE_FROM:
            return self.matrix(n) @ v.reshape(n * nb, k)
        return (np.einsum("rj,rjk->rk", self.ca, v[self.ia]) +
                np.einsum("rj,rjk->rk", self.cb, v[np.maximum(self.ib, 0)]))

    def transpose_times(self, m: np.ndarray, n: int) -> np.ndarray:
        """A^T m for m (R, k): (n, nb, k)."""
        if len(self) >= self._SPARSE_FROM:
            return (self.matrix(n).T @ m).reshape(n, self.ca.shape[1], -1)
        out = np.zeros((n, self.ca.shape[1], m.shape[1]))
        np.add.at(out, self.ia, self.ca[:, :, None] * m[:, None, :])
        two = self.ib >= 0
        np.add.at(out, self.ib[two], self.cb[two][:, :, None] * m[two][:, None, :])
        return out


@dataclass
class Result:
    u: np.ndarray  # (n, nb)
    lam: np.ndarray  # (n, nb) bound multipliers (> 0 at hi, < 0 at lo)
    mu: np.ndarray  # (R,) row multipliers in [0, rho], for the final working rows
    rows: Rows  # the final working rows (the screened ones plus those found violated)
    iterations: int
    converged: bool
    ku: np.ndarray  # (n, nb) K u, for the caller's cost


def _at_bounds(u: np.ndarray, lam: np.ndarray, d: np.ndarray,
               scaled: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The guess of which inputs hold their upper / lower bound: lam + d (u - hi) > 0 as
    lam + d u > d hi (``scaled`` = (d lo, d hi)). (Without multipliers it is u > hi: d > 0.)"""
    shifted = lam + d * u
    return shifted > scaled[1], shifted < scaled[0]


def _start(system: System, lo: np.ndarray, hi: np.ndarray, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``solve``'s scaling d (K's diagonal, floored) and first iterate (the warm start in the boxes)."""
    return np.maximum(system.diag, 1e-12), np.minimum(np.maximum(u0, lo), hi)


def warm_free(system: System, lo: np.ndarray, hi: np.ndarray, u0: np.ndarray, lam0: np.ndarray | None
              ) -> np.ndarray:
    """The free set of ``solve``'s first iteration from this warm start: a real-time iteration
    knows it before the pose, to factor the system's preconditioner ahead (``factor``)."""
    if lam0 is None:  # (the warm start is clipped into the boxes: every input free)
        return np.ones(u0.shape, bool)
    d, u = _start(system, lo, hi, u0)
    up, dn = _at_bounds(u, lam0, d, (d * lo, d * hi))
    return ~(up | dn)


def solve(system: System, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, rows: Rows, rho: float,
          lam0: np.ndarray | None = None, u0: np.ndarray | None = None, screen=None,
          max_iter: int = 12, max_tight: int = 48, deadline: float | None = None) -> Result:
    """The QP of the module docstring. ``rows``: the working rows to start from; ``screen(u)``
    returns rows violated at u that are not yet working (or None), so rows far from active
    never cost anything and no violated row is missed. ``u0``, ``lam0``: warm start.
    ``deadline`` (a time.perf_counter() value): no new iteration starts after it."""
    n, nb = g.shape
    scaled = None  # (d lo, d hi), made when a multiplier is nonzero
    zero = np.zeros(g.shape)  # (never written to: the multipliers of a guess with no input at a bound)
    d, u = _start(system, lo, hi, u0 if u0 is not None else zero)
    lam = lam0 if lam0 is not None else zero  # (not written to either)
    mu = np.zeros(len(rows))
    kappa: np.ndarray | None = None
    sets = None
    converged = False
    it = 0
    none = np.zeros(0, bool)
    while it < max_iter and (deadline is None or time.perf_counter() < deadline):
        it += 1
        if lam is zero:
            up, dn = u > hi, u < lo
        else:
            if scaled is None:
                scaled = (d * lo, d * hi)
            up, dn = _at_bounds(u, lam, d, scaled)
        if not len(rows):  # (the usual steady state: no state constraint near its bound)
            sat = tight = none
        else:
            if kappa is None or kappa.size != len(rows):  # (re)computed when rows were added
                kappa = 1.0 / np.maximum((rows.ca ** 2 / d[rows.ia]).sum(1) +
                                         (rows.cb ** 2 / d[np.maximum(rows.ib, 0)]).sum(1), 1e-300)
            val = rows.value(u)
            v = mu + kappa * val
            sat, tight = v >= rho, (v > 0) & (v < rho)
        if len(rows) > max_tight and tight.sum() > max_tight:
            keep = np.flatnonzero(tight)[np.argsort(-val[tight])[:max_tight]]
            tight[:] = False
            tight[keep] = True
        new = (up.tobytes(), dn.tobytes(), sat.tobytes(), tight.tobytes())
        if new == sets:
            extra = screen(u) if screen is not None else None
            if extra is None or not len(extra):
                converged = True
                break
            rows = rows.extend(extra)  # violated rows enter as inactive; the next guess moves them
            mu = np.concatenate([mu, np.zeros(len(extra))])
            sets = None
            continue
        sets = new
        fixed = up | dn
        free = ~fixed
        bounded = bool(fixed.any())  # (not in the steady state: no input at a bound)
        ufix = np.where(up, hi, np.where(dn, lo, 0.0)) if bounded else None
        kfix = system.matvec(ufix) if bounded else None
        base = g + kfix if bounded else g
        if len(rows):
            mu = np.where(sat, rho, 0.0)
            if sat.any():
                base = base + rows.adjoint(mu, n)
        if len(rows) and tight.any():  # held at their bound: a (y + ufix) = b on each tight row
            ti = np.flatnonzero(tight)
            x, kx, mu[ti] = system.solve(free, -base[..., None], rows.columns(tight, n),
                                         -rows.subset(ti).value(ufix) if bounded else rows.b[ti])
        else:
            x, kx, _ = system.solve(free, -base[..., None])
        u, ku = x[..., 0], kx[..., 0]  # u is zero off F: ufix goes there
        if bounded:
            u, ku = u + ufix, ku + kfix
            lam = np.where(free, 0.0, -(ku + g + rows.adjoint(mu, n) if len(rows) else ku + g))
        else:
            lam = zero
    if not converged:  # a capped iterate: its free part may sit outside the boxes
        u = np.minimum(np.maximum(u, lo), hi)
        ku = system.matvec(u)
    return Result(u=u, lam=lam, mu=mu, rows=rows, iterations=it, converged=converged, ku=ku)
