"""Separation between vehicle agents when a neighbour's plan is stale: two vehicles hovering 2 m
apart whose targets cross, every agent leaving its hover on the same tick (the mission epoch), with
the plans of one tick lost. Each agent then holds the other's hover plan of two ticks before, and
without the growth of a stale plan's sphere (AgentMpc._heard_spheres) the two flew straight
through each other: 0.000 m closest approach, d_min 1 m. The same over real Zenoh sessions on
loopback."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from netutil import wait_until, zenoh_meshed

from commander import dq
from commander.agent.bench import free_tcp_ports
from commander.agent.exchange_faults import ExchangeFaults, ReceiveFaults
from commander.agent.local import AgentMpc
from commander.agent.simulated import SimSwarm
from commander.mission import load_mission
from commander.netmpc.bench_tick import static_reference

CIRCLE = Path(__file__).resolve().parents[1] / "tests" / "data" / "missions" / "circle_short.yaml"
HOVER = [[0.0, 0.0, 2.2], [0.0, 2.0, 2.2]]  # 2 m apart along north, as vehicles 1 and 3 hovered
TICKS_BEFORE = 4  # hover ticks before the epoch (plans of hovering vehicles exchanged)


def _cfg(**overrides):
    return load_mission(CIRCLE).mpc_config(mode="distributed", **overrides)


def closest_approach(p0: np.ndarray, p1: np.ndarray) -> float:
    """The closest any two vehicles come while each flies straight from ``p0`` to ``p1`` (n, 3):
    over the tick, not only at its ends (two vehicles passing through each other are 0 m apart
    at some instant, though 0.4 m either side of it)."""
    best = np.inf
    for a in range(len(p0)):
        for b in range(a + 1, len(p0)):
            d0, dd = p0[a] - p0[b], (p1[a] - p1[b]) - (p0[a] - p0[b])
            s = 0.0 if dd @ dd < 1e-12 else float(np.clip(-(d0 @ dd) / (dd @ dd), 0.0, 1.0))
            best = min(best, float(np.linalg.norm(d0 + s * dd)))
    return best


class LoseTicks(ReceiveFaults):
    """Every plan 50 ms late, and those sent at the tick indices ``lost`` never delivered (the
    simulated exchange admits a plan at its tick's stamp)."""

    def __init__(self, lost: set[int], ts: float) -> None:
        super().__init__(ExchangeFaults(delay=0.05), 0, epoch=0.0)
        self.drop, self.ts = lost, ts

    def admit(self, sender: int, now: float) -> float | None:
        if round(now / self.ts) in self.drop:
            self.received += 1
            self.lost += 1
            return None
        return super().admit(sender, now)


def fly_crossing(cross_offset: float, lost_after: tuple[int, ...], ticks: int = 25, **overrides) -> float:
    """The in-process agents (SimSwarm: AgentMpc on a simulated exchange) hover, then fly the
    crossing from the epoch; the plans sent ``lost_after`` ticks after it are lost. Returns the
    closest approach (m). ``overrides``: MpcConfig fields (compat_radius=0.0: the growth alone)."""
    cfg = _cfg(**overrides)
    start_p = np.array(HOVER) + [[0.0, 0.0, 0.0], [cross_offset, 0.0, 0.0]]
    targets = start_p + [[0.0, 4.0, 2.8], [0.0, -4.0, 2.8]]  # each to the other's far side, climbing
    sim = SimSwarm(cfg, np.zeros((2, 2)), np.ones(2), start_p, dq.from_position_yaw(start_p, np.zeros(2)),
                   compiled=False)
    for _ in range(TICKS_BEFORE):
        sim.step()
    epoch = sim.k0 + sim.k
    for a in sim.agents:
        a.open().faults = LoseTicks({epoch + d for d in lost_after}, cfg.ts)
    sim.targets = targets
    sim.xr, sim.ur = static_reference(targets, cfg.horizon)
    closest = np.inf
    for _ in range(ticks):
        p0 = dq.translation(sim.x)
        st = sim.step()
        assert st.failed == 0
        closest = min(closest, closest_approach(p0, dq.translation(sim.x)))
    assert sim.error < 0.5, sim.error  # (they got past each other to their targets)
    return closest


# Closest approach head-on (0.3 m offset) with the compatibility bound, per case: see
# docs/distributed.md, "Separation when plans are lost or late". With the growth by |v_max| Ts
# alone (compat_radius 0) two and three consecutive ticks lost from the epoch came to 0.402 m
# and 0.000 m head-on
@pytest.mark.parametrize("lost_after", [(), (0,), (1,), (2,), (0, 1), (1, 2), (0, 1, 2)],
                         ids=["none", "epoch", "epoch+1", "epoch+2", "epoch,epoch+1", "epoch+1,epoch+2",
                              "epoch..epoch+2"])
@pytest.mark.parametrize("cross_offset", [0.0, 0.3])
def test_crossing_at_the_epoch_with_a_lost_plan_keeps_d_min(cross_offset, lost_after):
    closest = fly_crossing(cross_offset, lost_after)
    assert closest >= 1.0, f"closest approach {closest:.3f} m, d_min 1.0 m"


def test_a_published_plan_starts_where_the_filtered_command_takes_the_vehicle():
    # head-on at the epoch the filter cuts each vehicle's 4 m/s to under 1 m/s: the plan each
    # publishes must put it there, not where the QP's input would have (0.65 m further on); a
    # sphere there lay behind the other vehicle, which then flew through it
    cfg = _cfg()
    start_p = np.array(HOVER)
    sim = SimSwarm(cfg, np.zeros((2, 2)), np.ones(2), start_p, dq.from_position_yaw(start_p, np.zeros(2)),
                   compiled=False)
    for _ in range(TICKS_BEFORE):
        sim.step()
    sim.targets = start_p[::-1].copy()
    sim.xr, sim.ur = static_reference(sim.targets, cfg.horizon)
    for _ in range(2):
        sim.step()
        for i in range(2):
            plan = sim.medium.outbox[i].plans[-1]
            np.testing.assert_allclose(plan.positions[1], dq.translation(sim.x[i]), atol=1e-9)


class DropNth(ReceiveFaults):
    """The fault layer on a real PlanExchange: the ``nth`` plan (1-based) from every sender lost,
    every other one delivered when it arrives (the test's clock is simulated; its ticks wait for
    the plans)."""

    def __init__(self, nth: int) -> None:
        super().__init__(ExchangeFaults(delay=0.05), 0, epoch=0.0)
        self.nth, self.seen = nth, {}

    def admit(self, sender: int, now: float) -> float | None:
        self.received += 1
        self.seen[sender] = self.seen.get(sender, 0) + 1
        if self.seen[sender] == self.nth:
            self.lost += 1
            return None
        return now


def test_over_zenoh_a_lost_epoch_plan_keeps_d_min():
    # two AgentMpc, each its own Zenoh session on loopback, on a clock stepped tick by tick; the
    # epoch tick's plans (each sender's announce, TICKS_BEFORE hover plans, then the epoch's) lost
    cfg = _cfg()
    ts, ids = cfg.ts, (1, 3)
    ports = free_tcp_ports(2)
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]
    base = round(time.time() / ts)
    clock = [base * ts - ts]
    agents = []
    for i, me in enumerate(ids):
        a = AgentMpc(cfg, np.zeros((2, 2)), np.ones(2), ids, me, "stale-plans", listen=[eps[i]],
                     connect=[eps[1 - i]], timeout=1.0)
        a.clock = lambda: clock[0]
        agents.append(a)
    start_p = np.array(HOVER)
    targets = start_p + [[0.0, 4.0, 2.8], [0.0, -4.0, 2.8]]
    x = dq.from_position_yaw(start_p, np.zeros(2))
    hold_r = static_reference(start_p, cfg.horizon)
    go_r = static_reference(targets, cfg.horizon)
    try:
        for a in agents:
            a.open().faults = DropNth(1 + TICKS_BEFORE + 1)
        assert zenoh_meshed([a._session for a in agents])
        for i, a in enumerate(agents):
            a.announce(x[i:i + 1], hold_r[0][i:i + 1], hold_r[1][i:i + 1])

        def heard(tick: int) -> bool:
            return all(any(p.tick == tick for p in a._exchange.fresh(clock[0], before=tick + 1).values())
                       for a in agents)

        assert wait_until(lambda: heard(base - 1))
        closest = np.inf
        for k in range(TICKS_BEFORE + 20):
            clock[0] = (base + k) * ts
            xr, ur = hold_r if k < TICKS_BEFORE else go_r
            res = [a.tick(x[i:i + 1], xr[i:i + 1], ur[i:i + 1], k * ts) for i, a in enumerate(agents)]
            assert all(r.ok for r in res), [r.status for r in res]
            p0 = dq.translation(x)
            x = dq.step(x, np.vstack([r.u for r in res]), ts)
            closest = min(closest, closest_approach(p0, dq.translation(x)))
            if k != TICKS_BEFORE:  # (the epoch tick's plans are the lost ones)
                assert wait_until(lambda k=k: heard(base + k)), f"tick {k}: plans missing"
            else:
                time.sleep(0.2)
        assert all(a._exchange.faults.lost == 1 for a in agents)
        assert np.max(np.linalg.norm(dq.translation(x) - targets, axis=1)) < 0.5
        assert closest >= cfg.d_min, f"closest approach {closest:.3f} m, d_min {cfg.d_min} m"
    finally:
        for a in agents:
            a.close()
