"""The realistic profile's chain in process (benchmarks/realistic_loop.py: the stub's physics, noise
and gusts, the commander's smoother, estimator and Net-MPC, 50 ms each way): measuring the period's
mean velocity, with the profile's noise and a disturbance fast enough for its gusts, takes the
chain's true error down from what the latest velocity sample gave (docs/flying.md, "The realistic
chain's error")."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from benchutil import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
realistic_loop = load_benchmark("realistic_loop")

RESPONSE = ROOT / "missions" / "responses" / "stub-realistic.yaml"
CHAIN = ROOT / "missions" / "square_chain.yaml"
HEXAGON = ROOT / "missions" / "hexagon.yaml"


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



def test_the_hexagon_holds_within_1_5_cm_with_the_up_columns_disturbance_and_the_steadier_smoother() -> None:
    """The realistic hexagon's hold: its vertical error is each horizontal axis's (the same noise and
    gusts). The up column's faster disturbance (half its own stability edge on the chain) and the
    smoother's Q taken only above its estimate's noise bring the 3-D RMS under 1.5 cm
    (docs/flying.md, "The realistic hexagon's vertical error")."""
    opt = realistic_loop.Options(seconds=25.0, t0=5.0, settle=5.0)
    shipped = realistic_loop.run(realistic_loop.load(HEXAGON, RESPONSE), opt)
    # the up column with the horizontal columns' numbers, and Q as measured
    plain = realistic_loop.run(realistic_loop.load(HEXAGON, RESPONSE, ["estimator.z_disturbance_std=0.15"]),
                                dataclasses.replace(opt, q_sigmas=0.0))

    def vertical(r: dict) -> float:
        return float(np.sqrt(np.mean(r["rms_axis"][:, 2] ** 2)))

    print(f"3-D RMS {shipped['rms3']:.4f} m (plain {plain['rms3']:.4f}), "
          f"vertical {vertical(shipped):.4f} m "
          f"(plain {vertical(plain):.4f}), max {shipped['max']:.4f} m")
    assert vertical(shipped) < 0.9 * vertical(plain)
    assert shipped["rms3"] < 0.95 * plain["rms3"]
    assert shipped["rms3"] < 0.015 and shipped["max"] < 0.05
