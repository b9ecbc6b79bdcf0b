"""The disturbance estimator's cost per control tick (commander.estimation).

    .venv/bin/python benchmarks/estimator.py [--repeats 7] [--updates 200] [--n 6 50 100]

Two figures per swarm size n:
- one ``AxisEstimator.update`` for n vehicles sharing one model (the px4 profile's order-2 xy model
  with its 0.114 s dead time), the unit the Net-MPC's tick pays per distinct axis model;
- one ``SwarmEstimator.update`` of all four twist columns with the px4 profile's models (three
  filters: xy for 2n rows, z and yaw for n each), what a tick pays in total.

Each repeat times ``--updates`` consecutive updates on noisy measurements (4 % of them missing) and
reports the mean per update; the line printed is the median and min-max over the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from commander.estimation import AxisEstimator, EstimatorSpec, SwarmEstimator
from sim_stub.config import PX4_XY, PX4_YAW, PX4_Z

SPEC = EstimatorSpec(enabled=True)


def _per_update(step: Callable[[int], None], updates: int) -> float:
    step(0)  # first call fills the matrix cache
    t0 = time.perf_counter()
    for k in range(updates):
        step(k)
    return (time.perf_counter() - t0) / updates


def bench_axis(n: int, updates: int, rng: np.random.Generator) -> float:
    f = AxisEstimator(PX4_XY, n, SPEC)
    u = rng.uniform(-2, 2, (updates, n))
    y = u + rng.normal(0, 0.1, (updates, n))
    y[rng.random(y.shape) < 0.04] = np.nan
    age = rng.uniform(0.0, 0.1, (updates, n))
    return _per_update(lambda k: f.update(u[k], y[k], age[k], 0.2), updates)


def bench_swarm(n: int, updates: int, rng: np.random.Generator) -> float:
    est = SwarmEstimator([(PX4_XY, PX4_XY, PX4_Z, PX4_YAW)] * n, SPEC)
    u = rng.uniform(-2, 2, (updates, n, 4))
    y = u + rng.normal(0, 0.1, (updates, n, 4))
    y[rng.random(y.shape) < 0.04] = np.nan
    age = rng.uniform(0.0, 0.1, (updates, n))
    return _per_update(lambda k: est.update(u[k], y[k], age[k], 0.2), updates)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--n", type=int, nargs="+", default=[6, 50, 100])
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"per update, median [min-max] over {a.repeats} repeats of {a.updates} updates (microseconds)")
    for name, fn in (("AxisEstimator (one model, n rows)", bench_axis),
                     ("SwarmEstimator (px4 models, 4 columns)", bench_swarm)):
        for n in a.n:
            t = [fn(n, a.updates, rng) * 1e6 for _ in range(a.repeats)]
            print(f"{name:40s} n = {n:3d}: {statistics.median(t):7.1f} [{min(t):.1f}-{max(t):.1f}]")


if __name__ == "__main__":
    main()
