"""benchmarks/output_modes.py's split of a hold's error: the static part (each vehicle's mean, where
its measured pose puts it: the quantised origins) and the dynamic part (the telemetry noise the loop
let through), which docs/flying.md's hexagon comparison of the two output modes rests on."""

from __future__ import annotations

import numpy as np
import pytest
from benchutil import load_benchmark

output_modes = load_benchmark("output_modes")


def test_the_hold_error_splits_into_each_vehicles_offset_and_what_moves() -> None:
    rng = np.random.default_rng(3)
    ticks, n = 400, 6
    desired = np.tile(rng.uniform(-2.0, 2.0, (1, n, 3)), (ticks, 1, 1))
    bias = rng.normal(0.0, 0.003, (1, n, 3))  # measured minus true: the quantised origins
    noise = rng.normal(0.0, 0.002, (ticks, n, 3))
    measured_err = 0.5 * noise  # the loop follows half of the noise ...
    truth = desired - bias - measured_err  # ... and puts the measured pose on the slot
    measured = truth + bias + noise
    parts = output_modes.hold_parts(measured, truth, desired)
    e_true = truth - desired
    total = np.sqrt(np.mean(np.sum(e_true**2, axis=-1)))
    assert parts["true_static"] ** 2 + parts["true_dynamic"] ** 2 == pytest.approx(total**2)
    assert parts["true_static"] == pytest.approx(np.sqrt(np.mean(np.sum(bias[0] ** 2, axis=-1))), rel=0.05)
    assert parts["measured_minus_true_static"] == pytest.approx(parts["true_static"], rel=0.05)
    assert parts["measured_minus_true_dynamic"] == pytest.approx(0.002 * np.sqrt(3), rel=0.05)
    assert parts["passed"] == pytest.approx(0.5, rel=0.05)
