"""Bytes per second on a link, by direction and message, from a flight's .tlog.

    python benchmarks/tlog_rates.py LOGDIR/flight.tlog [--from S] [--to S]

What the link budget (links/budget.py) plans is compared here with what crossed: a .tlog holds
every frame the commander accepted and sent, each after an 8-byte timestamp. Seconds are from
the first record; the default window is the whole file.
"""

from __future__ import annotations

import argparse
import struct
from collections import Counter

from links.stream import FrameSplitter
from links.transport import LinkStats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlog")
    ap.add_argument("--from", dest="t0", type=float, default=0.0)
    ap.add_argument("--to", dest="t1", type=float, default=float("inf"))
    a = ap.parse_args()
    data = open(a.tlog, "rb").read()
    i, first, last = 0, None, 0.0
    down: Counter[str] = Counter()
    up: Counter[str] = Counter()
    from pymavlink.dialects.v20 import common as mavlink

    while i + 8 < len(data):
        (stamp,) = struct.unpack(">Q", data[i:i + 8])
        frames = FrameSplitter(LinkStats()).feed(data[i + 8:i + 8 + 280])
        if not frames:
            break
        f = frames[0]
        i += 8 + len(f)
        t = stamp * 1e-6
        first = t if first is None else first
        if not a.t0 <= t - first <= a.t1:
            continue
        last = t - first
        mid = int.from_bytes(f[7:10], "little") if f[0] == 0xFD else f[5]
        name = mavlink.mavlink_map[mid].msgname if mid in mavlink.mavlink_map else str(mid)
        (up if f[5 if f[0] == 0xFD else 3] == 255 else down)[name] += len(f)
    span = max(last - a.t0, 1e-9)
    for label, c in (("down (vehicles -> commander)", down), ("up (commander -> vehicles)", up)):
        print(f"{label}: {sum(c.values()) / span:.0f} B/s")
        for k, v in c.most_common():
            print(f"  {k:<32} {v / span:8.1f} B/s")
    print(f"window {a.t0:g}..{last:.1f} s")


if __name__ == "__main__":
    main()
