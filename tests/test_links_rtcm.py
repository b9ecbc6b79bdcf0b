"""links/rtcm.py: RTCM3 framing (pyrtcm's CRC-24Q), GPS_RTCM_DATA fragments as MAVLink specifies,
and a generated RTCM3 stream of more than 1 kB/s reaching every stub vehicle byte for byte over
UDP and over the 57600-baud pty, inside the link budget; the stub's fix is RTK only while
corrections arrive."""

from __future__ import annotations

import asyncio
import random

import pytest
from pyrtcm import RTCMReader, calc_crc24q

import links
from links import budget
from links.rtcm import FRAGMENT, Reassembler, RtcmFramer, RtcmRelay, fragments
from links.transport import parse_address
from sim_stub.config import StubConfig
from sim_stub.stub import Stub


def rtcm_frame(msg_type: int, size: int, rng: random.Random) -> bytes:
    """An RTCM3 frame of ``size`` payload bytes whose first 12 bits say ``msg_type``."""
    payload = bytes([msg_type >> 4, (msg_type & 0xF) << 4 | rng.randrange(16)]) + rng.randbytes(size - 2)
    head = bytes([0xD3, size >> 8 & 0x03, size & 0xFF]) + payload
    return head + calc_crc24q(head).to_bytes(3, "big")


def stream(n: int, seed: int = 0) -> list[bytes]:
    rng = random.Random(seed)
    sizes = [19, 100, 174, 177, 180, 250, 354, 357, 500, 714]  # one message, two, exactly 2 x 180, four
    return [rtcm_frame(1077 + k % 4, sizes[k % len(sizes)], rng) for k in range(n)]


def test_generated_frames_are_rtcm3_as_pyrtcm_reads_it():
    f = rtcm_frame(1005, 19, random.Random(1))
    assert RTCMReader.parse(f).identity == "1005"


def test_framer_finds_frames_in_chunks_and_drops_a_corrupt_one():
    frames = stream(30)
    bad = bytearray(frames[7])
    bad[20] ^= 0x10
    data = b"noise" + b"".join(frames[:7]) + bytes(bad) + b"\xd3\xff" + b"".join(frames[8:])
    fr = RtcmFramer()
    got = []
    for i in range(0, len(data), 33):
        got += fr.feed(data[i:i + 33])
    assert got == frames[:7] + frames[8:]
    assert fr.stats.bad_crc == 1 and fr.stats.frames == 29 and fr.stats.garbage > 0


def test_fragments_follow_the_mavlink_spec_and_reassemble():
    rng = random.Random(2)
    for size in (19, 174, 177, 354, 357, 534, 714):
        frame = rtcm_frame(1077, size, rng)
        msgs = fragments(frame, 37)
        if len(frame) <= FRAGMENT:
            assert len(msgs) == 1 and msgs[0].flags == (37 & 0x1F) << 3
        else:
            assert [m.flags & 1 for m in msgs] == [1] * len(msgs)
            assert [m.flags >> 1 & 3 for m in msgs] == list(range(len(msgs)))
            assert {m.flags >> 3 for m in msgs} == {37 & 0x1F}
            assert all(m.len == FRAGMENT for m in msgs[:-1])
        assert b"".join(bytes(m.data[:m.len]) for m in msgs) == frame
    with pytest.raises(ValueError, match="at most 720"):
        fragments(bytes(721), 0)
    r = Reassembler()
    sent = stream(40)
    for k, f in enumerate(sent):
        for m in fragments(f, k):
            r.add(m.flags, bytes(m.data[:m.len]))
    r.add(0, b"")  # (the next frame's start completes one of exactly 2 x 180 bytes)
    assert r.frames[:len(sent)] == sent and r.lost == 0
    r2 = Reassembler()
    msgs = fragments(sent[9], 5)  # 714 bytes: four fragments, the third lost
    for m in msgs[:2] + msgs[3:]:
        r2.add(m.flags, bytes(m.data[:m.len]))
    assert r2.frames == [] and r2.lost == 1


async def _relay(stub: Stub, swarm, frames: list[bytes], rate: float) -> None:
    relay = RtcmRelay(list({id(v.link): v.link for v in swarm.vehicles}.values()))
    data = b"".join(frames)
    chunk = int(rate / 10)
    for i in range(0, len(data), chunk):
        relay.feed(data[i:i + chunk])
        await asyncio.sleep(0.1)
    await asyncio.sleep(0.5)
    assert relay.stats.frames == len(frames) and relay.stats.bad_crc == 0


def _received(stub: Stub, n: int) -> list[list[bytes]]:
    return [list(stub.io.rtcm[i].frames) for i in range(n)]


@pytest.mark.parametrize("kind", ["udp", "radio"])
async def test_rtcm_reaches_every_vehicle_byte_for_byte(tmp_path, kind):
    from netutil import free_port_block

    n = 3 if kind == "udp" else 4  # (4 fit a 57600-baud radio with 1 kB/s of corrections)
    frames = stream(40, seed=3)  # 14 kB
    rate = 1400.0  # B/s: 10 s of corrections
    if kind == "udp":
        base = free_port_block(n)
        cfg = StubConfig(vehicles=n, base_port=base)
        urls = [f"udpin://127.0.0.1:{base + i}" for i in range(n)]
        kw = {}
    else:
        cfg = StubConfig(vehicles=n, serial=str(tmp_path / "radio"))
        urls = [f"serial://{tmp_path / 'radio'}:57600"]
        kw = {"sysids": list(range(1, n + 1))}
        p = budget.plan(parse_address(urls[0]), n, 0.2, rtcm=rate)
        assert p.fits, p.lines()
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls, ts=0.2, timeout=20, rtcm=rate, **kw)
        try:
            stub.io.snapshot()
            assert all(stub.io.build(24, v).fix_type != 6 for v in stub.vehicles)  # no corrections yet
            await _relay(stub, swarm, frames, rate)
            tail = stream(1, seed=9)  # (completes the last frame if it was exactly 2 x 180 bytes)
            await _relay(stub, swarm, tail, rate)
            for got in _received(stub, n):
                assert got[:len(frames)] == frames
            for i in range(n):
                assert stub.io.rtcm[i].lost == 0 and stub.io.rtcm[i].checker.stats.bad_crc == 0
            stub.io.snapshot()
            assert all(stub.io.build(24, v).fix_type == 6 for v in stub.vehicles)  # RTK while corrected
            for v in swarm.vehicles:  # and the commander sees it: GPS_RAW_INT stays in a radio's plan
                assert v.state.gps_fix == 6 and v.state.age("gps") < 2.5, (v.sysid, v.state.gps_fix)
            if kind == "radio":
                assert stub.io.stream.pacer.dropped == 0
            await asyncio.sleep(2.5)
            stub.io.snapshot()
            assert all(stub.io.build(24, v).fix_type == 3 for v in stub.vehicles)  # and not after
        finally:
            await swarm.close()


async def test_relay_reads_a_tcp_source_and_bad_sources_are_one_line(tmp_path):
    from types import SimpleNamespace

    from links.transport import LinkError

    frames = stream(12, seed=4)

    async def caster(reader, writer):
        writer.write(b"".join(frames))
        await writer.drain()
        writer.close()

    srv = await asyncio.start_server(caster, "127.0.0.1", 0)
    port = srv.sockets[0].getsockname()[1]
    sent: list = []
    relay = RtcmRelay([SimpleNamespace(endpoint=SimpleNamespace(broadcast=lambda m: sent.append(m) or 1))])
    await relay.open(f"tcp://127.0.0.1:{port}")
    await asyncio.sleep(0.3)
    relay.close()
    srv.close()
    assert relay.stats.frames == 12 and len(sent) == sum(len(fragments(f, 0)) for f in frames)
    for url, why in [("udpin://0.0.0.0:14550", "serial:// or tcp://"),
                     (f"serial://{tmp_path}/ttyACM9:115200", "cannot open"),
                     ("tcp://127.0.0.1:1", "cannot open")]:
        with pytest.raises(LinkError, match=why) as e:
            await RtcmRelay([]).open(url)
        assert "\n" not in str(e.value)


async def test_companion_computer_on_a_uart(tmp_path):
    # the commander beside its one vehicle, over a 921600-baud UART (a pty here): the plan asks
    # for the pose at PX4's 30 Hz, and it comes at that rate through the serial link
    cfg = StubConfig(vehicles=1, serial=str(tmp_path / "ttyAMA0"), baud=921600)
    url = f"serial://{tmp_path / 'ttyAMA0'}:921600"
    p = budget.plan(parse_address(url), 1, 0.2, bandwidth=2 * 92160)
    assert p.fits and p.pose_hz == 30.0
    async with Stub(cfg):
        swarm = await links.connect_swarm([url], ts=0.2, bandwidth=2 * 92160, timeout=20)
        try:
            v = swarm.vehicles[0]
            await asyncio.sleep(3.5)  # (the plan applied once the vehicle is anchored)
            n0 = v.state.messages
            await asyncio.sleep(2.0)
            rate = (v.state.messages - n0) / 2.0
            assert 60 <= rate <= 70  # LOCAL_POSITION_NED + ATTITUDE at 30 Hz, and the 1 Hz ones
        finally:
            await swarm.close()
