"""Where an agent's local solve (AgentMpc._solve, LocalProblem.solve) spends its time, part by part.

    python benchmarks/local_solve_parts.py [--n 25] [--ticks 10] [--gap 0]

Flies an n-vehicle grid in process (commander/agent/simulated.py) with a clock read between the
statements of the two solves (their source, a stamp inserted before each part's first line), and
prints each part's median per solve. ``--gap`` (s): a sleep before every agent's tick, as an
agent process sleeps between its ticks (caches go cold: at n = 6 a 30 ms gap doubled the solve).
The stamps cost ~0.1 us each; the sum of the parts' medians is near the solve's median.
"""

from __future__ import annotations

import argparse
import collections
import inspect
import os
import sys
import textwrap
import time
from collections.abc import Callable

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from commander.agent import local  # noqa: E402
from commander.netmpc import distributed  # noqa: E402
from commander.netmpc.core import NetMpc  # noqa: E402

# (a line's start, the part it opens), in the order of the source
SOLVE_PARTS = [("t_solve = time", "exchange open, linearisation point"),
               ("plans = {v", "plans heard (fresh)"),
               ("key, nbrs, more", "structure"), ("lp = self.local_problem", "local problem, switch"),
               ("here = dq.translation", "plans' stages at this tick"), ("S = lp.slots", "slots"),
               ("silent = self._silent", "silent spheres"), ("obs_slots, left", "obstacle slots"),
               ("self._rows = compat", "compatibility rows"), ("sol = lp.solve", "lp.solve"),
               ("sol[\"obstacles_left\"]", "obstacles left"), ("spheres = [self._heard", "heard spheres"),
               ("self.solve_times.append", None)]
LOCAL_PARTS = [("loc, prob = self", "  e0, slot predictions"), ("t0 = time.perf_counter()", "  QP data"),
               ("t1 = time.perf_counter()", "  conic (hpipm)"), ("zs = sol", "  status, copies"),
               ("E, U, slack", "  unpacking"), ("return {\"ok\": True", None)]

times: dict[str | None, list[float]] = collections.defaultdict(list)
_last: list = [0.0, None]


def _stamp(name: str | None) -> None:
    t = time.perf_counter()
    if _last[1] is not None:
        times[_last[1]].append(t - _last[0])
    _last[0], _last[1] = t, name


def instrumented(func: Callable, parts: list[tuple[str, str | None]], namespace: dict) -> Callable:
    """``func`` recompiled from its source with ``_stamp(part)`` before each part's first line."""
    out = []
    for line in textwrap.dedent(inspect.getsource(func)).split("\n"):
        for start, name in parts:
            if line.strip().startswith(start):
                out.append(f"{line[:len(line) - len(line.lstrip())]}_stamp({name!r})")
        out.append(line)
    g = dict(namespace, _stamp=_stamp)
    exec("\n".join(out), g)
    return g[func.__name__]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=25)
    p.add_argument("--ticks", type=int, default=10)
    p.add_argument("--gap", type=float, default=0.0, help="s slept before each agent's tick")
    args = p.parse_args()
    from commander.agent.bench import bench_config
    from commander.agent.grid import grid_formation
    from commander.agent.simulated import SimSwarm
    from commander.netmpc.bench_tick import ground_start

    local.AgentMpc._solve = instrumented(local.AgentMpc._solve, SOLVE_PARTS, vars(local))
    distributed.LocalProblem.solve = instrumented(distributed.LocalProblem.solve, LOCAL_PARTS,
                                                  vars(distributed))
    tick = NetMpc.tick

    def slept(self, *a, **k):
        time.sleep(args.gap)
        return tick(self, *a, **k)

    if args.gap:
        NetMpc.tick = slept
    adj, slots = grid_formation(args.n)
    sim = SimSwarm(bench_config(args.n), adj, np.ones(args.n), slots, ground_start(slots, 0))
    for _ in range(2):  # (the first builds)
        sim.step()
    times.clear()
    for _ in range(args.ticks):
        sim.step()
    solve = np.concatenate([list(a.solve_times)[2:] for a in sim.agents]) * 1e3
    print(f"{args.n} agents in process, {args.ticks} ticks, gap {args.gap * 1e3:.0f} ms "
          f"(load average {os.getloadavg()[0]:.2f}): local solve median {np.median(solve):.3f} ms")
    total = 0.0
    for name, t in times.items():
        if name is None or name == "lp.solve":
            continue
        m = float(np.median(t)) * 1e3
        total += m
        print(f"  {name:36s} {m:.3f} ms")
    print(f"  {'sum of the medians':36s} {total:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
