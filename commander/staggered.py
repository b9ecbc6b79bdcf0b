"""Swarm-wide land and RTL that keep the vehicles apart.

PX4 lands a vehicle straight down and returns it at one altitude (RTL_RETURN_ALT, or its own if
higher): sent to a whole swarm at once, two vehicles whose columns overlap land onto each other,
and return legs that cross meet head-on. So:

- ``land_staggered``: a vehicle lands once no vehicle still in the air is below it within
  ``d_min`` horizontally; the rest hold where they are until then.
- ``rtl_layered``: the vehicles in OFFBOARD first climb, in place, to altitude layers ``2 d_min``
  apart above every vehicle's return altitude (PX4 then returns each at its own layer), the
  lowest layer first; the next one is sent home once the previous one is over its home (it only
  descends from there, through layers already empty). Without the return altitudes (the
  parameter cannot be read) they go one after another, each once the previous has landed.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

Command = Callable[[int, str], Awaitable[None]]  # (sysid, "land" | "rtl" | "hold")
Event = Callable[..., None]  # MissionRunner.event(name, detail, vehicle=None, level=INFO)

_POLL = 0.2  # s
_TIMEOUT = 120.0  # s for one stage (a climb, a vehicle's way home) before going on regardless


def blocked(p: dict[int, np.ndarray], sysid: int, airborne: set[int], d_min: float) -> bool:
    """Whether another airborne vehicle is below ``sysid`` within ``d_min`` horizontally."""
    me = p.get(sysid)
    if me is None:
        return False
    for other in airborne - {sysid}:
        q = p.get(other)
        if q is not None and q[2] < me[2] and math.hypot(*(q[:2] - me[:2])) < d_min:
            return True
    return False


def layers(z_now: dict[int, float], floor: float, spacing: float) -> dict[int, float]:
    """World altitude of each vehicle's return layer: the lowest vehicle the lowest layer, all
    above ``floor`` and ``spacing`` apart (climbing in place, nobody passes anybody)."""
    order = sorted(z_now, key=lambda s: z_now[s])
    base = max(floor, *z_now.values())
    return {s: base + (k + 1) * spacing for k, s in enumerate(order)}


def _positions(vehicles: dict[int, Any]) -> dict[int, np.ndarray]:
    out = {}
    for s, v in vehicles.items():
        p = v.telemetry.position_enu
        if p is not None:
            out[s] = np.asarray(p, float)
    return out


async def land_staggered(vehicles: dict[int, Any], d_min: float, command: Command, event: Event) -> None:
    """LAND each vehicle as soon as nothing airborne is below it (see the module's docstring)."""
    waiting = set(vehicles)
    said: set[int] = set()
    deadline = time.monotonic() + _TIMEOUT
    while waiting:
        airborne = {s for s, v in vehicles.items() if v.telemetry.in_air}
        p = _positions(vehicles)
        go = [s for s in waiting if time.monotonic() > deadline or not blocked(p, s, airborne, d_min)]
        for s in sorted(waiting - set(go) - said):
            event("end", "waiting to land: a vehicle below is still in the air", s)
            said.add(s)
        await asyncio.gather(*(command(s, "land") for s in go))
        waiting -= set(go)
        if waiting:
            await asyncio.sleep(_POLL)


async def _return_altitudes(vehicles: dict[int, Any]) -> dict[int, float] | None:
    """World altitude each vehicle would return at (home + RTL_RETURN_ALT), None if unknown."""
    out = {}
    for s, v in vehicles.items():
        try:
            rtl_alt = await v.action.get_param("RTL_RETURN_ALT")
        except Exception as exc:
            log.warning("vehicle %d: RTL_RETURN_ALT unreadable (%s)", s, exc)
            return None
        p, h = v.telemetry.position_enu, v.telemetry.height_above_home
        if p is None or not math.isfinite(h):
            return None
        out[s] = float(p[2]) - h + rtl_alt
    return out


def _home_xy(v: Any) -> np.ndarray | None:
    st = v.state if hasattr(v, "state") else None
    if st is None or st.anchor is None or st.home_local_ned is None:
        return None
    return np.asarray(st.anchor.position_to_world(st.home_local_ned), float)[:2]


async def rtl_layered(vehicles: dict[int, Any], d_min: float, command: Command, event: Event) -> None:
    """RTL by altitude layers (see the module's docstring)."""
    offboard = {s: v for s, v in vehicles.items() if v.telemetry.mode == "OFFBOARD"}
    others = [s for s in vehicles if s not in offboard]
    await asyncio.gather(*(command(s, "rtl") for s in others))  # not ours to move first
    if not offboard:
        return
    ret = await _return_altitudes(offboard)
    p = _positions(offboard)
    if ret is None or len(p) < len(offboard):
        event("end", "return altitudes unknown: RTL one vehicle after another", level=logging.WARNING)
        for s in sorted(offboard, key=lambda s: -p.get(s, np.zeros(3))[2]):
            await command(s, "rtl")
            await _until(lambda s=s: not offboard[s].telemetry.armed, _TIMEOUT)
        return
    target = layers({s: float(q[2]) for s, q in p.items()}, max(ret.values()), max(2.0 * d_min, 2.0))
    event("end", "RTL by layers: " + ", ".join(f"{s} at {z:.1f} m" for s, z in target.items()))
    holding = dict(target)
    streamer = asyncio.create_task(_hold_layers(offboard, p, holding))
    try:
        def at_layers() -> bool:
            now = _positions(offboard)
            return all(abs(now[s][2] - z) < 0.3 for s, z in target.items() if s in now)

        await _until(at_layers, _TIMEOUT)
        for s in sorted(target, key=target.get):
            holding.pop(s, None)
            await command(s, "rtl")
            home = _home_xy(offboard[s])

            def over_home(s: int = s, home: np.ndarray | None = home) -> bool:
                tel = offboard[s].telemetry
                q = tel.position_enu
                if not tel.armed or q is None:
                    return True
                there = home is not None and float(np.hypot(*(q[:2] - home))) < 1.0
                return there and q[2] < target[s] - d_min

            await _until(over_home, _TIMEOUT)
    finally:
        streamer.cancel()


async def _hold_layers(vehicles: dict[int, Any], start: dict[int, np.ndarray],
                       holding: dict[int, float]) -> None:
    """Position setpoints: each vehicle still in ``holding`` over where it started, at its layer."""
    while True:
        for s, z in list(holding.items()):
            v = vehicles[s]
            v.offboard.set_position_enu((start[s][0], start[s][1], z), v.telemetry.yaw
                                        if math.isfinite(v.telemetry.yaw) else 0.0, ttl=1.0)
        await asyncio.sleep(_POLL)


async def _until(pred: Callable[[], bool], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not pred() and time.monotonic() < deadline:
        await asyncio.sleep(_POLL)
