"""Formation changes inside a group (docs/missions.md, "Groups"): a phase's
``groups: {NAME: {formation, transition}}`` changes that group's formation from the phase's
start, blended as a swarm's formation change is (commander.transition); the other groups keep
theirs. One timeline for every group: the phase's start, known in advance."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from commander import transition
from commander.mission import Flight, Limits, _formation, _travel
from commander.reference import Formation, Trajectory
from commander.yaml_fields import Fields

PHASE_GROUP_KEYS = ("formation", "transition")


def check_names(ctx: Fields, raw_flight: Any, names: Sequence[str], grouped: bool) -> None:
    """Every phase's `groups` names known groups (and only with groups)."""
    phases = raw_flight.get("phases", []) if isinstance(raw_flight, Mapping) else []
    for k, ph in enumerate(phases):
        if not isinstance(ph, Mapping) or "groups" not in ph:
            continue
        p = f"flight.phases[{k}].groups"
        if not grouped:
            raise ctx.fail(p, "only with the mission's groups (there are none: give the phase a formation)")
        sec = ph["groups"]
        if not isinstance(sec, Mapping) or not sec:
            raise ctx.fail(p, "must map a group's name to its {formation, transition}")
        for name in sec:
            if name not in names:
                raise ctx.fail(f"{p}.{name}", f"unknown group {name!r} (groups: {', '.join(names)})")


def schedule(ctx: Fields, raw_flight: Any, flight: Flight, gname: str, gids: tuple[int, ...],
             first: Formation, trajectory: Trajectory, limits: Limits) -> Formation:
    """Group ``gname``'s formation: ``first``, or the schedule of its phases' changes, every blend
    over within its phase."""
    phases = raw_flight.get("phases", []) if isinstance(raw_flight, Mapping) else []
    changes, where = [], []
    for k, (pd, ph) in enumerate(zip(phases, flight.phases)):
        sec = pd.get("groups", {}).get(gname) if isinstance(pd, Mapping) else None
        if sec is None:
            continue
        p = f"flight.phases[{k}].groups.{gname}"
        d = ctx.section(sec, p, PHASE_GROUP_KEYS, required=("formation",))
        if ph.start is None:
            raise ctx.fail(f"{p}.formation", "needs every earlier phase to have a duration (an earlier phase "
                                             "waits until converged, so when this one starts is not known in "
                                             "advance, and the reference is a function of mission time)")
        t0, length = float(ph.start), ph.duration if ph.duration is not None else (ph.timeout or 60.0)
        form = _formation(ctx, d["formation"], gids, f"{p}.formation",
                          travel=lambda t0=t0, length=length: _travel(trajectory, t0, t0 + length))
        td = ctx.section(d.get("transition"), f"{p}.transition", ("duration", "assign"))
        dur = ctx.number(td, "duration", f"{p}.transition", None, gt=0, allow_none=True)
        assign = ctx.string(td, "assign", f"{p}.transition", "optimal", choices=("optimal", "listed"))
        optimal = assign == "optimal"
        changes.append((ph.name, form, t0, dur, optimal))
        where.append((p, ph, dur))
    if not changes:
        return first
    sched = transition.build(first, changes, limits.v_max, flight.phases[0].name if changes[0][2] > 0
                             else "formation")
    for j, (p, ph, given) in enumerate(where, start=1):
        dur = sched.durations[j]  # type: ignore[attr-defined]
        if ph.duration is not None and dur > ph.duration + 1e-9:
            how = f"transition.duration {dur:g} s" if given is not None else \
                f"the blend (its largest slot move at half limits.v_max) takes {dur:.2f} s, which is"
            raise ctx.fail(f"{p}.transition", f"{how} longer than the phase's duration {ph.duration:g} s: "
                                              "lengthen the phase or shorten the transition")
    return sched
