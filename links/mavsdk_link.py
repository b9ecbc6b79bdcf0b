"""Second link backend on MAVSDK (the ``mavsdk`` 4.x package: ctypes around cmavsdk).

Same vehicle interface as ``links.vehicle`` (``telemetry``, ``action``, ``offboard``), so the
commander can fly either backend by name. mavsdk 4.1's asyncio layer lives in ``mavsdk.asyncio``
(``Mavsdk``, ``Configuration``) and ``mavsdk.asyncio.plugins.<name>`` (``TelemetryAsync``,
``ActionAsync``, ``OffboardAsync``, each built from a ``System``); blocking calls run in the
default executor and subscriptions are async generators fed from MAVSDK's callback thread.

Telemetry feeds the same :class:`~links.state.VehicleState` as the pymavlink backend, so frames
are anchored identically (GPS global origin, else home minus home's local position). MAVSDK has
no velocity-ENU-plus-yaw-rate setpoint, so offboard velocity goes out as ``VelocityNedYaw`` with
the yaw target integrated from the yaw rate on our own TTL loop; past the TTL it sends a hold.
In the attitude output mode an acceleration setpoint goes out as MAVSDK's ``Attitude`` (roll,
pitch, yaw in degrees, ZYX Euler angles of body FRD in the vehicle's NED frame, thrust 0..1:
PX4's SET_ATTITUDE_TARGET conventions), converted by the same code as the pymavlink stream
(links/attitude.py) and re-derived at every send; past its TTL it is the same velocity hold.
MAVSDK has no MAVLink signing.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np

from links.attitude import AttitudeOutput, ThrustLimits
from links.commands import CommandDenied, CommandError, CommandRejected, CommandTimeout
from links.frames import GeoPoint, enu_to_ned
from links.state import (
    SENSOR_ACCEL,
    SENSOR_GYRO,
    SENSOR_MAG,
    SENSOR_PREARM_CHECK,
    SwarmOrigin,
    VehicleState,
    encode_px4_mode,
)
from links.streamer import Periodic, Setpoint, velocity_setpoint
from links.transport import LinkError, parse_address
from links.vehicle import (
    LOST_AFTER,
    MAV_CMD_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_RTL,
    MAV_CMD_NAV_TAKEOFF,
    Telemetry,
)

log = logging.getLogger(__name__)

# MAVSDK FlightMode enum value -> PX4 mode name used by the pymavlink backend
_FLIGHT_MODES = {
    1: "AUTO.READY",
    2: "AUTO.TAKEOFF",
    3: "AUTO.LOITER",
    4: "AUTO.MISSION",
    5: "AUTO.RTL",
    6: "AUTO.LAND",
    7: "OFFBOARD",
    8: "AUTO.FOLLOW_TARGET",
    9: "MANUAL",
    10: "ALTCTL",
    11: "POSCTL",
    12: "ACRO",
    13: "STABILIZED",
    14: "RATTITUDE",
}
_LANDED = {0: 0, 1: 1, 2: 2, 3: 3, 4: 4}


_mavsdk_cache: dict[str, Any] = {}


def _mavsdk():
    try:
        from mavsdk import asyncio as masync
        from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
        from mavsdk.asyncio.plugins.offboard import (
            Attitude,
            OffboardAsync,
            OffboardError,
            PositionNedYaw,
            VelocityNedYaw,
        )
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    except ImportError as e:  # pragma: no cover - mavsdk is a declared dependency
        raise LinkError(f"the mavsdk backend needs the 'mavsdk' package (>= 4): {e}") from e
    _mavsdk_cache["PositionNedYaw"] = PositionNedYaw
    _mavsdk_cache["Attitude"] = Attitude
    return masync, ActionAsync, ActionError, OffboardAsync, OffboardError, VelocityNedYaw, TelemetryAsync


def _to_command_error(sysid: int, command: int, exc: Exception) -> CommandError:
    """MAVSDK ActionError/OffboardError -> the same error classes as the pymavlink backend."""
    result = getattr(exc, "result", None)
    name = getattr(result, "name", str(result))
    if name in ("TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR"):
        return CommandTimeout(sysid, command, None, f"timed out (MAVSDK {name})")
    if name == "BUSY":
        return CommandRejected(sysid, command, 1, f"temporarily rejected (MAVSDK {name})")
    return CommandDenied(sysid, command, None, f"denied (MAVSDK {name})")


class MavsdkAction:
    """Action plugin on MAVSDK with the pymavlink backend's method names and errors."""

    def __init__(self, vehicle: MavsdkVehicle) -> None:
        self.v = vehicle

    async def _call(self, command: int, fn: Callable[[], Any]) -> None:
        try:
            await fn()
        except Exception as e:
            if type(e).__name__ in ("ActionError", "OffboardError"):
                raise _to_command_error(self.v.sysid, command, e) from e
            raise

    async def arm(self, force: bool = False) -> None:
        a = self.v._action
        await self._call(MAV_CMD_ARM_DISARM, a.arm_force if force else a.arm)

    async def disarm(self, force: bool = False) -> None:
        a = self.v._action
        await self._call(MAV_CMD_ARM_DISARM, a.kill if force else a.disarm)

    async def takeoff(self, altitude: float | None = None) -> None:
        """MAVSDK sets PX4's MIS_TAKEOFF_ALT (relative to home) and sends NAV_TAKEOFF."""
        a = self.v._action
        if altitude is not None:
            await self._call(MAV_CMD_NAV_TAKEOFF, lambda: a.set_takeoff_altitude(float(altitude)))
        await self._call(MAV_CMD_NAV_TAKEOFF, a.takeoff)

    async def land(self) -> None:
        await self._call(MAV_CMD_NAV_LAND, self.v._action.land)

    async def rtl(self) -> None:
        await self._call(MAV_CMD_NAV_RTL, self.v._action.return_to_launch)

    async def hold(self) -> None:
        await self._call(MAV_CMD_DO_SET_MODE, self.v._action.hold)

    async def get_param(self, name: str, timeout: float = 3.0) -> float:
        """A numeric PX4 parameter (MAVSDK's param plugin: float, else int)."""
        from mavsdk.asyncio.plugins.param import ParamAsync

        p = ParamAsync(self.v._system)
        try:
            return float(await asyncio.wait_for(p.get_param_float(name), timeout))
        except Exception:
            return float(await asyncio.wait_for(p.get_param_int(name), timeout))

    async def set_mode(self, mode: str) -> None:
        """The modes MAVSDK can request: AUTO.LOITER/HOLD, AUTO.LAND, AUTO.RTL, OFFBOARD."""
        main, sub = encode_px4_mode(mode)
        if (main, sub) == (4, 3):
            return await self.hold()
        if (main, sub) == (4, 6):
            return await self.land()
        if (main, sub) == (4, 5):
            return await self.rtl()
        if main == 6:
            return await self.v.offboard.start(prestream=0.0)
        raise CommandDenied(
            self.v.sysid,
            MAV_CMD_DO_SET_MODE,
            None,
            f"mode {mode} is not available through the mavsdk backend",
        )


def euler_zyx_deg(q: list[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees, ZYX, of the unit quaternion q (w, x, y, z): what MAVSDK's
    ``Attitude`` takes and turns back into the same quaternion (its to_quaternion_from_euler)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


class MavsdkOffboard(AttitudeOutput):
    """Offboard velocity with TTL on MAVSDK (VelocityNedYaw, yaw integrated from the yaw rate), or
    in the attitude output mode acceleration setpoints sent as MAVSDK's Attitude, same TTL."""

    def __init__(self, vehicle: MavsdkVehicle, rate_hz: float) -> None:
        self.v = vehicle
        self.rate_hz = rate_hz
        self.setpoint: Setpoint | None = None
        self.sent = self.holds = self.expired = 0
        self._yaw_ned: float | None = None
        self._last = time.monotonic()
        self._loop = Periodic(1.0 / rate_hz, self._tick, f"mavsdk-setpoints-{vehicle.sysid}")

    @property
    def active(self) -> bool:
        return self.v.state.mode == "OFFBOARD"

    @property
    def state(self) -> VehicleState:
        assert self.v.state is not None
        return self.v.state

    @property
    def streamer(self) -> MavsdkOffboard:
        """What the commander reads of the stream (hover, peak_tilt) where the pymavlink backend's
        Offboard keeps it: here, this object."""
        return self

    async def attitude_limits(self, timeout: float = 1.0) -> ThrustLimits:
        """PX4's MPC_THR_HOVER, MPC_TILTMAX_AIR, MPC_THR_MIN and MPC_THR_MAX through MAVSDK's param
        plugin; an unanswered one keeps PX4's default (logged)."""
        d = ThrustLimits()
        got = {"MPC_THR_HOVER": d.hover, "MPC_TILTMAX_AIR": math.degrees(d.tilt_max),
               "MPC_THR_MIN": d.thr_min, "MPC_THR_MAX": d.thr_max}
        for name in list(got):
            try:
                got[name] = await self.v.action.get_param(name, timeout=timeout)
            except Exception as exc:  # (MAVSDK's ParamError, a timeout)
                log.warning("vehicle %d: %s unread (%s), PX4's default %.3g", self.v.sysid, name, exc,
                            got[name])
        return ThrustLimits(got["MPC_THR_HOVER"], math.radians(got["MPC_TILTMAX_AIR"]),
                            got["MPC_THR_MIN"], got["MPC_THR_MAX"])

    def configure_attitude(self, limits: ThrustLimits, drag: float = 0.0, yaw_lead: float = 0.1) -> None:
        """Accept acceleration setpoints within these limits, the hover thrust estimate starting at
        ``limits.hover`` (links.attitude.HoverThrust; ``drag``: the model's, 1/s)."""
        self._configure_attitude(limits, self.v.sysid, drag, yaw_lead)

    def set_acceleration_enu(self, a_xyz: Any, yaw_rate: float = 0.0, ttl: float = 0.5) -> None:
        """World ENU acceleration (m/s^2) and yaw rate (rad/s), valid for ttl seconds, from the
        vehicle's heading now; a velocity hold while the heading is unknown or the mode is not
        configured (logged: a bug, not a crash)."""
        state = self.v.state
        yaw = state.yaw_enu
        if yaw is None or not math.isfinite(yaw) or self.limits is None or self.hover is None:
            if self.limits is None:
                log.error("vehicle %d: acceleration setpoint without attitude limits: velocity hold",
                          self.v.sysid)
            self.setpoint = None
            return
        now = time.monotonic()
        sp = velocity_setpoint(a_xyz, yaw_rate, ttl, now, self.v.sysid)
        v = state.velocity_enu
        self.hover.observe(now, float(v[2]) if v is not None else None)
        self.setpoint = Setpoint((0.0, 0.0, 0.0), sp.yaw_rate, sp.expires, yaw=float(yaw), acc_enu=sp.v_enu,
                                 made=now)
        if self._loop.running:
            self._tick()  # a new command goes out now, not at the next stream slot

    def set_velocity_enu(self, v_xyz: Any, yaw_rate: float = 0.0, ttl: float = 0.5) -> None:
        self.setpoint = velocity_setpoint(v_xyz, yaw_rate, ttl, time.monotonic(), self.v.sysid)

    def set_position_enu(self, p_xyz: Any, yaw: float = 0.0, ttl: float = 0.5) -> None:
        """World ENU position and heading, mapped into the vehicle's local frame (PositionNedYaw)."""
        p = np.asarray(p_xyz, dtype=float).reshape(3)
        if not (np.all(np.isfinite(p)) and math.isfinite(yaw) and ttl > 0) or self.v.state.anchor is None:
            raise ValueError(
                f"vehicle {self.v.sysid}: bad or unanchored position setpoint p={p_xyz} yaw={yaw}"
            )
        self.setpoint = Setpoint((0.0, 0.0, 0.0), 0.0, time.monotonic() + ttl, p, float(yaw))

    def hold_velocity(self) -> None:
        """Zero velocity from now on, in OFFBOARD (not ``Action.hold``: AUTO.LOITER)."""
        self.setpoint = None

    def _current_yaw_ned(self) -> float:
        q = self.v.state.q_ned
        if q is None:
            return 0.0
        w, x, y, z = q
        return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

    def _tick(self) -> None:
        now = time.monotonic()
        dt, self._last = now - self._last, now
        if self._yaw_ned is None:
            self._yaw_ned = self._current_yaw_ned()
        sp = self.setpoint
        if sp is not None and now >= sp.expires:
            self.expired += 1
            self.setpoint = sp = None
        if sp is not None and sp.acc_enu is not None:
            self._send_attitude(sp, now)
            return
        self._velocity_loop()
        if sp is None:
            v_ned, yr = np.zeros(3), 0.0
            self.holds += 1
        elif sp.p_enu is not None:
            anchor = self.v.state.anchor
            p_ned = anchor.position_to_local(sp.p_enu)
            self._yaw_ned = anchor.yaw_to_local(sp.yaw)
            pos_cls = _mavsdk_cache["PositionNedYaw"]
            self.v._offboard._plugin.set_position_ned(
                pos_cls(float(p_ned[0]), float(p_ned[1]), float(p_ned[2]), math.degrees(self._yaw_ned))
            )
            self.sent += 1
            return
        else:
            anchor = self.v.state.anchor
            v_ned = anchor.velocity_to_local(sp.v_enu) if anchor is not None else enu_to_ned(sp.v_enu)
            yr = -sp.yaw_rate
        self._yaw_ned += yr * dt
        _, _, _, _, _, vel_cls, _ = _mavsdk()
        self.v._offboard._plugin.set_velocity_ned(
            vel_cls(float(v_ned[0]), float(v_ned[1]), float(v_ned[2]), math.degrees(self._yaw_ned))
        )
        self.sent += 1

    def _send_attitude(self, sp: Setpoint, now: float) -> None:
        """MAVSDK's Attitude for an acceleration setpoint (links.attitude.AttitudeOutput)."""
        q, thrust = self._attitude_for(sp, now, self.v.state.anchor)
        roll, pitch, yaw = euler_zyx_deg(q)
        self._yaw_ned = math.radians(yaw)  # (a hold that follows keeps this heading)
        self.v._offboard._plugin.set_attitude(_mavsdk_cache["Attitude"](roll, pitch, yaw, float(thrust)))
        self.sent += 1

    async def start(self, prestream: float = 1.0) -> None:
        """Set a first setpoint (MAVSDK requires one), stream it ``prestream`` s, enter OFFBOARD."""
        if not self._loop.running:
            self._yaw_ned = self._current_yaw_ned()
            self._last = time.monotonic()
            self._tick()
            self._loop.start()
            if prestream > 0:
                await asyncio.sleep(prestream)
        for attempt in range(4):  # like the pymavlink backend: PX4 may still be judging the stream
            try:
                await self.v._offboard.start()
                return
            except Exception as e:
                if type(e).__name__ != "OffboardError":
                    raise
                if attempt == 3:
                    raise _to_command_error(self.v.sysid, MAV_CMD_DO_SET_MODE, e) from e
                await asyncio.sleep(0.5)

    async def stop(self, mode: str | None = "AUTO.LOITER") -> None:
        """MAVSDK's offboard.stop() switches to hold; then our loop stops."""
        try:
            if self.active:
                await self.v._offboard.stop()
        except Exception as e:
            if type(e).__name__ == "OffboardError":
                raise _to_command_error(self.v.sysid, MAV_CMD_DO_SET_MODE, e) from e
            raise
        finally:
            self.setpoint = None
            await self._loop.stop()


class MavsdkVehicle:
    """One vehicle through its own MAVSDK instance (one connection URL each)."""

    backend = "mavsdk"

    def __init__(self, url: str, swarm: SwarmOrigin, setpoint_rate: float = 20.0) -> None:
        self.url = url
        self.swarm = swarm
        self.sysid = 0
        self.state: VehicleState | None = None
        self.telemetry: Telemetry | None = None
        self.action = MavsdkAction(self)
        self.offboard = MavsdkOffboard(self, setpoint_rate)
        self._mavsdk: Any = None
        self._system: Any = None
        self._tasks: list[asyncio.Task] = []

    @property
    def name(self) -> str:
        return f"vehicle {self.sysid}"

    @classmethod
    async def connect(
        cls,
        url: str,
        swarm: SwarmOrigin,
        *,
        sysid: int | None = None,
        timeout: float = 10.0,
        first: bool = True,
        setpoint_rate: float = 20.0,
    ) -> MavsdkVehicle:
        """Open MAVSDK on ``url`` and wait for the first autopilot (VehicleTimeout if none)."""
        from links.vehicle import VehicleTimeout

        parse_address(url)
        masync, action_cls, _, offboard_cls, _, _, telemetry_cls = _mavsdk()
        v = cls(url, swarm, setpoint_rate)
        cfg = masync.Configuration.create_with_component_type(masync.ComponentType.GROUND_STATION)
        v._mavsdk = masync.Mavsdk(cfg)
        try:
            try:
                await v._mavsdk.add_any_connection(url)
            except Exception as e:
                raise LinkError(f"{url}: MAVSDK cannot open the connection: {e}") from e
            system = await v._mavsdk.first_autopilot(timeout_s=timeout)
            if system is None:
                raise VehicleTimeout(f"{url}: no autopilot heard by MAVSDK within {timeout:g} s")
            v._system = system
            v.sysid = await system.get_system_id()
            if sysid is not None and sysid != v.sysid:
                raise LinkError(f"{url}: expected vehicle {sysid}, MAVSDK found vehicle {v.sysid}")
            if first and swarm.frame is None and swarm.first_sysid is None:
                swarm.first_sysid = v.sysid
            v.state = VehicleState(v.sysid, swarm)
            v.telemetry = Telemetry(v.state)
            v._telemetry = telemetry_cls(system)
            v._action = action_cls(system)
            v._offboard = offboard_cls(system)
            v._start_feeds()
        except BaseException:
            await v.close()
            raise
        return v

    # ------------------------------------------------------------------ telemetry feeds
    def _feed(self, gen: AsyncIterator[Any], fn: Callable[[Any], None], name: str) -> None:
        async def run() -> None:
            try:
                async for item in gen:
                    try:
                        fn(item)
                    except Exception:
                        log.exception("%s: bad %s update", self.name, name)
            except asyncio.CancelledError:
                raise
            except Exception as e:
                log.warning("%s: MAVSDK %s feed ended: %s", self.name, name, e)
            finally:
                await gen.aclose()  # unsubscribes from MAVSDK

        self._tasks.append(asyncio.get_running_loop().create_task(run(), name=f"mavsdk-{name}-{self.sysid}"))

    def _start_feeds(self) -> None:
        t, s = self._telemetry, self.state
        assert s is not None
        self._armed = False
        self._mode = "UNKNOWN"

        def heartbeat_like() -> None:
            try:
                main, sub = encode_px4_mode(self._mode)
                custom = (main << 16) | (sub << 24)
            except ValueError:
                custom = 0
            s.update_heartbeat(1 | (128 if self._armed else 0), custom)

        def on_armed(a: bool) -> None:
            self._armed = bool(a)
            heartbeat_like()

        def on_mode(m: Any) -> None:
            self._mode = _FLIGHT_MODES.get(int(m), "UNKNOWN")
            heartbeat_like()

        def on_pv(pv: Any) -> None:
            p, v = pv.position, pv.velocity
            s.update_local_position((p.north_m, p.east_m, p.down_m), (v.north_m_s, v.east_m_s, v.down_m_s))

        def on_q(q: Any) -> None:
            s.update_attitude((q.w, q.x, q.y, q.z))

        def on_position(p: Any) -> None:
            s.update_global_position(
                GeoPoint(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m), p.relative_altitude_m
            )

        def on_home(h: Any) -> None:
            if math.isnan(h.latitude_deg):
                return
            local = (h.local_north_m, h.local_east_m, h.local_down_m)
            s.update_home(
                GeoPoint(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m),
                None if any(math.isnan(c) for c in local) else local,
            )

        def on_landed(ls: Any) -> None:
            s.update_extended_state(_LANDED.get(int(ls), 0))

        def on_battery(b: Any) -> None:
            s.update_battery(b.voltage_v, b.remaining_percent / 100.0)

        def on_health(h: Any) -> None:
            bits = (
                (SENSOR_GYRO if h.is_gyrometer_calibration_ok else 0)
                | (SENSOR_ACCEL if h.is_accelerometer_calibration_ok else 0)
                | (SENSOR_MAG if h.is_magnetometer_calibration_ok else 0)
                | (SENSOR_PREARM_CHECK if h.is_armable else 0)
            )
            present = SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_PREARM_CHECK
            s.update_sys_status(present, present, bits)

        self._feed(t.subscribe_armed(), on_armed, "armed")
        self._feed(t.subscribe_flight_mode(), on_mode, "flight_mode")
        self._feed(t.subscribe_position_velocity_ned(), on_pv, "position_velocity_ned")
        self._feed(t.subscribe_attitude_quaternion(), on_q, "attitude_quaternion")
        self._feed(t.subscribe_position(), on_position, "position")
        self._feed(t.subscribe_home(), on_home, "home")
        self._feed(t.subscribe_landed_state(), on_landed, "landed_state")
        self._feed(t.subscribe_battery(), on_battery, "battery")
        self._feed(t.subscribe_health(), on_health, "health")
        self._tasks.append(asyncio.get_running_loop().create_task(self._fetch_origin()))

    async def _fetch_origin(self) -> None:
        """GPS_GLOBAL_ORIGIN through MAVSDK (the best anchor); home remains the fallback."""
        for _ in range(3):
            try:
                o = await asyncio.wait_for(self._telemetry.get_gps_global_origin(), 3.0)
                if not math.isnan(o.latitude_deg):
                    assert self.state is not None
                    self.state.set_origin(
                        GeoPoint(o.latitude_deg, o.longitude_deg, o.altitude_m), "gps_global_origin"
                    )
                    return
            except asyncio.CancelledError:
                raise
            except Exception as e:
                log.debug("%s: get_gps_global_origin: %s", self.name, e)
            await asyncio.sleep(0.5)

    async def wait_ready(self, timeout: float = 10.0, anchored: bool = True) -> None:
        assert self.telemetry is not None
        await self.telemetry.wait_for(lambda s: s.age("heartbeat") < LOST_AFTER, timeout, "MAVSDK connection")
        if anchored:
            await self.telemetry.wait_for(lambda s: s.pose is not None, timeout, "anchored pose (MAVSDK)")

    @property
    def stats(self) -> None:
        return None  # MAVSDK does not expose per-packet drop counters

    async def close(self) -> None:
        await self.offboard._loop.stop()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except BaseException:
                pass
        self._tasks.clear()
        for attr in ("_telemetry", "_action", "_offboard"):
            plugin = self.__dict__.pop(attr, None)
            if plugin is not None:
                try:
                    plugin.destroy()
                except Exception:
                    pass
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
