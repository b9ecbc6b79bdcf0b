"""Periodic senders: the 1 Hz GCS heartbeat and the per-vehicle offboard setpoint stream.

PX4 only enters OFFBOARD behind a steady setpoint stream (> 2 Hz) and falls back to its failsafe
when it stops, so the stream runs on its own task at a fixed rate regardless of how often the
controller produces a new setpoint. Every setpoint carries a time-to-live: once it expires the
stream keeps going but sends a hold (zero velocity, zero yaw rate) — a stale command is never
repeated, e.g. when the controller stalls or a solve misses its deadline.

In the attitude output mode a setpoint is an acceleration and a yaw rate, sent as
SET_ATTITUDE_TARGET (links/attitude.py) and re-derived at every send (the heading moves at the
commanded rate). Its hold is the same velocity hold: an expired attitude setpoint is never
repeated, PX4's velocity loop takes over until the next one.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from links.attitude import MASK_ATTITUDE_THRUST, AttitudeOutput, ThrustLimits
from links.frames import VehicleAnchor

log = logging.getLogger(__name__)

GAP = 1.25  # periods without a setpoint before a gap-filling stream sends one
MASK_VELOCITY_YAWRATE = 0x5C7  # ignore position, acceleration and yaw: vx vy vz + yaw_rate
MASK_POSITION_YAW = 0x9F8  # ignore velocity, acceleration and yaw rate: x y z + yaw
FRAME_LOCAL_NED = 1


def heartbeat_message() -> Any:
    """HEARTBEAT of a ground station (PX4 counts a GCS link alive only on MAV_TYPE_GCS)."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


class Periodic:
    """Run ``fn()`` every ``period`` seconds on the loop, drift-free, until stopped."""

    def __init__(self, period: float, fn: Callable[[], None], name: str) -> None:
        self.period, self.fn, self.name = period, fn, name
        self._task: asyncio.Task | None = None

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    def start(self) -> None:
        if not self.running:
            self._task = asyncio.get_running_loop().create_task(self._run(), name=self.name)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        t_next = loop.time()
        while True:
            try:
                self.fn()
            except Exception:
                log.exception("%s: tick failed", self.name)
            t_next += self.period
            now = loop.time()
            if t_next < now - max(5 * self.period, 0.25):  # loop stalled: resync rather than burst
                t_next = now
            await asyncio.sleep(max(0.0, t_next - now))


class GcsHeartbeat(Periodic):
    """Sends the GCS HEARTBEAT at 1 Hz through ``send(msg)`` (per endpoint or per vehicle)."""

    def __init__(self, send: Callable[[Any], Any], rate_hz: float = 1.0) -> None:
        self.sent = 0

        def tick() -> None:
            send(heartbeat_message())
            self.sent += 1

        super().__init__(1.0 / rate_hz, tick, "gcs-heartbeat")


@dataclass
class Setpoint:
    v_enu: tuple[float, float, float]
    yaw_rate: float  # rad/s about world +z (ENU, counter-clockwise)
    expires: float  # monotonic time
    p_enu: np.ndarray | None = None  # a position setpoint (world ENU) instead of a velocity
    yaw: float = 0.0  # ENU heading of a position setpoint, or of an attitude one when it was set
    acc_enu: tuple[float, float, float] | None = None  # an acceleration (attitude setpoint), m/s^2
    made: float = 0.0  # monotonic time it was set (an attitude setpoint's heading moves from it)


def velocity_setpoint(v_enu: Any, yaw_rate: Any, ttl: float, now: float, vehicle: int) -> Setpoint:
    """A checked velocity setpoint, in plain floats: it is made for every vehicle between the
    solve and the sends, where each numpy call on three numbers costs microseconds (a reduction
    2.3 us)."""
    try:
        x, y, z = map(float, v_enu)
        w = float(yaw_rate)
        ok = math.isfinite(x + y + z + w) and ttl > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"vehicle {vehicle}: bad setpoint v={v_enu} yaw_rate={yaw_rate} ttl={ttl}")
    return Setpoint((x, y, z), w, now + ttl)


class SetpointStreamer(Periodic, AttitudeOutput):
    """Streams SET_POSITION_TARGET_LOCAL_NED velocity setpoints to one vehicle at rate_hz.

    ``set_velocity_enu`` replaces the setpoint; past its ttl the stream sends a hold.
    ``anchor()`` returns the vehicle's frame anchor (velocities rotate into its own NED frame).
    """

    def __init__(
        self,
        send: Callable[[Any], Any],
        target_system: int,
        anchor: Callable[[], VehicleAnchor | None],
        rate_hz: float = 20.0,
        target_component: int = 1,
        clock: Callable[[], float] = time.monotonic,
        fill_gaps: bool = False,
    ) -> None:
        if not 1.0 <= rate_hz <= 100.0:
            raise ValueError(
                f"setpoint rate {rate_hz} Hz outside 1..100 Hz (PX4 wants > 2 Hz, 10-50 typical)"
            )
        self._send_fn = send
        self.target_system, self.target_component = target_system, target_component
        self._anchor = anchor
        self.rate_hz = rate_hz
        self.clock = clock
        self.setpoint: Setpoint | None = None
        self.sent = 0
        self.holds = 0  # hold messages sent (no setpoint yet, or expired)
        self.expired = 0  # setpoints that reached their ttl
        self.last_v_ned = (0.0, 0.0, 0.0)
        self.last_yaw_rate_ned = 0.0
        self._t0 = clock()
        # On a budgeted link (links/budget.py) the stream only fills gaps: it looks four times a
        # period and sends when nothing went out for GAP periods, so while the tick sends one
        # setpoint a period the stream adds none (a fixed-phase stream beside the tick sent up to
        # two a period), and without the tick it still sends > 2 Hz at rate_hz >= 2.5.
        self.fill_gaps = fill_gaps
        self._last_send = -math.inf
        period = 1.0 / rate_hz
        super().__init__(period / 4 if fill_gaps else period, self._stream_tick, f"setpoints-{target_system}")
        self._gap = GAP * period

    def _stream_tick(self) -> None:
        if self.fill_gaps and self.clock() - self._last_send < self._gap:
            return
        self._tick()

    def set_velocity_enu(self, v_enu: Any, yaw_rate: float = 0.0, ttl: float = 0.5) -> None:
        """New world-ENU velocity (m/s) and yaw rate (rad/s) valid for ttl seconds."""
        self.setpoint = velocity_setpoint(v_enu, yaw_rate, ttl, self.clock(), self.target_system)
        if self.running:
            self._tick()  # a new command goes out now, not at the next stream slot (latency)

    def set_position_enu(self, p_enu: Any, yaw: float = 0.0, ttl: float = 0.5) -> None:
        """World-ENU position (m) and ENU heading (rad) valid for ttl; sent in the vehicle's frame."""
        p = np.asarray(p_enu, dtype=float).reshape(3)
        if not (np.all(np.isfinite(p)) and math.isfinite(yaw) and ttl > 0):
            raise ValueError(f"vehicle {self.target_system}: bad setpoint p={p_enu} yaw={yaw} ttl={ttl}")
        if self._anchor() is None:
            raise ValueError(
                f"vehicle {self.target_system}: position setpoint before the vehicle is anchored"
            )
        self.setpoint = Setpoint((0.0, 0.0, 0.0), 0.0, self.clock() + ttl, p, float(yaw))

    def configure_attitude(self, limits: ThrustLimits, yaw_lead: float = 0.1, drag: float = 0.0) -> None:
        """Accept acceleration setpoints (``set_acceleration_enu``) within these limits, the hover
        thrust estimate starting at ``limits.hover`` (``drag``, 1/s: the model's, for its climbs)."""
        self._configure_attitude(limits, self.target_system, drag, yaw_lead)

    def set_acceleration_enu(self, a_enu: Any, yaw_rate: float, ttl: float, yaw_enu: float,
                             vz_up: float | None = None) -> None:
        """New world-ENU acceleration (m/s^2) and yaw rate (rad/s) from heading ``yaw_enu`` (the
        vehicle's now), valid for ttl; ``vz_up`` (measured vertical velocity) refines the hover
        thrust. Needs configure_attitude first."""
        if self.limits is None or self.hover is None:
            raise ValueError(f"vehicle {self.target_system}: acceleration setpoint without the "
                             "attitude output mode configured")
        sp = velocity_setpoint(a_enu, yaw_rate, ttl, self.clock(), self.target_system)
        if not math.isfinite(yaw_enu):
            raise ValueError(f"vehicle {self.target_system}: bad heading {yaw_enu}")
        self.hover.observe(self.clock(), vz_up)
        self.setpoint = Setpoint((0.0, 0.0, 0.0), sp.yaw_rate, sp.expires, yaw=float(yaw_enu),
                                 acc_enu=sp.v_enu, made=self.clock())
        if self.running:
            self._tick()

    def hold(self) -> None:
        """Drop the current setpoint: the stream sends zero velocity from now on (at once when it
        was sending a command: a mode command that follows finds PX4 on its velocity loop)."""
        was = self.setpoint
        self.setpoint = None
        if was is not None and self.running:
            self._tick()

    @property
    def holding(self) -> bool:
        return self.setpoint is None or self.clock() >= self.setpoint.expires

    def _tick(self) -> None:
        sp = self.setpoint
        if sp is not None and self.clock() >= sp.expires:
            self.expired += 1
            log.info("vehicle %d: setpoint expired (ttl) -> hold", self.target_system)
            self.setpoint = sp = None
        if sp is None:
            v_ned, yr = (0.0, 0.0, 0.0), 0.0
            self.holds += 1
        elif sp.p_enu is not None:
            anchor = self._anchor()
            assert anchor is not None
            self.send_position_ned(anchor.position_to_local(sp.p_enu), anchor.yaw_to_local(sp.yaw))
            return
        elif sp.acc_enu is not None:
            self._send_attitude(sp)
            return
        else:
            anchor = self._anchor()
            e, n, u = sp.v_enu
            v_ned = anchor.velocity_xyz_to_local(e, n, u) if anchor is not None else (n, e, -u)
            yr = -sp.yaw_rate
        self._velocity_loop()
        self.send_velocity_ned(v_ned, yr)

    def _send_attitude(self, sp: Setpoint) -> None:
        """SET_ATTITUDE_TARGET (q + thrust) for an acceleration setpoint, in the vehicle's frame."""
        now = self.clock()
        q, thrust = self._attitude_for(sp, now, self._anchor())
        self._last_send = now  # (a budgeted stream fills gaps only)
        t_ms = int((now - self._t0) * 1000) & 0xFFFFFFFF
        self._send_fn(mavlink.MAVLink_set_attitude_target_message(
            t_ms, self.target_system, self.target_component, MASK_ATTITUDE_THRUST, q, 0.0, 0.0, 0.0, thrust))
        self.sent += 1

    def _send_target(self, mask: int, p: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     v: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw: float = 0.0,
                     yaw_rate: float = 0.0) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED; ``mask`` says which fields PX4 reads (on the path
        from the solve to the vehicles, once per vehicle: plain floats, no array operations)."""
        self._last_send = now = self.clock()
        t_ms = int((now - self._t0) * 1000) & 0xFFFFFFFF
        self._send_fn(mavlink.MAVLink_set_position_target_local_ned_message(
            t_ms, self.target_system, self.target_component, FRAME_LOCAL_NED, mask,
            *p, *v, 0.0, 0.0, 0.0, yaw, yaw_rate))
        self.sent += 1

    def send_position_ned(self, p_ned: Any, yaw_ned: float) -> None:
        x, y, z = np.asarray(p_ned, dtype=float).tolist()
        self._send_target(MASK_POSITION_YAW, p=(x, y, z), yaw=float(yaw_ned))

    def send_velocity_ned(self, v_ned: Any, yaw_rate_ned: float) -> None:
        vx, vy, vz = map(float, v_ned)
        self.last_v_ned, self.last_yaw_rate_ned = (vx, vy, vz), float(yaw_rate_ned)
        self._send_target(MASK_VELOCITY_YAWRATE, v=self.last_v_ned, yaw_rate=self.last_yaw_rate_ned)
