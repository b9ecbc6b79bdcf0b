"""The condensed backend (default): same RTI QP as the sparse hpipm one, solved by pdas.py."""

import copy
import functools

import numpy as np
import pytest
import scipy.sparse as sp

from commander import dq
from commander.netmpc import MpcConfig, VehicleModel, condensed, native, pdas
from commander.netmpc.bench_tick import HEXAGON, ground_start, paper_graph, ring_graph, static_reference
from commander.netmpc.condensed import CondensedBackend
from commander.netmpc.problem import layout_for
from commander.netmpc.qp import QpBackend

TS, H = 0.2, 15


def both(cfg: MpcConfig, adj: np.ndarray, pin: np.ndarray, x0: np.ndarray, targets: np.ndarray, sep=()):
    """One tick of each backend from the same hold linearisation point."""
    model = VehicleModel(TS)
    n = len(x0)
    xr, ur = static_reference(targets, H)
    xr = dq.canonicalize(xr, xr)
    xbar = np.repeat(x0[:, None], H + 1, axis=1)
    ubar = np.zeros((n, H, 6))
    sparse = QpBackend(cfg, layout_for(adj, pin, sep), model, "hpipm").solve(x0, xr, ur, xbar, ubar)
    cond = CondensedBackend(cfg, layout_for(adj, pin), model)
    return cond, cond.solve(x0, xr, ur, xbar, ubar, sep), sparse


@pytest.mark.parametrize("start", ["near", "ground"])
def test_same_solution_as_the_sparse_qp(start):
    cfg = MpcConfig(z_min=0.0)
    rng = np.random.default_rng(2)
    if start == "near":  # no bound active
        x0 = dq.from_position_yaw(HEXAGON + rng.normal(scale=0.3, size=(6, 3)), rng.normal(scale=0.1, size=6))
    else:  # v_z saturated over much of the horizon
        x0 = ground_start(HEXAGON, seed=3)
    pin = np.array([1.0, 0.5, 1.0, 0.0, 1.0, 0.0])
    _, c, s = both(cfg, paper_graph(), pin, x0, HEXAGON)
    assert c["ok"] and s["ok"]
    scale = np.abs(s["u"]).max()
    if start == "ground":
        assert np.isclose(np.abs(c["u"][:, :, 5]).max(), cfg.v_max[2])  # the bound is active
    assert np.abs(c["u"] - s["u"]).max() < 1e-5 * scale
    assert np.abs(c["x"] - s["x"]).max() < 1e-5
    assert c["cost"] == pytest.approx(s["cost"], rel=1e-6)


def test_same_solution_with_separation_rows_tight():
    # two vehicles whose references are 1 m apart, d_min = 3 m: separation rows hold at the bound
    cfg = MpcConfig(d_min=3.0)
    adj = np.array([[0, 1], [1, 0]], float)
    targets = np.array([[-0.5, 0, 10], [0.5, 0, 10]])
    x0 = dq.from_position_yaw(np.array([[-1.6, 0.1, 10], [1.6, 0, 10]]), np.zeros(2))
    cond, c, s = both(cfg, adj, np.ones(2), x0, targets, sep=((0, 1),))
    assert c["ok"] and s["ok"] and cond.fallbacks == 0
    assert c["slack"] < 1e-6
    p = dq.translation(c["x"])
    d = np.linalg.norm(p[0] - p[1], axis=-1)
    assert d.min() < 3.0 + 1e-3  # it binds
    assert np.abs(c["u"] - s["u"]).max() < 1e-5 * np.abs(s["u"]).max()


def test_active_set_kkt_on_a_random_problem():
    # a random instance of the solver's problem class: the result must satisfy the KKT conditions
    rng = np.random.default_rng(7)
    n, nb = 5, 12
    s = rng.normal(size=(n, 24, nb))
    w = 2.0 * np.eye(n) + np.diag(ring_graph(n).sum(1)) - ring_graph(n)
    sbar = s.mean(axis=0)
    basis = pdas.KroneckerBasis(sp.csr_matrix(w), 0.1, np.linalg.eigh(sbar.T @ sbar))
    system = pdas.KroneckerSystem(s, basis)
    g = rng.normal(scale=300.0, size=(n, nb))
    hi = np.full((n, nb), 1.0)
    rows = pdas.Rows(ia=rng.integers(0, n, 20), ca=rng.normal(size=(20, nb)), ib=np.full(20, -1),
                     cb=np.zeros((20, nb)), b=rng.normal(scale=0.5, size=20), tag=np.arange(20))
    two = np.arange(10)
    rows.ib[two] = (rows.ia[two] + 1) % n
    rows.cb[two] = rng.normal(size=(10, nb))
    rho = 100.0
    r = pdas.solve(system, g, -hi, hi, rows, rho, max_iter=50, max_tight=100)
    assert r.converged
    grad = system.matvec(r.u) + g + r.rows.adjoint(r.mu, n)
    at_hi, at_lo = r.u >= hi - 1e-9, r.u <= -hi + 1e-9
    free = ~(at_hi | at_lo)
    assert at_hi.any() and at_lo.any() and free.any()  # a real mix of active bounds
    assert np.abs(grad[free]).max() < 1e-6
    assert grad[at_hi].max() <= 1e-6 and grad[at_lo].min() >= -1e-6  # bound multipliers' signs
    val = r.rows.value(r.u)
    assert np.all((r.mu >= -1e-9) & (r.mu <= rho + 1e-9))
    assert np.all(r.mu[val < -1e-7] < 1e-7) and np.all(r.mu[val > 1e-7] > rho - 1e-7)  # exact L1
    assert ((val > -1e-7) & (val < 1e-7)).any()  # some rows held exactly at their bound
    # the linear solve's K x comes from its own products (no product of its own): K x exactly,
    # on every variable, for a masked system
    x, kx, _ = system.solve(free, rng.normal(size=(n, nb, 1)))
    assert np.all(x[~free] == 0)
    assert np.abs(kx - system.matvec(x)).max() < 1e-9 * np.abs(kx).max()


def _jacobi(kind: str):
    if kind == "numpy":
        return pdas.InverseJacobi
    assert native.kernels() is not None
    return functools.partial(condensed._CholeskyJacobi, native.kernels())


@pytest.mark.parametrize("alike, jacobi", [(True, "numpy"), (False, "numpy"), (False, "compiled")])
def test_tight_rows_are_equalities_of_one_projected_cg_solve(alike, jacobi):
    # the KKT system [K_FF C^T; C 0] [x; mu] = [rhs; d] solved densely is the reference, for both
    # preconditioners (vehicles alike: Kronecker; unlike: block Jacobi, numpy's inverses or
    # condense.c's factors), with some inputs fixed, a row repeated (dependent) and a row whose
    # every variable is fixed (it drops out)
    rng = np.random.default_rng(11)
    n, nb, t = 4, 10, 6
    s = rng.normal(size=(n, 24, nb)) if not alike else rng.normal(size=(24, nb)) + 0.01 * rng.normal(
        size=(n, 24, nb))
    w = 2.0 * np.eye(n) + np.diag(ring_graph(n).sum(1)) - ring_graph(n)
    sbar = s.mean(axis=0)
    system = pdas.KroneckerSystem(s, pdas.KroneckerBasis(w, 0.1, np.linalg.eigh(sbar.T @ sbar)), tol=1e-10,
                                  jacobi=_jacobi(jacobi))
    assert system.uniform == alike
    free = rng.random((n, nb)) > 0.25
    cols = rng.normal(size=(n, nb, t))
    cols[..., 3] = cols[..., 2]  # dependent
    cols[..., 5] = 0.0
    cols[0, ~free[0], 5] = 1.0  # only fixed variables: C_F has a zero row
    d = rng.normal(size=t)
    d[3] = d[2]
    rhs = rng.normal(scale=10.0, size=(n, nb, 1))
    x, kx, mu = system.solve(free, rhs, cols, d)
    k = np.stack([system.matvec(e.reshape(n, nb)).ravel() for e in np.eye(n * nb)], axis=1)
    f = free.ravel()
    c = cols.reshape(n * nb, t)[f][:, :5].T
    kkt = np.block([[k[np.ix_(f, f)], c.T], [c, np.zeros((5, 5))]])
    ref = np.linalg.lstsq(kkt, np.concatenate([rhs.ravel()[f], d[:5]]), rcond=None)[0]
    assert np.all(x[~free] == 0)
    assert np.abs(x.ravel()[f] - ref[: f.sum()]).max() < 1e-7 * np.abs(ref).max()
    assert np.abs(c @ x.ravel()[f] - d[:5]).max() < 1e-9
    assert np.abs(kx - system.matvec(x)).max() < 1e-9 * np.abs(kx).max()  # K x on every variable
    grad = kx.ravel()[f] - rhs.ravel()[f] + c.T @ mu[:5]
    assert np.abs(grad).max() < 1e-7 * np.abs(rhs).max()  # K x - rhs + C^T mu = 0 on F
    assert mu[2] == pytest.approx(mu[3]) and mu[5] == 0.0  # the least-squares split, like lstsq's


def test_compiled_block_jacobi_is_numpys():
    # condense.c's Cholesky factors of each block on its free variables against numpy's inverses
    # of the masked blocks: vehicles with every input free, some, and none; then a refactoring
    # of two vehicles whose free sets changed; one and three right-hand sides
    rng = np.random.default_rng(5)
    n, nb = 5, 12
    a = rng.normal(size=(n, nb, nb))
    blocks = a @ a.transpose(0, 2, 1) + 0.5 * np.eye(nb)
    free = rng.random((n, nb)) > 0.4
    free[0], free[1] = True, False
    later = free.copy()
    later[2], later[4, :5] = ~free[2], True
    compiled, ref = _jacobi("compiled")(n, nb), pdas.InverseJacobi(n, nb)
    for f, redo in ((free, np.arange(n)), (later, np.array([2, 4]))):
        compiled.factor(blocks, f, redo)
        ref.factor(blocks, f, redo)
        for k in (1, 3):
            v = rng.normal(size=(n, nb, k))
            got, want = compiled.apply(v), ref.apply(v)
            assert np.abs(want).max() > 0.1 and np.all(got[~f] == 0.0)
            assert np.allclose(got, want, rtol=1e-10, atol=1e-12)
            assert np.allclose(np.einsum("nij,njk->nik", blocks * (f[:, :, None] & f[:, None, :]), got)[f],
                               v[f], rtol=1e-10, atol=1e-10)  # the masked block times M^-1 v is v on F
    bad = blocks.copy()
    bad[3] = -np.eye(nb)
    with pytest.raises(np.linalg.LinAlgError, match="vehicle 3's block"):
        compiled.factor(bad, free, np.arange(n))


def test_cg_stops_at_the_input_tolerance():
    # K >= 2 r I: a residual below 2 r u_tol puts the plan within u_tol of the exact solution,
    # so a small right-hand side (a settled hold) is not solved to 1e-6 of itself
    rng = np.random.default_rng(3)
    n, nb, u_tol = 5, 12, 1e-6
    s = rng.normal(size=(n, 24, nb)) * (1.0 + 0.05 * rng.normal(size=(n, 1, 1)))
    w = 2.0 * np.eye(n) + np.diag(ring_graph(n).sum(1)) - ring_graph(n)
    sbar = s.mean(axis=0)

    def system(tol):
        return pdas.KroneckerSystem(s, pdas.KroneckerBasis(w, 0.1, np.linalg.eigh(sbar.T @ sbar)), tol=1e-6,
                                    u_tol=tol)

    k = np.stack([system(0.0).matvec(e.reshape(n, nb)).ravel() for e in np.eye(n * nb)], axis=1)
    free = np.ones((n, nb), bool)
    for scale, fewer in ((1e2, False), (1e-5, True), (1e-9, True)):
        b = scale * rng.normal(size=(n, nb, 1))
        exact = np.linalg.solve(k, b.ravel())
        loose, strict = system(u_tol), system(0.0)
        x, kx, _ = loose.solve(free, b)
        strict.solve(free, b)
        assert np.linalg.norm(x.ravel() - exact) <= max(u_tol, 1e-5 * np.linalg.norm(exact))
        assert np.abs(kx - loose.matvec(x)).max() <= 1e-9 * max(np.abs(kx).max(), 1e-300)
        assert (loose.iterations < strict.iterations) == fewer
    assert loose.iterations == 0 and not x.any()  # below the floor: x = 0 is the answer


def test_an_unsettled_active_set_is_solved_exactly(monkeypatch):
    """pdas capped at one iteration: the tick goes to the exact solver (DAQP at this size), which
    agrees with the sparse QP to hpipm's own tolerance (1e-8)."""
    monkeypatch.setattr(condensed, "solve", lambda *a, **k: pdas.solve(*a, **{**k, "max_iter": 1}))
    cond, c, s = both(MpcConfig(), paper_graph(), np.ones(6), ground_start(HEXAGON, seed=3), HEXAGON)
    assert cond.fallbacks == 1 and c["ok"]
    assert np.abs(c["u"] - s["u"]).max() < 1e-7


def test_large_ring_solved_without_fallback(monkeypatch):
    # n = 25 > FALLBACK_MAX: the active-set method alone, from a scrambled ground start, solves
    # the QP exactly when given the iterations (a tick gets _ITER_LARGE: test_scramble_...)
    monkeypatch.setattr(condensed, "_ITER_LARGE", 12)
    n = 25
    ang = 2 * np.pi * np.arange(n) / n
    targets = np.stack([8 * np.cos(ang), 8 * np.sin(ang), np.full(n, 10.0)], axis=1)
    cfg = MpcConfig(z_min=0.0)
    cond, c, s = both(cfg, ring_graph(n), np.ones(n), ground_start(targets, seed=1), targets)
    assert cond.fallback is None and c["ok"]
    assert np.abs(c["u"] - s["u"]).max() < 1e-5 * np.abs(s["u"]).max()


def test_compiled_code_leaves_no_files_behind(tmp_path):
    # the point functions' and the condensing's compiles write C sources; they go to a private
    # temp dir, never the operator's cwd
    import subprocess
    import sys

    code = ("from commander.netmpc.model import VehicleModel, Batched, error_state_linearisation as e; "
            "from commander.netmpc import native; "
            "print(Batched(e(VehicleModel(0.2)), (2, 3)).compiled, native.kernels() is not None)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stdout.split() == ["True", "True"], out.stdout + out.stderr
    assert list(tmp_path.iterdir()) == [] and "WARNING" not in out.stderr


def test_compiled_code_falls_back_when_the_compiler_refuses_flags(tmp_path):
    # -march=native first; a compiler that refuses it gets the generic flags (no warning), one
    # that refuses everything leaves CasADi's virtual machine for the point functions and numpy
    # for the condensing (with a warning each), and that backend still solves
    import os
    import subprocess
    import sys

    for flags, compiled in (("(['-mno-such-option'], [])", True), ("(['-mno-such-option'],)", False)):
        code = ("import numpy as np; import commander.netmpc.model as m; "
                "from commander.netmpc import native; native.FLAGS = " + flags + "; "
                "from commander.bench import ClosedLoop; c = ClosedLoop(6, rti=True).fly(3); "
                "b = next(iter(c.mpc._problems.values())); "
                "lin = m.Batched(m.error_state_linearisation(m.VehicleModel(0.2)), (2, 3)); "
                "print(lin.compiled, b._c is not None, c.fails, np.isfinite(c.x).all())")
        out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr
        lin, kernel, fails, finite = out.stdout.split()
        assert lin == kernel == str(compiled), out.stdout
        assert fails == "0" and finite == "True", out.stdout
        for name in ("dq_lin_e", "dq_plan_state", "dq_hold_point"):
            assert (f"no compiled {name};" in out.stderr) != compiled, out.stderr
        assert ("no compiled condensing" in out.stderr) != compiled, out.stderr
        # and why: the compiler's own last word
        assert ("not compiled: " in out.stderr and "-mno-such-option" in out.stderr) != compiled, out.stderr
    # no compiler at all (CC names none): numpy's condensing, with the warning
    code = "from commander.netmpc import native; print(native.kernels())"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         timeout=60, env={**os.environ, "CC": "/no/such/cc"})
    assert out.returncode == 0 and out.stdout.strip() == "None", out.stdout + out.stderr
    assert "no compiled condensing" in out.stderr and "condense not compiled: /no/such/cc" in out.stderr


def test_a_compile_that_times_out_is_named_as_such(tmp_path):
    """A compiler slower than the limit (a loaded machine) is not "no compiler": the warning says
    it timed out, so the operator knows that running it again, or `swarm prepare`, helps. The
    compile is abandoned at the limit, its children with it (gcc's cc1 holds its stderr open), and
    not tried again with other flags."""
    import os
    import subprocess
    import sys

    slow = tmp_path / "slowcc"
    slow.write_text(f'#!/bin/sh\n[ "$1" = --version ] && exec echo slowcc 1\n'  # (sleep: a child, as cc1)
                    f"echo $$ >> {tmp_path / 'calls'}\nsleep 60\n")
    slow.chmod(0o755)
    code = "from commander.netmpc import native; native.COMPILE_TIMEOUT = 0.5; print(native.kernels())"
    env = {**os.environ, "CC": str(slow), "DQ_NET_MPC_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         timeout=30, env=env)
    assert out.returncode == 0 and out.stdout.strip() == "None", out.stdout + out.stderr
    assert "condense not compiled: " in out.stderr and "timed out after 0.5 s" in out.stderr, out.stderr
    assert len((tmp_path / "calls").read_text().split()) == 1  # (one compile, no retry)


@pytest.mark.parametrize("terminal_weight", [1.0, 3.0])
def test_compiled_condensing_is_numpys(terminal_weight):
    # the C loops against the numpy ones on the same linearisation, mid-climb (inputs at their
    # bounds, every stage different): the condensing, the system's statistics, the pair rows
    from commander.bench import ClosedLoop

    cl = ClosedLoop(6, rti=True, terminal_weight=terminal_weight).fly(4)
    be = next(iter(cl.mpc._problems.values()))
    assert be._c is not None
    p = be._prep
    # K v over S's nonzero half (condense.c) against numpy's products over all of S
    numpy_k = copy.copy(p.system)
    numpy_k._product = None
    v = np.random.default_rng(1).normal(size=(6, be.nb))
    want = numpy_k.matvec(v)
    assert p.system._product is not None and np.abs(want).max() > 1.0
    assert np.allclose(p.system.matvec(v), want, rtol=1e-12, atol=1e-10)
    assert np.allclose(p.system.matvec(v[..., None])[..., 0], want, rtol=1e-12, atol=1e-10)
    # ... and CG in one call (every input free, no rows) against numpy's iterations
    numpy_k._pcg = None
    free, rhs = np.ones((6, be.nb), bool), 100.0 * v[..., None]
    assert p.system._pcg is not None and p.system.uniform
    for tol in (1e-6, 1e-12):  # (a few iterations, then many)
        p.system.tol = numpy_k.tol = tol
        i0, j0 = p.system.iterations, numpy_k.iterations
        got, want = p.system.solve(free, rhs), numpy_k.solve(free, rhs)
        assert p.system.iterations - i0 == numpy_k.iterations - j0 > 1
        for a, b in zip(got[:2], want[:2]):
            assert a.shape == b.shape and np.allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(b).max())
    args = (p.xbar[:, 0], p.xref, p.xbar, p.ubar)
    e0, aug, pos, pb1, reach, phi = (np.array(a) for a in be._condense(*args))
    S = aug[..., condensed._C0:]
    be._sw[:] = (S if be._wk_root is None else S * be._wk_root[None, :, None, None]).reshape(6, 8 * H, be.nb)
    ss, sbar, _ = be._column_stats()  # (the C leaves the spread for a refresh of the basis)
    stats = [np.array(ss), np.array(sbar), np.array(be._spread())]
    be._p0[:] = p.p0 + np.random.default_rng(0).normal(scale=0.5, size=p.p0.shape)  # rows elsewhere
    assert len(be.pairs) and be.face_ax.size
    rows = be._prepared_rows(pb1)
    normals, tops, peaks = [np.array(a) for a in rows[0]], [np.array(a) for a in rows[1]], rows[2]
    be._aug[:, 1:] = be._pos[:] = be._reach[:] = be._phi[:] = np.nan  # nothing carried over from the C pass
    be._aug[:, 1:, :, condensed._C0:] = 0.0
    be._pos[..., condensed._C0:] = 0.0
    c, be._c = be._c, None
    try:
        ref = be._condense(*args)
        ref_stats = be._column_stats()
        ref_rows = be._prepared_rows(pb1)
    finally:
        be._c = c
    assert np.abs(aug).max() > 0.1 and np.abs(S).max() > 0.01
    for got, want in zip((e0, aug, pos, pb1, reach, phi), ref):
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
    for got, want in zip(stats, ref_stats):
        assert np.allclose(got, want, rtol=1e-10, atol=1e-12)
    for got, want in zip([*normals, *tops], [*ref_rows[0], *ref_rows[1]]):
        assert got.shape == want.shape and np.allclose(got, want, rtol=1e-12, atol=1e-12)
    assert np.allclose(peaks, ref_rows[2], rtol=1e-12, atol=1e-12) and len(peaks) == 2
    assert np.isfinite(tops[-1]).all() and np.ptp(tops[-1]) > 1e-3
    # the positions and the plan's errors at given inputs, over T's and S's nonzero halves
    rng = np.random.default_rng(2)
    u, ds = rng.normal(size=(6, be.nb)), rng.normal(size=(6, H, 8))
    at = []
    for kernels in (c, None):
        be._c = kernels
        be._errors(u, ds)()
        at.append((be._warm_positions(u).copy(), be._plan_state.ins[1][:, 1:].copy()))
    be._c = c
    for got, want in zip(*at):
        assert np.abs(want).max() > 1.0 and np.allclose(got, want, rtol=1e-12, atol=1e-12)
    # a whole tick's condensing (no Phi) has the same offsets, sensitivities and positions
    _, whole, whole_pos, *_ = be._condense(*args, phi=False)
    for got, want in ((whole, aug), (whole_pos, pos)):
        assert np.allclose(got[..., 0], want[..., 0], rtol=1e-12, atol=1e-12)
        assert np.allclose(got[..., condensed._C0:], want[..., condensed._C0:], rtol=1e-12, atol=1e-12)
    # a pair naming a vehicle the layout does not have is an error, never a read outside the arrays
    pairs, be.pairs = be.pairs, np.concatenate([be.pairs, [[0.0, 6.0, -1.0, -1.0]]])
    with pytest.raises(IndexError, match=f"pair row {len(pairs)} names vehicles"):
        be._prepared_rows(pb1)
    be.pairs = pairs


def test_feedback_phase_solves_the_prepared_qp_from_the_measured_pose():
    # RTI split: linearised around a predicted pose, solved from another (measured) one; the
    # sparse QP given the same linearisation point and the measured pose is the reference
    cfg = MpcConfig(z_min=0.0, d_min=1.0)
    model = VehicleModel(TS)
    adj, pin = paper_graph(), np.ones(6)
    rng = np.random.default_rng(4)
    p, yaw = HEXAGON + rng.normal(scale=0.5, size=(6, 3)), rng.normal(scale=0.2, size=6)
    predicted = dq.from_position_yaw(p, yaw)
    measured = dq.step(predicted, np.tile([0, 0, 0.05, 0.3, -0.2, 0.4], (6, 1)), 0.1)
    xr, ur = static_reference(HEXAGON, H)
    xbar = np.repeat(predicted[:, None], H + 1, axis=1)
    ubar = np.zeros((6, H, 6))
    every = tuple((a, b) for a in range(6) for b in range(a + 1, 6))
    sparse = QpBackend(cfg, layout_for(adj, pin, every), model, "hpipm").solve(measured, xr, ur, xbar, ubar)
    cond = CondensedBackend(cfg, layout_for(adj, pin), model)
    assert cond.feedback(measured) is None  # nothing prepared yet
    cond.prepare(predicted, xr, ur, xbar, ubar, np.array(every))
    fed = cond.feedback(measured)
    assert fed["ok"] and sparse["ok"] and cond.fallbacks == 0
    # hpipm stops at its own tolerance: pdas' cost is as low, the plans agree to ~1e-5
    assert fed["cost"] <= sparse["cost"] * (1 + 1e-8)
    assert np.abs(fed["u"] - sparse["u"]).max() < 1e-4 * np.abs(sparse["u"]).max()
    assert np.allclose(fed["x"]()[:, 0], measured, atol=1e-12)  # the plan (formed on demand) starts there
    assert cond.feedback(measured) is None  # a preparation serves one tick
    # the measured pose enters linearly: the split is exactly the whole solve from it
    whole = CondensedBackend(cfg, layout_for(adj, pin), model).solve(measured, xr, ur, xbar, ubar, every)
    assert np.abs(fed["u"] - whole["u"]).max() < 1e-12 and fed["iterations"] == whole["iterations"]
    # a pose is x or -x (double cover): the feedback takes the sign on the reference's side itself
    twin = CondensedBackend(cfg, layout_for(adj, pin), model)
    twin.prepare(predicted, xr, ur, xbar, ubar, np.array(every))
    flipped = np.where(np.arange(6)[:, None] % 2 == 0, -measured, measured)
    other = twin.feedback(flipped)
    assert np.abs(other["u"] - whole["u"]).max() < 1e-12 and other["cost"] == pytest.approx(whole["cost"])
    assert np.allclose(other["x"]()[:, 0], measured, atol=1e-12)


def test_netmpc_prepared_ticks_fly_the_hexagon_climb():
    from commander.netmpc import NetMpc

    cfg = MpcConfig(z_min=0.0, d_min=1.0)
    mpc = NetMpc(cfg, paper_graph(), np.ones(6))
    xr, ur = static_reference(HEXAGON, H)
    x = ground_start(HEXAGON, seed=1)
    prepared = []
    for k in range(60):
        res = mpc.tick(x, xr, ur, k * TS)
        assert res.ok
        prepared.append(res.prepared)
        x = dq.step(x, res.u, TS)  # the true motion, not the plan's linear prediction
        assert mpc.prepare(xr, ur)
    assert not prepared[0] and all(prepared[1:])
    assert np.linalg.norm(dq.translation(x) - HEXAGON, axis=1).max() < 1e-4
    # other references than the prepared ones: a full solve, and still right
    mpc.prepare(xr, ur)
    moved, _ = static_reference(HEXAGON + [0.0, 0.0, 1.0], H)
    res = mpc.tick(x, moved, ur)
    assert res.ok and not res.prepared and res.u[:, 5].min() > 0  # climbs to the new slots
    assert not mpc.prepare(np.zeros((6, H + 1, 8)) * np.nan, ur)  # bad references: nothing prepared


def test_prepared_scramble_tick_moves_the_daqp_model_solved_in_the_preparation(monkeypatch):
    # a crossing start (each vehicle to the opposite slot): the ticks go to DAQP; the next
    # tick's QP is then solved in its preparation, at the predicted pose, and the feedback only
    # moves its bounds (dense.Warm). Twin controllers on the same poses, the second solving
    # each feedback's QP afresh (what resolve falls back to): the same solutions, to DAQP's
    # tolerance, in a fraction of the iterations
    from commander.netmpc import NetMpc, dense

    cfg = MpcConfig(z_min=0.0, d_min=1.0, barrier_rate=0.0)  # (the QPs' solutions compared, unfiltered)
    start = HEXAGON[(np.arange(6) + 3) % 6]
    xr, ur = static_reference(HEXAGON, H)
    warm, fresh = (NetMpc(cfg, paper_graph(), np.ones(6)) for _ in range(2))
    resolve = dense.resolve
    x = dq.from_position_yaw(start, np.zeros(6))
    iters = []
    for k in range(12):
        out = []
        for mpc, how in ((warm, resolve), (fresh, lambda *a: None)):
            monkeypatch.setattr(dense, "resolve", how)
            res = mpc.tick(x, xr, ur, k * TS) if k == 0 else mpc.tick_prepared(x, k * TS)
            assert res.ok and res.prepared == (k > 0)
            assert mpc.prepare(xr, ur)
            out.append(res)
        assert np.abs(out[0].u - out[1].u).max() <= 1e-6
        iters.append((out[0].iterations, out[1].iterations))
        x = dq.step(x, out[0].u + 0.05 * np.sin(k + np.arange(36).reshape(6, 6)), TS)  # off the plan
    assert next(iter(warm._problems.values())).fallbacks >= 8  # DAQP solved them: a scramble
    moved, full = np.array(iters[1:]).sum(axis=0)
    assert moved < full / 10


def test_twelve_vehicle_rejoin_is_solved_by_daqp_not_the_sparse_qp():
    # the soak's ring of 12 flying its square: a vehicle out for 10 s (holding where it was)
    # rejoins 2.8 m from its slot; pdas' 6 iterations do not settle that tick. DAQP hot-started
    # from pdas' sets solves it (37-81 ms, where the sparse hpipm QP took 196-250 ms and the
    # soak's rejoins missed the 160 ms deadline: benchmarks in docs/solvers.md)
    from pathlib import Path

    from commander.mission import load_mission
    from commander.netmpc import NetMpc
    from commander.replay import solver_config

    m = load_mission(Path(__file__).parents[1] / "missions" / "soak.yaml")
    cfg = solver_config(m, "pdas")
    mpc = NetMpc(cfg, m.graph.adjacency, m.graph.pinned, m.ids)
    t0, ts, gone = 40.0, cfg.ts, range(30, 80)
    x = m.reference(t0, cfg.horizon, ts)[0][:, 0].copy()
    for k in range(90):
        t = t0 + k * ts
        poses = x.copy()
        if k in gone:
            poses[4] = np.nan
        res = mpc.tick(poses, *m.reference(t, cfg.horizon, ts), t)
        assert res.ok
        u = np.nan_to_num(res.u)
        if k in gone:
            u[4] = 0.0
        x = dq.step(x, u, ts)
    whole = mpc._problems[next(k for k in mpc._problems if len(k[0]) == 12)]
    assert whole.fallbacks >= 1 and whole.sparse_fallbacks == 0
    slots = dq.translation(m.reference(t0 + 90 * ts, cfg.horizon, ts)[0][:, 0])
    assert np.linalg.norm(dq.translation(x) - slots, axis=1)[4] < 0.5  # back in the ring


def test_separation_filter_keeps_a_scramble_apart():
    # 9 vehicles on a 3 m grid swap places through the middle (d_min = 1 m): the filter keeps
    # every pair out of d_min on the exact kinematics, and the swarm still gets there. Up to 12
    # vehicles a tick that does not settle goes to DAQP, and a whole Ts of budget
    # leaves the iteration caps, not the clock, to stop the active set: the same on any machine
    from commander.netmpc import NetMpc
    from commander.netmpc.safety import SeparationFilter

    n = 9
    grid = np.array([((i % 3) * 3.0, (i // 3) * 3.0, 5.0) for i in range(n)])
    targets = grid[::-1].copy()
    ring = ring_graph(n)
    sep = []
    for rate in (2.5, 0.0):
        mpc = NetMpc(MpcConfig(d_min=1.0, barrier_rate=rate, solve_budget=1.0), ring, np.ones(n))
        xr, ur = static_reference(targets, H)
        x = dq.from_position_yaw(grid, np.zeros(n))
        closest = np.inf
        for k in range(80):
            res = mpc.tick(x, xr, ur, k * TS)
            assert res.ok
            x = dq.step(x, res.u, TS)
            p = dq.translation(x)
            closest = min(closest, (np.linalg.norm(p[:, None] - p[None], axis=-1) + 1e9 * np.eye(n)).min())
        sep.append(closest)
        if rate:
            assert np.linalg.norm(p - targets, axis=1).max() < 0.05
            assert sum(f.solves for f in mpc._filters.values()) > 0
    assert sep[0] >= 1.0 > sep[1]  # without the filter the linearised rows let a pair in (0.96 m)

    # the filter alone: a head-on pair slows to hold d_min, sideways motion is left alone
    f = SeparationFilter(2, 1.0, np.array([3.0, 3.0, 2.0]), 2.5, 5.0, TS)
    p = np.array([[0.0, 0, 5], [1.5, 0, 5]])
    v = f(p, np.array([[2.0, 1.0, 0], [-2.0, 0, 0]]))
    assert -(v[0, 0] - v[1, 0]) >= -2.5 * 0.5 - 1e-6 and np.isclose(v[0, 1], 1.0, atol=1e-4)
    assert np.array_equal(f(p, np.array([[-1.0, 0, 0], [1.0, 0, 0]])), [[-1.0, 0, 0], [1.0, 0, 0]])


def test_filter_solves_for_the_vehicles_of_its_rows_alone():
    # 8 vehicles crowded, 6 far from everyone: the QP's variables are the crowd's, the others
    # keep their velocities, and the result is the QP over every vehicle and every pair within
    # reach, solved whole (Clarabel) as the reference
    import clarabel

    from commander.netmpc.safety import SeparationFilter

    rng = np.random.default_rng(3)
    n, vmax, rate, reach = 14, np.array([3.0, 3.0, 2.0]), 2.5, 5.0
    p = np.full((n, 3), 5.0)
    p[:8, :2] = rng.uniform(0.0, 4.0, (8, 2))
    p[8:, 0], p[8:, 1] = 100.0 + 10.0 * np.arange(6), 0.0
    v = rng.normal(scale=2.0, size=(n, 3))
    f = SeparationFilter(n, 1.0, vmax, rate, reach, TS)
    out = f(p, v)
    v0 = np.clip(v, -vmax, vmax)
    assert f.solves == 1 and np.array_equal(out[8:], v0[8:]) and not np.allclose(out[:8], v0[:8], atol=1e-3)
    a, b = np.triu_indices(n, 1)
    d = p[a] - p[b]
    dist = np.linalg.norm(d, axis=1)
    near = dist < reach
    a, b, unit = a[near], b[near], d[near] / dist[near, None]
    rows = np.zeros((len(a), 3 * n))
    for r, (i, j) in enumerate(zip(a, b)):
        rows[r, 3 * i:3 * i + 3], rows[r, 3 * j:3 * j + 3] = -unit[r], unit[r]  # closing speed <= bound
    lim = rate * np.maximum(dist[near] - 1.0, 0.0)
    big = sp.csc_matrix(np.vstack([rows, np.eye(3 * n), -np.eye(3 * n)]))
    settings = clarabel.DefaultSettings()
    settings.verbose, settings.tol_gap_abs, settings.tol_gap_rel = False, 1e-12, 1e-12
    ref = clarabel.DefaultSolver(sp.csc_matrix(2.0 * np.eye(3 * n)), -2.0 * v0.ravel(), big,
                                 np.concatenate([lim, np.tile(vmax, n), np.tile(vmax, n)]),
                                 [clarabel.NonnegativeConeT(big.shape[0])], settings).solve()
    assert ref.status == clarabel.SolverStatus.Solved
    assert np.abs(out - np.asarray(ref.x).reshape(n, 3)).max() < 1e-5
    assert (rows @ out.ravel() - lim).max() < 1e-6


def test_filter_holds_the_exact_step_of_turning_vehicles():
    # the screw of a held DQ twist (dq.step) and the straight line PX4 flies: both kept
    from commander.netmpc.safety import SeparationFilter, held_twist_displacement

    rng = np.random.default_rng(4)
    w = rng.normal(size=(6, 3))
    w[0] = 0.0
    w[1] = [0.0, 0.0, 1e-7]  # barely turning
    v = rng.normal(scale=3.0, size=(6, 3))
    x = dq.from_position_yaw(rng.normal(scale=10.0, size=(6, 3)), rng.uniform(-3, 3, 6))
    moved = dq.translation(dq.step(x, np.concatenate([w, v], axis=1), TS)) - dq.translation(x)
    assert np.abs(moved - np.einsum("nij,nj->ni", held_twist_displacement(w, TS), v)).max() < 1e-12

    # two vehicles side by side 1.1 m apart, flying the same way while yawing hard in opposite
    # senses: the straight lines stay parallel, the screws bend into each other
    f = SeparationFilter(2, 1.0, np.array([3.0, 3.0, 2.0]), 2.5, 5.0, TS)
    p = np.array([[0.0, 0.0, 5.0], [0.0, 1.1, 5.0]])
    wz = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    v0 = np.array([[3.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    step = lambda vel: dq.translation(dq.step(dq.from_position_yaw(p, np.zeros(2)),  # noqa: E731
                                              np.concatenate([wz, vel], axis=1), TS))
    unfiltered = np.linalg.norm(np.subtract(*step(v0)))
    assert unfiltered < 1.0  # 0.98 m: the screws alone break d_min
    # h = 0.1 m may shrink by the factor 1 - rate Ts = 0.5 per tick, no more
    assert np.linalg.norm(np.subtract(*step(f(p, v0, wz)))) >= 1.0 + 0.5 * 0.1 - 1e-7
    assert np.allclose(f(p, v0), v0)  # not turning: parallel lines need nothing


def test_scramble_of_50_forms_up_with_two_iterations_per_tick():
    # 50 vehicles from a 3 m grid to a ring's circle slots (bench_flight's mission): well above
    # FALLBACK_MAX, so each tick is at most two active-set iterations carried over from the
    # last; the swarm forms up without a pair inside d_min. A whole Ts of budget: the cap, not
    # the clock, decides, so this is the same on any machine
    from commander.bench_flight import circle_mission
    from commander.netmpc import NetMpc

    n = 50
    mission = circle_mission(n, 30.0, solve_budget=1.0)
    cfg = mission.mpc_config()
    mpc = NetMpc(cfg, mission.graph.adjacency, mission.graph.pinned, ids=mission.ids)
    x = dq.from_position_yaw(np.array([((i % 8) * 3.0, (i // 8) * 3.0, 2.5) for i in range(n)]), np.zeros(n))
    closest, formed = np.inf, None
    for k in range(130):
        xr, ur = mission.reference(k * cfg.ts, cfg.horizon, cfg.ts)
        res = mpc.tick(x, xr, ur, k * cfg.ts)
        assert res.ok and res.iterations <= condensed._ITER_LARGE
        x = dq.step(x, res.u, cfg.ts)
        p = dq.translation(x)
        closest = min(closest, (np.linalg.norm(p[:, None] - p[None], axis=-1) + 1e9 * np.eye(n)).min())
        err = np.linalg.norm(p - dq.translation(xr[:, 0]), axis=1).max()
        formed = k if err < 0.1 and formed is None else (None if err >= 0.1 else formed)
        mpc.prepare(*mission.reference((k + 1) * cfg.ts, cfg.horizon, cfg.ts))
    assert closest >= 1.0 - 1e-6
    assert formed is not None and formed < 100  # 45 m to go at 3 m/s: 75 ticks at the least


def test_screen_by_movement_finds_every_violated_row():
    # the feedback and its screens skip rows that cannot have moved past their bound since an
    # earlier evaluation (triangle inequality), also from bounds that evaluation handed on
    # without evaluating; every row skipped must be one the full evaluation clears
    n = 25
    ang = 2 * np.pi * np.arange(n) / n
    targets = np.stack([3 * np.cos(ang), 3 * np.sin(ang), np.full(n, 10.0)], axis=1)  # 0.75 m apart
    cfg = MpcConfig(z_min=0.0, d_min=1.0)
    cond = CondensedBackend(cfg, layout_for(ring_graph(n), np.ones(n)), VehicleModel(TS))
    x0 = ground_start(targets, seed=2)
    xr, ur = static_reference(targets, H)
    xbar, ubar = np.repeat(x0[:, None], H + 1, axis=1), np.zeros((n, H, 6))
    every = np.stack(np.triu_indices(n, 1), axis=1)
    cond.prepare(x0, xr, ur, xbar, ubar, every)
    prep = cond._prep
    T, t = prep.pos[..., 9:], prep.pos[..., 0]
    rng = np.random.default_rng(3)
    u0 = rng.uniform(-1, 1, size=(n, cond.nb))
    p0 = cond._positions(T, t, u0)
    since = (p0, cond._rows(p0, prep.normals)[2])
    chained = since  # bounds handed on from a skipping evaluation (prepare -> feedback -> screen)
    checked = 0
    for step in (1e-3, 0.05, 0.5, 2.0):
        u = u0 + rng.uniform(-step, step, size=u0.shape)
        p = cond._positions(T, t, u)
        full = cond._rows(p, prep.normals)[0]
        for earlier in (since, chained):
            quick = cond._rows(p, prep.normals, earlier)[0]
            for group in (0, 1):  # the box faces (z_min, ground starts: some tight), the pairs
                q = np.full_like(full[group], -np.inf) if quick[group] is None else quick[group]
                skipped = np.isinf(q)
                assert np.all(full[group][skipped] <= 1e-9)  # nothing violated is skipped
                assert np.array_equal(q[~skipped], full[group][~skipped])
                checked += int((full[group] > 1e-9).sum())
                if step == 1e-3 and group == 1 and earlier is since:
                    assert skipped.mean() > 0.5  # small moves: most pairs need no evaluation
            # before any position is formed, the inputs' move bounds the positions' (reach)
            du = u - u0
            moved = prep.reach * np.sqrt(np.einsum("ij,ij->i", du, du))
            assert np.all(np.linalg.norm(p - p0, axis=-1).max(axis=1) <= moved + 1e-12)
            violated = any(bool((f > 1e-9).any()) for f in full)
            assert cond._may_pass(earlier[1], moved, prep.normals, 1e-9) or not violated
        chained = (p, cond._rows(p, prep.normals, chained, above=-0.5)[2])
    assert checked > 0  # violated rows were there to be found
    # ... and a small move from rows 1 mm clear of their bounds cannot reach them (the screen skips)
    clear = [np.minimum(b, -1e-3) for b in since[1]]
    assert not cond._may_pass(clear, np.full(n, 4e-4), prep.normals, 1e-9)
    assert cond._may_pass(clear, np.full(n, 6e-4), prep.normals, 1e-9)  # two vehicles of a pair
    # with no row that can be near (the steady state) nothing is evaluated and each group's
    # bound is one float, which bounds like the arrays it came from (less tightly)
    vals, _, tops = cond._rows(p0 + 1e-4, prep.normals, (p0, clear))
    assert vals == [None, None] and all(isinstance(b, float) for b in tops)
    assert tops[0] >= clear[0].max() + 1e-4 and tops[1] >= clear[1].max() + 2e-4
    assert not cond._may_pass(tops, np.full(n, 1e-4), prep.normals, 1e-9)
    assert cond._may_pass(tops, np.full(n, 6e-4), prep.normals, 1e-9)
    p = p0 + 0.01  # a move that can bring rows past their bound: per unit again, none missed
    vals, _, tops = cond._rows(p, prep.normals, (p0, clear))
    full = cond._rows(p, prep.normals)[0]
    for group in (0, 1):
        assert not isinstance(tops[group], float)
        q = np.full_like(full[group], -np.inf) if vals[group] is None else vals[group]
        assert np.all(full[group][np.isinf(q)] <= 1e-9)
