"""One emulated PX4 multirotor: modes, arming, takeoff, landing, failsafes, battery, setpoints.

The state machine runs once per physics tick (simulated time) and writes the vehicle's row of
the shared :class:`~sim_stub.physics.Physics` inputs; the motion itself is integrated for all
vehicles at once. Behaviour follows PX4 (DESIGN section 6): custom modes, COMMAND_ACK results,
pre-arm checks, auto-disarm, OFFBOARD entry only with a live setpoint stream, the offboard-loss
failsafe, MIS_TAKEOFF_ALT semantics of NAV_TAKEOFF.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from sim_stub.faults import VehicleFaults
from sim_stub.params import Params

if TYPE_CHECKING:
    from sim_stub.stub import Stub

log = logging.getLogger(__name__)

# PX4 custom modes (main, sub)
POSCTL, OFFBOARD = (3, 0), (6, 0)
TAKEOFF, LOITER, MISSION, RTL, LAND = (4, 2), (4, 3), (4, 4), (4, 5), (4, 6)
MODE_NAMES = {
    POSCTL: "POSCTL",
    OFFBOARD: "OFFBOARD",
    TAKEOFF: "TAKEOFF",
    LOITER: "HOLD",
    RTL: "RTL",
    LAND: "LAND",
}
NAME_MODES = {v: k for k, v in MODE_NAMES.items()}
# what PX4 accepts in DO_SET_MODE, with the mode it really flies (ALTCTL/MANUAL: like POSCTL
# without sticks)
ACCEPTED_MODES = {
    POSCTL: POSCTL,
    (2, 0): POSCTL,
    OFFBOARD: OFFBOARD,
    TAKEOFF: TAKEOFF,
    LOITER: LOITER,
    RTL: RTL,
    LAND: LAND,
}

# landed states (MAV_LANDED_STATE)
ON_GROUND, IN_AIR, LS_TAKEOFF, LS_LANDING = 1, 2, 3, 4
# MAV_RESULT
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4

ARM_FORCE_MAGIC = 21196
HOLD_GAIN = 1.0  # 1/s, position-hold P gain
SP_GAP_MAX = 0.5  # s: a setpoint stream must be faster than 2 Hz
Z_WANDER = 0.03  # m, slow wander of the drifted vertical estimate around its amplitude
Z_RISE = 0.5  # s, how soon after boot the vertical estimate has drifted


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]])


def ned_to_enu(v: Any) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]], dtype=float)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _finite(v: float, default: float = 0.0, limit: float = 1e6) -> float:
    """Sanitise one wire float: NaN/inf -> default, huge -> clipped (never poison the state)."""
    if not isinstance(v, (int, float)) or not math.isfinite(v):
        return default
    return max(-limit, min(limit, float(v)))


def _off_earth(lat: float, lon: float) -> bool:
    """A finite latitude or longitude outside +-90 / +-180 degrees (NaN means "keep")."""
    return (math.isfinite(lat) and abs(lat) > 90.0) or (math.isfinite(lon) and abs(lon) > 180.0)


class Vehicle:
    """PX4-like vehicle i (sysid i+1). Attributes other code reads: sysid, mode (name),
    custom_mode, armed, landed_state, battery, faults, params, counters."""

    def __init__(
        self, stub: Stub, idx: int, spawn: np.ndarray, yaw0: float, faults: VehicleFaults, params: Params
    ) -> None:
        self.stub = stub
        self.idx = idx
        self.sysid = idx + 1
        self.spawn = np.asarray(spawn, dtype=float)  # world ENU, also the local NED origin
        self.yaw0 = yaw0
        self.faults = faults
        self._windy = False  # a wind step of the faults blows (else the profile's wind)
        self.params = params
        self.params.set("MAV_SYS_ID", self.sysid)
        self.main_sub: tuple[int, int] = LOITER
        self.armed = False
        self.landed_state = ON_GROUND
        self.battery = faults.battery
        self.home_enu = self.spawn.copy()  # home position, world ENU
        self.hold_pos = self.spawn.copy()
        self.hold_yaw = yaw0
        self.arm_time: float | None = None
        self.ground_since: float | None = 0.0
        self.landed_since: float | None = None
        self.takeoff_alt = 0.0
        self.rtl_phase = 0
        self.rtl_alt: float | None = None  # m above home the RTL return leg flies at
        self.failsafe_reason = ""
        # setpoints (world ENU)
        self.sp_kind: str | None = None  # "vel", "pos", "att", "rates"
        self.sp_vel = np.zeros(3)
        self.sp_pos = np.zeros(3)
        self.sp_yaw: float | None = None
        self.sp_yawrate = 0.0
        self.sp_rp = np.zeros(2)
        self.sp_rates = np.zeros(3)
        self.sp_thrust = 0.5
        self.sp_last: float | None = None
        self.sp_stream_start: float | None = None
        self.counters = {
            "rx": 0,
            "rx_bad": 0,
            "rx_bad_signature": 0,  # unsigned or badly signed where signing is on
            "rx_foreign": 0,
            "rx_dropped": 0,
            "tx": 0,
            "tx_dropped": 0,
            "commands": 0,
            "setpoints": 0,
            "setpoints_refused": 0,
        }
        self.statustexts: list[str] = []
        # px4 profile: where NAV_TAKEOFF stops, and the vertical estimate's wander on the ground
        prof = stub.physics.profile
        seed = stub.config.seed if stub.config.seed is not None else 0
        rng = np.random.default_rng([seed, self.sysid])
        lo, hi = prof.takeoff_spread or (1.0, 1.0)
        self.takeoff_factor = float(rng.uniform(lo, hi))
        zlo, zhi = prof.z_drift
        self.z_drift_amp = float(rng.uniform(zlo + Z_WANDER, zhi - Z_WANDER)) if zhi > 0 else 0.0
        self.z_drift_sign = float(rng.choice([-1.0, 1.0]))
        self.z_drift_phase = float(rng.uniform(0.0, 2 * math.pi))
        self.ground_clock = 0.0  # s on the ground: the wander's clock (it stops in the air)
        self.est_z = self._drift(0.0)  # m, vertical estimate minus truth (world up)

    # ------------------------------------------------------------------ views
    @property
    def mode(self) -> str:
        return MODE_NAMES.get(self.main_sub, f"{self.main_sub}")

    @property
    def custom_mode(self) -> int:
        return (self.main_sub[0] << 16) | (self.main_sub[1] << 24)

    @property
    def ph(self):  # noqa: ANN201 - the shared Physics
        return self.stub.physics

    def truth_pose(self) -> np.ndarray:
        """Ground-truth unit DQ in the world ENU frame anchored at the configured home."""
        return self.ph.truth(self.idx)

    def position_enu(self) -> np.ndarray:
        return self.ph.pos[self.idx].copy()

    def local_ned(self) -> np.ndarray:
        """What LOCAL_POSITION_NED reports (no noise): NED relative to the spawn point."""
        return enu_to_ned(self.ph.pos[self.idx] - self.spawn)

    def dead(self) -> bool:
        return self.faults.dead(self.stub.sim_time())

    def prearm_ok(self) -> bool:
        t = self.stub.sim_time()
        return (
            t >= self.stub.config.boot_time
            and not self.faults.refuse_arm
            and self.battery > self.params["BAT_LOW_THR"]
        )

    def in_air(self) -> bool:
        return self.landed_state != ON_GROUND

    def offboard_stream_ok(self, t: float) -> bool:
        """A setpoint stream faster than 2 Hz has been running for offboard_warmup."""
        if self.sp_last is None or self.sp_stream_start is None:
            return False
        if t - self.sp_last > min(SP_GAP_MAX, self.params["COM_OF_LOSS_T"]):
            return False
        return t - self.sp_stream_start >= self.stub.config.offboard_warmup - 1e-9

    def text(self, msg: str, severity: int = 6) -> None:
        """STATUSTEXT to every link, like PX4's mavlink_log."""
        self.statustexts.append(msg)
        log.info("vehicle %d: %s", self.sysid, msg)
        self.stub.io.statustext(self, msg, severity)

    def _drift(self, tg: float) -> float:
        """Vertical estimate error after tg s on the ground: a quick rise to the vehicle's
        amplitude ("GPS Vertical Pos Drift too high") and a slow wander around it."""
        if self.z_drift_amp <= 0.0:
            return 0.0
        period = self.stub.physics.profile.z_drift_period
        wander = Z_WANDER * math.sin(2 * math.pi * tg / period + self.z_drift_phase)
        return self.z_drift_sign * (self.z_drift_amp * (1.0 - math.exp(-tg / Z_RISE)) + wander)

    def estimate_offset(self) -> np.ndarray:
        """World ENU estimate minus truth (what PX4's EKF would get wrong)."""
        return np.array([0.0, 0.0, self.est_z])

    # ------------------------------------------------------------------ state
    def set_mode(self, ms: tuple[int, int], reason: str = "") -> None:
        if ms == self.main_sub:
            return
        t = self.stub.sim_time()
        self.main_sub = ms
        if ms in (LOITER, POSCTL):
            self.hold_pos = self.ph.pos[self.idx].copy()
            if not self.in_air():
                self.hold_pos[2] = self.ph.ground[self.idx]
            self.hold_yaw = float(self.ph.yaw[self.idx])
        elif ms == RTL:
            self.rtl_phase = 0
            self.rtl_alt = None  # fixed on the first RTL tick: max(RTL_RETURN_ALT, current)
        elif ms in (TAKEOFF, LAND):  # (PX4 lands where it is, not where it last held)
            self.hold_pos = self.ph.pos[self.idx].copy()
            self.hold_yaw = float(self.ph.yaw[self.idx])
        if reason:
            self.failsafe_reason = reason
            self.text(f"Failsafe: {reason}, switching to {self.mode}", 4)
        log.debug("vehicle %d mode %s at t=%.2f", self.sysid, self.mode, t)

    def arm(self, t: float) -> None:
        self.armed = True
        self.arm_time = t
        self.ground_since = t
        self.landed_since = None
        if not self.in_air():
            # PX4 takes home from its estimate at arming, drifted or not
            self.home_enu = self.ph.pos[self.idx] + self.estimate_offset()
        self.text("Armed by external command")

    def disarm(self, why: str = "") -> None:
        self.armed = False
        self.arm_time = None
        self.text("Disarmed" + (f" ({why})" if why else ""))

    # ------------------------------------------------------------- commands
    def command(self, cmd: int, p: list[float], t: float, is_int: bool = False) -> int:
        """Handle COMMAND_LONG / COMMAND_INT; returns the MAV_RESULT (ACK sent by the caller)."""
        self.counters["commands"] += 1
        io = self.stub.io
        if cmd == 400:  # COMPONENT_ARM_DISARM
            if not math.isfinite(p[0]) or round(p[0]) not in (0, 1):
                return DENIED  # PX4 takes lroundf(param1) and refuses anything but 0 and 1
            force = abs(p[1] - ARM_FORCE_MAGIC) < 0.5
            if p[0] > 0.5:
                if self.armed:
                    return ACCEPTED
                if not force and not self.prearm_ok():
                    self.text("Arming denied: pre-arm checks failed", 3)
                    return TEMP_REJECTED
                if self.main_sub == OFFBOARD and not self.offboard_stream_ok(t):
                    self.text("Arming denied: no offboard signal", 3)
                    return TEMP_REJECTED
                if self.main_sub in (LAND, RTL):
                    return TEMP_REJECTED
                self.arm(t)
                return ACCEPTED
            if not self.armed:
                return ACCEPTED
            if self.in_air() and not force:
                self.text("Disarming denied: not landed", 3)
                return TEMP_REJECTED
            self.disarm("external command")
            return ACCEPTED
        if cmd == 176:  # DO_SET_MODE
            if not int(_finite(p[0])) & 1:
                return DENIED  # PX4 only takes custom modes
            ms = (int(_finite(p[1])), int(_finite(p[2])))
            if ms[0] == 4 and ms[1] == 0:
                ms = LOITER
            target = ACCEPTED_MODES.get(ms)
            if target is None:
                return DENIED
            return self._request_mode(target, t)
        if cmd == 22:  # NAV_TAKEOFF
            if not self.armed:
                self.text("Takeoff denied: disarmed", 3)
                return TEMP_REJECTED
            self._set_takeoff_alt(p[6], is_int)
            return self._request_mode(TAKEOFF, t)
        if cmd == 21:  # NAV_LAND
            return self._request_mode(LAND, t)
        if cmd == 20:  # NAV_RETURN_TO_LAUNCH
            return self._request_mode(RTL, t)
        if cmd == 192:  # DO_REPOSITION: go to (lat, lon, alt) and hold there
            if not self.in_air():
                return TEMP_REJECTED
            pos = self.ph.pos[self.idx].copy()
            lat = p[4] * 1e-7 if is_int else p[4]
            lon = p[5] * 1e-7 if is_int else p[5]
            if _off_earth(lat, lon):
                return DENIED  # a latitude beyond 90 degrees is no place to fly to
            if math.isfinite(lat) and math.isfinite(lon):
                e, n, _ = self.stub.geo_to_enu(lat, lon, self.stub.config.home[2])
                pos[0], pos[1] = e, n
            if math.isfinite(p[6]):
                pos[2] = p[6] - self.stub.config.home[2] - self.est_z  # PX4 flies its estimate there
            self.set_mode(LOITER)
            self.hold_pos = pos
            return ACCEPTED
        if cmd == 511:  # SET_MESSAGE_INTERVAL
            return io.set_interval(self, int(_finite(p[0])), _finite(p[1], 0.0, 1e12))
        if cmd == 510:  # GET_MESSAGE_INTERVAL
            return io.send_interval(self, int(_finite(p[0])))
        if cmd == 512:  # REQUEST_MESSAGE
            return io.request_message(self, int(_finite(p[0])), p)
        if cmd == 520:  # REQUEST_AUTOPILOT_CAPABILITIES
            return io.request_message(self, 148, p)
        if cmd == 519:  # REQUEST_PROTOCOL_VERSION
            return UNSUPPORTED
        if cmd == 179:  # DO_SET_HOME
            if p[0] > 0.5:
                self.home_enu = self.ph.pos[self.idx].copy()
            else:
                if not (math.isfinite(p[4]) and math.isfinite(p[5])):
                    return DENIED
                lat = p[4] * 1e-7 if is_int else p[4]
                lon = p[5] * 1e-7 if is_int else p[5]
                if _off_earth(lat, lon):
                    return DENIED
                self.home_enu = np.array(
                    self.stub.geo_to_enu(lat, lon, _finite(p[6], self.stub.config.home[2]))
                )
            io.request_message(self, 242, p)
            return ACCEPTED
        if cmd == 178:  # DO_CHANGE_SPEED: PX4 accepts, the stub ignores it
            return ACCEPTED
        return UNSUPPORTED

    def _set_takeoff_alt(self, alt_amsl: float, is_int: bool) -> None:
        home_alt = self.stub.config.home[2] + self.home_enu[2]
        mis = self.params["MIS_TAKEOFF_ALT"]
        rel = mis
        if math.isfinite(alt_amsl) and alt_amsl > home_alt + mis:
            rel = alt_amsl - home_alt
        self.takeoff_alt = min(rel, 1000.0)

    def _request_mode(self, target: tuple[int, int], t: float) -> int:
        if target == OFFBOARD and not self.offboard_stream_ok(t):
            self.text("Switching to Offboard is currently not possible", 3)
            return TEMP_REJECTED
        if target == TAKEOFF:
            if not self.armed:
                return TEMP_REJECTED
            if self.takeoff_alt <= 0.0:
                self.takeoff_alt = self.params["MIS_TAKEOFF_ALT"]
            self.takeoff_alt = max(self.takeoff_alt, self.ph.agl()[self.idx] if self.in_air() else 0.0)
        if target in (LAND, RTL) and not self.armed:
            return TEMP_REJECTED if target == RTL else ACCEPTED
        self.set_mode(target)
        return ACCEPTED

    # ------------------------------------------------------------- setpoints
    def setpoint_local_ned(self, m: Any, t: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED. Frames 1 (LOCAL_NED) and 8 (BODY_NED) only; position,
        velocity (+ yaw or yaw-rate). Anything else is ignored, as PX4 ignores it."""
        mask = int(m.type_mask)
        if m.coordinate_frame not in (1, 8):
            return self._refuse()
        pos_ok = not (mask & 0x7)
        vel_ok = not (mask & 0x38)
        acc_ok = not (mask & 0x1C0)
        if mask & 0x200 or (acc_ok and not (pos_ok or vel_ok)) or not (pos_ok or vel_ok):
            return self._refuse()  # force / acceleration-only setpoints: not supported
        body = m.coordinate_frame == 8
        yaw = float(self.ph.yaw[self.idx])
        cy, sy = math.cos(yaw), math.sin(yaw)

        def to_enu(n: float, e: float, d: float) -> np.ndarray:
            if body:  # BODY_NED: x forward, y right, z down in the heading frame
                fwd, right = n, e
                return np.array([cy * fwd + sy * right, sy * fwd - cy * right, -d])
            return np.array([e, n, -d])

        if vel_ok:
            vel = to_enu(_finite(m.vx, 0.0, 100.0), _finite(m.vy, 0.0, 100.0), _finite(m.vz, 0.0, 100.0))
        else:
            vel = np.zeros(3)
        if pos_ok:
            cur = self.ph.pos[self.idx] - self.spawn
            cur_ned = enu_to_ned(cur)
            pn = [_finite(v, c, 1e6) for v, c in zip((m.x, m.y, m.z), cur_ned)]
            rel = to_enu(*pn)
            local0 = self.spawn - self.estimate_offset()  # PX4 flies its estimate to the setpoint
            self.sp_pos = (rel + self.ph.pos[self.idx]) if body else (rel + local0)
            self.sp_kind = "pos"
        else:
            self.sp_kind = "vel"
        self.sp_vel = vel
        self.sp_yaw = None
        self.sp_yawrate = 0.0
        if not mask & 0x400 and math.isfinite(m.yaw):
            y = math.pi / 2 - float(m.yaw)
            self.sp_yaw = wrap(y)  # yaw is absolute NED in both frames, as in PX4
        elif not mask & 0x800 and math.isfinite(m.yaw_rate):
            self.sp_yawrate = -_finite(m.yaw_rate, 0.0, 10.0)
        elif self.main_sub != OFFBOARD:
            self.hold_yaw = yaw
        self._got_setpoint(t)
        return True

    def setpoint_attitude(self, m: Any, t: float) -> bool:
        """SET_ATTITUDE_TARGET, read as PX4's mavlink_receiver reads it: attitude + thrust unless
        bit 0x80 (attitude ignore) is set, else body rates + thrust when neither the roll (0x01)
        nor the pitch rate (0x02) is ignored. The quaternion rotates body FRD into local NED. A
        multicopter's collective thrust is -thrust_body[2] with 0x20 (THRUST_BODY_SET, newer
        MAVLink), else ``thrust`` (0..1); with 0x40 (throttle ignore) and no thrust_body, PX4's
        setpoint is zero-initialised: zero thrust."""
        mask = int(m.type_mask)
        att_ok = not (mask & 0x80)
        rates_ok = not (mask & 0x01) and not (mask & 0x02)
        body = getattr(m, "thrust_body", None)
        if mask & 0x20 and body is not None and len(body) == 3:
            thrust = -float(body[2])
        elif not mask & 0x40:
            thrust = float(m.thrust)
        else:
            thrust = 0.0
        if not math.isfinite(thrust):
            return self._refuse()  # and a refused setpoint changes nothing
        if att_ok:
            # PX4 builds the setpoint from the quaternion as sent: a NaN/inf component, a zero or
            # overflowing norm is no attitude at all -> refuse (never sanitise it into a flip)
            q = [float(v) for v in m.q]
            nq = math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan
            if not (math.isfinite(nq) and nq > 1e-6):
                return self._refuse()
            q = [v / nq for v in q]
            roll, pitch, yaw_ned = _euler_ned(q)
            # FRD roll/pitch -> FLU roll, pitch: roll same sign, pitch flips
            self.sp_rp = np.clip(np.array([roll, -pitch]), -1.0, 1.0)
            self.sp_yaw = wrap(math.pi / 2 - yaw_ned)
            self.sp_kind = "att"
        elif rates_ok:
            rates = (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
            if not all(math.isfinite(float(x)) for x in rates):
                return self._refuse()
            r = [
                _finite(m.body_roll_rate, 0.0, 10.0),
                _finite(m.body_pitch_rate, 0.0, 10.0),
                0.0 if mask & 0x04 else _finite(m.body_yaw_rate, 0.0, 10.0),
            ]
            self.sp_rates = np.array([r[0], -r[1], -r[2]])
            if self.sp_kind != "rates":
                self.sp_rp = self.ph.att_rp[self.idx].copy()
            self.sp_kind = "rates"
        else:
            return self._refuse()
        self.sp_thrust = min(1.0, max(0.0, thrust))
        self._got_setpoint(t)
        return True

    def _refuse(self) -> bool:
        self.counters["setpoints_refused"] += 1
        return False

    def _got_setpoint(self, t: float) -> None:
        self.counters["setpoints"] += 1
        if self.sp_last is None or t - self.sp_last > SP_GAP_MAX:
            self.sp_stream_start = t
        self.sp_last = t

    # ------------------------------------------------------------------- tick
    def tick(self, t: float, dt: float) -> None:
        """Advance the state machine by dt and write this vehicle's physics inputs."""
        ph, i, P = self.ph, self.idx, self.params
        if self.faults.dead(t):
            ph.frozen[i] = True
            return
        if self.faults.wind_steps or self._windy:  # (steps taken away: the profile's wind again)
            w = self.faults.wind(t)
            self._windy = w is not None
            w = ph.profile.wind if w is None else w
            if not np.array_equal(ph.wind[i], w):
                log.info("vehicle %d: wind now (%.2f, %.2f, %.2f) m/s ENU at sim t %.3f", self.sysid, *w, t)
                ph.wind[i] = w
        agl = float(ph.agl()[i])
        pos = ph.pos[i]
        yaw = float(ph.yaw[i])
        vz = float(ph.v[i, 2])
        if self.landed_state == ON_GROUND and self.z_drift_amp > 0.0:
            self.ground_clock += dt
            self.est_z = self._drift(self.ground_clock)
        if self.armed:
            self.battery = max(
                0.0, self.battery - dt * self.faults.battery_drain / self.stub.config.battery_capacity_s
            )
        # ---- failsafes
        if self.main_sub == OFFBOARD and self.armed:
            if self.sp_last is None or t - self.sp_last > P["COM_OF_LOSS_T"]:
                act = int(P["COM_OBL_RC_ACT"])
                # 0 Position, 1 Altitude, 2 Manual need a pilot's sticks: with no RC (the stub has
                # none) PX4's failsafe falls back from each to Hold, as from 5 Hold itself
                target = {3: RTL, 4: LAND}.get(act, LOITER)
                if act in (6, 7):
                    self.disarm("offboard lost: terminate")
                else:
                    self.set_mode(target, "offboard control lost")
        # ---- mode controllers -> velocity command (world ENU)
        v = np.zeros(3)
        wz = 0.0
        att = False
        yaw_max = math.radians(P["MPC_YAWRAUTO_MAX"])
        ms = self.main_sub
        if ms in (LOITER, POSCTL):
            v = HOLD_GAIN * (self.hold_pos - pos)
            wz = 2.0 * wrap(self.hold_yaw - yaw)
        elif ms == TAKEOFF:
            err = self.takeoff_alt * self.takeoff_factor - agl  # px4: roughly the requested height
            v = HOLD_GAIN * (self.hold_pos - pos)
            v[2] = min(P["MPC_TKO_SPEED"], 1.5 * err + 0.1)
            wz = 2.0 * wrap(self.hold_yaw - yaw)
            if err < 0.05:
                self.set_mode(LOITER)
        elif ms == LAND:
            v = HOLD_GAIN * (self.hold_pos - pos) if self.in_air() else np.zeros(3)
            v[:2] = 0.0 if not self.in_air() else v[:2]
            v[2] = -P["MPC_LAND_SPEED"]
        elif ms == RTL:
            v, wz = self._rtl(pos, agl, yaw)
        elif ms == OFFBOARD:
            v, wz, att = self._offboard(pos, yaw, dt)
        if ms != OFFBOARD or not att:
            wz = max(-yaw_max, min(yaw_max, wz)) if ms != OFFBOARD else wz
        # PX4 velocity limits
        vh = math.hypot(v[0], v[1])
        vmax = P["MPC_XY_VEL_MAX"]
        if vh > vmax:
            v[:2] *= vmax / vh
        v[2] = min(P["MPC_Z_VEL_MAX_UP"], max(-P["MPC_Z_VEL_MAX_DN"], v[2]))
        # ---- ground contact and landing detection
        climbing = v[2] > 0.05 or (att and self.sp_thrust > P["MPC_THR_HOVER"] * 1.05)
        if self.armed and (climbing or agl > 0.05):
            if self.landed_state == ON_GROUND:
                self.landed_state = LS_TAKEOFF if ms == TAKEOFF else IN_AIR
                self.ground_since = None
            elif self.landed_state == LS_TAKEOFF and ms != TAKEOFF:
                self.landed_state = IN_AIR
            if ms == LAND and self.landed_state == IN_AIR:
                self.landed_state = LS_LANDING
            if ms != LAND and self.landed_state == LS_LANDING:
                self.landed_state = IN_AIR
            self.landed_since = None
        if self.in_air() and agl < 0.02 and not climbing and vz > -0.1:
            if self.landed_since is None:
                self.landed_since = t
            elif t - self.landed_since > 0.5:  # PX4's land detector needs a moment too
                self.landed_state = ON_GROUND
                self.ground_since = t
                self.text("Landing detected")
        if not self.armed:
            self.landed_since = None
        if self.landed_state == ON_GROUND and not climbing:
            v[:] = 0.0
            att = False
        # ---- auto-disarm
        if self.armed and self.landed_state == ON_GROUND and self.ground_since is not None:
            limit = P["COM_DISARM_PRFLT"] if self.arm_time == self.ground_since else P["COM_DISARM_LAND"]
            if limit > 0 and t - self.ground_since > limit:
                self.disarm("auto disarm on ground")
        ph.frozen[i] = not self.armed
        ph.v_cmd[i] = v
        ph.wz_cmd[i] = wz
        ph.att_mode[i] = att
        if att:
            ph.att_rp[i] = self.sp_rp
            ph.thrust[i] = self.sp_thrust
            ph.att_yaw[i] = self.sp_yaw if self.sp_kind == "att" and self.sp_yaw is not None else math.nan
        ph.hover_thrust[i] = P["MPC_THR_HOVER"]
        ph.tilt_max[i] = math.radians(P["MPC_TILTMAX_AIR"])
        ph.thr_min[i] = P["MPC_THR_MIN"]
        ph.thr_max[i] = P["MPC_THR_MAX"]

    def _rtl(self, pos: np.ndarray, agl: float, yaw: float) -> tuple[np.ndarray, float]:
        P = self.params
        home = self.home_enu
        v = np.zeros(3)
        d = home[:2] - pos[:2]
        dist = float(np.hypot(*d))
        rel_alt = pos[2] - home[2]
        if self.rtl_alt is None:
            # PX4: climb to RTL_RETURN_ALT, or return at the current altitude if already higher
            self.rtl_alt = max(P["RTL_RETURN_ALT"], rel_alt, 0.0)
        ret_alt = self.rtl_alt
        if self.rtl_phase == 0:  # climb
            v[2] = P["MPC_Z_VEL_MAX_UP"]
            if rel_alt >= ret_alt - 0.2 or dist < 1.0:
                self.rtl_phase = 1
        if self.rtl_phase == 1:  # return
            speed = min(P["MPC_XY_CRUISE"], HOLD_GAIN * dist)
            if dist > 1e-6:
                v[:2] = d / dist * speed
            v[2] = HOLD_GAIN * (ret_alt + home[2] - pos[2]) if dist > 1.0 else 0.0
            if dist < 0.3:
                self.rtl_phase = 2
                self.hold_pos = np.array([home[0], home[1], pos[2]])
        if self.rtl_phase == 2:  # land
            v = HOLD_GAIN * (self.hold_pos - pos)
            v[2] = -P["MPC_LAND_SPEED"]
            if self.landed_state == IN_AIR:
                self.landed_state = LS_LANDING
        return v, 2.0 * wrap(self.hold_yaw - yaw)

    def _offboard(self, pos: np.ndarray, yaw: float, dt: float) -> tuple[np.ndarray, float, bool]:
        kind = self.sp_kind
        if kind in ("att", "rates"):
            if kind == "rates":
                self.sp_rp = np.clip(self.sp_rp + self.sp_rates[:2] * dt, -1.0, 1.0)
                wz = float(self.sp_rates[2])
            else:
                wz = 2.0 * wrap((self.sp_yaw if self.sp_yaw is not None else yaw) - yaw)
            return np.zeros(3), wz, True
        if kind == "pos":
            v = self.sp_vel + HOLD_GAIN * (self.sp_pos - pos)
        else:
            v = self.sp_vel.copy()
        if self.sp_yaw is not None:
            wz = 2.0 * wrap(self.sp_yaw - yaw)
            wz = max(
                -math.radians(self.params["MPC_YAWRAUTO_MAX"]) * 2,
                min(wz, math.radians(self.params["MPC_YAWRAUTO_MAX"]) * 2),
            )
        else:
            wz = self.sp_yawrate
        return v, wz, False


def _euler_ned(q: list[float]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


