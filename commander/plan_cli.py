"""`swarm plan import FILE.plan` and `swarm plan export MISSION`: QGroundControl plans in and out.

Import writes a mission YAML (a route over the plan's waypoints, the swarm from ``--base``);
export writes the mission's route as a .plan, or every vehicle's planned path as KML (by the
output's suffix). Every problem is one line ``<file>: <field>: <problem>`` and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

from commander.mission import MissionError, load_mission
from commander.qgc_plan import PlanError, read_plan


def run_import(args: argparse.Namespace) -> int:
    from commander.plan_convert import load_base, plan_mission_data

    try:
        plan = read_plan(args.plan)
        base, base_name = load_base(args.base)
        data, notes = plan_mission_data(plan, base, base_name)
    except (PlanError, MissionError) as e:
        print(f"swarm plan import: {e}", file=sys.stderr)
        return 2
    out = Path(args.output) if args.output else Path(args.plan).with_suffix(".yaml")
    header = (f"# Imported by `swarm plan import` from the QGroundControl plan {Path(args.plan).name};\n"
              f"# the swarm (vehicles, formation, graph, controller, limits) from {base_name}.\n")
    for n in notes:
        header += f"# note: {n}\n"
    try:
        out.write_text(header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=110),
                       encoding="utf-8")
    except OSError as e:
        print(f"swarm plan import: {out}: cannot write: {e}", file=sys.stderr)
        return 2
    ph = data["flight"]["phases"][0]["duration"]
    print(f"{out}: mission '{data['name']}': {len(plan.waypoints)} waypoints from {args.plan}, yaw "
          f"{data['trajectory']['yaw']['mode']}, ending {plan.end}, route phase {ph:g} s")
    for n in notes:
        print(f"  note: {n}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from commander.kml import write_kml
    from commander.plan_convert import mission_plan

    try:
        m = load_mission(args.mission)
        out = Path(args.output) if args.output else Path(Path(args.mission).stem + ".plan")
        if out.suffix.lower() == ".kml":
            write_kml(m, out)
            what = f"KML, {m.n} vehicle paths and the route"
        elif out.suffix.lower() == ".plan" and m.groups and args.group is None:
            return _export_groups(m, out)
        elif out.suffix.lower() == ".plan":
            doc = mission_plan(m, args.group)
            out.write_text(json.dumps(doc, indent=4) + "\n", encoding="utf-8")
            what = f"QGroundControl plan, {len(doc['mission']['items'])} items" + (
                f", group {args.group}'s route" if args.group else "")
        else:
            print(f"swarm plan export: {out}: unknown output type (want .plan or .kml)", file=sys.stderr)
            return 2
    except MissionError as e:
        print(f"swarm plan export: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"swarm plan export: {args.output}: cannot write: {e}", file=sys.stderr)
        return 2
    print(f"{out}: {what} from {m.source}")
    return 0


def _export_groups(m: Any, out: Path) -> int:
    """A mission flown as groups: one plan per group that flies a route, OUT-GROUP.plan (a plan
    carries one route); an error when no group does."""
    from commander.plan_convert import mission_plan
    from commander.route import Route

    routes = [g for g in m.groups if isinstance(g.reference.trajectory, Route)]
    if not routes:
        raise MissionError(f"{m.source}: groups: no group flies a route (type: route): nothing to export")
    for g in routes:
        doc = mission_plan(m, g.name)
        path = out.with_name(f"{out.stem}-{g.name}.plan")
        path.write_text(json.dumps(doc, indent=4) + "\n", encoding="utf-8")
        print(f"{path}: QGroundControl plan, {len(doc['mission']['items'])} items, group {g.name}'s route "
              f"from {m.source}")
    for g in m.groups:
        if g not in routes:
            print(f"  group {g.name}: no route ({type(g.reference.trajectory).__name__.lower()}), no plan")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("plan", help="QGroundControl plans: import a .plan as a mission, export a mission")
    ps = p.add_subparsers(dest="plan_command", required=True)
    i = ps.add_parser("import", help="a QGroundControl .plan as a mission with a route trajectory")
    i.add_argument("plan", metavar="FILE.plan")
    i.add_argument("-o", "--output", metavar="MISSION.yaml", help="default: FILE.yaml beside the plan")
    i.add_argument("--base", metavar="MISSION.yaml",
                   help="the swarm to fly it with (vehicles, formation, graph, controller, limits); "
                        "default: missions/route.yaml")
    i.set_defaults(func=run_import)
    e = ps.add_parser("export", help="a mission's route as a .plan, or its planned paths as .kml")
    e.add_argument("mission")
    e.add_argument("-o", "--output", metavar="OUT.plan|OUT.kml", help="default: MISSION.plan here")
    e.add_argument("--group", metavar="NAME", help="a mission flown as groups: that group's route (default: "
                                                   "OUT-GROUP.plan for every group that flies a route)")
    e.set_defaults(func=run_export)
