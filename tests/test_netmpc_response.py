"""Response-aware Net-MPC prediction (commander/netmpc/response.py): the actual twist through the
vehicles' velocity response, condensed onto the commands; closed loop on the stub's px4 physics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from commander import dq
from commander.estimation import EstimatorSpec, SwarmEstimator, mean_velocity_matrices, response_matrices
from commander.identify import AxisModel
from commander.netmpc import MpcConfig, NetMpc
from commander.netmpc.bench_tick import ground_start, scenario, static_reference
from commander.netmpc.condensed import CondensedBackend
from commander.netmpc.model import VehicleModel
from commander.netmpc.problem import layout_for
from commander.netmpc.response import SwarmResponse, TickResponse, axis_prediction, estimator_state
from commander.netmpc.safety import SeparationFilter
from sim_stub.config import PROFILES, PX4_XY, PX4_YAW, PX4_Z
from sim_stub.physics import Physics

PX4 = (PX4_XY, PX4_XY, PX4_Z, PX4_YAW)


def _free_cfg(**kw) -> MpcConfig:
    """No state constraints: the plan is then the linearised prediction alone."""
    return MpcConfig(horizon=15, ts=0.2, d_min=None, d_max=None, z_min=None, geofence=None, **kw)


@pytest.mark.parametrize("model", [PX4_XY, PX4_Z, PX4_YAW, AxisModel(gain=0.9, tau=0.3, delay=0.45)])
def test_axis_prediction_is_the_simulated_mean_velocity(model: AxisModel) -> None:
    ts, H = 0.2, 12
    a, b, e, _ = response_matrices(model, ts)
    cm, dm, em = mean_velocity_matrices(model, ts)
    p = axis_prediction(model, ts, H, "velocity_bias")
    rng = np.random.default_rng(3)
    x0, u, d = rng.normal(size=a.shape[0]), rng.normal(size=H), 0.3
    x, want = x0.copy(), []
    for k in range(H):
        want.append(float(cm[0] @ x + dm[0, 0] * u[k] + em[0, 0] * d))
        x = a @ x + b[:, 0] * u[k] + e[:, 0] * d
    g = np.array([[p.g[k - j] if k >= j else 0.0 for j in range(H)] for k in range(H)])
    np.testing.assert_allclose(g @ u + p.o @ x0 + p.gamma * d, want, rtol=0, atol=1e-12)


def test_swarm_response_maps_and_steady_state() -> None:
    n, H = 3, 10
    resp = SwarmResponse([PX4] * 2 + [(AxisModel(),) * 4], 0.2, H, [2, 3, 4, 5])
    assert len(resp.maps) == 2 and len(resp.groups(np.arange(3))) == 2
    assert len(resp.groups(np.array([0, 1]))) == 1
    u = np.zeros((n, 6))
    u[:, 2:] = [0.2, 1.0, -0.5, 0.3]
    x = resp.rest(u)
    # held commands from their steady state: the mean twist is gain * u, and stays
    for _ in range(3):
        mt = resp.mean_twist(x, u, np.zeros((n, 4)))
        np.testing.assert_allclose(mt[0, 2:], np.array([PX4_YAW.gain, PX4_XY.gain, PX4_XY.gain, PX4_Z.gain])
                                   * u[0, 2:], atol=1e-9)
        x = resp.step(x, u, np.zeros((n, 4)))
    tr = resp.tick(np.arange(n), x, np.zeros((n, 4)))
    ua = tr.actual(np.repeat(u[:, None], H, axis=1))
    np.testing.assert_allclose(ua[0, :, 3], PX4_XY.gain * 1.0, atol=1e-9)
    np.testing.assert_allclose(ua[2, :, 2:], np.repeat(u[2:, None, 2:], H, axis=1)[0], atol=1e-6)


def _identity_response(n: int, cfg: MpcConfig) -> TickResponse:
    mf, H = 4, cfg.horizon
    return TickResponse([(slice(None), np.eye(H * mf))], np.zeros((n, H, 6)), np.arange(2, 6))


def test_identity_response_is_bit_identical_in_the_condensed_backend() -> None:
    """G = I, f = 0 through the response path (condense.c's finish_row_response, the actual-twist
    linearisation) gives exactly today's QP: the response only adds terms."""
    n = 6
    cfg = MpcConfig()
    adj, targets = scenario(n)
    model = VehicleModel(cfg.ts)
    a, b = (CondensedBackend(cfg, layout_for(adj, np.ones(n)), model, fallback=False) for _ in range(2))
    xr, ur = static_reference(targets, cfg.horizon)
    x = ground_start(targets)
    xbar = np.repeat(x[:, None], cfg.horizon + 1, axis=1)
    ubar = np.zeros((n, cfg.horizon, 6))
    for _ in range(4):
        sa = a.solve(x, xr, ur, xbar, ubar)
        sb = b.solve(x, xr, ur, xbar, ubar, response=_identity_response(n, cfg))
        assert sa["ok"] and sb["ok"]
        assert np.array_equal(sa["u"], sb["u"]) and sa["cost"] == sb["cost"]
        x, xbar = sa["x"][:, 1], np.concatenate([sa["x"][:, 1:], sa["x"][:, -1:]], axis=1)
        ubar = np.concatenate([sa["u"][:, 1:], sa["u"][:, -1:]], axis=1)


def assert_kinematic_models_match(cfg: MpcConfig, ticks: int, n: int = 6) -> None:
    """A climb of ``ticks`` from the ground commands the same with AxisModel() on every axis as
    without a response (the paper's kinematics both), and moves (inputs above 0.1)."""
    adj, targets = scenario(n)
    xr, ur = static_reference(targets, cfg.horizon)
    runs = []
    for resp in (None, [(AxisModel(),) * 4] * n):
        mpc, x, us = NetMpc(cfg, adj, np.ones(n), response=resp), ground_start(targets), []
        for k in range(ticks):
            r = mpc.tick(x, xr, ur, 0.2 * k)
            assert r.ok, r.status
            us.append(r.u)
            x = dq.step(x, r.u, cfg.ts)
        runs.append(np.array(us))
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-6)
    assert np.abs(runs[0]).max() > 0.1


def test_kinematic_models_match_no_response() -> None:
    """identify's AxisModel() is the paper's kinematics: same commands as without a response."""
    assert_kinematic_models_match(MpcConfig(), 5)


def _plan_error(numpy_path: bool = False, ticks: int = 4) -> tuple[list[float], np.ndarray]:
    """The plan's positions against the DQ steps of its own actual twist, per tick, on a plant
    that answers exactly through the model (no constraints: only the linearisation differs)."""
    n = 6
    cfg = _free_cfg()
    adj, targets = scenario(n)
    xr, ur = static_reference(targets, cfg.horizon)
    mpc = NetMpc(cfg, adj, np.ones(n), response=[PX4] * n)
    if numpy_path:
        mpc._problems[((*range(n),), (1.0,) * n, ())] = p = CondensedBackend(
            cfg, layout_for(adj, np.ones(n)), mpc.model, fallback=False)
        p._c = None
    rng = np.random.default_rng(0)
    xs = mpc.response.state_array(mpc.response.rest() + 0.2 * rng.normal(size=(n, 4, mpc.response.width)))
    d = 0.1 * rng.normal(size=(n, 4))
    x, errs, us = ground_start(targets), [], []
    for k in range(ticks):
        r = mpc.tick(x, xr, ur, 0.2 * k, response_state=xs, disturbance=d)
        assert r.ok, r.status
        us.append(r.u)
        plan = mpc.plan()
        ua = mpc.response.tick(np.arange(n), xs, d).actual(mpc._pu)
        xx, e = plan[:, 0], 0.0
        for j in range(cfg.horizon):
            xx = dq.step(xx, ua[:, j], cfg.ts)
            e = max(e, float(np.abs(dq.translation(xx) - dq.translation(plan[:, j + 1])).max()))
        errs.append(e)
        x = dq.step(x, mpc.response.mean_twist(xs, r.u, d), cfg.ts)
        xs = mpc.response.step(xs, r.u, d)
    return errs, np.array(us)


def test_plan_follows_the_actual_twist_and_numpy_matches_c() -> None:
    errs, u_c = _plan_error()
    # real-time iterations: the plan's linearisation error (0.26 m on the first tick, from a hold
    # far from the plan) shrinks tick by tick to millimetres (what is left: the yaw disturbance's turn)
    assert errs[-1] < 5e-3 and errs[-1] < 0.05 * errs[0]
    errs_np, u_np = _plan_error(numpy_path=True)
    np.testing.assert_allclose(u_np, u_c, atol=1e-8)


def condensed_fixed_point(cfg: MpcConfig, adj: np.ndarray, pin: np.ndarray, x0: np.ndarray, xr: np.ndarray,
                          ur: np.ndarray, tick: TickResponse | None, iters: int = 40) -> dict:
    """The condensed backend's QP re-linearised at its own solution until it stops moving (an SQP
    on one tick): the NLP's solution, which one real-time iteration only approaches."""
    n, H = len(x0), cfg.horizon
    cond = CondensedBackend(cfg, layout_for(adj, pin), VehicleModel(cfg.ts), fallback=False)
    pairs = np.stack(np.triu_indices(n, 1), axis=1)
    xbar, ubar = np.repeat(x0[:, None], H + 1, axis=1), np.zeros((n, H, 6))
    for _ in range(iters):
        sol = cond.solve(x0, xr, ur, xbar, ubar, pairs, response=tick)
        assert sol["ok"], sol["status"]
        moved = np.abs(sol["u"] - ubar).max()
        xbar, ubar = dq.normalize(sol["x"]), sol["u"]
        if moved < 1e-10:
            return sol
    raise AssertionError(f"no fixed point after {iters} iterations (last step {moved:.1e})")


@pytest.mark.parametrize("over", [dict(qp_solver="hpipm"), dict(backend="ipopt"), dict(mode="distributed")])
def test_other_backends_accept_a_response_and_agree(over: dict) -> None:
    """Every backend predicts through the response: on one tick (poses, references, response state,
    disturbance) each plans the condensed backend's first input: the sparse QP from the same
    linearisation point, ipopt at the NLP's solution (the condensed QP iterated to its fixed point),
    the distributed local QPs swept to their fixed point (the central QP's solution; without
    separation rows, which each local problem holds against its neighbours' last plans: a Jacobi
    fixed point, not the joint optimum, where one binds)."""
    n = 6
    adj, targets = scenario(n)
    pin = np.ones(n)
    base = dict(d_min=None, sweeps=80) if "mode" in over else dict(d_min=1.0)
    cfg = MpcConfig(z_min=0.0, **over, **base)
    rng = np.random.default_rng(4)
    x0 = dq.from_position_yaw(targets + rng.normal(scale=0.6, size=(n, 3)), rng.normal(scale=0.1, size=n))
    xr, ur = static_reference(targets, cfg.horizon)
    mpc = NetMpc(cfg, adj, pin, response=[PX4] * n)
    xs = mpc.response.state_array(mpc.response.rest() + 0.2 * rng.normal(size=(n, 4, mpc.response.width)))
    d = 0.05 * rng.normal(size=(n, 4))
    r = mpc.tick(x0, xr, ur, response_state=xs, disturbance=d)
    assert r.ok, r.status
    plan = mpc._pu[:, 0]  # (the first input before the separation filter)
    central = MpcConfig(z_min=0.0, d_min=base["d_min"])
    if "backend" in over:
        want = condensed_fixed_point(central, adj, pin, x0, xr, ur,
                                     mpc.response.tick(np.arange(n), xs, d, ur))["u"][:, 0]
    else:
        cond = NetMpc(central, adj, pin, response=[PX4] * n)
        assert cond.tick(x0, xr, ur, response_state=xs, disturbance=d).ok
        want = cond._pu[:, 0]
    assert np.abs(want).max() > 0.5
    np.testing.assert_allclose(plan, want, rtol=0, atol=1e-5)


def test_bad_response_inputs_fail_the_tick() -> None:
    n = 6
    cfg = MpcConfig()
    adj, targets = scenario(n)
    xr, ur = static_reference(targets, cfg.horizon)
    mpc = NetMpc(cfg, adj, np.ones(n), response=[PX4] * n)
    x = ground_start(targets)
    r = mpc.tick(x, xr, ur, response_state=np.zeros((n, 4, 1)))
    assert not r.ok and "bad response_state" in r.status
    r = mpc.tick(x, xr, ur, response_state=mpc.response.rest(), disturbance=np.zeros(3))
    assert not r.ok and "bad disturbance" in r.status
    states = [[np.zeros(k) for k in row] for row in mpc.response.nx]  # per vehicle 4 vectors
    assert mpc.tick(x, xr, ur, response_state=states).ok
    assert mpc.prepare(xr, ur)  # (the RTI split with a response: the next tick's state enters its feedback)


def test_rti_feedback_takes_the_measured_response_state():
    """Prepared around the response state predicted from the commands sent, a tick that measures
    another one answers as a whole tick from it does, to first order: the change of the free
    response goes through the prepared stages, as the pose's does."""
    n = 6
    cfg = _free_cfg()
    adj, targets = scenario(n)
    xr, ur = static_reference(targets, cfg.horizon)
    start = dq.from_position_yaw(targets + np.array([1.5, -1.0, 0.5]), np.zeros(n))

    def after_one_tick() -> NetMpc:
        mpc = NetMpc(cfg, adj, np.ones(n), response=[PX4] * n)
        assert mpc.tick(start, xr, ur, response_state=mpc.response.rest()).ok
        return mpc

    prepared, whole = after_one_tick(), after_one_tick()
    assert prepared.prepare(xr, ur)
    pose = prepared.plan()[:, 1]  # the pose prepared around (measured as predicted)
    predicted, d = prepared._resp_x.copy(), np.zeros((n, 4))
    measured = predicted.copy()
    measured[:, :2, 0] += 0.15  # the horizontal answer 0.15 m/s ahead of the prediction
    fed = prepared.tick_prepared(pose, response_state=measured, disturbance=d)
    full = whole.tick(pose, xr, ur, response_state=measured, disturbance=d)
    assert fed.prepared and not full.prepared and fed.ok and full.ok
    ignoring = after_one_tick()  # prepared the same, fed the state it predicted: the change left out
    assert ignoring.prepare(xr, ur)
    blind = ignoring.tick_prepared(pose, response_state=predicted, disturbance=d)
    # what is left is the RTI's own linearisation error (stages taken at the prepared twist, on
    # the second tick of a 2 m transient: 14 % here, linear in the change like the part fed back)
    off, left_out = np.abs(fed.u - full.u).max(), np.abs(blind.u - full.u).max()
    assert left_out > 0.05 and off < 0.2 * left_out, (off, left_out)


# ------------------------------------------------------------------ closed loop on the stub's physics
def _airborne(spawn: np.ndarray, profile: object = "px4", seed: int = 0, **over: object) -> Physics:
    """The stub's physics of vehicles in the air at ``spawn`` (n, 3), noise off unless ``over``
    sets it (a profile name or a Profile, fields replaced by ``over``)."""
    base = PROFILES[profile] if isinstance(profile, str) else profile
    quiet = {"pos_noise": 0.0, "vel_noise": 0.0, "att_noise": 0.0} if isinstance(profile, str) else {}
    ph = Physics(np.asarray(spawn, float), np.zeros(len(spawn)), dataclasses.replace(base, **(quiet | over)),
                 seed=seed)
    ph.frozen[:], ph.ground[:] = False, 0.0
    return ph


def _fly_period(ph: Physics, u: np.ndarray, ts: float, dt: float = 0.01) -> None:
    """The commands u (n, 6) held over one control period, at the stub's physics step."""
    ph.v_cmd[:], ph.wz_cmd[:] = u[:, 3:], u[:, 2]
    for _ in range(round(ts / dt)):
        ph.step(dt)


def _fly(response: bool, wind: tuple[float, float, float] = (0.0, 0.0, 0.0), use_d: bool = True,
         ticks: int = 150) -> tuple[np.ndarray, np.ndarray]:
    """A triangle flown on the px4 profile's physics (no noise), the estimator fed the true
    velocity: (max position error per tick, the estimator's final d)."""
    n = 3
    ang = 2 * np.pi * np.arange(n) / n
    targets = np.stack([4 * np.cos(ang), 4 * np.sin(ang), np.full(n, 8.0)], axis=1)
    cfg = MpcConfig(horizon=15, ts=0.2, d_min=1.0, d_max=None)
    models = [PX4] * n
    mpc = NetMpc(cfg, np.ones((n, n)) - np.eye(n), np.ones(n), response=models if response else None)
    est = SwarmEstimator(models, EstimatorSpec(enabled=True), cfg.ts)
    ph = _airborne(targets + np.array([6.0, -3.0, -3.0]), wind=wind)
    xr, ur = static_reference(targets, cfg.horizon)
    u, errs = np.zeros((n, 6)), []
    for k in range(ticks):
        if k:
            est.update(u[:, [3, 4, 5, 2]], np.concatenate([ph.v, ph.wz[:, None]], axis=1), 0.0, cfg.ts)
        xs, d = estimator_state(est)
        r = mpc.tick(ph.x, xr, ur, k * cfg.ts, response_state=xs, disturbance=d if use_d else None)
        assert r.ok, r.status
        u = r.u
        _fly_period(ph, u, cfg.ts)
        errs.append(float(np.linalg.norm(ph.pos - targets, axis=1).max()))
    return np.array(errs), est.d


def test_closed_loop_px4_response_converges_closer() -> None:
    kin, _ = _fly(False)
    resp, _ = _fly(True)
    last = slice(-50, None)  # the last 10 s
    assert resp[last].mean() < 0.5 * kin[last].mean()
    assert resp[last].max() < 0.01


def test_closed_loop_disturbance_removes_the_wind_offset() -> None:
    wind = (6.0, -4.0, 0.0)  # the stub adds 0.05 wind to the velocity: a 0.36 m/s drift
    kin, _ = _fly(False, wind)
    no_d, _ = _fly(True, wind, use_d=False)
    with_d, d = _fly(True, wind)
    last = slice(-50, None)
    assert kin[last].mean() > 0.05 and no_d[last].mean() > 0.05  # an offset without d ...
    assert with_d[last].max() < 0.2 * min(kin[last].mean(), no_d[last].mean())  # ... removed with it
    np.testing.assert_allclose(d[:, :2], np.tile(0.05 * np.array(wind[:2]), (3, 1)), atol=0.03)


def test_dropout_and_mixed_models() -> None:
    """A vehicle without a pose leaves the problem (its rows of the response with it); vehicles
    with different models get their own G."""
    n = 6
    cfg = MpcConfig()
    adj, targets = scenario(n)
    xr, ur = static_reference(targets, cfg.horizon)
    models = [PX4] * 3 + [(AxisModel(gain=0.9, tau=0.3, delay=0.25),) * 4] * 3
    mpc = NetMpc(cfg, adj, np.ones(n), response=models)
    assert len(mpc.response.maps) == 2
    x = ground_start(targets)
    xs = mpc.response.rest()
    for k in range(4):
        poses = x.copy()
        if k >= 2:
            poses[4] = np.nan
        r = mpc.tick(poses, xr, ur, 0.2 * k, response_state=xs)
        assert r.ok, r.status
        assert r.active.sum() == (5 if k >= 2 else 6) and not (k >= 2 and r.u[4].any())
        x = dq.step(x, mpc.response.mean_twist(xs, r.u, np.zeros((n, 4))), cfg.ts)
        xs = mpc.response.step(xs, r.u, np.zeros((n, 4)))
    assert np.abs(r.u[:, 3:]).max() > 0.1


# ------------------------------------------------------------------ the input target
def test_input_target_flies_the_reference_twist() -> None:
    """G target + f follows the reference twist (past the dead time) where G u_ref + f lags it;
    the components outside the response (roll and pitch rates) stay the reference's."""
    n, H = 2, 15
    resp = SwarmResponse([PX4] * n, 0.2, H, free=range(6))
    u_ref = np.zeros((n, H, 6))
    u_ref[..., 3] = np.minimum(0.2 * np.arange(H), 1.0)  # a ramp to 1 m/s east ...
    u_ref[1, :, 4] = 0.5  # ... and, for the second vehicle, 0.5 m/s north held
    u_ref[..., 0] = 0.1
    x, d = resp.rest(), np.zeros((n, 4))
    d[1, 1] = 0.2  # a bias the target must cancel
    tick = resp.tick(np.arange(n), x, d, u_ref)
    target = tick.target
    assert target.shape == u_ref.shape and np.array_equal(target[..., :2], u_ref[..., :2])
    follows = np.abs(tick.actual(target) - u_ref)[:, 2:H - 3, 3:5].max()
    lags = np.abs(tick.actual(u_ref) - u_ref)[:, 2:H - 3, 3:5].max()
    assert follows < 0.05 and lags > 0.3, (follows, lags)
    assert resp.tick(np.arange(n), x, d).target is None
    # from the reference's own states, not the vehicle's: a vehicle still moving gets the same target
    moving = resp.tick(np.arange(n), resp.rest(np.full((n, 6), 2.0)), d, u_ref)
    np.testing.assert_array_equal(moving.target, target)


def _track_moving(response: bool, ticks: int = 120) -> np.ndarray:
    """Three vehicles in a line, the leader alone pinned (the followers see only their chain
    neighbours), their reference moving east at 1 m/s then turning north at t = 10 s (2 s
    blend), flown on the px4 physics with its own response model: the max error per tick."""
    n, H, ts, dt = 3, 15, 0.2, 0.01
    slots = np.array([[0.0, 0.0, 8.0], [-2.0, 0.0, 8.0], [-4.0, 0.0, 8.0]])
    cfg = MpcConfig(horizon=H, ts=ts, d_min=1.0, d_max=None)
    adj = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], float)
    models = [PX4] * n
    mpc = NetMpc(cfg, adj, np.array([1.0, 0.0, 0.0]), response=models if response else None)
    est = SwarmEstimator(models, EstimatorSpec(enabled=True), ts)
    ph = _airborne(slots)

    def velocity(t: np.ndarray) -> np.ndarray:
        turn = np.clip((t - 10.0) / 2.0, 0.0, 1.0)
        ramp = np.clip(t / 2.0, 0.0, 1.0)
        return np.stack([ramp * (1.0 - turn), ramp * turn, 0.0 * t], axis=-1)

    fine = np.arange(0.0, (ticks + H + 1) * ts, dt)
    path = np.cumsum(velocity(fine), axis=0) * dt  # the leader's reference displacement
    u, errs = np.zeros((n, 6)), []
    for k in range(ticks):
        t = k * ts + ts * np.arange(H + 1)
        p = path[np.round(t / dt).astype(int)]
        xr = dq.from_position_yaw((slots[:, None] + p[None]).reshape(-1, 3), np.zeros(n * (H + 1)))
        ur = np.zeros((n, H, 6))
        ur[..., 3:] = velocity(t[:H])[None]
        if k:
            est.update(u[:, [3, 4, 5, 2]], np.concatenate([ph.v, ph.wz[:, None]], axis=1), 0.0, ts)
        xs, d = estimator_state(est)
        r = mpc.tick(ph.x, xr.reshape(n, H + 1, 8), ur, k * ts, response_state=xs, disturbance=d)
        assert r.ok, r.status
        u = r.u
        _fly_period(ph, u, ts, dt)
        errs.append(float(np.linalg.norm(ph.pos - (slots + path[round((k + 1) * ts / dt)]), axis=1).max()))
    return np.array(errs)


def test_followers_keep_formation_through_a_turn_with_the_response() -> None:
    """The response's input target leads the followers' commands through the lag: a kinematic
    prediction (commands = twist) leaves the chain behind on the move and in the turn."""
    kin, resp = _track_moving(False), _track_moving(True)
    moving = slice(15, None)  # after the first 3 s
    assert resp[moving].max() < 0.08, resp[moving].max()  # (0.05 m; kinematic 0.76 m)
    assert resp[moving].max() < 0.1 * kin[moving].max(), (resp[moving].max(), kin[moving].max())
    assert resp[-10:].max() < 0.005  # 10 s after the turn


# ------------------------------------------------------------------ tilt in the measured poses
def test_roll_and_pitch_of_the_measured_pose_are_ignored() -> None:
    """With roll and pitch rates bounded to 0 (a multirotor) the tick from a tilted pose is the
    tick from its level pose: the tilt is the autopilot's, made to accelerate."""
    n = 6
    cfg = MpcConfig()
    adj, targets = scenario(n)
    xr, ur = static_reference(targets, cfg.horizon)
    x = ground_start(targets)
    tilt = dq.from_pose(np.zeros((n, 3)), np.tile([np.cos(0.2), np.sin(0.2), 0.0, 0.0], (n, 1)))
    # rolled 23 deg in the body frame: same position and heading
    np.testing.assert_allclose(dq.translation(dq.mul(x, tilt)), dq.translation(x), atol=1e-12)
    np.testing.assert_allclose(dq.yaw(dq.mul(x, tilt)), dq.yaw(x), atol=1e-12)
    seen, level = NetMpc(cfg, adj, np.ones(n)), NetMpc(cfg, adj, np.ones(n))
    for k in range(5):  # (the plan carries the pose into the next linearisation)
        a, b = seen.tick(dq.mul(x, tilt), xr, ur, 0.2 * k), level.tick(x, xr, ur, 0.2 * k)
        assert a.ok and b.ok
        np.testing.assert_allclose(a.u, b.u, atol=1e-9)
        x = dq.step(x, b.u, cfg.ts)


def _scramble(seed: int, ticks: int = 60) -> float:
    """Six vehicles from a 3 m take-off grid to the hexagon on the px4 physics, the commander
    measuring the full attitude (tilted by the acceleration, as PX4's ATTITUDE is), response-aware
    with the RTI split: the largest slot error after ``ticks``."""
    n, ts, dt = 6, 0.2, 0.01
    ang = np.pi / 3 * np.arange(n)
    targets = np.stack([2 * np.cos(ang), 2 * np.sin(ang), np.full(n, 10.0)], axis=1)
    cfg = MpcConfig(horizon=15, ts=ts, d_min=1.0, d_max=50.0, z_min=0.0)
    mpc = NetMpc(cfg, np.ones((n, n)) - np.eye(n), np.ones(n), response=[PX4] * n)
    est = SwarmEstimator([PX4] * n, EstimatorSpec(enabled=True), ts)
    rng = np.random.default_rng(seed)
    ph = _airborne(np.array([[3.0 * (i % 3), 3.0 * (i // 3), 2.5] for i in rng.permutation(n)]), seed=seed)
    xr, ur = static_reference(targets, cfg.horizon)
    u = np.zeros((n, 6))
    for k in range(ticks):
        est.update(u[:, [3, 4, 5, 2]], np.concatenate([ph.v, ph.wz[:, None]], axis=1), 0.0, ts)
        xs, d = estimator_state(est)
        r = mpc.tick_prepared(ph.truth(), k * ts, None, xs, d) if k else \
            mpc.tick(ph.truth(), xr, ur, 0.0, response_state=xs, disturbance=d)
        assert r.ok, r.status
        mpc.prepare(xr, ur)
        u = r.u
        _fly_period(ph, u, ts, dt)
    return float(np.linalg.norm(ph.pos - targets, axis=1).max())


@pytest.mark.parametrize("seed", [0, 3])
def test_a_tilting_scramble_converges(seed: int) -> None:
    """Kept in the pose, the tilt of these two take-off orders sent yaw spinning and the swarm
    apart (17 m after 12 s); level, both settle."""
    assert _scramble(seed) < 0.1


# ------------------------------------------------------------------ the separation filter's look-ahead
def _head_on(preview: bool, speed: float = 3.0, profile: str = "px4", models: tuple = PX4) -> float:
    """Two vehicles commanded straight at each other at ``speed`` every tick, through the
    separation filter alone, on the ``profile``'s physics (no wind, no noise), the filter
    predicting ``models``: the closest they come."""
    n, ts, H, dt = 2, 0.2, 15, 0.01
    resp = SwarmResponse([models] * n, ts, H, free=[2, 3, 4, 5])
    est = SwarmEstimator([models] * n, EstimatorSpec(enabled=True), ts)
    filt = SeparationFilter(n, 1.0, np.array([5.0, 5.0, 3.0]), 2.5, 5.0, ts)
    ph = _airborne(np.array([[-10.0, 0.0, 5.0], [10.0, 0.0, 5.0]]), profile, wind=(0.0, 0.0, 0.0),
                   wind_gust=0.0)
    want = np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]])
    v, closest = np.zeros((n, 3)), np.inf
    for _ in range(50):
        sent = np.concatenate([v, np.zeros((n, 1))], axis=1)
        est.update(sent, np.concatenate([ph.v, ph.wz[:, None]], axis=1), 0.0, ts)
        xs, d = estimator_state(est)
        ahead = resp.preview(np.arange(n), resp.tick(np.arange(n), xs, d)) if preview else None
        v = filt(ph.pos.copy(), want, None, None, ahead)
        ph.v_cmd[:] = v
        for _ in range(round(ts / dt)):
            ph.step(dt)
            closest = min(closest, float(np.linalg.norm(ph.pos[0] - ph.pos[1])))
    return closest


def test_separation_filter_looks_past_the_response_lag() -> None:
    """A command barely moves a PX4 vehicle within its tick (dead time, lag): the filter's rows
    on the next tick's straight displacement let two vehicles closing at 6 m/s meet; over the
    response's look-ahead they stop at d_min."""
    assert _head_on(False) < 0.5  # (1 cm)
    assert _head_on(True) > 0.99  # (1.000 m; 0.977 m with one row after the K ticks alone)


def test_separation_filter_brakes_within_the_acceleration_limit() -> None:
    """The realistic profile limits accelerations to 4 m/s^2, which the linear response leaves
    out: from 5 m/s each, a filter that counts on braking at the lag's rate meets the other
    vehicle; with the model's acc_max it brakes early enough (the braking margin) and the
    estimator does not take the saturated acceleration for a disturbance."""
    fast = AxisModel(gain=1.0, tau=0.35)
    blind = (fast, fast, fast, AxisModel(gain=1.0, tau=0.15))
    limited = dataclasses.replace(fast, acc_max=4.0)
    aware = (limited, limited, limited, blind[3])
    assert _head_on(True, 5.0, "realistic", blind) < 0.5  # (1.8 cm)
    assert _head_on(True, 5.0, "realistic", aware) > 0.98  # (0.992 m)


# ------------------------------------------------------------------ a wind step
def _wind_step(mode: str) -> tuple[float, float, float]:
    """The hexagon held on the realistic profile's physics (noise on, no gusts), measured as the
    commander measures (position and velocity noise), a 3 m/s wind switched on after 15 s:
    (largest horizontal error after it, s until it is last above 5 cm (0: never), mean of the last 5 s).
    ``mode``: "estimator" (response + disturbance), "response" alone, or "kinematic"."""
    from commander.mission import load_mission

    m = load_mission("hexagon", None if mode == "kinematic" else "missions/responses/stub-realistic.yaml")
    cfg = m.mpc_config(backend="qp")
    models = None if m.response is None else [m.response.enu_axes(s) for s in m.ids]
    mpc = NetMpc(cfg, m.graph.adjacency, m.graph.pinned, ids=m.ids, response=models)
    est = SwarmEstimator.for_mission(m) if mode == "estimator" else None
    calm = dataclasses.replace(PROFILES["realistic"], wind=(0.0, 0.0, 0.0), wind_gust=0.0)
    xr, ur = m.reference(0.0, cfg.horizon, cfg.ts)
    slots = dq.translation(xr[:, 0])
    ph = _airborne(slots, calm, seed=2)
    u, errs, step = np.zeros((m.n, 6)), [], 75
    for k in range(200):
        if k == step:
            ph.wind[:] = (3.0, 0.0, 0.0)  # (every vehicle's mean wind, as the stub's wind step sets it)
        xs = d = None
        if est is not None:
            est.update(u[:, [3, 4, 5, 2]], np.column_stack([ph.v + ph.noise_v, ph.wz]), 0.0, cfg.ts)
            xs, d = estimator_state(est)
        r = mpc.tick(dq.from_pose(ph.pos + ph.noise_p, ph.attitude()), xr, ur, k * cfg.ts,
                     response_state=xs, disturbance=d)
        assert r.ok, r.status
        u = r.u
        _fly_period(ph, u, cfg.ts)
        errs.append(float(np.linalg.norm((ph.pos - slots)[:, :2], axis=1).max()))
    after = np.array(errs[step:])
    above = np.flatnonzero(after >= 0.05)
    return float(after.max()), 0.0 if not above.size else (above[-1] + 1) * cfg.ts, float(after[-25:].mean())


def test_a_wind_step_is_absorbed_by_the_disturbance_estimate() -> None:
    """With the estimator (the realistic file's numbers, the velocity sampled) the swarm is within
    5 cm a few seconds after a 3 m/s wind step at the latest (measured: 4.0 cm at most, never above
    5 cm) and holds ~2 cm; without it the wind's offset stays (response alone 14 cm, kinematic 10 cm)."""
    peak, back, steady = _wind_step("estimator")
    assert peak < 0.1 and back < 5.0 and steady < 0.03, (peak, back, steady)
    for mode in ("response", "kinematic"):
        other = _wind_step(mode)
        assert other[2] > 0.06 and other[2] > 2.5 * steady, (mode, other)
