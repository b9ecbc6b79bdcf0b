"""The separation margin for position uncertainty: the stub reports the covariance of its noise,
the commander's link reads it (and PX4's own, from the recording), and the filter's rows keep
d_min + k sigma on the measured poses."""

from __future__ import annotations

import asyncio
import gzip
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from test_stub_support import close_stub, open_stub

from commander import dq
from commander.control import ControlTick, Snapshots
from commander.netmpc import MpcConfig, NetMpc
from commander.netmpc.safety import SeparationFilter, hold_rate
from links.state import VehicleState, world_position_sigma
from sim_stub import PROFILES
from sim_stub import fit_response as fr

TS = 0.2


# ------------------------------------------------------------------ the stub's covariance
async def test_realistic_stub_reports_the_covariance_of_its_noise() -> None:
    """ODOMETRY's pose covariance is the realistic profile's noise (PX4's layout: variances on the
    diagonal, NaN off it), and the positions a vehicle standing on the ground reports spread by
    that much; the commander's link reads it as the vehicle's sigma along east, north, up."""
    prof = PROFILES["realistic"]
    stub, (g,) = await open_stub(1, speed=1.0, profile="realistic")
    try:
        await asyncio.sleep(3.0)
    finally:
        await close_stub(stub, [g])
    odo = g.of_type("ODOMETRY")
    assert len(odo) > 60
    cov = np.array(odo[-1].pose_covariance)
    diag = [0, 6, 11, 15, 18, 20]
    assert cov[diag] == pytest.approx([prof.pos_noise ** 2] * 3 + [prof.att_noise ** 2] * 3, rel=1e-6)
    assert np.isnan(np.delete(cov, diag)).all()
    vel = np.array(odo[-1].velocity_covariance)[[0, 6, 11]]
    assert vel == pytest.approx([prof.vel_noise ** 2] * 3, rel=1e-6)
    # the reported sigma is the spread of what it reports (standing still: only the noise moves it)
    p = np.array([[m.x, m.y, m.z] for m in odo])
    assert p.std(axis=0) == pytest.approx([prof.pos_noise] * 3, rel=0.25)
    state = VehicleState(1)
    for m in odo:
        state.apply_mavlink(m)
    assert world_position_sigma([state, VehicleState(2)]) == pytest.approx(
        np.array([[prof.pos_noise] * 3, [np.nan] * 3]), rel=1e-6, nan_ok=True)


async def test_ideal_stub_reports_no_covariance() -> None:
    """No noise, no covariance (NaN first: unknown): the ideal profile's wire and margins are as before."""
    stub, (g,) = await open_stub(1, speed=1.0)
    try:
        await asyncio.sleep(0.5)
    finally:
        await close_stub(stub, [g])
    od = g.of_type("ODOMETRY")[-1]
    assert math.isnan(od.pose_covariance[0]) and math.isnan(od.velocity_covariance[0])
    state = VehicleState(1)
    state.apply_mavlink(od)
    assert state.position_var is None


def test_px4_recording_covariance_is_read() -> None:
    """Real PX4 v1.16's ODOMETRY (diagonal, NaN elsewhere) and ESTIMATOR_STATUS, as recorded: the
    link takes ODOMETRY's variances, and ESTIMATOR_STATUS's accuracies only without them."""
    from pymavlink import mavutil

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "flight.tlog"
        with gzip.open(fr.DATA / fr.TLOG) as src, open(path, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
        log = mavutil.mavlink_connection(str(path), dialect="common")
        odo = est = None
        while odo is None or est is None:
            m = log.recv_match(type=["ODOMETRY", "ESTIMATOR_STATUS"])
            assert m is not None, "recording ended before ODOMETRY and ESTIMATOR_STATUS"
            if m.get_srcSystem() != 1:
                continue
            if m.get_type() == "ODOMETRY":
                odo = odo or m
            else:
                est = est or m
        log.close()
    only_status = VehicleState(1)
    only_status.apply_mavlink(est)
    h, v = est.pos_horiz_accuracy, est.pos_vert_accuracy
    assert only_status.position_var == pytest.approx([h * h / 2, h * h / 2, v * v])
    state = VehicleState(1)
    state.apply_mavlink(est)
    state.apply_mavlink(odo)
    state.apply_mavlink(est)  # (ODOMETRY's own, per axis, wins)
    c = odo.pose_covariance
    assert state.position_var == pytest.approx([c[0], c[6], c[11]])
    assert 0.15 < math.sqrt(c[0]) < 0.3  # PX4 SIH: about 0.2 m per horizontal axis


# ------------------------------------------------------------------ the filter's rows
def _head_on(gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Two vehicles ``gap`` apart along east, flying at each other at 1 m/s each."""
    p = np.array([[0.0, 0.0, 10.0], [gap, 0.0, 10.0]])
    v = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    return p, v


def test_margin_enters_the_filter_rows() -> None:
    """With sigma the pair closes only to d_min + k sigma_ab (sigma_ab along the pair's line:
    sqrt(sigma_a^2 + sigma_b^2) of the east components); without it, to d_min."""
    f = SeparationFilter(2, 1.0, np.array([5.0, 5.0, 3.0]), 2.5, 10.0, TS, sigmas=3.0, margin_max=0.3)
    sigma = np.array([[0.02, 0.5, 0.5], [0.02, 0.5, 0.5]])  # (north/up sigmas: across the line, unused)
    margin = 3.0 * math.hypot(0.02, 0.02)
    p, v = _head_on(1.0 + margin)  # just at d_min + margin
    exact = f(p, v)  # exact poses: 8.5 cm outside d_min, closing at the barrier's rate
    assert exact[0, 0] - exact[1, 0] == pytest.approx(2.5 * margin, abs=1e-6)
    out = f(p, v, sigma=sigma)
    assert np.abs(out[:, 0]).max() < 1e-6  # at the margin's edge: no closer
    # along the line the barrier shrinks gap - margin, not gap
    p, v = _head_on(1.0 + margin + 0.1)
    out = f(p, v, sigma=sigma)
    closing = out[0, 0] - out[1, 0]
    assert closing == pytest.approx(2.5 * 0.1, abs=1e-6)


def test_margin_is_capped() -> None:
    """A vehicle with a bad estimate (here 5 m) widens its pairs to margin_max, not to 15 m."""
    f = SeparationFilter(2, 1.0, np.array([5.0, 5.0, 3.0]), 2.5, 10.0, TS, sigmas=3.0, margin_max=0.3)
    p, v = _head_on(1.5)
    out = f(p, v, sigma=np.array([[5.0, 5.0, 5.0], [0.0, 0.0, 0.0]]))
    assert out[0, 0] - out[1, 0] == pytest.approx(2.5 * (1.5 - 1.3), abs=1e-6)


def test_netmpc_takes_position_sigma_and_caps_it() -> None:
    """NetMpc.tick's position_sigma reaches the filter and the condensed QP's pair rows: two
    vehicles told to swap stop at d_min + margin; a vehicle with a bad estimate widens the pair to
    the cap, no more; a bad shape fails the tick with its reason."""
    n, H = 2, 5
    cfg = MpcConfig(horizon=H, ts=TS, d_min=1.0, z_min=None, d_max=None)
    mpc = NetMpc(cfg, np.array([[0.0, 1.0], [1.0, 0.0]]), np.ones(n))
    poses = dq.from_position_yaw(np.array([[0.0, 0.0, 10.0], [1.05, 0.0, 10.0]]), np.zeros(n))
    goal = dq.from_position_yaw(np.array([[3.0, 0.0, 10.0], [-2.0, 0.0, 10.0]]), np.zeros(n))
    x_ref = np.repeat(goal[:, None], H + 1, axis=1)
    u_ref = np.zeros((n, H, 6))
    exact = mpc.tick(poses, x_ref, u_ref)
    rate = hold_rate(cfg.barrier_rate, TS, cfg.hold_time)  # (0.82 1/s: the tick and 1 s held)
    assert exact.ok and exact.u[0, 3] - exact.u[1, 3] == pytest.approx(rate * 0.05, abs=1e-6)  # 5 cm out
    res = mpc.tick(poses, x_ref, u_ref, position_sigma=np.full((n, 3), 0.02))
    assert res.ok and res.u[0, 3] - res.u[1, 3] <= 1e-6  # inside d_min + 8.5 cm: no closer
    # the condensed QP's pair row too: |p_a - p_b| >= d_min + k sqrt(s_a^2 + s_b^2)
    assert mpc._last_problem.pairs[-1, 3] == pytest.approx(-(1.0 + round(3.0 * math.hypot(0.02, 0.02), 3)))
    far = dq.from_position_yaw(np.array([[0.0, 0.0, 10.0], [1.5, 0.0, 10.0]]), np.zeros(n))
    bad = mpc.tick(far, x_ref, u_ref, position_sigma=np.array([[5.0, 5.0, np.inf], [0.02, np.nan, 0.02]]))
    assert bad.ok and bad.u[0, 3] - bad.u[1, 3] == pytest.approx(rate * (1.5 - 1.3), abs=1e-6)
    assert mpc._last_problem.pairs[-1, 3] == pytest.approx(-1.3)
    wrong = mpc.tick(poses, x_ref, u_ref, position_sigma=np.zeros((3, 3)))
    assert not wrong.ok and "position_sigma" in wrong.status


def test_a_capped_vehicle_is_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    """The commander's side (ControlTick, in its own process: the log it keeps) logs a vehicle as
    its sigma goes past the cap and as it comes back, once each; the sigma goes to the solver."""
    cfg = MpcConfig(horizon=3, ts=TS, d_min=1.0, z_min=None, d_max=None)
    ct = ControlTick(NetMpc(cfg, np.array([[0.0, 1.0], [1.0, 0.0]]), np.ones(2), ids=[3, 7]), [3, 7], 0.16)
    pose = np.tile(dq.IDENTITY, (2, 1))

    def snaps(sigma: np.ndarray | None) -> Snapshots:
        return Snapshots((3, 7), pose, np.zeros((2, 3)), np.zeros(2), sigma=sigma)

    assert ct._sigma(snaps(None)) is None and ct._sigma(snaps(np.full((2, 3), np.nan))) is None
    with caplog.at_level("INFO", logger="commander.control"):
        for s in ([0.02, 0.02], [0.02, 0.5], [0.02, 0.5], [0.02, 0.02]):
            got = ct._sigma(snaps(np.repeat(np.array(s)[:, None], 3, axis=1)))
            assert got is not None and got[1, 0] == s[1]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and "vehicle 7 reports a position sigma of 0.50 m" in lines[0]
    assert "vehicle 7's position sigma is back" in lines[1]
