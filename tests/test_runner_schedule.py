"""The runner's tick schedule: a tick starts on fresh telemetry and the schedule locks to it."""

import asyncio
import time
from types import SimpleNamespace

from commander.runner import _FRESH_LEAD, _FRESH_WINDOW, MissionRunner


class Telemetry:
    """A vehicle's LOCAL_POSITION_NED receive time, as VehicleState.age reads it."""

    def __init__(self, stamp: float) -> None:
        self.stamp = stamp

    def age(self, name: str) -> float:
        assert name == "local_position"
        return time.monotonic() - self.stamp

    def arrive(self) -> None:
        self.stamp = time.monotonic()


def runner(tels: list[Telemetry], ts: float = 0.2) -> SimpleNamespace:
    ids = list(range(1, len(tels) + 1))
    return SimpleNamespace(ts=ts, _active=lambda: ids,
                           vehicles={i: SimpleNamespace(telemetry=t) for i, t in zip(ids, tels)},
                           tracks={i: SimpleNamespace(in_problem=True) for i in ids})


async def test_tick_waits_for_half_the_swarm_and_the_schedule_follows():
    # the arrival times are read back from ages (a clock read apart: microseconds)
    wait = MissionRunner._fresh_telemetry
    due = time.monotonic()
    # two of four poses came just before the due time (within the window): go at once, and
    # move the next due time to just before that half arrived
    tels = [Telemetry(due - 0.5 * _FRESH_WINDOW), Telemetry(due - 0.2 * _FRESH_WINDOW),
            Telemetry(due - 0.1), Telemetry(due - 0.1)]
    t0 = time.monotonic()
    shift = await wait(runner(tels), due)
    assert time.monotonic() - t0 < 0.01
    assert abs(shift - (tels[1].stamp - due - _FRESH_LEAD)) < 5e-4

    # all stale: wait for the second arrival (the first is not half of four)
    due = time.monotonic()
    tels = [Telemetry(due - 0.1) for _ in range(4)]
    loop = asyncio.get_running_loop()
    loop.call_later(0.010, tels[0].arrive)
    loop.call_later(0.020, tels[3].arrive)
    loop.call_later(0.030, tels[1].arrive)
    shift = await wait(runner(tels), due)
    assert abs(shift - (tels[3].stamp - due - _FRESH_LEAD)) < 5e-4 and shift > 0.015

    # nothing comes: give up after Ts / 4 without moving the schedule
    due = time.monotonic()
    tels = [Telemetry(due - 0.1) for _ in range(4)]
    t0 = time.monotonic()
    assert await wait(runner(tels, ts=0.04), due) == 0.0
    assert 0.009 < time.monotonic() - t0 < 0.5
