"""A paper mission flown against the stub by the central commander and by six agent processes
(`swarm demo --distributed`), compared on `swarm report`'s number against the stub's ground
truth: the steady-state error for the hexagon, the RMS after settling for the moving ones.

    .venv/bin/python benchmarks/distributed_missions.py missions/square_chain.yaml \
        [--only central|distributed] [--faults FILE] [--out out/bench-distributed]

Prints one line per flight (the metric, the closest pair, separation violations, deadline
misses) and writes each flight's demo.json under --out.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from pathlib import Path

from commander.agent.demo import central_demo, distributed_demo
from commander.mission import load_mission


def _line(kind: str, res: dict) -> str:
    r = res.get("report") or {}
    return (f"{kind:12s} {res.get('metric')} {res.get('metric_value')!s:>24}  closest pair "
            f"{res.get('min_separation')}  separation violations {res.get('separation_violations')}  "
            f"deadline misses {r.get('deadline_misses')}  ticks {r.get('ticks')}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mission")
    p.add_argument("--only", choices=("central", "distributed"), default=None)
    p.add_argument("--faults", default=None, help="exchange faults (YAML) for the agents")
    p.add_argument("--out", default="out/bench-distributed")
    p.add_argument("--base-port", type=int, default=14740)
    p.add_argument("--zenoh-port", type=int, default=7650)
    a = p.parse_args()
    mission = load_mission(a.mission)
    out = Path(a.out) / f"{mission.name}-{time.strftime('%H%M%S')}"
    if a.only in (None, "central"):
        res = asyncio.run(central_demo(mission, out / "central", base_port=a.base_port))
        print(_line("central", res), flush=True)
    if a.only in (None, "distributed"):
        kw = {} if a.faults is None else {"exchange_faults": a.faults}
        res = asyncio.run(distributed_demo(mission, out / "distributed", base_port=a.base_port,
                                           zenoh_port=a.zenoh_port, **kw))
        print(_line("distributed", res), flush=True)
        print(json.dumps({"exit_codes": res["exit_codes"], "epoch_acks": res.get("epoch_acks"),
                          "station": res.get("station")}), flush=True)


if __name__ == "__main__":
    main()
