"""A flight's true error from its log: the README "Model-aware" table's columns for one flight.

    python benchmarks/truth_summary.py OUT/flight.jsonl [--last 8] [--phase hold]

Prints the stub's truth against each vehicle's desired pose over the ticks of ``--phase`` (all
the mission's phases if not given; only its last ``--last`` s if given): horizontal and 3-D RMS,
per-axis RMS per vehicle, the largest error, and the closest true pair over the whole mission.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from commander import dq
from commander.flightlog import read_flight_log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path, help="flight.jsonl")
    ap.add_argument("--phase", help="only this phase's ticks")
    ap.add_argument("--last", type=float, help="only the last this many s of them")
    a = ap.parse_args(argv)
    f = read_flight_log(a.log)
    phase = np.array([t.get("phase") for t in f.ticks])
    truth = dq.translation(f.truth.reshape(-1, 8)).reshape(len(f.t), -1, 3)
    slot = dq.translation(f.desired.reshape(-1, 8)).reshape(len(f.t), -1, 3)
    mission = np.array([p is not None for p in phase]) & np.isfinite(truth).all(axis=(1, 2))
    sel = mission & ((phase == a.phase) if a.phase else True)
    if not sel.any():
        raise SystemExit(f"{a.log}: no ticks in phase {a.phase!r}")
    if a.last:
        sel &= f.t >= f.t[sel][-1] - a.last
    e = (truth - slot)[sel]
    print(f"{int(sel.sum())} ticks, {f.t[sel][0]:.1f}-{f.t[sel][-1]:.1f} s")
    h, d3 = np.sqrt(np.mean(np.sum(e[..., :2] ** 2, -1))), np.sqrt(np.mean(np.sum(e ** 2, -1)))
    print(f"truth RMS horizontal {h * 100:.2f} cm, 3-D {d3 * 100:.2f} cm, "
          f"max {np.linalg.norm(e, axis=-1).max() * 100:.1f} cm")
    for i, row in enumerate(np.sqrt(np.mean(e ** 2, axis=0)) * 100):
        print(f"  vehicle {i + 1}: x/y/z {row[0]:.2f} {row[1]:.2f} {row[2]:.2f} cm")
    p = truth[mission]
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
    print(f"closest true pair over the mission {np.nanmin(d):.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
