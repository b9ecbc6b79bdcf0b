"""Model-aware, offset-free flight: the px4 stub in a steady wind, then a wind step, over UDP MAVLink.

The mission names the vehicles' identified response (the px4 profile's own fit) and runs the
disturbance estimator; the same flight with the estimator off is the baseline beside it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from typing import Any

import numpy as np
import pytest
from flightutil import fly_stub, quick

from commander import dq
from commander.flightlog import read_flight_log
from sim_stub.config import PROFILES, PX4_XY, PX4_YAW, PX4_Z

pytestmark = pytest.mark.flight


def _axis(m) -> dict:
    out = {"order": 2 if m.slow_share > 0 else 1, "gain": m.gain, "tau": m.tau, "delay": m.delay}
    if m.slow_share > 0:
        out.update(slow_share=m.slow_share, tau_slow=m.tau_slow)
    return out


STEP_AT = 12.0  # s of mission time (the form phase's): the wind step, through the stub's wind fault
STEP = {"speed": 3.0, "direction": 270.0}  # a 3 m/s west wind (pushing east), from 0.36 m/s
SETTLED = 0.05  # m: back under this (every vehicle, horizontally) is settled


def _wind_step(at: dict) -> Any:
    """The flight's script: at STEP_AT of mission time every vehicle gets the wind step (the
    faults file's ``wind`` key, stub.inject), its mission time written to ``at``."""
    async def script(stub: Any, runner: Any) -> None:
        while runner.dispatch.mission_t0 is None or time.monotonic() - runner.dispatch.mission_t0 < STEP_AT:
            await asyncio.sleep(0.01)
        for sysid in range(1, stub.config.vehicles + 1):
            stub.inject(sysid, wind={"at": stub.sim_time(), **STEP})
        at["t"] = time.monotonic() - runner.dispatch.mission_t0
    return script


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(err))))


async def test_response_and_estimator_remove_the_wind_offset(tmp_path):
    """A steady wind, then a 3 m/s wind step mid-hold, both flights predicting the vehicles'
    response: with the disturbance estimator the offset goes back to ~1 cm within seconds;
    without it the step's offset stays."""
    windy = dataclasses.replace(PROFILES["px4"], wind=(0.3, -0.2, 0.0), pos_noise=0.0, vel_noise=0.0)
    response = {"velocity": "odometry", "xy": _axis(PX4_XY), "z": _axis(PX4_Z), "yaw": _axis(PX4_YAW)}
    steady, before, settle = {}, {}, {}
    for name, estimate in (("estimator off", False), ("estimator on", True)):
        mission = quick(flight={"phases": [{"name": "form", "duration": 25.0}]},
                        # (PX4's vertical estimate drifts 0.4-0.6 m on the ground: a fence floor needs room)
                        limits={"geofence": {"min": [-20.0, -20.0, -2.0], "max": [20.0, 20.0, 15.0]}},
                        replace={"vehicle_response": response, "estimator": {"enabled": estimate}})
        runners: list = []
        step: dict = {}
        summary, _, _ = await fly_stub(mission, tmp_path / name, _wind_step(step), profile=windy,
                                       hook=runners.append)
        assert summary.state == "done" and summary.reason == "mission complete", summary.reason
        flight = read_flight_log(summary.flight_log)
        t = np.array([tk["t"] for tk in flight.ticks])
        # horizontal: the wind's plane; vertically the truth is off by the estimate's own drift
        off = dq.translation(flight.truth) - dq.translation(flight.desired)  # (ticks, n, 3)
        err = np.linalg.norm(off[..., :2], axis=-1)
        assert STEP_AT <= step["t"] < STEP_AT + 0.2
        steady[name] = _rms(err[t > t[-1] - 5.0])
        before[name] = _rms(err[(t > step["t"] - 5.0) & (t < step["t"])])
        out = np.flatnonzero((t > step["t"]) & (err.max(axis=1) >= SETTLED))
        settle[name] = float(t[out[-1]] - step["t"]) if out.size else 0.0
        if estimate:
            d = np.array(flight.ticks[-1]["disturbance"])
            assert d.shape == (4, 4)
            # the dashboard's rows carry it (the wind, now 3 m/s from the west, seen as a bias)
            shown = np.array([v["disturbance"] for v in runners[0].status()["vehicles"]])
            assert shown.shape == (4, 4) and np.allclose(shown, d)
        else:
            assert all(v["disturbance"] is None for v in runners[0].status()["vehicles"])
    print("horizontal truth RMS, m: 5 s before the step", before, "last 5 s", steady,
          f"; s after the step until every vehicle stays under {SETTLED} m:", settle)
    assert steady["estimator on"] < 0.02
    assert steady["estimator on"] < 0.5 * steady["estimator off"]
    assert settle["estimator on"] <= 5.0
