"""A command flown longer than its tick keeps d_min: a stalled commander sends nothing, and PX4
keeps flying the last setpoint for COM_OF_LOSS_T (1 s) before its offboard-loss hold.

Two vehicles are commanded head on, through the separation filter, on the stub's physics. From
every tick of the approach the ground station stalls: the last command is flown for 1 s, then
each vehicle holds where it is (the stub's LOITER: a position hold through its velocity
response). The closest the pair comes is measured on the physics' true positions.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import dataclasses
import os
import signal
import time

import numpy as np
import pytest
from flightutil import ROOT, cli, fly_stub, quick
from netutil import free_port_block
from test_netmpc_response import PX4, _airborne

from commander import dq
from commander.estimation import EstimatorSpec, SwarmEstimator
from commander.flight import DEFAULT_HOME
from commander.identify import AxisModel
from commander.mission import MissionError, load_mission
from commander.netmpc import MpcConfig
from commander.netmpc.response import SwarmResponse, estimator_state
from commander.netmpc.safety import SeparationFilter, hold_rate
from sim_stub.vehicle import HOLD_GAIN

TS, DT, D_MIN = 0.2, 0.01, 1.0
OFFBOARD_LOSS = 1.0  # s, PX4's COM_OF_LOSS_T default (the stub's too)
_LAG = AxisModel(gain=1.0, tau=0.35, acc_max=4.0)
REALISTIC = (_LAG, _LAG, _LAG, AxisModel(gain=1.0, tau=0.15))  # the realistic profile's response
MODELS = {"ideal": None, "realistic": REALISTIC, "px4": PX4}


def test_hold_rate_compounds_the_one_tick_decay() -> None:
    assert hold_rate(2.5, TS, 0.0) == pytest.approx(2.5)  # one tick
    # the tick, then PX4's 1 s: 1.2 s in all, h may shrink to 0.5^6 h: 0.82 1/s
    assert hold_rate(2.5, TS, 1.0) == pytest.approx((1.0 - 0.5 ** 6) / 1.2)
    assert hold_rate(10.0, TS, 1.0) == pytest.approx(1.0 / 1.2)  # a rate past 1/ts: all of h in the hold
    assert MpcConfig().hold_time == OFFBOARD_LOSS
    with pytest.raises(ValueError, match="hold_time"):
        MpcConfig(hold_time=-1.0)


def test_a_stream_ttl_past_the_hold_time_is_refused() -> None:
    """The stream repeats a setpoint until its TTL: longer than the hold the filter counts, no."""
    refused = r"setpoint_ttl: 1.5 s is longer than controller.hold_time \(1 s\)"
    with pytest.raises(MissionError, match=refused):
        quick(link={"setpoint_ttl": 1.5})
    assert quick(link={"setpoint_ttl": 1.5}, controller={"hold_time": 1.5}).mpc_config().hold_time == 1.5


async def test_a_vehicle_holding_setpoints_longer_than_the_filter_counts_is_not_flown(tmp_path) -> None:
    """A PX4 whose COM_OF_LOSS_T is 3 s would fly a stalled commander's last setpoint for 3 s: the
    pre-flight check reads it and refuses, naming the parameter and the setting, before arming."""
    summary, _, stub = await fly_stub(quick(), tmp_path, params={"COM_OF_LOSS_T": 3.0})
    assert summary.state == "aborted", summary.reason
    assert "COM_OF_LOSS_T is 3 s, longer than controller.hold_time (1 s)" in summary.reason, summary.reason
    assert not any(v.armed for v in stub.vehicles)


def _closest(ph, steps: int, command=None) -> float:
    """Flies ``steps`` physics steps, the velocity command held (None: the stub's position hold
    where the vehicles are now); the pair's closest true distance on the way."""
    hold_at, closest = ph.pos.copy(), np.inf
    for _ in range(steps):
        ph.v_cmd[:] = HOLD_GAIN * (hold_at - ph.pos) if command is None else command
        ph.step(DT)
        closest = min(closest, float(np.linalg.norm(ph.pos[0] - ph.pos[1])))
    return closest


def _stalls(profile: str, speed: float, hold: float, ticks: int = 40) -> tuple[float, float]:
    """The closest the pair comes after a stall begun at any tick of the approach, and after the
    stub's hold begun there without one, for the filter counting ``hold`` s of a held command.
    A stall is only begun once the pair is within what 2 s at top speed closes."""
    models = MODELS[profile]
    n = 2
    resp = None if models is None else SwarmResponse([models] * n, TS, 15, free=[2, 3, 4, 5], hold=hold)
    est = None if models is None else SwarmEstimator([models] * n, EstimatorSpec(enabled=True), TS)
    reach = D_MIN + 2.0 * float(np.linalg.norm([5.0, 5.0, 3.0])) / hold_rate(2.5, TS, hold)
    filt = SeparationFilter(n, D_MIN, np.array([5.0, 5.0, 3.0]), 2.5, reach, TS, hold=hold)
    half = 0.5 * D_MIN + 4.0 * speed  # unfiltered, they would meet after 4 s (tick 20)
    ph = _airborne(np.array([[-half, 0.0, 5.0], [half, 0.0, 5.0]]), profile, wind=(0.0, 0.0, 0.0),
                   wind_gust=0.0)
    want = np.array([[speed, 0.0, 0.0], [-speed, 0.0, 0.0]])
    v, stalled, held = np.zeros((n, 3)), np.inf, np.inf
    for _ in range(ticks):
        ahead = None
        if resp is not None:
            est.update(np.concatenate([v, np.zeros((n, 1))], axis=1),
                       np.concatenate([ph.v, ph.wz[:, None]], axis=1), 0.0, TS)
            ahead = resp.preview(np.arange(n), resp.tick(np.arange(n), *estimator_state(est)))
        v = filt(ph.pos.copy(), want, None, None, ahead)
        if np.linalg.norm(ph.pos[0] - ph.pos[1]) < D_MIN + 4.0 * speed:
            branch = copy.deepcopy(ph)  # the ground station stops here: v flown, then PX4's hold
            stalled = min(stalled, _closest(branch, round(OFFBOARD_LOSS / DT), v), _closest(branch, 150))
            held = min(held, _closest(copy.deepcopy(ph), 150))
        _closest(ph, round(TS / DT), v)
    return stalled, held


@pytest.mark.parametrize(("profile", "speed"), [("ideal", 3.0), ("realistic", 1.0), ("realistic", 5.0)])
def test_a_command_held_until_the_offboard_loss_keeps_d_min(profile: str, speed: float) -> None:
    """Counting the hold, no stall brings the pair within d_min (1.010-1.124 m measured); counting
    one tick (the filter before), a 1 s stall brings them within 0.002-0.21 m of each other."""
    stalled, held = _stalls(profile, speed, OFFBOARD_LOSS)
    assert held < D_MIN + 0.5, f"the pair never came close ({held:.3f} m)"
    assert stalled >= D_MIN - 0.01, f"{stalled:.3f} m after a stall"
    one_tick, _ = _stalls(profile, speed, 0.0)
    assert one_tick < 0.6, f"{one_tick:.3f} m: the one-tick filter kept the pair apart after all"


def test_px4_profile_stall_is_no_collision() -> None:
    """On the px4 profile the stub's position hold drifts towards the other vehicle by itself (its
    response's 20 s slow mode, past the 3 s look-ahead): 0.973 m after a stall (1.038 m without
    one, measured at 1 m/s), where the one-tick filter let the pair come within 0.28 m."""
    stalled, held = _stalls("px4", 1.0, OFFBOARD_LOSS)
    assert stalled >= 0.95 and held >= D_MIN - 0.01, (stalled, held)
    assert _stalls("px4", 1.0, 0.0)[0] < 0.5


def test_the_realistic_response_covers_the_hold_in_its_look_ahead() -> None:
    """The look-ahead is the hold plus the response's lag (then the vehicle's own hold brakes it)."""
    fast = dataclasses.replace(_LAG, acc_max=float("inf"))
    models = [(fast, fast, fast, REALISTIC[3])]
    assert SwarmResponse(models, TS, 15, free=[3, 4, 5]).lookahead == 3  # ceil(0.35 / 0.2) + 1
    assert SwarmResponse(models, TS, 15, free=[3, 4, 5], hold=1.0).lookahead == 8  # ceil(1.35 / 0.2) + 1


# ------------------------------------------------------------------ a real commander, stopped
CROSSING = ROOT / "tests" / "data" / "missions" / "crossing4.yaml"
STALL = 0.8  # s the commander is stopped: under COM_OF_LOSS_T, so PX4 flies its last setpoint


def _pairs(p: np.ndarray) -> np.ndarray:
    a, b = np.triu_indices(len(p), 1)
    return np.linalg.norm(p[a] - p[b], axis=1)


@pytest.mark.flight
async def test_a_stopped_commander_keeps_the_crossing_swarm_apart(tmp_path) -> None:
    """`swarm fly` in its own process flies four vehicles through one another's paths; whenever a
    pair is within 4 m and closing at over 0.5 m/s the process is stopped (SIGSTOP) for 0.8 s, as
    when the machine does not schedule it, and PX4 flies the last setpoints meanwhile. No pair
    comes within d_min on the true positions (1.57-1.69 m measured; the filter counting one tick
    let a pair closing at 6-7.5 m/s come within 0.18-0.38 m, counting the hold without the tick
    0.85 m once), and the mission completes."""
    from sim_stub import Stub, StubConfig

    mission = load_mission(CROSSING)
    d_min = mission.limits.d_min
    base = free_port_block(mission.n)
    spawn = [tuple(map(float, p)) for p in mission.initial_positions(None)]
    cfg = StubConfig(vehicles=mission.n, base_port=base, home=DEFAULT_HOME, spawn=spawn, profile="ideal")
    urls = [a for i in range(mission.n) for a in ("--connect", f"udpin://127.0.0.1:{base + i}")]
    stalls, closest = [], np.inf
    async with Stub(cfg) as stub:
        proc = await asyncio.create_subprocess_exec(
            *cli("fly", str(CROSSING), *urls, "--log-dir", str(tmp_path / "logs"), "--no-console",
                 "--no-report"),
            cwd=ROOT, stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL)
        try:
            last, t_last = None, time.monotonic()
            while proc.returncode is None:
                await asyncio.sleep(0.02)
                p, now = dq.translation(stub.truth_poses()).copy(), time.monotonic()
                d = _pairs(p)
                flying = all(v.mode == "OFFBOARD" for v in stub.vehicles)
                if flying:
                    closest = min(closest, float(d.min()))
                if flying and last is not None and (not stalls or now - stalls[-1][0] > 1.5):
                    closing = (last - d) / max(now - t_last, 1e-3)
                    k = int(np.argmax(np.where(d < 4.0, closing, -np.inf)))
                    if d[k] < 4.0 and closing[k] > 0.5:
                        os.kill(proc.pid, signal.SIGSTOP)
                        stalls.append((now, float(d[k]), float(closing[k])))
                        t_stop = time.monotonic()
                        while time.monotonic() - t_stop < STALL:  # (the stub flies on meanwhile)
                            await asyncio.sleep(0.02)
                            closest = min(closest, float(_pairs(dq.translation(stub.truth_poses())).min()))
                        os.kill(proc.pid, signal.SIGCONT)
                last, t_last = d, now
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(proc.wait(), 0.001)
            code = await proc.wait()
        finally:
            if proc.returncode is None:
                os.kill(proc.pid, signal.SIGCONT)
                proc.kill()
                await proc.wait()
    print(f"{len(stalls)} stalls (distance m, closing m/s): "
          + ", ".join(f"{d:.2f} at {c:.1f}" for _, d, c in stalls) + f"; closest {closest:.3f} m")
    assert closest >= d_min - 0.02, f"a pair came within {closest:.3f} m (d_min {d_min:g})"
    assert len(stalls) >= 2, "the crossing never had a pair closing fast to stall on"
    assert code == 0, f"swarm fly exited {code}"
