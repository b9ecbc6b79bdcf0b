"""A stub flight the test can reach into: the stub and the runner in this process, over real UDP.

``fly_stub(mission, log_dir, script)`` starts the stub at the mission's spawn points, flies the
mission with ``commander.flight.fly`` and runs ``script(stub, runner)`` beside it. A watcher
samples, every 20 ms, each stub vehicle's mode and the event loop's lag (how late a 20 ms sleep
woke), so tests can say what the vehicles went through.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from netutil import free_port_block

from commander import dq
from commander.flight import DEFAULT_HOME, fly
from commander.mission import Mission, parse_mission
from commander.runner import MissionRunner, Summary

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "tests" / "data" / "missions" / "quick_square4.yaml"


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
    **fly_kw: Any,
) -> tuple[Summary, Watch, Any]:
    """Fly ``mission`` against a stub in this process; returns (summary, watch, stub).
    ``hook(runner)`` runs as soon as the runner exists, before it starts."""
    from sim_stub import Stub, StubConfig

    base = free_port_block(mission.n)
    home = mission.origin or DEFAULT_HOME
    if spawn is None:
        spawn = [(float(x), float(y), 0.0) for x, y, _ in mission.initial_positions(None)]
    cfg = StubConfig(vehicles=mission.n, base_port=base, home=home, spawn=spawn, faults=faults,
                     profile=profile or mission.simulation.profile)
    urls = [f"udpin://127.0.0.1:{base + i}" for i in range(mission.n)]
    box: dict[str, MissionRunner] = {}
    watch, stop = Watch(), asyncio.Event()
    async with Stub(cfg) as stub:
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


async def until(pred: Callable[[], bool], timeout: float = 60.0, what: str = "condition") -> None:
    """Poll ``pred`` every 20 ms; AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout} s")
        await asyncio.sleep(0.02)
