"""A separation safety filter on the Net-MPC's first input (control barrier functions).

The Net-MPC holds d_min through soft rows of a QP solved in bounded time. In a scramble of
many vehicles its active-set iteration can be cut off before every row holds (50 vehicles
crossing from a grid to a circle came within 5 cm of each other, docs/performance.md). This
filter is the last step before the setpoints: the velocities closest to the MPC's first
input that keep the velocity boxes and, for every pair within reach, the barrier condition on
h = |p_a - p_b| - d_min,

    dh/dt = u^T (v_a - v_b) >= -rate h,   u = (p_a - p_b) / |p_a - p_b|,

so a pair approaches d_min at most exponentially, and a pair already inside gets no closer
(a control barrier function, as in the safety barrier certificates of Wang, Ames and
Egerstedt, IEEE T-RO 2017). With rate Ts < 1 a pair held to it cannot cross d_min within
one tick of constant velocity. The MPC's plan is left as it is; the next tick re-plans from
where the vehicles are. One small QP over the 3 n velocities, built once; when the MPC's
velocities already satisfy every row (the steady state) it is not solved.
"""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)


class SeparationFilter:
    """The filter for ``n`` vehicles: a dense QP over their 3 n velocities with room for
    ``max_rows`` pairs (the closest, when more are within reach), built once. ``ts``: the
    tick over which a twist is held (see ``__call__``'s ``yaw_rate``)."""

    def __init__(self, n: int, d_min: float, v_max: np.ndarray, rate: float, reach: float,
                 max_rows: int | None = None, ts: float = 0.0) -> None:
        self.n, self.d_min, self.rate, self.reach, self.ts = n, d_min, rate, reach, ts
        self.vmax = np.broadcast_to(np.asarray(v_max, float), (n, 3))
        self.rows = max_rows or 8 * n
        self._a, self._b = np.triu_indices(n, 1)
        # OSQP (bundled with CasADi), ~20 ms for 50 vehicles in a scramble; the pdas solver
        # cycles on these many coupled rows, and qpOASES prints a banner on stdout
        self._qp = ca.conic("separation_filter", "osqp",
                            {"h": ca.Sparsity.diag(3 * n), "a": ca.Sparsity.dense(self.rows, 3 * n)},
                            {"osqp": {"verbose": False, "polish": False, "eps_abs": 1e-6, "eps_rel": 1e-6},
                             "error_on_fail": False})
        self._h = ca.DM.eye(3 * n) * 2.0
        self._box = self.vmax.ravel()
        self.solves = 0  # ticks on which the MPC's velocities had to be changed

    def __call__(self, p: np.ndarray, v: np.ndarray, yaw_rate: np.ndarray | None = None) -> np.ndarray:
        """Velocities (n, 3) nearest ``v`` keeping the pairs out of d_min; ``p`` (n, 3).

        ``yaw_rate`` (n,): a DQ twist held over a tick with a yaw rate w moves its vehicle on a
        screw, up to |w| |v| ts^2 / 2 off the straight line the rows assume; that much is added
        to d_min per vehicle of a pair (PX4 itself flies a world-frame velocity straight)."""
        v0 = np.clip(v, -self.vmax, self.vmax)
        off = np.zeros(self.n) if yaw_rate is None else \
            0.5 * np.abs(yaw_rate) * np.linalg.norm(v0, axis=1) * self.ts ** 2
        d = p[self._a] - p[self._b]
        dist2 = np.einsum("ij,ij->i", d, d)
        near = np.flatnonzero(dist2 < self.reach ** 2)
        if near.size > self.rows:
            near = near[np.argsort(dist2[near])[:self.rows]]
        # closing speed -u^T (v_a - v_b) <= rate (|p_a - p_b| - d_min - screw), u the unit normal,
        # at least -rate screw: a pair inside d_min gets no closer on the straight line and
        # opens by what its screw could take back. Without yaw rates all-zero velocities meet
        # every row; if the rows cannot be met, the vehicles of the rows hover (no screw then)
        a, b = self._a[near], self._b[near]
        dist = np.sqrt(dist2[near])
        unit = d[near] / np.maximum(dist, 1e-9)[:, None]
        screw = off[a] + off[b]
        bound = self.rate * np.maximum(dist - self.d_min - screw, -screw)
        if np.all(np.einsum("ij,ij->i", -unit, v0[a] - v0[b]) <= bound):
            return v0
        self.solves += 1
        n, r = self.n, np.arange(near.size)
        A = np.zeros((self.rows, n, 3))
        A[r, a], A[r, b] = -unit, unit
        ub = np.ones(self.rows)  # unused rows: 0 <= 1
        ub[r] = bound
        sol = self._qp(h=self._h, g=-2.0 * v0.ravel(), a=A.reshape(self.rows, -1), lba=-np.inf, uba=ub,
                       lbx=-self._box, ubx=self._box)
        if not self._qp.stats().get("success", False):
            log.warning("separation filter QP failed (%s): the vehicles of its rows hover",
                        self._qp.stats().get("return_status"))
            out = v0.copy()
            out[np.unique(np.concatenate([a, b]))] = 0.0
            return out
        return np.clip(np.array(sol["x"]).reshape(n, 3), -self.vmax, self.vmax)  # (OSQP's 1e-6 tolerance)
