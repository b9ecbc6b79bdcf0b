"""A local problem's QP data on reused buffers (commander/netmpc/local_data.py) and the compiled
kernel's constants (pointwise.py)."""

from __future__ import annotations

import shutil

import casadi as ca
import numpy as np
import pytest

from commander.netmpc.local_data import LocalData
from commander.netmpc.model import Batched


def _fn() -> ca.Function:
    x = ca.SX.sym("x", 2, 3)
    y = ca.SX.sym("y", 3)
    # an open bound (inf) among the outputs, as a QP's lba / uba have
    return ca.Function("lbounds", [x, y], [ca.vertcat(ca.vec(x) * 2, -ca.inf, ca.inf), ca.mtimes(x, y)])


def test_the_buffered_evaluation_equals_the_function_call():
    f = _fn()
    rng = np.random.default_rng(0)
    d = LocalData(f)
    for _ in range(3):  # (the buffers are reused: each call sees its own arguments)
        x, y = rng.normal(size=(2, 3)), rng.normal(size=3)
        want = [np.asarray(o).ravel(order="F") for o in f(x, y)]
        got = d(x, y)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_a_function_with_infinite_constants_compiles():
    # pointwise wrote repr(inf) = 'inf', which is no C: the compile failed and the virtual machine ran
    f = _fn()
    b = Batched(f, (1,))
    assert b.compiled
    x, y = np.arange(6.0).reshape(2, 3), np.ones(3)
    out = b(x.reshape(1, -1, order="F"), y[None])
    assert out[0][0, -2] == -np.inf and out[0][0, -1] == np.inf
    np.testing.assert_array_equal(out[1][0], np.asarray(f(x, y)[1]).ravel())
    d = LocalData(f, compiled=True)
    d._native.compiled  # noqa: B018  (waits for the compiler)
    assert d.native
