"""Stub configuration: vehicles, ports, clock speed, motion profiles and stream rates.

Defaults follow PX4 SITL's API link (DESIGN section 6) but the fast streams are halved
(ATTITUDE 50 Hz instead of ~100, ATTITUDE_QUATERNION / GLOBAL_POSITION_INT 25 instead of 50)
so that 50 vehicles in one process stay well under one core; LOCAL_POSITION_NED and ODOMETRY
(PX4 v1.14+: pose in LOCAL_NED, velocity in LOCAL_NED) at PX4's 30 Hz. SET_MESSAGE_INTERVAL changes
any of them per vehicle at run time.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from commander.identify import AxisModel

# Rates in Hz of *simulated* time, keyed by MAVLink message id.
HEARTBEAT, SYS_STATUS, GPS_RAW_INT, ATTITUDE, ATTITUDE_QUATERNION = 0, 1, 24, 30, 31
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN = 32, 33, 49
BATTERY_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, AUTOPILOT_VERSION = 147, 245, 242, 148
ODOMETRY = 331
SYSTEM_TIME, SCALED_PRESSURE, SERVO_OUTPUT_RAW, VFR_HUD = 2, 29, 36, 74
ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED, HIGHRES_IMU, TIMESYNC = 83, 85, 105, 111
ALTITUDE, VIBRATION = 141, 241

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

# What real PX4 v1.16 SIH streams on its API link, per PX4 second: one vehicle of
# px4-sih-v1.16/hexagon-flight/flight.tlog (`python -m sim_stub.fit_response`; ATTITUDE,
# ATTITUDE_QUATERNION, LOCAL_POSITION_NED and GLOBAL_POSITION_INT from the 1.1 s before the commander
# changed them). Left out: DISTANCE_SENSOR, POSITION_TARGET_GLOBAL_INT, ESTIMATOR_STATUS, PING,
# MISSION_CURRENT, OPEN_DRONE_ID_* (nothing the stub has a value for).
# What PX4 v1.16 SIH reports in ODOMETRY's covariances: its estimator's uncertainty, not a sample
# noise (medians over the six vehicles of px4-sih-v1.16/hexagon-flight; `python -m sim_stub.fit_response`)
PX4_REPORTED_VARIANCES = ((0.042, 0.042, 0.082, 4.1e-5, 4.1e-5, 1.3e-3), (0.0089, 0.0091, 0.0050))

PX4_STREAMS: dict[int, float] = {
    ATTITUDE: 100.0,
    ATTITUDE_QUATERNION: 50.0,
    GLOBAL_POSITION_INT: 50.0,
    HIGHRES_IMU: 50.0,
    LOCAL_POSITION_NED: 30.0,
    ODOMETRY: 30.0,
    VFR_HUD: 10.0,
    ALTITUDE: 10.0,
    TIMESYNC: 10.0,
    ATTITUDE_TARGET: 10.0,
    POSITION_TARGET_LOCAL_NED: 10.0,
    SERVO_OUTPUT_RAW: 10.0,
    GPS_RAW_INT: 8.0,
    SYS_STATUS: 5.0,
    EXTENDED_SYS_STATE: 5.0,
    HEARTBEAT: 1.0,
    SYSTEM_TIME: 1.0,
    SCALED_PRESSURE: 1.0,
    HOME_POSITION: 0.5,
    BATTERY_STATUS: 0.5,
    VIBRATION: 0.5,
}

# PX4's velocity answer to offboard velocity setpoints, fitted on the position-derived velocity of
# px4-sih-v1.16/step-responses: `python -m sim_stub.fit_response` prints these lines (docs/stub.md).
PX4_XY = AxisModel(gain=1.047, tau=0.503, slow_share=0.240, tau_slow=19.97, delay=0.114)
PX4_Z = AxisModel(gain=1.021, tau=0.166, slow_share=0.171, tau_slow=5.78, delay=0.081)
PX4_YAW = AxisModel(gain=0.964, tau=0.336, delay=0.121)
# PX4's ODOMETRY / LOCAL_POSITION_NED velocity, per NED axis, fitted on the same step responses
# (printed by the same command): its estimate lags the motion, more in y than in x. The px4
# profile reports the truth plus the difference of these and the flown answer (physics.Physics).
PX4_ODOM_X = AxisModel(gain=1.028, tau=0.362, slow_share=0.359, tau_slow=6.39, delay=0.156)
PX4_ODOM_Y = AxisModel(gain=0.945, tau=0.209, slow_share=0.447, tau_slow=3.17, delay=0.202)
PX4_ODOM_Z = AxisModel(gain=0.981, tau=0.182, delay=0.065)
# PX4 limits the tilt its velocity loop may ask for (MPC_TILTMAX_AIR, 45 deg by default): at most
# g tan(45 deg) of horizontal acceleration. The step responses never reach it; a scramble does.
PX4_TILT_ACC = 9.81 * math.tan(math.radians(45.0))

# A telemetry radio's link (swarm sim --serial) starts with what fits six vehicles on a 57600-baud
# SiK radio (about 330 B/s a vehicle), as PX4 fits its TELEM port's streams to MAV_x_RATE; the
# commander's link budget then asks for what it needs (links/budget.py).
RADIO_STREAMS: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 1.0,
    EXTENDED_SYS_STATE: 1.0,
    LOCAL_POSITION_NED: 2.0,
    ATTITUDE: 2.0,
    GLOBAL_POSITION_INT: 1.0,
    GPS_GLOBAL_ORIGIN: 0.2,
    HOME_POSITION: 0.2,
}

# The GCS link (to 14550) carries a lighter set, like PX4's "normal" mavlink mode.
GCS_STREAM_CAP_HZ = 10.0
GCS_STREAMS_LEFT_OUT = (ODOMETRY,)  # an onboard (API link) stream


@dataclass(frozen=True)
class Profile:
    """Motion model parameters. ``ideal``: commanded velocity is the velocity (the paper's
    pure kinematics). ``realistic``: first-order response, limits, tilt, wind, noise. ``px4``:
    what real PX4 v1.16 SIH did (docs/stub.md): its fitted velocity response, its take-off that
    stops roughly at the requested height, its vertical estimate drifting on the ground, its
    message set and rates. ``thrust``: a point mass with a thrust vector (sim_stub/thrust.py) that
    flies attitude setpoints as PX4 does and velocity setpoints through a PX4-like velocity loop."""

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
    # ODOMETRY's reported variances (pose x y z roll pitch yaw, velocity x y z) when they are not
    # the white noise above: PX4's are its estimator's uncertainty (None: the noise's variances)
    reported_variances: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    tilt: bool = False  # attitude telemetry tilts with acceleration
    # fitted response (xy, z, yaw rate) in place of tau / a_max / yaw_tau
    response: tuple[AxisModel, AxisModel, AxisModel] | None = None
    # with a response: how the *reported* velocity answers the command, per NED axis (x, y, z).
    # The telemetry reports the true velocity plus (this answer - the response's) to the same
    # command, an estimate lagging the motion; None: the true velocity (+ noise)
    reported_response: tuple[AxisModel, AxisModel, AxisModel] | None = None
    # NAV_TAKEOFF stops at this fraction of the requested height, drawn per vehicle from the seed
    takeoff_spread: tuple[float, float] | None = None
    # m, amplitude range (drawn per vehicle) of the vertical estimate's wander on the ground
    z_drift: tuple[float, float] = (0.0, 0.0)
    z_drift_period: float = 30.0  # s, the wander's slowest period
    streams: tuple[tuple[int, float], ...] | None = None  # default streams (else DEFAULT_STREAMS)
    # thrust-vector dynamics (sim_stub/thrust.py) in place of a velocity response: attitude
    # setpoints act one loop lower, velocity setpoints go through a PX4-like velocity controller
    thrust: bool = False
    att_tau: float = 0.1  # s, first-order attitude (up axis and heading) response
    drag: float = 0.3  # 1/s, linear drag on the air-relative velocity
    hover_thrust: float | None = None  # the thrust that really hovers (None: MPC_THR_HOVER's value)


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
    "px4": Profile(
        name="px4",
        v_max=12.0,
        # no white noise: PX4's position, velocity and attitude samples are smooth on every axis of
        # every recorded vehicle (lag-one autocorrelation of the velocity-integration residual
        # +0.92..+0.97, of velocity and attitude increments positive: `python -m sim_stub.fit_response`)
        reported_variances=PX4_REPORTED_VARIANCES,
        tilt=True,
        response=(dataclasses.replace(PX4_XY, acc_max=PX4_TILT_ACC), PX4_Z, PX4_YAW),
        # its ODOMETRY velocity answers as PX4's did, its motion (and position) as above
        reported_response=(dataclasses.replace(PX4_ODOM_X, acc_max=PX4_TILT_ACC),
                           dataclasses.replace(PX4_ODOM_Y, acc_max=PX4_TILT_ACC), PX4_ODOM_Z),
        takeoff_spread=(1.8 / 2.5, 3.0 / 2.5),  # takeoff-abort: 1.8-3.0 m for 2.5 m
        z_drift=(0.4, 0.6),  # takeoff-abort: "GPS Vertical Pos Drift too high"
        streams=tuple(PX4_STREAMS.items()),
    ),
    "thrust": Profile(
        name="thrust",
        v_max=12.0,
        pos_noise=0.01,
        vel_noise=0.02,
        att_noise=0.002,
        tilt=True,
        thrust=True,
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
    streams: dict[int, float] | None = None  # None: the profile's (DEFAULT_STREAMS, or PX4_STREAMS)
    params: dict[str, float] = field(default_factory=dict)  # PX4 parameter overrides
    boot_time: float = 2.0  # s simulated before pre-arm checks pass (PX4 SITL: ~5 s)
    offboard_warmup: float = 1.0  # s of >2 Hz setpoint stream before OFFBOARD is accepted
    battery_capacity_s: float = 1200.0  # s of hover flight from 100 % to 0 %
    seed: int | None = 0
    peer_timeout: float = 10.0  # wall s: forget a replying peer that went quiet
    signing_key: bytes | None = None  # MAVLink 2 signing: sign everything, take only signed frames
    # every vehicle on one byte stream instead of a UDP port each (sim_stub/stream_link.py):
    serial: str | None = None  # path of a pseudo-terminal paced as a telemetry radio
    baud: int = 57600  # its serial rate
    air_rate: float | None = None  # its air rate, bit/s (None: a SiK radio's for the baud rate)
    tcp: tuple[str, int] | None = None  # or a TCP server at (host, port), unpaced

    def __post_init__(self) -> None:
        if self.streams is None:
            try:
                own = self.profile_obj().streams
            except ValueError:
                own = None  # an unknown profile is reported by Stub(), where it is used
            self.streams = dict(own) if own is not None else dict(DEFAULT_STREAMS)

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
