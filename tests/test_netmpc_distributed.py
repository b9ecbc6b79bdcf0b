"""Distributed (Jacobi) Net-MPC: real CasADi/hpipm solves in closed loop on the exact DQ kinematics."""

import numpy as np
import pytest

from commander import dq
from commander.netmpc import MpcConfig, NetMpc, VehicleModel
from commander.netmpc.bench_tick import HEXAGON, ground_start, paper_graph, static_reference
from commander.netmpc.distributed import DistributedBackend
from commander.netmpc.problem import layout_for
from commander.netmpc.qp import QpBackend

TS, H = 0.2, 15
DIST = dict(mode="distributed", d_min=1.0, z_min=0.0)


def closed_loop(mpc, x, xr, ur, ticks):
    xs, res = [x], []
    for k in range(ticks):
        r = mpc.tick(x, xr, ur, k * TS)
        assert r.ok, r.status
        x = dq.step(x, r.u, TS)
        xs.append(x)
        res.append(r)
    return np.array(xs), res


def pos_err(x, targets):
    return float(np.max(np.linalg.norm(dq.translation(x) - targets, axis=-1)))


def test_hexagon_converges_like_the_paper():
    cfg = MpcConfig(**DIST)
    mpc = NetMpc(cfg, paper_graph(), np.ones(6))
    xr, ur = static_reference(HEXAGON, H)
    xs, res = closed_loop(mpc, ground_start(HEXAGON, seed=3), xr, ur, 60)
    errs = [pos_err(x, HEXAGON) for x in xs]
    assert errs[0] > 9.0
    assert errs[40] < 1e-3
    assert errs[-1] <= 8.95e-5
    U = np.array([r.u for r in res])
    assert np.all(np.abs(U) <= np.array(cfg.u_max) + 1e-9)
    assert np.abs(U[:5, :, 5]).max() > 2.9  # the climb saturates v_z
    # Jacobi plans against the neighbours' last plans: in the first ticks of the climb two
    # vehicles would come to 0.41 m; the separation filter keeps them apart (its changes make
    # those ticks' local plans use slack), after which every constraint holds exactly
    assert min_separation(xs) >= cfg.d_min
    assert all(r.slack <= 1e-6 for r in res[5:])


def min_separation(xs: np.ndarray) -> float:
    p = dq.translation(xs)
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + 1e9 * np.eye(p.shape[1])
    return float(d.min())


def test_leader_follower_chain_converges():
    # chain 1-2-...-6, only vehicle 1 pinned: the slowest case for Jacobi (information moves
    # one hop per exchange)
    n = 6
    adj = np.zeros((n, n))
    for i in range(n - 1):
        adj[i, i + 1] = adj[i + 1, i] = 1.0
    pin = np.zeros(n)
    pin[0] = 1.0
    targets = np.stack([-2.0 * np.arange(n), np.zeros(n), np.full(n, 10.0)], axis=1)
    xr, ur = static_reference(targets, H)
    off = np.array([1.5, -1.0, -2.0]) * np.linspace(1, -1, n)[:, None]
    x = dq.from_position_yaw(targets + off, np.zeros(n))
    # the centralised QP itself needs ~100 ticks here (4e-3 m at 80, 2.5e-4 m at 120); one
    # exchange per tick lags it (1e-2 m at 120, Jacobi radius ~0.96 on this chain), 6 sweeps match it
    xs, _ = closed_loop(NetMpc(MpcConfig(**DIST, sweeps=6), adj, pin), x, xr, ur, 120)
    assert pos_err(xs[0], targets) > 2.0
    assert pos_err(xs[-1], targets) < 1e-3


def test_fixed_point_equals_centralised_solution():
    # same RTI QP (same linearisation point), Jacobi swept to convergence: the centralised optimum
    cfg = MpcConfig(mode="distributed")
    model = VehicleModel(TS)
    adj = paper_graph()
    pin = np.array([1.0, 0.5, 1.0, 0.0, 1.0, 0.0])
    rng = np.random.default_rng(5)
    x0 = dq.from_position_yaw(HEXAGON + rng.normal(scale=0.4, size=(6, 3)), rng.normal(scale=0.1, size=6))
    xr, ur = static_reference(HEXAGON, H)
    xr = dq.canonicalize(xr, xr)
    xbar = np.repeat(x0[:, None], H + 1, axis=1)
    ubar = np.zeros((6, H, 6))
    central = QpBackend(MpcConfig(), layout_for(adj, pin), model).solve(x0, xr, ur, xbar, ubar)
    dist = DistributedBackend(cfg, adj, pin, model, {})
    one = dist.solve(x0, xr, ur, xbar, ubar, sweeps=1)
    many = DistributedBackend(cfg, adj, pin, model, {}).solve(x0, xr, ur, xbar, ubar, sweeps=80)
    assert central["ok"] and one["ok"] and many["ok"]
    scale = np.abs(central["u"]).max()
    assert scale > 0.1
    assert np.abs(one["u"] - central["u"]).max() > 1e-3 * scale  # one sweep is not the optimum ...
    assert np.abs(many["u"] - central["u"]).max() < 1e-5 * scale  # ... the fixed point is
    assert np.abs(many["x"] - central["x"]).max() < 1e-5


def test_missing_vehicle_is_dropped_and_others_solved():
    xr, ur = static_reference(HEXAGON, H)
    mpc = NetMpc(MpcConfig(**DIST), paper_graph(), np.array([1.0, 0, 0, 0, 0, 0]))
    x = ground_start(HEXAGON, seed=4)
    r = mpc.tick(x, xr, ur)
    assert r.ok and r.active.all()
    x[0] = np.nan
    r = mpc.tick(x, xr, ur)
    assert r.ok, r.status
    assert not r.active[0] and r.active[1:].all()
    assert np.all(r.u[0] == 0) and np.abs(r.u[1:, 5]).min() > 1.0
    plan = mpc.plan()  # the predicted poses: none for the dropped vehicle, the others' from now on
    assert np.all(np.isnan(plan[0])) and np.all(np.isfinite(plan[1:]))
    assert np.abs(dq.translation(plan[1:, 0]) - dq.translation(x[1:])).max() < 1e-9
    assert r.notes and "pinned to own reference" in r.notes[0]


def test_config_validates_mode():
    with pytest.raises(ValueError, match="mode"):
        MpcConfig(mode="jacobi")
    with pytest.raises(ValueError, match="distributed"):
        MpcConfig(mode="distributed", backend="ipopt")
    with pytest.raises(ValueError, match="sweeps"):
        MpcConfig(mode="distributed", sweeps=0)
