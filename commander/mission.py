"""Mission files: YAML schema, loading and validation (the schema's reference: docs/missions.md;
the field reader and its errors: commander.yaml_fields).

Every problem in a mission file is reported as one MissionError whose message names the file,
the field (dotted path, e.g. ``limits.d_min``) and the problem, so the CLI can print one line
and exit; no YAML, Key or Type error escapes ``load_mission``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from commander import dq, formations, route_yaw, transition
from commander.attitude_mode import SETPOINT_MODES, AttitudeMode
from commander.estimation import KINDS, MEASUREMENTS, EstimatorSpec
from commander.graph import TOPOLOGIES, Graph, GraphError, from_edges, topology_edges
from commander.identify import AxisModel
from commander.reference import (
    CircleFormation,
    Climb,
    Formation,
    GroupedReference,
    Hover,
    Polygon,
    Reference,
    StaticFormation,
    Trajectory,
)
from commander.route import DEFAULT_ACCELERATION, Route
from commander.yaml_fields import (
    Fields,
    MissionError,
    join_path,
    read_yaml,
    type_name,
    vehicle_id,
)
from sim_stub.config import PROFILES

MISSIONS_DIR = Path(__file__).resolve().parents[1] / "missions"
ACTIONS = ("hold", "land", "rtl")
VEHICLE_ACTIONS = ("drop", "hold", "land", "rtl")  # drop: continue the mission without it
FAILSAFE_EVENTS = {
    "stale_telemetry": ("drop", VEHICLE_ACTIONS),
    "vehicle_lost": ("drop", VEHICLE_ACTIONS),
    "offboard_lost": ("drop", VEHICLE_ACTIONS),
    "geofence": ("land", ACTIONS),
    "low_battery": ("rtl", ACTIONS),
    "solver_failure": ("hold", ACTIONS),
    "deadline_miss": ("hold", ACTIONS),
    "interrupt": ("land", ACTIONS),
}
# Controller fields that come from the `limits` section instead (one place for each value).
_LIMIT_FIELDS = ("v_max", "yaw_rate_max", "tilt_rate_max", "d_max", "d_min", "z_min", "geofence")


# ----------------------------------------------------------------------- the model
@dataclass(frozen=True)
class VehicleSpec:
    id: int
    connection: str | None = None
    initial: tuple[float, float, float] | None = None  # simulation start position, world ENU
    initial_yaw: float | None = None


@dataclass(frozen=True)
class Limits:
    v_max: tuple[float, float, float] = (5.0, 5.0, 3.0)
    yaw_rate_max: float = 1.0
    tilt_rate_max: float = 0.0
    d_max: float | None = 50.0
    d_min: float | None = None
    z_min: float | None = None
    geofence: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def inside(self, p: np.ndarray) -> np.ndarray:
        """Mask of positions (..., 3) inside the geofence (all True without one)."""
        p = np.asarray(p, float)
        if self.geofence is None:
            return np.ones(p.shape[:-1], dtype=bool)
        lo, hi = (np.asarray(b) for b in self.geofence)
        return np.all((p >= lo) & (p <= hi), axis=-1)


@dataclass(frozen=True)
class Phase:
    name: str
    duration: float | None = None  # s; None with until_converged: until converged (or timeout)
    until_converged: bool = False
    tolerance: float = 1e-3  # m, max vehicle position error for "converged"
    hold: float = 1.0  # s the error must stay below tolerance
    timeout: float | None = None  # s, give up waiting for convergence (then: end action)
    # the formation from this phase on (None: the previous one's)
    formation: Formation | None = field(default=None, compare=False)
    start: float | None = None  # s of mission time the phase starts (None: after an until_converged one)
    transition: float | None = None  # s of the blend into `formation` (None: from v_max and the moves)
    assign: str = "optimal"  # optimal: slots assigned by least squared distance; listed: as listed
    # the phase's own graph, limits (those in force from it on) and trajectory; None: not set
    graph: Graph | None = field(default=None, compare=False)
    limits: Limits | None = field(default=None, compare=False)
    trajectory: Trajectory | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Flight:
    takeoff_altitude: float = 2.5  # m above home
    phases: tuple[Phase, ...] = ()
    end: str = "land"  # land | rtl | hold


@dataclass(frozen=True)
class Failsafe:
    actions: Mapping[str, str] = field(default_factory=lambda: {k: v[0] for k, v in FAILSAFE_EVENTS.items()})
    telemetry_timeout: float = 0.5  # s without telemetry -> stale
    predict_time: float = 1.0  # s a stale vehicle is predicted before it is dropped
    lost_timeout: float = 3.0  # s without heartbeat -> vehicle lost (MAVSDK: 3 s)
    connect_timeout: float = 30.0  # s to connect all vehicles
    low_battery_percent: float = 20.0  # % remaining that triggers low_battery
    deadline: float = 0.8  # fraction of Ts a solve may take
    max_solver_failures: int = 3  # consecutive failed solves before the solver_failure action
    max_deadline_misses: int = 5  # consecutive misses before the deadline_miss action
    solver_hang_timeout: float = 0.5  # s a call may go unanswered, the solver idle, before it is replaced
    solver_restart_timeout: float = 30.0  # s without a solver (replaced) before the solver_failure action
    ready_timeout: float = 30.0  # s in OFFBOARD for the Net-MPC's first on-time tick, else abort
    # vehicle: a vehicle's own event acts on it alone; group: on every vehicle of its group
    scope: str = "vehicle"


@dataclass(frozen=True)
class Simulation:
    duration: float = 20.0  # s of closed loop in `swarm replicate`
    seed: int = 0
    initial: str = "explicit"  # explicit | ground_random | slots
    area: tuple[tuple[float, float], tuple[float, float]] = ((-5.0, -5.0), (5.0, 5.0))
    ground_z: float = 0.0
    min_separation: float = 1.5
    perturbation: float = 0.0  # m, uniform random offset per axis (initial: slots)
    yaw_range: float = 0.0  # rad, uniform random initial heading in +-yaw_range
    profile: str = "ideal"  # sim_stub profile


@dataclass(frozen=True)
class MetricsSpec:
    converge_tolerance: float = 1e-3  # m
    settle_tolerance: float = 0.1  # m
    steady_window: int = 10  # ticks


# The `vehicle_response` axes (identify's names: x, y, z in PX4's local NED, yaw the yaw rate) and the
# order of the commander's world-ENU twist columns in those names: east = y, north = x, up = z.
RESPONSE_AXES = ("xy", "x", "y", "z", "yaw")
AXIS_NAMES = ("x", "y", "z", "yaw")
ENU_AXES = ("y", "x", "z", "yaw")
_AXIS_KEYS = ("order", "gain", "tau", "delay", "slow_share", "tau_slow", "acc_max")
_MAX_DELAY = 2.0  # s: beyond this a dead time is a unit mistake (ms), and the delay line grows long


@dataclass(frozen=True)
class VehicleResponse:
    """The identified velocity response (docs/missions.md): top-level axes and per-vehicle overrides.

    An axis given nowhere is the paper's kinematics, ``AxisModel()`` (gain 1, no lag, no dead time)."""

    velocity: str = "position"  # which measured velocity the models describe: position | odometry
    axes: Mapping[str, AxisModel] = field(default_factory=lambda: MappingProxyType({}))
    vehicles: Mapping[int, Mapping[str, AxisModel]] = field(default_factory=lambda: MappingProxyType({}))

    def axis(self, sysid: int, name: str) -> AxisModel:
        """The model of axis `name` (x, y, z, yaw) for vehicle `sysid`.

        The vehicle's own section wins over the top level; within a level `x`/`y` win over `xy`."""
        if name not in AXIS_NAMES:
            raise ValueError(f"unknown axis {name!r} (axes: {', '.join(AXIS_NAMES)})")
        keys = (name, "xy") if name in ("x", "y") else (name,)
        for level in (self.vehicles.get(sysid, {}), self.axes):
            for k in keys:
                if k in level:
                    return level[k]
        return AxisModel()

    def enu_axes(self, sysid: int) -> tuple[AxisModel, AxisModel, AxisModel, AxisModel]:
        """The models of the commander's twist columns (east, north, up, yaw rate) for `sysid`."""
        return tuple(self.axis(sysid, a) for a in ENU_AXES)  # type: ignore[return-value]


@dataclass(frozen=True)
class Group:
    """One group of a mission flown as groups (docs/missions.md, "Groups"): its vehicles (in
    the order of its formation's slots), its own graph and reference."""

    name: str
    ids: tuple[int, ...]
    graph: Graph
    reference: Reference


@dataclass(frozen=True)
class Mission:
    """A validated mission: vehicles, graph, reference, controller, limits, flight, failsafes."""

    name: str
    description: str
    source: str
    vehicles: tuple[VehicleSpec, ...]
    graph: Graph  # with groups: the disjoint union of the groups' graphs (block-diagonal Laplacian)
    controller: Mapping[str, Any]
    limits: Limits
    reference_model: Reference | GroupedReference
    flight: Flight
    failsafe: Failsafe
    simulation: Simulation
    metrics: MetricsSpec
    origin: tuple[float, float, float] | None = None  # lat, lon, alt (AMSL) of the ENU origin
    link: Mapping[str, Any] = field(default_factory=dict)
    response: VehicleResponse | None = None  # None: the paper's kinematics (the twist commanded is flown)
    estimator: EstimatorSpec = field(default_factory=EstimatorSpec)
    # link.setpoints: attitude (the commanded input is an acceleration, sent as attitude + thrust)
    attitude: AttitudeMode | None = None
    groups: tuple[Group, ...] = ()  # empty: one swarm, one formation and trajectory
    # the phases' graphs and limits (commander.phase_sections.Segment); empty: the mission's own
    segments: tuple[Any, ...] = ()
    # faults on the vehicle agents' plan exchange (commander.agent.exchange_faults.ExchangeFaults;
    # None: none): what `swarm agent` and `swarm demo --distributed` fly the mission with
    exchange_faults: Any = None

    def group_of(self, sysid: int) -> Group | None:
        """The group vehicle ``sysid`` flies in (None without groups)."""
        return next((g for g in self.groups if sysid in g.ids), None)

    def group(self, name: str) -> Group:
        """The group called ``name``; LookupError naming the mission's groups."""
        for g in self.groups:
            if g.name == name:
                return g
        known = ", ".join(g.name for g in self.groups) or "none: the mission has no groups"
        raise LookupError(f"unknown group {name!r} (groups: {known})")

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(v.id for v in self.vehicles)

    @property
    def n(self) -> int:
        return len(self.vehicles)

    @property
    def mpc(self) -> Any:
        """commander.netmpc.MpcConfig from the controller and limits sections."""
        return self.mpc_config()

    def mpc_config(self, **overrides: Any) -> Any:
        from commander.netmpc import MpcConfig

        kw = dict(self.controller)
        kw.update({k: getattr(self.limits, k) for k in _LIMIT_FIELDS})
        if self.attitude is not None:  # the input is an acceleration: its box is the input bound
            kw["v_max"] = self.attitude.accel_box()
        kw.update(overrides)
        return MpcConfig(**kw)

    @property
    def ts(self) -> float:
        return float(self.controller.get("ts", 0.2))

    @property
    def horizon(self) -> int:
        return int(self.controller.get("horizon", 15))

    def desired_poses(self, t: Any) -> np.ndarray:
        """Desired unit DQs (..., n, 8) at times t (...)."""
        return self.reference_model.poses(t)

    def reference(self, t: float, horizon: int | None = None, ts: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """x_ref (n, H+1, 8) and u_ref (n, H, 6) (w, v world ENU) from time t."""
        h = self.horizon if horizon is None else horizon
        return self.reference_model.horizon(t, h, self.ts if ts is None else ts)

    def initial_positions(self, seed: int | None = None) -> np.ndarray:
        """Simulation start positions (n, 3), deterministic for a seed."""
        sim = self.simulation
        rng = np.random.default_rng(sim.seed if seed is None else seed)
        n = self.n
        if sim.initial == "explicit":
            return np.array([v.initial for v in self.vehicles], float)
        if sim.initial == "slots":
            p = self.reference_model.positions(np.array(0.0))
            return p + rng.uniform(-sim.perturbation, sim.perturbation, size=p.shape)
        (x0, y0), (x1, y1) = sim.area
        pts: list[np.ndarray] = []
        for _ in range(10000 * n):
            c = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), sim.ground_z])
            if all(np.linalg.norm(c - q) >= sim.min_separation for q in pts):
                pts.append(c)
                if len(pts) == n:
                    return np.array(pts)
        raise MissionError(f"{self.source}: simulation.area: cannot place {n} vehicles "
                           f"{sim.min_separation} m apart in {sim.area}")

    def initial_poses(self, seed: int | None = None) -> np.ndarray:
        """Simulation start poses (n, 8): positions as above, headings from the vehicles or random."""
        p = self.initial_positions(seed)
        rng = np.random.default_rng((self.simulation.seed if seed is None else seed) + 1)
        yr = self.simulation.yaw_range
        yaws = rng.uniform(-yr, yr, size=self.n) if yr > 0 else np.zeros(self.n)
        for k, v in enumerate(self.vehicles):
            if v.initial_yaw is not None:
                yaws[k] = v.initial_yaw
        return dq.from_position_yaw(p, yaws)


# ------------------------------------------------------------------------ parsing
_TOP = ("name", "description", "origin", "vehicles", "graph", "formation", "trajectory", "controller",
        "limits", "flight", "failsafe", "simulation", "metrics", "link", "vehicle_response", "estimator",
        "groups", "exchange_faults")


def load_mission(path: str | Path, response: str | Path | None = None, setpoints: str | None = None
                 ) -> Mission:
    """Load and validate a mission file (a path, or a scenario name found in missions/).
    ``response``: a file with a ``vehicle_response`` section (as ``swarm identify --yaml`` writes
    it) and optionally an ``estimator`` one, which replace the mission's: one identification
    of an airframe serves every mission flown with it. ``setpoints``: replaces the mission's
    ``link.setpoints`` (velocity | attitude), so one mission file flies in either output mode."""
    p = Path(path)
    if not p.exists() and p.suffix == "" and (MISSIONS_DIR / f"{p.name}.yaml").exists():
        p = MISSIONS_DIR / f"{p.name}.yaml"
    data = read_yaml(p, _scenario_names)
    if setpoints is not None and isinstance(data, dict):
        link = data.get("link")
        data = {**data, "link": {**(link if isinstance(link, dict) else {}), "setpoints": setpoints}}
    if response is None:
        return parse_mission(data, str(p))
    extra = read_yaml(Path(response))
    if not isinstance(extra, dict) or "vehicle_response" not in extra or set(extra) - {"vehicle_response",
                                                                                         "estimator"}:
        keys = sorted(extra) if isinstance(extra, dict) else type(extra).__name__
        raise MissionError(f"{response}: want a vehicle_response section (and optionally estimator), "
                           f"as swarm identify --yaml writes; got {keys}")
    if isinstance(data, dict):
        data = {**data, **extra}
    # (errors name both files; the mission stays its own file, as logs and reports know it)
    return dataclasses.replace(parse_mission(data, f"{p} with {response}"), source=str(p))


def _scenario_names() -> str:
    return ", or one of: " + ", ".join(sorted(f.stem for f in MISSIONS_DIR.glob("*.yaml")))


def parse_mission(data: Any, source: str = "<mission>") -> Mission:
    """Validate a mission already parsed from YAML (a mapping)."""
    ctx = Fields(source)
    try:
        return _parse(ctx, data)
    except MissionError:
        raise
    except Exception as e:  # a bug in a validator must still not show a traceback to the user
        raise MissionError(f"{source}: <mission>: invalid mission ({type(e).__name__}: {e})") from e


def _parse(ctx: Fields, data: Any) -> Mission:
    if data is None:
        raise ctx.fail("", "the file is empty")
    grouped = isinstance(data, Mapping) and "groups" in data
    top = ctx.section(data, "", _TOP, required=("name", "vehicles") if grouped else
                      ("name", "vehicles", "formation", "trajectory"))
    name = ctx.string(top, "name", "")
    description = ctx.string(top, "description", "", default="")
    vehicles = _vehicles(ctx, top["vehicles"])
    ids = tuple(v.id for v in vehicles)
    limits = _limits(ctx, top.get("limits"))
    controller = _controller(ctx, top.get("controller"))
    origin = _origin(ctx, top.get("origin"))
    groups: tuple[Group, ...] = ()
    reference: Reference | GroupedReference
    from commander import mission_groups, phase_sections

    if grouped:
        mission_groups.no_phase_formations(ctx, top.get("flight"))
        flight = _flight(ctx, top.get("flight"), ids)
        groups = mission_groups.groups(ctx, top, ids, origin, limits, flight)
        graph = mission_groups.union(groups, ids)
        flight, segments, _ = phase_sections.parse(ctx, top.get("flight"), flight, ids, limits, graph, None,
                                                   origin, True)
        reference = GroupedReference(tuple(g.reference for g in groups),
                                     tuple(tuple(ids.index(i) for i in g.ids) for g in groups), len(ids))
    else:
        graph = _graph(ctx, top.get("graph"), ids)
        trajectory = _trajectory(ctx, top["trajectory"], origin, limits)
        flight = _flight(ctx, top.get("flight"), ids, trajectory)
        flight, segments, trajectory = phase_sections.parse(ctx, top.get("flight"), flight, ids, limits,
                                                            graph, trajectory, origin, False)
        formation = _schedule(ctx, flight, limits, _formation(
            ctx, top["formation"], ids, travel=lambda: _travel(
                trajectory, 0.0, next((p.start for p in flight.phases if p.formation is not None), None)
                or _flight_end(flight, trajectory))))
        reference = Reference(formation, trajectory)
    failsafe = _failsafe(ctx, top.get("failsafe"))
    if failsafe.scope == "group" and not groups:
        raise ctx.fail("failsafe.scope", "group needs the mission's groups (there are none)")
    simulation = _simulation(ctx, top.get("simulation"), vehicles)
    metrics = _metrics(ctx, top.get("metrics"))
    link = ctx.section(top.get("link"), "link", ("backend", "setpoint_rate", "setpoint_ttl", "connection",
                                                "bandwidth", "margin", "rtcm_rate", "setpoints", "attitude"))
    link_out = {
        "backend": ctx.string(link, "backend", "link", default="pymavlink", choices=("pymavlink", "mavsdk")),
        "setpoint_rate": ctx.number(link, "setpoint_rate", "link", default=20.0, gt=0),
        "setpoint_ttl": ctx.number(link, "setpoint_ttl", "link", default=0.5, gt=0),
        # one link every vehicle shares (a radio, a mesh): links/budget.py plans what it carries
        "connection": _connection(ctx, link, "link"),
        "bandwidth": ctx.number(link, "bandwidth", "link", default=None, gt=0, allow_none=True),
        "margin": ctx.number(link, "margin", "link", default=0.2, ge=0),
        "rtcm_rate": ctx.number(link, "rtcm_rate", "link", default=0.0, ge=0),  # B/s of RTK corrections
        "setpoints": ctx.string(link, "setpoints", "link", default="velocity", choices=SETPOINT_MODES),
    }
    if link_out["margin"] >= 0.9:
        raise ctx.fail("link.margin", f"must be below 0.9 (the share of the link left unplanned), got "
                       f"{link_out['margin']:g}")
    hold = float(controller.get("hold_time", _mpc_fields()["hold_time"]))
    if link_out["setpoint_ttl"] > hold:
        raise ctx.fail("link.setpoint_ttl", f"{link_out['setpoint_ttl']:g} s is longer than "
                       f"controller.hold_time ({hold:g} s), the longest the separation filter lets a "
                       "vehicle fly one setpoint: shorten the TTL or raise hold_time")
    attitude = _attitude(ctx, link, link_out, top)
    if attitude is not None:
        response = VehicleResponse("odometry", MappingProxyType(
            {"xy": attitude.axis_model(), "z": attitude.axis_model(), "yaw": attitude.yaw_model()}))
    else:
        response = _vehicle_response(ctx, top["vehicle_response"], ids) if "vehicle_response" in top else None
    # attitude mode: a constant acceleration error (hover thrust, wind), not a velocity bias
    estimator = _estimator(ctx, top.get("estimator"), response, ids,
                           "acceleration" if attitude is not None else EstimatorSpec().kind)
    exchange_faults = None
    if top.get("exchange_faults") is not None:
        from commander.agent.exchange_faults import ExchangeFaultError, ExchangeFaults

        try:
            exchange_faults = ExchangeFaults.from_mapping(top["exchange_faults"])
        except ExchangeFaultError as exc:
            raise MissionError(f"{ctx.source}: {exc}") from None
        unknown = sorted({c.vehicle for c in exchange_faults.cut} - set(ids))
        if unknown:
            raise ctx.fail("exchange_faults.cut", f"vehicle {unknown[0]} is not in the mission")
    mission = Mission(name=name, description=description, source=ctx.source, vehicles=vehicles, graph=graph,
                      controller=controller, limits=limits, reference_model=reference,
                      flight=flight, failsafe=failsafe, simulation=simulation, metrics=metrics, origin=origin,
                      link=link_out, response=response, estimator=estimator, attitude=attitude, groups=groups,
                      segments=segments, exchange_faults=exchange_faults)
    _cross_checks(ctx, mission)
    return mission


_ATTITUDE_KEYS = tuple(f.name for f in dataclasses.fields(AttitudeMode))


def _attitude(ctx: Fields, link: Mapping, link_out: Mapping, top: Mapping) -> AttitudeMode | None:
    """`link.attitude` (docs/missions.md) when `link.setpoints` is attitude, else None."""
    path = "link.attitude"
    if link_out["setpoints"] != "attitude":
        if "attitude" in link:
            raise ctx.fail(path, "only with link.setpoints: attitude")
        return None
    if "vehicle_response" in top:
        raise ctx.fail("vehicle_response", "describes PX4's velocity loop, which attitude setpoints bypass: "
                                           "give the attitude loop in link.attitude (att_tau, drag) instead")
    d = ctx.section(link.get("attitude"), path, _ATTITUDE_KEYS)
    base = AttitudeMode()
    kw = {k: ctx.number(d, k, path, getattr(base, k), ge=0) for k in _ATTITUDE_KEYS}
    try:
        return AttitudeMode(**kw)
    except ValueError as e:
        raise ctx.fail(path, str(e)) from None


def _vehicles(ctx: Fields, v: Any) -> tuple[VehicleSpec, ...]:
    items = ctx.listof(v, "vehicles")
    if not items:
        raise ctx.fail("vehicles", "needs at least one vehicle")
    out: list[VehicleSpec] = []
    for k, item in enumerate(items):
        path = f"vehicles[{k}]"
        if isinstance(item, int) and not isinstance(item, bool):
            item = {"id": item}
        d = ctx.section(item, path, ("id", "connection", "initial", "initial_yaw"), required=("id",))
        vid = ctx.integer(d, "id", path, ge=1)
        if vid > 255:
            raise ctx.fail(f"{path}.id", f"MAVLink system ids are 1..255, got {vid}")
        if any(o.id == vid for o in out):
            raise ctx.fail(f"{path}.id", f"duplicate vehicle id {vid}")
        conn = _connection(ctx, d, path)
        init = ctx.vector(d["initial"], f"{path}.initial") if d.get("initial") is not None else None
        yaw0 = ctx.number(d, "initial_yaw", path, default=None, allow_none=True)
        out.append(VehicleSpec(vid, conn, init, yaw0))  # type: ignore[arg-type]
    return tuple(out)


def _connection(ctx: Fields, d: Mapping, path: str) -> str | None:
    """A connection string, checked as links parses it (a typo fails at load, not at connect)."""
    from links.transport import LinkError, parse_address

    conn = ctx.string(d, "connection", path, default=None)
    if conn is not None:
        try:
            parse_address(conn)
        except LinkError as e:
            raise ctx.fail(f"{path}.connection", str(e)) from None
    return conn


def _graph(ctx: Fields, g: Any, ids: tuple[int, ...]) -> Graph:
    d = ctx.section(g, "graph", ("topology", "edges", "leader", "center"))
    if "topology" in d and "edges" in d:
        raise ctx.fail("graph", "give either topology or edges, not both")
    leader = d.get("leader", "all")
    if isinstance(leader, Mapping):
        leader = {k: w for k, w in leader.items()}
    try:
        if "edges" in d:
            edges = ctx.listof(d["edges"], "graph.edges")
            for k, e in enumerate(edges):
                bad = isinstance(e, (str, bytes, Mapping)) or not isinstance(e, Sequence)
                if bad or len(e) not in (2, 3):
                    raise ctx.fail(f"graph.edges[{k}]", f"must be [i, j] or [i, j, weight], got {e!r}")
            field_ = "graph.edges"
            graph = from_edges(ids, [tuple(e) for e in edges], leader, validate=False)
        else:
            topo = ctx.string(d, "topology", "graph", default="complete", choices=TOPOLOGIES)
            field_ = "graph.topology"
            center = ctx.integer(d, "center", "graph", default=None) if d.get("center") is not None else None
            graph = from_edges(ids, topology_edges(topo, ids, center), leader, validate=False, name=topo)
        field_ = "graph"
        graph.validate()
    except GraphError as e:
        msg = str(e)
        if "pinned" in msg or "leader" in msg:
            field_ = "graph.leader"
        raise ctx.fail(field_, msg) from None
    return graph


def _limits(ctx: Fields, s: Any) -> Limits:
    d = ctx.section(s, "limits", [f.name for f in dataclasses.fields(Limits)])
    base = Limits()
    vm = d.get("v_max", base.v_max)
    if isinstance(vm, (int, float)) and not isinstance(vm, bool):
        vm = (vm, vm, vm)
    v_max = ctx.vector(vm, "limits.v_max")
    if min(v_max) <= 0:
        raise ctx.fail("limits.v_max", f"every component must be > 0, got {list(v_max)}")
    yaw_rate = ctx.number(d, "yaw_rate_max", "limits", base.yaw_rate_max, gt=0)
    tilt = ctx.number(d, "tilt_rate_max", "limits", base.tilt_rate_max, ge=0)
    d_max = ctx.number(d, "d_max", "limits", base.d_max, gt=0, allow_none=True)
    d_min = ctx.number(d, "d_min", "limits", base.d_min, gt=0, allow_none=True)
    if d_max is not None and d_min is not None and d_min >= d_max:
        raise ctx.fail("limits.d_min", f"must be < limits.d_max (got d_min {d_min:g} >= d_max {d_max:g})")
    z_min = ctx.number(d, "z_min", "limits", base.z_min, allow_none=True)
    fence = None
    if d.get("geofence") is not None:
        gf = ctx.section(d["geofence"], "limits.geofence", ("min", "max"), required=("min", "max"))
        lo = ctx.vector(gf["min"], "limits.geofence.min")
        hi = ctx.vector(gf["max"], "limits.geofence.max")
        for k, axis in enumerate("xyz"):
            if lo[k] >= hi[k]:
                raise ctx.fail("limits.geofence",
                               f"min must be < max on every axis ({axis}: {lo[k]:g} >= {hi[k]:g})")
        if z_min is not None and z_min >= hi[2]:
            raise ctx.fail("limits.z_min", f"must be below the geofence top {hi[2]:g}, got {z_min:g}")
        fence = (lo, hi)
    return Limits(v_max, yaw_rate, tilt, d_max, d_min, z_min, fence)  # type: ignore[arg-type]


def _mpc_fields() -> dict[str, Any]:
    """Controller keys and defaults: MpcConfig's fields minus those set in `limits`."""
    from commander.netmpc import MpcConfig

    return {f.name: f.default for f in dataclasses.fields(MpcConfig) if f.name not in _LIMIT_FIELDS}


def _controller(ctx: Fields, s: Any) -> dict[str, Any]:
    fields_ = _mpc_fields()
    d = ctx.section(s, "controller", list(fields_))
    out: dict[str, Any] = {}
    for k, v in d.items():
        default = fields_[k]
        p = f"controller.{k}"
        if isinstance(default, bool):
            out[k] = ctx.boolean(d, k, "controller", default)
        elif isinstance(default, int):
            out[k] = ctx.integer(d, k, "controller", ge=1)
        elif isinstance(default, float):
            out[k] = ctx.number(d, k, "controller", ge=0)
        elif isinstance(default, str):
            out[k] = ctx.string(d, k, "controller")
        else:
            out[k] = v
        if k == "ts" and out[k] <= 0:
            raise ctx.fail(p, f"must be > 0, got {out[k]:g}")
    try:
        from commander.netmpc import MpcConfig

        MpcConfig(**out)
    except (ValueError, TypeError) as e:
        raise ctx.fail("controller", str(e)) from None
    return out


def _per_vehicle(ctx: Fields, v: Any, path: str, n: int) -> np.ndarray:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return np.full(n, float(v))
    vals = ctx.vector(v, path, size=None)
    if len(vals) != n:
        raise ctx.fail(path, f"has {len(vals)} values but the mission has {n} vehicles")
    return np.array(vals)


_FORMATION_KEYS = ("type", "slots", "yaw", "diameter", "rate", "phase", "z_offset", "spacing", "heading",
                   "rows", "cols")
_FORMATION_TYPES = ("static", "circle", *formations.SHAPES)
_TYPE_KEYS = {"static": ("slots",), "circle": ("diameter", "rate", "phase", "z_offset"),
              "line": ("spacing", "heading", "z_offset"), "column": ("spacing", "heading", "z_offset"),
              "grid": ("spacing", "heading", "z_offset", "rows", "cols")}


def _formation(ctx: Fields, s: Any, ids: tuple[int, ...], path: str = "formation",
               travel: Callable[[], float] = lambda: 0.0) -> Formation:
    """A formation section at ``path``; ``travel()``: the heading of travel while it flies (the
    default heading of a shape by spacing)."""
    n = len(ids)
    d = ctx.section(s, path, _FORMATION_KEYS, required=("type",))
    kind = ctx.string(d, "type", path, choices=_FORMATION_TYPES)
    for k in d:
        if k not in ("type", "yaw", *_TYPE_KEYS[kind]):
            owners = [t for t, keys in _TYPE_KEYS.items() if k in keys]
            raise ctx.fail(f"{path}.{k}", f"only for type: {' | '.join(owners)}")
    yaw = _per_vehicle(ctx, d.get("yaw", 0.0), f"{path}.yaw", n)
    if kind in formations.SHAPES:
        return StaticFormation(_shape(ctx, d, path, kind, n, travel), yaw)
    if kind == "static":
        if "slots" not in d:
            raise ctx.fail(f"{path}.slots", "missing required field")
        slots = ctx.listof(d["slots"], f"{path}.slots")
        if len(slots) != n:
            raise ctx.fail(f"{path}.slots", f"has {len(slots)} slots but the mission has {n} vehicles "
                                            f"(ids {list(ids)})")
        off = np.array([ctx.vector(sl, f"{path}.slots[{k}]") for k, sl in enumerate(slots)])
        return StaticFormation(off, yaw)
    dia = d.get("diameter")
    if isinstance(dia, (int, float)) and not isinstance(dia, bool):
        dia = {"mean": dia}
    dp = f"{path}.diameter"
    dd = ctx.section(dia, dp, ("mean", "amplitude", "period"), required=("mean",))
    mean = ctx.number(dd, "mean", dp, gt=0)
    amp = ctx.number(dd, "amplitude", dp, 0.0, ge=0)
    per = ctx.number(dd, "period", dp, 60.0, gt=0)
    if amp >= mean:
        raise ctx.fail(f"{dp}.amplitude", f"must be < mean ({mean:g}) so the diameter stays > 0")
    rate = ctx.number(d, "rate", path, 0.25)
    if "phase" in d:
        phase = _per_vehicle(ctx, d["phase"], f"{path}.phase", n)
    else:
        phase = 2 * np.pi * np.arange(n) / n
    z_off = ctx.number(d, "z_offset", path, 0.0)
    return CircleFormation(n, mean, amp, per, rate, phase, z_off, yaw)


def _shape(ctx: Fields, d: Mapping, path: str, kind: str, n: int, travel: Callable[[], float]) -> np.ndarray:
    """The slots of a line, column or grid (commander.formations)."""
    if "spacing" not in d:
        raise ctx.fail(f"{path}.spacing", "missing required field (m between neighbouring slots)")
    spacing = ctx.number(d, "spacing", path, gt=0)
    heading = d.get("heading", "travel")
    if heading == "travel":
        heading = travel()
    else:
        heading = ctx.number(d, "heading", path)
    z_off = ctx.number(d, "z_offset", path, 0.0)
    if kind == "line":
        return formations.line(n, spacing, heading, z_off)
    if kind == "column":
        return formations.column(n, spacing, heading, z_off)
    cols = ctx.integer(d, "cols", path, ge=1)
    rows = ctx.integer(d, "rows", path, -(-n // cols), ge=1)
    if rows * cols < n:
        raise ctx.fail(f"{path}.rows", f"{rows} rows x {cols} cols = {rows * cols} slots, fewer than the "
                                       f"mission's {n} vehicles")
    return formations.grid(n, rows, cols, spacing, heading, z_off)


def _origin(ctx: Fields, s: Any) -> tuple[float, float, float] | None:
    if s is None:
        return None
    o = ctx.section(s, "origin", ("lat", "lon", "alt"), required=("lat", "lon", "alt"))
    origin = (ctx.number(o, "lat", "origin", ge=-90), ctx.number(o, "lon", "origin", ge=-180),
              ctx.number(o, "alt", "origin"))
    if origin[0] > 90 or origin[1] > 180:
        raise ctx.fail("origin", f"lat/lon out of range: {origin[:2]}")
    return origin


def _trajectory(ctx: Fields, s: Any, origin: tuple[float, float, float] | None = None,
                limits: Limits | None = None) -> Trajectory:
    d = ctx.section(s, "trajectory", ("type", "point", "start", "velocity", "z_max", "vertices", "square",
                                      "period", "laps", "blend", "start_time", *ROUTE_KEYS),
                    required=("type",))
    kind = ctx.string(d, "type", "trajectory", choices=("hover", "climb", "polygon", "route"))
    allowed = {"hover": ("type", "point"), "climb": ("type", "start", "velocity", "z_max"),
               "polygon": ("type", "vertices", "square", "period", "laps", "blend", "start_time"),
               "route": ("type", "start_time", *ROUTE_KEYS)}[kind]
    for k in d:
        if k not in allowed:
            raise ctx.fail(f"trajectory.{k}", f"unknown key for type: {kind} (fields: {', '.join(allowed)})")
    if kind == "route":
        return _route(ctx, d, origin, limits or Limits())
    if kind == "hover":
        return Hover(ctx.vector(d.get("point", (0.0, 0.0, 10.0)), "trajectory.point"))  # type: ignore[arg-type]
    if kind == "climb":
        start = ctx.vector(d.get("start", (0.0, 0.0, 0.0)), "trajectory.start")
        vel = ctx.vector(d.get("velocity", (0.0, 0.0, 1.0)), "trajectory.velocity")
        z_max = ctx.number(d, "z_max", "trajectory", None, allow_none=True)
        return Climb(start, vel, z_max)  # type: ignore[arg-type]
    if ("vertices" in d) == ("square" in d):
        raise ctx.fail("trajectory", "polygon needs exactly one of vertices or square")
    if "square" in d:
        sq = ctx.section(d["square"], "trajectory.square", ("corner", "side", "z"), required=("side",))
        side = ctx.number(sq, "side", "trajectory.square", gt=0)
        cx, cy = ctx.vector(sq.get("corner", (0.0, 0.0)), "trajectory.square.corner", size=2)
        z = ctx.number(sq, "z", "trajectory.square", 10.0)
        verts = ((cx, cy, z), (cx + side, cy, z), (cx + side, cy + side, z), (cx, cy + side, z))
    else:
        raw = ctx.listof(d["vertices"], "trajectory.vertices")
        if len(raw) < 2:
            raise ctx.fail("trajectory.vertices", f"needs at least 2 vertices, got {len(raw)}")
        verts = tuple(ctx.vector(v, f"trajectory.vertices[{k}]") for k, v in enumerate(raw))
        loop = np.vstack([verts, verts[:1]])
        seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
        if np.any(seg < 1e-9):
            k = int(np.argmax(seg < 1e-9))
            raise ctx.fail(f"trajectory.vertices[{k}]", "repeats the previous vertex (zero-length side)")
    period = ctx.number(d, "period", "trajectory", gt=0)
    laps = ctx.number(d, "laps", "trajectory", 1.0, gt=0)
    blend = ctx.number(d, "blend", "trajectory", 4.0, ge=0)
    start = ctx.number(d, "start_time", "trajectory", 0.0, ge=0)
    return Polygon(verts, period, laps, blend, start)  # type: ignore[arg-type]


ROUTE_KEYS = ("waypoints", "speed", "acceleration", "yaw")
_WAYPOINT_KEYS = ("enu", "lat", "lon", "alt", "rel_alt", "speed", "loiter", "yaw")
_NEEDS_ORIGIN = "lat/lon needs the mission's origin (the ENU frame): add origin: {lat, lon, alt}"
_MAX_ROUTE_RANGE = 50_000.0  # m from the origin: beyond, a tangent-plane route is a typo (lat/lon swapped)


def _geodetic(ctx: Fields, path: str, origin: tuple[float, float, float] | None, lat: float, lon: float,
              alt: float) -> tuple[float, float, float]:
    """A geodetic point (alt AMSL, as the origin's) in the mission's ENU frame, through pymap3d."""
    import pymap3d

    if not -90 <= lat <= 90:
        raise ctx.fail(f"{path}.lat", f"must be in [-90, 90] degrees, got {lat:g}")
    if not -180 <= lon <= 180:
        raise ctx.fail(f"{path}.lon", f"must be in [-180, 180] degrees, got {lon:g}")
    if origin is None:
        raise ctx.fail(path, _NEEDS_ORIGIN)
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *origin)
    r = math.hypot(e, n)
    if r > _MAX_ROUTE_RANGE:
        raise ctx.fail(path, f"is {r / 1000:.0f} km from the origin (more than {_MAX_ROUTE_RANGE / 1000:.0f} "
                             f"km: lat and lon swapped?)")
    return float(e), float(n), float(u)


def _waypoint(ctx: Fields, w: Any, path: str, origin: tuple[float, float, float] | None
              ) -> tuple[tuple[float, float, float], dict]:
    """One waypoint: [x, y, z] (ENU m), {enu: [x, y, z], ...} or {lat, lon, alt | rel_alt, ...}."""
    if isinstance(w, Sequence) and not isinstance(w, (str, bytes)):
        return ctx.vector(w, path), {}  # type: ignore[return-value]
    d = ctx.section(w, path, _WAYPOINT_KEYS)
    geo = [k for k in ("lat", "lon", "alt", "rel_alt") if k in d]
    if "enu" in d and geo:
        raise ctx.fail(path, f"mixes frames: enu and {', '.join(geo)} (give one: enu: [x, y, z], or lat, lon "
                             "with alt or rel_alt)")
    if "enu" in d:
        return ctx.vector(d["enu"], f"{path}.enu"), d  # type: ignore[return-value]
    if not geo:
        raise ctx.fail(path, "has no coordinates (give [x, y, z], enu: [x, y, z], or lat, lon with alt "
                             "(AMSL) or rel_alt (m above the origin))")
    for k in ("lat", "lon"):
        if k not in d:
            raise ctx.fail(f"{path}.{k}", "missing (a geodetic waypoint needs lat and lon)")
    if ("alt" in d) == ("rel_alt" in d):
        raise ctx.fail(path, "needs exactly one of alt (AMSL) or rel_alt (m above the origin)"
                       if "alt" not in d else "gives both alt (AMSL) and rel_alt: give one")
    lat, lon = ctx.number(d, "lat", path), ctx.number(d, "lon", path)
    if "alt" in d:
        alt = ctx.number(d, "alt", path)
    else:
        rel = ctx.number(d, "rel_alt", path)
        if origin is None:
            raise ctx.fail(path, _NEEDS_ORIGIN)
        alt = origin[2] + rel
    return _geodetic(ctx, path, origin, lat, lon, alt), d


def _route(ctx: Fields, d: Mapping, origin: tuple[float, float, float] | None, limits: Limits) -> Route:
    """A `route` trajectory (commander/route.py), every leg within limits.v_max on every axis."""
    if "waypoints" not in d:
        raise ctx.fail("trajectory.waypoints", "missing required field")
    raw = ctx.listof(d["waypoints"], "trajectory.waypoints")
    if len(raw) < 2:
        raise ctx.fail("trajectory.waypoints", f"needs at least 2 waypoints, got {len(raw)}")
    default_speed = ctx.number(d, "speed", "trajectory", None, gt=0, allow_none=True)
    acc = ctx.number(d, "acceleration", "trajectory", DEFAULT_ACCELERATION, gt=0)
    start = ctx.number(d, "start_time", "trajectory", 0.0, ge=0)
    points, speeds, loiters, legs = [], [], [], []
    for k, w in enumerate(raw):
        path = f"trajectory.waypoints[{k}]"
        p, wd = _waypoint(ctx, w, path, origin)
        for key in ("speed", "yaw"):
            if k == 0 and key in wd:
                raise ctx.fail(f"{path}.{key}", f"the first waypoint has no leg flown to it (a waypoint's "
                                                f"{key} is its incoming leg's; set trajectory.{key})")
        if k > 0:
            legs.append(route_yaw.parse(ctx, wd["yaw"], f"{path}.yaw", origin) if "yaw" in wd else None)
        loiters.append(ctx.number(wd, "loiter", path, 0.0, ge=0))
        if k > 0:
            sp = ctx.number(wd, "speed", path, default_speed, gt=0, allow_none=True)
            if sp is None:
                raise ctx.fail(f"{path}.speed", "missing (give it here or a default trajectory.speed)")
            leg = np.subtract(p, points[-1])
            dist = float(np.linalg.norm(leg))
            if dist < 1e-3:
                raise ctx.fail(path, "repeats the previous waypoint (a zero-length leg; use loiter to wait)")
            comp = np.abs(leg) / dist * sp
            for a, name in enumerate("xyz"):
                if comp[a] > limits.v_max[a] + 1e-9:
                    field_ = f"{path}.speed" if "speed" in wd else "trajectory.speed"
                    raise ctx.fail(field_, f"{sp:g} m/s on the leg to waypoint {k} is {comp[a]:.2f} m/s "
                                           f"along {name}, above limits.v_max {limits.v_max[a]:g}")
            speeds.append(sp)
        if limits.geofence is not None and not bool(limits.inside(np.asarray(p))):
            raise ctx.fail(path, f"ENU {[round(c, 2) for c in p]} is outside limits.geofence "
                                 f"{[list(b) for b in limits.geofence]}")
        points.append(p)
    own = route_yaw.parse(ctx, d.get("yaw", {"mode": "fixed"}), "trajectory.yaw", origin)
    per_leg = tuple(leg or own for leg in legs) if any(legs) else None
    return Route(tuple(points), tuple(speeds), tuple(loiters), acc, own.mode, own.yaw, own.point,  # type: ignore[arg-type]
                 limits.yaw_rate_max, start, leg_yaws=per_leg)


def _flight(ctx: Fields, s: Any, ids: tuple[int, ...] = (), trajectory: Trajectory | None = None) -> Flight:
    d = ctx.section(s, "flight", ("takeoff_altitude", "phases", "end"))
    alt = ctx.number(d, "takeoff_altitude", "flight", 2.5, gt=0)
    end = ctx.string(d, "end", "flight", "land", choices=("land", "rtl", "hold"))
    phases = []
    start: float | None = 0.0  # mission time the next phase starts, while it is known in advance
    waits = ""  # the until_converged phase after which it is not
    for k, ph in enumerate(ctx.listof(d.get("phases", []), "flight.phases")):
        p = f"flight.phases[{k}]"
        pd = ctx.section(ph, p, ("name", "duration", "until_converged", "tolerance", "hold", "timeout",
                                 "formation", "transition", "graph", "limits", "trajectory", "groups"),
                         required=("name",))
        name = ctx.string(pd, "name", p)
        dur = ctx.number(pd, "duration", p, None, gt=0, allow_none=True)
        uc = ctx.boolean(pd, "until_converged", p, False)
        if dur is None and not uc:
            raise ctx.fail(p, "needs a duration or until_converged: true")
        if dur is not None and uc:
            raise ctx.fail(p, "give either duration or until_converged, not both (use timeout)")
        if not uc:
            for key in ("tolerance", "hold", "timeout"):
                if key in pd:
                    raise ctx.fail(f"{p}.{key}", "only with until_converged: true")
        timeout = ctx.number(pd, "timeout", p, None, gt=0, allow_none=True)
        form, trans, assign = _phase_formation(ctx, pd, p, ids, trajectory, start, waits,
                                               dur if dur is not None else (timeout or 60.0))
        phases.append(Phase(name, dur, uc, ctx.number(pd, "tolerance", p, 1e-3, gt=0),
                            ctx.number(pd, "hold", p, 1.0, ge=0), timeout, form, start, trans, assign))
        if uc:
            start, waits = None, waits or name
        elif start is not None:
            start += dur
    names = [ph.name for ph in phases]
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        raise ctx.fail("flight.phases", f"duplicate phase names {dup}")
    return Flight(alt, tuple(phases), end)


def _phase_formation(ctx: Fields, pd: Mapping, p: str, ids: tuple[int, ...], trajectory: Trajectory | None,
                     start: float | None, waits: str, length: float
                     ) -> tuple[Formation | None, float | None, str]:
    """A phase's `formation` and `transition` (docs/missions.md, "Formation changes")."""
    if "formation" not in pd and "trajectory" not in pd:
        if "transition" in pd:
            raise ctx.fail(f"{p}.transition", "only with a formation or a trajectory (what this phase "
                                              "changes to)")
        return None, None, "optimal"
    td = ctx.section(pd.get("transition"), f"{p}.transition", ("duration", "assign"))
    trans = ctx.number(td, "duration", f"{p}.transition", None, gt=0, allow_none=True)
    if "formation" not in pd:  # (a trajectory's blend: commander.phase_sections)
        return None, trans, ctx.string(td, "assign", f"{p}.transition", "optimal", choices=("optimal",))
    if start is None:
        raise ctx.fail(f"{p}.formation", f"needs every earlier phase to have a duration (phase {waits!r} "
                                         "waits until converged, so when this one starts is not known in "
                                         "advance, and the reference is a function of mission time)")
    t0 = start
    form = _formation(ctx, pd["formation"], ids, f"{p}.formation",
                      travel=lambda: _travel(trajectory, t0, t0 + length))
    assign = ctx.string(td, "assign", f"{p}.transition", "optimal", choices=("optimal", "listed"))
    return form, trans, assign


def _travel(trajectory: Trajectory | None, t0: float, t1: float) -> float:
    """The heading of travel of the trajectory over [t0, t1] (formations.travel_heading)."""
    if trajectory is None or not t1 > t0:
        return 0.0
    return formations.travel_heading(trajectory.velocity(np.linspace(t0, t1, 400)))


def _flight_end(flight: Flight, trajectory: Trajectory) -> float:
    """The mission time the phases end (the route's end, or 60 s, when not known in advance)."""
    total = 0.0
    for ph in flight.phases:
        if ph.duration is None:
            break
        total += ph.duration
    else:
        if total > 0:
            return total
    return float(getattr(trajectory, "duration", 60.0))


def _schedule(ctx: Fields, flight: Flight, limits: Limits, first: Formation) -> Any:
    """The mission's formation: ``first`` alone, or the schedule of the phases' formation changes
    (commander.transition), every blend over within its phase."""
    changes = [(k, ph) for k, ph in enumerate(flight.phases) if ph.formation is not None]
    if not changes:
        return first
    n = len(first.offset(np.asarray(0.0)))
    for k, ph in changes:
        if ph.formation is not None and len(ph.formation.offset(np.asarray(0.0))) != n:
            raise ctx.fail(f"flight.phases[{k}].formation", "has a different vehicle count")
    sched = transition.build(first, [(ph.name, ph.formation, ph.start, ph.transition, ph.assign == "optimal")
                                     for _, ph in changes], limits.v_max,
                             flight.phases[0].name if changes[0][0] > 0 else "formation")
    for j, (k, ph) in enumerate(changes, start=1):
        dur = sched.durations[j]
        if ph.duration is not None and dur > ph.duration + 1e-9:
            how = (f"transition.duration {dur:g} s" if ph.transition is not None else
                   f"the blend (its largest slot move at half limits.v_max) takes {dur:.2f} s, which is")
            raise ctx.fail(f"flight.phases[{k}].transition", f"{how} longer than the phase's duration "
                                                             f"{ph.duration:g} s: lengthen the phase or "
                                                             "shorten the transition")
    return sched


def _failsafe(ctx: Fields, s: Any) -> Failsafe:
    base = Failsafe()
    numeric = [f.name for f in dataclasses.fields(Failsafe) if f.name not in ("actions", "scope")]
    d = ctx.section(s, "failsafe", [*FAILSAFE_EVENTS, *numeric, "scope"])
    actions = dict(base.actions)
    for ev, (_, choices) in FAILSAFE_EVENTS.items():
        if ev in d:
            actions[ev] = ctx.string(d, ev, "failsafe", choices=choices)
    kw: dict[str, Any] = {"scope": ctx.string(d, "scope", "failsafe", "vehicle",
                                              choices=("vehicle", "group"))}
    for f in dataclasses.fields(Failsafe):
        if f.name in ("actions", "scope") or f.name not in d:
            continue
        if isinstance(f.default, int) and not isinstance(f.default, bool):
            kw[f.name] = ctx.integer(d, f.name, "failsafe", ge=1)
        else:
            kw[f.name] = ctx.number(d, f.name, "failsafe", gt=0)
    fs = Failsafe(actions=actions, **kw)
    if fs.deadline > 1:
        raise ctx.fail("failsafe.deadline", f"is a fraction of Ts and must be <= 1, got {fs.deadline:g}")
    if fs.low_battery_percent >= 100:
        raise ctx.fail("failsafe.low_battery_percent", f"must be < 100, got {fs.low_battery_percent:g}")
    if fs.telemetry_timeout >= fs.lost_timeout:
        raise ctx.fail("failsafe.telemetry_timeout",
                       f"must be < failsafe.lost_timeout ({fs.telemetry_timeout:g} >= {fs.lost_timeout:g})")
    return fs


def _simulation(ctx: Fields, s: Any, vehicles: tuple[VehicleSpec, ...]) -> Simulation:
    names = [f.name for f in dataclasses.fields(Simulation)]
    d = ctx.section(s, "simulation", names)
    b = Simulation()
    has_explicit = all(v.initial is not None for v in vehicles)
    initial = ctx.string(d, "initial", "simulation", "explicit" if has_explicit else "slots",
                         choices=("explicit", "ground_random", "slots"))
    if initial == "explicit" and not has_explicit:
        k = next(i for i, v in enumerate(vehicles) if v.initial is None)
        raise ctx.fail(f"vehicles[{k}].initial", "missing (simulation.initial is explicit)")
    area = b.area
    if "area" in d:
        a = ctx.listof(d["area"], "simulation.area")
        if len(a) != 2:
            raise ctx.fail("simulation.area", "must be [[xmin, ymin], [xmax, ymax]]")
        lo, hi = ctx.vector(a[0], "simulation.area[0]", 2), ctx.vector(a[1], "simulation.area[1]", 2)
        if lo[0] >= hi[0] or lo[1] >= hi[1]:
            raise ctx.fail("simulation.area", f"min must be < max, got {list(lo)} and {list(hi)}")
        area = (lo, hi)
    return Simulation(
        duration=ctx.number(d, "duration", "simulation", b.duration, gt=0),
        seed=ctx.integer(d, "seed", "simulation", b.seed, ge=0),
        initial=initial,
        area=area,  # type: ignore[arg-type]
        ground_z=ctx.number(d, "ground_z", "simulation", b.ground_z),
        min_separation=ctx.number(d, "min_separation", "simulation", b.min_separation, ge=0),
        perturbation=ctx.number(d, "perturbation", "simulation", b.perturbation, ge=0),
        yaw_range=ctx.number(d, "yaw_range", "simulation", b.yaw_range, ge=0),
        profile=ctx.string(d, "profile", "simulation", b.profile, choices=tuple(sorted(PROFILES))),
    )


def _metrics(ctx: Fields, s: Any) -> MetricsSpec:
    d = ctx.section(s, "metrics", [f.name for f in dataclasses.fields(MetricsSpec)])
    b = MetricsSpec()
    m = MetricsSpec(ctx.number(d, "converge_tolerance", "metrics", b.converge_tolerance, gt=0),
                    ctx.number(d, "settle_tolerance", "metrics", b.settle_tolerance, gt=0),
                    ctx.integer(d, "steady_window", "metrics", b.steady_window, ge=1))
    if m.converge_tolerance > m.settle_tolerance:
        raise ctx.fail("metrics.converge_tolerance", "must be <= metrics.settle_tolerance")
    return m


def _axis_model(ctx: Fields, s: Any, path: str) -> AxisModel:
    """One AXIS of `vehicle_response` (docs/identify.md) as identify.AxisModel."""
    d = ctx.section(s, path, _AXIS_KEYS, required=("order", "gain", "tau", "delay"))
    order = ctx.integer(d, "order", path)
    if order not in (1, 2):
        raise ctx.fail(join_path(path, "order"), f"must be 1 or 2, got {order}")
    gain = ctx.number(d, "gain", path, gt=0)
    tau = ctx.number(d, "tau", path, ge=0)
    delay = ctx.number(d, "delay", path, ge=0)
    if delay > _MAX_DELAY:
        raise ctx.fail(join_path(path, "delay"),
                       f"must be <= {_MAX_DELAY:g} s (seconds, not ms), got {delay:g}")
    acc = ctx.number(d, "acc_max", path, math.inf, gt=0)
    if order == 1:
        for k in ("slow_share", "tau_slow"):
            if k in d:
                raise ctx.fail(join_path(path, k), "only for order: 2")
        return AxisModel(gain=gain, tau=tau, delay=delay, acc_max=acc)
    share = ctx.number(d, "slow_share", path, gt=0)
    if share >= 1:
        raise ctx.fail(join_path(path, "slow_share"), f"must be < 1 (a share of the gain), got {share:g}")
    tau_slow = ctx.number(d, "tau_slow", path, gt=0)
    return AxisModel(gain=gain, tau=tau, slow_share=share, tau_slow=tau_slow, delay=delay, acc_max=acc)


def _axes(ctx: Fields, d: Mapping, path: str) -> Mapping[str, AxisModel]:
    return MappingProxyType({k: _axis_model(ctx, d[k], join_path(path, k)) for k in RESPONSE_AXES if k in d})


def _vehicle_response(ctx: Fields, s: Any, ids: tuple[int, ...]) -> VehicleResponse:
    path = "vehicle_response"
    d = ctx.section(s, path, ("velocity", *RESPONSE_AXES, "vehicles"))
    velocity = ctx.string(d, "velocity", path, "position", choices=("position", "odometry"))
    axes = _axes(ctx, d, path)
    per: dict[int, Mapping[str, AxisModel]] = {}
    vd = d.get("vehicles")
    if vd is not None and not isinstance(vd, Mapping):
        raise ctx.fail(f"{path}.vehicles", f"must be a mapping from system id to axes, got {type_name(vd)}")
    for sysid, axes_v in (vd or {}).items():
        p = f"{path}.vehicles.{sysid}"
        vehicle_id(ctx, sysid, p, ids)
        vdd = ctx.section(axes_v, p, RESPONSE_AXES)
        if not vdd:
            raise ctx.fail(p, f"gives no axis ({', '.join(RESPONSE_AXES)})")
        per[sysid] = _axes(ctx, vdd, p)
    if not axes and not per:
        raise ctx.fail(path, f"gives no axis ({', '.join(RESPONSE_AXES)}) and no vehicles")
    return VehicleResponse(velocity, axes, MappingProxyType(per))


def _estimator(ctx: Fields, s: Any, response: VehicleResponse | None, ids: tuple[int, ...],
               kind: str = EstimatorSpec().kind) -> EstimatorSpec:
    path = "estimator"
    names = [f.name for f in dataclasses.fields(EstimatorSpec)]
    d = ctx.section(s, path, names)
    b = EstimatorSpec()
    spec = EstimatorSpec(
        enabled=ctx.boolean(d, "enabled", path, response is not None),
        kind=ctx.string(d, "kind", path, kind, choices=KINDS),
        measurement_std=ctx.number(d, "measurement_std", path, b.measurement_std, gt=0),
        velocity_std=ctx.number(d, "velocity_std", path, b.velocity_std, gt=0),
        disturbance_std=ctx.number(d, "disturbance_std", path, None, gt=0),
        disturbance_max=ctx.number(d, "disturbance_max", path, b.disturbance_max, gt=0),
        max_age=ctx.number(d, "max_age", path, b.max_age, gt=0),
        gate=ctx.number(d, "gate", path, b.gate, gt=0),
        measurement=ctx.string(d, "measurement", path, None, choices=MEASUREMENTS),
        yaw_measurement_std=ctx.number(d, "yaw_measurement_std", path, None, gt=0),
        yaw_disturbance_std=ctx.number(d, "yaw_disturbance_std", path, None, gt=0),
        z_measurement_std=ctx.number(d, "z_measurement_std", path, None, gt=0),
        z_disturbance_std=ctx.number(d, "z_disturbance_std", path, None, gt=0),
    )
    if spec.enabled and spec.kind == "acceleration":
        # an acceleration moves the velocity only through the velocity loop's lag: no lag, no estimate
        resp = response or VehicleResponse()
        for sysid in ids:
            for name in AXIS_NAMES:
                if resp.axis(sysid, name).tau <= 0:
                    raise ctx.fail("estimator.kind",
                                   f"acceleration needs a lag (tau > 0) on every axis, but vehicle {sysid}'s "
                                   f"{name} has none (give vehicle_response.{name}, or use velocity_bias)")
    return spec


def _cross_checks(ctx: Fields, m: Mission) -> None:
    """Checks that need several sections: positions inside the geofence, separation, range."""
    lim = m.limits
    end = m.simulation.duration
    samples = 201
    for traj in [g.reference.trajectory for g in m.groups] or [m.reference_model.trajectory]:
        if isinstance(traj, Route):  # the whole route, however long the simulation: every 0.25 s, at
            end = max(end, traj.duration)  # most 4001 samples (the path stays inside its waypoints' hull)
            samples = max(samples, min(int(end / 0.25) + 1, 4001))
    sched = m.reference_model.formation
    if isinstance(sched, transition.Schedule):  # every blend, sampled every 0.1 s at least
        end = max(end, *(t0 + d for _, _, t0, d in sched.transitions()))
        samples = max(samples, min(int(end / 0.1) + 1, 8001))
    from commander import phase_sections

    if phase_sections.end_time(m) > end:  # (every phase's own graph, limits and trajectory)
        end = phase_sections.end_time(m)
        samples = max(samples, min(int(end / 0.1) + 1, 8001))
    times = np.linspace(0, end, samples)
    check: list[tuple[str, Callable[[], np.ndarray]]] = [
        ("formation", lambda: m.reference_model.positions(times))
    ]
    if m.simulation.initial == "explicit":
        check.append(("vehicles", lambda: m.initial_positions()[None]))
    for what, fn in check:
        p = fn()
        if lim.geofence is not None:
            inside = lim.inside(p)
            if not inside.all():
                tick, k = np.argwhere(~inside)[0]
                vid = m.ids[k]
                pos = [round(float(c), 3) for c in p[tick, k]]
                field_ = f"vehicles[{k}].initial" if what == "vehicles" else "formation"
                kind = "initial" if what == "vehicles" else "desired"
                raise ctx.fail(field_, f"{kind} position {pos} of vehicle {vid} is outside limits.geofence "
                                       f"{[list(b) for b in lim.geofence]}")
        if lim.z_min is not None and what == "formation" and np.any(p[..., 2] < lim.z_min):
            raise ctx.fail("formation", f"desired altitude {float(p[..., 2].min()):g} is below limits.z_min "
                                        f"{lim.z_min:g}")
        if what == "formation" and m.segments:
            phase_sections.check(ctx, m, times, p)
        elif what == "formation":
            # in blocks of samples: a long route times n^2 pairs would not fit in memory at once
            iu = np.triu_indices(m.n, 1)
            ea = np.array([m.ids.index(i) for i, _ in m.graph.edges], int)
            eb = np.array([m.ids.index(j) for _, j in m.graph.edges], int)
            dmin, dmax, t_min = math.inf, np.zeros(len(ea)), 0.0  # t_min: the first too close
            for k in range(0, len(p), 256):
                blk = p[k:k + 256]
                dist = np.linalg.norm(blk[:, :, None, :] - blk[:, None, :, :], axis=-1)
                if m.n > 1:
                    pairs = dist[:, iu[0], iu[1]].min(axis=1)
                    close = pairs < (lim.d_min if lim.d_min is not None else -1.0)
                    if close.any() and not dmin < (lim.d_min or 0.0):  # blame the first too close
                        t_min = float(times[k + int(np.argmax(close))])
                    dmin = min(dmin, float(pairs.min()))
                if len(ea):
                    dmax = np.maximum(dmax, dist[:, ea, eb].max(axis=0))
            if lim.d_min is not None and m.n > 1 and dmin < lim.d_min:
                raise ctx.fail(_where(m, t_min), f"two slots come {dmin:.3g} m apart, closer than "
                                                 f"limits.d_min {lim.d_min:g}{_pair(m, t_min)}")
            if lim.d_max is not None:
                for (i, j), dm in zip(m.graph.edges, dmax):
                    if dm > lim.d_max:
                        raise ctx.fail("formation", f"linked vehicles {i} and {j} are {dm:.3g} m apart, "
                                                    f"beyond limits.d_max {lim.d_max:g}")


def _pair(m: Mission, t: float) -> str:
    """With groups: which two vehicles (and groups) are the closest at mission time t."""
    if not m.groups:
        return ""
    p = m.reference_model.positions(np.asarray(t))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    d[np.diag_indices(m.n)] = np.inf
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    a, b = m.ids[i], m.ids[j]
    ga, gb = m.group_of(a), m.group_of(b)
    return (f" (vehicle {a} of group {ga.name if ga else '?'} and vehicle {b} of group "
            f"{gb.name if gb else '?'} at t = {t:.1f} s)")


def _where(m: Mission, t: float) -> str:
    """The field to blame for the reference at mission time t: the transition of the phase whose
    blend it falls in, that phase's formation after the blend, else ``formation``."""
    sched = m.reference_model.formation
    field_ = "formation"
    if isinstance(sched, transition.Schedule):
        index = {ph.name: k for k, ph in enumerate(m.flight.phases)}
        for _, to, t0, d in sched.transitions():
            if t >= t0:
                part = "transition" if t <= t0 + d else "formation"
                field_ = f"flight.phases[{index[to]}].{part}"
    return field_


