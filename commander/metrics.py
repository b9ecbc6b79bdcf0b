"""Formation-tracking metrics from logged arrays (shared by `swarm replicate` and `swarm report`).

Definitions (docs/missions.md, "Metrics"): with eps_i(k) = |p_i(k) - p_i^d(k)| the position
error of vehicle i at tick k and E(k) = max_i eps_i(k) the worst vehicle,

- converged tick k_c: the first tick from which E(k) <= converge_tol for *every* later tick
  (paper: ||e||_2 <= 1e-3 m); ``ticks_to_converge`` = k_c (None if never);
- steady-state error: max of E(k) over the last ``steady_window`` ticks;
- settled tick k_s: the first tick with E(k) <= settle_tol (the end of the initial transient;
  later excursions are *not* excluded from what follows);
- RMS after settling: sqrt(mean over k >= k_s and over vehicles of eps_i(k)^2); also the max;
- attitude RMS after settling: same with the rotation angle of r_i* r_i^d (rad);
- input-limit violation: max over ticks, vehicles, components of (|u| - u_max)+;
- range violation: max over ticks and graph edges of (|p_i - p_j| - d_max)+; separation
  violation: max over ticks and all pairs of (d_min - |p_i - p_j|)+.
Missing vehicles (NaN rows) are ignored at the ticks where they are missing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from commander import dq


def position_errors(measured: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """eps (T, n): position error norms, NaN where a vehicle is missing."""
    return np.linalg.norm(dq.translation(measured) - dq.translation(desired), axis=-1)


def attitude_errors(measured: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Rotation angle (T, n) between measured and desired attitude (double cover handled)."""
    r = dq.rotation(measured)
    rd = dq.rotation(desired)
    c = np.abs(np.sum(r * rd, axis=-1))
    return 2 * np.arccos(np.clip(c, -1.0, 1.0))


def _first_stays_below(e: np.ndarray, tol: float) -> int | None:
    above = np.flatnonzero(~(e <= tol))
    if above.size == 0:
        return 0
    k = int(above[-1]) + 1
    return k if k < len(e) else None


def compute_metrics(
    times: np.ndarray,
    measured: np.ndarray,
    desired: np.ndarray,
    inputs: np.ndarray,
    *,
    u_max: Sequence[float] | None = None,
    edges: Sequence[tuple[int, int]] = (),
    d_max: float | None = None,
    d_min: float | None = None,
    solve_times: np.ndarray | None = None,
    converge_tol: float = 1e-3,
    settle_tol: float = 0.1,
    steady_window: int = 10,
) -> dict[str, Any]:
    """Metrics dict from times (T,), measured/desired poses (T, n, 8), inputs (T, n, 6).

    ``edges`` are index pairs (row order of the arrays) for the range constraint.
    """
    times = np.asarray(times, float)
    eps = position_errors(measured, desired)
    ang = attitude_errors(measured, desired)
    worst = np.nanmax(np.where(np.isnan(eps), -np.inf, eps), axis=1)
    worst[~np.isfinite(worst)] = np.nan
    k_c = _first_stays_below(worst, converge_tol)
    settled = np.flatnonzero(worst <= settle_tol)
    k_s = int(settled[0]) if settled.size else None
    out: dict[str, Any] = {
        "ticks": int(len(times)),
        "duration": float(times[-1] - times[0]) if len(times) else 0.0,
        "ticks_to_converge": k_c,
        "time_to_converge": None if k_c is None else float(times[k_c] - times[0]),
        "steady_state_error": float(np.nanmax(worst[-steady_window:])),
        "settled_tick": k_s,
        "rms_after_settling": None,
        "max_after_settling": None,
        "attitude_rms_after_settling": None,
        "final_error": float(worst[-1]),
    }
    if k_s is not None:
        e = eps[k_s:]
        out["rms_after_settling"] = float(np.sqrt(np.nanmean(e**2)))
        out["max_after_settling"] = float(np.nanmax(e))
        out["attitude_rms_after_settling"] = float(np.sqrt(np.nanmean(ang[k_s:] ** 2)))
    u = np.asarray(inputs, float)
    if u_max is not None:
        excess = np.abs(u) - np.asarray(u_max, float)
        out["input_violation"] = float(max(0.0, np.nanmax(excess)))
    p = dq.translation(measured)
    dist = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)
    if d_max is not None and len(edges):
        ii = np.array([e[0] for e in edges])
        jj = np.array([e[1] for e in edges])
        out["range_violation"] = float(max(0.0, np.nanmax(dist[:, ii, jj] - d_max)))
        out["max_edge_length"] = float(np.nanmax(dist[:, ii, jj]))
    n = p.shape[1]
    if n > 1:
        iu = np.triu_indices(n, 1)
        out["min_separation"] = float(np.nanmin(dist[:, iu[0], iu[1]]))
        if d_min is not None:
            out["separation_violation"] = float(max(0.0, d_min - out["min_separation"]))
    if solve_times is not None and len(solve_times):
        st = np.asarray(solve_times, float)
        out["median_solve_time"] = float(np.median(st))
        out["max_solve_time"] = float(np.max(st))
    return out
