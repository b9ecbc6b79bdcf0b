"""The `groups` section of a mission (docs/missions.md, "Groups"): every vehicle in exactly one
group, each group's formation, graph and trajectory its own or the top level's, and the swarm's
graph as the disjoint union of the groups'."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from commander import group_phases
from commander.graph import Graph
from commander.mission import (
    Flight,
    Group,
    Limits,
    _flight_end,
    _formation,
    _graph,
    _trajectory,
    _travel,
)
from commander.reference import Reference
from commander.yaml_fields import Fields, Within, type_name, vehicle_id

_GROUP_KEYS = ("vehicles", "formation", "graph", "trajectory")


def no_phase_formations(ctx: Fields, s: Any) -> None:
    """With groups, each group flies one formation: a phase's formation change is refused."""
    d = s if isinstance(s, Mapping) else {}
    phases = d.get("phases")
    if not isinstance(phases, Sequence) or isinstance(phases, (str, bytes)):
        return
    for k, ph in enumerate(phases):
        if isinstance(ph, Mapping) and ("formation" in ph or "transition" in ph):
            key = "formation" if "formation" in ph else "transition"
            raise ctx.fail(f"flight.phases[{k}].{key}", "not with groups (each group flies its own "
                                                         "formation: change it in flight.phases"
                                                         f"[{k}].groups.NAME.{key})")


def groups(ctx: Fields, top: Mapping, ids: tuple[int, ...], origin: tuple[float, float, float] | None,
            limits: Limits, flight: Flight) -> tuple[Group, ...]:
    """The `groups` section (docs/missions.md, "Groups"): every vehicle in exactly one group, each
    group's formation, graph and trajectory its own or the top level's."""
    raw = top["groups"]
    if not isinstance(raw, Mapping):
        raise ctx.fail("groups",
                       f"must be a mapping from a group's name to its section, got {type_name(raw)}")
    if not raw:
        raise ctx.fail("groups", "names no group (give at least one, or leave groups out)")
    owner: dict[int, str] = {}
    members_of: list[tuple[str, Mapping, tuple[int, ...]]] = []  # (every membership first, then sections)
    for gname, sec in raw.items():
        if not isinstance(gname, str) or not gname or gname.isdigit() or any(c.isspace() for c in gname):
            raise ctx.fail(f"groups.{gname}", "a group's name must be a word that is not a number (the "
                                              "operator's `land NAME` tells it from a vehicle id)")
        path = f"groups.{gname}"
        d = ctx.section(sec, path, _GROUP_KEYS, required=("vehicles",))
        members = ctx.listof(d["vehicles"], f"{path}.vehicles")
        if not members:
            raise ctx.fail(f"{path}.vehicles", "is empty (a group needs at least one vehicle)")
        gids: list[int] = []
        for k, v in enumerate(members):
            p = f"{path}.vehicles[{k}]"
            vehicle_id(ctx, v, p, ids)
            if v in owner:
                where = "this group" if owner[v] == gname else f"group {owner[v]}"
                raise ctx.fail(p, f"vehicle {v} is already in {where} (a vehicle flies in one group)")
            owner[v] = gname
            gids.append(v)
        members_of.append((gname, d, tuple(gids)))
    missing = [i for i in ids if i not in owner]
    if missing:
        raise ctx.fail("groups", f"vehicle(s) {missing} are in no group (every vehicle flies in one)")
    group_phases.check_names(ctx, top.get("flight"), [g for g, _, _ in members_of], True)
    return tuple(_group(ctx, top, d, gname, gids, origin, limits, flight) for gname, d, gids in members_of)


def _group(ctx: Fields, top: Mapping, d: Mapping, gname: str, gids: tuple[int, ...],
           origin: tuple[float, float, float] | None, limits: Limits, flight: Flight) -> Group:
    """One group: its sections, or the top level's (whose errors keep the top level's names)."""
    path = f"groups.{gname}"

    def own(key: str) -> tuple[Fields, Any]:
        if key in d:
            return Within(ctx.source, path, key), d[key]
        if key not in top:
            raise ctx.fail(f"{path}.{key}", f"missing (and no top-level {key} to inherit)")
        return ctx, top[key]

    tctx, tsec = own("trajectory")
    trajectory = _trajectory(tctx, tsec, origin, limits)
    # (a formation and a graph depend on the group's vehicles: their errors name the group)
    _, fsec = own("formation")
    formation = _formation(Within(ctx.source, path, "formation"), fsec, gids,
                           travel=lambda: _travel(trajectory, 0.0, _flight_end(flight, trajectory)))
    formation = group_phases.schedule(ctx, top.get("flight"), flight, gname, gids, formation, trajectory,
                                      limits)
    gsec = d["graph"] if "graph" in d else _inherited_graph(ctx, top.get("graph"), gids, path)
    graph = _graph(Within(ctx.source, path, "graph"), gsec, gids)
    return Group(gname, gids, graph, Reference(formation, trajectory))


def _inherited_graph(ctx: Fields, s: Any, gids: tuple[int, ...], path: str) -> Any:
    """The top-level graph section for one group: its topology, and its leaders in the group."""
    if not isinstance(s, Mapping):
        return s
    if "edges" in s:
        raise ctx.fail(f"{path}.graph", "missing (the top-level graph gives edges, which cannot be "
                                        "shared between groups: give this group its own graph)")
    leader = s.get("leader", "all")
    if isinstance(leader, Mapping):
        leader = {k: w for k, w in leader.items() if k in gids}
    elif isinstance(leader, Sequence) and not isinstance(leader, (str, bytes)):
        leader = [k for k in leader if k in gids]
    elif isinstance(leader, int) and not isinstance(leader, bool):
        leader = [leader] if leader in gids else []
    out = {**s, "leader": leader}
    if s.get("center") is not None and s.get("center") not in gids:
        out.pop("center")
    return out


def union(groups: tuple[Group, ...], ids: tuple[int, ...]) -> Graph:
    """The disjoint union of the groups' graphs over the mission's vehicles: the Laplacian is
    block-diagonal (after ordering by group); disconnected by design, each block connected and
    pinned (each group's graph was validated on its own)."""
    n = len(ids)
    a, pin = np.zeros((n, n)), np.zeros(n)
    for g in groups:
        idx = [ids.index(i) for i in g.ids]
        a[np.ix_(idx, idx)] = g.graph.adjacency
        pin[idx] = g.graph.pinned
    return Graph(ids, a, pin, name="groups")
