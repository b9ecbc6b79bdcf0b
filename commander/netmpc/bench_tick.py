"""Per-tick timing of the Net-MPC backends side by side (issue 2 acceptance, issue 6 targets).

    .venv/bin/python -m commander.netmpc.bench_tick [--n 6 12] [--ticks 40] [--solvers osqp ...]

Runs the paper's hexagon climb (n = 6, graph of eq. 29) or a ring of n vehicles in closed loop on
the exact DQ kinematics and prints median / p90 / max tick time per backend and the ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from commander import dq
from commander.netmpc import MpcConfig, NetMpc

HEXAGON = np.array([(-2, 0, 10), (-1, 1.732, 10), (1, 1.732, 10), (2, 0, 10), (1, -1.732, 10),
                    (-1, -1.732, 10)], float)


def paper_graph() -> np.ndarray:
    """Eq. 29: vehicle i linked to the three vehicles of the other parity."""
    a = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            if (i - j) % 2:
                a[i, j] = 1.0
    return a


def ring_graph(n: int) -> np.ndarray:
    a = np.zeros((n, n))
    for i in range(n):
        a[i, (i + 1) % n] = a[(i + 1) % n, i] = 1.0
    return a


def scenario(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(adjacency, formation positions): the paper's hexagon for 6, else a ring of radius ~ n/3."""
    if n == 6:
        return paper_graph(), HEXAGON.copy()
    ang = 2 * np.pi * np.arange(n) / n
    rad = max(2.0, n / 3.0)
    return ring_graph(n), np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(n, 10.0)], axis=1)


def static_reference(targets: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    x = dq.from_position_yaw(targets, np.zeros(len(targets)))
    return np.repeat(x[:, None], horizon + 1, axis=1), np.zeros((len(targets), horizon, 6))


def ground_start(targets: np.ndarray, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = targets.copy()
    p[:, :2] += rng.uniform(-3, 3, size=(len(p), 2))
    p[:, 2] = 0.0
    return dq.from_position_yaw(p, np.zeros(len(p)))


def run(cfg: MpcConfig, n: int, ticks: int, seed: int = 0) -> tuple[np.ndarray, float, int]:
    """Closed loop; returns tick times (s), final max position error (m) and failed ticks."""
    adj, targets = scenario(n)
    mpc = NetMpc(cfg, adj, np.ones(n))
    xr, ur = static_reference(targets, cfg.horizon)
    x = ground_start(targets, seed)
    times, fails = [], 0
    for _ in range(ticks):
        t0 = time.perf_counter()
        res = mpc.tick(x, xr, ur)
        times.append(time.perf_counter() - t0)
        fails += not res.ok
        x = dq.step(x, res.u, cfg.ts)
    err = float(np.max(np.linalg.norm(dq.translation(x) - targets, axis=1)))
    return np.array(times), err, fails


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[6])
    ap.add_argument("--ticks", type=int, default=40)
    ap.add_argument("--solvers", nargs="+", default=["piqp", "osqp"])
    ap.add_argument("--ipopt-max-n", type=int, default=12, help="skip ipopt above this n")
    args = ap.parse_args(argv)
    print(f"{'n':>4} {'backend':>14} {'median ms':>10} {'p90 ms':>8} {'max ms':>8} {'final err m':>12} "
          f"{'fails':>5}")
    for n in args.n:
        med = {}
        runs = [("qp", s) for s in args.solvers] + ([("ipopt", "")] if n <= args.ipopt_max_n else [])
        for backend, solver in runs:
            cfg = MpcConfig(backend=backend, qp_solver=solver or "piqp")
            t, err, fails = run(cfg, n, args.ticks + 1)
            t = t[1:]  # the first tick builds the problem
            name = f"{backend}:{solver}" if solver else backend
            med[name] = np.median(t)
            print(f"{n:>4} {name:>14} {1e3 * np.median(t):>10.3f} {1e3 * np.percentile(t, 90):>8.3f} "
                  f"{1e3 * t.max():>8.3f} {err:>12.3e} {fails:>5}")
        if "ipopt" in med:
            for name, v in med.items():
                if name != "ipopt":
                    print(f"{n:>4} ratio ipopt / {name}: {med['ipopt'] / v:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
