"""`swarm agent MISSION --id K`: the process of one vehicle of a distributed swarm.

It flies vehicle K with the same runner as `swarm fly` (pre-flight, warm-up, arm, take-off,
OFFBOARD, the mission's phases, land; every failsafe per vehicle), connected to its own
autopilot only, on a one-vehicle view of the mission, with an AgentMpc as its Net-MPC: its
local problem, its neighbours' plans over Zenoh. Ticks start at multiples of Ts of wall-clock
time, so agents whose clocks agree tick together; a neighbour that goes silent leaves the
coupling (and stays a sphere to keep out of), it never stops the agent.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from commander.graph import Graph
from commander.mission import Mission, MissionError, load_mission

from .exchange import DEFAULT_PORT, MAIN_OFFSET, check_mission_name, loopback_endpoints, zenoh_config
from .exchange_faults import ExchangeFaultError
from .fault_wiring import check_vehicles, load_faults

log = logging.getLogger(__name__)
DEFAULT_TIMEOUT = 1.0  # s a neighbour may be silent before it leaves the coupling (5 ticks at 0.2 s)


class AgentError(Exception):
    """A bad agent invocation; printed as one line."""


class OneVehicle:
    """The reference of vehicle ``k`` of a swarm's reference (Reference's interface, one row)."""

    def __init__(self, ref: Any, k: int) -> None:
        self.ref, self.k = ref, k

    def positions(self, t: Any) -> np.ndarray:
        return self.ref.positions(t)[..., self.k:self.k + 1, :]

    def velocities(self, t: Any) -> np.ndarray:
        return self.ref.velocities(t)[..., self.k:self.k + 1, :]

    def yaws(self, t: Any) -> np.ndarray:
        return self.ref.yaws(t)[..., self.k:self.k + 1]

    def poses(self, t: Any) -> np.ndarray:
        return self.ref.poses(t)[..., self.k:self.k + 1, :]

    def horizon(self, t: float, horizon: int, ts: float) -> tuple[np.ndarray, np.ndarray]:
        x, u = self.ref.horizon(t, horizon, ts)
        return x[self.k:self.k + 1], u[self.k:self.k + 1]

    def __getattr__(self, name: str) -> Any:  # (trajectory, formation: the swarm's)
        return getattr(self.ref, name)


def vehicle_view(mission: Mission, me: int) -> Mission:
    """``mission`` as vehicle ``me`` flies it alone: its vehicle, its reference row, a graph of
    itself (its coupling to the others is the agent's Net-MPC's business)."""
    if me not in mission.ids:
        raise AgentError(f"--id {me}: not a vehicle of mission {mission.name} (vehicles {list(mission.ids)})")
    k = mission.ids.index(me)
    graph = Graph((me,), np.zeros((1, 1)), mission.graph.pinned[k:k + 1].copy() if
                  mission.graph.pinned[k] > 0 else np.ones(1), name=f"vehicle {me}")
    return dataclasses.replace(mission, vehicles=(mission.vehicles[k],), graph=graph,
                               reference_model=OneVehicle(mission.reference_model, k))


def make_agent_mpc(mission: Mission, me: int, *, listen: list[str], connect: list[str],
                   zenoh_file: str | None, timeout: float, stats_path: str | None = None,
                   faults: Any = None) -> Any:
    """The AgentMpc of vehicle ``me`` on ``mission`` (its whole graph); ``faults``: the
    ExchangeFaults on the plans it receives (default: the mission's ``exchange_faults``)."""
    from .local import AgentMpc

    if mission.response is not None:
        raise AgentError("a vehicle agent does not predict a vehicle_response yet: fly this mission "
                         "with `swarm fly` (one Net-MPC for the swarm)")
    if mission.attitude is not None:
        raise AgentError("a vehicle agent flies velocity setpoints only (link.setpoints: velocity)")
    if mission.segments:
        raise AgentError(f"a vehicle agent flies one graph and one set of limits, and phase "
                         f"{mission.segments[0].name!r} sets its own: fly this mission with `swarm fly` "
                         "(one Net-MPC for the swarm)")
    cfg = mission.mpc_config(mode="distributed")
    mpc = AgentMpc(cfg, mission.graph.adjacency, mission.graph.pinned, mission.ids, me, mission.name,
                   listen=listen, connect=connect, zenoh_file=zenoh_file, timeout=timeout,
                   faults=mission.exchange_faults if faults is None else faults)
    mpc.stats_path = stats_path
    return mpc


def _origin(text: str | None, mission: Mission) -> tuple[float, float, float]:
    if text is None:
        if mission.origin is None:
            raise AgentError("every agent needs the same world origin: the mission has none, give "
                             "--origin LAT,LON,ALT")
        return mission.origin
    try:
        lat, lon, alt = (float(c) for c in text.split(","))
    except ValueError:
        raise AgentError(f"--origin {text!r}: expected LAT,LON,ALT (degrees, degrees, m AMSL)") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise AgentError(f"--origin {text!r}: latitude or longitude out of range")
    return lat, lon, alt


def run_agent(args: argparse.Namespace) -> int:
    from commander import flight

    try:
        mission = load_mission(args.mission)
        try:
            check_mission_name(mission.name)
        except ValueError as exc:
            raise AgentError(str(exc)) from None
        me = args.id
        view = vehicle_view(mission, me)
        origin = _origin(args.origin, mission)
        k = mission.ids.index(me)
        url = args.connect or mission.vehicles[k].connection or f"udpin://0.0.0.0:{14540 + k}"
        if args.zenoh is not None:
            if not Path(args.zenoh).is_file():
                raise AgentError(f"--zenoh {args.zenoh}: no such file")
            try:
                zenoh_config(path=args.zenoh)  # (read here: a bad file is one line, not a traceback)
            except ValueError as exc:
                raise AgentError(f"--zenoh: {exc}") from None
        listen, connect = loopback_endpoints(me, mission.ids, args.zenoh_port)
        main_listen, main_connect = loopback_endpoints(me, mission.ids, args.zenoh_port, main=True)
        if args.peer:
            connect = main_connect = list(args.peer)
        if args.timeout <= 0:
            raise AgentError(f"--timeout {args.timeout}: must be > 0 s")
        faults = None
        if args.exchange_faults is not None:
            faults = load_faults(args.exchange_faults)
            check_vehicles(faults, mission.ids, f"--exchange-faults {args.exchange_faults}")
        log_dir = flight.new_log_dir(Path(args.log_dir))
        mpc = make_agent_mpc(mission, me, listen=listen, connect=connect, zenoh_file=args.zenoh,
                             timeout=args.timeout, stats_path=str(log_dir / "agent.json"), faults=faults)
    except (MissionError, AgentError, flight.FlightError, ExchangeFaultError) as exc:
        print(f"swarm agent: {exc}", file=sys.stderr)
        return 2
    print(f"swarm agent: vehicle {me} of {mission.name} on {url}, plans on swarm/{mission.name}/plan/*, "
          f"logs in {log_dir}", file=sys.stderr, flush=True)
    return flight._run(_fly(view, url, log_dir, origin, args.progress, mpc, (main_listen, main_connect),
                            args.zenoh, args.wait_start, args.report))


async def _fly(view: Mission, url: str, log_dir: Path, origin: Any, progress: bool, mpc: Any,
               endpoints: tuple[list[str], list[str]], zenoh_file: str | None,
               wait_start: bool = False, report: bool = True) -> Any:
    """`swarm fly`'s flight of the one vehicle, its state beacon and the ground station's
    commands beside it, its tick records and status to the station (commander.agent.beacon,
    commander.agent.ground, commander.agent.diagnostics)."""
    from commander import flight

    from .beacon import Beacon
    from .diagnostics import TickTee
    from .ground import CommandListener

    try:
        beacon = Beacon(view.name, mpc.me, *endpoints, zenoh_file)
    except Exception as exc:  # (zenoh's ZError: a bad endpoint, a port in use)
        raise flight.FlightError(f"zenoh: {exc}") from None
    tasks: list[asyncio.Task] = []
    runners: list[Any] = []
    listener = CommandListener(beacon.session, view.name, mpc.me, asyncio.get_running_loop(),
                               lambda: runners[0] if runners else None)

    tees: list[Any] = []

    def start(runner: Any) -> None:
        runners.append(runner)
        if wait_start:  # (a ground station gives the epoch and ends until_converged phases)
            runner.station_epoch = True
            runner.phase_ends = {}
        tee = TickTee(runner.flog, runner, beacon.session, view.name, mpc.me)
        runner.flog = tee
        tees.append(tee)
        loop = asyncio.get_running_loop()
        tasks.extend([loop.create_task(beacon.run(runner)), loop.create_task(tee.run_status())])

    try:
        return await flight.fly(view, [url], log_dir=log_dir, origin=origin, progress=progress, mpc=mpc,
                                aligned=True, console=False, on_runner=start, wait_for_start=wait_start,
                                report=report)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        listener.close()
        for tee in tees:
            tee.close_publishers()
        beacon.close()
        log.info("vehicle %d: %d beacons sent while the Net-MPC was not ticking", mpc.me, beacon.sent)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("agent", help="fly one vehicle of a mission as its own process (distributed "
                                     "Net-MPC, plans exchanged over Zenoh: docs/distributed.md)")
    p.add_argument("mission", help="mission YAML file (the whole swarm's)")
    p.add_argument("--id", type=int, required=True, help="this vehicle's MAVLink system id")
    p.add_argument("--connect", metavar="URL", default=None,
                   help="this vehicle's autopilot (default: the mission's, else udpin://0.0.0.0:14540+index)")
    p.add_argument("--origin", metavar="LAT,LON,ALT", default=None,
                   help="the swarm's world origin, the same for every agent (default: the mission's)")
    p.add_argument("--zenoh", metavar="CONFIG", default=None,
                   help="Zenoh JSON5 config file (the field's endpoints); default: peer mode on "
                        f"tcp/127.0.0.1:{DEFAULT_PORT}+id (its main process on +{MAIN_OFFSET}), "
                        "connecting to the other vehicles' on this machine")
    p.add_argument("--zenoh-port", type=int, default=DEFAULT_PORT, metavar="PORT",
                   help="base of the default loopback endpoints")
    p.add_argument("--peer", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint of another agent to connect to (repeat), e.g. tcp/10.0.0.2:7452")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"a neighbour silent this long leaves the coupling (default {DEFAULT_TIMEOUT:g} s)")
    p.add_argument("--exchange-faults", metavar="FILE", default=None,
                   help="faults on the plans this agent receives (YAML: delay, jitter, loss, cut, seed), "
                        "replacing the mission's exchange_faults section (docs/distributed.md)")
    p.add_argument("--wait-start", action="store_true",
                   help="connect and wait for a ground station's start (`swarm fly MISSION --distributed`)")
    p.add_argument("--log-dir", default="logs")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=False,
                   help="one status line per second on stderr")
    from commander.flight import report_flag

    report_flag(p)
    p.set_defaults(func=run_agent)
