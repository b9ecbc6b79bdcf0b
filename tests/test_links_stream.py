"""links/stream.py and the connection strings: MAVLink over serial (a real pseudo-terminal) and TCP.

Each test talks real bytes: a pty pair (os.openpty) stands for the radio, a loopback TCP socket
for a SITL's TCP port; the vehicle side is pymavlink's own encoder writing to the other end.
"""

from __future__ import annotations

import asyncio
import os
import random
import tty

import pytest
from pymavlink.dialects.v20 import common as mavlink

from links.stream import FrameSplitter
from links.transport import Address, LinkError, LinkStats, MavEndpoint, parse_address


# ------------------------------------------------------------------------------ connection strings
@pytest.mark.parametrize("url, want", [
    ("serial:///dev/ttyUSB0:57600", Address("serial", "/dev/ttyUSB0", 57600)),
    ("serial:///dev/ttyUSB0", Address("serial", "/dev/ttyUSB0", 57600)),
    ("serial_flowcontrol:///dev/ttyUSB0:921600", Address("serial", "/dev/ttyUSB0", 921600)),
    ("/dev/ttyACM0:115200", Address("serial", "/dev/ttyACM0", 115200)),
    ("/dev/ttyACM0,115200", Address("serial", "/dev/ttyACM0", 115200)),
    ("/dev/serial/by-id/usb-3DR-if00:57600", Address("serial", "/dev/serial/by-id/usb-3DR-if00", 57600)),
    ("tcp://127.0.0.1:5760", Address("tcp", "127.0.0.1", 5760)),
    ("tcpout://127.0.0.1:5760", Address("tcp", "127.0.0.1", 5760)),
    ("tcp:localhost:5760", Address("tcp", "localhost", 5760)),
    ("tcpin://0.0.0.0:5760", Address("tcpin", "0.0.0.0", 5760)),
    ("tcpin://:5760", Address("tcpin", "0.0.0.0", 5760)),
    ("tcp://[::1]:5760", Address("tcp", "::1", 5760)),
    ("udpin://0.0.0.0:14540", Address("udpin", "0.0.0.0", 14540)),
    ("udp://:14540", Address("udpin", "0.0.0.0", 14540)),
    ("udpin:0.0.0.0:14550", Address("udpin", "0.0.0.0", 14550)),
    ("udpout://127.0.0.1:14550", Address("udpout", "127.0.0.1", 14550)),
])
def test_every_connection_string_form(url, want):
    a = parse_address(url)
    assert a == want
    assert parse_address(str(a)) == a  # (what the logs print parses back)
    assert a.stream == (a.mode in ("serial", "tcp", "tcpin"))


@pytest.mark.parametrize("url, why", [
    ("", "empty"),
    ("serial://dev/ttyUSB0:57600", "absolute device path"),
    ("serial://", "absolute device path"),
    ("serial:///:57600", "missing serial device path"),
    ("serial:///dev/ttyUSB0:fast", "bad baud rate 'fast'"),
    ("/dev/ttyUSB0:", "missing baud rate"),
    ("/dev/ttyUSB0:0", "baud rate 0 out of range"),
    ("/dev/ttyUSB0:-9600", "baud rate -9600 out of range"),
    ("/dev/ttyUSB0:99999999", "out of range"),
    ("tcp://127.0.0.1", "missing port"),
    ("tcp://127.0.0.1:x", "bad port 'x'"),
    ("tcp://:0", "tcp needs a destination port"),
    ("tcpin://0.0.0.0:70000", "port 70000 out of range"),
    ("tcp://a b:5760", "bad host"),
    ("ftp://host:21", "unsupported scheme 'ftp'"),
    ("localhost:5760", "expected one of"),
    ("14540", "expected one of"),
    ("udpout://h:0", "udpout needs a destination port"),
])
def test_every_malformed_connection_string_is_one_clear_line(url, why):
    with pytest.raises(LinkError) as e:
        parse_address(url)
    msg = str(e.value)
    assert why in msg and "\n" not in msg and msg.startswith(f"connection string {url!r}")


# ------------------------------------------------------------------------------ framing
def _frames(n: int, sysids=(1, 2, 3)) -> list[bytes]:
    encs = {s: mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids}
    out = []
    for k in range(n):
        e = encs[sysids[k % len(sysids)]]
        if k % 3 == 0:
            m = e.heartbeat_encode(2, 12, 0, 0, 4)
        elif k % 3 == 1:
            m = e.local_position_ned_encode(k, 1.0 * k, -2.0, -10.0, 0.1, 0.2, 0.3)
        else:
            m = e.odometry_encode(k, 1, 1, 1, 2, 3, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [float("nan")] * 21,
                                  [float("nan")] * 21)
        out.append(bytes(m.pack(e)))
        e.seq = (e.seq + 1) % 256
    return out


def test_splitter_finds_frames_across_any_chunking():
    frames = _frames(30)
    stream = b"".join(frames)
    for chunk in (1, 2, 7, 64, len(stream)):
        sp = FrameSplitter(LinkStats())
        got = []
        for i in range(0, len(stream), chunk):
            got += sp.feed(stream[i:i + chunk])
        assert got == frames, chunk
        assert sp.stats.rx_bad == 0 and sp.stats.rx_bad_bytes == 0 and not sp.buf


def test_splitter_resynchronises_after_garbage_and_counts_it():
    frames = _frames(12)
    # a stray magic byte whose "length" would swallow the next frames, noise, a frame with a
    # flipped bit (bad CRC): all skipped, every good frame after them found
    broken = bytearray(frames[4])
    broken[12] ^= 0x40
    junk = [b"\xfd\xf0\x00\x00", b"\x00\x11\x22noise", bytes(broken), b"\xfe\xff", b"\xfd\x09\x80"]
    stream = b""
    want = []
    for k, f in enumerate(frames):
        stream += junk[k % len(junk)] + f
        want.append(f)
    sp = FrameSplitter(LinkStats())
    got = []
    for i in range(0, len(stream), 5):
        got += sp.feed(stream[i:i + 5])
    assert got == want
    assert sp.stats.rx_bad == len(frames)  # one run of garbage before each frame
    assert sp.stats.rx_bad_bytes == sum(len(junk[k % len(junk)]) for k in range(len(frames)))


def test_splitter_random_noise_never_raises_and_frames_survive():
    rng = random.Random(3)
    frames = _frames(200)
    stream = bytearray()
    for f in frames:
        stream += bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40))) + f
    sp = FrameSplitter(LinkStats())
    got = []
    for i in range(0, len(stream), 37):
        got += sp.feed(bytes(stream[i:i + 37]))
    good = [f for f in got if f in frames]
    assert len(good) >= 195  # (noise can, rarely, hold a frame-shaped run that hides one)
    assert sp.stats.rx_bad_bytes > 0


def test_splitter_passes_unknown_ids_to_the_endpoint():
    f = _frames(2)
    unknown = bytearray(f[0])
    unknown[7:10] = (60000).to_bytes(3, "little")  # an id of a dialect we do not know
    sp = FrameSplitter(LinkStats())
    assert sp.feed(bytes(unknown) + f[1]) == [bytes(unknown), f[1]]


# ------------------------------------------------------------------------------ serial over a pty
def _pty() -> tuple[int, str]:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)  # (the endpoint opens the device itself, as a real radio's)
    return master, path


async def _read_master(fd: int, timeout: float = 1.0) -> bytes:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    out = b""
    os.set_blocking(fd, False)
    while loop.time() < deadline:
        try:
            out += os.read(fd, 4096)
        except BlockingIOError:
            if out:
                return out
        await asyncio.sleep(0.02)
    return out


async def test_serial_link_demultiplexes_system_ids_and_writes_the_tlog(tmp_path):
    from links.tlog import TlogWriter

    master, path = _pty()
    ep = await MavEndpoint.open(f"serial://{path}:57600")
    tlog = TlogWriter(tmp_path / "f.tlog")
    ep.taps.append(lambda data, incoming: tlog.write(data))
    got: dict[int, list[str]] = {1: [], 2: [], 3: []}
    for s in got:
        ep.subscribe(s, lambda msg, addr, s=s: got[s].append(msg.get_type()))
    try:
        os.write(master, b"\x00\x01" + b"".join(_frames(30)) + b"garbage")
        await asyncio.sleep(0.3)
        assert [len(v) for v in got.values()] == [10, 10, 10]
        assert ep.peers == {1: (path, 57600), 2: (path, 57600), 3: (path, 57600)}
        assert ep.stats.rx_bad == 2 and ep.stats.rx_bad_bytes == 9
        hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
        assert ep.send(hb, 2) and ep.broadcast(hb) == 1  # one radio: a broadcast goes out once
        back = await _read_master(master)
        sp = FrameSplitter(LinkStats())
        assert len(sp.feed(back)) == 2
        tlog.flush()
        assert tlog.records == 32
    finally:
        ep.close()
        tlog.close()
        os.close(master)


async def test_missing_serial_device_is_a_clear_error(tmp_path):
    with pytest.raises(LinkError) as e:
        await MavEndpoint.open(f"serial://{tmp_path}/ttyUSB9:57600")
    msg = str(e.value)
    assert "cannot open serial device" in msg and "ttyUSB9" in msg and "\n" not in msg
    with pytest.raises(LinkError, match="cannot open serial device"):
        await MavEndpoint.open("/dev/null:57600")  # (not a terminal)


async def test_serial_device_pulled_and_back_reconnects(tmp_path, monkeypatch):
    import links.stream as stream

    monkeypatch.setattr(stream, "RECONNECT_EVERY", 0.1)
    link = tmp_path / "radio"
    master, path = _pty()
    link.symlink_to(path)
    ep = await MavEndpoint.open(f"serial://{link}:57600")
    seen: list[int] = []
    ep.subscribe(1, lambda msg, addr: seen.append(msg.get_srcSystem()))
    try:
        os.write(master, b"".join(_frames(3, sysids=(1,))))
        await asyncio.sleep(0.2)
        assert len(seen) == 3
        os.close(master)  # the radio unplugged
        link.unlink()
        await asyncio.sleep(0.4)
        assert not ep._transport.up
        assert not ep.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 1)
        assert ep.stats.tx_dropped == 1
        master, path = _pty()  # plugged back (a new pty behind the same name)
        link.symlink_to(path)
        await asyncio.sleep(0.5)
        assert ep._transport.up
        os.write(master, b"".join(_frames(3, sysids=(1,))))
        await asyncio.sleep(0.2)
        assert len(seen) == 6
        assert ep.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 1)
        assert len(await _read_master(master)) > 0
    finally:
        ep.close()
        os.close(master)


# ------------------------------------------------------------------------------ TCP
async def test_tcp_client_and_server_carry_many_vehicles():
    # a tcpin endpoint (the commander as a server) and a vehicle side connecting to it
    server = await MavEndpoint.open("tcpin://127.0.0.1:0")
    host, port = server.local_address
    got: dict[int, int] = {1: 0, 2: 0, 3: 0}
    for s in got:
        server.subscribe(s, lambda msg, addr, s=s: got.__setitem__(s, got[s] + 1))
    reader, writer = await asyncio.open_connection(host, port)
    try:
        writer.write(b"junk" + b"".join(_frames(9)))
        await writer.drain()
        await asyncio.sleep(0.2)
        assert got == {1: 3, 2: 3, 3: 3} and server.stats.rx_bad_bytes == 4
        assert server.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 2)
        data = await asyncio.wait_for(reader.read(100), 1.0)
        assert FrameSplitter(LinkStats()).feed(data)
        # another connection claiming a pinned id is a spoofer, as another UDP address is
        r2, w2 = await asyncio.open_connection(host, port)
        w2.write(_frames(1, sysids=(2,))[0])
        await w2.drain()
        await asyncio.sleep(0.2)
        assert server.stats.rx_spoofed == 1 and got[2] == 3
        w2.close()
    finally:
        writer.close()
        server.close()


async def test_tcp_client_reconnects_to_its_server(monkeypatch):
    import links.stream as stream

    monkeypatch.setattr(stream, "RECONNECT_EVERY", 0.1)
    conns: list[asyncio.StreamWriter] = []

    async def serve(reader, writer):
        conns.append(writer)
        writer.write(b"".join(_frames(3, sysids=(7,))))
        await writer.drain()

    srv = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = srv.sockets[0].getsockname()[1]
    client = await MavEndpoint.open(f"tcp://127.0.0.1:{port}")
    seen = []
    client.subscribe(7, lambda msg, addr: seen.append(1))
    try:
        await asyncio.sleep(0.2)
        assert len(seen) == 3
        conns[0].close()  # the server drops us
        await asyncio.sleep(0.5)
        assert len(conns) == 2 and len(seen) == 6  # reconnected, and heard again
    finally:
        client.close()
        srv.close()


async def test_tcp_nobody_listening_is_a_clear_error():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(LinkError, match="cannot connect"):
        await MavEndpoint.open(f"tcp://127.0.0.1:{port}")

