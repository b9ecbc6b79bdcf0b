"""One vehicle's Net-MPC in its own process: its local RTI QP from its own state and the plans
its neighbours publish over Zenoh (DESIGN section 8).

``AgentMpc`` is a NetMpc of one vehicle (the same tick, staleness, clamp, separation filter and
plan bookkeeping as a swarm's) whose solve is the distributed backend's local problem
(distributed.LocalProblem: the same LocalSolver, built by the same ``build_linear_problem``),
fed with what the exchange holds instead of the whole swarm's state:

- the graph neighbours heard within the timeout couple its formation term and range rows, the
  nearest other vehicles heard fill its separation slots, each from its freshest plan of an
  earlier tick, shifted to this tick (Jacobi: what a neighbour decided this same tick is not
  used, so the agents' answers do not depend on who ticked first). With ``controller.sweeps``
  S > 1 the tick runs S Jacobi sweeps, as DistributedBackend's: after each but the last the
  agent publishes its provisional plan and solves again with the slots' provisional plans of
  the same sweep, each waited for until ``sweep_wait`` after the tick's solve began;
- the local problem's structure is DistributedBackend's for the set of vehicles heard: a
  neighbour that goes silent leaves the coupling (its slot is gone, the orphan rule pins a
  vehicle cut off from every pinned one to its own reference), and is coupled again when heard;
- each new plan keeps its first stages near the plan it published the tick before (the
  compatibility constraint, compat.py: soft rows in the local QP, velocity bounds in the filter);
- every heard vehicle's predicted position is a sphere for its separation filter: d_min, grown
  by the compatibility bound for its re-plans not heard (a lost or late plan): sqrt(3) delta
  u (u + 1) / 2 for u unseen (|v_max| Ts per re-plan with the constraint off);
- after each tick it publishes its own plan as flown (from where the filter's command takes the
  vehicle; a hold from its measured state when the solve failed), stamped with the tick index
  of the common clock (exchange.tick_index).

The Zenoh session is opened in the process that ticks (a spawned solver process: the object is
pickled without it).
"""

from __future__ import annotations

import collections
import dataclasses
import faulthandler
import json
import logging
import multiprocessing
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from commander import dq
from commander.netmpc import MpcConfig, NetMpc
from commander.netmpc.core import _reachable, canonical_references
from commander.netmpc.distributed import SEP_SLOTS, LocalKey, LocalProblem, LocalSolver
from commander.netmpc.problem import obstacle_slots
from commander.netmpc.response import TickResponse
from commander.netmpc.safety import with_share
from commander.supervision import (
    _OBSTACLE_BRAKE,
    _OBSTACLE_DRIFT,
    _OBSTACLE_DRIFT_MAX,
    _OBSTACLE_GROWTH_MAX,
    PX4_OFFBOARD_LOSS,
)

from . import compat
from .exchange import Plan, PlanExchange, tick_index, zenoh_config
from .fault_wiring import counts as fault_counts
from .fault_wiring import receive_faults

log = logging.getLogger(__name__)
CLOSE_TIMEOUT = 2.0  # s a solver process's Zenoh session may take to close before the process exits anyway
STATS_KEPT = 3000  # recent solve times kept for the numbers (10 min at Ts = 0.2 s)
STATS_EVERY = 5  # ticks between agent.json rewrites (one in five is logged too)
STRUCTURES_KEPT = 256  # sets heard whose local structure is remembered (_structure)
SWEEP_WAIT = 0.3  # of Ts: how long after a tick's solve begins its later sweeps wait for plans (sweep_wait)
RECIPROCAL = 0.5  # the barrier rate's share of a heard vehicle's sphere: it runs the same filter


def planned_velocity(plan: Plan | None, tick: int, ts: float) -> np.ndarray | None:
    """(3,) m/s: the velocity ``plan`` (solved, of the tick before ``tick``) flies from ``tick``
    to the next; None for any other plan."""
    if plan is None or not plan.solved or tick - plan.tick != 1 or plan.stages < 3:
        return None
    return (plan.positions[2] - plan.positions[1]) / ts


class AgentMpc(NetMpc):
    """The Net-MPC of vehicle ``me`` of a swarm (``ids``, ``adjacency``, ``pinned``: the whole
    mission's), exchanging plans on ``mission``'s Zenoh keys. ``listen``/``connect``: Zenoh
    endpoints, or ``zenoh_file`` a JSON5 Zenoh config; ``timeout`` (s): a vehicle silent longer
    leaves the coupling."""

    # the local QP data by the compiled kernel (local_data.py): off in flight, where a key met
    # for the first time would start a minute of compiling beside the ticks
    compiled_data = False

    def __init__(self, config: MpcConfig, adjacency: np.ndarray, pinned: np.ndarray, ids: Sequence[int],
                 me: int, mission: str, *, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 zenoh_file: str | None = None, timeout: float = 1.0, faults: Any = None) -> None:
        ids = tuple(int(i) for i in ids)
        if me not in ids:
            raise ValueError(f"vehicle {me} is not in the mission (vehicles {list(ids)})")
        adjacency = np.asarray(adjacency, float)
        pinned = np.asarray(pinned, float).ravel()
        k = ids.index(me)
        super().__init__(config, np.zeros((1, 1)), pinned[k:k + 1], ids=(me,))
        self.me, self.mission_name, self.timeout = me, mission, timeout
        self.swarm_ids, self.swarm_adj, self.swarm_pin, self.k = ids, adjacency, pinned, k
        self.nbr_ids = tuple(ids[j] for j in np.flatnonzero(adjacency[k]))
        self._zenoh = (tuple(listen), tuple(connect), zenoh_file)
        self.faults = faults  # ExchangeFaults on the plans it receives (commander.agent.fault_wiring)
        self._fault_layer: Any = None
        self.clock: Callable[[], float] = time.time  # the common clock (wall time: NTP/PTP/GPS in the field)
        self._session: Any = None
        self._exchange: PlanExchange | None = None
        self._lsolvers: dict[LocalKey, LocalSolver] = {}
        self._lproblems: dict[LocalKey, LocalProblem] = {}
        self._spheres: np.ndarray | None = None
        self._coupled: tuple[int, ...] | None = None
        self._local_keys: dict[tuple[int, ...], tuple[LocalKey, tuple[int, ...], list[str]]] = {}
        self._radius_memo: dict[tuple[int, bool], float] = {}
        # s, the recent local solves (linearisation, assembly, QP); its length counts the ticks
        self.solve_times: collections.deque[float] = collections.deque(maxlen=STATS_KEPT)
        # s, of each of them the QP data and the conic (LocalProblem.times): the rest is Python
        self.solve_split: collections.deque[tuple[float, float]] = collections.deque(maxlen=STATS_KEPT)
        self.ticks = 0
        self.stale_uses = 0  # heard vehicles whose freshest plan was 2 ticks old or more, summed over ticks
        self.stats_path: str | None = None  # agent.json: the exchange's numbers (_report)
        self._outgoing: Plan | None = None  # this tick's plan, published after the filter (_result)
        self._last_heard: dict[int, Plan] = {}  # each vehicle's last plan ever heard (silent ones: obstacles)
        speed = float(np.linalg.norm(config.v_max))
        self._reach = (config.d_min or 0.0) + 2.0 * speed * config.ts * config.horizon
        # the compatibility constraint (compat.py): stages under it, their radii, the plan last
        # published, this tick's rows and the filter's bounds from them
        self.compat_stages = compat.compat_stages(config, timeout)
        self._radii = compat.radii(config, self.compat_stages)
        self._row_radii = compat.row_radii(self._radii)  # (the QP's rows, LINEAR_MARGIN inside)
        self._published: Plan | None = None
        self._rows: np.ndarray | None = None
        self._box: tuple[np.ndarray, np.ndarray] | None = None
        # s after a tick's solve begins that the sweeps after the first wait for the neighbours' plans
        # (controller.sweeps > 1): well inside the deadline, past the exchange's latency and skew
        self.sweep_wait = SWEEP_WAIT * config.ts
        self.sweep_missing = 0  # slot plans of a sweep not heard by then, summed over sweeps
        self.compat_breaks = 0  # published plans outside their rows (or a solved plan not followed)
        self.compat_worst = 0.0  # m, the largest excess over a row of a published plan

    # ------------------------------------------------------------------ process boundary
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_session=None, _exchange=None, _lsolvers={}, _lproblems={}, _problems={},
                     _fault_layer=None)
        return state

    def open(self) -> PlanExchange:
        """The plan exchange, its Zenoh session opened on first use (in a spawned solver process
        its log goes to agent.log beside ``stats_path``)."""
        if self._exchange is None:
            import zenoh

            if self.stats_path is not None and multiprocessing.parent_process() is not None:
                handler = logging.FileHandler(Path(self.stats_path).with_name("agent.log"), encoding="utf-8")
                handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
                root = logging.getLogger()
                root.addHandler(handler)
                root.setLevel(logging.INFO)

            listen, connect, path = self._zenoh
            self._session = zenoh.open(zenoh_config(listen, connect, path))
            rf, self._fault_layer = receive_faults(self._session, self.mission_name, self.me, self.faults)
            self._exchange = PlanExchange(self._session, self.mission_name, self.me, self.timeout, faults=rf)
            log.info("vehicle %d: plan exchange on swarm/%s/plan/* (listen %s, connect %s%s)", self.me,
                     self.mission_name, list(listen), list(connect), f", config {path}" if path else "")
        return self._exchange

    def close(self) -> None:
        """Undeclare and close the Zenoh session. In a solver process at its end (solver_process
        calls it): left to the interpreter's exit, a sample's callback waiting for the
        interpreter lock while the session's drop waits for it hung a process whose commander was
        SIGKILLed, its listening port held; past CLOSE_TIMEOUT the process ends regardless
        (its threads' tracebacks on stderr)."""
        if multiprocessing.parent_process() is not None and self._session is not None:
            # (faulthandler's watchdog is a C thread: it needs no interpreter lock to end the process)
            faulthandler.dump_traceback_later(CLOSE_TIMEOUT, exit=True)
        if self._fault_layer is not None:
            self._fault_layer.close()
        if self._exchange is not None:
            self._exchange.close()
        if self._session is not None:
            self._session.close()
        self._exchange = self._session = None

    def summary(self) -> dict[str, Any]:
        """Medians of the exchange's numbers so far (ms), for the log and agent.json."""
        st = self.exchange_stats()
        lat, skew, solve = (np.array(st[k]) * 1e3 for k in ("latency", "skew", "solve"))

        def q(a: np.ndarray, p: float) -> float | None:
            return round(float(np.percentile(a, p)), 3) if a.size else None

        return {"vehicle": self.me, "ticks": self.ticks,
                "latency_ms": {"median": q(lat, 50), "p90": q(lat, 90)},
                "skew_ms": {"median": q(np.abs(skew), 50), "max": q(np.abs(skew), 100)},
                "solve_ms": {"median": q(solve, 50), "p90": q(solve, 90), "max": q(solve, 100)},
                "rejected": st["rejected"], "builds": self.builds, "stale_plans": self.stale_uses,
                "sweep_plans_missing": self.sweep_missing,
                "compat_breaks": self.compat_breaks, "compat_worst_m": round(self.compat_worst, 4),
                "faults": fault_counts(None if self._exchange is None else self._exchange.faults)}

    def _report(self) -> None:
        """Every STATS_EVERY ticks: the exchange's numbers logged and written to ``stats_path``."""
        if self.ticks % STATS_EVERY:
            return
        s = self.summary()
        if self.ticks % (5 * STATS_EVERY) == 0:
            log.info("vehicle %d: %d ticks, plan latency median %s ms, tick skew median %s ms (max %s), "
                     "local solve median %s ms%s", self.me, s["ticks"], s["latency_ms"]["median"],
                     s["skew_ms"]["median"], s["skew_ms"]["max"], s["solve_ms"]["median"],
                     "" if s["faults"] is None else f"; exchange faults: {s['faults']}")
        if self.stats_path is not None:
            try:
                Path(self.stats_path).write_text(json.dumps(s, indent=1) + "\n", encoding="utf-8")
            except OSError as exc:
                log.warning("vehicle %d: cannot write %s: %s", self.me, self.stats_path, exc)

    def _silent_spheres(self, plans: dict[int, Plan], now: float) -> np.ndarray | None:
        """Vehicles heard once and silent now, as spheres to keep out of: d_min around where their
        last plan had them, grown by how far they may have flown since (Supervisor.obstacles'
        model: their last setpoint until PX4's offboard-loss hold, then braking and a hold's
        wander)."""
        d_min = self.cfg.d_min
        for v, p in plans.items():
            self._last_heard[v] = p
        gone = [p for v, p in self._last_heard.items() if v not in plans]
        if d_min is None or not gone:
            return None
        rows = []
        for p in gone:
            age = max(now - p.stamp, 0.0)
            speed = float(np.linalg.norm(p.positions[min(1, p.stages - 1)] - p.positions[0])) / self.cfg.ts
            coast = min(age, PX4_OFFBOARD_LOSS + 2.5 * self.cfg.ts)
            grow = speed * coast + speed * speed / (2 * _OBSTACLE_BRAKE) + min(_OBSTACLE_DRIFT * age,
                                                                                _OBSTACLE_DRIFT_MAX)
            rows.append((*p.positions[0], d_min + min(grow, _OBSTACLE_GROWTH_MAX)))
        return np.array(rows)

    def _heard_spheres(self, plans: dict[int, Plan], first: np.ndarray, tick: int,
                       here: np.ndarray) -> np.ndarray:
        """The vehicles heard as spheres [x, y, z, r, share, allowance] for the separation filter:
        each where its plan puts it at this tick (``first`` (len(plans), 3): each plan's stage at
        this tick, in ``plans``' order), of radius d_min grown by how far it can have strayed
        from that plan since. A plan ``a`` ticks old was flown for its first step (its stage 1 is
        where the filter's command took it: _as_flown); the u = a - 1 re-plans after it are
        unseen (lost or late). A solved plan's vehicle kept each of them compatible with the one before
        (compat.py): r = d_min + compat.reach(u). A hold plan (a beacon, a failed solve) promises
        nothing: |v_max| Ts per re-plan. At a = 1 (Jacobi's one-tick lag) r = d_min.

        Without the growth, two agents leaving their hovers at once, each holding the other's
        hover plan of two ticks before, flew through each other (tests/test_agent_stale_plans.py).
        A vehicle already inside a grown sphere closes no further on its centre this tick.

        A solved plan's vehicle runs this same filter on this vehicle's sphere: the two split the
        pair's barrier (safety.py's share and allowance, the fifth and sixth columns). Each takes
        half, offset by half the difference of the closing speeds that the plans both hold give
        this tick: this vehicle's published plan of the tick before, and the neighbour's, heard
        with no re-plan unseen (else no offset: its view of this vehicle is another plan). A
        hold plan's vehicle takes half as well: a beacon's agent may start to tick on this same
        tick, knowing this vehicle by its beacon (with the whole barrier each, two agents' first
        ticks closed on each other at twice the rate)."""
        rows = np.zeros((len(plans), 6))
        rows[:, :3] = first
        rows[:, 4] = RECIPROCAL
        mine = planned_velocity(self._published, tick, self.cfg.ts)
        for r, p in enumerate(plans.values()):
            unseen = max(tick - p.tick - 1, 0)
            self.stale_uses += unseen > 0
            rows[r, 3] = self._sphere_radius(unseen, p.solved)
            theirs = planned_velocity(p, tick, self.cfg.ts)
            if mine is not None and theirs is not None:
                off = here - first[r]
                unit = off / max(float(np.linalg.norm(off)), 1e-9)  # (from it to this vehicle)
                # (this vehicle's closing speed on it, -unit . mine, less its on this one, unit . theirs)
                rows[r, 5] = 0.5 * (-float(unit @ mine) - float(unit @ theirs))
        return rows

    def _sphere_radius(self, unseen: int, solved: bool) -> float:
        """m: d_min + compat.reach of a plan with ``unseen`` re-plans (memoised: a handful of
        values per flight)."""
        key = (unseen, solved)
        r = self._radius_memo.get(key)
        if r is None:
            r = self._radius_memo[key] = float(self.cfg.d_min or 0.0) + compat.reach(
                self.cfg, unseen, self.compat_stages if solved else 0)
        return r

    def exchange_stats(self) -> dict[str, Any]:
        """Latencies, skews (s) and solve times so far: for the agent's log."""
        ex = self._exchange
        if ex is None:
            return {"latency": [], "skew": [], "solve": list(self.solve_times), "rejected": 0}
        return {"latency": list(ex.latencies), "skew": list(ex.skews), "solve": list(self.solve_times),
                "rejected": ex.rejected}

    # ------------------------------------------------------------------ structure
    def _structure(self, heard: Sequence[int]) -> tuple[LocalKey, tuple[int, ...], list[str]]:
        """(the local problem's key, the graph neighbours coupled, notes) for the vehicles ``heard``:
        DistributedBackend's key of this vehicle in the swarm of itself and those heard
        (memoised per set heard: it changes only when a vehicle is heard or lost)."""
        heard = tuple(sorted(heard))
        hit = self._local_keys.get(heard)
        if hit is None:
            if len(self._local_keys) >= STRUCTURES_KEPT:
                self._local_keys.clear()
            hit = self._local_keys[heard] = self._new_structure(heard)
        key, nbrs, notes = hit
        return key, nbrs, list(notes)

    def _new_structure(self, heard: tuple[int, ...]) -> tuple[LocalKey, tuple[int, ...], list[str]]:
        cfg, k = self.cfg, self.k
        alive = [k] + sorted(self.swarm_ids.index(v) for v in heard)
        adj = self.swarm_adj[np.ix_(alive, alive)]
        pin = self.swarm_pin[alive].copy()
        notes = []
        if not _reachable(adj, pin)[0]:
            pin[0] = 1.0
            notes.append(f"no path to a pinned vehicle, pinned to own reference: {self.me}")
        nbrs = tuple(v for v in self.nbr_ids if v in heard)
        weights = tuple(float(self.swarm_adj[k, self.swarm_ids.index(v)]) for v in nbrs)
        extra = min(SEP_SLOTS, len(alive) - 1 - len(nbrs)) if cfg.d_min is not None else 0
        return LocalKey(float(pin[0]), weights, extra, compat=self.compat_stages), nbrs, notes

    def local_problem(self, key: LocalKey) -> LocalProblem:
        if key not in self._lproblems:
            lp = LocalProblem(self.cfg, key, self.model, self._lsolvers, compiled=self.compiled_data)
            self._lproblems[key] = lp
            self.builds += 1
            log.info("vehicle %d: built local problem %s in %.3f s", self.me, key, lp.build_time)
        return self._lproblems[key]

    def prebuild(self, budget_s: float | None = None) -> bool:
        """The local problems of every vehicle heard and of every one of them silent: a
        neighbour leaving in flight costs no build."""
        t_end = None if budget_s is None else time.perf_counter() + budget_s
        others = [v for v in self.swarm_ids if v != self.me]
        for heard in [others] + [[v for v in others if v != gone] for gone in others]:
            if t_end is not None and time.perf_counter() > t_end:
                return False
            self.local_problem(self._structure(heard)[0])
        self._point_functions(1)
        return True

    def prepare(self, x_ref: np.ndarray, u_ref: np.ndarray, t: float | None = None) -> bool:
        """NetMpc.prepare's contract (``t``: the next tick's mission time), with nothing prepared:
        the local problem depends on the neighbours' plans, which come with the tick."""
        self._prepared, self._next_refs = None, (x_ref, u_ref)
        return False

    def announce(self, pose: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """Publish a hold at the measured ``pose`` (1, 8) before the first tick: the neighbours'
        first local problems then couple to it, as DistributedBackend's first tick holds every
        vehicle at its state."""
        ex = self.open()
        now = self.clock()
        xr = canonical_references(np.asarray(x_ref, float))
        x0, _, _ = self._linearisation_point(self._every, dq.level(np.asarray(pose, float)), xr,
                                             np.asarray(u_ref, float))
        ex.publish(self._hold_plan(tick_index(now, self.cfg.ts), now, x0[0], xr[0, 0]))

    def _hold_plan(self, tick: int, now: float, x0: np.ndarray, xr0: np.ndarray) -> Plan:
        W = self.cfg.horizon + 1
        e0, here = dq.error(x0, xr0), dq.translation(x0)
        return Plan(self.me, tick, now, 0.0, x0, np.tile(e0, (W, 1)), np.tile(here, (W, 1)), False)

    # ------------------------------------------------------------------ tick
    def _solve(self, act: np.ndarray, sel: np.ndarray | slice, pin: np.ndarray, poses: np.ndarray,
               x_ref: np.ndarray, u_ref: np.ndarray, obs: np.ndarray | None = None,
               notes: list[str] | None = None, resp: TickResponse | None = None) -> dict[str, Any]:
        if resp is not None:
            raise ValueError("a vehicle agent has no vehicle response model yet")
        t_solve, t_wall = time.perf_counter(), time.time()
        ex = self.open()
        cfg, W = self.cfg, self.cfg.horizon + 1
        now = self.clock()
        tick = tick_index(now, cfg.ts)
        xr, ur = canonical_references(x_ref[sel]), u_ref[sel]
        x0, xbar, ubar = self._linearisation_point(act, poses[sel], xr, ur)
        plans = {v: p for v, p in ex.fresh(now, before=tick).items() if v in self.swarm_ids}
        key, nbrs, more = self._structure(sorted(plans))
        if notes is not None:
            notes.extend(more)
        if nbrs != self._coupled:
            log.info("vehicle %d: coupled to %s (heard %s)", self.me, list(nbrs), sorted(plans))
            self._coupled = nbrs
        lp = self.local_problem(key)
        self._switch(lp)
        here = dq.translation(x0[0])
        # each plan's stage at this tick (Jacobi: shifted by its age); only the slots' plans
        # are shifted whole
        first = np.array([p.positions[min(max(tick - p.tick, 0), p.stages - 1)] for p in plans.values()])
        S = lp.slots
        ne, npos, dummy = np.zeros((S, W, 8)), np.zeros((S, W, 3)), np.zeros(S, bool)
        slot_ids: list[int | None] = list(nbrs)  # the vehicle in each slot (None: a dummy)
        if key.extra:
            coupled = set(nbrs)
            dist = np.sqrt(np.sum((first - here) ** 2, axis=1)).tolist()
            others = sorted((d, v) for d, v in zip(dist, plans) if v not in coupled)
            slot_ids += [others[j][1] if j < len(others) and others[j][0] < self._reach else None
                         for j in range(key.extra)]
        for slot, v in enumerate(slot_ids):
            if v is None:
                dummy[slot] = True
            else:
                ne[slot], npos[slot] = plans[v].shifted(tick - plans[v].tick)
        silent = self._silent_spheres(plans, now)
        if silent is not None:
            obs = silent if obs is None else np.vstack([obs, silent])
        obs_slots, left = obstacle_slots(here[None], obs, cfg.obstacle_slots, self._obstacle_reach)
        self._rows = compat.targets(self._published, tick, self.compat_stages)
        last = self._published
        if self.compat_stages and last is not None and last.solved and self._rows is None:
            self._broken(tick, f"no plan published since tick {last.tick}")
        rows = None if self._rows is None else (self._rows, self._row_radii)
        args = (x0[0], xr[0], ur[0], xbar[0], ubar[0], ne, npos, dummy, obs_slots[0], rows)
        sol = lp.solve(*args)
        sol, waited = self._later_sweeps(lp, sol, args, slot_ids, tick, now, t_wall)
        sol["obstacles_left"] = left
        self._obstacles_left(sol, notes)
        spheres = [self._heard_spheres(plans, first, tick, here)] if plans and cfg.d_min else []
        self._spheres = np.vstack(spheres + ([] if silent is None else [with_share(silent)])) \
            if spheres or silent is not None else None
        self.solve_times.append(time.perf_counter() - t_solve - waited)
        self.solve_split.append(lp.times)
        self.ticks += 1
        self._box = None
        if sol["ok"]:
            # as the neighbours' linearisation point: the plan's states as unit DQs on the
            # references' side (NetMpc's hold point), their errors and positions
            held = dq.canonicalize(dq.normalize(sol["x"][0]), xr[0])
            plan = Plan(self.me, tick, now, 0.0, x0[0], dq.error(held, xr[0]), dq.translation(held), True)
            if self._rows is not None:  # the filter keeps the first row as velocity bounds
                u_plan = np.clip(sol["u"][0, 0], -self._umax, self._umax)
                self._box = compat.filter_box(plan.positions[1], u_plan[3:], self._rows[0],
                                              self._row_radii[0], cfg.ts)
        else:  # a hold where it is
            plan = self._hold_plan(tick, now, x0[0], xr[0, 0])
        self._outgoing = plan  # published by _result, once the separation filter has had its say
        self._report()
        return sol

    def _later_sweeps(self, lp: LocalProblem, sol: dict[str, Any], args: tuple[Any, ...],
                      slot_ids: Sequence[int | None], tick: int, now: float,
                      t_wall: float) -> tuple[dict[str, Any], float]:
        """Jacobi sweeps 2..S of this tick, DistributedBackend's over the exchange: publish the
        last sweep's plan (provisional: its errors and positions as the QP predicts them), take
        the slots' vehicles' plans of the same sweep (this tick's, unshifted; one not here by
        ``sweep_wait`` after this tick's solve began, ``t_wall``, keeps its plan of the tick
        before), solve again.
        Returns the last sweep solved and the s spent waiting (no local solve)."""
        cfg, waited = self.cfg, 0.0
        if cfg.sweeps == 1:
            return sol, waited
        ex, (ne, npos) = self.open(), args[5:7]
        wanted = [v for v in slot_ids if v is not None]
        for sweep in range(1, cfg.sweeps):
            if not sol["ok"] or not wanted:
                break
            ex.publish(Plan(self.me, tick, now, 0.0, args[0], sol["e"][0], dq.translation(sol["x"][0]),
                            True, sweep))
            t0 = time.perf_counter()
            got = ex.sweep(tick, sweep, wanted, t_wall + self.sweep_wait)
            waited += time.perf_counter() - t0
            self.sweep_missing += len(wanted) - len(got)
            if not got:
                break
            d = cfg.jacobi_damping
            for slot, v in enumerate(slot_ids):
                if v in got:
                    ne[slot] = d * got[v].errors + (1.0 - d) * ne[slot]
                    npos[slot] = d * got[v].positions + (1.0 - d) * npos[slot]
            again = lp.solve(*args, again=True)
            if not again["ok"]:
                break
            sol = again
        return sol, waited

    def _result(self, t0: float, act: np.ndarray, sel: np.ndarray | slice, active: np.ndarray,
                poses: np.ndarray, sol: dict[str, Any], notes: list[str], prepared: bool,
                obstacles: np.ndarray | None = None, response: TickResponse | None = None,
                sigma: np.ndarray | None = None) -> Any:
        """NetMpc's, the vehicles heard added to the separation filter's obstacles."""
        sph, self._spheres = self._spheres, None
        if sph is not None and sol.get("ok"):
            obstacles = sph if obstacles is None else np.vstack([with_share(obstacles), sph])
        res = super()._result(t0, act, sel, active, poses, sol, notes, prepared, obstacles, response, sigma)
        plan, self._outgoing = self._outgoing, None
        if plan is not None:
            if plan.solved and res.ok:
                plan = self._as_flown(plan, sol, res.u[0])
            self._check(plan)
            self.open().publish(plan)
        return res

    def _velocity_box(self, sol: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
        """The filter's velocity bounds: the first compatibility row's (compat.filter_box)."""
        return self._box if sol.get("ok") else None

    def _check(self, plan: Plan) -> None:
        """The plan about to be published against this tick's compatibility rows, as flown."""
        previous, self._published = self._published, plan
        if previous is None or not previous.solved or self._rows is None:
            return
        if not plan.solved:
            self._broken(plan.tick, "a hold plan after a solved one")
            return
        over = compat.excess(plan, self._rows, self._radii)
        if over > compat.TOL:
            self.compat_worst = max(self.compat_worst, over)
            self._broken(plan.tick, f"a stage {over:.3f} m outside its row")

    def _broken(self, tick: int, why: str) -> None:
        """A published plan that does not keep the rows: the neighbours' bound of this vehicle
        from the plan before does not hold until they hear the next one."""
        self.compat_breaks += 1
        if self.compat_breaks <= 10 or self.compat_breaks % 100 == 0:
            log.info("vehicle %d: plan at tick %d breaks its compatibility with the plan before (%s; "
                     "%d so far)", self.me, tick, why, self.compat_breaks)

    def _as_flown(self, plan: Plan, sol: dict[str, Any], u: np.ndarray) -> Plan:
        """``plan`` from where the tick's command ``u`` (6,), the separation filter's, takes the
        vehicle: its stages after the first moved by the step's difference from the plan's own
        first input. The neighbours' filters keep out of a sphere at this plan's next stage; the
        QP's unfiltered stage put the sphere where the vehicle was not: two agents slowed by their
        filters at a crossing each had the other's sphere behind itself and flew through it."""
        x0 = plan.state[None]
        u_plan = np.clip(sol["u"][:, 0], -self._umax, self._umax)
        ts = self.cfg.ts
        moved = dq.translation(dq.step(x0, u[None], ts)) - dq.translation(dq.step(x0, u_plan, ts))
        if not np.any(moved):
            return plan
        positions = plan.positions.copy()
        positions[1:] += moved[0]
        return dataclasses.replace(plan, positions=positions)


__all__ = ["AgentMpc"]
