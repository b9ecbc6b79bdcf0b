"""An asyncio NTRIP client: RTK corrections from a caster's mount point (``--rtcm ntrip://...``).

``ntrip://USER:PASS@HOST:PORT/MOUNT`` (port 2101 if none; user and password percent-encoded if
they hold ``:``, ``@`` or ``/``) asks the caster for MOUNT with an NTRIP 2.0 request (HTTP/1.1 GET,
``Ntrip-Version: Ntrip/2.0``, basic authentication) and hands every byte of the answer's stream to
``on_data`` (links.rtcm.RtcmRelay.feed, which frames and checks it). NTRIP 1.0 answers
(``ICY 200 OK``) and chunked 2.0 answers are read too.

The rover's position goes to the caster as an NMEA GGA sentence (links/gga.py) when ``position``
gives one: in the request's ``Ntrip-GGA`` header (NTRIP 2.0), then in the stream at once after
the caster's answer and every ``gga_interval`` seconds (10 s, as casters expect), which is what
a virtual-reference-station mount point waits for before it streams.

Everything that can go wrong after the start is one WARNING line and a new attempt every
``retry`` seconds, never an exception out of the task: a caster that cannot be reached, 401 (bad
user or password), 404 or a source table (no such mount: the line names the mounts the caster
has), a caster that closes the stream or goes silent for ``idle`` seconds. A line repeats only
when the problem changes; ``connected`` is logged when data flows again. A malformed URL is a
LinkError before anything is opened.

Why not pygnssutils' GNSSNTRIPClient (1.3.1): it runs a thread of its own on a blocking socket
and writes to an output object (a serial port, a queue), and installs nine packages (pyubx2,
pynmeagps, pyspartn, pysbf2, pyunigps, pyqgc, ...: 31 MB). This client is one task on the
commander's event loop, on the standard library and pynmeagps (pyrtcm's own dependency).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote, urlsplit

from links.transport import LinkError

log = logging.getLogger(__name__)

DEFAULT_PORT = 2101
USER_AGENT = "NTRIP dq-swarm-commander/1.0"
GGA_INTERVAL = 10.0  # s between GGA sentences in the stream


@dataclass(frozen=True)
class NtripSource:
    host: str
    port: int
    mount: str
    user: str = ""
    password: str = ""

    def __str__(self) -> str:  # (never the password)
        who = f"{self.user}@" if self.user else ""
        return f"ntrip://{who}{self.host}:{self.port}/{self.mount}"


def parse_ntrip(url: str) -> NtripSource:
    """``ntrip://USER:PASS@HOST:PORT/MOUNT`` as an NtripSource; LinkError naming the problem."""
    head = f"NTRIP source {url.split('@')[-1]!r}" if isinstance(url, str) else f"NTRIP source {url!r}"
    if not isinstance(url, str) or not url.lower().startswith("ntrip://"):
        raise LinkError(f"{head}: expected ntrip://USER:PASS@HOST:PORT/MOUNT")
    try:
        u = urlsplit(url)
        port = u.port
    except ValueError as e:  # (urllib: "Port out of range 0-65535", "Port could not be cast ...")
        raise LinkError(f"{head}: bad port: {str(e).lower()}") from None
    if not u.hostname:
        raise LinkError(f"{head}: no caster host (ntrip://USER:PASS@HOST:PORT/MOUNT)")
    mount = unquote(u.path.lstrip("/"))
    if not mount or "/" in mount or any(c.isspace() for c in mount):
        raise LinkError(f"{head}: needs one mount point after the host (ntrip://HOST:PORT/MOUNT)")
    if u.query or u.fragment:
        raise LinkError(f"{head}: unexpected '?' or '#' after the mount point")
    return NtripSource(u.hostname, DEFAULT_PORT if port is None else port, mount,
                       unquote(u.username or ""), unquote(u.password or ""))


def request(src: NtripSource, gga: bytes | None = None) -> bytes:
    """The NTRIP 2.0 request for ``src``'s mount point, with the rover's ``gga`` sentence (if
    known) in an ``Ntrip-GGA`` header."""
    lines = [f"GET /{src.mount} HTTP/1.1", f"Host: {src.host}:{src.port}", "Ntrip-Version: Ntrip/2.0",
             f"User-Agent: {USER_AGENT}", "Connection: close"]
    if gga:
        lines.append("Ntrip-GGA: " + gga.decode("ascii").strip())
    if src.user or src.password:
        token = base64.b64encode(f"{src.user}:{src.password}".encode()).decode()
        lines.append(f"Authorization: Basic {token}")
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


class NtripError(Exception):
    """What the caster said instead of a stream, in one line."""


class NtripClient:
    """Reads one mount point for ever (until closed), reconnecting; ``on_data(bytes)`` per read."""

    def __init__(self, src: NtripSource, on_data: Callable[[bytes], Any], retry: float = 2.0,
                 idle: float = 10.0, timeout: float = 5.0, position: Callable[[], bytes | None] | None = None,
                 gga_interval: float = GGA_INTERVAL) -> None:
        self.src, self.on_data = src, on_data
        self.retry, self.idle, self.timeout = retry, idle, timeout
        self.position, self.gga_interval = position, gga_interval  # position(): a GGA sentence or None
        self.gga_sent = 0  # GGA sentences sent in streams (not counting the request's header)
        self.connects = 0  # streams that delivered data
        self.bytes = 0
        self.problem = ""  # the last problem logged ("" while data flows)
        self.last_data: float | None = None  # monotonic time of the last byte
        self._task: asyncio.Task | None = None
        self._closed = False

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    def close(self) -> None:
        # The flag as well as the cancel: before Python 3.12, wait_for can swallow a cancellation
        # that arrives as its inner call completes, and the loop would reconnect after close.
        self._closed = True
        if self._task is not None:
            self._task.cancel()

    async def _run(self) -> None:
        while not self._closed:
            try:
                await self._session()
                why = "the caster closed the stream"
            except NtripError as e:
                why = str(e)
            except (OSError, asyncio.TimeoutError, asyncio.IncompleteReadError, ValueError) as e:
                why = _oserror(e)
            if self._closed:
                return
            self._report(why)
            await asyncio.sleep(self.retry)

    def _report(self, why: str) -> None:
        line = f"{self.src}: {why}; retrying every {self.retry:g} s"
        if line != self.problem:
            log.warning("%s", line)
            self.problem = line

    async def _session(self) -> None:
        reader, writer = await asyncio.wait_for(asyncio.open_connection(self.src.host, self.src.port),
                                                self.timeout)
        gga_task = None
        try:
            writer.write(request(self.src, self._gga()))
            await writer.drain()
            status = (await asyncio.wait_for(reader.readline(), self.timeout)).decode("latin-1").strip()
            if not status:
                raise NtripError("the caster closed the connection without an answer")
            if status.startswith("ICY 200"):  # NTRIP 1.0: the stream follows at once
                gga_task = asyncio.get_running_loop().create_task(self._send_gga(writer))
                await self._stream(reader, chunked=False)
                return
            headers = await self._headers(reader)
            if status.startswith("SOURCETABLE") or "sourcetable" in headers.get("content-type", ""):
                raise NtripError(await self._no_mount(reader))
            code = status.split()[1] if len(status.split()) > 1 else ""
            if code == "401":
                raise NtripError(f"401 Unauthorized: the caster refused user {self.src.user!r} for mount "
                                 f"{self.src.mount!r} (bad user or password)")
            if code == "404":
                raise NtripError(f"404: the caster has no mount point {self.src.mount!r}")
            if code != "200":
                raise NtripError(f"the caster answered {status[:80]!r}")
            gga_task = asyncio.get_running_loop().create_task(self._send_gga(writer))
            await self._stream(reader, chunked="chunked" in headers.get("transfer-encoding", ""))
        finally:
            if gga_task is not None:
                gga_task.cancel()
            writer.close()

    def _gga(self) -> bytes | None:
        """The rover's GGA sentence now, or None (no position source, or none known yet)."""
        if self.position is None:
            return None
        try:
            return self.position()
        except Exception as e:  # a position that cannot be put in a sentence: the stream goes on
            log.debug("%s: no GGA: %s", self.src, e)
            return None

    async def _send_gga(self, writer: asyncio.StreamWriter) -> None:
        """GGA into the stream at once and every ``gga_interval`` s (the first as soon as a
        position is known)."""
        if self.position is None:
            return
        while True:
            sentence = self._gga()
            if sentence:
                writer.write(sentence)
                self.gga_sent += 1
                with contextlib.suppress(ConnectionError):
                    await writer.drain()
            await asyncio.sleep(self.gga_interval if sentence else min(self.gga_interval, 1.0))

    async def _headers(self, reader: asyncio.StreamReader) -> dict[str, str]:
        out: dict[str, str] = {}
        for _ in range(100):
            line = (await asyncio.wait_for(reader.readline(), self.timeout)).decode("latin-1").strip()
            if not line:
                return out
            k, _, v = line.partition(":")
            out[k.strip().lower()] = v.strip().lower()
        raise NtripError("the caster's answer has too many header lines")

    async def _no_mount(self, reader: asyncio.StreamReader) -> str:
        """The source table's mount points, in the line that says the mount is not there."""
        try:
            text = (await asyncio.wait_for(reader.read(65536), self.timeout)).decode("latin-1")
        except asyncio.TimeoutError:
            text = ""
        mounts = [f.split(";")[1] for f in text.splitlines() if f.startswith("STR;") and f.count(";") > 1]
        has = ", ".join(mounts[:10]) + (" ..." if len(mounts) > 10 else "") if mounts else "none listed"
        return f"no mount point {self.src.mount!r} on the caster (its source table has: {has})"

    async def _stream(self, reader: asyncio.StreamReader, chunked: bool) -> None:
        try:
            await self._read_stream(reader, chunked)
        except asyncio.TimeoutError:
            raise NtripError(f"no corrections for {self.idle:g} s") from None

    async def _read_stream(self, reader: asyncio.StreamReader, chunked: bool) -> None:
        first = True
        while not self._closed:
            if chunked:
                size_line = await asyncio.wait_for(reader.readline(), self.idle)
                if not size_line:
                    return
                size = int(size_line.split(b";")[0].strip() or b"0", 16)
                if size == 0:
                    return
                data = await asyncio.wait_for(reader.readexactly(size + 2), self.idle)
                data = data[:-2]
            else:
                data = await asyncio.wait_for(reader.read(4096), self.idle)
                if not data:
                    return
            if first:
                first = False
                self.connects += 1
                log.info("%s: connected, corrections flowing", self.src)
                self.problem = ""
            self.bytes += len(data)
            self.last_data = time.monotonic()
            self.on_data(data)


def _oserror(e: BaseException) -> str:
    if isinstance(e, asyncio.TimeoutError):
        return "no answer (timed out)"
    if isinstance(e, asyncio.IncompleteReadError):
        return "the caster closed the stream mid-chunk"
    if isinstance(e, ValueError):
        return f"a malformed chunked stream ({e})"
    return f"cannot reach the caster: {e.strerror or e}" if isinstance(e, OSError) else str(e)
