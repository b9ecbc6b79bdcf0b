"""Bytes per second on a link, by direction and message, from a flight's .tlog; and the .tlog's
own growth against the link budget's count.

    python benchmarks/tlog_rates.py LOGDIR/flight.tlog [--from S] [--to S]
        [--plan URL --vehicles N --ts TS [--rtcm B/s]]

What the link budget (links/budget.py) plans is compared here with what crossed: a .tlog holds
every frame the commander accepted and sent, each after an 8-byte timestamp. Seconds are from
the first record; the default window is the whole file. The last lines give the .tlog's growth
(frames and their stamps) against the same frames counted at the budget's largest frame sizes,
and with ``--plan`` against the plan's own .tlog rate and frames a second.
"""

from __future__ import annotations

import argparse
from collections import Counter

from pymavlink.dialects.v20 import common as mavlink

from links import budget
from links.tlog import TLOG_RECORD, frame_ids, read_records
from links.transport import parse_address

GCS = 255  # the commander's system id: its frames are "up"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlog")
    ap.add_argument("--from", dest="t0", type=float, default=0.0)
    ap.add_argument("--to", dest="t1", type=float, default=float("inf"))
    ap.add_argument("--plan", metavar="URL", help="the link the flight used (its budget is compared)")
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--ts", type=float, default=0.2)
    ap.add_argument("--rtcm", type=float, default=0.0)
    a = ap.parse_args()
    records = read_records(open(a.tlog, "rb").read())
    if not records:
        raise SystemExit(f"{a.tlog}: no .tlog records")
    first = records[0][0]
    down: Counter[str] = Counter()
    up: Counter[str] = Counter()
    count: Counter[int] = Counter()
    tlog = counted = 0
    last = a.t0
    for t, f in records:
        if not a.t0 <= t - first <= a.t1:
            continue
        last = t - first
        mid, src = frame_ids(f)
        name = mavlink.mavlink_map[mid].msgname if mid in mavlink.mavlink_map else str(mid)
        (up if src == GCS else down)[name] += len(f)
        count[mid] += 1
        tlog += TLOG_RECORD + len(f)
        counted += TLOG_RECORD + (budget.frame_bytes(mid) if mid in mavlink.mavlink_map else len(f))
    span = max(last - a.t0, 1e-9)
    for label, c in (("down (vehicles -> commander)", down), ("up (commander -> vehicles)", up)):
        print(f"{label}: {sum(c.values()) / span:.0f} B/s")
        for k, v in c.most_common():
            print(f"  {k:<32} {v / span:8.1f} B/s")
    print(f"window {a.t0:g}..{last:.1f} s")
    frames = sum(count.values()) / span
    print(f".tlog: {tlog / span:.0f} B/s, {frames:.1f} records/s; the same frames at the budget's largest "
          f"sizes: {counted / span:.0f} B/s")
    if a.plan:
        p = budget.plan(parse_address(a.plan), a.vehicles, a.ts, rtcm=a.rtcm)
        print(f"plan for {a.vehicles} vehicles at Ts {a.ts:g}: .tlog {p.tlog:.0f} B/s, "
              f"{p.records:.1f} records/s (measured {tlog / span / p.tlog:.0%} of it)")


if __name__ == "__main__":
    main()
