"""The stub: N PX4-like vehicles in one asyncio event loop (async context manager)."""

from __future__ import annotations

import asyncio
import logging
import math
from typing import Any

import numpy as np
import pymap3d

from sim_stub.config import StubConfig
from sim_stub.faults import VehicleFaults, load_faults
from sim_stub.mavlink_io import MavlinkIO
from sim_stub.params import Params
from sim_stub.physics import Physics
from sim_stub.vehicle import Vehicle

log = logging.getLogger(__name__)
MAX_WAKE_HZ = 400.0  # wall-clock wake-ups of the physics task at most


class Stub:
    """N emulated vehicles. ``async with Stub(StubConfig(vehicles=3)) as stub: ...``

    Attributes: ``config``, ``vehicles`` (list of :class:`Vehicle`, index i = sysid i+1),
    ``physics`` (vectorised state), ``io`` (MAVLink endpoints), ``spawn`` (n,3) world ENU.
    The simulated clock ``sim_time()`` runs ``config.speed`` times faster than the wall clock;
    every PX4 timeout and every stream rate is in simulated time (as in PX4 SITL lockstep).
    """

    def __init__(self, config: StubConfig | None = None) -> None:
        cfg = config or StubConfig()
        if cfg.vehicles < 1:
            raise ValueError("vehicles must be >= 1")
        if not (cfg.speed > 0 and math.isfinite(cfg.speed)):
            raise ValueError("speed must be a positive number")
        self.config = cfg
        n = cfg.vehicles
        self.spawn = np.array(cfg.spawn_points(), dtype=float)
        yaw0 = np.array(cfg.spawn_yaw if cfg.spawn_yaw is not None else [0.0] * n, dtype=float)
        self.physics = Physics(self.spawn, yaw0, cfg.profile_obj(), cfg.seed)
        faults = load_faults(cfg.faults, n)
        self.vehicles = [
            Vehicle(self, i, self.spawn[i], float(yaw0[i]), faults[i], Params(cfg.params)) for i in range(n)
        ]
        self.io = MavlinkIO(self)
        self._t0: float | None = None
        self._t_phys = 0.0
        self._task: asyncio.Task | None = None
        self.ticks = 0
        self.tick_errors = 0

    # -------------------------------------------------------------- clock
    def sim_time(self) -> float:
        """Simulated seconds since start()."""
        if self._t0 is None:
            return 0.0
        return (
            (asyncio.get_running_loop().time() - self._t0) * self.config.speed
            if _loop_running()
            else self._t_phys
        )

    @property
    def physics_time(self) -> float:
        """Simulated seconds of the physics state (its last step): what telemetry is stamped
        with, as PX4 stamps an estimate with its sample's time, however late it is sent."""
        return self._t_phys

    async def sleep(self, sim_seconds: float) -> None:
        """Sleep for a span of simulated time."""
        await asyncio.sleep(sim_seconds / self.config.speed)

    # -------------------------------------------------------------- frames
    def enu_to_geo(self, enu: np.ndarray) -> np.ndarray:
        """(n,3) world ENU (m from home) -> (n,3) lat deg, lon deg, alt AMSL m."""
        lat0, lon0, h0 = self.config.home
        lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], lat0, lon0, h0)
        return np.stack([lat, lon, h], axis=1)

    def geo_to_enu(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        lat0, lon0, h0 = self.config.home
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, h0)
        return float(e), float(n), float(u)

    def home_enu_z(self) -> np.ndarray:
        return np.array([v.home_enu[2] for v in self.vehicles])

    # -------------------------------------------------------------- API
    def vehicle(self, sysid: int) -> Vehicle:
        return self.vehicles[sysid - 1]

    def truth_poses(self) -> np.ndarray:
        """(n,8) ground-truth unit DQs, world ENU anchored at the configured home."""
        return self.physics.truth()

    def inject(self, sysid: int, **faults: Any) -> VehicleFaults:
        """Change a vehicle's faults at run time, YAML keys (see faults.py); times are sim s."""
        f = self.vehicle(sysid).faults
        f.update(f"inject(vehicle {sysid})", **faults)
        if "battery" in faults:
            self.vehicle(sysid).battery = f.battery
        return f

    def ports(self) -> list[int]:
        """Local (bound) API-link port of every vehicle."""
        return [links[0].local_port for links in self.io.links]

    # -------------------------------------------------------------- life cycle
    async def start(self) -> Stub:
        await self.io.open()
        self._t0 = asyncio.get_running_loop().time()
        self._t_phys = 0.0
        self.io.pump()
        self._task = asyncio.create_task(self._run(), name="sim_stub")
        log.info(
            "stub: %d vehicles, API links -> %s:%d.., speed %.1f, profile %s",
            len(self.vehicles),
            self.config.host,
            self.config.base_port,
            self.config.speed,
            self.physics.profile.name,
        )
        return self

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        self.io.close()

    async def __aenter__(self) -> Stub:
        return await self.start()

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    async def run_forever(self) -> None:
        async with self:
            await asyncio.Event().wait()

    def _advance(self, t_target: float) -> None:
        """Physics substeps of at most 1/physics_rate up to t_target, then due telemetry."""
        span = t_target - self._t_phys
        if span <= 0:
            return
        nsub = max(1, math.ceil(span * self.config.physics_rate - 1e-9))
        nsub = min(nsub, 200)  # after a long stall, do not try to catch up forever
        dt = span / nsub
        for k in range(nsub):
            t = self._t_phys + (k + 1) * dt
            for v in self.vehicles:
                v.tick(t, dt)
            self.physics.step(dt)
        self._t_phys = t_target
        self.ticks += 1
        self.io.pump()

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        period = max(1.0 / (self.config.physics_rate * self.config.speed), 1.0 / MAX_WAKE_HZ)
        next_wake = loop.time()
        while True:
            next_wake += period
            delay = next_wake - loop.time()
            if delay < -0.5:
                next_wake = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))
            try:
                self._advance(self.sim_time())
            except Exception:  # noqa: BLE001 - keep flying; count and log
                self.tick_errors += 1
                log.exception("stub tick failed")


def _loop_running() -> bool:
    try:
        asyncio.get_running_loop()
        return True
    except RuntimeError:
        return False
