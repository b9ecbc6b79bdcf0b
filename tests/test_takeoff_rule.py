"""Take-off as PX4 defines it (MissionRunner.takeoff_done) and heights against PX4's own home."""

from __future__ import annotations

import math

import pytest

from commander.runner import takeoff_done
from links.state import VehicleState

ALT = 2.5


@pytest.mark.parametrize(
    ("in_air", "mode", "saw", "height", "done"),
    [
        (True, "AUTO.LOITER", True, 1.8, True),  # PX4 stopped short (seen on v1.16 SIH) and says done
        (True, "AUTO.LOITER", True, 3.0, True),  # ... or a little high
        (True, "AUTO.TAKEOFF", True, 2.1, True),  # no mode change yet, within the tolerance
        (True, "AUTO.TAKEOFF", True, 1.5, False),  # still climbing
        (True, "AUTO.LOITER", False, 1.8, False),  # LOITER from before the take-off: not PX4's word
        (True, "AUTO.LOITER", True, 0.4, False),  # "done" but it never climbed: caught
        (False, "AUTO.LOITER", True, 2.5, False),  # on the ground, whatever the estimate says
        (True, "AUTO.LOITER", True, math.nan, False),  # no home yet
    ],
)
def test_takeoff_done(in_air, mode, saw, height, done):
    assert takeoff_done(in_air, mode, saw, height, ALT) is done


def test_height_is_against_px4s_home_not_a_sample_before_arming():
    s = VehicleState(1)
    s.update_local_position((0.0, 0.0, -0.55), (0.0, 0.0, 0.0))  # the estimate drifted 0.55 m up
    assert math.isnan(s.height_above_home)  # no HOME_POSITION yet
    s.relative_alt = 0.1
    assert s.height_above_home == pytest.approx(0.1)  # GLOBAL_POSITION_INT's relative_alt meanwhile
    from links.frames import GeoPoint

    s.update_home(GeoPoint(47.0, 8.0, 488.55), (0.0, 0.0, -0.55))  # set at arming, from the estimate
    s.update_local_position((0.0, 0.0, -2.35), (0.0, 0.0, 0.0))  # 1.8 m of real climb
    assert s.height_above_home == pytest.approx(1.8)


@pytest.mark.flight
async def test_preflight_fence_floor_tolerates_a_drifted_ground_estimate(tmp_path):
    """PX4's vertical estimate drifts 0.4-0.6 m on the ground: a vehicle reading 0.6 m below the
    fence floor (at -0.5 m, the ground) passes its pre-flight checks; one reading 1.6 m below is
    outside and the flight aborts before anything arms."""
    from flightutil import fly_stub, quick

    mission = quick(flight={"phases": [{"name": "form", "duration": 1.0}]})
    assert mission.limits.geofence[0][2] == -0.5
    spawn = [(float(x), float(y), 0.0) for x, y, _ in mission.initial_positions(None)]
    drifted = [spawn[0], (spawn[1][0], spawn[1][1], -1.1), *spawn[2:]]
    summary, _, _ = await fly_stub(mission, tmp_path / "drifted", spawn=drifted)
    assert summary.state == "done" and summary.reason == "mission complete", summary.reason
    below = [spawn[0], (spawn[1][0], spawn[1][1], -2.1), *spawn[2:]]
    summary, _, _ = await fly_stub(mission, tmp_path / "below", spawn=below)
    assert summary.state == "aborted" and "vehicle 2" in summary.reason
    assert "outside the geofence" in summary.reason and summary.ticks == 0
