"""A stub flight the test can reach into: the stub and the runner in this process, over real UDP.

``fly_stub(mission, log_dir, script)`` starts the stub at the mission's spawn points, flies the
mission with ``commander.flight.fly`` and runs ``script(stub, runner)`` beside it. A watcher
samples, every 20 ms, each stub vehicle's mode and the event loop's lag (how late a 20 ms sleep
woke), so tests can say what the vehicles went through.

For flights in real processes (``swarm sim`` and ``swarm fly`` as an operator starts them):
``Sim`` starts the stub process with a GCS link, and ``Gcs`` listens on it, like QGroundControl
on 14550, to say what every vehicle did while no commander, or another one, flew it.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from netutil import free_port_block, free_ports

from commander import dq
from commander.flight import DEFAULT_HOME, fly
from commander.mission import Mission, parse_mission
from commander.runner import MissionRunner
from commander.status import Summary

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "tests" / "data" / "missions" / "quick_square4.yaml"
# PX4's fastest descent and a short auto-disarm: 3 s of landing from 4 m instead of 8-9 s
# (0.7 m/s and 2 s), in flights that test something other than the landing's pace
LANDING = {"MPC_LAND_SPEED": 2.0, "COM_DISARM_LAND": 0.5}


def quick(path: Path = QUICK, replace: dict[str, Any] | None = None, **changes: Any) -> Mission:
    """The quick mission with sections' keys changed (``flight={"phases": [...]}``) and whole
    sections replaced (``replace={"trajectory": {...}}``)."""
    data = yaml.safe_load(path.read_text())
    for section, values in changes.items():
        if isinstance(values, dict):
            data.setdefault(section, {}).update(values)
        else:
            data[section] = values
    data.update(replace or {})
    return parse_mission(data, str(path))


@dataclass
class Watch:
    """What the watcher saw: per sample (runner state, {sysid: stub mode}), the loop's lag."""

    samples: list[tuple[float, str, dict[int, str]]] = field(default_factory=list)
    max_lag: float = 0.0  # s, while the runner flew
    lag_by_state: dict[str, float] = field(default_factory=dict)
    truth: list[np.ndarray] = field(default_factory=list)  # (n, 3) true positions per sample

    def modes_while(self, state: str) -> dict[int, set[str]]:
        """The stub modes each vehicle showed while the runner was in ``state``."""
        out: dict[int, set[str]] = {}
        for _, st, modes in self.samples:
            if st == state:
                for sysid, mode in modes.items():
                    out.setdefault(sysid, set()).add(mode)
        return out

    def min_distance(self, a: int, b: int) -> float:
        """The closest the true positions of vehicles ``a`` and ``b`` (sysids) came."""
        return min(float(np.linalg.norm(p[a - 1] - p[b - 1])) for p in self.truth)

    def min_separation(self) -> float:
        best = np.inf
        for p in self.truth:
            d = np.linalg.norm(p[:, None] - p[None], axis=-1)
            d[np.diag_indices(len(p))] = np.inf
            best = min(best, float(d.min()))
        return best


async def _watch(stub: Any, box: dict, w: Watch, stop: asyncio.Event) -> None:
    last = time.perf_counter()
    while not stop.is_set():
        await asyncio.sleep(0.02)
        now = time.perf_counter()
        lag, last = now - last - 0.02, now
        runner = box.get("runner")
        state = runner.state.value if runner is not None else "-"
        w.lag_by_state[state] = max(w.lag_by_state.get(state, 0.0), lag)
        if state not in ("-", "done", "aborted"):  # (after: the report's plots, the process joins)
            w.max_lag = max(w.max_lag, lag)
        w.samples.append((now, state, {v.sysid: v.mode for v in stub.vehicles}))
        w.truth.append(dq.translation(stub.truth_poses()).copy())


async def fly_stub(
    mission: Mission,
    log_dir: Path,
    script: Callable[[Any, MissionRunner], Awaitable[None]] | None = None,
    *,
    faults: dict | None = None,
    profile: str | None = None,
    spawn: list[tuple[float, float, float]] | None = None,
    hook: Callable[[MissionRunner], None] | None = None,
    stream: str | None = None,
    baud: int = 57600,
    params: dict[str, float] | None = None,
    **fly_kw: Any,
) -> tuple[Summary, Watch, Any]:
    """Fly ``mission`` against a stub in this process; returns (summary, watch, stub).
    ``hook(runner)`` runs as soon as the runner exists, before it starts. ``stream``: every
    vehicle on one link, "serial" (a pseudo-terminal at ``baud``, in log_dir) or "tcp". No report
    is drawn unless ``report=True`` is passed on to ``fly`` (seconds of plotting per flight).
    The vehicles land as fast as PX4 allows unless ``params`` say otherwise (LANDING)."""
    from sim_stub import Stub, StubConfig

    fly_kw.setdefault("report", False)
    base = free_port_block(mission.n)
    home = mission.origin or DEFAULT_HOME
    if spawn is None:
        spawn = [(float(x), float(y), 0.0) for x, y, _ in mission.initial_positions(None)]
    radio = str(log_dir / "radio") if stream == "serial" else None
    cfg = StubConfig(vehicles=mission.n, base_port=base, home=home, spawn=spawn, faults=faults,
                     profile=profile or mission.simulation.profile, serial=radio, baud=baud,
                     tcp=("127.0.0.1", 0) if stream == "tcp" else None, params={**LANDING, **(params or {})})
    urls = [f"udpin://127.0.0.1:{base + i}" for i in range(mission.n)]
    box: dict[str, MissionRunner] = {}
    watch, stop = Watch(), asyncio.Event()
    log_dir.mkdir(parents=True, exist_ok=True)
    async with Stub(cfg) as stub:
        if stream == "serial":
            urls = [f"serial://{radio}:{baud}"]
        elif stream == "tcp":
            urls = ["tcp://{}:{}".format(*stub.io.stream.local)]
        watcher = asyncio.create_task(_watch(stub, box, watch, stop))
        ready = asyncio.Event()

        def on_runner(r: MissionRunner) -> None:
            box["runner"] = r
            if hook is not None:
                hook(r)
            ready.set()

        flight = asyncio.create_task(fly(mission, urls, log_dir=log_dir, origin=home, truth=stub.truth_poses,
                                         progress=False, on_runner=on_runner, **fly_kw))
        side = None
        try:
            if script is not None:
                done, _ = await asyncio.wait({flight, asyncio.ensure_future(ready.wait())},
                                             return_when=asyncio.FIRST_COMPLETED)
                if ready.is_set():
                    side = asyncio.create_task(script(stub, box["runner"]))
            summary = await flight
            if side is not None:
                await side
        finally:
            stop.set()
            await watcher
            if side is not None and not side.done():
                side.cancel()
    return summary, watch, stub


def assert_route_flown(summary: Summary, mission: Mission, via: int) -> None:
    """A route mission flown to done: the reference ends on the last waypoint's slots, every vehicle
    within 0.1 m of its slot, and the leader's reference passed within 5 cm of waypoint ``via``."""
    from commander.flightlog import read_flight_log

    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    r = mission.reference_model.trajectory
    last = np.asarray(r.points[-1]) + np.asarray(mission.reference_model.formation.offsets)
    np.testing.assert_allclose(dq.translation(flight.desired[-1]), last, atol=1e-6)
    err = np.linalg.norm(dq.translation(flight.truth[-1]) - dq.translation(flight.desired[-1]), axis=-1)
    assert np.all(err < 0.1), err
    p = dq.translation(flight.desired).mean(axis=1)
    assert np.linalg.norm(p - np.asarray(r.points[via]), axis=-1).min() < 0.05


async def until(pred: Callable[[], bool], timeout: float = 60.0, what: str = "condition") -> None:
    """Poll ``pred`` every 20 ms; AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout} s")
        await asyncio.sleep(0.02)


# ------------------------------------------------------------------ real processes
def log_events(path: Path) -> list[dict]:
    """The events of a controller log being written (a line cut short is skipped)."""
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("type") == "event":
            out.append(rec)
    return out


def wait_log_event(root: Path, word: str, timeout: float) -> Path:
    """The controller log under ``root`` (a --log-dir) once one of its events says ``word``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for path in root.glob("*/flight.jsonl"):
            if any(word in e.get("detail", "") for e in log_events(path)):
                return path
        time.sleep(0.05)
    raise AssertionError(f"no controller log under {root} says {word!r} within {timeout:g} s")


def cli(*args: str) -> list[str]:
    """The `swarm` command line, run by this interpreter from the repository."""
    return [sys.executable, "-m", "commander.cli", *args]


def _gcs_port(n: int) -> int:
    """A free UDP port whose stub-side GCS ports (port + 4020 + i, as PX4's 18570 + i) are free too."""
    for _ in range(200):
        port = free_ports(1)[0]
        socks = []
        try:
            for p in (port, *range(port + 4020, port + 4020 + n)):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", p))
            return port
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no free GCS port")


@dataclass
class Seen:
    """One vehicle as a ground station last heard it."""

    mode: str = "UNKNOWN"
    armed: bool = False
    landed: int = 0  # MAV_LANDED_STATE: 1 on the ground, 2 in the air, 4 landing
    ned: np.ndarray | None = None  # LOCAL_POSITION_NED (the vehicle's own frame)
    heard: float = 0.0  # monotonic s of the last HEARTBEAT

    @property
    def down(self) -> bool:
        """Landed and disarmed."""
        return self.landed == 1 and not self.armed


class Gcs:
    """A ground station on the stub's GCS port, in a thread: each vehicle's latest state and a
    history of (monotonic s, sysid, mode, armed, landed state, NED position or None)."""

    def __init__(self, port: int) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.vehicles: dict[int, Seen] = {}
        self.history: list[tuple[float, int, str, bool, int, np.ndarray | None]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        from links.state import decode_px4_mode

        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            for m in self.mav.parse_buffer(data) or []:
                kind, sysid = m.get_type(), m.get_srcSystem()
                v = self.vehicles.setdefault(sysid, Seen())
                if kind == "HEARTBEAT":
                    v.mode, v.armed = decode_px4_mode(m.custom_mode), bool(m.base_mode & 128)
                    v.heard = time.monotonic()
                elif kind == "EXTENDED_SYS_STATE":
                    v.landed = m.landed_state
                elif kind == "LOCAL_POSITION_NED":
                    v.ned = np.array([m.x, m.y, m.z])
                else:
                    continue
                self.history.append((time.monotonic(), sysid, v.mode, v.armed, v.landed, v.ned))

    def wait(self, pred: Callable[[dict[int, Seen]], bool], timeout: float, what: str) -> float:
        """Poll ``pred(vehicles)`` every 20 ms; returns when it held (monotonic s), AssertionError
        naming ``what`` and the vehicles' states after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while not pred(self.vehicles):
            if time.monotonic() > deadline:
                raise AssertionError(f"{what} not within {timeout:g} s: {self.describe()}")
            time.sleep(0.02)
        return time.monotonic()

    def describe(self) -> str:
        return ", ".join(f"{s}: {v.mode} armed={v.armed} landed={v.landed} "
                         f"up={None if v.ned is None else round(-v.ned[2], 2)}"
                         for s, v in sorted(self.vehicles.items()))

    def all(self, n: int, pred: Callable[[Seen], bool]) -> Callable[[dict[int, Seen]], bool]:
        """A ``wait`` predicate: vehicles 1..n all heard and ``pred`` of each."""
        return lambda vs: all(s in vs and pred(vs[s]) for s in range(1, n + 1))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


class Sim:
    """`swarm sim -n N` in its own process, API links on a free port block, a GCS link watched by
    ``self.gcs``. ``urls``: the --connect arguments for `swarm fly`."""

    def __init__(self, n: int, *extra: str) -> None:
        self.n = n
        self.base = free_port_block(max(40, n) + n)  # API ports base+i; the stub binds base+40+i
        gcs = _gcs_port(n)
        self.gcs = Gcs(gcs)
        self.proc = subprocess.Popen(cli("sim", "-n", str(n), "--base-port", str(self.base), "--gcs-port",
                                         str(gcs), *extra), cwd=ROOT, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)  # (what it says: on the GCS link)
        self.gcs.wait(self.gcs.all(n, lambda v: v.heard > 0), 20.0, "every stub vehicle's HEARTBEAT")

    @property
    def urls(self) -> list[str]:
        return [a for i in range(self.n) for a in ("--connect", f"udpin://127.0.0.1:{self.base + i}")]

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self.gcs.close()

    def __enter__(self) -> Sim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
