"""Per-vehicle state with the age of every field, decoded from MAVLink (or fed by MAVSDK).

The state keeps the vehicle's raw local NED estimate and maps it into the swarm's one world
ENU frame through a :class:`~links.frames.VehicleAnchor` computed once per vehicle from its
geodetic origin (GPS_GLOBAL_ORIGIN, else HOME_POSITION minus home's local position, else
GLOBAL_POSITION_INT minus the local position at the same instant). Until a vehicle is anchored
its pose is ``None``: the commander must never assume a shared local frame (PX4 multi-vehicle
SITL instances all read ~(0,0,0) locally although spawned apart).
"""

from __future__ import annotations

import logging
import math
import operator
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from commander import dq
from links.frames import (
    GeoPoint,
    SwarmFrame,
    VehicleAnchor,
    euler_ned_to_quat,
    frd_to_ned,
    local_to_world,
    world_poses,
)
from links.smoothing import PositionSmoother
from links.timesync import ClockSync

log = logging.getLogger(__name__)

# PX4 custom_mode = (main << 16) | (sub << 24)
PX4_MAIN = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
    9: "TERMINATION",
}
# Modes only a pilot selects (RC or a ground station): a vehicle in one is flown by a person.
PILOT_MODES = frozenset({"MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED", "RATTITUDE"})
PX4_AUTO_SUB = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    7: "RTGS",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
    10: "VTOL_TAKEOFF",
}
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
PX4_MODES.update({f"AUTO.{name}": (4, sub) for sub, name in PX4_AUTO_SUB.items()})
PX4_MODES["HOLD"] = PX4_MODES["AUTO.LOITER"]
PX4_MODES["RTL"] = PX4_MODES["AUTO.RTL"]
PX4_MODES["LAND"] = PX4_MODES["AUTO.LAND"]
PX4_MODES["TAKEOFF"] = PX4_MODES["AUTO.TAKEOFF"]

LANDED_STATES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}

# MAV_SYS_STATUS_SENSOR bits
SENSOR_GYRO, SENSOR_ACCEL, SENSOR_MAG, SENSOR_BARO, SENSOR_GPS = 1, 2, 4, 8, 32
SENSOR_PREARM_CHECK = 0x10000000
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_TYPE_GCS = 6
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, MAV_FRAME_ESTIM_NED = 1, 12, 18  # (18: dropped from common)
_ODOMETRY_POSE_FRAMES = (MAV_FRAME_LOCAL_NED, MAV_FRAME_ESTIM_NED)
_ODOMETRY_VELOCITY_FRAMES = (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD)
# ms: a pose stamped this much before the newest one is the autopilot rebooted (its clock starts
# again at 0), not a late datagram; a pose stamped less before it arrived out of order
_REBOOT_JUMP_MS = 10_000
# s: a pose stamped this far after its arrival (mapped to our clock) says the clock offset is
# wrong, not that the pose is fresh; its age counts from its arrival
_FUTURE_TOLERANCE = 0.05
RAW_SAMPLES = 32  # raw poses kept per vehicle: a second at PX4's 30 Hz, five 5 Hz periods
NO_TIMESYNC_AFTER = 3.0  # s of poses without a clock offset before that is logged (once)

ORIGIN_PRIORITY = {"gps_global_origin": 3, "home_position": 2, "global_minus_local": 1, "given": 4}


def decode_px4_mode(custom_mode: int) -> str:
    """PX4 custom_mode -> 'POSCTL', 'OFFBOARD', 'AUTO.LOITER', ... ('UNKNOWN(n)' otherwise)."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = PX4_MAIN.get(main)
    if name is None:
        return f"UNKNOWN({custom_mode})"
    if main == 4:
        return f"AUTO.{PX4_AUTO_SUB.get(sub, str(sub))}"
    return name


def encode_px4_mode(name: str) -> tuple[int, int]:
    """Mode name -> (main, sub) for DO_SET_MODE; raises ValueError naming the known modes."""
    key = name.upper()
    if key not in PX4_MODES:
        raise ValueError(f"unknown PX4 mode {name!r}; known: {', '.join(sorted(PX4_MODES))}")
    return PX4_MODES[key]


class SwarmOrigin:
    """The shared, set-once geodetic origin of the world frame (given, or a vehicle's home)."""

    def __init__(self, origin: GeoPoint | None = None, first_sysid: int | None = None) -> None:
        self.frame: SwarmFrame | None = SwarmFrame(origin) if origin is not None else None
        self.first_sysid = first_sysid  # whose home anchors an unset origin (None: anyone's)
        self.set_by: str = "given" if origin is not None else ""

    def offer_home(self, sysid: int, home: GeoPoint) -> None:
        if self.frame is None and (self.first_sysid is None or self.first_sysid == sysid):
            self.frame = SwarmFrame(home)
            self.set_by = f"home of vehicle {sysid}"
            log.info("world ENU origin = %s (%s)", home, self.set_by)


@dataclass
class Health:
    present: int = 0
    enabled: int = 0
    health: int = 0

    def ok(self, bit: int) -> bool:
        """Present, enabled and healthy (what MAVSDK's calibration / health flags mean)."""
        return bool(self.present & bit and self.enabled & bit and self.health & bit)

    @property
    def armable(self) -> bool:
        """PX4's pre-arm check bit; absent means 'not reported' (assume armable)."""
        if not self.present & SENSOR_PREARM_CHECK:
            return True
        return bool(self.health & SENSOR_PREARM_CHECK)

    @property
    def sensors_ok(self) -> bool:
        return all(self.ok(b) for b in (SENSOR_GYRO, SENSOR_ACCEL, SENSOR_MAG))


class VehicleState:
    """Latest telemetry of one vehicle; ``age(field)`` is monotonic seconds since its update.

    A pose's age (``local_position``, ``attitude``) counts from when the vehicle sampled it, its
    stamp mapped onto our clock by ``timesync`` (TIMESYNC round trips), whenever that map is
    known; never from later than its arrival: a late datagram looks as old as it is, a stamp
    that maps into the future (a wrong offset) does not make a pose fresher than its arrival."""

    FIELDS = (
        "heartbeat",
        "local_position",
        "attitude",
        "global_position",
        "home",
        "origin",
        "sys_status",
        "battery",
        "extended_state",
        "gps",
        "status_text",
    )

    def __init__(
        self,
        sysid: int,
        swarm: SwarmOrigin | None = None,
        clock: Callable[[], float] = time.monotonic,
        fallback_origin_after: float = 2.0,
    ) -> None:
        self.sysid = sysid
        self.swarm = swarm if swarm is not None else SwarmOrigin()
        self.clock = clock
        self._stamp: dict[str, float] = {}
        self._arrival: dict[str, float] = {}  # when each sampled field last arrived (our clock)
        self.created = clock()
        self.timesync = ClockSync(f"vehicle {sysid}", clock)
        self.pose_delay = math.nan  # s from the last pose's sampling to its arrival (NaN: unknown)
        self.future_stamps = 0  # poses stamped after their arrival beyond the tolerance
        self._said_no_sync = False
        self.fallback_origin_after = fallback_origin_after
        # raw
        self.autopilot = 0
        self.vehicle_type = 0
        self.base_mode = 0
        self.custom_mode = 0
        self.system_status = 0
        self.p_ned: np.ndarray | None = None  # smoothed (links.smoothing): raw on a smooth stream
        self.v_ned: np.ndarray | None = None
        self.local_time_ms = 0
        self.smoother = PositionSmoother()
        # the last stamped poses as received, unsmoothed (period_samples): (time_ms, north, east,
        # down, v_north, v_east, v_down) as plain floats
        self.raw_samples: deque[tuple[float, ...]] = deque(maxlen=RAW_SAMPLES)
        # (3,) m^2: the estimator's own variance of its NED position (None: not reported), from
        # ODOMETRY's pose_covariance or, without it, ESTIMATOR_STATUS's accuracies
        self.position_var: np.ndarray | None = None
        self._position_var_from = ""
        self.q_ned: np.ndarray | None = None  # FRD -> NED
        self.rates_frd: np.ndarray | None = None
        self.global_position: GeoPoint | None = None
        self.relative_alt = math.nan
        self.home: GeoPoint | None = None
        self.home_local_ned: np.ndarray | None = None
        self.origin: GeoPoint | None = None
        self.origin_source = ""
        self.anchor: VehicleAnchor | None = None
        self.health = Health()
        self.battery_voltage = math.nan
        self.battery_remaining = math.nan  # 0..1
        self.landed_state = 0
        self.gps_fix = 0
        self.satellites = 0
        self.last_text = ""
        self.messages = 0
        self.out_of_order = 0  # poses older than the newest one, dropped (UDP reorders)
        self._quat_seen = False
        self._odometry_seen = False
        self._fallback_origin: GeoPoint | None = None
        # called with this state as each local position lands (LOCAL_POSITION_NED or ODOMETRY; the
        # commander's tick waits on it)
        self.on_local_position: Callable[[VehicleState], None] | None = None

    @property
    def quaternion_attitude(self) -> bool:
        """Whether ATTITUDE_QUATERNION or ODOMETRY carries the attitude (ATTITUDE is then ignored)."""
        return self._quat_seen

    @property
    def odometry(self) -> bool:
        """Whether ODOMETRY in the EKF's local NED frame carries the pose (one estimator sample for
        position, velocity and attitude, where LOCAL_POSITION_NED and ATTITUDE_QUATERNION are two)."""
        return self._odometry_seen

    # ------------------------------------------------------------------ ages
    def touch(self, name: str) -> None:
        self._stamp[name] = self.clock()

    def _touch_sampled(self, name: str, time_ms: int) -> None:
        """Stamp ``name`` with when the vehicle sampled it (``time_ms``, its boot clock), mapped
        to our clock; its arrival where that map is unknown, or the stamp maps after it."""
        now = self.clock()
        self._arrival[name] = now
        sampled = self.timesync.to_local(time_ms * 1e-3) if time_ms > 0 else None
        if sampled is None:
            self._stamp[name] = now
            if not self._said_no_sync and time_ms > 0 and now - self.created > NO_TIMESYNC_AFTER:
                self._said_no_sync = True
                log.info("vehicle %d: no clock offset (no usable TIMESYNC answer): pose ages count "
                         "from arrival, a late pose looks fresh", self.sysid)
            return
        if name != "local_position":
            self._stamp[name] = min(now, sampled)
            return
        self.pose_delay = now - sampled
        if sampled > now + _FUTURE_TOLERANCE:
            self.future_stamps += 1
            if self.future_stamps == 1:
                log.warning("vehicle %d: pose stamped %.3f s after its arrival: its age counts "
                            "from arrival", self.sysid, sampled - now)
        self._stamp[name] = min(now, sampled)

    def age(self, name: str) -> float:
        """Seconds since the field was last updated (inf if never)."""
        t = self._stamp.get(name)
        return math.inf if t is None else self.clock() - t

    def arrival_age(self, name: str) -> float:
        """Seconds since a pose field's datagram arrived (inf if never): for what waits on
        deliveries (the tick's phase lock to the telemetry), never for how old the pose is."""
        t = self._arrival.get(name)
        return math.inf if t is None else self.clock() - t

    def ages(self) -> dict[str, float]:
        return {f: self.age(f) for f in self.FIELDS}

    def stale(self, timeout: float = 1.0) -> bool:
        """True when position or attitude is older than timeout, or HEARTBEAT older than
        max(timeout, 3 s) (it only comes at 1 Hz) — DESIGN section 7: never fly on stale data."""
        if max(self.age("local_position"), self.age("attitude")) > timeout:
            return True
        return self.age("heartbeat") > max(timeout, 3.0)

    # ------------------------------------------------------------------ derived
    @property
    def armed(self) -> bool:
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        if not self._stamp.get("heartbeat"):
            return "UNKNOWN"
        return decode_px4_mode(self.custom_mode)

    @property
    def landed(self) -> str:
        return LANDED_STATES.get(self.landed_state, str(self.landed_state))

    @property
    def in_air(self) -> bool:
        return self.landed_state in (2, 3, 4)

    @property
    def height_above_home(self) -> float:
        """m above PX4's HOME_POSITION (set at arming), in its own local frame: an estimate that
        drifted on the ground drifted the home with it. NaN until both are known."""
        if self.p_ned is not None and self.home_local_ned is not None:
            return float(self.home_local_ned[2] - self.p_ned[2])
        return float(self.relative_alt)

    @property
    def position_enu(self) -> np.ndarray | None:
        if self.anchor is None or self.p_ned is None:
            return None
        return self.anchor.position_to_world(self.p_ned)

    @property
    def velocity_enu(self) -> np.ndarray | None:
        if self.anchor is None or self.v_ned is None:
            return None
        return self.anchor.velocity_to_world(self.v_ned)

    @property
    def attitude_enu(self) -> np.ndarray | None:
        """Body FLU -> world ENU unit quaternion (w, x, y, z)."""
        if self.q_ned is None:
            return None
        if self.anchor is not None:
            return self.anchor.attitude_to_world(self.q_ned)
        from links.frames import q_ned_frd_to_enu_flu

        return q_ned_frd_to_enu_flu(self.q_ned)

    @property
    def yaw_enu(self) -> float:
        q = self.attitude_enu
        return math.nan if q is None else float(dq.yaw(np.concatenate([q, np.zeros(4)])))

    @property
    def pose(self) -> np.ndarray | None:
        """Unit DQ (vec8) of the pose in world ENU, or None until anchored with telemetry."""
        p, q = self.position_enu, self.attitude_enu
        if p is None or q is None:
            return None
        return dq.from_pose(p, q)

    # ------------------------------------------------------------------ updates (backend-agnostic)
    def update_heartbeat(
        self,
        base_mode: int,
        custom_mode: int,
        autopilot: int = 12,
        vehicle_type: int = 2,
        system_status: int = 0,
    ) -> None:
        self.base_mode, self.custom_mode = int(base_mode), int(custom_mode)
        self.autopilot, self.vehicle_type, self.system_status = autopilot, vehicle_type, system_status
        self.touch("heartbeat")
        self._try_anchor()

    def _late(self, time_ms: int) -> bool:
        """A pose stamped before the newest one taken: UDP delivered it out of order (after a
        latency spike the delayed datagrams arrive among fresh ones). Taking it would move the
        vehicle back in time and stamp the old pose fresh. Unstamped poses (0) are never late."""
        back = 0 < time_ms < self.local_time_ms
        late = back and self.local_time_ms - time_ms < _REBOOT_JUMP_MS
        if late:
            self.out_of_order += 1
        elif back:  # the clock started again: its offset to ours is not the one measured
            self.raw_samples.clear()
            self.timesync.reset(f"rebooted: pose stamp back from {self.local_time_ms} to {time_ms} ms")
        return late

    def update_local_position(self, p_ned: Any, v_ned: Any, time_ms: int = 0) -> None:
        time_ms = int(time_ms)
        if self._late(time_ms):
            return
        p, v = np.asarray(p_ned, dtype=float), np.asarray(v_ned, dtype=float)
        # (an unstamped pose cannot be smoothed: it is taken as it is)
        self.p_ned = self.smoother.update(p, v, time_ms * 1e-3) if time_ms > 0 else p
        self.v_ned = v
        if time_ms > 0 and (not self.raw_samples or time_ms > self.raw_samples[-1][0]):
            self.raw_samples.append((time_ms, *p.tolist(), *v.tolist()))
        self.local_time_ms = time_ms
        self._touch_sampled("local_position", time_ms)
        if self.on_local_position is not None:
            self.on_local_position(self)

    def update_attitude(self, q_ned_frd: Any, rates_frd: Any = (0.0, 0.0, 0.0), time_ms: int = 0) -> bool:
        """Whether it was taken: a quaternion that is not unit (garbage, or all zeros for
        "unknown") is a lost sample."""
        if not _unit(q_ned_frd):
            return False
        self.q_ned = np.asarray(q_ned_frd, dtype=float)
        self.rates_frd = np.asarray(rates_frd, dtype=float)
        self._touch_sampled("attitude", int(time_ms))
        return True

    def update_global_position(self, geo: GeoPoint, relative_alt: float = math.nan, time_ms: int = 0) -> None:
        self.global_position = geo
        self.relative_alt = relative_alt
        self.touch("global_position")
        if self.p_ned is not None and self.origin_source == "" and self.anchor is None:
            # candidate origin = global fix minus the local estimate at the same instant
            p = self.p_ned
            if time_ms and self.local_time_ms and self.v_ned is not None:
                p = p + self.v_ned * (time_ms - self.local_time_ms) * 1e-3
            self._fallback_origin = geo.offset_ned(-p)
        self._try_anchor()

    def update_home(self, geo: GeoPoint, local_ned: Any | None = None) -> None:
        self.home = geo
        self.home_local_ned = None if local_ned is None else np.asarray(local_ned, dtype=float)
        self.touch("home")
        self.swarm.offer_home(self.sysid, geo)
        origin = geo if local_ned is None else geo.offset_ned(-np.asarray(local_ned, dtype=float))
        self.set_origin(origin, "home_position")

    def set_origin(self, origin: GeoPoint, source: str) -> None:
        """Offer a local-frame origin; a better source may replace a worse one while disarmed."""
        if self.origin is not None:
            better = ORIGIN_PRIORITY.get(source, 0) > ORIGIN_PRIORITY.get(self.origin_source, 0)
            if not better or (self.anchor is not None and self.armed):
                return
        self.origin, self.origin_source = origin, source
        self.touch("origin")
        if self.anchor is not None:
            log.info("vehicle %d: origin re-anchored from %s", self.sysid, source)
            self.anchor = None
        self._try_anchor()

    def update_sys_status(
        self, present: int, enabled: int, health: int, voltage: float = math.nan, remaining: float = math.nan
    ) -> None:
        self.health = Health(int(present), int(enabled), int(health))
        if not math.isnan(voltage):
            self.battery_voltage = voltage
        if not math.isnan(remaining):
            self.battery_remaining = remaining
        self.touch("sys_status")

    def update_battery(self, voltage: float, remaining: float) -> None:
        self.battery_voltage, self.battery_remaining = voltage, remaining
        self.touch("battery")

    def update_extended_state(self, landed_state: int) -> None:
        self.landed_state = int(landed_state)
        self.touch("extended_state")

    def update_gps(self, fix_type: int, satellites: int) -> None:
        self.gps_fix, self.satellites = int(fix_type), int(satellites)
        self.touch("gps")

    def _try_anchor(self) -> None:
        if self.anchor is not None:
            return
        if self.origin is None:
            fb = self._fallback_origin
            if fb is None or self.clock() - self.created < self.fallback_origin_after:
                return
            self.origin, self.origin_source = fb, "global_minus_local"
            self.touch("origin")
        if self.swarm.frame is None:
            return
        self.anchor = self.swarm.frame.anchor(self.origin, self.origin_source)
        log.info(
            "vehicle %d: local NED origin %s (%s) at world ENU %s",
            self.sysid,
            self.origin,
            self.origin_source,
            np.round(self.anchor.offset, 3),
        )

    # ------------------------------------------------------------------ MAVLink decoding
    def _apply_odometry(self, msg: Any) -> None:
        """ODOMETRY of the autopilot's estimator: pose frame LOCAL_NED (ESTIM_NED up to PX4
        v1.13), velocity in LOCAL_NED (PX4 v1.14+) or BODY_FRD (before). Other frames (external
        vision loopback, FRD frames of arbitrary heading) are not the local NED frame: ignored."""
        if msg.frame_id not in _ODOMETRY_POSE_FRAMES or msg.child_frame_id not in _ODOMETRY_VELOCITY_FRAMES:
            return
        p, q = (msg.x, msg.y, msg.z), msg.q
        v = (msg.vx, msg.vy, msg.vz)
        ms = msg.time_usec // 1000
        if self._late(ms):  # (before its attitude is taken)
            return
        if not math.isfinite(p[0] + p[1] + p[2] + v[0] + v[1] + v[2]) or not self.update_attitude(
                q, (msg.rollspeed, msg.pitchspeed, msg.yawspeed), ms):
            return
        if msg.child_frame_id == MAV_FRAME_BODY_FRD:
            v = frd_to_ned(q, v)
        self._quat_seen = self._odometry_seen = True
        self._odometry_variance(msg.pose_covariance)
        self.update_local_position(p, v, ms)  # last: the tick may start on it

    def _odometry_variance(self, cov: Any) -> None:
        """The position variances on ODOMETRY's pose covariance diagonal (upper triangle, row
        major: entries 0, 6, 11; PX4 v1.16 sends NaN off the diagonal). A NaN first entry means
        unknown: then ESTIMATOR_STATUS's, if it comes, is kept."""
        var = (cov[0], cov[6], cov[11])
        if all(math.isfinite(c) and c >= 0.0 for c in var):
            self.position_var, self._position_var_from = np.array(var, dtype=float), "odometry"
        elif self._position_var_from == "odometry":
            self.position_var, self._position_var_from = None, ""

    def _estimator_status(self, horizontal: float, vertical: float) -> None:
        """ESTIMATOR_STATUS's 1-sigma accuracies (PX4: pos_horiz_accuracy = sqrt(var_N + var_E),
        0.29 m for 0.042 + 0.042 m^2 in px4-sih-v1.16), used when ODOMETRY carries none."""
        if self._position_var_from == "odometry":
            return
        if math.isfinite(horizontal) and math.isfinite(vertical) and horizontal >= 0 and vertical >= 0:
            h2 = horizontal * horizontal / 2.0
            self.position_var = np.array([h2, h2, vertical * vertical])
            self._position_var_from = "estimator_status"

    def apply_mavlink(self, msg: Any) -> None:
        """Update from one pymavlink message of this system (unknown types are ignored)."""
        self.messages += 1
        t = msg.get_type()
        if t == "ODOMETRY":  # (first: with it, the most frequent)
            self._apply_odometry(msg)
        elif t == "HEARTBEAT":
            if msg.type == MAV_TYPE_GCS:
                return  # another ground station on the same link, not the autopilot
            self.update_heartbeat(msg.base_mode, msg.custom_mode, msg.autopilot, msg.type, msg.system_status)
        elif t == "LOCAL_POSITION_NED":
            self.update_local_position((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), msg.time_boot_ms)
        elif t == "ATTITUDE_QUATERNION":
            rates = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if self.update_attitude((msg.q1, msg.q2, msg.q3, msg.q4), rates, msg.time_boot_ms):
                self._quat_seen = True
        elif t == "ATTITUDE":
            if not self._quat_seen:
                self.update_attitude(
                    euler_ned_to_quat(msg.roll, msg.pitch, msg.yaw),
                    (msg.rollspeed, msg.pitchspeed, msg.yawspeed),
                    msg.time_boot_ms,
                )
        elif t == "GLOBAL_POSITION_INT":
            self.update_global_position(
                GeoPoint.from_int(msg.lat, msg.lon, msg.alt), msg.relative_alt * 1e-3, msg.time_boot_ms
            )
        elif t == "HOME_POSITION":
            self.update_home(
                GeoPoint.from_int(msg.latitude, msg.longitude, msg.altitude), (msg.x, msg.y, msg.z)
            )
        elif t == "GPS_GLOBAL_ORIGIN":
            self.set_origin(GeoPoint.from_int(msg.latitude, msg.longitude, msg.altitude), "gps_global_origin")
        elif t == "SYS_STATUS":
            v = msg.voltage_battery * 1e-3 if msg.voltage_battery != 65535 else math.nan
            r = msg.battery_remaining / 100.0 if msg.battery_remaining >= 0 else math.nan
            self.update_sys_status(
                msg.onboard_control_sensors_present,
                msg.onboard_control_sensors_enabled,
                msg.onboard_control_sensors_health,
                v,
                r,
            )
        elif t == "BATTERY_STATUS":
            v = msg.voltages[0] * 1e-3 if msg.voltages and msg.voltages[0] != 65535 else math.nan
            r = msg.battery_remaining / 100.0 if msg.battery_remaining >= 0 else math.nan
            self.update_battery(v, r)
        elif t == "EXTENDED_SYS_STATE":
            self.update_extended_state(msg.landed_state)
        elif t == "GPS_RAW_INT":
            self.update_gps(msg.fix_type, msg.satellites_visible)
        elif t == "ESTIMATOR_STATUS":
            self._estimator_status(msg.pos_horiz_accuracy, msg.pos_vert_accuracy)
        elif t == "STATUSTEXT":
            self.last_text = msg.text
            self.touch("status_text")

    def summary(self) -> dict[str, Any]:
        """A JSON-friendly snapshot (dashboard, logs)."""
        p = self.position_enu
        v = self.velocity_enu
        return {
            "sysid": self.sysid,
            "mode": self.mode,
            "armed": self.armed,
            "landed": self.landed,
            "position_enu": None if p is None else [round(float(c), 3) for c in p],
            "velocity_enu": None if v is None else [round(float(c), 3) for c in v],
            "yaw_enu": self.yaw_enu,
            "battery": self.battery_remaining,
            "armable": self.health.armable,
            "origin_source": self.origin_source,
            "ages": {k: round(a, 3) for k, a in self.ages().items()},
            "pose_delay": round(self.pose_delay, 4) if math.isfinite(self.pose_delay) else None,
            "clock": self.timesync.summary(),
        }


def _unit(q: Any) -> bool:
    """Finite and of unit norm to 1 % (PX4's float32 quaternions are unit to ~1e-7)."""
    w, x, y, z = map(float, q)
    n2 = w * w + x * x + y * y + z * z
    return math.isfinite(n2) and abs(n2 - 1.0) < 0.02


def world_states(states: Sequence[VehicleState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses (m, 8, unit DQ), velocities (m, 3), world ENU, and pose ages (m,) of many vehicles,
    all read at one instant in one batched conversion (``VehicleState.pose`` one at a time
    took 5 ms a control tick for 50 vehicles). NaN rows (age inf) where a vehicle is not
    anchored yet or has sent no position or attitude."""
    m = len(states)
    poses, vel, ages = np.full((m, 8), np.nan), np.full((m, 3), np.nan), np.full(m, math.inf)
    ok = [i for i, s in enumerate(states) if s.anchor is not None and s.p_ned is not None
          and s.q_ned is not None]
    if ok:
        sel = [states[i] for i in ok]
        p, v, q = world_poses(*_stacked_anchors(tuple(s.anchor for s in sel)),
                              np.array([s.p_ned for s in sel]), np.array([s.v_ned for s in sel]),
                              np.array([s.q_ned for s in sel]))
        poses[ok], vel[ok] = dq.from_pose(p, q), v
        ages[ok] = [s.age("local_position") for s in sel]
    return poses, vel, ages


@dataclass
class PeriodSamples:
    """Many vehicles' raw position samples since a stamp each, as their means (world ENU): the
    estimator's measurement when it tracks the position (commander.estimation, ``position``). The
    means of k white samples are k times less noisy, and the mean is the position at the mean
    stamp for a vehicle moving at a steady velocity."""

    position: np.ndarray  # (m, 3) m, NaN rows: no new sample
    velocity: np.ndarray  # (m, 3) m/s
    age: np.ndarray  # (m,) s since the mean stamp (inf: no new sample)
    count: np.ndarray  # (m,) samples in the means
    noise_var: np.ndarray  # (m, 3) m^2: one sample's white noise (PositionSmoother.noise), world axes
    newest: np.ndarray  # (m,) ms: the newest stamp taken (the next call's ``since``)


def period_samples(states: Sequence[VehicleState], since: Sequence[int]) -> PeriodSamples:
    """The raw samples of each vehicle stamped after ``since`` (ms, its own boot clock; all it has
    if its newest is older: it rebooted), averaged and brought to world ENU in one batch."""
    m = len(states)
    pos, vel, noise = np.full((m, 3), np.nan), np.full((m, 3), np.nan), np.zeros((m, 3))
    age, count, newest = np.full(m, math.inf), np.zeros(m, int), np.asarray(since, float).copy()
    rows: list[tuple[float, ...]] = []  # every vehicle's new samples, one after the other
    starts, taken, anchors, now_age = [], [], [], []
    for i, (s, after) in enumerate(zip(states, since)):
        raw = s.raw_samples
        if s.anchor is None or not raw:
            continue
        last = raw[-1][0]
        new = [r for r in raw if r[0] > after] if last >= after else list(raw)
        if not new:
            continue
        starts.append(len(rows))
        rows.extend(new)
        count[i], newest[i] = len(new), last
        noise[i] = s.smoother.noise[[1, 0, 2]] ** 2  # (NED -> ENU: the anchors' rotations swap axes)
        taken.append(i)
        anchors.append(s.anchor)
        now_age.append(s.age("local_position"))
    if taken:  # one batch for the whole swarm: the means, then the anchors' maps
        mean = np.add.reduceat(np.array(rows), starts, axis=0) / count[taken][:, None]
        age[taken] = np.array(now_age) + (newest[taken] - mean[:, 0]) * 1e-3
        offset, rot, _ = _stacked_anchors(tuple(anchors))
        pos[taken] = local_to_world(offset, rot, mean[:, 1:4])
        vel[taken] = local_to_world(0.0, rot, mean[:, 4:7])
    return PeriodSamples(pos, vel, age, count, noise, newest)


def world_position_sigma(states: Sequence[VehicleState]) -> np.ndarray:
    """(m, 3) m: each vehicle's estimator standard deviation of its position along world east,
    north and up (NaN where it reports none). The anchors' rotations are the identity to ~1e-5
    (VehicleAnchor.rot), so the diagonal NED variances only swap axes."""
    out = np.full((len(states), 3), np.nan)
    for i, s in enumerate(states):
        var = s.position_var
        if var is not None:
            out[i] = var[1], var[0], var[2]
    return np.sqrt(out)


_last_anchors: list = [(), ()]  # the last swarm's anchors and their maps stacked


def _stacked_anchors(anchors: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offset, rot, quat) of many anchors stacked, reused while they are the same objects
    (anchors are frozen and replaced, never changed): 50 us a tick at 50 vehicles otherwise."""
    last, stacked = _last_anchors
    if len(last) != len(anchors) or not all(map(operator.is_, last, anchors)):
        stacked = tuple(np.array([getattr(a, f) for a in anchors]) for f in ("offset", "rot", "quat"))
        _last_anchors[:] = anchors, stacked
    return stacked
