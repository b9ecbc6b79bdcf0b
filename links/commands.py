"""COMMAND_LONG with ACK matching, retries and timeouts like MAVSDK's, and clear errors.

A command is sent, and re-sent (confirmation field incremented, as the MAVLink command protocol
asks) each time ``timeout`` passes without an ACK, ``retries`` times; an IN_PROGRESS ACK stops
the re-sending and extends the wait. Results other than ACCEPTED raise an error that names the
vehicle and the command, so a mission log line says exactly what refused what.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

MAV_RESULT = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "UNSUPPORTED_MAV_FRAME",
}
DEFAULT_TIMEOUT = 0.5
DEFAULT_RETRIES = 3
IN_PROGRESS_TIMEOUT = 5.0


def command_name(command: int) -> str:
    """'MAV_CMD_COMPONENT_ARM_DISARM (400)' from the dialect's enum table."""
    entry = mavlink.enums.get("MAV_CMD", {}).get(command)
    return f"{entry.name} ({command})" if entry is not None else f"MAV_CMD {command}"


class CommandError(Exception):
    """A command that did not succeed; ``vehicle``, ``command`` and ``result`` say why."""

    def __init__(self, vehicle: int, command: int, result: int | None, detail: str) -> None:
        self.vehicle, self.command, self.result = vehicle, command, result
        super().__init__(f"vehicle {vehicle}: {command_name(command)} {detail}")


class CommandDenied(CommandError):
    """DENIED, UNSUPPORTED, FAILED, CANCELLED (retrying the same command will not help)."""


class CommandRejected(CommandError):
    """TEMPORARILY_REJECTED (the vehicle may accept it later, e.g. while still booting)."""


class CommandTimeout(CommandError):
    """No ACK after every retry."""


class CommandSender:
    """Sends COMMAND_LONG to one vehicle and matches COMMAND_ACKs (feed them to :meth:`on_ack`)."""

    def __init__(
        self,
        send: Callable[[Any], bool],
        target_system: int,
        target_component: int = 1,
        timeout: float = DEFAULT_TIMEOUT,
        retries: int = DEFAULT_RETRIES,
        source_system: int = 255,
        source_component: int = 190,
    ) -> None:
        self._send = send
        self.target_system = target_system
        self.target_component = target_component
        self.timeout, self.retries = timeout, retries
        self.source_system, self.source_component = source_system, source_component
        self._waiting: dict[int, asyncio.Queue] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self.sent = 0
        self.acks = 0

    def on_ack(self, msg: Any) -> None:
        """Route a COMMAND_ACK from the vehicle to the waiting command (others are ignored)."""
        ts = getattr(msg, "target_system", 0)
        if ts not in (0, self.source_system):
            return  # an ACK for another ground station
        q = self._waiting.get(msg.command)
        if q is not None:
            self.acks += 1
            q.put_nowait(msg)

    async def command_long(
        self,
        command: int,
        params: tuple[float, ...] | list[float] = (),
        *,
        timeout: float | None = None,
        retries: int | None = None,
    ) -> Any:
        """Send and await ACCEPTED; raises CommandDenied / CommandRejected / CommandTimeout."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"{command_name(command)}: at most 7 params, got {len(params)}")
        timeout = self.timeout if timeout is None else timeout
        retries = self.retries if retries is None else retries
        lock = self._locks.setdefault(command, asyncio.Lock())
        async with lock:  # one outstanding instance per command id, as ACKs carry only the id
            q: asyncio.Queue = asyncio.Queue()
            self._waiting[command] = q
            try:
                return await self._exchange(command, p, q, timeout, retries)
            finally:
                self._waiting.pop(command, None)

    async def _exchange(
        self, command: int, p: list[float], q: asyncio.Queue, timeout: float, retries: int
    ) -> Any:
        loop = asyncio.get_running_loop()
        attempt = 0
        in_progress = False
        while True:
            if not in_progress:
                msg = mavlink.MAVLink_command_long_message(
                    self.target_system, self.target_component, command, attempt, *p
                )
                self._send(msg)
                self.sent += 1
            deadline = loop.time() + (IN_PROGRESS_TIMEOUT if in_progress else timeout)
            ack = None
            while ack is None:
                left = deadline - loop.time()
                if left <= 0:
                    break
                try:
                    ack = await asyncio.wait_for(q.get(), left)
                except asyncio.TimeoutError:
                    break
            if ack is None:
                if in_progress:
                    raise CommandTimeout(
                        self.target_system,
                        command,
                        5,
                        f"stayed IN_PROGRESS with no final ACK for {IN_PROGRESS_TIMEOUT:g} s",
                    )
                if attempt >= retries:
                    raise CommandTimeout(
                        self.target_system,
                        command,
                        None,
                        f"timed out: no ACK after {attempt + 1} tries x {timeout:g} s",
                    )
                attempt += 1
                log.debug("vehicle %d: %s retry %d", self.target_system, command_name(command), attempt)
                continue
            res = int(ack.result)
            if res == 0:
                return ack
            if res == 5:
                in_progress = True
                continue
            name = MAV_RESULT.get(res, str(res))
            if res == 1:
                raise CommandRejected(
                    self.target_system, command, res, f"temporarily rejected (MAV_RESULT_{name})"
                )
            raise CommandDenied(self.target_system, command, res, f"denied (MAV_RESULT_{name})")


NAN = math.nan
