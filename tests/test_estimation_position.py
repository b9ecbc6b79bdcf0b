"""The estimator tracking the position (``estimator.measurement: position``): the position increment
rows against the model's own integral, the filter against the stub's physics with 30 Hz noisy
samples, jumps and the velocity filter left as it was; the links' period means of raw samples; the
dispatch handing the estimate to the Net-MPC."""

from __future__ import annotations

import math

import numpy as np
import pytest

from commander import dq
from commander.control import Snapshots, StalePolicy, estimate_now
from commander.estimation import (
    POSITION_JUMP,
    AxisEstimator,
    EstimatorSpec,
    SwarmEstimator,
    _increment_rows,
    _line_length,
    _pole_rows,
    mean_velocity_matrices,
)
from commander.identify import AxisModel
from links import frames
from links.state import VehicleState, period_samples
from sim_stub.config import PX4_XY, Profile
from sim_stub.physics import Physics

TS = 0.2
MODELS = [AxisModel(), AxisModel(gain=0.9, tau=0.35, delay=0.05), PX4_XY,
          AxisModel(gain=1.0, tau=0.2, delay=0.45)]
SPEC = EstimatorSpec(enabled=True, measurement="position", measurement_std=0.03, velocity_std=0.02,
                     disturbance_std=0.15)
HOME = (47.397742, 8.545594, 488.0)


# (an acceleration disturbance needs a lag: not on the paper's kinematics)
CASES = [(m, k) for m in MODELS for k in ("velocity_bias", "acceleration")
         if m.tau > 0 or k == "velocity_bias"]


@pytest.mark.parametrize(("model", "kind"), CASES)
def test_the_increment_rows_integrate_the_poles(model, kind):
    line = _line_length(model, TS)
    ix, iu, idd = _increment_rows(model, kind, TS, line, np.array([TS, 0.07, 0.0]))
    cm, dm, em = mean_velocity_matrices(model, TS, kind)
    np.testing.assert_allclose(ix[0], TS * cm[0], atol=1e-12)
    assert iu[0] == pytest.approx(TS * dm[0, 0], abs=1e-12)
    assert idd[0] == pytest.approx(TS * em[0, 0], abs=1e-12)
    r = np.linspace(0.0, 0.07, 20001)
    ax, bu, ed = _pole_rows(model, kind, TS, line, r)
    tol = 2e-6 if model.tau == 0 else 1e-9  # (the trapezoid of an instantaneous step)
    np.testing.assert_allclose(ix[1], np.trapezoid(ax.sum(axis=1), r, axis=0), atol=tol)
    assert iu[1] == pytest.approx(np.trapezoid(bu.sum(axis=1), r), abs=tol)
    assert idd[1] == pytest.approx(np.trapezoid(ed.sum(axis=1), r), abs=tol)
    assert not ix[2].any() and iu[2] == 0.0 and idd[2] == 0.0


def fly_sampled(seconds: float, seed: int = 0) -> tuple[list, np.ndarray]:
    """The realistic profile's physics (lag 0.35 s, gusts, 2 cm and 3 cm/s white noise) for three
    vehicles on a programme of held velocity steps, sampled at 30 Hz. Returns per tick (command,
    the period's samples [(t, p, v)], true position at the tick) and the tick times."""
    prof = Profile(name="r", tau=0.35, a_max=4.0, wind=(0.3, 0.1, 0.0), wind_gust=0.15,
                   pos_noise=0.02, vel_noise=0.03)
    n = 3
    ph = Physics(np.tile([0.0, 0.0, 50.0], (n, 1)), np.zeros(n), prof, seed=seed)
    ph.frozen[:] = False
    ph.ground[:] = -1e9
    rng = np.random.default_rng(seed)
    ticks, t, next_sample = [], 0.0, 0.0
    for k in range(int(seconds / TS)):
        u = rng.uniform(-1.0, 1.0, (n, 3)) if k % 10 == 0 else u  # noqa: F821 (set at k = 0)
        ph.v_cmd[:] = u
        samples = []
        for _ in range(20):
            ph.step(0.01)
            t += 0.01
            if t >= next_sample - 1e-9:
                next_sample += 1.0 / 30.0
                samples.append((t, ph.pos + ph.noise_p, ph.v + ph.noise_v))
        ticks.append((u.copy(), samples, ph.pos.copy()))
    return ticks, np.arange(1, len(ticks) + 1) * TS


def track(est: SwarmEstimator, ticks: list) -> np.ndarray:
    """Run the estimator over the flight (the period's means at their mean stamp, each position
    sample's variance 0.02^2); (k, n, 3) its position error after each tick."""
    err = []
    for k, (u, samples, truth) in enumerate(ticks):  # (u: held over the period just ended)
        now = (k + 1) * TS
        t = np.mean([s[0] for s in samples])
        p = np.mean([s[1] for s in samples], axis=0)
        v = np.mean([s[2] for s in samples], axis=0)
        age = np.full(3, now - t)
        est.update(np.column_stack([u, np.zeros(3)]), np.column_stack([v, np.zeros(3)]), age, TS, p, age,
                   np.full((3, 3), 0.02**2 / len(samples)))
        err.append(est.position - truth)
    return np.array(err)


def test_the_tracked_position_is_closer_than_the_periods_mean_and_its_std_says_so():
    model = AxisModel(gain=1.0, tau=0.35, delay=0.0, acc_max=4.0)
    ticks, _ = fly_sampled(60.0)
    est = SwarmEstimator([(model,) * 4] * 3, SPEC, TS)
    err = track(est, ticks)[25:]  # after 5 s
    rms = np.sqrt((err**2).mean())
    mean_noise = 0.02 / math.sqrt(6)  # one period's mean of six 2 cm samples: 0.82 cm
    assert rms < 0.75 * mean_noise, rms
    std = np.array([g.filter.position_std.mean() for g in est.groups if (g.column < 3).all()]).mean()
    assert 0.7 * rms < std < 1.6 * rms, (rms, std)


def test_a_jump_restarts_the_position_and_a_smaller_offset_is_followed_not_gated():
    f = AxisEstimator(AxisModel(gain=1.0, tau=0.35), 2, SPEC, TS)
    var = np.full(2, 0.005**2)
    for _ in range(20):  # hovering at 0
        f.update(np.zeros(2), np.zeros(2), np.zeros(2), TS, np.zeros(2), np.zeros(2), var)
    assert np.abs(f.position).max() < 1e-9
    # vehicle 0 jumps 1 m (an estimator reset), vehicle 1 is found 8 cm off (no jump)
    z = np.array([1.0, 0.08])
    assert z[0] > POSITION_JUMP > z[1]
    f.update(np.zeros(2), np.zeros(2), np.zeros(2), TS, z, np.zeros(2), var)
    assert f.position[0] == pytest.approx(1.0, abs=1e-9)
    for _ in range(3):
        f.update(np.zeros(2), np.zeros(2), np.zeros(2), TS, z, np.zeros(2), var)
    assert abs(f.position[1] - 0.08) < 0.02, f.position  # followed within three ticks


def test_without_positions_the_velocity_filter_is_as_without_the_position():
    """p never reaches (poles, d): a filter given one position (which sets p) and then only
    velocities keeps exactly the velocity, d and their covariance of one never given any."""
    model = PX4_XY
    rng = np.random.default_rng(4)
    a = AxisEstimator(model, 4, SPEC, TS)
    b = AxisEstimator(model, 4, SPEC, TS)
    u = rng.normal(size=(40, 4))
    y = rng.normal(size=(40, 4))
    a.update(u[0], y[0], np.zeros(4), TS)
    b.update(u[0], y[0], np.zeros(4), TS, rng.normal(size=4), np.zeros(4), np.full(4, 1e-4))
    assert np.isfinite(b.position).all() and np.isnan(a.position).all()
    for k in range(1, 40):
        a.update(u[k], y[k], np.full(4, 0.03), TS)
        b.update(u[k], y[k], np.full(4, 0.03), TS)
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.d, b.d)
        np.testing.assert_array_equal(a.cov[:, :-1, :-1], b.cov[:, :-1, :-1])
    b.reset(np.arange(4))
    assert np.isnan(b.position).all()  # a rejoining vehicle's position restarts on its next sample


def test_the_yaw_column_tracks_no_position():
    est = SwarmEstimator([(AxisModel(),) * 4] * 2, SPEC, TS)
    est.update(np.zeros((2, 4)), np.zeros((2, 4)), 0.0, TS, np.ones((2, 3)), np.zeros(2),
               np.full((2, 3), 1e-4))
    np.testing.assert_allclose(est.position, 1.0)
    yaw = [g.filter for g in est.groups if (g.column == 3).all()]
    assert yaw and np.isnan(yaw[0].position).all()


# ------------------------------------------------------------------ the links' period means
def anchored(sysid: int, clock) -> VehicleState:
    world = frames.SwarmFrame(frames.GeoPoint(*HOME))
    st = VehicleState(sysid, clock=clock)
    st.anchor = world.anchor(world.geodetic([3.0 * sysid, 0.0, 0.0]))
    return st


def test_period_samples_average_the_raw_samples_since_the_last_and_a_reboot_starts_again():
    now = [100.0]
    st = anchored(1, lambda: now[0])
    rng = np.random.default_rng(1)
    pts = [(30000 + 33 * k, rng.normal(size=3), rng.normal(size=3)) for k in range(6)]
    for ms, p, v in pts:
        st.update_local_position(p, v, ms)
        st.update_local_position(p + 5.0, v, ms)  # the same stamp again (ODOMETRY's copy): not a sample
    out = period_samples([st, anchored(2, lambda: now[0])], [30033, 0])
    new = pts[2:]
    mean_ned = np.mean([p for _, p, _ in new], axis=0)
    np.testing.assert_allclose(out.position[0], st.anchor.position_to_world(mean_ned), atol=1e-9)
    mean_v = np.mean([v for *_, v in new], axis=0)
    np.testing.assert_allclose(out.velocity[0], st.anchor.velocity_to_world(mean_v), atol=1e-9)
    assert out.count.tolist() == [4, 0] and out.newest[0] == 30165
    # the newest sample's age plus how far the mean stamp lies before it
    before = (30165 - np.mean([30066, 30099, 30132, 30165])) * 1e-3
    assert out.age[0] == pytest.approx(st.age("local_position") + before)
    assert np.isnan(out.position[1]).all() and out.age[1] == math.inf  # nothing heard
    assert period_samples([st], [out.newest[0]]).count[0] == 0  # nothing new since
    # rebooted: its clock starts again, every sample it has is new
    st.update_local_position(np.zeros(3), np.zeros(3), 40)
    assert period_samples([st], [30165]).count[0] == 1


# ------------------------------------------------------------------ what the Net-MPC starts from
def test_the_dispatch_hands_the_estimate_to_the_net_mpc_and_a_stale_pose_is_still_dropped():
    from commander.dispatch import Dispatch

    class Est:  # the estimator's read-outs only
        position = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [np.nan] * 3])
        velocity = np.array([[0.5, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0] * 4])

    d = Dispatch.__new__(Dispatch)
    d.ids, d.estimator = [1, 2, 3], Est()
    measured = np.array([[0.9, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    poses = dq.from_position_yaw(measured, np.full(3, 0.3))
    snaps = Snapshots((3, 2, 1), poses[::-1], np.zeros((3, 3)), np.array([0.02, 5.0, 0.04]))
    out = d.tracked(snaps)
    now, states = estimate_now(out, StalePolicy(), lookahead=0.1)
    # vehicle 1: its estimate, brought to the lookahead by its estimated velocity; yaw kept
    np.testing.assert_allclose(dq.translation(now[2]), [1.0 + 0.5 * 0.1, 2.0, 3.0], atol=1e-9)
    assert dq.yaw(now[2]) == pytest.approx(0.3)
    assert states[1] == "dropped"  # vehicle 2: 5 s old, dropped as before
    np.testing.assert_array_equal(out.pose[0], snaps.pose[0])  # vehicle 3: no estimate, its pose


def test_the_dispatch_tracks_the_links_raw_samples_with_a_better_velocity_than_the_period_mean(
        monkeypatch, tmp_path):
    """The realistic hexagon hovering under the stub's physics (2 cm and 3 cm/s of white noise at
    30 Hz, gusts), its telemetry through the links' VehicleState (smoothed, raw samples kept) and a
    tick every 0.2 s through Dispatch.estimate and Dispatch.tracked, as a flight's ticks go. The
    same telemetry through a second dispatch measuring the period mean. Open loop (no command) the
    tracked pose is 0.65 cm per axis from the truth against the smoothed pose's 0.58 cm, and the
    estimator's velocity 1.46 against 1.80 cm/s (in the closed loop 0.59 / 0.60 cm and 1.45 / 2.33
    cm/s: docs/flying.md)."""
    from pathlib import Path
    from types import SimpleNamespace

    from commander import dispatch as dispatch_module
    from commander.dispatch import Dispatch
    from commander.mission import load_mission
    from links.state import world_states
    from sim_stub.config import PROFILES

    root = Path(__file__).resolve().parents[1]
    realistic = root / "missions" / "responses" / "stub-realistic.yaml"
    mean_file = tmp_path / "mean.yaml"
    mean_file.write_text(realistic.read_text().replace("measurement: position", "measurement: period_mean")
                         .replace("velocity_std: 0.02", "velocity_std: 0.2"))
    now = [1000.0]
    monkeypatch.setattr(dispatch_module.time, "monotonic", lambda: now[0])
    world = frames.SwarmFrame(frames.GeoPoint(*HOME))
    tracked_m = load_mission(root / "missions" / "hexagon.yaml", realistic)
    n = tracked_m.n
    x_ref, _ = tracked_m.reference(10.0, 1, tracked_m.ts)
    start = dq.translation(x_ref[:, 0])
    ph = Physics(start, np.zeros(n), PROFILES["realistic"], seed=3)
    ph.frozen[:] = False
    ph.ground[:] = -100.0
    states = []
    for i, sysid in enumerate(tracked_m.ids):
        st = VehicleState(sysid, clock=lambda: now[0])
        st.anchor = world.anchor(world.geodetic(start[i] - [0.0, 0.0, start[i, 2]]))
        states.append(st)
    vehicles = {s: SimpleNamespace(telemetry=SimpleNamespace(state=st))
                for s, st in zip(tracked_m.ids, states)}
    dispatches = [Dispatch(m, vehicles, {}, None, SwarmEstimator.for_mission(m), 0.5, lambda: None)  # type: ignore[arg-type]
                  for m in (tracked_m, load_mission(root / "missions" / "hexagon.yaml", mean_file))]
    assert dispatches[0].tracks_position and dispatches[1].period_velocity is not None
    pose_err: list[list[np.ndarray]] = [[], []]
    vel_err: list[list[np.ndarray]] = [[], []]
    next_sample = 0.0
    for k in range(100):  # 20 s
        for _ in range(20):
            ph.step(0.01)
            now[0] += 0.01
            if now[0] >= next_sample - 1e-9:
                next_sample = now[0] + 1.0 / 30.0
                for i, st in enumerate(states):
                    st.update_local_position(st.anchor.position_to_local(ph.pos[i] + ph.noise_p[i]),
                                             st.anchor.velocity_to_local(ph.v[i] + ph.noise_v[i]),
                                             int(round(now[0] * 1000)))
                    st.update_attitude([1.0, 0.0, 0.0, 0.0])
        snaps = Snapshots(tuple(tracked_m.ids), *world_states(states))
        for j, d in enumerate(dispatches):
            d.estimate(snaps)
            flown = d.tracked(snaps) if d.tracks_position else snaps
            poses, _ = estimate_now(flown, StalePolicy())
            if k >= 25:
                pose_err[j].append(dq.translation(poses) - ph.pos)
                vel_err[j].append(d.estimator.velocity[:, :3] - ph.v)
    pose_rms = [float(np.sqrt(np.mean(np.square(e)))) for e in pose_err]
    vel_rms = [float(np.sqrt(np.mean(np.square(e)))) for e in vel_err]
    print(f"pose RMS per axis tracked {pose_rms[0]:.4f} / smoothed {pose_rms[1]:.4f} m; "
          f"velocity {vel_rms[0]:.4f} / {vel_rms[1]:.4f} m/s")
    assert pose_rms[0] < 1.25 * pose_rms[1] and pose_rms[0] < 0.01
    assert vel_rms[0] < 0.9 * vel_rms[1]
