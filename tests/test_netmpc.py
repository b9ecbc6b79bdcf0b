"""Net-MPC: real CasADi solves in closed loop on the exact DQ kinematics (DESIGN sections 4-5)."""

import os

import casadi as ca
import numpy as np
import pytest

from commander import dq
from commander.netmpc import MpcConfig, NetMpc, VehicleModel
from commander.netmpc.bench_tick import HEXAGON, ground_start, paper_graph, static_reference

TS, H = 0.2, 15


def closed_loop(mpc: NetMpc, x: np.ndarray, ref, ticks: int, t0: float = 0.0):
    """Run ``ticks`` ticks; ref(t) -> (x_ref, u_ref). Returns poses and results per tick."""
    xs, res = [x], []
    for k in range(ticks):
        xr, ur = ref(t0 + k * TS)
        r = mpc.tick(x, xr, ur, t0 + k * TS)
        assert r.ok, r.status
        x = dq.step(x, r.u, TS)
        xs.append(x)
        res.append(r)
    return np.array(xs), res


def pos_err(x: np.ndarray, targets: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(dq.translation(x) - targets, axis=-1)))


@pytest.mark.parametrize("backend", ["qp", "ipopt"])
def test_hexagon_converges_like_the_paper(backend):
    cfg = MpcConfig(backend=backend)
    mpc = NetMpc(cfg, paper_graph(), np.ones(6))
    xr, ur = static_reference(HEXAGON, H)
    xs, res = closed_loop(mpc, ground_start(HEXAGON, seed=3), lambda t: (xr, ur), 60)
    errs = [pos_err(x, HEXAGON) for x in xs]
    assert errs[0] > 9.0
    assert errs[40] < 1e-3  # converged within 40 ticks (8 s)
    assert errs[-1] <= 8.95e-5  # the paper's steady-state error
    e = dq.error(xs[-1], xr[:, 0])
    assert np.linalg.norm(e) < 1e-4
    U = np.array([r.u for r in res])
    assert np.all(np.abs(U) <= np.array(cfg.u_max) + 1e-9)
    assert np.abs(U[:5, :, 5]).max() > 2.9  # the climb saturates v_z = 3 m/s
    assert all(r.slack <= 1e-6 for r in res)


def test_qp_and_ipopt_agree_on_first_input():
    xr, ur = static_reference(HEXAGON, H)
    rng = np.random.default_rng(1)
    x = dq.from_position_yaw(HEXAGON + rng.normal(scale=0.3, size=(6, 3)), rng.normal(scale=0.1, size=6))
    u = {}
    for b in ("qp", "ipopt"):
        r = NetMpc(MpcConfig(backend=b), paper_graph(), np.ones(6)).tick(x, xr, ur)
        assert r.ok
        u[b] = r.u
    # one RTI step from a hold linearisation vs the converged NLP: close, not identical
    assert np.max(np.abs(u["qp"] - u["ipopt"])) < 0.05 * np.max(np.abs(u["ipopt"])) + 1e-3


def test_model_jacobian_matches_finite_differences():
    m = VehicleModel(TS)
    rng = np.random.default_rng(2)
    x = dq.from_position_yaw(rng.normal(size=3), 0.7)
    u = rng.normal(size=6)
    f, A, B = (np.asarray(v) for v in m.lin(x, u))
    assert np.allclose(f.ravel(), dq.step(x, u, TS), atol=1e-12)
    h = 1e-6
    Afd = np.stack([(dq.step(x + h * np.eye(8)[j], u, TS) - dq.step(x - h * np.eye(8)[j], u, TS)) / (2 * h)
                    for j in range(8)], axis=1)
    Bfd = np.stack([(dq.step(x, u + h * np.eye(6)[j], TS) - dq.step(x, u - h * np.eye(6)[j], TS)) / (2 * h)
                    for j in range(6)], axis=1)
    assert np.allclose(A, Afd, atol=1e-7) and np.allclose(B, Bfd, atol=1e-7)
    assert isinstance(m.mapped("lin", 4), ca.Function)


@pytest.mark.parametrize("count", [1, 7, 90])
def test_pointwise_kernels_are_casadis_virtual_machine(count):
    # the linearisation emitted as 4-lane C against CasADi evaluating the same SX instructions,
    # at point counts that leave a partial last group; the inputs include zero angular rates
    # (the exponential's small-angle branch) and large ones
    from commander.netmpc import pointwise
    from commander.netmpc.model import Batched, error_state_linearisation

    fn = error_state_linearisation(VehicleModel(TS))
    rng = np.random.default_rng(count)
    pose = lambda: dq.from_position_yaw(rng.normal(scale=5.0, size=(count, 3)), rng.normal(size=count))  # noqa: E731
    u = rng.normal(scale=2.0, size=(count, 6))
    u[::3, :3] = 0.0
    args = [pose(), u, pose(), pose(), pose()]
    fast = Batched(fn, (count,))
    assert fast.compiled
    got = [o.copy() for o in fast(*args)]
    for j, m in enumerate(fn.map(count)(*(a.T for a in args))):  # (rows, count cols): point p's block
        rows, cols = fn.size_out(j)  # ... column-major, as a point's row of the buffer
        want = np.array(m).reshape(rows, count, cols).transpose(1, 2, 0).reshape(count, -1)
        assert np.allclose(got[j], want, rtol=1e-13, atol=1e-13), fn.name_out(j)
    with pytest.raises(ValueError, match="not emitted"):
        x = ca.SX.sym("x")
        pointwise.source(ca.Function("f", [x], [ca.erf(x)]), "f")


def test_references_made_sign_continuous():
    # x and -x are one pose: a reference sequence that flips sign along the horizon is made
    # continuous (each stage on the previous one's side, the first kept), a continuous one is
    # left as it is
    from commander.netmpc.core import canonical_references

    rng = np.random.default_rng(2)
    yaw = np.cumsum(rng.normal(scale=0.3, size=(4, H + 1)), axis=1)
    x = dq.from_position_yaw(rng.normal(size=(4, H + 1, 3)), yaw)
    flipped = np.where(rng.random((4, H + 1, 1)) < 0.4, -x, x)
    out = canonical_references(flipped)
    assert np.array_equal(out[:, 0], flipped[:, 0]) and not np.array_equal(out, flipped)
    assert (np.vecdot(out[:, 1:, :4], out[:, :-1, :4]) > 0).all()
    assert np.array_equal(np.abs(out), np.abs(x))  # each stage itself or its negative
    assert canonical_references(x) is x


def test_compiled_point_functions_are_dqs():
    # the plan's states and the linearisation point, compiled from commander.dq's formulas and
    # batched through the buffer API, against the numpy ones: poses on both sides of the double
    # cover, off the unit manifold as a linear model's prediction is
    from commander.netmpc.model import Batched, hold_point, plan_state, point_function

    rng = np.random.default_rng(5)
    xd = dq.from_pose(rng.normal(size=(3, 4, 3)), dq.normalize(rng.normal(size=(3, 4, 8)))[..., :4])
    e = 0.05 * rng.normal(size=(3, 4, 8))
    x = dq.mul(xd, dq.conj(dq.IDENTITY - e))
    x = np.where(rng.random((3, 4, 1)) < 0.5, -x, x)
    plan, hold = (Batched(point_function(name, f), (3, 4)) for name, f in (("dq_plan_state", plan_state),
                                                                            ("dq_hold_point", hold_point)))
    assert plan.compiled and hold.compiled
    assert np.allclose(plan(xd, e)[0], dq.mul(xd, dq.conj(dq.IDENTITY - e)), rtol=0, atol=1e-14)
    side, held = (a.copy() for a in hold(x, xd))
    assert np.allclose(side, dq.canonicalize(x, xd), rtol=0, atol=1e-14)
    assert np.allclose(held, dq.canonicalize(dq.normalize(x), xd), rtol=0, atol=1e-14)
    assert (np.sign(side[..., 0]) != np.sign(x[..., 0])).any()  # some were flipped


def test_moving_reference_tracked_with_feed_forward():
    v = np.array([1.0, 0.5, 0.2])
    x0 = dq.from_position_yaw(HEXAGON, np.zeros(6))

    def ref(t):
        k = np.arange(H + 1) * TS + t
        p = HEXAGON[:, None] + v[None, None] * k[None, :, None]
        xr = dq.from_position_yaw(p, np.zeros(p.shape[:2]))
        return xr, np.broadcast_to(np.r_[0, 0, 0, v], (6, H, 6)).copy()

    mpc = NetMpc(MpcConfig(), paper_graph(), np.ones(6))
    xs, _ = closed_loop(mpc, dq.step(x0, np.tile(np.r_[0, 0, 0, 0.5, 0, 0], (6, 1)), TS), ref, 30)
    target = HEXAGON + v * 30 * TS
    assert pos_err(xs[-1], target) < 1e-3


def test_range_constraint_binds_and_is_honoured():
    # two linked vehicles asked to fly 12 m apart with d_max = 8: the range wins, softly but exactly
    cfg = MpcConfig(d_max=8.0)
    adj = np.array([[0, 1], [1, 0]], float)
    targets = np.array([[-6.0, 0, 10], [6.0, 0, 10]])
    xr, ur = static_reference(targets, H)
    mpc = NetMpc(cfg, adj, np.ones(2))
    x = dq.from_position_yaw(np.array([[-2.0, 0, 10], [2.0, 0, 10]]), np.zeros(2))
    xs, res = closed_loop(mpc, x, lambda t: (xr, ur), 40)
    d = np.linalg.norm(dq.translation(xs[:, 0]) - dq.translation(xs[:, 1]), axis=-1)
    assert d[-1] > 7.9  # it binds
    # a binding range constraint held by one RTI step per tick is a limit cycle of a few cm
    # (the first-order position model under yaw), not a drift
    assert d.max() <= 8.0 + 0.08
    assert res[-1].slack < 1e-6  # feasible: no slack used


def test_binding_range_stays_bounded_from_an_asymmetric_start():
    # 1 um of asymmetry: without the range curvature in the QP Hessian this grew to 0.30 m
    cfg = MpcConfig(d_max=8.0)
    adj = np.array([[0, 1], [1, 0]], float)
    targets = np.array([[-6.0, 0, 10], [6.0, 0, 10]])
    xr, ur = static_reference(targets, H)
    x = dq.from_position_yaw(np.array([[-2.0, 1e-6, 10], [2.0, 0, 10]]), np.zeros(2))
    xs, _ = closed_loop(NetMpc(cfg, adj, np.ones(2)), x, lambda t: (xr, ur), 150)
    d = np.linalg.norm(dq.translation(xs[:, 0]) - dq.translation(xs[:, 1]), axis=-1)
    assert d[-50:].min() > 7.9 and d.max() <= 8.0 + 0.08


def test_min_separation_pushes_vehicles_apart():
    cfg = MpcConfig(d_min=3.0)
    adj = np.array([[0, 1], [1, 0]], float)
    targets = np.array([[-0.5, 0, 10], [0.5, 0, 10]])  # references only 1 m apart
    xr, ur = static_reference(targets, H)
    x = dq.from_position_yaw(np.array([[-2.0, 0.1, 10], [2.0, 0, 10]]), np.zeros(2))
    xs, _ = closed_loop(NetMpc(cfg, adj, np.ones(2)), x, lambda t: (xr, ur), 30)
    d = np.linalg.norm(dq.translation(xs[:, 0]) - dq.translation(xs[:, 1]), axis=-1)
    assert d.min() >= 3.0 - 1e-2
    assert d[-1] < 3.1  # as close as allowed


def test_altitude_floor_honoured():
    cfg = MpcConfig(z_min=5.0)
    targets = np.array([[0.0, 0, 2.0]])  # asks to go below the floor
    xr, ur = static_reference(targets, H)
    x = dq.from_position_yaw(np.array([[0.0, 0, 9.0]]), np.zeros(1))
    xs, res = closed_loop(NetMpc(cfg, np.zeros((1, 1)), np.ones(1)), x, lambda t: (xr, ur), 25)
    z = dq.translation(xs)[..., 2]
    assert z.min() >= 5.0 - 1e-3 and z[-1] < 5.01


def test_missing_vehicle_is_dropped_and_others_solved():
    xr, ur = static_reference(HEXAGON, H)
    mpc = NetMpc(MpcConfig(), paper_graph(), np.array([1.0, 0, 0, 0, 0, 0]))  # only vehicle 1 pinned
    x = ground_start(HEXAGON, seed=4)
    r = mpc.tick(x, xr, ur)
    assert r.ok and r.active.all() and not r.notes
    x[0] = np.nan  # the only pinned vehicle disappears: followers track their own references
    r = mpc.tick(x, xr, ur)
    assert r.ok, r.status
    assert not r.active[0] and r.active[1:].all()
    assert np.all(r.u[0] == 0) and np.abs(r.u[1:, 5]).min() > 1.0  # the others still climb
    plan = mpc.plan()  # the predicted poses: none for the dropped vehicle, the others' from now on
    assert np.all(np.isnan(plan[0])) and np.all(np.isfinite(plan[1:]))
    assert np.abs(dq.translation(plan[1:, 0]) - dq.translation(x[1:])).max() < 1e-9
    assert r.notes and "pinned to own reference" in r.notes[0]


@pytest.mark.parametrize("config", [dict(backend="qp"), dict(backend="qp", qp_solver="hpipm"),
                                    dict(backend="ipopt"), dict(mode="distributed", d_min=1.0, z_min=0.0)])
def test_failure_returns_not_ok_without_raising(config):
    xr, ur = static_reference(HEXAGON, H)
    mpc = NetMpc(MpcConfig(**config), paper_graph(), np.ones(6))
    xr_bad = xr.copy()
    xr_bad[2, 3] = np.nan
    r = mpc.tick(ground_start(HEXAGON), xr_bad, ur)
    assert not r.ok and "reference" in r.status and np.all(r.u == 0)
    r = mpc.tick(np.full((6, 8), np.nan), xr, ur)
    assert not r.ok and np.all(r.u == 0)
    r = mpc.tick(ground_start(HEXAGON)[:3], xr, ur)  # wrong shape
    assert not r.ok and "shape" in r.status
    r = mpc.tick(ground_start(HEXAGON), xr, ur)  # and it recovers
    assert r.ok


def test_qp_structure_for_hpipm_and_bench_hook():
    # roll/pitch rates bounded to 0 are not QP variables; stage dimensions describe the OCP
    from commander.bench import bench_tick, fit_exponent, run
    from commander.mission import load_mission
    from commander.netmpc.problem import build_linear_problem, layout_for

    cfg = MpcConfig(d_min=1.0, z_min=0.0)
    prob = build_linear_problem(cfg, layout_for(paper_graph(), np.ones(6), ((0, 1), (2, 3))))
    assert np.all(prob.iu[..., :2] == -1) and np.all(prob.iu[..., 2:] >= 0)
    o = prob.ocp
    assert o["N"] == [H] and o["nx"] == [0] + [48] * H and o["nu"] == [6 * 4 + 2] * H + [0]
    assert sum(o["nx"]) + sum(o["nu"]) == prob.z.shape[0] and sum(o["ng"]) + 48 * H == prob.g.shape[0]
    r = bench_tick(2, "qp", ticks=6, warmup=1)
    assert r["ticks"] == 6 and r["fails"] == 0 and 0 < r["median"] <= r["p90"] <= r["max"]
    # scenario 1 from its mission file, QP beside ipopt, alternating runs: one ratio per repeat
    out = run((), (), ticks=3, budget_s=None, progress=False, repeats=2, missions=(load_mission("hexagon"),))
    qp, ip = out["rows"]
    assert (qp["backend"], ip["backend"], qp["mode"]) == ("qp", "ipopt", "mission:hexagon")
    assert qp["ticks"] == ip["ticks"] == 6 and len(qp["repeat_medians"]) == 2
    ratio = out["ipopt_over_qp"]["6 pdas mission:hexagon"]
    assert ratio["pooled"] == ip["median"] / qp["median"] and len(ratio["per_repeat"]) == 2
    # the RTI split as flown: after each tick the next one's preparation; then only feedback phases
    out = run((6,), (), ticks=4, budget_s=None, progress=False, repeats=1)
    whole, split = out["rows"]
    assert (whole["mode"], split["mode"]) == ("central", "central rti")
    assert whole["prep_median"] is None and split["prep_median"] > 0 and split["fails"] == 0
    assert abs(fit_exponent([{"n": 2, "median": 1.0}, {"n": 4, "median": 4.0}]) - 2.0) < 1e-9


def test_blas_runs_one_thread_whatever_was_imported_first():
    # numpy loaded before the commander already has its OpenBLAS thread pool: the environment
    # variable alone would not reach it (two threads stalled 50-vehicle ticks for ~100 ms)
    import subprocess
    import sys

    code = ("import numpy, commander; from threadpoolctl import threadpool_info; "
            "print(sorted({i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}))")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.stdout.strip() == "[1]", out.stderr
    explicit = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                              env={**env, "OPENBLAS_NUM_THREADS": "2"})
    assert explicit.stdout.strip() == "[2]", explicit.stderr  # an explicit setting wins


def test_bench_of_one_vehicle_runs():
    # `swarm bench --n 1` (a companion computer beside its one vehicle): a ring of one has no
    # edge; it raised "adjacency must have a zero diagonal" before
    from commander.bench import bench_tick
    from commander.netmpc.bench_tick import ring_graph

    assert not ring_graph(1).any() and ring_graph(2).sum() == 2
    r = bench_tick(1, "qp", ticks=4, warmup=1, rti=True)
    assert r["ticks"] == 4 and r["fails"] == 0 and r["mode"] == "central rti"
