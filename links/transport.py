"""Asyncio UDP MAVLink 2 endpoints on pymavlink's generated codec.

One :class:`MavEndpoint` owns one UDP socket and one pymavlink ``MAVLink`` codec object. It is
either a per-vehicle link (PX4 SITL API port, ``udpin://0.0.0.0:14540``) or a shared one that
many vehicles talk to (the 14550 GCS convention); either way incoming messages are
demultiplexed by source system id to the subscribers of that id, and replies to a system go to
the address it is pinned to (below).

Every datagram is parsed on its own (UDP preserves message boundaries): garbage, truncated,
bad-CRC, badly signed and unknown-id packets are counted in :class:`LinkStats` and dropped, never
raised, so a hostile or noisy link cannot take the commander down.

A system id is pinned to the address (host, port) it was first heard from. Anyone can put any
system id in a MAVLink header, so a frame carrying a pinned id from another address is dropped
before any subscriber sees it (``LinkStats.rx_spoofed``, one WARNING per id and address, the
address listed by :meth:`MavEndpoint.foreign_addresses`), and the commander never learns that
address as a destination. A vehicle that really moved (PX4 restarted on a new port) is re-pinned
by a HEARTBEAT from its new address once the pinned one has been silent ``repin_after`` seconds.

With signing on, the codec verifies a frame's signature before it looks at, or keeps, the
frame's timestamp: pymavlink's own check stores the timestamp first, so one forged frame stamped
2^48-1 made every genuine frame after it "old". Rejections are counted apart: unsigned
(``rx_unsigned``), wrong signature (``rx_signature_mismatch``), and a genuine frame replayed or
too old (``rx_replayed``).
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import logging
import operator
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

DEFAULT_SRC_SYSTEM = 255
DEFAULT_SRC_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER, what ground stations use

MessageHandler = Callable[[Any, tuple[str, int]], None]
_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink 2: magic, len, incompat, compat, seq, sys, comp, id (24 bit)
_FieldPlan = tuple[Callable[[tuple], tuple], list[tuple[int, int, int]], list[int]]
REPIN_AFTER = 3.0  # s the pinned address must be silent before a system id may move (MAVSDK's lost timeout)
MAX_FOREIGN = 64  # foreign addresses remembered per system id
NEW_STREAM_WINDOW = 6_000_000  # 10 us units: a new signed stream may be up to a minute behind us


def _x25(buf: bytes) -> int:
    return mavlink.x25crc(buf).crc


# MAVLink's CRC through the accelerated function pymavlink's x25crc wraps (fastcrc, one of its
# requirements; 0.12 against 1.1 us for a setpoint frame), its own class where that is missing
_crc = getattr(mavlink, "mcrf4xx", None) or _x25


class LinkError(Exception):
    """A connection string that cannot be used, or a send with no known destination."""


@dataclass(frozen=True)
class Address:
    """A parsed connection string: ``udpin://HOST:PORT`` listens, ``udpout://HOST:PORT`` sends."""

    mode: str  # "udpin" | "udpout"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}://{self.host}:{self.port}"


def parse_address(url: str) -> Address:
    """Parse a MAVSDK-style connection string (``udp://:14540`` is accepted as ``udpin``)."""
    if not isinstance(url, str) or "://" not in url:
        raise LinkError(f"connection string {url!r}: expected udpin://HOST:PORT or udpout://HOST:PORT")
    scheme, rest = url.split("://", 1)
    scheme = scheme.lower()
    if scheme == "udp":
        scheme = "udpin"
    if scheme not in ("udpin", "udpout"):
        raise LinkError(f"connection string {url!r}: unsupported scheme {scheme!r} (udpin/udpout)")
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise LinkError(f"connection string {url!r}: missing port")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"connection string {url!r}: bad port {port_s!r}") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"connection string {url!r}: port {port} out of range")
    if not host:
        host = "0.0.0.0" if scheme == "udpin" else "127.0.0.1"
    if scheme == "udpout" and port == 0:
        raise LinkError(f"connection string {url!r}: udpout needs a destination port")
    return Address(scheme, host, port)


@dataclass
class LinkStats:
    """Counters of one endpoint; everything dropped is counted by reason."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0  # garbage, bad CRC, bad length, bad prefix
    rx_truncated: int = 0  # bytes left over at the end of a datagram
    rx_unknown: int = 0  # message ids the common dialect does not know (PX4 development dialect)
    rx_unsigned: int = 0  # unsigned (MAVLink 1 or 2) while signing is required
    rx_signature_mismatch: int = 0  # signed, but not with our key (forged, or another key)
    rx_replayed: int = 0  # correctly signed, but not newer than its stream's last, or too old
    rx_spoofed: int = 0  # a pinned system id from another address
    rx_foreign: int = 0  # parsed fine but nobody subscribed to that system id
    tx_messages: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # no destination known yet
    unknown_ids: dict[int, int] = field(default_factory=dict)

    @property
    def rx_bad_signature(self) -> int:
        """Every frame the signing check turned away, whatever the reason."""
        return self.rx_unsigned + self.rx_signature_mismatch + self.rx_replayed

    @property
    def rx_dropped(self) -> int:
        return self.rx_bad + self.rx_truncated + self.rx_unknown + self.rx_bad_signature + self.rx_spoofed


class _Codec(mavlink.MAVLink):
    """pymavlink's codec with the common case of its decode, its parse of a datagram and its
    pack done here (the telemetry burst and the setpoints are the commander's hot path).

    The generated ``decode`` recomputes, for every message with an array field, each field's
    offset as a sum over the ones before it (ODOMETRY, the pose at 30 Hz from every vehicle,
    has two 21-float covariances: 32.6 us a datagram through ``parse_buffer``). Here each
    message type's fields come out of the unpacked tuple by one item getter, the arrays and
    strings patched after it (ODOMETRY 11.2 us; 15.2 with a loop over the fields, computing
    the offsets once). Only well-formed unsigned MAVLink 2
    frames of known ids on a link without signing take this path; everything else (MAVLink 1,
    signed frames, a signing key set, unknown ids, bad lengths or CRCs) goes to the generated
    ``decode``, so errors and BAD_DATA are pymavlink's own; its signature check is replaced
    (``check_signature``) and a rejection's reason names why (unsigned, mismatch, replay)."""

    _fields: dict[int, _FieldPlan] = {}  # msgid -> how its fields come out of the unpacked tuple
    # msgid -> its fields in wire order, one getter for all (None: not all scalars)
    _scalars: dict[int, operator.attrgetter | None] = {}

    _signature_reject: str | None = None  # why check_signature last said no

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """MAVLink 2 signing's check in the order the protocol asks: the signature (SHA-256 of
        key + frame up to the timestamp, first 6 bytes) first; only a frame signed with our key
        may then be judged by its timestamp, and only an accepted one's timestamp is kept."""
        s = self.signing
        assert s.secret_key is not None
        digest = hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self._signature_reject = "mismatch"
            return False
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], srcSystem, srcComponent)  # (link id, system, component)
        last = s.stream_timestamps.get(stream)
        stale = timestamp + NEW_STREAM_WINDOW < s.timestamp if last is None else timestamp <= last
        if stale:
            self._signature_reject = "replay"
            return False
        s.stream_timestamps[stream] = timestamp
        s.timestamp = max(s.timestamp, timestamp)  # (our next send is stamped after it)
        return True

    def _decode_signed(self, msgbuf: bytearray) -> Any:
        self._signature_reject = None
        try:
            return super().decode(msgbuf)
        except mavlink.MAVError as e:
            if e.message != "Invalid signature":
                raise
            why = self._signature_reject or "unsigned"  # (not asked: no signature to check)
            raise mavlink.MAVError(f"Invalid signature ({why})") from None

    def decode(self, msgbuf: bytearray) -> Any:
        if self.signing.secret_key is not None:
            return self._decode_signed(msgbuf)
        if msgbuf[0] != mavlink.PROTOCOL_MARKER_V2 or msgbuf[2] & mavlink.MAVLINK_IFLAG_SIGNED \
                or msgbuf[1] != len(msgbuf) - 12:
            return super().decode(msgbuf)
        mid = msgbuf[7] | msgbuf[8] << 8 | msgbuf[9] << 16
        msgtype = mavlink.mavlink_map.get(mid)
        if msgtype is None:
            return super().decode(msgbuf)
        crc = msgbuf[-2] | msgbuf[-1] << 8
        body = msgbuf[1:-2]
        body.append(msgtype.crc_extra)
        if _crc(body) != crc:
            return super().decode(msgbuf)
        size = msgtype.unpacker.size
        payload = msgbuf[10:-2]
        if len(payload) < size:  # MAVLink 2 trims the payload's trailing zeros
            payload.extend(bytes(size - len(payload)))
        t = msgtype.unpacker.unpack(payload[:size])
        plan = self._fields.get(mid)
        if plan is None:
            plan = self._fields[mid] = _field_plan(msgtype, t)
        firsts, arrays, strings = plan
        values = list(firsts(t))
        for f, o, n in arrays:
            values[f] = list(t[o:o + n])
        for f in strings:
            values[f] = values[f].rstrip(b"\x00")
        msg = msgtype(*values)
        msg._signed = False
        msg._msgbuf = msgbuf
        msg._payload = msgbuf[6:-2]
        msg._crc = crc
        msg._header = mavlink.MAVLink_header(mid, msgbuf[2], msgbuf[3], msgbuf[1], msgbuf[4], msgbuf[5],
                                             msgbuf[6])
        return msg

    def parse_datagram(self, data: bytes) -> list[Any]:
        """The messages of one datagram, the parser empty before and after. The usual datagram,
        one whole MAVLink 2 frame without a signature, goes to ``decode`` directly, with the
        counters and BAD_DATA that pymavlink's byte-stream parser would give it (the parser
        itself cost 6 of the 20 us an ODOMETRY took); anything else goes through that parser."""
        if self.robust_parsing and len(data) > 12 and data[0] == mavlink.PROTOCOL_MARKER_V2 \
                and data[2] == 0 and data[1] + 12 == len(data) and not self.buf_len():
            self.total_bytes_received += len(data)
            self.total_packets_received += 1
            buf = bytearray(data)
            try:
                return [self.decode(buf)]
            except mavlink.MAVError as reason:
                self.total_receive_errors += 1
                return [mavlink.MAVLink_bad_data(buf, reason.message)]
        return self.parse_buffer(data) or []

    def pack(self, msg: Any) -> bytes:
        """``msg.pack(self)``: the same bytes, built here for unsigned messages of scalar fields
        (the setpoints; 6.0 -> 3.0 us), by pymavlink otherwise (arrays, strings, signing)."""
        kind = type(msg)
        mid = kind.id
        fields = self._scalars.get(mid, False)
        if fields is False:
            scalar = all(n == 1 for n in kind.lengths) and "s" not in kind.unpacker.format \
                and len(kind.lengths) > 1  # (attrgetter of one name gives no tuple)
            fields = self._scalars[mid] = operator.attrgetter(*kind.ordered_fieldnames) if scalar else None
        if fields is None or self.signing.sign_outgoing:
            return bytes(msg.pack(self))
        payload = kind.unpacker.pack(*fields(msg)).rstrip(b"\x00") or b"\x00"  # MAVLink 2 trims zeros
        frame = _HEADER.pack(mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, self.seq, self.srcSystem,
                             self.srcComponent, mid & 0xFFFF, mid >> 16) + payload
        return frame + _crc(frame[1:] + bytes((kind.crc_extra,))).to_bytes(2, "little")


def _field_plan(msgtype: Any, t: tuple) -> _FieldPlan:
    """``_Codec._fields``' entry of a message type, from one unpacked payload ``t`` (the struct
    format decides which items are strings, not the data): one getter of every field's first
    item, the arrays' (field, offset, length), the strings' fields (their NULs stripped)."""
    lengths = msgtype.lengths
    fields = [(sum(lengths[:o]), lengths[o]) for o in msgtype.orders]
    offsets = [o for o, _ in fields]
    firsts = operator.itemgetter(*offsets) if len(offsets) > 1 else lambda t, o=offsets[0]: (t[o],)
    strings = [f for f, (o, _) in enumerate(fields) if isinstance(t[o], bytes)]
    arrays = [(f, o, n) for f, (o, n) in enumerate(fields) if n != 1 and f not in strings]
    return firsts, arrays, strings


def new_codec(src_system: int = DEFAULT_SRC_SYSTEM, src_component: int = DEFAULT_SRC_COMPONENT) -> Any:
    """A pymavlink MAVLink 2 codec that reports bad input as BAD_DATA instead of raising."""
    mav = _Codec(None, srcSystem=src_system, srcComponent=src_component)
    mav.robust_parsing = True
    return mav


def _host_port(addr: tuple) -> str:
    return f"{addr[0]}:{addr[1]}"


def _reset_parser(mav: Any) -> None:
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, endpoint: MavEndpoint) -> None:
        self.endpoint = endpoint

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.endpoint._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.
        log.debug("%s: socket error %s", self.endpoint.address, exc)


class MavEndpoint:
    """One UDP socket + one MAVLink codec, demultiplexed by source system id.

    Create with :meth:`open`. ``subscribe(sysid, handler)`` registers ``handler(msg, addr)`` for a
    system (``None`` = every system); ``send(msg, sysid)`` packs through the codec (sequence
    numbers, signing) and sends to the address that system is pinned to (``peers``).
    """

    def __init__(self, address: Address, src_system: int, src_component: int) -> None:
        self.address = address
        self.mav = new_codec(src_system, src_component)
        self.stats = LinkStats()
        self.peers: dict[int, tuple[str, int]] = {}
        self._handlers: dict[int | None, list[MessageHandler]] = {}
        self._transport: asyncio.DatagramTransport | None = None
        self._remote: tuple[str, int] | None = None
        self.require_signing = False
        # taps(raw_message_bytes, incoming) see every accepted message and every send (tlog)
        self.taps: list[Callable[[bytes, bool], None]] = []
        self.repin_after = REPIN_AFTER
        self.clock: Callable[[], float] = time.monotonic
        self._heard: dict[int, float] = {}  # sysid -> when its pinned address last sent it
        self._foreign: dict[int, dict[tuple[str, int], int]] = {}  # sysid -> foreign address -> frames

    # ------------------------------------------------------------------ lifecycle
    @classmethod
    async def open(
        cls,
        url: str | Address,
        src_system: int = DEFAULT_SRC_SYSTEM,
        src_component: int = DEFAULT_SRC_COMPONENT,
    ) -> MavEndpoint:
        """Bind (udpin) or connect (udpout) the socket; raises LinkError with the cause."""
        addr = parse_address(url) if isinstance(url, str) else url
        ep = cls(addr, src_system, src_component)
        loop = asyncio.get_running_loop()
        try:
            if addr.mode == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(ep), local_addr=(addr.host, addr.port)
                )
            else:
                ep._remote = (addr.host, addr.port)
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(ep), local_addr=("0.0.0.0", 0)
                )
        except OSError as e:
            raise LinkError(f"{addr}: cannot open UDP socket: {e.strerror or e}") from e
        ep._transport = transport  # type: ignore[assignment]
        log.info("%s: open (local %s)", addr, ep.local_address)
        return ep

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")[:2]

    @property
    def closed(self) -> bool:
        return self._transport is None

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    # ------------------------------------------------------------------ subscriptions
    def subscribe(self, sysid: int | None, handler: MessageHandler) -> Callable[[], None]:
        """Register handler(msg, addr) for one source system (None = all); returns an unsubscribe."""
        self._handlers.setdefault(sysid, []).append(handler)

        def unsubscribe() -> None:
            lst = self._handlers.get(sysid, [])
            if handler in lst:
                lst.remove(handler)

        return unsubscribe

    # ------------------------------------------------------------------ receive
    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        try:
            msgs = self.mav.parse_datagram(data)
        except Exception as e:  # robust_parsing should prevent this; never let it escape
            st.rx_bad += 1
            log.debug("%s: parser raised %s", self.address, e)
            msgs = []
        if self.mav.buf_len() > 0:
            st.rx_truncated += 1
        _reset_parser(self.mav)
        for msg in msgs:
            self._dispatch(msg, addr)

    def _dispatch(self, msg: Any, addr: tuple[str, int]) -> None:
        st = self.stats
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" not in reason:
                st.rx_bad += 1
            elif "(replay)" in reason:
                st.rx_replayed += 1
            elif "(mismatch)" in reason:
                st.rx_signature_mismatch += 1
            else:
                st.rx_unsigned += 1
            return
        if isinstance(msg, mavlink.MAVLink_unknown):
            st.rx_unknown += 1
            buf = msg.data
            mid = int.from_bytes(bytes(buf[7:10]), "little") if buf[0] == 0xFD else int(buf[5])
            st.unknown_ids[mid] = st.unknown_ids.get(mid, 0) + 1
            return
        if self.require_signing and not getattr(msg, "_signed", False):
            # pymavlink accepts unknown ids and (with a callback) some unsigned ones: be strict
            st.rx_unsigned += 1
            return
        sysid = msg.get_srcSystem()
        pinned = self.peers.get(sysid)
        if pinned is not None and pinned != addr and not self._repin(sysid, pinned, addr, msg):
            st.rx_spoofed += 1
            return
        st.rx_messages += 1
        for tap in self.taps:
            tap(bytes(msg.get_msgbuf()), True)
        handlers = self._handlers.get(sysid, []) + self._handlers.get(None, [])
        if not handlers:
            st.rx_foreign += 1
            return
        if sysid not in self.peers:
            log.info("%s: system %d pinned to %s", self.address, sysid, _host_port(addr))
        self.peers[sysid] = addr
        self._heard[sysid] = self.clock()
        for h in list(handlers):
            try:
                h(msg, addr)
            except Exception:  # a handler bug must not kill the receive path
                log.exception("%s: handler failed on %s from %d", self.address, mtype, sysid)

    def _repin(self, sysid: int, pinned: tuple[str, int], addr: tuple[str, int], msg: Any) -> bool:
        """Whether a frame of ``sysid`` from ``addr``, not its pinned address, may be believed:
        only an autopilot's HEARTBEAT once the pinned address has been silent ``repin_after`` s,
        which moves the pin there; anything else is a spoof, logged once per address."""
        silent = self.clock() - self._heard.get(sysid, -float("inf"))
        if silent >= self.repin_after and msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
            log.warning("%s: system %d re-pinned from %s to %s (old address silent %.1f s)",
                        self.address, sysid, _host_port(pinned), _host_port(addr), silent)
            self.peers[sysid] = addr
            foreign = self._foreign.get(sysid)
            if foreign is not None:
                foreign.pop(addr, None)
            return True
        foreign = self._foreign.setdefault(sysid, {})
        if addr not in foreign:
            if len(foreign) >= MAX_FOREIGN:  # a spray from many ports: counted, not all remembered
                return False
            log.warning("%s: system %d spoofed from %s (pinned to %s): its frames are dropped",
                        self.address, sysid, _host_port(addr), _host_port(pinned))
        foreign[addr] = foreign.get(addr, 0) + 1
        return False

    def foreign_addresses(self, sysid: int) -> dict[tuple[str, int], int]:
        """Addresses that claimed ``sysid`` while it was pinned elsewhere, with the frames each
        sent (a copy; for the dashboard)."""
        return dict(self._foreign.get(sysid, {}))

    # ------------------------------------------------------------------ send
    def destination(self, sysid: int | None) -> tuple[str, int] | None:
        """Where a message for sysid goes: its pinned address, else the udpout remote."""
        if sysid is not None and sysid in self.peers:
            return self.peers[sysid]
        if self._remote is not None:
            return self._remote
        if sysid is None and len(self.peers) == 1:
            return next(iter(self.peers.values()))
        return None

    def send(self, msg: Any, sysid: int | None = None) -> bool:
        """Pack and send msg to sysid's address; False (counted) when no destination is known."""
        dest = self.destination(sysid)
        if dest is None or self._transport is None:
            self.stats.tx_dropped += 1
            return False
        buf = self.mav.pack(msg)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        self._transport.sendto(buf, dest)
        for tap in self.taps:
            tap(buf, False)
        self.stats.tx_messages += 1
        self.stats.tx_bytes += len(buf)
        return True

    def broadcast(self, msg: Any) -> int:
        """Send msg to every known peer (or the udpout remote); returns the number of sends."""
        dests = set(self.peers.values())
        if self._remote is not None:
            dests.add(self._remote)
        n = 0
        for d in dests:
            if self._transport is None:
                break
            buf = self.mav.pack(msg)
            self.mav.seq = (self.mav.seq + 1) % 256
            self._transport.sendto(buf, d)
            for tap in self.taps:
                tap(buf, False)
            self.stats.tx_messages += 1
            self.stats.tx_bytes += len(buf)
            n += 1
        return n

    def send_raw(self, data: bytes, dest: tuple[str, int]) -> None:
        """Send raw bytes (tests and fault injection)."""
        if self._transport is not None:
            self._transport.sendto(data, dest)
