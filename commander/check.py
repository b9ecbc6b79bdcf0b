"""`swarm check MISSION`: validate a mission and dry-run it without flying.

Validation is the mission loader's (schema, graph, limits). The dry run samples the reference
over the mission's duration and checks that the *desired* motion is feasible at all: slot
speeds within v_max, slots apart by d_min, graph edges within d_max, slots above z_min and
inside the geofence; then it flies the mission's closed loop on the exact DQ kinematics
with the Net-MPC and reports the metrics.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from commander import dq
from commander.mission import Group, Mission, MissionError, load_mission
from commander.phase_sections import graph_at, limits_at, spans
from commander.route import Route


def mission_duration(m: Mission) -> float:
    phases = m.flight.phases or ()
    total = sum((p.duration if p.duration is not None else (p.timeout or 0.0)) for p in phases)
    return total or m.simulation.duration


def feasibility(m: Mission, dt: float | None = None) -> list[str]:
    """Problems of the desired motion itself (empty list = feasible), each phase that sets its own
    graph or limits against those (commander.phase_sections.spans)."""
    dt = dt or m.ts
    t = np.arange(0.0, mission_duration(m) + dt, dt)
    p = dq.translation(m.desired_poses(t))  # (T, n, 3)
    problems = []
    parts = spans(m, float(t[-1]))
    for k, (t0, t1, lim, graph, seg) in enumerate(parts):
        last = k + 1 == len(parts)
        sel = np.flatnonzero((t >= t0 - 1e-9) & ((t <= t1 + 1e-9) if last else (t < t1 + dt - 1e-9)))
        if sel.size:
            where = "" if seg is None else f"phase {seg.name}: "
            problems += [where + x for x in _span_problems(m, p[sel], dt, lim, graph)]
    return problems


def _span_problems(m: Mission, p: np.ndarray, dt: float, lim: Any, graph: Any) -> list[str]:
    problems = []
    if len(p) > 1:
        v = np.abs(np.diff(p, axis=0)) / dt
        vmax = v.max(axis=(0, 1))
        for axis, name in enumerate("xyz"):
            if vmax[axis] > lim.v_max[axis] + 1e-9:
                problems.append(f"reference speed along {name} reaches {vmax[axis]:.2f} m/s > "
                                f"v_max {lim.v_max[axis]:g}")
    dist = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)
    n = m.n
    if lim.d_min is not None and n > 1:
        iu = np.triu_indices(n, 1)
        dmin = dist[:, iu[0], iu[1]].min()
        if dmin < lim.d_min:
            problems.append(f"desired slots come {dmin:.2f} m close < d_min {lim.d_min:g}")
    if lim.d_max is not None:
        for a, b in graph.edges:
            i, j = m.ids.index(a), m.ids.index(b)
            dm = dist[:, i, j].max()
            if dm > lim.d_max:
                problems.append(f"edge {a}-{b} needs {dm:.1f} m > d_max {lim.d_max:g}")
    if lim.z_min is not None and p[..., 2].min() < lim.z_min:
        problems.append(f"desired altitude {p[..., 2].min():.2f} m below z_min {lim.z_min:g}")
    if lim.geofence is not None and not np.all(lim.inside(p)):
        problems.append("desired slots leave the geofence")
    return problems


def phase_report(m: Mission) -> list[str]:
    """Print each phase that sets its own graph or limits (from when, the graph connected and
    pinned, the limits) and each trajectory change; their problems come from feasibility."""
    from commander.phase_sections import TrajectorySchedule

    for seg in m.segments:
        g, lim = seg.graph, seg.limits
        print(f"  phase {seg.name}: from t = {seg.start:.1f} s, graph {g.name} {len(g.edges)} edges "
              f"(connected, pinned {list(g.pinned_ids)}, algebraic connectivity "
              f"{g.algebraic_connectivity:.3g}), v_max {'/'.join(f'{c:g}' for c in lim.v_max)}, "
              f"yaw_rate_max {lim.yaw_rate_max:g}, d_min {_f(lim.d_min)}, d_max {_f(lim.d_max)} "
              f"(set: {', '.join(seg.sets)})")
    traj = m.reference_model.trajectory
    if isinstance(traj, TrajectorySchedule):
        for old, new, t0, dur in traj.transitions():
            print(f"  trajectory {old} -> {new}: t = {t0:.1f} s, blended over {dur:.2f} s")
    return []


def route_report(m: Mission, dt: float = 0.05) -> tuple[str | None, list[str]]:
    """A route's summary line and its problems over the WHOLE route (not only the phases): slot
    speeds within v_max, yaw rate within yaw_rate_max, slots inside the geofence, and phases long
    enough to reach the last waypoint. (None, []) for other trajectories."""
    r = m.reference_model.trajectory
    if not isinstance(r, Route):
        return None, []
    ref, lim = m.reference_model, m.limits
    t_all = np.arange(0.0, r.duration + 2 * dt, dt)
    vmax, acc, yaw_rate, speed = np.zeros(3), 0.0, 0.0, 0.0
    fence: tuple[float, int, np.ndarray] | None = None
    for k in range(0, len(t_all) - 1, 4000):  # in blocks: a long route stays small in memory
        t = t_all[k:k + 4001]
        p, v, vr = ref.positions(t), ref.velocities(t), r.velocity(t)  # (T, n, 3), (T, 3)
        vmax = np.maximum(vmax, np.abs(v).max(axis=(0, 1)))
        speed = max(speed, float(np.linalg.norm(vr, axis=-1).max()))
        acc = max(acc, float(np.linalg.norm(np.diff(vr, axis=0), axis=-1).max() / dt))
        dyaw = np.diff(ref.yaws(t), axis=0)
        yaw_rate = max(yaw_rate, float(np.abs((dyaw + np.pi) % (2 * np.pi) - np.pi).max() / dt))
        if lim.geofence is not None and fence is None:
            out = ~lim.inside(p)
            if out.any():
                j, i = np.argwhere(out)[0]
                fence = (float(t[j]), int(i), p[j, i])
    problems = []
    for axis, name in enumerate("xyz"):
        if vmax[axis] > lim.v_max[axis] + 1e-6:
            problems.append(f"route: slot speed along {name} reaches {vmax[axis]:.2f} m/s > v_max "
                            f"{lim.v_max[axis]:g}")
    if yaw_rate > lim.yaw_rate_max + 1e-6:
        problems.append(f"route: yaw rate reaches {yaw_rate:.2f} rad/s > yaw_rate_max {lim.yaw_rate_max:g} "
                        f"(yaw mode {r.yaw_mode if r.leg_yaws is None else 'per leg'})")
    if fence is not None:
        t_out, i, at = fence
        problems.append(f"route: vehicle {m.ids[i]}'s slot leaves the geofence at t = {t_out:.1f} s "
                        f"({[round(float(c), 2) for c in at]})")
    if m.flight.phases and mission_duration(m) < r.duration - 1e-6:
        problems.append(f"route: the flight's phases end at {mission_duration(m):.1f} s, before the route "
                        f"reaches its last waypoint at {r.duration:.1f} s")
    line = (f"route: {len(r.points)} waypoints, {r.length:.1f} m, at the last waypoint at t = "
            f"{r.duration:.1f} s (blend {r.blend:.2f} s), peak speed {speed:.2f} m/s, peak acceleration "
            f"{acc:.2f} m/s^2 (limit {r.acceleration:g}), peak yaw rate {yaw_rate:.2f} rad/s")
    return line, problems


def run(args: argparse.Namespace) -> int:
    try:
        m = load_mission(args.mission)
    except MissionError as exc:
        print(f"swarm check: {exc}", file=sys.stderr)
        return 2
    print(f"{m.source}: valid mission '{m.name}', {m.n} vehicles {list(m.ids)}, "
          f"graph {len(m.graph.edges)} edges (algebraic connectivity {m.graph.algebraic_connectivity:.3g}"
          + (f"; {len(m.groups)} groups, each connected and pinned" if m.groups else "") + ")")
    if args.plot is not None:
        from commander.plan_plot import plot_plan

        out = args.plot or f"{Path(m.source).stem}-plan.png"
        try:
            print(f"  plan view: {plot_plan(m, out)}")
        except OSError as exc:
            print(f"swarm check: {out}: cannot write: {exc}", file=sys.stderr)
            return 2
    problems = feasibility(m)
    line, route_problems = route_report(m)
    if line is not None:
        print(f"  {line}")
    problems += route_problems
    problems += phase_report(m)
    problems += transition_report(m)
    problems += group_report(m)
    problems += link_budget(m, args.connect)
    for p in problems:
        print(f"  infeasible: {p}")
    if args.no_sim:
        return 1 if problems else 0
    from commander.replicate import simulate

    ticks = int(round(min(mission_duration(m), args.max_seconds) / m.ts))
    r = simulate(m, ticks=ticks, progress=sys.stderr.isatty())
    met = r.metrics()
    print(f"  dry run ({ticks} ticks, exact DQ kinematics): final error {met['final_error']:.3g} m, "
          f"RMS after settling {_f(met['rms_after_settling'])} m, input violation "
          f"{_f(met.get('input_violation'))}, range violation {_f(met.get('range_violation'))}, "
          f"min separation {_f(met.get('min_separation'))} m, median solve "
          f"{1e3 * met['median_solve_time']:.2f} ms, solver failures {met['solver_failures']}")
    return 1 if problems or met["solver_failures"] else 0


def transition_report(m: Mission, dt: float = 0.02) -> list[str]:
    """Print each formation change's blend (commander.transition): its closest pair against
    d_min, its longest graph edge against d_max, the geofence and its peak slot speed against
    v_max; the problems of the infeasible ones. Nothing for a mission without changes."""
    from commander.transition import Schedule

    sched = m.reference_model.formation
    if not isinstance(sched, Schedule):
        return []
    ref, problems = m.reference_model, []
    iu = np.triu_indices(m.n, 1)
    for old, new, t0, dur in sched.transitions():
        lim = limits_at(m, t0)  # (a blend lies within its phase: that phase's graph and limits)
        edges = [(m.ids.index(a), m.ids.index(b)) for a, b in graph_at(m, t0).edges]
        t = np.linspace(t0, t0 + dur, max(int(dur / dt), 2) + 1)
        p, v = ref.positions(t), ref.velocities(t)
        what = f"transition {old} -> {new}"
        parts = [f"{what}: t = {t0:.1f} s, {dur:.2f} s"]
        if m.n > 1:
            dist = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)[:, iu[0], iu[1]]
            k = int(np.argmin(dist.min(axis=0)))
            dmin = float(dist[:, k].min())
            parts.append(f"closest pair {m.ids[iu[0][k]]}-{m.ids[iu[1][k]]} {dmin:.2f} m (d_min "
                         f"{_f(lim.d_min)})")
            if lim.d_min is not None and dmin < lim.d_min:
                problems.append(f"{what}: slots come {dmin:.2f} m close < d_min {lim.d_min:g}")
        if edges:
            e = max(float(np.linalg.norm(p[:, i] - p[:, j], axis=-1).max()) for i, j in edges)
            parts.append(f"longest edge {e:.1f} m (d_max {_f(lim.d_max)})")
            if lim.d_max is not None and e > lim.d_max:
                problems.append(f"{what}: a graph edge needs {e:.1f} m > d_max {lim.d_max:g}")
        if lim.geofence is not None:
            inside = bool(np.all(lim.inside(p)))
            parts.append("inside the geofence" if inside else "LEAVES the geofence")
            if not inside:
                problems.append(f"{what}: slots leave the geofence")
        vmax = np.abs(v).max(axis=(0, 1))
        parts.append(f"peak slot speed {'/'.join(f'{c:.2f}' for c in vmax)} m/s (v_max "
                     f"{'/'.join(f'{c:g}' for c in lim.v_max)})")
        for axis, name in enumerate("xyz"):
            if vmax[axis] > lim.v_max[axis] + 1e-9:
                problems.append(f"{what}: slot speed along {name} reaches {vmax[axis]:.2f} m/s > v_max "
                                f"{lim.v_max[axis]:g}")
        print(f"  {', '.join(parts)}")
    return problems


def group_mission(m: Mission, g: Group) -> Mission:
    """Group ``g`` as a mission of its own (its vehicles, graph and reference; the same limits),
    so the single-formation checks run on it unchanged."""
    return dataclasses.replace(m, vehicles=tuple(v for i in g.ids for v in m.vehicles if v.id == i),
                               graph=g.graph, reference_model=g.reference, groups=())


def closest_across(m: Mission, dt: float = 0.05) -> tuple[float, int, int, float] | None:
    """The closest two slots of different groups come along the references, over the mission and
    every route: (distance, vehicle a, vehicle b, mission time); None with fewer than two groups."""
    if len(m.groups) < 2:
        return None
    end = max([mission_duration(m)] + [g.reference.trajectory.duration for g in m.groups
                                        if isinstance(g.reference.trajectory, Route)])
    t = np.arange(0.0, end + dt, dt)
    p = m.reference_model.positions(t)  # (T, n, 3)
    gid = np.array([next(k for k, g in enumerate(m.groups) if i in g.ids) for i in m.ids])
    other = gid[:, None] != gid[None, :]
    best: tuple[float, int, int, float] | None = None
    for k in range(0, len(t), 512):  # in blocks: a long route times n^2 pairs stays small in memory
        d = np.linalg.norm(p[k:k + 512, :, None] - p[k:k + 512, None], axis=-1)
        d[:, ~other] = np.inf
        j, a, b = np.unravel_index(int(np.argmin(d)), d.shape)
        if best is None or d[j, a, b] < best[0]:
            best = (float(d[j, a, b]), m.ids[a], m.ids[b], float(t[k + j]))
    return best


def group_report(m: Mission) -> list[str]:
    """Print each group's trajectory, formation and feasibility on its own, and the closest pair
    across groups along the references against d_min; the problems found (named by group).
    Nothing for a mission without groups."""
    problems = []
    for g in m.groups:
        sub = group_mission(m, g)
        traj, form = g.reference.trajectory, g.reference.formation
        print(f"  group {g.name}: vehicles {list(g.ids)}, trajectory {_kind(traj)}, formation {_kind(form)}, "
              f"graph {len(g.graph.edges)} edges (pinned {list(g.graph.pinned_ids)})")
        found = feasibility(sub)
        found += transition_report(sub)  # (its formation changes: printed under the group)
        line, route_problems = route_report(sub)
        if line is not None:
            print(f"    {line}")
        found += route_problems
        print(f"    {'feasible' if not found else f'{len(found)} problem(s)'}")
        problems += [f"group {g.name}: {p}" for p in found]
    pair = closest_across(m)
    if pair is not None:
        d, a, b, t = pair
        ga, gb = m.group_of(a), m.group_of(b)
        print(f"  closest pair across groups: vehicle {a} ({ga.name if ga else '?'}) and {b} "
              f"({gb.name if gb else '?'}) {d:.2f} m at t = {t:.1f} s (d_min {_f(m.limits.d_min)})")
        if m.limits.d_min is not None and d < m.limits.d_min:
            problems.append(f"groups: vehicles {a} and {b} come {d:.2f} m close < d_min {m.limits.d_min:g}")
    return problems


def _kind(x: Any) -> str:
    return {"Hover": "hover", "Climb": "climb", "Polygon": "polygon", "Route": "route",
            "StaticFormation": "static", "CircleFormation": "circle"}.get(type(x).__name__, type(x).__name__)


def link_budget(m: Mission, connect: list[str] | None) -> list[str]:
    """Print each link's budget (links/budget.py: what its vehicles stream at the mission's tick);
    the problems of the links it cannot fit."""
    from commander.flight import mission_urls
    from links.budget import plan_swarm
    from links.transport import LinkError

    urls = mission_urls(m, connect)
    try:
        plans = plan_swarm(urls, m.n, m.ts, m.link.get("bandwidth"), m.link.get("margin", 0.2),
                           m.link.get("rtcm_rate", 0.0))
    except LinkError as exc:
        return [str(exc)]
    problems = []
    for p in plans:
        if p.capacity is None and len(plans) > 1:
            continue  # (a UDP port each: nothing to say per vehicle)
        for line in p.lines():
            print(f"  {line}")
        if not p.fits:
            problems.append(f"link {p.address} cannot carry {p.vehicles} vehicles at Ts = {m.ts:g} s: "
                            f"{p.problem}")
    return problems


def _f(v: Any) -> str:
    return "-" if v is None else f"{v:.3g}"


def add_parser(sub: Any) -> None:
    p = sub.add_parser("check", help="validate a mission and dry-run it without flying")
    p.add_argument("mission")
    p.add_argument("--no-sim", action="store_true", help="only validate and check the reference")
    p.add_argument("--connect", action="append", metavar="URL",
                   help="the links to budget, as swarm fly's --connect (default: the mission's)")
    p.add_argument("--max-seconds", type=float, default=60.0, help="dry-run length cap (s)")
    p.add_argument("--plot", nargs="?", const="", metavar="FILE.png",
                   help="draw the plan from above (route, geofence, slots at each phase's start and end); "
                        "default file MISSION-plan.png")
    p.set_defaults(func=run)
