"""`swarm replicate`: the paper's three scenarios in closed loop on the exact DQ kinematics.

No MAVLink: every tick the Net-MPC gets the true poses, its first input is applied for Ts with
the exact discrete map (dq.step, exact=True), and the metrics of commander.metrics are printed
beside the paper's Table 2. Figures go to the output folder (default out/replicate/).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from commander import dq
from commander.metrics import compute_metrics
from commander.mission import MISSIONS_DIR, Mission, MissionError, load_mission

log = logging.getLogger(__name__)

SCENARIOS = ("hexagon", "square_chain", "dynamic_circle")
# Paper Table 2: the error (m) and the iteration count of each scenario.
PAPER = {
    "hexagon": {"scenario": 1, "error": 8.95e-5, "iterations": 40, "metric": "steady_state_error"},
    "square_chain": {"scenario": 2, "error": 4.12e-2, "iterations": 718, "metric": "rms_after_settling"},
    "dynamic_circle": {"scenario": 3, "error": 8.83e-2, "iterations": 916, "metric": "rms_after_settling"},
}


@dataclass
class Run:
    """Arrays of one closed-loop run (tick k: state at t_k, the input applied over [t_k, t_k+Ts))."""

    mission: Mission
    times: np.ndarray  # (T,)
    measured: np.ndarray  # (T, n, 8)
    desired: np.ndarray  # (T, n, 8)
    inputs: np.ndarray  # (T, n, 6)
    solve_times: np.ndarray  # (T,)
    ok: np.ndarray  # (T,) bool
    slack: np.ndarray  # (T,)
    backend: str
    fallbacks: int = 0  # condensed QP ticks re-solved by the sparse QP (see netmpc/condensed.py)

    def metrics(self) -> dict[str, Any]:
        m = self.mission
        cfg = m.mpc_config(backend=self.backend)
        edges = [(m.ids.index(i), m.ids.index(j)) for i, j in m.graph.edges]
        out = compute_metrics(
            self.times, self.measured, self.desired, self.inputs,
            u_max=cfg.u_max, edges=edges, d_max=cfg.d_max, d_min=cfg.d_min, solve_times=self.solve_times,
            converge_tol=m.metrics.converge_tolerance, settle_tol=m.metrics.settle_tolerance,
            steady_window=m.metrics.steady_window,
        )
        out["solver_failures"] = int(np.sum(~self.ok))
        out["max_slack"] = float(np.max(self.slack)) if len(self.slack) else 0.0
        return out


def simulate(mission: Mission, backend: str = "qp", ticks: int | None = None, seed: int | None = None,
             progress: bool = True, t0: float = 0.0, initial: np.ndarray | None = None) -> Run:
    """Closed loop of ``ticks`` control periods (default: the mission's simulation.duration)."""
    from tqdm import tqdm

    from commander.netmpc import NetMpc

    cfg = mission.mpc_config(backend=backend)
    ts, h = cfg.ts, cfg.horizon
    n_ticks = int(round(mission.simulation.duration / ts)) if ticks is None else int(ticks)
    from commander.phase_sections import netmpc_phases

    mpc = NetMpc(cfg, mission.graph.adjacency, mission.graph.pinned, ids=mission.ids,
                 phases=netmpc_phases(mission, backend=backend))
    x = mission.initial_poses(seed) if initial is None else np.asarray(initial, float)
    n = mission.n
    T = n_ticks
    meas, des = np.empty((T, n, 8)), np.empty((T, n, 8))
    inputs, st = np.empty((T, n, 6)), np.empty(T)
    ok, slack = np.empty(T, bool), np.empty(T)
    times = t0 + ts * np.arange(T)
    bar = tqdm(total=T, desc=f"{mission.name} [{backend}]", unit="tick", disable=not progress, leave=False,
               file=sys.stderr)
    for k in range(T):
        t = float(times[k])
        x_ref, u_ref = mission.reference(t, h, ts)
        res = mpc.tick(x, x_ref, u_ref, t)
        meas[k], des[k], inputs[k] = x, x_ref[:, 0], res.u
        st[k], ok[k], slack[k] = res.solve_time, res.ok, res.slack
        if not res.ok:
            log.warning("%s tick %d: solver status %s", mission.name, k, res.status)
        x = dq.step(x, res.u, ts, exact=True)
        bar.update(1)
        if k % 10 == 0:
            err = np.linalg.norm(dq.translation(meas[k]) - dq.translation(des[k]), axis=-1).max()
            bar.set_postfix(err=f"{err:.2e}", solve=f"{1e3 * res.solve_time:.1f}ms")
    bar.close()
    fallbacks = sum(getattr(p, "fallbacks", 0) for p in mpc._problems.values())
    return Run(mission, times, meas, des, inputs, st, ok, slack, backend, fallbacks)


# ------------------------------------------------------------------------ output
def _fmt(v: Any, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def table(rows: list[dict[str, Any]]) -> str:
    """Plain-text table: our metrics beside the paper's Table 2."""
    head = ["scenario", "backend", "ticks", "converge", "paper it.", "steady err m", "RMS settled m",
            "paper err m", "max settled m", "att RMS rad", "u viol", "range viol", "sep viol",
            "median solve ms", "fails"]
    lines = []
    for r in rows:
        m, p = r["metrics"], PAPER.get(r["scenario"], {})
        lines.append([
            f"{p.get('scenario', '?')} {r['scenario']}", r["backend"], str(m["ticks"]),
            _fmt(m["ticks_to_converge"]), _fmt(p.get("iterations")), _fmt(m["steady_state_error"]),
            _fmt(m["rms_after_settling"]),
            _fmt(p.get("error")) + (" (ss)" if p.get("scenario") == 1 else " (RMS)"),
            _fmt(m["max_after_settling"]), _fmt(m["attitude_rms_after_settling"]),
            _fmt(m.get("input_violation")), _fmt(m.get("range_violation")),
            _fmt(m.get("separation_violation")),
            _fmt(1e3 * m["median_solve_time"], ".2f"), str(m["solver_failures"]),
        ])
    widths = [max(len(h), *(len(li[c]) for li in lines)) for c, h in enumerate(head)]
    out = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    out.append("  ".join("-" * w for w in widths))
    out += ["  ".join(c.ljust(w) for c, w in zip(li, widths)) for li in lines]
    return "\n".join(out)


def beats_paper(scenario: str, m: dict[str, Any]) -> bool:
    """Whether one scenario's metrics beat the paper's Table 2 (the replication's acceptance)."""
    p = PAPER[scenario]
    val = m[p["metric"]]
    ok = val is not None and val <= p["error"]
    if scenario == "hexagon":
        ok = ok and m["ticks_to_converge"] is not None and m["ticks_to_converge"] <= p["iterations"]
    return bool(ok and m.get("input_violation", 0.0) <= 1e-6 and m.get("range_violation", 0.0) == 0.0)


def run(args: argparse.Namespace) -> int:
    """Entry point of `swarm replicate`."""
    names = args.scenario or list(SCENARIOS)
    out_dir = Path(args.out)
    rows = []
    for name in names:
        try:
            mission = load_mission(name if Path(name).suffix else MISSIONS_DIR / f"{name}.yaml")
        except MissionError as e:
            print(f"swarm replicate: {e}", file=sys.stderr)
            return 2
        r = simulate(mission, backend=args.backend, ticks=args.ticks, progress=not args.json)
        m = r.metrics()
        key = Path(mission.source).stem
        m["beats_paper"] = beats_paper(key, m) if key in PAPER else None
        rows.append({"scenario": key, "backend": args.backend, "metrics": m,
                     "paper": PAPER.get(key)})
        if not args.no_figures:
            from commander.plots import scenario_figures

            edges = [(mission.ids.index(i), mission.ids.index(j)) for i, j in mission.graph.edges]
            files = scenario_figures(r.times, r.measured, r.desired, r.inputs, out_dir / key,
                                     title=f"{mission.name} ({args.backend})", edges=edges, ids=mission.ids)
            rows[-1]["figures"] = [str(f) for f in files]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(table(rows))
        if not args.no_figures:
            print(f"figures: {out_dir}/")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("replicate", help="reproduce the paper's three scenarios (closed loop, no MAVLink)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backend", choices=("qp", "ipopt"), default="qp", help="Net-MPC backend (default qp)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON instead of a table")
    p.add_argument("--out", default="out/replicate", help="folder for the figures (default out/replicate)")
    p.add_argument("--scenario", nargs="+", metavar="NAME",
                   help=f"scenario names or mission files (default: {' '.join(SCENARIOS)})")
    p.add_argument("--ticks", type=int, default=None, help="override the number of ticks of every scenario")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=run)
