"""The vehicle interface the commander flies, split like MAVSDK's plugins.

``vehicle.telemetry`` (state, pose in world ENU, ages), ``vehicle.action`` (arm, disarm, takeoff,
land, rtl, hold, set_mode) and ``vehicle.offboard`` (start, stop, set_velocity_enu, hold). This
module is the pymavlink backend: a :class:`MavlinkLink` owns one UDP endpoint and its GCS
heartbeat, and hands out one :class:`MavlinkVehicle` per system id on it; the endpoint pins each
id to its first address and drops other sources claiming it (``MavlinkVehicle.spoofers``).
``links.mavsdk_link`` implements the same three plugin objects on MAVSDK.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from links.attitude import ThrustLimits
from links.budget import TIMESYNC_HZ, LinkPlan
from links.commands import CommandRejected, CommandSender
from links.frames import GeoPoint
from links.state import MAV_TYPE_GCS, Health, SwarmOrigin, VehicleState, decode_px4_mode, encode_px4_mode
from links.streamer import GcsHeartbeat, SetpointStreamer, heartbeat_message
from links.timesync import REQUEST_HZ
from links.transport import DEFAULT_SRC_COMPONENT, DEFAULT_SRC_SYSTEM, LinkError, MavEndpoint

log = logging.getLogger(__name__)

LOST_AFTER = 3.0  # s without HEARTBEAT (MAVSDK's connection timeout)
STATUS_WAIT = 1.0  # s after the pose for SYS_STATUS and EXTENDED_SYS_STATE
OFFBOARD_RETRY = 0.2  # s between DO_SET_MODE OFFBOARD tries while PX4 answers TEMPORARILY_REJECTED
HEARTBEAT_REUSE = 0.5  # s: a new vehicle object starts from a HEARTBEAT this recent (the link heard it)
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_ARM_DISARM = 400
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_RTL = 20
FORCE_MAGIC = 21196
TRIMMED_GLOBAL_POSITION_HZ = 5.0  # (PX4: ~50 Hz)
# replies, not streams: a plan never asks for their interval
NOT_STREAMS = frozenset({mavlink.MAVLINK_MSG_ID_COMMAND_ACK, mavlink.MAVLINK_MSG_ID_PARAM_VALUE,
                         mavlink.MAVLINK_MSG_ID_STATUSTEXT, mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL,
                         mavlink.MAVLINK_MSG_ID_PING, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                         mavlink.MAVLINK_MSG_ID_MISSION_CURRENT})  # (PX4's mission manager: no stream)
ODOMETRY_WAIT = 2.0  # s after the first HEARTBEAT for ODOMETRY before the pose comes from two streams


class VehicleTimeout(Exception):
    """Waiting for a vehicle condition (connection, anchoring, a mode) took too long."""


# ---------------------------------------------------------------------------------- plugins
class Telemetry:
    """Read-only view of one vehicle's state; everything in the swarm's world ENU frame."""

    def __init__(self, state: VehicleState, lost_after: float = LOST_AFTER) -> None:
        self.state = state
        self.lost_after = lost_after  # s without HEARTBEAT before ``connected`` is False

    @property
    def pose(self) -> np.ndarray | None:
        """Unit DQ (8,) in world ENU, or None until the vehicle is anchored and has telemetry."""
        return self.state.pose

    @property
    def position_enu(self) -> np.ndarray | None:
        return self.state.position_enu

    @property
    def velocity_enu(self) -> np.ndarray | None:
        return self.state.velocity_enu

    @property
    def attitude_enu(self) -> np.ndarray | None:
        return self.state.attitude_enu

    @property
    def yaw(self) -> float:
        return self.state.yaw_enu

    @property
    def armed(self) -> bool:
        return self.state.armed

    @property
    def mode(self) -> str:
        return self.state.mode

    @property
    def landed_state(self) -> str:
        return self.state.landed

    @property
    def in_air(self) -> bool:
        return self.state.in_air

    @property
    def battery(self) -> float:
        """Remaining charge 0..1 (nan if not reported)."""
        return self.state.battery_remaining

    @property
    def health(self) -> Health:
        return self.state.health

    @property
    def armable(self) -> bool:
        return self.state.health.armable

    @property
    def home(self) -> GeoPoint | None:
        return self.state.home

    @property
    def height_above_home(self) -> float:
        return self.state.height_above_home

    @property
    def anchored(self) -> bool:
        return self.state.anchor is not None

    @property
    def connected(self) -> bool:
        return self.state.age("heartbeat") < self.lost_after

    def age(self, field: str) -> float:
        return self.state.age(field)

    def stale(self, timeout: float = 1.0) -> bool:
        return self.state.stale(timeout)

    async def wait_for(self, predicate: Callable[[VehicleState], bool], timeout: float, what: str) -> None:
        """Poll predicate(state) until true; VehicleTimeout naming the vehicle and ``what``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not predicate(self.state):
            if loop.time() >= deadline:
                raise VehicleTimeout(
                    f"vehicle {self.state.sysid}: {what} not reached within {timeout:g} s "
                    f"(mode {self.state.mode}, armed {self.state.armed}, "
                    f"landed {self.state.landed})"
                )
            await asyncio.sleep(0.02)


class Action:
    """Arm/disarm, take-off, land, RTL, hold and mode changes through COMMAND_LONG."""

    def __init__(self, commands: CommandSender, state: VehicleState,
                 send: Callable[[Any], Any] | None = None) -> None:
        self.commands = commands
        self.state = state
        self._send = send
        self._params: dict[str, asyncio.Future] = {}  # PARAM_VALUE awaited, by name

    async def get_param(self, name: str, timeout: float = 1.0, attempts: int = 3) -> float:
        """A PX4 parameter's value (PARAM_REQUEST_READ, answered by PARAM_VALUE)."""
        if self._send is None:
            raise VehicleTimeout(f"vehicle {self.state.sysid}: no link to read parameter {name} on")
        loop = asyncio.get_running_loop()
        for _ in range(attempts):
            fut = self._params.setdefault(name, loop.create_future())
            self._send(mavlink.MAVLink_param_request_read_message(
                self.commands.target_system, self.commands.target_component, name.encode(), -1))
            try:
                return await asyncio.wait_for(asyncio.shield(fut), timeout)
            except asyncio.TimeoutError:
                continue
            finally:
                if fut.done():
                    self._params.pop(name, None)
        raise VehicleTimeout(f"vehicle {self.state.sysid}: parameter {name} not answered")

    def on_param(self, msg: Any) -> None:
        fut = self._params.get(msg.param_id)
        if fut is not None and not fut.done():
            fut.set_result(float(msg.param_value))

    async def arm(self, force: bool = False) -> None:
        await self.commands.command_long(MAV_CMD_ARM_DISARM, (1, FORCE_MAGIC if force else 0))

    async def disarm(self, force: bool = False) -> None:
        await self.commands.command_long(MAV_CMD_ARM_DISARM, (0, FORCE_MAGIC if force else 0))

    async def takeoff(self, altitude: float | None = None) -> None:
        """Take off to ``altitude`` m above home (None: PX4's MIS_TAKEOFF_ALT).

        NAV_TAKEOFF's param7 is AMSL, so the relative altitude is added to home's altitude;
        PX4 climbs to MIS_TAKEOFF_ALT for anything lower (DESIGN section 6).
        """
        nan = math.nan
        alt = nan
        if altitude is not None:
            home = self.state.home
            if home is None:
                raise VehicleTimeout(
                    f"vehicle {self.state.sysid}: takeoff({altitude}) needs HOME_POSITION (AMSL "
                    "param7) and none has been received"
                )
            alt = home.alt + float(altitude)
        await self.commands.command_long(MAV_CMD_NAV_TAKEOFF, (nan, 0, 0, nan, nan, nan, alt))

    async def land(self) -> None:
        nan = math.nan
        await self.commands.command_long(MAV_CMD_NAV_LAND, (0, 0, 0, nan, nan, nan, nan))

    async def rtl(self) -> None:
        await self.commands.command_long(MAV_CMD_NAV_RTL, ())

    async def hold(self) -> None:
        await self.set_mode("AUTO.LOITER")

    async def set_mode(self, mode: str, confirm: float = 2.5) -> None:
        """PX4 mode by name ('OFFBOARD', 'POSCTL', 'AUTO.LOITER', 'AUTO.LAND', ...).

        After the ACK, waits for a HEARTBEAT showing the mode (PX4 may ACK and still fall back,
        e.g. OFFBOARD without setpoints): refused once ``confirm`` s have passed and a HEARTBEAT
        since the ACK shows another mode. Only the mode's heartbeats tell, and a lossy link loses
        them (two in a row at 1 Hz and 5 % loss, now and then in a swarm's flight): without one
        since the ACK it waits ``confirm`` + LOST_AFTER s before it gives up. 0 skips the check.
        """
        main, sub = encode_px4_mode(mode)
        base = 1 | (128 if self.state.armed else 0)  # CUSTOM_MODE_ENABLED (+ SAFETY_ARMED as MAVSDK)
        await self.commands.command_long(MAV_CMD_DO_SET_MODE, (base, main, sub))
        if confirm > 0:
            want = decode_px4_mode((main << 16) | (sub << 24))
            await self._confirm_mode(want, confirm)

    async def _confirm_mode(self, want: str, confirm: float) -> None:
        st = self.state
        acked = st.clock()
        loop = asyncio.get_running_loop()
        start = loop.time()
        while st.mode != want:
            waited = loop.time() - start
            heard = st.clock() - st.age("heartbeat") > acked  # a HEARTBEAT since the ACK
            if (heard and waited >= confirm) or waited >= confirm + LOST_AFTER:
                why = "" if heard else f"; no HEARTBEAT since the ACK for {waited:.1f} s"
                raise VehicleTimeout(
                    f"vehicle {st.sysid}: mode {want} after ACK not reached within {waited:.1f} s "
                    f"(mode {st.mode}, armed {st.armed}, landed {st.landed}{why})")
            await asyncio.sleep(0.02)

    async def request_message(self, msg_id: int, timeout: float | None = None) -> None:
        await self.commands.command_long(MAV_CMD_REQUEST_MESSAGE, (msg_id,), timeout=timeout)

    async def set_message_rate(self, msg_id: int, hz: float | None) -> None:
        """Stream ``msg_id`` at ``hz`` on this link, or not at all (None)."""
        interval = -1.0 if hz is None else 1e6 / hz
        await self.commands.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval))


class Offboard:
    """Offboard control: a setpoint stream with TTL (velocity, or attitude from an acceleration)
    + the OFFBOARD mode switch."""

    def __init__(self, streamer: SetpointStreamer, action: Action, state: VehicleState) -> None:
        self.streamer = streamer
        self.action = action
        self.state = state

    @property
    def active(self) -> bool:
        return self.state.mode == "OFFBOARD"

    def set_velocity_enu(self, v_xyz: Any, yaw_rate: float = 0.0, ttl: float = 0.5) -> None:
        """World ENU velocity (m/s) and yaw rate (rad/s, CCW about +z), valid for ttl seconds."""
        self.streamer.set_velocity_enu(v_xyz, yaw_rate, ttl)

    def set_position_enu(self, p_xyz: Any, yaw: float = 0.0, ttl: float = 0.5) -> None:
        """World ENU position (m) and heading (rad), mapped into the vehicle's own local frame."""
        self.streamer.set_position_enu(p_xyz, yaw, ttl)

    async def attitude_limits(self, timeout: float = 1.0) -> ThrustLimits:
        """PX4's MPC_THR_HOVER, MPC_TILTMAX_AIR, MPC_THR_MIN and MPC_THR_MAX as ThrustLimits; an
        unanswered parameter keeps PX4's default (logged)."""
        d = ThrustLimits()
        got = {"MPC_THR_HOVER": d.hover, "MPC_TILTMAX_AIR": math.degrees(d.tilt_max),
               "MPC_THR_MIN": d.thr_min, "MPC_THR_MAX": d.thr_max}
        for name in list(got):
            try:
                got[name] = await self.action.get_param(name, timeout=timeout)
            except VehicleTimeout as exc:
                log.warning("vehicle %d: %s unread (%s), PX4's default %.3g", self.state.sysid, name, exc,
                            got[name])
        return ThrustLimits(got["MPC_THR_HOVER"], math.radians(got["MPC_TILTMAX_AIR"]),
                            got["MPC_THR_MIN"], got["MPC_THR_MAX"])

    def configure_attitude(self, limits: ThrustLimits, drag: float = 0.0) -> None:
        """Let ``set_acceleration_enu`` stream attitude setpoints within these limits (``drag``: the
        attitude model's, 1/s, which the hover thrust estimate takes out of climbs)."""
        self.streamer.configure_attitude(limits, drag=drag)

    def set_acceleration_enu(self, a_xyz: Any, yaw_rate: float = 0.0, ttl: float = 0.5) -> None:
        """World ENU acceleration (m/s^2) and yaw rate (rad/s), valid for ttl seconds, sent as
        SET_ATTITUDE_TARGET from the vehicle's heading now; a velocity hold while the heading is
        unknown (no attitude yet)."""
        yaw = self.state.yaw_enu
        if yaw is None or not math.isfinite(yaw) or self.streamer.limits is None:
            if self.streamer.limits is None:  # (configure_attitude never ran: a bug, not a crash)
                log.error("vehicle %d: acceleration setpoint without attitude limits: velocity hold",
                          self.state.sysid)
            self.streamer.hold()
            return
        v = self.state.velocity_enu
        vz = float(v[2]) if v is not None else None
        self.streamer.set_acceleration_enu(a_xyz, yaw_rate, ttl, float(yaw), vz)

    def hold_velocity(self) -> None:
        """Zero velocity from now on (the stream keeps running, so PX4 stays in OFFBOARD; not
        ``Action.hold``, which leaves OFFBOARD for AUTO.LOITER)."""
        self.streamer.hold()

    async def start(self, prestream: float = 1.0, attempts: int = 3, retry: float = OFFBOARD_RETRY) -> None:
        """Stream setpoints (hold if none set) for ``prestream`` s, then switch to OFFBOARD.

        PX4 answers TEMPORARILY_REJECTED until it has seen the stream for a while (about a
        second, counted from the first setpoint it took in: a prestream of exactly that races
        it), so that answer is retried every ``retry`` s while the stream keeps running, for
        ``(attempts - 1) x prestream`` s at most (was: ``prestream`` apart, a second lost).
        """
        if not self.streamer.running:
            self.streamer.start()
            await asyncio.sleep(prestream)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + (attempts - 1) * max(prestream, 0.2)
        said = False
        while True:
            try:
                await self.action.set_mode("OFFBOARD")
                return
            except CommandRejected:
                if loop.time() >= deadline:
                    raise
                if not said:
                    log.info("vehicle %d: OFFBOARD temporarily rejected, retrying", self.state.sysid)
                    said = True
                await asyncio.sleep(retry)

    async def stop(self, mode: str | None = "AUTO.LOITER") -> None:
        """Leave OFFBOARD into ``mode`` (hold by default), then stop streaming."""
        try:
            if mode is not None and self.state.mode == "OFFBOARD":
                await self.action.set_mode(mode)
        finally:
            self.streamer.hold()
            await self.streamer.stop()


# ---------------------------------------------------------------------------------- backend
class MavlinkVehicle:
    """One PX4 vehicle on a :class:`MavlinkLink`: telemetry, action and offboard plugins."""

    backend = "pymavlink"

    def __init__(
        self, link: MavlinkLink, sysid: int, swarm: SwarmOrigin, compid: int = 1, setpoint_rate: float = 20.0
    ) -> None:
        self.link = link
        self.sysid = sysid
        self.compid = compid
        self.state = VehicleState(sysid, swarm)
        ep = link.endpoint
        self.commands = CommandSender(
            self.send, sysid, compid, source_system=ep.mav.srcSystem, source_component=ep.mav.srcComponent
        )
        self.telemetry = Telemetry(self.state)
        self.action = Action(self.commands, self.state, self.send)
        plan = getattr(link, "plan", None)
        budgeted = plan is not None and plan.capacity is not None
        self.streamer = SetpointStreamer(self.send, sysid, lambda: self.state.anchor, setpoint_rate, compid,
                                         fill_gaps=budgeted)
        self._budgeted = budgeted  # (TIMESYNC: links.budget.TIMESYNC_HZ, the vehicle's requests unanswered)
        self.seen_ids: set[int] = set()  # message ids this vehicle sent (the streams a plan may stop)
        self.offboard = Offboard(self.streamer, self.action, self.state)
        self._unsub = ep.subscribe(sysid, self._on_message)
        self._tasks: list[asyncio.Task] = []
        self.owns_link = False  # set by links.connect(): closing the vehicle closes its endpoint

    @property
    def name(self) -> str:
        return f"vehicle {self.sysid}"

    def send(self, msg: Any) -> bool:
        return self.link.endpoint.send(msg, self.sysid)

    def _on_message(self, msg: Any, addr: tuple[str, int]) -> None:
        self.seen_ids.add(msg.get_msgId())
        kind = msg.get_type()
        if kind == "COMMAND_ACK":
            self.commands.on_ack(msg)
            return
        if kind == "PARAM_VALUE":
            self.action.on_param(msg)
            return
        if msg.get_srcComponent() != self.compid:
            return  # camera, gimbal, companion computer: not the autopilot
        if kind == "TIMESYNC":
            self._on_timesync(msg)
            return
        self.state.apply_mavlink(msg)

    def _on_timesync(self, msg: Any) -> None:
        """The vehicle's answer to our request (its clock in ``tc1``), or its own request
        (``tc1 = 0``, PX4 sends ten a second), answered as a ground station does: ``tc1`` our
        clock (ns), ``ts1`` echoed. Only frames from the vehicle's pinned address get here."""
        if msg.tc1 == 0:
            if not self._budgeted:  # (a radio's bytes go to the plan: its stream is stopped there)
                self.send(mavlink.MAVLink_timesync_message(int(self.state.clock() * 1e9), msg.ts1))
        else:
            self.state.timesync.on_reply(msg.tc1, msg.ts1)

    async def _request_timesync(self) -> None:
        """TIMESYNC requests at REQUEST_HZ for as long as the vehicle lives: the map from its boot
        clock to ours that the pose ages count on (``links.timesync``). On a budgeted link the
        link sends one request for all its vehicles instead (MavlinkLink.sync_clocks)."""
        if self._budgeted:
            self.link.sync_clocks()
            return
        sync = self.state.timesync
        period = 1.0 / REQUEST_HZ
        while True:
            self.send(mavlink.MAVLink_timesync_message(0, sync.request()))
            await asyncio.sleep(period)

    async def _request_origins(self) -> None:
        """Ask for HOME_POSITION and GPS_GLOBAL_ORIGIN (PX4 sends them rarely or only on request)."""
        for mid in (242, 49):
            try:
                await self.action.request_message(mid)
            except Exception as e:  # older firmware, or the vehicle is slow: the fallbacks remain
                log.debug("%s: REQUEST_MESSAGE %d: %s", self.name, mid, e)

    async def _trim_streams(self) -> None:
        """Ask for less of what the commander does not read. PX4's API link streams ~300
        messages a second. ODOMETRY (30 Hz, PX4 v1.14+) carries the pose and velocity of one
        estimator sample: with it, LOCAL_POSITION_NED, ATTITUDE_QUATERNION and ATTITUDE only
        repeat it (without it, ATTITUDE still repeats ATTITUDE_QUATERNION). GLOBAL_POSITION_INT
        (~50 Hz) only anchors a vehicle that sends no origin. With the stub: 53 messages a second
        per vehicle (~78 with the pose from two streams, ~178 untrimmed)."""
        plan = getattr(self.link, "plan", None)
        if plan is not None and plan.capacity is not None:
            await self._apply_plan(plan.streams)
            return
        try:
            gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
            await self.action.set_message_rate(gpi, TRIMMED_GLOBAL_POSITION_HZ)
            try:
                await self.telemetry.wait_for(lambda s: s.odometry, ODOMETRY_WAIT, "ODOMETRY in local NED")
                repeats = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE")
            except VehicleTimeout:
                await self.telemetry.wait_for(lambda s: s.quaternion_attitude, 30.0, "ATTITUDE_QUATERNION")
                repeats = ("ATTITUDE",)
            for name in repeats:
                await self.action.set_message_rate(getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), None)
        except Exception as e:  # the vehicle streams as it likes: more to parse, nothing wrong
            log.info("%s: telemetry streams left as they are (%s)", self.name, e)

    async def _apply_plan(self, streams: dict[int, float]) -> None:
        """A budgeted link's plan (links/budget.py): its streams at its rates first, then, once
        the vehicle is anchored (HOME_POSITION and GPS_GLOBAL_ORIGIN may be what anchors it),
        every other stream it sends stopped, twice a second apart for the late ones."""
        async def rate(mid: int, hz: float | None) -> None:
            try:
                await self.action.set_message_rate(mid, hz)
            except Exception as e:  # one refused stream is more bytes, not a failure
                log.info("%s: stream %d at %s Hz: %s", self.name, mid, hz, e)

        for mid, hz in streams.items():
            await rate(mid, hz)
        with contextlib.suppress(VehicleTimeout):
            await self.telemetry.wait_for(lambda s: s.pose is not None, 30.0, "anchored pose")
        stopped: set[int] = set()
        for _ in range(2):
            for mid in sorted(self.seen_ids - set(streams) - stopped - NOT_STREAMS):
                stopped.add(mid)
                await rate(mid, None)
            await asyncio.sleep(1.0)
        log.info("%s: streams as planned (%s); stopped %s", self.name,
                 ", ".join(f"{m} {hz:g} Hz" for m, hz in streams.items()), sorted(stopped))

    async def wait_ready(self, timeout: float = 10.0, anchored: bool = True) -> None:
        """Wait for a HEARTBEAT and (by default) an anchored pose in the world frame."""
        await self.telemetry.wait_for(lambda s: s.age("heartbeat") < LOST_AFTER, timeout, "HEARTBEAT")
        if not self._tasks:
            loop = asyncio.get_running_loop()
            self._tasks += [loop.create_task(self._request_origins()), loop.create_task(self._trim_streams()),
                            loop.create_task(self._request_timesync())]
        if anchored:
            await self.telemetry.wait_for(
                lambda s: s.pose is not None, timeout, "anchored pose (origin + local position + attitude)"
            )
        # what a HEARTBEAT does not say (health, landed state; PX4 streams both at 5 Hz): briefly,
        # a vehicle that sends neither is still connected
        with contextlib.suppress(VehicleTimeout):
            await self.telemetry.wait_for(lambda s: s.age("sys_status") < LOST_AFTER
                                          and s.age("extended_state") < LOST_AFTER, STATUS_WAIT, "SYS_STATUS")

    @property
    def stats(self) -> Any:
        """The endpoint's LinkStats (dropped packets by reason)."""
        return self.link.endpoint.stats

    @property
    def spoofers(self) -> dict[tuple[str, int], int]:
        """(host, port) of every other source that claimed this vehicle's system id while it
        was pinned to its own address, with the frames each sent (all dropped, never answered)."""
        return self.link.endpoint.foreign_addresses(self.sysid)

    async def _shutdown(self) -> None:
        await self.streamer.stop()
        for t in self._tasks:
            t.cancel()
        self._unsub()

    async def close(self) -> None:
        if self.owns_link:
            await self.link.close()
        else:
            await self._shutdown()
            self.link.vehicles.pop(self.sysid, None)


class MavlinkLink:
    """One endpoint + its 1 Hz GCS heartbeat; vehicles on it are demultiplexed by system id."""

    def __init__(self, endpoint: MavEndpoint, swarm: SwarmOrigin, setpoint_rate: float = 20.0) -> None:
        self.endpoint = endpoint
        endpoint.repin_after = LOST_AFTER  # a vehicle may move address once it counts as lost
        self.swarm = swarm
        self.setpoint_rate = setpoint_rate
        self.plan: LinkPlan | None = None  # the link budget's stream plan (set before vehicles are made)
        self.vehicles: dict[int, MavlinkVehicle] = {}
        self.heartbeat = GcsHeartbeat(endpoint.broadcast)  # (to the vehicles' pinned addresses only)
        endpoint.on_pin.append(self._greet)
        self._seen: dict[int, asyncio.Event] = {}
        self._sync_task: asyncio.Task | None = None  # a budgeted link's TIMESYNC requests (sync_clocks)
        self._heartbeats: dict[int, tuple[Any, tuple[str, int], float]] = {}  # the last, when (monotonic s)
        # discovery: only the HEARTBEATs of systems without a vehicle here are decoded for it
        self._unsub = endpoint.subscribe(None, self._on_any,
                                         msgids=frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT}))

    @classmethod
    async def open(
        cls,
        url: str,
        swarm: SwarmOrigin | None = None,
        *,
        src_system: int = DEFAULT_SRC_SYSTEM,
        src_component: int = DEFAULT_SRC_COMPONENT,
        signing_key: bytes | None = None,
        setpoint_rate: float = 20.0,
    ) -> MavlinkLink:
        ep = await MavEndpoint.open(url, src_system, src_component)
        if signing_key is not None:
            from links.signing import enable_signing

            enable_signing(ep, signing_key)
        link = cls(ep, swarm if swarm is not None else SwarmOrigin(), setpoint_rate)
        link.heartbeat.start()
        return link

    def sync_clocks(self) -> None:
        """Start the link's TIMESYNC requests (a budgeted link): one at TIMESYNC_HZ for every
        vehicle on it. PX4 answers every TIMESYNC request it hears, whatever its target
        (mavlink_timesync.cpp), so on a shared radio one request per vehicle would bring n
        answers each: n * n frames a second where n do. Every vehicle's clock map takes the
        request as its own (ClockSync.expect) and its own answer to it."""
        if self._sync_task is None:
            self._sync_task = asyncio.get_running_loop().create_task(self._sync_clocks())

    async def _sync_clocks(self) -> None:
        while True:
            vehicles = list(self.vehicles.values())
            if vehicles:
                ts1 = vehicles[0].state.timesync.request()
                for v in vehicles[1:]:
                    v.state.timesync.expect(ts1)
                self.endpoint.broadcast(mavlink.MAVLink_timesync_message(0, ts1))
            await asyncio.sleep(1.0 / TIMESYNC_HZ)

    def _greet(self, sysid: int, addr: tuple[str, int]) -> None:
        """A vehicle just pinned hears the GCS at once, not at the heartbeat's next second."""
        self.endpoint.send(heartbeat_message(), sysid)

    def _on_any(self, msg: Any, addr: tuple[str, int]) -> None:
        if msg.get_type() == "HEARTBEAT" and msg.type != MAV_TYPE_GCS:
            sid = msg.get_srcSystem()
            self._heartbeats[sid] = (msg, addr, time.monotonic())
            ev = self._seen.setdefault(sid, asyncio.Event())
            ev.set()

    @property
    def discovered(self) -> list[int]:
        return sorted(s for s, e in self._seen.items() if e.is_set())

    async def discover(self, count: int = 1, timeout: float = 10.0) -> list[int]:
        """System ids of the first ``count`` autopilots heard on this endpoint."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while len(self.discovered) < count:
            if loop.time() >= deadline:
                raise VehicleTimeout(
                    f"{self.endpoint.address}: heard {len(self.discovered)} of {count} vehicles "
                    f"within {timeout:g} s (ids {self.discovered})"
                )
            await asyncio.sleep(0.02)
        return self.discovered[:count]

    def vehicle(self, sysid: int, compid: int = 1) -> MavlinkVehicle:
        """The vehicle ``sysid``; a new one starts from the HEARTBEAT that discovered it, if that
        came within HEARTBEAT_REUSE (PX4 sends one a second: waiting for the next cost every
        connect a second)."""
        if sysid not in self.vehicles:
            v = self.vehicles[sysid] = MavlinkVehicle(self, sysid, self.swarm, compid, self.setpoint_rate)
            msg, addr, when = self._heartbeats.get(sysid, (None, None, -math.inf))
            if msg is not None and time.monotonic() - when < HEARTBEAT_REUSE:
                v._on_message(msg, addr)
        return self.vehicles[sysid]

    async def close(self) -> None:
        if self._sync_task is not None:
            self._sync_task.cancel()
        for v in list(self.vehicles.values()):
            await v._shutdown()
        self.vehicles.clear()
        await self.heartbeat.stop()
        self._unsub()
        self.endpoint.close()


__all__ = [
    "Action",
    "LinkError",
    "MavlinkLink",
    "MavlinkVehicle",
    "Offboard",
    "Telemetry",
    "VehicleTimeout",
    "mavlink",
]
