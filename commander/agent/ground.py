"""A ground station for vehicle agents over Zenoh: start, hold, land and RTL sent to every agent,
each acknowledging (`swarm fly MISSION --distributed`).

Keys: ``swarm/<mission>/command`` (the station's, to every agent) and ``swarm/<mission>/ack/<id>``
(each agent's answer). Both are small JSON objects, parsed strictly (no pickle); anything else is
refused with a warning naming the problem. A command has a sequence number: the station
repeats it until every agent has acknowledged, and an agent answers a repeat with the result it
gave the first time (the runner's command is not run twice). ``start`` carries the mission's
epoch (wall-clock s): every agent's mission time counts from it, so their references agree.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

# epoch: mission time 0 (wall-clock ``epoch``); next: until_converged phase ``phase`` ends at ``epoch``
ACTIONS = ("start", "hold", "land", "rtl", "epoch", "next")
_RUNNER_COMMAND = {"start": "start", "hold": "hold_all", "land": "land_all", "rtl": "rtl_all"}


class BadCommand(ValueError):
    """A payload on a command or ack key that is not one; the text says why."""


@dataclass(frozen=True)
class Command:
    seq: int
    action: str
    epoch: float | None = None  # start: wall-clock s of mission time 0
    vehicles: tuple[int, ...] | None = None  # None: every agent
    phase: int | None = None  # next: the index of the phase that ends

    def encode(self) -> bytes:
        return json.dumps({"v": 1, "seq": self.seq, "action": self.action, "epoch": self.epoch,
                           "vehicles": None if self.vehicles is None else list(self.vehicles),
                           "phase": self.phase}).encode()


@dataclass(frozen=True)
class Ack:
    seq: int
    vehicle: int
    ok: bool
    detail: str

    def encode(self) -> bytes:
        return json.dumps({"v": 1, "seq": self.seq, "vehicle": self.vehicle, "ok": self.ok,
                           "detail": self.detail}).encode()


def _json(data: bytes) -> dict:
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise BadCommand(f"not JSON: {exc}") from None
    if not isinstance(obj, dict) or obj.get("v") != 1:
        raise BadCommand("not a version-1 object")
    return obj


def decode_command(data: bytes) -> Command:
    obj = _json(data)
    seq, action, epoch, vehicles = obj.get("seq"), obj.get("action"), obj.get("epoch"), obj.get("vehicles")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise BadCommand(f"seq must be a non-negative integer, got {seq!r}")
    if action not in ACTIONS:
        raise BadCommand(f"action must be one of {ACTIONS}, got {action!r}")
    if epoch is not None and not (isinstance(epoch, (int, float)) and np.isfinite(epoch)):
        raise BadCommand(f"epoch must be a number of seconds, got {epoch!r}")
    if vehicles is not None and not (isinstance(vehicles, list)
                                     and all(isinstance(v, int) for v in vehicles)):
        raise BadCommand(f"vehicles must be a list of ids, got {vehicles!r}")
    phase = obj.get("phase")
    if phase is not None and (not isinstance(phase, int) or isinstance(phase, bool) or phase < 0):
        raise BadCommand(f"phase must be a non-negative integer, got {phase!r}")
    if action in ("epoch", "next") and epoch is None:
        raise BadCommand(f"{action} needs an epoch (wall-clock s)")
    if action == "next" and phase is None:
        raise BadCommand("next needs the phase's index")
    return Command(seq, action, None if epoch is None else float(epoch),
                   None if vehicles is None else tuple(vehicles), phase)


def decode_ack(data: bytes) -> Ack:
    obj = _json(data)
    seq, vehicle, ok, detail = obj.get("seq"), obj.get("vehicle"), obj.get("ok"), obj.get("detail", "")
    if not isinstance(seq, int) or not isinstance(vehicle, int) or not isinstance(ok, bool) or \
            not isinstance(detail, str):
        raise BadCommand("an ack needs integer seq and vehicle, boolean ok, string detail")
    return Ack(seq, vehicle, ok, detail)


def command_key(mission: str) -> str:
    return f"swarm/{mission}/command"


def ack_key(mission: str, vehicle: int | str) -> str:
    return f"swarm/{mission}/ack/{vehicle}"


class CommandListener:
    """An agent's end: commands for it run on ``runner()`` (its MissionRunner, None until it
    exists) on the event loop ``loop``, each answered on its ack key."""

    def __init__(self, session: Any, mission: str, me: int, loop: asyncio.AbstractEventLoop,
                 runner: Callable[[], Any]) -> None:
        self.me, self._loop, self._runner = me, loop, runner
        self._answers: dict[int, Ack] = {}
        self._running: set[int] = set()
        self._pub = session.declare_publisher(ack_key(mission, me))
        self._sub = session.declare_subscriber(command_key(mission), self._sample)

    def _sample(self, sample: Any) -> None:  # (a Zenoh thread)
        try:
            cmd = decode_command(sample.payload.to_bytes())
        except BadCommand as exc:
            log.warning("vehicle %d: command refused: %s", self.me, exc)
            return
        if cmd.vehicles is not None and self.me not in cmd.vehicles:
            return
        self._loop.call_soon_threadsafe(self._dispatch, cmd)

    def _dispatch(self, cmd: Command) -> None:
        if cmd.seq in self._answers:  # a repeat: the first answer again
            self._pub.put(self._answers[cmd.seq].encode())
        elif cmd.seq not in self._running:
            self._running.add(cmd.seq)
            self._loop.create_task(self._run(cmd))

    async def _run(self, cmd: Command) -> None:
        runner = self._runner()
        if runner is None:
            ok, detail = False, "agent not ready"
        elif cmd.action == "epoch":
            runner.mission_epoch = cmd.epoch
            ok, detail = True, f"mission epoch {cmd.epoch:.3f}"
        elif cmd.action == "next":
            ends = getattr(runner, "phase_ends", None)
            if ends is None:
                ok, detail = False, "this agent ends its phases itself (not started --wait-start)"
            else:
                assert cmd.phase is not None and cmd.epoch is not None
                ends[cmd.phase] = cmd.epoch
                ok, detail = True, f"phase {cmd.phase} ends at {cmd.epoch:.3f}"
        else:
            if cmd.action == "start" and cmd.epoch is not None:
                runner.mission_epoch = cmd.epoch
            try:
                ok, detail = await runner.command(_RUNNER_COMMAND[cmd.action])
            except Exception as exc:  # (the runner's own errors are its answers)
                ok, detail = False, f"{type(exc).__name__}: {exc}"
            if cmd.action == "start" and not ok and "already started" in detail:
                ok = True  # (started by an earlier command: what was asked holds)
        log.info("vehicle %d: %s (seq %d): %s", self.me, cmd.action, cmd.seq, detail)
        ack = Ack(cmd.seq, self.me, bool(ok), detail)
        self._running.discard(cmd.seq)
        if runner is not None:
            self._answers[cmd.seq] = ack
        self._pub.put(ack.encode())

    def close(self) -> None:
        for ent in (self._sub, self._pub):
            try:
                ent.undeclare()
            except Exception:  # (a closed session undeclared them)
                pass


class GroundLink:
    """The station's end: sends commands and gathers the agents' acks."""

    def __init__(self, session: Any, mission: str) -> None:
        self._pub = session.declare_publisher(command_key(mission))
        self._sub = session.declare_subscriber(ack_key(mission, "*"), self._sample)
        self.acks: dict[tuple[int, int], Ack] = {}  # (seq, vehicle) -> ack
        self._seq = int(time.time() * 1e3) % 2**31  # (a restarted station does not reuse numbers)

    def _sample(self, sample: Any) -> None:
        try:
            ack = decode_ack(sample.payload.to_bytes())
        except BadCommand as exc:
            log.warning("ack on %s refused: %s", sample.key_expr, exc)
            return
        self.acks[(ack.seq, ack.vehicle)] = ack

    async def send(self, action: str, vehicles: Sequence[int], *, epoch: float | None = None,
                   phase: int | None = None, timeout: float = 10.0, every: float = 0.5
                   ) -> dict[int, Ack | None]:
        """``action`` to ``vehicles`` until each acknowledged or ``timeout``; their acks (None: none)."""
        self._seq += 1
        cmd = Command(self._seq, action, epoch, tuple(vehicles), phase)
        until = time.monotonic() + timeout
        while True:
            got = {v: self.acks.get((cmd.seq, v)) for v in vehicles}
            if all(a is not None for a in got.values()) or time.monotonic() > until:
                return got
            self._pub.put(cmd.encode())
            await asyncio.sleep(every)

    def close(self) -> None:
        for ent in (self._sub, self._pub):
            try:
                ent.undeclare()
            except Exception:
                pass


def formation_error(mission: Any, heard: dict[int, Any], epoch: float) -> float | None:
    """m: the largest distance of a heard vehicle's reported position (its plan's stage 0) from
    its slot at the mission time of now (the common epoch's); None when none is heard."""
    if not heard:
        return None
    slots = mission.reference_model.positions(max(time.time() - epoch, 0.0))
    ids = list(mission.ids)
    return max(float(np.linalg.norm(p.positions[0] - slots[ids.index(v)])) for v, p in heard.items())
