"""Position smoothing: real PX4's smooth stream passes through, white noise is removed, jumps
and gaps are taken at once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from links.smoothing import MIN_SAMPLES, PositionSmoother
from links.state import VehicleState

# 80 s of real PX4 v1.16 SIH ODOMETRY (50 Hz; climb, velocity steps of 1 and 3 m/s, a diagonal):
# the shared step-response recording's first part, position and velocity as PX4 sent them
PX4 = np.load(Path(__file__).parent / "data" / "px4_sih_odometry.npz")
T, P, V = PX4["time_usec"] * 1e-6, PX4["p"].astype(float), PX4["v"].astype(float)


def _smooth(p: np.ndarray, v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, PositionSmoother]:
    s = PositionSmoother()
    return np.array([s.update(p[k], v[k], t[k]) for k in range(len(t))]), s


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e ** 2)))


def test_real_px4_stream_passes_through_unchanged():
    """PX4's samples are smooth (their velocity-integration residual is positively correlated):
    no white noise is measured, and every sample is taken as it is, however fast it moves."""
    out, s = _smooth(P, V, T)
    assert np.array_equal(out, P)
    assert np.all(s.noise == 0.0) and np.all(s.gain() == 1.0) and s.restarts == 0


def test_white_noise_on_real_px4_motion_is_halved():
    """The same flight with 2 cm of white noise on each position: the noise is measured, and the
    smoothed position is closer to PX4's own than the noisy samples, with PX4's lagging velocity."""
    rng = np.random.default_rng(3)
    noisy = P + rng.normal(0.0, 0.02, P.shape)
    out, s = _smooth(noisy, V, T)
    settled = slice(500, None)
    assert np.allclose(s.noise, 0.02, rtol=0.2), s.noise
    raw, smoothed = _rms(noisy[settled] - P[settled]), _rms(out[settled] - P[settled])
    assert smoothed < 0.7 * raw, (smoothed, raw)
    assert s.restarts == 0


def test_white_noise_with_exact_velocity_is_cut_to_a_third():
    """The stub's case: the velocity is the vehicle's own (plus its 3 cm/s noise), the position
    carries 2 cm of white noise, the vehicle manoeuvres at up to 2 m/s^2."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 40.0, 1.0 / 30.0)
    truth = np.c_[2.0 * np.sin(0.5 * t), 1.5 * np.cos(0.3 * t), 0.2 * t]
    vel = np.c_[np.cos(0.5 * t), -0.45 * np.sin(0.3 * t), np.full_like(t, 0.2)]
    out, s = _smooth(truth + rng.normal(0.0, 0.02, truth.shape), vel + rng.normal(0.0, 0.03, vel.shape), t)
    settled = slice(300, None)
    assert _rms(out[settled] - truth[settled]) < 0.35 * 0.02


def test_a_jump_and_a_gap_are_taken_at_once():
    """An estimator reset (the position jumps 1 m) and a 1 s gap: the sample comes out as it is."""
    rng = np.random.default_rng(5)
    s = PositionSmoother()
    t = 0.0
    for _ in range(3 * MIN_SAMPLES):
        t += 0.02
        s.update(rng.normal(0.0, 0.02, 3), np.zeros(3), t)
    assert s.gain().max() < 0.5  # smoothing by now
    jumped = np.array([1.0, 0.0, 0.0])
    assert np.array_equal(s.update(jumped, np.zeros(3), t + 0.02), jumped)
    later = np.array([1.0, 2.0, 0.0])
    assert np.array_equal(s.update(later, np.zeros(3), t + 1.1), later)
    assert s.restarts == 2


def test_vehicle_state_smooths_stamped_poses_only():
    """Through VehicleState: a repeated stamp (ODOMETRY and LOCAL_POSITION_NED of one estimator
    sample) keeps the first; an unstamped pose is taken as it is."""
    vs = VehicleState(1)
    vs.update_local_position((1.0, 2.0, -3.0), (0.0, 0.0, 0.0), 1000)
    vs.update_local_position((1.5, 2.0, -3.0), (0.0, 0.0, 0.0), 1000)
    assert vs.p_ned.tolist() == [1.0, 2.0, -3.0]
    vs.update_local_position((4.0, 5.0, -6.0), (0.0, 0.0, 0.0), 0)
    assert vs.p_ned.tolist() == [4.0, 5.0, -6.0]


@pytest.mark.parametrize("n", [1, 10])
def test_noise_estimate_needs_its_samples(n):
    """Until MIN_SAMPLES residuals are in, nothing is smoothed."""
    rng = np.random.default_rng(n)
    s = PositionSmoother()
    for k in range(n):
        p = rng.normal(0.0, 0.02, 3)
        assert np.array_equal(s.update(p, np.zeros(3), 0.02 * (k + 1)), p)


def test_the_px4_stubs_stream_passes_through_unchanged():
    """The stub's ``px4`` profile reports a velocity lagging its position as PX4's ODOMETRY does
    (sim_stub/physics.py, reported_response): its stream, sampled at ODOMETRY's 30 Hz over the
    recorded programme's steps, is as smooth as PX4's and passes through as it is."""
    from commander import identify as ident
    from sim_stub import PROFILES
    from sim_stub import fit_response as fr
    from sim_stub.physics import Physics

    rec = ident.load_step_recording(fr.DATA / fr.STEP_DIR)
    ph = Physics(np.array([[0.0, 0.0, 100.0]]), np.zeros(1), PROFILES["px4"], seed=0)
    ph.ground[:] = -1e9
    ph.frozen[:] = False
    dt, every = 0.01, 3  # physics at 100 Hz, a sample every third step (~30 Hz)
    grid = np.arange(rec.t_sp[0], rec.t_sp[0] + 80.0, dt)
    idx = np.clip(np.searchsorted(rec.t_sp, grid, side="right") - 1, 0, None)
    t, p, v = [], [], []
    for k, i in enumerate(idx):
        vx, vy, vz, _ = rec.sp[i]
        ph.v_cmd[0] = (vy, vx, -vz)
        ph.step(dt)
        if k % every == 0:
            t.append(grid[k])
            p.append(ph.pos[0].copy())
            v.append(ph.reported_velocity()[0].copy())
    p, v, t = np.array(p), np.array(v), np.array(t)
    assert np.abs(v - np.gradient(p, t, axis=0)).max() > 0.2  # the reported velocity does lag
    out, s = _smooth(p, v, t)
    assert np.array_equal(out, p)
    assert np.all(s.noise == 0.0) and s.restarts == 0
