"""Which response model predicts real PX4's position best: the estimator and the Net-MPC's prediction
replayed on the real PX4 v1.16 SIH recordings.

    .venv/bin/python benchmarks/px4_estimator_replay.py [--data step hexagon] [--models NAME ...]
        [--measurement sample period_mean] [--measurement-std 0.1] [--disturbance-std 0.1] [--z]

The commander flies on PX4's position, so a model is judged by how well it predicts the position
over the Net-MPC's horizon. On each recording (the step responses' x and y; the six vehicles' x and
y of the hexagon flight's .tlog) the filter (commander.estimation.AxisEstimator) runs every Ts =
0.2 s, the commander's tick: it is told the setpoint held over the period just ended (its time
average, on PX4's clock) and measures either the latest ODOMETRY velocity (``sample``, aged to the
tick) or the period's mean velocity, the ODOMETRY position's increment over the period
(``period_mean``, commander.period_velocity.PeriodVelocity, as the commander computes it; its
smoother passes PX4's noise-free samples unchanged, docs/flying.md). At each
tick the Net-MPC's own prediction (commander.netmpc.response.axis_prediction: the period's mean
velocity from the state, d and the commands) under the setpoints that followed gives the
displacement over the next 1 and 3 s (5 and 15 ticks), scored against the recorded ODOMETRY
position's (RMS over the predictions and axes): the model the recordings favour makes it smallest.
The first row is the response file as a mission flies it (its xy model and ``estimator`` section),
then every candidate (CANDIDATES: each fitted on the recordings, the command in its ``fitted``)
under each measurement and noise setting; the ranking is the two recordings' 3 s RMS averaged.
``--z`` scores the file's z model on z instead.

Printed first, per recording: the white noise the ODOMETRY velocity's second differences allow
(std(v[k+1] - 2 v[k] + v[k-1]) / sqrt(6), a white noise's share of them), per axis, the largest
over the vehicles: the bound a ``measurement_std`` of the latest sample rests on; and how far the
position strays from that velocity's integral (drift_from_velocity), which only the period mean sees.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from commander.estimation import AxisEstimator, EstimatorSpec  # noqa: E402
from commander.identify import AxisModel  # noqa: E402
from commander.identify_cli import Series, load_csv, load_tlog  # noqa: E402
from commander.mission import load_mission  # noqa: E402
from commander.netmpc.response import axis_prediction, toeplitz_block  # noqa: E402
from commander.period_velocity import PeriodVelocity  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = ROOT / "tests" / "data" / "px4-sih-v1.16"
DATA = RECORDINGS / "step-responses"
HEXAGON = RECORDINGS / "hexagon-flight" / "flight.tlog.gz"
RESPONSE = ROOT / "missions" / "responses" / "px4-sih-v1.16.yaml"
MISSION = ROOT / "missions" / "square_chain.yaml"  # (any mission: the response file's sections replace its)
TS = 0.2  # s, the commander's tick (every mission's controller.ts)
HORIZON = 15  # ticks, the Net-MPC's (3 s)
AXES = (0, 1)  # x, y (NED): the horizontal axes the xy model covers


@dataclass(frozen=True)
class Candidate:
    """A horizontal response model and the fit it came from (each on the real recordings)."""

    name: str
    model: AxisModel
    fitted: str


_STEP = "swarm identify tests/data/px4-sih-v1.16/step-responses --axes xy"
_HEX = "swarm identify tests/data/px4-sih-v1.16/hexagon-flight/flight.tlog.gz --axes xy"
ODOMETRY_FIT = AxisModel(gain=1.0083, tau=0.3217, slow_share=0.3738, tau_slow=5.2557, delay=0.1719)
POSITION_FIT = AxisModel(gain=1.0388, tau=0.5272, slow_share=0.2388, tau_slow=17.2939, delay=0.0891)
CANDIDATES: tuple[Candidate, ...] = (
    Candidate("odometry", ODOMETRY_FIT, f"{_STEP} --velocity odometry (the px4 response file's xy)"),
    Candidate("odometry, acc 8.55",
              AxisModel(gain=1.0084, tau=0.3218, slow_share=0.3738, tau_slow=5.2573, delay=0.1718,
                        acc_max=8.5519),
              f"{_STEP} --velocity odometry --acc-limit"),
    Candidate("odometry, acc 4.04", replace(ODOMETRY_FIT, acc_max=4.04),
              f"acc_max: the median of the six vehicles' {_HEX} --velocity odometry --acc-limit"),
    Candidate("position2", POSITION_FIT, f"{_STEP} --velocity position --order 2"),
    Candidate("position2, acc 3.02",
              AxisModel(gain=1.0378, tau=0.5197, slow_share=0.2394, tau_slow=16.8881, delay=0.0674,
                        acc_max=3.0162),
              f"{_STEP} --velocity position --order 2 --acc-limit"),
    Candidate("position2, acc 3.99", replace(POSITION_FIT, acc_max=3.99),
              f"acc_max: the median of the six vehicles' {_HEX} --velocity position --acc-limit"),
    Candidate("position1", AxisModel(gain=0.8496, tau=0.7072, delay=0.0376),
              f"{_STEP} --velocity position (order auto: 1)"),
    Candidate("position1, acc 2.74", AxisModel(gain=0.8489, tau=0.6976, delay=0.0298, acc_max=2.7368),
              f"{_STEP} --velocity position --acc-limit (order auto: 1)"),
    Candidate("profile", AxisModel(gain=1.047, tau=0.503, slow_share=0.240, tau_slow=19.97, delay=0.114),
              "python -m sim_stub.fit_response (the stub's px4 profile: all 4508 samples, position-derived)"),
)
MEASUREMENTS = ("sample", "period_mean")


def white_noise_bound(v: np.ndarray) -> np.ndarray:
    """(axes,) the largest white noise the samples v (k, axes) can carry: a white noise of std s
    gives second differences of std s sqrt(6), anything smooth adds to them."""
    d2 = v[2:] - 2.0 * v[1:-1] + v[:-2]
    return np.std(d2, axis=0) / np.sqrt(6.0)


def drift_from_velocity(s: Series, gap: float = 0.1) -> np.ndarray:
    """(3,) the largest gap (m) between the position's displacement and the ODOMETRY velocity's
    integral (trapezoidal) from the start of each stretch of usable samples (none further apart
    than ``gap`` s), per axis: what the latest velocity sample cannot see."""
    t, p, v = s.rec.t[s.usable], s.rec.pos[s.usable], s.rec.vel_odo[s.usable]
    cuts = np.flatnonzero(np.diff(t) > gap) + 1
    out = np.zeros(3)
    for ts_, ps, vs in zip(np.split(t, cuts), np.split(p, cuts), np.split(v, cuts), strict=True):
        step = 0.5 * (vs[1:] + vs[:-1]) * np.diff(ts_)[:, None]
        integral = np.vstack([np.zeros(3), np.cumsum(step, axis=0)])
        out = np.maximum(out, np.max(np.abs(ps - ps[0] - integral), axis=0))
    return out


def held_mean(t_sp: np.ndarray, sp: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(len(edges) - 1, cols) the time average of the held setpoints sp (m, cols), each in force from
    t_sp until the next, over each interval [edges[i], edges[i + 1]) (0 before the first)."""
    k = np.argsort(t_sp, kind="stable")
    t_sp, sp = t_sp[k], sp[k]
    cum = np.vstack([np.zeros(sp.shape[1]), np.cumsum(sp[:-1] * np.diff(t_sp)[:, None], axis=0)])
    i = np.searchsorted(t_sp, edges, side="right") - 1
    inside = i >= 0
    ic = np.maximum(i, 0)
    integral = np.where(inside[:, None], cum[ic] + sp[ic] * (edges - t_sp[ic])[:, None], 0.0)
    return np.diff(integral, axis=0) / np.diff(edges)[:, None]


def prediction_errors(s: Series, model: AxisModel, spec: EstimatorSpec, measurement: str,
                      axes: tuple[int, ...] = AXES, ts: float = TS, horizon: int = HORIZON) -> np.ndarray:
    """(predictions, horizon) predicted minus recorded displacement (m) after 1..horizon ticks, for
    every tick of the usable span that has a whole horizon ahead, on each axis of ``axes``."""
    rec, usable = s.rec, s.usable
    t_use = rec.t[usable]
    grid = np.arange(t_use[0], t_use[-1] - ts, ts)
    u_all = held_mean(rec.t_sp, rec.sp[:, list(axes)], grid)  # u_all[k]: held over [grid[k], grid[k+1])
    io = np.searchsorted(rec.t, grid, side="right") - 1  # the latest sample at each tick
    ok = usable[np.maximum(io, 0)] & (io >= 0)
    pos = np.column_stack([np.interp(grid, rec.t, rec.pos[:, a]) for a in axes])  # where it is at each tick
    pred = axis_prediction(model, ts, horizon, spec.kind)
    toe = toeplitz_block(pred.g)
    n = len(axes)
    f = AxisEstimator(model, n, spec, ts)
    period = PeriodVelocity(1, ts)
    running = False
    errs = []
    for k in range(1, len(grid) - horizon):
        if not ok[k]:
            running = False
            continue
        age = grid[k] - rec.t[io[k]]
        vel = rec.vel_odo[io[k]]
        y, y_age = vel[list(axes)], np.full(n, age)
        if measurement == "period_mean":
            mean, m_age = period.measure(grid[k], rec.pos[io[k]][None], vel[None], np.array([age]))
            y, y_age = mean[0, list(axes)], np.full(n, m_age[0])
        if not running:
            f.reset(np.arange(n), velocity=y)
            running = True
            continue
        f.update(u_all[k - 1], y, y_age, ts)
        if not ok[k:k + horizon + 1].all():
            continue
        u = u_all[k:k + horizon]  # (horizon, n) the commands that followed
        mean_v = f.x @ pred.o.T + (toe @ u).T + f.d[:, None] * pred.gamma  # (n, horizon)
        errs.append(np.cumsum(mean_v, axis=1) * ts - (pos[k + 1:k + 1 + horizon] - pos[k]).T)
    return np.concatenate(errs) if errs else np.zeros((0, horizon))


def score(series: list[Series], model: AxisModel, spec: EstimatorSpec, measurement: str,
          axes: tuple[int, ...] = AXES, ts: float = TS, horizon: int = HORIZON) -> tuple[float, float]:
    """(RMS after 1 s, RMS after the horizon) in m over every series' predictions."""
    err = np.concatenate([prediction_errors(s, model, spec, measurement, axes, ts, horizon)
                          for s in series])
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    return float(rms[int(round(1.0 / ts)) - 1]), float(rms[-1])


def load(name: str) -> list[Series]:
    """The recording ``step`` (one vehicle) or ``hexagon`` (six) as Series."""
    if name == "step":
        return [load_csv(DATA / "setpoints.csv", DATA / "odometry.csv.gz")]
    return load_tlog(HEXAGON)[0]


def response_file(path: Path = RESPONSE, axis: str = "x") -> tuple[Candidate, EstimatorSpec, str]:
    """A response file's model of ``axis`` (x: the xy model), its estimator settings and
    measurement, as a mission flies them (velocity mode)."""
    m = load_mission(MISSION, path)
    return (Candidate(f"file {path.name}", m.response.axis(m.ids[0], axis), str(path.relative_to(ROOT))),
            m.estimator, "period_mean" if m.estimator.period_mean(False) else "sample")


@dataclass(frozen=True)
class Row:
    """One candidate's score: (RMS after 1 s, after 3 s) in m per recording."""

    candidate: Candidate
    measurement: str
    spec: EstimatorSpec
    errors: dict[str, tuple[float, float]]

    @property
    def mean_3s(self) -> float:
        """The ranking: the recordings' 3 s RMS averaged (each recording counts once)."""
        return float(np.mean([e[1] for e in self.errors.values()]))


def table(data: dict[str, list[Series]], candidates: list[Candidate], measurements: list[str],
          specs: list[EstimatorSpec], axes: tuple[int, ...] = AXES) -> list[Row]:
    """Every candidate under every measurement and estimator setting, scored on every recording."""
    return [Row(c, m, spec, {d: score(series, c.model, spec, m, axes) for d, series in data.items()})
            for c in candidates for m in measurements for spec in specs]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--response", type=Path, default=RESPONSE, help="the response file scored first")
    ap.add_argument("--data", nargs="+", default=["step", "hexagon"], choices=["step", "hexagon"])
    ap.add_argument("--models", nargs="+", default=[c.name for c in CANDIDATES],
                    choices=[c.name for c in CANDIDATES], metavar="NAME")
    ap.add_argument("--measurement", nargs="+", default=list(MEASUREMENTS), choices=MEASUREMENTS)
    ap.add_argument("--measurement-std", type=float, nargs="+", default=[0.1])
    ap.add_argument("--velocity-std", type=float, default=0.2)
    ap.add_argument("--disturbance-std", type=float, nargs="+", default=[0.1])
    ap.add_argument("--z", action="store_true",
                    help="score the response file's z model instead (on z), under each measurement")
    a = ap.parse_args(argv)
    specs = [EstimatorSpec(measurement_std=ms, velocity_std=a.velocity_std, disturbance_std=ds)
             for ms in a.measurement_std for ds in a.disturbance_std]
    data = {name: load(name) for name in a.data}
    for name, series in data.items():
        bound = np.max([white_noise_bound(s.rec.vel_odo[s.usable]) for s in series], axis=0)
        drift = np.array([drift_from_velocity(s) for s in series])
        print(f"{name}: white noise the ODOMETRY velocity can carry, x y z: "
              + " ".join(f"{b:.4f}" for b in bound) + " m/s; the position's largest gap from the "
              "velocity's integral, x y z: "
              + " ".join(f"{lo:.2f}-{hi:.2f}" for lo, hi in zip(drift.min(0), drift.max(0), strict=True))
              + " m (over the vehicles)")
    print("| model | acc_max | measurement | measurement_std | disturbance_std | "
          + " | ".join(f"{d}: 1 s / 3 s" for d in a.data) + " | mean 3 s |")
    print("|---" * (6 + len(a.data)) + "|")
    cand, spec, measurement = response_file(a.response, "z" if a.z else "x")
    todo = [([cand], [measurement], [spec])]
    todo += [([cand], a.measurement, specs)] if a.z else [([c], a.measurement, specs) for c in CANDIDATES
                                                          if c.name in a.models]
    rows = []
    for cands, measurements, specs_ in todo:
        for row in table(data, cands, measurements, specs_, (2,) if a.z else AXES):
            rows.append(row)
            print(f"| {row.candidate.name} | {row.candidate.model.acc_max:g} | {row.measurement} | "
                  f"{row.spec.measurement_std:g} | {row.spec.d_std:g} | "
                  + " | ".join(f"{e1 * 100:.2f} / {e3 * 100:.2f} cm" for e1, e3 in row.errors.values())
                  + f" | {row.mean_3s * 100:.2f} cm |", flush=True)
    best = min(rows, key=lambda r: r.mean_3s)
    print(f"\nbest: {best.candidate.name}, {best.measurement}, measurement_std "
          f"{best.spec.measurement_std:g}, disturbance_std {best.spec.d_std:g} ({best.mean_3s * 100:.2f} cm)")
    for c in () if a.z else (c for c in CANDIDATES if c.name in a.models):
        print(f"  {c.name}: {c.fitted}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
