"""The stub's ``px4`` profile against the real PX4 v1.16 SIH recordings (tests/data/px4-sih-v1.16).

The velocity fit replays the recorded setpoint programme into the stub's physics (no UDP); take-off,
the ground drift and the stream rates are checked over real UDP with a pymavlink ground station.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import numpy as np
import pytest
from test_stub_support import close_stub, open_stub

from commander import identify as ident
from sim_stub import PROFILES, StubConfig
from sim_stub import config as C
from sim_stub import fit_response as fr
from sim_stub.physics import Physics

# one worker runs this module (--dist loadgroup): its module-scoped fixture is built once, not per worker
pytestmark = pytest.mark.xdist_group("stub_px4_recording")

STEP_DIR = fr.DATA / fr.STEP_DIR
# the flight tests need only these (the full PX4 set at 4x speed floods one test process)
LIGHT = {C.HEARTBEAT: 1.0, C.GLOBAL_POSITION_INT: 10.0, C.LOCAL_POSITION_NED: 10.0, C.ODOMETRY: 10.0,
         C.HOME_POSITION: 0.5}
LOITER = (4 << 16) | (3 << 24)
TAKEOFF = (4 << 16) | (2 << 24)


@pytest.fixture(scope="module")
def rec() -> ident.StepRecording:
    return ident.load_step_recording(STEP_DIR)


@pytest.fixture(scope="module")
def px4_quality(rec: ident.StepRecording) -> fr.Quality:
    return fr.quality(PROFILES["px4"], rec)


# ------------------------------------------------------------------ velocity response
def test_profile_defaults_are_the_fit(rec: ident.StepRecording) -> None:
    """config.PX4_* are what `python -m sim_stub.fit_response` fits today (to print precision)."""
    fit = fr.fit_px4(rec)
    for got, want in ((fit.xy.model, C.PX4_XY), (fit.z.model, C.PX4_Z), (fit.yaw.model, C.PX4_YAW)):
        for name in ("gain", "tau", "slow_share", "delay"):
            assert getattr(got, name) == pytest.approx(getattr(want, name), abs=2e-3), name
        if want.slow_share > 0:
            assert got.tau_slow == pytest.approx(want.tau_slow, rel=0.01)
    # horizontally PX4 never gets there in a 6 s step: most of the gain is fast, the rest creeps
    assert C.PX4_XY.order == 2 and 0.1 < C.PX4_XY.slow_share < 0.5 and C.PX4_XY.tau_slow > 6.0


def test_odometry_models_are_the_fit(rec: ident.StepRecording) -> None:
    """config.PX4_ODOM_* are what `python -m sim_stub.fit_response` fits on ODOMETRY's velocity."""
    fit = fr.fit_px4_odometry(rec)
    for got, want in ((fit.x.model, C.PX4_ODOM_X), (fit.y.model, C.PX4_ODOM_Y), (fit.z.model, C.PX4_ODOM_Z)):
        assert got.order == want.order
        for name in ("gain", "tau", "slow_share", "delay"):
            assert getattr(got, name) == pytest.approx(getattr(want, name), abs=2e-3), name
        if want.slow_share > 0:
            assert got.tau_slow == pytest.approx(want.tau_slow, rel=0.01)
    # z's two-pole fit leaves the slow pole no share: one pole; x and y are two models, y the slower
    assert C.PX4_ODOM_Z.order == 1 and C.PX4_ODOM_X.order == C.PX4_ODOM_Y.order == 2
    assert C.PX4_ODOM_Y.delay > C.PX4_ODOM_X.delay
    assert fit.x.rms <= 0.06 and fit.y.rms <= 0.08 and fit.z.rms <= 0.06


def test_replay_matches_px4_velocity(px4_quality: fr.Quality) -> None:
    """The product's acceptance: the reported velocity against PX4's ODOMETRY velocity (what a
    commander receives), the flown one against the velocity PX4's position shows."""
    q = px4_quality
    assert max(q.rms_odo) <= 0.15, q.rms_odo
    for step, _ in ident.STEPS:  # every step's 63 % time within 20 % of ODOMETRY's
        assert q.t63_odo[step] == pytest.approx(q.t63_px4_odo[step], rel=0.2), (step, q.t63_odo)
    # the true velocity against the position-derived one: x, z and the yaw rate (y: the xfail below)
    assert q.rms_pos[0] <= 0.15 and q.rms_pos[2] <= 0.15 and q.rms_pos[3] <= 0.15, q.rms_pos
    for step in ("vx+3", "vy-2", "up 1", "down 1"):
        assert q.t63[step] == pytest.approx(q.t63_px4[step], rel=0.2), step


def test_reported_velocity_leaves_the_motion_alone(rec: ident.StepRecording) -> None:
    """The reported response changes what the telemetry says, not how the vehicle moves: the same
    programme flies bit for bit the same true velocity with it and without it; the reported one
    lags (the vy -2 step) and agrees again once the commands have stopped for a while."""
    px4 = PROFILES["px4"]
    with_, without = fr.replay(px4, rec), fr.replay(dataclasses.replace(px4, reported_response=None), rec)
    assert np.array_equal(with_.true, without.true)
    assert np.array_equal(without.reported, without.true[:, :3])
    lag = with_.reported - with_.true[:, :3]
    spans = {name: (a, b) for name, a, b, _ in ident.phase_spans(rec)}
    a, b = spans["vy-2"]
    step = (with_.grid >= a) & (with_.grid < b)
    assert np.abs(lag[step, 1]).max() > 0.2  # the estimate behind the motion by > 0.2 m/s
    a, b = spans["hover"]  # before any horizontal command: no difference at all
    hover = (with_.grid >= a) & (with_.grid < b)
    assert np.abs(lag[hover, :2]).max() == 0.0
    end = with_.grid >= with_.grid[-1] - 0.5  # 5.6 s into the last stop: the slow poles nearly out
    assert np.abs(lag[end]).max() < 0.05, np.abs(lag[end]).max()


@pytest.mark.xfail(strict=True, reason="PX4's position estimate wanders ~0.2 m/s RMS in y with no command "
                   "(hover and stop phases), which no command-driven model reproduces")
def test_replay_y_against_position_derived(px4_quality: fr.Quality) -> None:
    assert px4_quality.rms_pos[1] <= 0.15


@pytest.mark.xfail(strict=True, reason="the position-derived vx+1 step rises in 0.49 s, its ODOMETRY in "
                   "0.90 s; the fit (0.87 s) follows the other steps and ODOMETRY")
def test_replay_vx1_step_against_position_derived(px4_quality: fr.Quality) -> None:
    assert px4_quality.t63["vx+1"] == pytest.approx(px4_quality.t63_px4["vx+1"], rel=0.2)


def test_px4_closer_to_the_recording_than_realistic(
    rec: ident.StepRecording, px4_quality: fr.Quality
) -> None:
    real = fr.quality(PROFILES["realistic"], rec)
    assert px4_quality.rms_pos[0] < real.rms_pos[0] and px4_quality.rms_odo[0] < real.rms_odo[0]
    # realistic answers the big horizontal steps about twice as fast as PX4 did
    assert real.t63["vx+3"] < 0.6 * real.t63_px4["vx+3"]


def test_ideal_and_realistic_unchanged() -> None:
    assert StubConfig().streams == C.DEFAULT_STREAMS
    assert StubConfig(profile="realistic").streams == C.DEFAULT_STREAMS
    assert StubConfig(profile="px4").streams == C.PX4_STREAMS
    for name in ("ideal", "realistic"):
        p = PROFILES[name]
        assert p.response is None and p.takeoff_spread is None and p.z_drift == (0.0, 0.0)
    assert "px4" in PROFILES and StubConfig().profile == "ideal"
    # every profile but px4 reports its true velocity (+ its noise), bit for bit
    for name in ("ideal", "realistic", "thrust"):
        assert PROFILES[name].reported_response is None
        ph = Physics(np.zeros((2, 3)), np.zeros(2), PROFILES[name], seed=1)
        ph.frozen[:] = False
        for k in range(300):
            ph.v_cmd[:] = (1.0, -2.0, 1.0 if k < 100 else 0.0)
            ph.wz_cmd[:] = 0.3
            ph.step(0.01)
            assert np.array_equal(ph.reported_velocity(), ph.v + ph.noise_v), name
        assert np.abs(ph.v).max() > 0.5, name


def _flying(profile: str) -> Physics:
    ph = Physics(np.array([[0.0, 0.0, 10.0]]), np.zeros(1), PROFILES[profile], seed=0)
    ph.ground[:] = 0.0
    ph.frozen[:] = False
    return ph


def test_reported_velocity_in_attitude_mode_and_on_the_ground() -> None:
    """The difference needs a velocity loop answering a command: attitude setpoints (no velocity
    loop) report the truth, and a vehicle on the ground or disarmed (no motion) reports zero."""
    ph = _flying("px4")
    for _ in range(20):
        ph.v_cmd[0] = (2.0, 0.0, 0.0)
        ph.step(0.01)
    assert abs(ph.v_report[0, 0]) > 0.2  # 0.2 s into the step: the estimate lags
    ph.att_mode[0] = True
    ph.att_rp[0] = (0.1, 0.0)
    ph.thrust[0] = 0.5
    ph.step(0.01)
    assert np.array_equal(ph.reported_velocity(), ph.v)
    ph.att_mode[0] = False  # velocity setpoints again: the reported answer starts from the flown one's
    ph.step(0.01)
    assert np.abs(ph.v_report).max() < 0.05
    ph.frozen[0] = True  # disarmed
    ph.step(0.01)
    assert np.array_equal(ph.reported_velocity(), np.zeros((1, 3)))
    ph.frozen[0] = False  # landing: the vertical answer is cut at the ground for both responses
    ph.place(0, np.array([0.0, 0.0, 0.0]), 0.0)
    for _ in range(50):
        ph.v_cmd[0] = (0.0, 0.0, -0.7)
        ph.step(0.01)
    assert ph.v[0, 2] == 0.0 and ph.reported_velocity()[0, 2] == 0.0


async def test_estimate_streams_report_it_and_gps_the_motion() -> None:
    """LOCAL_POSITION_NED, ODOMETRY, GLOBAL_POSITION_INT and VFR_HUD carry the estimator's velocity
    (the reported one), GPS_RAW_INT the receiver's (the true motion). (Async: the stub takes the
    running event loop; a worker that ran asyncio tests before has no current one outside them.)"""
    from sim_stub import Stub

    stub = Stub(StubConfig(vehicles=1, profile="px4"))
    ph = stub.physics
    ph.frozen[:] = False
    ph.ground[:] = -1e9
    for _ in range(20):
        ph.v_cmd[0] = (2.0, 0.0, 0.0)  # east: NED y
        ph.step(0.01)
    stub.io.snapshot()
    v = stub.vehicles[0]
    rep, true = ph.reported_velocity()[0], ph.v[0]
    assert abs(rep[0] - true[0]) > 0.2
    lp = stub.io.build(C.LOCAL_POSITION_NED, v)
    od = stub.io.build(C.ODOMETRY, v)
    gp = stub.io.build(C.GLOBAL_POSITION_INT, v)
    gps = stub.io.build(C.GPS_RAW_INT, v)
    assert (lp.vx, lp.vy, lp.vz) == pytest.approx((rep[1], rep[0], -rep[2]), abs=1e-6)
    assert (od.vx, od.vy, od.vz) == pytest.approx((rep[1], rep[0], -rep[2]), abs=1e-6)
    assert gp.vy == round(rep[0] * 100)
    assert gps.vel == int(math.hypot(true[0], true[1]) * 100)


# ------------------------------------------------------------------ take-off
async def _arm_takeoff(g, sysid: int) -> None:  # noqa: ANN001 - the support module's Gcs
    deadline = time.monotonic() + 5
    while (await g.command(sysid, 400, 1)).result != 0:
        assert time.monotonic() < deadline, "arming refused"
        await asyncio.sleep(0.2)
    assert (await g.command(sysid, 22, *([math.nan] * 7))).result == 0


async def test_takeoff_stops_roughly_and_reports_loiter() -> None:
    n, speed = 3, 4.0
    stub, gcs = await open_stub(n, speed=speed, profile="px4", seed=7, streams=dict(LIGHT))
    try:
        await stub.sleep(stub.config.boot_time)
        for i, g in enumerate(gcs):
            await _arm_takeoff(g, i + 1)
        for i, g in enumerate(gcs):
            await g.wait_for("HEARTBEAT", lambda m: m.custom_mode == TAKEOFF, timeout=3, since=0.0)
            hb = await g.wait_for("HEARTBEAT", lambda m: m.custom_mode == LOITER and m.base_mode & 128,
                                  timeout=20 / speed + 3)
            await stub.sleep(1.0)  # settle in LOITER
            v = stub.vehicles[i]
            height = float(stub.physics.agl()[i])  # truth
            rel = (await g.wait_for("GLOBAL_POSITION_INT")).relative_alt / 1000
            assert hb is not None and v.mode == "HOLD"
            assert 1.8 - 0.15 <= height <= 3.0 + 0.15, height
            assert height == pytest.approx(2.5 * v.takeoff_factor, abs=0.15)
            assert rel == pytest.approx(height, abs=0.1)  # home from the drifted estimate: cancels
        factors = [v.takeoff_factor for v in stub.vehicles]
        assert len(set(np.round(factors, 3))) == n  # per vehicle
    finally:
        await close_stub(stub, gcs)
    # deterministic from the seed (and the sysid), within PX4's spread
    again = [StubConfig(vehicles=n, profile="px4", seed=7), StubConfig(vehicles=n, profile="px4", seed=8)]
    from sim_stub import Stub

    same, other = ([v.takeoff_factor for v in Stub(c).vehicles] for c in again)
    assert same == factors and other != factors
    assert all(1.8 / 2.5 <= f <= 3.0 / 2.5 for f in factors + other)
    assert all(v.takeoff_factor == 1.0 for v in Stub(StubConfig(vehicles=n, profile="realistic")).vehicles)


# ------------------------------------------------------------------ ground drift
async def test_ground_drift_and_home_from_the_estimate() -> None:
    speed = 2.0
    stub, (g,) = await open_stub(1, speed=speed, profile="px4", seed=3, streams=dict(LIGHT))
    try:
        await stub.sleep(stub.config.boot_time)
        t0 = time.monotonic()
        await stub.sleep(2.0)

        def mean_z(since: float, until: float) -> float:
            return float(np.mean([m.z for t, m in g.msgs if since <= t < until
                                  and m.get_type() == "LOCAL_POSITION_NED"]))

        z_a = mean_z(t0, t0 + 0.5 / speed)
        z_b = mean_z(time.monotonic() - 0.5 / speed, time.monotonic())
        truth_z = float(stub.physics.pos[0, 2] - stub.spawn[0, 2])
        assert truth_z == 0.0  # the truth stays on the ground
        assert 0.35 <= abs(z_a) <= 0.65 and 0.35 <= abs(z_b) <= 0.65, (z_a, z_b)
        # a wander, not a constant (2 s apart the slow wander can sit near an extremum: 0.2 mm seen)
        assert z_a != pytest.approx(z_b, abs=5e-5)
        od = g.of_type("ODOMETRY")[-1]
        gp = g.of_type("GLOBAL_POSITION_INT")[-1]
        assert od.z == pytest.approx(z_b, abs=0.08)
        assert gp.relative_alt / 1000 == pytest.approx(-z_b, abs=0.08)
        # arming takes home from the drifted estimate: HOME_POSITION z is the local z at arming
        await _arm_takeoff(g, 1)
        est_at_arm = stub.vehicles[0].home_enu[2] - stub.spawn[0, 2]
        t_req = time.monotonic()
        ack = await g.command(1, 512, 242)
        home = await g.wait_for("HOME_POSITION", since=t_req)
        assert ack.result == 0 and home.z == pytest.approx(-est_at_arm, abs=1e-4) and abs(home.z) >= 0.35
        assert abs(home.z - z_b) < 0.1
        # in the air the estimate error stays what it was at take-off
        await g.wait_for("HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout=20 / speed + 3)
        errs = []
        for _ in range(3):
            await stub.sleep(1.0)
            recent = time.monotonic() - 0.3 / speed
            lp = [m for t, m in g.msgs if t > recent and m.get_type() == "LOCAL_POSITION_NED"]
            truth = float(stub.physics.pos[0, 2] - stub.spawn[0, 2])
            errs.append(-float(np.mean([m.z for m in lp])) - truth)
        assert np.ptp(errs) < 0.05 and 0.3 <= abs(errs[0]) <= 0.7, errs
        assert stub.truth_poses().shape == (1, 8)
    finally:
        await close_stub(stub, [g])


# ------------------------------------------------------------------ streams
async def test_stream_rates_like_the_recording() -> None:
    rec = fr.tlog_rates(fr.DATA / fr.TLOG)
    assert rec.unknown_ids == []  # the commander's .tlog kept no development-dialect frames
    stub, (g,) = await open_stub(1, speed=1.0, profile="px4")
    try:
        await asyncio.sleep(0.5)
        t0 = time.monotonic()
        await asyncio.sleep(6.0)
        t1 = time.monotonic()
    finally:
        await close_stub(stub, [g])
    counts: dict[int, int] = {}
    for t, m in g.msgs:
        if t0 <= t < t1:
            counts[m.get_msgId()] = counts.get(m.get_msgId(), 0) + 1
    for mid in C.PX4_STREAMS:
        assert mid in rec.px4, f"{mid} streamed by the stub but not by PX4"
        got = counts.get(mid, 0) / (t1 - t0)
        if rec.px4[mid] * (t1 - t0) >= 10:
            assert got == pytest.approx(rec.px4[mid], rel=0.2), mid
        else:  # HOME_POSITION, BATTERY_STATUS, VIBRATION at 0.5 Hz: 3 in 6 s
            assert abs(counts.get(mid, 0) - rec.px4[mid] * (t1 - t0)) <= 1.5, mid
    od = g.of_type("ODOMETRY")[-1]
    assert (od.frame_id, od.child_frame_id) == (1, 1)


# ------------------------------------------------------------------ telemetry noise
@pytest.fixture(scope="module")
def recorded_noise() -> fr.TelemetryNoise:
    return fr.telemetry_noise(fr.DATA / fr.TLOG)


def test_the_recording_has_no_white_noise_and_the_profile_adds_none(recorded_noise) -> None:
    """Every recorded vehicle's positions, velocities and attitudes are smooth: their increments
    are positively correlated, so no white part is measured. The px4 profile adds no sample noise,
    and reports PX4's own covariances (its estimator's uncertainty) instead."""
    for per in (recorded_noise.position, recorded_noise.velocity, recorded_noise.attitude):
        assert sorted(per) == [1, 2, 3, 4, 5, 6]
        for axes in per.values():
            assert all(c > 0.2 and w == 0.0 for c, w in axes), axes
    prof = PROFILES["px4"]
    assert prof.pos_noise == prof.vel_noise == prof.att_noise == 0.0
    pose, vel = prof.reported_variances
    assert pose == pytest.approx(recorded_noise.reported_pose, rel=0.05)
    assert vel == pytest.approx(recorded_noise.reported_velocity, rel=0.05)


async def test_px4_stub_streams_smooth_samples_with_px4s_covariance() -> None:
    """On the wire, as PX4 sends it: ODOMETRY's covariance diagonal is PX4's, and a vehicle on the
    ground reports the same horizontal position every sample (only the vertical estimate wanders)."""
    stub, (g,) = await open_stub(1, speed=1.0, profile="px4", streams=dict(LIGHT))
    try:
        await asyncio.sleep(2.0)
    finally:
        await close_stub(stub, [g])
    odo = g.of_type("ODOMETRY")
    assert len(odo) > 10
    pose, vel = PROFILES["px4"].reported_variances
    assert np.array(odo[-1].pose_covariance)[[0, 6, 11, 15, 18, 20]] == pytest.approx(pose)
    assert np.array(odo[-1].velocity_covariance)[[0, 6, 11]] == pytest.approx(vel)
    xy = np.array([[m.x, m.y] for m in odo])
    assert np.ptp(xy, axis=0).max() < 1e-9
