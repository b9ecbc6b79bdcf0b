"""The local QP's conic on reused buffers (commander/netmpc/conic_buffer.py) against CasADi's
converted Function call, on the QPs agents solve."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from commander import dq
from commander.agent.bench import bench_config
from commander.agent.grid import grid_formation
from commander.agent.simulated import SimSwarm
from commander.netmpc import distributed
from commander.netmpc.bench_tick import ground_start
from commander.netmpc.conic_buffer import ConicBuffer


@pytest.fixture(scope="module")
def local_qps() -> list[tuple[distributed.LocalProblem, list[np.ndarray]]]:
    """Every agent's QP data of 6 ticks of a 4-vehicle grid from the ground (the climb with
    saturated inputs, then the formation)."""
    n = 4
    adj, slots = grid_formation(n)
    sim = SimSwarm(bench_config(n), adj, np.ones(n), slots, ground_start(slots, 0))
    out: list[tuple[distributed.LocalProblem, list[np.ndarray]]] = []
    orig = distributed.LocalProblem.solve

    def spy(self, x0, xref, uref, xbar, ubar, ne, npos, dummy, obs, compat=None):
        ne2, npos2 = distributed.slot_predictions(ne, npos, dummy, dq.translation(xbar))
        data = self.data(xbar.T, ubar.T, xref.T, uref.T, ne2.reshape(-1, 8).T, npos2.reshape(-1, 3).T,
                         dq.error(x0, xref[0])[:, None], obs.reshape(-1, 4).T, *self._compat_args(compat))
        out.append((self, [np.array(d, float).ravel() for d in data]))
        return orig(self, x0, xref, uref, xbar, ubar, ne, npos, dummy, obs, compat)

    distributed.LocalProblem.solve = spy
    try:
        for _ in range(6):
            sim.step()
    finally:
        distributed.LocalProblem.solve = orig
    return out


def test_the_buffered_conic_equals_the_converted_call(local_qps):
    bufs: dict[int, ConicBuffer] = {}
    for _ in range(2):  # every QP twice, interleaved with the others (the buffers are reused)
        for lp, (h, g, a, lba, uba, _) in local_qps:
            prob = lp.loc.prob
            want = lp.conic(h=ca.DM(lp.h_sp, h), g=g, a=ca.DM(lp.a_sp, a), lba=lba, uba=uba,
                            lbx=prob.lbz, ubx=prob.ubz)
            st_want = lp.conic.stats()
            buf = bufs.setdefault(id(lp), ConicBuffer(lp.conic))
            got = buf(h=h, g=g, a=a, lba=lba, uba=uba, lbx=prob.lbz, ubx=prob.ubz)
            for k in ConicBuffer.OUTPUTS:
                np.testing.assert_array_equal(got[k], np.asarray(want[k]).ravel())
            st = buf.stats()
            assert (st["success"], st["iter_count"], st["return_status"]) == \
                (st_want["success"], st_want["iter_count"], st_want["return_status"])
    assert len(local_qps) == 4 * 6 and len(bufs) >= 1


def test_an_input_left_out_keeps_its_value():
    conic = ca.conic("c", "qrqp", {"h": ca.Sparsity.diag(2), "a": ca.Sparsity(0, 2)},
                     {"print_iter": False, "print_header": False, "print_info": False})
    buf = ConicBuffer(conic)
    first = buf(h=np.array([2.0, 2.0]), g=np.array([-2.0, 4.0]), lbx=np.array([-10.0, -10.0]),
                ubx=np.array([10.0, 10.0]))["x"].copy()
    np.testing.assert_allclose(first, [1.0, -2.0])
    again = buf(g=np.array([-4.0, 4.0]))["x"]  # (h and the bounds as before)
    np.testing.assert_allclose(again, [2.0, -2.0])


def test_a_failed_solve_is_reported_as_the_converted_call_reports_it(local_qps):
    lp = local_qps[0][0]
    prob = lp.loc.prob
    kw = dict(h=np.ones(lp.h_sp.nnz()), g=np.full(lp.loc.nz, np.nan), a=np.ones(lp.a_sp.nnz()),
              lba=-np.ones(lp.loc.ng), uba=np.ones(lp.loc.ng), lbx=prob.lbz, ubx=prob.ubz)
    want = lp.conic(**dict(kw, h=ca.DM(lp.h_sp, kw["h"]), a=ca.DM(lp.a_sp, kw["a"])))
    want_ok = distributed.conic_ok(lp.conic, "hpipm", np.asarray(want["x"]).ravel())
    buf = ConicBuffer(lp.conic)
    got = buf(**kw)  # (no exception: the conic's error_on_fail is off)
    assert distributed.conic_ok(buf, "hpipm", got["x"].copy()) == want_ok
    assert not want_ok[0]
