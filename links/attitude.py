"""Attitude setpoints from an acceleration command, PX4's way, and the hover thrust they scale by.

In the `attitude` output mode the Net-MPC commands each vehicle's acceleration (world ENU) and yaw
rate; PX4 takes an attitude and a collective thrust (SET_ATTITUDE_TARGET). The map between them is
the one PX4's own position controller uses below its velocity loop (mc_pos_control's
_accelerationControl, ControlMath::limitTilt and bodyzToAttitude):

- the thrust direction is the specific force the acceleration needs, f = a - g (NED, g down),
  its tilt from vertical cut to the tilt limit keeping the azimuth;
- the collective thrust is linear in the hover thrust: T = (g - a_down) / g * hover / cos(tilt),
  so the vertical acceleration keeps priority, clamped to the thrust limits;
- the attitude is the rotation whose body z (FRD, down) is -f / |f| and whose body x points along
  the heading (its ZYX yaw is exactly the yaw asked for).

The hover thrust starts at PX4's MPC_THR_HOVER and is refined online (``HoverThrust``) from the
thrust that held the vertical velocity: a wrong hover thrust is a constant vertical acceleration
error, which the velocity-bias disturbance of the prediction could not take out.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from links.frames import wrap_pi

log = logging.getLogger(__name__)

G = 9.80665
MASK_ATTITUDE_THRUST = 0x07  # SET_ATTITUDE_TARGET: ignore the three body rates: q + thrust


@dataclass(frozen=True)
class ThrustLimits:
    """PX4's limits the conversion honours (MPC_THR_HOVER, MPC_TILTMAX_AIR, MPC_THR_MIN/MAX)."""

    hover: float = 0.5
    tilt_max: float = math.radians(45.0)  # rad
    thr_min: float = 0.12
    thr_max: float = 1.0

    def __post_init__(self) -> None:
        if not (0.05 <= self.hover <= 0.95):
            raise ValueError(f"hover thrust {self.hover} outside 0.05..0.95")
        if not (0.0 < self.tilt_max < math.pi / 2):
            raise ValueError(f"tilt limit {math.degrees(self.tilt_max):.1f} deg outside (0, 90)")
        if not (0.0 <= self.thr_min < self.hover < self.thr_max <= 1.0):
            raise ValueError(f"thrust limits need 0 <= min ({self.thr_min}) < hover ({self.hover}) "
                             f"< max ({self.thr_max}) <= 1")


def attitude_from_acceleration(a_ned: tuple[float, float, float], yaw_ned: float, hover: float,
                               limits: ThrustLimits) -> tuple[list[float], float, float]:
    """(q (w, x, y, z) body FRD -> NED, normalised thrust, tilt in rad) that give the acceleration
    a_ned (m/s^2, NED) at heading yaw_ned, within the tilt and thrust limits."""
    ax, ay, az = (float(c) for c in a_ned)
    # body z (down) along -f, f = a - (0, 0, g): (-ax, -ay, g - az); never pointing up
    zx, zy, zz = -ax, -ay, max(G - az, 1e-3)
    h = math.hypot(zx, zy)
    tan_max = math.tan(limits.tilt_max)
    if h > zz * tan_max:  # limitTilt: keep the azimuth, the vertical share first
        zx, zy = zx / h * zz * tan_max, zy / h * zz * tan_max
        h = zz * tan_max
    n = math.sqrt(zx * zx + zy * zy + zz * zz)
    zx, zy, zz = zx / n, zy / n, zz / n
    tilt = math.acos(max(-1.0, min(1.0, zz)))
    thrust = (G - az) / G * hover / max(zz, 1e-3)
    thrust = min(max(thrust, limits.thr_min), limits.thr_max)
    # bodyzToAttitude: body x perpendicular to the heading's lateral axis y_C and to body z
    yc = (-math.sin(yaw_ned), math.cos(yaw_ned), 0.0)
    bx = (yc[1] * zz - yc[2] * zy, yc[2] * zx - yc[0] * zz, yc[0] * zy - yc[1] * zx)
    nb = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    bx = (bx[0] / nb, bx[1] / nb, bx[2] / nb)
    by = (zy * bx[2] - zz * bx[1], zz * bx[0] - zx * bx[2], zx * bx[1] - zy * bx[0])
    return _quat_from_columns(bx, by, (zx, zy, zz)), thrust, tilt


def _quat_from_columns(c0: tuple[float, float, float], c1: tuple[float, float, float],
                       c2: tuple[float, float, float]) -> list[float]:
    """Unit quaternion (w, x, y, z), w >= 0, of the rotation matrix with these columns."""
    m00, m10, m20 = c0
    m01, m11, m21 = c1
    m02, m12, m22 = c2
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = [0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s]
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q = [(m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s]
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q = [(m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s]
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q = [(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s]
    if q[0] < 0.0:
        q = [-c for c in q]
    return q


class HoverThrust:
    """The hover thrust estimate of one vehicle: MPC_THR_HOVER at first, then refined from the
    thrust that was flown and the vertical acceleration it gave.

    Over each window of at least ``window`` s in which only attitude setpoints went out, the mean
    vertical thrust share T_z = mean(thrust cos(tilt)), the mean vertical acceleration a_up (from
    the measured vertical velocity at its ends) and the drag of the mean vertical velocity give
    hover = T_z g / (g + a_up + drag v_up) (thrust is linear in acceleration, as PX4 models it;
    without the drag term a steady climb at 1 m/s read 3 % high at drag 0.3 /s); the estimate
    moves toward it with time constant ``tau``. Windows with a saturated thrust or a fast climb or
    descent are not used.

    A change of the estimate changes the acceleration every command gets by g dh / h: the
    commander hands it to its estimator's vertical disturbance (commander/output.py,
    HoverHandover), so the refinement's own noise (two velocity samples a window) never reaches
    the flight."""

    def __init__(self, hover: float, sysid: int = 0, window: float = 1.0, tau: float = 3.0,
                 log_every: float = 5.0, drag: float = 0.0) -> None:
        self.value = float(hover)
        self.initial = float(hover)
        self.sysid = sysid
        self.window, self.tau, self.log_every = window, tau, log_every
        self.drag = float(drag)  # 1/s, the model's (link.attitude.drag)
        self.updates = 0
        self._t0: float | None = None  # the window's start, and the vertical velocity there
        self._vz0 = 0.0
        self._thrust_time = 0.0  # integral of thrust cos(tilt) dt over the window
        self._span = 0.0
        self._clean = True
        self._logged_at: float | None = None

    def flown(self, thrust_z: float, dt: float, saturated: bool) -> None:
        """Thrust cos(tilt) ``thrust_z`` was commanded for the last dt seconds."""
        self._thrust_time += thrust_z * dt
        self._span += dt
        self._clean &= not saturated

    def interrupt(self) -> None:
        """Something other than an attitude setpoint went out: this window says nothing."""
        self._t0 = None

    def observe(self, t: float, vz_up: float | None) -> None:
        """The measured vertical velocity (world up, m/s) at time t (s, the stream's clock)."""
        if vz_up is None or not math.isfinite(vz_up):
            self._t0 = None
            return
        if self._t0 is None:
            self._restart(t, vz_up)
            return
        span = t - self._t0
        if span < self.window:
            return
        if self._clean and self._span > 0.5 * span and abs(vz_up) < 1.0 and abs(self._vz0) < 1.0:
            a_up = (vz_up - self._vz0) / span
            push = a_up + self.drag * 0.5 * (vz_up + self._vz0)  # what the thrust beat beyond g
            tz = self._thrust_time / self._span
            if G + push > 0.5 * G:
                obs = tz * G / (G + push)
                k = min(1.0, span / self.tau)
                self.value = min(0.95, max(0.05, self.value + k * (obs - self.value)))
                self.updates += 1
                if self._logged_at is None or t - self._logged_at >= self.log_every:
                    self._logged_at = t
                    log.info("vehicle %d: hover thrust estimate %.3f (MPC_THR_HOVER %.3f)",
                             self.sysid, self.value, self.initial)
        self._restart(t, vz_up)

    def _restart(self, t: float, vz_up: float) -> None:
        self._t0, self._vz0 = t, vz_up
        self._thrust_time = self._span = 0.0
        self._clean = True


class AttitudeOutput:
    """The attitude output mode of a setpoint stream, the same on both link backends
    (links.streamer.SetpointStreamer, links.mavsdk_link.MavsdkOffboard): the limits, the hover
    thrust estimate, and each acceleration setpoint turned into the attitude and thrust to send
    (``rate_hz``: the stream's, which bounds how long one sent thrust counts as flown)."""

    rate_hz: float
    limits: ThrustLimits | None = None
    hover: HoverThrust | None = None
    yaw_lead = 0.1  # s: the heading setpoint leads by the attitude loop's lag
    attitude_sent = 0
    last_attitude: tuple[list[float], float] | None = None  # (q NED, thrust)
    peak_tilt = 0.0  # rad, the largest tilt sent
    _att_prev: tuple[float, float, bool] | None = None  # (time, thrust cos tilt, saturated)

    def _configure_attitude(self, limits: ThrustLimits, sysid: int, drag: float, yaw_lead: float) -> None:
        self.limits = limits
        self.hover = HoverThrust(limits.hover, sysid, drag=drag)
        self.yaw_lead = yaw_lead

    def _attitude_for(self, sp: Any, now: float, anchor: Any) -> tuple[list[float], float]:
        """(q NED, thrust) for acceleration setpoint ``sp`` at ``now``, in the vehicle's frame
        (``anchor``: links.frames.VehicleAnchor, or None before it is known) and heading (moved at
        the commanded rate since ``sp`` was made); the thrust sent before counts as flown."""
        assert self.limits is not None and self.hover is not None and sp.acc_enu is not None
        e, n, u = sp.acc_enu
        a_ned = anchor.velocity_xyz_to_local(e, n, u) if anchor is not None else (n, e, -u)
        yaw_enu = wrap_pi(sp.yaw + sp.yaw_rate * (now - sp.made + self.yaw_lead))
        yaw_ned = anchor.yaw_to_local(yaw_enu) if anchor is not None else wrap_pi(math.pi / 2 - yaw_enu)
        q, thrust, tilt = attitude_from_acceleration(a_ned, yaw_ned, self.hover.value, self.limits)
        lim = self.limits
        saturated = thrust in (lim.thr_min, lim.thr_max) or tilt >= lim.tilt_max - 1e-9
        if self._att_prev is not None:  # the thrust sent last was held until now
            t_prev, tz_prev, sat_prev = self._att_prev
            self.hover.flown(tz_prev, min(now - t_prev, 2.0 / self.rate_hz), sat_prev)
        self._att_prev = (now, thrust * math.cos(tilt), saturated)
        self.peak_tilt = max(self.peak_tilt, tilt)
        self.last_attitude = (q, thrust)
        self.attitude_sent += 1
        return q, thrust

    def _velocity_loop(self) -> None:
        """A velocity setpoint or hold went out: PX4's velocity loop flies, no hover evidence."""
        if self.hover is not None:
            self.hover.interrupt()
            self._att_prev = None
