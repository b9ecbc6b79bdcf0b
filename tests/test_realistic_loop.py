"""The realistic profile in process (benchmarks/realistic_loop.py: the stub's physics, noise and
gusts, the commander's smoother, estimator and Net-MPC, 50 ms each way). The shipped response file's
estimator measures the period's raw samples and tracks the position (docs/flying.md, "The realistic
hexagon's error"): against the period's mean velocity of the smoothed position it holds the hexagon
and the chain closer, and both beat the latest velocity sample."""

from __future__ import annotations

from pathlib import Path

from benchutil import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
realistic_loop = load_benchmark("realistic_loop")

RESPONSE = ROOT / "missions" / "responses" / "stub-realistic.yaml"
CHAIN = ROOT / "missions" / "square_chain.yaml"
HEXAGON = ROOT / "missions" / "hexagon.yaml"
# the estimator before it tracked the position: the smoothed position's increment, the up column at
# half of its own edge then
PERIOD_MEAN = ["estimator.measurement=period_mean", "estimator.velocity_std=0.2",
               "estimator.z_disturbance_std=0.35"]


def test_the_period_mean_velocity_holds_the_noisy_chain_closer_than_the_latest_sample() -> None:
    opt = realistic_loop.Options(seconds=30.0)
    mean = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE, PERIOD_MEAN), opt)
    # the estimator as it was first: the latest sample, the defaults' noise and disturbance
    latest = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE, [
        "estimator.measurement=sample", "estimator.measurement_std=0.1",
        "estimator.disturbance_std=0.1", "estimator.velocity_std=0.2"]), opt)
    print(f"true 3-D RMS: period mean {mean['rms3']:.4f} m, latest sample {latest['rms3']:.4f} m")
    assert mean["rms3"] < 0.8 * latest["rms3"]
    assert mean["rms3"] < 0.02


def test_the_tracked_position_holds_the_hexagon_closer_than_the_period_mean() -> None:
    """The hold, seeds 0 and 1: 1.37 / 1.30 cm against 1.55 / 1.49 cm over 45 s (the docs' table)."""
    opt = realistic_loop.Options(seconds=25.0, t0=5.0, settle=5.0)
    shipped = realistic_loop.run(realistic_loop.load(HEXAGON, RESPONSE), opt)
    mean = realistic_loop.run(realistic_loop.load(HEXAGON, RESPONSE, PERIOD_MEAN), opt)
    print(f"true 3-D RMS: tracked {shipped['rms3']:.4f} m (velocity error {shipped['v_err']:.4f} m/s), "
          f"period mean {mean['rms3']:.4f} m ({mean['v_err']:.4f} m/s)")
    assert shipped["rms3"] < 0.93 * mean["rms3"]
    assert shipped["v_err"] < 0.8 * mean["v_err"]  # the estimator's velocity: the raw samples' mean
    assert shipped["rms3"] < 0.015 and shipped["max"] < 0.05
