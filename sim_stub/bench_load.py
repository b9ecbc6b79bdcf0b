"""Measure the stub's CPU load: N vehicles at speed 1, process CPU time / wall time, stream rates.

    .venv/bin/python -m sim_stub.bench_load --vehicles 50 --seconds 20

The receiving side (counting every packet of every vehicle) runs in a child process, so the
figure is the stub's own cost.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import socket
import time

from sim_stub.config import DEFAULT_STREAMS, StubConfig
from sim_stub.stub import Stub

NAMES = {
    0: "HEARTBEAT",
    1: "SYS_STATUS",
    24: "GPS_RAW_INT",
    30: "ATTITUDE",
    31: "ATTITUDE_QUATERNION",
    32: "LOCAL_POSITION_NED",
    33: "GLOBAL_POSITION_INT",
    147: "BATTERY_STATUS",
    245: "EXTENDED_SYS_STATE",
    242: "HOME_POSITION",
    49: "GPS_GLOBAL_ORIGIN",
}


def _receiver(ports: list[int], seconds: float, warmup: float, q: mp.Queue) -> None:
    """Count messages per (vehicle, msgid) from the MAVLink 2 header (no full decode needed)."""
    socks = []
    for p in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind(("127.0.0.1", p))
        s.setblocking(False)
        socks.append(s)
    q.put("ready")
    import selectors

    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, i)
    counts: dict[tuple[int, int], int] = {}
    t_start = time.monotonic() + warmup
    t_end = t_start + seconds
    while time.monotonic() < t_end:
        for key, _ in sel.select(0.05):
            s = key.fileobj
            while True:
                try:
                    data = s.recv(2048)
                except BlockingIOError:
                    break
                if time.monotonic() < t_start or len(data) < 10 or data[0] != 0xFD:
                    continue
                mid = data[7] | (data[8] << 8) | (data[9] << 16)
                k = (key.data, mid)
                counts[k] = counts.get(k, 0) + 1
    q.put(counts)


async def _run(n: int, seconds: float, base: int, profile: str) -> None:
    ports = [base + i for i in range(n)]
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    warmup = 3.0
    proc = ctx.Process(target=_receiver, args=(ports, seconds, warmup, q))
    proc.start()
    assert q.get(timeout=20) == "ready"
    cfg = StubConfig(vehicles=n, api_ports=ports, local_ports=[0] * n, speed=1.0, profile=profile)
    async with Stub(cfg) as stub:
        await asyncio.sleep(warmup)
        c0, w0 = time.process_time(), time.monotonic()
        await asyncio.sleep(seconds)
        cpu, wall = time.process_time() - c0, time.monotonic() - w0
        ticks = stub.ticks
    counts = await asyncio.get_running_loop().run_in_executor(None, q.get)
    proc.join()
    print(
        f"{n} vehicles, profile {profile}, speed 1, {wall:.1f} s wall: stub process CPU {cpu:.2f} s "
        f"= {100 * cpu / wall:.1f} % of one core ({ticks} physics wake-ups)"
    )
    print(f"{'stream':<22}{'target Hz':>10}{'min Hz':>9}{'mean Hz':>9}{'max Hz':>9}  within 20 %")
    ok_all = True
    for mid, rate in DEFAULT_STREAMS.items():
        per = [counts.get((i, mid), 0) / seconds for i in range(n)]
        ok = all(abs(r - rate) <= 0.2 * rate for r in per) if rate * seconds >= 5 else all(r > 0 for r in per)
        ok_all &= ok
        print(
            f"{NAMES[mid]:<22}{rate:>10.1f}{min(per):>9.2f}{sum(per) / n:>9.2f}{max(per):>9.2f}  "
            f"{'yes' if ok else 'NO'}"
        )
    print("all streams at rate:", ok_all, "| under one core:", cpu / wall < 1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--base-port", type=int, default=34540)
    ap.add_argument("--profile", default="ideal")
    a = ap.parse_args()
    asyncio.run(_run(a.vehicles, a.seconds, a.base_port, a.profile))


if __name__ == "__main__":
    main()
