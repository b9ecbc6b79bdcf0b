"""One control period's way from telemetry to setpoints, and the tick schedule that keeps it
phase-locked to the telemetry.

A tick starts on fresh telemetry (``fresh_telemetry``), from the callback of the pose that
completed the set; its start (Dispatch.launch) is synchronous so that it may run there: the
reference, the snapshot, the estimator's update and the solve request. The answer's setpoints
are streamed as the solver pipe's reader reads them, or at the latest when the tick collects
it (Dispatch.collect), which also prepares the next tick's reference.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from commander import dq
from commander.control import ControlTick, Snapshots, Submitted, TickOutcome
from commander.estimation import SwarmEstimator
from commander.mission import Mission
from commander.netmpc.response import estimator_state
from commander.output import HoverHandover, braking, flown_input, send_setpoint
from commander.period_velocity import PeriodVelocity
from commander.supervision import VehicleTrack
from links.state import period_samples, world_position_sigma, world_states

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
# The schedule moves by at most this much a tick towards the telemetry's phase (schedule_next): a
# burst lost or late shifts one tick's start by up to a stream period, and followed whole it
# moved every later tick, never back (a pose before the due time is only fresh within
# _FRESH_WINDOW): the 30-minute soak ran 8711 ticks in 1800 s (mean period 206.7 ms), not 9000.
_LOCK_STEP = 0.002  # s
# The sleep before a tick ends this much before its due time: epoll rounds its timeout up to
# the next millisecond, and the failsafe checks run before the wait (at 50 vehicles the wait
# began 1.6 ms late, while the burst it waits for was already arriving).
_WAKE_EARLY = 0.002  # s
# m: the least white noise a raw position sample is taken to carry when the estimator tracks the
# position. PX4's stream measures 0 (links/smoothing.py); its samples are then trusted to this
POSITION_NOISE_MIN = 0.002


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


def schedule_next(due: float, shift: float, ts: float) -> float:
    """The next tick's due time after one due at ``due`` whose telemetry came ``shift`` after
    it (fresh_telemetry): one Ts later, moved towards that phase by at most _LOCK_STEP."""
    return due + ts + min(max(shift, -_LOCK_STEP), _LOCK_STEP)


def aligned_due(after: float, ts: float) -> float:
    """The first monotonic time at or after ``after`` that is a multiple of ``ts`` in wall-clock
    time: processes whose clocks agree (NTP, PTP, GPS time) then tick together (vehicle agents)."""
    wall = time.time() + (after - time.monotonic())
    return after + (math.ceil(wall / ts) * ts - wall)


async def sleep_until(due: float) -> float:
    """Sleep until just before ``due`` (_WAKE_EARLY); returns the due time, or now if the tick
    overran it: the schedule does not try to catch up in a burst."""
    delay = due - _WAKE_EARLY - time.monotonic()
    if delay > 0:
        await asyncio.sleep(delay)
        return due
    return time.monotonic()


async def fresh_telemetry(states: list[Any], due: float, ts: float,
                          start: Callable[[], T]) -> tuple[float, T]:
    """Wait until every vehicle state in ``states`` (those in the problem) has a pose received
    since ``due`` minus _FRESH_WINDOW, or half of them have had one for _FRESH_GRACE (at most
    ``ts`` / 4 in all), then call ``start`` at once: from the callback of the arrival that
    completed the set, so the solve is under way while the event loop parses the rest of the
    burst (waking this coroutine first cost 1.2 ms at 50 vehicles).

    Returns (shift, what ``start`` returned). The shift is for the schedule: when half the
    poses had come, relative to ``due``, less _FRESH_LEAD, so the next tick is due just
    before the same telemetry comes again (0 on a timeout: telemetry missing is the
    failsafes' business, not the schedule's)."""
    half = (len(states) + 1) // 2
    loop = asyncio.get_running_loop()
    now = time.monotonic()
    arrived = {id(s): now - a for s in states
               if (a := s.arrival_age("local_position")) <= now - due + _FRESH_WINDOW}
    started: asyncio.Future = loop.create_future()

    def half_came() -> float:  # when the half-th pose arrived
        return sorted(arrived.values())[half - 1]

    def go() -> None:
        if not started.done():
            try:
                started.set_result(start())
            except Exception as exc:  # not into the telemetry parser: to the mission loop
                started.set_exception(exc)

    def arrive(state: Any) -> None:  # a pose arrived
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
            s.on_local_position = arrive
    try:
        await asyncio.wait_for(asyncio.shield(started), max(due + 0.25 * ts - now, 0.0))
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


class Dispatch:
    """The ticks' inputs and outputs over the runner's vehicles, with what carries from one
    tick to the next: the mission clock, the reference prepared for the next tick and the
    commands last sent (the disturbance estimator's input). ``obstacles``: the vehicles outside
    the problem, asked at every tick's start (Supervisor.obstacles)."""

    def __init__(self, mission: Mission, vehicles: dict[int, Any], tracks: dict[int, VehicleTrack],
                 control: ControlTick, estimator: SwarmEstimator | None, setpoint_ttl: float,
                 obstacles: Callable[[], np.ndarray | None]) -> None:
        self.mission = mission
        self.ids = list(mission.ids)
        self.ts = mission.ts
        self.vehicles = vehicles
        self.tracks = tracks
        self.control = control
        self.estimator = estimator
        self.setpoint_ttl = setpoint_ttl
        self.obstacles = obstacles
        self.attitude = mission.attitude is not None
        self.mission_t0: float | None = None  # monotonic s at mission time 0 (set by the runner)
        self.planned: tuple[float, np.ndarray, np.ndarray] | None = None  # next tick (t, x_ref, u_ref)
        self.u_sent = np.zeros((len(self.ids), 4))  # last commands sent: east, north, up, yaw rate
        self._sent_at: float | None = None  # monotonic s the last setpoints went to the streams
        self._estimated_at: float | None = None
        # the estimator measures the period's mean velocity (commander/period_velocity.py): in
        # attitude mode by default, in velocity mode when the mission's estimator.measurement says so
        period_mean = estimator is not None and mission.estimator.period_mean(self.attitude)
        self.period_velocity = PeriodVelocity(len(self.ids), self.ts) if period_mean else None
        # or it measures the period's raw samples and tracks the position (estimation, ``position``)
        self.tracks_position = estimator is not None and mission.estimator.tracks_position
        self._since = np.zeros(len(self.ids), int)  # ms: each vehicle's newest raw sample taken
        self.hover_handover = HoverHandover(len(self.ids)) if self.attitude else None

    def problem(self) -> tuple[int, ...]:
        """The vehicles fed to the Net-MPC: in the mission and in the problem."""
        return tuple(s for s in self.ids if self.tracks[s].in_problem and not self.tracks[s].excluded)

    def snapshots(self) -> Snapshots:
        ids = self.problem()
        states = [self.vehicles[s].telemetry.state for s in ids]
        return Snapshots(ids, *world_states(states), sigma=world_position_sigma(states))

    async def fresh(self, due: float, start: Callable[[], T]) -> tuple[float, T]:
        """``fresh_telemetry`` over the vehicles in the problem."""
        states = [self.vehicles[s].telemetry.state for s in self.problem()]
        return await fresh_telemetry(states, due, self.ts, start)

    def launch(self) -> Launch:
        """A tick's start, synchronous (it may run inside a telemetry callback): the reference,
        the snapshot and the solve request."""
        assert self.mission_t0 is not None
        # the setpoint acts after the solve: plan from the pose and the reference of that moment
        # (the one prepared last tick while it is on time: then only the QP's feedback phase runs)
        t = time.monotonic() - self.mission_t0 + self.control.lookahead
        planned, self.planned = self.planned, None
        if planned is not None and abs(planned[0] - t) <= 0.05 * self.ts:
            t, x_ref, u_ref = planned
        else:
            x_ref, u_ref = self.mission.reference(t, self.mission.horizon, self.ts)
        tick_start = time.perf_counter()
        snapshots = self.snapshots()
        response = self.estimate(snapshots)
        if self.tracks_position:
            snapshots = self.tracked(snapshots)
        lat: list[float] = []

        def act(setpoints: dict) -> None:  # from the solver pipe's reader, as the answer is read
            lat.extend(self.send(setpoints, snapshots, tick_start))

        return Launch(t, x_ref, u_ref, tick_start, snapshots,
                      self.control.submit(snapshots, x_ref, u_ref, t, act, self.obstacles(), response), lat)

    def estimate(self, snapshots: Snapshots) -> tuple[np.ndarray, np.ndarray] | None:
        """The estimator's update with the last period's commands and the measured velocities:
        the response state and disturbance the Net-MPC predicts from (None without a response)."""
        if self.estimator is None:
            return None
        snaps = snapshots if snapshots.ids == tuple(self.ids) else snapshots.select(self.ids)
        yaw_rate = np.zeros(len(self.ids)) if snaps.yaw_rate is None else snaps.yaw_rate
        now = time.monotonic()
        velocity, age = snaps.velocity, snaps.age
        if self.hover_handover is not None:  # (before the update: the period was flown on the new one)
            streamers = [getattr(self.vehicles[s].offboard, "streamer", None) for s in self.ids]
            self.hover_handover.apply(self.estimator, [getattr(st, "hover", None) for st in streamers])
        position: tuple = ()
        if self.period_velocity is not None:
            velocity, age = self.period_velocity.measure(now, dq.translation(snaps.pose), velocity, age)
            age = np.column_stack([age, age, age, snaps.age])  # (the yaw rate is sampled)
        elif self.tracks_position:
            raw = period_samples([self.vehicles[s].telemetry.state for s in self.ids], self._since)
            self._since = raw.newest.astype(int)
            velocity, age = raw.velocity, np.column_stack([raw.age, raw.age, raw.age, snaps.age])
            var = np.maximum(raw.noise_var, POSITION_NOISE_MIN**2) / np.maximum(raw.count, 1)[:, None]
            position = (raw.position, raw.age, var)
        y = np.column_stack([velocity, yaw_rate])
        flown, held = self.period_split(now)
        self._estimated_at = now
        if held > 0.0:
            if flown > 1e-3:  # (the period's start on the last command, without a measurement)
                blank = np.full_like(y, np.nan)
                self.estimator.update(self.u_sent, blank, blank, flown)
            self.estimator.update(self.hold_input(held), y, age, held, *position)
        else:
            self.estimator.update(self.u_sent, y, age, flown, *position)
        return estimator_state(self.estimator)

    def tracked(self, snapshots: Snapshots) -> Snapshots:
        """The snapshots with the estimator's position and velocity where it tracks them, set back
        by the pose's age: ``estimate_now`` brings them forward again, and drops or predicts a
        stale vehicle by that age as before."""
        assert self.estimator is not None
        row = {sysid: i for i, sysid in enumerate(self.ids)}
        idx = np.array([row[s] for s in snapshots.ids], int)
        p = self.estimator.position[idx]
        v = self.estimator.velocity[idx, :3]
        ok = (np.isfinite(p).all(axis=1) & np.isfinite(snapshots.pose).all(axis=1)
              & np.isfinite(snapshots.age))
        if not ok.any():
            return snapshots
        age = np.where(ok, snapshots.age, 0.0)[:, None]
        q = np.where(ok[:, None], dq.rotation(np.where(ok[:, None], snapshots.pose, 0.0)), [1.0, 0, 0, 0])
        pose = dq.from_pose(np.where(ok[:, None], p - age * v, 0.0), q)
        return dataclasses.replace(snapshots, pose=np.where(ok[:, None], pose, snapshots.pose),
                                   velocity=np.where(ok[:, None], v, snapshots.velocity))

    def period_split(self, now: float) -> tuple[float, float]:
        """(s of the period since the last update flown on the last command, s on the stream's
        hold after that command's TTL). A tick later than the TTL leaves the vehicles on the
        stream's velocity hold: told the command for the whole period, the estimator would take
        the braking for a disturbance (after one 1.2 s gap at 1 m/s east: 0.14 m/s in velocity
        mode, 0.12 m/s^2 in attitude mode; tests/test_dispatch_measurement.py) and the next ticks
        would fly against it. A period without a hold counts at most 2 Ts, a hold at most 10 Ts
        (2 s at 5 Hz: the vehicle has braked)."""
        if self._estimated_at is None:
            return self.ts, 0.0
        elapsed = max(now - self._estimated_at, 1e-3)
        if self._sent_at is None:
            return min(elapsed, 2 * self.ts), 0.0
        flown = min(max(self._sent_at + self.setpoint_ttl - self._estimated_at, 0.0), elapsed)
        if elapsed - flown < 1e-3:
            return min(elapsed, 2 * self.ts), 0.0
        return flown, min(elapsed - flown, 10 * self.ts)

    def hold_input(self, held: float) -> np.ndarray:
        """(n, 4) what the vehicles fly on the stream's hold, as the estimator's input: zero
        velocity; in attitude mode an acceleration, PX4's velocity loop braking from the
        estimated velocity (commander.output.braking)."""
        u = np.zeros_like(self.u_sent)
        if self.attitude and self.estimator is not None:
            u[:, :3] = braking(self.estimator.velocity[:, :3], held)
        return u

    def send(self, setpoints: dict, snapshots: Snapshots, tick_start: float) -> list[float]:
        """Stream the setpoints; returns their telemetry-to-setpoint latencies (the age of the pose
        used at the snapshot plus the time since)."""
        age = dict(zip(snapshots.ids, snapshots.age.tolist()))
        lat = []
        if setpoints:
            self._sent_at = time.monotonic()
        for sysid, sp in setpoints.items():
            send_setpoint(self.vehicles[sysid].offboard, sp, self.setpoint_ttl, self.attitude)
            if sysid in age:
                lat.append(age[sysid] + time.perf_counter() - tick_start)
        return lat

    async def collect(self, launch: Launch, next_due: float) -> tuple[TickOutcome, list[float]]:
        """The tick's answer, its setpoints sent (if the pipe's reader has not already) and their
        latencies; on a solved tick the next one's reference is prepared now, for ``next_due``."""
        assert self.mission_t0 is not None
        out = await self.control.collect(launch.solve)
        lat = launch.latencies if out.acted else self.send(out.setpoints, launch.snapshots, launch.start)
        if out.result is not None and out.result.ok:  # the next tick's preparation phase, now
            t_next = next_due - self.mission_t0 + self.control.lookahead  # not t + Ts: the lock moves ticks
            self.planned = (t_next, *self.mission.reference(t_next, self.mission.horizon, self.ts))
            self.control.prepare(self.planned[1], self.planned[2], t_next)
        return out, lat

    def flown(self, out: TickOutcome) -> np.ndarray:
        """What each vehicle flies until the next tick, as the flight log's inputs (n, 6); kept
        as the estimator's next input."""
        u = np.zeros((len(self.ids), 6))
        for i, sysid in enumerate(self.ids):
            if sysid in out.setpoints:
                vel, yr = flown_input(out.setpoints[sysid], self.vehicles[sysid].telemetry.velocity_enu,
                                      self.ts, self.attitude)
                u[i, 2], u[i, 3:] = yr, vel
        self.u_sent = u[:, [3, 4, 5, 2]]  # (what the vehicles fly until the next tick)
        return u
