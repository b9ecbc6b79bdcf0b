"""The realistic profile's chain in process (benchmarks/realistic_loop.py: the stub's physics, noise
and gusts, the commander's smoother, estimator and Net-MPC, 50 ms each way): measuring the period's
mean velocity, with the profile's noise and a disturbance fast enough for its gusts, takes the
chain's true error down from what the latest velocity sample gave (docs/flying.md, "The realistic
chain's error")."""

from __future__ import annotations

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


def test_the_up_columns_own_disturbance_holds_the_hexagon_lower() -> None:
    """The realistic hexagon's hold: its vertical error is each horizontal axis's (the same noise and
    gusts on every axis). The up column's faster disturbance (half of its own stability edge on the
    chain, where the horizontal one is held to half of the chain's horizontal edge) takes it below
    the horizontal axes' (docs/flying.md, "The realistic hexagon's vertical error")."""
    opt = realistic_loop.Options(seconds=25.0, t0=5.0, settle=5.0)
    shipped = realistic_loop.run(realistic_loop.load(HEXAGON, RESPONSE), opt)
    # the up column with the horizontal columns' numbers
    plain = realistic_loop.run(realistic_loop.load(HEXAGON, RESPONSE, ["estimator.z_disturbance_std=0.15"]),
                               opt)

    def vertical(r: dict) -> float:
        return float(np.sqrt(np.mean(r["rms_axis"][:, 2] ** 2)))

    def horizontal_axis(r: dict) -> float:
        return float(np.sqrt(np.mean(r["rms_axis"][:, :2] ** 2)))

    print(f"vertical RMS: own {vertical(shipped):.4f} m, shared {vertical(plain):.4f} m; "
          f"3-D {shipped['rms3']:.4f} / {plain['rms3']:.4f} m")
    assert vertical(shipped) < 0.93 * vertical(plain)
    assert vertical(shipped) < horizontal_axis(shipped)
    assert shipped["rms3"] < plain["rms3"] and shipped["max"] < 0.05
