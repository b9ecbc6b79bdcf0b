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
