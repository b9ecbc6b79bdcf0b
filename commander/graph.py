"""Communication graph of the swarm: adjacency, degree, Laplacian, leader pinning, validation.

The Net-MPC couples vehicles through the Laplacian ``L = D - A`` (paper eq. 12, 15, 29) and
gives vehicle ``i`` the tracking weight ``q * pinned[i]``, where ``pinned[i]`` is the weight of
its link to a real or virtual leader (its own reference). A vehicle that is neither pinned nor
connected through the graph to a pinned vehicle has nothing that fixes where it should be: the
formation term only fixes it *relative* to its neighbours. Such graphs are rejected here, with
a message naming the vehicles, before any controller is built.

Vehicles are named by their ids (MAVLink system ids); matrices are indexed in ``ids`` order.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Algebraic connectivity below this (relative to the largest Laplacian eigenvalue) counts as 0.
_CONNECTIVITY_TOL = 1e-9

TOPOLOGIES = ("paper6", "ring", "chain", "complete", "star")


class GraphError(ValueError):
    """An invalid communication graph; the message names the problem and the vehicles."""


@dataclass(frozen=True)
class Graph:
    """Undirected (by default) weighted graph over vehicle ids, with leader pinning weights.

    ``adjacency[i, j] > 0`` is the weight of the link between ``ids[i]`` and ``ids[j]``;
    ``pinned[i] >= 0`` the weight of ``ids[i]``'s link to the leader / its own reference.
    Construction checks structure (shape, ids, self-loops, symmetry, signs); ``validate()``
    checks connectivity and that every vehicle reaches a pinned one.
    """

    ids: tuple[int, ...]
    adjacency: np.ndarray
    pinned: np.ndarray
    directed: bool = False
    name: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        ids = tuple(int(i) for i in self.ids)
        if len(ids) == 0:
            raise GraphError("graph has no vehicles")
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise GraphError(f"duplicate vehicle ids {dup}")
        n = len(ids)
        a = np.array(self.adjacency, dtype=float)
        p = np.array(self.pinned, dtype=float).reshape(-1)
        if a.shape != (n, n):
            raise GraphError(f"adjacency has shape {a.shape}, expected ({n}, {n}) for {n} vehicles")
        if p.shape != (n,):
            raise GraphError(f"pinned has {p.size} entries, expected {n} (one per vehicle)")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(p))):
            raise GraphError("adjacency and pinned weights must be finite numbers")
        if np.any(a < 0) or np.any(p < 0):
            raise GraphError("adjacency and pinned weights must be >= 0")
        loops = [ids[i] for i in range(n) if a[i, i] != 0]
        if loops:
            raise GraphError(f"self-loop on vehicle(s) {loops}: a vehicle cannot be its own neighbour")
        if not self.directed and not np.allclose(a, a.T, rtol=0, atol=1e-12):
            i, j = np.argwhere(~np.isclose(a, a.T, rtol=0, atol=1e-12))[0]
            raise GraphError(
                f"adjacency of an undirected graph is not symmetric: A[{ids[i]},{ids[j]}] = {a[i, j]:g}"
                f" but A[{ids[j]},{ids[i]}] = {a[j, i]:g}"
            )
        a.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "adjacency", a)
        object.__setattr__(self, "pinned", p)

    # ------------------------------------------------------------------ matrices
    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def degree(self) -> np.ndarray:
        """Degree matrix D (n, n), diagonal of row sums of A (out-degree if directed), eq. 29."""
        return np.diag(self.adjacency.sum(axis=1))

    @property
    def laplacian(self) -> np.ndarray:
        """L = D - A; every row sums to zero, so a rigid shift of the formation costs nothing."""
        return self.degree - self.adjacency

    @property
    def pinned_laplacian(self) -> np.ndarray:
        """L + diag(pinned): positive definite iff every vehicle reaches a pinned vehicle."""
        return self.laplacian + np.diag(self.pinned)

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Links as id pairs (i < j in ids order for an undirected graph)."""
        out = []
        for i in range(self.n):
            for j in range(self.n):
                if self.adjacency[i, j] > 0 and (self.directed or j > i):
                    out.append((self.ids[i], self.ids[j]))
        return out

    @property
    def algebraic_connectivity(self) -> float:
        """Second smallest eigenvalue of the (symmetrised) Laplacian; 0 iff disconnected."""
        if self.n < 2:
            return 0.0
        a = 0.5 * (self.adjacency + self.adjacency.T)
        lap = np.diag(a.sum(axis=1)) - a
        return float(np.linalg.eigvalsh(lap)[1])

    @property
    def pinned_ids(self) -> tuple[int, ...]:
        return tuple(i for i, w in zip(self.ids, self.pinned) if w > 0)

    def index(self, vehicle_id: int) -> int:
        try:
            return self.ids.index(int(vehicle_id))
        except ValueError:
            raise GraphError(f"unknown vehicle id {vehicle_id} (graph has {list(self.ids)})") from None

    def neighbours(self, vehicle_id: int) -> tuple[int, ...]:
        i = self.index(vehicle_id)
        return tuple(self.ids[j] for j in np.flatnonzero(self.adjacency[i] > 0))

    # ----------------------------------------------------------------- structure
    def components(self) -> list[tuple[int, ...]]:
        """Connected components (of the undirected version), as id tuples in ids order."""
        a = (self.adjacency + self.adjacency.T) > 0
        seen = np.zeros(self.n, dtype=bool)
        comps = []
        for s in range(self.n):
            if seen[s]:
                continue
            stack, comp = [s], []
            seen[s] = True
            while stack:
                k = stack.pop()
                comp.append(k)
                for j in np.flatnonzero(a[k] & ~seen):
                    seen[j] = True
                    stack.append(j)
            comps.append(tuple(self.ids[k] for k in sorted(comp)))
        return comps

    def unreachable(self) -> tuple[int, ...]:
        """Vehicles with no path to any pinned vehicle (information flows along links j -> i).

        For a directed graph, ``adjacency[i, j] > 0`` means i listens to j, so i is reachable
        if it can walk i -> j -> ... to a pinned vehicle.
        """
        ok = self.pinned > 0
        frontier = list(np.flatnonzero(ok))
        listens = self.adjacency > 0  # listens[i, j]: i uses j's information
        while frontier:
            j = frontier.pop()
            for i in np.flatnonzero(listens[:, j] & ~ok):
                ok[i] = True
                frontier.append(i)
        return tuple(self.ids[i] for i in np.flatnonzero(~ok))

    def validate(self, require_connected: bool = True) -> Graph:
        """Raise GraphError if the graph cannot drive every vehicle to its reference.

        ``require_connected``: also reject a disconnected graph (algebraic connectivity ~ 0) even
        if every component is pinned; a formation whose parts never exchange information is
        almost always a mistake in a mission file. Returns self for chaining.
        """
        if require_connected and self.n > 1:
            lam2 = self.algebraic_connectivity
            scale = max(1.0, float(np.abs(self.laplacian).max()))
            if lam2 <= _CONNECTIVITY_TOL * scale:
                comps = self.components()
                raise GraphError(
                    f"graph is disconnected (algebraic connectivity {lam2:.3g}): components "
                    + ", ".join(str(list(c)) for c in comps)
                )
        if not np.any(self.pinned > 0):
            raise GraphError("no vehicle is pinned to a leader or reference: the formation has no anchor")
        bad = self.unreachable()
        if bad:
            raise GraphError(
                f"vehicle(s) {list(bad)} have no path to a pinned/leader vehicle "
                f"(pinned: {list(self.pinned_ids)})"
            )
        return self

    def subgraph(self, ids: Iterable[int]) -> Graph:
        """Induced subgraph on ``ids`` (e.g. the vehicles still alive); not validated, call validate()."""
        keep = [self.index(i) for i in ids]
        sel = np.ix_(keep, keep)
        return Graph(
            ids=tuple(self.ids[k] for k in keep),
            adjacency=self.adjacency[sel],
            pinned=self.pinned[keep],
            directed=self.directed,
            name=f"{self.name}[sub]",
        )

    def with_leader(self, leader: Any = "all") -> Graph:
        """Same links, new pinning (see ``pinning``)."""
        return Graph(self.ids, self.adjacency, pinning(self.ids, leader), self.directed, self.name)

    def leader_adjacency(self) -> np.ndarray:
        """(n+1, n+1) adjacency with the (virtual) leader as node 0, for drawing (paper fig. 8)."""
        out = np.zeros((self.n + 1, self.n + 1))
        out[1:, 1:] = self.adjacency
        out[1:, 0] = self.pinned
        out[0, 1:] = self.pinned
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "ids": list(self.ids),
            "edges": [list(e) for e in self.edges],
            "pinned": {i: float(w) for i, w in zip(self.ids, self.pinned) if w > 0},
            "algebraic_connectivity": self.algebraic_connectivity,
        }


# ------------------------------------------------------------------- constructors
def pinning(ids: Sequence[int], leader: Any = "all") -> np.ndarray:
    """Pinned weights from a leader spec.

    ``"all"``: every vehicle tracks its own reference (weight 1; scenario 1, and the virtual
    leader of scenario 3 linked to every follower). ``None`` or ``[]``: nobody (invalid
    unless a caller pins later). An id or a list of ids: those vehicles, weight 1
    (scenario 2: vehicle 1 leads). A mapping id -> weight: explicit weights.
    """
    ids = tuple(int(i) for i in ids)
    p = np.zeros(len(ids))
    if isinstance(leader, str):
        if leader != "all":
            raise GraphError(f"leader must be 'all', a vehicle id, a list of ids or a mapping: {leader!r}")
        p[:] = 1.0
        return p
    if leader is None:
        return p
    if isinstance(leader, Mapping):
        items = list(leader.items())
    elif isinstance(leader, (int, np.integer)) and not isinstance(leader, bool):
        items = [(leader, 1.0)]
    elif isinstance(leader, Iterable):
        items = [(i, 1.0) for i in leader]
    else:
        raise GraphError(f"leader must be 'all', a vehicle id, a list of ids or a mapping, not {leader!r}")
    for vid, w in items:
        if isinstance(vid, bool) or not isinstance(vid, (int, np.integer)):
            raise GraphError(f"leader entry {vid!r} is not a vehicle id")
        if int(vid) not in ids:
            raise GraphError(f"unknown vehicle id {vid} pinned to the leader (vehicles: {list(ids)})")
        try:
            w = float(w)
        except (TypeError, ValueError):
            raise GraphError(f"pinning weight of vehicle {vid} is not a number: {w!r}") from None
        if not np.isfinite(w) or w < 0:
            raise GraphError(f"pinning weight of vehicle {vid} must be a finite number >= 0, got {w}")
        p[ids.index(int(vid))] = w
    return p


def from_edges(
    ids: Sequence[int],
    edges: Iterable[Sequence[Any]],
    leader: Any = "all",
    directed: bool = False,
    validate: bool = True,
    name: str = "edges",
) -> Graph:
    """Graph from an edge list of ``(i, j)`` or ``(i, j, weight)`` id tuples."""
    ids = tuple(int(i) for i in ids)
    n = len(ids)
    index = {v: k for k, v in enumerate(ids)}
    a = np.zeros((n, n))
    for e in edges:
        if isinstance(e, (str, bytes)) or not isinstance(e, Sequence) or len(e) not in (2, 3):
            raise GraphError(f"edge {e!r} must be a pair [i, j] or a triple [i, j, weight]")
        i, j = e[0], e[1]
        w = e[2] if len(e) == 3 else 1.0
        for v in (i, j):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise GraphError(f"edge {list(e)}: {v!r} is not a vehicle id")
            if int(v) not in index:
                raise GraphError(f"edge {list(e)}: unknown vehicle id {v} (vehicles: {list(ids)})")
        if int(i) == int(j):
            raise GraphError(f"edge {list(e)} is a self-loop: a vehicle cannot be its own neighbour")
        try:
            w = float(w)
        except (TypeError, ValueError):
            raise GraphError(f"edge {list(e)}: weight {w!r} is not a number") from None
        if not np.isfinite(w) or w <= 0:
            raise GraphError(f"edge {list(e)}: weight must be a finite number > 0, got {w}")
        ki, kj = index[int(i)], index[int(j)]
        if a[ki, kj] != 0:
            raise GraphError(f"edge {list(e)} is listed twice")
        a[ki, kj] = w
        if not directed:
            a[kj, ki] = w
    g = Graph(ids, a, pinning(ids, leader), directed=directed, name=name)
    return g.validate() if validate else g


def topology_edges(name: str, ids: Sequence[int], center: int | None = None) -> list[tuple[int, int]]:
    """Edge list of a named topology over ``ids`` (in the given order)."""
    ids = [int(i) for i in ids]
    n = len(ids)
    if name == "paper6":
        # Eq. 29: A[i, j] = 1 iff i and j have different parity (1-based), degree 3 each.
        if n != 6:
            raise GraphError(f"topology 'paper6' is the paper's 6-vehicle graph (eq. 29); got {n} vehicles")
        return [(ids[i], ids[j]) for i in range(n) for j in range(i + 1, n) if (i + j) % 2 == 1]
    if name == "chain":
        return [(ids[k], ids[k + 1]) for k in range(n - 1)]
    if name == "ring":
        if n < 3:
            return [(ids[k], ids[k + 1]) for k in range(n - 1)]
        return [(ids[k], ids[(k + 1) % n]) for k in range(n)]
    if name == "complete":
        return [(ids[i], ids[j]) for i in range(n) for j in range(i + 1, n)]
    if name == "star":
        c = ids[0] if center is None else int(center)
        if c not in ids:
            raise GraphError(f"star centre {c} is not a vehicle (vehicles: {ids})")
        return [(c, v) for v in ids if v != c]
    raise GraphError(f"unknown topology {name!r}; known: {', '.join(TOPOLOGIES)} (or give an edge list)")


def named_graph(
    name: str | Iterable[Sequence[Any]],
    ids: Sequence[int],
    leader: Any = "all",
    center: int | None = None,
    validate: bool = True,
) -> Graph:
    """Graph of a named topology ("paper6", "ring", "chain", "complete", "star") or an edge list.

    ``leader`` pins vehicles to the (real or virtual) leader, see ``pinning``.
    """
    if isinstance(name, str):
        return from_edges(ids, topology_edges(name, ids, center), leader, validate=validate, name=name)
    return from_edges(ids, name, leader, validate=validate)


def paper_graph(ids: Sequence[int] = (1, 2, 3, 4, 5, 6), leader: Any = "all") -> Graph:
    """The paper's 6-vehicle graph (eq. 29)."""
    return named_graph("paper6", ids, leader)
