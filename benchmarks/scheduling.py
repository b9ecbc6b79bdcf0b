"""What the solver process's scheduling buys on a loaded machine (commander/solver_process.py).

    .venv/bin/python benchmarks/scheduling.py [--busy 6] [--samples 150] [--repeats 3]

A fixed computation the size of a scramble tick's dense work at n = 6 (a 360 x 360 Cholesky and
a pure-Python loop, ~5 ms on an idle core) is timed in a child process under each policy, with
``--busy`` CPU-bound processes beside it (the six PX4 SITL instances of a real-PX4 flight, or
the acceptance test's busy loops), and once on the idle machine as the baseline. Policies: the
default share (nice 0), nice -10, and SCHED_FIFO priority 10 (what the solver asks for). Each
line: median, p90, p99 and max of one sample's wall time (ms), the median's ratio to the idle
baseline, and the spread of the medians over ``--repeats``. Needs root or CAP_SYS_NICE for the
last two policies (else they are reported as not permitted).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys

_CHILD = r"""
import os, sys, time
os.environ["OPENBLAS_NUM_THREADS"] = "1"
import numpy as np
policy, samples = sys.argv[1], int(sys.argv[2])
try:
    if policy == "fifo":
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    elif policy == "nice-10":
        os.setpriority(os.PRIO_PROCESS, 0, -10)
except OSError as exc:
    print("denied", exc.strerror)
    sys.exit(0)
rng = np.random.default_rng(0)
a = rng.random((360, 360))
k = a @ a.T + 360 * np.eye(360)
out = []
for _ in range(samples):
    t = time.perf_counter()
    np.linalg.cholesky(k)
    s = 0
    for i in range(20000):
        s += i
    out.append(time.perf_counter() - t)
    time.sleep(0.01)  # a solver waits for its next tick between solves
print(" ".join(f"{x:.6f}" for x in out))
"""

POLICIES = ("nice0", "nice-10", "fifo")


def _sample(policy: str, samples: int) -> list[float] | str:
    out = subprocess.run([sys.executable, "-c", _CHILD, policy, str(samples)], capture_output=True,
                         text=True, check=True).stdout.strip()
    if out.startswith("denied"):
        return out
    return [float(x) * 1e3 for x in out.split()]


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy", type=int, default=6, help="CPU-bound processes beside the solver")
    ap.add_argument("--samples", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    base = [statistics.median(_sample("nice0", args.samples)) for _ in range(args.repeats)]
    idle = statistics.median(base)
    print(f"machine: {os.cpu_count()} cores; {args.busy} busy processes; {args.samples} samples x "
          f"{args.repeats} repeats")
    print(f"{'policy':>16} {'median ms':>10} {'spread':>13} {'p90':>7} {'p99':>7} {'max':>7} {'ratio':>6}")
    print(f"{'idle (baseline)':>16} {idle:10.2f} {min(base):6.2f}-{max(base):<6.2f}")
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    try:
        for policy in POLICIES:
            runs = [_sample(policy, args.samples) for _ in range(args.repeats)]
            if isinstance(runs[0], str):
                print(f"{policy:>16} {runs[0]}")
                continue
            meds = [statistics.median(r) for r in runs]
            every = [x for r in runs for x in r]
            med = statistics.median(meds)
            print(f"{policy:>16} {med:10.2f} {min(meds):6.2f}-{max(meds):<6.2f} {_pct(every, 0.9):7.2f} "
                  f"{_pct(every, 0.99):7.2f} {max(every):7.1f} {med / idle:5.2f}x")
    finally:
        for p in busy:
            p.kill()
            p.wait()


if __name__ == "__main__":
    main()
