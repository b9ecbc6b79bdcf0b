"""`swarm prepare [MISSION ...]`: compile a mission's native code into the cache before flying.

A flight's solver process otherwise compiles the point functions and the condensing (seconds,
more on a machine busy with PX4 instances) beside its first ticks. One tick of each mission's
Net-MPC at its reference slots builds everything a tick at its vehicle count compiles, into
the cache every later process reads (commander/netmpc/native.py, docs/native.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from typing import Any

from commander.mission import MISSIONS_DIR, Mission, MissionError, load_mission

DEFAULT_MISSION = str(MISSIONS_DIR / "hexagon.yaml")


@dataclass(frozen=True)
class Prepared:
    """One mission's tick: whether it solved, its status and its wall time (s, the Net-MPC's
    construction and its first tick)."""

    ok: bool
    status: str
    seconds: float


def first_tick(mission: Mission) -> Prepared:
    """Build the mission's Net-MPC as the runner does and run one tick on its reference at the
    slots (every problem, point function and kernel of that vehicle count built)."""
    from commander.netmpc import NetMpc

    t0 = time.perf_counter()
    from commander.phase_sections import netmpc_phases

    mpc = NetMpc(mission.mpc_config(), mission.graph.adjacency, mission.graph.pinned, list(mission.ids),
                 phases=netmpc_phases(mission))
    x_ref, u_ref = mission.reference(0.0, mission.horizon, mission.ts)
    res = mpc.tick(x_ref[:, 0], x_ref, u_ref, 0.0)
    return Prepared(bool(res.ok), res.status, time.perf_counter() - t0)


def run(args: argparse.Namespace) -> int:
    from commander.netmpc import native

    missions: list[Mission] = []
    for path in args.missions or [DEFAULT_MISSION]:
        try:
            missions.append(load_mission(path))
        except MissionError as exc:
            print(f"swarm prepare: {exc}", file=sys.stderr)
            return 2
    where = "" if native.cache_writable() else " (not writable: compiles last this process only)"
    print(f"native code cache: {native.cache_dir()}{where}")
    failed = False
    for m in missions:
        p = first_tick(m)
        failed |= not p.ok
        verdict = "ok" if p.ok else f"NOT ok: {p.status}"
        print(f"{m.source}: {m.n} vehicles, tick {verdict} in {p.seconds:.2f} s")
    print(_names("compiled", native.compiled()))
    print(_names("found cached", native.cached()))
    if native.missing():
        print(_names("not compiled (the warnings above say why; interpreted / numpy paths run them)",
                     native.missing()))
        failed = True
    return 1 if failed else 0


def _names(what: str, names: tuple[str, ...]) -> str:
    return f"{what} ({len(names)}): {', '.join(names) if names else '-'}"


def add_parser(sub: Any) -> None:
    p = sub.add_parser("prepare", help="compile the native code a mission's ticks need, into the cache",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("missions", nargs="*", metavar="MISSION",
                   help="mission files or scenario names (default: missions/hexagon.yaml)")
    p.set_defaults(func=run)
