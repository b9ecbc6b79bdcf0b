"""The `thrust` profile's dynamics: a point mass pushed along its body up axis.

Attitude setpoints only make sense against a vehicle whose acceleration comes from its thrust and
tilt, so this profile integrates that, for n vehicles at once (world ENU):

    a = up * g * thrust / hover_true - g e_z - drag * (v - wind)

where ``up`` (the body's +z, FLU) follows the attitude setpoint's up axis first order (time
constant ``att_tau``, PX4's attitude loop) and ``thrust`` is the normalised collective thrust (0..1).
A vehicle in OFFBOARD attitude mode takes up axis and thrust from SET_ATTITUDE_TARGET; every other
vehicle (velocity setpoints, hold, take-off, land) goes through a velocity controller shaped like
PX4's multicopter position control (mc_pos_control): a PID on the velocity error per axis giving an
acceleration setpoint, turned into an up axis from the horizontal acceleration and gravity, its tilt
limited to MPC_TILTMAX_AIR, and a collective thrust scaled by MPC_THR_HOVER and clamped to
MPC_THR_MIN/MAX. So one run answers both setpoint kinds, with the lag PX4's velocity loop has.
"""

from __future__ import annotations

import math

import numpy as np

G = 9.80665
# PX4 v1.16 multicopter velocity-loop gains (MPC_XY_VEL_P/I/D_ACC, MPC_Z_VEL_P/I/D_ACC defaults)
VEL_P = np.array([1.8, 1.8, 4.0])
VEL_I = np.array([0.4, 0.4, 2.0])
VEL_D = np.array([0.2, 0.2, 0.0])
INTEGRAL_MAX = 5.0  # m/s^2 worth of integrator per axis (PX4's anti-windup keeps it bounded too)
YAW_P = 1.0 / 0.1  # 1/s, the attitude loop's heading gain in attitude mode (1 / att_tau by default)


def limit_tilt(up: np.ndarray, tilt_max: np.ndarray) -> np.ndarray:
    """(n,3) unit up vectors tilted at most tilt_max (n,) rad from world +z, keeping their azimuth
    (PX4's ControlMath::limitTilt)."""
    cos_t = np.clip(up[:, 2], -1.0, 1.0)
    tilt = np.arccos(cos_t)
    over = tilt > tilt_max
    if not over.any():
        return up
    out = up.copy()
    h = np.linalg.norm(up[:, :2], axis=1)
    az = np.where(h[:, None] > 1e-12, up[:, :2] / np.maximum(h, 1e-12)[:, None], 0.0)
    out[over, :2] = az[over] * np.sin(tilt_max[over])[:, None]
    out[over, 2] = np.cos(tilt_max[over])
    return out


class ThrustDynamics:
    """State of the thrust-vector vehicles: actual up axis, thrust, the velocity loop's integrator."""

    def __init__(self, n: int, att_tau: float, drag: float) -> None:
        self.att_tau = att_tau
        self.drag = drag
        self.up = np.tile([0.0, 0.0, 1.0], (n, 1))  # actual body +z, world ENU
        self.integral = np.zeros((n, 3))  # velocity-loop integrator (m/s^2)
        self.acc = np.zeros((n, 3))  # last acceleration (the D term's input)
        self.thrust = np.zeros(n)  # collective thrust flown (0..1)
        self.up_sp = self.up.copy()  # the up axis asked for (attitude setpoint or velocity loop)
        self.peak_tilt = np.zeros(n)  # rad, the largest tilt flown while moving (tests, reports)

    def velocity_loop(self, v_cmd: np.ndarray, v: np.ndarray, dt: float, hover: np.ndarray,
                      tilt_max: np.ndarray, thr_min: np.ndarray, thr_max: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(up_sp (n,3), thrust (n,)) of PX4's velocity controller for the command v_cmd (n,3)."""
        err = v_cmd - v
        self.integral = np.clip(self.integral + VEL_I * err * dt, -INTEGRAL_MAX, INTEGRAL_MAX)
        acc_sp = VEL_P * err + self.integral - VEL_D * self.acc
        # PX4 takes the up axis from the horizontal acceleration and gravity alone ...
        up = np.column_stack([acc_sp[:, 0], acc_sp[:, 1], np.full(len(v), G)])
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        up = limit_tilt(up, tilt_max)
        # ... and the collective thrust from the vertical acceleration, linear in MPC_THR_HOVER
        thrust = (acc_sp[:, 2] + G) * hover / G / np.maximum(up[:, 2], 1e-3)
        return up, np.clip(thrust, thr_min, thr_max)

    def step(self, v: np.ndarray, dt: float, up_sp: np.ndarray, thrust: np.ndarray, hover_true: np.ndarray,
             move: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """(n,3) the velocity after dt, the up axis moved toward ``up_sp`` first order."""
        k = 1.0 if self.att_tau <= 0.0 else 1.0 - math.exp(-dt / self.att_tau)
        up = self.up + (up_sp - self.up) * k
        up /= np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-12)
        up = np.where(move[:, None], up, np.array([0.0, 0.0, 1.0]))
        self.up, self.up_sp = up, up_sp
        self.thrust = np.where(move, np.clip(thrust, 0.0, 1.0), 0.0)
        acc = up * (G * self.thrust / hover_true)[:, None] - np.array([0.0, 0.0, G]) - self.drag * (v - wind)
        acc = np.where(move[:, None], acc, 0.0)
        self.acc = acc
        self.integral[~move] = 0.0
        tilt = np.arccos(np.clip(up[:, 2], -1.0, 1.0))
        self.peak_tilt = np.where(move, np.maximum(self.peak_tilt, tilt), self.peak_tilt)
        return v + acc * dt

    def ground(self, below: np.ndarray) -> None:
        """On the ground: no downward acceleration memory, no integrator wound up against it."""
        self.acc[below, 2] = np.maximum(self.acc[below, 2], 0.0)
        self.integral[below, 2] = np.maximum(self.integral[below, 2], 0.0)

    def reset(self, i: int) -> None:
        self.up[i] = (0.0, 0.0, 1.0)
        self.integral[i] = 0.0
        self.acc[i] = 0.0
