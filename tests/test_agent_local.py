"""Vehicle agents' local solves over real Zenoh: with perfect exchange, six AgentMpc in one
process (each its own session on loopback) give the inputs of the distributed backend."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from netutil import wait_until, zenoh_meshed

from commander import dq
from commander.agent.bench import free_tcp_ports
from commander.agent.local import AgentMpc
from commander.netmpc import MpcConfig, NetMpc, distributed, qp
from commander.netmpc.bench_tick import HEXAGON, ground_start, paper_graph, static_reference

TS, H = 0.2, 15


def _agents(cfg: MpcConfig, clock: list[float], ids=(1, 2, 3, 4, 5, 6), adjacency=None) -> list[AgentMpc]:
    ports = free_tcp_ports(len(ids))
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]
    adjacency = paper_graph() if adjacency is None else adjacency
    agents = []
    for i, me in enumerate(ids):
        a = AgentMpc(cfg, adjacency, np.ones(len(ids)), ids, me, "equivalence", listen=[eps[i]],
                     connect=[e for j, e in enumerate(eps) if j != i], timeout=10.0)
        a.clock = lambda: clock[0]
        agents.append(a)
    for a in agents:
        a.open()
    return agents


def _heard_all(agents: list[AgentMpc], tick: int) -> bool:
    return all(len([p for p in a._exchange.fresh(a.clock(), before=tick + 1).values() if p.tick == tick]) == 5
               for a in agents)


@pytest.mark.parametrize("sweeps", [1, 2, 3])
def test_six_agents_over_zenoh_give_the_distributed_backends_inputs(monkeypatch, sweeps):
    # barrier_rate 0: the separation filter off, so each tick's inputs are the local QPs' own.
    # hpipm to 1e-11 (60 iterations): at its flight tolerances the stacked QP's exit test is over
    # the whole swarm's complementarity, one vehicle's over its own, and the inputs differ by up
    # to 1.4e-3 m/s on the climb's first tick; at 1e-11 they agree to 1e-14
    hp = dict(qp.SOLVER_OPTIONS["hpipm"])
    hp["hpipm"] = dict(hp["hpipm"], res_g_max=1e-11, res_b_max=1e-11, res_d_max=1e-11, res_m_max=1e-12,
                       iter_max=60)
    monkeypatch.setitem(qp.SOLVER_OPTIONS, "hpipm", hp)
    monkeypatch.setattr(distributed, "HPIPM_MODE", "balance")
    # (compat_radius 0: the agents' compatibility rows are theirs alone, not DistributedBackend's)
    cfg = MpcConfig(mode="distributed", d_min=1.0, z_min=0.0, barrier_rate=0.0, compat_radius=0.0,
                    sweeps=sweeps)
    central = NetMpc(cfg, paper_graph(), np.ones(6))
    xr, ur = static_reference(HEXAGON, H)
    x = ground_start(HEXAGON, seed=3)
    base = round(time.time() / TS)
    clock = [base * TS - TS]
    agents = _agents(cfg, clock)
    pool = ThreadPoolExecutor(len(agents))  # (each agent's later sweeps wait for the others')
    try:
        assert zenoh_meshed([a._session for a in agents])
        for i, a in enumerate(agents):
            a.announce(x[i:i + 1], xr[i:i + 1], ur[i:i + 1])
            a.sweep_wait = 10.0  # (s: every sweep plan waited for, however loaded the machine)
        assert wait_until(lambda: _heard_all(agents, base - 1))
        worst = 0.0
        for k in range(12):
            clock[0] = (base + k) * TS
            rc = central.tick(x, xr, ur, k * TS)
            ra = list(pool.map(lambda i, k=k, x=x: agents[i].tick(x[i:i + 1], xr[i:i + 1], ur[i:i + 1],
                                                                 k * TS), range(len(agents))))
            assert rc.ok and all(r.ok for r in ra), [r.status for r in ra]
            u = np.vstack([r.u for r in ra])
            worst = max(worst, float(np.abs(u - rc.u).max()))
            assert np.abs(u - rc.u).max() < 1e-9, (k, np.abs(u - rc.u).max())
            x = dq.step(x, rc.u, TS)
            assert wait_until(lambda k=k: _heard_all(agents, base + k)), f"tick {k}: plans missing"
        assert np.abs(rc.u).max() > 0.5  # (a tick that moves: the climb)
        stats = agents[0].exchange_stats()
        assert len(stats["solve"]) == 12 and stats["rejected"] == 0
        assert all(a.sweep_missing == 0 for a in agents)
    finally:
        pool.shutdown()
        for a in agents:
            a.close()


def test_a_silent_neighbour_leaves_the_coupling_stays_an_obstacle_and_rejoins():
    cfg = MpcConfig(mode="distributed", d_min=1.0, z_min=0.0)
    xr, ur = static_reference(HEXAGON, H)
    x = dq.from_position_yaw(HEXAGON + np.array([0.3, -0.2, 0.0]), np.zeros(6))
    base = round(time.time() / TS)
    clock = [base * TS]
    agents = _agents(cfg, clock)
    for a in agents:
        a.timeout = a._exchange.timeout = 0.5  # (s of the fake clock: 2.5 ticks)
    one = agents[0]  # vehicle 1: graph neighbours 2, 4, 6
    try:
        assert zenoh_meshed([a._session for a in agents])

        def tick(k: int, who: list[int]) -> None:
            clock[0] = (base + k) * TS
            for i in who:
                r = agents[i].tick(x[i:i + 1], xr[i:i + 1], ur[i:i + 1], k * TS)
                assert r.ok, r.status
            assert wait_until(lambda: all(
                len([p for p in agents[i]._exchange.fresh(clock[0], before=base + k + 1).values()
                     if p.tick == base + k]) == len(who) - 1 for i in who))

        for k in range(3):
            tick(k, list(range(6)))
        assert one._coupled == (2, 4, 6)
        for k in range(3, 8):  # vehicle 6 stops
            tick(k, list(range(5)))
        assert one._coupled == (2, 4)
        spheres = one._silent_spheres(one._exchange.fresh(clock[0], before=base + 8), clock[0])
        assert spheres is not None and spheres.shape == (1, 4)
        np.testing.assert_allclose(spheres[0, :3], HEXAGON[5], atol=0.5)  # where vehicle 6 was
        assert spheres[0, 3] >= cfg.d_min
        for k in range(8, 11):  # and back
            tick(k, list(range(6)))
        assert one._coupled == (2, 4, 6)
    finally:
        for a in agents:
            a.close()


def test_a_sweep_without_its_neighbours_plans_waits_its_budget_and_still_ticks():
    # vehicle 1 runs two sweeps; the others announced their holds but send no sweep plan
    cfg = MpcConfig(mode="distributed", d_min=1.0, z_min=0.0, sweeps=2)
    xr, ur = static_reference(HEXAGON, H)
    x = dq.from_position_yaw(HEXAGON + np.array([0.3, -0.2, 0.0]), np.zeros(6))
    base = round(time.time() / TS)
    clock = [base * TS - TS]
    agents = _agents(cfg, clock)
    one = agents[0]
    one.sweep_wait = 0.4
    try:
        assert zenoh_meshed([a._session for a in agents])
        for i, a in enumerate(agents):
            a.announce(x[i:i + 1], xr[i:i + 1], ur[i:i + 1])
        assert wait_until(lambda: _heard_all(agents, base - 1))
        clock[0] = base * TS
        t0 = time.time()
        r = one.tick(x[:1], xr[:1], ur[:1], 0.0)
        took = time.time() - t0
        assert r.ok, r.status
        assert 0.35 <= took < 2.0  # its budget, not the deadline's failure
        assert one.sweep_missing == 5  # graph neighbours 2, 4, 6 and separation slots 3, 5
        assert one.solve_times[-1] < 0.3  # the local solve leaves the wait out
    finally:
        for a in agents:
            a.close()


def test_an_agent_pickles_without_its_session():
    import pickle

    cfg = MpcConfig(mode="distributed", d_min=1.0)
    a = AgentMpc(cfg, paper_graph(), np.ones(6), range(1, 7), 2, "m", listen=["tcp/127.0.0.1:1"])
    a._session = object()  # (an open session must not travel to the solver process)
    b = pickle.loads(pickle.dumps(a))
    assert b._session is None and b._exchange is None and b.me == 2 and b.nbr_ids == (1, 3, 5)
    with pytest.raises(ValueError, match="vehicle 7 is not in the mission"):
        AgentMpc(cfg, paper_graph(), np.ones(6), range(1, 7), 7, "m")


def test_aligned_due_is_a_wall_clock_multiple_of_ts():
    from commander.dispatch import aligned_due

    now = time.monotonic()
    due = aligned_due(now, TS)
    assert now <= due < now + TS + 1e-9
    wall = time.time() + (due - time.monotonic())
    assert abs(wall / TS - round(wall / TS)) < 1e-3


def test_an_agents_prepare_takes_what_the_solver_process_sends():
    """The solver process calls prepare(x_ref, u_ref, t) (a phase's structure is chosen by t): an
    agent's override refusing t failed every prepared tick with "no references prepared"."""
    import inspect

    from commander.netmpc import NetMpc

    ours, base = inspect.signature(AgentMpc.prepare), inspect.signature(NetMpc.prepare)
    assert list(ours.parameters) == list(base.parameters)


def test_a_late_solve_keeps_its_ticks_index():
    # solves that start 0.6-0.7 Ts after their multiple of Ts (telemetry waited for, the solver
    # process slow to wake) keep that multiple's tick: rounded to the nearest, the late one took
    # the next tick's index, and the neighbour dropped the next tick's plan as a repeat
    cfg = MpcConfig(mode="distributed", d_min=1.0, z_min=0.0)
    xr, ur = static_reference(HEXAGON[:2], H)
    x = ground_start(HEXAGON[:2], seed=3)
    base = round(time.time() / TS)
    clock = [base * TS - TS]
    agents = _agents(cfg, clock, ids=(1, 2), adjacency=np.array([[0.0, 1.0], [1.0, 0.0]]))
    try:
        assert zenoh_meshed([a._session for a in agents])
        for i, a in enumerate(agents):
            a.announce(x[i:i + 1], xr[i:i + 1], ur[i:i + 1])
        for k, late in enumerate([0.01, 0.6, 0.01, 0.7, 0.02, -0.1]):
            clock[0] = (base + k + late) * TS
            res = [a.tick(x[i:i + 1], xr[i:i + 1], ur[i:i + 1], k * TS) for i, a in enumerate(agents)]
            assert all(r.ok for r in res)
            assert [a._published.tick for a in agents] == [base + k] * 2, k
            assert wait_until(lambda k=k: all(
                agents[i]._exchange.fresh(clock[0], before=base + k + 1)[agents[1 - i].me].tick == base + k
                for i in range(2))), f"tick {k}: the neighbour's plan of this tick not kept"
    finally:
        for a in agents:
            a.close()
