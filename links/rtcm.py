"""RTK corrections: an RTCM3 stream framed and checked, sent to every vehicle as GPS_RTCM_DATA.

Formations at centimetre spacing need RTK GPS, and a field swarm gets its corrections from one
base station. :class:`RtcmFramer` finds RTCM3 frames in the base's bytes (preamble 0xD3, six
zero bits, a 10-bit length, the payload, a CRC-24Q checked by pyrtcm's ``calc_crc24q``); a frame
whose CRC fails is dropped and counted, and the search resumes at the next byte. Each good frame
goes to the vehicles as MAVLink specifies GPS_RTCM_DATA (:func:`fragments`): a frame of up to 180
bytes in one message, a longer one in up to four fragments of 180, flagged fragmented with the
fragment id (bits 1-2) and a 5-bit sequence id (bits 3-7) shared by the frame's fragments. A frame
over 720 bytes cannot be carried and is counted (``too_long``). GPS_RTCM_DATA has no target: one
message on a shared link (a radio) reaches every vehicle on it, which is what the link budget
counts (links/budget.py, ``rtcm``).

The source is any byte stream the links open (``serial:///dev/ttyACM1:115200`` for a serial GNSS
base, ``tcp://HOST:PORT`` for a caster's raw TCP port, ``ntrip://USER:PASS@HOST:PORT/MOUNT`` for a
caster's mount point: links/ntrip.py, which sends the caster the swarm's position as GGA), or
bytes handed to :meth:`RtcmRelay.feed`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink
from pyrtcm import calc_crc24q

from links.transport import LinkError, parse_address

log = logging.getLogger(__name__)

PREAMBLE = 0xD3
FRAGMENT = 180  # GPS_RTCM_DATA's data field
MAX_FRAGMENTS = 4
MAX_FRAME = 3 + 1023 + 3


@dataclass
class RtcmStats:
    frames: int = 0  # good RTCM3 frames
    bytes: int = 0  # their bytes
    bad_crc: int = 0  # frames dropped: CRC-24Q failed
    garbage: int = 0  # bytes skipped looking for a preamble
    too_long: int = 0  # good frames over 4 x 180 bytes (GPS_RTCM_DATA cannot carry them)
    messages: int = 0  # GPS_RTCM_DATA messages sent, per link


class RtcmFramer:
    """RTCM3 frames out of a byte stream, each CRC-checked; garbage and bad frames counted."""

    def __init__(self, stats: RtcmStats | None = None) -> None:
        self.stats = stats or RtcmStats()
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        buf, st = self.buf, self.stats
        buf += data
        out: list[bytes] = []
        i = 0
        while True:
            j = buf.find(PREAMBLE, i)
            if j < 0:
                st.garbage += len(buf) - i
                i = len(buf)
                break
            st.garbage += j - i
            i = j
            if len(buf) - i < 3:
                break
            if buf[i + 1] & 0xFC:  # the six reserved bits are zero: not a frame start
                st.garbage += 1
                i += 1
                continue
            total = 3 + ((buf[i + 1] & 0x03) << 8 | buf[i + 2]) + 3
            if len(buf) - i < total:
                break
            frame = bytes(buf[i:i + total])
            if calc_crc24q(frame) != 0:
                st.bad_crc += 1
                i += 1
                continue
            st.frames += 1
            st.bytes += total
            out.append(frame)
            i += total
        del buf[:i]
        return out


def fragments(frame: bytes, seq: int) -> list[Any]:
    """GPS_RTCM_DATA messages carrying ``frame`` (sequence id ``seq`` mod 32)."""
    if len(frame) <= FRAGMENT:
        return [mavlink.MAVLink_gps_rtcm_data_message((seq & 0x1F) << 3, len(frame),
                                                      list(frame.ljust(FRAGMENT, b"\0")))]
    if len(frame) > FRAGMENT * MAX_FRAGMENTS:
        raise ValueError(f"RTCM3 frame of {len(frame)} bytes: GPS_RTCM_DATA carries at most "
                         f"{FRAGMENT * MAX_FRAGMENTS}")
    out = []
    for fid, start in enumerate(range(0, len(frame), FRAGMENT)):
        part = frame[start:start + FRAGMENT]
        flags = 1 | fid << 1 | (seq & 0x1F) << 3
        out.append(mavlink.MAVLink_gps_rtcm_data_message(flags, len(part), list(part.ljust(FRAGMENT, b"\0"))))
    return out


class Reassembler:
    """GPS_RTCM_DATA back into RTCM3 frames, as an autopilot does (the stub's side): fragments of
    one sequence id in order; a frame ends with a fragment shorter than 180 bytes, the fourth,
    or (a frame of exactly 180 k bytes) the start of the next sequence. A gap drops the frame."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []
        self.lost = 0  # frames dropped for a missing fragment
        self._seq: int | None = None
        self._next = 0
        self._part = bytearray()

    def add(self, flags: int, data: bytes) -> None:
        if not flags & 1:
            self._flush()
            self.frames.append(bytes(data))
            return
        fid, seq = flags >> 1 & 0x3, flags >> 3
        if fid == 0:
            self._flush()
            self._seq, self._next = seq, 0
        elif seq != self._seq or fid != self._next:
            if self._part:
                self.lost += 1
            self._part.clear()
            self._seq = None
            return
        self._part += data
        self._next = fid + 1
        if len(data) < FRAGMENT or fid == MAX_FRAGMENTS - 1:
            self._flush()

    def _flush(self) -> None:
        if self._part:
            self.frames.append(bytes(self._part))
            self._part.clear()
        self._seq = None


class RtcmRelay:
    """Frames an RTCM3 stream and sends each frame to every link's vehicles (links.vehicle's
    MavlinkLink: one broadcast per link address)."""

    def __init__(self, links: list[Any]) -> None:
        self.links = list(links)
        self.framer = RtcmFramer()
        self.seq = 0
        self._task: asyncio.Task | None = None
        self._close: Any = None
        self.last_sent: float | None = None  # monotonic time of the last frame sent
        self.ntrip: Any = None  # links.ntrip.NtripClient, for an ntrip:// source

    @property
    def stats(self) -> RtcmStats:
        return self.framer.stats

    def feed(self, data: bytes) -> int:
        """Frame ``data`` and send what it completes; the frames sent."""
        sent = 0
        for frame in self.framer.feed(data):
            try:
                msgs = fragments(frame, self.seq)
            except ValueError:
                self.stats.too_long += 1
                continue
            self.seq = (self.seq + 1) & 0x1F
            for lk in self.links:
                for m in msgs:
                    self.stats.messages += lk.endpoint.broadcast(m)
            sent += 1
            self.last_sent = time.monotonic()
        return sent

    def gga(self) -> bytes | None:
        """The swarm's position as the GGA sentence an NTRIP caster asks for (links/gga.py)."""
        from links.gga import gga, swarm_position

        where = swarm_position(self.links)
        return None if where is None else gga(where[0], where[1], where[2])

    def age(self) -> float | None:
        """Seconds since the last frame went to the vehicles (None before the first)."""
        return None if self.last_sent is None else time.monotonic() - self.last_sent

    async def open(self, url: str) -> None:
        """Read the corrections from ``url`` (serial, tcp or ntrip) until closed; LinkError if it
        cannot be opened. An NTRIP caster is not needed at the start: links.ntrip retries."""
        if url.lower().startswith("ntrip://"):
            from links.ntrip import NtripClient, parse_ntrip

            self.ntrip = NtripClient(parse_ntrip(url), self.feed, position=self.gga)
            self.ntrip.start()
            self._close = self.ntrip.close
            return
        a = parse_address(url)
        if a.mode not in ("serial", "tcp"):
            raise LinkError(f"RTCM source {url!r}: serial:// or tcp:// (a base station, a caster's TCP port) "
                            "or ntrip://USER:PASS@HOST:PORT/MOUNT")
        try:
            if a.mode == "serial":
                import serial_asyncio_fast

                reader, writer = await serial_asyncio_fast.open_serial_connection(url=a.host, baudrate=a.port)
            else:
                reader, writer = await asyncio.open_connection(a.host, a.port)
        except Exception as e:  # (pyserial's SerialException, OSError): one line naming the source
            raise LinkError(f"RTCM source {a}: cannot open: {e}") from None
        self._close = writer.close
        self._task = asyncio.get_running_loop().create_task(self._read(reader, str(a)))

    async def _read(self, reader: asyncio.StreamReader, where: str) -> None:
        while True:
            data = await reader.read(4096)
            if not data:
                log.warning("RTCM source %s closed", where)
                return
            self.feed(data)

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._close is not None:
            self._close()
        s = self.stats
        log.info("RTCM: %d frames (%d B) sent in %d messages; %d bad CRC, %d garbage bytes, %d too long",
                 s.frames, s.bytes, s.messages, s.bad_crc, s.garbage, s.too_long)
