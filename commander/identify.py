"""Identify how an autopilot's velocity answers commanded velocity, from a recorded step programme.

Pure functions over arrays, so that the stub's ``px4`` profile (sim_stub/fit_response.py) and a
later ``swarm identify`` command fit the same model the same way. The model, per axis group
(horizontal x/y together, vertical z, yaw rate), is a dead time followed by two first-order poles
in parallel, the fast one optionally acceleration-limited::

    u_d(t) = u(t - delay)
    f' = clip((gain * (1 - slow_share) * u_d - f) / tau, |f'| <= acc_max)   (norm over the group)
    s' = (gain * slow_share * u_d - s) / tau_slow
    v  = f + s

``slow_share = 0`` is a plain first-order lag with gain. PX4's velocity loop (a PI against the
airframe's drag) answers this way: a fast rise to most of the command, then a slow creep, which
is why it never reaches the command in a 6 s step.
"""

from __future__ import annotations

import csv
import gzip
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

DT = 0.01  # s, simulation step of the fit (the stub's physics rate)


@dataclass(frozen=True)
class AxisModel:
    """Velocity response of one axis group (see the module docstring)."""

    gain: float = 1.0
    tau: float = 0.0  # s, fast pole (0 = instantaneous)
    slow_share: float = 0.0  # fraction of the gain through the slow pole
    tau_slow: float = 1.0  # s
    delay: float = 0.0  # s, dead time
    acc_max: float = math.inf  # m/s^2 (rad/s^2 for yaw), limit on the fast pole's rate

    @property
    def order(self) -> int:
        # (a negative share is a second pole subtracted: the attitude mode's lag behind its
        # integrator, commander/attitude_mode.py; the fits and the mission files never give one)
        return 1 if self.slow_share == 0.0 else 2


def pole_factor(dt: float, tau: float) -> float:
    """Exact discrete step of a first-order pole: x += (target - x) * pole_factor."""
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


# ---------------------------------------------------------------------- recording
@dataclass
class StepRecording:
    """A setpoint programme and the autopilot's odometry, both on the autopilot's clock."""

    t_sp: np.ndarray  # (m,) s, when each setpoint took effect (autopilot clock)
    sp: np.ndarray  # (m,4) vx, vy, vz (NED) m/s, yaw rate rad/s
    phases: list[str]  # (m,) programme phase of each setpoint
    t: np.ndarray  # (k,) s, odometry time (autopilot clock)
    pos: np.ndarray  # (k,3) local NED m
    vel_odo: np.ndarray  # (k,3) the odometry's own velocity, NED m/s
    yaw: np.ndarray  # (k,) rad, unwrapped


def clock_map(
    host_t: np.ndarray, dev_t: np.ndarray, half_window: int = 25
) -> Callable[[np.ndarray], np.ndarray]:
    """Host time -> device time, through a moving median of the offset of each received sample.

    A SITL autopilot's clock runs slower than the host's by a varying few percent (PX4 SIH here:
    0.85-0.98), so setpoints stamped by the host must be moved onto the autopilot's clock before
    they are compared with its response."""
    off = dev_t - host_t
    n = len(off)
    med = np.array([np.median(off[max(0, i - half_window):i + half_window + 1]) for i in range(n)])
    return lambda x: np.asarray(x, float) + np.interp(x, host_t, med)


def load_step_recording(directory: str | Path) -> StepRecording:
    """setpoints.csv + odometry.csv.gz (the px4-sih-v1.16 step-responses layout)."""
    d = Path(directory)
    return load_csv_pair(d / "setpoints.csv", d / "odometry.csv.gz")


def yaw_of_quaternion(q: np.ndarray) -> np.ndarray:
    """Unwrapped yaw (rad) of quaternions q (k,4) w, x, y, z."""
    w, x, y, z = np.asarray(q, float).T
    return np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y**2 + z**2)))


def _open_text(path: Path):  # noqa: ANN202 - a text stream, plain or gzip (by content, not by name)
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    return gzip.open(path, "rt") if gz else open(path, newline="")  # noqa: SIM115


def load_csv_pair(setpoints: str | Path, odometry: str | Path) -> StepRecording:
    """A setpoint CSV (t, [phase], vx, vy, vz, [yaw_rate]) and an odometry CSV, plain or gzip (t,
    [time_usec], x, y, z, qw, qx, qy, qz, vx, vy, vz). With time_usec the setpoints move onto the
    autopilot's clock (clock_map); without it both stay on the host's."""
    with _open_text(Path(setpoints)) as f:
        rows = list(csv.DictReader(f))
    ts = np.array([float(r["t"]) for r in rows])
    sp = np.array([[float(r.get(k) or 0.0) for k in ("vx", "vy", "vz", "yaw_rate")] for r in rows])
    with _open_text(Path(odometry)) as f:
        o = np.genfromtxt(f, delimiter=",", names=True)
    host = o["t"]
    t = o["time_usec"] * 1e-6 if "time_usec" in o.dtype.names else host
    to_dev = clock_map(host, t)
    q = np.stack([o["qw"], o["qx"], o["qy"], o["qz"]], axis=1)
    return StepRecording(
        t_sp=to_dev(ts),
        sp=sp,
        phases=[r.get("phase") or "" for r in rows],
        t=t,
        pos=np.stack([o["x"], o["y"], o["z"]], axis=1),
        vel_odo=np.stack([o["vx"], o["vy"], o["vz"]], axis=1),
        yaw=yaw_of_quaternion(q),
    )


def position_velocity(t: np.ndarray, x: np.ndarray, half_window: float = 0.1) -> np.ndarray:
    """Central difference of x (k,...) over +-half_window s of t: velocity without the estimator's
    own velocity lag (PX4's ODOMETRY velocity comes later than its position says)."""
    lo = np.searchsorted(t, t - half_window)
    hi = np.searchsorted(t, t + half_window, side="right") - 1
    span = (t[hi] - t[lo]).reshape((-1,) + (1,) * (x.ndim - 1))
    return (x[hi] - x[lo]) / np.where(span > 0, span, np.inf)


def phase_spans(rec: StepRecording) -> list[tuple[str, float, float, np.ndarray]]:
    """(phase, start, end, setpoint at the start) for each phase of the programme, in order."""
    out = []
    starts = [i for i in range(len(rec.phases)) if i == 0 or rec.phases[i] != rec.phases[i - 1]]
    for j, i in enumerate(starts):
        end = rec.t_sp[starts[j + 1]] if j + 1 < len(starts) else rec.t_sp[-1]
        out.append((rec.phases[i], float(rec.t_sp[i]), float(end), rec.sp[i]))
    return out


def airborne_mask(rec: StepRecording, min_height: float = 1.0) -> np.ndarray:
    """Odometry samples from the climb to the programme's end more than min_height above the
    take-off point: near the ground PX4's land detector and ground contact, not its velocity
    loop, decide the motion (the recording's multi-step sank there and stood still)."""
    spans = phase_spans(rec)
    t_climb = next(s for name, s, _, sp in spans if sp[2] < 0.0)
    ground = float(np.median(rec.pos[(rec.t > t_climb - 3.0) & (rec.t < t_climb), 2]))
    height = ground - rec.pos[:, 2]
    return (rec.t >= t_climb) & (rec.t <= rec.t_sp[-1]) & (height > min_height)


# ---------------------------------------------------------------------- simulation
def _integral_knots(t_sp: np.ndarray, u: np.ndarray, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    """Knots of the running integral of the zero-order-held command (exact, piecewise linear)."""
    tk = np.append(t_sp, max(t_end, t_sp[-1]) + 1.0)
    c = np.concatenate([np.zeros((1, u.shape[1])), np.cumsum(u * np.diff(tk)[:, None], axis=0)])
    return tk, c


def held_input(t_sp: np.ndarray, u: np.ndarray, grid: np.ndarray, delay: float, dt: float = DT) -> np.ndarray:
    """The command seen by each step [t-dt, t) of grid, delayed: the step's mean of the held
    command, so that the dead time acts continuously (a fit can move it by less than dt)."""
    tk, c = _integral_knots(t_sp, u, float(grid[-1]))
    hi = grid - delay
    lo = hi - dt
    out = np.empty((len(grid), u.shape[1]))
    for j in range(u.shape[1]):
        out[:, j] = (np.interp(hi, tk, c[:, j]) - np.interp(lo, tk, c[:, j])) / dt
    before = lo < t_sp[0]
    out[before] = 0.0  # nothing was commanded before the programme
    return out


def simulate(
    model: AxisModel, t_sp: np.ndarray, u: np.ndarray, grid: np.ndarray, dt: float = DT
) -> np.ndarray:
    """Velocity (len(grid), k) of the model answering the held commands u (m, k) from rest."""
    ud = held_input(t_sp, np.atleast_2d(u.T).T, grid, model.delay, dt)
    g_fast = model.gain * (1.0 - model.slow_share)
    g_slow = model.gain * model.slow_share
    af, as_ = pole_factor(dt, model.tau), pole_factor(dt, model.tau_slow)
    lim = model.acc_max * dt
    k = ud.shape[1]
    if not math.isfinite(lim):
        from scipy.signal import lfilter

        f = lfilter([af * g_fast], [1.0, af - 1.0], ud, axis=0)
        s = lfilter([as_ * g_slow], [1.0, as_ - 1.0], ud, axis=0) if g_slow else 0.0
        return f + s
    out = np.empty_like(ud)
    f = [0.0] * k
    s = [0.0] * k
    rows = ud.tolist()
    for i, row in enumerate(rows):
        df = [(g_fast * row[j] - f[j]) * af for j in range(k)]
        m = math.sqrt(sum(d * d for d in df))
        if m > lim:
            df = [d * lim / m for d in df]
        for j in range(k):
            f[j] += df[j]
            s[j] += (g_slow * row[j] - s[j]) * as_
        out[i] = [f[j] + s[j] for j in range(k)]
    return out


# ---------------------------------------------------------------------- fitting
_NAMES = ("gain", "tau", "slow_share", "tau_slow", "delay", "acc_max")
_BOUNDS = {
    "gain": (0.3, 1.5),
    "tau": (0.01, 3.0),
    "slow_share": (0.0, 0.9),
    "tau_slow": (0.3, 60.0),
    "delay": (0.0, 0.4),
    "acc_max": (0.3, 30.0),
}


@dataclass(frozen=True)
class Fit:
    model: AxisModel
    rms: float  # m/s (rad/s), over the fitted samples
    samples: int


def fit_axis(
    t_sp: np.ndarray,
    u: np.ndarray,
    t: np.ndarray,
    y: np.ndarray,
    mask: np.ndarray,
    free: Sequence[str] = ("gain", "tau", "delay"),
    start: AxisModel | None = None,
    dt: float = DT,
) -> Fit:
    """Least-squares fit of the free parameters of an AxisModel: the simulated answer to the
    commands u (m, k) against the measured velocity y (len(t), k) on the masked samples."""
    from scipy.optimize import least_squares

    base = start or AxisModel(gain=1.0, tau=0.4, slow_share=0.2 if "slow_share" in free else 0.0,
                              tau_slow=5.0, delay=0.1, acc_max=5.0 if "acc_max" in free else math.inf)
    free = list(free)
    grid = np.arange(t[mask][0] - 5.0, t[mask][-1] + dt, dt)
    grid = grid[grid >= t_sp[0]]
    u = np.atleast_2d(u.T).T
    y = np.atleast_2d(y.T).T

    def model_of(p: np.ndarray) -> AxisModel:
        return replace(base, **{n: float(v) for n, v in zip(free, p)})

    def resid(p: np.ndarray) -> np.ndarray:
        v = simulate(model_of(p), t_sp, u, grid, dt)
        sim = np.stack([np.interp(t[mask], grid, v[:, j]) for j in range(u.shape[1])], axis=1)
        return (sim - y[mask]).ravel()

    lo = [_BOUNDS[n][0] for n in free]
    hi = [_BOUNDS[n][1] for n in free]
    best = None
    for d0 in (0.05, 0.15):  # two starts of the dead time: the cost is not convex in it
        p0 = [min(max(getattr(base, n) if n != "delay" else d0, a), b) for n, a, b in zip(free, lo, hi)]
        r = least_squares(resid, p0, bounds=(lo, hi), x_scale="jac", diff_step=1e-3)
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None
    return Fit(model_of(best.x), float(np.sqrt(np.mean(best.fun**2))), int(mask.sum()))


# ---------------------------------------------------------------------- step metrics
def time_to_fraction(
    t: np.ndarray, v: np.ndarray, t0: float, t1: float, command: float, fraction: float = 0.632,
    baseline: float = 0.5,
) -> float:
    """Time after t0 at which v first covers `fraction` of the change from its mean over the
    `baseline` s before t0 to `command`; NaN if it never does before t1."""
    before = (t >= t0 - baseline) & (t < t0)
    v0 = float(np.mean(v[before])) if before.any() else 0.0
    span = command - v0
    inside = (t >= t0) & (t < t1)
    if not inside.any() or abs(span) < 1e-9:
        return math.nan
    frac = (v[inside] - v0) / span
    hit = np.nonzero(frac >= fraction)[0]
    return float(t[inside][hit[0]] - t0) if len(hit) else math.nan


# the README's 6 s steps (3-4 s vertically): phase name, axis (0 x, 1 y, 2 z, 3 yaw)
STEPS: tuple[tuple[str, int], ...] = (("vx+1", 0), ("vx+3", 0), ("vy-2", 1), ("up 1", 2), ("down 1", 2))


def step_times(rec: StepRecording, t: np.ndarray, vel: np.ndarray) -> dict[str, float]:
    """63 % time of each step of STEPS in the velocity vel (len(t), 3 or 4) on the recording's clock."""
    out = {}
    spans = {name: (a, b, sp) for name, a, b, sp in phase_spans(rec)}
    for name, axis in STEPS:
        if name in spans:
            a, b, sp = spans[name]
            out[name] = time_to_fraction(t, vel[:, axis], a, b, float(sp[axis]))
    return out


def rms_by_axis(err: np.ndarray) -> list[float]:
    return [float(np.sqrt(np.mean(err[:, j] ** 2))) for j in range(err.shape[1])]


# ---------------------------------------------------------------------- identification (swarm identify)
# axis name -> columns of StepRecording.sp (vx, vy, vz NED, yaw rate); x and y together are the
# stub's horizontal group (one model for both, as sim_stub's Response uses it)
AXES: dict[str, tuple[int, ...]] = {"x": (0,), "y": (1,), "xy": (0, 1), "z": (2,), "yaw": (3,)}
FREE: dict[int, tuple[str, ...]] = {
    1: ("gain", "tau", "delay"),
    2: ("gain", "tau", "slow_share", "tau_slow", "delay"),
}
# Relative penalty per free parameter on the held-out RMS: the two-pole model (5 parameters) has to
# beat the first-order one (3) by more than ~4.4 % on data it was not fitted to.
ORDER_PENALTY = 0.025


def penalised_score(rms: float, n_free: int, penalty: float = ORDER_PENALTY) -> float:
    return rms * (1.0 + penalty * n_free)


def height_mask(
    rec: StepRecording, ground: float, t_from: float | None = None, min_height: float = 1.0
) -> np.ndarray:
    """Odometry samples from t_from (default: the first setpoint) to the last setpoint more than
    min_height above ground (NED z): the general form of airborne_mask for recordings without a
    named climb phase."""
    lo = rec.t_sp[0] if t_from is None else t_from
    return (rec.t >= lo) & (rec.t <= rec.t_sp[-1]) & (ground - rec.pos[:, 2] > min_height)


def variation_split(
    t_sp: np.ndarray, u: np.ndarray, t_lo: float, t_hi: float, holdout: float,
    active: np.ndarray | None = None,
) -> tuple[float, float]:
    """(split time, total variation): the latest command change, counting only changes between two
    `active` setpoints (default all) inside [t_lo, t_hi], from which on at least `holdout` of the
    command's total variation there happens. Holding out from there keeps command changes in the
    held-out part even when a flight ends quietly (a hover, a formation held) or its end cannot be used."""
    u = np.atleast_2d(np.asarray(u, float).T).T
    inside = (t_sp >= t_lo) & (t_sp <= t_hi)
    if active is not None:
        inside &= active
    if inside.sum() < 2:
        return t_hi, 0.0
    du = np.linalg.norm(np.diff(u, axis=0), axis=1) * (inside[1:] & inside[:-1])  # du[j] at t_sp[j + 1]
    total = float(du.sum())
    if total <= 0.0:
        return t_hi, 0.0
    before = np.cumsum(du) - du  # variation before each change
    j = np.nonzero((du > 0) & (before <= (1.0 - holdout) * total * (1 + 1e-12)))[0][-1]
    return float(t_sp[j + 1]), total


def predict(
    model: AxisModel, t_sp: np.ndarray, u: np.ndarray, t: np.ndarray, t_from: float, dt: float = DT
) -> np.ndarray:
    """The model's free-run answer (len(t), k) at times t, simulated from rest at t_from (a
    prediction from the commands alone, as fit_axis simulates it; NaN before t_from)."""
    u = np.atleast_2d(np.asarray(u, float).T).T
    start = max(t_from, float(t_sp[0]))
    grid = np.arange(start, max(float(t[-1]), start) + dt, dt)
    v = simulate(model, t_sp, u, grid, dt)
    out = np.stack([np.interp(t, grid, v[:, j]) for j in range(u.shape[1])], axis=1)
    out[t < start] = np.nan
    return out


def vaf(y: np.ndarray, y_model: np.ndarray) -> float:
    """Variance accounted for, %: 100 (1 - var(y - y_model) / var(y)), over all columns together."""
    y, e = np.asarray(y, float).ravel(), (np.asarray(y, float) - np.asarray(y_model, float)).ravel()
    var = float(np.var(y))
    return math.nan if var <= 0.0 else 100.0 * (1.0 - float(np.var(e)) / var)


def rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(err))))


def at_bounds(model: AxisModel, free: Sequence[str], tol: float = 1e-3) -> list[str]:
    """The free parameters fit_axis left on a bound of its box: the model could not follow the data
    there (a pulse the autopilot's limits cut off, an estimate that wanders)."""
    out = []
    for n in free:
        lo, hi = _BOUNDS[n]
        v = getattr(model, n)
        if abs(v - lo) <= tol * max(1.0, abs(lo)) or abs(v - hi) <= tol * max(1.0, abs(hi)):
            out.append(n)
    return out
