"""The attitude mode's velocity measurement: each vehicle's mean velocity over the last period.

In attitude mode the Net-MPC's command is an acceleration, so the estimator's velocity feeds the
command directly: the noise of one telemetry velocity sample (2 cm/s on the stub's thrust profile,
one sample of the six a period brings) became the hover's error. Measured on the hexagon's hover:
8-9 mm RMS per axis of true error with the sampled velocity, 1-1.5 mm with the true velocity given
to the estimator (docs/flying.md, "The estimator's velocity in attitude mode"). The smoothed position
(links/smoothing.py) already integrates every velocity sample and pulls toward every position
sample, so its increment over the period is the period's mean velocity, all samples used: the
estimator takes it as the velocity at the middle of the period (exact for a constant
acceleration), through its measurement age.

A vehicle with no previous position, an interval far from one period or an increment that is no
velocity (a position reset: farther than ``JUMP`` from the sampled velocity) is measured by its
sampled velocity instead, at its own age.
"""

from __future__ import annotations

import numpy as np

JUMP = 1.0  # m/s: an increment this far from the sampled velocity is a reset, not a motion


class PeriodVelocity:
    """Mean velocities over the last period of n vehicles from their successive positions."""

    def __init__(self, n: int, ts: float) -> None:
        self.ts = ts
        self._p = np.full((n, 3), np.nan)  # the last positions (m) and when they were measured (s)
        self._t = np.full(n, np.nan)

    def measure(self, now: float, position: np.ndarray, velocity: np.ndarray, age: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """(velocity (n, 3), age (n,)) for the estimator, from the positions (n, 3) measured ``age``
        (n,) s before ``now`` and the sampled velocities (n, 3)."""
        p = np.asarray(position, float)
        v = np.asarray(velocity, float)
        age = np.asarray(age, float)
        t = now - age
        span = t - self._t
        with np.errstate(invalid="ignore"):
            ok = (np.isfinite(p).all(axis=1) & np.isfinite(self._p).all(axis=1)
                  & (span >= 0.5 * self.ts) & (span <= 2.0 * self.ts))
            mean = (p - self._p) / np.where(ok, span, 1.0)[:, None]
            ok &= ~(np.abs(mean - v) > JUMP).any(axis=1)
        fresh = np.isfinite(p).all(axis=1) & np.isfinite(t)
        self._p = np.where(fresh[:, None], p, np.nan)
        self._t = np.where(fresh, t, np.nan)
        return np.where(ok[:, None], mean, v), np.where(ok, age + 0.5 * np.where(ok, span, 0.0), age)
