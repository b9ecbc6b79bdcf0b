"""The attitude mode's hover on noisy telemetry: the estimator's velocity is each period's mean
(commander/period_velocity.py), the hover thrust refinement is handed to the estimator's vertical
disturbance (commander/output.py, HoverHandover) and takes the climb's drag (links/attitude.py)."""

from __future__ import annotations

import numpy as np
import pytest
from closed_loop import fly
from test_stub_thrust import Lockstep, velocity

from commander.estimation import SwarmEstimator
from commander.mission import parse_mission
from commander.output import HoverHandover
from commander.period_velocity import PeriodVelocity
from links.attitude import G, HoverThrust

HOVER = {
    "name": "hover", "vehicles": [1], "graph": {"edges": [], "leader": "all"},
    "formation": {"type": "static", "slots": [[0.0, 0.0, 0.0]]},
    "trajectory": {"type": "hover", "point": [0.0, 0.0, 10.0]},
    "controller": {"horizon": 15, "ts": 0.2, "q": 2.0, "r": 0.1, "input_cost": "deviation"},
    "limits": {"v_max": [5.0, 5.0, 3.0], "d_min": None, "z_min": 0.0},
}


def hover_rms(setpoints: str, seed: int, seconds: float = 40.0) -> np.ndarray:
    """True position RMS (m) per axis after 10 s of a hover at (0, 0, 10) on noisy telemetry."""
    ls = Lockstep()
    ls.fly_offboard(velocity(0.0, 0.0, 0.0))
    ls.ph.place(0, np.array([0.0, 0.0, 10.0]), 0.0)
    ls.sp = None
    m = parse_mission({**HOVER, "link": {"setpoints": setpoints}}, "test")
    rows = fly(m, ls, seconds, noise=True, seed=seed)[1]
    e = np.array([r["p"] - [0.0, 0.0, 10.0] for r in rows if r["t"] >= 10.0])
    return np.sqrt(np.mean(e**2, axis=0))


def test_the_attitude_hover_on_noisy_telemetry_holds_better_than_the_velocity_loop() -> None:
    """Both loops hear the same noisy estimate (1 cm, 2 cm/s): the commander's attitude mode through
    the telemetry, the stub's PX4-like velocity loop because PX4 flies on the estimate it streams.
    With one velocity sample a period in the estimator and the hover thrust's window noise in the
    thrust, the attitude hover was 8.7 / 8.4 / 9.1 mm RMS per axis; the velocity mode's loop,
    closed on the true velocity then, 2.3 / 2.2 / 2.0 mm."""
    att = hover_rms("attitude", seed=0)
    vel = hover_rms("velocity", seed=0)
    print(f"noisy hover, true RMS per axis: attitude {np.round(att * 1e3, 2)} mm, "
          f"velocity {np.round(vel * 1e3, 2)} mm")
    assert np.linalg.norm(att) < 0.006, att
    assert np.linalg.norm(att) < np.linalg.norm(vel), (att, vel)


def test_the_period_velocity_is_the_mean_at_the_middle_of_the_period() -> None:
    pv = PeriodVelocity(2, 0.2)
    a, v0 = np.array([0.5, -1.0, 0.2]), np.array([1.0, 0.0, -0.5])

    def pos(t: float) -> np.ndarray:
        return v0 * t + 0.5 * a * t * t

    sampled = np.array([[9.0, 9.0, 9.0], [8.0, 8.0, 8.0]])
    y, age = pv.measure(1.0, np.array([pos(0.97), [0.0, 0.0, 0.0]]), sampled, np.array([0.03, 0.0]))
    assert np.array_equal(y, sampled) and np.allclose(age, [0.03, 0.0])  # no previous position yet
    p2 = np.array([pos(1.18), [5.0, 0.0, 0.0]])  # vehicle 2 jumped 5 m: a reset, not a velocity
    y, age = pv.measure(1.2, p2, np.array([v0 + a * 1.18, [0.0, 0.0, 0.0]]), np.array([0.02, 0.0]))
    assert y[0] == pytest.approx(v0 + a * 1.075)  # the velocity at the middle of 0.97 .. 1.18
    assert age[0] == pytest.approx(0.02 + 0.105)  # ... which is that long before 1.2
    assert np.array_equal(y[1], [0.0, 0.0, 0.0]) and age[1] == 0.0
    y, _ = pv.measure(1.4, np.array([[np.nan] * 3, [5.0, 0.0, 0.0]]), np.zeros((2, 3)), np.zeros(2))
    assert np.array_equal(y[0], [0.0, 0.0, 0.0])  # no position: the sampled velocity


def climb(hover: HoverThrust, v_up: float, true_hover: float, drag: float, seconds: float = 30.0) -> None:
    """A steady climb at v_up on the thrust that holds it (thrust linear in acceleration)."""
    thrust_z = true_hover * (G + drag * v_up) / G
    for k in range(int(seconds / 0.2)):
        hover.observe(k * 0.2, v_up)
        hover.flown(thrust_z, 0.2, saturated=False)


def test_the_hover_thrust_estimate_takes_the_drag_out_of_a_climb() -> None:
    """A climb at 0.8 m/s against 0.3 /s of drag needs 2.4 % more thrust than the hover: read as
    hover thrust it was 0.512 for 0.5."""
    h = HoverThrust(0.5, drag=0.3)
    climb(h, 0.8, 0.5, 0.3)
    assert h.updates > 20 and h.value == pytest.approx(0.5, abs=5e-4)
    blind = HoverThrust(0.5)  # (a drag the estimate does not know of)
    climb(blind, 0.8, 0.5, 0.3)
    assert blind.value == pytest.approx(0.5 * (G + 0.24) / G, abs=5e-4)


def test_a_refined_hover_thrust_moves_the_vertical_disturbance_by_the_acceleration_it_changes() -> None:
    two = {"vehicles": [1, 2], "graph": {"edges": [[1, 2]], "leader": "all"},
           "formation": {"type": "static", "slots": [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]}}
    m = parse_mission({**HOVER, **two, "link": {"setpoints": "attitude"}}, "test")
    est = SwarmEstimator.for_mission(m)
    h1, h2 = HoverThrust(0.5), HoverThrust(0.5)
    ho = HoverHandover(2)
    ho.apply(est, [h1, h2])
    assert np.all(est.d == 0.0)  # the first values are the start, not a change
    h1.value = 0.55  # the vehicle needs more thrust than MPC_THR_HOVER: it was falling short
    ho.apply(est, [h1, None])
    assert est.d[0, 2] == pytest.approx(G * 0.05 / 0.55)  # what the new thrust adds, now expected
    assert est.d[0, :2].tolist() == [0.0, 0.0] and np.all(est.d[1] == 0.0)
