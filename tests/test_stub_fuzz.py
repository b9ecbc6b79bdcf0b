"""The stub against hostile MAVLink: `swarm fuzz` at its vehicle ports over real UDP (garbage is
counted, nothing crashes, the vehicles keep streaming and stay where and as they were), and the
commands whose extreme parameters PX4 refuses."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import socket
import sys

import numpy as np
import pytest
from netutil import eventually, free_port_block

from sim_stub import Stub, StubConfig
from sim_stub.vehicle import ACCEPTED, DENIED

INF, NAN = math.inf, math.nan


@pytest.fixture
async def stub():
    base = free_port_block(2)
    async with Stub(StubConfig(vehicles=2, base_port=base, boot_time=0.1)) as s:
        assert await eventually(lambda: all(v.prearm_ok() for v in s.vehicles))  # (booted)
        yield s


@pytest.mark.parametrize("p1", [INF, -INF, NAN, 1e38, 2.0, -1.0])
async def test_arming_with_a_param1_other_than_0_or_1_is_denied(stub, p1):
    v = stub.vehicles[0]
    assert v.command(400, [p1, 0, 0, 0, 0, 0, 0], stub.sim_time()) == DENIED and not v.armed
    assert v.command(400, [1.0, 0, 0, 0, 0, 0, 0], stub.sim_time()) == ACCEPTED and v.armed
    assert v.command(400, [p1, 0, 0, 0, 0, 0, 0], stub.sim_time()) == DENIED and v.armed  # nor disarmed


@pytest.mark.parametrize("lat, lon", [(1e38, 8.5), (-91.0, 8.5), (47.4, 1e38), (47.4, -181.0)])
async def test_a_position_off_the_earth_is_denied(stub, lat, lon):
    v = stub.vehicles[0]
    home = v.home_enu.copy()
    assert v.command(179, [0, 0, 0, 0, lat, lon, 500.0], stub.sim_time()) == DENIED
    assert np.array_equal(v.home_enu, home)
    v.command(400, [1.0, 0, 0, 0, 0, 0, 0], stub.sim_time())
    v.landed_state = 2  # (in the air: a reposition is considered)
    hold = v.hold_pos.copy()
    assert v.command(192, [0, 0, 0, 0, lat, lon, 500.0], stub.sim_time()) == DENIED
    assert np.array_equal(v.hold_pos, hold)


async def test_fuzzing_the_stub_crashes_nothing_and_garbage_is_counted(stub, caplog):
    """Two seconds of every kind at 1000 datagrams/s on each vehicle's port, 5 % posing as the GCS
    (system 255): no handler raises, every garbage datagram is counted bad, the vehicles stay on
    the ground, disarmed, with finite states, and still stream to their API ports."""
    caplog.set_level(logging.WARNING, logger="sim_stub")
    ports = ",".join(str(p) for p in stub.ports())
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "commander.cli", "fuzz", "--ports", ports, "--rate", "1000", "--duration", "2",
        "--spoof", "0.05", "--spoof-ids", "255", "--seed", "3", "--json", stdout=asyncio.subprocess.PIPE)
    out, _ = await proc.communicate()
    assert proc.returncode == 0
    report = json.loads(out)
    assert not [r for r in caplog.records if "error handling a packet" in r.getMessage()]
    for v, port in zip(stub.vehicles, report["ports"]):
        garbage = sum(port["sent"][k] for k in ("random", "truncated", "bitflip"))
        assert v.counters["rx_bad"] >= garbage - (port["receiver_drops"] or 0), (v.counters, port)
        assert not v.armed and v.landed_state == 1 and v.mode in ("HOLD", "AUTO.LOITER")
        for name in ("pos", "v"):
            assert np.all(np.isfinite(getattr(stub.physics, name)[v.idx]))
        assert np.all(np.isfinite(v.home_enu)) and np.linalg.norm(v.home_enu - v.spawn) < 1.0
        assert np.all(np.isfinite(v.sp_vel)) and np.all(np.abs(v.sp_vel) <= 100.0)
    # the vehicles still talk to whoever listens on their API port
    cfg = stub.config
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((cfg.host, cfg.base_port))
    s.setblocking(False)
    try:
        data = await asyncio.wait_for(asyncio.get_running_loop().sock_recv(s, 2048), 2.0)
        assert data[0] == 0xFD
    finally:
        s.close()


async def test_with_signing_every_fuzzed_frame_is_turned_away_at_both_ends():
    """A signed stub (swarm sim --signing-key) and a signed link: a second of unsigned fuzz, 20 %
    of it in the vehicle's own id, at the commander's port and at the vehicle's. Not one frame is
    taken at either end (the spoofs are unsigned: rejected before the pin is even asked), the
    vehicle stays connected in its mode, and neither end answers the fuzzer."""
    import links
    from links.signing import decode_key

    key = decode_key("fuzz-signing-test")
    base = free_port_block(1)
    async with Stub(StubConfig(vehicles=1, base_port=base, signing_key=key)) as stub:
        swarm = await links.connect_swarm([f"udpin://127.0.0.1:{base}"], timeout=5, signing_key=key)
        try:
            v = swarm.vehicles[0]
            ep = v.link.endpoint
            await asyncio.sleep(0.5)
            taken, mode = ep.stats.rx_messages, v.telemetry.mode
            ports = f"{base},{stub.ports()[0]}"
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "commander.cli", "fuzz", "--ports", ports, "--rate", "1000",
                "--duration", "1", "--spoof", "0.2", "--spoof-ids", "1,255", "--json",
                stdout=asyncio.subprocess.PIPE)
            out, _ = await proc.communicate()
            report = json.loads(out)
            commander, vehicle = report["ports"]
            st = ep.stats
            lost = commander["receiver_drops"] or 0
            assert st.rx_spoofed == 0 and st.rx_unsigned >= commander["sent"]["spoof"] - lost
            assert st.rx_dropped + st.rx_foreign >= commander["datagrams"] - lost
            assert stub.vehicles[0].counters["rx_bad_signature"] >= vehicle["sent"]["spoof"] - (
                vehicle["receiver_drops"] or 0)
            assert report["received"] == 0
            assert v.telemetry.age("heartbeat") < 1.5 and v.telemetry.mode == mode
            assert ep.stats.rx_messages > taken  # (the vehicle's own signed frames still come in)
        finally:
            await swarm.close()
