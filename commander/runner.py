"""The mission runner: an explicit state machine that flies a connected swarm through a mission.

CONNECTED -> PREFLIGHT -> WARMUP -> ARM -> TAKEOFF -> OFFBOARD -> (mission phases) -> LAND |
RTL | HOLD -> DONE, with ABORTED from any state. Every transition and every failsafe is logged
(logging and the controller log). The Net-MPC runs once per Ts in its own process
(commander.control); telemetry and setpoint streaming live in the links' own tasks and never
wait for it.

Never worse than no commander (DESIGN section 7): an interrupt before take-off leaves every
vehicle disarmed on the ground; any exception ends in the safe stop; a mode the commander did
not command means a pilot or PX4 has the vehicle, and it is not commanded again until the
operator says ``rejoin``; a per-vehicle event acts on that vehicle; a vehicle outside the
problem stays an obstacle; a swarm-wide RTL or land is staggered (commander.staggered).

The runner holds the state machine and composes the parts that do the work:
commander.supervision (the per-vehicle failsafes and those on the solver), commander.dispatch
(a tick from telemetry to setpoints, and its schedule), commander.ending (hold, land, RTL, the
safe stop) and commander.status (what the dashboard and the summary show).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from commander import dq
from commander.adoption import Resume, take_back
from commander.control import ControlTick, StalePolicy
from commander.dispatch import Dispatch, Launch, aligned_due, schedule_next, sleep_until
from commander.ending import Ending
from commander.estimation import SwarmEstimator
from commander.flightlog import FlightLogWriter
from commander.interrupts import INTERRUPTED, Interrupts, hand_over
from commander.mission import Mission
from commander.netmpc import NetMpc
from commander.output import configure_attitude, hover_report
from commander.phase_sections import graph_at, netmpc_phases
from commander.plan_route import next_phase, plan_json
from commander.status import Summary, finite, formation_error, tick_ms, vehicle_status
from commander.supervision import PX4_OFFBOARD_LOSS, SolverWatch, Supervisor, VehicleTrack

log = logging.getLogger(__name__)

# Take-off counts as done this close below the altitude asked, when PX4 gives no mode change
# (its own take-off stops near, not at, the altitude: 1.8-3.0 m for 2.5 m seen on v1.16 SIH).
_TAKEOFF_TOLERANCE = 0.5  # m
_HOVER_LOG_TICKS = 50  # attitude mode: the hover thrust estimates go into the log every 50 ticks


# m: how far below the geofence floor a vehicle on the ground may read before arming (its vertical
# estimate's drift; the take-off rule tolerates the same)
_GROUND_DRIFT = 1.0


class State(enum.Enum):
    CONNECTED = "connected"
    PREFLIGHT = "preflight"
    WARMUP = "warmup"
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


# A later request replaces an earlier one only if it is more cautious: a land asked while an
# RTL is under way wins, a hold asked during a land does not.
SEVERITY = {"hold": 0, "rtl": 1, "land": 2}
# One group's vehicles (a mission's groups), each through the per-vehicle path; the others fly on.
GROUP_COMMANDS = ("land_group", "rtl_group", "hold_group", "rejoin_group")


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
        resume: Resume | None = None,
        mpc: NetMpc | None = None,
        aligned: bool = False,
    ) -> None:
        """``resume``: adopt a swarm in the air and go on from there (commander.adoption);
        ``mpc``: its Net-MPC, already built (``make_netmpc``); ``aligned``: ticks start at
        multiples of Ts of wall-clock time (vehicle agents: commander.agent), not on the
        telemetry's phase."""
        self.mission = mission
        self.aligned = aligned
        # wall-clock s of mission time 0, when a ground station gave one (vehicle agents: their
        # references then agree); None: mission time starts with the first phase
        self.mission_epoch: float | None = None
        # vehicle agents under a ground station: once ready, hover on the reference's start until
        # the station's epoch (it gives one when every agent is ready), and end each
        # until_converged phase k at the wall-clock time phase_ends[k] the station commands
        # (it decides when every vehicle has converged), not on this vehicle's own convergence
        self.station_epoch = False
        self.awaiting_epoch = False
        self.epoch_timeout = 120.0  # s a ready agent waits for the epoch before it aborts
        self.phase_ends: dict[int, float] | None = None
        self.resume = resume
        self.swarm = swarm
        self.ids = list(mission.ids)
        self.vehicles = {sysid: swarm.by_id(sysid) for sysid in self.ids}
        self.truth = truth
        self.fs = mission.failsafe
        self.ts = mission.ts
        # the longest the separation filter lets a vehicle fly one setpoint (PX4's COM_OF_LOSS_T)
        self.hold_time = mission.mpc_config(**(mpc_overrides or {})).hold_time
        self.hold_timeout = hold_timeout
        # a setpoint outlives the period it was made for and one more; a missed tick sends a
        # hold at once, so the TTL only matters if the commander itself stalls
        self.setpoint_ttl = float(mission.link.get("setpoint_ttl", 2.5 * self.ts))
        self.tlog_path = tlog_path
        self.rtcm: Any = None  # links.rtcm.RtcmRelay when --rtcm relays corrections (its age is shown)
        self.state = State.CONNECTED
        self.reason = ""
        self.phase_name = ""
        self.phase_index: int | None = None  # the flight phase flying now (None: none yet, or done)
        self.phase_t0: float | None = None  # its monotonic start
        self._plans: dict[float, dict[str, Any]] = {}  # dt -> the plan's JSON (GET /api/plan)
        self.tracks = {sysid: VehicleTrack(sysid) for sysid in self.ids}
        self.log_dir = Path(log_dir)
        self.flight_log_path = self.log_dir / "flight.jsonl"
        self.flog = FlightLogWriter(self.flight_log_path, flight_log_header(mission, _origin(swarm)))
        self.events: list[str] = []
        # the vehicles' identified velocity response (None: the paper's kinematics) and its
        # disturbance estimator (offset-free tracking)
        estimator = (SwarmEstimator.for_mission(mission)
                     if mission.response is not None and mission.estimator.enabled else None)
        # built in a thread at warm-up (about a second of CasADi): never on the event loop
        self.control = ControlTick(
            mpc if mpc is not None else (lambda: make_netmpc(mission, mpc_overrides)),
            self.ids,
            deadline=self.fs.deadline * self.ts,
            policy=StalePolicy(predict=self.fs.telemetry_timeout,
                               drop=self.fs.telemetry_timeout + self.fs.predict_time),
            hang_after=self.fs.solver_hang_timeout,
        )
        for v in self.vehicles.values():
            v.telemetry.lost_after = self.fs.lost_timeout
        self.supervisor = Supervisor(mission, self.vehicles, self.tracks, self.setpoint_ttl, self.event)
        self.solver_watch = SolverWatch(mission, self.control, self.event, self.request)
        self.dispatch = Dispatch(mission, self.vehicles, self.tracks, self.control, estimator,
                                 self.setpoint_ttl, self.supervisor.obstacles)
        # (adopted in the air: an end action means flying from the start)
        self.ending = Ending(mission, self.vehicles, self.tracks, self.event, took_off=resume is not None)
        self.ticks = 0
        self._tick_times: list[float] = []  # s, each mission tick's wall time (the summary's spread)
        self._latency_max = 0.0
        self._t0: float | None = None
        self._start = asyncio.Event()
        if not wait_for_start:
            self._start.set()
        self._request: tuple[str, str] | None = None  # (action, reason) asked by failsafe/operator
        self._requested = asyncio.Event()  # set with every request: waits end on it
        self._interrupts = Interrupts(self)
        self._body: asyncio.Future | None = None  # the flight's own task (run); a third interrupt cancels it
        self._ended_by = ""  # the request (failsafe, operator, interrupt) that ended the mission
        self._misses_before_mission = 0  # the warm-up's misses: not the mission's
        self._offboard_at: float | None = None
        self.first_tick_after_offboard: float | None = None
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
        """Ask the flight loop to end with ``action`` (hold/land/rtl). Every ask is logged; a
        later one replaces an earlier one only if it is more cautious (SEVERITY)."""
        old = self._request
        if old is None or SEVERITY[action] > SEVERITY[old[0]]:
            self._request = (action, reason)
            self.event("request", f"{action} requested: {reason}", level=logging.WARNING)
        else:
            self.event("request", f"{action} asked ({reason}); {old[0]} already under way",
                       level=logging.WARNING)
        self._requested.set()

    def interrupt(self) -> None:
        """Ctrl-C / SIGTERM (commander.interrupts): the first ends the flight (before take-off
        every vehicle stays disarmed on the ground; after, ``failsafe.interrupt``), the second is
        reported, the third hands every vehicle to PX4's LAND and ends the commander."""
        self._interrupts.press()

    @property
    def handed_over(self) -> bool:
        """A third interrupt ended the flight: the vehicles were left landing under PX4."""
        return self._interrupts.handing_over

    def _check_request(self) -> None:
        """Between the steps up to the mission: an ask ends the flight here."""
        if self._request is not None:
            raise _EndFlight

    # ------------------------------------------------------------------ operator interface
    async def command(self, name: str, vehicle: int | str | None = None) -> tuple[bool, str]:
        """The one command path for CLI, dashboard and scripts; ``vehicle``: a vehicle's id, or
        a group's name for GROUP_COMMANDS."""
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
                await self.ending.end_all(action)
            return True, f"{action} for all vehicles"
        if name == "rejoin_group":
            return await self._rejoin_group(vehicle)
        if name in GROUP_COMMANDS:
            return self._group_command(name.split("_")[0], vehicle)
        if name in ("land", "rejoin"):
            if vehicle is None:
                return False, f"{name} needs a vehicle id"
            if vehicle not in self.vehicles:
                raise LookupError(f"unknown vehicle {vehicle}")
        if name == "rejoin":
            if self.state != State.MISSION:
                return False, f"no mission phase to rejoin (state {self.state.value})"
            return await self.supervisor.rejoin(vehicle)
        if name == "land":
            self.supervisor.exclude(vehicle, "operator: land")
            try:
                await self.vehicles[vehicle].action.land()
            except Exception as exc:
                return False, str(exc)
            return True, f"vehicle {vehicle} landing"
        raise KeyError(name)

    def _group_command(self, action: str, group: Any) -> tuple[bool, str]:
        """``action`` (land, rtl, hold) for the vehicles of one group still in the mission, each
        through the per-vehicle path (Supervisor.send); the other groups fly on."""
        if not isinstance(group, str):
            return False, f"{action} for a group needs its name"
        g = self.mission.group(group)  # (LookupError naming the groups)
        if self.state != State.MISSION:
            return False, f"no mission phase flies (state {self.state.value}): {action} is for the swarm"
        ids = [s for s in g.ids if not self.tracks[s].excluded and self.tracks[s].ours]
        if not ids:
            return False, f"no vehicle of group {g.name} is left in the mission"
        for s in ids:
            self.supervisor.send(s, action, f"operator: {action} group {g.name}")
        return True, f"{action} for group {g.name} (vehicles {ids})"

    async def _rejoin_group(self, group: Any) -> tuple[bool, str]:
        """Take back a group that was held (or landed, taken, dropped: every vehicle of it out of
        the mission and still in the air), each as ``rejoin N`` does (Supervisor.rejoin, at once):
        OFFBOARD again, then the problem and the group's slots."""
        if not isinstance(group, str):
            return False, "rejoin for a group needs its name"
        g = self.mission.group(group)  # (LookupError naming the groups)
        if self.state != State.MISSION:
            return False, f"no mission phase to rejoin (state {self.state.value})"
        out = [s for s in g.ids if self.tracks[s].excluded]
        if not out:
            return False, f"every vehicle of group {g.name} is in the mission"
        answers = await asyncio.gather(*(self.supervisor.rejoin(s) for s in out))
        back = [s for s, (ok, _) in zip(out, answers) if ok]
        refused = "; ".join(msg for ok, msg in answers if not ok)
        if not back:
            return False, refused
        note = f" ({refused})" if refused else ""
        return True, f"group {g.name}: vehicles {back} back in the mission{note}"

    def status(self) -> dict[str, Any]:
        """A JSON-ready snapshot for the dashboard (cheap: no awaits)."""
        t = self.last_tick.get("t")  # (the graph in force: a phase may set its own)
        edges = [[a, b] for a, b in graph_at(self.mission, -1.0 if t is None else t).edges]
        d = self.last_tick.get("disturbance")  # (per vehicle, in self.ids' order, or None)
        rtcm = self.rtcm.age() if self.rtcm is not None else None
        vehicles = [vehicle_status(self.vehicles[sysid], self.tracks[sysid], None if d is None else d[i],
                                   self.fs.telemetry_timeout, self.state == State.MISSION, rtcm)
                    for i, sysid in enumerate(self.ids)]
        return {
            "mission": self.mission.name,
            "phase": self.phase_name or self.state.value,
            "next_phase": self._next_phase(),
            "state": self.state.value,
            "elapsed": self.elapsed,
            "started": self._start.is_set(),
            "done": self.state in (State.DONE, State.ABORTED),
            "vehicles": vehicles,
            "edges": edges,
            "groups": {g.name: list(g.ids) for g in self.mission.groups},
            "tick": {"deadline": self.control.deadline, "deadline_misses": self.control.deadline_misses,
                     **self.last_tick},
            "report": self.report_dir,
        }

    def _next_phase(self) -> dict[str, Any] | None:
        """The phase after this one, and in how many s it starts when the current one has a fixed
        duration; before the flight phases, the first (no time); after them, None."""
        phases = self.mission.flight.phases or ()
        if self.phase_index is None and self.state in (State.DONE, State.ABORTED, State.MISSION):
            return None
        in_phase = None if self.phase_t0 is None else time.monotonic() - self.phase_t0
        return next_phase(phases, self.phase_index, in_phase)

    def plan(self, dt: float = 0.5) -> dict[str, Any]:
        """The mission's route and phases for the dashboard, computed once per ``dt``."""
        if dt not in self._plans:
            self._plans[dt] = plan_json(self.mission, dt)
        return self._plans[dt]

    # ------------------------------------------------------------------ flight
    async def run(self) -> Summary:
        """The flight, in its own task: a third interrupt cancels it and hands the vehicles to
        PX4's LAND (commander.interrupts)."""
        self._body = asyncio.ensure_future(self._run())
        try:
            return await self._body
        except asyncio.CancelledError:
            if not self.handed_over:
                raise
        landing = await hand_over(self.ending)
        self.reason = f"{INTERRUPTED} three times: vehicles {landing} left landing under PX4's LAND"
        self._ended_by = INTERRUPTED
        self.transition(State.DONE, self.reason)
        return self.summary()

    async def _run(self) -> Summary:
        self._t0 = time.monotonic()
        self.event("state", f"mission {self.mission.name} with vehicles {self.ids}")
        end = self.mission.flight.end
        try:
            await self._start.wait()
            try:
                if self.resume is None:
                    await self._preflight()
                    await self._warm_up()
                    await self._arm()
                    await self._takeoff()
                    await self._enter_offboard()
                else:
                    self.event("adopt", f"adopting the swarm: {self.resume.describe(self.mission)}")
                    await take_back(self)
                await self._await_ready()
                await self._fly_phases()
            except _EndFlight:
                pass
            if self._request is not None:
                end, self.reason = self._request
                self._ended_by = self.reason
            else:
                self.reason = "mission complete"
            if self.ending.took_off:
                await self._finish(end)
            else:
                await self.ending.disarm_all()
            self.transition(State.DONE, self.reason)
        except MissionAbort as exc:
            self.reason = str(exc)
            self.event("abort", self.reason, level=logging.ERROR)
            await self._safe_stop()
            self.transition(State.ABORTED, self.reason)
        except asyncio.CancelledError:
            if self.handed_over:  # (run hands the vehicles to PX4's LAND at once: no staggered stop)
                raise
            self.reason = "cancelled"
            await asyncio.shield(self._safe_stop())
            self.transition(State.ABORTED, self.reason)
            raise
        except Exception as exc:  # a bug or the machine (a full disk): never abandon the swarm
            log.exception("unexpected error in state %s: safe stop", self.state.value)
            self.reason = f"unexpected error in {self.state.value}: {type(exc).__name__}: {exc}"
            self.event("abort", self.reason, level=logging.ERROR)
            await self._safe_stop()
            self.transition(State.ABORTED, self.reason)
        finally:
            self.control.close()
        return self.summary()

    def summary(self) -> Summary:
        return Summary(
            mission=self.mission.name,
            state=self.state.value,
            reason=self.reason,
            ticks=self.ticks,
            deadline_misses=self.control.deadline_misses - self._misses_before_mission,
            solver_failures=self.solver_watch.failures,
            flight_log=str(self.flight_log_path),
            tlog=self.tlog_path,
            events=list(self.events),
            final_error=self.last_tick.get("tracking_error"),
            failsafe=self._ended_by,
            first_tick_after_offboard=self.first_tick_after_offboard,
            tick_ms=tick_ms(self._tick_times),
            latency_ms=self._latency_max * 1e3 if self._tick_times else None,
        )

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
        if lim.geofence is not None:
            # on the ground PX4's vertical estimate drifts by up to a metre (0.4-0.6 m in the
            # recorded SITL flights): a floor at the ground must not fail a grounded vehicle
            q = np.array(p, float)
            floor = float(lim.geofence[0][2])
            if floor - _GROUND_DRIFT <= q[2] < floor:
                q[2] = floor
            if not bool(lim.inside(q)):
                return f"outside the geofence at {np.round(p, 2).tolist()}"
        return None

    async def _preflight(self) -> None:
        """Wait (like a pilot, up to connect_timeout) until every vehicle passes its checks:
        PX4 reports pre-arm failures for several seconds after boot."""
        self.transition(State.PREFLIGHT)
        deadline = time.monotonic() + self.fs.connect_timeout
        while True:
            self._check_request()
            problems = {s: self._preflight_problem(s) for s in self.ids}
            bad = {s: why for s, why in problems.items() if why}
            if not bad:
                break
            if time.monotonic() > deadline:
                sysid, why = next(iter(bad.items()))
                raise MissionAbort(f"vehicle {sysid} failed pre-flight checks: {why}")
            await self._pause(0.2)
        loss = [_offboard_loss_problem(s, self.vehicles[s], self.hold_time) for s in self.ids]
        for problem in filter(None, await asyncio.gather(*loss)):
            raise MissionAbort(problem)
        self.event("preflight", "pre-flight checks passed for all vehicles")

    async def _warm_up(self) -> None:
        """Build the Net-MPC and solve once, on the ground: the build (CasADi, the native code)
        must not happen in flight, nor starve the setpoint streams that OFFBOARD depends on."""
        self.transition(State.WARMUP)
        x_ref, u_ref = self.mission.reference(0.0, self.mission.horizon, self.ts)
        t0 = time.monotonic()
        res = await self._unless_requested(self.control.warm_up(self.dispatch.snapshots(), x_ref, u_ref))
        self.event("warmup", f"Net-MPC built and solved once in {time.monotonic() - t0:.1f} s "
                   f"({res.status}, {res.solve_time * 1e3:.0f} ms)")
        if not res.ok:
            raise MissionAbort(f"Net-MPC warm-up failed: {res.status}")
        t0 = time.monotonic()
        await self._unless_requested(self.control.prebuild())
        phases = len(self.mission.segments)  # (each phase's own graph and limits: built now, not in flight)
        self.event("warmup", f"problems for every vehicle leaving built in {time.monotonic() - t0:.1f} s"
                   + (f", for the mission's graph and limits and {phases} phase structure(s)"
                      if phases else ""))
        await self._unless_requested(self.control.realtime())  # (only now: a build is seconds of CPU)
        self._check_request()

    async def _unless_requested(self, coro: Any) -> Any:
        """``coro``'s result, or _EndFlight as soon as an end is requested."""
        task = asyncio.ensure_future(coro)
        asked = asyncio.ensure_future(self._requested.wait())
        try:
            await asyncio.wait({task, asked}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            asked.cancel()
        if not task.done():
            task.cancel()
            raise _EndFlight
        return task.result()

    async def _pause(self, seconds: float) -> None:
        """Sleep, cut short by a request."""
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._requested.wait(), seconds)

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

        async def arm(v: Any) -> None:
            await v.action.arm()
            self.ending.armed_at[v.sysid] = time.monotonic()

        await self._on_all(arm, "to arm")
        self._check_request()  # asked while arming: Ending.disarm_all follows

    async def _takeoff(self) -> None:
        """PX4's take-off, done when PX4 says so: it leaves AUTO.TAKEOFF (for AUTO.LOITER) once
        near the altitude it flies to, which may be a metre off ours. Failing that signal, the
        height above PX4's own HOME_POSITION (set at arming, so a vertical estimate that drifted
        on the ground drifted the home with it) within a tolerance of the altitude asked. A
        vehicle that stays below half of it is still caught."""
        self.transition(State.TAKEOFF)
        alt = self.mission.flight.takeoff_altitude
        self.ending.took_off = True
        await self._on_all(lambda v: v.action.takeoff(alt), "to take off")

        def up(sysid: int) -> bool:
            tel, tr = self.vehicles[sysid].telemetry, self.tracks[sysid]
            tr.saw_takeoff = tr.saw_takeoff or tel.mode == "AUTO.TAKEOFF"
            return takeoff_done(tel.in_air, tel.mode, tr.saw_takeoff, tel.height_above_home, alt)

        await self._wait_all(up, 30.0 + 2 * alt, "take-off altitude")

    async def _wait_all(self, pred: Callable[[int], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while True:
            pending = [s for s in self.supervisor.active() if not pred(s)]
            if not pending:
                return
            self._check_request()
            if time.monotonic() > deadline:
                s = pending[0]
                tel = self.vehicles[s].telemetry
                raise MissionAbort(f"vehicle {s} did not reach {what} within {timeout:g} s (mode {tel.mode}, "
                                   f"{tel.height_above_home:.2f} m above home, {tel.landed_state})")
            await asyncio.sleep(0.05)

    async def _enter_offboard(self) -> None:
        self.transition(State.OFFBOARD)

        async def start(v: Any) -> None:
            v.offboard.hold_velocity()  # (attitude mode too: OFFBOARD starts from a velocity hold)
            if self.mission.attitude is not None:
                await configure_attitude(v, self.mission.attitude)
            await v.offboard.start(prestream=1.0)

        await self._on_all(start, "OFFBOARD")
        # an ACK is not the mode: wait until every vehicle's HEARTBEAT says OFFBOARD
        await self._wait_all(lambda s: self.vehicles[s].telemetry.mode == "OFFBOARD", 5.0, "OFFBOARD mode")
        self._offboard_at = time.monotonic()

    async def _await_ready(self) -> None:
        """The first phase starts once the Net-MPC has answered a tick on the measured state within
        its deadline. Until then the vehicles hover in OFFBOARD; those ticks' misses are not the
        mission's. A solver that cannot meet the deadline (an uncompiled fallback on a slow
        machine) never flies the mission: after ``failsafe.ready_timeout`` the flight aborts."""
        self.phase_name = "ready"
        self.dispatch.mission_t0 = self._mission_t0()
        deadline = time.monotonic() + self.fs.ready_timeout
        next_tick = self._first_due()
        said = False
        try:
            while True:
                next_tick = await self._period(next_tick)
                self._check_request()
                out = self.last_tick
                if out.get("ok") and not out.get("deadline_miss"):
                    assert self._offboard_at is not None
                    self.first_tick_after_offboard = time.monotonic() - self._offboard_at
                    self.event("ready", f"Net-MPC answered on time {self.first_tick_after_offboard:.2f} s "
                               f"after OFFBOARD ({out['solve_time'] * 1e3:.1f} ms)")
                    break
                if not said:
                    self.event("ready", "hovering in OFFBOARD until the Net-MPC answers a tick on time "
                               f"({out.get('status')})")
                    said = True
                if time.monotonic() > deadline:
                    raise MissionAbort(f"Net-MPC not ready within {self.fs.ready_timeout:g} s of OFFBOARD: "
                                       f"last tick {out.get('status')} in {_ms(out.get('solve_time'))} ms, "
                                       f"deadline {self.control.deadline * 1e3:.0f} ms")
                next_tick = await sleep_until(next_tick)
            if self.station_epoch:
                await self._await_epoch(next_tick)
        finally:
            self._misses_before_mission = self.control.deadline_misses
            self.solver_watch.consecutive_misses = 0
            self.dispatch.planned = None

    async def _await_epoch(self, next_tick: float) -> None:
        """Hover on the reference at mission time 0 until the ground station's epoch: the agents
        ready first do not start a moving reference while the others still climb."""
        self.awaiting_epoch = True
        self.event("ready", "waiting for the ground station's mission epoch")
        deadline = time.monotonic() + self.epoch_timeout
        try:
            while self.mission_epoch is None or time.time() < self.mission_epoch - 0.5 * self.ts:
                if time.monotonic() > deadline:
                    raise MissionAbort("no mission epoch from the ground station within "
                                       f"{self.epoch_timeout:g} s")
                next_tick = await sleep_until(next_tick)
                self.dispatch.mission_t0 = time.monotonic()
                next_tick = await self._period(next_tick)
                self._check_request()
        finally:
            self.awaiting_epoch = False

    def _mission_t0(self) -> float:
        """The monotonic time of mission time 0: now (less an adoption's resumed time), or the
        ground station's epoch."""
        if self.mission_epoch is not None:
            return time.monotonic() - (time.time() - self.mission_epoch)
        return time.monotonic() - self._resumed_t()

    def _resumed_t(self) -> float:
        """The mission time an adopted flight's reference goes on from (0 for a new flight)."""
        return 0.0 if self.resume is None else max(self.resume.t - self.control.lookahead, 0.0)

    async def _fly_phases(self) -> None:
        self.transition(State.MISSION)
        self.dispatch.mission_t0 = self._mission_t0()
        next_tick = self._first_due()
        first, spent = (0, 0.0) if self.resume is None else (self.resume.phase, self.resume.spent)
        try:
            for k, phase in enumerate(self.mission.flight.phases or ()):
                if k < first:
                    continue
                self.phase_name, self.phase_index = phase.name, k
                self.event("phase", f"phase {phase.name}" + (f" ({spent:.1f} s in)" if spent else ""))
                seg = next((g for g in self.mission.segments if g.index == k), None)
                if seg is not None:  # (the solver changes structure at the phase's mission time)
                    self.event("structure", f"phase {phase.name}: the Net-MPC's graph {seg.graph.name} "
                               f"({len(seg.graph.edges)} edges) and limits (d_min {seg.limits.d_min}, v_max "
                               f"{list(seg.limits.v_max)}) from t = {seg.start:.1f} s")
                phase_t0 = time.monotonic() - spent
                self.phase_t0 = phase_t0
                spent = 0.0
                below_since: float | None = None
                while True:
                    next_tick = await self._period(next_tick)
                    if self._request is not None:
                        return
                    if not self.supervisor.active():
                        self.request("land", "no vehicle left in the mission")
                        return
                    now = time.monotonic()
                    in_phase = now - phase_t0
                    if phase.until_converged and self.phase_ends is not None:
                        end = self.phase_ends.get(k)
                        if end is not None and time.time() >= end - 0.5 * self.ts:
                            self.event("phase", f"phase {phase.name} ended by the ground station after "
                                       f"{in_phase:.1f} s")
                            break
                        if phase.timeout is not None and in_phase >= phase.timeout:
                            self.event("phase", f"phase {phase.name} timed out after {in_phase:.1f} s "
                                       "(no end from the ground station)", level=logging.WARNING)
                            break
                    elif phase.until_converged:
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
                    next_tick = await sleep_until(next_tick)
        finally:
            self.phase_name, self.phase_index, self.phase_t0 = "", None, None

    async def _period(self, due: float) -> float:
        """One control period due at ``due``: the failsafes first (while the telemetry is on its
        way: not in the pose's age), then the tick on fresh telemetry. Returns when the next is due."""
        self._supervise()
        shift, launch = await self.dispatch.fresh(due, self.dispatch.launch)
        if self.aligned:  # (the next wall-clock multiple of Ts: every agent's next tick)
            next_due = aligned_due(due + 0.5 * self.ts, self.ts)
        else:
            next_due = schedule_next(due, shift, self.ts)
        await self._tick(launch, next_due)
        return next_due

    def _first_due(self) -> float:
        now = time.monotonic()
        return aligned_due(now, self.ts) if self.aligned else now

    def _supervise(self) -> None:
        """The per-vehicle failsafes (Supervisor.check); the mission ends only when no vehicle is
        left in it."""
        self.supervisor.check()
        if self.state == State.MISSION and not self.supervisor.active():
            self.request("land", "no vehicle left in the mission")

    async def _tick(self, launch: Launch, next_due: float) -> None:
        """The rest of one control period (Dispatch.launch started it); ``next_due``: when the next
        one is due (its reference is planned now)."""
        t, x_ref = launch.t, launch.x_ref
        out, lat = await self.dispatch.collect(launch, next_due)
        self.ticks += 1
        if self.mission.attitude is not None and self.ticks % _HOVER_LOG_TICKS == 0:
            self.event("hover_thrust", hover_report(self.vehicles))
        res = out.result
        counted = self.phase_name != "ready"  # the warm-up's ticks are not the mission's
        if counted and out.wall_time is not None:
            self._tick_times.append(out.wall_time)
            if lat:
                self._latency_max = max(self._latency_max, max(lat))
        self.solver_watch.check(out, counted)
        desired = x_ref[:, 0]
        errs = np.linalg.norm(dq.translation(out.poses) - dq.translation(desired), axis=-1)
        for i, sysid in enumerate(self.ids):
            self.tracks[sysid].slot = dq.translation(desired[i])
            self.tracks[sysid].error = finite(errs[i])
        measured = errs[np.isfinite(errs)]
        tracking = float(measured.max()) if measured.size else None
        formation = formation_error(out.poses, desired, graph_at(self.mission, t).adjacency)
        u = self.dispatch.flown(out)
        estimator = self.dispatch.estimator
        disturbance = None if estimator is None else estimator.d.tolist()
        self.last_tick = {
            "t": t,
            "solve_time": out.wall_time,
            "tracking_error": tracking,
            "formation_error": formation,
            "status": "deadline_miss" if out.deadline_miss else (
                res.status if res is not None else (out.note or "hold")),
            "ok": bool(res.ok) if res is not None else False,
            "deadline_miss": out.deadline_miss,
            "latency": float(np.median(lat)) if lat else None,
            "disturbance": disturbance,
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
            cost=finite(res.cost) if res is not None else None,
            prepared=bool(res.prepared) if res is not None else False,
            mpc_time=res.solve_time if res is not None else None,
            disturbance=disturbance,
            truth=self.truth() if self.truth is not None else None,
        )

    async def _finish(self, action: str) -> None:
        state = {"land": State.LAND, "rtl": State.RTL, "hold": State.HOLD}[action]
        self.transition(state, self.reason)
        await self.ending.end_all(action)
        if action == "hold":
            # hold until the operator decides (dashboard / interrupt), then land
            deadline = time.monotonic() + self.hold_timeout
            self._request = None
            self._requested.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._requested.wait(), max(deadline - time.monotonic(), 0.0))
            action = self._request[0] if self._request and self._request[0] != "hold" else "land"
            self.transition({"land": State.LAND, "rtl": State.RTL}[action], "after hold")
            await self.ending.end_all(action)
        note = await self.ending.wait_landed()
        self.reason += note

    async def _safe_stop(self) -> None:
        """After an abort or an error (Ending.safe_stop)."""
        note = await self.ending.safe_stop()
        self.reason += note

    def close(self) -> None:
        self.flog.close()


class _EndFlight(Exception):
    pass


def flight_log_header(mission: Mission, origin: list[float] | None) -> dict[str, Any]:
    """The controller log's header fields of ``mission`` (a ground station of vehicle agents
    writes the same log: commander.agent.station_log)."""
    return {
        "mission": mission.name,
        "source": mission.source,
        "ids": list(mission.ids),
        "ts": mission.ts,
        "horizon": mission.horizon,
        "adjacency": mission.graph.adjacency.tolist(),
        "pinned": mission.graph.pinned.tolist(),
        "origin": origin,
        "d_max": mission.limits.d_max,
        "d_min": mission.limits.d_min,
        "v_max": list(mission.mpc.v_max),  # the input bound (attitude mode: the acceleration box)
        "yaw_rate_max": mission.limits.yaw_rate_max,
        "setpoints": mission.link.get("setpoints", "velocity"),
        "groups": {g.name: list(g.ids) for g in mission.groups},
    }


def make_netmpc(mission: Mission, mpc_overrides: dict[str, Any] | None = None) -> NetMpc:
    """The mission's Net-MPC, with the vehicles' identified response if it has one (about a
    second of CasADi holding the interpreter: callers build it in a thread)."""
    ids = list(mission.ids)
    response = None if mission.response is None else [mission.response.enu_axes(s) for s in ids]
    graph, over = mission.graph, mpc_overrides or {}
    return NetMpc(mission.mpc_config(**over), graph.adjacency, graph.pinned, ids,
                  response=response, response_kind=mission.estimator.kind,
                  phases=netmpc_phases(mission, **over))


async def _offboard_loss_problem(sysid: int, vehicle: Any, hold: float) -> str | None:
    """Why the vehicle may fly a stalled commander's last setpoint longer than the separation
    filter allows for (its COM_OF_LOSS_T over ``hold``), or None. Unread: PX4's default is taken."""
    try:
        loss = await vehicle.action.get_param("COM_OF_LOSS_T")
    except Exception as exc:  # a vehicle that does not answer parameter reads: PX4's default
        log.warning("vehicle %d: COM_OF_LOSS_T unread (%s): taken as PX4's default %g s", sysid, exc,
                    PX4_OFFBOARD_LOSS)
        loss = PX4_OFFBOARD_LOSS
    if loss > hold + 1e-6:
        return (f"vehicle {sysid}: COM_OF_LOSS_T is {loss:g} s, longer than controller.hold_time "
                f"({hold:g} s): a stalled commander's last setpoint would be flown longer than the "
                f"separation filter allows for; set controller.hold_time: {loss:g} in the mission or "
                "lower COM_OF_LOSS_T")
    return None


def takeoff_done(in_air: bool, mode: str, saw_takeoff: bool, height: float, altitude: float) -> bool:
    """PX4's take-off is done: in the air, at least half way up (``height`` above PX4's home),
    and either PX4 has left AUTO.TAKEOFF for its hold, or the vehicle is within
    _TAKEOFF_TOLERANCE of ``altitude``."""
    if not in_air or not (math.isfinite(height) and height >= 0.5 * altitude):
        return False
    return (saw_takeoff and mode in ("AUTO.LOITER", "AUTO.HOLD")) or height >= altitude - _TAKEOFF_TOLERANCE


def _ms(x: Any) -> str:
    return "-" if x is None else f"{x * 1e3:.0f}"


def _origin(swarm: Any) -> list[float] | None:
    frame = getattr(swarm, "frame", None)
    if frame is None:
        return None
    o = frame.origin
    return [o.lat, o.lon, o.alt]
