"""A formation that scales: vehicles on a square grid, each linked to its (up to four) grid
neighbours, flying there from scattered starts on the ground. The graph is local (degree <= 4
whatever n), so each agent's local problem has the same size at 25 vehicles as at 1000."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from commander import dq


def grid_formation(n: int, spacing: float = 3.0, altitude: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """(adjacency (n, n), slots (n, 3)): n vehicles row by row on a grid ceil(sqrt(n)) wide,
    centred on the origin at ``altitude``, linked to their left/right/front/back neighbours."""
    if n < 1:
        raise ValueError(f"a grid of {n} vehicles")
    if spacing <= 0:
        raise ValueError(f"grid spacing {spacing} m: want > 0")
    cols = math.ceil(math.sqrt(n))
    r, c = np.divmod(np.arange(n), cols)
    rows = int(r.max()) + 1
    slots = np.stack([(c - (cols - 1) / 2) * spacing, (r - (rows - 1) / 2) * spacing,
                      np.full(n, altitude)], axis=1)
    adj = np.zeros((n, n))
    cell = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(r, c))}
    for i, (a, b) in enumerate(zip(r, c)):
        for j in (cell.get((int(a), int(b) + 1)), cell.get((int(a) + 1, int(b)))):
            if j is not None:
                adj[i, j] = adj[j, i] = 1.0
    return adj, slots


def scattered_start(slots: np.ndarray, spread: float = 1.5, gap: float = 2.0, seed: int = 0) -> np.ndarray:
    """(n, 8) poses on the ground (z = 0, yaw 0): points scattered over an area ``spread`` times
    the formation's footprint, no two closer than ``gap`` (m), each given the slot of the same
    rank (``rank_assign``: near its own position, as a swarm would share out the slots)."""
    n = slots.shape[0]
    rng = np.random.default_rng(seed)
    lo, hi = slots[:, :2].min(axis=0), slots[:, :2].max(axis=0)
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2 * spread, gap * math.sqrt(n) / 2)
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < n:
        tries += 1
        if tries > 200 * n:
            raise ValueError(f"cannot scatter {n} vehicles {gap} m apart over {2 * half} m; widen the spread")
        cand = mid + rng.uniform(-half, half, size=(max(n - len(pts), 1) * 2, 2))
        for c in cand:  # (rejection against the accepted ones, by a tree rebuilt per batch)
            if len(pts) == n:
                break
            if pts and cKDTree(np.array(pts)).query(c)[0] < gap:
                continue
            pts.append(c)
    p = np.zeros((n, 3))
    p[:, :2] = np.array(pts)[rank_assign(np.array(pts), slots[:, :2])]
    return dq.from_position_yaw(p, np.zeros(n))


def rank_assign(points: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """The order of ``points`` (n, 2) that gives slot i the point of the same rank: both cut into
    the same rows by y, each row ordered by x (O(n log n), where an optimal assignment would be
    O(n^3): 10^9 at 1000 vehicles)."""
    n = points.shape[0]
    srow = np.lexsort((slots[:, 0], slots[:, 1]))  # slots in row-major order
    ys = slots[srow, 1]
    sizes = np.diff(np.flatnonzero(np.r_[True, np.diff(ys) > 1e-9, True]))  # slots per row
    by_y = np.argsort(points[:, 1], kind="stable")
    order = np.empty(n, int)
    k = 0
    for size in sizes:
        row = by_y[k:k + size]
        order[srow[k:k + size]] = row[np.argsort(points[row, 0], kind="stable")]
        k += size
    return order


__all__ = ["grid_formation", "rank_assign", "scattered_start"]
