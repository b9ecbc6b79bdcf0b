"""MAVLink links to vehicles: transport, vehicle state, commands, setpoint streaming.

Entry points::

    swarm = await links.connect_swarm(["udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541"])
    v = swarm.vehicles[0]          # .telemetry / .action / .offboard
    vehicle = await links.connect("udpin://0.0.0.0:14540", backend="mavsdk")

Both backends ("pymavlink", "mavsdk") expose the same interface; every pose is a unit DQ in the
swarm's one world ENU frame (origin given, or the first vehicle's home).
"""

from __future__ import annotations

import asyncio
import inspect
import logging
from collections.abc import Sequence
from typing import Any

from links import budget
from links.commands import CommandDenied, CommandError, CommandRejected, CommandTimeout
from links.frames import GeoPoint, SwarmFrame
from links.state import SwarmOrigin, VehicleState
from links.transport import LinkError, LinkStats, parse_address
from links.vehicle import MavlinkLink, MavlinkVehicle, VehicleTimeout

log = logging.getLogger(__name__)

BACKENDS = ("pymavlink", "mavsdk")

__all__ = [
    "BACKENDS",
    "CommandDenied",
    "CommandError",
    "CommandRejected",
    "CommandTimeout",
    "GeoPoint",
    "LinkError",
    "LinkStats",
    "MavlinkLink",
    "MavlinkVehicle",
    "Swarm",
    "SwarmFrame",
    "SwarmOrigin",
    "VehicleState",
    "VehicleTimeout",
    "connect",
    "connect_swarm",
]


def _as_geo(origin: GeoPoint | Sequence[float] | None) -> GeoPoint | None:
    if origin is None or isinstance(origin, GeoPoint):
        return origin
    lat, lon, alt = (float(c) for c in origin)
    return GeoPoint(lat, lon, alt)


class Swarm:
    """The connected vehicles (in the order asked for) and their shared world frame."""

    def __init__(self, vehicles: list[Any], origin: SwarmOrigin, closers: list[Any]) -> None:
        self.vehicles = vehicles
        self.origin = origin
        self._closers = closers

    @property
    def ids(self) -> list[int]:
        return [v.sysid for v in self.vehicles]

    def by_id(self, sysid: int) -> Any:
        for v in self.vehicles:
            if v.sysid == sysid:
                return v
        raise KeyError(f"no vehicle {sysid} in swarm {self.ids}")

    @property
    def frame(self) -> SwarmFrame | None:
        return self.origin.frame

    async def close(self) -> None:
        for c in self._closers:
            try:
                r = c.close()
                if inspect.isawaitable(r):
                    await r
            except Exception:
                log.exception("closing %s", c)

    async def __aenter__(self) -> Swarm:
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()


async def connect_swarm(
    urls: str | Sequence[str],
    *,
    sysids: Sequence[int] | None = None,
    count: int | None = None,
    backend: str = "pymavlink",
    origin: GeoPoint | Sequence[float] | None = None,
    timeout: float = 10.0,
    signing_key: bytes | None = None,
    setpoint_rate: float = 20.0,
    src_system: int = 255,
    tlog: str | None = None,
    ts: float | None = None,
    bandwidth: float | None = None,
    margin: float = budget.MARGIN,
    rtcm: float = 0.0,
    rtk: bool = False,
) -> Swarm:
    """Connect a swarm: one URL per vehicle, or one shared URL with ``sysids`` (or ``count``).

    The world origin is ``origin`` (lat, lon, alt AMSL) or else the first vehicle's home.
    ``tlog``: path of a .tlog recording every accepted incoming and every sent message
    (pymavlink backend; MAVSDK owns its sockets).
    ``ts`` (the tick): links with a capacity (serial, or ``bandwidth`` in B/s) get a stream plan
    (links/budget.py) that fits their vehicles at this tick, setpoints once a tick; a link it
    cannot fit is a LinkError before anything is opened. ``rtcm``: B/s of RTK corrections the
    plan must leave room for (links/rtcm.py); with it, or ``rtk`` (corrections relayed at a rate
    not given), the plan keeps GPS_RAW_INT on, for the RTK fix.
    Raises LinkError (bad URL / socket), VehicleTimeout naming the vehicle that did not show up.
    """
    if backend not in BACKENDS:
        raise LinkError(f"unknown link backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    url_list = [urls] if isinstance(urls, str) else list(urls)
    shared = len(url_list) == 1 and (sysids is not None and len(sysids) > 1 or (count or 1) > 1)
    plans: dict[str, budget.LinkPlan] = {}
    for u in url_list:
        addr = parse_address(u)  # fail early with a clear message
        if ts is not None and backend == "pymavlink":
            n = (len(sysids) if sysids is not None else count or 1) if shared else 1
            p = budget.plan(addr, n, ts, bandwidth, margin, rtcm, rtk)
            if not p.fits:
                raise LinkError(f"{addr}: link budget: {p.problem}")
            if p.capacity is not None:
                plans[u] = p
    swarm_origin = SwarmOrigin(_as_geo(origin))
    if backend == "mavsdk":
        if signing_key is not None:
            raise LinkError("MAVSDK has no MAVLink signing support; use --link pymavlink for signed links")
        from links.mavsdk_link import MavsdkVehicle

        vehicles = []
        try:
            for i, u in enumerate(url_list):
                v = await MavsdkVehicle.connect(
                    u,
                    swarm_origin,
                    sysid=None if sysids is None else sysids[i],
                    timeout=timeout,
                    first=(i == 0),
                    setpoint_rate=setpoint_rate,
                )
                vehicles.append(v)
            await asyncio.gather(*(v.wait_ready(timeout) for v in vehicles))
        except BaseException:
            for v in vehicles:
                await v.close()
            raise
        return Swarm(vehicles, swarm_origin, vehicles)

    links: list[MavlinkLink] = []
    writer = None
    if tlog is not None:
        from links.tlog import TlogWriter

        writer = TlogWriter(tlog)

    async def open_link(url: str) -> MavlinkLink:
        lk = await MavlinkLink.open(
            url, swarm_origin, src_system=src_system, signing_key=signing_key, setpoint_rate=setpoint_rate
        )
        if writer is not None:
            lk.endpoint.taps.append(lambda data, incoming: writer.write(data))
        p = plans.get(url)
        if p is not None:
            lk.plan, lk.setpoint_rate = p, p.setpoint_hz
            log.info("%s", "; ".join(p.lines()))
        links.append(lk)
        return lk

    try:
        vehicles = []
        if shared:
            link = await open_link(url_list[0])
            ids = list(sysids) if sysids is not None else await link.discover(count or 1, timeout)
            if sysids is not None:
                await link.discover(1, timeout)
            swarm_origin.first_sysid = ids[0]
            vehicles = [link.vehicle(s) for s in ids]
        else:
            for u in url_list:
                await open_link(u)
            found = await asyncio.gather(*(lk.discover(1, timeout) for lk in links))
            ids = [f[0] for f in found] if sysids is None else list(sysids)
            swarm_origin.first_sysid = ids[0]
            vehicles = [lk.vehicle(s) for lk, s in zip(links, ids)]
        await asyncio.gather(*(v.wait_ready(timeout) for v in vehicles))
    except BaseException:
        for lk in links:
            await lk.close()
        if writer is not None:
            writer.close()
        raise
    return Swarm(vehicles, swarm_origin, [*links, *([writer] if writer is not None else [])])


async def connect(
    url: str,
    *,
    backend: str = "pymavlink",
    sysid: int | None = None,
    origin: GeoPoint | Sequence[float] | None = None,
    swarm: SwarmOrigin | None = None,
    timeout: float = 10.0,
    signing_key: bytes | None = None,
    setpoint_rate: float = 20.0,
    wait_anchored: bool = True,
) -> Any:
    """Connect one vehicle (the world origin: ``origin``, ``swarm``'s, or this vehicle's home).

    The returned vehicle has ``.telemetry``, ``.action``, ``.offboard``, ``.sysid``, ``close()``.
    """
    if backend not in BACKENDS:
        raise LinkError(f"unknown link backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    so = swarm if swarm is not None else SwarmOrigin(_as_geo(origin))
    if backend == "mavsdk":
        from links.mavsdk_link import MavsdkVehicle

        v = await MavsdkVehicle.connect(url, so, sysid=sysid, timeout=timeout, setpoint_rate=setpoint_rate)
        try:
            await v.wait_ready(timeout, anchored=wait_anchored)
        except BaseException:
            await v.close()
            raise
        return v
    link = await MavlinkLink.open(url, so, signing_key=signing_key, setpoint_rate=setpoint_rate)
    try:
        sid = sysid if sysid is not None else (await link.discover(1, timeout))[0]
        v = link.vehicle(sid)
        v.owns_link = True
        await v.wait_ready(timeout, anchored=wait_anchored)
    except BaseException:
        await link.close()
        raise
    return v
