"""Velocity-response state and disturbance estimation, per vehicle and axis (offset-free Net-MPC).

A real autopilot answers a velocity setpoint through a lag, a gain below 1 and a dead time
(``identify.AxisModel``), and wind or a gain deficit leave a steady offset that a model without a
disturbance cannot remove. For one axis of one vehicle the discrete model at period ``ts`` is::

    x = [f, (s), u_{k-1}, ..., u_{k-L}]        fast pole, slow pole (order 2 only), delay line
    x_{k+1} = A x_k + B u_k + E d_k             u_k: the command held over [t_k, t_k + ts)
    v_k     = C x_k                             v_k: the vehicle's velocity at t_k

This is the exact zero-order-hold discretisation of identify's continuous model, the dead time
included: ``delay = m ts + theta`` splits each period's delayed command between two past commands
(the delay line holds the last ``L = ceil(delay / ts)`` commands, newest first), so the dead time is
not rounded to whole periods. The disturbance d (constant in the prediction) enters the fast pole:

- ``velocity_bias`` (m/s): a velocity added to the fast pole's target, ``f' = (g_f u_d + d - f) / tau``:
  in steady state ``v = gain u + d``; a constant wind drift or the deficit ``(gain_true - gain) u``.
- ``acceleration`` (m/s^2): an acceleration on the fast pole, ``f' = (g_f u_d - f) / tau + d``:
  in steady state ``v = gain u + tau d``. Needs ``tau > 0``.

The contract for the Net-MPC is ``response_matrices(model, ts, kind) -> (A, B, E, C)`` with the
state above; ``mean_velocity_matrices`` gives the period's mean velocity (the position increment
over ts) in the same state. ``acc_max`` is not linear and is not in those matrices; the filter
below limits its predicted velocity changes to it.

``AxisEstimator`` is the Kalman filter of that model augmented with d, for n vehicles sharing one
AxisModel, vectorised: one update is a fixed handful of numpy operations whatever n is. The delay
line holds commands that were sent, so it is known exactly and carries no covariance: the
covariance is over (poles, d) only. ``SwarmEstimator`` groups a mission's (vehicle, axis) pairs by
model and runs one AxisEstimator per group.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from commander.identify import AxisModel

if TYPE_CHECKING:
    from commander.mission import Mission

KINDS = ("velocity_bias", "acceleration")
# what the estimator measures each tick: the latest velocity sample, the period's mean velocity
# (commander.period_velocity: the smoothed position's increment, every sample of the period used),
# or the period's raw samples, position and velocity (their means: the filter then tracks the
# position too, and the Net-MPC starts from its estimate, not from the smoothed pose)
MEASUREMENTS = ("sample", "period_mean", "position")
# d's random walk by kind, per sqrt(s). A velocity bias of 0.1 m/s/sqrt(s) follows a 3 m/s wind
# step on the realistic hexagon back under 5 cm in 1.9 s (0.05: 2.4-3.0 s) and holds it as well
# (docs/stub.md, "Wind steps"); an acceleration (attitude mode) is tuned on its own (docs/flying.md).
DISTURBANCE_STD = {"velocity_bias": 0.1, "acceleration": 0.05}
_TAU_MIN = 1e-9  # s: tau 0 (instantaneous) is evaluated as this, so exp(-t / tau) is 0 for t > 0
# A measured position this far from the estimate (and this many of its standard deviations) is a
# jump, an estimator reset or a teleported vehicle: the position restarts on it, as the smoother
# does (links/smoothing.py), so the filter never holds a vehicle where it was
POSITION_JUMP = 0.3  # m
POSITION_JUMP_SIGMAS = 8.0
_EPS = 1e-9


@dataclass(frozen=True)
class EstimatorSpec:
    """The estimator's settings (the mission's `estimator` section, docs/missions.md).

    Translation in m/s; the yaw axis uses the same numbers in rad/s."""

    enabled: bool = False  # a mission turns it on by default when it has a vehicle_response
    kind: str = "velocity_bias"  # velocity_bias (d in m/s) | acceleration (d in m/s^2)
    measurement_std: float = 0.1  # m/s, noise of one measured velocity
    velocity_std: float = 0.2  # m/s per sqrt(s), random walk of the actual velocity around the model
    # (m/s or m/s^2) per sqrt(s), random walk of d; None: the kind's (DISTURBANCE_STD)
    disturbance_std: float | None = None
    disturbance_max: float = 2.0  # m/s or m/s^2: |d| is clipped to this; its prior std is a third of it
    max_age: float = 0.25  # s: an older measurement is not used (that update only predicts)
    gate: float = 4.0  # innovations are clipped to this many standard deviations
    # sample | period_mean | position; None: period_mean in attitude mode, sample in velocity mode
    measurement: str | None = None
    # rad/s and rad/s per sqrt(s): the yaw rate's own noise and disturbance (None: the numbers above)
    yaw_measurement_std: float | None = None
    yaw_disturbance_std: float | None = None
    # m/s and m/s per sqrt(s): the up column's own (None: the numbers above). The realistic chain's
    # vertical loop stays stable with a disturbance several times faster than its horizontal one,
    # which the square moves (docs/flying.md, "The realistic hexagon's vertical error")
    z_measurement_std: float | None = None
    z_disturbance_std: float | None = None

    def for_yaw(self) -> EstimatorSpec:
        """The settings of the yaw-rate column: its own numbers where given."""
        return self._with(self.yaw_measurement_std, self.yaw_disturbance_std)

    def for_z(self) -> EstimatorSpec:
        """The settings of the up column: its own numbers where given."""
        return self._with(self.z_measurement_std, self.z_disturbance_std)

    def for_column(self, column: int) -> EstimatorSpec:
        """The settings of twist column 0 east, 1 north, 2 up, 3 yaw rate."""
        return self.for_yaw() if column == 3 else self.for_z() if column == 2 else self

    def _with(self, measurement_std: float | None, disturbance_std: float | None) -> EstimatorSpec:
        return replace(self,
                       measurement_std=self.measurement_std if measurement_std is None else measurement_std,
                       disturbance_std=self.disturbance_std if disturbance_std is None else disturbance_std)

    def period_mean(self, attitude: bool) -> bool:
        """Whether the estimator measures the period's mean velocity (the mode's default if unset)."""
        return attitude if self.measurement is None else self.measurement == "period_mean"

    @property
    def tracks_position(self) -> bool:
        """Whether the translation filters measure and estimate the position (``position``)."""
        return self.measurement == "position"

    @property
    def d_std(self) -> float:
        return DISTURBANCE_STD[self.kind] if self.disturbance_std is None else self.disturbance_std


# ---------------------------------------------------------------- the model's matrices
def delay_split(delay: float, ts: float) -> tuple[int, float, int]:
    """(m, theta, L): delay = m ts + theta with 0 <= theta < ts, and the delay line's length L."""
    m = int(math.floor(delay / ts + _EPS))
    theta = delay - m * ts
    if theta < _EPS * ts:
        theta = 0.0
    return m, theta, m + (theta > 0.0)


def _poles(model: AxisModel, kind: str) -> list[tuple[float, float, float]]:
    """(input gain c, tau, disturbance gain e) of each pole: p' = (c u_d + e d - p) / tau."""
    if kind not in KINDS:
        raise ValueError(f"unknown disturbance kind {kind!r} (kinds: {', '.join(KINDS)})")
    if kind == "acceleration" and model.tau <= 0.0:
        raise ValueError("an acceleration disturbance needs a velocity lag (tau > 0)")
    e = 1.0 if kind == "velocity_bias" else model.tau
    out = [(model.gain * (1.0 - model.slow_share), model.tau, e)]
    if model.order == 2:
        out.append((model.gain * model.slow_share, model.tau_slow, 0.0))
    return out


def _line_split(model: AxisModel, period: float, line: int) -> tuple[int, float]:
    """(m, theta) of ``delay_split`` at ``period``, a delay longer than the line covers cut to
    ``line`` periods (the commands older than the line are not kept)."""
    m, theta, need = delay_split(model.delay, period)
    return (line, 0.0) if need > line else (m, theta)


def _pole_rows(model: AxisModel, kind: str, period: float, line: int, s: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The poles at t_k + s (s (k,) in [0, period]) from the state at t_k: (Ax (k, P, nx), Bu (k, P),
    Ed (k, P)) with p(t_k + s) = Ax x_k + Bu u_k + Ed d. Periods before this one are taken as long as
    this one; a delay longer than the line covers is cut to ``line`` periods."""
    poles = _poles(model, kind)
    npol = len(poles)
    m, theta = _line_split(model, period, line)
    s = np.asarray(s, float)
    ax = np.zeros((len(s), npol, npol + line))
    bu = np.zeros((len(s), npol))
    ed = np.zeros((len(s), npol))
    s_b = np.maximum(s - theta, 0.0)  # time on u_{k-m}; before it, up to theta, on u_{k-m-1}
    for j, (c, tau, e) in enumerate(poles):
        t = max(tau, _TAU_MIN)
        alpha = np.exp(-s / t)
        ax[:, j, j] = alpha
        if theta > 0.0:
            ax[:, j, npol + m] += c * (np.exp(-s_b / t) - alpha)
        w_b = c * (1.0 - np.exp(-s_b / t))
        if m == 0:
            bu[:, j] = w_b
        else:
            ax[:, j, npol + m - 1] += w_b
        ed[:, j] = e * (1.0 - alpha)
    return ax, bu, ed


def _increment_rows(model: AxisModel, kind: str, period: float, line: int, s: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The position increment over [t_k, t_k + s] from the state at t_k, the integral of the poles
    of ``_pole_rows``: (Ix (k, nx), Iu (k,), Id (k,)) with p(t_k + s) - p(t_k) = Ix x_k + Iu u_k + Id d.
    At s = ts it is ts times ``mean_velocity_matrices``."""
    poles = _poles(model, kind)
    npol = len(poles)
    m, theta = _line_split(model, period, line)
    s = np.asarray(s, float)
    ix = np.zeros((len(s), npol + line))
    iu = np.zeros(len(s))
    idd = np.zeros(len(s))
    s_b = np.maximum(s - theta, 0.0)
    for j, (c, tau, e) in enumerate(poles):
        t = max(tau, _TAU_MIN)
        i_alpha = t * (1.0 - np.exp(-s / t))  # integral of exp(-r / tau) over [0, s]
        i_b = np.minimum(s, theta) + t * (1.0 - np.exp(-s_b / t))  # of exp(-max(r - theta, 0) / tau)
        ix[:, j] += i_alpha
        if theta > 0.0:
            ix[:, npol + m] += c * (i_b - i_alpha)
        if m == 0:
            iu += c * (s - i_b)
        else:
            ix[:, npol + m - 1] += c * (s - i_b)
        idd += e * (s - i_alpha)
    return ix, iu, idd


def _line_length(model: AxisModel, ts: float) -> int:
    return delay_split(model.delay, ts)[2]


def _period(model: AxisModel, kind: str, period: float, line: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    npol = 1 + (model.order == 2)
    nx = npol + line
    ax, bu, ed = _pole_rows(model, kind, period, line, np.array([period]))
    a = np.zeros((nx, nx))
    b = np.zeros((nx, 1))
    e = np.zeros((nx, 1))
    a[:npol] = ax[0]
    b[:npol, 0] = bu[0]
    e[:npol, 0] = ed[0]
    if line:
        b[npol, 0] = 1.0  # the command just held enters the line ...
        for i in range(1, line):
            a[npol + i, npol + i - 1] = 1.0  # ... and every older one moves down
    c = np.zeros((1, nx))
    c[0, :npol] = 1.0
    return a, b, e, c


def response_matrices(model: AxisModel, ts: float, kind: str = "velocity_bias"
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The Net-MPC's prediction model of one axis: (A (nx, nx), B (nx, 1), E (nx, 1), C (1, nx)).

    x_{k+1} = A x_k + B u_k + E d,  v_k = C x_k, with x = [fast pole, slow pole (order 2 only),
    u_{k-1}, ..., u_{k-L}], L = ceil(delay / ts); u_k the command held over [t_k, t_k + ts), v_k the
    velocity at t_k, d the disturbance of `kind` (constant over the horizon). The paper's kinematics
    (``AxisModel()``) is nx = 1, A = 0, B = 1, C = 1: v_{k+1} = u_k (+ d). An estimator's state (x, d)
    at the current tick is the prediction's initial state."""
    if ts <= 0:
        raise ValueError(f"ts must be > 0, got {ts}")
    return _period(model, kind, ts, _line_length(model, ts))


def mean_velocity_matrices(model: AxisModel, ts: float, kind: str = "velocity_bias"
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Cm (1, nx), Dm (1, 1), Em (1, 1)): the mean velocity over [t_k, t_k + ts) is
    Cm x_k + Dm u_k + Em d, in the state of ``response_matrices``; ts times it is the position
    increment, which the sampled velocity v_k = C x_k does not give when the velocity lags."""
    poles = _poles(model, kind)
    npol = len(poles)
    m, theta, line = delay_split(model.delay, ts)
    cm = np.zeros((1, npol + line))
    dm = np.zeros((1, 1))
    em = np.zeros((1, 1))
    rest = ts - theta
    for j, (c, tau, e) in enumerate(poles):
        t = max(tau, _TAU_MIN)
        i_alpha = t * (1.0 - math.exp(-ts / t))  # integral of exp(-r / tau) over [0, ts)
        cm[0, j] = i_alpha / ts
        if theta > 0.0:
            i_a = theta - t * math.exp(-rest / t) + t * math.exp(-ts / t)
            cm[0, npol + m] += c * i_a / ts
        i_b = rest - t * (1.0 - math.exp(-rest / t))
        if m == 0:
            dm[0, 0] += c * i_b / ts
        else:
            cm[0, npol + m - 1] += c * i_b / ts
        em[0, 0] += e * (ts - i_alpha) / ts
    return cm, dm, em


# ---------------------------------------------------------------------- the filter
class AxisEstimator:
    """Kalman filter of one AxisModel's state and a disturbance d for n vehicles (one axis each).

    Each control tick ``update(u, y, age, dt)`` is given the command u held over the period just
    ended (length dt), the measured velocity y and its age (s before now); it corrects the state of
    the previous tick with y (the measurement taken ``dt - age`` into the period, through the
    model's own propagation over that part), then predicts to now. A NaN y, or one older than
    ``spec.max_age``, only predicts; an age beyond one period is taken as one period. Innovations are
    clipped to ``spec.gate`` standard deviations (a position jump in a differentiated velocity), and
    |d| to ``spec.disturbance_max``.

    The position p is carried too, the integral of the modelled velocity (``_increment_rows``); it
    is corrected where ``update`` is given a measured position (``position``, with its age and
    variance) and NaN until the first one. The covariance is over (poles, d, p): without a position
    measurement p's row never reaches the others, so the velocity filter is exactly as without it."""

    def __init__(self, model: AxisModel, n: int, spec: EstimatorSpec | None = None, ts: float = 0.2) -> None:
        self.model = model
        self.spec = spec or EstimatorSpec()
        self.kind = self.spec.kind
        self.ts = ts
        self.poles = 1 + (model.order == 2)
        self.line = _line_length(model, ts)
        self.nx = self.poles + self.line
        self.n = n
        self._cov_c = np.zeros(self.poles + 2)
        self._cov_c[: self.poles] = 1.0  # the velocity over (poles, d, p)
        self._cache: dict[float, tuple[np.ndarray, ...]] = {}
        _poles(model, self.kind)  # fail early on a kind the model cannot carry
        self.x = np.zeros((n, self.nx))
        self.d = np.zeros(n)
        self.p = np.full(n, np.nan)
        self.cov = np.zeros((n, self.poles + 2, self.poles + 2))
        self.reset(np.arange(n))

    # ------------------------------------------------------------------ read-outs
    @property
    def velocity(self) -> np.ndarray:
        """(n,) estimated actual velocity now."""
        return self.x[:, : self.poles].sum(axis=1)

    @property
    def velocity_std(self) -> np.ndarray:
        c = self._cov_c
        return np.sqrt(np.maximum(np.einsum("i,nij,j->n", c, self.cov, c), 0.0))

    @property
    def d_std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.cov[:, self.poles, self.poles], 0.0))

    @property
    def position(self) -> np.ndarray:
        """(n,) estimated position now (NaN: never measured since the last reset)."""
        return self.p

    @property
    def position_std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.cov[:, -1, -1], 0.0))

    def matrices(self, dt: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, E, C) of this filter's model at dt (default ts), the line length kept."""
        a, b, e, c = self._matrices(self.ts if dt is None else dt)[:4]
        return a, b, e, c

    # ---------------------------------------------------------------------- steps
    def reset(self, idx: Any, velocity: Any = None, command: Any = None, keep_disturbance: bool = False
              ) -> None:
        """Restart vehicles idx (index, indices or mask), e.g. when one rejoins, in the steady state of
        `velocity` (measured; None or NaN: unknown, 0 with a wide prior) with the delay line full of
        `command` (default: the command that holds that velocity). d restarts at 0, or with
        `keep_disturbance` at its last value (wind and a gain deficit outlast an absence); either way
        at its prior variance. An order-2 model cannot tell d from its slow pole within tau_slow, so
        a kept d spares a rejoining vehicle that slow reconvergence. The position restarts unknown:
        the next measured one sets it."""
        idx = np.atleast_1d(np.arange(self.n)[idx])
        v = np.broadcast_to(np.asarray(np.nan if velocity is None else velocity, float), idx.shape)
        known = np.isfinite(v)
        v = np.where(known, v, 0.0)
        m = self.model
        d = self.d[idx] if keep_disturbance else np.zeros(len(idx))
        dc = d * (1.0 if self.kind == "velocity_bias" else m.tau)  # d's share of the steady velocity
        u = (v - dc) / m.gain if command is None else np.broadcast_to(np.asarray(command, float), idx.shape)
        self.x[idx, 0] = m.gain * (1.0 - m.slow_share) * u + dc
        if self.poles == 2:
            self.x[idx, 1] = m.gain * m.slow_share * u
        self.x[idx, self.poles:] = u[:, None]
        if command is not None:  # the poles still add up to the measured velocity
            self.x[idx, 0] += v - self.x[idx, : self.poles].sum(axis=1)
        self.d[idx] = d
        self.p[idx] = np.nan
        sp = self.spec
        std_v = np.where(known, sp.measurement_std, 1.0)
        p0 = np.zeros((len(idx), self.poles + 2, self.poles + 2))
        p0[:, 0, 0] = std_v**2  # the split between the poles is uncertain too: each gets its own
        if self.poles == 2:
            p0[:, 1, 1] = (std_v * m.slow_share) ** 2
        p0[:, self.poles, self.poles] = (sp.disturbance_max / 3.0) ** 2
        self.cov[idx] = p0

    def _matrices(self, dt: float) -> tuple[np.ndarray, ...]:
        """(A, B, E, C, the covariance's dynamics F, and the position increment's Ix, Iu, Id) at dt."""
        key = round(float(dt), 6)
        hit = self._cache.get(key)
        if hit is None:
            a, b, e, c = _period(self.model, self.kind, key, self.line)
            p = self.poles
            f = np.zeros((p + 2, p + 2))  # the covariance's dynamics over (poles, d, p)
            f[:p, :p] = a[:p, :p]
            f[:p, p] = e[:p, 0]
            f[p, p] = 1.0
            ix, iu, idd = self._increments(key, np.array([key]))
            f[p + 1, :p] = ix[0, :p]
            f[p + 1, p] = idd[0]
            f[p + 1, p + 1] = 1.0
            if len(self._cache) > 64:
                self._cache.clear()
            hit = self._cache[key] = (a, b, e, c, f, ix[0], iu[0], idd[0])
        return hit

    def _limited(self, v: np.ndarray, dt: Any) -> np.ndarray:
        """The velocity v predicted dt after the current state, its change limited to acc_max dt
        (per axis: the model's limit is on the group's norm): saturated accelerations are then
        not taken for a disturbance, which would outlast them."""
        if not math.isfinite(self.model.acc_max):
            return v
        now = self.velocity
        step = self.model.acc_max * np.asarray(dt, float)
        return np.clip(v, now - step, now + step)

    def update(self, u: Any, y: Any, age: Any, dt: float, position: Any = None, position_age: Any = None,
               position_var: Any = None) -> np.ndarray:
        """One tick for every vehicle: u (n,) held over the last dt s, y (n,) measured velocity, age (n,)
        s; and, if given, the measured position (n,) m, its age (n,) s and variance (n,) m^2 (NaN: none).
        Returns the mask of vehicles whose velocity measurement was used."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        sp = self.spec
        p = self.poles
        u = np.broadcast_to(np.asarray(u, float), (self.n,))
        y = np.broadcast_to(np.asarray(y, float), (self.n,))
        age = np.broadcast_to(np.asarray(age, float), (self.n,))
        a, b, e, _, f, ix, iu, idd = self._matrices(dt)
        # --- correction: y was taken s = dt - age after the previous tick
        used = np.isfinite(y) & np.isfinite(age) & (age <= sp.max_age)
        s = np.clip(dt - np.where(used, age, 0.0), 0.0, dt)
        ax, bu, ed = _pole_rows(self.model, self.kind, dt, self.line, s)
        hx = ax.sum(axis=1)  # (n, nx)
        hd = ed.sum(axis=1)
        y_hat = np.einsum("ni,ni->n", hx, self.x) + bu.sum(axis=1) * u + hd * self.d
        y_hat = self._limited(y_hat, s)
        h = np.concatenate([hx[:, :p], hd[:, None], np.zeros((self.n, 1))], axis=1)  # over (poles, d, p)
        ph = (self.cov @ h[:, :, None])[:, :, 0]
        var = np.einsum("ni,ni->n", h, ph) + sp.measurement_std**2 + sp.velocity_std**2 * s
        lim = sp.gate * np.sqrt(var)
        nu = np.where(used, np.clip(np.where(used, y, 0.0) - y_hat, -lim, lim), 0.0)
        k = np.where(used[:, None], ph / var[:, None], 0.0)
        self._correct(k, nu, ph)
        if position is not None:
            self._correct_position(u, dt, position, position_age, position_var)
        # --- prediction to now
        self.p = self.p + self.x @ ix + u * iu + self.d * idd
        x = self.x @ a.T + u[:, None] * b[:, 0] + self.d[:, None] * e[:, 0]
        x[:, 0] = self._limited(x[:, 0] + x[:, 1:p].sum(axis=1), dt) - x[:, 1:p].sum(axis=1)
        self.x = x
        cov = f @ self.cov @ f.T
        q = sp.velocity_std**2  # the velocity's random walk, and what it does to the position
        cov[:, 0, 0] += q * dt
        cov[:, 0, p + 1] += q * dt**2 / 2.0
        cov[:, p + 1, 0] += q * dt**2 / 2.0
        cov[:, p + 1, p + 1] += q * dt**3 / 3.0
        cov[:, p, p] += sp.d_std**2 * dt
        self.cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        return used

    def _increments(self, period: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _increment_rows(self.model, self.kind, period, self.line, s)

    def _correct(self, k: np.ndarray, nu: np.ndarray, ph: np.ndarray) -> None:
        """The Kalman correction of (poles, d, p) by gain k (n, P+2), innovation nu (n,) and P h (n, P+2)."""
        p = self.poles
        self.x[:, :p] += k[:, :p] * nu[:, None]
        self.d = np.clip(self.d + k[:, p] * nu, -self.spec.disturbance_max, self.spec.disturbance_max)
        self.p = self.p + k[:, p + 1] * nu
        self.cov -= k[:, :, None] * ph[:, None, :]

    def _correct_position(self, u: np.ndarray, dt: float, position: Any, age: Any, var: Any) -> None:
        """Correct with the position measured ``age`` s before now (the end of the period of length
        dt), whose noise variance is ``var``. The first one, and a jump (POSITION_JUMP), set p."""
        sp, p = self.spec, self.poles
        z = np.broadcast_to(np.asarray(position, float), (self.n,))
        age = np.broadcast_to(np.asarray(age, float), (self.n,))
        r = np.broadcast_to(np.asarray(var, float), (self.n,))
        used = np.isfinite(z) & np.isfinite(age) & (age <= sp.max_age) & np.isfinite(r)
        s = np.clip(dt - np.where(used, age, 0.0), 0.0, dt)
        ix, iu, idd = self._increments(dt, s)
        rise = np.einsum("ni,ni->n", ix, self.x) + iu * u + idd * self.d  # p(s) - p(0)
        h = np.concatenate([ix[:, :p], idd[:, None], np.ones((self.n, 1))], axis=1)
        ph = (self.cov @ h[:, :, None])[:, :, 0]
        var = np.einsum("ni,ni->n", h, ph) + np.where(used, r, 1.0) + sp.velocity_std**2 * s**3 / 3.0
        nu = np.where(used, z - self.p - rise, 0.0)
        restart = used & (~np.isfinite(self.p) | ((np.abs(nu) > POSITION_JUMP)
                                                 & (np.abs(nu) > POSITION_JUMP_SIGMAS * np.sqrt(var))))
        ok = used & ~restart
        # (not gated: a position is no differentiated quantity, and one gated would hold the
        # vehicle back from where it is; an outlier beyond POSITION_JUMP is a restart)
        nu = np.where(ok, nu, 0.0)
        k = np.where(ok[:, None], ph / var[:, None], 0.0)
        self._correct(k, nu, ph)
        if restart.any():  # p(0) such that p(s) is the measurement, known to its noise
            self.p[restart] = (z - rise)[restart]
            self.cov[restart, p + 1, :] = 0.0
            self.cov[restart, :, p + 1] = 0.0
            self.cov[restart, p + 1, p + 1] = r[restart]


# ----------------------------------------------------------------------- the swarm
@dataclass(frozen=True)
class Group:
    """The (vehicle, column) pairs that share one AxisModel, and their filter (rows in that order)."""

    model: AxisModel
    vehicle: np.ndarray  # (r,) vehicle index
    column: np.ndarray  # (r,) twist column: 0 east, 1 north, 2 up, 3 yaw rate
    filter: AxisEstimator


class SwarmEstimator:
    """Every vehicle's four twist columns (world ENU: east, north, up, yaw rate), one AxisEstimator
    per distinct AxisModel (the px4 profile's models: three filters for any number of vehicles)."""

    def __init__(self, models: Sequence[Sequence[AxisModel]], spec: EstimatorSpec | None = None,
                 ts: float = 0.2) -> None:
        self.n = len(models)
        self.spec = spec or EstimatorSpec()
        # (model, yaw column, settings): the up column and the yaw rate may have their own noise
        # numbers (EstimatorSpec.for_column); translation columns whose settings agree share a filter
        pairs: dict[tuple[AxisModel, bool, EstimatorSpec], list[tuple[int, int]]] = {}
        specs = [self.spec.for_column(c) for c in range(4)]
        for i, row in enumerate(models):
            if len(row) != 4:
                raise ValueError(f"vehicle {i}: needs 4 axis models (east, north, up, yaw), got {len(row)}")
            for c, m in enumerate(row):
                pairs.setdefault((m, c == 3, specs[c]), []).append((i, c))
        self.groups = [Group(m, np.array([v for v, _ in vc]), np.array([c for _, c in vc]),
                             AxisEstimator(m, len(vc), spec, ts))
                       for (m, _, spec), vc in pairs.items()]

    @classmethod
    def for_mission(cls, mission: Mission) -> SwarmEstimator:
        """The mission's vehicles in its order, their `vehicle_response` models (or the paper's)."""
        resp = mission.response
        models = [resp.enu_axes(i) if resp is not None else (AxisModel(),) * 4 for i in mission.ids]
        return cls(models, mission.estimator, mission.ts)

    def _gather(self, name: str) -> np.ndarray:
        out = np.empty((self.n, 4))
        for g in self.groups:
            out[g.vehicle, g.column] = getattr(g.filter, name)
        return out

    @property
    def velocity(self) -> np.ndarray:
        """(n, 4) estimated actual twist now."""
        return self._gather("velocity")

    @property
    def velocity_std(self) -> np.ndarray:
        return self._gather("velocity_std")

    @property
    def d(self) -> np.ndarray:
        """(n, 4) disturbance per column (m/s or m/s^2; rad/s or rad/s^2 for yaw)."""
        return self._gather("d")

    @property
    def position(self) -> np.ndarray:
        """(n, 3) estimated position now, world ENU (NaN: not measured since the vehicle's reset)."""
        return self._gather("position")[:, :3]

    @property
    def d_std(self) -> np.ndarray:
        return self._gather("d_std")

    def update(self, u: Any, y: Any, age: Any, dt: float, position: Any = None, position_age: Any = None,
               position_var: Any = None) -> np.ndarray:
        """u, y (n, 4) command held over the last dt and measured twist; age a scalar, (n,) or (n, 4) s.
        If given, ``position`` (n, 3) world ENU m (NaN rows: none), its age (n,) s and noise variance
        (n, 3) m^2 correct the translation columns (``spec.tracks_position`` says whether to give it).
        Returns (n, 4) the mask of velocity measurements used."""
        u = np.asarray(u, float)
        y = np.asarray(y, float)
        age = np.asarray(age, float)
        age = np.broadcast_to(age[:, None] if age.ndim == 1 else age, (self.n, 4))
        used = np.zeros((self.n, 4), dtype=bool)
        for g in self.groups:
            v, c = g.vehicle, g.column
            extra: tuple = ()
            if position is not None and (c < 3).all():
                extra = (np.asarray(position, float)[v, c], np.asarray(position_age, float)[v],
                         np.asarray(position_var, float)[v, c])
            used[v, c] = g.filter.update(u[v, c], y[v, c], age[v, c], dt, *extra)
        return used

    def shift_disturbance(self, i: int, column: int, delta: float) -> None:
        """Add ``delta`` to vehicle index i's disturbance on twist ``column``: a known change of what
        every command gets (the attitude mode's hover thrust refined, commander/output.py)."""
        for g in self.groups:
            rows = np.nonzero((g.vehicle == i) & (g.column == column))[0]
            if len(rows):
                f = g.filter
                f.d[rows] = np.clip(f.d[rows] + delta, -f.spec.disturbance_max, f.spec.disturbance_max)

    def reset(self, i: int, velocity: Any = None, keep_disturbance: bool = False) -> None:
        """Restart vehicle index i (it left and rejoined), at its measured twist (4,) if known
        (AxisEstimator.reset)."""
        vel = np.full(4, np.nan) if velocity is None else np.broadcast_to(np.asarray(velocity, float), (4,))
        for g in self.groups:
            rows = np.nonzero(g.vehicle == i)[0]
            if len(rows):
                g.filter.reset(rows, vel[g.column[rows]], keep_disturbance=keep_disturbance)
