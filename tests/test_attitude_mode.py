"""The attitude output mode: the mission's `link.setpoints`/`link.attitude`, the acceleration model
the Net-MPC predicts through (one formulation with the velocity mode's response model), and the
closed loop on the stub's thrust profile (tests/closed_loop.py: Net-MPC, estimator, streamer and the
stub vehicle in lock step)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from closed_loop import Offboard, fly
from test_stub_thrust import Lockstep, velocity

from commander.attitude_mode import AttitudeMode
from commander.estimation import response_matrices
from commander.mission import MissionError, parse_mission

BASE = {
    "name": "one",
    "vehicles": [1],
    "graph": {"edges": [], "leader": "all"},
    "formation": {"type": "static", "slots": [[0.0, 0.0, 0.0]]},
    "trajectory": {"type": "hover", "point": [2.0, 1.0, 11.0]},
    "controller": {"horizon": 15, "ts": 0.2},
    "limits": {"v_max": [5.0, 5.0, 3.0], "d_min": None, "z_min": 0.0},
    "link": {"setpoints": "attitude"},
}


def mission(**link: object) -> object:
    d = copy.deepcopy(BASE)
    d["link"].update(link)
    return parse_mission(d, "test")


def test_mission_attitude_mode_and_its_model() -> None:
    m = mission()
    assert m.attitude == AttitudeMode() and m.link["setpoints"] == "attitude"
    assert m.estimator.enabled and m.estimator.kind == "acceleration"
    box = m.attitude.accel_box()
    assert m.mpc.v_max == box and box[2] == pytest.approx(0.4 * 9.80665)
    # the box's corner is flown within the tilt limit
    assert math.degrees(math.atan(math.hypot(box[0], box[1]) / (9.80665 - box[2]))) <= 45.0 + 1e-9
    east, north, up, yaw = m.response.enu_axes(1)
    assert east == north == up == m.attitude.axis_model() and yaw.tau == pytest.approx(0.1)
    v = parse_mission(copy.deepcopy({**BASE, "link": {}}), "test")
    assert v.attitude is None and v.link["setpoints"] == "velocity" and v.response is None
    assert v.mpc.v_max == (5.0, 5.0, 3.0)


@pytest.mark.parametrize("link, match", [
    ({"setpoints": "thrust"}, "link.setpoints: must be one of velocity, attitude, got 'thrust'"),
    ({"setpoints": 3}, "link.setpoints: must be a string"),
    ({"attitude": {"tilt_max": 95.0}}, r"link.attitude: tilt limit 95.0 deg outside \(0, 90\)"),
    ({"attitude": {"tilt_max": "steep"}}, "link.attitude.tilt_max: must be a number"),
    ({"attitude": {"thrust_min": 0.6}}, r"link.attitude: thrust limits need 0 <= min \(0.6\) < hover"),
    ({"attitude": {"thrust_max": 1.5}}, "link.attitude: thrust limits"),
    ({"attitude": {"hover_thrust": -0.2}}, "link.attitude.hover_thrust: must be >= 0"),
    ({"attitude": {"accel_z_max": 20.0}}, r"link.attitude: accel_z_max must be in \(0, 7.45\]"),
    ({"attitude": {"att_tau": 3.0}}, r"link.attitude: att_tau must be in \[0, 1\] s"),
    ({"attitude": {"tilt": 30.0}}, "link.attitude.tilt: unknown key"),
    ({"setpoints": "velocity", "attitude": {}}, "link.attitude: only with link.setpoints: attitude"),
])
def test_malformed_attitude_settings_get_a_clear_error(link: dict, match: str) -> None:
    with pytest.raises(MissionError, match=match):
        mission(**link)


def test_attitude_setpoints_on_the_mavsdk_backend_are_accepted() -> None:
    assert mission(backend="mavsdk").attitude is not None


def test_vehicle_response_with_attitude_setpoints_is_an_error() -> None:
    d = copy.deepcopy(BASE)
    d["vehicle_response"] = {"xy": {"order": 1, "gain": 1.0, "tau": 0.5, "delay": 0.1}}
    with pytest.raises(MissionError, match="vehicle_response: describes PX4's velocity loop"):
        parse_mission(d, "test")


@pytest.mark.parametrize("drag", [0.0, 0.3])
def test_the_model_predicts_the_thrust_vehicle(drag: float) -> None:
    """The acceleration AxisModel's step (estimation's matrices, what the Net-MPC predicts with)
    is what the stub's thrust vehicle does under the link's attitude setpoints for that
    acceleration: one formulation for both output modes, only the model differs."""
    mode = AttitudeMode(drag=drag)
    a, b, _, c = response_matrices(mode.axis_model(), 0.2, "acceleration")
    ls = Lockstep(drag=drag)
    ls.fly_offboard(velocity(0.0, 0.0, 0.0))
    ls.run(3.0)
    m = mission(attitude={"drag": drag})
    off = Offboard(ls)
    off.streamer.configure_attitude(m.attitude.vehicle_limits(m.attitude.limits()))
    ls.sp = None
    v0 = ls.ph.v[0].copy()
    x = np.zeros((a.shape[0], 1))
    for k in range(10):
        off.set_acceleration_enu((1.5, 0.0, 0.0), 0.0, 0.5)
        for _ in range(4):
            off.streamer._tick()
            ls.run(0.05)
        x = a @ x + b * 1.5
        assert ls.ph.v[0, 0] - v0[0] == pytest.approx(float((c @ x)[0, 0]), abs=0.02 + 0.01 * k)


def test_attitude_mode_flies_to_its_slot_offset_free_within_the_limits() -> None:
    """One vehicle, hover thrust really 0.55 where MPC_THR_HOVER says 0.5, tilt limit 30 deg: the
    Net-MPC in attitude mode takes it 2.2 m sideways and 1 m up to its slot and holds it there
    (the estimator's acceleration disturbance and the hover thrust refinement leave no offset),
    never tilting past the limit nor leaving the thrust limits."""
    ls = Lockstep(hover_thrust=0.55, params={"MPC_TILTMAX_AIR": 30.0})
    ls.fly_offboard(velocity(0.0, 0.0, 0.0))
    ls.sp = None
    peak = [0.0]

    def watch(t: float, ls: Lockstep) -> None:
        peak[0] = max(peak[0], math.acos(min(1.0, ls.ph.dyn.up[0, 2])))

    off, rows = fly(mission(), ls, 20.0, each=watch)
    err = np.array([np.linalg.norm(r["p"] - [2.0, 1.0, 11.0]) for r in rows])
    assert err[0] > 2.0
    assert err[-25:].max() < 0.05, err[-25:].max()  # the last 5 s
    assert math.degrees(peak[0]) <= 30.0 + 0.5  # (the attitude lag overshoots the setpoint by nothing)
    assert math.degrees(off.streamer.peak_tilt) <= 30.0 + 1e-9
    assert off.streamer.hover.value == pytest.approx(0.55, abs=0.02)
    assert off.streamer.attitude_sent > 0.9 * 20 * 20


def _t63(t: np.ndarray, v: np.ndarray, t_step: float, target: float) -> float:
    k = np.flatnonzero((t >= t_step) & (v >= 0.63 * target))
    return float(t[k[0]] - t_step)


def test_a_1_m_s_lateral_step_reaches_63_percent_in_half_the_velocity_loop_time() -> None:
    """The step PX4's velocity loop needs 0.5-0.9 s for (a 1 m/s lateral velocity setpoint; the
    thrust stub's loop: the first number) reaches 63 % in at most half that in attitude mode, the
    Net-MPC commanding the acceleration; the velocity-mode Net-MPC on the same reference is slower."""
    t_step = 4.0
    traj = {"type": "polygon", "vertices": [[0.0, 0.0, 10.0], [40.0, 0.0, 10.0]], "period": 80.0,
            "laps": 0.25, "blend": 0.0, "start_time": t_step}
    out = {}
    for mode in ("raw", "velocity", "attitude"):
        ls = Lockstep()
        ls.fly_offboard(velocity(0.0, 0.0, 0.0))
        ls.ph.place(0, np.array([0.0, 0.0, 10.0]), 0.0)
        ls.ph.dyn.integral[:] = ls.ph.dyn.integral * 0.0
        samples: list[tuple[float, float]] = []

        def rec(t: float, ls: Lockstep, samples: list = samples) -> None:
            samples.append((t, float(ls.ph.v[0, 0])))

        if mode == "raw":
            ls.run(t_step)
            ls.sp = velocity(0.0, 1.0, 0.0)
            for k in range(300):
                ls.run(0.01)
                rec(t_step + 0.01 * (k + 1), ls)
        else:
            d = copy.deepcopy(BASE)
            d["trajectory"] = traj
            d["link"] = {"setpoints": mode}
            ls.sp = None
            fly(parse_mission(d, "test"), ls, t_step + 3.0, each=rec)
        t, v = np.array(samples).T
        out[mode] = _t63(t, v, t_step, 1.0)
    print("63 % times (s):", out)
    assert 0.5 <= out["raw"] <= 0.9
    assert out["attitude"] <= 0.5 * out["raw"], out
    assert out["attitude"] < out["velocity"], out


def test_a_hold_in_attitude_mode_is_a_velocity_hold_and_so_is_an_expired_setpoint() -> None:
    """The control's holds (missed deadline, failed solve) are marked, and in attitude mode they
    reach PX4 as its zero-velocity setpoint, not as a zero acceleration (which keeps the velocity);
    an acceleration setpoint past its TTL ends the same way."""
    from commander.control import HOLD, Hold
    from commander.output import send_setpoint

    assert isinstance(HOLD, Hold) and HOLD == ((0.0, 0.0, 0.0), 0.0)
    ls = Lockstep()
    ls.fly_offboard(velocity(0.0, 0.0, 0.0))
    ls.sp = None
    off = Offboard(ls)
    m = mission()
    off.streamer.configure_attitude(m.attitude.limits())
    for sp, kind in ((((1.0, 0.0, 0.0), 0.1), "att"), (HOLD, "vel"), (((0.0, 0.0, 0.0), 0.0), "att")):
        send_setpoint(off, sp, 0.5, attitude=True)
        off.streamer._tick()
        assert ls.v.sp_kind == kind, (sp, ls.v.sp_kind)
    for _ in range(12):  # 0.6 s without a new setpoint: past the TTL
        ls.run(0.05)
        off.streamer._tick()
    assert ls.v.sp_kind == "vel" and off.streamer.expired == 1
    assert np.allclose(ls.v.sp_vel, 0.0)


def test_the_estimator_is_told_a_hold_brakes() -> None:
    """In attitude mode a hold is PX4's velocity loop braking: the estimator records that (the
    period's mean acceleration under its P gains), not the zero acceleration the hold's tuple
    says, which would read as a disturbance and be cancelled on the next ticks."""
    from commander.control import HOLD
    from commander.output import flown_input

    v = np.array([1.0, -0.5, 0.2])
    a, yr = flown_input(HOLD, v, 0.2, attitude=True)
    want = v * (np.exp(-np.array([1.8, 1.8, 4.0]) * 0.2) - 1.0) / 0.2
    assert np.allclose(a, want) and yr == 0.0 and np.all(a * v < 0)
    assert np.allclose(flown_input(HOLD, v, 0.2, attitude=False)[0], 0.0)  # velocity mode: it is 0
    assert np.allclose(flown_input(((0.5, 0.0, 0.0), 0.1), v, 0.2, attitude=True)[0], [0.5, 0.0, 0.0])
    assert np.allclose(flown_input(HOLD, None, 0.2, attitude=True)[0], 0.0)
