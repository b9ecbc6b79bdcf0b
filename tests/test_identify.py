"""`swarm identify`: the fit recovers the stub's own velocity response, reads the shared PX4 recordings
and real UDP .tlogs, and says what is wrong with bad input.

Recovery: a random multi-step programme replayed into the stub's Physics (its `realistic` and `px4`
profiles), the telemetry taken as the stub sends it (position with the profile's noise, the velocity
it reports);
then one short flight of the stub over real UDP, recorded as a .tlog by a pymavlink ground station.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import gzip
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink
from test_stub_support import Gcs, close_stub, open_stub

from commander import identify as ident
from commander import identify_cli as icli
from links.tlog import TlogWriter
from sim_stub import config as C
from sim_stub import fit_response as fr
from sim_stub.config import PROFILES
from sim_stub.physics import Physics

# one worker runs this module (--dist loadgroup): its module-scoped fixture is built once, not per worker
pytestmark = pytest.mark.xdist_group("identify_flights")

DATA = fr.DATA
STEPS = DATA / "step-responses"
HEXAGON = DATA / "hexagon-flight" / "flight.tlog.gz"
# realistic: a first-order lag; its Euler step (dv = (u - v) dt / tau) is the exact pole of this tau
REALISTIC_TAU = -0.01 / math.log(1.0 - 0.01 / PROFILES["realistic"].tau)
REALISTIC_YAW_TAU = -0.01 / math.log(1.0 - 0.01 / PROFILES["realistic"].yaw_tau)


# ------------------------------------------------------------------ a replayed stub flight
def programme(seed: int, duration: float, rate: float = 20.0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Setpoints (t, [vx vy vz yaw_rate] NED, phase) at `rate` Hz: on the ground, a climb, then one
    axis at a time to a random level (steps <= 1 m/s, so realistic's 4 m/s^2 limit stays idle),
    held 1.5-6 s, every ninth for 20 s (PX4's slow pole), the altitude kept within 2.5-8 m."""
    rng = np.random.default_rng(seed)
    t: list[float] = []
    sp: list[tuple[float, ...]] = []
    phases: list[str] = []

    def hold(name: str, value: tuple[float, ...], dur: float) -> None:
        t0 = t[-1] + 1.0 / rate if t else 0.0
        for k in range(max(1, round(dur * rate))):
            t.append(t0 + k / rate)
            sp.append(value)
            phases.append(name)

    hold("ground", (0.0, 0.0, 0.0, 0.0), 2.0)
    hold("climb", (0.0, 0.0, -1.0, 0.0), 4.0)
    levels = {0: (-1.0, -0.5, 0.0, 0.5, 1.0), 1: (-1.0, -0.5, 0.0, 0.5, 1.0), 2: (-0.5, 0.0, 0.5),
              3: (-0.5, 0.0, 0.5)}
    level, alt, k = np.zeros(4), 4.0, 0
    while t[-1] < duration:
        axis = int(rng.integers(4))
        level[axis] = float(rng.choice([v for v in levels[axis] if v != level[axis]
                                        and abs(v - level[axis]) <= 1.0]))
        dur = 20.0 if k % 9 == 8 else float(rng.uniform(1.5, 6.0))
        if not 2.5 <= alt - level[2] * dur <= 8.0:
            level[2] = 0.0
        alt -= level[2] * dur
        hold(f"step {k}", tuple(level), dur)
        k += 1
    hold("stop", (0.0, 0.0, 0.0, 0.0), 3.0)
    return np.array(t), np.array(sp), phases


def fly_replay(profile: str, t_sp: np.ndarray, sp: np.ndarray, phases: list[str], seed: int = 0,
               dt: float = 0.01, rate: float = 50.0) -> ident.StepRecording:
    """The programme into one vehicle of the stub's Physics from the ground; odometry at `rate` Hz as
    the stub's telemetry has it (position + noise, the reported velocity, NED), stamped after the step."""
    ph = Physics(np.zeros((1, 3)), np.zeros(1), PROFILES[profile], seed=seed)
    ph.frozen[:] = False
    grid = np.arange(t_sp[0], t_sp[-1], dt)
    idx = np.clip(np.searchsorted(t_sp, grid + 1e-9, side="right") - 1, 0, None)
    every = round(1.0 / (rate * dt))
    rows = []
    for k, i in enumerate(idx):
        vx, vy, vz, yr = sp[i]
        ph.v_cmd[0] = (vy, vx, -vz)  # NED -> ENU
        ph.wz_cmd[0] = -yr
        ph.step(dt)
        if k % every == 0:
            p, v = ph.pos[0] + ph.noise_p[0], ph.reported_velocity()[0]
            yaw = math.pi / 2 - float(ph.yaw[0])
            rows.append((grid[k] + dt, p[1], p[0], -p[2], math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2),
                         v[1], v[0], -v[2]))
    o = np.array(rows)
    return ident.StepRecording(t_sp=t_sp, sp=sp, phases=phases, t=o[:, 0], pos=o[:, 1:4], vel_odo=o[:, 8:11],
                               yaw=ident.yaw_of_quaternion(o[:, 4:8]))


def write_csv_pair(rec: ident.StepRecording, folder: Path) -> tuple[Path, Path]:
    """The step-responses layout (setpoints.csv, odometry.csv.gz), one clock for both."""
    sp_path, odo_path = folder / "setpoints.csv", folder / "odometry.csv.gz"
    with open(sp_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "phase", "vx", "vy", "vz", "yaw_rate"])
        for t, ph, s in zip(rec.t_sp, rec.phases, rec.sp):
            w.writerow([f"{t:.4f}", ph, *(f"{x:.4f}" for x in s)])
    q = np.stack([np.cos(rec.yaw / 2), 0 * rec.yaw, 0 * rec.yaw, np.sin(rec.yaw / 2)], axis=1)
    with gzip.open(odo_path, "wt", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "time_usec", "x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz"])
        for i in range(len(rec.t)):
            w.writerow([f"{rec.t[i]:.4f}", int(rec.t[i] * 1e6), *(f"{x:.5f}" for x in rec.pos[i]),
                        *(f"{x:.6f}" for x in q[i]), *(f"{x:.5f}" for x in rec.vel_odo[i])])
    return sp_path, odo_path


def series(rec: ident.StepRecording) -> icli.Series:
    return icli.Series(None, rec, ident.airborne_mask(rec), "replay", "replay")


@pytest.fixture(scope="module")
def realistic_flight() -> ident.StepRecording:
    return fly_replay("realistic", *programme(1, 100.0), seed=1)


@pytest.fixture(scope="module")
def px4_flight() -> ident.StepRecording:
    return fly_replay("px4", *programme(0, 170.0), seed=0)


def assert_model(got: ident.AxisModel, want: ident.AxisModel, gain: float, tau: float, delay: float,
                 share: float = 0.05, tau_slow: float = 0.3) -> None:
    """gain and tau within relative, delay within absolute tolerances; the slow pole if want has one."""
    assert got.gain == pytest.approx(want.gain, rel=gain), ("gain", got, want)
    assert got.tau == pytest.approx(want.tau, rel=tau), ("tau", got, want)
    assert got.delay == pytest.approx(want.delay, abs=delay), ("delay", got, want)
    if want.order == 2:
        assert got.slow_share == pytest.approx(want.slow_share, abs=share), ("slow_share", got, want)
        assert got.tau_slow == pytest.approx(want.tau_slow, rel=tau_slow), ("tau_slow", got, want)


def test_recovers_realistic_first_order(realistic_flight: ident.StepRecording) -> None:
    r = icli.identify_series(series(realistic_flight), ("x", "y", "z", "yaw"), "auto", 0.3, "odometry")
    assert not r.skipped, r.skipped
    lag = ident.AxisModel(gain=1.0, tau=REALISTIC_TAU)
    for name in ("x", "y", "z"):
        a = r.axes[name]
        assert a.order == 1, (name, a.candidates)  # the two-pole model buys nothing on held-out data
        # the profile's wind gusts (a random walk pushed through the lag) bend tau by up to ~15 %
        assert_model(a.model, lag, gain=0.03, tau=0.2, delay=0.02)
        assert a.holdout_vaf > 90.0 and a.holdout_rms < 0.06, (name, a.holdout_vaf, a.holdout_rms)
    yaw = r.axes["yaw"]
    assert yaw.order == 1
    assert_model(yaw.model, ident.AxisModel(gain=1.0, tau=REALISTIC_YAW_TAU), gain=0.02, tau=0.05, delay=0.02)


def test_recovers_px4_two_poles_and_dead_time(px4_flight: ident.StepRecording) -> None:
    """The px4 profile's telemetry answers as PX4's did: its reported velocity (`--velocity odometry`)
    gives back the ODOMETRY models, per axis; its position (`--velocity position`) the flown ones."""
    r = icli.identify_series(series(px4_flight), ("x", "y", "z", "yaw"), "auto", 0.3, "odometry")
    assert not r.skipped, r.skipped
    for name, want in (("x", C.PX4_ODOM_X), ("y", C.PX4_ODOM_Y), ("z", C.PX4_ODOM_Z)):
        a = r.axes[name]
        assert a.order == want.order, (name, [(c.order, c.holdout_rms) for c in a.candidates])
        assert_model(a.model, want, gain=0.03, tau=0.1, delay=0.02)
        if want.order == 2:
            one = next(c for c in a.candidates if c.order == 1)
            assert one.holdout_rms > a.holdout_rms  # the slow pole shows on data the fit never saw
    yaw = r.axes["yaw"]
    assert yaw.order == 1
    assert_model(yaw.model, C.PX4_YAW, gain=0.02, tau=0.05, delay=0.02)
    # from the position (differentiated over 0.2 s): the response the vehicle flies, on both axes
    for name in ("x", "y"):
        a = icli.identify_axis(series(px4_flight), name, "2", 0.3, "position")
        assert_model(a.model, C.PX4_XY, gain=0.05, tau=0.15, delay=0.02, share=0.05, tau_slow=0.3)


def test_fixed_order_and_xy_group(realistic_flight: ident.StepRecording) -> None:
    s = series(realistic_flight)
    xy = icli.identify_axis(s, "xy", "2", 0.3, "odometry")
    assert xy.order == 2 and len(xy.candidates) == 1
    assert xy.model.gain == pytest.approx(1.0, rel=0.03)
    # the held-out part starts after at least 70 % of the samples and of the command's variation
    ok = s.usable
    assert xy.holdout_samples >= 0.3 * ok.sum() - 1 and xy.fit_samples + xy.holdout_samples == ok.sum()


# ------------------------------------------------------------------ pure pieces
def test_variation_split_and_vaf() -> None:
    t = np.arange(10.0)
    # changes: +1 at t = 1, -1 at 4, +2 at 8, -2 at 9
    u = np.array([0, 1, 1, 1, 0, 0, 0, 0, 2, 0], float)[:, None]
    split, total = ident.variation_split(t, u, 0.0, 9.0, 0.5)
    assert total == 6.0 and split == 8.0  # from t = 8 on: 4 of 6; from t = 9 on only 2
    split, total = ident.variation_split(t, u, 0.0, 9.0, 0.5, active=t < 6)
    assert total == 2.0 and split == 4.0
    assert ident.variation_split(t, np.zeros((10, 1)), 0.0, 9.0, 0.3) == (9.0, 0.0)
    y = np.sin(np.linspace(0, 6, 50))
    assert ident.vaf(y, y) == pytest.approx(100.0)
    assert ident.vaf(y, np.zeros_like(y)) == pytest.approx(100.0 * (1 - np.var(y) / np.var(y)))
    assert math.isnan(ident.vaf(np.ones(5), np.ones(5)))
    assert ident.penalised_score(1.0, 5) > ident.penalised_score(1.0, 3)


def test_predict_matches_simulate() -> None:
    m = ident.AxisModel(gain=0.9, tau=0.4, slow_share=0.2, tau_slow=4.0, delay=0.1)
    t_sp = np.arange(0.0, 20.0, 0.05)
    u = np.where((t_sp > 2) & (t_sp < 9), 1.0, 0.0)[:, None]
    t = np.linspace(1.0, 19.0, 300)
    got = ident.predict(m, t_sp, u, t, 0.0)[:, 0]
    grid = np.arange(0.0, 19.0 + ident.DT, ident.DT)
    want = np.interp(t, grid, ident.simulate(m, t_sp, u, grid)[:, 0])
    assert np.allclose(got, want)
    late = 0.9 * (0.8 + 0.2 * (1 - math.exp(-6.8 / 4)))  # 6.8 s into the step (after the dead time)
    assert got[np.searchsorted(t, 8.9)] == pytest.approx(late, abs=0.02)


# ------------------------------------------------------------------ the command line
def run_cli(*argv: str) -> tuple[int, str, str]:
    import contextlib
    import io

    ap = argparse.ArgumentParser(prog="swarm")
    icli.add_parser(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args(["identify", *argv])
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = args.func(args)
    return rc, out.getvalue(), err.getvalue()


def test_cli_csv_pair_yaml_plot_json(realistic_flight: ident.StepRecording, tmp_path: Path) -> None:
    sp_path, odo_path = write_csv_pair(realistic_flight, tmp_path)
    rc, out, err = run_cli("--csv", str(sp_path), str(odo_path), "--velocity", "odometry",
                           "--yaml", str(tmp_path / "r.yaml"), "--plot", str(tmp_path / "r.png"))
    assert rc == 0, err
    assert "held-out RMS" in out and "yaw" in out
    doc = yaml.safe_load((tmp_path / "r.yaml").read_text())["vehicle_response"]
    assert doc["velocity"] == "odometry" and set(doc) == {"velocity", "x", "y", "z", "yaw"}
    for name in ("x", "y", "z"):
        assert set(doc[name]) == {"order", "gain", "tau", "delay"}
        assert doc[name]["gain"] == pytest.approx(1.0, rel=0.03)
        assert doc[name]["tau"] == pytest.approx(REALISTIC_TAU, rel=0.2)
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the folder form and --json: the same fit
    rc, out, _ = run_cli(str(tmp_path), "--axes", "z", "--order", "1", "--velocity", "odometry", "--json")
    assert rc == 0
    res = json.loads(out)
    z = res["vehicles"][0]["axes"]["z"]
    assert z["order"] == 1 and z["gain"] == pytest.approx(doc["z"]["gain"], abs=1e-4)
    assert 0 <= z["holdout_vaf"] <= 100 and z["holdout_rms"] > 0 and len(z["candidates"]) == 1


def step_time(params: dict) -> float:
    """63 % time of a fitted model's answer to a unit step (params as --json gives them)."""
    m = ident.AxisModel(**{k: params[k] for k in ("gain", "tau", "delay", "slow_share", "tau_slow")
                           if k in params})
    grid = np.arange(0.0, 10.0, ident.DT)
    v = ident.simulate(m, np.array([0.0, 1.0]), np.array([[0.0], [1.0]]), grid)[:, 0]
    return ident.time_to_fraction(grid, v, 1.0, 10.0, 1.0)


def test_cli_on_the_px4_step_responses(tmp_path: Path) -> None:
    rc, out, err = run_cli(str(STEPS), "--json", "--yaml", str(tmp_path / "px4.yaml"))
    assert rc == 0, err
    axes = json.loads(out)["vehicles"][0]["axes"]
    assert set(axes) == {"x", "y", "z", "yaw"}
    # what the README's first look says: horizontally slower than vertically, all below the command
    t63 = {name: step_time(a) for name, a in axes.items()}
    assert min(t63["x"], t63["y"]) > 1.3 * t63["z"], t63
    assert all(0.8 < a["gain"] < 1.1 for a in axes.values())
    assert all(0.03 < a["delay"] < 0.2 for a in axes.values())
    assert axes["x"]["holdout_vaf"] > 80 and axes["yaw"]["holdout_vaf"] > 80
    assert all(a["holdout_samples"] >= 0.3 * 4508 - 1 for a in axes.values())
    doc = yaml.safe_load((tmp_path / "px4.yaml").read_text())["vehicle_response"]
    assert doc["x"]["order"] == axes["x"]["order"] and doc["velocity"] == "position"


# ------------------------------------------------------------------ a real UDP flight, as a .tlog
class TlogGcs(Gcs):
    """The support module's ground station, writing every frame both ways to a .tlog."""

    tlog: TlogWriter | None = None

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.vehicle_addr = addr
        for m in self.dec.parse_buffer(data) or []:
            self.msgs.append((time.monotonic(), m))
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.mav)
        self.send_raw(buf)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self.tlog is not None:
            self.tlog.write(buf)


STUB_STEPS = ((0.0, (0.0, 0.0, -1.0, 0.0)), (4.0, (0.0, 0.0, 0.0, 0.0)), (6.0, (1.0, 0.0, 0.0, 0.0)),
              (10.0, (0.0, 0.0, 0.0, 0.5)), (13.0, (0.0, -1.0, 0.0, 0.0)), (17.0, (0.0, 0.0, -0.5, 0.0)),
              (20.0, (-1.0, 0.0, 0.0, 0.0)), (24.0, (0.0, 0.0, 0.5, -0.5)), (27.0, (0.0, 1.0, 0.0, 0.0)),
              (31.0, (0.5, 0.0, 0.0, 0.0)), (34.0, (0.0, 0.0, 0.0, 0.0)))


async def test_stub_flight_tlog_recovers_realistic(tmp_path: Path) -> None:
    # (the stub runs faster than the wall clock: a wall-clock stall of the setpoint stream is
    # speed x longer in simulated time, and at 4x a loaded suite measured 69 ms of dead time)
    speed = 2.0
    stub, (g,) = await open_stub(1, gcs_cls=TlogGcs, speed=speed, profile="realistic", seed=2,
                                 streams={C.HEARTBEAT: 2.0, C.ODOMETRY: 30.0})
    path = tmp_path / "flight.tlog"
    g.tlog = TlogWriter(path)
    try:
        await stub.sleep(stub.config.boot_time)
        assert (await g.command(1, 400, 1)).result == 0
        t_start = [stub.sim_time() + 1.2]  # the programme runs after the 1 s offboard warm-up
        stop = asyncio.Event()

        async def stream() -> None:
            while not stop.is_set():
                t = stub.sim_time() - t_start[0]
                sp = next(v for t0, v in reversed(STUB_STEPS) if t >= t0) if t >= 0 else (0.0,) * 4
                g.send(mavlink.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, 1, 0x5C7, 0, 0, 0, sp[0], sp[1], sp[2], 0, 0, 0, 0, sp[3]))
                await asyncio.sleep(0.05 / speed)  # 20 Hz of simulated time

        task = asyncio.create_task(stream())
        await stub.sleep(1.1)
        assert (await g.command(1, 176, 1, 6, 0)).result == 0  # OFFBOARD
        await stub.sleep(STUB_STEPS[-1][0] + 1.2 + 2.0)
        stop.set()
        await task
    finally:
        await close_stub(stub, [g])
        g.tlog.close()
    series_, skipped = icli.load_tlog(path)
    assert [s.vehicle for s in series_] == [1] and not skipped
    r = icli.identify_series(series_[0], ("x", "y", "z", "yaw"), "1", 0.3, "odometry")
    assert not r.skipped, r.skipped
    # over UDP the dead time gains the transport, the physics tick and the telemetry's sampling
    for name in ("x", "y", "z"):
        assert_model(r.axes[name].model, ident.AxisModel(gain=1.0, tau=REALISTIC_TAU), gain=0.05, tau=0.2,
                     delay=0.05)
    assert r.axes["yaw"].model.gain == pytest.approx(1.0, rel=0.05)
    rc, out, err = run_cli(str(path), "--vehicle", "1", "--axes", "x", "--order", "1",
                           "--velocity", "odometry")
    assert rc == 0 and "vehicle 1" in out, err


# ------------------------------------------------------------------ bad input
def _tlog(path: Path, msgs: list[tuple[int, Any]]) -> Path:
    """A .tlog of these (source system, message) frames, 20 ms apart."""
    mavs: dict[int, Any] = {}
    with TlogWriter(path) as w:
        for k, (src, m) in enumerate(msgs):
            mav = mavs.setdefault(src, mavlink.MAVLink(None, srcSystem=src, srcComponent=1))
            w.write(m.pack(mav), timestamp=1.7e9 + 0.02 * k)
            mav.seq = (mav.seq + 1) % 256
    return path


def _odometry(k: int) -> Any:
    nan = [math.nan] + [0.0] * 20
    return mavlink.MAVLink_odometry_message(k * 20000, 1, 1, 0.0, 0.0, -5.0, [1.0, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                            nan, nan, 0, 1)


def _setpoint(target: int, vx: float) -> Any:
    return mavlink.MAVLink_set_position_target_local_ned_message(0, target, 1, 1, 0x5C7, 0, 0, 0, vx, 0, 0,
                                                                 0, 0, 0, 0, 0)


def test_bad_inputs_one_line_exit_2(tmp_path: Path) -> None:
    def fails(*argv: str) -> str:
        rc, out, err = run_cli(*argv)
        assert rc == 2 and out == "", (rc, out, err)
        assert err.count("\n") == 1 and err.startswith("swarm identify: "), err
        return err.strip()

    assert fails(str(tmp_path / "nope.tlog")).endswith("nope.tlog: no such file")
    (tmp_path / "text.tlog").write_text("not a log at all\n" * 50)
    assert "not a MAVLink .tlog" in fails(str(tmp_path / "text.tlog"))
    (tmp_path / "empty.tlog").write_bytes(b"")
    assert "empty file" in fails(str(tmp_path / "empty.tlog"))
    beats = [(1, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)) for _ in range(5)]
    only_odo = _tlog(tmp_path / "odo.tlog", beats + [(1, _odometry(k)) for k in range(200)])
    assert "no velocity setpoints" in fails(str(only_odo))
    only_sp = _tlog(tmp_path / "sp.tlog", beats + [(255, _setpoint(1, 1.0)) for _ in range(200)])
    assert "no odometry" in fails(str(only_sp))
    both = _tlog(tmp_path / "both.tlog", [m for k in range(200) for m in ((255, _setpoint(1, 0.0)),
                                                                            (1, _odometry(k)))])
    assert "vehicle 3" in fails(str(both), "--vehicle", "3")
    # hovering at 5 m on a constant command: nothing to fit
    assert "too little excitation" in fails(str(both), "--min-height", "-10")
    assert "--holdout" in fails(str(both), "--holdout", "1.5")
    # CSV: a missing file, a file that is no setpoint table, a programme that never moves x
    assert fails("--csv", str(tmp_path / "a.csv"), str(tmp_path / "b.csv")).endswith("a.csv: no such file")
    (tmp_path / "junk.csv").write_text("a,b\n1,2\n")
    assert "no column t, vx, vy, vz" in fails("--csv", str(tmp_path / "junk.csv"), str(tmp_path / "junk.csv"))
    t_sp, sp, phases = programme(3, 40.0)
    sp[:, 0] = 0.0
    sp_path, odo_path = write_csv_pair(fly_replay("ideal", t_sp, sp, phases), tmp_path)
    assert "x: too little excitation" in fails("--csv", str(sp_path), str(odo_path), "--axes", "x")
    # without --axes the unexcited axis is reported and the others fitted
    rc, out, _ = run_cli("--csv", str(sp_path), str(odo_path), "--axes", "y", "z", "--velocity", "odometry")
    assert rc == 0
    rc, out, _ = run_cli("--csv", str(sp_path), str(odo_path), "--velocity", "odometry")
    assert rc == 0 and "x    not identified: too little excitation" in out
