"""The ground station of a distributed swarm (`swarm fly MISSION --distributed`): its view of
the agents and the decisions that are the swarm's, not one vehicle's.

- It hears every agent's plans (who is there), tick records and status
  (commander.agent.diagnostics), and writes them into the usual flight.jsonl
  (commander.agent.station_log).
- It starts the agents, then gives the **mission epoch** once every agent is ready (hovering in
  OFFBOARD with its Net-MPC on time), on the tick grid: every agent's mission time 0 is the same
  instant, so a moving reference starts when the last vehicle is up, as a central flight's does.
- It **ends each until_converged phase** for all at once, at a common instant, when every vehicle
  has been within the phase's tolerance for its hold time (or at its timeout): an agent does not
  leave a phase, or land, while its neighbours still form on it.
- It is the dashboard's MissionControl (``status``, ``command``, ``plan``): the page shows the
  agents' vehicles as it shows a central swarm's, and its Hold/Land/RTL go to every agent as
  Zenoh commands, each answer reported per agent.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from commander.plan_route import plan_json

from .diagnostics import BadDiag, TickDiag, decode_status, decode_tick, status_key, tick_key
from .exchange import PlanExchange, zenoh_config
from .ground import Ack, GroundLink, formation_error
from .station_log import StationLog

log = logging.getLogger(__name__)
EPOCH_LEAD = 1.0  # s between the epoch command and the epoch (every agent hears it first)
PHASE_END_LEAD = 0.6  # s between a phase-end command and the end
_DASHBOARD_COMMANDS = {"hold_all": "hold", "land_all": "land", "rtl_all": "rtl"}


def on_grid(t: float, ts: float) -> float:
    """The first multiple of ``ts`` at or after wall-clock ``t``: the agents' ticks are on it."""
    return math.ceil(t / ts) * ts


def _say(text: str) -> None:
    print(f"swarm: {text}", file=sys.stderr, flush=True)


def _answers(acks: dict[int, Ack | None]) -> str:
    return ", ".join(f"{v} {'ok' if a is not None and a.ok else (a.detail if a else 'no answer')}"
                     for v, a in acks.items())


class Station:
    """The station of ``mission`` on an open Zenoh ``session``. ``log_dir``: where flight.jsonl
    goes (None: no log); ``truth``: the stub's ground truth (n, 8) in the mission's vehicle
    order at a wall-clock time (a demo's TruthTrail.at), taken for each agent's row at the
    instant the agent sent it; ``origin``: the world frame."""

    def __init__(self, mission: Any, session: Any, *, log_dir: Path | None = None,
                 truth: Callable[[float], np.ndarray] | None = None, origin: Any = None) -> None:
        self.mission, self.ids, self.ts = mission, list(mission.ids), mission.ts
        self._loop = asyncio.get_running_loop()
        self.plans = PlanExchange(session, mission.name, 0, timeout=1.0, publish=False)
        self.link = GroundLink(session, mission.name)
        self.truth = truth
        self.log = None if log_dir is None else StationLog(mission, Path(log_dir) / "flight.jsonl", origin)
        self.diags: dict[int, TickDiag] = {}  # each agent's last tick record
        self.diag_at: dict[int, float] = {}  # ... monotonic s it arrived
        self.statuses: dict[int, dict[str, Any]] = {}  # each agent's last status
        self.rejected = 0
        self.epoch: float | None = None
        self.phase_ends: dict[int, float] = {}  # until_converged phase index -> wall-clock end sent
        self.acks: dict[str, dict[int, Any]] = {}  # command -> each agent's answer (True or why not)
        self.started = False
        self.done = False
        self._t0 = time.monotonic()
        self._phase_seen: dict[int, float] = {}  # phase index -> wall s every vehicle was first in it
        self._below_since: float | None = None
        self._subs = [session.declare_subscriber(tick_key(mission.name, "*"), self._tick_sample),
                      session.declare_subscriber(status_key(mission.name, "*"), self._status_sample)]

    # ------------------------------------------------------------------ receive (Zenoh threads)
    def _tick_sample(self, sample: Any) -> None:
        try:
            d = decode_tick(sample.payload.to_bytes())
            if str(sample.key_expr).rsplit("/", 1)[-1] != str(d.vehicle):
                raise BadDiag(f"claims vehicle {d.vehicle}")
        except BadDiag as exc:
            self.rejected += 1
            log.warning("tick record on %s refused: %s", sample.key_expr, exc)
            return
        self._loop.call_soon_threadsafe(self._on_tick, d)

    def _status_sample(self, sample: Any) -> None:
        try:
            st = decode_status(sample.payload.to_bytes())
            if str(sample.key_expr).rsplit("/", 1)[-1] != str(st["id"]):
                raise BadDiag(f"claims vehicle {st['id']}")
        except BadDiag as exc:
            self.rejected += 1
            log.warning("status on %s refused: %s", sample.key_expr, exc)
            return
        self._loop.call_soon_threadsafe(self.statuses.__setitem__, st["id"], st)

    def _on_tick(self, d: TickDiag) -> None:  # (the event loop)
        if d.vehicle not in self.ids:
            return
        self.diags[d.vehicle], self.diag_at[d.vehicle] = d, time.monotonic()
        if self.log is not None:
            row = None
            if self.truth is not None:
                try:
                    row = np.asarray(self.truth(d.sent), float)[self.ids.index(d.vehicle)]
                except Exception as exc:  # (a truth source is a demo's, never the flight's business)
                    log.warning("ground truth not sampled: %s", exc)
            self.log.add(d, row)

    # ------------------------------------------------------------------ the swarm's decisions
    def all_awaiting_epoch(self) -> bool:
        """Every agent's last tick record (within 1 s) says it is ready, waiting for the epoch."""
        now = time.monotonic()
        return all(v in self.diags and now - self.diag_at[v] < 1.0 and self.diags[v].awaiting_epoch
                   for v in self.ids)

    async def give_epoch(self) -> dict[int, Ack | None]:
        """The mission epoch, on the tick grid EPOCH_LEAD s ahead, to every agent."""
        self.epoch = on_grid(time.time() + EPOCH_LEAD, self.ts)
        acks = await self.link.send("epoch", self.ids, epoch=self.epoch, timeout=EPOCH_LEAD)
        self._record("epoch", acks, f"mission epoch {self.epoch:.3f}")
        return acks

    def phase_to_end(self) -> tuple[int, str] | None:
        """(index, why) of the until_converged phase every vehicle flies and the station should
        end now: every vehicle within its tolerance for its hold (tick records with the rows of
        every vehicle still heard: a silent one, its agent dead, does not hold the others in the
        phase), or its timeout 1 s away; None otherwise."""
        if self.log is None or self.log.last_record is None:
            return None
        _, k, err, rows = self.log.last_record
        if not set(self.plans.fresh()) <= rows:
            return None
        phases = self.mission.flight.phases or ()
        if k is None or k >= len(phases) or k in self.phase_ends or not phases[k].until_converged:
            self._below_since = None
            return None
        ph, now = phases[k], time.time()
        since = self._phase_seen.setdefault(k, now)
        if err <= ph.tolerance:
            self._below_since = now if self._below_since is None else self._below_since
            if now - self._below_since >= ph.hold:
                return k, (f"every vehicle within {ph.tolerance:g} m for {ph.hold:g} s "
                           f"after {now - since:.1f} s")
        else:
            self._below_since = None
        if ph.timeout is not None and now - since >= ph.timeout - 1.0:
            return k, f"timed out after {now - since:.1f} s (error {err:.3g} m)"
        return None

    async def end_phase(self, k: int, why: str) -> dict[int, Ack | None]:
        end = on_grid(time.time() + PHASE_END_LEAD, self.ts)
        self.phase_ends[k] = end
        self._below_since = None
        name = self.mission.flight.phases[k].name
        acks = await self.link.send("next", self.ids, epoch=end, phase=k, timeout=5.0)
        self._record(f"end {name}", acks, f"phase {name} ends at {end:.3f}: {why}")
        return acks

    def _record(self, what: str, acks: dict[int, Ack | None], detail: str) -> None:
        self.acks[what] = {v: True if a is not None and a.ok else (a.detail if a else "no answer")
                           for v, a in acks.items()}
        line = f"{detail}; " + _answers(acks)
        _say(line)
        if self.log is not None:
            self.log.event("station", line, t=time.monotonic() - self._t0)

    # ------------------------------------------------------------------ MissionControl (dashboard)
    def status(self) -> dict[str, Any]:
        """The dashboard's status (the runner's schema) from the agents' statuses and tick records."""
        vehicles, states, phases = [], [], []
        now = time.monotonic()
        for v in self.ids:
            st = self.statuses.get(v)
            d = self.diags.get(v)
            if st is None:
                vehicles.append({"id": v, "state": "lost", "mode": None, "position": None, "slot": None,
                                 "error": None, "armed": False, "landed": None, "link_age": None,
                                 "battery": None, "yaw": None, "disturbance": None, "spoofers": [],
                                 "gps_fix": None, "gps_age": None, "rtcm_age": None})
                continue
            veh = dict(st["vehicle"])
            veh["id"] = v
            if d is not None and now - self.diag_at[v] < 1.0:  # (fresher than the 1 Hz status)
                p, s = d.measured[4:8], d.desired[4:8]
                from commander import dq

                pos, slot = dq.translation(d.measured), dq.translation(d.desired)
                if np.isfinite(p).all():
                    veh["position"] = [float(c) for c in pos]
                if np.isfinite(s).all():
                    veh["slot"] = [float(c) for c in slot]
                if np.isfinite(pos).all() and np.isfinite(slot).all():
                    veh["error"] = float(np.linalg.norm(pos - slot))
            vehicles.append(veh)
            states.append(str(st.get("state")))
            phases.append(d.phase if d is not None and now - self.diag_at[v] < 1.0 else str(st.get("phase")))
        ticks = [self.diags[v] for v in self.ids if v in self.diags]
        solve = [d.solve_time for d in ticks if d.solve_time is not None]
        errs = [veh["error"] for veh in vehicles if veh.get("error") is not None]
        phase = max(set(phases), key=phases.count) if phases else "waiting"
        return {
            "mission": self.mission.name,
            "phase": phase,
            "next_phase": None,
            "state": max(set(states), key=states.count) if states else "CONNECTED",
            "elapsed": now - self._t0,
            "started": self.started,
            "done": self.done,
            "vehicles": vehicles,
            "edges": [[a, b] for a, b in self.mission.graph.edges],
            "groups": {g.name: list(g.ids) for g in self.mission.groups},
            "tick": {"deadline": self.mission.failsafe.deadline * self.ts,
                     "deadline_misses": sum(int((self.statuses.get(v) or {}).get("tick", {})
                                                .get("deadline_misses") or 0) for v in self.ids),
                     "t": max((d.t for d in ticks), default=None),
                     "solve_time": max(solve) if solve else None,
                     "tracking_error": max(errs) if errs else None,
                     "status": "ok" if ticks and all(d.ok for d in ticks) else
                     ("; ".join(f"{d.vehicle}: {d.status}" for d in ticks if not d.ok) or None),
                     "ok": bool(ticks) and all(d.ok for d in ticks)},
            "report": None,
            "distributed": True,
        }

    async def command(self, name: str, vehicle: int | str | None = None) -> tuple[bool, str]:
        """A dashboard command as Zenoh commands to the agents; the answer names each agent's."""
        if name == "start":
            return (True, "the ground station started the agents") if self.started else \
                (False, "the ground station starts the agents once it hears them all")
        if name == "land" and vehicle is not None:
            try:
                v = int(vehicle)
            except (TypeError, ValueError):
                return False, f"no vehicle {vehicle!r}"
            if v not in self.ids:
                return False, f"no vehicle {v} in the mission"
            acks = await self.link.send("land", [v], timeout=5.0)
        elif name in _DASHBOARD_COMMANDS:
            acks = await self.link.send(_DASHBOARD_COMMANDS[name], self.ids, timeout=5.0)
        else:
            return False, f"{name}: not for a distributed swarm (hold, land, rtl: all or one vehicle)"
        self._record(name if vehicle is None else f"{name} {vehicle}", acks, f"{name} sent")
        return all(a is not None and a.ok for a in acks.values()), _answers(acks)

    def plan(self, dt: float = 0.5) -> dict[str, Any]:
        return plan_json(self.mission, dt)

    # ------------------------------------------------------------------ end
    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # (a closed session undeclared them)
                pass
        self.link.close()
        self.plans.close()
        if self.log is not None:
            self.log.close()


async def ground_station(mission: Any, connect: list[str], *, zenoh_file: str | None = None,
                         wait: float = 60.0, quiet_end: float = 5.0, stop: asyncio.Event | None = None,
                         report: dict | None = None, progress: bool = True, log_dir: Path | None = None,
                         truth: Callable[[float], np.ndarray] | None = None, origin: Any = None,
                         dashboard: str | None = None, on_station: Callable[[Station], None] | None = None,
                         log_root: Path | None = None) -> int:
    """`swarm fly MISSION --distributed`: waits until every agent of ``mission`` is heard (its
    plans or beacons), starts them all, gives the mission epoch once every one is ready, ends each
    until_converged phase for all, shows them once a second, and on ``stop`` (Ctrl-C) lands them
    all. Returns when every agent has gone silent for ``quiet_end`` s after starting: 0 if every
    agent acknowledged the start and the epoch, 1 otherwise, 2 when not every agent was heard
    within ``wait``. ``report`` (a dict) gets each agent's answers to the start and the epoch
    and the epoch. ``dashboard``: HOST:PORT to serve the dashboard on. ``log_root``: a new
    flight folder under it for the log (made once the Zenoh session is open), else ``log_dir``."""
    import zenoh

    try:
        cfg = zenoh_config((), connect, zenoh_file)
        cfg.insert_json5("listen/endpoints", json.dumps([]))  # (it only connects)
        session = zenoh.open(cfg)
    except Exception as exc:  # (zenoh's ZError: a bad endpoint)
        _say(f"--distributed: zenoh: {exc}")
        return 2
    ids = list(mission.ids)
    if log_root is not None:
        from commander.flight import new_log_dir

        log_dir = new_log_dir(Path(log_root))
        _say(f"ground station of {mission.name}: controller log {log_dir / 'flight.jsonl'}")
    station = Station(mission, session, log_dir=log_dir, truth=truth, origin=origin)
    if on_station is not None:
        on_station(station)
    board = None
    stop = stop or asyncio.Event()
    try:
        if dashboard is not None:
            from commander.dashboard import start_dashboard
            from commander.flight import _address

            host, port = _address(dashboard)
            board = await start_dashboard(station, host, port)
        until = time.monotonic() + wait
        while set(station.plans.fresh()) < set(ids):
            if time.monotonic() > until or stop.is_set():
                missing = sorted(set(ids) - set(station.plans.fresh()))
                _say(f"--distributed: agents {missing} not heard within {wait:g} s")
                return 2
            await asyncio.sleep(0.2)
        acks = await station.link.send("start", ids)
        station.started = True
        station._record("start", acks, "start sent")
        if report is not None:
            report["start"] = station.acks["start"]
        landed_asked = False
        quiet_since: float | None = None
        said = time.monotonic()
        while True:
            try:
                await asyncio.wait_for(stop.wait(), 0.2)
            except asyncio.TimeoutError:
                pass
            if stop.is_set() and not landed_asked:
                landed_asked = True
                acks = await station.link.send("land", ids)
                station._record("land", acks, "land sent")
            if station.epoch is None and not landed_asked and station.all_awaiting_epoch():
                await station.give_epoch()
                if report is not None:
                    report["epoch"], report["epoch_acks"] = station.epoch, station.acks["epoch"]
            if station.epoch is not None and not landed_asked:
                end = station.phase_to_end()
                if end is not None:
                    await station.end_phase(*end)
            heard = station.plans.fresh()
            if progress and time.monotonic() - said >= 1.0:
                said = time.monotonic()
                err = None if station.epoch is None else formation_error(mission, heard, station.epoch)
                _say("agents: " + " ".join(f"{v}:{_heard(heard.get(v))}" for v in ids) +
                     ("" if err is None else f"  largest distance from its slot {err:.3g} m"))
            if not heard:
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since >= quiet_end:
                    station.done = True
                    ok = all(a is True for what in ("start", "epoch")
                             for a in station.acks.get(what, {0: "never sent"}).values())
                    if report is not None:
                        report["acks"] = station.acks
                        report["log"] = None if station.log is None else str(station.log.path)
                        report["log_ticks"] = None if station.log is None else station.log.ticks
                        report["log_partial"] = None if station.log is None else station.log.partial
                        report["rejected"] = station.rejected
                    return 0 if ok else 1
            else:
                quiet_since = None
    finally:
        if board is not None:
            await board.stop()
        station.close()
        session.close()


def _heard(plan: Any) -> str:
    """How a vehicle was last heard: '-' silent, 'plan' ticking, 'hold' its beacon."""
    return "-" if plan is None else ("plan" if plan.solved else "hold")
