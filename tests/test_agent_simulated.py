"""The in-process scale mode of the vehicle agents (commander/agent/simulated.py): the same
AgentMpc local problems on a simulated exchange, who hears whom from a k-d tree."""

from __future__ import annotations

import numpy as np
import pytest

from commander import dq
from commander.agent.exchange_faults import Cut, ExchangeFaults
from commander.agent.grid import grid_formation, scattered_start
from commander.agent.simulated import SimSwarm, brute_nearest_others, nearest_others, separation
from commander.bench import bench_config
from commander.netmpc import MpcConfig, NetMpc, distributed, qp
from commander.netmpc.bench_tick import static_reference


def test_the_k_d_tree_finds_the_brute_force_nearest_others():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(4)
    for n, k in ((300, 12), (7, 12), (2, 1)):
        p = rng.uniform(-40, 40, size=(n, 3))
        got = nearest_others(cKDTree(p), p, k)
        want = brute_nearest_others(p, k)
        assert got.shape == want.shape == (n, k)
        np.testing.assert_array_equal(got, want)
        assert not (got == np.arange(n)[:, None]).any()  # never itself


def test_the_grid_links_each_vehicle_to_its_grid_neighbours_only():
    adj, slots = grid_formation(12, spacing=3.0)
    assert adj.shape == (12, 12) and (adj == adj.T).all()
    deg = adj.sum(axis=1)
    assert deg.max() == 4 and deg.min() == 2
    d = np.linalg.norm(slots[:, None] - slots[None], axis=-1)
    assert np.allclose(d[adj > 0], 3.0)  # every link is one grid step
    start = dq.translation(scattered_start(slots, gap=2.0, seed=1))
    assert separation(start, 2.0)[1] == 0 and np.all(start[:, 2] == 0)
    with pytest.raises(ValueError, match="spacing"):
        grid_formation(4, spacing=0.0)


def _tight_hpipm(monkeypatch):
    # as tests/test_agent_local.py, hpipm to 1e-11; at 16 vehicles the stacked QP needs more than 60
    # iterations for it (capped at 60 the agents' states differed by 1.6e-7 m on the third tick)
    hp = dict(qp.SOLVER_OPTIONS["hpipm"])
    hp["hpipm"] = dict(hp["hpipm"], res_g_max=1e-11, res_b_max=1e-11, res_d_max=1e-11, res_m_max=1e-12,
                       iter_max=200)
    monkeypatch.setitem(qp.SOLVER_OPTIONS, "hpipm", hp)
    monkeypatch.setattr(distributed, "HPIPM_MODE", "balance")


def test_in_process_agents_give_the_distributed_backends_inputs(monkeypatch):
    # a 4 x 4 grid, each agent hearing only its graph neighbours and its 8 nearest (not all 15):
    # its separation slots are still DistributedBackend's 4 nearest non-neighbours; the states
    # after each tick agree to 1e-8 m (the inputs to 5e-8 m/s: hpipm's tolerance, 2e-9 m seen)
    _tight_hpipm(monkeypatch)
    n, H = 16, 15
    adj, slots = grid_formation(n, spacing=2.5)
    # (compat_radius 0: the agents' compatibility rows are theirs alone, not DistributedBackend's)
    cfg = MpcConfig(mode="distributed", d_min=1.0, z_min=0.0, barrier_rate=0.0, compat_radius=0.0)
    start = scattered_start(slots, spread=1.2, gap=1.5, seed=2)
    central = NetMpc(cfg, adj, np.ones(n))
    sim = SimSwarm(cfg, adj, np.ones(n), slots, start, hear=8, compiled=False)
    xr, ur = static_reference(slots, H)
    x = start.copy()
    for k in range(6):
        rc = central.tick(x, xr, ur, k * cfg.ts)
        sim.x = x.copy()
        stats = sim.step()
        assert rc.ok and stats.failed == 0
        np.testing.assert_allclose(sim.x, dq.step(x, rc.u, cfg.ts), atol=1e-8, err_msg=f"tick {k}")
        x = dq.step(x, rc.u, cfg.ts)
    assert sim.per_agent()["heard"] < n - 1


def test_the_simulated_exchange_refuses_more_than_one_sweep():
    n = 4
    with pytest.raises(ValueError, match="sweeps 2: the simulated exchange runs one sweep a tick"):
        SimSwarm(MpcConfig(mode="distributed", sweeps=2), np.ones((n, n)) - np.eye(n), np.ones(n),
                 np.zeros((n, 3)), np.tile(dq.IDENTITY, (n, 1)))


def test_per_agent_work_does_not_grow_with_the_swarm():
    # what one agent hears and solves is bounded by its degree and HEAR, at 16 as at 100 vehicles
    got = {}
    for n in (16, 100):
        adj, slots = grid_formation(n)
        cfg = bench_config(n, mode="distributed")
        sim = SimSwarm(cfg, adj, np.ones(n), slots, scattered_start(slots, seed=0), hear=8, compiled=False)
        for _ in range(2):
            sim.step()
        got[n] = sim.per_agent()
        plans = max(len(a.open().fresh(sim._now[0], before=sim.k0 + sim.k)) for a in sim.agents)
        assert plans <= 4 + 8
    assert got[16]["heard"] <= 4 + 8 and got[100]["heard"] <= 4 + 8  # (hearing everyone: 15 and 99)
    assert got[16]["slots"] == got[100]["slots"] == 4 + distributed.SEP_SLOTS


def test_a_lost_neighbour_leaves_the_coupling_in_simulated_time():
    # vehicle 1's plans are cut for every receiver from 0.4 s on: after the 1 s timeout its
    # neighbours couple without it; no wall clock is waited on
    n = 9
    adj, slots = grid_formation(n)
    cfg = bench_config(n, mode="distributed")
    faults = ExchangeFaults(delay=0.05, cut=(Cut(1, 0.4),))
    sim = SimSwarm(cfg, adj, np.ones(n), slots, scattered_start(slots, seed=0), faults=faults, compiled=False)
    for _ in range(10):
        sim.step()
    nb = [sim.ids[j] for j in np.flatnonzero(adj[0])]
    for a in sim.agents:
        if a.me in nb:
            assert 1 not in a._coupled
    assert sim.agents[2]._coupled is not None and all(a.ticks == 10 for a in sim.agents)
    assert sim.agents[1].open().latencies[0] == pytest.approx(0.05)


@pytest.mark.parametrize("n", [25])
def test_25_vehicles_form_the_grid_from_scattered_starts_without_a_violation(n):
    adj, slots = grid_formation(n)
    cfg = bench_config(n, mode="distributed")
    sim = SimSwarm(cfg, adj, np.ones(n), slots, scattered_start(slots, seed=1), compiled=False)
    worst, closest = 0, np.inf
    for _ in range(90):
        st = sim.step()
        worst = max(worst, st.violations)
        closest = min(closest, st.closest)
        assert st.failed == 0
        if st.error < 0.1:
            break
    assert sim.error < 0.1, sim.error
    assert worst == 0 and closest >= cfg.d_min, closest


def test_the_bench_fits_the_per_agent_cost_and_refuses_bad_sizes(capsys):
    import argparse

    from commander import bench as swarm_bench
    from commander.agent import bench as agent_bench

    rows = [{"n": n, "solve_median": 1e-3 * n ** 0.1} for n in (6, 50, 1000)]
    assert agent_bench.fit(rows) == pytest.approx(0.1)
    one_size = [{"n": 6, "solve_median": 2e-3}, {"n": 6, "solve_median": 4e-3}]
    assert agent_bench.fit(one_size) is None
    adj, slots = grid_formation(50)
    sets = agent_bench.hearing_sets(adj, slots, hear=8)
    assert max(len(s) for s in sets) <= 4 + 8 and all(i not in s for i, s in enumerate(sets))
    p = argparse.ArgumentParser()
    swarm_bench.add_parser(p.add_subparsers())
    args = p.parse_args(["bench", "--distributed", "--agents", "1"])
    assert swarm_bench.main(args) == 2
    assert "at least 2 agents" in capsys.readouterr().err


def test_the_bench_splits_the_local_solve_into_qp_data_conic_and_the_rest():
    from commander.agent import bench as agent_bench

    row = agent_bench.run_in_process(4, ticks=4, repeats=1)
    assert 0 < row["data_median"] < row["solve_median"] and 0 < row["qp_median"] < row["solve_median"]
    assert row["data_median"] + row["qp_median"] < row["solve_median"]  # (the rest: Python)
    text = agent_bench.table({"rows": [row], "solve_exponent": None, "tick_exponent": None,
                              "tick_cpu_exponent": None, "solve_exponent_processes": None,
                              "latency_median": None})
    assert "data ms" in text and "qp ms" in text and f"{1e3 * row['qp_median']:.3f}" in text


def _flying_chain(n: int, speed: float, horizon: int, ts: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Slots 2 m apart along -x, all flying +x at ``speed``: the reference from time ``t``."""
    p = np.zeros((n, horizon + 1, 3))
    p[..., 0] = -2.0 * np.arange(n)[:, None] + speed * (t + ts * np.arange(horizon + 1))[None]
    p[..., 2] = 5.0
    xr = dq.from_position_yaw(p.reshape(-1, 3), np.zeros(n * (horizon + 1))).reshape(n, horizon + 1, 8)
    ur = np.zeros((n, horizon, 6))
    ur[..., 3] = speed
    return xr, ur


def test_a_flying_chain_gives_the_agents_inputs_in_the_distributed_backend(monkeypatch):
    # only the leader pinned and the reference moving: a neighbour's shifted plan repeats its last
    # error (the agents' Plan.shifted), not its last pose, and a vehicle without a plan is predicted
    # at its current error. (Repeating the pose had the backend's followers stop at the horizon's
    # end: 16 cm behind the agents' after the first tick.)
    _tight_hpipm(monkeypatch)
    n, H, speed = 4, 15, 0.8
    adj = np.diag(np.ones(n - 1), 1)
    adj = adj + adj.T
    pin = np.zeros(n)
    pin[0] = 1.0
    cfg = MpcConfig(mode="distributed", d_min=1.0, z_min=0.0, barrier_rate=0.0, compat_radius=0.0)
    xr, ur = _flying_chain(n, speed, H, cfg.ts, 0.0)
    start = xr[:, 0].copy()
    central = NetMpc(cfg, adj, pin)
    sim = SimSwarm(cfg, adj, pin, dq.translation(start), start, hear=8, compiled=False)
    x = start.copy()
    for k in range(4):
        xr, ur = _flying_chain(n, speed, H, cfg.ts, k * cfg.ts)
        rc = central.tick(x, xr, ur, k * cfg.ts)
        sim.x, sim.xr, sim.ur = x.copy(), xr, ur
        stats = sim.step()
        assert rc.ok and stats.failed == 0
        np.testing.assert_allclose(sim.x, dq.step(x, rc.u, cfg.ts), atol=1e-7, err_msg=f"tick {k}")
        x = dq.step(x, rc.u, cfg.ts)
    assert np.all(rc.u[:, 3] > 0.5 * speed)  # the followers fly with the leader
