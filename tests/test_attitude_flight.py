"""Flights in the attitude output mode over real UDP against the stub's thrust profile: OFFBOARD is
entered behind a velocity hold and handed over to attitude setpoints, and every fallback (a hung
solver's missed deadlines, the end of the mission) goes back through PX4's velocity loop, never a
stale attitude."""

from __future__ import annotations

import asyncio
import math
import os
import re
import signal
import time

import numpy as np
import pytest
from flightutil import fly_stub, quick, until

from commander import dq
from commander.flightlog import read_flight_log
from commander.runner import State

pytestmark = pytest.mark.flight


async def test_offboard_in_attitude_mode_starts_and_falls_back_through_velocity_holds(tmp_path):
    mission = quick(link={"setpoints": "attitude"}, flight={"phases": [{"name": "form", "duration": 16.0}]})
    trace: list[tuple[float, str, dict[int, tuple[str, str | None]]]] = []
    seen: dict = {}

    async def sample(stub, runner) -> None:
        loop = asyncio.get_running_loop()
        while runner.state.value not in ("done", "aborted"):
            kinds = {v.sysid: (v.mode, v.sp_kind) for v in stub.vehicles}
            trace.append((loop.time(), runner.state.value, kinds))
            await asyncio.sleep(0.02)

    async def script(stub, runner) -> None:
        task = asyncio.create_task(sample(stub, runner))
        await until(lambda: runner.state == State.MISSION and runner.ticks >= 30, 90, "mission ticks")
        pid = runner.control.worker_pid
        seen["stopped"] = asyncio.get_running_loop().time()
        os.kill(pid, signal.SIGSTOP)  # a hung solver: its ticks miss their deadline -> holds
        try:
            await asyncio.sleep(0.6)
            seen["during"] = {v.sysid: (v.mode, v.sp_kind) for v in stub.vehicles}
        finally:
            try:  # (the runner may have replaced it already: a hung solver is killed)
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        await until(lambda: runner.control.worker_pid != pid, 30, "a new solver process")
        seen["peak_tilt"] = stub.physics.dyn.peak_tilt.copy()
        await task

    summary, watch, stub = await fly_stub(mission, tmp_path, script, profile="thrust")
    assert summary.state == "done", summary.reason
    first_offboard = next(s for _, _, s in trace if any(m == "OFFBOARD" for m, _ in s.values()))
    assert all(k == "vel" for m, k in first_offboard.values() if m == "OFFBOARD"), first_offboard
    # handed over: attitude setpoints while the mission ran on time
    flying = [s for t, st, s in trace if st == "mission" and t < seen["stopped"]]
    assert sum(all(k == "att" for _, k in s.values()) for s in flying) > 0.8 * len(flying)
    # the hung solver's holds are velocity holds, still in OFFBOARD
    assert all(m == "OFFBOARD" and k == "vel" for m, k in seen["during"].values()), seen["during"]
    # the end: each vehicle was on a velocity hold (for 0.3 s) when it left OFFBOARD for the landing
    for sysid in range(1, mission.n + 1):
        kinds = [s[sysid] for _, _, s in trace]
        k = next(i for i, (m, _) in enumerate(kinds) if m == "LAND")
        assert kinds[k - 10:k] == [("OFFBOARD", "vel")] * 10, (sysid, kinds[k - 12:k + 1])
    assert math.degrees(float(np.max(seen["peak_tilt"]))) <= 45.0 + 0.5
    flight = read_flight_log(summary.flight_log)
    hover = [e["detail"] for e in flight.events if e["event"] == "hover_thrust"]
    # the stub hovers at 0.5: each vehicle's estimate within 1 % of the thrust range
    last = hover[-1] if hover else ""
    found = {int(k): float(v) for k, v in re.findall(r"(\d+): (\d\.\d+) \(MPC_THR_HOVER", last)}
    assert sorted(found) == [1, 2, 3, 4] and all(abs(v - 0.5) <= 0.01 for v in found.values()), hover
    err = np.linalg.norm(dq.translation(flight.truth) - dq.translation(flight.desired), axis=-1).max(axis=1)
    back = next(k for k, t in enumerate(flight.ticks) if t["ok"] and k > 0 and not flight.ticks[k - 1]["ok"])
    final = err[-1]
    assert final < 0.5 and final < 0.5 * err[back], (final, err[back])  # on toward the slots, new solver
    print(f"attitude flight: largest error {err[back]:.2f} m back on a solver, {final:.2f} m at the end, "
          "peak tilt "
          f"{math.degrees(float(np.max(seen['peak_tilt']))):.1f} deg, largest loop stall "
          f"{watch.max_lag * 1e3:.0f} ms")


async def test_solver_stalls_in_the_hover_hand_over_to_a_velocity_loop_without_a_kick(tmp_path):
    """A solver stopped for 0.6 s twice in the hover (its ticks miss the deadline: PX4's velocity
    hold flies, then attitude setpoints again): the formation stays within 0.1 m of its slots in
    the 2 s after each stall (the stub's velocity loop kept the integrator it wound up beside the
    attitude setpoints of the climb, and its holds dropped the vehicles: 0.3-0.5 m)."""
    mission = quick(link={"setpoints": "attitude"}, flight={"phases": [{"name": "form", "duration": 15.5}]})
    stalls: list[tuple[float, float]] = []  # mission time

    async def script(stub, runner) -> None:
        await until(lambda: runner.state == State.MISSION and runner.dispatch.mission_t0 is not None, 90,
                    "the mission")
        t0 = runner.dispatch.mission_t0
        for at in (10.0, 12.5):
            await until(lambda at=at: time.monotonic() - t0 >= at, 30, "the hover")
            pid = runner.control.worker_pid
            start = time.monotonic() - t0
            os.kill(pid, signal.SIGSTOP)
            try:
                await asyncio.sleep(0.6)
            finally:
                os.kill(pid, signal.SIGCONT)
            stalls.append((start, time.monotonic() - t0))

    summary, watch, stub = await fly_stub(mission, tmp_path, script, profile="thrust")
    assert summary.state == "done", summary.reason
    flight = read_flight_log(summary.flight_log)
    err = np.linalg.norm(dq.translation(flight.truth) - dq.translation(flight.desired), axis=-1).max(axis=1)
    missed = np.array([bool(t["deadline_miss"]) for t in flight.ticks])
    report = []
    for s0, s1 in stalls:
        near = (flight.t >= s0) & (flight.t <= s1 + 2.0)
        before = (flight.t >= s0 - 2.0) & (flight.t < s0)
        report.append((float(err[before].max()), float(err[near].max()), int(missed[near].sum())))
    print("solver stalls in the hover (error before, after m; misses): " + ", ".join(
        f"{b:.3f}, {a:.3f}; {m}" for b, a, m in report) + f"; closest pair {watch.min_separation():.2f} m, "
          f"peak tilt {math.degrees(float(np.max(stub.physics.dyn.peak_tilt))):.1f} deg")
    assert len(report) == 2 and all(m >= 1 for _, _, m in report), report  # the stalls did miss
    assert all(a < 0.1 for _, a, _ in report), report
    assert watch.min_separation() >= mission.limits.d_min
    assert math.degrees(float(np.max(stub.physics.dyn.peak_tilt))) <= 45.0 + 0.5
