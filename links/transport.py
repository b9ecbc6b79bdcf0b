"""Asyncio UDP MAVLink 2 endpoints on pymavlink's generated codec.

One :class:`MavEndpoint` owns one UDP socket and one pymavlink ``MAVLink`` codec object. It is
either a per-vehicle link (PX4 SITL API port, ``udpin://0.0.0.0:14540``) or a shared one that
many vehicles talk to (the 14550 GCS convention); either way incoming messages are
demultiplexed by source system id to the subscribers of that id, and replies to a system go to
the address it is pinned to (below).

Every datagram is parsed on its own (UDP preserves message boundaries): garbage, truncated,
bad-CRC, badly signed and unknown-id packets are counted in :class:`LinkStats` and dropped, never
raised, so a hostile or noisy link cannot take the commander down. The endpoint splits a
datagram into frames itself (a search for the next magic byte, not pymavlink's byte-by-byte
parser: 213 us for 1400 bytes of garbage) and checks each frame's CRC, signing flag and source
before decoding it, so what is dropped costs a header and a CRC, not a decode. A datagram from an
address no vehicle of the endpoint is pinned to (a stranger) is read only as long as its frames
are taken: after the first it drops, the rest is counted unparsed (``rx_unparsed``); a flood of
frames from a stranger costs one frame's work.

A system id with a subscriber of its own (a vehicle) is pinned to the address (host, port) it
was first heard from; other ids are never pinned, so no reply or heartbeat ever goes to whoever
sent them (``rx_foreign``; link-wide subscribers, such as discovery, may still see them). Anyone
can put any system id in a MAVLink header, so a frame carrying a pinned id from another address
is dropped before any subscriber sees it (``LinkStats.rx_spoofed``, one WARNING per id and
address, the address listed by :meth:`MavEndpoint.foreign_addresses`), and the commander never
learns that address as a destination. A vehicle that really moved (PX4 restarted on a new port) is re-pinned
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
import math
import operator
import socket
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
MAX_TAINTED = 1024  # strangers remembered as never to be a vehicle's new address
NEW_STREAM_WINDOW = 6_000_000  # 10 us units: a new signed stream may be up to a minute behind us
_V1, _V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_MAP = mavlink.mavlink_map
_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in _MAP.items()}  # (the CRC's last byte per id)
_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT


def _x25(buf: bytes) -> int:
    return mavlink.x25crc(buf).crc


# MAVLink's CRC through the accelerated function pymavlink's x25crc wraps (fastcrc, one of its
# requirements; 0.12 against 1.1 us for a setpoint frame), its own class where that is missing
_crc = getattr(mavlink, "mcrf4xx", None) or _x25


class LinkError(Exception):
    """A connection string that cannot be used, or a send with no known destination."""


UDP_MODES = ("udpin", "udpout")
STREAM_MODES = ("serial", "tcp", "tcpin")  # byte streams (links.stream): no datagram boundaries
DEFAULT_BAUD = 57600  # a SiK telemetry radio's serial rate (MAVSDK's default too)
MAX_BAUD = 12_000_000
_FORMS = ("udpin://HOST:PORT, udpout://HOST:PORT, tcp://HOST:PORT, tcpin://HOST:PORT, "
          "serial:///DEV[:BAUD] or /DEV[:BAUD]")
_ALIASES = {"udp": "udpin", "tcpout": "tcp", "serial_flowcontrol": "serial"}  # MAVSDK's other spellings


@dataclass(frozen=True)
class Address:
    """A parsed connection string. UDP and TCP: ``host``/``port``; serial: ``host`` is the device
    path and ``port`` the baud rate (one shape, so every address is a (str, int) pair)."""

    mode: str  # "udpin" | "udpout" | "tcp" | "tcpin" | "serial"
    host: str
    port: int

    @property
    def stream(self) -> bool:
        """A byte stream (serial, TCP): frames must be found in it, not read one a datagram."""
        return self.mode in STREAM_MODES

    @property
    def baud(self) -> int | None:
        return self.port if self.mode == "serial" else None

    def __str__(self) -> str:
        if self.mode == "serial":
            return f"serial://{self.host}:{self.port}"
        return f"{self.mode}://{self.host}:{self.port}"


def parse_address(url: str) -> Address:
    """Parse a connection string as MAVSDK and pymavlink users write them: ``udpin://``,
    ``udpout://`` (``udp://`` is ``udpin``), ``tcp://HOST:PORT`` (a client; ``tcpout://`` too),
    ``tcpin://HOST:PORT`` (a server), ``serial:///dev/ttyUSB0:57600`` and the bare
    ``/dev/ttyACM0:115200`` (pymavlink's ``/dev/ttyACM0,115200`` too; the baud rate defaults to
    57600). pymavlink's ``udpin:HOST:PORT`` (one colon, no slashes) is accepted for every scheme.
    Anything else raises LinkError naming the problem in one line."""
    if not isinstance(url, str) or not url.strip():
        raise LinkError(f"connection string {url!r}: empty; expected one of {_FORMS}")
    url = url.strip()
    if url.startswith("/"):
        return _serial(url, url)
    scheme, sep, rest = url.partition("://")
    if not sep:  # pymavlink's "udpin:0.0.0.0:14550", "tcp:localhost:5760"
        scheme, sep, rest = url.partition(":")
        if not sep or scheme.lower() not in (*UDP_MODES, *STREAM_MODES, *_ALIASES):
            raise LinkError(f"connection string {url!r}: expected one of {_FORMS}")
    scheme = _ALIASES.get(scheme.lower(), scheme.lower())
    if scheme == "serial":
        if not rest.startswith("/"):
            raise LinkError(f"connection string {url!r}: serial needs an absolute device path "
                            "(serial:///dev/ttyUSB0:57600)")
        return _serial(url, rest)
    if scheme not in (*UDP_MODES, "tcp", "tcpin"):
        raise LinkError(f"connection string {url!r}: unsupported scheme {scheme!r} "
                        "(udpin, udpout, tcp, tcpin, serial)")
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise LinkError(f"connection string {url!r}: missing port")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"connection string {url!r}: bad port {port_s!r}") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"connection string {url!r}: port {port} out of range")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]  # an IPv6 literal
    if "/" in host or " " in host:
        raise LinkError(f"connection string {url!r}: bad host {host!r}")
    listens = scheme in ("udpin", "tcpin")
    if not host:
        host = "0.0.0.0" if listens else "127.0.0.1"
    if not listens and port == 0:
        raise LinkError(f"connection string {url!r}: {scheme} needs a destination port")
    return Address(scheme, host, port)


def _serial(url: str, rest: str) -> Address:
    """``/dev/X[:BAUD]`` or ``/dev/X[,BAUD]`` (a device path never holds ':' or ',' on Linux)."""
    cut = max(rest.rfind(":"), rest.rfind(","))
    device, baud_s = (rest[:cut], rest[cut + 1:]) if cut >= 0 else (rest, "")
    if device in ("", "/") or device.endswith("/"):
        raise LinkError(f"connection string {url!r}: missing serial device path")
    if not baud_s:
        if cut >= 0:
            raise LinkError(f"connection string {url!r}: missing baud rate after {rest[cut]!r}")
        return Address("serial", device, DEFAULT_BAUD)
    try:
        baud = int(baud_s)
    except ValueError:
        raise LinkError(f"connection string {url!r}: bad baud rate {baud_s!r}") from None
    if not 50 <= baud <= MAX_BAUD:
        raise LinkError(f"connection string {url!r}: baud rate {baud} out of range (50..{MAX_BAUD})")
    return Address("serial", device, baud)


@dataclass
class LinkStats:
    """Counters of one endpoint; everything dropped is counted by reason."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0  # garbage, bad CRC, bad length, bad prefix
    rx_truncated: int = 0  # bytes left over at the end of a datagram (of a stream: when it ended)
    rx_bad_bytes: int = 0  # a stream's bytes skipped to find the next frame (serial noise, garbage)
    rx_unknown: int = 0  # message ids the common dialect does not know (PX4 development dialect)
    rx_unsigned: int = 0  # unsigned (MAVLink 1 or 2) while signing is required
    rx_signature_mismatch: int = 0  # signed, but not with our key (forged, or another key)
    rx_replayed: int = 0  # correctly signed, but not newer than its stream's last, or too old
    rx_spoofed: int = 0  # a pinned system id from another address
    rx_foreign: int = 0  # a system id with no subscriber of its own (never pinned, never answered)
    rx_unparsed: int = 0  # a stranger's datagram's rest, after its first dropped frame (not parsed)
    tx_messages: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # no destination known yet, or the socket refused the datagram
    unknown_ids: dict[int, int] = field(default_factory=dict)

    @property
    def rx_bad_signature(self) -> int:
        """Every frame the signing check turned away, whatever the reason."""
        return self.rx_unsigned + self.rx_signature_mismatch + self.rx_replayed

    @property
    def rx_dropped(self) -> int:
        """Frames turned away (a foreign id's frames are not: link-wide subscribers may see them)."""
        return self.rx_bad + self.rx_truncated + self.rx_unknown + self.rx_bad_signature + self.rx_spoofed


class _Codec(mavlink.MAVLink):
    """pymavlink's codec with the common case of its decode and its pack done here (the
    telemetry burst and the setpoints are the commander's hot path; the endpoint splits the
    datagrams into frames).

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
        return self.unpack_checked(msgbuf, mid, msgtype, crc)

    def unpack_checked(self, msgbuf: bytearray, mid: int, msgtype: Any, crc: int) -> Any:
        """The message of one unsigned MAVLink 2 frame whose length and CRC are already checked
        (``decode``'s common case, and the endpoint's, which checked them before deciding to
        decode)."""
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


READ_BATCH = 32  # datagrams read per wake-up of a socket


class _Socket:
    """A non-blocking UDP socket read from the event loop's reader callback, up to READ_BATCH
    datagrams per wake-up: asyncio's datagram transport reads one datagram per wake-up, 42 us
    of CPU a datagram at 20,000 a second against 14 here (the selector's round trip per
    datagram); a flood must cost what its datagrams cost, not a loop pass each."""

    def __init__(self, endpoint: MavEndpoint, sock: socket.socket, loop: asyncio.AbstractEventLoop) -> None:
        self.endpoint, self.sock, self.loop = endpoint, sock, loop
        sock.setblocking(False)
        loop.add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        sock, received = self.sock, self.endpoint._on_datagram
        for _ in range(READ_BATCH):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # an ICMP error reported on the socket: nothing to read
                log.debug("%s: socket error %s", self.endpoint.address, exc)
                return
            received(data, addr)

    def sendto(self, data: bytes, dest: tuple[str, int]) -> bool:
        try:
            self.sock.sendto(data, dest)
        except OSError as exc:  # a full send buffer, an unreachable host: one datagram lost
            log.debug("%s: send to %s failed: %s", self.endpoint.address, _host_port(dest), exc)
            return False
        return True

    def get_extra_info(self, name: str) -> Any:
        return self.sock.getsockname() if name == "sockname" else None

    def close(self) -> None:
        self.loop.remove_reader(self.sock.fileno())
        self.sock.close()


def _udp_socket(host: str, port: int) -> socket.socket:
    family, kind, proto, _, where = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM,
                                                       flags=socket.AI_PASSIVE)[0]
    sock = socket.socket(family, kind, proto)
    try:
        # The receive buffer stays the system's (~208 KB, ~270 small datagrams): a deeper one
        # (1 MiB was tried: no kernel drops under a 5000/s fuzz) lets a flood queue ahead of the
        # vehicles' frames while the loop is short of CPU, and a pose that waited there looks
        # fresh on arrival (its age counts from then); a full buffer drops instead, which the
        # telemetry's age shows.
        sock.bind(where)
    except OSError:
        sock.close()
        raise
    return sock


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
        self._trusted: frozenset[tuple[str, int]] = frozenset()  # the addresses in peers
        self._handlers: dict[int | None, list[MessageHandler]] = {}
        self._wants: dict[MessageHandler, frozenset[int] | None] = {}  # link-wide handler -> its ids
        self._wanted_ids: frozenset[int] | None = frozenset()  # their union (None: every id)
        self._transport: _Socket | None = None
        self._remote: tuple[str, int] | None = None
        self.require_signing = False
        # taps(raw_message_bytes, incoming) see every accepted message and every send (tlog)
        self.taps: list[Callable[[bytes, bool], None]] = []
        self.repin_after = REPIN_AFTER
        self.on_pin: list[Callable[[int, tuple[str, int]], None]] = []  # (sysid, address) once (re-)pinned
        self.clock: Callable[[], float] = time.monotonic
        self._heard: dict[int, float] = {}  # sysid -> when its pinned address last sent it
        self._foreign: dict[int, dict[tuple[str, int], int]] = {}  # sysid -> foreign address -> frames
        # strangers that sent garbage or another system's frames: never re-pinned to (oldest out first)
        self._tainted: dict[tuple[str, int], None] = {}

    # ------------------------------------------------------------------ lifecycle
    @classmethod
    async def open(
        cls,
        url: str | Address,
        src_system: int = DEFAULT_SRC_SYSTEM,
        src_component: int = DEFAULT_SRC_COMPONENT,
    ) -> MavEndpoint:
        """Bind (udpin) or connect (udpout) the socket, or open the byte stream (serial, tcp,
        tcpin: links.stream); raises LinkError with the cause."""
        addr = parse_address(url) if isinstance(url, str) else url
        ep = cls(addr, src_system, src_component)
        if addr.stream:
            from links.stream import open_stream

            ep._transport = await open_stream(ep, addr)  # type: ignore[assignment]
            log.info("%s: open", addr)
            return ep
        loop = asyncio.get_running_loop()
        try:
            if addr.mode == "udpin":
                sock = _udp_socket(addr.host, addr.port)
            else:
                ep._remote = (addr.host, addr.port)
                sock = _udp_socket("0.0.0.0", 0)
        except OSError as e:
            raise LinkError(f"{addr}: cannot open UDP socket: {e.strerror or e}") from e
        ep._transport = _Socket(ep, sock, loop)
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
    def subscribe(self, sysid: int | None, handler: MessageHandler,
                  msgids: frozenset[int] | None = None) -> Callable[[], None]:
        """Register handler(msg, addr) for one source system (None = all); returns an unsubscribe.
        A system's own subscriber pins it to its address. ``msgids`` (link-wide handlers only):
        the message ids it wants from systems without a subscriber of their own; the others are
        never decoded for it."""
        self._handlers.setdefault(sysid, []).append(handler)
        if sysid is None:
            self._wants[handler] = msgids
            self._union_wants()

        def unsubscribe() -> None:
            lst = self._handlers.get(sysid, [])
            if handler in lst:
                lst.remove(handler)
            if sysid is None and handler not in lst:
                self._wants.pop(handler, None)
                self._union_wants()

        return unsubscribe

    def _union_wants(self) -> None:
        wants = list(self._wants.values())
        self._wanted_ids = None if None in wants else frozenset().union(*wants)

    def _pin(self, sysid: int, addr: tuple[str, int]) -> None:
        self.peers[sysid] = addr
        self._trusted = frozenset(self.peers.values())
        for cb in list(self.on_pin):
            try:
                cb(sysid, addr)
            except Exception:
                log.exception("%s: on_pin callback failed for system %d", self.address, sysid)

    # ------------------------------------------------------------------ receive
    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        """Split one datagram into frames and judge each (``_frame``); bytes between frames are
        one ``rx_bad`` per run, a frame running past the end ``rx_truncated``. A stranger's
        datagram stops at its first frame that is not taken, or at the first of another system
        than its first frame's (the rest counted ``rx_unparsed``): a stranger's datagram costs one
        frame's work, or one system's frames' headers and CRCs."""
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        self.mav.total_bytes_received += len(data)
        trusted = addr in self._trusted
        first: int | None = None  # a stranger's first frame's system id
        i, n = 0, len(data)
        try:
            while i < n:
                b = data[i]
                if b == _V2:
                    if n - i < 12:
                        st.rx_truncated += 1
                        self._taint(addr)
                        return
                    total = data[i + 1] + (25 if data[i + 2] & 1 else 12)
                elif b == _V1:
                    if n - i < 8:
                        st.rx_truncated += 1
                        self._taint(addr)
                        return
                    total = data[i + 1] + 8
                else:  # garbage up to the next magic byte: one bad run
                    st.rx_bad += 1
                    self.mav.total_receive_errors += 1
                    self._taint(addr)
                    j2, j1 = data.find(b"\xfd", i + 1), data.find(b"\xfe", i + 1)
                    j = j1 if j2 < 0 else j2 if j1 < 0 else min(j1, j2)
                    if j < 0:
                        return
                    if not trusted:
                        st.rx_unparsed += 1
                        return
                    i = j
                    continue
                if i + total > n:
                    st.rx_truncated += 1
                    self._taint(addr)
                    return
                if not trusted:  # a stranger's datagram speaks for one system, or is not read on
                    sysid = data[i + 5] if b == _V2 else data[i + 3]
                    if first is None:
                        first = sysid
                    elif sysid != first:
                        st.rx_unparsed += 1
                        self._taint(addr)
                        return
                frame = data if total == n else data[i:i + total]
                i += total
                if self._frame(frame, addr):
                    trusted = trusted or addr in self._trusted
                elif not trusted:
                    if i < n:
                        st.rx_unparsed += 1
                    return
        except Exception as e:  # a parser or handler bug must not kill the receive path
            st.rx_bad += 1
            log.debug("%s: datagram from %s raised %s", self.address, _host_port(addr), e)

    def _frame(self, frame: bytes, addr: tuple[str, int]) -> bool:
        """One whole frame: dropped before its decode when its id is unknown, its CRC wrong, its
        signature missing where one is required, its system pinned to another address, or its
        system nobody's and its id wanted by no link-wide handler; decoded and dispatched
        otherwise. Whether it was taken (a foreign frame nobody wants counts as taken: it says
        nothing about the datagram's other frames)."""
        st = self.stats
        if frame[0] == _V2:
            flags = frame[2]
            if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:  # (an incompatibility flag MAVLink 2 has not defined)
                st.rx_bad += 1
                self._taint(addr)
                return False
            hdr, mid, sysid, signed = 10, frame[7] | frame[8] << 8 | frame[9] << 16, frame[5], flags & 1
        else:
            hdr, mid, sysid, signed = 6, frame[5], frame[3], 0
        msgtype = _MAP.get(mid)
        if msgtype is None:
            st.rx_unknown += 1
            st.unknown_ids[mid] = st.unknown_ids.get(mid, 0) + 1
            self._taint(addr)
            return False
        end = hdr + frame[1]
        if _crc(frame[1:end] + _EXTRA[mid]) != frame[end] | frame[end + 1] << 8:
            st.rx_bad += 1
            self.mav.total_receive_errors += 1
            self._taint(addr)
            return False
        if self.require_signing and not signed:
            st.rx_unsigned += 1
            self._taint(addr)
            return False
        pinned = self.peers.get(sysid)
        if pinned is not None and pinned != addr and not signed:
            silent = self.clock() - self._heard.get(sysid, -math.inf) >= self.repin_after
            may_repin = silent and addr not in self._tainted
            if not (mid == _HEARTBEAT and may_repin):
                st.rx_spoofed += 1
                self._note_spoof(sysid, pinned, addr)
                return may_repin  # (read on only where the datagram may hold the HEARTBEAT that re-pins)
        own = self._handlers.get(sysid)
        wanted = self._wanted_ids
        if not own and wanted is not None and mid not in wanted:
            st.rx_foreign += 1
            self._taint(addr)
            return True
        mav = self.mav
        mav.total_packets_received += 1
        buf = bytearray(frame)
        try:
            if signed or hdr == 6 or mav.signing.secret_key is not None:
                msg = mav.decode(buf)
            else:
                msg = mav.unpack_checked(buf, mid, msgtype, frame[end] | frame[end + 1] << 8)
        except (mavlink.MAVError, struct.error, TypeError, ValueError) as reason:
            mav.total_receive_errors += 1
            msg = mavlink.MAVLink_bad_data(buf, str(getattr(reason, "message", reason)))
        return self._dispatch(msg, addr)

    def _dispatch(self, msg: Any, addr: tuple[str, int]) -> bool:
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
            self._taint(addr)
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):
            st.rx_unknown += 1
            buf = msg.data
            mid = int.from_bytes(bytes(buf[7:10]), "little") if buf[0] == 0xFD else int(buf[5])
            st.unknown_ids[mid] = st.unknown_ids.get(mid, 0) + 1
            return False
        if self.require_signing and not getattr(msg, "_signed", False):
            # pymavlink accepts unknown ids and (with a callback) some unsigned ones: be strict
            st.rx_unsigned += 1
            return False
        sysid = msg.get_srcSystem()
        pinned = self.peers.get(sysid)
        if pinned is not None and pinned != addr and not self._repin(sysid, pinned, addr, msg):
            st.rx_spoofed += 1
            return False
        own = self._handlers.get(sysid)
        handlers = (own or []) + self._handlers.get(None, [])
        if not own:  # nobody's system: link-wide handlers see it, it is never pinned nor answered
            st.rx_foreign += 1
            self._taint(addr)
            handlers = [h for h in handlers if (ids := self._wants.get(h)) is None or msg.get_msgId() in ids]
        if not handlers:
            return True
        st.rx_messages += 1
        for tap in self.taps:
            tap(bytes(msg.get_msgbuf()), True)
        if own:
            if sysid not in self.peers:
                log.info("%s: system %d pinned to %s", self.address, sysid, _host_port(addr))
                self._pin(sysid, addr)
            self._heard[sysid] = self.clock()
        for h in list(handlers):
            try:
                h(msg, addr)
            except Exception:  # a handler bug must not kill the receive path
                log.exception("%s: handler failed on %s from %d", self.address, mtype, sysid)
        return True

    def _repin(self, sysid: int, pinned: tuple[str, int], addr: tuple[str, int], msg: Any) -> bool:
        """Whether a frame of ``sysid`` from ``addr``, not its pinned address, may be believed:
        only an autopilot's HEARTBEAT once the pinned address has been silent ``repin_after`` s,
        from an address that never sent garbage nor another system's frames (a flood can make a
        vehicle silent: its frames lost in a full socket buffer), which moves the pin there;
        anything else is a spoof, logged once per address."""
        silent = self.clock() - self._heard.get(sysid, -float("inf"))
        if silent >= self.repin_after and msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS \
                and addr not in self._tainted:
            log.warning("%s: system %d re-pinned from %s to %s (old address silent %.1f s)",
                        self.address, sysid, _host_port(pinned), _host_port(addr), silent)
            self._pin(sysid, addr)
            foreign = self._foreign.get(sysid)
            if foreign is not None:
                foreign.pop(addr, None)
            return True
        self._note_spoof(sysid, pinned, addr)
        return False

    def _taint(self, addr: tuple[str, int]) -> None:
        """Remember a stranger that sent garbage or frames of a system other than a vehicle's:
        whatever it claims later, it is not a vehicle that moved."""
        if addr in self._trusted or addr in self._tainted:
            return
        if len(self._tainted) >= MAX_TAINTED:
            self._tainted.pop(next(iter(self._tainted)))
        self._tainted[addr] = None

    def _note_spoof(self, sysid: int, pinned: tuple[str, int], addr: tuple[str, int]) -> None:
        """Remember (up to MAX_FOREIGN addresses per id) and warn once per address."""
        foreign = self._foreign.setdefault(sysid, {})
        if addr not in foreign:
            if len(foreign) >= MAX_FOREIGN:  # a spray from many ports: counted, not all remembered
                return
            log.warning("%s: system %d spoofed from %s (pinned to %s): its frames are dropped",
                        self.address, sysid, _host_port(addr), _host_port(pinned))
        foreign[addr] = foreign.get(addr, 0) + 1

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
        if not self._transport.sendto(buf, dest):
            self.stats.tx_dropped += 1
            return False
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
            if not self._transport.sendto(buf, d):
                self.stats.tx_dropped += 1
                continue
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
