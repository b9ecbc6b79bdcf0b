"""commander.estimation against the stub's own physics: the prediction matrices reproduce
sim_stub's Response step by step, and the Kalman filter is offset-free (a velocity bias, a gain
deficit and an acceleration disturbance all end up in d), survives missing, stale and outlying
measurements, uses a measurement's age, and restarts a vehicle that rejoins."""

import dataclasses
import math

import numpy as np
import pytest

from commander.estimation import (
    AxisEstimator,
    EstimatorSpec,
    SwarmEstimator,
    delay_split,
    mean_velocity_matrices,
    response_matrices,
)
from commander.identify import AxisModel
from commander.mission import parse_mission
from sim_stub.config import PX4_XY, PX4_YAW, PX4_Z, Profile
from sim_stub.physics import Physics, Response

TS = 0.2
SUB = 20  # physics steps per control tick (the stub's 100 Hz)
DT = TS / SUB
PX4_COLS = (PX4_XY, PX4_XY, PX4_Z, PX4_YAW)  # east, north, up, yaw rate
SPEC = EstimatorSpec(enabled=True, measurement_std=0.05, disturbance_std=0.05)  # one fixed tuning


def stub_delay(delay: float, dt: float = DT) -> float:
    """The dead time sim_stub's Response realises for `delay`: each physics step applies the newest
    command at least `delay` older than the step's end, i.e. (ceil(delay / dt) - 1) dt for delay > 0."""
    return 0.0 if delay <= 0 else (math.ceil(delay / dt - 1e-6) - 1) * dt


def held_steps(k: int, n: int, seed: int, amp: float = 1.5, hold: int = 8) -> np.ndarray:
    """(k, n, 4) a random multi-step programme, levels held `hold` ticks (yaw rate at half amplitude)."""
    rng = np.random.default_rng(seed)
    levels = rng.uniform(-amp, amp, (k // hold + 1, n, 4))
    levels[..., 3] *= 0.5
    return np.repeat(levels, hold, axis=0)[:k]


def fly(profile: Profile, cmds: np.ndarray, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drive sim_stub's Physics with commands (k, n, 4) held a tick each, high above any ground.
    Returns (measured, true, fine): the twist as the stub's ODOMETRY reports it (truth + the
    profile's noise; yaw rate with att_noise / 0.05 s) and the truth at every tick, and the truth at
    every physics step (k * SUB, n, 4)."""
    k, n, _ = cmds.shape
    ph = Physics(np.tile([0.0, 0.0, 100.0], (n, 1)), np.zeros(n), profile, seed=seed)
    ph.frozen[:] = False
    ph.ground[:] = -1e9
    meas, true, fine = np.empty((k, n, 4)), np.empty((k, n, 4)), np.empty((k * SUB, n, 4))
    for i in range(k):
        ph.v_cmd[:] = cmds[i, :, :3]
        ph.wz_cmd[:] = cmds[i, :, 3]
        for j in range(SUB):
            ph.step(DT)
            fine[i * SUB + j, :, :3] = ph.v
            fine[i * SUB + j, :, 3] = ph.wz
        true[i] = fine[i * SUB + SUB - 1]
        meas[i, :, :3] = ph.v + ph.noise_v
        meas[i, :, 3] = ph.wz + ph.noise_a[:, 2] / 0.05
    return meas, true, fine


def estimate(est: SwarmEstimator, cmds: np.ndarray, meas: np.ndarray, age: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray]:
    """Run the estimator over a flight: (d, velocity) after every tick, (k, n, 4) each."""
    d, v = [], []
    for i in range(len(cmds)):
        est.update(cmds[i], meas[i], age, TS)
        d.append(est.d)
        v.append(est.velocity)
    return np.array(d), np.array(v)


NOISE = {"pos_noise": 0.02, "vel_noise": 0.05, "att_noise": 0.002}


# ------------------------------------------------------------------ the model's matrices
def step_response(m: AxisModel, t: np.ndarray) -> np.ndarray:
    t = np.maximum(t, 0.0)
    fast = m.gain * (1 - m.slow_share) * (1 - np.exp(-t / m.tau))
    slow = m.gain * m.slow_share * (1 - np.exp(-t / m.tau_slow)) if m.slow_share else 0.0
    return fast + slow


MODELS = {
    "order1": AxisModel(gain=0.874, tau=0.688, delay=0.109),  # step responses' y
    "order2": PX4_XY,  # delay 0.114, a fraction of a tick
    "order2_long_delay": AxisModel(gain=1.02, tau=0.17, slow_share=0.17, tau_slow=5.8, delay=0.33),
    "no_delay": AxisModel(gain=0.9, tau=0.3),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_matrices_reproduce_stub_response(name):
    """Step by step over 60 ticks of random commands. Exactly (1e-12) for the dead time the stub
    realises (stub_delay: 0.01 s less than asked, its 100 Hz quantisation); for the nominal dead time
    within the triangle bound of moving every command change by that 0.01 s:
    sum_i |du_i| (h(t - t_i - d_stub) - h(t - t_i - d)), h the unit step response."""
    m = MODELS[name]
    rng = np.random.default_rng(7)
    u = rng.uniform(-2.0, 2.0, 60)
    resp = Response(1, (m, m, m))
    out = np.empty(60)
    for k in range(60):
        for _ in range(SUB):
            v, _ = resp.step(np.array([[u[k], 0.0, 0.0]]), np.zeros(1), DT, np.ones(1, bool))
        out[k] = v[0, 0]
    d_stub = stub_delay(m.delay)
    t = TS * np.arange(1, 61)
    du = np.diff(np.concatenate([[0.0], u]))
    bound = np.abs(du) @ np.abs(step_response(m, t[None] - TS * np.arange(60)[:, None] - d_stub)
                                - step_response(m, t[None] - TS * np.arange(60)[:, None] - m.delay))
    for delay, tol in ((d_stub, np.full(60, 1e-12)), (m.delay, bound + 1e-12)):
        a, b, e, c = response_matrices(dataclasses.replace(m, delay=delay), TS)
        x = np.zeros(a.shape[0])
        pred = np.empty(60)
        for k in range(60):
            x = a @ x + b[:, 0] * u[k]
            pred[k] = (c @ x)[0]
        assert np.all(np.abs(pred - out) <= tol), (delay, np.abs(pred - out).max())
    if m.delay > 0:
        assert bound.max() > 1e-3  # the stub's quantisation is real, and the bound is not vacuous


def test_matrices_shapes_and_the_papers_model():
    a, b, e, c = response_matrices(AxisModel(), TS)
    assert (a, b, e, c) == (np.zeros((1, 1)), np.ones((1, 1)), np.ones((1, 1)), np.ones((1, 1)))
    assert delay_split(0.114, TS)[2] == 1 and delay_split(0.2, TS) == (1, 0.0, 1)
    a, b, e, c = response_matrices(MODELS["order2_long_delay"], TS)  # 2 poles + 2 commands in the line
    assert a.shape == (4, 4) and b.shape == e.shape == (4, 1) and c.shape == (1, 4)
    np.testing.assert_array_equal(b[:, 0], [0, 0, 1, 0])  # u_k enters the line, not the poles
    np.testing.assert_array_equal(a[3], [0, 0, 1, 0])  # the line shifts
    # steady state: v = gain u + d (velocity bias) or gain u + tau d (acceleration)
    for kind, dc in (("velocity_bias", 1.0), ("acceleration", 0.17)):
        a, b, e, c = response_matrices(MODELS["order2_long_delay"], TS, kind)
        x_ss = np.linalg.solve(np.eye(4) - a, b[:, 0] * 2.0 + e[:, 0] * 0.5)
        assert (c @ x_ss)[0] == pytest.approx(1.02 * 2.0 + dc * 0.5)
    with pytest.raises(ValueError, match="tau > 0"):
        response_matrices(AxisModel(), TS, "acceleration")


@pytest.mark.parametrize("name", ["order1", "order2_long_delay", "no_delay"])
def test_mean_velocity_matrices(name):
    """The period's mean velocity (position increment / ts) against the trapezoid of a fine (0.5 ms)
    Response run; the stub is asked for delay + dt so that it realises the delay exactly."""
    m = MODELS[name]
    fine = 400
    dt = TS / fine
    rng = np.random.default_rng(3)
    u = rng.uniform(-2.0, 2.0, 25)
    resp = Response(1, [dataclasses.replace(m, delay=m.delay + dt if m.delay else 0.0)] * 3)
    a, b, e, c = response_matrices(m, TS)
    cm, dm, em = mean_velocity_matrices(m, TS)
    x = np.zeros(a.shape[0])
    d = 0.0
    for k in range(25):
        vs = [(c @ x)[0]]
        for _ in range(fine):
            v, _ = resp.step(np.array([[u[k], 0.0, 0.0]]), np.zeros(1), dt, np.ones(1, bool))
            vs.append(v[0, 0])
        mean_true = np.trapezoid(vs, dx=dt) / TS
        mean = (cm @ x)[0] + dm[0, 0] * u[k] + em[0, 0] * d
        assert mean == pytest.approx(mean_true, abs=2e-4)
        x = a @ x + b[:, 0] * u[k]
        assert (c @ x)[0] == pytest.approx(vs[-1], abs=1e-9)


# ----------------------------------------------------------------- offset-free estimates
def test_velocity_bias_converges_to_the_wind():
    """The px4 profile's models exactly (up to the stub's 0.01 s) plus a constant wind: the stub adds
    0.05 wind to the velocity, which d must find while the commands keep stepping."""
    wind = np.array([6.0, -4.0, 2.0])
    cmds = held_steps(300, 6, seed=2)
    profile = Profile(name="wind", wind=tuple(wind), response=(PX4_XY, PX4_Z, PX4_YAW), **NOISE)
    meas, true, _ = fly(profile, cmds)
    est = SwarmEstimator([PX4_COLS] * 6, SPEC)
    assert len(est.groups) == 3  # xy, z and yaw: three filters for six vehicles
    d, v = estimate(est, cmds, meas)
    bias = np.append(0.05 * wind, 0.0)  # no wind on the yaw rate
    err = d - bias
    after5 = np.abs(err[25:]).max(axis=(0, 1))  # every tick after 5 s, every vehicle
    assert np.all(after5 < [0.14, 0.13, 0.09, 0.06]), after5
    late = err[50:].mean(axis=(0, 1))  # after 10 s the mean error is small beside the 0.1-0.3 m/s bias
    assert np.all(np.abs(late) < 0.015), late
    assert np.all(np.abs(err[-50:]).max(axis=(0, 1)) < 0.1)
    # the velocity estimate beats the raw measurement
    v_rms = np.sqrt(((v - true)[25:] ** 2).mean(axis=(0, 1)))
    m_rms = np.sqrt(((meas - true)[25:, :, :3] ** 2).mean(axis=(0, 1)))
    assert np.all(v_rms[:3] < 0.7 * m_rms), (v_rms, m_rms)
    # the stated standard deviations are honest (they cover the errors) and useful (small)
    d_rms = np.sqrt((err[50:] ** 2).mean(axis=(0, 1)))
    assert np.all(d_rms < est.d_std.mean(axis=0)) and np.all(est.d_std < 0.1), (d_rms, est.d_std)
    assert np.all(v_rms < est.velocity_std.mean(axis=0)) and np.all(est.velocity_std < 0.15)


def test_gain_deficit_converges_to_the_steady_state_deficit():
    """True gain 0.85, model 1.0, a constant command per axis: d -> (0.85 - 1) u."""
    true_m = AxisModel(gain=0.85, tau=0.45, delay=0.12)
    cmds = np.tile([1.0, -2.0, 0.5, 0.4], (150, 3, 1))
    meas, true, _ = fly(Profile(name="deficit", response=(true_m,) * 3, **NOISE), cmds)
    est = SwarmEstimator([(dataclasses.replace(true_m, gain=1.0),) * 4] * 3, SPEC)
    d, v = estimate(est, cmds, meas)
    deficit = -0.15 * cmds[0, 0]
    assert np.all(np.abs(d[25:] - deficit).max(axis=(0, 1)) < 0.05)  # from 5 s on
    assert np.all(np.abs(d[-25:].mean(axis=0) - deficit) < 0.015)
    # the model with d predicts the vehicle's velocity, not the command's
    assert np.all(np.abs(v[-25:].mean(axis=0) - 0.85 * cmds[0]) < 0.015)


def test_acceleration_disturbance_converges():
    """The stub's `realistic` first-order lag (tau 0.35 s, Euler at 100 Hz: an exact pole of
    tau_e = 0.345 s) with wind, which it adds as an acceleration 0.05 wind / tau; in the model of
    tau_e that is 0.05 wind / tau_e (the same steady velocity offset 0.05 wind)."""
    tau, yaw_tau = 0.35, 0.15
    tau_e, yaw_e = (-DT / math.log(1 - DT / t) for t in (tau, yaw_tau))
    wind = np.array([6.0, -4.0, 2.0])
    cmds = held_steps(300, 6, seed=3)
    meas, true, _ = fly(Profile(name="acc", tau=tau, yaw_tau=yaw_tau, wind=tuple(wind), **NOISE), cmds)
    cols = (AxisModel(tau=tau_e),) * 3 + (AxisModel(tau=yaw_e),)
    est = SwarmEstimator([cols] * 6, dataclasses.replace(SPEC, kind="acceleration"))
    d, v = estimate(est, cmds, meas)
    acc = np.append(0.05 * wind / tau_e, 0.0)
    err = d - acc
    assert np.all(np.abs(err[50:]).max(axis=(0, 1)) < [0.1, 0.1, 0.1, 0.12])  # after 10 s, m/s^2
    assert np.all(np.abs(err[50:].mean(axis=(0, 1))) < 0.02)
    # the same data through the velocity-bias filter: d is the steady velocity offset tau_e * acc
    d_v, _ = estimate(SwarmEstimator([cols] * 6, SPEC), cmds, meas)
    assert np.all(np.abs(d_v[50:, :, :3].mean(axis=(0, 1)) - 0.05 * wind) < 0.01)


# ------------------------------------------------------------------------ robustness
def converged_filter(model: AxisModel = PX4_XY, n: int = 4, bias: float = 0.3, ticks: int = 100
                     ) -> tuple[AxisEstimator, Response, np.ndarray]:
    """A filter that has learnt a velocity bias, on a noise-free Response plus that bias."""
    f = AxisEstimator(model, n, SPEC)
    resp = Response(n, (model, model, model))
    u = np.linspace(-1.0, 1.0, n)
    for _ in range(ticks):
        y = run_ticks(resp, u, 1)
        f.update(u, y + bias, 0.0, TS)
    return f, resp, u


def run_ticks(resp: Response, u: np.ndarray, ticks: int) -> np.ndarray:
    for _ in range(ticks * SUB):
        v, _ = resp.step(np.stack([u, 0 * u, 0 * u], axis=1), 0 * u, DT, np.ones(len(u), bool))
    return v[:, 0]


def test_missing_and_stale_measurements_only_predict():
    f, resp, u = converged_filter()
    assert np.allclose(f.d, 0.3, atol=0.03)
    a, b, e, _ = f.matrices()
    u2 = -u  # the command changes during the outage
    for y, age in ((np.nan, 0.0), (5.0, SPEC.max_age + 0.01), (5.0, np.nan)):
        x0, d0, std0 = f.x.copy(), f.d.copy(), f.d_std.copy()
        used = f.update(u2, np.full(4, y), age, TS)
        assert not used.any()
        np.testing.assert_allclose(f.x, x0 @ a.T + u2[:, None] * b[:, 0] + d0[:, None] * e[:, 0])
        np.testing.assert_array_equal(f.d, d0)
        assert np.all(f.d_std > std0)  # less sure without measurements
    # 2 s without measurements: the learnt bias keeps the prediction of the new velocity right
    for _ in range(10):
        f.update(u2, np.nan, 0.0, TS)
    truth = run_ticks(resp, u2, 13) + 0.3
    assert np.all(np.abs(f.velocity - truth) < 0.03)
    # a mix: one vehicle's measurement missing, the others used
    used = f.update(u2, np.array([np.nan, 1.0, 1.0, 1.0]), np.array([0.0, 0.0, 0.3, 0.05]), TS)
    np.testing.assert_array_equal(used, [False, True, False, True])


def test_gate_clips_an_outlier():
    """A position jump differentiated into one wild velocity sample moves the estimate by at most the
    gate's share; with the gate open it would move it metres per second."""
    out = {}
    for gate in (SPEC.gate, 1e9):
        f, resp, u = converged_filter()
        f.spec = dataclasses.replace(f.spec, gate=gate)
        y = run_ticks(resp, u, 1) + 0.3
        v0, d0 = f.velocity.copy(), f.d.copy()
        f.update(u, y + 25.0, 0.0, TS)  # a 5 m jump over 0.2 s
        out[gate] = (np.abs(f.velocity - v0).max(), np.abs(f.d - d0).max())
    assert out[SPEC.gate][0] < 0.25 and out[SPEC.gate][1] < 0.15
    assert out[1e9][0] > 3.0


def test_age_is_used():
    """Measurements 0.1 s old, noise-free: told their age, the filter's velocity is right within a few
    mm/s; taken as fresh it lags the transients."""
    m = AxisModel(gain=0.9, tau=0.3, delay=0.05)
    cmds = held_steps(200, 4, seed=5, hold=5)
    _, true, fine = fly(Profile(name="lag", response=(m, m, m)), cmds)
    late = fine[SUB - 1 - 10::SUB]  # the truth 10 physics steps (0.1 s) before each tick
    spec = dataclasses.replace(SPEC, measurement_std=0.01, velocity_std=0.05, disturbance_std=0.01)
    m_est = dataclasses.replace(m, delay=stub_delay(m.delay))
    errs = {}
    for age in (0.1, 0.0):
        est = SwarmEstimator([(m_est,) * 3 + (AxisModel(),)] * 4, spec)
        _, v = estimate(est, cmds, late, age)
        errs[age] = np.sqrt(((v - true)[20:, :, :3] ** 2).mean())
    assert errs[0.1] < 0.01 and errs[0.0] > 5 * errs[0.1], errs


def test_reset_restarts_one_vehicle():
    f, resp, u = converged_filter()
    x_others, d_others = f.x[[0, 1, 3]].copy(), f.d[[0, 1, 3]].copy()
    f.reset(2, velocity=-0.8)
    assert f.velocity[2] == pytest.approx(-0.8) and f.d[2] == 0.0
    np.testing.assert_allclose(f.x[2, f.poles:], -0.8 / PX4_XY.gain)  # the line holds the hovering command
    fresh = AxisEstimator(PX4_XY, 1, SPEC)
    fresh.reset(0, velocity=-0.8)
    np.testing.assert_array_equal(f.cov[2], fresh.cov[0])
    np.testing.assert_array_equal(f.x[[0, 1, 3]], x_others)
    np.testing.assert_array_equal(f.d[[0, 1, 3]], d_others)
    f.reset([0, 1], velocity=None)  # unknown velocity: a wide prior
    assert np.all(f.velocity_std[:2] > 0.9)
    # the swarm's reset touches only that vehicle's four columns
    est = SwarmEstimator([PX4_COLS] * 3, SPEC)
    for _ in range(20):
        est.update(np.ones((3, 4)), np.full((3, 4), 1.3), 0.0, TS)
    before = est.d.copy()
    est.reset(1, velocity=[0.5, 0.0, 0.1, 0.0])
    np.testing.assert_allclose(est.velocity[1], [0.5, 0.0, 0.1, 0.0], atol=1e-12)
    np.testing.assert_array_equal(est.d[1], 0.0)
    np.testing.assert_array_equal(est.d[[0, 2]], before[[0, 2]])


@pytest.mark.parametrize("model,keep,after,tol", [("order1", False, 25, 0.01), ("order2", False, 150, 0.03),
                                                   ("order2", True, 1, 0.03)])
def test_rejoin_reconverges(model, keep, after, tol):
    """A vehicle that rejoins is reset at its measured velocity and learns the bias again: an order-1
    model within 5 s; order 2 (PX4_XY, tau_slow 20 s) cannot tell d from its slow pole and takes about
    tau_slow, unless it keeps the d it had."""
    f, resp, u = converged_filter(model=MODELS[model], bias=0.3)
    y = run_ticks(resp, u, 1) + 0.3
    f.reset(1, velocity=y[1], keep_disturbance=keep)
    assert f.velocity[1] == pytest.approx(y[1])
    ds = []
    for _ in range(after):
        y = run_ticks(resp, u, 1) + 0.3
        f.update(u, y, 0.0, TS)
        ds.append(f.d[1])
    assert abs(f.d[1] - 0.3) < tol
    assert np.all(np.abs(np.array(ds) - 0.3) < 3 * f.d_std[1] + 0.02)  # the filter knew it was unsure


def test_for_mission_groups_by_model():
    base = {"name": "m", "vehicles": [1, 2, 3], "graph": {"topology": "ring", "leader": "all"},
            "formation": {"type": "static", "slots": [[0, 0, 0], [2, 0, 0], [4, 0, 0]]},
            "trajectory": {"type": "hover", "point": [0, 0, 10]}}
    xy = {"order": 1, "gain": 0.9, "tau": 0.5, "delay": 0.1}
    z3 = {"order": 1, "gain": 0.8, "tau": 0.26, "delay": 0.06}
    m = parse_mission({**base, "vehicle_response": {"xy": xy, "vehicles": {3: {"z": z3}}}})
    est = SwarmEstimator.for_mission(m)
    # (the yaw-rate column is a group of its own: it may have its own noise numbers)
    models = {(g.model, bool(g.column[0] == 3)): sorted(zip(g.vehicle.tolist(), g.column.tolist()))
              for g in est.groups}
    assert models[AxisModel(gain=0.9, tau=0.5, delay=0.1), False] == [
        (0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    assert models[AxisModel(gain=0.8, tau=0.26, delay=0.06), False] == [(2, 2)]
    assert models[AxisModel(), False] == [(0, 2), (1, 2)]
    assert models[AxisModel(), True] == [(0, 3), (1, 3), (2, 3)]
    assert est.spec.enabled and est.velocity.shape == est.d.shape == (3, 4)
    paper = SwarmEstimator.for_mission(parse_mission(base))
    assert [g.model for g in paper.groups] == [AxisModel(), AxisModel()]


def test_the_yaw_rate_has_its_own_noise_numbers():
    """estimator.yaw_measurement_std / yaw_disturbance_std set the yaw-rate column's filter only
    (the realistic response file's translation numbers made its heading wander 0.1-0.15 rad)."""
    spec = EstimatorSpec(enabled=True, measurement_std=0.03, disturbance_std=0.15,
                         yaw_measurement_std=0.1, yaw_disturbance_std=0.2)
    est = SwarmEstimator([[AxisModel()] * 4] * 2, spec)
    by_yaw = {bool(g.column[0] == 3): g.filter.spec for g in est.groups}
    assert (by_yaw[False].measurement_std, by_yaw[False].d_std) == (0.03, 0.15)
    assert (by_yaw[True].measurement_std, by_yaw[True].d_std) == (0.1, 0.2)
    same = EstimatorSpec(measurement_std=0.03).for_yaw()
    assert same.measurement_std == 0.03 and same.d_std == EstimatorSpec().d_std


def test_the_up_column_has_its_own_noise_numbers_and_none_shares_the_translation_filter():
    """estimator.z_measurement_std / z_disturbance_std set the up column's filter only; without them
    the up column shares the horizontal columns' filter (no option, the same filters)."""
    spec = EstimatorSpec(enabled=True, measurement_std=0.03, disturbance_std=0.15, z_disturbance_std=0.5)
    est = SwarmEstimator([[AxisModel()] * 4] * 2, spec)
    by_col = {int(c): g.filter.spec for g in est.groups for c in g.column}
    assert (by_col[0].d_std, by_col[1].d_std, by_col[2].d_std, by_col[3].d_std) == (0.15, 0.15, 0.5, 0.15)
    assert by_col[2].measurement_std == 0.03
    assert len(est.groups) == 3
    plain = SwarmEstimator([[AxisModel()] * 4] * 2, EstimatorSpec(enabled=True, disturbance_std=0.15))
    assert len(plain.groups) == 2 and sorted(plain.groups[0].column) == [0, 0, 1, 1, 2, 2]
    assert EstimatorSpec(measurement_std=0.03).for_z() == EstimatorSpec(measurement_std=0.03)
