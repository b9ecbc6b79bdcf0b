"""An in-process closed loop: the mission's Net-MPC (and estimator) every Ts, the link's setpoint
streamer at 20 Hz, the stub's thrust-profile vehicle in lock step, real pymavlink messages between
them. No sockets and no wall clock: deterministic, and it runs in a few seconds on a busy machine.
What the UDP flights add (latency, the process split) is covered by the flights themselves.

With ``noise`` the vehicle's telemetry carries the thrust profile's noise (1 cm, 2 cm/s, drawn
every physics step as the stub does) at the stub's 30 Hz, smoothed as links.state smooths it; the
Net-MPC flies the smoothed position and the estimator measures what Dispatch.estimate gives it
(the period's mean velocity in attitude mode)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
from test_stub_thrust import Lockstep

from commander import dq
from commander.estimation import SwarmEstimator
from commander.mission import Mission
from commander.netmpc.response import estimator_state
from commander.output import HoverHandover, send_setpoint
from commander.period_velocity import PeriodVelocity
from commander.runner import make_netmpc
from links.attitude import ThrustLimits
from links.smoothing import PositionSmoother
from links.streamer import SetpointStreamer

STREAM_HZ = 20
TELEMETRY_HZ = 30  # the stub's LOCAL_POSITION_NED / ODOMETRY rate


class Telemetry:
    """What the commander hears of the vehicle: the truth, or with ``noise`` the stub's noisy
    samples at TELEMETRY_HZ, the position smoothed (links.smoothing)."""

    def __init__(self, ls: Lockstep, noise: bool, seed: int = 0) -> None:
        self.ls, self.noise = ls, noise
        self.smoother = PositionSmoother()
        self.position, self.velocity = ls.ph.pos[0].copy(), ls.ph.v[0].copy()
        self.age = 0.0  # s since the last sample
        self._next = 0.0
        if noise:
            p = ls.ph.profile
            ls.ph.profile = dataclasses.replace(p, pos_noise=0.01, vel_noise=0.02, att_noise=0.002)
            ls.ph.rng = np.random.default_rng(seed)

    def step(self, t: float) -> None:
        """After each physics step at mission time t."""
        ph = self.ls.ph
        self.age += 0.01
        if not self.noise:
            self.position, self.velocity, self.age = ph.pos[0].copy(), ph.v[0].copy(), 0.0
        elif t >= self._next - 1e-9:
            self._next += 1.0 / TELEMETRY_HZ
            self.velocity = ph.v[0] + ph.noise_v[0]
            self.position = self.smoother.update(ph.pos[0] + ph.noise_p[0], self.velocity, self.ls.t)
            self.age = 0.0


class Offboard:
    """The part of links.vehicle.Offboard the loop needs, on a hand-clocked streamer."""

    def __init__(self, ls: Lockstep, tele: Telemetry | None = None) -> None:
        self.ls = ls
        self.tele = tele
        self.streamer = SetpointStreamer(ls.send, 1, lambda: None, rate_hz=STREAM_HZ, clock=lambda: ls.t)

    def set_velocity_enu(self, v: tuple, yaw_rate: float, ttl: float) -> None:
        self.streamer.set_velocity_enu(v, yaw_rate, ttl)

    def set_acceleration_enu(self, a: tuple, yaw_rate: float, ttl: float) -> None:
        ph = self.ls.ph
        vz = ph.v[0, 2] if self.tele is None else self.tele.velocity[2]
        self.streamer.set_acceleration_enu(a, yaw_rate, ttl, float(ph.yaw[0]), float(vz))

    def hold_velocity(self) -> None:
        self.streamer.hold()


def fly(mission: Mission, ls: Lockstep, seconds: float, t0: float = 0.0,
        each: Callable[[float, Lockstep], None] | None = None, noise: bool = False, seed: int = 0
        ) -> tuple[Offboard, list[dict]]:
    """Fly ``mission`` (one vehicle) for ``seconds`` from mission time t0; ``each(t, ls)`` is called
    after every physics step of 0.01 s. Returns the offboard stream and a row per tick (``p`` the
    true position, ``pm`` the one flown on)."""
    mpc = make_netmpc(mission)
    est = SwarmEstimator.for_mission(mission) if mission.response is not None and mission.estimator.enabled \
        else None
    tele = Telemetry(ls, noise, seed)
    off = Offboard(ls, tele)
    period = PeriodVelocity(1, mission.ts) if noise and mission.attitude is not None else None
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
        pose = dq.from_position_yaw(tele.position, float(ls.ph.yaw[0]))[None] if noise else ls.ph.truth()
        vel, age = tele.velocity[None].copy(), np.full(1, tele.age)
        x_ref, u_ref = mission.reference(t, H, ts)
        if est is not None:
            handover.apply(est, [off.streamer.hover])
            if period is not None:
                vel, age = period.measure(t, tele.position[None], vel, age)
            est.update(u_prev, np.column_stack([vel, ls.ph.wz]), age, ts)
            r = mpc.tick(pose, x_ref, u_ref, t, None, *estimator_state(est))
        else:
            r = mpc.tick(pose, x_ref, u_ref, t)
        assert r.ok, r.status
        u = r.u[0]
        send_setpoint(off, ((float(u[3]), float(u[4]), float(u[5])), float(u[2])), 0.5,
                      mission.attitude is not None)
        u_prev = u[[3, 4, 5, 2]][None]
        rows.append({"t": t, "p": ls.ph.pos[0].copy(), "pm": tele.position.copy(), "v": vel[0],
                     "ref": x_ref[0, 0], "u": u.copy()})
        for j in range(steps):
            if j % (100 // STREAM_HZ) == 0:
                off.streamer._tick()
            ls.run(0.01)
            tele.step(t + (j + 1) * 0.01)
            if each is not None:
                each(t + (j + 1) * 0.01, ls)
    return off, rows
