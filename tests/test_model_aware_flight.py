"""Model-aware, offset-free flight: the px4 stub in a steady wind, over UDP MAVLink.

The mission names the vehicles' identified response (the px4 profile's own fit) and runs the
disturbance estimator; the same flight with the paper's kinematics is the baseline beside it.
"""

from __future__ import annotations

import dataclasses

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


async def test_response_and_estimator_remove_the_wind_offset(tmp_path):
    windy = dataclasses.replace(PROFILES["px4"], wind=(0.3, -0.2, 0.0), pos_noise=0.0, vel_noise=0.0)
    steady = {}
    for name, response in (("kinematic", None), ("model-aware", {
            "velocity": "odometry", "xy": _axis(PX4_XY), "z": _axis(PX4_Z), "yaw": _axis(PX4_YAW)})):
        mission = quick(flight={"phases": [{"name": "form", "duration": 25.0}]},
                        # (PX4's vertical estimate drifts 0.4-0.6 m on the ground: a fence floor needs room)
                        limits={"geofence": {"min": [-20.0, -20.0, -2.0], "max": [20.0, 20.0, 15.0]}},
                        replace={"vehicle_response": response} if response else None)
        runners = []
        summary, _, _ = await fly_stub(mission, tmp_path / name, profile=windy, hook=runners.append)
        assert summary.state == "done" and summary.reason == "mission complete", summary.reason
        flight = read_flight_log(summary.flight_log)
        last = [k for k, t in enumerate(flight.ticks) if t["t"] > flight.ticks[-1]["t"] - 5.0]
        # horizontal: the wind's plane; vertically the truth is off by the estimate's own drift
        err = [np.linalg.norm((dq.translation(flight.truth[k]) - dq.translation(flight.desired[k]))[:, :2],
                              axis=-1) for k in last]
        steady[name] = float(np.sqrt(np.mean(np.square(err))))
        if response:
            d = np.array(flight.ticks[-1]["disturbance"])
            assert d.shape == (4, 4)
            # the dashboard's rows carry it (the wind, 0.3 m/s east and -0.2 north, seen as a bias)
            shown = np.array([v["disturbance"] for v in runners[0].status()["vehicles"]])
            assert shown.shape == (4, 4) and np.allclose(shown, d)
        else:
            assert all(v["disturbance"] is None for v in runners[0].status()["vehicles"])
    print("horizontal steady RMS over the last 5 s, m:", steady)
    assert steady["model-aware"] < 0.02
    assert steady["model-aware"] < 0.5 * steady["kinematic"]
