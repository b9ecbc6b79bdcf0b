"""Two vehicle agents' separation filters split the pair's barrier (safety.py's share and
allowance, AgentMpc._heard_spheres): head-on the pair keeps the central filter's condition, and a
neighbour that moves the same way ahead holds the vehicle back no more than an obstacle would."""

from __future__ import annotations

import numpy as np
import pytest
from test_agent_stale_plans import HOVER, TICKS_BEFORE, _cfg, closest_approach

from commander import dq
from commander.agent.simulated import SimSwarm
from commander.netmpc.bench_tick import static_reference
from commander.netmpc.safety import hold_rate


def _hovering(cfg, start_p: np.ndarray, ticks: int = TICKS_BEFORE) -> SimSwarm:
    """Two agents that have hovered at ``start_p`` for ``ticks`` (0: each knows the other only by
    its hold plan, as every agent's first tick knows the others by their beacons)."""
    sim = SimSwarm(cfg, np.zeros((2, 2)), np.ones(2), start_p, dq.from_position_yaw(start_p, np.zeros(2)),
                   compiled=False)
    for _ in range(ticks):
        sim.step()
    return sim


@pytest.mark.parametrize("hovered", [TICKS_BEFORE, 0], ids=["after-hover", "from-hold-plans"])
@pytest.mark.parametrize("cross_offset", [0.0, 0.3])
def test_two_agents_filters_together_shrink_the_gap_no_faster_than_one_filter(cross_offset, hovered):
    # each agent's filter keeps out of the other's sphere; were each to take the whole barrier
    # rate, as against an obstacle that stays put, the pair's gap would shrink by both rates a
    # tick (0.67 h, three sweeps' circle flights then met at 0.78 and 0.90 m). Each takes half, so
    # the pair keeps the central filter's condition h' >= (1 - rate Ts) h. Also on the first tick,
    # when each knows the other by a hold plan only: both start to move at once
    cfg = _cfg()
    start_p = np.array(HOVER) + [[0.0, 0.0, 0.0], [cross_offset, 0.0, 0.0]]
    sim = _hovering(cfg, start_p, hovered)
    sim.targets = start_p + [[0.0, 4.0, 0.0], [0.0, -4.0, 0.0]]  # level: straight at each other
    sim.xr, sim.ur = static_reference(sim.targets, cfg.horizon)
    keep = 1.0 - hold_rate(cfg.barrier_rate, cfg.ts, cfg.hold_time) * cfg.ts
    worst, bound = np.inf, False
    for _ in range(25):
        h0 = closest_approach(dq.translation(sim.x), dq.translation(sim.x)) - cfg.d_min
        sim.step()
        h1 = closest_approach(dq.translation(sim.x), dq.translation(sim.x)) - cfg.d_min
        if h1 < h0 and h0 > 1e-3:
            worst = min(worst, h1 / h0)
            bound |= h1 / h0 < 0.95  # (the filters bound: the gap shrank by more than a few %)
    assert bound, "the filters never bound: the test flies no crossing"
    assert worst >= keep - 1e-6, f"the gap shrank to {worst:.3f} of itself in a tick (at least {keep:.3f})"



def moving_reference(start: np.ndarray, v: np.ndarray, t: float, ts: float,
                     horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's slot at start + v (t + k ts), k = 0..horizon, flown at v."""
    k = np.arange(horizon + 1) * ts
    p = start[:, None] + v * (t + k)[None, :, None]
    x = dq.from_position_yaw(p.reshape(-1, 3), np.zeros(p.shape[0] * p.shape[1])).reshape(*p.shape[:2], 8)
    u = np.zeros((len(start), horizon, 6))
    u[..., 3:] = v
    return x, u


def test_a_neighbour_ahead_moving_the_same_way_holds_the_vehicle_back_no_more_than_an_obstacle():
    # two slots 2 m apart along north, both flown north at 0.6 m/s: the one behind closes on the
    # one ahead at 0.6 m/s as the one ahead recedes at 0.6 m/s. Half the barrier each, as if the
    # other stood still, allows 0.41 m/s at this gap: the vehicle behind fell 0.43 m behind its
    # slot. The plans say the one ahead recedes, so the allowance gives the one behind what an
    # obstacle that stays put would allow (0.82 m/s)
    cfg = _cfg()
    start_p = np.array(HOVER)
    v = np.array([0.0, 0.6, 0.0])
    sim = _hovering(cfg, start_p)
    lag = []
    for k in range(30):
        sim.xr, sim.ur = moving_reference(start_p, v, k * cfg.ts, cfg.ts, cfg.horizon)
        sim.targets = start_p + v * k * cfg.ts
        st = sim.step()
        assert st.failed == 0 and st.violations == 0
        slots = start_p + v * (k + 1) * cfg.ts
        lag.append(float(np.linalg.norm(dq.translation(sim.x) - slots, axis=1).max()))
    assert max(lag[15:]) < 0.1, f"{max(lag[15:]):.3f} m behind its slot"
