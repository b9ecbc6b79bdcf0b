"""Position smoothing with the vehicle's own velocity, at the noise level the stream shows.

A pose that carries white noise puts that noise into every setpoint: the Net-MPC answers a
2 cm jitter as if it were a 2 cm error. The autopilot sends its velocity with each position, so
the position between samples is known far better than each sample: a complementary Kalman
filter (one per axis) integrates the velocity and pulls towards each measured position with
the gain that the noise of the stream calls for.

That noise is measured on the stream itself, not taken from the covariance the autopilot
reports: PX4's covariance is the estimate's absolute uncertainty (sigma ~0.2 m in SITL), while
its samples are smooth to a millimetre. The residual ``r_k = dp_k - (v_k + v_{k-1}) dt / 2``
of white position noise (variance R) and of an integration error w has
``E[r_k r_{k-1}] = -R`` (plus w's own lag-one covariance): a negative lag-one autocovariance is
the signature of white noise, and its size is R. The integration error is not white: PX4's
velocity lags its position, so w runs in one direction for many samples. Its variance per
sample, Q, is therefore taken from the sum S of the last M residuals, ``E[S^2] = 2R + M Q`` for
a white w and larger for a persistent one, so that the filter follows a lagging velocity's
error as fast as it grows. Smooth streams (PX4's: lag-one autocorrelation
+0.92 on the shared step responses) give R = 0, and the filter passes every sample through
unchanged. Steady-state gain of the random walk + noise filter, from Q and R:
``P = (Q + sqrt(Q^2 + 4 Q R)) / 2``, ``K = P / (P + R)``, and never below ``dt / TAU_MAX``.

A jump (an estimator reset, a teleported test vehicle) or a gap in the stream is taken as it
comes: the filter restarts on the sample, so smoothing never holds a vehicle where it was.
"""

from __future__ import annotations

import math

import numpy as np

WINDOW = 10.0  # s: the noise statistics' memory (an exponential average)
SPAN = 8  # M: residuals summed for the integration error (about a quarter second at 30 Hz)
MIN_SAMPLES = 60  # samples before the statistics are trusted (pass-through until then)
MAX_GAP = 0.5  # s: a longer gap between samples restarts the filter
# s: the longest time constant the filter may have. Q is not identifiable when it is far below R
# (a 10 s window measures R to a few per cent, more than all of Q): this bounds what a velocity
# error can build up in the smoothed position to this much of it
TAU_MAX = 0.5
JUMP_SIGMAS = 8.0  # an innovation this many standard deviations out (and > JUMP_MIN) is a jump
JUMP_MIN = 0.3  # m


class _Axis:
    """One axis's filter state and noise statistics (plain floats: it runs once per message)."""

    __slots__ = ("p", "raw", "v", "r", "ring", "total", "c0", "c1", "cs")

    def __init__(self, p: float, v: float) -> None:
        self.p = self.raw = p
        self.v = v
        self.r = math.nan  # the previous residual (NaN: none since the restart)
        self.ring = [0.0] * SPAN  # the last SPAN residuals
        self.total = 0.0  # their sum
        self.c0 = self.c1 = self.cs = 0.0  # E[r^2], E[r_k r_(k-1)], E[S^2]

    def restart(self, p: float, v: float) -> None:
        self.p = self.raw = p
        self.v = v
        self.r = math.nan

    def noise_var(self, trusted: bool) -> float:
        return max(-self.c1, 0.0) if trusted else 0.0

    def gain(self, trusted: bool, dt: float) -> float:
        r = self.noise_var(trusted)
        if r == 0.0:
            return 1.0
        q = max(self.cs - 2.0 * r, 0.0) / SPAN
        pp = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
        return max(pp / (pp + r), min(1.0, dt / TAU_MAX))


class PositionSmoother:
    """The smoothed local position of one vehicle from its (position, velocity, stamp) samples."""

    def __init__(self) -> None:
        self.p: np.ndarray | None = None  # smoothed position at the last stamp
        self._axes: list[_Axis] = []
        self._t = 0.0
        self.samples = 0
        self.restarts = 0

    @property
    def noise(self) -> np.ndarray:
        """Per-axis std (m) of the white position noise measured on the stream (0 until trusted)."""
        trusted = self.samples >= MIN_SAMPLES
        return np.sqrt([ax.noise_var(trusted) for ax in self._axes] or [0.0, 0.0, 0.0])

    def gain(self, dt: float = 0.02) -> np.ndarray:
        """Per-axis steady-state Kalman gain at sample interval dt (1: the sample as it is)."""
        trusted = self.samples >= MIN_SAMPLES
        return np.array([ax.gain(trusted, dt) for ax in self._axes] or [1.0, 1.0, 1.0])

    def update(self, p: np.ndarray, v: np.ndarray, t: float) -> np.ndarray:
        """Take a sample (local position p and velocity v, m and m/s, stamped t s on the vehicle's
        clock) and return the smoothed position at t. A sample at the stamp already taken changes
        nothing (two messages of one estimator update)."""
        dt = t - self._t
        if self.p is not None and dt == 0.0:
            return self.p
        pl, vl = p.tolist(), v.tolist()
        if self.p is None or not 0.0 < dt <= MAX_GAP:
            return self._restart(p, pl, vl, t)
        steps = [0.5 * (vk + ax.v) * dt for ax, vk in zip(self._axes, vl)]
        for ax, pk, step in zip(self._axes, pl, steps):
            innov = pk - ax.p - step
            if abs(innov) > JUMP_MIN and abs(innov) > JUMP_SIGMAS * math.sqrt(ax.c0):
                return self._restart(p, pl, vl, t)  # (its residual is not noise: kept out of the statistics)
        a = min(1.0, dt / WINDOW)
        slot = self.samples % SPAN
        self.samples += 1
        trusted = self.samples >= MIN_SAMPLES
        out = []
        for ax, pk, vk, step in zip(self._axes, pl, vl, steps):
            r = pk - ax.raw - step
            ax.c0 += a * (r * r - ax.c0)
            if ax.r == ax.r:  # (not NaN)
                ax.c1 += a * (r * ax.r - ax.c1)
            ax.r = r
            ax.total += r - ax.ring[slot]
            ax.ring[slot] = r
            if self.samples >= SPAN:
                ax.cs += a * (ax.total * ax.total - ax.cs)
            k = ax.gain(trusted, dt)
            ax.p = pk if k == 1.0 else ax.p + step + k * (pk - ax.p - step)
            ax.raw, ax.v = pk, vk
            out.append(ax.p)
        self._t = t
        self.p = np.array(out)
        return self.p

    def _restart(self, p: np.ndarray, pl: list[float], vl: list[float], t: float) -> np.ndarray:
        if self.p is None:
            self._axes = [_Axis(pk, vk) for pk, vk in zip(pl, vl)]
        else:
            self.restarts += 1
            for ax, pk, vk in zip(self._axes, pl, vl):
                ax.restart(pk, vk)
        self.p, self._t = p, t
        return p
