"""The stub's `thrust` profile: SET_ATTITUDE_TARGET read as PX4 reads it, and the point mass flown.

The vehicles are stepped in lock step here (their state machine and the vectorised physics, as
Stub._advance does, without the sockets), with real pymavlink messages handed to the handler the
UDP path calls; one test goes over UDP too. Every sign of every field is pinned by a known tilt
giving a known acceleration: roll right accelerates to the body's right, pitch up backwards, in
any heading; thrust at MPC_THR_HOVER holds the altitude.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_stub_support import close_stub, open_stub

from sim_stub.config import PROFILES, StubConfig
from sim_stub.stub import Stub
from sim_stub.thrust import G
from sim_stub.vehicle import OFFBOARD

DT = 0.01


def q_ned(roll: float, pitch: float, yaw: float) -> list[float]:
    """Quaternion (w, x, y, z) rotating body FRD into NED for ZYX Euler angles (PX4's Eulerf)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


class Lockstep:
    """One stub vehicle stepped by hand: t, the state machine, the physics."""

    def __init__(self, params: dict | None = None, yaw_enu: float = 0.0, **profile: float) -> None:
        # noiseless telemetry, and the profile's fields the test names
        prof = dataclasses.replace(PROFILES["thrust"], pos_noise=0.0, vel_noise=0.0, att_noise=0.0, **profile)
        cfg = StubConfig(vehicles=1, profile=prof, params=params or {}, spawn_yaw=[yaw_enu])
        try:  # (the stub's sockets, never opened here, want a loop to belong to)
            asyncio.get_event_loop()
        except RuntimeError:
            asyncio.set_event_loop(asyncio.new_event_loop())
        self.stub = Stub(cfg)
        self.stub._t0 = 0.0  # sim_time() is the physics clock when no loop runs
        self.v = self.stub.vehicles[0]
        self.ph = self.stub.physics
        self.t = 0.0
        self.sp: object | None = None

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / DT))):
            self.t += DT
            self.stub._t_phys = self.t
            if self.sp is not None and abs(self.t * 20 - round(self.t * 20)) < 1e-6:  # 20 Hz stream
                self.send(self.sp)
            self.v.tick(self.t, DT)
            self.ph.step(DT)

    def send(self, m: object) -> None:
        if m.get_type() == "SET_ATTITUDE_TARGET":
            self.v.setpoint_attitude(m, self.t)
        else:
            self.v.setpoint_local_ned(m, self.t)

    def command(self, cmd: int, *p: float) -> int:
        args = list(p) + [0.0] * (7 - len(p))
        return self.v.command(cmd, args, self.t)

    def fly_offboard(self, sp: object, alt: float = 10.0) -> None:
        """Arm, take off to ``alt`` on velocity setpoints, then switch to OFFBOARD and stream sp."""
        self.run(2.1)  # boot
        self.sp = velocity(0.0, 0.0, -2.0)
        self.run(1.2)
        assert self.command(400, 1) == 0
        assert self.command(176, 1, 6, 0) == 0 and self.v.main_sub == OFFBOARD
        while self.ph.pos[0, 2] < alt:
            self.run(0.1)
        self.sp = velocity(0.0, 0.0, 0.0)
        self.run(3.0)
        self.sp = sp
        self.run(0.05)


def attitude(q: list[float], thrust: float, mask: int = 0x07) -> object:
    return mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, 0.0, 0.0, 0.0, thrust)


def velocity(vn: float, ve: float, vd: float) -> object:
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0x5C7, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0.0)


@pytest.mark.parametrize("yaw_ned", [0.0, math.pi / 2, -2.4])
@pytest.mark.parametrize("roll, pitch", [(0.3, 0.0), (-0.25, 0.0), (0.0, 0.3), (0.0, -0.2), (0.2, -0.15)])
def test_known_tilt_gives_known_acceleration(yaw_ned: float, roll: float, pitch: float) -> None:
    """Thrust = hover / (cos roll cos pitch): level flight, horizontal acceleration g tan(tilt)
    toward the body's right for +roll and backwards for +pitch (FRD), rotated by the heading."""
    hover = 0.5
    ls = Lockstep(drag=0.0, yaw_enu=math.pi / 2 - yaw_ned)
    thrust = hover / (math.cos(roll) * math.cos(pitch))
    ls.fly_offboard(attitude(q_ned(roll, pitch, yaw_ned), thrust))
    ls.run(0.8)  # the attitude settles (tau 0.1 s)
    v0, z0 = ls.ph.v[0].copy(), ls.ph.pos[0, 2]
    ls.run(1.0)
    acc_enu = ls.ph.v[0] - v0
    # expected: the body FRD up axis is -z_body; thrust along it in NED, gravity cancels
    r = np.array(_rot_ned(q_ned(roll, pitch, yaw_ned)))
    f_ned = r @ np.array([0.0, 0.0, -1.0]) * G * thrust / hover + np.array([0.0, 0.0, G])
    want = np.array([f_ned[1], f_ned[0], -f_ned[2]])
    assert np.allclose(acc_enu, want, atol=0.02), (acc_enu, want)
    assert abs(want[2]) < 1e-9 and abs(ls.ph.pos[0, 2] - z0) < 0.05
    # and the direction in words: +roll pushes to the body's right, +pitch backwards
    fwd = np.array([math.cos(math.pi / 2 - yaw_ned), math.sin(math.pi / 2 - yaw_ned)])
    right = np.array([fwd[1], -fwd[0]])
    if roll:
        assert np.sign(acc_enu[:2] @ right) == np.sign(roll)
    if pitch:
        assert np.sign(acc_enu[:2] @ fwd) == -np.sign(pitch)
    # the telemetry attitude is the setpoint's
    att = ls.ph.attitude()[0]
    assert _angle_between_up(att, r) < 0.01


def _rot_ned(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _angle_between_up(q_enu_flu: np.ndarray, r_ned_frd: np.ndarray) -> float:
    up_enu = _rot_ned(list(q_enu_flu)) @ np.array([0.0, 0.0, 1.0])
    up_ned = r_ned_frd @ np.array([0.0, 0.0, -1.0])
    want = np.array([up_ned[1], up_ned[0], -up_ned[2]])
    return float(np.arccos(np.clip(up_enu @ want, -1, 1)))


def test_hover_thrust_holds_altitude_and_attitude_answers_in_tau() -> None:
    ls = Lockstep()
    ls.fly_offboard(attitude(q_ned(0.0, 0.0, 0.0), 0.5))
    ls.run(2.0)  # (what the velocity hold left of its climb decays through the drag)
    z0, vz0 = ls.ph.pos[0, 2], ls.ph.v[0, 2]
    ls.run(5.0)
    assert abs(vz0) < 0.02 and abs(ls.ph.v[0, 2]) <= abs(vz0) + 1e-9  # no acceleration of its own
    assert abs(ls.ph.pos[0, 2] - z0) < 0.05
    # a 0.3 rad roll step: 63 % of it after the attitude time constant (0.1 s)
    ls.sp = attitude(q_ned(0.3, 0.0, 0.0), 0.5)
    ls.run(0.05)  # (the step goes out at the next stream slot)
    tilt = []
    for _ in range(30):
        ls.run(DT)
        tilt.append(math.acos(min(1.0, ls.ph.dyn.up[0, 2])))
    t63 = DT * (1 + next(k for k, a in enumerate(tilt) if a >= 0.63 * 0.3))
    assert 0.08 <= t63 <= 0.13, t63


def test_thrust_fields_follow_px4_rules() -> None:
    """0x40 (throttle ignore) without thrust_body is zero thrust, as PX4's zeroed setpoint; a thrust
    above hover climbs, below sinks; a rates setpoint needs roll and pitch rates both given."""
    ls = Lockstep()
    ls.fly_offboard(attitude(q_ned(0.0, 0.0, 0.0), 0.6))
    ls.run(1.0)
    assert ls.ph.v[0, 2] > 1.0
    ls.sp = attitude(q_ned(0.0, 0.0, 0.0), 0.4)
    ls.run(2.0)
    assert ls.ph.v[0, 2] < -1.0
    ls.sp = attitude(q_ned(0.0, 0.0, 0.0), 0.9, mask=0x07 | 0x40)
    ls.run(0.3)
    assert ls.v.sp_thrust == 0.0 and ls.ph.dyn.thrust[0] == 0.0
    refused = ls.v.counters["setpoints_refused"]
    ls.sp = None
    ls.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0x80 | 0x02, [1, 0, 0, 0], 0.1, 0.1, 0, 0.5))
    assert ls.v.counters["setpoints_refused"] == refused + 1


def test_velocity_setpoints_in_the_same_run_lag_like_px4_and_respect_the_tilt_limit() -> None:
    """Velocity setpoints on the thrust profile go through the PX4-like velocity loop: a 1 m/s
    lateral step reaches 63 % in 0.5-0.9 s (what real PX4 v1.16 SIH took), a 10 m/s one never tilts
    past MPC_TILTMAX_AIR, and an attitude setpoint after them still flies."""
    ls = Lockstep(params={"MPC_TILTMAX_AIR": 30.0})
    ls.fly_offboard(velocity(0.0, 0.0, 0.0))
    ls.sp = velocity(0.0, 1.0, 0.0)  # 1 m/s east
    v = []
    for _ in range(300):
        ls.run(DT)
        v.append(ls.ph.v[0, 0])
    t63 = DT * (1 + next(k for k, x in enumerate(v) if x >= 0.63))
    assert 0.5 <= t63 <= 0.9, t63
    assert v[-1] == pytest.approx(1.0, abs=0.1)
    ls.ph.dyn.peak_tilt[:] = 0.0
    ls.sp = velocity(10.0, 0.0, 0.0)
    ls.run(4.0)
    assert math.degrees(ls.ph.dyn.peak_tilt[0]) <= 30.0 + 0.01
    assert math.degrees(ls.ph.dyn.peak_tilt[0]) > 29.0  # it did use the tilt it may
    ls.sp = attitude(q_ned(0.0, 0.0, 0.0), 0.5)
    ls.run(1.0)
    assert ls.v.sp_kind == "att" and ls.ph.att_mode[0]


def test_the_velocity_loop_flies_on_the_velocity_it_reports() -> None:
    """PX4's velocity controller closes on its estimate, the velocity it streams; the stub's
    telemetry noise is that estimate's error. An estimate 0.3 m/s east of the truth, held, makes a
    vehicle told to hover drift 0.3 m/s west while its telemetry reports about 0."""
    ls = Lockstep()
    ls.fly_offboard(velocity(0.0, 0.0, 0.0))
    ls.ph.noise_v[0] = (0.3, 0.0, 0.0)  # (the noiseless profile never redraws it)
    ls.run(6.0)
    assert ls.ph.v[0, 0] == pytest.approx(-0.3, abs=0.03), ls.ph.v[0]
    assert abs(ls.ph.v[0, 0] + ls.ph.noise_v[0, 0]) < 0.03  # what the telemetry reports
    assert abs(ls.ph.v[0, 1]) < 0.01 and abs(ls.ph.v[0, 2]) < 0.01


async def test_attitude_target_over_udp_accelerates_the_right_way() -> None:
    """The same over real UDP: roll right at heading north gives +east velocity in
    LOCAL_POSITION_NED (vy > 0), and the thrust profile answers velocity setpoints in the run."""
    stub, (g,) = await open_stub(1, speed=2.0, profile="thrust")
    stop = asyncio.Event()
    sp = {"m": velocity(0.0, 0.0, -2.0)}

    async def stream() -> None:
        while not stop.is_set():
            g.send(sp["m"])
            await asyncio.sleep(0.025)

    task = asyncio.create_task(stream())
    try:
        await stub.sleep(max(0.0, 2.3 - stub.sim_time()))
        await stub.sleep(1.2)
        assert (await g.command(1, 400, 1)).result == 0
        assert (await g.command(1, 176, 1, 6, 0)).result == 0
        await stub.sleep(3.0)
        sp["m"] = velocity(0.0, 0.0, 0.0)
        await stub.sleep(2.0)
        assert stub.physics.agl()[0] > 3.0
        sp["m"] = attitude(q_ned(0.2, 0.0, 0.0), 0.5 / math.cos(0.2))
        await stub.sleep(1.5)
        s = time.monotonic()
        lp = await g.wait_for("LOCAL_POSITION_NED", since=s)
        assert lp.vy > 0.8 and abs(lp.vx) < 0.3 and abs(lp.vz) < 0.3, (lp.vx, lp.vy, lp.vz)
    finally:
        stop.set()
        await task
        await close_stub(stub, [g])


def test_a_velocity_hold_after_attitude_setpoints_starts_without_the_integrator_of_before() -> None:
    """PX4's velocity loop is off while attitude setpoints fly and its integrators are reset: a
    climb flown on attitude setpoints (the loop, run beside them, would wind its vertical integrator
    against it) followed by a velocity hold brakes to a stop without sinking below where it braked."""
    ls = Lockstep()
    ls.fly_offboard(attitude(q_ned(0.0, 0.0, 0.0), 0.55))  # a climb: up at about 1.5 m/s
    ls.run(2.0)
    ls.sp = attitude(q_ned(0.0, 0.0, 0.0), 0.5)  # level off: the climb decays through the drag
    ls.run(6.0)
    assert abs(ls.ph.v[0, 2]) < 0.5
    z0 = ls.ph.pos[0, 2]
    ls.sp = velocity(0.0, 0.0, 0.0)
    low, vz = math.inf, []
    for _ in range(150):
        ls.run(DT)
        low = min(low, ls.ph.pos[0, 2])
        vz.append(ls.ph.v[0, 2])
    assert ls.v.sp_kind == "vel"
    assert min(vz) > -0.1 and low > z0 - 0.05, (min(vz), low - z0)
