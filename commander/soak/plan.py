"""The soak mission: a mission template (missions/soak.yaml) resized to N vehicles and M minutes.

What depends on N and M is rewritten, the rest is the template's: the vehicles 1..N; a circle
formation's diameter grown so that neighbours stay ``_SPACING`` apart; the phases' durations
scaled so that they add up to M minutes; a polygon's laps so that the leader moves until the
end; the simulated duration the cross-checks cover. The result is validated like any mission
and written beside the soak's logs, so the flight can be re-flown with ``swarm demo``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import yaml

from commander.mission import MISSIONS_DIR, Mission, MissionError, parse_mission
from commander.yaml_fields import read_yaml

DEFAULT_MISSION = MISSIONS_DIR / "soak.yaml"
_SPACING = 2.6  # m between ring neighbours at least (d_min 1 m, with room for a drop's obstacle)


def soak_mission(template: str | Path, vehicles: int, minutes: float) -> tuple[Mission, dict[str, Any]]:
    """The validated mission and its YAML data (to write out)."""
    path = Path(template)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise MissionError(f"{path}: <top>: a mission is a mapping")
    if vehicles < 2:
        raise MissionError(f"--vehicles: a soak needs at least 2 vehicles, got {vehicles}")
    if not (minutes > 0 and math.isfinite(minutes)):
        raise MissionError(f"--minutes: must be > 0, got {minutes}")
    data = copy.deepcopy(data)
    length = 60.0 * minutes
    data["vehicles"] = list(range(1, vehicles + 1))
    form = data.get("formation")
    if isinstance(form, dict) and form.get("type") == "circle":
        dia = form.get("diameter")
        mean = dia.get("mean") if isinstance(dia, dict) else dia
        if isinstance(mean, (int, float)):
            need = _SPACING / math.sin(math.pi / vehicles) if vehicles > 2 else _SPACING
            if need > mean:
                grown = math.ceil(need * 1000) / 1000
                form["diameter"] = {**dia, "mean": grown} if isinstance(dia, dict) else grown
    elif isinstance(form, dict) and form.get("type") == "static":
        raise MissionError(f"{path}: formation: a soak template needs a circle formation (any N), "
                           f"not static slots")
    flight = data.setdefault("flight", {})
    phases = flight.get("phases") if isinstance(flight, dict) else None
    if not isinstance(phases, list) or not phases or not all(
            isinstance(p, dict) and isinstance(p.get("duration"), (int, float)) for p in phases):
        raise MissionError(f"{path}: flight.phases: a soak template needs phases with a duration each "
                           f"(they are scaled to --minutes)")
    total = sum(float(p["duration"]) for p in phases)
    for p in phases:
        p["duration"] = round(float(p["duration"]) * length / total, 3)
    traj = data.get("trajectory")
    polygon = isinstance(traj, dict) and traj.get("type") == "polygon"
    if polygon and isinstance(traj.get("period"), (int, float)):
        moving = length - float(traj.get("start_time", 0.0)) - float(traj.get("blend", 4.0))
        if moving <= 0:
            raise MissionError(f"--minutes: {minutes:g} min is shorter than the template's "
                               f"trajectory.start_time")
        traj["laps"] = round(moving / float(traj["period"]), 4)
    data.setdefault("simulation", {})["duration"] = length
    data["name"] = f"{data.get('name', 'soak')}-{vehicles}v-{minutes:g}min"
    return parse_mission(data, str(path)), data


def write_mission(data: dict[str, Any], path: Path) -> None:
    path.write_text("# written by swarm soak from its template (commander/soak/plan.py)\n"
                    + yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


def relaunch_mission(data: dict[str, Any], survivors: list[int],
                     source: str) -> tuple[Mission, dict[str, Any]]:
    """The same mission for the vehicles that are left, as a short sortie after the soak: its
    pre-flight checks are what a relaunch asks of every vehicle (a refusal ends it there)."""
    d = copy.deepcopy(data)
    d["vehicles"] = list(survivors)
    d["name"] = f"{data.get('name', 'soak')}-relaunch"
    d["flight"]["phases"] = [{"name": "relaunch", "duration": 5.0}]
    d.setdefault("failsafe", {})["connect_timeout"] = 10.0
    d["simulation"]["duration"] = 5.0
    if d.get("formation", {}).get("type") == "circle" and "phase" in d["formation"]:
        del d["formation"]["phase"]
    if d.get("trajectory", {}).get("type") == "polygon":
        d["trajectory"]["laps"] = 0.01
    return parse_mission(d, source), d
