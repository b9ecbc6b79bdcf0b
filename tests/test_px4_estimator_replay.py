"""benchmarks/px4_estimator_replay.py's noise bound: a white noise is found at its own size, a smooth
velocity carries next to none (the bound the px4 response file's measurement_std rests on)."""

from __future__ import annotations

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
