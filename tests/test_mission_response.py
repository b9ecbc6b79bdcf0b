"""The mission's `vehicle_response` and `estimator` sections: what identify writes loads, axes resolve
per vehicle as documented, the estimator's defaults follow the response, malformed sections give one
``<file>: <field>: <problem>`` line."""

import math
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from commander import identify_cli
from commander.estimation import EstimatorSpec
from commander.identify import AxisModel
from commander.mission import MissionError, load_mission, parse_mission

ROOT = Path(__file__).resolve().parents[1]
BAD = Path(__file__).parent / "data" / "missions_bad" / "response"

BASE = {
    "name": "resp",
    "vehicles": [1, 2, 3],
    "graph": {"topology": "ring", "leader": "all"},
    "formation": {"type": "static", "slots": [[0, 0, 0], [2, 0, 0], [4, 0, 0]]},
    "trajectory": {"type": "hover", "point": [0, 0, 10]},
}

# file -> (field named in the message, fragment of the problem)
EXPECTED = {
    "response_wrong_type.yaml": ("vehicle_response", "must be a mapping"),
    "response_unknown_key.yaml": ("vehicle_response.z.gian", "unknown key"),
    "response_unknown_axis.yaml": ("vehicle_response.roll", "unknown key"),
    "response_axis_not_mapping.yaml": ("vehicle_response.z", "must be a mapping"),
    "response_bad_order.yaml": ("vehicle_response.xy.order", "must be 1 or 2, got 3"),
    "response_missing_gain.yaml": ("vehicle_response.x.gain", "missing required field"),
    "response_order1_slow.yaml": ("vehicle_response.yaw.tau_slow", "only for order: 2"),
    "response_order2_missing.yaml": ("vehicle_response.z.tau_slow", "missing required field"),
    "response_slow_share.yaml": ("vehicle_response.z.slow_share", "must be < 1"),
    "response_negative_tau.yaml": ("vehicle_response.xy.tau", "must be >= 0"),
    "response_zero_gain.yaml": ("vehicle_response.xy.gain", "must be > 0"),
    "response_delay_ms.yaml": ("vehicle_response.xy.delay", "seconds, not ms"),
    "response_velocity.yaml": ("vehicle_response.velocity", "must be one of position, odometry"),
    "response_empty.yaml": ("vehicle_response", "gives no axis"),
    "response_unknown_vehicle.yaml": ("vehicle_response.vehicles.9", "unknown vehicle id 9"),
    "response_vehicle_not_int.yaml": ("vehicle_response.vehicles.one", "MAVLink system id"),
    "response_vehicle_bad_axis.yaml": ("vehicle_response.vehicles.2.z.acc_max", "must be > 0"),
    "response_vehicles_not_mapping.yaml": ("vehicle_response.vehicles", "must be a mapping"),
    "estimator_unknown_key.yaml": ("estimator.sigma", "unknown key"),
    "estimator_bad_kind.yaml": ("estimator.kind", "must be one of velocity_bias, acceleration"),
    "estimator_bad_measurement.yaml": ("estimator.measurement", "must be one of sample, period_mean"),
    "estimator_nonpositive.yaml": ("estimator.measurement_std", "must be > 0"),
    "estimator_z_nonpositive.yaml": ("estimator.z_disturbance_std", "must be > 0"),
    "estimator_enabled_type.yaml": ("estimator.enabled", "must be true or false"),
    "estimator_acceleration_no_lag.yaml": ("estimator.kind", "vehicle 2's z has none"),
}


def mission(**sections):
    return parse_mission({**BASE, **sections}, "inline.yaml")


def test_every_bad_fixture_is_listed():
    assert sorted(p.name for p in BAD.glob("*.yaml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bad_section_gives_clear_error(name):
    field, problem = EXPECTED[name]
    path = BAD / name
    with pytest.raises(MissionError) as info:
        load_mission(path)
    msg = str(info.value)
    assert type(info.value) is MissionError
    assert msg.startswith(f"{path}: {field}: "), msg
    assert problem in msg
    assert "\n" not in msg


def test_no_section_is_todays_model():
    m = mission()
    assert m.response is None
    assert m.estimator == EstimatorSpec(enabled=False)
    assert load_mission("hexagon").response is None


def test_documented_example_loads_and_resolves():
    """The YAML block of docs/identify.md, as written there."""
    text = (ROOT / "docs" / "identify.md").read_text()
    block = re.search(r"## The `vehicle_response` mission section.*?```yaml\n(.*?)```", text, re.S).group(1)
    m = mission(**yaml.safe_load(block))
    r = m.response
    assert r.velocity == "position"
    assert r.axis(1, "x") == AxisModel(gain=0.95, tau=0.45, delay=0.15)
    assert r.axis(1, "z") == AxisModel(gain=1.02, tau=0.17, slow_share=0.17, tau_slow=5.8, delay=0.08)
    assert r.axis(3, "z") == AxisModel(gain=0.8, tau=0.26, delay=0.06)  # vehicle 3's own
    assert r.axis(3, "yaw") == r.axis(1, "yaw") == AxisModel(gain=0.96, tau=0.34, delay=0.12)
    assert m.estimator.enabled  # on by default with a response
    assert m.estimator.kind == "velocity_bias"


def test_axis_precedence_and_defaults():
    xy = {"order": 1, "gain": 0.9, "tau": 0.5, "delay": 0.1}
    x = {"order": 2, "gain": 1.0, "tau": 0.3, "delay": 0.12, "slow_share": 0.3, "tau_slow": 4.0,
         "acc_max": 3.0}
    v2 = {"order": 1, "gain": 0.7, "tau": 0.6, "delay": 0.2}
    m = mission(vehicle_response={"velocity": "odometry", "xy": xy, "x": x, "vehicles": {2: {"xy": v2}}})
    r = m.response
    assert r.velocity == "odometry"
    assert r.axis(1, "x") == AxisModel(1.0, 0.3, 0.3, 4.0, 0.12, 3.0)  # x over xy
    assert r.axis(1, "y") == AxisModel(gain=0.9, tau=0.5, delay=0.1)  # xy
    assert r.axis(2, "x") == r.axis(2, "y") == AxisModel(gain=0.7, tau=0.6, delay=0.2)  # vehicle over top
    assert r.axis(1, "z") == AxisModel() and r.axis(1, "yaw") == AxisModel()  # not given: the paper's
    assert r.axis(1, "x").order == 2 and math.isinf(r.axis(1, "y").acc_max)
    east, north, up, yaw = r.enu_axes(1)  # ENU east is NED y, north is NED x
    assert east == r.axis(1, "y") and north == r.axis(1, "x") and up == AxisModel() and yaw == AxisModel()
    with pytest.raises(ValueError, match="unknown axis"):
        r.axis(1, "xy")
    with pytest.raises(TypeError):
        r.axes["z"] = AxisModel()  # read-only


def test_estimator_settings():
    resp = {"z": {"order": 1, "gain": 0.9, "tau": 0.2, "delay": 0.05}}
    assert not mission(vehicle_response=resp, estimator={"enabled": False}).estimator.enabled
    on = mission(estimator={"enabled": True, "measurement_std": 0.03}).estimator  # the paper's model + d
    assert on.enabled and on.measurement_std == 0.03 and on.gate == EstimatorSpec().gate
    full = {"xy": {"order": 1, "gain": 0.9, "tau": 0.5, "delay": 0.1}, **resp,
            "yaw": {"order": 1, "gain": 0.96, "tau": 0.3, "delay": 0.1}}
    acc = mission(vehicle_response=full, estimator={"kind": "acceleration", "disturbance_max": 4,
                                                    "max_age": 0.1}).estimator
    assert acc.kind == "acceleration" and acc.disturbance_max == 4.0 and acc.max_age == 0.1
    # a lagless axis is fine for acceleration when the estimator is off
    assert not mission(vehicle_response=resp, estimator={"enabled": False, "kind": "acceleration"}
                       ).estimator.enabled


def test_estimator_measurement():
    """What the estimator measures: the mode's default unless the mission names it."""
    unset = mission(estimator={"enabled": True}).estimator
    assert unset.measurement is None and not unset.period_mean(False) and unset.period_mean(True)
    mean = mission(estimator={"enabled": True, "measurement": "period_mean"}).estimator
    assert mean.period_mean(False) and mean.period_mean(True)
    sample = mission(estimator={"enabled": True, "measurement": "sample"}).estimator
    assert not sample.period_mean(False) and not sample.period_mean(True)


def test_the_realistic_response_file_tracks_the_position():
    """The stub's realistic profile is flown with the period's raw samples, the position tracked, and
    the noise it has (docs/flying.md, "The realistic hexagon's error")."""
    m = load_mission(ROOT / "missions" / "square_chain.yaml",
                     ROOT / "missions" / "responses" / "stub-realistic.yaml")
    assert m.estimator.tracks_position and not m.estimator.period_mean(False)
    assert (m.estimator.measurement_std, m.estimator.velocity_std, m.estimator.d_std) == (0.03, 0.02, 0.15)
    yaw = m.estimator.for_yaw()
    assert (yaw.measurement_std, yaw.d_std) == (0.1, 0.1)
    up = m.estimator.for_z()  # at half of its own edge, as the horizontal columns (docs/flying.md)
    assert (up.measurement_std, up.d_std) == (0.03, 0.15)


def test_identify_yaml_round_trip():
    """What `swarm identify --yaml` writes for one and for several vehicles loads unchanged."""
    def result(axis, model, order):
        return identify_cli.AxisResult(axis, order, model, 0.05, 0.06, 91.0, 300, 150, (0.0, 1.0), (1.0, 2.0),
                                       [], [])

    m1 = AxisModel(gain=0.874, tau=0.688, delay=0.109)
    m2 = AxisModel(gain=0.971, tau=0.356, slow_share=0.332, tau_slow=3.9, delay=0.135)
    one = identify_cli.VehicleResult(SimpleNamespace(vehicle=1), {"x": result("x", m2, 2),
                                                                  "y": result("y", m1, 1)}, {})
    text = identify_cli.to_yaml([one], "odometry", "swarm identify flight.tlog")
    r = mission(**yaml.safe_load(text)).response
    assert r.velocity == "odometry" and r.axis(2, "x") == m2 and r.axis(2, "y") == m1
    two = identify_cli.VehicleResult(SimpleNamespace(vehicle=3), {"z": result("z", m1, 1)}, {})
    text = identify_cli.to_yaml([one, two], "position", "swarm identify flight.tlog")
    r = mission(**yaml.safe_load(text)).response
    assert r.axis(1, "x") == m2 and r.axis(3, "z") == m1 and r.axis(3, "x") == AxisModel()


def test_missions_doc_example_loads():
    """The example of docs/missions.md, as written there."""
    text = (ROOT / "docs" / "missions.md").read_text()
    block = re.search(r"## Example\n\n```yaml\n(.*?)```", text, re.S).group(1)
    m = mission(**yaml.safe_load(block))
    assert m.response.velocity == "odometry"
    assert m.response.axis(2, "x") == m.response.axis(2, "y") == m.response.axis(1, "x")
    assert m.response.axis(3, "z").gain == 0.785 and m.response.axis(1, "z").gain == 0.924
    assert m.estimator.enabled and m.estimator.measurement_std == 0.05


def test_a_response_file_flies_any_mission():
    """The shipped PX4 fit (swarm identify's file) replaces a mission's kinematics; identify's own
    output is such a file."""
    px4 = ROOT / "missions" / "responses" / "px4-sih-v1.16.yaml"
    plain = load_mission(ROOT / "missions" / "hexagon.yaml")
    m = load_mission(ROOT / "missions" / "hexagon.yaml", px4)
    assert plain.response is None and m.response is not None and m.estimator.enabled
    xy = m.response.axis(1, "x")
    assert (xy.gain, xy.tau, xy.delay) == pytest.approx((1.0083, 0.3217, 0.1719))
    assert m.controller == plain.controller and m.ids == plain.ids
    assert m.source == plain.source  # (a report finds its paper scenario by the mission's file)


def test_a_bad_response_file_names_itself(tmp_path):
    mission = ROOT / "missions" / "hexagon.yaml"
    with pytest.raises(MissionError, match=r"nope\.yaml: file not found"):
        load_mission(mission, tmp_path / "nope.yaml")
    other = tmp_path / "other.yaml"
    other.write_text("name: x\nvehicles: [1]\n")
    with pytest.raises(MissionError, match=r"other\.yaml: want a vehicle_response .* \['name', 'vehicles'\]"):
        load_mission(mission, other)
    bad = tmp_path / "bad.yaml"
    bad.write_text("vehicle_response:\n  xy: {order: 1, gain: -1, tau: 0.3, delay: 0.1}\n")
    with pytest.raises(MissionError, match=r"hexagon\.yaml with .*bad\.yaml: vehicle_response\.xy\.gain"):
        load_mission(mission, bad)
