"""The realistic profile's error, decomposed in process: a whole swarm in lock step with the stub.

The UDP flights of README.md's "Model-aware" table cannot say where their 2-3 cm come from: the
noise, the gusts and the chain's coupling all act at once. This loop runs the stub's physics
(sim_stub.physics, the ``realistic`` profile: lag, limits, wind, gusts, white noise) for every
vehicle of a mission, the commander's smoother (links.smoothing) on 30 Hz telemetry that arrives
``latency`` s late, the pose aged as commander.control.estimate_now ages it, the estimator and the
Net-MPC every Ts, and the setpoints acting ``latency`` s after the tick. No sockets, no wall clock:
deterministic for a seed. Each part can be switched off (``--no-noise``, ``--no-gusts``,
``--truth``) so that its share of the error is measured, not guessed. ``--profile px4`` runs the
stub's PX4 v1.16 SIH physics instead (no noise, no wind), to be flown with the px4 response file.
Besides each vehicle's per-axis RMS it prints the horizontal error at the corners, on the straights
and at rest, along and across the reference's velocity.

    python benchmarks/realistic_loop.py missions/square_chain.yaml --seconds 60
    python benchmarks/realistic_loop.py missions/square_chain.yaml --profile px4 \
        --response missions/responses/px4-sih-v1.16.yaml --t0 0 --settle 0 --seconds 143.6
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from commander import dq  # noqa: E402
from commander.control import (  # noqa: E402
    Snapshots,  # noqa: E402
    StalePolicy,
    estimate_now,
)
from commander.estimation import SwarmEstimator  # noqa: E402
from commander.mission import Mission, parse_mission  # noqa: E402
from commander.netmpc.response import estimator_state  # noqa: E402
from commander.period_velocity import PeriodVelocity  # noqa: E402
from commander.runner import make_netmpc  # noqa: E402
from links.smoothing import PositionSmoother  # noqa: E402
from sim_stub.config import PROFILES  # noqa: E402
from sim_stub.physics import Physics  # noqa: E402

DT = 0.01  # s, the stub's physics step
TELEMETRY_HZ = 30.0


@dataclasses.dataclass
class Options:
    seconds: float = 60.0
    t0: float = 5.0  # s of mission time to start at (the vehicles start on their reference)
    settle: float = 5.0  # s after t0 before the error counts
    latency: float = 0.05  # s each way
    noise: bool = True
    pos_noise: float = 1.0  # scale of the profile's position noise
    vel_noise: float = 1.0  # scale of its velocity noise
    gusts: bool = True
    wind: bool = True
    truth: bool = False  # the commander is given the true position and velocity
    smooth: bool = True
    estimator_truth: bool = False  # the estimator is given the true velocity of each sample
    extrapolate_truth: bool = False  # the pose is aged with the true velocity of its sample
    smoother_truth: bool = False  # the smoother integrates the true velocity (the rest sees the noisy one)
    period_velocity: bool = False  # the estimator measures the period's mean velocity (period_mean)
    seed: int = 0
    profile: str = "realistic"  # the stub's physics (sim_stub.config.PROFILES)


def run(mission: Mission, opt: Options) -> dict:
    """Fly ``mission`` from t0 for ``seconds``; per-vehicle, per-axis true RMS after settling."""
    prof = PROFILES[opt.profile]
    prof = dataclasses.replace(
        prof, pos_noise=prof.pos_noise * opt.pos_noise if opt.noise else 0.0,
        vel_noise=prof.vel_noise * opt.vel_noise if opt.noise else 0.0,
        att_noise=prof.att_noise if opt.noise else 0.0, wind_gust=prof.wind_gust if opt.gusts else 0.0,
        wind=prof.wind if opt.wind else (0.0, 0.0, 0.0))
    n, ts, H = mission.n, mission.ts, mission.horizon
    x_ref, u_ref = mission.reference(opt.t0, H, ts)
    p0 = dq.translation(x_ref[:, 0])
    ph = Physics(p0, np.zeros(n), prof, seed=opt.seed)
    ph.ground[:] = -100.0
    ph.frozen[:] = False
    mpc = make_netmpc(mission)
    est = SwarmEstimator.for_mission(mission) if mission.response is not None and mission.estimator.enabled \
        else None
    smoothers = [PositionSmoother() for _ in range(n)]
    period = PeriodVelocity(n, ts) if opt.period_velocity or mission.estimator.period_mean(False) else None
    samples: list[tuple[float, np.ndarray, np.ndarray]] = []  # (stamp, smoothed p, v) as sent
    pending: list[tuple[float, np.ndarray]] = []  # (acts at, v_cmd ENU) on the uplink
    u_prev = np.zeros((n, 4))
    steps = int(round(ts / DT))
    t_next_sample = 0.0
    t = opt.t0
    err, errm, derr, verr, vref, aref = [], [], [], [], [], []
    sim_t = 0.0
    for k in range(int(round(opt.seconds / ts))):
        t = opt.t0 + k * ts
        # the latest sample that has arrived
        heard = [s for s in samples if s[0] <= sim_t - opt.latency + 1e-9]
        if opt.truth or not heard:
            pos, vel, age = ph.pos.copy(), ph.v.copy(), np.zeros(n)
            vtrue = vel
        else:
            st, pos, vel, vtrue = heard[-1]
            age = np.full(n, sim_t - st)
        samples = samples[-8:]
        pose = dq.from_position_yaw(pos, ph.yaw)
        snaps = Snapshots(ids=tuple(range(1, n + 1)), pose=pose,
                          velocity=vtrue if opt.extrapolate_truth else vel, age=age,
                          yaw_rate=np.zeros(n), sigma=None)
        poses, _ = estimate_now(snaps, StalePolicy())
        x_ref, u_ref = mission.reference(t, H, ts)
        if est is not None:
            y, y_age = vtrue if opt.estimator_truth else vel, age
            if period is not None:
                y, y_age = period.measure(sim_t, pos, y, age)
            est.update(u_prev, np.column_stack([y, np.zeros(n)]), y_age, ts)
            r = mpc.tick(poses, x_ref, u_ref, t, None, *estimator_state(est))
        else:
            r = mpc.tick(poses, x_ref, u_ref, t)
        assert r.ok, r.status
        u = r.u
        pending.append((sim_t + opt.latency, u[:, 3:6].copy()))
        u_prev = u[:, [3, 4, 5, 2]].copy()
        if t >= opt.t0 + opt.settle:
            ref = dq.translation(x_ref[:, 0])
            err.append(ph.pos - ref)
            vref.append(u_ref[:, 0, 3:6])
            aref.append((u_ref[:, 1, 3:6] - u_ref[:, 0, 3:6]) / ts)
            errm.append(dq.translation(poses) - ph.pos)
            if est is not None:
                # the stub's velocity bias: v settles at v_cmd + 0.05 wind + 0.2 gust
                derr.append(est.d[:, :3] - (ph.wind * 0.05 + ph.gust * 0.2))
                verr.append(est.velocity[:, :3] - ph.v)
        for _ in range(steps):
            while pending and pending[0][0] <= sim_t + 1e-9:
                ph.v_cmd[:] = pending.pop(0)[1]
            ph.step(DT)
            sim_t += DT
            if sim_t >= t_next_sample - 1e-9:
                t_next_sample += 1.0 / TELEMETRY_HZ
                pm, vm = ph.pos + ph.noise_p, ph.v + ph.noise_v
                if opt.smooth:
                    vs = ph.v if opt.smoother_truth else vm
                    pm = np.array([s.update(pm[i], vs[i], sim_t) for i, s in enumerate(smoothers)])
                samples.append((sim_t, pm.copy(), vm.copy(), ph.v.copy()))
    e = np.array(err)
    em = np.array(errm)
    return {"rms_axis": np.sqrt((e ** 2).mean(axis=0)), "rms3": float(np.sqrt((e ** 2).sum(axis=2).mean())),
            "meas_axis": np.sqrt((em ** 2).mean(axis=0)),
            "d_err": float(np.sqrt(np.mean(np.square(derr)))) if derr else float("nan"),
            "v_err": float(np.sqrt(np.mean(np.square(verr)))) if verr else float("nan"),
            "max": float(np.linalg.norm(e, axis=2).max()),
            "track": track_split(e, np.array(vref), np.array(aref))}


CORNER_ACC = 0.05  # m/s^2: a tick whose reference accelerates more is at a corner (or start/stop)


def track_split(e: np.ndarray, vref: np.ndarray, aref: np.ndarray) -> dict:
    """Per-vehicle horizontal RMS along the reference's velocity and across it, at the corners
    (|a_ref| > CORNER_ACC) and on the straights (moving, not accelerating), and at rest.
    e, vref, aref: (ticks, n, 3) world ENU."""
    v = vref[..., :2]
    speed = np.linalg.norm(v, axis=-1)
    moving = speed > 0.05
    along_dir = np.where(moving[..., None], v / np.maximum(speed, 1e-9)[..., None], 0.0)
    along = np.sum(e[..., :2] * along_dir, axis=-1)
    cross = along_dir[..., 0] * e[..., 1] - along_dir[..., 1] * e[..., 0]
    corner = np.linalg.norm(aref[..., :2], axis=-1) > CORNER_ACC

    def rms(x: np.ndarray, sel: np.ndarray) -> np.ndarray:
        return np.sqrt(np.array([np.mean(x[sel[:, i], i] ** 2) if sel[:, i].any() else np.nan
                                 for i in range(x.shape[1])]))

    h2 = np.sum(e[..., :2] ** 2, axis=-1)
    out: dict = {}
    for name, sel in (("corner", corner), ("straight", moving & ~corner), ("rest", ~moving & ~corner)):
        out[name] = {"along": rms(along, sel & moving), "cross": rms(cross, sel & moving),
                     "horizontal": rms(np.sqrt(h2), sel),
                     # each part's share of the whole horizontal mean square
                     "ms_share": float(np.sum(h2[sel]) / max(np.sum(h2), 1e-18))}
    return out


def load(mission: str | Path, response: str | Path, overrides: Sequence[str] = ()) -> Mission:
    """The mission with the response file's sections and ``SECTION.KEY=VALUE`` overrides."""
    data = yaml.safe_load(Path(mission).read_text())
    data.update(yaml.safe_load(Path(response).read_text()))
    for s in overrides:
        key, val = s.split("=", 1)
        sec, name = key.split(".", 1)
        data.setdefault(sec, {})[name] = yaml.safe_load(val)
    return parse_mission(data, str(mission))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mission")
    ap.add_argument("--response", default="missions/responses/stub-realistic.yaml")
    ap.add_argument("--profile", default="realistic", choices=sorted(PROFILES),
                    help="the stub's physics (px4: fly it with missions/responses/px4-sih-v1.16.yaml)")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--t0", type=float, default=5.0)
    ap.add_argument("--settle", type=float, default=5.0, help="s after t0 before the error counts")
    ap.add_argument("--seed", type=int, nargs="+", default=[0])
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--no-gusts", action="store_true")
    ap.add_argument("--no-wind", action="store_true")
    ap.add_argument("--truth", action="store_true", help="the commander sees the true state")
    ap.add_argument("--no-smooth", action="store_true")
    ap.add_argument("--estimator-truth", action="store_true", help="the estimator gets the true velocity")
    ap.add_argument("--extrapolate-truth", action="store_true", help="the pose is aged with the true one")
    ap.add_argument("--period-velocity", action="store_true",
                    help="the estimator measures the period's mean velocity (estimator.measurement)")
    ap.add_argument("--smoother-truth", action="store_true", help="the smoother integrates the true velocity")
    ap.add_argument("--pos-noise", type=float, default=1.0, help="scale of the position noise")
    ap.add_argument("--vel-noise", type=float, default=1.0, help="scale of the velocity noise")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a mission field, e.g. estimator.disturbance_std=0.03")
    a = ap.parse_args(argv)
    mission = load(a.mission, a.response, a.set)
    for seed in a.seed:
        opt = Options(seconds=a.seconds, t0=a.t0, settle=a.settle, noise=not a.no_noise, gusts=not a.no_gusts,
                      wind=not a.no_wind, truth=a.truth, smooth=not a.no_smooth, seed=seed,
                      pos_noise=a.pos_noise, vel_noise=a.vel_noise, smoother_truth=a.smoother_truth,
                      period_velocity=a.period_velocity, profile=a.profile,
                      estimator_truth=a.estimator_truth, extrapolate_truth=a.extrapolate_truth)
        res = run(mission, opt)
        ax = res["rms_axis"] * 100
        print(f"seed {seed}: 3-D RMS {res['rms3'] * 100:.2f} cm, max {res['max'] * 100:.1f} cm; "
              f"estimator d error {res['d_err'] * 100:.2f} cm/s, v error {res['v_err'] * 100:.2f} cm/s")
        tr = res["track"]
        for name in ("corner", "straight", "rest"):
            p = tr[name]
            print(f"  {name}: {p['ms_share'] * 100:.0f} % of the horizontal mean square; per vehicle "
                  "horizontal / along / cross RMS cm: " + ", ".join(
                      f"{h * 100:.2f}/{a * 100:.2f}/{c * 100:.2f}"
                      for h, a, c in zip(p["horizontal"], p["along"], p["cross"])))
        every = np.sqrt(np.mean(ax ** 2, axis=0))
        print(f"  all vehicles: true x/y/z {every[0]:.2f} {every[1]:.2f} {every[2]:.2f} cm")
        for i, row in enumerate(ax):
            m = res["meas_axis"][i] * 100
            print(f"  vehicle {i + 1}: true x/y/z {row[0]:.2f} {row[1]:.2f} {row[2]:.2f} cm; "
                  f"measured-true {m[0]:.2f} {m[1]:.2f} {m[2]:.2f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
