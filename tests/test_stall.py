"""The event-loop watchdog: a blocked loop is reported with where it is blocked, an idle one is not."""

import asyncio
import logging
import time

from commander.stall import LoopWatchdog


def _block_the_loop_for(seconds: float) -> None:
    time.sleep(seconds)  # (synchronous: the loop cannot run meanwhile)


async def test_a_blocked_loop_is_reported_with_its_stack_and_length(caplog):
    caplog.set_level(logging.WARNING, logger="commander.stall")
    dog = LoopWatchdog(threshold=0.3)
    try:
        await asyncio.sleep(0.6)  # idle: the heartbeat goes on
        assert not dog.stalls and "blocked" not in caplog.text
        _block_the_loop_for(0.9)
        await asyncio.sleep(0.3)
    finally:
        dog.close()
    assert len(dog.stalls) == 1 and 0.7 < dog.stalls[0][1] < 1.5
    assert "event loop blocked for" in caplog.text and "_block_the_loop_for" in caplog.text
    assert "event loop was blocked for 0.9" in caplog.text or "event loop was blocked for 1." in caplog.text
