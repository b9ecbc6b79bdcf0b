"""The agents' scenario of tests/test_agent_reference.py: a 3 x 3 grid flown in process from the
ground with the compatibility rows on, once with every plan delivered and once with lost plans
and a vehicle cut off (stale plans' grown spheres, a silent vehicle's sphere, a changed structure).

    python tests/agent_reference.py tests/data/agent_inputs_reference.npz

writes every tick's states and commands of both runs: the reference the test compares with.
"""

from __future__ import annotations

import sys

import numpy as np

from commander.agent.bench import bench_config
from commander.agent.exchange_faults import Cut, ExchangeFaults
from commander.agent.grid import grid_formation
from commander.agent.simulated import SimSwarm
from commander.netmpc.bench_tick import ground_start

N = 9
TICKS = 12
FAULTS = {"delivered": None,
          "faulted": ExchangeFaults(loss=0.3, cut=(Cut(5, 0.6, 1.8),), seed=3)}


def fly(faults: ExchangeFaults | None) -> np.ndarray:
    """(TICKS, N, 8): the states after each tick (the exact step of the commands flown: equal
    states, equal commands)."""
    adj, slots = grid_formation(N)
    sim = SimSwarm(bench_config(N), adj, np.ones(N), slots, ground_start(slots, 0), faults=faults)
    xs = []
    for _ in range(TICKS):
        sim.step()
        xs.append(sim.x.copy())
    return np.array(xs)


def main(path: str) -> int:
    np.savez_compressed(path, **{name: fly(faults) for name, faults in FAULTS.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
