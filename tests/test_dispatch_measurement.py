"""Which velocity the tick's estimator measures: the period's mean (commander.period_velocity) in
attitude mode, and in velocity mode when the mission's ``estimator.measurement`` asks for it (the
realistic and px4 response files do: docs/flying.md)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from commander import dispatch as dispatch_module
from commander import dq
from commander.control import Snapshots
from commander.dispatch import Dispatch
from commander.estimation import SwarmEstimator
from commander.mission import Mission, load_mission
from links.streamer import SetpointStreamer
from sim_stub.config import PROFILES
from sim_stub.physics import Physics

ROOT = Path(__file__).resolve().parents[1]
CHAIN = ROOT / "missions" / "square_chain.yaml"


def dispatch(mission: Mission) -> Dispatch:
    return Dispatch(mission, {}, {}, None, SwarmEstimator.for_mission(mission), 0.5, lambda: None)  # type: ignore[arg-type]


def test_velocity_mode_measures_the_period_mean_or_the_raw_samples_when_asked(tmp_path: Path) -> None:
    realistic = load_mission(CHAIN, ROOT / "missions" / "responses" / "stub-realistic.yaml")
    assert realistic.attitude is None
    tracked = dispatch(realistic)
    assert tracked.tracks_position and tracked.period_velocity is None
    mean = tmp_path / "mean.yaml"
    mean.write_text("vehicle_response:\n  xy: {order: 1, gain: 1.0, tau: 0.3, delay: 0.1}\n"
                    "estimator:\n  measurement: period_mean\n")
    d = dispatch(load_mission(CHAIN, mean))
    assert d.period_velocity is not None and not d.tracks_position


def test_velocity_mode_measures_the_sample_by_default(tmp_path: Path) -> None:
    bare = tmp_path / "bare.yaml"  # a response file without an estimator section
    bare.write_text("vehicle_response:\n  xy: {order: 1, gain: 1.0, tau: 0.3, delay: 0.1}\n")
    m = load_mission(CHAIN, bare)
    assert m.estimator.measurement is None and dispatch(m).period_velocity is None


def test_the_px4_file_measures_the_period_mean() -> None:
    # what predicts the real PX4 recordings' position best (benchmarks/px4_estimator_replay.py)
    px4 = load_mission(CHAIN, ROOT / "missions" / "responses" / "px4-sih-v1.16.yaml")
    assert px4.estimator.measurement == "period_mean" and dispatch(px4).period_velocity is not None


def test_a_tick_later_than_the_ttl_is_estimated_on_the_streams_hold(monkeypatch) -> None:
    """Six px4-like vehicles (the stub's physics) fly 1 m/s east, a tick every 0.2 s; then one tick
    comes 1.2 s late, so the streams hold (zero velocity) after the setpoints' 0.5 s TTL. The
    estimator is told that hold: its disturbance stays near 0, instead of taking the braking for
    a push against the command, which the next ticks would fly against."""
    mission = load_mission(CHAIN, ROOT / "missions" / "responses" / "px4-sih-v1.16.yaml")
    n, ts, ttl = mission.n, mission.ts, 0.5
    clock = [100.0]
    monkeypatch.setattr(dispatch_module.time, "monotonic", lambda: clock[0])
    streams = {s: SetpointStreamer(lambda _msg: None, s, lambda: None, clock=lambda: clock[0])
               for s in mission.ids}
    vehicles = {s: SimpleNamespace(offboard=streams[s]) for s in mission.ids}
    d = Dispatch(mission, vehicles, {}, None, SwarmEstimator.for_mission(mission), ttl, lambda: None)  # type: ignore[arg-type]
    ph = Physics(np.zeros((n, 3)), np.zeros(n), PROFILES["px4"], seed=0)
    ph.ground[:] = -100.0
    ph.frozen[:] = False
    east = np.tile([1.0, 0.0, 0.0], (n, 1))

    def tick() -> None:
        snaps = Snapshots(tuple(mission.ids), dq.from_position_yaw(ph.pos, ph.yaw), ph.v.copy(), np.zeros(n),
                          np.zeros(n))
        d.estimate(snaps)
        d.send({s: (east[0], 0.0) for s in mission.ids}, snaps, 0.0)
        d.u_sent = np.column_stack([east, np.zeros(n)])  # (Dispatch.flown's, for these setpoints)

    def fly(seconds: float) -> None:
        for _ in range(round(seconds / 0.01)):
            ph.v_cmd[:] = 0.0 if all(st.holding for st in streams.values()) else east
            ph.step(0.01)
            clock[0] += 0.01

    for _ in range(50):  # 10 s on time: the estimate settles
        tick()
        fly(ts)
    before = d.estimator.d[:, 0].copy()
    assert np.abs(before).max() < 0.1
    assert d.period_split(clock[0]) == pytest.approx((ts, 0.0))  # (an on-time period: all flown)
    fly(1.2 - ts)  # the late tick: the setpoints expired 0.5 s after they were sent
    assert all(st.holding for st in streams.values())
    flown, held = d.period_split(clock[0])
    assert flown == pytest.approx(ttl, abs=0.01) and held == pytest.approx(1.2 - ttl, abs=0.01)
    tick()
    print(f"east disturbance {before[0]:.3f} m/s before the late tick, {d.estimator.d[0, 0]:.3f} after")
    assert np.abs(d.estimator.d[:, 0] - before).max() < 0.03, d.estimator.d[:, 0]


def test_an_attitude_tick_later_than_the_ttl_is_estimated_on_the_holds_braking(monkeypatch) -> None:
    """One vehicle of the stub's thrust profile flies 1 m/s east in attitude mode, its acceleration
    setpoint (drag x 1 m/s) streamed at 20 Hz, a tick every 0.2 s; then one tick comes 1.2 s late.
    Past the 0.5 s TTL the stream falls back to a velocity hold and PX4's velocity loop brakes.
    The estimator is told that braking, not the last acceleration for the whole period: its
    disturbance stays near where it was instead of taking the braking for a push."""
    from closed_loop import Offboard
    from test_stub_thrust import Lockstep, velocity

    from commander.mission import parse_mission
    from links.attitude import ThrustLimits

    hover = {
        "name": "east", "vehicles": [1], "graph": {"edges": [], "leader": "all"},
        "formation": {"type": "static", "slots": [[0.0, 0.0, 0.0]]},
        "trajectory": {"type": "hover", "point": [0.0, 0.0, 10.0]},
        "controller": {"horizon": 15, "ts": 0.2},
        "limits": {"d_min": None, "z_min": 0.0},
        "link": {"setpoints": "attitude"},
    }
    mission = parse_mission(hover, "test")
    assert mission.attitude is not None
    ts, ttl = mission.ts, 0.5
    ls = Lockstep()
    ls.fly_offboard(velocity(0.0, 1.0, 0.0))  # (NED: 1 m/s east)
    ls.run(4.0)
    ls.sp = None
    monkeypatch.setattr(dispatch_module.time, "monotonic", lambda: ls.t)
    off = Offboard(ls)
    P = ls.v.params
    off.streamer.configure_attitude(mission.attitude.vehicle_limits(ThrustLimits(
        P["MPC_THR_HOVER"], np.radians(P["MPC_TILTMAX_AIR"]), P["MPC_THR_MIN"], P["MPC_THR_MAX"])),
        drag=mission.attitude.drag)
    d = Dispatch(mission, {1: SimpleNamespace(offboard=off)}, {}, None,  # type: ignore[arg-type]
                 SwarmEstimator.for_mission(mission), ttl, lambda: None)
    push = (mission.attitude.drag * 1.0, 0.0, 0.0)  # holds 1 m/s against the modelled drag

    def tick() -> None:
        snaps = Snapshots((1,), ls.ph.truth(), ls.ph.v.copy(), np.zeros(1), np.zeros(1))
        d.estimate(snaps)
        d.send({1: (push, 0.0)}, snaps, 0.0)
        d.u_sent = np.array([[*push, 0.0]])  # (Dispatch.flown's, for this setpoint)

    def fly(seconds: float) -> None:
        for j in range(round(seconds / 0.01)):
            if j % 5 == 0:
                off.streamer._tick()
            ls.run(0.01)

    for _ in range(50):  # 10 s on time: the estimate settles
        tick()
        fly(ts)
    before = d.estimator.d[0, :3].copy()
    assert abs(ls.ph.v[0, 0] - 1.0) < 0.1 and np.abs(before).max() < 0.1, (ls.ph.v[0], before)
    assert d.period_split(ls.t) == pytest.approx((ts, 0.0))  # (an on-time period: all flown)
    fly(1.2 - ts)  # the late tick: the setpoint expired 0.5 s after it was sent, PX4 braked
    assert off.streamer.holding and ls.ph.v[0, 0] < 0.4, ls.ph.v[0]
    flown, held = d.period_split(ls.t)
    tick()
    after = d.estimator.d[0, :3]
    print(f"east disturbance {before[0]:.3f} m/s^2 before the late tick, {after[0]:.3f} after")
    assert flown == pytest.approx(ttl, abs=0.02) and held == pytest.approx(1.2 - ttl, abs=0.02)
    assert np.abs(after - before).max() < 0.03, (before, after)
