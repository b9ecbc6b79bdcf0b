"""The realistic profile's chain in process (benchmarks/realistic_loop.py: the stub's physics, noise
and gusts, the commander's smoother, estimator and Net-MPC, 50 ms each way): measuring the period's
mean velocity, with the profile's noise and a disturbance fast enough for its gusts, takes the
chain's true error down from what the latest velocity sample gave (docs/flying.md, "The realistic
chain's error")."""

from __future__ import annotations

from pathlib import Path

from benchutil import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
realistic_loop = load_benchmark("realistic_loop")

RESPONSE = ROOT / "missions" / "responses" / "stub-realistic.yaml"
CHAIN = ROOT / "missions" / "square_chain.yaml"


def test_the_period_mean_velocity_holds_the_noisy_chain_closer() -> None:
    opt = realistic_loop.Options(seconds=30.0)
    shipped = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE), opt)
    # the estimator as it was: the latest sample, the defaults' noise and disturbance
    latest = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE, [
        "estimator.measurement=sample", "estimator.measurement_std=0.1",
        "estimator.disturbance_std=0.1"]), opt)
    print(f"true 3-D RMS: period mean {shipped['rms3']:.4f} m, latest sample {latest['rms3']:.4f} m")
    assert shipped["rms3"] < 0.8 * latest["rms3"]
    assert shipped["rms3"] < 0.02
