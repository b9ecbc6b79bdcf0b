"""Mission schema: the paper's scenarios load, malformed files give one clear MissionError,
references are consistent (u_ref is the finite difference of x_ref; the circle's diameter and
angular rate are the mission's)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from commander import dq
from commander.mission import MISSIONS_DIR, MissionError, load_mission, parse_mission

BAD = Path(__file__).parent / "data" / "missions_bad"

# file -> (field named in the message, fragment of the problem)
EXPECTED = {
    "invalid_yaml.yaml": ("<yaml>", "line 3"),
    "empty.yaml": ("<top>", "empty"),
    "not_a_mapping.yaml": ("<top>", "must be a mapping"),
    "duplicate_key.yaml": ("<yaml>", "duplicate key 'name'"),
    "unknown_key.yaml": ("colour", "unknown key"),
    "unknown_nested_key.yaml": ("trajectory.speed", "unknown key"),
    "wrong_type_vehicles.yaml": ("vehicles", "must be a list"),
    "wrong_type_horizon.yaml": ("controller.horizon", "must be an integer"),
    "shape_size.yaml": ("formation.slots", "2 slots but the mission has 3 vehicles"),
    "missing_vehicle.yaml": ("graph.edges", "unknown vehicle id 7"),
    "duplicate_vehicle.yaml": ("vehicles[2].id", "duplicate vehicle id 2"),
    "missing_trajectory.yaml": ("trajectory", "missing required field"),
    "dmin_ge_dmax.yaml": ("limits.d_min", "must be < limits.d_max"),
    "vmax_nonpositive.yaml": ("limits.v_max", "> 0"),
    "geofence_min_ge_max.yaml": ("limits.geofence", "min must be < max"),
    "desired_outside_geofence.yaml": ("formation", "outside limits.geofence"),
    "initial_outside_geofence.yaml": ("vehicles[2].initial", "outside limits.geofence"),
    "disconnected_graph.yaml": ("graph", "disconnected"),
    "self_loop.yaml": ("graph.edges", "self-loop"),
    "unknown_leader.yaml": ("graph.leader", "unknown vehicle id 9"),
    "phase_without_duration.yaml": ("flight.phases[0]", "needs a duration"),
    "bad_failsafe_action.yaml": ("failsafe.geofence", "must be one of hold, land, rtl"),
    "route_waypoint_without_coordinates.yaml": ("trajectory.waypoints[1]", "has no coordinates"),
    "route_speed_above_vmax.yaml": ("trajectory.waypoints[1].speed", "6.00 m/s along y, above limits.v_max"),
}


def test_every_bad_fixture_is_listed():
    assert sorted(p.name for p in BAD.glob("*.yaml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bad_mission_gives_clear_error(name):
    field, problem = EXPECTED[name]
    path = BAD / name
    with pytest.raises(MissionError) as info:  # any other exception type fails the test
        load_mission(path)
    msg = str(info.value)
    assert type(info.value) is MissionError
    assert msg.startswith(f"{path}: {field}: "), msg
    assert problem in msg
    assert "\n" not in msg


def test_missing_file():
    with pytest.raises(MissionError, match="nope.yaml: file not found"):
        load_mission(BAD / "nope.yaml")


def test_parse_never_leaks_other_exceptions():
    for data in (42, "text", [], {"name": 1}, {"name": "x", "vehicles": [{"id": True}]},
                 {"name": "x", "vehicles": [1], "formation": {"type": "static", "slots": "a"},
                  "trajectory": {"type": "hover"}}):
        with pytest.raises(MissionError):
            parse_mission(data, "inline.yaml")


def test_cli_prints_one_line_and_exits_nonzero():
    proc = subprocess.run(
        [sys.executable, "-m", "commander.cli", "replicate", "--scenario", str(BAD / "shape_size.yaml")],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [li for li in proc.stderr.splitlines() if li.strip()]
    assert len(lines) == 1 and "formation.slots" in lines[0] and "shape_size.yaml" in lines[0]


@pytest.mark.parametrize("name", ["hexagon", "square_chain", "dynamic_circle"])
def test_paper_scenarios_load(name):
    m = load_mission(MISSIONS_DIR / f"{name}.yaml")
    assert m.ids == (1, 2, 3, 4, 5, 6)
    assert m.mpc.horizon == 15 and m.mpc.ts == 0.2 and m.mpc.q == 2.0 and m.mpc.r == 0.1
    assert m.mpc.d_max == 50.0
    x0 = m.initial_poses()
    assert x0.shape == (6, 8)
    np.testing.assert_allclose(dq.norm(x0)[:, 0], 1.0)
    np.testing.assert_array_equal(x0, m.initial_poses())  # deterministic for the mission seed
    x_ref, u_ref = m.reference(7.3)
    assert x_ref.shape == (6, 16, 8) and u_ref.shape == (6, 15, 6)
    assert m.flight.phases and m.flight.end == "land"


def test_hexagon_is_eq30_and_starts_on_ground():
    m = load_mission("hexagon")
    x_ref, u_ref = m.reference(0.0)
    eq30 = np.array([[-2, 0, 10], [-1, 1.732, 10], [1, 1.732, 10], [2, 0, 10], [1, -1.732, 10],
                     [-1, -1.732, 10]])
    np.testing.assert_allclose(dq.translation(x_ref[:, 0]), eq30)
    np.testing.assert_allclose(x_ref[:, :, :4], np.broadcast_to([1, 0, 0, 0], (6, 16, 4)))
    assert np.all(u_ref == 0)
    np.testing.assert_array_equal(m.graph.laplacian.diagonal(), 3)
    p0 = dq.translation(m.initial_poses())
    assert np.all(p0[:, 2] == 0)
    d = np.linalg.norm(p0[:, None] - p0[None], axis=-1) + 10 * np.eye(6)
    assert d.min() >= 1.5


@pytest.mark.parametrize("name,t", [("square_chain", 0.0), ("square_chain", 31.0), ("square_chain", 103.5),
                                    ("dynamic_circle", 0.0), ("dynamic_circle", 57.1)])
def test_u_ref_is_derivative_of_x_ref(name, t):
    m = load_mission(name)
    ts = 0.2
    x_ref, u_ref = m.reference(t, 15, ts)
    p = dq.translation(x_ref)  # (n, H+1, 3)
    # Secant feed-forward: exactly the forward difference of the reference positions ...
    np.testing.assert_allclose(u_ref[..., 3:], np.diff(p, axis=1) / ts, atol=1e-12)
    assert np.all(u_ref[..., :3] == 0)  # constant heading
    # ... which is the time derivative at the mid-step (checked against a fine central difference)
    mid = t + ts * (np.arange(15) + 0.5)
    h = 1e-5
    fd = (m.reference_model.positions(mid + h) - m.reference_model.positions(mid - h)) / (2 * h)
    # (within ts * jump of acceleration / 8: the blended square has acceleration steps of 0.2 m/s^2)
    np.testing.assert_allclose(u_ref[..., 3:], fd.transpose(1, 0, 2), atol=6e-3)
    # and applying it with the exact kinematics reproduces the reference samples
    x = x_ref[:, 0]
    for k in range(15):
        x = dq.step(x, u_ref[:, k], ts, exact=True)
        np.testing.assert_allclose(dq.translation(x), p[:, k + 1], atol=1e-9)


def test_square_velocity_is_continuous_and_period_100s():
    m = load_mission("square_chain")
    traj = m.reference_model.trajectory
    t = np.linspace(0, 120, 240001)
    v = traj.velocity(t)
    assert np.max(np.abs(np.diff(v, axis=0))) < 1e-3  # no velocity step anywhere
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() == pytest.approx(0.8, abs=1e-9)  # 80 m of square in 100 s
    assert np.all(v[t < traj.start_time] == 0)
    np.testing.assert_allclose(traj.position(np.array([200.0])), [[0, 0, 10]], atol=1e-9)  # back home


def test_dynamic_circle_diameter_rate_and_climb():
    m = load_mission("dynamic_circle")
    ref = m.reference_model
    f = ref.formation
    t = np.linspace(0, 80, 401)
    p = ref.positions(t)  # (T, 6, 3)
    centre = ref.trajectory.position(t)
    np.testing.assert_allclose(centre[:, 2], 5.0 + t)  # v_z = 1 m/s from 5 m
    np.testing.assert_allclose(p[..., 2], np.repeat(centre[:, None, 2], 6, axis=1))  # level with q0
    rad = np.linalg.norm(p[..., :2] - centre[:, None, :2], axis=-1)
    np.testing.assert_allclose(2 * rad, (6 + 2 * np.sin(2 * np.pi * t / 40))[:, None] * np.ones(6))
    ang = np.unwrap(np.arctan2(p[..., 1], p[..., 0]), axis=0)
    np.testing.assert_allclose(np.diff(ang, axis=0) / np.diff(t)[:, None], 0.25, atol=1e-9)
    np.testing.assert_allclose(ang[0] % (2 * np.pi), (-2 * np.pi * np.arange(6) / 6) % (2 * np.pi),
                               atol=1e-12)
    assert f.diameter(np.array(10.0)) == pytest.approx(8.0)
    np.testing.assert_allclose(m.desired_poses(3.0)[:, :4], np.tile([1, 0, 0, 0], (6, 1)))
