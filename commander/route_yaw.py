"""A route's yaw modes (docs/missions.md, "Routes"): the route's own and each leg's.

A waypoint's `yaw` sets the mode of the leg flown *to* it (as its `speed` does), over the route's
`yaw` for the legs without one: ``fixed`` (one heading), ``track`` (the leg's heading) or
``towards`` (each vehicle faces a point from its own desired position). With per-leg modes the
heading is leg 0's, then each next leg's blended in from the moment the route's track heading
would turn to it (the leg's start, or the middle of a loiter) over a window W with the quintic
smoothstep: ``y = y + s((t - break_j) / W) wrap(h_j - y)``. So the heading and the yaw rate are
continuous across legs (s' = 0 at both ends of each window), and W is the smallest window, from
the route's position blend up, for which the largest turn between two legs, at the smoothstep's
peak rate 15/8, stays within ``yaw_rate_max`` (a towards leg's turn is taken at its waypoint;
its own rate, near the point, is what `swarm check` measures).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

YAW_MODES = ("fixed", "track", "towards")


@dataclass(frozen=True)
class YawMode:
    """One leg's (or the route's) yaw mode: ``yaw`` for fixed (ENU rad), ``point`` for towards."""

    mode: str = "fixed"
    yaw: float = 0.0
    point: tuple[float, float, float] | None = None


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


def heading(m: YawMode, track: float, positions: np.ndarray) -> np.ndarray:
    """The heading (..., n) of mode ``m`` for vehicles at ``positions`` (..., n, 3); ``track``: the leg's."""
    shape = np.shape(positions)[:-1]
    if m.mode == "fixed":
        return np.full(shape, m.yaw)
    if m.mode == "track":
        return np.full(shape, track)
    assert m.point is not None
    d = np.asarray(m.point, float) - positions
    return np.arctan2(d[..., 1], d[..., 0])


def window(modes: tuple[YawMode, ...], tracks: np.ndarray, points: np.ndarray, blend: float,
           yaw_rate_max: float) -> float:
    """W: the route's blend, or longer so that the largest turn between two consecutive legs (taken
    at the waypoint between them) peaks within yaw_rate_max."""
    from commander.transition import PEAK_RATE  # (transition imports the references, and they routes)

    turn = 0.0
    for j in range(1, len(modes)):
        at = np.asarray(points[j], float)[None]
        a = heading(modes[j - 1], float(tracks[j - 1]), at)
        b = heading(modes[j], float(tracks[j]), at)
        turn = max(turn, float(np.abs(_wrap(b - a)).max()))
    if not math.isfinite(yaw_rate_max) or yaw_rate_max <= 0:
        return blend
    return max(blend, PEAK_RATE * turn / yaw_rate_max)


def blended(modes: tuple[YawMode, ...], tracks: np.ndarray, breaks: np.ndarray, w: float, s: np.ndarray,
            positions: np.ndarray) -> np.ndarray:
    """Headings (..., n) at sharp-path times ``s`` (...): leg 0's, then leg j's blended in from
    ``breaks[j]`` over ``w``."""
    from commander.transition import smoothstep

    y = heading(modes[0], float(tracks[0]), positions)
    for j in range(1, len(modes)):
        sj, _ = smoothstep((np.asarray(s, float) - breaks[j]) / w)
        y = y + sj[..., None] * _wrap(heading(modes[j], float(tracks[j]), positions) - y)
    return y


def parse(ctx: Any, sec: Any, path: str, origin: tuple[float, float, float] | None) -> YawMode:
    """A `yaw` section ({mode, yaw | point}) at ``path`` (the route's `trajectory.yaw` or a
    waypoint's `...waypoints[k].yaw`); ``point``: a waypoint's coordinates, lat/lon or ENU."""
    from commander.mission import _waypoint

    yaw = ctx.section(sec, path, ("mode", "yaw", "point"), required=("mode",))
    mode = ctx.string(yaw, "mode", path, choices=YAW_MODES)
    for k, only in (("yaw", "fixed"), ("point", "towards")):
        if k in yaw and mode != only:
            raise ctx.fail(f"{path}.{k}", f"only with mode: {only}")
    fixed = ctx.number(yaw, "yaw", path, 0.0)
    point = None
    if mode == "towards":
        if "point" not in yaw:
            raise ctx.fail(f"{path}.point", "missing (mode: towards faces a point)")
        point, pd = _waypoint(ctx, yaw["point"], f"{path}.point", origin)
        for k in ("speed", "loiter", "yaw"):
            if isinstance(pd, Mapping) and k in pd:
                raise ctx.fail(f"{path}.point.{k}", "only for waypoints")
    return YawMode(mode, fixed, point)
