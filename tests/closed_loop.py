"""An in-process closed loop: the mission's Net-MPC (and estimator) every Ts, the link's setpoint
streamer at 20 Hz, the stub's thrust-profile vehicle in lock step, real pymavlink messages between
them. No sockets and no wall clock: deterministic, and it runs in a few seconds on a busy machine.
What the UDP flights add (latency, the process split) is covered by the flights themselves."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from test_stub_thrust import Lockstep

from commander.estimation import SwarmEstimator
from commander.mission import Mission
from commander.netmpc.response import estimator_state
from commander.output import HoverHandover, send_setpoint
from commander.runner import make_netmpc
from links.attitude import ThrustLimits
from links.streamer import SetpointStreamer

STREAM_HZ = 20


class Offboard:
    """The part of links.vehicle.Offboard the loop needs, on a hand-clocked streamer."""

    def __init__(self, ls: Lockstep) -> None:
        self.ls = ls
        self.streamer = SetpointStreamer(ls.send, 1, lambda: None, rate_hz=STREAM_HZ, clock=lambda: ls.t)

    def set_velocity_enu(self, v: tuple, yaw_rate: float, ttl: float) -> None:
        self.streamer.set_velocity_enu(v, yaw_rate, ttl)

    def set_acceleration_enu(self, a: tuple, yaw_rate: float, ttl: float) -> None:
        ph = self.ls.ph
        self.streamer.set_acceleration_enu(a, yaw_rate, ttl, float(ph.yaw[0]), float(ph.v[0, 2]))

    def hold_velocity(self) -> None:
        self.streamer.hold()


def fly(mission: Mission, ls: Lockstep, seconds: float, t0: float = 0.0,
        each: Callable[[float, Lockstep], None] | None = None) -> tuple[Offboard, list[dict]]:
    """Fly ``mission`` (one vehicle) for ``seconds`` from mission time t0; ``each(t, ls)`` is called
    after every physics step of 0.01 s. Returns the offboard stream and a row per tick."""
    mpc = make_netmpc(mission)
    est = SwarmEstimator.for_mission(mission) if mission.response is not None and mission.estimator.enabled \
        else None
    off = Offboard(ls)
    if mission.attitude is not None:
        P = ls.v.params
        off.streamer.configure_attitude(mission.attitude.vehicle_limits(ThrustLimits(
            P["MPC_THR_HOVER"], np.radians(P["MPC_TILTMAX_AIR"]), P["MPC_THR_MIN"], P["MPC_THR_MAX"])),
            drag=mission.attitude.drag)
    ts, H = mission.ts, mission.horizon
    u_prev = np.zeros((1, 4))
    handover = HoverHandover(1)
    rows = []
    steps = int(round(ts * 100))
    for k in range(int(round(seconds / ts))):
        t = t0 + k * ts
        pose, vel = ls.ph.truth(), ls.ph.v.copy()
        x_ref, u_ref = mission.reference(t, H, ts)
        if est is not None:
            handover.apply(est, [off.streamer.hover])
            est.update(u_prev, np.column_stack([vel, ls.ph.wz]), np.zeros(1), ts)
            r = mpc.tick(pose, x_ref, u_ref, t, None, *estimator_state(est))
        else:
            r = mpc.tick(pose, x_ref, u_ref, t)
        assert r.ok, r.status
        u = r.u[0]
        send_setpoint(off, ((float(u[3]), float(u[4]), float(u[5])), float(u[2])), 0.5,
                      mission.attitude is not None)
        u_prev = u[[3, 4, 5, 2]][None]
        rows.append({"t": t, "p": ls.ph.pos[0].copy(), "v": vel[0], "ref": x_ref[0, 0], "u": u.copy()})
        for j in range(steps):
            if j % (100 // STREAM_HZ) == 0:
                off.streamer._tick()
            ls.run(0.01)
            if each is not None:
                each(t + (j + 1) * 0.01, ls)
    return off, rows
