"""The benchmark scenarios (``swarm bench``, commander/bench.py, and the tests): the paper's
hexagon climb (n = 6, graph of eq. 29) or a ring of n vehicles, from perturbed ground starts."""

from __future__ import annotations

import os

import numpy as np

from commander import dq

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
    """Each vehicle linked to the next, the last to the first; one vehicle alone has no edge
    (the commander beside its one vehicle, on a companion computer)."""
    a = np.zeros((n, n))
    for i in range(n):
        if (i + 1) % n != i:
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


# ---------------------------------------------------------------- active-set changes and obstacles
# python commander/netmpc/bench_tick.py [--before REV] [--repeats R]: the tick times around a
# vehicle leaving and coming back, and with obstacles, at n = 6 (missions/hexagon.yaml) and n = 50
# (``swarm bench``'s ring). Ticks as the runner's solver process runs them: tick_prepared on the
# references of the last prepare. ``--before REV``: the same measurement of the code at git
# revision REV (extracted to a temp dir, run in a subprocess; it has no obstacles argument).

_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_WARMUP, _STEADY, _GONE = 30, 20, 5  # ticks: the climb, the steady sample, ticks with a vehicle gone


def _swarm(n: int) -> tuple[object, np.ndarray, np.ndarray, np.ndarray]:
    """(config, adjacency, pin weights, formation positions) as a flight builds its NetMpc."""
    if n == 6:
        from commander.mission import load_mission

        mission = load_mission(os.path.join(_REPO, "missions", "hexagon.yaml"))  # (whichever commander)
        return mission.mpc_config(), mission.graph.adjacency, mission.graph.pinned, HEXAGON.copy()
    from commander.bench import bench_config

    adj, targets = scenario(n)
    return bench_config(n), adj, np.ones(n), targets


def _near_obstacles(targets: np.ndarray, k: int) -> np.ndarray:
    """k spheres of radius 0.8 m, 1.6 m outward of k slots: their surfaces 0.8 m from a vehicle
    in formation (rows near enough to be screened every tick, none active)."""
    centre = targets.mean(axis=0)
    idx = np.linspace(0, len(targets) - 1, k).astype(int)
    out = targets[idx] - centre
    out[:, 2] = 0.0
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
    return np.concatenate([targets[idx] + 1.6 * out, np.full((k, 1), 0.8)], axis=1)


def measure(n: int, drop: int, prebuild: bool, obstacles: bool) -> dict[str, list[float]]:
    """One flight's tick times (s): steady, the first and second tick after vehicle ``drop``'s
    pose goes NaN, the first after it is back; with ``obstacles`` also steady ticks with three
    near obstacles and the dropped vehicle as one (r = d_min + 0.5) while it is gone."""
    from commander.netmpc import NetMpc

    cfg, adj, pin, targets = _swarm(n)
    mpc = NetMpc(cfg, adj, pin)
    xr, ur = static_reference(targets, cfg.horizon)
    x = ground_start(targets, seed=drop)
    out: dict[str, list[float]] = {k: [] for k in ("steady", "steady k=3", "drop", "drop +1", "rejoin")}

    def tick(poses: np.ndarray, obs: np.ndarray | None, key: str | None) -> None:
        nonlocal x
        args = (poses, 0.0) if obs is None else (poses, 0.0, obs)
        r = mpc.tick_prepared(*args)
        if not r.ok:
            raise RuntimeError(r.status)
        if key is not None:
            out[key].append(r.solve_time)
        x = dq.step(x, r.u, cfg.ts)
        mpc.prepare(xr, ur)

    mpc.tick(x, xr, ur)  # the warm-up's build
    mpc.prepare(xr, ur)
    if prebuild:
        mpc.prebuild()
    for _ in range(_WARMUP):
        tick(x, None, None)
    near = _near_obstacles(targets, 3) if obstacles else None
    for k in range(2 * _STEADY):
        tick(x, near if k % 2 else None, "steady k=3" if k % 2 and obstacles else "steady")
    for k in range(_GONE):
        gone = x.copy()
        gone[drop] = np.nan
        obs = np.array([[*translation_of(x[drop]), (cfg.d_min or 1.0) + 0.5]]) if obstacles else None
        tick(gone, obs, "drop" if k == 0 else "drop +1" if k == 1 else None)
    tick(x, None, "rejoin")
    return out


def translation_of(x: np.ndarray) -> np.ndarray:
    return dq.translation(x[None])[0]


def _worker(argv: list[str]) -> None:
    import json

    n, repeats, prebuild, obstacles = (int(a) for a in argv[:4])
    times: dict[str, list[float]] = {}
    for r in range(repeats):
        for k, v in measure(n, (2 + r) % n, prebuild, obstacles).items():
            times.setdefault(k, []).extend(v)
    print(json.dumps(times))


def _run(tree: str, n: int, repeats: int, prebuild: bool, obstacles: bool) -> dict[str, list[float]]:
    import json
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": tree}  # (its commander package, this file's measurement)
    argv = [__file__, "--worker", str(n), str(repeats), str(int(prebuild)), str(int(obstacles))]
    code = f"import runpy, sys; sys.argv = {argv!r}; runpy.run_path({__file__!r}, run_name='__main__')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=3600,
                         cwd=tree)  # (-c puts the cwd first on sys.path)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _row(label: str, times: dict[str, list[float]]) -> str:
    cells = []
    for k in ("steady", "steady k=3", "drop", "drop +1", "rejoin"):
        t = np.array(times.get(k, [])) * 1e3
        cells.append(f"{np.median(t):7.2f} [{t.min():6.2f}, {t.max():6.2f}]" if t.size else f"{'-':>24}")
    return f"| {label:<26} | " + " | ".join(cells) + " |"


def main() -> None:
    import argparse
    import subprocess
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--before", help="git revision to measure too (the code before a change)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 50])
    args = ap.parse_args()
    here = _REPO
    with tempfile.TemporaryDirectory(prefix="bench-before-") as old:
        if args.before:
            archive = subprocess.run(["git", "-C", here, "archive", args.before, "commander"], check=True,
                                     capture_output=True).stdout
            subprocess.run(["tar", "-x", "-C", old], input=archive, check=True)
        print("tick wall times, ms: median [min, max] over", args.repeats, "flights (a drop / rejoin: one "
              "tick a flight; steady: 20 a flight)")
        heads = ("steady", "steady, 3 obstacles", "first after a drop", "second after a drop",
                 "first after rejoin")
        print("| version, n                 | " + " | ".join(f"{k:<24}" for k in heads) + " |")
        for n in args.sizes:
            if args.before:
                print(_row(f"before ({args.before[:10]}), n={n}", _run(old, n, args.repeats, False, False)),
                      flush=True)
            print(_row(f"after, n={n}", _run(here, n, args.repeats, False, False)), flush=True)
            print(_row(f"after + obstacles, n={n}", _run(here, n, args.repeats, False, True)), flush=True)
            print(_row(f"after + prebuild, n={n}", _run(here, n, args.repeats, True, True)), flush=True)


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["--worker"]:
        _worker(sys.argv[2:])
    else:
        main()
