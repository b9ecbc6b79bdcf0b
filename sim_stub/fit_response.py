"""Fit the ``px4`` profile to the real PX4 v1.16 SIH recordings and measure its message rates.

    python -m sim_stub.fit_response [--data DIR]  (default: tests/data/px4-sih-v1.16)

prints the fitted velocity response per axis group (the numbers in config.PX4_XY / PX4_Z /
PX4_YAW), the fitted ODOMETRY velocity per axis (config.PX4_ODOM_X / _Y / _Z), the fit quality
(RMS, 63 % times against PX4's: the true velocity against the position-derived one, the reported
against ODOMETRY's) of the ``px4`` and ``realistic`` profiles replayed through the stub's
physics, and the per-message rates of one vehicle of the hexagon flight's .tlog (the numbers in
config.PX4_STREAMS) and what its ODOMETRY shows of sample noise and reported covariance
(config.PX4_REPORTED_VARIANCES; the px4 profile's noise).
"""

from __future__ import annotations

import argparse
import gzip
import logging
import math
import os
import shutil
import struct
import tempfile
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from commander import identify as ident
from sim_stub.config import PROFILES, Profile

log = logging.getLogger(__name__)
# the recordings kept with the tests (tests/data/px4-sih-v1.16/README.md), or another of their layout
RECORDINGS = Path(__file__).resolve().parents[1] / "tests" / "data" / "px4-sih-v1.16"
DATA = Path(os.environ.get("SWARM_PX4_RECORDINGS", RECORDINGS))
STEP_DIR = "step-responses"
TLOG = "hexagon-flight/flight.tlog.gz"


# ------------------------------------------------------------------- velocity fit
@dataclass
class ResponseFit:
    xy: ident.Fit
    z: ident.Fit
    yaw: ident.Fit


def fit_px4(rec: ident.StepRecording) -> ResponseFit:
    """Two poles and a dead time per axis group, on the position-derived velocity (yaw: the
    attitude-derived yaw rate) of the airborne samples."""
    vel = ident.position_velocity(rec.t, rec.pos)
    wz = ident.position_velocity(rec.t, rec.yaw)
    mask = ident.airborne_mask(rec)
    two = ("gain", "tau", "slow_share", "tau_slow", "delay")
    return ResponseFit(
        xy=ident.fit_axis(rec.t_sp, rec.sp[:, :2], rec.t, vel[:, :2], mask, two),
        z=ident.fit_axis(rec.t_sp, rec.sp[:, 2:3], rec.t, vel[:, 2:3], mask, two),
        yaw=ident.fit_axis(rec.t_sp, rec.sp[:, 3:4], rec.t, wz, mask, ("gain", "tau", "delay")),
    )


@dataclass
class OdometryFit:
    """PX4's ODOMETRY velocity per NED axis (config.PX4_ODOM_X / _Y / _Z)."""

    x: ident.Fit
    y: ident.Fit
    z: ident.Fit


def fit_px4_odometry(rec: ident.StepRecording) -> OdometryFit:
    """Two poles and a dead time per axis, x, y and z apart, on PX4's own ODOMETRY velocity of the
    airborne samples: what a commander receives, and x and y answer differently there (vy -2
    reaches 63 % in 1.32 s, vx +3 in 0.99 s). An axis whose slow pole the fit leaves at no share
    (its bound) is refitted with one pole: the same answer without a pole that is not there."""
    mask = ident.airborne_mask(rec)
    fits = []
    for col in range(3):
        u, y = rec.sp[:, col:col + 1], rec.vel_odo[:, col:col + 1]
        f = ident.fit_axis(rec.t_sp, u, rec.t, y, mask, ident.FREE[2])
        if "slow_share" in ident.at_bounds(f.model, ("slow_share",)):
            f = ident.fit_axis(rec.t_sp, u, rec.t, y, mask, ident.FREE[1])
        fits.append(f)
    return OdometryFit(*fits)


@dataclass
class Replay:
    """One vehicle of the stub's Physics answering the recorded programme, NED, on a grid."""

    grid: np.ndarray  # (len,) s, PX4's clock
    true: np.ndarray  # (len, 4) the velocity its physics integrates (x y z) and its yaw rate
    reported: np.ndarray  # (len, 3) the velocity its telemetry reports (Physics.reported_velocity)


def replay(profile: Profile, rec: ident.StepRecording, dt: float = 0.01) -> Replay:
    """The setpoint programme (on PX4's clock) fed to one vehicle of the stub's Physics, airborne
    from the start so that ground contact does not enter."""
    from sim_stub.physics import Physics

    ph = Physics(np.array([[0.0, 0.0, 100.0]]), np.array([0.0]), profile, seed=0)
    ph.ground[:] = -1e9
    ph.frozen[:] = False
    grid = np.arange(rec.t_sp[0], rec.t_sp[-1], dt)
    idx = np.clip(np.searchsorted(rec.t_sp, grid, side="right") - 1, 0, None)
    true = np.empty((len(grid), 4))
    reported = np.empty((len(grid), 3))
    for k, i in enumerate(idx):
        vx, vy, vz, yr = rec.sp[i]
        ph.v_cmd[0] = (vy, vx, -vz)  # NED -> ENU
        ph.wz_cmd[0] = -yr
        ph.step(dt)
        true[k] = (ph.v[0, 1], ph.v[0, 0], -ph.v[0, 2], -ph.wz[0])
        e, n, u = ph.reported_velocity()[0]
        reported[k] = (n, e, -u)
    return Replay(grid, true, reported)


@dataclass
class Quality:
    rms_pos: list[float]  # true x, y, z vs the position-derived velocity; yaw vs the attitude-derived
    rms_odo: list[float]  # reported x, y, z vs PX4's ODOMETRY velocity
    t63: dict[str, float]  # the replay's 63 % times, true velocity
    t63_odo: dict[str, float]  # the replay's 63 % times, reported velocity
    t63_px4: dict[str, float]  # PX4's, on the position-derived velocity
    t63_px4_odo: dict[str, float]  # PX4's, on its ODOMETRY velocity


def quality(profile: Profile, rec: ident.StepRecording) -> Quality:
    """The replay against the recording: the true velocity against PX4's position-derived one (the
    motion the position shows), the reported velocity against PX4's ODOMETRY velocity (what a
    commander receives)."""
    r = replay(profile, rec)
    vt = np.stack([np.interp(rec.t, r.grid, r.true[:, j]) for j in range(4)], axis=1)
    vr = np.stack([np.interp(rec.t, r.grid, r.reported[:, j]) for j in range(3)], axis=1)
    vel = ident.position_velocity(rec.t, rec.pos)
    wz = ident.position_velocity(rec.t, rec.yaw)
    m = ident.airborne_mask(rec)
    ref = np.concatenate([vel, wz[:, None]], axis=1)
    return Quality(
        rms_pos=ident.rms_by_axis((vt - ref)[m]),
        rms_odo=ident.rms_by_axis((vr - rec.vel_odo)[m]),
        t63=ident.step_times(rec, r.grid, r.true),
        t63_odo=ident.step_times(rec, r.grid, r.reported),
        t63_px4=ident.step_times(rec, rec.t, vel),
        t63_px4_odo=ident.step_times(rec, rec.t, rec.vel_odo),
    )


# ------------------------------------------------------------------- tlog rates
def _frames(buf: bytes) -> list[tuple[float, int, int, bytes]]:
    """(timestamp s, sysid, msgid, frame) of every frame of a pymavlink/MAVProxy .tlog (8-byte
    big-endian microseconds, then the frame): a scan, not a decode, so unknown ids count too."""
    out = []
    i, n = 0, len(buf)
    while i + 10 < n:
        ts = struct.unpack_from(">Q", buf, i)[0] * 1e-6
        j = i + 8
        if buf[j] == 0xFD:
            size = 12 + buf[j + 1] + (13 if buf[j + 2] & 1 else 0)
            sysid, mid = buf[j + 5], buf[j + 7] | (buf[j + 8] << 8) | (buf[j + 9] << 16)
        elif buf[j] == 0xFE:
            size = 8 + buf[j + 1]
            sysid, mid = buf[j + 3], buf[j + 5]
        else:
            i += 1
            continue
        out.append((ts, sysid, mid, buf[j:j + size]))
        i = j + size
    return out


@dataclass
class StreamRates:
    host: dict[int, float]  # msg id -> per host second
    px4: dict[int, float]  # msg id -> per PX4 second (host rate / PX4 clock speed)
    clock_speed: float  # PX4 seconds per host second (from ODOMETRY time_usec)
    window: dict[int, float]  # s of host time each rate was measured over
    unknown_ids: list[int]  # msg ids the common dialect does not know


def tlog_rates(path: str | Path, sysid: int = 1) -> StreamRates:
    """Per-message rates of one vehicle's stream. A rate the ground station changed with
    SET_MESSAGE_INTERVAL is measured only up to that command (PX4's default before it)."""
    from pymavlink.dialects.v20 import common as mavlink

    with tempfile.TemporaryDirectory() as tmp:
        plain = Path(tmp) / "flight.tlog"
        with gzip.open(path, "rb") as src, open(plain, "wb") as dst:
            shutil.copyfileobj(src, dst)
        frames = _frames(plain.read_bytes())
    dec = mavlink.MAVLink(None)
    dec.robust_parsing = True
    changed: dict[int, float] = {}
    odo: list[tuple[float, int]] = []
    times: dict[int, list[float]] = defaultdict(list)
    for ts, sid, mid, fr in frames:
        if mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            m = dec.decode(bytearray(fr))
            if m.target_system == sysid and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                changed.setdefault(int(m.param1), ts)
        if sid != sysid:
            continue
        times[mid].append(ts)
        if mid == mavlink.MAVLINK_MSG_ID_ODOMETRY:
            odo.append((ts, dec.decode(bytearray(fr)).time_usec))
    t_end = max(t[-1] for t in times.values())
    t_start = min(t[0] for t in times.values())
    speed = (odo[-1][1] - odo[0][1]) * 1e-6 / (odo[-1][0] - odo[0][0])
    host, px4, window = {}, {}, {}
    for mid, ts in times.items():
        end = changed.get(mid, t_end)
        n = sum(1 for t in ts if t < end)
        span = end - t_start
        if n < 2 or span <= 0:
            continue
        host[mid] = n / span
        px4[mid] = host[mid] / speed
        window[mid] = span
    unknown = sorted(mid for mid in times if mid not in mavlink.mavlink_map)
    return StreamRates(host, px4, speed, window, unknown)


# ------------------------------------------------------------------- telemetry noise
def _lag_one(x: np.ndarray) -> tuple[float, float]:
    """(lag-one autocorrelation, std of the white part): white noise on a sampled signal makes
    successive increments anti-correlated, by minus its variance (links.smoothing's rule)."""
    c0, c1 = float(np.mean(x * x)), float(np.mean(x[1:] * x[:-1]))
    return c1 / c0, math.sqrt(max(-c1, 0.0))


@dataclass
class TelemetryNoise:
    """Per vehicle and axis (x y z NED): the lag-one autocorrelation and white part of the
    position's velocity-integration residual, of the velocity's and of the attitude's increments;
    and the median of the reported ODOMETRY variances (pose 6, velocity 3) over all vehicles."""

    position: dict[int, list[tuple[float, float]]]
    velocity: dict[int, list[tuple[float, float]]]
    attitude: dict[int, list[tuple[float, float]]]
    reported_pose: np.ndarray
    reported_velocity: np.ndarray


def telemetry_noise(path: str | Path) -> TelemetryNoise:
    """What the recorded ODOMETRY says of PX4's sample noise and of the covariance it reports."""
    from pymavlink.dialects.v20 import common as mavlink

    with gzip.open(path, "rb") as src:
        frames = _frames(src.read())
    dec = mavlink.MAVLink(None)
    dec.robust_parsing = True
    rows: dict[int, dict[int, tuple]] = defaultdict(dict)
    pose_var, vel_var = [], []
    diag = [0, 6, 11, 15, 18, 20]
    for _, sid, mid, fr in frames:
        if mid != mavlink.MAVLINK_MSG_ID_ODOMETRY:
            continue
        m = dec.decode(bytearray(fr))
        rows[sid][m.time_usec] = (m.x, m.y, m.z, m.vx, m.vy, m.vz, *m.q)
        pose_var.append([m.pose_covariance[k] for k in diag])
        vel_var.append([m.velocity_covariance[k] for k in diag[:3]])
    pos, vel, att = {}, {}, {}
    for sid, by_t in sorted(rows.items()):
        t = np.array(sorted(by_t)) * 1e-6
        a = np.array([by_t[k] for k in sorted(by_t)])
        dt = np.diff(t)
        pos[sid] = [_lag_one(np.diff(a[:, k]) - 0.5 * (a[1:, 3 + k] + a[:-1, 3 + k]) * dt) for k in range(3)]
        vel[sid] = [_lag_one(np.diff(a[:, 3 + k])) for k in range(3)]
        att[sid] = [_lag_one(2.0 * np.diff(a[:, 7 + k])) for k in range(3)]  # (small angles)
    return TelemetryNoise(pos, vel, att, np.nanmedian(pose_var, axis=0), np.nanmedian(vel_var, axis=0))


# ------------------------------------------------------------------- entry
def _model_line(name: str, f: ident.Fit) -> str:
    m = f.model
    return (f"{name} = AxisModel(gain={m.gain:.3f}, tau={m.tau:.3f}, slow_share={m.slow_share:.3f}, "
            f"tau_slow={m.tau_slow:.2f}, delay={m.delay:.3f})  # rms {f.rms:.3f} on {f.samples} samples")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA, help="the px4-sih-v1.16 recordings directory")
    ap.add_argument("--no-rates", action="store_true", help="skip the .tlog rates")
    args = ap.parse_args(argv)
    rec = ident.load_step_recording(args.data / STEP_DIR)
    fit = fit_px4(rec)
    print("# fitted on the position-derived velocity (central difference over 0.2 s of PX4's time_usec)")
    print(_model_line("PX4_XY", fit.xy))
    print(_model_line("PX4_Z", fit.z))
    print(_model_line("PX4_YAW", fit.yaw))
    odo = fit_px4_odometry(rec)
    print("# fitted on PX4's ODOMETRY velocity, per NED axis (what the px4 profile reports)")
    print(_model_line("PX4_ODOM_X", odo.x))
    print(_model_line("PX4_ODOM_Y", odo.y))
    print(_model_line("PX4_ODOM_Z", odo.z))
    for name in ("px4", "realistic"):
        q = quality(PROFILES[name], rec)
        print(f"\nprofile {name}: RMS true velocity vs position-derived x/y/z/yaw "
              + " ".join(f"{r:.3f}" for r in q.rms_pos)
              + " | reported velocity vs ODOMETRY x/y/z " + " ".join(f"{r:.3f}" for r in q.rms_odo))
        print("  63 % time   true  PX4(pos)  ratio | reported  PX4(odometry)  ratio")
        for step, t in q.t63.items():
            p, to, po = q.t63_px4[step], q.t63_odo[step], q.t63_px4_odo[step]
            print(f"  {step:8s} {t:6.2f}  {p:6.2f}  {t / p if p else math.nan:6.2f} |"
                  f" {to:6.2f}    {po:6.2f}         {to / po if po else math.nan:6.2f}")
    if not args.no_rates:
        r = tlog_rates(args.data / TLOG)
        from pymavlink.dialects.v20 import common as mavlink

        print(f"\n.tlog vehicle 1: PX4 clock {r.clock_speed:.3f} s per host s;"
              " rates (Hz, host / PX4 s, window s)")
        for mid in sorted(r.host, key=lambda k: -r.px4[k]):
            name = mavlink.mavlink_map[mid].msgname if mid in mavlink.mavlink_map else f"unknown {mid}"
            print(f"  {mid:6d} {name:28s} {r.host[mid]:7.2f} {r.px4[mid]:7.2f}  {r.window[mid]:6.1f}")
        print("  unknown ids:", r.unknown_ids or "none (the .tlog holds no development-dialect frames)")
        noise = telemetry_noise(args.data / TLOG)
        print("\n.tlog ODOMETRY noise per vehicle, x/y/z: lag-one autocorrelation (white part)")
        for what, per in (("position residual", noise.position), ("velocity increments", noise.velocity),
                          ("attitude increments", noise.attitude)):
            for sid, axes in per.items():
                print(f"  {what:20s} {sid}: " + "  ".join(f"{c:+.2f} ({w:.1e})" for c, w in axes))
        print("  reported variances (median): pose " + " ".join(f"{v:.2g}" for v in noise.reported_pose)
              + " | velocity " + " ".join(f"{v:.2g}" for v in noise.reported_velocity))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
