"""A tiny asyncio pymavlink ground station for the stub tests (real UDP on 127.0.0.1)."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink


class Gcs(asyncio.DatagramProtocol):
    """Listens where a vehicle streams to; records every message with its wall time."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True
        self.msgs: list[tuple[float, Any]] = []
        self.vehicle_addr: tuple[str, int] | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.port = 0

    @classmethod
    async def open(cls, port: int = 0) -> Gcs:
        loop = asyncio.get_running_loop()
        _, proto = await loop.create_datagram_endpoint(cls, local_addr=("127.0.0.1", port))
        return proto

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.port = transport.get_extra_info("sockname")[1]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.vehicle_addr = addr
        for m in self.dec.parse_buffer(data) or []:
            self.msgs.append((time.monotonic(), m))

    def close(self) -> None:
        if self.transport:
            self.transport.close()

    def send(self, msg: Any) -> None:
        self.send_raw(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        assert self.vehicle_addr is not None, "no packet from the vehicle yet"
        self.transport.sendto(data, self.vehicle_addr)

    def of_type(self, name: str, since: float = 0.0) -> list[Any]:
        return [m for t, m in self.msgs if t >= since and m.get_type() == name]

    async def wait_for(
        self, name: str, cond=lambda m: True, timeout: float = 5.0, since: float | None = None
    ) -> Any:
        since = time.monotonic() if since is None else since
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, m in self.msgs:
                if t >= since and m.get_type() == name and cond(m):
                    return m
            await asyncio.sleep(0.01)
        raise TimeoutError(f"no {name} matching within {timeout} s")

    async def command(
        self, sysid: int, cmd: int, *params: float, timeout: float = 2.0, target_comp: int = 1
    ) -> Any:
        p = list(params) + [0.0] * (7 - len(params))
        since = time.monotonic()
        self.send(mavlink.MAVLink_command_long_message(sysid, target_comp, cmd, 0, *p))
        return await self.wait_for("COMMAND_ACK", lambda m: m.command == cmd, timeout, since)

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))


async def open_stub(n: int = 1, gcs_cls: type = Gcs, **kw: Any) -> tuple[Any, list[Any]]:
    """A stub of n vehicles, each streaming its API link to its own fresh ground station."""
    from sim_stub import Stub, StubConfig

    gcs = [await gcs_cls.open() for _ in range(n)]
    cfg = StubConfig(vehicles=n, api_ports=[g.port for g in gcs], local_ports=[0] * n, **kw)
    stub = await Stub(cfg).start()
    for g in gcs:
        await g.wait_for("HEARTBEAT", timeout=3, since=0.0)
    return stub, gcs


async def close_stub(stub: Any, gcs: list[Any]) -> None:
    await stub.stop()
    for g in gcs:
        g.close()
    assert stub.tick_errors == 0
