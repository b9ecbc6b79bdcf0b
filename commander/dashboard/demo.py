"""A self-contained stand-in for the mission runner, so the page can be developed and tested alone.

`DemoControl` implements the `MissionControl` protocol with a few point-mass vehicles that fly to a
hexagon of slots, hold, land and return; it is not a simulator of PX4 (that is sim_stub's job).
Run ``python -m commander.dashboard.demo`` to look at the page without a stub or a runner.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import time
from typing import Any


class DemoControl:
    """Point-mass vehicles following slots; commands change modes like the real runner would."""

    def __init__(self, n: int = 6, radius: float = 8.0, altitude: float = 5.0, speed: float = 1.0,
                 rate: float = 20.0, groups: dict[str, list[int]] | None = None) -> None:
        self.ids = list(range(1, n + 1))
        self.groups = dict(groups or {})  # name -> vehicle ids, as a runner flying groups reports them
        self.radius, self.altitude, self.speed, self.rate = radius, altitude, speed, rate
        self.mission = f"demo-hexagon-{n}"
        self.phase = "idle"
        self.started = False
        self.done = False
        self.report: str | None = None
        self.commands: list[tuple[str, int | None]] = []
        self.refuse: dict[str, str] = {}  # command name -> reason, to exercise refusals
        self.t = 0.0
        self.t_start: float | None = None
        self.misses = 0
        self.edges = [[self.ids[i], self.ids[(i + 1) % n]] for i in range(n)] if n > 1 else []
        self.v: dict[int, dict[str, Any]] = {}
        for k, vid in enumerate(self.ids):
            self.v[vid] = {"id": vid, "pos": [2.0 * k - n + 1.0, -6.0, 0.0], "yaw": math.pi / 2,
                           "mode": "HOLD", "armed": False, "landed": "ON_GROUND", "battery": 1.0 - 0.02 * k,
                           "slot": None, "target": None, "state": "ok", "last_msg": time.monotonic()}
        self._task: asyncio.Task | None = None
        self.solve_time = 0.012

    # -- MissionControl -------------------------------------------------------------------------
    def status(self) -> dict:
        now = time.monotonic()
        vehicles = []
        errors = []
        for vid in self.ids:
            v = self.v[vid]
            slot = v["slot"]
            err = math.dist(v["pos"], slot) if slot is not None else None
            if err is not None:
                errors.append(err)
            age = now - v["last_msg"] if v["state"] in ("stale", "lost") else 0.05
            vehicles.append({"id": vid, "link_age": round(age, 2), "mode": v["mode"], "armed": v["armed"],
                             "landed": v["landed"], "battery": v["battery"],
                             "position": [round(c, 3) for c in v["pos"]], "yaw": v["yaw"],
                             "slot": None if slot is None else [round(c, 3) for c in slot],
                             "error": None if err is None else round(err, 3), "state": v["state"],
                             "disturbance": v.get("disturbance"), "spoofers": v.get("spoofers", []),
                             "gps_fix": v.get("gps_fix", 3), "gps_age": 0.1, "rtcm_age": v.get("rtcm_age")})
        formation = None
        if self.started and not self.done and errors:
            formation = sum(errors) / len(errors) * 0.6
        return {"mission": self.mission, "phase": self.phase,
                "elapsed": 0.0 if self.t_start is None else round(self.t - self.t_start, 2),
                "started": self.started, "done": self.done, "vehicles": vehicles, "edges": self.edges,
                "tick": {"t": round(self.t, 2), "solve_time": self.solve_time, "deadline": 0.05,
                         "formation_error": formation,
                         "tracking_error": (sum(errors) / len(errors)) if errors else None,
                         "deadline_misses": self.misses, "status": "ok"},
                "report": self.report, "groups": self.groups}

    async def command(self, name: str, vehicle: int | str | None = None) -> tuple[bool, str]:
        if name.endswith("_group"):
            return await self._group_command(name, vehicle)
        if name not in ("start", "hold_all", "land_all", "rtl_all", "land"):
            raise KeyError(name)
        if vehicle is not None and vehicle not in self.v:
            raise LookupError(vehicle)
        self.commands.append((name, vehicle))
        await asyncio.sleep(0.01)  # a real runner awaits MAVSDK here
        if name in self.refuse:
            return False, self.refuse[name]
        airborne = [v for v in self.v.values() if v["landed"] != "ON_GROUND"]
        if name == "start":
            if self.started:
                return False, "mission already started"
            self.started, self.phase, self.t_start = True, "takeoff", self.t
            for v in self.v.values():
                v.update(mode="OFFBOARD", armed=True, landed="IN_AIR")
            return True, f"mission started with {len(self.ids)} vehicles"
        if name == "land":
            v = self.v[vehicle]  # type: ignore[index]
            if v["landed"] == "ON_GROUND":
                return False, f"vehicle {vehicle} is on the ground"
            v.update(mode="LAND", slot=None, target=None)
            return True, f"vehicle {vehicle} landing"
        if not airborne:
            return False, "no vehicle in the air"
        mode = {"hold_all": "HOLD", "land_all": "LAND", "rtl_all": "RTL"}[name]
        for v in airborne:
            v.update(mode=mode, slot=None if mode != "HOLD" else list(v["pos"]), target=None)
        self.phase = {"HOLD": "hold", "LAND": "landing", "RTL": "return"}[mode]
        return True, f"{name}: {len(airborne)} vehicles"

    async def _group_command(self, name: str, group: Any) -> tuple[bool, str]:
        """hold/land/rtl/rejoin for one group (as the runner's: the other groups fly on)."""
        if name not in ("hold_group", "land_group", "rtl_group", "rejoin_group"):
            raise KeyError(name)
        if group not in self.groups:
            raise LookupError(f"unknown group {group!r} (groups: {', '.join(self.groups) or 'none'})")
        self.commands.append((name, group))
        await asyncio.sleep(0.01)
        if name in self.refuse:
            return False, self.refuse[name]
        ids = [i for i in self.groups[group] if self.v[i]["landed"] != "ON_GROUND"]
        if not ids:
            return False, f"no vehicle of group {group} is in the air"
        mode = {"hold_group": "HOLD", "land_group": "LAND", "rtl_group": "RTL",
                "rejoin_group": "OFFBOARD"}[name]
        for i in ids:
            self.v[i].update(mode=mode, slot=list(self.v[i]["pos"]) if mode == "HOLD" else None, target=None)
        verb = "back in the mission" if mode == "OFFBOARD" else mode.lower()
        return True, f"group {group}: vehicles {ids} {verb}"

    # -- simulation -----------------------------------------------------------------------------
    def _slot(self, k: int, t: float) -> list[float]:
        a = 2 * math.pi * k / len(self.ids) + 0.05 * t
        return [self.radius * math.cos(a), self.radius * math.sin(a), self.altitude]

    def step(self, dt: float) -> None:
        """Advance `dt` seconds of demo time."""
        self.t += dt
        spike = 0.03 if int(self.t * 5) % 37 == 0 else 0.0  # an occasional slow solve, as in real runs
        self.solve_time = 0.010 + 0.006 * (1 + math.sin(self.t * 1.7)) + spike
        if self.solve_time > 0.05:
            self.misses += 1
        for k, vid in enumerate(self.ids):
            v = self.v[vid]
            if v["state"] not in ("stale", "lost"):
                v["last_msg"] = time.monotonic()
            if not v["armed"]:
                continue
            v["battery"] = max(0.0, v["battery"] - 0.0004 * dt)
            if v["mode"] == "OFFBOARD" and self.phase in ("takeoff", "formation"):
                v["slot"] = self._slot(k, self.t)
                target = v["slot"]
            elif v["mode"] == "HOLD":
                target = v["slot"] or v["pos"]
            elif v["mode"] == "RTL":
                target = [2.0 * k - len(self.ids) + 1.0, -6.0, v["pos"][2]]
                if math.dist(target[:2], v["pos"][:2]) < 0.3:
                    v["mode"] = "LAND"
            else:  # LAND
                target = [v["pos"][0], v["pos"][1], 0.0]
            d = [tc - pc for tc, pc in zip(target, v["pos"])]
            dist = math.sqrt(sum(c * c for c in d))
            vmax = 1.0 if v["mode"] == "LAND" else 3.0
            if dist > 1e-6:
                s = min(vmax * dt, dist, 0.8 * dist * dt * 2)
                v["pos"] = [p + c / dist * s for p, c in zip(v["pos"], d)]
                if math.hypot(d[0], d[1]) > 0.2:
                    v["yaw"] = math.atan2(d[1], d[0])
            if v["mode"] == "LAND" and v["pos"][2] <= 0.02:
                v.update(pos=[v["pos"][0], v["pos"][1], 0.0], landed="ON_GROUND", armed=False, mode="HOLD")
        if self.phase == "takeoff" and all(
                self.v[i]["slot"] and math.dist(self.v[i]["pos"], self.v[i]["slot"]) < 1.0 for i in self.ids):
            self.phase = "formation"
        if self.started and all(v["landed"] == "ON_GROUND" for v in self.v.values()):
            self.phase, self.done = "done", True

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(1.0 / self.rate)
            self.step(self.speed / self.rate)

    def start_sim(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._run(), name="demo-control")

    async def stop_sim(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None


async def _main(args: argparse.Namespace) -> None:
    from commander.dashboard.server import start_dashboard

    control = DemoControl(n=args.vehicles, speed=args.speed)
    control.start_sim()
    dash = await start_dashboard(control, host=args.host, port=args.port)
    try:
        await asyncio.Event().wait()
    finally:
        await dash.stop()
        await control.stop_sim()


def main() -> None:
    parser = argparse.ArgumentParser(description="Serve the dashboard over a demo swarm (no stub needed).")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--vehicles", type=int, default=6)
    parser.add_argument("--speed", type=float, default=1.0)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_main(parser.parse_args()))


if __name__ == "__main__":
    main()
