"""The px4 response file's estimator numbers, judged on the real PX4 v1.16 SIH step responses.

    .venv/bin/python benchmarks/px4_estimator_replay.py [--measurement-std 0.01 0.03 0.1]
        [--velocity-std 0.2] [--disturbance-std 0.05 0.1 0.2]

The estimator's ``measurement_std`` is the noise of one velocity sample, and PX4 reports none: its
ODOMETRY velocity is smooth. The bound printed first is the white noise its second differences
allow (std(v[k+1] - 2 v[k] + v[k-1]) / sqrt(6), a white noise's share of them), per axis.

Then the filter itself (commander.estimation.AxisEstimator, with the xy model of
missions/responses/px4-sih-v1.16.yaml) runs on the recording's x and y: every 50 ms it takes the
latest ODOMETRY velocity (aged to the tick) and the setpoint held since the last tick, and every
0.2 s it predicts the next 3 s from its state and d under the setpoints that followed, as the
Net-MPC's prediction does. The error printed is that predicted displacement against the recorded
velocity's integral, after 1 s and 3 s (RMS over the predictions): the numbers the recordings
favour make it smallest.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from commander.estimation import AxisEstimator, EstimatorSpec  # noqa: E402
from commander.identify import AxisModel  # noqa: E402
from commander.identify_cli import load_csv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "px4-sih-v1.16" / "step-responses"
RESPONSE = ROOT / "missions" / "responses" / "px4-sih-v1.16.yaml"
DT = 0.05  # s, the filter's period here (the recording's setpoints came every ~50 ms)
HORIZON = 3.0  # s, the Net-MPC's (15 x 0.2 s)
EVERY = 4  # predictions every EVERY periods (0.2 s)


def white_noise_bound(v: np.ndarray) -> np.ndarray:
    """(axes,) the largest white noise the samples v (k, axes) can carry: a white noise of std s
    gives second differences of std s sqrt(6), anything smooth adds to them."""
    d2 = v[2:] - 2.0 * v[1:-1] + v[:-2]
    return np.std(d2, axis=0) / np.sqrt(6.0)


def prediction_error(spec: EstimatorSpec, axes: tuple[int, ...] = (0, 1)) -> tuple[float, float]:
    """(RMS after 1 s, after 3 s) in m of the filter's predicted displacement on the recording."""
    xy = yaml.safe_load(RESPONSE.read_text())["vehicle_response"]["xy"]
    model = AxisModel(**{k: v for k, v in xy.items() if k != "order"})
    s = load_csv(DATA / "setpoints.csv", DATA / "odometry.csv.gz")
    rec, usable = s.rec, s.usable
    t_use = rec.t[usable]
    h = int(round(HORIZON / DT))
    grid = np.arange(t_use[0], t_use[-1] - HORIZON, DT)
    isp = np.searchsorted(rec.t_sp, grid, side="right") - 1  # the setpoint held from each tick
    io = np.searchsorted(rec.t, grid, side="right") - 1  # the latest sample at each tick
    ok = usable[io] & (isp >= 0)
    errs = []
    for ax in axes:
        u, y, age = rec.sp[isp, ax], rec.vel_odo[io, ax], grid - rec.t[io]
        f = AxisEstimator(model, 1, spec, DT)
        a, b, e, _ = f.matrices()
        running = False
        for k in range(1, len(grid) - h - 1):
            if not ok[k]:
                running = False
                continue
            if not running:
                f.reset([0], velocity=[y[k]])
                running = True
            f.update(np.array([u[k - 1]]), np.array([y[k]]), np.array([age[k]]), DT)
            if k % EVERY or not ok[k:k + h + 1].all():
                continue
            x, d, vp = f.x[0].copy(), f.d[0], np.empty(h)
            for j in range(h):
                x = a @ x + b[:, 0] * u[k + j] + e[:, 0] * d
                vp[j] = x[:f.poles].sum()
            errs.append(np.cumsum(vp - y[k + 1:k + 1 + h]) * DT)
    err = np.array(errs)
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    return float(rms[int(round(1.0 / DT)) - 1]), float(rms[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--measurement-std", type=float, nargs="+", default=[0.01, 0.03, 0.1])
    ap.add_argument("--velocity-std", type=float, nargs="+", default=[0.2])
    ap.add_argument("--disturbance-std", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    a = ap.parse_args(argv)
    s = load_csv(DATA / "setpoints.csv", DATA / "odometry.csv.gz")
    bound = white_noise_bound(s.rec.vel_odo[s.usable])
    print("white noise the ODOMETRY velocity can carry, x y z: "
          + " ".join(f"{b:.4f}" for b in bound) + " m/s")
    for ms in a.measurement_std:
        for vs in a.velocity_std:
            for ds in a.disturbance_std:
                spec = EstimatorSpec(measurement_std=ms, velocity_std=vs, disturbance_std=ds)
                e1, e3 = prediction_error(spec)
                print(f"measurement_std {ms:g}, velocity_std {vs:g}, disturbance_std {ds:g}: predicted "
                      f"displacement error {e1 * 100:.2f} cm after 1 s, {e3 * 100:.2f} cm after 3 s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
