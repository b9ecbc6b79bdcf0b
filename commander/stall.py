"""A watchdog for the commander's event loop: when it is blocked, say so, and where.

The event loop streams every vehicle's setpoints. PX4 leaves OFFBOARD after COM_OF_LOSS_T
(1 s by default) without one, so a loop blocked for a second takes the whole swarm out of the
mission at once. A thread (which runs while the loop is stuck in Python code, the interpreter
switching every 5 ms, and while the process is not scheduled, when it is) sees the loop's
heartbeat age and logs the main thread's stack once per stall, then the stall's length when it
ends: the evidence to find what blocked it, from a flight's commander.log.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
import time
import traceback

log = logging.getLogger(__name__)


class LoopWatchdog:
    """Start it from the loop's thread; ``close`` stops it. ``stalls`` lists (start monotonic s,
    length s) of the stalls over ``threshold`` that have ended."""

    def __init__(self, threshold: float = 0.5, beat: float = 0.05) -> None:
        self.threshold, self.beat = threshold, beat
        self.stalls: list[tuple[float, float]] = []
        self._last = time.monotonic()
        self._loop_thread = threading.get_ident()
        self._stop = threading.Event()
        self._loop = asyncio.get_running_loop()
        self._handle = self._loop.call_soon(self._tick)
        self._thread = threading.Thread(target=self._watch, name="loop-watchdog", daemon=True)
        self._thread.start()

    def _tick(self) -> None:
        self._last = time.monotonic()
        self._handle = self._loop.call_later(self.beat, self._tick)

    def _watch(self) -> None:
        seen = None  # the heartbeat of the stall being reported
        while not self._stop.wait(self.beat):
            last = self._last
            age = time.monotonic() - last
            if seen is not None and last != seen:  # the loop ran again: the stall is over
                length = last - seen
                self.stalls.append((seen, length))
                log.warning("event loop was blocked for %.2f s", length)
                seen = None
            if seen is None and age > self.threshold:
                seen = last
                frame = sys._current_frames().get(self._loop_thread)
                where = "".join(traceback.format_stack(frame, limit=8)) if frame is not None else "?"
                log.warning("event loop blocked for %.2f s so far (setpoint streams stop with it); "
                            "main thread at:\n%s", age, where.rstrip())

    def close(self) -> None:
        self._stop.set()
        self._handle.cancel()
        self._thread.join(1.0)
