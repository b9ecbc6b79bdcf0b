"""Closed-loop benchmark: the commander flying N stub vehicles over UDP MAVLink.

The stub runs in its own process (`swarm sim`), so the CPU time measured here is the
commander's alone: links (telemetry parsing, setpoint streams), the control tick and the
Net-MPC (its solver process included). Reported per run: telemetry-to-setpoint latency per
tick (age of the pose used plus the time until its setpoint left, median and p90 over ticks
of the per-tick median over vehicles), tick wall time, deadline misses, CPU per vehicle in
the mission phase, the share of ticks that ran only the QP's feedback phase (prepared), and
the closest any two vehicles came (as measured over MAVLink; d_min is 1 m).
"""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from commander import dq
from commander.flightlog import read_flight_log
from commander.mission import parse_mission


def circle_mission(n: int, seconds: float, spacing: float = 3.0, **controller: Any) -> Any:
    """n vehicles on a ring graph, slots on a circle `spacing` apart at 5 m, held `seconds`."""
    radius = max(2.0, n * spacing / (2 * math.pi))
    ang = 2 * math.pi * np.arange(n) / n
    slots = [[float(radius * math.cos(a)), float(radius * math.sin(a)), 0.0] for a in ang]
    half = radius + 40.0
    data = {
        "name": f"bench_circle_{n}",
        "vehicles": list(range(1, n + 1)),
        "graph": {"topology": "ring" if n >= 3 else "chain", "leader": "all"},
        "formation": {"type": "static", "slots": slots},
        "trajectory": {"type": "hover", "point": [0.0, 0.0, 5.0]},
        "controller": {"horizon": 15, "ts": 0.2, **controller},
        "limits": {"v_max": [3.0, 3.0, 2.0], "d_max": 50.0, "d_min": 1.0, "z_min": 0.0,
                   "geofence": {"min": [-half, -half, -1.0], "max": [half, half, 30.0]}},
        "flight": {"takeoff_altitude": 2.5, "phases": [{"name": "hold_circle", "duration": seconds}]},
        "failsafe": {"connect_timeout": 30.0, "max_deadline_misses": 10**6},
    }
    return parse_mission(data, f"<bench n={n}>")


async def _fly(n: int, seconds: float, base_port: int, log_dir: Path, **controller: Any) -> dict[str, Any]:
    from commander.flight import DEFAULT_HOME, fly

    mission = circle_mission(n, seconds, **controller)
    stub = subprocess.Popen([sys.executable, "-m", "commander.cli", "sim", "--vehicles", str(n),
                             "--base-port", str(base_port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    cpu: dict[str, float] = {}

    async def watch(runner: Any) -> None:
        while runner.state.value not in ("mission", "done", "aborted"):
            await asyncio.sleep(0.05)
        cpu["t0"], cpu["c0"] = time.monotonic(), time.process_time() + runner.control.worker_cpu_time()
        while runner.state.value == "mission":
            await asyncio.sleep(0.05)
        cpu["t1"], cpu["c1"] = time.monotonic(), time.process_time() + runner.control.worker_cpu_time()

    watchers: list[asyncio.Task] = []
    try:
        urls = [f"udpin://127.0.0.1:{base_port + i}" for i in range(n)]
        summary = await fly(mission, urls, log_dir=log_dir, origin=DEFAULT_HOME, progress=False,
                            on_runner=lambda r: watchers.append(asyncio.create_task(watch(r))))
    finally:
        stub.terminate()
        stub.wait(10)
    for w in watchers:
        await w
    flight = read_flight_log(summary.flight_log)
    lat = np.array([t.get("latency") or np.nan for t in flight.ticks], float)
    wall = np.array([t.get("solve_time") or np.nan for t in flight.ticks], float)
    busy = (cpu["c1"] - cpu["c0"]) / max(cpu["t1"] - cpu["t0"], 1e-9)
    prepared = [bool(t.get("prepared")) for t in flight.ticks]
    mpc = np.array([t.get("mpc_time") or np.nan for t in flight.ticks], float)
    closest = float("nan")  # closest pair over the mission, as the commander measured it
    for t in flight.ticks:
        truth = [v for v in t.get("truth") or t.get("measured") or () if v is not None]
        if len(truth) > 1:
            p = dq.translation(np.array(truth, float))
            d = np.linalg.norm(p[:, None] - p[None], axis=-1) + 1e9 * np.eye(len(p))
            closest = float(np.nanmin([closest, d.min()]))
    return {
        "n": n, "state": summary.state, "ticks": summary.ticks, "deadline_misses": summary.deadline_misses,
        "latency_median_ms": 1e3 * float(np.nanmedian(lat)),
        "latency_p90_ms": 1e3 * float(np.nanpercentile(lat, 90)),
        "tick_median_ms": 1e3 * float(np.nanmedian(wall)), "tick_max_ms": 1e3 * float(np.nanmax(wall)),
        "mpc_median_ms": 1e3 * float(np.nanmedian(mpc)),
        "cpu_percent": 100 * busy, "cpu_percent_per_vehicle": 100 * busy / n,
        "prepared_percent": 100 * float(np.mean(prepared)) if prepared else float("nan"),
        "closest_pair_m": closest,
    }


def bench_flight(n: int, seconds: float = 60.0, base_port: int = 24540, **controller: Any) -> dict[str, Any]:
    """One closed-loop run; returns the figures (see the module docstring)."""
    from commander.flight import FlightError

    with tempfile.TemporaryDirectory() as tmp:
        try:
            return asyncio.run(_fly(n, seconds, base_port, Path(tmp), **controller))
        except FlightError as exc:
            nan = float("nan")
            return {"n": n, "state": f"error: {exc}", "ticks": 0, "deadline_misses": 0,
                    "latency_median_ms": nan, "latency_p90_ms": nan, "tick_median_ms": nan,
                    "mpc_median_ms": nan, "tick_max_ms": nan, "cpu_percent": nan,
                    "cpu_percent_per_vehicle": nan, "prepared_percent": nan, "closest_pair_m": nan}


def table(rows: list[dict[str, Any]]) -> str:
    head = ("n", "state", "ticks", "misses", "latency med ms", "latency p90 ms", "tick med ms", "tick max ms",
            "MPC med ms", "CPU %", "CPU %/vehicle", "prepared %", "closest pair m")
    keys = ("n", "state", "ticks", "deadline_misses", "latency_median_ms", "latency_p90_ms", "tick_median_ms",
            "tick_max_ms", "mpc_median_ms", "cpu_percent", "cpu_percent_per_vehicle", "prepared_percent",
            "closest_pair_m")
    cells = [[f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in keys] for r in rows]
    w = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(head)]
    out = ["  ".join(h.ljust(x) for h, x in zip(head, w)), "  ".join("-" * x for x in w)]
    return "\n".join(out + ["  ".join(c.ljust(x) for c, x in zip(row, w)) for row in cells])
