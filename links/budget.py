"""A link's byte budget: what it can carry, and which telemetry and setpoint rates fit in it.

A telemetry radio is the field's bottleneck. The model (the stub paces its pseudo-terminal by
the same numbers, sim_stub/stream_link.py):

- the serial line is 8N1: 10 bits a byte, ``baud / 10`` bytes/s in each direction;
- a SiK radio carries both directions over one half-duplex air link (TDM). Its default air rate
  is 64 kbit/s for a 57600-baud serial side; the air link's own framing (preamble, sync word,
  header and CRC per packet of at most 252 bytes, TDM guard time and turnarounds) is assumed to
  take 15 % of it, so a 57600-baud radio carries 64000 / 8 * 0.85 = 6800 bytes/s of MAVLink in
  both directions together (the air rate scales with the baud rate: AIR_PER_BAUD);
- ``link.bandwidth`` (bytes/s, both directions together) replaces the air rate: a mesh radio, a
  UART straight to a flight controller (give it as about ``2 * baud / 10``), a slow TCP tunnel.

The plan asks each vehicle for what the commander reads, at the least the tick needs, and no
more: the pose as LOCAL_POSITION_NED + ATTITUDE (80 bytes, against 244 for ODOMETRY, which
repeats them with two 21-float covariances) at 1/Ts (more when there is room), HEARTBEAT,
SYS_STATUS and EXTENDED_SYS_STATE at 1 Hz (a vehicle is lost after 3 s without them),
GLOBAL_POSITION_INT at 0.5 Hz (anchoring), GPS_RAW_INT at 0.5 Hz when RTK corrections are
relayed (its fix type says RTK fixed or float: the dashboard shows it); everything else off
but PX4's MISSION_CURRENT (1 Hz, which no request stops: UNASKED, counted),
the vehicle's own TIMESYNC requests too. The pose ages' clock map (links/timesync.py) takes one
TIMESYNC request a second per link, answered by each vehicle (TIMESYNC_HZ; 5 requests per
vehicle on an unbudgeted link). Setpoints go
once a tick (the streamer only fills gaps, links/streamer.py). All of it must fit in each direction and in the
air with MARGIN spare (commands, acknowledgements, retries, parameter reads take the rest).
Frame sizes are MAVLink 2's largest (every extension, nothing trimmed), so the plan holds
whatever the values are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from links.transport import Address

AIR_PER_BAUD = 64000 / 57600  # SiK: default AIR_SPEED 64 (kbit/s) for SERIAL_SPEED 57
AIR_EFFICIENCY = 0.85  # share of the air rate left for payload (packet framing, TDM guard)
MARGIN = 0.2  # share of each capacity left unplanned
POSE_MAX_HZ = 30.0  # PX4's own estimator output rate on its API link
PX4_MIN_SETPOINT_HZ = 2.5  # PX4 leaves OFFBOARD below ~2 Hz of setpoints
TLOG_RECORD = 8  # bytes a .tlog adds to each frame (its microsecond timestamp)
# RTK corrections cost their rate times this on the air: GPS_RTCM_DATA adds 14 bytes of framing to
# each fragment of at most 180, and RTCM3 frames of 70 bytes or more are assumed (links/rtcm.py)
RTCM_OVERHEAD = 1.2
RTCM_MIN_FRAME = 70
GCS_HEARTBEAT_HZ = 1.0
TIMESYNC_HZ = 1.0  # our TIMESYNC requests a second per vehicle on a budgeted link (each answered)

M = mavlink
POSE = (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE)
FIXED: dict[int, float] = {  # msgid -> Hz, per vehicle
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.5,
}
SETPOINT = M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
# what PX4 sends whatever the plan: MISSION_CURRENT comes from its mission manager, not a stream,
# so SET_MESSAGE_INTERVAL cannot stop it (mavlink_mission.cpp, 1 Hz on every link)
UNASKED: dict[int, float] = {M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0}
# with RTK corrections: the GPS fix (RTK fixed / float) and its satellites, per vehicle
RTK_STATUS: dict[int, float] = {M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5}


def frame_bytes(msgid: int) -> int:
    """A MAVLink 2 frame's largest size: header 10, payload with extensions, CRC 2 (unsigned)."""
    return M.mavlink_map[msgid].unpacker.size + 12


def name(msgid: int) -> str:
    return M.mavlink_map[msgid].msgname


@dataclass(frozen=True)
class Capacity:
    """Bytes/s a link carries: each direction's, and both together's (the air)."""

    up: float
    down: float
    shared: float
    source: str  # how it was found (for the printout)


def capacity(address: Address, bandwidth: float | None = None) -> Capacity | None:
    """The link's capacity, or None where nothing bounds it (UDP, TCP without ``bandwidth``)."""
    if bandwidth is not None:
        bw = float(bandwidth)
        if address.mode == "serial":
            line = address.port / 10
            return Capacity(line, line, bw, f"{address.port} baud, link.bandwidth {bw:g} B/s")
        return Capacity(bw, bw, bw, f"link.bandwidth {bw:g} B/s")
    if address.mode != "serial":
        return None
    line = address.port / 10
    air = address.port * AIR_PER_BAUD / 8 * AIR_EFFICIENCY
    return Capacity(line, line, air, f"{address.port} baud: {line:.0f} B/s each way, SiK air {air:.0f} B/s")


@dataclass
class LinkPlan:
    """What one link's vehicles are asked to stream, and what that costs."""

    address: Address
    vehicles: int
    ts: float
    capacity: Capacity | None
    margin: float = MARGIN
    pose_hz: float = 0.0
    setpoint_hz: float = 0.0
    streams: dict[int, float] = field(default_factory=dict)  # msgid -> Hz, per vehicle (telemetry)
    down: float = 0.0  # B/s, all vehicles
    up: float = 0.0
    rtcm: float = 0.0  # B/s of RTCM3 corrections (sent once per link address: part of ``up``)
    problem: str | None = None

    @property
    def fits(self) -> bool:
        return self.problem is None

    @property
    def total(self) -> float:
        return self.down + self.up

    @property
    def tlog(self) -> float:
        """B/s the .tlog grows by (every frame both ways, and its timestamp)."""
        return self.total + TLOG_RECORD * self.records

    @property
    def records(self) -> float:
        """Frames a second both ways (each a .tlog record): the streams, the setpoints, the GCS
        heartbeat, the TIMESYNC request and its answers, and the corrections' GPS_RTCM_DATA (at
        most one per RTCM_MIN_FRAME bytes)."""
        per_vehicle = sum(self.streams.values()) + sum(UNASKED.values()) + self.setpoint_hz + TIMESYNC_HZ
        return (self.vehicles * per_vehicle + GCS_HEARTBEAT_HZ + TIMESYNC_HZ
                + self.rtcm / RTCM_MIN_FRAME)

    def lines(self) -> list[str]:
        """The budget as ``swarm check`` prints it."""
        c = self.capacity
        if c is None:
            return [f"link {self.address}: {self.vehicles} vehicles, no capacity bound (UDP/TCP without "
                    f"link.bandwidth): streams as the vehicles send them"]
        out = [f"link {self.address}: {self.vehicles} vehicles, {c.source}, margin {self.margin:.0%}"]
        if self.pose_hz:
            streams = ", ".join(f"{name(m)} {hz:g}" for m, hz in self.streams.items())
            rtk = (f"; RTCM {self.rtcm:g} B/s for the link ({self.rtcm * RTCM_OVERHEAD:.0f} on air)"
                   if self.rtcm else "")
            unasked = ", ".join(f"{name(m)} {hz:g}" for m, hz in UNASKED.items())
            out.append(f"  per vehicle: {streams} Hz (and PX4's {unasked} Hz); setpoints "
                       f"{self.setpoint_hz:g} Hz{rtk}")
        use = self.total / c.shared
        out.append(f"  down {self.down:.0f} B/s of {c.down:.0f}, up {self.up:.0f} of {c.up:.0f}, "
                   f"both {self.total:.0f} of {c.shared:.0f} ({use:.0%}); .tlog {self.tlog:.0f} B/s")
        return out


def _costs(n: int, setpoint_hz: float, shared_heartbeat: bool,
           fixed_streams: dict[int, float]) -> tuple[float, float, float]:
    """(fixed down, down per Hz of pose, up) in B/s for ``n`` vehicles."""
    sync = TIMESYNC_HZ * frame_bytes(M.MAVLINK_MSG_ID_TIMESYNC)  # one request up, every vehicle answers
    streams = {**fixed_streams, **UNASKED}
    fixed = n * (sum(hz * frame_bytes(m) for m, hz in streams.items()) + sync)
    per_hz = n * sum(frame_bytes(m) for m in POSE)
    beats = 1 if shared_heartbeat else n  # one GCS heartbeat and TIMESYNC request per link address
    heartbeat = frame_bytes(M.MAVLINK_MSG_ID_HEARTBEAT)
    up = n * setpoint_hz * frame_bytes(SETPOINT) + beats * (GCS_HEARTBEAT_HZ * heartbeat + sync)
    return fixed, per_hz, up


def plan(address: Address, vehicles: int, ts: float, bandwidth: float | None = None,
         margin: float = MARGIN, rtcm: float = 0.0, rtk: bool = False) -> LinkPlan:
    """The rates ``vehicles`` vehicles sharing ``address`` are asked for at tick ``ts``: the pose
    at 1/Ts or faster (up to POSE_MAX_HZ, as far as the link has room), or a problem saying why
    even 1/Ts does not fit. With corrections (``rtcm`` B/s, or ``rtk``) GPS_RAW_INT stays on
    (RTK_STATUS), so that the RTK fix is seen."""
    p = LinkPlan(address, vehicles, ts, capacity(address, bandwidth), margin, rtcm=rtcm)
    if p.capacity is None:
        return p
    tick_hz = 1.0 / ts
    p.setpoint_hz = max(tick_hz, PX4_MIN_SETPOINT_HZ)
    fixed_streams = {**FIXED, **(RTK_STATUS if rtk or rtcm > 0 else {})}
    fixed, per_hz, up = _costs(vehicles, p.setpoint_hz, True, fixed_streams)
    up += rtcm * RTCM_OVERHEAD
    c, keep = p.capacity, 1.0 - margin
    room = min((c.down * keep - fixed) / per_hz, (c.shared * keep - fixed - up) / per_hz)
    pose = min(POSE_MAX_HZ, math.floor(room / tick_hz) * tick_hz) if room >= tick_hz else tick_hz
    p.pose_hz = max(pose, tick_hz)
    p.streams = {POSE[0]: p.pose_hz, POSE[1]: p.pose_hz, **fixed_streams}
    p.down, p.up = fixed + per_hz * p.pose_hz, up
    if up > c.up * keep:
        p.problem = f"setpoints need {up:.0f} B/s up, {c.up * keep:.0f} with the margin"
    elif room < tick_hz:
        p.problem = (f"the pose at 1/Ts = {tick_hz:g} Hz needs {p.total:.0f} B/s, "
                     f"{min(c.shared, c.down + c.up) * keep:.0f} with the margin")
    return p


def max_vehicles(address: Address, ts: float, bandwidth: float | None = None, margin: float = MARGIN,
                 limit: int = 255, rtcm: float = 0.0, rtk: bool = False) -> int:
    """How many vehicles the link carries at tick ``ts`` (0: not even one)."""
    n = 0
    while n < limit and plan(address, n + 1, ts, bandwidth, margin, rtcm, rtk).fits:
        n += 1
    return n


def plan_swarm(urls: list[str], vehicles: int, ts: float, bandwidth: float | None = None,
               margin: float = MARGIN, rtcm: float = 0.0, rtk: bool = False) -> list[LinkPlan]:
    """The plan of each link of a swarm: one URL shared by ``vehicles``, or one URL each (as
    links.connect_swarm opens them). Raises LinkError on a malformed URL."""
    from links.transport import parse_address

    if len(urls) == 1:
        return [plan(parse_address(urls[0]), vehicles, ts, bandwidth, margin, rtcm, rtk)]
    return [plan(parse_address(u), 1, ts, bandwidth, margin, rtcm, rtk) for u in urls]
