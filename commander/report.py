"""`swarm report LOG`: the paper-style figures and the metrics table from a controller log.

Metrics are those of `swarm replicate` (commander.metrics), computed over the mission's
control ticks: in the commander's frame (what it measured) and, for stub flights, against the
stub's ground truth as well (DESIGN section 6).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from commander.flightlog import FlightLog, FlightLogError, read_flight_log
from commander.metrics import compute_metrics


def log_metrics(flight: FlightLog, against: str = "measured") -> dict[str, Any]:
    """Metrics of a flight; ``against`` = "measured" (commander frame) or "truth" (stub)."""
    h = flight.header
    poses = flight.measured if against == "measured" else flight.truth
    if poses is None or not len(flight.t):
        raise FlightLogError(f"log has no {'ticks' if not len(flight.t) else 'ground truth'}")
    ids = flight.ids
    adj = np.asarray(h["adjacency"])
    edges = [(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(adj)))]
    u_max = [0.0, 0.0, h.get("yaw_rate_max", np.inf), *h.get("v_max", [np.inf] * 3)]
    u_max[0] = u_max[1] = np.inf  # roll/pitch rates are not commanded over MAVLink
    solve = np.array([t.get("solve_time") or np.nan for t in flight.ticks], float)
    m = compute_metrics(flight.t, poses, flight.desired, flight.u, u_max=u_max, edges=edges,
                        d_max=h.get("d_max"), d_min=h.get("d_min"), solve_times=solve)
    m["deadline_misses"] = int(sum(bool(t.get("deadline_miss")) for t in flight.ticks))
    m["solver_failures"] = int(sum(1 for t in flight.ticks if t.get("ok") is False
                                   and not t.get("deadline_miss")))
    m["vehicles"] = len(ids)
    return m


def _mission_key(flight: FlightLog) -> str:
    src = flight.header.get("source") or flight.header.get("mission", "")
    return Path(str(src)).stem


def write_report(log_path: str | Path, out_dir: str | Path) -> Path:
    """Figures + metrics.json + metrics.md into out_dir; returns out_dir."""
    from commander.plots import scenario_figures
    from commander.replicate import PAPER, table

    flight = read_flight_log(log_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key = _mission_key(flight)
    rows = []
    result: dict[str, Any] = {"mission": flight.header.get("mission"), "log": str(log_path)}
    for against in ("measured", "truth"):
        if against == "truth" and flight.truth is None:
            continue
        m = log_metrics(flight, against)
        result[against] = m
        rows.append({"scenario": key, "backend": f"mavlink/{against}", "metrics": m, "paper": PAPER.get(key)})
    ok = np.isfinite(flight.measured[..., 0]).all(axis=1)
    adj = np.asarray(flight.header["adjacency"])
    edges = [(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(adj)))]
    if ok.any():
        scenario_figures(flight.t[ok], flight.measured[ok], flight.desired[ok], flight.u[ok], out,
                         title=f"{flight.header.get('mission')} (flight log)", edges=edges, ids=flight.ids)
    text = table(rows)
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    (out / "metrics.md").write_text("```\n" + text + "\n```\n")
    return out


def run(args: argparse.Namespace) -> int:
    try:
        out = write_report(args.log, args.out or Path(args.log).with_name("report"))
    except (FlightLogError, OSError, KeyError, ValueError) as exc:
        print(f"swarm report: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print((out / "metrics.json").read_text())
    else:
        print((out / "metrics.md").read_text().strip("`\n"))
        print(f"figures: {out}/")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("report", help="figures and metrics table from a flight's controller log")
    p.add_argument("log", help="controller log (flight.jsonl)")
    p.add_argument("--out", default=None, help="output folder (default: report/ beside the log)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
