"""The per-vehicle symbolic DQ model, built once from commander.dq (no formula re-derived here).

One CasADi Function per piece (step, its Jacobians, position and its Jacobian), evaluated over
all vehicles x horizon with ``Function.map`` so a tick costs one call, not n H Python calls.
"""

from __future__ import annotations

import logging

import casadi as ca

from commander import dq

from . import native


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


_COMPILED: dict[float, ca.Function] = {}


def compiled_error_linearisation(model: VehicleModel, count: int) -> ca.Function:
    """``error_state_linearisation`` mapped over ``count`` columns, compiled to C once per Ts.

    CasADi's JIT (the system C compiler) runs the ~3800 instructions per point ~4x faster than
    its virtual machine (docs/performance.md), for this machine's instruction set (its FMA:
    15 % faster than generic x86-64) when the compiler knows it; without a compiler the virtual
    machine is used.
    """
    if model.ts not in _COMPILED:
        fn = error_state_linearisation(model)
        ins = [ca.SX.sym(nm, *fn.size_in(i)) for i, nm in enumerate(fn.name_in())]
        log = logging.getLogger(__name__)
        for flags in native.FLAGS:
            try:
                _COMPILED[model.ts] = ca.Function(
                    "dq_lin_e_c", ins, fn.call(ins), fn.name_in(), fn.name_out(),
                    {"cse": True, "jit": True, "jit_cleanup": False, "compiler": "shell",
                     # sources and library in a private temp dir removed at exit (not the user's cwd)
                     "jit_options": {"flags": ["-O2", *flags], "verbose": False,
                                     "directory": native.build_dir(), "cleanup": False}})
                break
            except RuntimeError as exc:
                log.debug("JIT of the DQ linearisation with %s failed: %s", flags, exc)
        else:  # no C compiler: the same function, interpreted
            log.warning("no JIT for the DQ linearisation (no working C compiler); interpreted")
            _COMPILED[model.ts] = fn
    return model.mapped_fn(_COMPILED[model.ts], count)
