"""MAVLink 2 over UDP for every vehicle: asyncio endpoints, pymavlink codec, telemetry streams.

Each vehicle has an API link bound to its own local port that sends, unprompted, to
host:base_port+i (PX4 SITL: 14580+i -> 14540+i) and also answers any address that talks to it;
optionally a GCS link to host:gcs_port. Every datagram is parsed on its own (UDP carries whole
packets), inside try/except: garbage, truncated packets and bad CRCs are counted, never fatal.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import time
from operator import itemgetter
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from commander import dq
from sim_stub import config as C
from sim_stub.config import Profile
from sim_stub.mission_proto import MESSAGES as MISSION_MESSAGES
from sim_stub.mission_proto import MissionServer
from sim_stub.params import NAMES, decode, encode
from sim_stub.vehicle import ACCEPTED, DENIED, IN_AIR, LS_LANDING, LS_TAKEOFF, UNSUPPORTED, Vehicle

if TYPE_CHECKING:
    from sim_stub.stub import Stub

log = logging.getLogger(__name__)

# SYS_STATUS sensor bits PX4 reports for a healthy multirotor
S = mavlink
SENSORS = (
    S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | S.MAV_SYS_STATUS_SENSOR_GPS
    | S.MAV_SYS_STATUS_AHRS
    | S.MAV_SYS_STATUS_SENSOR_BATTERY
    | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | S.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    S.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | S.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | S.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | S.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | S.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | S.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | S.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | S.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
RTK_AGE = 2.0  # s (simulated) after the last correction that the fix stays RTK
RTCM_KEEP = 4096  # reassembled RTCM3 frames kept per vehicle (tests compare them byte for byte)
MAX_CATCHUP = 4  # messages of one stream sent per wake-up when the clock runs fast
# what a controller closes its loop on, sent first in a burst (then the other streams in their order)
_SEND_RANK = {C.ODOMETRY: 0, C.LOCAL_POSITION_NED: 1, C.ATTITUDE_QUATERNION: 2, C.ATTITUDE: 3}
_Q_T = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])  # ENU -> NED frame rotation
_Q_F = np.array([0.0, 1.0, 0.0, 0.0])  # FLU -> FRD body rotation
_TIMESYNC_FIELDS = mavlink.MAVLink_timesync_message.fieldnames


class Link(asyncio.DatagramProtocol):
    """One UDP endpoint of one vehicle."""

    def __init__(
        self, io: MavlinkIO, veh: Vehicle, kind: str, default_addr: tuple[str, int], rates: dict[int, float]
    ) -> None:
        self.io, self.veh, self.kind = io, veh, kind
        self.default_addr = default_addr
        self.peers: dict[tuple[str, int], float] = {}
        self.transport: asyncio.DatagramTransport | None = None
        self.enc = mavlink.MAVLink(None, srcSystem=veh.sysid, srcComponent=1)
        self.dec = mavlink.MAVLink(None)
        key = io.stub.config.signing_key
        if key is not None:  # as a PX4 with MAV_SIGN_CFG set: signs all, drops what is not signed
            from links.signing import sign_with
            from links.transport import new_codec

            sign_with(self.enc, key, link_id=veh.idx)
            self.dec = new_codec()  # (its check: the signature before the timestamp)
            sign_with(self.dec, key, sign_outgoing=False).allow_unsigned_callback = None
        self.dec.robust_parsing = True
        self.intervals: dict[int, float] = {m: 1.0 / r for m, r in rates.items() if r > 0}
        self.defaults = dict(self.intervals)
        self.next_due: dict[int, float] = {m: 0.0 for m in self.intervals}
        self.local_port = 0

    # -- asyncio protocol
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.local_port = transport.get_extra_info("sockname")[1]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self.io.on_datagram(self, data, addr)
        except Exception:  # noqa: BLE001 - a packet must never kill the vehicle
            self.veh.counters["rx_bad"] += 1
            log.exception("vehicle %d: error handling a packet from %s", self.veh.sysid, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.
        log.debug("vehicle %d %s link: %s", self.veh.sysid, self.kind, exc)

    # -- sending
    def targets(self) -> list[tuple[str, int]]:
        now = time.monotonic()
        out = [self.default_addr] if self.default_addr else []
        for a, seen in list(self.peers.items()):
            if now - seen > self.io.stub.config.peer_timeout:
                del self.peers[a]
            elif a not in out:
                out.append(a)
        return out

    def send(self, msg: Any, addrs: list[tuple[str, int]] | None = None) -> None:
        veh, io = self.veh, self.io
        if self.transport is None:
            return
        t = io.stub.sim_time()
        if veh.faults.link_down(t):
            return
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        lat = veh.faults.latency / io.stub.config.speed
        for a in addrs or self.targets():
            if veh.faults.loss_tx and io.rng.random() < veh.faults.loss_tx:
                veh.counters["tx_dropped"] += 1
                continue
            veh.counters["tx"] += 1
            if lat > 0:
                io.loop.call_later(lat, self._sendto, buf, a)
            else:
                self._sendto(buf, a)

    def _sendto(self, buf: bytes, addr: tuple[str, int]) -> None:
        if self.transport is not None and not self.transport.is_closing():
            try:
                self.transport.sendto(buf, addr)
            except OSError as exc:
                log.debug("sendto %s failed: %s", addr, exc)


class MavlinkIO:
    """Codec and streams for all vehicles of one stub."""

    def __init__(self, stub: Stub) -> None:
        self.stub = stub
        self.links: list[list[Link]] = [[] for _ in stub.vehicles]
        self.rng = np.random.default_rng(stub.config.seed)
        self.loop = asyncio.get_event_loop()
        self.snap: dict[str, np.ndarray] = {}
        self._current: Link | None = None  # the link a command arrived on (replies go there)
        self.stream: Any = None  # sim_stub.stream_link.SharedStream, when the vehicles share one
        # RTK corrections per vehicle index: GPS_RTCM_DATA reassembled (links.rtcm), when last
        self.rtcm: dict[int, Any] = {}
        self.rtcm_last: dict[int, float] = {}
        self.odometry_covariances = odometry_covariances(stub.physics.profile)
        self.missions = {v.idx: MissionServer(v.sysid) for v in stub.vehicles}  # the mission protocol

    # ------------------------------------------------------------ endpoints
    async def open(self) -> None:
        cfg = self.stub.config
        self.loop = asyncio.get_running_loop()
        if cfg.serial is not None or cfg.tcp is not None:
            await self._open_stream(cfg)
            return
        for v in self.stub.vehicles:
            i = v.idx
            if cfg.local_ports is not None:
                lport = cfg.local_ports[i]
            else:
                # PX4's 14580+i; past 40 vehicles that would land on another vehicle's API port
                lport = cfg.base_port + max(cfg.local_port_offset, cfg.vehicles) + i
            dest = (cfg.host, cfg.api_ports[i] if cfg.api_ports is not None else cfg.base_port + i)
            link = await self._bind(lambda v=v, dest=dest: Link(self, v, "api", dest, cfg.streams),
                                    cfg.host, lport)
            self.links[i].append(link)
            if cfg.gcs_port is not None:
                base = cfg.gcs_local_port_base if cfg.gcs_local_port_base is not None else cfg.gcs_port + 4020
                gport = 0 if base == 0 else base + i
                rates = {m: min(r, C.GCS_STREAM_CAP_HZ) for m, r in cfg.streams.items()
                         if m not in C.GCS_STREAMS_LEFT_OUT}
                glink = await self._bind(
                    lambda v=v, r=rates: Link(self, v, "gcs", (cfg.host, cfg.gcs_port), r), cfg.host, gport
                )
                self.links[i].append(glink)

    async def _bind(self, factory: Any, host: str, port: int) -> Link:
        """A vehicle's sending endpoint on ``port``, or on a free one when ``port`` is taken: the
        commander answers whichever address a vehicle talks from, so only PX4's look is lost."""
        try:
            _, link = await self.loop.create_datagram_endpoint(factory, local_addr=(host, port))
        except OSError as e:
            if port == 0 or e.errno != errno.EADDRINUSE:
                raise
            _, link = await self.loop.create_datagram_endpoint(factory, local_addr=(host, 0))
            log.warning("stub: local port %s:%d is in use; this vehicle sends from %s:%d instead",
                        host, port, host, link.local_port)
        return link

    async def _open_stream(self, cfg: Any) -> None:
        """Every vehicle's API link on one byte stream (a radio's pseudo-terminal, or TCP)."""
        from sim_stub.stream_link import SharedStream

        self.stream = SharedStream(self, path=cfg.serial, tcp=cfg.tcp, baud=cfg.baud, air_rate=cfg.air_rate)
        await self.stream.open()
        rates = C.RADIO_STREAMS if cfg.serial is not None else cfg.streams
        for v in self.stub.vehicles:
            link = Link(self, v, "api", ("stream", 0), rates)
            self.stream.attach(link)
            self.links[v.idx].append(link)

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
        for links in self.links:
            for ln in links:
                if ln.transport is not None:
                    ln.transport.close()

    # --------------------------------------------------------------- receive
    def on_datagram(self, link: Link, data: bytes, addr: tuple[str, int]) -> None:
        lat = link.veh.faults.latency_rx / self.stub.config.speed
        if lat > 0:
            self.loop.call_later(lat, self._receive, link, data, addr)
        else:
            self._receive(link, data, addr)

    def _receive(self, link: Link, data: bytes, addr: tuple[str, int]) -> None:
        veh = link.veh
        t = self.stub.sim_time()
        if veh.faults.link_down(t) or (veh.faults.loss_rx and self.rng.random() < veh.faults.loss_rx):
            veh.counters["rx_dropped"] += 1
            return
        dec = link.dec
        dec.buf = bytearray()
        dec.buf_index = 0
        dec.expected_length = mavlink.HEADER_LEN_V1 + 2
        dec.have_prefix_error = False
        try:
            msgs = dec.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises on some malformed input
            veh.counters["rx_bad"] += 1
            return
        if dec.buf_len() > 0:
            veh.counters["rx_bad"] += 1  # truncated tail
        good = False
        for m in msgs:
            if m.get_type() == "BAD_DATA" or m.get_msgId() < 0:
                signature = "signature" in str(getattr(m, "reason", ""))
                veh.counters["rx_bad_signature" if signature else "rx_bad"] += 1
                continue
            good = True
            veh.counters["rx"] += 1
            self._current = link
            try:
                self.handle(link, veh, m, addr, t)
            finally:
                self._current = None
        if good:
            link.peers[addr] = time.monotonic()

    def _for_me(self, veh: Vehicle, m: Any) -> bool:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        if ts not in (0, veh.sysid) or tc not in (0, 1):
            veh.counters["rx_foreign"] += 1
            return False
        return True

    def handle(self, link: Link, veh: Vehicle, m: Any, addr: tuple[str, int], t: float) -> None:
        mid = m.get_msgId()
        reply = [addr]
        if mid == S.MAVLINK_MSG_ID_HEARTBEAT:
            return
        if mid in (S.MAVLINK_MSG_ID_COMMAND_LONG, S.MAVLINK_MSG_ID_COMMAND_INT):
            if not self._for_me(veh, m):
                return
            is_int = mid == S.MAVLINK_MSG_ID_COMMAND_INT
            if is_int:
                p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
            else:
                p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
            p = [float(v) for v in p]
            if is_int and m.command not in (192, 179, 22, 21):
                # COMMAND_INT is only honoured for the positional commands, as in PX4
                res = (
                    veh.command(m.command, p, t, True)
                    if m.command in (176, 400, 20, 511, 512)
                    else UNSUPPORTED
                )
            else:
                res = veh.command(m.command, p, t, is_int)
            link.send(
                mavlink.MAVLink_command_ack_message(
                    m.command, res, 0, 0, m.get_srcSystem(), m.get_srcComponent()
                ),
                reply,
            )
            return
        if mid == S.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            if self._for_me(veh, m):
                veh.setpoint_local_ned(m, t)
            return
        if mid == S.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            if self._for_me(veh, m):
                veh.setpoint_attitude(m, t)
            return
        if mid == S.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_me(veh, m):
                for name in NAMES:
                    self.send_param(link, veh, name, reply)
            return
        if mid == S.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if not self._for_me(veh, m):
                return
            name = _pname(m.param_id)
            if m.param_index >= 0:
                name = NAMES[m.param_index] if m.param_index < len(NAMES) else ""
            if veh.params.get(name) is not None:
                self.send_param(link, veh, name, reply)
            return
        if mid == S.MAVLINK_MSG_ID_PARAM_SET:
            if not self._for_me(veh, m):
                return
            name = _pname(m.param_id)
            if veh.params.get(name) is None:
                return  # PX4 stays silent for unknown parameters
            val = decode(m.param_value, veh.params.type(name))
            veh.params.set(name, val)
            self.send_param(link, veh, name)  # PX4 broadcasts the new value
            return
        if mid == S.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 == 0:  # (the dialect's TIMESYNC has tc1 and ts1, and target ids in newer ones)
                # as PX4 v1.16: tc1 = its boot clock (ns) now, ts1 echoed, to the asker only
                now_ns = int(self.stub.sim_time() * 1e9)
                extra = (m.get_srcSystem(), m.get_srcComponent())[: len(_TIMESYNC_FIELDS) - 2]
                link.send(mavlink.MAVLink_timesync_message(now_ns, m.ts1, *extra), reply)
            return
        if mid == S.MAVLINK_MSG_ID_PING:
            if m.target_system == 0:
                link.send(
                    mavlink.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()),
                    reply,
                )
            return
        if mid == S.MAVLINK_MSG_ID_SYSTEM_TIME:
            return
        if mid == S.MAVLINK_MSG_ID_GPS_RTCM_DATA:
            self.on_rtcm(veh, m, t)
            return
        if mid in MISSION_MESSAGES:
            self.missions[veh.idx].handle(m, lambda msg: link.send(msg, reply))
            return
        # anything else: ignored, as PX4 ignores messages it has no handler for

    def on_rtcm(self, veh: Vehicle, m: Any, t: float) -> None:
        """A GPS_RTCM_DATA fragment, as PX4 hands it to its GPS: reassembled into RTCM3 frames
        (links.rtcm.Reassembler), each CRC-checked; the fix is RTK while corrections arrive."""
        from links.rtcm import Reassembler, RtcmFramer

        r = self.rtcm.get(veh.idx)
        if r is None:
            r = self.rtcm[veh.idx] = Reassembler()
            r.checker = RtcmFramer()  # type: ignore[attr-defined]
        n = len(r.frames)
        r.add(int(m.flags), bytes(m.data[: m.len]))
        for frame in r.frames[n:]:
            r.checker.feed(frame)  # type: ignore[attr-defined]
        if len(r.frames) > RTCM_KEEP:
            del r.frames[: len(r.frames) - RTCM_KEEP]
        self.rtcm_last[veh.idx] = t

    def send_param(self, link: Link, veh: Vehicle, name: str, addrs: list | None = None) -> None:
        pt = veh.params.type(name)
        link.send(
            mavlink.MAVLink_param_value_message(
                name.encode(), encode(veh.params[name], pt), pt, len(NAMES), veh.params.index(name)
            ),
            addrs,
        )

    # ------------------------------------------------------ command helpers
    def _cur_links(self, veh: Vehicle) -> list[Link]:
        return [self._current] if self._current is not None else self.links[veh.idx]

    def set_interval(self, veh: Vehicle, msgid: int, interval_us: float) -> int:
        if msgid not in BUILDERS:
            return DENIED
        for ln in self._cur_links(veh):
            if interval_us < 0:
                ln.intervals.pop(msgid, None)
            elif interval_us == 0:
                if msgid in ln.defaults:
                    ln.intervals[msgid] = ln.defaults[msgid]
                else:
                    ln.intervals.pop(msgid, None)
            else:
                ln.intervals[msgid] = max(interval_us * 1e-6, 1e-3)
            ln.next_due[msgid] = self.stub.sim_time()
        return ACCEPTED

    def send_interval(self, veh: Vehicle, msgid: int) -> int:
        for ln in self._cur_links(veh):
            iv = ln.intervals.get(msgid)
            us = int(iv * 1e6) if iv else (-1 if msgid in BUILDERS else 0)
            ln.send(mavlink.MAVLink_message_interval_message(msgid, us))
        return ACCEPTED

    def request_message(self, veh: Vehicle, msgid: int, p: list[float]) -> int:
        if msgid == S.MAVLINK_MSG_ID_PARAM_VALUE or msgid not in BUILDERS and msgid != 148:
            return UNSUPPORTED
        self.snapshot()
        for ln in self._cur_links(veh):
            ln.send(self.build(msgid, veh))
        return ACCEPTED

    def statustext(self, veh: Vehicle, text: str, severity: int) -> None:
        for ln in self.links[veh.idx]:
            ln.send(mavlink.MAVLink_statustext_message(severity, text[:50].encode()))

    # ------------------------------------------------------------- streams
    def snapshot(self) -> None:
        """Telemetry quantities for all vehicles at once (vectorised)."""
        st = self.stub
        ph = st.physics
        t = st.physics_time  # the stamp: when this physics state was, not when it is sent (PX4's)
        pos = ph.pos + ph.noise_p
        drift = np.array([v.faults.gps_offset(t) for v in st.vehicles])
        drift[:, 2] += [v.est_z for v in st.vehicles]  # px4: the vertical estimate's drift
        spawn = st.spawn
        rel = pos - spawn
        local = np.stack([rel[:, 1], rel[:, 0], -rel[:, 2]], axis=1) + _ned(drift)
        vel_ned = _ned(ph.reported_velocity())  # the estimator's (ODOMETRY, LOCAL_POSITION_NED, ...)
        q_enu = ph.attitude()
        q_ned = dq.qmul(dq.qmul(_Q_T, q_enu), _Q_F)
        w, x, y, z = q_ned.T
        roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)) + ph.noise_a[:, 0]
        pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)) + ph.noise_a[:, 1]
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) + ph.noise_a[:, 2]
        geo = st.enu_to_geo(pos + drift)
        self.snap = {
            "t": np.array(t),
            "local": local,
            "vel_ned": vel_ned,
            "gps_vel_ned": _ned(ph.v + ph.noise_v),  # the receiver's: the motion, not the estimate
            "q": q_ned,
            "roll": roll,
            "pitch": pitch,
            "yaw": yaw,
            "geo": geo,
            "rel_alt": pos[:, 2] + drift[:, 2] - st.home_enu_z(),  # drifts with alt (same estimate)
            "yawspeed": -ph.wz,
            "acc_ned": _ned(ph.acc),
        }

    def pump(self) -> None:
        """Send every stream that is due, for every vehicle and link: the pose streams of every
        vehicle first, then the rest. Each vehicle of a real swarm sends its own estimate the
        moment it has it; one process serialising 50 of them should not hold the last one's
        pose behind everyone's slow streams (at 50 vehicles that tripled the p90 pose spread)."""
        t, sampled = self.stub.sim_time(), self.stub.physics_time
        due: list[tuple[int, Link, int, int]] = []
        for v, links in zip(self.stub.vehicles, self.links):
            if v.faults.link_down(t) or v.faults.link_down(sampled):  # nor what the drop sampled
                continue
            # the mission manager's own sends (MISSION_CURRENT, an upload's retried request)
            self.missions[v.idx].poll(t, lambda msg, lks=links: [ln.send(msg) for ln in lks])
            for ln in links:
                for mid, iv in ln.intervals.items():
                    d = ln.next_due.get(mid, 0.0)
                    if d > t:
                        continue
                    k = 0
                    while d <= t and k < MAX_CATCHUP:
                        d += iv
                        k += 1
                    ln.next_due[mid] = d if d > t - MAX_CATCHUP * iv else t + iv
                    due.append((_SEND_RANK.get(mid, len(_SEND_RANK)), ln, mid, k))
        if not due:
            return
        self.snapshot()
        due.sort(key=itemgetter(0))  # stable: vehicle order within a stream
        for _, ln, mid, k in due:
            msg = self.build(mid, ln.veh)
            for _ in range(k):
                ln.send(msg)

    def build(self, mid: int, v: Vehicle) -> Any:
        return BUILDERS[mid](self, v, v.idx, self.snap)


def _ned(a: np.ndarray) -> np.ndarray:
    return np.stack([a[:, 1], a[:, 0], -a[:, 2]], axis=1)


def _pname(pid: Any) -> str:
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00").strip()


def _ms(s: dict) -> int:
    return int(float(s["t"]) * 1e3) & 0xFFFFFFFF


# ----------------------------------------------------------------- builders
def _heartbeat(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    base = S.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if v.armed:
        base |= S.MAV_MODE_FLAG_SAFETY_ARMED
    base |= S.MAV_MODE_FLAG_STABILIZE_ENABLED
    if v.main_sub[0] in (4, 6):
        base |= S.MAV_MODE_FLAG_AUTO_ENABLED | S.MAV_MODE_FLAG_GUIDED_ENABLED
    else:
        base |= S.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    t = io.stub.sim_time()
    if t < io.stub.config.boot_time:
        state = S.MAV_STATE_BOOT
    elif v.battery < v.params["BAT_CRIT_THR"]:
        state = S.MAV_STATE_CRITICAL
    else:
        state = S.MAV_STATE_ACTIVE if v.armed else S.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(
        S.MAV_TYPE_QUADROTOR, S.MAV_AUTOPILOT_PX4, base, v.custom_mode, state, 3
    )


def _sys_status(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    health = SENSORS
    if not (v.prearm_ok() or v.armed):
        health &= ~S.MAV_SYS_STATUS_PREARM_CHECK
    if io.stub.sim_time() < io.stub.config.boot_time:
        health &= ~(S.MAV_SYS_STATUS_SENSOR_GPS | S.MAV_SYS_STATUS_AHRS)
    if v.battery < v.params["BAT_LOW_THR"]:
        health &= ~S.MAV_SYS_STATUS_SENSOR_BATTERY
    volt = int(_volts(v) * 1000)
    return mavlink.MAVLink_sys_status_message(
        SENSORS, SENSORS, health, 250, volt, 1500 if v.armed else 50, int(v.battery * 100), 0, 0, 0, 0, 0, 0
    )


def _volts(v: Vehicle) -> float:
    return 4 * (3.5 + 0.7 * v.battery)  # 4S pack


def _ext_state(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    return mavlink.MAVLink_extended_sys_state_message(S.MAV_VTOL_STATE_UNDEFINED, v.landed_state)


def _attitude(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    return mavlink.MAVLink_attitude_message(
        _ms(s),
        float(s["roll"][i]),
        float(s["pitch"][i]),
        float(s["yaw"][i]),
        0.0,
        0.0,
        float(s["yawspeed"][i]),
    )


def _attitude_q(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    q = s["q"][i]
    return mavlink.MAVLink_attitude_quaternion_message(
        _ms(s), float(q[0]), float(q[1]), float(q[2]), float(q[3]), 0.0, 0.0, float(s["yawspeed"][i])
    )


def _local(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    p, vv = s["local"][i], s["vel_ned"][i]
    return mavlink.MAVLink_local_position_ned_message(
        _ms(s), float(p[0]), float(p[1]), float(p[2]), float(vv[0]), float(vv[1]), float(vv[2])
    )


_UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # a NaN first element means unknown
_DIAGONAL = (0, 6, 11, 15, 18, 20)  # the 6 x 6 upper triangle's diagonal, row-major


def covariance(variances: tuple[float, ...]) -> list[float]:
    """ODOMETRY's 21-float covariance as PX4 v1.16 fills it: the variances on the diagonal, NaN
    off it (px4-sih-v1.16/hexagon-flight: x, y 0.042 m^2, z 0.082, every other entry NaN);
    unknown (NaN first) when every variance is 0 (the noise-free ``ideal`` profile)."""
    if not any(variances):
        return _UNKNOWN_COVARIANCE
    out = [math.nan] * 21
    for k, var in zip(_DIAGONAL, variances):
        out[k] = float(var)
    return out


def odometry_covariances(profile: Profile) -> tuple[list[float], list[float]]:
    """(pose, velocity) covariances: the profile's reported ones (PX4's estimator uncertainty),
    else those of its telemetry noise, as each message's position, attitude and velocity carry
    independent normal errors of those standard deviations (physics.Physics's noise)."""
    if profile.reported_variances is not None:
        pose, vel = profile.reported_variances
        return covariance(pose), covariance((*vel, 0.0, 0.0, 0.0))
    pos, att, vel = profile.pos_noise ** 2, profile.att_noise ** 2, profile.vel_noise ** 2
    return covariance((pos, pos, pos, att, att, att)), covariance((vel, vel, vel, 0.0, 0.0, 0.0))


def _odometry(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    """As PX4 v1.14+ sends its EKF: the local position and velocity, both in LOCAL_NED, with
    the covariances of the profile's noise."""
    p, vv, q = s["local"][i], s["vel_ned"][i], s["q"][i]
    pose_cov, vel_cov = io.odometry_covariances
    return mavlink.MAVLink_odometry_message(
        int(float(s["t"]) * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
        float(p[0]), float(p[1]), float(p[2]), [float(c) for c in q],
        float(vv[0]), float(vv[1]), float(vv[2]), 0.0, 0.0, float(s["yawspeed"][i]),
        pose_cov, vel_cov, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT,
    )


def _global(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    g, vv = s["geo"][i], s["vel_ned"][i]
    hdg = int((math.degrees(float(s["yaw"][i])) % 360) * 100)
    return mavlink.MAVLink_global_position_int_message(
        _ms(s),
        int(round(g[0] * 1e7)),
        int(round(g[1] * 1e7)),
        int(round(g[2] * 1000)),
        int(round(float(s["rel_alt"][i]) * 1000)),
        _i16(vv[0] * 100),
        _i16(vv[1] * 100),
        _i16(vv[2] * 100),
        hdg,
    )


def _i16(x: float) -> int:
    return int(max(-32767, min(32767, round(float(x)))))


def _gps_raw(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    g, vv = s["geo"][i], s["gps_vel_ned"][i]
    now = io.stub.sim_time()
    ok = now >= io.stub.config.boot_time
    rtk = now - io.rtcm_last.get(i, -math.inf) < RTK_AGE  # (corrections arriving: an RTK fix)
    vel = int(math.hypot(vv[0], vv[1]) * 100)
    cog = int((math.degrees(math.atan2(vv[1], vv[0])) % 360) * 100)
    return mavlink.MAVLink_gps_raw_int_message(
        int(float(s["t"]) * 1e6),
        (6 if rtk else 3) if ok else 1,  # GPS_FIX_TYPE_RTK_FIXED / 3D_FIX / NO_FIX
        int(round(g[0] * 1e7)),
        int(round(g[1] * 1e7)),
        int(round(g[2] * 1000)),
        70,
        100,
        vel,
        cog,
        14 if ok else 0,
    )


def _home(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    g = io.stub.enu_to_geo(v.home_enu[None, :])[0]
    h = v.home_enu - v.spawn
    return mavlink.MAVLink_home_position_message(
        int(round(g[0] * 1e7)),
        int(round(g[1] * 1e7)),
        int(round(g[2] * 1000)),
        float(h[1]),
        float(h[0]),
        float(-h[2]),
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(float(s["t"]) * 1e6),
    )


def _origin(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    g = io.stub.enu_to_geo(v.spawn[None, :])[0]
    return mavlink.MAVLink_gps_global_origin_message(
        int(round(g[0] * 1e7)), int(round(g[1] * 1e7)), int(round(g[2] * 1000)), int(float(s["t"]) * 1e6)
    )


def _battery(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    cells = [int(_volts(v) * 250)] * 4 + [65535] * 6
    warn = S.MAV_BATTERY_CHARGE_STATE_OK
    if v.battery < v.params["BAT_CRIT_THR"]:
        warn = S.MAV_BATTERY_CHARGE_STATE_CRITICAL
    elif v.battery < v.params["BAT_LOW_THR"]:
        warn = S.MAV_BATTERY_CHARGE_STATE_LOW
    return mavlink.MAVLink_battery_status_message(
        0,
        S.MAV_BATTERY_FUNCTION_ALL,
        S.MAV_BATTERY_TYPE_LIPO,
        2500,
        cells,
        1500 if v.armed else 50,
        int((1 - v.battery) * 5000),
        -1,
        int(v.battery * 100),
        0,
        warn,
    )


def _autopilot_version(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    fw = (1 << 24) | (16 << 16) | (0 << 8) | 255  # v1.16.0 official
    return mavlink.MAVLink_autopilot_version_message(
        CAPABILITIES, fw, 0, 0, 0, b"\0" * 8, b"\0" * 8, b"\0" * 8, 0x26AC, 0x0011, 1000 + v.sysid, b"\0" * 18
    )


def _highres_imu(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    """Specific force in FRD (level-attitude approximation) and the barometer."""
    a = s["acc_ned"][i]
    yaw = float(s["yaw"][i])
    c, sn = math.cos(yaw), math.sin(yaw)
    ax, ay = c * a[0] + sn * a[1], -sn * a[0] + c * a[1]
    alt = float(s["geo"][i][2])
    press = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
    return mavlink.MAVLink_highres_imu_message(
        int(float(s["t"]) * 1e6), float(ax), float(ay), float(a[2] - 9.80665), 0.0, 0.0,
        float(s["yawspeed"][i]), 0.21, 0.0, 0.42, float(press), 0.0, alt, 25.0, 0x1FFF, 0,
    )


def _vfr_hud(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    vv = s["vel_ned"][i]
    gs = math.hypot(vv[0], vv[1])
    hdg = int(math.degrees(float(s["yaw"][i])) % 360)
    return mavlink.MAVLink_vfr_hud_message(
        float(gs), float(gs), hdg, 50 if v.armed else 0, float(s["geo"][i][2]), float(-vv[2])
    )


def _altitude(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    amsl = float(s["geo"][i][2])
    local = float(-s["local"][i][2])
    rel = float(s["rel_alt"][i])
    return mavlink.MAVLink_altitude_message(
        int(float(s["t"]) * 1e6), amsl, amsl, local, rel, math.nan, math.nan
    )


def _timesync(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    """PX4 asks the other end for its clock (tc1 = 0) ten times a second; ts1 its boot clock now."""
    return mavlink.MAVLink_timesync_message(0, int(io.stub.sim_time() * 1e9))


def _attitude_target(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    q = s["q"][i]
    ph = v.ph
    thrust = float(ph.dyn.thrust[i]) if ph.profile.thrust else v.params["MPC_THR_HOVER"]
    return mavlink.MAVLink_attitude_target_message(
        _ms(s), 0, [float(c) for c in q], 0.0, 0.0, float(s["yawspeed"][i]), thrust
    )


def _position_target_local(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    sp = v.sp_vel if v.sp_kind in ("vel", "pos") else np.zeros(3)
    return mavlink.MAVLink_position_target_local_ned_message(
        _ms(s), mavlink.MAV_FRAME_LOCAL_NED, 0x5C7, 0.0, 0.0, 0.0,
        float(sp[1]), float(sp[0]), float(-sp[2]), 0.0, 0.0, 0.0, 0.0, float(-v.sp_yawrate),
    )


def _servo_output(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    pwm = 1500 if v.armed else 900
    return mavlink.MAVLink_servo_output_raw_message(
        int(float(s["t"]) * 1e6) & 0xFFFFFFFF, 0, *([pwm] * 4 + [0] * 12)
    )


def _system_time(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), _ms(s))


def _scaled_pressure(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    alt = float(s["geo"][i][2])
    return mavlink.MAVLink_scaled_pressure_message(_ms(s), 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588, 0.0,
                                                   2500, 0)


def _vibration(io: MavlinkIO, v: Vehicle, i: int, s: dict) -> Any:
    return mavlink.MAVLink_vibration_message(int(float(s["t"]) * 1e6), 0.01, 0.01, 0.01, 0, 0, 0)


BUILDERS = {
    C.HEARTBEAT: _heartbeat,
    C.SYS_STATUS: _sys_status,
    C.EXTENDED_SYS_STATE: _ext_state,
    C.ATTITUDE: _attitude,
    C.ATTITUDE_QUATERNION: _attitude_q,
    C.LOCAL_POSITION_NED: _local,
    C.ODOMETRY: _odometry,
    C.GLOBAL_POSITION_INT: _global,
    C.GPS_RAW_INT: _gps_raw,
    C.HOME_POSITION: _home,
    C.GPS_GLOBAL_ORIGIN: _origin,
    C.BATTERY_STATUS: _battery,
    C.AUTOPILOT_VERSION: _autopilot_version,
    C.HIGHRES_IMU: _highres_imu,
    C.VFR_HUD: _vfr_hud,
    C.ALTITUDE: _altitude,
    C.TIMESYNC: _timesync,
    C.ATTITUDE_TARGET: _attitude_target,
    C.POSITION_TARGET_LOCAL_NED: _position_target_local,
    C.SERVO_OUTPUT_RAW: _servo_output,
    C.SYSTEM_TIME: _system_time,
    C.SCALED_PRESSURE: _scaled_pressure,
    C.VIBRATION: _vibration,
}
_ = (IN_AIR, LS_LANDING, LS_TAKEOFF)
