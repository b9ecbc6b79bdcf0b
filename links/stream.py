"""MAVLink over byte streams: a serial port (a telemetry radio, a flight controller's UART) or TCP.

A stream has no datagram boundaries: :class:`FrameSplitter` finds whole MAVLink frames in the
bytes as they arrive, checks each frame's CRC before it is taken as a frame (a stray magic byte in
noise is not a frame, and its "length" must not swallow the real frames after it), skips garbage
byte by byte until it finds the next frame, and counts what it skipped (``rx_bad`` per run,
``rx_bad_bytes`` per byte). Every frame it finds goes through the endpoint's own per-frame check
(``MavEndpoint._frame``: unknown id, CRC, signing, pinning) exactly as a UDP frame does, so the
defences, the counters and the .tlog taps are the UDP link's.

Addresses: a serial link has one (the device and its baud rate), a TCP client one (the server),
a TCP server one per accepted connection (the peer), so many vehicles on one radio or one mesh
are demultiplexed by system id as on a shared UDP port, and a tcpin client pins its ids as a UDP
sender does. (A UDP stranger's datagram is read only up to its first bad frame; a stream cannot
be cut like that, every frame of it is judged on its own.)

A serial device that is missing at open is a LinkError naming it. A device that goes away in
flight (a radio unplugged, a pseudo-terminal closed), or a TCP peer that goes away, is logged
once and reopened every RECONNECT_EVERY s; meanwhile sends are dropped and counted, and the
vehicles' telemetry ages as over a dead radio. Writes never queue more than SEND_BACKLOG seconds
of the link's bytes: a setpoint that would wait longer is stale on arrival, it is dropped instead.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import serial
import serial_asyncio_fast
from pymavlink.dialects.v20 import common as mavlink

from links.transport import Address, LinkError, LinkStats

if TYPE_CHECKING:
    from links.transport import MavEndpoint

log = logging.getLogger(__name__)

RECONNECT_EVERY = 0.5  # s between attempts to reopen a lost serial device or TCP peer
SEND_BACKLOG = 0.5  # s of the link's bytes the write buffer may hold before sends are dropped
TCP_BACKLOG_BYTES = 256 * 1024  # the same bound for TCP (no baud rate to measure it in)
_V1, _V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_MAP = mavlink.mavlink_map
_crc = getattr(mavlink, "mcrf4xx", None) or (lambda buf: mavlink.x25crc(buf).crc)
_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in _MAP.items()}


class FrameSplitter:
    """Whole MAVLink 1/2 frames out of a byte stream, resynchronising after garbage.

    A candidate frame (magic byte, then a length) of a known id is a frame only when its CRC
    holds; otherwise its magic byte is garbage and the search goes on from the next byte. A
    candidate of an unknown id (no CRC_EXTRA to check it) is a frame when the next byte is a magic
    byte or the end of what arrived: a frame of a dialect we do not know is counted by the
    endpoint (``rx_unknown``), not mistaken for garbage, and random bytes rarely pass."""

    def __init__(self, stats: LinkStats) -> None:
        self.stats = stats
        self.buf = bytearray()
        self._in_garbage = False

    def _skip(self, n: int) -> None:
        if not self._in_garbage:
            self.stats.rx_bad += 1
            self._in_garbage = True
        self.stats.rx_bad_bytes += n

    def feed(self, data: bytes) -> list[bytes]:
        """The frames completed by ``data`` (a partial frame waits for the next call)."""
        buf = self.buf
        buf += data
        out: list[bytes] = []
        i, n = 0, len(buf)
        while i < n:
            b = buf[i]
            if b != _V2 and b != _V1:
                j2, j1 = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
                j = j1 if j2 < 0 else j2 if j1 < 0 else min(j1, j2)
                j = n if j < 0 else j
                self._skip(j - i)
                i = j
                continue
            if n - i < 3:
                break
            if b == _V2:
                flags = buf[i + 2]
                if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:  # no such MAVLink 2 frame
                    self._skip(1)
                    i += 1
                    continue
                hdr, total = 10, buf[i + 1] + (25 if flags & 1 else 12)
            else:
                hdr, total = 6, buf[i + 1] + 8
            if n - i < total:
                break
            mid = (buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16) if b == _V2 else buf[i + 5]
            end = i + hdr + buf[i + 1]
            extra = _EXTRA.get(mid)
            if extra is not None:
                ok = _crc(bytes(buf[i + 1:end]) + extra) == buf[end] | buf[end + 1] << 8
            else:
                ok = i + total == n or buf[i + total] in (_V1, _V2)
            if not ok:
                self._skip(1)
                i += 1
                continue
            out.append(bytes(buf[i:i + total]))
            self._in_garbage = False
            i += total
        del buf[:i]
        return out

    def reset(self) -> None:
        """The connection ended: a partial frame left over is truncated, not garbage."""
        if self.buf:
            self.stats.rx_truncated += 1
        self.buf.clear()
        self._in_garbage = False


class _Connection(asyncio.Protocol):
    """One byte stream (a serial port, a TCP connection) of a :class:`StreamTransport`."""

    def __init__(self, owner: StreamTransport, addr: tuple[str, int]) -> None:
        self.owner, self.addr = owner, addr
        self.splitter = FrameSplitter(owner.endpoint.stats)
        self.transport: asyncio.WriteTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        if self.addr == ("", 0):  # a TCP server's connection learns its peer here
            peer = transport.get_extra_info("peername")
            self.addr = (str(peer[0]), int(peer[1])) if peer else ("?", 0)
        self.owner._up(self)

    def data_received(self, data: bytes) -> None:
        ep = self.owner.endpoint
        st = ep.stats
        st.rx_datagrams += 1  # (reads of the stream)
        st.rx_bytes += len(data)
        ep.mav.total_bytes_received += len(data)
        try:
            frames = self.splitter.feed(data)
        except Exception as e:  # a splitter bug must not kill the receive path
            st.rx_bad += 1
            self.splitter.buf.clear()
            log.debug("%s: stream bytes raised %s", ep.address, e)
            return
        for frame in frames:
            try:
                ep._frame(frame, self.addr)
            except Exception as e:  # (as on UDP: a parser or handler bug drops one frame)
                st.rx_bad += 1
                log.debug("%s: frame from %s raised %s", ep.address, self.addr, e)

    def connection_lost(self, exc: Exception | None) -> None:
        self.splitter.reset()
        self.transport = None
        self.owner._down(self, exc)

    def write(self, data: bytes, backlog: int) -> bool:
        t = self.transport
        if t is None or t.is_closing() or t.get_write_buffer_size() > backlog:
            return False
        t.write(data)
        return True


class _QuietSerialTransport(serial_asyncio_fast.SerialTransport):
    """The library's transport, with a device lost on write reported as one log line and a
    connection_lost, not a traceback through the loop's exception handler."""

    def _fatal_error(self, exc: BaseException, message: str = "Fatal error on serial transport") -> None:
        log.debug("%s: %s", message, exc)
        self._abort(exc)


class StreamTransport(abc.ABC):
    """What MavEndpoint sends through (``sendto``/``get_extra_info``/``close``, as its UDP
    socket), over one or more byte streams that it reopens when they are lost."""

    def __init__(self, endpoint: MavEndpoint, address: Address) -> None:
        self.endpoint, self.address = endpoint, address
        self.loop = asyncio.get_running_loop()
        self.conns: dict[tuple[str, int], _Connection] = {}
        self.backlog = TCP_BACKLOG_BYTES
        self.closed = False
        self.drops = 0  # (connections lost so far)
        self._reconnect: asyncio.Task | None = None
        self.on_state: list[Callable[[bool], None]] = []  # (up) whenever the stream comes or goes

    # -- what the endpoint calls
    def sendto(self, data: bytes, dest: tuple[str, int]) -> bool:
        conn = self.conns.get(dest)
        if conn is None and len(self.conns) == 1 and self.address.mode != "tcpin":
            conn = next(iter(self.conns.values()))
        return conn is not None and conn.write(data, self.backlog)

    def get_extra_info(self, name: str) -> Any:
        return (self.address.host, self.address.port) if name == "sockname" else None

    def close(self) -> None:
        self.closed = True
        if self._reconnect is not None:
            self._reconnect.cancel()
        for c in list(self.conns.values()):
            if c.transport is not None:
                c.transport.close()
        self.conns.clear()

    @property
    def up(self) -> bool:
        return bool(self.conns)

    # -- connections
    def _up(self, conn: _Connection) -> None:
        self.conns[conn.addr] = conn
        for cb in list(self.on_state):
            cb(True)

    def _down(self, conn: _Connection, exc: Exception | None) -> None:
        if self.conns.get(conn.addr) is conn:
            del self.conns[conn.addr]
        if self.closed:
            return
        self.drops += 1
        why = f": {exc}" if exc else ""
        log.warning("%s: %s lost%s; reopening every %g s", self.address, _peer(conn.addr), why,
                    RECONNECT_EVERY)
        for cb in list(self.on_state):
            cb(False)
        if self.address.mode != "tcpin" and self._reconnect is None:
            self._reconnect = self.loop.create_task(self._reopen())

    async def _reopen(self) -> None:
        try:
            while not self.closed:
                await asyncio.sleep(RECONNECT_EVERY)
                try:
                    await self.connect()
                except LinkError as e:
                    log.debug("%s: still away (%s)", self.address, e)
                    continue
                log.warning("%s: back", self.address)
                return
        finally:
            self._reconnect = None

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the device or connection (each stream kind its own way); LinkError if it cannot."""


def _peer(addr: tuple[str, int]) -> str:
    return f"{addr[0]}:{addr[1]}"


class SerialStream(StreamTransport):
    """A serial device (pyserial-asyncio-fast): a telemetry radio, a flight controller's UART."""

    def __init__(self, endpoint: MavEndpoint, address: Address) -> None:
        super().__init__(endpoint, address)
        self.backlog = max(64, int(address.port / 10 * SEND_BACKLOG))  # 8N1: 10 bits a byte

    async def connect(self) -> None:
        a = self.address
        try:
            port = serial.Serial(a.host, a.port, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkError(f"{a}: cannot open serial device {a.host}: {_reason(e)}") from None
        conn = _Connection(self, (a.host, a.port))
        _QuietSerialTransport(self.loop, conn, port)


class TcpClientStream(StreamTransport):
    """``tcp://HOST:PORT``: one connection to a server (a SITL's TCP port, a radio's TCP bridge)."""

    async def connect(self) -> None:
        a = self.address
        try:
            await self.loop.create_connection(lambda: _Connection(self, (a.host, a.port)), a.host, a.port)
        except OSError as e:
            raise LinkError(f"{a}: cannot connect: {e.strerror or e}") from None


class TcpServerStream(StreamTransport):
    """``tcpin://HOST:PORT``: a server; every connection is a source of its own (its own address
    to pin system ids to), as a UDP sender is."""

    server: asyncio.AbstractServer | None = None

    async def connect(self) -> None:
        a = self.address
        try:
            self.server = await self.loop.create_server(lambda: _Connection(self, ("", 0)), a.host, a.port)
        except OSError as e:
            raise LinkError(f"{a}: cannot listen: {e.strerror or e}") from None

    def get_extra_info(self, name: str) -> Any:
        if name == "sockname" and self.server is not None and self.server.sockets:
            return self.server.sockets[0].getsockname()[:2]
        return super().get_extra_info(name)

    def close(self) -> None:
        super().close()
        if self.server is not None:
            self.server.close()
            self.server = None


def _reason(e: BaseException) -> str:
    """The cause in a few words (pyserial's own text repeats the path and the errno)."""
    args = getattr(e, "args", ())
    if args and isinstance(args[0], int) and args[0] > 0:
        return os.strerror(args[0])
    err = getattr(e, "strerror", None) or (args[1] if len(args) > 1 else None)
    return str(err or e).splitlines()[0]


_KINDS: dict[str, type[StreamTransport]] = {"serial": SerialStream, "tcp": TcpClientStream,
                                            "tcpin": TcpServerStream}


async def open_stream(endpoint: MavEndpoint, address: Address) -> StreamTransport:
    """The stream transport of ``address``, connected; LinkError (one line) when it cannot be."""
    t = _KINDS[address.mode](endpoint, address)
    await t.connect()
    if address.mode != "tcpin":  # one peer: sends before any vehicle is pinned go to it
        endpoint._remote = (address.host, address.port)
    return t
