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

from commander.attitude_mode import AttitudeMode
from commander.control import Hold

log = logging.getLogger(__name__)


def send_setpoint(offboard: Any, sp: tuple, ttl: float, attitude: bool) -> None:
    """Hand one tick's (command, yaw_rate) to a vehicle's offboard stream."""
    cmd, yaw_rate = sp
    if not attitude:
        offboard.set_velocity_enu(cmd, yaw_rate, ttl=ttl)
    elif isinstance(sp, Hold):
        offboard.hold_velocity()
    else:
        offboard.set_acceleration_enu(cmd, yaw_rate, ttl=ttl)


async def configure_attitude(vehicle: Any, mode: AttitudeMode) -> None:
    """Read the vehicle's thrust and tilt parameters and set its stream up for attitude setpoints
    within the tighter of its and the mission's limits (logged: the hover thrust starts there)."""
    lim = mode.vehicle_limits(await vehicle.offboard.attitude_limits())
    vehicle.offboard.configure_attitude(lim)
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
