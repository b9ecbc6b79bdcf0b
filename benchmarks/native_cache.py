"""The native-code cache's worth: a fresh process's time to its first tick with an empty cache
(it compiles) against one with the cache filled (it loads), and ticks with no working compiler
(CC=false: CasADi's virtual machine and numpy) against compiled ones.

    .venv/bin/python benchmarks/native_cache.py [--repeats 5] [--ticks 20] [--n 6]

Each process is a fresh interpreter (``python -c``) with its own empty cache dir per repeat;
cold and warm runs alternate. Prints median and min-max over the repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence

# the hexagon mission's Net-MPC built and ticked once, as `swarm prepare` / the runner's warm-up
_FIRST_TICK = """
import json, logging, time
t0 = time.perf_counter()
logging.basicConfig(level=logging.INFO, format="%(name)s %(levelname)s %(message)s")
from commander.mission import load_mission
from commander.netmpc import NetMpc, native
m = load_mission("hexagon")
t1 = time.perf_counter()
mpc = NetMpc(m.mpc_config(), m.graph.adjacency, m.graph.pinned, list(m.ids))
x_ref, u_ref = m.reference(0.0, m.horizon, m.ts)
r = mpc.tick(x_ref[:, 0], x_ref, u_ref, 0.0)
t2 = time.perf_counter()
print(json.dumps({"ok": bool(r.ok), "import": t1 - t0, "first_tick": t2 - t1,
                  "compiled": len(native.compiled()), "cached": len(native.cached())}))
"""

# the benchmark scenario's closed loop (commander.bench), ticks after 2 warm-up ones
_TICKS = """
import json, statistics
from commander.bench import ClosedLoop
from commander.netmpc import native
full = ClosedLoop({n}).fly({ticks})
rti = ClosedLoop({n}, rti=True).fly({ticks})
print(json.dumps({{"tick": statistics.median(full.times), "rti_tick": statistics.median(rti.times),
                  "rti_prepare": statistics.median(rti.prep_times), "fails": full.fails + rti.fails,
                  "missing": len(native.missing())}}))
"""

_COMPILE = re.compile(r"compiled (\S+) in ([0-9.]+) s")


def child(code: str, cache: str, **env: str) -> tuple[dict, str, list[float]]:
    """The child's JSON line, its stderr and its libraries' compile times (s, from its log)."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "DQ_NET_MPC_CACHE": cache, **env})
    if out.returncode != 0:
        raise RuntimeError(out.stderr)
    return (json.loads(out.stdout.strip().splitlines()[-1]), out.stderr,
            [float(t) for _, t in _COMPILE.findall(out.stderr)])


def spread(xs: Sequence[float], scale: float = 1.0, unit: str = "s") -> str:
    v = [scale * x for x in xs]
    return f"median {statistics.median(v):.3f} {unit} (min {min(v):.3f}, max {max(v):.3f}, {len(v)} runs)"


def first_ticks(repeats: int) -> None:
    cold, warm, slowest = [], [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory(prefix="dq-native-bench-") as cache:
            c, _, times = child(_FIRST_TICK, cache)
            w, _, wtimes = child(_FIRST_TICK, cache)
        assert c["ok"] and w["ok"] and c["compiled"] > 0 and w["compiled"] == 0 and not wtimes, (c, w)
        cold.append(c["first_tick"])
        warm.append(w["first_tick"])
        slowest.append(max(times))
    print("hexagon (n=6) Net-MPC built + first tick, fresh process (imports excluded):")
    print(f"  empty cache (compiles {c['compiled']} libraries): {spread(cold)}")
    print(f"    its slowest library's compile (wall, until loaded): {spread(slowest)}")
    print(f"  filled cache (loads {w['cached']}, compiles 0):     {spread(warm)}")


def ticks(n: int, count: int, repeats: int) -> None:
    rows: dict[str, list[dict]] = {"compiled": [], "CC=false": []}
    with tempfile.TemporaryDirectory(prefix="dq-native-bench-") as cache:
        child(_FIRST_TICK, cache)  # (filled: the compiled rows time ticks, not compiles)
        for _ in range(repeats):
            for name, env in (("compiled", {}), ("CC=false", {"CC": "false"})):
                r, _, _ = child(_TICKS.format(n=n, ticks=count), cache, **env)
                assert r["fails"] == 0 and (r["missing"] > 0) == (name == "CC=false"), (name, r)
                rows[name].append(r)
    print(f"benchmark scenario n={n}, median of {count} ticks per run:")
    for name, rs in rows.items():
        for key, what in (("tick", "full tick"), ("rti_tick", "RTI feedback tick"),
                          ("rti_prepare", "RTI preparation")):
            print(f"  {name:9s} {what:18s} {spread([r[key] for r in rs], 1e3, 'ms')}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5, help="runs of each configuration (default 5)")
    p.add_argument("--ticks", type=int, default=20, help="measured ticks per run (default 20)")
    p.add_argument("--n", type=int, default=6, help="vehicles of the tick timing (default 6)")
    p.add_argument("--only", choices=("first-tick", "ticks"), default=None, help="one of the two parts")
    args = p.parse_args(argv)
    if args.only in (None, "first-tick"):
        first_ticks(args.repeats)
    if args.only in (None, "ticks"):
        ticks(args.n, args.ticks, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
