"""The mission runner: an explicit state machine that flies a connected swarm through a mission.

CONNECTED -> PREFLIGHT -> ARM -> TAKEOFF -> OFFBOARD -> (mission phases) -> LAND | RTL | HOLD
-> DONE, with ABORTED from any state. Every transition and every failsafe is logged (logging
and the controller log). The Net-MPC runs once per Ts on a worker thread (commander.control);
telemetry and setpoint streaming live in the links' own tasks and never wait for it.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from commander import dq
from commander.control import ControlTick, Snapshots, StalePolicy, Submitted
from commander.flightlog import FlightLogWriter
from commander.mission import Mission
from commander.netmpc import NetMpc
from links.state import world_states

log = logging.getLogger(__name__)
T = TypeVar("T")

# A tick starts on fresh telemetry, phase-locked to it: it waits (at most a quarter of Ts) for
# a LOCAL_POSITION_NED received since _FRESH_WINDOW before its due time from every vehicle in
# the problem, or from those that have one _FRESH_GRACE after half of them had; the next tick
# is due _FRESH_LEAD before the moment that half was complete, one Ts later. PX4 streams it at
# 30 Hz and the tick runs at 5 Hz: without the lock the pose's age at the tick was fixed for a
# whole flight anywhere in 0-33 ms, by the phase the two clocks happened to start with.
_FRESH_WINDOW = 0.003  # s
_FRESH_LEAD = 0.001  # s
# (starting as soon as half had one left the other half a whole stream period old: the
# 50-vehicle steady-state latency went from 11 to 24 ms)
_FRESH_GRACE = 0.002  # s
# The sleep before a tick ends this much before its due time: epoll rounds its timeout up to
# the next millisecond, and the failsafe checks run before the wait (at 50 vehicles the wait
# began 1.6 ms late, while the burst it waits for was already arriving).
_WAKE_EARLY = 0.002  # s


@dataclass
class Launch:
    """A started tick: its reference, snapshot and the solve handed to the solver."""

    t: float  # mission time the reference is for
    x_ref: np.ndarray
    u_ref: np.ndarray
    start: float  # perf_counter when the snapshot was taken
    snapshots: Snapshots
    solve: Submitted
    latencies: list[float]  # of the setpoints sent as the answer was read (TickOutcome.acted)


class State(enum.Enum):
    CONNECTED = "connected"
    PREFLIGHT = "preflight"
    ARM = "arm"
    TAKEOFF = "takeoff"
    OFFBOARD = "offboard"
    MISSION = "mission"
    LAND = "land"
    RTL = "rtl"
    HOLD = "hold"
    DONE = "done"
    ABORTED = "aborted"


class MissionAbort(Exception):
    """The mission cannot go on; the message names the vehicle and the reason."""


@dataclass
class VehicleTrack:
    """The runner's view of one vehicle beyond its telemetry."""

    sysid: int
    in_problem: bool = True  # fed to the Net-MPC
    excluded: str = ""  # why the vehicle left the mission for good ("" = still in it)
    link_lost: bool = False
    reentering: bool = False
    error: float | None = None
    slot: np.ndarray | None = None


@dataclass
class Summary:
    mission: str
    state: str
    reason: str
    ticks: int
    deadline_misses: int
    solver_failures: int
    flight_log: str
    tlog: str | None
    events: list[str] = field(default_factory=list)
    final_error: float | None = None


class MissionRunner:
    """Flies ``mission`` with ``swarm`` (links.Swarm); one instance per flight."""

    def __init__(
        self,
        mission: Mission,
        swarm: Any,
        log_dir: str | Path,
        *,
        truth: Callable[[], np.ndarray] | None = None,
        wait_for_start: bool = False,
        hold_timeout: float = 10.0,
        tlog_path: str | None = None,
        mpc_overrides: dict[str, Any] | None = None,
    ) -> None:
        self.mission = mission
        self.swarm = swarm
        self.ids = list(mission.ids)
        self.vehicles = {sysid: swarm.by_id(sysid) for sysid in self.ids}
        self.truth = truth
        self.fs = mission.failsafe
        self.ts = mission.ts
        self.hold_timeout = hold_timeout
        # a setpoint outlives one missed tick, never two (then the streamer holds)
        self.setpoint_ttl = float(mission.link.get("setpoint_ttl", 2.5 * self.ts))
        self.tlog_path = tlog_path
        self.state = State.CONNECTED
        self.reason = ""
        self.phase_name = ""
        self.tracks = {sysid: VehicleTrack(sysid) for sysid in self.ids}
        self.log_dir = Path(log_dir)
        self.flight_log_path = self.log_dir / "flight.jsonl"
        self.flog = FlightLogWriter(
            self.flight_log_path,
            {
                "mission": mission.name,
                "source": mission.source,
                "ids": self.ids,
                "ts": mission.ts,
                "horizon": mission.horizon,
                "adjacency": mission.graph.adjacency.tolist(),
                "pinned": mission.graph.pinned.tolist(),
                "origin": _origin(swarm),
                "d_max": mission.limits.d_max,
                "d_min": mission.limits.d_min,
                "v_max": list(mission.limits.v_max),
                "yaw_rate_max": mission.limits.yaw_rate_max,
            },
        )
        self.events: list[str] = []
        self.mpc = NetMpc(mission.mpc_config(**(mpc_overrides or {})), mission.graph.adjacency,
                          mission.graph.pinned, self.ids)
        self.control = ControlTick(
            self.mpc,
            self.ids,
            deadline=self.fs.deadline * self.ts,
            policy=StalePolicy(predict=self.fs.telemetry_timeout,
                               drop=self.fs.telemetry_timeout + self.fs.predict_time),
        )
        self.ticks = 0
        self.solver_failures = 0
        self._consecutive_failures = 0
        self._consecutive_misses = 0
        self._t0: float | None = None
        self._mission_t0: float | None = None
        self._planned: tuple[float, np.ndarray, np.ndarray] | None = None  # next tick (t, x_ref, u_ref)
        self._start = asyncio.Event()
        if not wait_for_start:
            self._start.set()
        self._ground_z: dict[int, float] = {}
        self._request: tuple[str, str] | None = None  # (action, reason) asked by failsafe/operator
        self.last_tick: dict[str, Any] = {}
        self.report_dir: str | None = None

    # ------------------------------------------------------------------ events
    def event(self, name: str, detail: str, vehicle: int | None = None, level: int = logging.INFO) -> None:
        who = f"vehicle {vehicle}: " if vehicle is not None else ""
        log.log(level, "%s%s", who, detail)
        self.events.append(f"{who}{detail}")
        self.flog.event(name, vehicle, detail, t=self.elapsed)

    def transition(self, state: State, detail: str = "") -> None:
        old, self.state = self.state, state
        self.event("state", f"{old.value} -> {state.value}{': ' + detail if detail else ''}")

    @property
    def elapsed(self) -> float:
        return 0.0 if self._t0 is None else time.monotonic() - self._t0

    def request(self, action: str, reason: str) -> None:
        """Ask the flight loop to end with ``action`` (hold/land/rtl); the first ask wins."""
        if self._request is None:
            self._request = (action, reason)
            self.event("request", f"{action} requested: {reason}", level=logging.WARNING)

    def interrupt(self) -> None:
        """Ctrl-C / SIGTERM: every vehicle holds, then lands (never left in OFFBOARD)."""
        self.request(self.fs.actions.get("interrupt", "land"), "interrupted by the operator")
        self._start.set()

    # ------------------------------------------------------------------ operator interface
    async def command(self, name: str, vehicle: int | None = None) -> tuple[bool, str]:
        """The one command path for CLI, dashboard and scripts."""
        if name == "start":
            if self._start.is_set():
                return False, "mission already started"
            self._start.set()
            return True, "mission starting"
        if name in ("hold_all", "land_all", "rtl_all"):
            action = name.split("_")[0]
            if self.state in (State.DONE, State.ABORTED):
                return False, f"mission is {self.state.value}"
            if self.state in (State.CONNECTED, State.PREFLIGHT) or not self._start.is_set():
                self._start.set()
            self.request(action, f"operator: {name}")
            if self.state in (State.HOLD, State.LAND, State.RTL):
                await self._end_all(action)
            return True, f"{action} for all vehicles"
        if name == "land":
            if vehicle is None:
                return False, "land needs a vehicle id"
            if vehicle not in self.vehicles:
                raise LookupError(f"unknown vehicle {vehicle}")
            self._exclude(vehicle, "operator: land")
            try:
                await self.vehicles[vehicle].action.land()
            except Exception as exc:
                return False, str(exc)
            return True, f"vehicle {vehicle} landing"
        raise KeyError(name)

    def status(self) -> dict[str, Any]:
        """A JSON-ready snapshot for the dashboard (cheap: no awaits)."""
        edges = [[a, b] for a, b in self.mission.graph.edges]
        vehicles = []
        for sysid in self.ids:
            v, tr = self.vehicles[sysid], self.tracks[sysid]
            tel = v.telemetry
            p = tel.position_enu
            age = tel.age("local_position")
            if tr.excluded:
                st = "failsafe"
            elif not tel.connected:
                st = "lost"
            elif age > self.fs.telemetry_timeout:
                st = "stale"
            elif self.state == State.MISSION and tel.mode != "OFFBOARD":
                st = "not_offboard"
            else:
                st = "ok"
            vehicles.append({
                "id": sysid,
                "link_age": _finite(tel.age("heartbeat")),
                "mode": tel.mode,
                "armed": bool(tel.armed),
                "landed": tel.landed_state,
                "battery": _finite(tel.battery),
                "position": None if p is None else [float(c) for c in p],
                "yaw": _finite(tel.yaw),
                "slot": None if tr.slot is None else [float(c) for c in tr.slot],
                "error": tr.error,
                "state": st,
            })
        return {
            "mission": self.mission.name,
            "phase": self.phase_name or self.state.value,
            "state": self.state.value,
            "elapsed": self.elapsed,
            "started": self._start.is_set(),
            "done": self.state in (State.DONE, State.ABORTED),
            "vehicles": vehicles,
            "edges": edges,
            "tick": {"deadline": self.control.deadline, "deadline_misses": self.control.deadline_misses,
                     **self.last_tick},
            "report": self.report_dir,
        }

    # ------------------------------------------------------------------ flight
    async def run(self) -> Summary:
        self._t0 = time.monotonic()
        self.event("state", f"mission {self.mission.name} with vehicles {self.ids}")
        end = self.mission.flight.end
        try:
            await self._start.wait()
            try:
                await self._preflight()
                await self._arm()
                await self._takeoff()
                await self._enter_offboard()
                await self._fly_phases()
            except _EndFlight:
                pass
            if self._request is not None:
                end, self.reason = self._request
            else:
                self.reason = "mission complete"
            await self._finish(end)
            self.transition(State.DONE, self.reason)
        except MissionAbort as exc:
            self.reason = str(exc)
            self.event("abort", self.reason, level=logging.ERROR)
            await self._safe_stop()
            self.transition(State.ABORTED, self.reason)
        except asyncio.CancelledError:
            self.reason = "cancelled"
            await asyncio.shield(self._safe_stop())
            self.transition(State.ABORTED, self.reason)
            raise
        finally:
            self.control.close()
        return self.summary()

    def summary(self) -> Summary:
        return Summary(
            mission=self.mission.name,
            state=self.state.value,
            reason=self.reason,
            ticks=self.ticks,
            deadline_misses=self.control.deadline_misses,
            solver_failures=self.solver_failures,
            flight_log=str(self.flight_log_path),
            tlog=self.tlog_path,
            events=list(self.events),
            final_error=self.last_tick.get("tracking_error"),
        )

    def _active(self) -> list[int]:
        return [s for s in self.ids if not self.tracks[s].excluded]

    def _preflight_problem(self, sysid: int) -> str | None:
        tel = self.vehicles[sysid].telemetry
        lim = self.mission.limits
        if not tel.health.sensors_ok:
            return "sensors not healthy"
        if not tel.armable:
            return "not armable (pre-arm check)"
        bat = tel.battery
        if math.isfinite(bat) and bat * 100 < self.fs.low_battery_percent:
            return f"battery {bat:.0%}"
        p = tel.position_enu
        if p is None:
            return "no position"
        if lim.geofence is not None and not bool(lim.inside(np.asarray(p))):
            return f"outside the geofence at {np.round(p, 2).tolist()}"
        return None

    async def _preflight(self) -> None:
        """Wait (like a pilot, up to connect_timeout) until every vehicle passes its checks:
        PX4 reports pre-arm failures for several seconds after boot."""
        self.transition(State.PREFLIGHT)
        deadline = time.monotonic() + self.fs.connect_timeout
        while True:
            problems = {s: self._preflight_problem(s) for s in self.ids}
            bad = {s: why for s, why in problems.items() if why}
            if not bad:
                break
            if self._request is not None:
                raise _EndFlight
            if time.monotonic() > deadline:
                sysid, why = next(iter(bad.items()))
                raise MissionAbort(f"vehicle {sysid} failed pre-flight checks: {why}")
            await asyncio.sleep(0.2)
        for sysid in self.ids:
            self._ground_z[sysid] = float(self.vehicles[sysid].telemetry.position_enu[2])
        self.event("preflight", "pre-flight checks passed for all vehicles")
        # Build the Net-MPC now, on the ground: the build holds the interpreter for a while and
        # must not starve the setpoint streams that OFFBOARD depends on later.
        x_ref, u_ref = self.mission.reference(0.0, self.mission.horizon, self.ts)
        await self.control.warm_up(self._snapshots(), x_ref, u_ref)

    async def _on_all(self, step: Callable[[Any], Any], refused: str) -> None:
        """Run ``step(vehicle)`` on every vehicle at once; the first refusal aborts, naming it."""

        async def one(sysid: int) -> None:
            try:
                await step(self.vehicles[sysid])
            except Exception as exc:
                raise MissionAbort(f"vehicle {sysid} refused {refused}: {exc}") from exc

        results = await asyncio.gather(*(one(s) for s in self.ids), return_exceptions=True)
        failed = [r for r in results if isinstance(r, BaseException)]
        if failed:
            raise failed[0]

    async def _arm(self) -> None:
        self.transition(State.ARM)
        await self._on_all(lambda v: v.action.arm(), "to arm")

    async def _takeoff(self) -> None:
        self.transition(State.TAKEOFF)
        alt = self.mission.flight.takeoff_altitude
        await self._on_all(lambda v: v.action.takeoff(alt), "to take off")

        def up(sysid: int) -> bool:
            tel = self.vehicles[sysid].telemetry
            p = tel.position_enu
            return bool(tel.in_air) and p is not None and p[2] - self._ground_z[sysid] >= 0.9 * alt

        await self._wait_all(up, 30.0 + 2 * alt, "take-off altitude")

    async def _wait_all(self, pred: Callable[[int], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while True:
            pending = [s for s in self._active() if not pred(s)]
            if not pending:
                return
            if self._request is not None and self.state not in (State.LAND, State.RTL, State.HOLD):
                raise _EndFlight
            if time.monotonic() > deadline:
                raise MissionAbort(f"vehicle {pending[0]} did not reach {what} within {timeout:g} s")
            await asyncio.sleep(0.05)

    async def _enter_offboard(self) -> None:
        self.transition(State.OFFBOARD)

        async def start(v: Any) -> None:
            v.offboard.hold()
            await v.offboard.start(prestream=1.0)

        await self._on_all(start, "OFFBOARD")
        # an ACK is not the mode: wait until every vehicle's HEARTBEAT says OFFBOARD
        await self._wait_all(lambda s: self.vehicles[s].telemetry.mode == "OFFBOARD", 5.0, "OFFBOARD mode")

    async def _fly_phases(self) -> None:
        self.transition(State.MISSION)
        self._mission_t0 = time.monotonic()
        next_tick = time.monotonic()
        try:
            for phase in self.mission.flight.phases or ():
                self.phase_name = phase.name
                self.event("phase", f"phase {phase.name}")
                phase_t0 = time.monotonic()
                below_since: float | None = None
                while True:
                    self._supervise()  # while the telemetry is on its way: not in the pose's age
                    shift, launch = await self._fresh_telemetry(next_tick, self._launch)
                    next_tick += self.ts + shift  # the next tick's due time
                    await self._tick(launch, next_tick)
                    if self._request is not None:
                        return
                    if not self._active():
                        self.request("land", "no vehicle left in the mission")
                        return
                    now = time.monotonic()
                    in_phase = now - phase_t0
                    if phase.until_converged:
                        err = self.last_tick.get("tracking_error")
                        if err is not None and err <= phase.tolerance:
                            below_since = now if below_since is None else below_since
                            if now - below_since >= phase.hold:
                                self.event("phase", f"phase {phase.name} converged after {in_phase:.1f} s")
                                break
                        else:
                            below_since = None
                        if phase.timeout is not None and in_phase >= phase.timeout:
                            self.event("phase", f"phase {phase.name} timed out after {in_phase:.1f} s "
                                       f"(error {err})", level=logging.WARNING)
                            break
                    elif phase.duration is not None and in_phase >= phase.duration:
                        break
                    delay = next_tick - _WAKE_EARLY - time.monotonic()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    else:
                        next_tick = time.monotonic()  # overran: do not try to catch up in a burst
        finally:
            self.phase_name = ""

    async def _fresh_telemetry(self, due: float, start: Callable[[], T]) -> tuple[float, T]:
        """Wait until every vehicle in the problem has a pose received since ``due`` minus
        _FRESH_WINDOW, or half of them have had one for _FRESH_GRACE (at most Ts / 4 in all),
        then call ``start`` at once: from the callback of the arrival that completed the set,
        so the solve is under way while the event loop parses the rest of the burst (waking
        this coroutine first cost 1.2 ms at 50 vehicles).

        Returns (shift, what ``start`` returned). The shift is for the schedule: when half the
        poses had come, relative to ``due``, less _FRESH_LEAD, so the next tick is due just
        before the same telemetry comes again (0 on a timeout: telemetry missing is the
        failsafes' business, not the schedule's)."""
        states = [self.vehicles[s].telemetry.state for s in self._active() if self.tracks[s].in_problem]
        half = (len(states) + 1) // 2
        loop = asyncio.get_running_loop()
        now = time.monotonic()
        arrived = {id(s): now - a for s in states
                   if (a := s.age("local_position")) <= now - due + _FRESH_WINDOW}
        started: asyncio.Future = loop.create_future()

        def half_came() -> float:  # when the half-th pose arrived
            return sorted(arrived.values())[half - 1]

        def go() -> None:
            if not started.done():
                try:
                    started.set_result(start())
                except Exception as exc:  # not into the telemetry parser: to the mission loop
                    started.set_exception(exc)

        def land(state: Any) -> None:
            arrived[id(state)] = time.monotonic()
            if len(arrived) == len(states):
                go()
            elif len(arrived) == half:
                loop.call_later(_FRESH_GRACE, go)

        if len(arrived) == len(states):
            go()
        else:
            if len(arrived) >= half:
                loop.call_later(max(half_came() + _FRESH_GRACE - now, 0.0), go)
            for s in states:
                s.on_local_position = land
        try:
            await asyncio.wait_for(asyncio.shield(started), max(due + 0.25 * self.ts - now, 0.0))
        except asyncio.TimeoutError:
            go()  # start anyway; a no-op if an arrival did just before the timeout woke this
        finally:
            for s in states:
                s.on_local_position = None
        # started once: grace timers still pending find it started, so does a timeout that woke
        # this coroutine in the same loop pass as the arrival that started it
        complete = bool(states) and len(arrived) >= half
        shift = half_came() - due - _FRESH_LEAD if complete else 0.0
        return shift, started.result()

    def _snapshots(self) -> Snapshots:
        ids = tuple(s for s in self.ids if self.tracks[s].in_problem and not self.tracks[s].excluded)
        return Snapshots(ids, *world_states([self.vehicles[s].telemetry.state for s in ids]))

    def _supervise(self) -> None:
        """Per-vehicle failsafes before a tick: lost links, OFFBOARD left, geofence, battery."""
        lim = self.mission.limits
        for sysid in self._active():
            v, tr = self.vehicles[sysid], self.tracks[sysid]
            tel = v.telemetry
            lost = tel.age("heartbeat") > self.fs.lost_timeout
            if lost and not tr.link_lost:
                tr.link_lost = True
                self.event("failsafe", "link lost", sysid, logging.WARNING)
                if self.fs.actions.get("vehicle_lost", "drop") != "drop":
                    self._vehicle_action(sysid, self.fs.actions["vehicle_lost"], "link lost")
                    continue
            elif not lost and tr.link_lost:
                tr.link_lost = False
                self.event("rejoin", "link back", sysid)
            stale = tel.age("local_position") > self.fs.telemetry_timeout + self.fs.predict_time
            if tr.in_problem and stale:
                tr.in_problem = False
                self.event("vehicle_dropped", "telemetry stale: dropped from the problem", sysid,
                           logging.WARNING)
            elif not tr.in_problem and not stale and not tr.link_lost:
                if tel.mode == "OFFBOARD":
                    tr.in_problem = True
                    self.event("rejoin", "telemetry fresh again: back in the problem", sysid)
                elif not tr.reentering:
                    tr.reentering = True
                    asyncio.get_running_loop().create_task(self._reenter(sysid))
            if tr.in_problem and not stale and tel.mode not in ("OFFBOARD", "UNKNOWN"):
                # left OFFBOARD while we could hear it: the pilot or PX4 took over
                self.event("failsafe", f"left OFFBOARD (now {tel.mode})", sysid, logging.WARNING)
                act = self.fs.actions.get("offboard_lost", "drop")
                self._vehicle_action(sysid, act, f"left OFFBOARD for {tel.mode}")
                continue
            p = tel.position_enu
            if p is not None and lim.geofence is not None and not bool(lim.inside(np.asarray(p))):
                self.event("failsafe", f"outside the geofence at {np.round(p, 2).tolist()}", sysid,
                           logging.ERROR)
                self.request(self.fs.actions.get("geofence", "land"), f"vehicle {sysid} left the geofence")
            bat = tel.battery
            if math.isfinite(bat) and bat * 100 < self.fs.low_battery_percent:
                self.event("failsafe", f"battery low ({bat:.0%})", sysid, logging.ERROR)
                self.request(self.fs.actions.get("low_battery", "rtl"), f"vehicle {sysid} battery low")

    async def _reenter(self, sysid: int) -> None:
        """A vehicle whose link came back after PX4's offboard-loss failsafe: take it back."""
        v = self.vehicles[sysid]
        try:
            self.event("rejoin", f"re-entering OFFBOARD from {v.telemetry.mode}", sysid)
            v.offboard.hold()
            await v.offboard.start(prestream=1.0)
        except Exception as exc:
            self.event("failsafe", f"could not re-enter OFFBOARD: {exc}", sysid, logging.WARNING)
        finally:
            self.tracks[sysid].reentering = False

    def _exclude(self, sysid: int, why: str) -> None:
        tr = self.tracks[sysid]
        if not tr.excluded:
            tr.excluded = why
            tr.in_problem = False
            self.event("vehicle_dropped", f"left the mission: {why}", sysid, logging.WARNING)

    def _vehicle_action(self, sysid: int, action: str, why: str) -> None:
        self._exclude(sysid, why)
        if action == "drop":
            return
        v = self.vehicles[sysid]
        coro = {"hold": v.action.hold, "land": v.action.land, "rtl": v.action.rtl}[action]

        async def run() -> None:
            try:
                await coro()
            except Exception as exc:
                self.event("failsafe", f"{action} failed: {exc}", sysid, logging.ERROR)

        asyncio.get_running_loop().create_task(run())

    def _launch(self) -> Launch:
        """A tick's start, synchronous (it may run inside a telemetry callback): the reference,
        the snapshot and the solve request."""
        assert self._mission_t0 is not None
        # the setpoint acts after the solve: plan from the pose and the reference of that moment
        # (the one prepared last tick while it is on time: then only the QP's feedback phase runs)
        t = time.monotonic() - self._mission_t0 + self.control.lookahead
        planned, self._planned = self._planned, None
        if planned is not None and abs(planned[0] - t) <= 0.05 * self.ts:
            t, x_ref, u_ref = planned
        else:
            x_ref, u_ref = self.mission.reference(t, self.mission.horizon, self.ts)
        tick_start = time.perf_counter()
        snapshots = self._snapshots()
        lat: list[float] = []

        def act(setpoints: dict) -> None:  # from the solver pipe's reader, as the answer is read
            lat.extend(self._send(setpoints, snapshots, tick_start))

        return Launch(t, x_ref, u_ref, tick_start, snapshots,
                      self.control.submit(snapshots, x_ref, u_ref, t, act), lat)

    def _send(self, setpoints: dict, snapshots: Snapshots, tick_start: float) -> list[float]:
        """Stream the setpoints; returns their telemetry-to-setpoint latencies (the age of the pose
        used at the snapshot plus the time since)."""
        age = dict(zip(snapshots.ids, snapshots.age.tolist()))
        lat = []
        for sysid, (v_enu, yaw_rate) in setpoints.items():
            self.vehicles[sysid].offboard.set_velocity_enu(v_enu, yaw_rate, ttl=self.setpoint_ttl)
            if sysid in age:
                lat.append(age[sysid] + time.perf_counter() - tick_start)
        return lat

    async def _tick(self, launch: Launch, next_due: float) -> None:
        """The rest of one control period (``_launch`` started it); ``next_due``: when the next
        one is due (its reference is planned now)."""
        assert self._mission_t0 is not None
        t, x_ref, tick_start, snapshots = launch.t, launch.x_ref, launch.start, launch.snapshots
        out = await self.control.collect(launch.solve)
        lat = launch.latencies if out.acted else self._send(out.setpoints, snapshots, tick_start)
        if out.result is not None and out.result.ok:  # the next tick's preparation phase, now
            t_next = next_due - self._mission_t0 + self.control.lookahead  # not t + Ts: the lock moves ticks
            self._planned = (t_next, *self.mission.reference(t_next, self.mission.horizon, self.ts))
            self.control.prepare(self._planned[1], self._planned[2])
        self.ticks += 1
        res = out.result
        if out.deadline_miss:
            self._consecutive_misses += 1
            self.event("deadline_miss",
                       f"Net-MPC missed its deadline ({self.control.deadline_misses} so far)",
                       level=logging.WARNING)
            if self._consecutive_misses >= self.fs.max_deadline_misses:
                self.request(self.fs.actions.get("deadline_miss", "hold"),
                             f"{self._consecutive_misses} consecutive deadline misses")
        else:
            self._consecutive_misses = 0
        if res is not None and not res.ok:
            self.solver_failures += 1
            self._consecutive_failures += 1
            self.event("solver_failure", f"Net-MPC failed: {res.status}", level=logging.WARNING)
            if self._consecutive_failures >= self.fs.max_solver_failures:
                self.request(self.fs.actions.get("solver_failure", "hold"),
                             f"{self._consecutive_failures} consecutive solver failures")
        elif res is not None:
            self._consecutive_failures = 0
        desired = x_ref[:, 0]
        errs = np.linalg.norm(dq.translation(out.poses) - dq.translation(desired), axis=-1)
        for i, sysid in enumerate(self.ids):
            self.tracks[sysid].slot = dq.translation(desired[i])
            self.tracks[sysid].error = _finite(errs[i])
        finite = errs[np.isfinite(errs)]
        tracking = float(finite.max()) if finite.size else None
        formation = _formation_error(out.poses, desired, self.mission.graph.adjacency)
        u = np.zeros((len(self.ids), 6))
        for i, sysid in enumerate(self.ids):
            if sysid in out.setpoints:
                vel, yr = out.setpoints[sysid]
                u[i, 2], u[i, 3:] = yr, vel
        self.last_tick = {
            "t": t,
            "solve_time": out.wall_time,
            "tracking_error": tracking,
            "formation_error": formation,
            "status": "deadline_miss" if out.deadline_miss else (res.status if res is not None else "hold"),
            "latency": float(np.median(lat)) if lat else None,
        }
        self.flog.tick(
            t=t,
            tick=self.ticks,
            phase=self.phase_name,
            active=np.isfinite(out.poses[:, 0]),
            measured=out.poses,
            desired=desired,
            u=u,
            status=self.last_tick["status"],
            ok=bool(res.ok) if res is not None else False,
            solve_time=out.wall_time,
            deadline_miss=out.deadline_miss,
            latency=self.last_tick["latency"],
            latency_max=max(lat) if lat else None,
            slack=float(res.slack) if res is not None else None,
            cost=_finite(res.cost) if res is not None else None,
            prepared=bool(res.prepared) if res is not None else False,
            mpc_time=res.solve_time if res is not None else None,
            truth=self.truth() if self.truth is not None else None,
        )

    async def _finish(self, action: str) -> None:
        state = {"land": State.LAND, "rtl": State.RTL, "hold": State.HOLD}[action]
        self.transition(state, self.reason)
        await self._end_all(action)
        if action == "hold":
            # hold until the operator decides (dashboard / interrupt), then land
            deadline = time.monotonic() + self.hold_timeout
            self._request = None
            while time.monotonic() < deadline and self._request is None:
                await asyncio.sleep(0.1)
            action = self._request[0] if self._request and self._request[0] != "hold" else "land"
            self.transition({"land": State.LAND, "rtl": State.RTL}[action], "after hold")
            await self._end_all(action)
        await self._wait_landed()

    async def _end_all(self, action: str) -> None:
        async def one(sysid: int) -> None:
            v = self.vehicles[sysid]
            try:
                await {"hold": v.action.hold, "land": v.action.land, "rtl": v.action.rtl}[action]()
            except Exception as exc:
                self.event("failsafe", f"{action} refused: {exc}", sysid, logging.ERROR)
            v.offboard.hold()

        reachable = [s for s in self.ids if self.vehicles[s].telemetry.connected
                     and (self.vehicles[s].telemetry.armed or self.vehicles[s].telemetry.in_air)]
        await asyncio.gather(*(one(s) for s in reachable))

    async def _wait_landed(self) -> None:
        """Until every reachable vehicle is down and disarmed; the patience grows with height
        (PX4 descends at MPC_LAND_SPEED, 0.7 m/s by default)."""
        heights = [self.vehicles[s].telemetry.position_enu[2] - self._ground_z.get(s, 0.0)
                   for s in self.ids if self.vehicles[s].telemetry.position_enu is not None]
        timeout = 30.0 + max([0.0, *heights]) / 0.5
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            flying = [s for s in self.ids if self.vehicles[s].telemetry.connected
                      and (self.vehicles[s].telemetry.armed or self.vehicles[s].telemetry.in_air)]
            if not flying:
                self.event("landed", "all reachable vehicles landed and disarmed")
                return
            await asyncio.sleep(0.1)
        self.reason += f"; vehicles {flying} still armed after {timeout:.0f} s"
        self.event("landed", f"vehicles {flying} still armed after {timeout:.0f} s", level=logging.ERROR)

    async def _safe_stop(self) -> None:
        """After an abort: land whoever flies, disarm whoever sits armed on the ground."""
        for sysid in self.ids:
            v = self.vehicles[sysid]
            tel = v.telemetry
            if not tel.connected:
                continue
            try:
                if tel.in_air:
                    await v.action.land()
                elif tel.armed:
                    await v.action.disarm()
            except Exception as exc:
                self.event("failsafe", f"safe stop failed: {exc}", sysid, logging.ERROR)
        if any(self.vehicles[s].telemetry.in_air for s in self.ids):
            await self._wait_landed()

    def close(self) -> None:
        self.flog.close()


class _EndFlight(Exception):
    pass


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _origin(swarm: Any) -> list[float] | None:
    frame = getattr(swarm, "frame", None)
    if frame is None:
        return None
    o = frame.origin
    return [o.lat, o.lon, o.alt]


def _formation_error(poses: np.ndarray, desired: np.ndarray, adjacency: np.ndarray) -> float | None:
    """Worst relative-position error over graph edges: a rigid shift of the swarm costs nothing."""
    p, pd = dq.translation(poses), dq.translation(desired)
    worst = None
    for i, j in zip(*np.nonzero(np.triu(adjacency))):
        e = float(np.linalg.norm((p[i] - p[j]) - (pd[i] - pd[j])))
        if math.isfinite(e):
            worst = e if worst is None else max(worst, e)
    return worst
