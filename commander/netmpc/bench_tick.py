"""The benchmark scenarios (``swarm bench``, commander/bench.py, and the tests): the paper's
hexagon climb (n = 6, graph of eq. 29) or a ring of n vehicles, from perturbed ground starts."""

from __future__ import annotations

import numpy as np

from commander import dq

HEXAGON = np.array([(-2, 0, 10), (-1, 1.732, 10), (1, 1.732, 10), (2, 0, 10), (1, -1.732, 10),
                    (-1, -1.732, 10)], float)


def paper_graph() -> np.ndarray:
    """Eq. 29: vehicle i linked to the three vehicles of the other parity."""
    a = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            if (i - j) % 2:
                a[i, j] = 1.0
    return a


def ring_graph(n: int) -> np.ndarray:
    a = np.zeros((n, n))
    for i in range(n):
        a[i, (i + 1) % n] = a[(i + 1) % n, i] = 1.0
    return a


def scenario(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(adjacency, formation positions): the paper's hexagon for 6, else a ring of radius ~ n/3."""
    if n == 6:
        return paper_graph(), HEXAGON.copy()
    ang = 2 * np.pi * np.arange(n) / n
    rad = max(2.0, n / 3.0)
    return ring_graph(n), np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(n, 10.0)], axis=1)


def static_reference(targets: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    x = dq.from_position_yaw(targets, np.zeros(len(targets)))
    return np.repeat(x[:, None], horizon + 1, axis=1), np.zeros((len(targets), horizon, 6))


def ground_start(targets: np.ndarray, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = targets.copy()
    p[:, :2] += rng.uniform(-3, 3, size=(len(p), 2))
    p[:, 2] = 0.0
    return dq.from_position_yaw(p, np.zeros(len(p)))
