"""Plan exchange between vehicle agents over Eclipse Zenoh (DESIGN section 8).

Each agent publishes, once per tick, what its neighbours' local problems need from it: its
measured state and its predicted horizon (DQ errors against its own reference and positions),
stamped with the tick it was made for. With ``controller.sweeps`` S > 1 it also publishes, within
the tick, the plans of its sweeps 1..S-1 (provisional: the next sweep's input, never flown), and
waits a bounded time for its neighbours' (``PlanExchange.sweep``). A compact binary message (a
fixed header and raw little-endian float64 arrays; no pickle: a peer's bytes are never
executed) on the key ``swarm/<mission>/plan/<id>``. The subscriber keeps the freshest plan of
every vehicle; one silent for longer than a timeout leaves its coupling (logged once) and
rejoins when heard again (logged).

Zenoh delivers samples on its own threads: the store is guarded by a lock and never blocks there
for long (a parse and a dict update), so a solver process that is no asyncio loop reads it
directly. Peer mode, explicit TCP endpoints, multicast scouting off: the swarm's peers are named,
not discovered (a field network decides its own endpoints in the ``--zenoh`` config file).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import struct
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from commander.agent.exchange_faults import ReceiveFaults

log = logging.getLogger(__name__)

MAGIC = b"DQPL"
VERSION = 2
# magic, version, flags, vehicle id, stages W, sweep (0: the tick's final plan), tick index,
# tick stamp (s, wall clock), send time
_HEADER = struct.Struct("<4sBBHHBxqdd")
FLAG_PLAN = 1  # the horizon is a solved plan (clear: a hold, only the state is measured)
MAX_STAGES = 1000
_KEEP = 2  # plans kept per vehicle: this tick's may come before this agent reads the last one
_KEEP_FAULTY = 32  # ... and behind a delay, those still on their way (32 ticks: 6.4 s at Ts 0.2)
DEFAULT_PORT = 7450  # agent K's solver listens on tcp/127.0.0.1:(DEFAULT_PORT + K) unless configured
MAIN_OFFSET = 100  # ... and its main process (state beacon, commands) on DEFAULT_PORT + MAIN_OFFSET + K


class BadPlan(ValueError):
    """A payload that is not a plan message; the text says what is wrong with it."""


@dataclass(frozen=True)
class Plan:
    """One vehicle's message of one tick. ``errors`` (W, 8) its DQ errors 1 - x* x_d over the
    horizon (stage 0: measured), ``positions`` (W, 3) world ENU, ``state`` (8,) its measured pose."""

    vehicle: int
    tick: int
    stamp: float  # wall-clock s the tick started (the common clock)
    sent: float  # wall-clock s the message was sent
    state: np.ndarray
    errors: np.ndarray
    positions: np.ndarray
    solved: bool = True
    sweep: int = 0  # 1..S-1: a provisional plan of that Jacobi sweep of the tick; 0: the one flown

    @property
    def stages(self) -> int:
        return self.errors.shape[0]

    def shifted(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(errors, positions) ``steps`` stages on (the plan of an earlier tick at this one's
        time), the last stage repeated: what a local problem takes for the neighbour."""
        W = self.stages
        idx = np.minimum(np.arange(W) + max(steps, 0), W - 1)
        return self.errors[idx], self.positions[idx]


def encode(plan: Plan) -> bytes:
    """The wire form of ``plan``."""
    W = plan.errors.shape[0]
    e = np.ascontiguousarray(plan.errors, dtype="<f8")
    p = np.ascontiguousarray(plan.positions, dtype="<f8")
    s = np.ascontiguousarray(plan.state, dtype="<f8")
    if e.shape != (W, 8) or p.shape != (W, 3) or s.shape != (8,):
        raise ValueError(f"plan shapes: errors {e.shape}, positions {p.shape}, state {s.shape}; "
                         f"want ({W}, 8), ({W}, 3), (8,)")
    head = _HEADER.pack(MAGIC, VERSION, FLAG_PLAN if plan.solved else 0, plan.vehicle, W, plan.sweep,
                        plan.tick, plan.stamp, plan.sent)
    return head + s.tobytes() + e.tobytes() + p.tobytes()


def decode(data: bytes) -> Plan:
    """The plan in ``data``; BadPlan naming the problem for anything else."""
    if len(data) < _HEADER.size:
        raise BadPlan(f"{len(data)} bytes, shorter than the {_HEADER.size}-byte header")
    magic, version, flags, vehicle, W, sweep, tick, stamp, sent = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadPlan(f"not a plan message (starts {magic!r}, want {MAGIC!r})")
    if version != VERSION:
        raise BadPlan(f"plan message version {version}, this agent speaks {VERSION}")
    if not 1 <= W <= MAX_STAGES:
        raise BadPlan(f"{W} stages (want 1..{MAX_STAGES})")
    want = _HEADER.size + 8 * (8 + 11 * W)
    if len(data) != want:
        raise BadPlan(f"{len(data)} bytes for {W} stages, want {want}")
    body = np.frombuffer(data, dtype="<f8", offset=_HEADER.size)
    if not (np.isfinite(body).all() and np.isfinite(stamp) and np.isfinite(sent)):
        raise BadPlan("non-finite numbers in the plan")
    state = body[:8].copy()
    errors = body[8:8 + 8 * W].reshape(W, 8).copy()
    positions = body[8 + 8 * W:].reshape(W, 3).copy()
    return Plan(int(vehicle), int(tick), float(stamp), float(sent), state, errors, positions,
                bool(flags & FLAG_PLAN), int(sweep))


_KEY_FORBIDDEN = set("/*$?#")


def check_mission_name(name: str) -> str:
    """``name`` if it is one Zenoh key chunk, else ValueError: a mission's keys are
    ``swarm/<name>/...``, and a name with a '/' or a wildcard would reach into another mission's
    keys (mission ``a/plan``'s command key is ``swarm/a/plan/command``, one of mission ``a``'s plan
    keys)."""
    bad = sorted(set(name) & _KEY_FORBIDDEN)
    if not name or bad or name != name.strip():
        why = "empty" if not name else (f"contains {' '.join(repr(c) for c in bad)}" if bad
                                        else "has leading or trailing spaces")
        raise ValueError(f"mission name {name!r} {why}: a distributed mission's name is one Zenoh key "
                         f"chunk (no / * $ ? #), its keys are swarm/<name>/...")
    return name


def plan_key(mission: str, vehicle: int | str) -> str:
    """The Zenoh key of ``vehicle``'s plans in ``mission`` ('*' for every vehicle's)."""
    return f"swarm/{mission}/plan/{vehicle}"


def zenoh_config(listen: Sequence[str] = (), connect: Sequence[str] = (),
                 path: str | Path | None = None) -> Any:
    """A Zenoh peer configuration: from the JSON5 file ``path`` if given (the field's), else peer
    mode on the explicit ``listen``/``connect`` endpoints with multicast scouting off."""
    import zenoh

    if path is not None:
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:  # (zenoh raises its own ZError)
            raise ValueError(f"zenoh config {path}: {exc}") from exc
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


def loopback_endpoints(me: int, ids: Iterable[int], port: int = DEFAULT_PORT,
                       main: bool = False) -> tuple[list[str], list[str]]:
    """(listen, connect) of agent ``me``'s solver process (``main``: its main process: beacon and
    commands) when every agent of ``ids`` runs on this machine: each session listens on its own
    port (solver port + id, main port + MAIN_OFFSET + id) and connects to every other, so the
    peers form a full mesh whoever starts first. ``me`` 0 (a ground station): listen nowhere."""
    own = port + me + (MAIN_OFFSET if main else 0)
    every = [port + k + off for k in ids for off in (0, MAIN_OFFSET)]
    return ([] if me == 0 else [f"tcp/127.0.0.1:{own}"],
            [f"tcp/127.0.0.1:{p}" for p in every if p != own or me == 0])


# of Ts: a solve that starts up to this much before a multiple of Ts of the common clock (a
# runner waking early) is that multiple's tick; one that starts later (its telemetry waited for,
# the solver process woken) is the multiple's before it, however late, within its deadline
TICK_EARLY = 0.2


def tick_index(now: float, ts: float) -> int:
    """The tick of the common clock that a solve starting at ``now`` (s) belongs to: the
    multiple of ``ts`` at or before now + TICK_EARLY ts. Rounding to the nearest gave a solve
    that started more than Ts/2 late the next tick's index: its plan then had the same index as
    the next one, which the neighbours drop as repeated."""
    return math.floor(now / ts + TICK_EARLY)


class PlanExchange:
    """Publishes this vehicle's plans and keeps the freshest plan of every other vehicle.

    ``timeout`` (s, wall clock since the plan's tick stamp): past it a vehicle is silent and
    ``fresh`` leaves it out; it is logged when it goes silent and when it is heard again.
    Latencies (receive time - send time, same-machine clocks or synchronised ones) and skews
    (a plan's tick stamp - this agent's stamp of the same tick) are kept for the log."""

    def __init__(self, session: Any, mission: str, me: int, timeout: float,
                 history: int = 2000,
                 publish: bool = True, faults: ReceiveFaults | None = None,
                 heard: Sequence[int] | None = None) -> None:
        """``publish``: False for a listener that is no vehicle (a ground station). ``faults``: a
        fault layer on the receive path (a delayed plan is kept but not visible before it is due).
        ``heard``: subscribe to these vehicles' plan keys only (a large swarm's agent hears its
        neighbours and the vehicles near it), else to every vehicle's."""
        import zenoh

        self.mission, self.me, self.timeout = check_mission_name(mission), me, timeout
        self._session = session
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)  # (a provisional plan came: PlanExchange.sweep)
        self.faults = faults
        # per vehicle its last plans, newest tick first, each with the time it becomes visible
        self._plans: dict[int, list[tuple[Plan, float]]] = {}
        self._keep = _KEEP if faults is None or not faults.faults.active else _KEEP_FAULTY
        # per vehicle its sweep plans of its latest tick heard, by sweep: a neighbour's later
        # sweep may come before this agent has read its earlier one
        self._provisional: dict[int, tuple[int, dict[int, tuple[Plan, float]]]] = {}
        self._silent: set[int] = set()
        self.rejected = 0
        # s, the recent ``history`` plans' receive - send times, and tick stamps - this agent's
        self.latencies: collections.deque[float] = collections.deque(maxlen=history)
        self._stamps: dict[int, float] = {}  # this agent's tick stamps, by tick (for the skew)
        self.skews: collections.deque[float] = collections.deque(maxlen=history)
        self._whose = f"vehicle {me}'s coupling" if publish else "the ground station's view"
        self._pub = None if not publish else session.declare_publisher(
            plan_key(mission, me), congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME, express=True)
        keys = ["*"] if heard is None else list(heard)
        self._subs = [session.declare_subscriber(plan_key(mission, k), self._sample) for k in keys]

    # ------------------------------------------------------------------ receive (Zenoh threads)
    def _sample(self, sample: Any) -> None:
        now = time.time()
        try:
            plan = decode(sample.payload.to_bytes())
        except BadPlan as exc:
            self.rejected += 1
            log.warning("plan on %s rejected: %s", sample.key_expr, exc)
            return
        except Exception as exc:  # (never into Zenoh's thread)
            self.rejected += 1
            log.warning("plan on %s rejected: %s: %s", sample.key_expr, type(exc).__name__, exc)
            return
        if plan.vehicle == self.me:
            return
        key_id = str(sample.key_expr).rsplit("/", 1)[-1]
        if key_id != str(plan.vehicle):
            self.rejected += 1
            log.warning("plan on %s claims vehicle %d: rejected", sample.key_expr, plan.vehicle)
            return
        with self._lock:
            at = now if self.faults is None else self.faults.admit(plan.vehicle, now)
            if at is None:
                return  # (lost or cut off by the fault layer, which counts it)
            if plan.sweep:
                tick, sweeps = self._provisional.get(plan.vehicle, (None, {}))
                if tick is None or plan.tick > tick:
                    self._provisional[plan.vehicle] = (plan.tick, {plan.sweep: (plan, at)})
                elif plan.tick == tick:
                    sweeps.setdefault(plan.sweep, (plan, at))
                else:
                    return  # (an older tick's)
                self._arrived.notify_all()
                return
            kept = self._plans.setdefault(plan.vehicle, [])
            if kept and plan.tick <= kept[0][0].tick:
                # (reordered or repeated: keep the freshest), but a solved plan replaces a hold of
                # its own tick: an agent's beacon and its Net-MPC's first plan can share the index
                if plan.tick < kept[0][0].tick or kept[0][0].solved or not plan.solved:
                    return
                del kept[0]
            kept.insert(0, (plan, at))
            del kept[self._keep:]
            self.latencies.append(at - plan.sent)
            mine = self._stamps.get(plan.tick)
            if mine is not None:
                self.skews.append(plan.stamp - mine)

    # ------------------------------------------------------------------ this agent's side
    def publish(self, plan: Plan) -> None:
        """Send ``plan`` (its ``sent`` is set now)."""
        plan = dataclasses.replace(plan, sent=time.time())
        with self._lock:
            self._stamps[plan.tick] = plan.stamp
            if len(self._stamps) > 64:
                for k in sorted(self._stamps)[:-32]:
                    del self._stamps[k]
        if self._pub is None:
            raise RuntimeError("this exchange only listens")
        self._pub.put(encode(plan))

    def fresh(self, now: float | None = None, before: int | None = None) -> dict[int, Plan]:
        """The freshest plan of each vehicle heard within ``timeout`` of ``now`` (wall clock),
        of a tick before ``before`` if given (Jacobi: the last exchange's, not this tick's); logs
        the vehicles that went silent or came back since the last call."""
        now = time.time() if now is None else now
        visible = time.time()
        with self._lock:
            plans = {k: next((p for p, at in kept if at <= visible and (before is None or p.tick < before)),
                             None) for k, kept in self._plans.items()}
        plans = {k: p for k, p in plans.items() if p is not None}
        out = {k: p for k, p in plans.items() if now - p.stamp <= self.timeout}
        for k in sorted(set(plans) - set(out) - self._silent):
            log.warning("vehicle %d silent for %.2f s (timeout %.2f s): it leaves %s", k,
                        now - plans[k].stamp, self.timeout, self._whose)
            self._silent.add(k)
        for k in sorted(self._silent & set(out)):
            log.info("vehicle %d heard again: it rejoins %s", k, self._whose)
            self._silent.discard(k)
        return out

    def sweep(self, tick: int, sweep: int, vehicles: Iterable[int], until: float) -> dict[int, Plan]:
        """The provisional plans of ``tick``'s ``sweep`` from ``vehicles``, waiting until every one
        is here or the wall clock reaches ``until`` (those still missing are left out: their
        plans of the tick before stand in, so a silent or slow neighbour costs the wait, never
        the tick). A plan the fault layer delays counts once it is due."""
        want = set(vehicles)
        with self._arrived:
            while True:
                now = time.time()
                got, due = {}, until
                for v in want:
                    heard, sweeps = self._provisional.get(v, (None, {}))
                    plan, at = sweeps.get(sweep, (None, 0.0)) if heard == tick else (None, 0.0)
                    if plan is None:
                        continue
                    if at <= now:
                        got[v] = plan
                    else:
                        due = min(due, at)
                if len(got) == len(want) or now >= until:
                    return got
                self._arrived.wait(max(due - now, 0.0))

    def close(self) -> None:
        for ent in (*self._subs, self._pub):
            try:
                if ent is not None:
                    ent.undeclare()
            except Exception:  # (a closed session undeclared them already)
                pass


def median_ms(values: Sequence[float]) -> float | None:
    return float(np.median(values) * 1e3) if len(values) else None


__all__ = ["BadPlan", "Plan", "PlanExchange", "check_mission_name", "decode", "encode", "loopback_endpoints",
           "plan_key", "tick_index", "zenoh_config", "DEFAULT_PORT"]
