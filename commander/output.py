"""How a tick's setpoint reaches a vehicle, in either output mode (`link.setpoints`).

Velocity mode: the command is a velocity, streamed as SET_POSITION_TARGET_LOCAL_NED. Attitude mode:
the command is an acceleration, streamed as SET_ATTITUDE_TARGET (links/attitude.py); a hold is
never a zero acceleration (that keeps the velocity) but PX4's velocity hold, so every failsafe path
that holds (a missed deadline, a failed solve, a lost solver, a setpoint past its TTL) falls back to
the velocity loop.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from commander.attitude_mode import AttitudeMode, G
from commander.control import Hold

log = logging.getLogger(__name__)

# PX4's velocity-loop P gains (MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC defaults), 1/s: how a velocity hold
# brakes, for the estimator's record of what a held vehicle flew in attitude mode
_HOLD_GAIN = np.array([1.8, 1.8, 4.0])


def send_setpoint(offboard: Any, sp: tuple, ttl: float, attitude: bool) -> None:
    """Hand one tick's (command, yaw_rate) to a vehicle's offboard stream."""
    cmd, yaw_rate = sp
    if not attitude:
        offboard.set_velocity_enu(cmd, yaw_rate, ttl=ttl)
    elif isinstance(sp, Hold):
        offboard.hold_velocity()
    else:
        offboard.set_acceleration_enu(cmd, yaw_rate, ttl=ttl)


def flown_input(sp: tuple, velocity: Any, ts: float, attitude: bool) -> tuple[np.ndarray, float]:
    """(the twist's linear command, yaw rate) the vehicle flies until the next tick, for the
    estimator: the setpoint itself, except a hold in attitude mode: PX4's velocity loop braking
    from the measured ``velocity`` (world ENU), as the period's mean acceleration
    v (exp(-K ts) - 1) / ts. Recorded as a zero acceleration instead, the braking would look like
    a disturbance to the estimator, and the next ticks would cancel one that is not there."""
    cmd, yaw_rate = sp
    if not (attitude and isinstance(sp, Hold)):
        return np.asarray(cmd, float), float(yaw_rate)
    v = np.zeros(3) if velocity is None else np.nan_to_num(np.asarray(velocity, float))
    return braking(v, ts), 0.0


def braking(velocity: np.ndarray, dt: float) -> np.ndarray:
    """The mean acceleration (..., 3) over dt s of PX4's velocity hold braking from ``velocity``
    (world ENU, m/s), first order at the velocity loop's P gains."""
    return velocity * (np.exp(-_HOLD_GAIN * dt) - 1.0) / dt


async def configure_attitude(vehicle: Any, mode: AttitudeMode) -> None:
    """Read the vehicle's thrust and tilt parameters and set its stream up for attitude setpoints
    within the tighter of its and the mission's limits (logged: the hover thrust starts there)."""
    lim = mode.vehicle_limits(await vehicle.offboard.attitude_limits())
    vehicle.offboard.configure_attitude(lim, drag=mode.drag)
    log.info("vehicle %d: attitude setpoints, hover thrust %.3f, tilt <= %.1f deg, thrust %.2f..%.2f",
             vehicle.offboard.state.sysid, lim.hover, math.degrees(lim.tilt_max), lim.thr_min, lim.thr_max)


def hover_report(vehicles: dict[int, Any]) -> str:
    """The hover thrust estimates (links.attitude.HoverThrust) of the vehicles, for the log."""
    parts = []
    for sysid, v in vehicles.items():
        h = getattr(v.offboard.streamer, "hover", None)
        if h is not None:
            parts.append(f"{sysid}: {h.value:.3f} (MPC_THR_HOVER {h.initial:.3f}, {h.updates} updates)")
    return "hover thrust " + ", ".join(parts) if parts else "hover thrust: none estimated"


class HoverHandover:
    """Hands each change of a vehicle's hover thrust estimate (links.attitude.HoverThrust) to the
    estimator's vertical acceleration disturbance.

    The thrust sent for a command is linear in the hover thrust h, so refining h to h' changes the
    vertical acceleration every command gets by g (h' - h) / h' (h' the better guess of the true
    one). The disturbance had been taking that share: moved by the same amount, the prediction stays
    what the vehicle flies, and the estimate's own noise (its 1 s windows' two velocity samples:
    +-0.001, 0.02 m/s^2 on the stub's thrust profile) does not push the vehicle (docs/flying.md,
    "The estimator's velocity in attitude mode")."""

    def __init__(self, n: int) -> None:
        self.last: list[float | None] = [None] * n

    def apply(self, estimator: Any, hovers: list[Any]) -> None:
        """``hovers``: each vehicle's HoverThrust (None: none), in the estimator's vehicle order."""
        for i, h in enumerate(hovers):
            value = None if h is None else float(h.value)
            last, self.last[i] = self.last[i], value
            if value is not None and last is not None and value != last:
                estimator.shift_disturbance(i, 2, G * (value - last) / value)
