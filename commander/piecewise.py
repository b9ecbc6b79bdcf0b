"""A piecewise-linear path of points over a parameter s, and its integral: the polygon's and the
route's corner smoothing is a moving average of the path, the difference of two primitives."""

from __future__ import annotations

import numpy as np


def primitive_table(knots: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(K, 3) integral_0^s of the path at each knot (trapezoids: exact, the path is linear)."""
    return np.vstack([np.zeros(points.shape[1]), np.cumsum(0.5 * (points[1:] + points[:-1])
                                                           * np.diff(knots)[:, None], axis=0)])


def sharp(s: np.ndarray, knots: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 3) the path at ``s``, held at its ends."""
    s = np.asarray(s, float)
    return np.stack([np.interp(s, knots, points[:, a]) for a in range(points.shape[1])], axis=-1)


def primitive(s: np.ndarray, knots: np.ndarray, points: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(..., 3) integral_0^s of ``sharp``, continued linearly beyond the ends (``table``:
    primitive_table)."""
    s = np.asarray(s, float)
    sc = np.clip(s, knots[0], knots[-1])
    j = np.clip(np.searchsorted(knots, sc, side="right") - 1, 0, len(knots) - 2)
    h = (sc - knots[j])[..., None]
    slope = (points[j + 1] - points[j]) / (knots[j + 1] - knots[j])[..., None]
    inside = table[j] + points[j] * h + 0.5 * slope * h * h
    before = np.minimum(s - knots[0], 0.0)[..., None] * points[0]
    after = np.maximum(s - knots[-1], 0.0)[..., None] * points[-1]
    return inside + before + after
