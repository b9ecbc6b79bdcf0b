"""Vectorised motion of every vehicle in the stub: one numpy step per physics tick.

The pose of vehicle i is a unit DQ x_i in world ENU (body FLU), integrated with the core
library's discrete kinematics ``x_{k+1} = dq.step(x_k, u_k, dt)`` (DESIGN section 3) for all
vehicles at once, u = (w, v) world ENU. The DQ state carries position and heading; roll and
pitch of a multirotor are a consequence of its acceleration (``realistic``) or of an attitude
setpoint, and are kept beside it as a tilt quaternion so attitude telemetry looks right.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from commander import dq
from commander.identify import AxisModel, pole_factor
from sim_stub.config import Profile
from sim_stub.thrust import ThrustDynamics

G = 9.80665
_Z8 = np.zeros(4)


def tilt_quaternion(thrust_dir: np.ndarray) -> np.ndarray:
    """Shortest rotation taking world +z to the unit vectors thrust_dir (n,3)."""
    t = thrust_dir / np.linalg.norm(thrust_dir, axis=-1, keepdims=True)
    # half-way quaternion: q = normalize([1 + tz, -ty, tx, 0])
    q = np.stack([1.0 + t[:, 2], -t[:, 1], t[:, 0], np.zeros(len(t))], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = n[:, 0] < 1e-9
    q[bad] = (0.0, 1.0, 0.0, 0.0)
    n[bad] = 1.0
    return q / n


def tilt_from_rp(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Tilt quaternion (in the heading frame) of FLU roll about x then pitch about y."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    z = np.zeros_like(roll)
    qy = np.stack([cp, z, sp, z], axis=-1)
    qx = np.stack([cr, sr, z, z], axis=-1)
    return dq.qmul(qy, qx)


class Physics:
    """State and one vectorised integration step for n vehicles.

    Inputs the vehicle state machines write every tick (world ENU):
      ``v_cmd`` (n,3) velocity command, ``wz_cmd`` (n,) yaw-rate command,
      ``att_mode`` (n,) bool: follow ``att_rp`` (n,2) roll/pitch (FLU, heading frame) and
      ``thrust`` (n,) [0..1] instead of the velocity command, ``frozen`` (n,) bool: no motion
      (on the ground disarmed, or dead), ``v_lim`` (n,3) per-axis speed limits.
    The ``thrust`` profile also reads ``att_yaw`` (n,) the attitude setpoint's heading (NaN: keep
    the current one), ``hover_thrust``, ``tilt_max`` (rad), ``thr_min``, ``thr_max`` (PX4's
    MPC_THR_HOVER, MPC_TILTMAX_AIR, MPC_THR_MIN/MAX, for its velocity loop).
    """

    def __init__(self, spawn: np.ndarray, yaw0: np.ndarray, profile: Profile, seed: int | None = 0) -> None:
        n = len(spawn)
        self.n = n
        self.profile = profile
        self.rng = np.random.default_rng(seed)
        self.ground = spawn[:, 2].copy()
        self.x = dq.from_position_yaw(spawn, yaw0)
        self.v = np.zeros((n, 3))
        self.wz = np.zeros(n)
        self.acc = np.zeros((n, 3))
        self.tilt = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.v_cmd = np.zeros((n, 3))
        self.wz_cmd = np.zeros(n)
        self.att_mode = np.zeros(n, dtype=bool)
        self.att_rp = np.zeros((n, 2))
        self.thrust = np.full(n, 0.5)
        self.hover_thrust = np.full(n, 0.5)
        self.frozen = np.ones(n, dtype=bool)
        self.v_lim = np.tile([12.0, 12.0, 3.0], (n, 1))
        self.gust = np.zeros((n, 3))
        # (n,3) m/s world ENU mean wind per vehicle: the profile's, or a wind step's (faults.py)
        self.wind = np.tile(np.asarray(profile.wind, float), (n, 1))
        self.noise_p = np.zeros((n, 3))
        self.noise_v = np.zeros((n, 3))
        self.noise_a = np.zeros((n, 3))
        self._pos = dq.translation(self.x)
        self._yaw = dq.yaw(self.x)
        # what the telemetry's velocity adds to the true one (world ENU): the reported response's
        # answer minus the flown one's, to the same command (reported_velocity)
        self.v_report = np.zeros((n, 3))
        self.reported: Response | None = None
        if profile.response is not None:
            self.response = Response(n, profile.response)
            if profile.reported_response is not None:
                x_ned, y_ned, z_ned = profile.reported_response
                yaw = profile.response[2]
                self.reported = Response(n, (y_ned, x_ned, z_ned, yaw))  # NED x is north
        self.att_yaw = np.full(n, np.nan)
        self.tilt_max = np.full(n, np.radians(45.0))
        self.thr_min = np.full(n, 0.12)
        self.thr_max = np.ones(n)
        if profile.thrust:
            self.dyn = ThrustDynamics(n, profile.att_tau, profile.drag)

    # ----------------------------------------------------------------- read-outs
    @property
    def pos(self) -> np.ndarray:
        """(n,3) world ENU positions after the last step."""
        return self._pos

    @property
    def yaw(self) -> np.ndarray:
        return self._yaw

    def attitude(self) -> np.ndarray:
        """(n,4) full attitude quaternion ENU<-FLU (tilt applied to the heading)."""
        return dq.qmul(self.tilt, self.x[:, :4])

    def truth(self, i: int | slice = slice(None)) -> np.ndarray:
        """Unit DQ pose(s) with the full attitude, world ENU."""
        return dq.from_pose(self._pos[i], self.attitude()[i])

    def agl(self) -> np.ndarray:
        return self._pos[:, 2] - self.ground

    # ---------------------------------------------------------------------- step
    def step(self, dt: float) -> None:
        """Advance every vehicle by dt (simulated seconds), one vectorised update."""
        p = self.profile
        move = ~self.frozen
        v_old = self.v.copy()
        if p.thrust:
            v_new, wz = self._thrust_step(dt, move)
            self._advance(v_new, wz, v_old, dt, move)
            return
        # --- velocity-command vehicles
        v_cmd = np.clip(np.nan_to_num(self.v_cmd), -self.v_lim, self.v_lim)
        wz_cmd = np.nan_to_num(self.wz_cmd)
        if p.response is not None:
            v_resp, wz_resp = self.response.step(v_cmd, wz_cmd, dt, move)
            if self.reported is not None:
                self.reported.step(v_cmd, wz_cmd, dt, move)
            dv = v_resp - self.v
        elif p.tau > 0.0:
            dv = (v_cmd - self.v) * min(1.0, dt / p.tau)
        else:
            dv = v_cmd - self.v
        if np.isfinite(p.a_max):
            mag = np.linalg.norm(dv, axis=1, keepdims=True)
            lim = p.a_max * dt
            dv = np.where(mag > lim, dv * (lim / np.maximum(mag, 1e-12)), dv)
        v_new = self.v + dv
        if p.wind_gust > 0.0 or self.wind.any():
            # gusts are a disturbance the velocity loop rejects with its time constant
            self.gust += self.rng.normal(0.0, p.wind_gust * np.sqrt(dt), self.gust.shape) - self.gust * dt
            v_new = v_new + (self.wind * 0.05 + self.gust * 0.2) * dt / max(p.tau, dt)
        # --- attitude-command vehicles: thrust along body up, gravity, linear drag
        if self.att_mode.any():
            # heading, then the roll/pitch setpoint in the heading frame
            q_att = dq.qmul(self.x[:, :4], tilt_from_rp(self.att_rp[:, 0], self.att_rp[:, 1]))
            up = self._rotate(q_att, np.array([0.0, 0.0, 1.0]))
            a = up * (G * self.thrust / self.hover_thrust)[:, None] - np.array([0.0, 0.0, G])
            a = a - 0.3 * self.v
            v_att = self.v + a * dt
            v_new = np.where(self.att_mode[:, None], v_att, v_new)
        v_new = np.clip(v_new, -3.0 * self.v_lim - 5.0, 3.0 * self.v_lim + 5.0)
        v_new = np.where(move[:, None], v_new, 0.0)
        # --- yaw rate
        if p.response is not None:
            wz = wz_resp
        elif p.yaw_tau > 0.0:
            wz = self.wz + (wz_cmd - self.wz) * min(1.0, dt / p.yaw_tau)
        else:
            wz = wz_cmd
        self._advance(v_new, wz, v_old, dt, move)

    def _thrust_step(self, dt: float, move: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The thrust profile's velocity and yaw rate after dt (sim_stub/thrust.py)."""
        p, dyn = self.profile, self.dyn
        v_cmd = np.clip(np.nan_to_num(self.v_cmd), -self.v_lim, self.v_lim)
        # PX4's velocity loop flies on its estimate, the velocity it streams (the telemetry's noise is
        # that estimate's error); closed on the true velocity a loop lets none of that noise into
        # the motion, and hovers 22 % steadier than PX4's would (docs/stub.md)
        up_v, thr_v = dyn.velocity_loop(v_cmd, self.v + self.noise_v, dt, self.hover_thrust, self.tilt_max,
                                        self.thr_min, self.thr_max)
        att = self.att_mode
        if att.any():
            # PX4's mc_pos_control does not run while attitude setpoints fly (offboard attitude has
            # no position control) and resets its integrators then: the velocity loop a hold hands
            # back to starts from none (kept, a climb's wound-up integrator dropped the hexagon's
            # vehicles at 0.85 m/s in the first holds after a deadline miss)
            dyn.integral[att] = 0.0
            yaw_sp = np.where(np.isfinite(self.att_yaw), self.att_yaw, self._yaw)
            q_sp = dq.qmul(dq.from_position_yaw(np.zeros((self.n, 3)), yaw_sp)[:, :4],
                           tilt_from_rp(self.att_rp[:, 0], self.att_rp[:, 1]))
            up_a = self._rotate(q_sp, np.array([0.0, 0.0, 1.0]))
            up_sp = np.where(att[:, None], up_a, up_v)
            thrust = np.where(att, self.thrust, thr_v)
        else:
            up_sp, thrust = up_v, thr_v
        hover_true = np.full(self.n, p.hover_thrust) if p.hover_thrust is not None else self.hover_thrust
        v_new = dyn.step(self.v, dt, up_sp, thrust, hover_true, move, self.wind)
        # heading: the attitude loop's in attitude mode, the commanded rate's lag otherwise
        k = 1.0 if p.yaw_tau <= 0.0 else min(1.0, dt / p.yaw_tau)
        wz_v = self.wz + (np.nan_to_num(self.wz_cmd) - self.wz) * k
        wz_a = np.where(np.isfinite(self.att_yaw),
                        np.arctan2(np.sin(self.att_yaw - self._yaw), np.cos(self.att_yaw - self._yaw))
                        / max(p.att_tau, dt), np.nan_to_num(self.wz_cmd))
        return v_new, np.where(att, wz_a, wz_v)

    def _advance(self, v_new: np.ndarray, wz: np.ndarray, v_old: np.ndarray, dt: float,
                 move: np.ndarray) -> None:
        """Pose, ground contact, tilt telemetry and noise from the new velocity and yaw rate."""
        p = self.profile
        v_new = np.clip(v_new, -3.0 * self.v_lim - 5.0, 3.0 * self.v_lim + 5.0)
        v_new = np.where(move[:, None], v_new, 0.0)
        wz = np.where(move, np.clip(wz, -6.0, 6.0), 0.0)
        # --- the DQ kinematics of the core library, all vehicles in one call
        u = np.zeros((self.n, 6))
        u[:, 2] = wz
        u[:, 3:] = v_new
        x = dq.step(self.x, u, dt)
        pos = dq.translation(x)
        below = pos[:, 2] < self.ground
        if below.any():
            pos[below, 2] = self.ground[below]
            v_new[below, 2] = np.maximum(v_new[below, 2], 0.0)
            if p.response is not None:
                self.response.ground(below)
                if self.reported is not None:
                    self.reported.ground(below)
            if p.thrust:
                self.dyn.ground(below)
            x[below] = dq.from_pose(pos[below], x[below, :4])
        if self.reported is not None:
            self._report_offset()
        self.x = dq.normalize(x)
        self.acc = (v_new - v_old) / dt
        self.v = v_new
        self.wz = wz
        self._pos = pos
        self._yaw = dq.yaw(self.x)
        # --- tilt for attitude telemetry
        if p.thrust:
            self.tilt = tilt_quaternion(self.dyn.up)
        elif self.att_mode.any() or p.tilt:
            thrust_dir = self.acc + np.array([0.0, 0.0, G])
            tq = tilt_quaternion(thrust_dir) if p.tilt else np.tile([1.0, 0, 0, 0], (self.n, 1))
            if self.att_mode.any():
                # express the heading-frame roll/pitch setpoint as a world-frame tilt
                qa = dq.qmul(
                    dq.qmul(self.x[:, :4], tilt_from_rp(self.att_rp[:, 0], self.att_rp[:, 1])),
                    self.x[:, :4] * np.array([1.0, -1, -1, -1]),
                )
                tq = np.where(self.att_mode[:, None], qa, tq)
            tq = np.where(move[:, None], tq, np.array([1.0, 0, 0, 0]))
            self.tilt = tq
        # --- sensor noise (redrawn every tick, cheap and vectorised)
        if p.pos_noise > 0.0:
            self.noise_p = self.rng.normal(0.0, p.pos_noise, (self.n, 3))
            self.noise_v = self.rng.normal(0.0, p.vel_noise, (self.n, 3))
            self.noise_a = self.rng.normal(0.0, p.att_noise, (self.n, 3))

    def _report_offset(self) -> None:
        """v_report = R_reported(cmd) - R_flown(cmd), the two responses to the same command. An
        autopilot's estimated velocity lags the motion its position shows (PX4 v1.16 SIH's ODOMETRY
        velocity: vy -2 reaches 63 % in 1.32 s, its position in 0.98 s); adding the difference to the
        true velocity reports that lag while the motion, and so the position, stays the flown
        response's. No command, no difference: a hover reports the true velocity. Attitude
        setpoints bypass the velocity loop: there the reported response takes the flown one's state
        (difference 0), so it picks up from it when velocity setpoints come back."""
        assert self.reported is not None
        att = self.att_mode
        if att.any():
            self.reported.follow(self.response, att)
        self.v_report = self.reported.velocity() - self.response.velocity()

    def reported_velocity(self) -> np.ndarray:
        """(n,3) world ENU velocity the telemetry reports: the truth, its sensor noise, and for a
        profile with a ``reported_response`` the estimate's lag behind the motion (_report_offset)."""
        v = self.v + self.noise_v
        return v if self.reported is None else v + self.v_report

    @staticmethod
    def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Rotate vector v by quaternions q (n,4) using the DQ algebra's products."""
        vq = np.broadcast_to(np.concatenate([[0.0], v]), q.shape)
        qc = q * np.array([1.0, -1, -1, -1])
        return dq.qmul(dq.qmul(q, vq), qc)[:, 1:]

    def place(self, i: int, pos: np.ndarray, yaw: float) -> None:
        """Teleport vehicle i (tests, resets)."""
        self.x[i] = dq.from_position_yaw(np.asarray(pos, float), np.asarray(yaw, float))
        self.v[i] = 0.0
        if self.profile.response is not None:
            self.response.reset(i)
            if self.reported is not None:
                self.reported.reset(i)
                self.v_report[i] = 0.0
        if self.profile.thrust:
            self.dyn.reset(i)
        self._pos = dq.translation(self.x)
        self._yaw = dq.yaw(self.x)


class Response:
    """The fitted velocity response (commander.identify's model) of n vehicles, world ENU:
    a dead time (a buffer of past commands), then a fast and a slow first-order pole per axis,
    the fast one acceleration-limited over the horizontal plane. Same equations as
    identify.simulate, vectorised over vehicles. ``models``: (xy, z, yaw rate) as a profile's
    ``response`` gives them, or one per column (east, north, up, yaw rate); the horizontal limit
    is the tighter of the east and north models'."""

    def __init__(self, n: int, models: Sequence[AxisModel]) -> None:
        if len(models) == 3:
            xy, z, yaw = models
            models = (xy, xy, z, yaw)
        east, north, up, yaw = cols = tuple(models)
        self.delay = np.array([m.delay for m in cols])
        self.g_fast = np.array([m.gain * (1.0 - m.slow_share) for m in cols])
        self.g_slow = np.array([m.gain * m.slow_share for m in cols])
        self.tau = np.array([m.tau for m in cols])
        self.tau_slow = np.array([m.tau_slow for m in cols])
        self.acc = np.array([min(east.acc_max, north.acc_max), up.acc_max, yaw.acc_max])
        self.fast = np.zeros((n, 4))
        self.slow = np.zeros((n, 4))
        size = max(8, int(np.ceil(max(self.delay.max(), 0.0) / 0.002)) + 8)
        self.hist_t = np.full(size, -np.inf)  # ring buffer of past commands and their times
        self.hist_u = np.zeros((size, n, 4))
        self.head = -1
        self.t = 0.0

    def _delayed(self) -> np.ndarray:
        """(n,4) the newest command at least `delay` old, per column."""
        out = np.empty_like(self.fast)
        order = (self.head - np.arange(len(self.hist_t))) % len(self.hist_t)  # newest first
        times = self.hist_t[order]
        for c in range(4):
            k = np.nonzero(times <= self.t - self.delay[c] + 1e-9)[0]
            out[:, c] = self.hist_u[order[k[0]], :, c] if len(k) else 0.0
        return out

    def step(
        self, v_cmd: np.ndarray, wz_cmd: np.ndarray, dt: float, move: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if dt > 0 and len(self.hist_t) * dt < self.delay.max() + 2 * dt:
            self._grow(int(np.ceil((self.delay.max() + 2 * dt) / dt)) + 8)
        self.head = (self.head + 1) % len(self.hist_t)
        self.hist_t[self.head] = self.t
        self.hist_u[self.head, :, :3] = v_cmd
        self.hist_u[self.head, :, 3] = wz_cmd
        self.t += dt
        u = self._delayed()
        af = np.array([pole_factor(dt, t) for t in self.tau])
        as_ = np.array([pole_factor(dt, t) for t in self.tau_slow])
        df = (self.g_fast * u - self.fast) * af
        for cols, lim in (((0, 1), self.acc[0]), ((2,), self.acc[1]), ((3,), self.acc[2])):
            if np.isfinite(lim):
                sl = list(cols)
                mag = np.linalg.norm(df[:, sl], axis=1, keepdims=True)
                scale = np.where(mag > lim * dt, lim * dt / np.maximum(mag, 1e-12), 1.0)
                df[:, sl] = df[:, sl] * scale
        self.fast += df
        self.slow += (self.g_slow * u - self.slow) * as_
        still = ~move
        self.fast[still] = 0.0
        self.slow[still] = 0.0
        v = self.fast + self.slow
        return v[:, :3].copy(), v[:, 3].copy()

    def _grow(self, size: int) -> None:
        """More history when the step got shorter than the buffer was sized for."""
        order = (self.head - np.arange(len(self.hist_t)))[::-1] % len(self.hist_t)  # oldest first
        t_old, u_old = self.hist_t[order], self.hist_u[order]
        self.hist_t = np.full(size, -np.inf)
        self.hist_u = np.zeros((size,) + u_old.shape[1:])
        keep = min(size, len(t_old))
        self.hist_t[:keep] = t_old[-keep:]
        self.hist_u[:keep] = u_old[-keep:]
        self.head = keep - 1

    def ground(self, below: np.ndarray) -> None:
        """On the ground the vertical answer cannot point down."""
        self.fast[below, 2] = np.maximum(self.fast[below, 2], 0.0)
        self.slow[below, 2] = np.maximum(self.slow[below, 2], 0.0)

    def reset(self, i: int) -> None:
        self.fast[i] = 0.0
        self.slow[i] = 0.0

    def velocity(self) -> np.ndarray:
        """(n,3) the linear part of the answer now (east, north, up)."""
        return (self.fast + self.slow)[:, :3]

    def follow(self, other: Response, which: np.ndarray) -> None:
        """Take ``other``'s state for the vehicles ``which``: both answer alike from there."""
        self.fast[which] = other.fast[which]
        self.slow[which] = other.slow[which]
