"""The price in tracking of the agents' grown spheres for stale plans (AgentMpc._heard_spheres):
six in-process agents (SimSwarm: AgentMpc on a simulated exchange, the paper's kinematics) fly a
mission's moving formation from its slots, every agent's received plans late and some lost, and
print the RMS distance from the slots, the closest pair, the stale plans used and the plans that
broke their compatibility rows.

    .venv/bin/python benchmarks/stale_plan_spheres.py [--mission missions/dynamic_circle.yaml]
        [--seconds 60] [--delay 0.05] [--loss 0.05] [--seed 0] [--bound compat|growth|none]

``--bound``: how a stale plan's sphere grows. ``compat`` (the agents' rule): the compatibility
bound, each plan kept near the one before (commander/agent/compat.py); ``growth``: the rows off
(compat_radius 0), |v_max| Ts per re-plan not seen; ``none``: every heard vehicle's sphere
d_min, however old its plan, to compare. The kinematics are exact, so a perfect exchange tracks
to 0 m.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from commander import dq
from commander.agent import local
from commander.agent.exchange_faults import ExchangeFaults
from commander.agent.simulated import SimSwarm
from commander.mission import load_mission

SETTLE = 25  # ticks left out of the RMS (the first plans)


def _no_growth(self: local.AgentMpc, plans: dict, pred: dict, tick: int) -> np.ndarray:
    d_min = float(self.cfg.d_min or 0.0)
    return np.array([[*pred[v][1][0], d_min] for v in plans])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mission", default="missions/dynamic_circle.yaml")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--delay", type=float, default=0.05)
    p.add_argument("--loss", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bound", choices=("compat", "growth", "none"), default="compat")
    a = p.parse_args()
    if a.bound == "none":
        local.AgentMpc._heard_spheres = _no_growth  # type: ignore[method-assign]
    m = load_mission(a.mission)
    cfg = m.mpc_config(mode="distributed", **({} if a.bound == "compat" else {"compat_radius": 0.0}))
    xr, ur = m.reference(0.0, cfg.horizon, cfg.ts)
    faults = ExchangeFaults(delay=a.delay, loss=a.loss, seed=a.seed)
    sim = SimSwarm(cfg, m.graph.adjacency, m.graph.pinned, dq.translation(xr[:, 0]), xr[:, 0].copy(),
                   faults=faults, ids=m.ids, compiled=False)
    t0, errors, closest = time.time(), [], np.inf
    for k in range(int(round(a.seconds / cfg.ts))):
        sim.xr, sim.ur = m.reference(k * cfg.ts, cfg.horizon, cfg.ts)
        st = sim.step()
        slots = dq.translation(m.reference((k + 1) * cfg.ts, cfg.horizon, cfg.ts)[0][:, 0])
        errors.append(np.linalg.norm(dq.translation(sim.x) - slots, axis=1))
        closest = min(closest, st.closest)
    e = np.array(errors)[SETTLE:]
    rms, stale = float(np.sqrt((e ** 2).mean())), sum(x.stale_uses for x in sim.agents)
    breaks = sum(x.compat_breaks for x in sim.agents)
    print(f"{m.name} (bound {a.bound}): delay {a.delay:g} s, loss {a.loss:g}, "
          f"seed {a.seed}, {a.seconds:g} s: RMS from the slots {rms:.4f} m, max {e.max():.3f} m, "
          f"closest pair {closest:.3f} m (d_min {cfg.d_min}), stale plans used {stale}, "
          f"compatibility breaks {breaks}, wall {time.time() - t0:.0f} s")

if __name__ == "__main__":
    main()
