"""A QGroundControl plan as a swarm mission, and a mission's route back as a plan.

Import: the plan's waypoints become a `route` trajectory (lat/lon as the plan gave them, `alt`
for AMSL frames, `rel_alt` for frames relative to home), its plannedHomePosition the mission's
`origin`, its inclusion polygon the geofence box around it; everything else (vehicles,
formation, graph, controller, limits) comes from a base mission. The result is validated by the
mission loader, and a problem on a waypoint is reported on the plan item that placed it.

Export: the route's waypoints (the virtual leader's path) converted back with pymap3d from the
origin: a NAV_TAKEOFF at the first, a DO_CHANGE_SPEED where the leg speed changes, NAV_WAYPOINTs
with their hold times, and the mission's ending (RTL, LAND, or none for hold).
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from commander.mission import MISSIONS_DIR, Mission, MissionError, parse_mission
from commander.qgc_plan import (
    CHANGE_SPEED,
    FRAME_MISSION,
    FRAME_REL,
    LAND,
    LOITER_TIME,
    RTL,
    TAKEOFF,
    WAYPOINT,
    Plan,
    PlanError,
    plan_document,
    simple_item,
)
from commander.route import Route

DEFAULT_BASE = MISSIONS_DIR / "route.yaml"
SETTLE = 3.0  # s the route phase lasts beyond the route's end: the swarm settles on the last waypoint
FENCE_Z = (-1.0, 120.0)  # m (ENU z) of a fence box from a plan polygon without a base fence: 120 m ceiling
_WP_FIELD = re.compile(r"^trajectory\.waypoints\[(\d+)\]")


def compass_to_enu(deg: float) -> float:
    """A compass heading (deg clockwise from north) as the route's ENU yaw (rad from east, CCW)."""
    return math.radians((90.0 - deg + 180.0) % 360.0 - 180.0)


def enu_to_compass(yaw: float) -> float:
    return (90.0 - math.degrees(yaw)) % 360.0


def plan_mission_data(plan: Plan, base: dict[str, Any], base_name: str) -> tuple[dict[str, Any], list[str]]:
    """The mission (as YAML data) that flies ``plan`` with ``base``'s swarm; notes for the operator."""
    data = copy.deepcopy(base)
    notes = list(plan.notes)
    old = data.get("trajectory") if isinstance(data.get("trajectory"), dict) else {}
    traj: dict[str, Any] = {"type": "route"}
    if old.get("type") == "route":
        for k in ("acceleration", "start_time"):
            if k in old:
                traj[k] = old[k]
    fixed = {"mode": "fixed", "yaw": compass_to_enu(plan.yaw)} if plan.yaw is not None else None
    traj["yaw"] = fixed or {"mode": "track"}
    wps = []
    for w in plan.waypoints:
        wd: dict[str, Any] = {"lat": w.lat, "lon": w.lon}
        if w.rel:
            wd["rel_alt"] = _clean(w.alt - plan.home[2])
        else:
            wd["alt"] = w.alt
        if w.speed is not None:
            wd["speed"] = w.speed
        if w.loiter > 0:
            wd["loiter"] = w.loiter
        wps.append(wd)
    traj["waypoints"] = wps
    data["trajectory"] = traj
    data["origin"] = {"lat": plan.home[0], "lon": plan.home[1], "alt": plan.home[2]}
    first = plan.waypoints[0]
    takeoff = plan.takeoff_altitude if plan.takeoff_altitude is not None else first.alt - plan.home[2]
    if takeoff <= 0:
        raise PlanError(f"{plan.source}: mission.items[{first.item}]: the first waypoint is {takeoff:g} m "
                        "above home: the swarm takes off to it, so it must be above home")
    data["flight"] = {"takeoff_altitude": _clean(takeoff), "phases": [{"name": "route", "duration": 60.0}],
                      "end": plan.end}
    limits = data.setdefault("limits", {}) if isinstance(data.get("limits"), dict) else {}
    data["limits"] = limits
    base_fence = limits.pop("geofence", None)
    if plan.fence is not None:
        limits["geofence"], note = _fence_box(plan, base_fence)
        if note:
            notes.append(note)
    elif base_fence is not None:
        notes.append(f"the plan has no geofence: the base's limits.geofence (a box around {base_name}'s "
                     "origin) was dropped")
    data["name"] = Path(plan.source).stem
    data["description"] = (f"QGroundControl plan {Path(plan.source).name}: {len(plan.waypoints)} waypoints, "
                           f"ending {plan.end}; swarm from {base_name}")
    m = build_mission(plan, data)
    r = m.reference_model.trajectory
    assert isinstance(r, Route)
    dur = math.ceil((r.duration + SETTLE) * 10) / 10
    data["flight"]["phases"][0]["duration"] = dur
    sim = data.setdefault("simulation", {}) if isinstance(data.get("simulation"), dict) else {}
    data["simulation"] = sim
    sim["duration"] = dur
    build_mission(plan, data)
    if plan.fence is not None:
        _inside_polygon(plan, m)
    return data, notes


def build_mission(plan: Plan, data: dict[str, Any]) -> Mission:
    """Validate the mission data; a waypoint's problem is reported on the plan item that placed it."""
    try:
        return parse_mission(data, plan.source)
    except MissionError as e:
        msg = str(e).removeprefix(f"{plan.source}: ")
        hit = _WP_FIELD.match(msg)
        if hit:
            k = int(hit.group(1))
            item = plan.waypoints[k].item if k < len(plan.waypoints) else "?"
            msg = f"mission.items[{item}] (as trajectory.waypoints[{k}]){msg[hit.end():]}"
        else:
            msg = f"(as a mission) {msg}"
        raise PlanError(f"{plan.source}: {msg}") from None


def _clean(x: float) -> float:
    """A value computed from the plan's own numbers, rounded where float noise is all it adds."""
    return float(round(x, 6))


def _fence_box(plan: Plan, base_fence: Any) -> tuple[dict[str, list[float]], str]:
    """The ENU box around the inclusion polygon, z from the base's fence (else FENCE_Z)."""
    assert plan.fence is not None
    e, n = _polygon_enu(plan)
    z = FENCE_Z
    if isinstance(base_fence, dict) and isinstance(base_fence.get("min"), list) and isinstance(
            base_fence.get("max"), list) and len(base_fence["min"]) == 3 and len(base_fence["max"]) == 3:
        z = (float(base_fence["min"][2]), float(base_fence["max"][2]))
    box = {"min": [_clean(e.min()), _clean(n.min()), z[0]], "max": [_clean(e.max()), _clean(n.max()), z[1]]}
    area = 0.5 * abs(float(np.dot(e, np.roll(n, 1)) - np.dot(n, np.roll(e, 1))))
    bbox = float((e.max() - e.min()) * (n.max() - n.min()))
    note = ""
    if bbox > area * 1.01:
        note = (f"{plan.fence_field}: not an east-north rectangle: the mission's geofence is its bounding "
                f"box ({100 * (bbox / max(area, 1e-9) - 1):.0f} % larger); the route was checked inside the "
                "polygon")
    return box, note


def _polygon_enu(plan: Plan) -> tuple[np.ndarray, np.ndarray]:
    assert plan.fence is not None
    lat = np.array([p[0] for p in plan.fence])
    lon = np.array([p[1] for p in plan.fence])
    e, n, _ = pymap3d.geodetic2enu(lat, lon, np.full(len(lat), plan.home[2]), *plan.home)
    return np.asarray(e, float), np.asarray(n, float)


def _inside_polygon(plan: Plan, m: Mission) -> None:
    """Every slot along the whole route inside the plan's polygon itself (the box is looser)."""
    from matplotlib.path import Path as MplPath

    r = m.reference_model.trajectory
    assert isinstance(r, Route)
    e, n = _polygon_enu(plan)
    poly = MplPath(np.column_stack([e, n]))
    t = np.arange(0.0, r.duration + 0.25, 0.25)
    p = m.reference_model.positions(t)  # (T, n, 3)
    inside = poly.contains_points(p[..., :2].reshape(-1, 2), radius=1e-6).reshape(p.shape[:2])
    inside |= poly.contains_points(p[..., :2].reshape(-1, 2), radius=-1e-6).reshape(p.shape[:2])
    if not inside.all():
        j, i = np.argwhere(~inside)[0]
        at = [round(float(c), 2) for c in p[j, i]]
        raise PlanError(f"{plan.source}: {plan.fence_field}: vehicle {m.ids[i]}'s slot leaves the inclusion "
                        f"polygon at t = {t[j]:.1f} s (ENU {at})")


def load_base(path: str | Path | None) -> tuple[dict[str, Any], str]:
    """The base mission's YAML data (validated as a mission first) and its name."""
    from commander.mission import load_mission
    from commander.yaml_fields import read_yaml  # (the strict reader: duplicate keys fail)

    p = Path(path) if path is not None else DEFAULT_BASE
    m = load_mission(p)
    data = read_yaml(Path(m.source))
    return data, str(p)


# ---------------------------------------------------------------------------- export
def mission_plan(m: Mission, group: str | None = None) -> dict[str, Any]:
    """The mission's route (the virtual leader's waypoints) as a QGC plan document; with groups,
    group ``group``'s (a plan carries one route, each group flies its own)."""
    field_ = "trajectory"
    if m.groups:
        from commander.check import group_mission

        names = ", ".join(g.name for g in m.groups)
        if group is None:
            raise MissionError(f"{m.source}: groups: a plan carries one route and each group flies its own: "
                               f"name the group (groups: {names})")
        try:
            m, field_ = group_mission(m, m.group(group)), f"groups.{group}.trajectory"
        except LookupError as exc:
            raise MissionError(f"{m.source}: groups: {exc.args[0]}") from None
    elif group is not None:
        raise MissionError(f"{m.source}: groups: the mission has no groups (no group {group!r} to export)")
    r = m.reference_model.trajectory
    if not isinstance(r, Route):
        raise MissionError(f"{m.source}: {field_}: a plan exports a route (type: route), this one is "
                           f"{type(r).__name__.lower()}")
    if m.origin is None:
        raise MissionError(f"{m.source}: origin: missing (a plan is geodetic: give origin: "
                           "{lat, lon, alt})")
    home = tuple(float(c) for c in m.origin)
    pts = np.asarray(r.points, float)
    lat, lon, alt = pymap3d.enu2geodetic(pts[:, 0], pts[:, 1], pts[:, 2], *home)
    rel = np.asarray(alt, float) - home[2]
    yaw: float | None = None
    if r.yaw_mode == "fixed":
        yaw = enu_to_compass(r.yaw_fixed)
    items: list[dict[str, Any]] = []

    def add(cmd: int, frame: int, params: list[float | None]) -> None:
        items.append(simple_item(len(items) + 1, cmd, frame, params))

    def at(k: int) -> list[float]:
        return [round(float(lat[k]), 10), round(float(lon[k]), 10), _clean(float(rel[k]))]  # (10 um)

    add(TAKEOFF, FRAME_REL, [0, 0, 0, yaw, *at(0)])
    if r.loiters[0] > 0:
        add(LOITER_TIME, FRAME_REL, [float(r.loiters[0]), 0, 0, yaw, *at(0)])
    speed = float(r.speeds[0])
    for k in range(1, len(pts)):
        if float(r.speeds[k - 1]) != speed:
            speed = float(r.speeds[k - 1])
            add(CHANGE_SPEED, FRAME_MISSION, [1, speed, -1, 0, 0, 0, 0])
        leg = None if r.leg_yaws is None else r.leg_yaws[k - 1]  # (a leg's own fixed heading: its param 4)
        here = yaw if leg is None else (enu_to_compass(leg.yaw) if leg.mode == "fixed" else None)
        add(WAYPOINT, FRAME_REL, [float(r.loiters[k]), 0, 0, here, *at(k)])
    if m.flight.end == "rtl":
        add(RTL, FRAME_MISSION, [0, 0, 0, 0, 0, 0, 0])
    elif m.flight.end == "land":
        add(LAND, FRAME_REL, [0, 0, 0, yaw, *at(len(pts) - 1)[:2], 0.0])
    fence = None
    if m.limits.geofence is not None:
        (x0, y0, _), (x1, y1, _) = m.limits.geofence
        ce, cn = np.array([x0, x1, x1, x0]), np.array([y1, y1, y0, y0])  # NW, NE, SE, SW: clockwise
        flat, flon, _ = pymap3d.enu2geodetic(ce, cn, np.zeros(4), *home)
        fence = [(round(float(a), 10), round(float(b), 10)) for a, b in zip(flat, flon)]
    return plan_document(home, items, float(r.speeds[0]), fence)  # type: ignore[arg-type]
