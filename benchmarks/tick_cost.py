"""What a control tick costs per vehicle, for sizing a companion computer.

    python benchmarks/tick_cost.py [--n 1 2 3 6 12] [--ticks 60] [--repeats 3]

Each n flies the benchmark scenario (commander/bench.py's ClosedLoop: the paper's H = 15, Ts =
0.2, the missions' constraints, from the ground) as flights run it: the tick on the last
preparation (RTI), then the preparation of the next. Per tick it takes the wall time and the
process CPU time (every thread: the QP and any BLAS); CPU time is what a board has to supply,
and it is less disturbed than wall time by other work on a shared machine. The link's receive
path is added per vehicle at the plan's frame rate (13.4 us a frame, benchmarks/serial_receive.py).
The first 2 ticks (the problem's build) are left out. The summary line per n gives the CPU one
vehicle costs a second at Ts.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from commander.bench import ClosedLoop

RECEIVE_US_PER_FRAME = 13.4  # benchmarks/serial_receive.py on this machine


def measure(n: int, ticks: int, repeats: int) -> dict[str, float]:
    wall: list[float] = []
    cpu: list[float] = []
    for r in range(repeats):
        loop = ClosedLoop(n, rti=True, seed=r)
        for k in range(loop.warmup + ticks):
            w0, c0 = time.perf_counter(), time.process_time()
            loop.step()
            if k >= loop.warmup:
                wall.append(time.perf_counter() - w0)
                cpu.append(time.process_time() - c0)
    ts = loop.cfg.ts
    return {"n": n, "ticks": len(cpu), "wall_median_ms": 1e3 * float(np.median(wall)),
            "wall_p90_ms": 1e3 * float(np.percentile(wall, 90)), "cpu_median_ms": 1e3 * float(np.median(cpu)),
            "cpu_p90_ms": 1e3 * float(np.percentile(cpu, 90)),
            "cpu_per_vehicle_ms": 1e3 * float(np.median(cpu)) / n, "ts": ts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1, 2, 3, 6, 12])
    ap.add_argument("--ticks", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"load average {load:.1f} on {os.cpu_count()} cores at the start")
    print("   n  wall median/p90 ms  CPU median/p90 ms  CPU per vehicle ms  share of a core at Ts")
    frames = 2 / 0.2 + 5  # a vehicle's frames a second at Ts 0.2 on a radio's plan (pose x2, the 1 Hz ones)
    for n in a.n:
        m = measure(n, a.ticks, a.repeats)
        link = n * frames * RECEIVE_US_PER_FRAME * 1e-6  # s of CPU a second
        share = m["cpu_median_ms"] * 1e-3 / m["ts"] + link
        print(f"{n:4d}  {m['wall_median_ms']:8.2f} / {m['wall_p90_ms']:6.2f}   {m['cpu_median_ms']:8.2f} / "
              f"{m['cpu_p90_ms']:6.2f}   {m['cpu_per_vehicle_ms']:10.3f}          {share:6.1%}")
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
