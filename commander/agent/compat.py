"""The compatibility constraint of a vehicle agent: how far its new plan may stray from the plan
it last published, and the bound on its position a neighbour holding an older plan then has.

A plan published at tick t0 has stage s at time t0 + s. Each new plan P_t (published as flown,
AgentMpc._as_flown) keeps its stages j = 1..C within j delta, per axis, of the plan P_{t-1} it
published the tick before, at the same times:

    |P_t[j] - P_{t-1}[j + 1]|_inf <= j delta,   j = 1..C   (delta: MpcConfig.compat_radius).

The vehicle flies each plan's stage 1 (the plan is published from where the filtered command
takes it), so at tick t0 + a it is at P_{t0 + a - 1}[1]. Chaining the rows of the a - 1 plans
after P_{t0} (plan P_{t0 + i + 1} at its stage a - i - 1),

    |p(t0 + a) - P_{t0}[a]|_inf <= delta (1 + 2 + ... + u) = delta u (u + 1) / 2,   u = a - 1,

u being the re-plans the neighbour has not seen. The neighbour's sphere of the vehicle is then
d_min + sqrt(3) delta u (u + 1) / 2 around P_{t0}[a] (the box's corner), for u <= C, instead of
d_min + |v_max| Ts u. C is the largest u a heard plan can have: a plan older than the timeout
is a silent vehicle's (its own sphere, AgentMpc._silent_spheres). Per stage, j delta lets a plan
change its velocity by delta / Ts per tick (0.5 m/s at 0.1 m and Ts = 0.2 s): the bound
tightens the spheres by committing each vehicle to announce a change before it flies it.

The rows are soft in the local QP (problem.build_linear_problem's Layout.compat, half the
separation rows' L1 weight, so separation wins a conflict), and the separation filter keeps the
first step's row as velocity bounds while it can (SeparationFilter's ``box``). Every published
plan is checked against its rows as flown; a plan that breaks them (a soft row given way, the
filter's separation first, a tick missed or failed) is counted and logged: until the neighbours
hear the next plan, their bound of this vehicle does not hold.
"""

from __future__ import annotations

import math

import numpy as np

from commander.netmpc import MpcConfig

from .exchange import Plan

TOL = 1e-6  # m: a row counts as kept within this (the QP's interior-point rounding)
# m: the QP's rows are on its linearised positions, the plan's on its states' own (the DQ
# normalised), about 1 cm apart when a plan changes by 0.4 m: the rows are posed this much inside
# the radius the plan is checked against and the neighbours count on
LINEAR_MARGIN = 0.02


def compat_stages(cfg: MpcConfig, timeout: float) -> int:
    """C: the most re-plans a neighbour's plan can have unseen while it is still heard (age <=
    ``timeout``, ages in ticks), within the horizon; 0 with the constraint off."""
    if cfg.compat_radius <= 0 or cfg.d_min is None:
        return 0
    ages = int(math.floor(timeout / cfg.ts + 1e-9))
    return max(1, min(ages - 1, cfg.horizon - 1))


def radii(cfg: MpcConfig, stages: int) -> np.ndarray:
    """(C,) m: the per-axis radius of the rows at stages 1..C, j delta."""
    return cfg.compat_radius * np.arange(1, stages + 1, dtype=float)


def row_radii(rad: np.ndarray) -> np.ndarray:
    """(C,) m: the radii the QP's rows are posed at: LINEAR_MARGIN inside ``rad`` (at most half)."""
    return np.maximum(rad - LINEAR_MARGIN, 0.5 * rad)


def reach(cfg: MpcConfig, unseen: int, stages: int) -> float:
    """m: how far a heard vehicle can be from where its plan with ``unseen`` re-plans not seen
    puts it: sqrt(3) delta u (u + 1) / 2 for the first C (the rows' bound, Euclidean), then
    |v_max| Ts per re-plan past them (the rows do not reach that far back)."""
    step = float(np.linalg.norm(cfg.v_max)) * cfg.ts
    if stages <= 0:
        return step * unseen
    bound = min(unseen, stages)
    return math.sqrt(3.0) * cfg.compat_radius * bound * (bound + 1) / 2 + step * max(unseen - stages, 0)


def targets(published: Plan | None, tick: int, stages: int) -> np.ndarray | None:
    """(C, 3) the points stages 1..C of tick ``tick``'s plan stay near: the ``published`` plan's
    at the same times. None (the rows off) without a solved plan published on the tick before:
    after a hold, a failed or missed tick, or on the first."""
    if published is None or not published.solved or tick - published.tick != 1 or stages <= 0:
        return None
    idx = np.minimum(np.arange(2, stages + 2), published.stages - 1)
    return published.positions[idx]


def filter_box(stage1: np.ndarray, v_plan: np.ndarray, target: np.ndarray, radius: float,
               ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity bounds (lo, hi) (1, 3) that keep stage 1 as flown within ``radius`` of ``target``:
    a command v moves the plan's stage 1 by (v - ``v_plan``) Ts from the QP's ``stage1``."""
    lo = v_plan + (target - radius - stage1) / ts
    hi = v_plan + (target + radius - stage1) / ts
    return lo[None], hi[None]


def excess(plan: Plan, points: np.ndarray, rad: np.ndarray) -> float:
    """m: how far ``plan``'s stages 1..C are outside their rows (<= 0: kept)."""
    C = len(points)
    off = np.abs(plan.positions[1:C + 1] - points).max(axis=1)
    return float((off - rad[:len(off)]).max())


__all__ = ["LINEAR_MARGIN", "TOL", "compat_stages", "excess", "filter_box", "radii", "reach", "row_radii",
           "targets"]
