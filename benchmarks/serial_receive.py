"""CPU a serial link's receive path costs per frame, through a real pseudo-terminal.

    python benchmarks/serial_receive.py [--frames 20000] [--library fast|classic]

A writer thread pushes a vehicle's telemetry mix (LOCAL_POSITION_NED, ATTITUDE, HEARTBEAT,
SYS_STATUS) into the pty's master in 512-byte writes; the endpoint (links/stream.py) reads the
slave through the chosen asyncio serial library and decodes every frame. Printed: this process's
CPU time per frame (the loop, the library's reads, the frame splitter, the per-frame checks and
the decode). ``classic`` is pyserial-asyncio (not a dependency: install it to compare).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import threading
import time
import tty

from pymavlink.dialects.v20 import common as mavlink

import links.stream as stream
from links.transport import MavEndpoint


def frames(n: int) -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    kinds = [lambda k: enc.local_position_ned_encode(k, 1.0, 2.0, -10.0, 0.1, 0.2, 0.3),
             lambda k: enc.attitude_encode(k, 0.01, 0.02, 1.5, 0.001, 0.002, 0.003),
             lambda k: enc.heartbeat_encode(2, 12, 129, 393216, 4),
             lambda k: enc.sys_status_encode(1, 1, 1, 500, 12000, -1, 80, 0, 0, 0, 0, 0, 0)]
    out = bytearray()
    for k in range(n):
        m = kinds[k % 4](k)
        out += m.pack(enc)
        enc.seq = (enc.seq + 1) % 256
    return bytes(out)


async def run(n: int) -> tuple[float, float, int]:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    path = os.ttyname(slave)
    ep = await MavEndpoint.open(f"serial://{path}:921600")
    got = [0]
    ep.subscribe(1, lambda msg, addr: got.__setitem__(0, got[0] + 1))
    data = frames(n)

    def write() -> None:
        for i in range(0, len(data), 512):
            os.write(master, data[i:i + 512])
            time.sleep(0.0002)

    t0, c0 = time.perf_counter(), time.process_time()
    w = threading.Thread(target=write)
    w.start()
    while got[0] < n and time.perf_counter() - t0 < 60:
        await asyncio.sleep(0.01)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    w.join()
    ep.close()
    os.close(master)
    os.close(slave)
    return wall, cpu, got[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--library", choices=("fast", "classic"), default="fast")
    a = ap.parse_args()
    if a.library == "classic":
        import serial_asyncio

        class Quiet(serial_asyncio.SerialTransport):
            pass

        stream._QuietSerialTransport = Quiet  # type: ignore[misc]
    wall, cpu, got = asyncio.run(run(a.frames))
    print(f"{a.library}: {got} frames in {wall:.2f} s wall, {cpu:.2f} s CPU (both threads): "
          f"{1e6 * cpu / max(got, 1):.1f} us per frame")


if __name__ == "__main__":
    main()
