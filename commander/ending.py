"""How a flight ends for the vehicles: the swarm-wide hold, land or RTL, the safe stop after an
abort, the disarm before take-off, and the wait until everyone of ours is down.

Never a vehicle a pilot or PX4 has taken (VehicleTrack.ours); a swarm-wide land or RTL is
staggered so that the vehicles keep ``d_min`` apart (commander.staggered). The runner decides
which end and when; commander.interrupts uses the same commands to hand the swarm to PX4.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from typing import Any

from commander.mission import Mission
from commander.staggered import Event, land_staggered, rtl_layered
from commander.supervision import HANDBACK, VehicleTrack

log = logging.getLogger(__name__)


class Ending:
    """The end actions of one flight over the runner's vehicles; it remembers what decides
    whether a vehicle may be flying (the ARMs it accepted, whether NAV_TAKEOFF was sent)."""

    def __init__(self, mission: Mission, vehicles: dict[int, Any], tracks: dict[int, VehicleTrack],
                 event: Event, took_off: bool = False) -> None:
        self.ids = list(mission.ids)
        self.vehicles = vehicles
        self.tracks = tracks
        self.event = event
        self.attitude = mission.attitude is not None
        self.d_min = mission.limits.d_min or 1.0
        # NAV_TAKEOFF was sent (or the swarm was adopted in the air): from here an end action means flying
        self.took_off = took_off
        self.armed_at: dict[int, float] = {}  # when each accepted our ARM (monotonic s)

    def maybe_flying(self, sysid: int) -> bool:
        """Armed or in the air, or accepted our ARM with no HEARTBEAT since to say otherwise
        (PX4 sends one a second: an interrupt right after the ARM must not miss the vehicle)."""
        tel = self.vehicles[sysid].telemetry
        if tel.armed or tel.in_air:
            return True
        at = self.armed_at.get(sysid)
        return at is not None and time.monotonic() - tel.age("heartbeat") <= at

    def ours_flying(self) -> list[int]:
        """Vehicles the commander may command that may be flying and can hear it."""
        return [s for s in self.ids if self.tracks[s].ours and self.vehicles[s].telemetry.connected
                and self.maybe_flying(s)]

    async def end_all(self, action: str) -> None:
        """The swarm-wide end: hold at once (each stops where it is); land and RTL staggered so
        that the vehicles keep ``d_min`` apart (commander.staggered). Never a vehicle a pilot or
        PX4 has taken."""
        ids = self.ours_flying()
        if not ids:
            return
        for s in ids:  # every vehicle through a velocity hold first (attitude mode: no last attitude)
            self.vehicles[s].offboard.hold_velocity()
        if self.attitude:
            await asyncio.sleep(HANDBACK)
        vehicles = {s: self.vehicles[s] for s in ids}
        if action == "hold":
            await asyncio.gather(*(self.command(s, "hold") for s in ids))
        elif action == "land":
            await land_staggered(vehicles, self.d_min, self.command, self.event)
        else:
            await rtl_layered(vehicles, self.d_min, self.command, self.event)

    async def command(self, sysid: int, action: str) -> None:
        """``action`` (hold, land, rtl, disarm) to one vehicle; a refusal is logged, not raised."""
        v = self.vehicles[sysid]
        try:
            await {"hold": v.action.hold, "land": v.action.land, "rtl": v.action.rtl,
                   "disarm": v.action.disarm}[action]()
        except Exception as exc:
            self.event("failsafe", f"{action} refused: {exc}", sysid, logging.ERROR)
        v.offboard.hold_velocity()

    async def wait_landed(self) -> str:
        """Until every reachable vehicle of ours is down and disarmed; the patience grows with
        height (PX4 descends at MPC_LAND_SPEED, 0.7 m/s by default). Returns what the end's
        reason must add ("" when all are down)."""
        heights = [self.vehicles[s].telemetry.height_above_home for s in self.ids]
        timeout = 30.0 + max([0.0, *(h for h in heights if math.isfinite(h))]) / 0.5
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            flying = self.ours_flying()
            if not flying:
                self.event("landed", "all reachable vehicles landed and disarmed")
                return ""
            await asyncio.sleep(0.1)
        self.event("landed", f"vehicles {flying} still armed after {timeout:.0f} s", level=logging.ERROR)
        return f"; vehicles {flying} still armed after {timeout:.0f} s"

    async def safe_stop(self) -> str:
        """After an abort or an error: land whoever of ours flies (staggered), disarm whoever
        sits armed on the ground; never a vehicle a pilot has. Returns what the reason must add
        (wait_landed)."""
        try:
            # after NAV_TAKEOFF a vehicle still on the ground may be on its way up: it lands
            flying = [s for s in self.ours_flying() if self.took_off or self.vehicles[s].telemetry.in_air]
            grounded = [s for s in self.ours_flying() if s not in flying]
            await asyncio.gather(*(self.command(s, "disarm") for s in grounded))
            if flying:
                await land_staggered({s: self.vehicles[s] for s in flying}, self.d_min,
                                     self.command, self.event)
                return await self.wait_landed()
        except Exception:  # the last line of defence: say so, and send LAND to everyone of ours
            log.exception("safe stop failed: landing every vehicle at once")
            for s in self.ours_flying():
                with contextlib.suppress(Exception):
                    await self.vehicles[s].action.land()
        return ""

    async def disarm_all(self) -> None:
        """The flight ends before take-off: every vehicle of ours that was sent ARM (its HEARTBEAT
        may not say so yet) or shows armed is disarmed."""
        armed = [s for s in self.ids if self.tracks[s].ours and self.maybe_flying(s)]

        async def one(sysid: int) -> None:
            try:
                await self.vehicles[sysid].action.disarm()
            except Exception as exc:
                self.event("failsafe", f"disarm refused: {exc}", sysid, logging.ERROR)

        await asyncio.gather(*(one(s) for s in armed))
        if armed:
            await self._wait_disarmed(armed, 10.0)

    async def _wait_disarmed(self, ids: list[int], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not any(self.vehicles[s].telemetry.armed for s in ids):
                self.event("landed", "all vehicles disarmed on the ground")
                return
            await asyncio.sleep(0.1)
        self.event("landed", f"vehicles {[s for s in ids if self.vehicles[s].telemetry.armed]} still armed",
                   level=logging.ERROR)
