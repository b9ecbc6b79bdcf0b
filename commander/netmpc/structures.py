"""Per-phase structures of one Net-MPC: the graph and the limits in force from a mission time on.

A mission's phase may set its own graph (adjacency, pinned weights) and limits (v_max,
yaw_rate_max, d_min, d_max). In the backends these are not parameters of one problem: the
graph fixes the sparsity and the condensed factors (problem.layout_for), the limits the bounds
baked into each QP and the separation filter. So each structure keeps its own cache of built
problems, subgraphs and filters, and NetMpc.prebuild builds every structure's problems before
arming: a phase change selects another prebuilt problem, never builds one in flight. What a
change keeps is the plan (states and inputs), the warm start of the next tick.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .config import MpcConfig

# the MpcConfig fields a phase may change; every other field is the flight's
PHASE_FIELDS = ("v_max", "yaw_rate_max", "d_max", "d_min")


@dataclass
class Structure:
    """One structure: from mission time ``start`` on, ``cfg`` with ``adjacency`` and ``pinned``,
    and the caches built for them (problems by active set, subgraphs, separation filters, the
    distributed mode's local problems)."""

    start: float
    cfg: MpcConfig
    adjacency: np.ndarray
    pinned: np.ndarray
    problems: dict[tuple, Any] = field(default_factory=dict)
    subgraphs: dict[bytes, Any] = field(default_factory=dict)
    filters: dict[int, Any] = field(default_factory=dict)
    local: dict[Any, Any] = field(default_factory=dict)


def structures(base: Structure, phases: Sequence[tuple[float, MpcConfig, Any, Any]]) -> list[Structure]:
    """``base`` (from the start) then each phase's (start, config, adjacency, pinned), in start
    order; ValueError on a phase whose config differs from the base's beyond PHASE_FIELDS or whose
    graph has another size."""
    out = [base]
    n = base.adjacency.shape[0]
    fixed = {f.name for f in dataclasses.fields(MpcConfig)} - set(PHASE_FIELDS)
    for k, (start, cfg, adj, pin) in enumerate(phases):
        adj, pin = np.asarray(adj, float), np.asarray(pin, float).ravel()
        if adj.shape != (n, n) or not np.allclose(adj, adj.T) or np.any(np.diag(adj) != 0) or np.any(adj < 0):
            raise ValueError(f"phase structure {k}: adjacency must be a symmetric ({n}, {n}) matrix with a "
                             "zero diagonal and non-negative weights")
        if pin.shape != (n,) or np.any(pin < 0):
            raise ValueError(f"phase structure {k}: pinned must be ({n},) non-negative weights")
        diff = sorted(f for f in fixed if getattr(cfg, f) != getattr(base.cfg, f))
        if diff:
            raise ValueError(f"phase structure {k}: only {', '.join(PHASE_FIELDS)} may change between "
                             f"phases, not {', '.join(diff)}")
        if not start >= out[-1].start:
            raise ValueError(f"phase structure {k}: starts must increase, got {start} after {out[-1].start}")
        out.append(Structure(float(start), cfg, adj, pin))
    return out


def index_at(structs: Sequence[Structure], t: float) -> int:
    """The structure in force at mission time ``t`` (the last whose start is at or before t)."""
    k = 0
    for j in range(1, len(structs)):
        if t + 1e-9 >= structs[j].start:
            k = j
    return k
