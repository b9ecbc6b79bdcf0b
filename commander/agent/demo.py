"""`swarm demo --distributed`: the stub, one `swarm agent` process per vehicle on this machine and
the ground station that starts them all at once and writes the swarm's controller log
(commander.agent.station).

The stub (the same Stub `swarm sim` runs) lives in this process, spawned at the mission's
initial positions, so its ground truth is at hand: it is sampled at 10 Hz for the formation
error and the separation of every pair, the numbers the demo prints (and the flight tests
assert). Each agent is a real process: its own MAVLink link to its vehicle's UDP port, its own
Zenoh peer on loopback. ``kill``: SIGKILL one agent a given time after the swarm has formed,
to see the others keep the formation of the rest and PX4's offboard-loss failsafe take its
vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from commander import dq
from commander.mission import Mission

from .exchange import DEFAULT_PORT, check_mission_name, loopback_endpoints
from .fault_wiring import check_vehicles, load_faults
from .station import ground_station

log = logging.getLogger(__name__)
FORMED = 0.1  # m: the swarm has formed when every vehicle is this close to its slot (ground truth)
HOLD_WINDOW = (2.0, 10.0)  # s after forming: the window of the hold error
_SAMPLE = 0.1  # s between ground-truth samples
_AIRBORNE = 0.3  # m: pairs count for separation only with both vehicles above this height


@dataclass
class TruthRecord:
    """Ground-truth samples of a flight: times (monotonic s from the start), positions (n, 3) and
    the stub's mode of each vehicle."""

    t: list[float] = field(default_factory=list)
    p: list[np.ndarray] = field(default_factory=list)
    modes: list[tuple[str, ...]] = field(default_factory=list)

    def save(self, path: Path) -> None:
        """The samples as .npz (t, p, modes): what the metrics were taken from."""
        np.savez_compressed(path, t=np.array(self.t), p=np.array(self.p), modes=np.array(self.modes))

    def metrics(self, slots: np.ndarray, d_min: float | None, killed: int | None = None,
                t_kill: float | None = None) -> dict[str, Any]:
        """The numbers of the flight: when it formed, its hold error (median over HOLD_WINDOW of
        the largest vehicle's distance from its slot), the closest airborne pair, separation
        violations; with a kill, the same for the others after it, and the killed vehicle's modes."""
        t, p = np.array(self.t), np.array(self.p)
        out: dict[str, Any] = {"samples": len(t)}
        if not len(t):
            return out
        err = np.linalg.norm(p - slots[None], axis=-1)  # (T, n)
        worst = err.max(axis=1)
        formed = np.flatnonzero(worst < FORMED)
        t_formed = float(t[formed[0]]) if formed.size else None
        out["t_formed"] = t_formed
        if t_formed is not None:
            w = (t >= t_formed + HOLD_WINDOW[0]) & (t <= t_formed + HOLD_WINDOW[1])
            if t_kill is not None:
                w &= t < t_kill
            out["hold_error"] = float(np.median(worst[w])) if w.any() else None
        n = p.shape[1]
        up = p[..., 2] > _AIRBORNE
        d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
        both = up[:, :, None] & up[:, None] & ~np.eye(n, dtype=bool)[None]
        dd = np.where(both, d, np.inf)
        out["min_separation"] = float(dd.min()) if np.isfinite(dd).any() else None
        out["separation_violations"] = int((dd < (d_min or 0.0)).any(axis=(1, 2)).sum()) if d_min else 0
        if killed is not None and t_kill is not None:
            rest = [i for i in range(n) if i != killed]
            w = (t >= t_kill + 3.0) & (t <= t_kill + 10.0)
            out["rest_error_after_kill"] = float(np.median(err[w][:, rest].max(axis=1))) if w.any() else None
            after = zip(self.t, self.modes)
            out["killed_modes_after"] = sorted({m[killed] for tt, m in after if tt > t_kill})
            out["killed_drift_after"] = (float(np.linalg.norm(p[w][:, killed] - p[t <= t_kill][-1, killed],
                                                              axis=-1).max()) if w.any() else None)
        return out


class TruthTrail:
    """The stub's ground truth every ``every`` s, stamped with the wall clock, for the station's
    log: an agent's tick row gets the truth at the instant it was sent (where a central flight
    samples it, at the end of its tick), interpolated between samples (extrapolated over the
    last interval for one sent after the newest), not at its arrival, which is later by the
    exchange's latency and this process's load."""

    def __init__(self, truth: Any, every: float = 0.01, keep: float = 3.0) -> None:
        import collections

        self._truth, self.every = truth, every
        self._t: collections.deque[float] = collections.deque(maxlen=int(keep / every))
        self._p: collections.deque[np.ndarray] = collections.deque(maxlen=int(keep / every))

    def sample(self) -> None:
        self._t.append(time.time())
        self._p.append(np.array(self._truth(), float))

    async def run(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            self.sample()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), self.every)

    def at(self, wall: float) -> np.ndarray:
        """(n, 8) the truth at wall-clock ``wall`` (componentwise between samples, renormalised)."""
        if not self._t:
            return np.array(self._truth(), float)
        t = np.fromiter(self._t, float)
        k = int(np.searchsorted(t, wall))
        if k == 0:
            return self._p[0]
        k = min(k, len(t) - 1)
        t0, t1 = t[k - 1], t[k]
        w = 0.0 if t1 <= t0 else (wall - t0) / (t1 - t0)
        a, b = self._p[k - 1], self._p[k]
        return dq.normalize(a + w * (dq.canonicalize(b, a) - a))


async def _watch(stub: Any, rec: TruthRecord, t0: float, stop: asyncio.Event) -> None:
    while not stop.is_set():
        rec.t.append(time.monotonic() - t0)
        rec.p.append(dq.translation(stub.truth_poses()))
        rec.modes.append(tuple(v.mode for v in stub.vehicles))
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), _SAMPLE)


def stub_config(mission: Mission, base_port: int, seed: int | None = None) -> Any:
    """The stub of `swarm demo`: the mission's vehicles on the ground at its initial positions."""
    from commander.flight import DEFAULT_HOME
    from sim_stub import StubConfig

    home = mission.origin or DEFAULT_HOME
    spawn = [(float(x), float(y), 0.0) for x, y, _ in mission.initial_positions(seed)]
    return StubConfig(vehicles=mission.n, base_port=base_port, profile=mission.simulation.profile, home=home,
                      spawn=spawn)


def slots_world(mission: Mission) -> np.ndarray:
    """(n, 3) each vehicle's slot at t = 0 (a static formation's), world ENU."""
    return mission.reference_model.positions(0.0)


async def distributed_demo(mission: Mission, log_dir: Path, *, base_port: int = 14540,
                           zenoh_port: int = DEFAULT_PORT, kill: tuple[int, float] | None = None,
                           timeout: float = 600.0, seed: int | None = None,
                           exchange_faults: str | None = None, report: bool = True) -> dict[str, Any]:
    """Fly ``mission`` with one agent process per vehicle against the stub; returns the metrics
    (TruthRecord.metrics), the agents' exit codes and their agent.json numbers. ``report``:
    False starts the agents with ``--no-report`` (no figures of each vehicle after landing)."""
    from sim_stub import Stub

    if list(mission.ids) != list(range(1, mission.n + 1)):
        raise ValueError(f"demo: stub vehicles are numbered 1..{mission.n}; mission has {list(mission.ids)}")
    check_mission_name(mission.name)
    if exchange_faults is not None:  # (read here: a bad file is one error, not six agents' exits)
        check_vehicles(load_faults(exchange_faults), mission.ids, f"--exchange-faults {exchange_faults}")
    if kill is not None and kill[0] not in mission.ids:
        raise ValueError(f"--kill {kill[0]}: not a vehicle of the mission")
    log_dir.mkdir(parents=True, exist_ok=True)
    cfg = stub_config(mission, base_port, seed)
    lat, lon, alt = cfg.home
    rec, stop = TruthRecord(), asyncio.Event()
    procs: dict[int, asyncio.subprocess.Process] = {}
    t_kill: float | None = None
    formed_at: float | None = None  # monotonic s the swarm first formed (the kill's clock)
    started: dict[str, Any] = {}  # the ground station's start: each agent's acknowledgement
    station: asyncio.Task | None = None
    async with Stub(cfg) as stub:
        t0 = time.monotonic()
        watch = asyncio.create_task(_watch(stub, rec, t0, stop))
        trail = TruthTrail(stub.truth_poses)
        trailing = asyncio.create_task(trail.run(stop))
        try:
            for i, v in enumerate(mission.ids):
                out = open(log_dir / f"agent-{v}.out", "wb")  # noqa: SIM115 - closed with the process
                procs[v] = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "commander.cli", "-v", "agent", str(mission.source), "--id", str(v),
                    "--connect", f"udpin://127.0.0.1:{base_port + i}", "--origin", f"{lat},{lon},{alt}",
                    "--zenoh-port", str(zenoh_port), "--log-dir", str(log_dir / f"agent-{v}"), "--wait-start",
                    *([] if exchange_faults is None else ["--exchange-faults", str(exchange_faults)]),
                    *([] if report else ["--no-report"]),
                    stdout=out, stderr=out, start_new_session=True)
                out.close()
            print(f"swarm demo: {len(procs)} agents (pids {[p.pid for p in procs.values()]}) and the stub on "
                  f"UDP {base_port}..{base_port + mission.n - 1}; logs in {log_dir}", file=sys.stderr,
                  flush=True)
            waits = {v: asyncio.create_task(p.wait()) for v, p in procs.items()}
            _, peers = loopback_endpoints(0, mission.ids, zenoh_port)
            station = asyncio.create_task(ground_station(mission, peers, report=started, quiet_end=1.0,
                                                         progress=False, log_dir=log_dir / "station",
                                                         truth=trail.at, origin=cfg.home))
            deadline = t0 + timeout
            slots = slots_world(mission)
            while not all(w.done() for w in waits.values()) and time.monotonic() < deadline:
                await asyncio.sleep(0.2)
                if station.done() and not started:  # (it never heard them all: nothing will start)
                    log.error("the ground station did not start the agents: stopping them")
                    break
                if kill is not None and t_kill is None and rec.p:
                    if formed_at is None and float(np.linalg.norm(rec.p[-1] - slots, axis=-1).max()) < FORMED:
                        formed_at = time.monotonic()
                    elif formed_at is not None and time.monotonic() - formed_at >= kill[1]:
                        procs[kill[0]].send_signal(signal.SIGKILL)
                        t_kill = time.monotonic() - t0
                        print(f"swarm demo: agent {kill[0]} killed (SIGKILL) at {t_kill:.1f} s",
                              file=sys.stderr, flush=True)
            for v, p in procs.items():
                if p.returncode is None:
                    log.error("agent %d still running after %g s: terminating it", v, timeout)
                    p.send_signal(signal.SIGTERM)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.gather(*waits.values()), 30.0)
            for p in procs.values():
                if p.returncode is None:
                    p.kill()
        finally:
            if station is not None:  # (it ends 1 s after the last agent: its log and numbers complete)
                with contextlib.suppress(asyncio.TimeoutError, Exception):
                    await asyncio.wait_for(asyncio.shield(station), 5.0)
                station.cancel()
                await asyncio.gather(station, return_exceptions=True)
            for p in procs.values():
                if p.returncode is None:
                    with contextlib.suppress(ProcessLookupError):
                        p.kill()
            stop.set()
            await watch
            await trailing
    rec.save(log_dir / "truth.npz")
    killed = None if kill is None else mission.ids.index(kill[0])
    res = rec.metrics(slots_world(mission), mission.limits.d_min, killed, t_kill)
    res["t_kill"] = t_kill
    res["start_acks"] = started.get("start")
    res["epoch_acks"] = started.get("epoch_acks")
    res["station"] = {k: started.get(k) for k in ("acks", "log_ticks", "log_partial", "rejected")}
    res.update(log_metric(mission, log_dir / "station" / "flight.jsonl"))
    res["exit_codes"] = {v: p.returncode for v, p in procs.items()}
    res["agents"] = {v: _agent_numbers(log_dir / f"agent-{v}") for v in procs}
    (log_dir / "demo.json").write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")
    return res


async def central_demo(mission: Mission, log_dir: Path, *, base_port: int = 14540,
                       seed: int | None = None, report: bool = True) -> dict[str, Any]:
    """The same flight with one Net-MPC for the swarm (`swarm demo`'s commander), the same stub
    and the same ground-truth numbers: the distributed flight's yardstick."""
    from commander import flight
    from sim_stub import Stub

    cfg = stub_config(mission, base_port, seed)
    rec, stop = TruthRecord(), asyncio.Event()
    urls = [f"udpin://127.0.0.1:{base_port + i}" for i in range(mission.n)]
    async with Stub(cfg) as stub:
        watch = asyncio.create_task(_watch(stub, rec, time.monotonic(), stop))
        try:
            summary = await flight.fly(mission, urls, log_dir=log_dir, origin=cfg.home,
                                       truth=stub.truth_poses, progress=False, report=report)
        finally:
            stop.set()
            await watch
    rec.save(log_dir / "truth.npz")
    res = rec.metrics(slots_world(mission), mission.limits.d_min)
    res["state"] = summary.state
    res.update(log_metric(mission, log_dir / "flight.jsonl"))
    (log_dir / "demo.json").write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")
    return res


def is_static(mission: Mission) -> bool:
    """Whether every slot stays where it is at t = 0 over the whole mission (the hexagon)."""
    ref = mission.reference_model
    end = float(mission.simulation.duration or 60.0)
    p0 = ref.positions(0.0)
    return all(np.allclose(ref.positions(t), p0, atol=1e-9) for t in np.linspace(0.0, end, 25))


def log_metric(mission: Mission, path: Path) -> dict[str, Any]:
    """The number `swarm report` gives for ``mission`` from the controller log at ``path``,
    against the stub's ground truth: the steady-state error for a static formation, the RMS
    after settling for a moving one (docs/missions.md, "Metrics"); with its name, the log's
    tick count and every truth metric."""
    from commander.flightlog import FlightLogError, read_flight_log
    from commander.report import log_metrics

    name = "steady_state_error" if is_static(mission) else "rms_after_settling"
    try:
        m = log_metrics(read_flight_log(path), "truth")
    except (FlightLogError, OSError) as exc:
        return {"metric": name, "metric_value": None, "report": None, "report_error": str(exc)}
    return {"metric": name, "metric_value": m.get(name), "report": m}


def _agent_numbers(root: Path) -> dict[str, Any] | None:
    """The last agent.json under an agent's log root (its run's folder)."""
    found = sorted(root.glob("*/agent.json"))
    if not found:
        return None
    try:
        return json.loads(found[-1].read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def print_result(res: dict[str, Any]) -> None:
    def f(v: Any, unit: str = "") -> str:
        return "-" if v is None else (f"{v:.3g}{unit}" if isinstance(v, float) else f"{v}{unit}")

    print(f"controller log (swarm report, ground truth): {res.get('metric')} "
          f"{f(res.get('metric_value'), ' m')}")
    print(f"distributed demo: formed at {f(res.get('t_formed'), ' s')}, "
          f"hold error {f(res.get('hold_error'), ' m')} "
          f"(ground truth), closest pair {f(res.get('min_separation'), ' m')}, "
          f"separation violations {res.get('separation_violations')}")
    if res.get("t_kill") is not None:
        print(f"  after the kill: the others' error {f(res.get('rest_error_after_kill'), ' m')}, the killed "
              f"vehicle's modes {res.get('killed_modes_after')}")
    for v, a in sorted(res.get("agents", {}).items()):
        if a and a.get("faults"):
            print(f"  agent {v}: exchange faults: {a['faults']}")
        if a:
            print(f"  agent {v}: {a['ticks']} ticks, "
                  f"plan latency median {f(a['latency_ms']['median'], ' ms')}, "
                  f"tick skew median {f(a['skew_ms']['median'], ' ms')}, local solve median "
                  f"{f(a['solve_ms']['median'], ' ms')}; exit {res['exit_codes'].get(v)}")
