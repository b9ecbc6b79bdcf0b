"""Per-leg yaw modes of a route: each leg's heading, continuous heading and yaw rate across legs
within yaw_rate_max, lat/lon and ENU alike, the plan export, and every malformed leg one error."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from test_route import GEO, ORIGIN, mission_data, to_enu

from commander.check import route_report
from commander.mission import MISSIONS_DIR, MissionError, load_mission, parse_mission
from commander.plan_convert import mission_plan
from commander.route import Route

POINT_GEO = {"lat": 47.3974, "lon": 8.5458, "rel_alt": 0.0}  # about 38 m south, 15 m east


def legs_data(point: object = None) -> dict:
    """route.yaml's route (north, east with a loiter, south; the route's yaw: track) with leg 1 at
    a fixed heading and leg 3 facing a point."""
    data = mission_data()
    wps = data["trajectory"]["waypoints"]
    wps[1]["yaw"] = {"mode": "fixed", "yaw": 1.0}
    wps[3]["yaw"] = {"mode": "towards", "point": copy.deepcopy(POINT_GEO) if point is None else point}
    return data


def _yaw_rate(m, dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    r = m.reference_model.trajectory
    t = np.arange(0.0, r.duration + 2.0, dt)
    y = np.unwrap(m.reference_model.yaws(t), axis=0)
    return t[1:], np.diff(y, axis=0) / dt


def test_each_leg_flies_its_own_yaw_mode():
    m = parse_mission(legs_data(), "legs.yaml")
    r = m.reference_model.trajectory
    assert isinstance(r, Route) and [leg.mode for leg in r.leg_yaws] == ["fixed", "track", "towards"]
    ends = r.start_time + r.arrivals[1:] - 0.01  # the end of each leg
    y = m.reference_model.yaws(ends)
    np.testing.assert_allclose(y[0], 1.0, atol=1e-9)  # leg 1: fixed
    np.testing.assert_allclose(np.mod(y[1], 2 * np.pi), 0.0, atol=1e-4)  # leg 2: along its track (east)
    p = m.reference_model.positions(ends[2:])
    d = np.asarray(r.leg_yaws[2].point) - p[0]
    np.testing.assert_allclose(y[2], np.arctan2(d[..., 1], d[..., 0]), atol=1e-9)  # leg 3: the point
    before = m.reference_model.yaws(np.array([0.0]))
    np.testing.assert_allclose(before, 1.0)  # at rest before the route: the first leg's heading


def test_heading_and_yaw_rate_are_continuous_across_legs_within_yaw_rate_max():
    m = parse_mission(legs_data(), "legs.yaml")
    r = m.reference_model.trajectory
    assert r.yaw_window == r.blend  # (a 1 rad turn fits the position blend's 3.6 s at 1 rad/s)
    _, rate = _yaw_rate(m)
    assert np.abs(rate).max() <= m.limits.yaw_rate_max + 1e-3, np.abs(rate).max()
    jump = np.abs(np.diff(rate, axis=0)).max()
    assert jump < 5e-3, jump  # continuous yaw rate: no step at a window's ends (a linear blend steps)
    line, problems = route_report(m)
    assert problems == [] and line is not None and "peak yaw rate 0.87 rad/s" in line, (line, problems)


def test_a_large_turn_between_legs_widens_the_yaw_window_to_keep_yaw_rate_max():
    data = legs_data()
    data["trajectory"]["waypoints"][1]["yaw"]["yaw"] = 3.0  # then east along the track: a 3 rad turn
    m = parse_mission(data, "turn.yaml")
    r = m.reference_model.trajectory
    assert r.yaw_window == pytest.approx(15 / 8 * 3.0 / m.limits.yaw_rate_max) and r.yaw_window > r.blend
    _, rate = _yaw_rate(m)
    assert np.abs(rate).max() <= m.limits.yaw_rate_max + 1e-3


def test_route_level_modes_are_unchanged_without_leg_modes():
    for path in sorted(MISSIONS_DIR.glob("*.yaml")):
        for r in [load_mission(path).reference_model.trajectory]:
            assert not isinstance(r, Route) or r.leg_yaws is None


def test_leg_modes_in_lat_lon_equal_the_same_in_enu():
    geo = parse_mission(legs_data(), "geo.yaml")
    enu = mission_data()
    enu["trajectory"]["waypoints"] = []
    for w in GEO:
        e = {"enu": to_enu(w)}
        e.update({k: w[k] for k in ("speed", "loiter") if k in w})
        enu["trajectory"]["waypoints"].append(e)
    enu["trajectory"]["waypoints"][1]["yaw"] = {"mode": "fixed", "yaw": 1.0}
    enu["trajectory"]["waypoints"][3]["yaw"] = {"mode": "towards", "point": to_enu(POINT_GEO)}
    local = parse_mission(enu, "enu.yaml")
    t = np.arange(-1.0, geo.reference_model.trajectory.duration + 2.0, 0.05)
    a, b = geo.reference_model.yaws(t), local.reference_model.yaws(t)
    assert np.abs(a - b).max() < 1e-6
    assert ORIGIN == tuple(geo.origin)


def test_a_towards_leg_past_its_point_is_reported_above_yaw_rate_max():
    m = parse_mission(legs_data(point={"enu": [20.0, 10.0, 6.0]}), "near.yaml")  # on leg 3's path
    _, problems = route_report(m)
    assert any("yaw rate reaches" in p for p in problems), problems


def test_plan_export_carries_a_fixed_leg_heading():
    plan = mission_plan(parse_mission(legs_data(), "legs.yaml"))
    wps = [i for i in plan["mission"]["items"] if i["command"] == 16]
    assert wps[0]["params"][3] == pytest.approx((90.0 - np.degrees(1.0)) % 360.0)
    assert wps[1]["params"][3] is None and wps[2]["params"][3] is None


W = "trajectory.waypoints"
BAD = {
    "yaw on the first": (0, {"mode": "fixed"}, f"{W}[0].yaw", "no leg flown to it"),
    "unknown mode": (2, {"mode": "spin"}, f"{W}[2].yaw.mode", "must be one of fixed, track, towards"),
    "towards without point": (2, {"mode": "towards"}, f"{W}[2].yaw.point", "missing"),
    "fixed with point": (2, {"mode": "fixed", "point": [0, 0, 0]}, f"{W}[2].yaw.point",
                         "only with mode: towards"),
    "track with yaw": (2, {"mode": "track", "yaw": 1.0}, f"{W}[2].yaw.yaw", "only with mode: fixed"),
    "not a mapping": (2, "north", f"{W}[2].yaw", "must be a mapping"),
    "no mode": (2, {"yaw": 1.0}, f"{W}[2].yaw.mode", "missing"),
    "point with a speed": (2, {"mode": "towards", "point": {"enu": [1, 1, 0], "speed": 2}},
                           f"{W}[2].yaw.point.speed", "only for waypoints"),
    "point lat without origin frame": (2, {"mode": "towards", "point": {"lat": 47.3979, "rel_alt": 0}},
                                       f"{W}[2].yaw.point.lon", "missing"),
    "yaw not a number": (2, {"mode": "fixed", "yaw": "east"}, f"{W}[2].yaw.yaw", "must be a number"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_leg_yaw_gives_one_clear_error(case):
    k, yaw, field, problem = BAD[case]
    data = mission_data()
    data["trajectory"]["waypoints"][k]["yaw"] = yaw
    with pytest.raises(MissionError) as info:
        parse_mission(data, "route.yaml")
    msg = str(info.value)
    assert msg.startswith(f"route.yaml: {field}: "), msg
    assert problem in msg and "\n" not in msg, msg
