"""The per-vehicle symbolic DQ model, built once from commander.dq (no formula re-derived here).

One CasADi Function per piece (step, its Jacobians, position and its Jacobian), evaluated over
all vehicles x horizon with ``Function.map`` so a tick costs one call, not n H Python calls.
"""

from __future__ import annotations

import casadi as ca

from commander import dq


class VehicleModel:
    """Exact discrete DQ kinematics x+ = dq.step(x, u, ts, exact=True) and its derivatives."""

    def __init__(self, ts: float) -> None:
        self.ts = float(ts)
        x = ca.SX.sym("x", 8)
        u = ca.SX.sym("u", 6)
        xn = dq.step(x, u, self.ts, exact=True)
        p = dq.translation(x)
        self.step = ca.Function("dq_step", [x, u], [xn], ["x", "u"], ["xn"])
        self.lin = ca.Function(
            "dq_lin", [x, u], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)], ["x", "u"], ["f", "A", "B"]
        )
        self.pos = ca.Function("dq_pos", [x], [p, ca.jacobian(p, x)], ["x"], ["p", "J"])
        self._maps: dict[tuple[str, int], ca.Function] = {}

    def mapped(self, name: str, count: int) -> ca.Function:
        """``name`` ("step", "lin", "pos") mapped over ``count`` columns (cached)."""
        key = (name, count)
        if key not in self._maps:
            self._maps[key] = getattr(self, name).map(count, "serial")
        return self._maps[key]
