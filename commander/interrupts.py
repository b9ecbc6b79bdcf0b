"""Ctrl-C and SIGTERM while a mission flies: what each one does, counted.

An operator who presses Ctrl-C wants the swarm down, not abandoned: a commander that quit on the
first one would leave every vehicle to PX4's offboard-loss hold, in the air with nobody flying
the mission. So (both signals count alike):

1. The first ends the flight as ``failsafe.interrupt`` says (land by default, staggered; hold:
   hold until the operator decides, then land). Before take-off nothing flies: every vehicle is
   disarmed on the ground.
2. The second is reported and the end goes on (a hold becomes a land). The commander stays until
   every vehicle is down and disarmed.
3. The third hands the swarm to PX4 and exits: LAND to every vehicle of ours in the air at once
   (PX4 lands each where it is, on its own: no commander needed from there), disarm to any that
   sits armed on the ground; the commander waits (at most HANDOVER_WAIT) until each shows
   AUTO.LAND or disarmed, then exits. Later presses are reported and ignored. SIGKILL is the only
   harder way out, and leaves each vehicle to PX4's offboard-loss hold (``swarm fly --adopt``
   takes them back).
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

from commander.ending import Ending

log = logging.getLogger(__name__)

INTERRUPTED = "interrupted by the operator"
HANDOVER_WAIT = 5.0  # s for every vehicle to show PX4's LAND (or disarmed) before the commander exits


class Interrupts:
    """The count of Ctrl-C / SIGTERM for one flight, and what each does to ``runner`` (a
    MissionRunner: its requests, its end actions, its flight task)."""

    def __init__(self, runner: Any) -> None:
        self.runner = runner
        self.count = 0
        self.handing_over = False  # the third came: the flight's task is cancelled, hand_over follows

    def press(self) -> None:
        r = self.runner
        self.count += 1
        action = r.fs.actions.get("interrupt", "land")
        if self.count == 1:
            r.request(action, INTERRUPTED)
            r._start.set()
            return
        if self.count == 2:
            r.request(action, INTERRUPTED)  # (logged: already under way; during a hold, a land)
            flying = r.ending.ours_flying()
            r.event("interrupt", f"second interrupt: the {r.state.value} goes on"
                    + (f" (vehicles {flying} in the air)" if flying else "")
                    + "; a third hands every vehicle to PX4's LAND and exits", level=logging.WARNING)
            return
        if self.handing_over:
            r.event("interrupt", "interrupt ignored: handing the vehicles to PX4's LAND",
                    level=logging.WARNING)
            return
        self.handing_over = True
        r.event("interrupt", "third interrupt: LAND to every vehicle in the air at once, then exit",
                level=logging.WARNING)
        if r._body is not None:
            r._body.cancel()


async def hand_over(ending: Ending) -> list[int]:
    """LAND to every vehicle of ours that may fly, disarm to the rest that are armed; returns the
    vehicles sent LAND once each shows AUTO.LAND or disarmed (or HANDOVER_WAIT has passed)."""
    ours = ending.ours_flying()
    flying = [s for s in ours if ending.took_off or ending.vehicles[s].telemetry.in_air]
    grounded = [s for s in ours if s not in flying]
    await asyncio.gather(*(ending.command(s, "land") for s in flying),
                         *(ending.command(s, "disarm") for s in grounded))

    def settled(sysid: int) -> bool:
        tel = ending.vehicles[sysid].telemetry
        return not tel.armed or (sysid in flying and tel.mode == "AUTO.LAND")

    deadline = time.monotonic() + HANDOVER_WAIT
    while not all(settled(s) for s in ours) and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    left = [s for s in ours if not settled(s)]
    if left:
        ending.event("interrupt", f"vehicles {left} showed neither AUTO.LAND nor disarmed within "
                     f"{HANDOVER_WAIT:g} s", level=logging.ERROR)
    return flying
