"""links/forward.py's routing rules over real loopback UDP: vehicles to the station, the
station's frames to the vehicle they target, stream requests kept off a budgeted link."""

from __future__ import annotations

import asyncio
import socket
from types import SimpleNamespace

from pymavlink.dialects.v20 import common as mavlink

from links.forward import Forwarder
from links.transport import MavEndpoint


def _sock() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _frame(msg, sysid: int) -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1 if sysid != 255 else 190)
    return bytes(msg.pack(enc))


def _drain(s: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(s.recv(4096))
        except BlockingIOError:
            return out


async def test_forward_routing_rules():
    links, vehicles = [], []
    for sysid, plan in ((1, None), (2, object())):
        ep = await MavEndpoint.open("udpin://127.0.0.1:0")
        ep.subscribe(sysid, lambda msg, addr: None)  # (a vehicle of the commander: pinned)
        links.append(SimpleNamespace(endpoint=ep, plan=plan))
        vehicles.append(_sock())
    gcs = _sock()
    station = await MavEndpoint.open(f"udpout://127.0.0.1:{gcs.getsockname()[1]}")
    fw = Forwarder(station, links)
    try:
        beats = [_frame(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3), s) for s in (1, 2)]
        for s, lk, hb in zip(vehicles, links, beats):
            s.sendto(hb, lk.endpoint.local_address)
        await asyncio.sleep(0.1)
        spoofed = _frame(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3), 1)
        _sock().sendto(spoofed, links[0].endpoint.local_address)  # spoofed id 1
        await asyncio.sleep(0.2)
        assert sorted(_drain(gcs)) == sorted(beats)  # rule 1: accepted frames only, unchanged
        here = station.local_address

        def from_gcs(msg) -> None:
            gcs.sendto(_frame(msg, 255), here)

        from_gcs(mavlink.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # arm 2
        await asyncio.sleep(0.2)
        assert len(_drain(vehicles[1])) == 1 and _drain(vehicles[0]) == []  # rule 2: its target only
        from_gcs(mavlink.MAVLink_request_data_stream_message(2, 1, 0, 10, 1))
        from_gcs(mavlink.MAVLink_command_long_message(2, 1, 511, 0, 31, 1e4, 0, 0, 0, 0, 0))
        from_gcs(mavlink.MAVLink_request_data_stream_message(1, 1, 0, 10, 1))
        await asyncio.sleep(0.2)
        assert _drain(vehicles[1]) == [] and fw.blocked == 2  # rule 3: not on the budgeted link
        assert len(_drain(vehicles[0])) == 1
        from_gcs(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # no target: every link
        await asyncio.sleep(0.2)
        assert [len(_drain(s)) for s in vehicles] == [1, 1]
        assert fw.to_station == 2 and fw.to_vehicles == 4
    finally:
        fw.close()
        for lk in links:
            lk.endpoint.close()
