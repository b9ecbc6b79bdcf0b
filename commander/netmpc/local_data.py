"""A local problem's QP data (linearisation and assembly, LocalSolver.fn) at one point, on
reused numpy buffers.

CasADi's Function call converts every argument and result (0.78 ms a tick at the 25-vehicle
grid's 4-neighbour key); its virtual machine on a buffer bound once takes 0.44 ms, and the
function's SX instructions compiled as C (pointwise.py, via model.Batched) 0.04 ms. Compiling
is opt-in (``compiled``): one key is ~75 000 instructions, ~70 s of one core for the compiler
the first time (then the on-disk cache, native.py), which a flight's agents must not pay
beside their ticks. Until the compiler is done the virtual machine runs: nothing waits.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .model import Batched


class LocalData:
    """``fn``'s outputs at one point: ``__call__(*args)`` with arguments of fn's shapes, the
    outputs as flat arrays (valid until the next call)."""

    def __init__(self, fn: ca.Function, compiled: bool = False) -> None:
        self.fn = fn
        self._native: Batched | None = Batched(fn, (1,)) if compiled else None
        self._vm, self._run = fn.buffer()
        self._ins = [np.zeros(fn.numel_in(i)) for i in range(fn.n_in())]
        self._outs = [np.zeros(fn.numel_out(j)) for j in range(fn.n_out())]
        for i, a in enumerate(self._ins):
            self._vm.set_arg(i, memoryview(a))
        for j, o in enumerate(self._outs):
            self._vm.set_res(j, memoryview(o))

    @property
    def native(self) -> bool:
        """Whether the compiled kernel runs it now (its compile done, not waited for)."""
        b = self._native
        return b is not None and b._kernel.ready() and b.compiled

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if self.native:
            assert self._native is not None
            return [o[0] for o in self._native(*[np.asarray(a).reshape(1, -1, order="F") for a in args])]
        for buf, a in zip(self._ins, args):
            buf[:] = np.asarray(a).ravel(order="F")
        self._run()
        return self._outs


__all__ = ["LocalData"]
