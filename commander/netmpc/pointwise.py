"""A CasADi function of one point compiled as a loop over many, four points a lane each.

CasADi's own code generation (and its JIT) evaluates a mapped function one point per call,
in scalar code: at the linearisation's 90 points a tick (6 vehicles x 15 stages) ~150 ns a
point went to the call alone, and nothing ran in parallel. Here the function's SX
instructions are written out once as C on 4-wide vectors (GCC / Clang vector extensions), so
each instruction is one vector operation for four points: the same arithmetic, in the same
order, as CasADi's virtual machine (tests/test_netmpc.py compares them).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math

import casadi as ca
import numpy as np

from . import native

_BINARY = {ca.OP_ADD: "+", ca.OP_SUB: "-", ca.OP_MUL: "*", ca.OP_DIV: "/"}
_COMPARE = {ca.OP_LT: "<", ca.OP_LE: "<=", ca.OP_EQ: "==", ca.OP_NE: "!="}
_LANEWISE = {ca.OP_SQRT: "sqrt", ca.OP_SIN: "sin", ca.OP_COS: "cos", ca.OP_TAN: "tan", ca.OP_EXP: "exp",
             ca.OP_LOG: "log", ca.OP_FABS: "fabs", ca.OP_ASIN: "asin", ca.OP_ACOS: "acos", ca.OP_ATAN: "atan"}
_LANEWISE2 = {ca.OP_ATAN2: "atan2", ca.OP_FMIN: "fmin", ca.OP_FMAX: "fmax"}

_HEADER = """#include <math.h>
#include <stddef.h>
typedef double v4 __attribute__((vector_size(32)));
typedef long long v4i __attribute__((vector_size(32)));
#define L1(f, a) ((v4){f((a)[0]), f((a)[1]), f((a)[2]), f((a)[3])})
#define L2(f, a, b) ((v4){f((a)[0], (b)[0]), f((a)[1], (b)[1]), f((a)[2], (b)[2]), f((a)[3], (b)[3])})
/* a comparison's lanes (-1 / 0) as CasADi's 1.0 / 0.0 */
#define B(m) ((v4)((m) & (v4i){0x3FF0000000000000LL, 0x3FF0000000000000LL, 0x3FF0000000000000LL, \\
                                  0x3FF0000000000000LL}))
static const v4 Z = {0.0, 0.0, 0.0, 0.0};
"""


def _dense(fn: ca.Function) -> bool:
    return all(fn.nnz_in(i) == fn.numel_in(i) for i in range(fn.n_in())) and \
        all(fn.nnz_out(j) == fn.numel_out(j) for j in range(fn.n_out()))


def _constant(c: float) -> str:
    """A double constant as C: repr's digits, math.h's names for the infinities and NaN (a QP's
    open bounds are infinite: repr's 'inf' is no C)."""
    if math.isnan(c):
        return "NAN"
    if math.isinf(c):
        return "INFINITY" if c > 0 else "-INFINITY"
    return repr(c)


def source(fn: ca.Function, name: str) -> str:
    """C for ``void name(int N, const double *const *in, double *const *out)``: ``fn`` (an SX
    Function with dense arguments) at N points, argument i of point p at in[i][p numel_i + j]
    (each point's column-major block a row, as Batched's buffers). The last group's missing
    points repeat point N - 1 (the same values written twice). ValueError for an instruction
    it does not know."""
    if not fn.is_a("SXFunction") or not _dense(fn):
        raise ValueError(f"{fn.name()}: only SX functions with dense arguments are emitted")
    ins = fn.sx_in()
    fn = ca.Function(fn.name(), ins, fn.call(ins), {"cse": True})  # (common subexpressions once)
    lines = [_HEADER, f"void {name}(int N, const double *const *in, double *const *out)", "{",
             "    for (int p = 0; p < N; p += 4) {",
             "        const size_t q[4] = {p, p + 1 < N ? p + 1 : N - 1, p + 2 < N ? p + 2 : N - 1,"
             " p + 3 < N ? p + 3 : N - 1};"]
    cur: dict[int, str] = {}  # CasADi's work slot -> the variable holding it now
    for k in range(fn.n_instructions()):
        op, o, a = fn.instruction_id(k), fn.instruction_output(k), fn.instruction_input(k)
        if op == ca.OP_OUTPUT:
            j, nz = o
            v = cur[a[0]]
            m = fn.numel_out(j)
            lines += [f"        out[{j}][q[{lane}] * {m} + {nz}] = {v}[{lane}];" for lane in range(4)]
            continue
        x = [cur[i] for i in a] if op not in (ca.OP_INPUT, ca.OP_CONST) else []
        if op == ca.OP_INPUT:
            i, nz = a
            m = fn.numel_in(i)
            expr = "(v4){" + ", ".join(f"in[{i}][q[{lane}] * {m} + {nz}]" for lane in range(4)) + "}"
        elif op == ca.OP_CONST:
            c = _constant(float(fn.instruction_constant(k)))
            expr = "(v4){" + ", ".join([c] * 4) + "}"
        elif op in _BINARY:
            expr = f"{x[0]} {_BINARY[op]} {x[1]}"
        elif op in _COMPARE:
            expr = f"B({x[0]} {_COMPARE[op]} {x[1]})"
        elif op == ca.OP_NEG:
            expr = f"-{x[0]}"
        elif op == ca.OP_SQ:
            expr = f"{x[0]} * {x[0]}"
        elif op == ca.OP_TWICE:
            expr = f"{x[0]} + {x[0]}"
        elif op == ca.OP_ASSIGN:
            expr = x[0]
        elif op == ca.OP_NOT:
            expr = f"B({x[0]} == Z)"
        elif op == ca.OP_IF_ELSE_ZERO:
            expr = f"(v4)((v4i)({x[0]} != Z) & (v4i){x[1]})"
        elif op in _LANEWISE:
            expr = f"L1({_LANEWISE[op]}, {x[0]})"
        elif op in _LANEWISE2:
            expr = f"L2({_LANEWISE2[op]}, {x[0]}, {x[1]})"
        else:
            raise ValueError(f"{fn.name()}: instruction {op} is not emitted")
        cur[o[0]] = f"w{k}"
        lines.append(f"        const v4 w{k} = {expr};")
    lines += ["    }", "}", ""]
    return "\n".join(lines)


def kernel(fn: ca.Function) -> Kernel:
    """``fn``'s loop over points (``source``), compiling (once per process and source) from now."""
    return _kernel(fn.name(), source(fn, "pw"))


class Kernel:
    """A ``source`` being compiled; ``function`` waits for it."""

    def __init__(self, build: native.Build) -> None:
        self._build = build

    def ready(self) -> bool:
        """Whether ``function`` returns without waiting for the compiler."""
        return self._build.ready()

    @functools.cached_property
    def function(self) -> ctypes._CFuncPtr | None:
        """``void pw(int N, const double *const *in, double *const *out)``; None without a
        working compiler."""
        lib = self._build.library()
        if lib is None:
            return None
        f = lib.pw
        f.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
        f.restype = None
        return f


@functools.cache
def _kernel(fn_name: str, src: str) -> Kernel:
    # one library per source (functions of one name may differ, e.g. by Ts): a name loaded twice
    # would be the first library again
    return Kernel(native.Build(src, f"pw_{fn_name}_{hashlib.sha1(src.encode()).hexdigest()[:12]}", "-O2"))


def pointers(arrays: list[np.ndarray]) -> ctypes.Array:
    """The arrays' addresses as a C array (for ``kernel``'s in / out)."""
    return (ctypes.c_void_p * len(arrays))(*(native.ptr(a) for a in arrays))
