"""links/ntrip.py against a loopback NTRIP caster written here: NTRIP 2.0 requests with basic
authentication, a raw or chunked RTCM3 stream relayed frame for frame; every failure (bad URL,
401, unknown mount as 404 or as a source table, the caster gone and back) is one log line and a
retry, never a traceback."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import logging
from types import SimpleNamespace
from typing import Any

import pytest
from pynmeagps import VALCKSUM, NMEAReader
from test_links_rtcm import stream

from links.frames import GeoPoint, SwarmFrame
from links.gga import gga
from links.ntrip import NtripClient, parse_ntrip, request
from links.rtcm import RtcmRelay
from links.transport import LinkError

MOUNT, USER, PASSWORD = "RTCM3_1", "rover", "p@ss:w"


class Caster:
    """A tiny NTRIP caster on 127.0.0.1: one mount point, basic authentication; ``mode`` picks
    how it answers an unknown mount (``404`` or ``sourcetable``) and how it sends (raw or chunked)."""

    def __init__(self, frames: list[bytes], unknown: str = "404", chunked: bool = False, v1: bool = False,
                 need_gga: bool = False):
        self.frames, self.unknown, self.chunked, self.v1 = frames, unknown, chunked, v1
        self.need_gga = need_gga  # a VRS mount point: nothing streams before a valid GGA sentence
        self.gga: list[Any] = []  # GGA sentences received in streams, parsed (checksum checked)
        self.requests: list[dict[str, str]] = []
        self.server: asyncio.base_events.Server | None = None
        self.port = 0
        self.hold = asyncio.Event()  # set: end the stream after the frames

    async def start(self, port: int = 0) -> Caster:
        self.server = await asyncio.start_server(self.serve, "127.0.0.1", port)
        self.port = self.server.sockets[0].getsockname()[1]
        return self

    async def stop(self) -> None:
        self.server.close()
        self.server.close_clients() if hasattr(self.server, "close_clients") else None
        await self.server.wait_closed()

    async def serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            line = (await reader.readline()).decode()
            head = {"request": line.strip()}
            while (h := (await reader.readline()).decode().strip()):
                k, _, v = h.partition(":")
                head[k.strip().lower()] = v.strip()
            self.requests.append(head)
            mount = line.split()[1].lstrip("/")
            good = "Basic " + base64.b64encode(f"{USER}:{PASSWORD}".encode()).decode()
            if mount != MOUNT:
                if self.unknown == "404":
                    writer.write(b"HTTP/1.1 404 Not Found\r\nNtrip-Version: Ntrip/2.0\r\n\r\n")
                else:
                    table = f"STR;{MOUNT};Here;RTCM 3.3;;2;GPS+GLO;SNIP;DEU;50.1;8.7;0;0;x;none;B;N;9600;\r\n"
                    writer.write(b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\n"
                                 b"Content-Type: gnss/sourcetable\r\n\r\n")
                    writer.write(table.encode() + b"ENDSOURCETABLE\r\n")
            elif head.get("authorization") != good:
                writer.write(b"HTTP/1.1 401 Unauthorized\r\n"
                             b"WWW-Authenticate: Basic realm=\"/RTCM3_1\"\r\n\r\n")
            else:
                if self.v1:
                    writer.write(b"ICY 200 OK\r\n")
                else:
                    te = b"Transfer-Encoding: chunked\r\n" if self.chunked else b""
                    writer.write(b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nContent-Type: gnss/data\r\n"
                                 + te + b"\r\n")
                await writer.drain()
                if self.need_gga:
                    await self._read_gga(reader)  # the first, before any byte of the stream
                    asyncio.get_running_loop().create_task(self._keep_reading_gga(reader))
                for f in self.frames:
                    writer.write(b"%x\r\n%s\r\n" % (len(f), f) if self.chunked else f)
                    await writer.drain()
                    await asyncio.sleep(0.005)
                await self.hold.wait()
            await writer.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.close()

    async def _read_gga(self, reader: asyncio.StreamReader) -> None:
        """The next GGA sentence the rover sends; anything else (or a bad checksum) fails."""
        line = await reader.readline()
        self.gga.append(NMEAReader.parse(line, validate=VALCKSUM))  # (NMEAParseError on a bad one)
        assert self.gga[-1].msgID == "GGA", line

    async def _keep_reading_gga(self, reader: asyncio.StreamReader) -> None:
        with contextlib.suppress(ConnectionError, asyncio.IncompleteReadError):
            while not reader.at_eof():
                await self._read_gga(reader)


def _relay() -> tuple[RtcmRelay, list]:
    sent: list = []
    ep = SimpleNamespace(broadcast=lambda m: sent.append(m) or 1)
    return RtcmRelay([SimpleNamespace(endpoint=ep)]), sent


async def _until(cond, timeout: float = 5.0) -> None:
    end = asyncio.get_running_loop().time() + timeout
    while not cond():
        assert asyncio.get_running_loop().time() < end, "timed out"
        await asyncio.sleep(0.02)


def test_urls_parse_and_bad_ones_are_one_line():
    s = parse_ntrip("ntrip://rover:p%40ss%3Aw@127.0.0.1:2102/RTCM3_1")
    assert (s.user, s.password, s.host, s.port, s.mount) == ("rover", "p@ss:w", "127.0.0.1", 2102, "RTCM3_1")
    assert parse_ntrip("ntrip://127.0.0.1/M").port == 2101 and str(s) == "ntrip://rover@127.0.0.1:2102/RTCM3_1"
    req = request(s).decode()
    assert req.startswith("GET /RTCM3_1 HTTP/1.1\r\n") and "Ntrip-Version: Ntrip/2.0\r\n" in req
    assert req.endswith("\r\n\r\n") and "Authorization: Basic cm92ZXI6cEBzczp3\r\n" in req
    for url, why in [("ntrip://127.0.0.1:2101", "one mount point"),
                     ("ntrip://127.0.0.1:2101/a/b", "one mount"),
                     ("ntrip://u:p@:2101/M", "no caster host"), ("ntrip://h:99999/M", "out of range"),
                     ("ntrip://h:x/M", "bad port"), ("http://h:2101/M", "expected ntrip://")]:
        with pytest.raises(LinkError, match=why) as e:
            parse_ntrip(url)
        assert "\n" not in str(e.value)


@pytest.mark.parametrize("kind", ["raw", "chunked", "v1"])
async def test_a_mount_point_reaches_the_relay_frame_for_frame(kind):
    frames = stream(30, seed=5)
    caster = await Caster(frames, chunked=kind == "chunked", v1=kind == "v1").start()
    relay, sent = _relay()
    await relay.open(f"ntrip://{USER}:p%40ss%3Aw@127.0.0.1:{caster.port}/{MOUNT}")
    try:
        await _until(lambda: relay.stats.frames == len(frames))
        assert relay.stats.bad_crc == 0 and relay.stats.garbage == 0 and relay.age() < 1.0
        assert b"".join(bytes(m.data[:m.len]) for m in sent) == b"".join(frames)
        req = caster.requests[0]
        assert req["request"] == f"GET /{MOUNT} HTTP/1.1" and req["ntrip-version"] == "Ntrip/2.0"
    finally:
        relay.close()
        caster.hold.set()
        await caster.stop()


async def test_refusals_are_one_line_each_and_retried(caplog):
    caplog.set_level(logging.INFO, logger="links.ntrip")
    frames = stream(5, seed=6)
    for url_tail, unknown, want in [
        (f"{USER}:wrong@{{host}}/{MOUNT}", "404", "401 Unauthorized: the caster refused user 'rover'"),
        (f"{USER}:x@{{host}}/NOPE", "404", "404: the caster has no mount point 'NOPE'"),
        (f"{USER}:x@{{host}}/NOPE", "sourcetable", "no mount point 'NOPE' on the caster (its source table "
                                                     f"has: {MOUNT})"),
    ]:
        caplog.clear()
        caster = await Caster(frames, unknown=unknown).start()
        relay, _ = _relay()
        await relay.open("ntrip://" + url_tail.format(host=f"127.0.0.1:{caster.port}"))
        relay.ntrip.retry = 0.1
        try:
            await _until(lambda c=caster: len(c.requests) >= 3)  # retried
        finally:
            relay.close()
            await caster.stop()
        lines = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(lines) == 1 and want in lines[0], lines  # one line, not one per retry
        assert "x@" not in lines[0] and "wrong" not in lines[0]  # (no password in the log)
        assert not any(r.exc_info for r in caplog.records)


async def test_caster_gone_and_back_reconnects(caplog):
    caplog.set_level(logging.INFO, logger="links.ntrip")
    frames = stream(10, seed=7)
    relay, _ = _relay()
    nobody = await Caster(frames).start()
    port = nobody.port
    await nobody.stop()  # nothing listens there yet
    await relay.open(f"ntrip://{USER}:p%40ss%3Aw@127.0.0.1:{port}/{MOUNT}")
    relay.ntrip.retry = 0.1
    try:
        await _until(lambda: relay.ntrip.problem != "")
        assert "cannot reach the caster" in relay.ntrip.problem
        caster = await Caster(frames).start(port)
        await _until(lambda: relay.stats.frames == 10)
        caster.hold.set()  # the caster ends the stream: the client reconnects and reads again
        await _until(lambda: relay.stats.frames == 20)
        caster.hold.clear()
        await caster.stop()
        await _until(lambda: "cannot reach" in relay.ntrip.problem)
        caster = await Caster(frames).start(port)
        await _until(lambda: relay.stats.frames >= 30)
        assert relay.ntrip.connects >= 3 and relay.stats.bad_crc == 0
    finally:
        relay.close()
        caster.hold.set()
        await caster.stop()
    text = caplog.text
    assert "Traceback" not in text and "the caster closed the stream" in text and "connected" in text
    assert not any(r.exc_info for r in caplog.records)


async def test_silent_caster_is_dropped_after_idle():
    frames = stream(3, seed=8)
    caster = await Caster(frames).start()  # sends 3 frames, then holds the stream open, silent
    relay, _ = _relay()
    await relay.open(f"ntrip://{USER}:p%40ss%3Aw@127.0.0.1:{caster.port}/{MOUNT}")
    relay.ntrip.idle, relay.ntrip.retry = 0.3, 0.1
    try:
        await _until(lambda: "no corrections for 0.3 s" in relay.ntrip.problem)
        await _until(lambda: len(caster.requests) >= 2)
    finally:
        relay.close()
        caster.hold.set()
        await caster.stop()


def test_client_is_not_tied_to_the_relay():
    got: list[bytes] = []
    c = NtripClient(parse_ntrip("ntrip://h/M"), got.append)
    assert c.connects == 0 and c.last_data is None


async def test_a_vrs_mount_point_gets_the_swarms_position_as_gga():
    """A caster that streams only after a valid GGA sentence (a VRS mount point): the position is
    the mission origin until the first vehicle reports one, then the vehicle's; a GGA goes in the
    request's Ntrip-GGA header and in the stream every gga_interval."""
    frames = stream(20, seed=9)
    caster = await Caster(frames, need_gga=True, chunked=True).start()
    origin = GeoPoint(47.397742, 8.545594, 488.0)
    link = SimpleNamespace(endpoint=SimpleNamespace(broadcast=lambda m: 1), vehicles={},
                           swarm=SimpleNamespace(frame=SwarmFrame(origin)))
    relay = RtcmRelay([link])
    await relay.open(f"ntrip://{USER}:p%40ss%3Aw@127.0.0.1:{caster.port}/{MOUNT}")
    relay.ntrip.gga_interval = 0.2
    try:
        await _until(lambda: relay.stats.frames == len(frames))
        first = caster.gga[0]
        assert (round(first.lat, 6), round(first.lon, 6), first.alt, first.quality) == (47.397742, 8.545594,
                                                                                      488.0, 1)
        header = NMEAReader.parse(caster.requests[0]["ntrip-gga"].encode() + b"\r\n", validate=VALCKSUM)
        assert round(header.lat, 6) == 47.397742
        state = SimpleNamespace(global_position=GeoPoint(-33.5, -70.25, 512.3), gps_fix=6, satellites=17)
        link.vehicles[1] = SimpleNamespace(state=state)
        await _until(lambda: len(caster.gga) >= 4)
        last = caster.gga[-1]
        assert (last.lat, last.NS, last.lon, last.EW, last.alt) == (-33.5, "S", -70.25, "W", 512.3)
        assert last.quality == 4 and last.numSV == 17  # RTK fixed
        assert relay.ntrip.gga_sent >= 4
    finally:
        relay.close()
        caster.hold.set()
        await caster.stop()


def test_gga_sentence_is_nmea():
    import datetime

    s = gga(GeoPoint(47.397742, 8.545594, 488.04), when=datetime.datetime(2026, 1, 2, 12, 0, 1, 250000))
    assert s == b"$GPGGA,120001.25,4723.86452,N,00832.73564,E,1,10,1.0,488.0,M,0.0,M,,*58\r\n"
    body = s[1:s.index(b"*")]
    cs = 0
    for b in body:
        cs ^= b
    assert s[s.index(b"*") + 1:-2] == b"%02X" % cs



async def test_a_closed_client_stays_closed_when_a_cancellation_is_swallowed(monkeypatch, caplog):
    """Python 3.10/3.11's ``wait_for`` returns the inner result when the cancellation arrives as it
    completes: the cancellation is lost. A closed client must still never reconnect or log again."""
    real = asyncio.wait_for

    async def swallowing(aw: Any, timeout: float) -> Any:
        inner = asyncio.ensure_future(real(aw, timeout))
        try:
            return await asyncio.shield(inner)
        except asyncio.CancelledError:  # the race: this cancellation is lost, the call's outcome returned
            return await inner

    monkeypatch.setattr("links.ntrip.asyncio.wait_for", swallowing)
    caplog.set_level(logging.INFO, logger="links.ntrip")
    connections: list[asyncio.StreamWriter] = []
    silent = await asyncio.start_server(lambda r, w: connections.append(w), "127.0.0.1", 0)  # never answers
    port = silent.sockets[0].getsockname()[1]
    client = NtripClient(parse_ntrip(f"ntrip://{USER}:x@127.0.0.1:{port}/{MOUNT}"), lambda b: None,
                         retry=0.05, timeout=0.2)
    client.start()
    await _until(lambda: len(connections) >= 1)
    client.close()  # while the client waits for the status line
    await asyncio.sleep(0.8)  # four answer timeouts, sixteen retry periods
    silent.close()
    assert len(connections) == 1 and client._task.done(), (len(connections), client._task)
    assert not any(r.levelno >= logging.WARNING for r in caplog.records), caplog.text
