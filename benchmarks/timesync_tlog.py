"""How late PX4 v1.16's poses arrived, by its own clock: a recorded .tlog through links.timesync.

    .venv/bin/python benchmarks/timesync_tlog.py [TLOG]

(default: the recorded six-vehicle SIH hexagon flight in tests/data/px4-sih-v1.16/). The
recording has no TIMESYNC round trips (the commander of the time sent none), so each of PX4's own
TIMESYNC requests stands in for an answer (sent and received at its arrival: the map includes
their one-way delay). Per vehicle it prints the ODOMETRY delivery delay (arrival minus the stamp
mapped onto the host's clock) percentiles, how many poses came over 0.1 s and 0.5 s late, the
fitted clock rate's range and the estimator's resets.
"""

from __future__ import annotations

import argparse
import gzip
import tempfile
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from links.timesync import ClockSync
from sim_stub import fit_response as fr

TLOG = fr.DATA / fr.TLOG


def replay(path: Path) -> tuple[dict[int, ClockSync], dict[int, list[float]], dict[int, list[float]]]:
    """(clock map, ODOMETRY delays s, fitted rates) per system id of a (gzipped) .tlog."""
    with tempfile.TemporaryDirectory() as tmp:
        raw = path.read_bytes()
        plain = Path(tmp) / "flight.tlog"
        plain.write_bytes(gzip.decompress(raw) if path.suffix == ".gz" else raw)
        conn = mavutil.mavlink_connection(str(plain), dialect="common")
        now = [0.0]
        syncs: dict[int, ClockSync] = {}
        delays: dict[int, list[float]] = {}
        rates: dict[int, list[float]] = {}
        while (m := conn.recv_match(blocking=False)) is not None:
            kind, s = m.get_type(), m.get_srcSystem()
            now[0] = m._timestamp
            if kind == "TIMESYNC" and m.tc1 == 0:
                sync = syncs.setdefault(s, ClockSync(f"vehicle {s}", clock=lambda: now[0]))
                sync.add_sample(now[0], m.ts1 * 1e-9, now[0])
                if sync.known:
                    rates.setdefault(s, []).append(sync.rate)
            elif kind == "ODOMETRY" and s in syncs:
                mapped = syncs[s].to_local(m.time_usec * 1e-6)
                if mapped is not None:
                    delays.setdefault(s, []).append(now[0] - mapped)
        conn.close()
    return syncs, delays, rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlog", nargs="?", type=Path, default=TLOG)
    args = ap.parse_args()
    syncs, delays, rates = replay(args.tlog)
    print("vehicle  poses  delay ms: p5 p25 p50 p75 p95 p99  >0.1s >0.5s  rate min-max  resets")
    for s in sorted(delays):
        d = np.array(delays[s])
        p = " ".join(f"{x:6.1f}" for x in np.percentile(d, [5, 25, 50, 75, 95, 99]) * 1e3)
        r = rates[s]
        print(f"{s:7d} {len(d):6d}  {p}  {int((d > 0.1).sum()):5d} {int((d > 0.5).sum()):5d}"
              f"  {min(r):.3f}-{max(r):.3f}  {syncs[s].resets:6d}")


if __name__ == "__main__":
    main()
