"""Stub configuration: vehicles, ports, clock speed, motion profiles and stream rates.

Defaults follow PX4 SITL's API link (DESIGN section 6) but the fast streams are halved
(ATTITUDE 50 Hz instead of ~100, ATTITUDE_QUATERNION / GLOBAL_POSITION_INT 25 instead of 50)
so that 50 vehicles in one process stay well under one core; LOCAL_POSITION_NED and ODOMETRY
(PX4 v1.14+: pose in LOCAL_NED, velocity in LOCAL_NED) at PX4's 30 Hz. SET_MESSAGE_INTERVAL changes
any of them per vehicle at run time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# Rates in Hz of *simulated* time, keyed by MAVLink message id.
HEARTBEAT, SYS_STATUS, GPS_RAW_INT, ATTITUDE, ATTITUDE_QUATERNION = 0, 1, 24, 30, 31
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN = 32, 33, 49
BATTERY_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, AUTOPILOT_VERSION = 147, 245, 242, 148
ODOMETRY = 331

DEFAULT_STREAMS: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 5.0,
    EXTENDED_SYS_STATE: 5.0,
    ATTITUDE: 50.0,
    ATTITUDE_QUATERNION: 25.0,
    LOCAL_POSITION_NED: 30.0,
    ODOMETRY: 30.0,
    GLOBAL_POSITION_INT: 25.0,
    GPS_RAW_INT: 5.0,
    HOME_POSITION: 0.5,
    BATTERY_STATUS: 1.0,
    GPS_GLOBAL_ORIGIN: 0.2,
}

# The GCS link (to 14550) carries a lighter set, like PX4's "normal" mavlink mode.
GCS_STREAM_CAP_HZ = 10.0
GCS_STREAMS_LEFT_OUT = (ODOMETRY,)  # an onboard (API link) stream


@dataclass(frozen=True)
class Profile:
    """Motion model parameters. ``ideal``: commanded velocity is the velocity (the paper's
    pure kinematics). ``realistic``: first-order response, limits, tilt, wind, noise."""

    name: str = "ideal"
    tau: float = 0.0  # s, first-order velocity time constant (0 = instantaneous)
    a_max: float = float("inf")  # m/s^2, horizontal and vertical acceleration limit
    v_max: float = float("inf")  # m/s, absolute speed limit on top of MPC_* params
    yaw_tau: float = 0.0  # s, yaw-rate response
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s world ENU mean wind drift
    wind_gust: float = 0.0  # m/s, std-dev of the random-walk gust
    pos_noise: float = 0.0  # m, std-dev of position telemetry noise
    vel_noise: float = 0.0  # m/s
    att_noise: float = 0.0  # rad
    tilt: bool = False  # attitude telemetry tilts with acceleration


PROFILES: dict[str, Profile] = {
    "ideal": Profile(),
    "realistic": Profile(
        name="realistic",
        tau=0.35,
        a_max=4.0,
        v_max=12.0,
        yaw_tau=0.15,
        wind=(0.3, 0.1, 0.0),
        wind_gust=0.15,
        pos_noise=0.02,
        vel_noise=0.03,
        att_noise=0.002,
        tilt=True,
    ),
}


@dataclass
class StubConfig:
    """Everything one stub process needs; same fields as the ``swarm sim`` options."""

    vehicles: int = 1
    base_port: int = 14540  # vehicle i sends its API link to host:base_port+i
    gcs_port: int | None = None  # if set, every vehicle also streams to host:gcs_port
    speed: float = 1.0  # simulated seconds per wall second
    profile: str | Profile = "ideal"
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)  # lat, lon, alt AMSL
    spawn: list[tuple[float, float, float]] | None = None  # world ENU per vehicle, m from home
    spawn_yaw: list[float] | None = None  # ENU yaw per vehicle, rad (default 0 = east)
    spacing: float = 3.0  # default spawn grid pitch, m
    faults: Any = None  # FaultPlan, dict, or YAML path (see faults.py)
    host: str = "127.0.0.1"
    local_port_offset: int = 40  # vehicle binds base_port+offset+i (PX4: 14580+i)
    local_ports: list[int] | None = None  # explicit local ports (0 = ephemeral) per vehicle
    api_ports: list[int] | None = None  # explicit destination port per vehicle (tests: free ports)
    gcs_local_port_base: int | None = None  # default: gcs_port + 4020 + i (PX4: 18570+i)
    physics_rate: float = 100.0  # Hz of simulated time, minimum
    streams: dict[int, float] = field(default_factory=lambda: dict(DEFAULT_STREAMS))
    params: dict[str, float] = field(default_factory=dict)  # PX4 parameter overrides
    boot_time: float = 2.0  # s simulated before pre-arm checks pass (PX4 SITL: ~5 s)
    offboard_warmup: float = 1.0  # s of >2 Hz setpoint stream before OFFBOARD is accepted
    battery_capacity_s: float = 1200.0  # s of hover flight from 100 % to 0 %
    seed: int | None = 0
    peer_timeout: float = 10.0  # wall s: forget a replying peer that went quiet

    def profile_obj(self) -> Profile:
        if isinstance(self.profile, Profile):
            return self.profile
        try:
            return PROFILES[self.profile]
        except KeyError:
            raise ValueError(f"unknown profile {self.profile!r}; choose {sorted(PROFILES)}") from None

    def spawn_points(self) -> list[tuple[float, float, float]]:
        """World ENU spawn point per vehicle: the given list, or a grid ``spacing`` apart."""
        if self.spawn is not None:
            if len(self.spawn) != self.vehicles:
                raise ValueError(f"spawn has {len(self.spawn)} points for {self.vehicles} vehicles")
            return [tuple(float(c) for c in p) for p in self.spawn]  # type: ignore[misc]
        cols = max(1, int(-(-(self.vehicles**0.5) // 1)))
        return [((i % cols) * self.spacing, (i // cols) * self.spacing, 0.0) for i in range(self.vehicles)]
