"""A conic (CasADi's QP solver interface) called on reused numpy buffers.

An agent's local QP goes to hpipm through CasADi's conic. Called as a Function, CasADi converts
every argument from numpy and every result back element by element in Python: at the 6-vehicle
grid's local key (4565 nonzeros of A) the two ``DM(sparsity, nonzeros)`` constructions took
0.28 ms and the whole call 0.98 ms, against 0.51 ms on buffers (``benchmarks/local_qp.py``).

The conic's own ``Function.buffer()`` returns wrong solutions (hpipm's, 5 m/s off from the
first solve on, with the same iteration count): its interface keeps pointer arrays in the work
vectors the buffer hands it. Wrapped in an MX Function the conic is evaluated on that
Function's own work vectors; its solutions and stats are the converted call's, bit for bit
(tests/test_conic_buffer.py).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np


class ConicBuffer:
    """``conic``'s solve on bound buffers: ``__call__(**inputs)`` with numpy arrays of the
    conic's input nonzeros (h and a: their sparsities' nonzeros; an input left out keeps its last
    value, zeros at first), the outputs x, cost, lam_a, lam_x as flat arrays valid until the next
    call. ``stats()``: the conic's, of that solve."""

    OUTPUTS = ("x", "cost", "lam_a", "lam_x")

    def __init__(self, conic: ca.Function) -> None:
        names = [nm for nm in conic.name_in() if conic.nnz_in(nm) > 0]
        syms = {nm: ca.MX.sym(nm, conic.sparsity_in(nm)) for nm in names}
        res = conic(**syms)
        self.fn = ca.Function(f"{conic.name()}_buffered", list(syms.values()), [res[k] for k in self.OUTPUTS],
                              names, list(self.OUTPUTS))
        self._fb, self._run = self.fn.buffer()
        self.ins = {nm: np.zeros(self.fn.nnz_in(nm)) for nm in names}
        self.outs = {nm: np.zeros(self.fn.nnz_out(nm)) for nm in self.OUTPUTS}
        for i, nm in enumerate(names):
            self._fb.set_arg(i, memoryview(self.ins[nm]))
        for j, nm in enumerate(self.OUTPUTS):
            self._fb.set_res(j, memoryview(self.outs[nm]))

    def __call__(self, **inputs: Any) -> dict[str, np.ndarray]:
        for nm, v in inputs.items():
            self.ins[nm][:] = np.ravel(v)
        self._run()
        return self.outs

    def stats(self) -> dict[str, Any]:
        return self._fb.stats()


__all__ = ["ConicBuffer"]
