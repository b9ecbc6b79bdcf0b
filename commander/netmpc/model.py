"""The per-vehicle symbolic DQ model, built once from commander.dq (no formula re-derived here).

One CasADi Function per piece (step, its Jacobians, position and its Jacobian), and the
point functions the condensed backend evaluates over all vehicles x horizon in one call
(``Batched``: compiled loops over the points, pointwise.py), not n H Python calls.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from commander import dq

from . import pointwise


class VehicleModel:
    """Exact discrete DQ kinematics x+ = dq.step(x, u, ts, exact=True) and its derivatives."""

    def __init__(self, ts: float) -> None:
        self.ts = float(ts)
        x = ca.SX.sym("x", 8)
        u = ca.SX.sym("u", 6)
        xn = dq.step(x, u, self.ts, exact=True)
        p = dq.translation(x)
        self.step = ca.Function("dq_step", [x, u], [xn], ["x", "u"], ["xn"])
        self.lin = ca.Function(
            "dq_lin", [x, u], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)], ["x", "u"], ["f", "A", "B"]
        )
        self.pos = ca.Function("dq_pos", [x], [p, ca.jacobian(p, x)], ["x"], ["p", "J"])
        self._maps: dict[tuple[str, int], ca.Function] = {}
        self._functions: dict[str, ca.Function] = {}

    def function(self, name: str, make: Callable[[], ca.Function]) -> ca.Function:
        """The Function ``make()`` for this model under ``name``, made once: each problem of an
        active subset, built inside a tick after a dropout, then reuses its compiled loop
        (``Batched``) instead of writing its C source again (~20 ms a Function)."""
        if name not in self._functions:
            self._functions[name] = make()
        return self._functions[name]

    def mapped(self, name: str, count: int) -> ca.Function:
        """``name`` ("step", "lin", "pos") mapped over ``count`` columns (cached)."""
        key = (name, count)
        if key not in self._maps:
            self._maps[key] = getattr(self, name).map(count, "serial")
        return self._maps[key]

    def mapped_fn(self, fn: ca.Function, count: int) -> ca.Function:
        """Any per-vehicle Function mapped over ``count`` columns (cached by name)."""
        key = (fn.name(), count)
        if key not in self._maps:
            self._maps[key] = fn.map(count, "serial")
        return self._maps[key]


def error_map(xd: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(M, M^-1) with dq.error(x, xd) = 1 - M x, M = H-8(xd) C8 (vec8(x* xd) = H-8(xd) C8 x).

    M^-1 = C8 H-8(xd*) for a unit xd (H-8(xd*) H-8(xd) = H-8(xd xd*) = I).
    """
    return dq.error_matrix(xd), ca.mtimes(ca.DM(dq.C8), dq.hminus8(dq.conj(xd)))


def error_state_linearisation(model: VehicleModel) -> ca.Function:
    """The exact step linearised at (xb, ub), written in error coordinates e = 1 - M x.

    Inputs: xb, ub (linearisation point of step k), xb1 (linearisation point of the position at
    k+1), xd, xd1 (references at k and k+1). Outputs: e_{k+1} = Ae e_k + Be u_k + ce and the
    position p_{k+1} = Pa e_k + Pb u_k + pc (so state constraints at k+1 sit in stage k, the
    structure hpipm wants), and pb1 = p(xb1) for the half-space normals. Derivatives: CasADi AD.
    """
    xb, xb1, xd, xd1 = (ca.SX.sym(s, 8) for s in ("xb", "xb1", "xd", "xd1"))
    ub = ca.SX.sym("ub", 6)
    f, A, B = model.lin(xb, ub)
    _, Minv0 = error_map(xd)
    M1, _ = error_map(xd1)
    one = ca.DM(dq.IDENTITY)
    # x_{k+1} = xc + Ax e_k + B u_k
    Ax = -ca.mtimes(A, Minv0)
    xc = f - ca.mtimes(A, xb) - ca.mtimes(B, ub) + ca.mtimes(A, ca.mtimes(Minv0, one))
    pb1, J1 = model.pos(xb1)
    outs = [-ca.mtimes(M1, Ax), -ca.mtimes(M1, B), one - ca.mtimes(M1, xc),
            ca.mtimes(J1, Ax), ca.mtimes(J1, B), pb1 + ca.mtimes(J1, xc - xb1), pb1]
    return ca.Function("dq_lin_e", [xb, ub, xb1, xd, xd1], outs, ["xb", "ub", "xb1", "xd", "xd1"],
                       ["Ae", "Be", "ce", "Pa", "Pb", "pc", "pb1"])


def plan_state(xd: ca.SX, e: ca.SX) -> ca.SX:
    """The state x = x_d (1 - e)* of an error e on the reference x_d (the inverse of dq.error)."""
    return dq.mul(xd, dq.conj(ca.DM(dq.IDENTITY) - e))


def error_on_side(x: ca.SX, xd: ca.SX) -> tuple[ca.SX, ca.SX]:
    """A pose on the side of x_d (x and -x are one pose) and its error e = 1 - x* x_d there."""
    xs = dq.canonicalize(x, xd)
    return xs, dq.error(xs, xd)


def hold_point(x: ca.SX, xc: ca.SX) -> tuple[ca.SX, ca.SX]:
    """A plan's state on the side of x_c, and as a linearisation point (the nearest unit DQ)."""
    return dq.canonicalize(x, xc), dq.canonicalize(dq.normalize(x), xc)


def position_function() -> ca.Function:
    """A pose's position (dq.translation) as a Function of one point (for ``Batched``)."""
    x = ca.SX.sym("x", 8)
    return ca.Function("dq_position", [x], [dq.translation(x)])


def point_function(name: str, f) -> ca.Function:
    """``f(a, b)`` of two DQs (a DQ or a tuple of them) as a Function of one point (for
    ``Batched``)."""
    a, b = ca.SX.sym("a", 8), ca.SX.sym("b", 8)
    out = f(a, b)
    return ca.Function(name, [a, b], list(out) if isinstance(out, tuple) else [out])


class Batched:
    """A Function of one point evaluated over many on numpy memory: ``ins`` / ``outs`` (lead +
    (numel,)) per argument, a point per row (a CasADi (rows, cols) matrix is column-major:
    each point's block is a row's memory). Compiled as a loop over the points, four at a time
    (pointwise.py: the linearisation's 90 points a tick at 6 vehicles took 97 us as CasADi's
    JIT'd map, 30 us so); without a C compiler CasADi's virtual machine runs it (~25x slower)."""

    def __init__(self, fn: ca.Function, lead: tuple[int, ...]) -> None:
        self._fn, self._count = fn, int(np.prod(lead))
        self.ins = [np.zeros((*lead, fn.numel_in(i))) for i in range(fn.n_in())]
        self.outs = [np.zeros((*lead, fn.numel_out(j))) for j in range(fn.n_out())]
        self._kernel = _kernel(fn)  # (compiling in the background from now)
        self._eval: Callable[[], Any] | None = None
        self._buf: Any = None  # CasADi's buffer when its virtual machine runs it

    @property
    def compiled(self) -> bool:
        """Whether the compiled loop runs it (waits for the compiler)."""
        self._evaluator()
        return self._buf is None

    def _evaluator(self) -> Callable[[], Any]:
        if self._eval is None:
            f = self._kernel.function
            if f is not None:
                self._eval = functools.partial(f, self._count, pointwise.pointers(self.ins),
                                               pointwise.pointers(self.outs))
            else:
                _interpreted(self._fn.name())
                self._buf, self._eval = self._fn.map(self._count, "serial").buffer()
                for i, a in enumerate(self.ins):
                    self._buf.set_arg(i, memoryview(a))
                for j, o in enumerate(self.outs):
                    self._buf.set_res(j, memoryview(o))
        return self._eval

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """The outputs at ``args`` (copied in; those not given or None keep what their buffers
        hold); the outputs are the buffers, valid until the next call."""
        for buf, a in zip(self.ins, args):
            if a is not None:
                buf[:] = a
        (self._eval or self._evaluator())()
        return self.outs


_KERNELS: dict[int, tuple[ca.Function, Any]] = {}  # id(fn) -> (fn, kernel): fn kept, so its id stays its own


def _kernel(fn: ca.Function) -> Any:
    """pointwise.kernel(fn), once per Function object (writing its source out is the cost)."""
    if id(fn) not in _KERNELS:
        _KERNELS[id(fn)] = (fn, pointwise.kernel(fn))
    return _KERNELS[id(fn)][1]


@functools.cache
def _interpreted(name: str) -> None:
    logging.getLogger(__name__).warning("no compiled %s; CasADi's virtual machine runs it", name)
