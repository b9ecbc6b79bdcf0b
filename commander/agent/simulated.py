"""Vehicle agents in one process on simulated time: the scale study of the distributed Net-MPC.

The same ``AgentMpc`` (its local problem from distributed.LocalProblem, built by the same
``build_linear_problem``) as a ``swarm agent`` process runs, one per vehicle, but its plan
exchange is a simulated medium instead of Zenoh, so that 100 or 1000 vehicles fit on one core:

- **Time is simulated.** Every agent's clock is the simulation's (tick k at k Ts); nothing waits
  on the wall clock. A plan is sent at its tick's stamp and delivered at the time the exchange's
  faults give it (``ExchangeFaults``: delay, jitter, loss, cut windows; the same semantics as
  the real agents' Zenoh receive side, commander/agent/exchange_faults.py).
- **Who hears whom is local.** An agent hears its graph neighbours and the ``hear`` vehicles
  nearest to it, found in a k-d tree (scipy.spatial.cKDTree) built once per tick over the true
  positions: a subscription by area, as a field swarm would key its plans by region. So each
  agent's work is bounded by its degree and ``hear``, not by n. With ``hear`` >= n - 1 every
  agent hears everyone, as over the real exchange.
- **Vehicles fly the paper's kinematics** (the exact DQ step of their twist over Ts), as
  ``swarm bench``'s closed loop does.

A vehicle that leaves an agent's hearing set is forgotten by it (it is not silent, it is far);
one inside it whose plans are lost or late is silent as over Zenoh: it leaves the coupling after
the timeout and stays a growing sphere (AgentMpc's rule).
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from commander import dq
from commander.netmpc import MpcConfig
from commander.netmpc.distributed import LocalKey, LocalSolver

from .exchange import Plan
from .exchange_faults import ExchangeFaults, ReceiveFaults
from .local import AgentMpc

log = logging.getLogger(__name__)

HEAR = 12  # vehicles nearest to an agent that it hears besides its graph neighbours
_KEEP_TICKS = 12  # plans kept per sender: enough for any delay below the timeout at Ts = 0.2 s


class Admit(Protocol):
    """A receiver's fault model: when a message sent at ``now`` by ``sender`` is delivered, or
    None when it is lost (exchange_faults.ReceiveFaults)."""

    def admit(self, sender: int, now: float) -> float | None: ...


def nearest_others(tree: cKDTree, positions: np.ndarray, k: int) -> np.ndarray:
    """(n, k) for each vehicle the indices of the ``k`` others nearest to it (nearest first;
    -1 past the swarm), from the k-d tree ``tree`` over ``positions``: O(n k log n) in all."""
    n = positions.shape[0]
    kk = min(k + 1, n)
    _, idx = tree.query(positions, k=kk)
    idx = np.asarray(idx).reshape(n, kk)
    out = np.full((n, k), -1, int)
    for i in range(n):
        row = idx[i][idx[i] != i][:k]  # (self is among its own nearest; ties may put it second)
        out[i, :row.size] = row
    return out


def brute_nearest_others(positions: np.ndarray, k: int) -> np.ndarray:
    """nearest_others by sorting all distances (O(n^2)): the reference the tests compare with."""
    n = positions.shape[0]
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    d[np.arange(n), np.arange(n)] = np.inf
    out = np.full((n, k), -1, int)
    order = np.argsort(d, axis=1, kind="stable")[:, :min(k, n - 1)]
    out[:, :order.shape[1]] = order
    return out


@dataclass
class _Outbox:
    plans: collections.deque[Plan] = field(default_factory=lambda: collections.deque(maxlen=_KEEP_TICKS))


class SimMedium:
    """The simulated network: every vehicle's recent plans, and per receiver which vehicles it
    hears (graph neighbours and the nearest, ``update``) and when each plan reaches it."""

    def __init__(self, ids: Sequence[int], neighbours: Sequence[Sequence[int]], hear: int = HEAR,
                 faults: Callable[[int], Admit] | None = None) -> None:
        """``neighbours``: per vehicle (index) its graph neighbours' indices; ``faults(me)``: the
        receive-side fault model of vehicle ``me`` (None: every plan delivered when sent)."""
        self.ids = tuple(int(v) for v in ids)
        self.index = {v: i for i, v in enumerate(self.ids)}
        self.neighbours = [np.asarray(nb, int) for nb in neighbours]
        self.hear = hear
        self.outbox = [_Outbox() for _ in self.ids]
        self.receive = [None if faults is None else faults(v) for v in self.ids]
        self.hearing: list[np.ndarray] = [nb for nb in self.neighbours]
        self.lookups = 0  # nearest-vehicle queries so far (one tree per update)

    def update(self, positions: np.ndarray) -> None:
        """Who hears whom from the true ``positions`` (n, 3): one k-d tree for the whole swarm."""
        n = positions.shape[0]
        if self.hear >= n - 1:
            every = np.arange(n)
            self.hearing = [every[every != i] for i in range(n)]
            return
        near = nearest_others(cKDTree(positions), positions, self.hear)
        self.lookups += 1
        self.hearing = [np.union1d(self.neighbours[i], near[i][near[i] >= 0]) for i in range(n)]

    def send(self, plan: Plan) -> None:
        self.outbox[self.index[plan.vehicle]].plans.append(plan)


class SimExchange:
    """One agent's side of the medium, with PlanExchange's interface (publish, fresh and the
    numbers): what it hears is the freshest delivered plan of each vehicle in its hearing set."""

    def __init__(self, medium: SimMedium, me: int, timeout: float) -> None:
        self.medium, self.me, self.timeout = medium, me, timeout
        self.k = medium.index[me]
        self.faults = medium.receive[self.k]  # (PlanExchange's: the fault layer on what it receives)
        self._arrival: dict[tuple[int, int], float | None] = {}  # (sender, tick): delivery time
        self._silent: set[int] = set()
        self.rejected = 0
        self.latencies: collections.deque[float] = collections.deque(maxlen=2000)
        self.skews: collections.deque[float] = collections.deque(maxlen=2000)

    def publish(self, plan: Plan) -> None:
        """Send ``plan`` at its tick's stamp (simulated time: no solve time elapses)."""
        self.medium.send(Plan(plan.vehicle, plan.tick, plan.stamp, plan.stamp, plan.state, plan.errors,
                              plan.positions, plan.solved))

    def hearing(self) -> tuple[int, ...]:
        """The ids of the vehicles this agent hears now (graph neighbours and the nearest)."""
        ids = self.medium.ids
        return tuple(ids[j] for j in self.medium.hearing[self.k])

    def _delivered(self, plan: Plan, now: float) -> bool:
        key = (plan.vehicle, plan.tick)
        if key not in self._arrival:
            rx = self.faults
            at = plan.sent if rx is None else rx.admit(plan.vehicle, plan.sent)
            self._arrival[key] = at
            if at is not None:
                self.latencies.append(at - plan.sent)
        at = self._arrival[key]
        return at is not None and at <= now

    def fresh(self, now: float | None = None, before: int | None = None) -> dict[int, Plan]:
        """The freshest delivered plan (of a tick before ``before``) of each vehicle heard within
        ``timeout`` of ``now``, as PlanExchange.fresh."""
        if now is None:
            raise ValueError("a simulated exchange needs the simulated time")
        out: dict[int, Plan] = {}
        med = self.medium
        for j in med.hearing[self.k]:
            for plan in reversed(med.outbox[j].plans):
                if (before is None or plan.tick < before) and self._delivered(plan, now):
                    if now - plan.stamp <= self.timeout:
                        out[plan.vehicle] = plan
                    break
        if len(self._arrival) > 64 * (len(out) + 1):  # (forget the delivery times of old ticks)
            oldest = min((p.tick for p in out.values()), default=0) - _KEEP_TICKS
            self._arrival = {k: v for k, v in self._arrival.items() if k[1] >= oldest}
        return out

    def close(self) -> None:
        pass


class SimAgent(AgentMpc):
    """AgentMpc on a simulated exchange (no Zenoh session): its tick, local problem, staleness and
    separation filter are AgentMpc's. ``solvers``: a LocalSolver cache shared by all agents of a
    process (the same structure is built once, not once per agent)."""

    def __init__(self, config: MpcConfig, adjacency: np.ndarray, pinned: np.ndarray, ids: Sequence[int],
                 me: int, medium: SimMedium, clock: Callable[[], float],
                 solvers: dict[LocalKey, LocalSolver], timeout: float = 1.0, compiled: bool = False) -> None:
        super().__init__(config, adjacency, pinned, ids, me, "simulated", timeout=timeout)
        self.medium = medium
        self.clock = clock
        self._lsolvers = solvers
        self.compiled_data = compiled

    def open(self) -> SimExchange:  # type: ignore[override]
        if self._exchange is None:
            self._exchange = SimExchange(self.medium, self.me, self.timeout)  # type: ignore[assignment]
        return self._exchange  # type: ignore[return-value]

    def close(self) -> None:
        self._exchange = None

    def _silent_spheres(self, plans: dict[int, Plan], now: float) -> np.ndarray | None:
        """AgentMpc's, over the vehicles this agent hears: one no longer among them is far away,
        not silent, and is forgotten."""
        ex = self.open()
        near = set(ex.hearing())
        for v in [v for v in self._last_heard if v not in near]:
            del self._last_heard[v]
        return super()._silent_spheres(plans, now)





@dataclass
class TickStats:
    """One simulated tick of the whole swarm."""

    t: float  # s, simulated time after the tick
    error: float  # m, the largest vehicle's distance from its slot
    closest: float  # m, the closest pair (true positions, after the step)
    violations: int  # pairs closer than d_min (after the step)
    solve_median: float  # s, the agents' median local solve this tick (wall clock, as measured)
    tick_median: float  # s, the agents' median whole tick (AgentMpc.tick: solve, filter, clamp)
    failed: int  # agents whose tick was not ok


class SimSwarm:
    """n SimAgents flying ``targets`` from ``start`` on the paper's kinematics, in one process."""

    def __init__(self, cfg: MpcConfig, adjacency: np.ndarray, pinned: np.ndarray, targets: np.ndarray,
                 start: np.ndarray, *, hear: int = HEAR, faults: ExchangeFaults | None = None,
                 ids: Sequence[int] | None = None, timeout: float = 1.0, compiled: bool = False) -> None:
        """``start`` (n, 8) poses; ``faults``: every agent's receive side (cut windows from the
        first tick); ``compiled``: the agents' QP data by the compiled kernels (LocalData)."""
        from commander.netmpc.bench_tick import static_reference

        if cfg.sweeps > 1:
            raise ValueError(f"controller.sweeps {cfg.sweeps}: the simulated exchange runs one sweep a tick "
                             "(its agents tick one after another, so none could wait for another's sweep)")
        n = targets.shape[0]
        adjacency = np.asarray(adjacency, float)
        if adjacency.shape != (n, n) or start.shape != (n, 8):
            raise ValueError(f"adjacency {adjacency.shape}, start {start.shape} for {n} targets")
        self.cfg, self.n, self.targets = cfg, n, np.asarray(targets, float)
        self.ids = tuple(range(1, n + 1)) if ids is None else tuple(int(v) for v in ids)
        nbrs = [np.flatnonzero(adjacency[i]) for i in range(n)]
        self.k0 = 1000  # (tick indices as a wall clock's would be: positive, away from 0)
        epoch = self.k0 * cfg.ts
        self.faults = faults if faults is not None and faults.active else None
        rx = None if self.faults is None else (lambda me: ReceiveFaults(faults, me, epoch=epoch))
        self.medium = SimMedium(self.ids, nbrs, hear, rx)
        self.solvers: dict[LocalKey, LocalSolver] = {}
        self._now = [(self.k0 - 1) * cfg.ts]

        def clock() -> float:
            return self._now[0]

        self.agents = [SimAgent(cfg, adjacency, np.asarray(pinned, float), self.ids, v, self.medium, clock,
                                self.solvers, timeout, compiled) for v in self.ids]
        self.xr, self.ur = static_reference(self.targets, cfg.horizon)
        self.x = np.array(start, float)
        self.k = 0
        self.last_ticks = self.last_cpu = np.zeros(n)
        self.medium.update(dq.translation(self.x))
        for i, a in enumerate(self.agents):  # holds at the start: the first ticks couple to them
            a.announce(self.x[i:i + 1], self.xr[i:i + 1], self.ur[i:i + 1])

    def step(self) -> TickStats:
        """One tick: who hears whom from the true positions, every agent's tick at the same
        simulated instant (Jacobi: each uses the others' plans of earlier ticks), then the step."""
        cfg, n = self.cfg, self.n
        self._now[0] = (self.k0 + self.k) * cfg.ts
        self.medium.update(dq.translation(self.x))
        u = np.zeros((n, 6))
        solve, whole, failed = np.empty(n), np.empty(n), 0
        cpu = np.empty(n)
        for i, a in enumerate(self.agents):
            c0 = time.thread_time()
            res = a.tick(self.x[i:i + 1], self.xr[i:i + 1], self.ur[i:i + 1], self.k * cfg.ts)
            cpu[i] = time.thread_time() - c0
            u[i] = res.u[0]
            solve[i] = a.solve_times[-1] if a.solve_times else np.nan
            whole[i] = res.solve_time
            failed += not res.ok
        self.last_ticks = whole  # (s, each agent's AgentMpc.tick this step: wall clock ...)
        self.last_cpu = cpu  # (... and this thread's CPU time: what a loaded machine does not inflate)
        self.x = dq.step(self.x, u, cfg.ts)
        self.k += 1
        closest, violations = separation(dq.translation(self.x), cfg.d_min or 0.0)
        return TickStats(self.k * cfg.ts, self.error, closest, violations, float(np.nanmedian(solve)),
                         float(np.median(whole)), failed)

    @property
    def error(self) -> float:
        return float(np.max(np.linalg.norm(dq.translation(self.x) - self.targets, axis=1)))

    def per_agent(self) -> dict[str, int]:
        """The largest per-agent structure: vehicles heard, local problem slots (graph neighbours
        and separation slots): bounded by the degree and ``hear``, whatever n."""
        heard = max(len(a.open().hearing()) for a in self.agents)
        slots = max((lp.slots for a in self.agents for lp in a._lproblems.values()), default=0)
        return {"heard": heard, "slots": slots, "structures": len(self.solvers)}


def separation(p: np.ndarray, d_min: float) -> tuple[float, int]:
    """(closest pair distance, pairs closer than ``d_min``) of positions ``p`` (k-d tree)."""
    if p.shape[0] < 2:
        return float("inf"), 0
    tree = cKDTree(p)
    d, _ = tree.query(p, k=2)
    pairs = len(tree.query_pairs(d_min)) if d_min > 0 else 0
    return float(d[:, 1].min()), pairs

__all__ = ["HEAR", "SimAgent", "SimExchange", "SimMedium", "SimSwarm", "TickStats", "brute_nearest_others",
           "nearest_others", "separation"]
