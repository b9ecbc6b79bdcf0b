"""A vehicle agent's state beacon: while its Net-MPC does not tick (warm-up, take-off, entering
OFFBOARD, landing), the agent still tells the others where its vehicle is.

Without it a vehicle climbing in PX4's take-off while the others already fly the mission would
be known to them only by its last plan from the ground, and they could fly through it. The
beacon is a hold plan (its measured state, errors and position held over the horizon, ``solved``
clear) on the vehicle's own key, published by the agent's main process from its telemetry every
Ts when no tick came for 1.5 Ts: the neighbours take it as DistributedBackend takes a vehicle
without a plan (held where it is), and keep out of it. Its tick index is the same wall-clock
count as the plans', so a receiver's freshest-first store never mixes the two.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Any

import numpy as np

from commander import dq
from commander.dispatch import aligned_due

from .exchange import Plan, encode, plan_key, tick_index, zenoh_config

log = logging.getLogger(__name__)


class Beacon:
    """Publishes vehicle ``me``'s hold plans for ``runner`` (a MissionRunner of its one-vehicle
    view) on ``mission``'s key; its own Zenoh session (the agent's main process's: also its
    command listener's), on ``listen``/``connect`` or the ``zenoh_file``'s peers."""

    def __init__(self, mission: str, me: int, listen: list[str], connect: list[str],
                 zenoh_file: str | None) -> None:
        import zenoh

        cfg = zenoh_config(listen, connect, zenoh_file)
        if zenoh_file is not None:  # (the file's endpoints are the solver process's to listen on)
            cfg.insert_json5("listen/endpoints", json.dumps([]))
        self.me = me
        self._session = zenoh.open(cfg)
        self.session = self._session  # (the agent's command listener shares it)
        self._pub = self._session.declare_publisher(plan_key(mission, me), express=True,
                                                    congestion_control=zenoh.CongestionControl.DROP)
        self.sent = 0

    async def run(self, runner: Any) -> None:
        """Every Ts until cancelled: a hold plan when the runner has not ticked for 1.5 Ts."""
        ts, H = runner.ts, runner.mission.horizon
        seen, since = runner.ticks, time.monotonic()
        due = aligned_due(time.monotonic(), ts)
        while True:
            await asyncio.sleep(max(due - time.monotonic(), 0.0))
            due = aligned_due(due + 0.5 * ts, ts)
            now = time.monotonic()
            if runner.ticks != seen:
                seen, since = runner.ticks, now
                continue
            if now - since < 1.5 * ts:
                continue
            try:
                self._send(runner, ts, H)
            except Exception as exc:  # (never the flight's business)
                log.warning("vehicle %d: beacon not sent: %s", self.me, exc)

    def _send(self, runner: Any, ts: float, H: int) -> None:
        snap = runner.dispatch.snapshots()
        pose = snap.pose[0] if len(snap.pose) else None
        if pose is None or not np.all(np.isfinite(pose)):
            return
        t = 0.0 if runner.dispatch.mission_t0 is None else time.monotonic() - runner.dispatch.mission_t0
        x_ref, _ = runner.mission.reference(t, H, ts)
        x0 = dq.canonicalize(dq.level(pose[None]), x_ref[:, 0])[0]
        e0, here = dq.error(x0, x_ref[0, 0]), dq.translation(x0)
        wall = time.time()
        W = H + 1
        plan = Plan(self.me, tick_index(wall, ts), wall, wall, x0, np.tile(e0, (W, 1)), np.tile(here, (W, 1)),
                    solved=False)
        self._pub.put(encode(plan))
        self.sent += 1

    def close(self) -> None:
        try:
            self._pub.undeclare()
        finally:
            self._session.close()
