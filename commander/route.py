"""The `route` trajectory: waypoints flown leg by leg, each leg at its own speed, with loiters.

The sharp path visits the waypoints (world ENU) in order, at each leg's constant speed, and rests
at a waypoint with a loiter. The reference is its trailing moving average over ``blend`` seconds,
as the polygon's: ``c(t) = (1/B) * integral of s over [t - t0 - B, t - t0]``. Its velocity is
``(s(t) - s(t - B)) / B``: continuous, and a convex combination of leg velocities, so it never
exceeds a leg's speed on any axis. Its acceleration is ``(v_s(t) - v_s(t - B)) / B`` with v_s
the sharp (piecewise-constant) velocity: the blend B is the smallest (>= ``min_blend``) for which
every pair of sharp velocities B apart differs by at most ``acceleration * B``, so the
acceleration bound holds exactly, however short the legs. A loiter of L seconds rests the sharp
path for L + B, so the reference holds the waypoint exactly for L seconds; it decelerates into
it and accelerates out over B each. Without a loiter the corner is cut (by about
speed * B / 8 * sqrt(2) at a right angle).

Yaw modes: ``fixed`` (one heading), ``track`` (the leg's heading, blended the same way, so the
yaw rate is bounded by ``yaw_rate_max`` exactly too; during a loiter the vehicle turns in place
to the next leg) and ``towards`` (each vehicle faces a point from its own desired position).
Headings are ENU (rad from east, counter-clockwise) and add to the formation's slot headings.
Each leg may set its own mode (``leg_yaws``: commander/route_yaw.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from commander import piecewise, route_yaw
from commander.route_yaw import YAW_MODES, YawMode

DEFAULT_ACCELERATION = 1.0  # m/s^2: a third of PX4's MPC_ACC_HOR default, room for the feedback
MIN_BLEND = 1.0  # s


@dataclass(frozen=True)
class Route:
    """Waypoints ``points`` (m, 3) ENU, ``speeds`` (m - 1) per leg, ``loiters`` (m) s per waypoint."""

    points: tuple[tuple[float, float, float], ...]
    speeds: tuple[float, ...]
    loiters: tuple[float, ...]
    acceleration: float = DEFAULT_ACCELERATION
    yaw_mode: str = "fixed"
    yaw_fixed: float = 0.0
    yaw_point: tuple[float, float, float] | None = None
    yaw_rate_max: float = math.inf
    start_time: float = 0.0
    min_blend: float = MIN_BLEND
    # each leg's yaw mode (leg k flown to waypoint k + 1), None: the route's for every leg
    leg_yaws: tuple[YawMode, ...] | None = None
    blend: float = field(init=False)
    yaw_window: float = field(init=False)  # s, the per-leg modes' blend (route_yaw.window)
    arrivals: np.ndarray = field(init=False, repr=False, compare=False)  # sharp arrival time per waypoint
    _knots: np.ndarray = field(init=False, repr=False, compare=False)
    _pts: np.ndarray = field(init=False, repr=False, compare=False)
    _prim: np.ndarray = field(init=False, repr=False, compare=False)
    _ybreaks: np.ndarray = field(init=False, repr=False, compare=False)
    _yvals: np.ndarray = field(init=False, repr=False, compare=False)
    _yprim: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.yaw_mode not in YAW_MODES:
            raise ValueError(f"yaw mode must be one of {YAW_MODES}, got {self.yaw_mode!r}")
        p = np.asarray(self.points, float)
        if len(p) < 2 or len(self.speeds) != len(p) - 1 or len(self.loiters) != len(p):
            raise ValueError("a route needs m >= 2 points, m - 1 speeds and m loiters")
        vmax = max(self.speeds)
        cap = max(self.min_blend, 2 * vmax / self.acceleration)  # any blend >= 2 max|v| / a meets |a|
        if self.leg_yaws is not None and len(self.leg_yaws) != len(p) - 1:
            raise ValueError(f"{len(self.leg_yaws)} leg yaw modes for {len(p) - 1} legs")
        b = self._smallest_blend(self.yaw_mode == "track" and self.leg_yaws is None, 10 * cap)
        if b is None:  # the track turns faster on average than yaw_rate_max: bound |a| only
            b = self._smallest_blend(False, 2 * cap)  # (swarm check reports the yaw rate)
            assert b is not None
        object.__setattr__(self, "blend", b)
        knots, pts, yb, yv = self._layout(b)
        object.__setattr__(self, "_knots", knots)
        object.__setattr__(self, "_pts", pts)
        object.__setattr__(self, "_prim", piecewise.primitive_table(knots, pts))
        object.__setattr__(self, "_ybreaks", yb)
        object.__setattr__(self, "_yvals", yv)
        object.__setattr__(self, "_yprim", np.concatenate([[0.0], np.cumsum(yv[:-1] * np.diff(yb))]))
        w = b if self.leg_yaws is None else route_yaw.window(self.leg_yaws, yv, p, b, self.yaw_rate_max)
        object.__setattr__(self, "yaw_window", w)

    def _smallest_blend(self, with_yaw: bool, cap: float) -> float | None:
        """The smallest blend (to 5 %) from min_blend up whose window meets the bounds, None above
        cap: 5 % steps, as the peak difference is not monotone in the window once it spans several
        short legs."""
        b = self.min_blend
        while b <= cap * 1.05:
            knots, pts, yb, yv = self._layout(b)
            need = _peak_step(*_velocity_segments(knots, pts), b) / self.acceleration
            if with_yaw:
                need = max(need, _peak_step(*_step_segments(yb, yv), b) / self.yaw_rate_max)
            if need <= b * (1 + 1e-9):
                return b
            b = min(need, 1.05 * b)
        return None

    # ------------------------------------------------------------------ the sharp path
    def _layout(self, b: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Knots/points of the sharp path for blend b, and the sharp track heading's steps."""
        p = np.asarray(self.points, float)
        heads = _leg_headings(p)
        t = float(self.loiters[0])
        knots, pts = [0.0], [p[0]]
        if t > 0:
            knots.append(t)
            pts.append(p[0])
        ybreaks, yvals = [0.0], [heads[0]]
        arrivals = [0.0]
        for k in range(1, len(p)):
            t += float(np.linalg.norm(p[k] - p[k - 1])) / self.speeds[k - 1]
            knots.append(t)
            pts.append(p[k])
            arrivals.append(t)
            loiter = float(self.loiters[k])
            if k < len(p) - 1:
                ybreaks.append(t + (0.5 * (b + loiter) if loiter > 0 else 0.0))
                yvals.append(heads[k])
                if loiter > 0:
                    t += loiter + b
                    knots.append(t)
                    pts.append(p[k])
            elif loiter > 0:
                t += loiter
                knots.append(t)
                pts.append(p[k])
        object.__setattr__(self, "arrivals", np.asarray(arrivals))
        return np.asarray(knots), np.asarray(pts), np.asarray(ybreaks), np.asarray(yvals)

    @property
    def duration(self) -> float:
        """Time from which the reference rests at the last waypoint."""
        return self.start_time + float(self._knots[-1]) + self.blend

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(np.asarray(self.points, float), axis=0), axis=1).sum())

    def hold_windows(self) -> list[tuple[int, float, float]]:
        """(waypoint, t_from, t_to) of every loiter at an intermediate waypoint: the reference rests there."""
        out = []
        for k in range(1, len(self.points) - 1):
            if self.loiters[k] > 0:
                t0 = self.start_time + float(self.arrivals[k]) + self.blend
                out.append((k, t0, t0 + float(self.loiters[k])))
        return out

    def _primitive(self, s: np.ndarray) -> np.ndarray:
        return piecewise.primitive(s, self._knots, self._pts, self._prim)

    def _sharp(self, s: np.ndarray) -> np.ndarray:
        return piecewise.sharp(s, self._knots, self._pts)

    def position(self, t: np.ndarray) -> np.ndarray:
        s = np.asarray(t, float) - self.start_time
        return (self._primitive(s) - self._primitive(s - self.blend)) / self.blend

    def velocity(self, t: np.ndarray) -> np.ndarray:
        s = np.asarray(t, float) - self.start_time
        return (self._sharp(s) - self._sharp(s - self.blend)) / self.blend

    # ------------------------------------------------------------------------- yaw
    def _yaw_primitive(self, s: np.ndarray) -> np.ndarray:
        yb, yv, yp = self._ybreaks, self._yvals, self._yprim
        j = np.clip(np.searchsorted(yb, s, side="right") - 1, 0, len(yb) - 1)
        return yp[j] + yv[j] * (s - yb[j])

    def yaw(self, t: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Headings (..., n) at times t (...), for vehicles at desired ``positions`` (..., n, 3)."""
        t = np.asarray(t, float)
        shape = positions.shape[:-1]
        if self.leg_yaws is not None:
            return route_yaw.blended(self.leg_yaws, self._yvals, self._ybreaks, self.yaw_window,
                                     t - self.start_time, positions)
        if self.yaw_mode == "fixed":
            return np.full(shape, self.yaw_fixed)
        if self.yaw_mode == "towards":
            assert self.yaw_point is not None
            d = np.asarray(self.yaw_point, float) - positions
            return np.arctan2(d[..., 1], d[..., 0])
        s = t - self.start_time
        y = (self._yaw_primitive(s) - self._yaw_primitive(s - self.blend)) / self.blend
        return np.broadcast_to(y[..., None], shape).copy()


def _leg_headings(p: np.ndarray) -> np.ndarray:
    """Unwrapped ENU heading of each leg (a vertical leg keeps its neighbour's; the turn is the short one)."""
    d = np.diff(p, axis=0)
    horiz = np.hypot(d[:, 0], d[:, 1]) > 1e-6
    raw = np.arctan2(d[:, 1], d[:, 0])
    if not horiz.any():
        return np.zeros(len(d))
    first = int(np.argmax(horiz))
    out = np.empty(len(d))
    prev = raw[first]
    for k in range(len(d)):
        if horiz[k]:
            prev = prev + (raw[k] - prev + math.pi) % (2 * math.pi) - math.pi
        out[k] = prev
    return out


def _velocity_segments(knots: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sharp velocity as segments (start, end, value): at rest before and after the path."""
    v = np.diff(pts, axis=0) / np.diff(knots)[:, None]
    start = np.concatenate([[-np.inf], knots])
    end = np.concatenate([knots, [np.inf]])
    return start, end, np.vstack([np.zeros(3), v, np.zeros(3)])


def _step_segments(breaks: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A step signal (value j from breaks[j] on, the first also before) as segments."""
    start = np.concatenate([[-np.inf], breaks[1:]])
    end = np.concatenate([breaks[1:], [np.inf]])
    return start, end, np.asarray(values, float).reshape(len(breaks), -1)


def _peak_step(start: np.ndarray, end: np.ndarray, values: np.ndarray, b: float) -> float:
    """max |y(t) - y(t - b)| of a piecewise-constant y (segment j: values[j] on [start[j], end[j])):
    over the pairs (i, j) for which some t has t - b in segment i and t in segment j."""
    lo = np.maximum(start[None, :], start[:, None] + b)  # [i, j]
    hi = np.minimum(end[None, :], end[:, None] + b)
    diff = np.linalg.norm(values[None, :, :] - values[:, None, :], axis=-1)
    ok = lo < hi
    return float(diff[ok].max()) if ok.any() else 0.0
