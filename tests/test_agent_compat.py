"""The vehicle agents' compatibility constraint (commander/agent/compat.py): each new plan's first
stages stay near the plan published the tick before, and a neighbour's stale plan's sphere grows
by that bound instead of |v_max| Ts per re-plan not seen."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from commander import dq
from commander.agent import compat
from commander.agent.exchange import Plan
from commander.agent.exchange_faults import ExchangeFaults
from commander.agent.simulated import SimSwarm
from commander.mission import load_mission
from commander.netmpc import MpcConfig
from commander.netmpc.bench_tick import static_reference
from commander.netmpc.distributed import LocalKey, LocalProblem
from commander.netmpc.model import VehicleModel
from commander.netmpc.safety import SeparationFilter

ROOT = Path(__file__).resolve().parents[1]


def _plan(tick: int, positions: np.ndarray, solved: bool = True) -> Plan:
    W = len(positions)
    x = dq.from_position_yaw(positions[:1], np.zeros(1))[0]
    return Plan(1, tick, tick * 0.2, 0.0, x, np.zeros((W, 8)), positions, solved)


def test_the_bound_per_unseen_replan_and_its_stages():
    cfg = MpcConfig(mode="distributed", d_min=1.0, compat_radius=0.1)
    C = compat.compat_stages(cfg, 1.0)
    assert C == 4  # a plan 5 ticks old is the oldest heard within the 1 s timeout
    np.testing.assert_allclose(compat.radii(cfg, C), [0.1, 0.2, 0.3, 0.4])
    # sqrt(3) delta u (u + 1) / 2: 0.17, 0.52, 1.04, 1.73 m against |v_max| Ts u = 1.54 u m
    got = [compat.reach(cfg, u, C) for u in range(5)]
    np.testing.assert_allclose(got, [math.sqrt(3) * 0.1 * u * (u + 1) / 2 for u in range(5)])
    step = float(np.linalg.norm(cfg.v_max)) * cfg.ts
    assert compat.reach(cfg, 6, C) == pytest.approx(got[4] + 2 * step)  # past the rows: the growth
    assert compat.reach(cfg, 2, 0) == pytest.approx(2 * step)  # the constraint off
    assert compat.compat_stages(MpcConfig(mode="distributed", d_min=1.0, compat_radius=0.0), 1.0) == 0


def test_the_rows_follow_only_a_solved_plan_of_the_tick_before():
    W = 16
    pub = _plan(100, np.arange(W)[:, None] * np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(compat.targets(pub, 101, 4)[:, 0], [2, 3, 4, 5])  # stages 2..5: same times
    assert compat.targets(pub, 102, 4) is None  # a tick missed
    assert compat.targets(_plan(100, pub.positions, solved=False), 101, 4) is None  # a hold plan
    assert compat.targets(None, 101, 4) is None  # the first tick


def test_the_local_qp_keeps_its_first_stages_within_the_rows():
    # a target 5 m away from a hover: without rows the plan's stage 4 goes 3.7 m; with them each
    # stage j stays within j 0.1 m (less the rows' margin) of the hover plan (0.08 ... 0.38 m),
    # the later ones free (stage 8: 3.9 m)
    cfg = MpcConfig(mode="distributed", d_min=1.0, horizon=15)
    key = LocalKey(1.0, (), 0, compat=4)
    lp = LocalProblem(cfg, key, VehicleModel(cfg.ts), {})
    H, W = cfg.horizon, cfg.horizon + 1
    here = np.array([[0.0, 0.0, 5.0]])
    x0 = dq.from_position_yaw(here, np.zeros(1))[0]
    xr, ur = static_reference(here + [[5.0, 0.0, 0.0]], H)
    xbar, ubar = np.tile(x0, (W, 1)), np.zeros((H, 6))
    args = (x0, xr[0], ur[0], xbar, ubar, np.zeros((0, W, 8)), np.zeros((0, W, 3)), np.zeros(0, bool),
            np.tile([1e3, 0.0, 0.0, 0.0], (cfg.obstacle_slots, 1)))
    rad = compat.row_radii(compat.radii(cfg, 4))
    free = lp.solve(*args)
    lp.reset()
    held = lp.solve(*args, (np.repeat(here, 4, axis=0), rad))
    p_free, p_held = dq.translation(free["x"][0]), dq.translation(held["x"][0])
    assert free["compat_slack"] < 1e-6 and held["compat_slack"] < 1e-6
    assert np.abs(p_free[4] - here[0]).max() > 1.0
    off = np.abs(p_held[1:5] - here).max(axis=1)
    assert np.all(off <= rad + 1e-6), off
    assert np.abs(p_held[8] - here[0]).max() > 3 * rad[-1]


def test_the_filter_keeps_the_velocity_bounds_unless_separation_needs_otherwise():
    f = SeparationFilter(1, 1.0, np.array([5.0, 5.0, 3.0]), 2.5, 30.0, 0.2, hold=1.0)
    p = np.zeros((1, 3))
    sphere = np.array([[3.0, 0.0, 0.0, 1.0]])  # 2 m ahead along x
    box = (np.array([[0.5, -0.5, -0.5]]), np.array([[1.5, 0.5, 0.5]]))
    # at 1 m/s towards it the barrier holds: the bounds are kept
    v = f(p, np.array([[1.0, 0.0, 0.0]]), None, sphere, box=box)
    assert np.all(v >= box[0] - 1e-9) and np.all(v <= box[1] + 1e-9) and f.box_dropped == 0
    # the bounds ask >= 0.5 m/s towards it; the barrier allows less at 1.2 m: separation wins
    close = np.array([[1.8, 0.0, 0.0]])
    v = f(close, np.array([[1.0, 0.0, 0.0]]), None, sphere, box=box)
    assert f.box_dropped == 1
    assert v[0, 0] < 0.5
    unboxed = f(close, np.array([[1.0, 0.0, 0.0]]), None, sphere)
    np.testing.assert_allclose(v, unboxed, atol=1e-9)


def test_a_heard_vehicles_sphere_grows_by_the_bound_a_hold_plan_by_the_flight():
    cfg = load_mission(ROOT / "missions" / "dynamic_circle.yaml").mpc_config(mode="distributed")
    sim = SimSwarm(cfg, np.zeros((2, 2)), np.ones(2), np.array([[0.0, 0.0, 5.0], [5.0, 0.0, 5.0]]),
                   dq.from_position_yaw(np.array([[0.0, 0.0, 5.0], [5.0, 0.0, 5.0]]), np.zeros(2)))
    a = sim.agents[0]
    W = cfg.horizon + 1
    pos = np.tile([5.0, 0.0, 5.0], (W, 1))
    plans = {2: _plan(100, pos), 3: _plan(100, pos, solved=False)}
    first = np.array([p.shifted(3)[1][0] for p in plans.values()])
    r = a._heard_spheres(plans, first, 103, np.zeros(3))[:, 3]  # 2 re-plans unseen
    step = float(np.linalg.norm(cfg.v_max)) * cfg.ts
    np.testing.assert_allclose(r, [cfg.d_min + math.sqrt(3) * 3 * cfg.compat_radius, cfg.d_min + 2 * step])


def test_in_the_faulted_circle_every_published_plan_keeps_its_rows():
    # six in-process agents, 50 ms late and 5 % lost, 30 s of the circle from its slots: no plan
    # breaks its rows (the constraint is what the neighbours' spheres count on), and the stale
    # plans used are bounded by it
    m = load_mission(ROOT / "missions" / "dynamic_circle.yaml")
    cfg = m.mpc_config(mode="distributed")
    xr, ur = m.reference(0.0, cfg.horizon, cfg.ts)
    sim = SimSwarm(cfg, m.graph.adjacency, m.graph.pinned, dq.translation(xr[:, 0]), xr[:, 0].copy(),
                   faults=ExchangeFaults(delay=0.05, loss=0.05, seed=0), ids=m.ids, compiled=False)
    for k in range(150):
        sim.xr, sim.ur = m.reference(k * cfg.ts, cfg.horizon, cfg.ts)
        st = sim.step()
        assert st.failed == 0 and st.violations == 0
    assert sum(a.stale_uses for a in sim.agents) > 50
    assert [a.compat_breaks for a in sim.agents] == [0] * 6
