"""A phase's own `graph`, `limits` and `trajectory` (docs/missions.md, "Graphs, limits and
trajectories per phase").

The graph and the limits a phase sets hold from its start (mission time, known in advance) to
the next phase that sets its own: each is a *segment*, and the Net-MPC gets one prebuilt
structure per segment (commander.netmpc.structures), selected by the tick's mission time. A
phase's trajectory runs on the phase's clock (its t = 0 is the phase's start) and is blended in
from the trajectory in force like a formation change (commander.transition's quintic
smoothstep): the reference point stays continuous in position, velocity and acceleration.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from commander import transition
from commander.graph import Graph
from commander.mission import Flight, Limits, Mission, _graph, _limits, _trajectory
from commander.netmpc.structures import PHASE_FIELDS
from commander.reference import Trajectory
from commander.yaml_fields import Fields, Within

SECTION_KEYS = ("graph", "limits", "trajectory")


@dataclass(frozen=True)
class Segment:
    """The graph and limits in force from phase ``index`` (``name``) on, from mission time ``start``."""

    name: str
    index: int
    start: float
    limits: Limits
    graph: Graph
    sets: tuple[str, ...]  # what the phase set itself: "graph", and the limit keys it gave


@dataclass(frozen=True)
class TrajectorySchedule:
    """Trajectories in force from their phases' starts, each blended in over ``durations[j]``.

    ``pieces[0]`` runs on mission time from the start; ``pieces[j]`` (j >= 1) on its phase's
    clock, ``t - starts[j]``: c(t) = c_prev(t) + s(tau) (c_j(t) - c_prev(t)), tau = (t -
    starts[j]) / durations[j]. A route's heading (its yaw mode) blends the same way, the short
    way round; a trajectory without one contributes 0."""

    pieces: tuple[Trajectory, ...]
    starts: tuple[float, ...]
    durations: tuple[float, ...]
    names: tuple[str, ...]

    def _local(self, j: int, t: np.ndarray) -> np.ndarray:
        return t if j == 0 else t - self.starts[j]

    def _s(self, j: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, ds = transition.smoothstep((t - self.starts[j]) / self.durations[j])
        return s, ds / self.durations[j]

    def position(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        c = self.pieces[0].position(t)
        for j in range(1, len(self.pieces)):
            s, _ = self._s(j, t)
            c = c + s[..., None] * (self.pieces[j].position(self._local(j, t)) - c)
        return c

    def velocity(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        c, v = self.pieces[0].position(t), self.pieces[0].velocity(t)
        for j in range(1, len(self.pieces)):
            s, sd = self._s(j, t)
            cj, vj = self.pieces[j].position(self._local(j, t)), self.pieces[j].velocity(self._local(j, t))
            v = v + s[..., None] * (vj - v) + sd[..., None] * (cj - c)
            c = c + s[..., None] * (cj - c)
        return v

    def yaw(self, t: np.ndarray, positions: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        y = _piece_yaw(self.pieces[0], t, positions)
        for j in range(1, len(self.pieces)):
            s, _ = self._s(j, t)
            d = _piece_yaw(self.pieces[j], self._local(j, t), positions) - y
            y = y + s[..., None] * ((d + math.pi) % (2 * math.pi) - math.pi)
        return y

    def transitions(self) -> list[tuple[str, str, float, float]]:
        """(from, to, start, duration) of every trajectory change."""
        return [(self.names[j - 1], self.names[j], self.starts[j], self.durations[j])
                for j in range(1, len(self.pieces))]


def _piece_yaw(piece: Trajectory, t: np.ndarray, positions: np.ndarray) -> np.ndarray:
    yaw = getattr(piece, "yaw", None)
    return yaw(t, positions) if yaw is not None else np.zeros(np.shape(positions)[:-1])


def parse(ctx: Fields, raw_flight: Any, flight: Flight, ids: tuple[int, ...], limits: Limits, graph: Graph,
          trajectory: Trajectory | None, origin: tuple[float, float, float] | None, grouped: bool
          ) -> tuple[Flight, tuple[Segment, ...], Trajectory | None]:
    """The phases' own sections: the flight with them on its phases, the segments (empty when no
    phase sets a graph or limits) and the mission's trajectory (a TrajectorySchedule when a phase
    sets one). ``raw_flight``: the `flight` section, already validated by the loader's _flight."""
    if not grouped:
        from commander.group_phases import check_names

        check_names(ctx, raw_flight, (), False)
    raw = raw_flight.get("phases", []) if isinstance(raw_flight, Mapping) else []
    phases, segments = list(flight.phases), []
    cur_limits, cur_graph = limits, graph
    changes: list[tuple[str, Trajectory, float, float]] = []
    for k, (pd, ph) in enumerate(zip(raw, flight.phases)):
        given = [key for key in SECTION_KEYS if key in pd]
        if not given:
            continue
        p = f"flight.phases[{k}]"
        for key in given:
            if grouped and key != "limits":
                raise ctx.fail(f"{p}.{key}", f"not with groups (each group flies its own {key}: give it in "
                                             f"groups.NAME.{key})")
            if ph.start is None:
                raise ctx.fail(f"{p}.{key}", "needs every earlier phase to have a duration (an earlier "
                                             "phase waits until converged, so when this one starts is not "
                                             "known in advance; the Net-MPC structure and the reference are "
                                             "functions of mission time)")
        start = float(ph.start)  # type: ignore[arg-type]
        sets: list[str] = []
        if "limits" in pd:
            cur_limits, keys = _phase_limits(ctx, pd["limits"], p, cur_limits)
            sets += keys
        if "graph" in pd:
            cur_graph = _graph(Within(ctx.source, p, "graph"), pd["graph"], ids)
            sets.append("graph")
        traj = None
        if "trajectory" in pd:
            traj = _trajectory(Within(ctx.source, p, "trajectory"), pd["trajectory"], origin, cur_limits)
            changes.append((ph.name, traj, start, _blend(ctx, p, ph, trajectory, changes, traj, cur_limits)))
        if sets:
            segments.append(Segment(ph.name, k, start, cur_limits, cur_graph, tuple(sets)))
        phases[k] = dataclasses.replace(ph, graph=cur_graph if "graph" in pd else None,
                                        limits=cur_limits if "limits" in pd else None, trajectory=traj)
    if changes and trajectory is not None:
        first = flight.phases[0].name if changes[0][2] > 0 else "trajectory"
        trajectory = _scheduled(trajectory, changes, first)
    return dataclasses.replace(flight, phases=tuple(phases)), tuple(segments), trajectory


def _scheduled(base: Trajectory, changes: list[tuple[str, Trajectory, float, float]], first: str
               ) -> TrajectorySchedule:
    """``base`` then each change (phase name, trajectory, start, blend duration)."""
    return TrajectorySchedule((base, *(c[1] for c in changes)), (-math.inf, *(c[2] for c in changes)),
                              (1.0, *(c[3] for c in changes)), (first, *(c[0] for c in changes)))


def _phase_limits(ctx: Fields, s: Any, p: str, cur: Limits) -> tuple[Limits, list[str]]:
    """A phase's `limits` over those in force: only the Net-MPC's per-phase fields."""
    d = ctx.section(s, f"{p}.limits", PHASE_FIELDS)
    if "d_min" in d and d["d_min"] is None and cur.d_min is not None:
        raise ctx.fail(f"{p}.limits.d_min", f"d_min is held throughout the flight: a phase may change it "
                                            f"(in force: {cur.d_min:g} m), not turn it off")
    merged: dict[str, Any] = {f.name: getattr(cur, f.name) for f in dataclasses.fields(Limits)}
    merged["v_max"] = list(cur.v_max)
    merged["geofence"] = None if cur.geofence is None else {"min": list(cur.geofence[0]),
                                                            "max": list(cur.geofence[1])}
    merged.update(d)
    return _limits(Within(ctx.source, p, "limits"), merged), list(d)


def _blend(ctx: Fields, p: str, ph: Any, base: Trajectory | None, changes: list, new: Trajectory,
           limits: Limits) -> float:
    """The trajectory blend's duration: the phase's `transition.duration`, else the reference
    point's jump at half v_max per axis (transition.default_duration); within the phase."""
    if base is None:
        raise ctx.fail(f"{p}.trajectory", "needs a top-level trajectory to change from")
    if ph.transition is not None:
        dur = float(ph.transition)
    else:
        old = _scheduled(base, changes, "").position(np.asarray(ph.start))
        dur = transition.default_duration(old[None], new.position(np.asarray(0.0))[None], limits.v_max)
    if ph.duration is not None and dur > ph.duration + 1e-9:
        raise ctx.fail(f"{p}.transition", f"the trajectory's blend takes {dur:.2f} s, longer than the "
                                          f"phase's duration {ph.duration:g} s: lengthen the phase or give "
                                          "a shorter transition.duration")
    return dur


def end_time(m: Mission) -> float:
    """The mission time the fixed-duration phases end (0 without phase sections)."""
    changing = any(isinstance(g.reference.formation, transition.Schedule) for g in m.groups)
    if not m.segments and not changing and not isinstance(m.reference_model.trajectory, TrajectorySchedule):
        return 0.0
    return sum(ph.duration or 0.0 for ph in m.flight.phases)


def spans(m: Mission, end: float) -> list[tuple[float, float, Limits, Graph, Segment | None]]:
    """[(t0, t1, limits, graph, segment)] of the mission up to ``end``: one for the mission's own
    graph and limits (segment None), then one per segment."""
    bounds = [(0.0, m.limits, m.graph, None)] + [(s.start, s.limits, s.graph, s) for s in m.segments]
    out = []
    for k, (t0, lim, g, seg) in enumerate(bounds):
        t1 = bounds[k + 1][0] if k + 1 < len(bounds) else max(end, t0)
        out.append((t0, t1, lim, g, seg))
    return out


def check(ctx: Fields, m: Mission, times: np.ndarray, p: np.ndarray) -> None:
    """The slots' separation and the graph's range, each span against its own d_min, d_max and
    graph (``p``: the desired positions (T, n, 3) at ``times``)."""
    iu = np.triu_indices(m.n, 1)
    parts = spans(m, float(times[-1]))
    for k, (t0, t1, lim, g, seg) in enumerate(parts):
        sel = (times >= t0 - 1e-9) & ((times < t1 - 1e-9) if k + 1 < len(parts) else True)
        if not sel.any():
            continue
        ts_, ps = times[sel], p[sel]
        name = "" if seg is None else f" of phase {seg.name!r}"
        if lim.d_min is not None and m.n > 1:
            dist = np.linalg.norm(ps[:, :, None] - ps[:, None], axis=-1)[:, iu[0], iu[1]]
            if dist.min() < lim.d_min:
                j, q = np.unravel_index(int(np.argmin(dist)), dist.shape)
                field_ = f"flight.phases[{seg.index}].limits.d_min" if seg and "d_min" in seg.sets else \
                    _blame(m, float(ts_[j]))
                raise ctx.fail(field_, f"two slots come {dist.min():.3g} m apart, closer than the d_min "
                                       f"{lim.d_min:g}{name} (vehicles {m.ids[iu[0][q]]} and "
                                       f"{m.ids[iu[1][q]]} at t = {ts_[j]:.1f} s)")
        if lim.d_max is not None:
            for i, j in g.edges:
                a, b = m.ids.index(i), m.ids.index(j)
                dm = float(np.linalg.norm(ps[:, a] - ps[:, b], axis=-1).max())
                if dm > lim.d_max:
                    field_ = "formation" if seg is None else f"flight.phases[{seg.index}]." + (
                        "limits.d_max" if "d_max" in seg.sets else "graph")
                    raise ctx.fail(field_, f"linked vehicles {i} and {j} are {dm:.3g} m apart, beyond the "
                                           f"d_max {lim.d_max:g}{name}")


def _blame(m: Mission, t: float) -> str:
    from commander.mission import _where

    return _where(m, t)


def netmpc_phases(m: Mission, **overrides: Any) -> list[tuple[float, Any, np.ndarray, np.ndarray]]:
    """NetMpc's ``phases``: each segment's (start, MpcConfig, adjacency, pinned)."""
    out = []
    for s in m.segments:
        kw = {f: getattr(s.limits, f) for f in PHASE_FIELDS}
        if m.attitude is not None:
            kw.pop("v_max")  # (the attitude mode's input box is an acceleration's: the flight's)
        out.append((s.start, m.mpc_config(**{**kw, **overrides}), s.graph.adjacency, s.graph.pinned))
    return out


def limits_at(m: Mission, t: float) -> Limits:
    """The limits in force at mission time t."""
    return next((s.limits for s in reversed(m.segments) if t + 1e-9 >= s.start), m.limits)


def graph_at(m: Mission, t: float) -> Graph:
    """The graph in force at mission time t."""
    return next((s.graph for s in reversed(m.segments) if t + 1e-9 >= s.start), m.graph)


