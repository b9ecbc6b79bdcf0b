"""The attitude output mode on the link: acceleration -> SET_ATTITUDE_TARGET as PX4 reads it, the
TTL's fallback to a velocity hold, and the hover thrust refined against the stub's thrust profile."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from test_links_unit import fake_vehicle
from test_stub_thrust import Lockstep, velocity

import links
from links.attitude import G, HoverThrust, ThrustLimits, attitude_from_acceleration
from links.streamer import SetpointStreamer


def rot(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def flown(q: list[float], thrust: float, hover: float) -> np.ndarray:
    """The NED acceleration a multicopter gets from (q, thrust): thrust along -body z, gravity."""
    return rot(q) @ np.array([0.0, 0.0, -G * thrust / hover]) + np.array([0.0, 0.0, G])


@pytest.mark.parametrize("yaw", [0.0, 1.2, -2.8])
@pytest.mark.parametrize("a", [(0, 0, 0), (2.0, 0, 0), (0, -1.5, 0), (1.0, 1.0, -2.0), (-0.5, 2.0, 3.0)])
def test_acceleration_maps_to_the_attitude_and_thrust_that_fly_it(a: tuple, yaw: float) -> None:
    lim = ThrustLimits(hover=0.45)
    q, thrust, tilt = attitude_from_acceleration(a, yaw, 0.45, lim)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
    np.testing.assert_allclose(flown(q, thrust, 0.45), a, atol=1e-9)
    r = rot(q)
    assert math.atan2(r[1, 0], r[0, 0]) == pytest.approx(math.atan2(math.sin(yaw), math.cos(yaw)), abs=1e-9)
    assert tilt == pytest.approx(math.acos(r[2, 2]), abs=1e-9)


def test_limits_cut_the_tilt_keep_the_vertical_and_clamp_the_thrust() -> None:
    lim = ThrustLimits(hover=0.5, tilt_max=math.radians(30), thr_min=0.2, thr_max=0.8)
    q, thrust, tilt = attitude_from_acceleration((20.0, 0.0, 0.0), 0.0, 0.5, lim)
    assert tilt == pytest.approx(math.radians(30)) and thrust < 0.8
    a = flown(q, thrust, 0.5)
    assert a[2] == pytest.approx(0.0, abs=1e-9) and a[0] == pytest.approx(G * math.tan(math.radians(30)))
    assert a[1] == pytest.approx(0.0, abs=1e-9)  # the azimuth kept
    assert attitude_from_acceleration((0, 0, -30.0), 0.0, 0.5, lim)[1] == 0.8  # NED down: up-accel
    assert attitude_from_acceleration((0, 0, 30.0), 0.0, 0.5, lim)[1] == 0.2
    for bad in (dict(hover=0.0), dict(tilt_max=math.radians(95)), dict(thr_min=0.6), dict(thr_max=1.2)):
        with pytest.raises(ValueError):
            ThrustLimits(**bad)


async def test_attitude_setpoints_on_the_wire_then_a_velocity_hold_when_they_expire() -> None:
    port, peer = await fake_vehicle(sysid=1, local_ned=(0.0, 0.0, -5.0))
    v = await links.connect(f"udpin://127.0.0.1:{port}", timeout=5, setpoint_rate=25.0)
    try:
        await asyncio.sleep(0.2)  # an attitude (identity: heading north) has come in
        with pytest.raises(ValueError, match="attitude output mode"):
            v.streamer.set_acceleration_enu([0, 0, 0], 0.0, 0.4, 0.0)
        v.offboard.configure_attitude(ThrustLimits(hover=0.4))
        # world ENU: 1 m/s^2 east, 0.5 up, turning left at 0.3 rad/s, from heading north
        v.offboard.set_acceleration_enu([1.0, 0.0, 0.5], yaw_rate=0.3, ttl=0.4)
        v.streamer.start()
        t_set = time.monotonic()
        await asyncio.sleep(1.0)
        await v.streamer.stop()
        sp = [(t - t_set, m) for t, m in peer.setpoints]
        att = [(t, m) for t, m in sp if m.get_type() == "SET_ATTITUDE_TARGET"]
        assert att and all(t < 0.42 for t, _ in att)  # never after the TTL
        for t, m in att:
            assert m.type_mask == 0x07 and m.target_system == 1
            np.testing.assert_allclose(flown(list(m.q), m.thrust, 0.4), [0.0, 1.0, -0.5], atol=1e-5)
            r = rot(list(m.q))
            yaw_ned = math.atan2(r[1, 0], r[0, 0])  # NED yaw falls as the ENU heading turns left
            assert yaw_ned == pytest.approx(-0.3 * (t + 0.1), abs=0.3 * 0.05), (t, yaw_ned)
        held = [m for t, m in sp if t > 0.45]
        assert held and all(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.type_mask == 0x5C7
                            and m.vx == m.vy == m.vz == m.yaw_rate == 0.0 for m in held)
        assert v.streamer.expired == 1 and v.streamer.attitude_sent == len(att)
    finally:
        await v.close()
        peer.close()


def test_hover_thrust_is_refined_from_the_thrust_that_holds_altitude() -> None:
    """MPC_THR_HOVER says 0.5, the stub vehicle really hovers at 0.56: the commander's estimate
    gets there while it holds the altitude, and the altitude error it leaves shrinks."""
    ls = Lockstep(hover_thrust=0.56)
    ls.fly_offboard(velocity(0.0, 0.0, 0.0))
    clock = [0.0]
    st = SetpointStreamer(lambda m: ls.send(m), 1, lambda: None, rate_hz=20.0, clock=lambda: clock[0])
    st.configure_attitude(ThrustLimits(hover=0.5))
    ls.sp = None
    z_ref = ls.ph.pos[0, 2]
    errs = []
    for k in range(int(20.0 / 0.05)):
        if k % 4 == 0:  # a 5 Hz altitude hold on the acceleration (PD), as a controller would
            z, vz = ls.ph.pos[0, 2], ls.ph.v[0, 2]
            st.set_acceleration_enu([0.0, 0.0, 2.0 * (z_ref - z) - 2.5 * vz], 0.0, 0.5, 0.0, float(vz))
            errs.append(z_ref - z)
        st._tick()
        clock[0] += 0.05
        ls.run(0.05)
    assert st.hover is not None and st.hover.updates > 5
    assert st.hover.value == pytest.approx(0.56, abs=0.01), st.hover.value
    early, late = max(abs(e) for e in errs[5:25]), max(abs(e) for e in errs[-25:])
    assert late < 0.05 and late < early / 3, (early, late)


def test_hover_estimate_ignores_saturated_and_interrupted_windows() -> None:
    h = HoverThrust(0.5, window=1.0, tau=1.0)
    h.observe(0.0, 0.0)
    h.flown(0.9, 1.0, saturated=True)
    h.observe(1.0, 0.0)
    assert h.value == 0.5 and h.updates == 0
    h.flown(0.55, 0.5, False)
    h.interrupt()
    h.observe(1.5, 0.0)
    h.flown(0.55, 1.0, False)
    h.observe(2.5, 0.0)
    assert h.value == pytest.approx(0.55) and h.updates == 1
