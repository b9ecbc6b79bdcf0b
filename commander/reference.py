"""Formation and trajectory references over the MPC horizon (vectorised over time and vehicles).

A desired pose of vehicle i at time t is the trajectory point c(t) (the real or virtual
leader's reference) plus the vehicle's formation slot offset o_i(t), world ENU, with the slot's
heading: ``p_i(t) = c(t) + o_i(t)``. Slot offsets are expressed in the world frame (they do not
turn with the path), so a "static" formation keeps its shape and orientation in space; that is
what the paper's figures show for the chain and the hexagon.

The feed-forward input is the *secant* twist between consecutive horizon samples,
``v_k = (p_{k+1} - p_k) / Ts`` and ``w_k = (0, 0, (yaw_{k+1} - yaw_k) / Ts)``: with the exact
discrete kinematics (dq.step, exact=True) and constant heading, applying it reproduces the
reference samples exactly, so a perfectly tracking swarm pays zero deviation cost. It equals the
time derivative of the reference at the mid-step up to O(Ts^2 * jerk).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from commander import dq, piecewise
from commander.route import Route


# ------------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class Hover:
    """Constant point (scenario 1: the hexagon's centre at 10 m)."""

    point: tuple[float, float, float] = (0.0, 0.0, 10.0)

    def position(self, t: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.point, float), (*np.shape(t), 3)).copy()

    def velocity(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((*np.shape(t), 3))


@dataclass(frozen=True)
class Climb:
    """Constant velocity from ``start`` (scenario 3: virtual leader climbing at v_z = 1 m/s).

    ``z_max`` (optional) stops the climb there (a hard stop: velocity steps to zero).
    """

    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_vec: tuple[float, float, float] = (0.0, 0.0, 1.0)
    z_max: float | None = None

    def _stop(self) -> float:
        vz = self.velocity_vec[2]
        if self.z_max is not None and vz > 0:
            return max(0.0, (self.z_max - self.start[2]) / vz)
        return math.inf

    def position(self, t: np.ndarray) -> np.ndarray:
        tau = np.clip(np.asarray(t, float), 0.0, self._stop())
        return np.asarray(self.start, float) + tau[..., None] * np.asarray(self.velocity_vec, float)

    def velocity(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        moving = (t >= 0) & (t < self._stop())
        return np.where(moving[..., None], np.asarray(self.velocity_vec, float), 0.0)


@dataclass(frozen=True)
class Polygon:
    """Closed polygon flown at constant speed, corners blended by a moving average.

    The sharp path ``s(u)`` visits ``vertices`` in order at constant speed (one lap per
    ``period`` seconds, ``laps`` laps), rests at the first vertex before it starts and at the
    last point after it ends. The reference is its trailing moving average over ``blend``
    seconds: ``c(t) = (1/blend) * integral of s over [t - t0 - blend, t - t0]`` (t0 =
    ``start_time``). That gives a continuous, piecewise-linear velocity: the vehicle starts
    from rest, reaches the cruise speed after ``blend`` s, turns each corner within ``blend``
    s (acceleration |dv|/blend), and stops smoothly. The corner is cut by about
    speed * blend / 8 * sqrt(2) for a right angle.
    """

    vertices: tuple[tuple[float, float, float], ...]
    period: float
    laps: float = 1.0
    blend: float = 4.0
    start_time: float = 0.0
    _knots: np.ndarray = field(init=False, repr=False, compare=False)
    _points: np.ndarray = field(init=False, repr=False, compare=False)
    _prim: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, float)
        loop = np.vstack([v, v[:1]])
        seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
        per = float(self.period)
        # Knots of one lap at constant speed, then repeated for the number of laps.
        lap_knots = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum() * per
        n_full = int(math.floor(self.laps))
        knots, pts = [0.0], [loop[0]]
        for lap in range(n_full):
            knots += list(lap * per + lap_knots[1:])
            pts += list(loop[1:])
        frac = self.laps - n_full
        if frac > 1e-12:
            tend = n_full * per + frac * per
            for k in range(1, len(lap_knots)):
                tk = n_full * per + lap_knots[k]
                if tk < tend - 1e-12:
                    knots.append(tk)
                    pts.append(loop[k])
                else:
                    a = (tend - (n_full * per + lap_knots[k - 1])) / (lap_knots[k] - lap_knots[k - 1])
                    knots.append(tend)
                    pts.append(loop[k - 1] + a * (loop[k] - loop[k - 1]))
                    break
        kn, pt = np.asarray(knots), np.asarray(pts)
        object.__setattr__(self, "_knots", kn)
        object.__setattr__(self, "_points", pt)
        object.__setattr__(self, "_prim", piecewise.primitive_table(kn, pt))

    @property
    def duration(self) -> float:
        """Time at which the reference is at rest at the end."""
        return self.start_time + float(self._knots[-1]) + self.blend

    def _sharp(self, s: np.ndarray) -> np.ndarray:
        return piecewise.sharp(s, self._knots, self._points)

    def _primitive(self, s: np.ndarray) -> np.ndarray:
        return piecewise.primitive(s, self._knots, self._points, self._prim)

    def position(self, t: np.ndarray) -> np.ndarray:
        s = np.asarray(t, float) - self.start_time
        if self.blend <= 0:
            return self._sharp(s)
        return (self._primitive(s) - self._primitive(s - self.blend)) / self.blend

    def velocity(self, t: np.ndarray) -> np.ndarray:
        s = np.asarray(t, float) - self.start_time
        if self.blend <= 0:
            eps = 1e-6
            return (self._sharp(s + eps) - self._sharp(s - eps)) / (2 * eps)
        return (self._sharp(s) - self._sharp(s - self.blend)) / self.blend


Trajectory = Hover | Climb | Polygon | Route


# --------------------------------------------------------------------- formations
@dataclass(frozen=True)
class StaticFormation:
    """Fixed slot offsets (n, 3) from the trajectory point and fixed headings (n,)."""

    offsets: np.ndarray
    yaws: np.ndarray

    def offset(self, t: np.ndarray) -> np.ndarray:
        o = np.asarray(self.offsets, float)
        return np.broadcast_to(o, (*np.shape(t), *o.shape)).copy()

    def offset_rate(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((*np.shape(t), *np.shape(self.offsets)))

    def yaw(self, t: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.yaws, float), (*np.shape(t), len(self.yaws))).copy()


@dataclass(frozen=True)
class CircleFormation:
    """Vehicles on a horizontal circle of time-varying diameter around the trajectory point.

    Diameter ``A(t) = mean + amplitude * sin(2 pi t / period)``; angle of vehicle i
    ``theta_i(t) = rate * t - phases[i]`` (the paper's ``0.25 t - 2 pi (i-1)/n``); offset
    ``(A(t)/2) (cos theta_i, sin theta_i, 0) + (0, 0, z_offset)``. Headings fixed (level).
    """

    n: int
    diameter_mean: float
    diameter_amplitude: float = 0.0
    diameter_period: float = 1.0
    rate: float = 0.25
    phases: np.ndarray | None = None
    z_offset: float = 0.0
    yaws: np.ndarray | None = None

    def _phases(self) -> np.ndarray:
        if self.phases is None:
            return 2 * np.pi * np.arange(self.n) / self.n
        return np.asarray(self.phases, float)

    def diameter(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        return self.diameter_mean + self.diameter_amplitude * np.sin(2 * np.pi * t / self.diameter_period)

    def diameter_rate(self, t: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / self.diameter_period
        return self.diameter_amplitude * w * np.cos(w * np.asarray(t, float))

    def angle(self, t: np.ndarray) -> np.ndarray:
        return self.rate * np.asarray(t, float)[..., None] - self._phases()

    def offset(self, t: np.ndarray) -> np.ndarray:
        th = self.angle(t)
        r = 0.5 * self.diameter(t)[..., None]
        z = np.full_like(th, self.z_offset)
        return np.stack([r * np.cos(th), r * np.sin(th), z], axis=-1)

    def offset_rate(self, t: np.ndarray) -> np.ndarray:
        th = self.angle(t)
        r = 0.5 * self.diameter(t)[..., None]
        rd = 0.5 * self.diameter_rate(t)[..., None]
        return np.stack(
            [rd * np.cos(th) - r * self.rate * np.sin(th), rd * np.sin(th) + r * self.rate * np.cos(th),
             np.zeros_like(th)],
            axis=-1,
        )

    def yaw(self, t: np.ndarray) -> np.ndarray:
        y = np.zeros(self.n) if self.yaws is None else np.asarray(self.yaws, float)
        return np.broadcast_to(y, (*np.shape(t), self.n)).copy()


Formation = StaticFormation | CircleFormation


class Slots(Protocol):
    """What a reference needs of a formation: a Formation, or a schedule of them
    (commander.transition.Schedule)."""

    def offset(self, t: np.ndarray) -> np.ndarray: ...

    def offset_rate(self, t: np.ndarray) -> np.ndarray: ...

    def yaw(self, t: np.ndarray) -> np.ndarray: ...


# ---------------------------------------------------------------------- reference
@dataclass(frozen=True)
class Reference:
    """Desired poses of every vehicle: trajectory point + formation slot."""

    formation: Slots
    trajectory: Trajectory

    def positions(self, t: np.ndarray) -> np.ndarray:
        """Desired positions (..., n, 3) at times t (...)."""
        t = np.asarray(t, float)
        return self.trajectory.position(t)[..., None, :] + self.formation.offset(t)

    def velocities(self, t: np.ndarray) -> np.ndarray:
        """Analytic time derivative of positions() (..., n, 3)."""
        t = np.asarray(t, float)
        return self.trajectory.velocity(t)[..., None, :] + self.formation.offset_rate(t)

    def yaws(self, t: np.ndarray) -> np.ndarray:
        """Slot headings (..., n); a route's heading (its yaw mode) adds to them."""
        t = np.asarray(t, float)
        y = self.formation.yaw(t)
        heading = getattr(self.trajectory, "yaw", None)  # (a Route's, or a schedule with routes)
        if heading is not None:
            y = y + heading(t, self.positions(t))
        return y

    def poses(self, t: np.ndarray) -> np.ndarray:
        """Desired unit DQs (..., n, 8)."""
        return dq.from_position_yaw(self.positions(t), self.yaws(t))

    def horizon(self, t: float, horizon: int, ts: float) -> tuple[np.ndarray, np.ndarray]:
        """x_ref (n, H+1, 8) at t + k ts (k = 0..H) and the secant feed-forward u_ref (n, H, 6)."""
        times = t + ts * np.arange(horizon + 1)
        p = self.positions(times)  # (H+1, n, 3)
        y = self.yaws(times)  # (H+1, n)
        x_ref = dq.from_position_yaw(p, y).transpose(1, 0, 2)
        v = np.diff(p, axis=0) / ts
        dyaw = np.diff(y, axis=0)
        dyaw = (dyaw + np.pi) % (2 * np.pi) - np.pi
        w = np.zeros_like(v)
        w[..., 2] = dyaw / ts
        u_ref = np.concatenate([w, v], axis=-1).transpose(1, 0, 2)
        return np.ascontiguousarray(x_ref), np.ascontiguousarray(u_ref)


@dataclass(frozen=True)
class GroupedReference:
    """Desired poses of a swarm flown as groups (docs/missions.md, "Groups"): each group's
    vehicles follow their own Reference (trajectory + formation); ``index[g]`` are the mission's
    vehicle indices of group g, in the order of its Reference's slots. The groups only share
    the problem (and its separation), so there is no one trajectory or formation of the swarm:
    ``trajectory`` and ``formation`` are None (what a single-group tool looks for is not there)."""

    parts: tuple[Reference, ...]
    index: tuple[tuple[int, ...], ...]
    n: int
    trajectory: None = None
    formation: None = None

    def _gather(self, t: np.ndarray, each: str, tail: tuple[int, ...]) -> np.ndarray:
        t = np.asarray(t, float)
        out = np.empty((*t.shape, self.n, *tail))
        for ref, idx in zip(self.parts, self.index):
            out[(slice(None),) * t.ndim + (list(idx),)] = getattr(ref, each)(t)
        return out

    def positions(self, t: np.ndarray) -> np.ndarray:
        """Desired positions (..., n, 3) at times t (...)."""
        return self._gather(t, "positions", (3,))

    def velocities(self, t: np.ndarray) -> np.ndarray:
        """Analytic time derivative of positions() (..., n, 3)."""
        return self._gather(t, "velocities", (3,))

    def yaws(self, t: np.ndarray) -> np.ndarray:
        """Slot headings (..., n)."""
        return self._gather(t, "yaws", ())

    def poses(self, t: np.ndarray) -> np.ndarray:
        """Desired unit DQs (..., n, 8)."""
        return dq.from_position_yaw(self.positions(t), self.yaws(t))

    def horizon(self, t: float, horizon: int, ts: float) -> tuple[np.ndarray, np.ndarray]:
        """As Reference.horizon, over every group's vehicles."""
        return Reference.horizon(self, t, horizon, ts)  # type: ignore[arg-type]
