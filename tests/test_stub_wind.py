"""The stub's wind step fault: parsed from the faults file, per vehicle, and felt by the physics."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from sim_stub import PROFILES, Stub, StubConfig
from sim_stub.faults import FaultError, load_faults
from sim_stub.physics import Physics


def test_wind_steps_load_per_vehicle(tmp_path) -> None:
    """`wind` in the faults file: one step or a list, for all vehicles or one; direction is where
    it blows from (270: a west wind, pushing east)."""
    path = tmp_path / "faults.yaml"
    path.write_text(yaml.safe_dump({"vehicles": {
        "all": {"latency": 0.05, "wind": {"at": 10, "speed": 3.0, "direction": 270}},
        2: {"wind": [{"at": 20, "speed": 1.0, "direction": 0}, {"at": 5, "speed": 2.0, "direction": 90}]},
    }}))
    one, two = load_faults(path, 2)
    assert one.wind(9.9) is None and one.wind(10.0) == pytest.approx((3.0, 0.0, 0.0))
    assert two.wind(4.0) is None
    assert two.wind(6.0) == pytest.approx((-2.0, 0.0, 0.0))  # from the east: pushing west
    assert two.wind(25.0) == pytest.approx((0.0, -1.0, 0.0))  # from the north: pushing south
    for bad, why in (({"speed": 3}, "at"), ({"at": 1, "speed": -1}, ">= 0"), ({"at": 1, "gust": 2}, "at"),
                     ("strong", "expected")):
        with pytest.raises(FaultError, match="wind") as err:
            load_faults({"vehicles": {"all": {"wind": bad}}}, 1)
        assert why in str(err.value)


async def test_wind_step_reaches_the_physics() -> None:
    """From the step on, the stepped vehicle's velocity carries 5 % of the new wind (the stub's
    velocity loop rejects the rest); the other vehicle keeps the profile's wind."""
    prof = PROFILES["realistic"]
    stub = Stub(StubConfig(vehicles=2, profile="realistic", seed=1,
                           faults={"vehicles": {1: {"wind": {"at": 1.0, "speed": 3.0, "direction": 180}}}}))
    ph = stub.physics
    stub._advance(0.5)
    assert np.allclose(ph.wind, [prof.wind, prof.wind])
    stub._advance(1.5)
    assert ph.wind[0] == pytest.approx([0.0, 3.0, 0.0])  # from the south: pushing north
    assert ph.wind[1] == pytest.approx(prof.wind)
    stub.inject(1, wind=[])  # taken away: the profile's wind again
    stub._advance(1.6)
    assert ph.wind[0] == pytest.approx(prof.wind)
    # the velocity it makes, in flight with a zero command (no gusts, no noise): 0.05 of the wind
    calm = Physics(np.zeros((1, 3)) + [0.0, 0.0, 10.0], np.zeros(1), PROFILES["ideal"], seed=0)
    calm.frozen[:] = False
    calm.wind[0] = (0.0, 3.0, 0.0)
    for _ in range(100):
        calm.step(0.01)
    assert calm.v[0] == pytest.approx([0.0, 0.15, 0.0], abs=1e-9)
