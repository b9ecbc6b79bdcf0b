"""benchmarks/px4_estimator_replay.py: its noise bound (a white noise is found at its own size, a
smooth velocity carries next to none), its drift and setpoint averages, and its verdict on the real
PX4 recordings: the px4 response file predicts PX4's position best."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from benchutil import load_benchmark

replay = load_benchmark("px4_estimator_replay")


def test_the_white_noise_bound_finds_white_noise_and_not_a_smooth_velocity() -> None:
    t = np.arange(0.0, 60.0, 1.0 / 30.0)
    smooth = np.column_stack([np.sin(0.5 * t), 0.8 * np.cos(0.3 * t)])
    noise = np.random.default_rng(0).normal(0.0, 0.01, smooth.shape)
    assert np.all(replay.white_noise_bound(smooth) < 1e-4)
    assert np.allclose(replay.white_noise_bound(smooth + noise), 0.01, rtol=0.05)


def test_the_recorded_odometry_velocity_is_smooth() -> None:
    s = replay.load_csv(replay.DATA / "setpoints.csv", replay.DATA / "odometry.csv.gz")
    assert np.all(replay.white_noise_bound(s.rec.vel_odo[s.usable]) < 0.01)


def test_the_px4_response_file_predicts_px4s_position_best_on_both_recordings() -> None:
    """On the real step responses and the real hexagon flight, the shipped file's model and estimator
    predict PX4's position 3 s ahead closer than the latest ODOMETRY sample with the estimator's
    defaults, and than the position-derived fit (the stub's model) measured the same way."""
    data = {d: replay.load(d) for d in ("step", "hexagon")}
    shipped, spec, measurement = replay.response_file()
    assert measurement == "period_mean"
    odometry = replay.CANDIDATES[0]
    position = next(c for c in replay.CANDIDATES if c.name == "position2")
    (file_row,) = replay.table(data, [shipped], [measurement], [spec])
    (sample_row,) = replay.table(data, [odometry], ["sample"], [replay.EstimatorSpec()])
    (position_row,) = replay.table(data, [position], [measurement], [spec])
    for d in data:
        assert file_row.errors[d][1] < 0.8 * sample_row.errors[d][1]
    assert file_row.mean_3s < position_row.mean_3s
    assert file_row.errors["hexagon"][1] < position_row.errors["hexagon"][1]


def test_held_mean_averages_the_held_setpoints_over_each_interval() -> None:
    t_sp = np.array([0.0, 1.0, 1.5])
    sp = np.array([[1.0], [3.0], [0.0]])
    out = replay.held_mean(t_sp, sp, np.array([-1.0, 0.0, 0.5, 1.25, 2.0]))
    assert np.allclose(out[:, 0], [0.0, 1.0, (0.5 * 1.0 + 0.25 * 3.0) / 0.75, (0.25 * 3.0) / 0.75])


def test_the_drift_from_the_velocity_is_measured_within_each_stretch_of_samples() -> None:
    t = np.concatenate([np.arange(0.0, 10.0, 0.02), np.arange(40.0, 50.0, 0.02)])  # a 30 s gap
    v = np.column_stack([np.ones_like(t), np.zeros_like(t), np.zeros_like(t)])
    pos = np.column_stack([t, 0.05 * t, np.zeros_like(t)])  # x follows v; y creeps 5 cm/s
    rec = SimpleNamespace(t=t, pos=pos, vel_odo=v)
    drift = replay.drift_from_velocity(SimpleNamespace(rec=rec, usable=np.ones(len(t), bool)))
    assert np.allclose(drift, [0.0, 0.05 * (50.0 - 0.02 - 40.0), 0.0], atol=1e-9)
