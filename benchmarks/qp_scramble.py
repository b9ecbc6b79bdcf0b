"""Scramble QPs above condensed.DENSE_MAX vehicles solved by pdas and by maintained QP solvers.

    python benchmarks/qp_solvers.py extract --only cross25 cross50 cross100   # the QPs (/tmp/qp_corpus)
    python benchmarks/qp_scramble.py [--sources cross25 ...] [--solvers ...] [--timeout 120] [--limit N]

Each (QP, solver) runs in a child process killed at ``--timeout`` seconds (counted as a failure:
at these sizes some solvers take minutes a QP), warm- or hot-started as qp_solvers.py does it.
Printed per source and solver: median / p99 / max time, iterations, failures (the solver's own
verdict or the timeout), "not solved" by qp_solvers' tolerances (dual and complementarity
residuals <= 1e-5, boxes to 1e-9, objective within 1e-6 of the best solver's), the largest
separation-row violation and the number of QPs with one above 1e-6 m (safety filter off: the QP's
own iterate).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import qp_solvers as qs  # noqa: E402

DEFAULT = ["pdas", "pdas-50", "daqp-ldp", "piqp", "osqp", "proxsuite"]


def _child(path: str, solver: str, out: Any) -> None:
    qp = qs.load(Path(path))
    qp.k(), qp.a()  # (formed before the clock, as qp_solvers.measure does)
    t0 = time.perf_counter()
    o = qs.SOLVERS[solver](qp)
    t = time.perf_counter() - t0
    c = qs.kkt(qp, o)
    out.send({"t": t, "it": o.iterations, "ok": o.ok, "u": o.u, **c,
              "obj": qs.objective(qp, o.u)})


def run_one(path: Path, solver: str, timeout: float) -> dict[str, Any] | None:
    """One solve in a child process; None past ``timeout`` s (or if it crashed)."""
    rx, tx = mp.Pipe(duplex=False)
    p = mp.get_context("fork").Process(target=_child, args=(str(path), solver, tx))
    p.start()
    got = rx.recv() if rx.poll(timeout) else None
    if p.is_alive():
        p.kill()
    p.join()
    return got


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--corpus", default=qs.CORPUS)
    ap.add_argument("--sources", nargs="+", default=["cross25", "cross50", "cross100"])
    ap.add_argument("--solvers", nargs="+", default=DEFAULT)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--limit", type=int, default=None, help="at most this many QPs a source (evenly spaced)")
    args = ap.parse_args()
    for src in args.sources:
        files = sorted((Path(args.corpus) / src).glob("*.npz"))
        if args.limit and len(files) > args.limit:
            files = [files[i] for i in np.linspace(0, len(files) - 1, args.limit).astype(int)]
        res = {s: [run_one(f, s, args.timeout) for f in files] for s in args.solvers if qs._have(s)}
        best = [min((r[j]["obj"] for r in res.values() if r[j] is not None and r[j]["ok"]), default=np.inf)
                for j in range(len(files))]
        print(f"\n{src}: {len(files)} QPs, timeout {args.timeout:.0f} s\n"
              "| solver | median ms | p99 ms | max ms | iters med/max | fails | not solved | dual res max "
              "| sep viol max m | QPs with sep viol |\n|---|---|---|---|---|---|---|---|---|---|")
        for s, rs in res.items():
            t = np.array([r["t"] if r is not None else args.timeout for r in rs]) * 1e3
            done = [r for r in rs if r is not None]
            its = [r["it"] for r in done] or [0]
            solved = sum(r is not None and r["ok"] and r["dual"] <= qs.KKT_TOL and r["comp"] <= qs.KKT_TOL
                         and r["primal"] <= 1e-9 and r["obj"] - b <= qs.OBJ_TOL * max(1.0, abs(b))
                         for r, b in zip(rs, best))
            print(f"| {s} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} | {t.max():.1f} | "
                  f"{np.median(its):.0f}/{max(its)} | {sum(r is None or not r['ok'] for r in rs)} | "
                  f"{len(rs) - solved} | {max((r['dual'] for r in done), default=np.nan):.1e} | "
                  f"{max((r['sep'] for r in done), default=np.nan):.2e} | "
                  f"{sum(r is None or r['sep'] > qs.ROW_TOL for r in rs)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
