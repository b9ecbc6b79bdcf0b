"""A vehicle agent's diagnostics for the ground station: one record per control tick (what the
controller log's tick record holds for its vehicle) and, once a second, its dashboard status.

The tick record is a compact binary message like the plans' (commander.agent.exchange: a fixed
little-endian header, raw float64 arrays, two short UTF-8 strings; no pickle), on
``swarm/<mission>/tick/<id>``. The station gathers the records of one tick index from every
agent into the usual flight.jsonl (commander.agent.station_log), so `swarm report` reads a
distributed flight like a central one. The status is the runner's dashboard status (JSON,
parsed with a size limit) on ``swarm/<mission>/status/<id>``.

Published by the agent's main process, which runs the MissionRunner: its flight log writer is
wrapped (``TickTee``), so every tick the agent logs for itself is also sent, with nothing added
to the runner's tick.
"""

from __future__ import annotations

import json
import logging
import math
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MAGIC = b"DQTK"
VERSION = 1
# magic, version, flags, vehicle, phase index (-1: none), tick index (round(wall s / Ts) at the
# tick's start), t (mission s), sent (wall s), then 6 scalars, measured 8, desired 8, u 6
_HEADER = struct.Struct("<4sBBHhxxqdd")
_SCALARS = ("solve_time", "latency", "latency_max", "slack", "cost", "mpc_time")
_FLOATS = len(_SCALARS) + 8 + 8 + 6
FLAG_OK, FLAG_MISS, FLAG_PREPARED, FLAG_ACTIVE, FLAG_AWAITING = 1, 2, 4, 8, 16
MAX_TEXT = 64  # bytes of the phase and status strings
MAX_STATUS = 16 * 1024  # bytes of a status message


class BadDiag(ValueError):
    """A payload on a diagnostics key that is not one; the text says why."""


@dataclass(frozen=True)
class TickDiag:
    """One vehicle's tick: the controller log's fields for its row."""

    vehicle: int
    tick: int  # round(wall-clock s / Ts) at the tick's start: the same for every agent's tick
    t: float  # mission s (with the lookahead, as the log's ``t``)
    sent: float
    phase: str
    phase_index: int | None
    status: str
    ok: bool
    deadline_miss: bool
    prepared: bool
    active: bool
    awaiting_epoch: bool
    measured: np.ndarray  # (8,), NaN: missing
    desired: np.ndarray  # (8,)
    u: np.ndarray  # (6,)
    solve_time: float | None = None
    latency: float | None = None
    latency_max: float | None = None
    slack: float | None = None
    cost: float | None = None
    mpc_time: float | None = None


def _text(s: str) -> bytes:
    b = s.encode("utf-8")[:MAX_TEXT]
    return bytes([len(b)]) + b


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def encode_tick(d: TickDiag) -> bytes:
    flags = ((FLAG_OK if d.ok else 0) | (FLAG_MISS if d.deadline_miss else 0)
             | (FLAG_PREPARED if d.prepared else 0) | (FLAG_ACTIVE if d.active else 0)
             | (FLAG_AWAITING if d.awaiting_epoch else 0))
    arrays = [np.asarray(d.measured, "<f8").reshape(8), np.asarray(d.desired, "<f8").reshape(8),
              np.asarray(d.u, "<f8").reshape(6)]
    scalars = np.array([_num(getattr(d, k)) for k in _SCALARS], "<f8")
    head = _HEADER.pack(MAGIC, VERSION, flags, d.vehicle, -1 if d.phase_index is None else d.phase_index,
                        d.tick, d.t, d.sent)
    return head + scalars.tobytes() + b"".join(a.tobytes() for a in arrays) + _text(d.phase) + _text(d.status)


def decode_tick(data: bytes) -> TickDiag:
    """The record in ``data``; BadDiag naming the problem for anything else."""
    fixed = _HEADER.size + 8 * _FLOATS
    if len(data) < fixed + 2:
        raise BadDiag(f"{len(data)} bytes, shorter than a tick record ({fixed + 2})")
    magic, version, flags, vehicle, phase_index, tick, t, sent = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadDiag(f"not a tick record (starts {magic!r}, want {MAGIC!r})")
    if version != VERSION:
        raise BadDiag(f"tick record version {version}, this station reads {VERSION}")
    if not (math.isfinite(t) and math.isfinite(sent)):
        raise BadDiag("non-finite mission time or send time")
    body = np.frombuffer(data, "<f8", _FLOATS, _HEADER.size)
    if np.isinf(body).any():
        raise BadDiag("infinite numbers in the tick record")
    texts, at = [], fixed
    for what in ("phase", "status"):
        n = data[at] if at < len(data) else None
        if n is None or n > MAX_TEXT or at + 1 + n > len(data):
            raise BadDiag(f"the {what} string overruns the record")
        try:
            texts.append(data[at + 1:at + 1 + n].decode("utf-8"))
        except UnicodeDecodeError:
            raise BadDiag(f"the {what} string is not UTF-8") from None
        at += 1 + n
    if at != len(data):
        raise BadDiag(f"{len(data) - at} bytes after the record")
    sc = [None if math.isnan(v) else float(v) for v in body[:len(_SCALARS)]]
    k = len(_SCALARS)
    return TickDiag(int(vehicle), int(tick), float(t), float(sent), texts[0],
                    None if phase_index < 0 else int(phase_index), texts[1], bool(flags & FLAG_OK),
                    bool(flags & FLAG_MISS), bool(flags & FLAG_PREPARED), bool(flags & FLAG_ACTIVE),
                    bool(flags & FLAG_AWAITING), body[k:k + 8].copy(), body[k + 8:k + 16].copy(),
                    body[k + 16:k + 22].copy(), *sc)


def decode_status(data: bytes) -> dict[str, Any]:
    """An agent's status message: a JSON object with a ``vehicle`` entry (BadDiag otherwise)."""
    if len(data) > MAX_STATUS:
        raise BadDiag(f"status of {len(data)} bytes, more than {MAX_STATUS}")
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise BadDiag(f"status not JSON: {exc}") from None
    if not isinstance(obj, dict) or obj.get("v") != 1 or not isinstance(obj.get("vehicle"), dict) \
            or not isinstance(obj.get("id"), int):
        raise BadDiag("status is not a version-1 object with an id and a vehicle entry")
    return obj


def tick_key(mission: str, vehicle: int | str) -> str:
    return f"swarm/{mission}/tick/{vehicle}"


def status_key(mission: str, vehicle: int | str) -> str:
    return f"swarm/{mission}/status/{vehicle}"


def _row(a: Any, width: int) -> np.ndarray:
    if a is None:
        return np.full(width, np.nan)
    r = np.asarray(a, float).reshape(-1, width)
    return r[0] if len(r) else np.full(width, np.nan)


class TickTee:
    """Stands in for a one-vehicle runner's FlightLogWriter: writes every record as before, and
    sends each tick to the ground station. Never lets a send fail the tick."""

    def __init__(self, inner: Any, runner: Any, session: Any, mission: str, me: int) -> None:
        import zenoh

        self._inner, self._runner, self.me = inner, runner, me
        self._pub = session.declare_publisher(tick_key(mission, me), express=True,
                                              congestion_control=zenoh.CongestionControl.DROP)
        self._status = session.declare_publisher(status_key(mission, me),
                                                 congestion_control=zenoh.CongestionControl.DROP)
        self.sent = 0

    def tick(self, **fields: Any) -> None:
        self._inner.tick(**fields)
        try:
            self._pub.put(encode_tick(self.diag(fields)))
            self.sent += 1
        except Exception as exc:  # (the flight's tick never fails for the station's sake)
            log.warning("vehicle %d: tick record not sent: %s", self.me, exc)

    def diag(self, f: dict[str, Any]) -> TickDiag:
        r = self._runner
        t = float(f["t"])
        t0 = r.dispatch.mission_t0
        # the tick's start on the wall clock: mission t less the lookahead, from mission time 0
        wall = time.time() - time.monotonic() + (t0 if t0 is not None else time.monotonic()) \
            + t - r.control.lookahead
        active = f.get("active")
        return TickDiag(self.me, round(wall / r.ts), t, time.time(), str(f.get("phase") or ""),
                        r.phase_index, str(f.get("status") or ""), bool(f.get("ok")),
                        bool(f.get("deadline_miss")), bool(f.get("prepared")),
                        bool(active[0]) if active is not None and len(active) else False,
                        bool(getattr(r, "awaiting_epoch", False)), _row(f.get("measured"), 8),
                        _row(f.get("desired"), 8), _row(f.get("u"), 6), f.get("solve_time"),
                        f.get("latency"), f.get("latency_max"), f.get("slack"), f.get("cost"),
                        f.get("mpc_time"))

    async def run_status(self, every: float = 1.0) -> None:
        """The status every ``every`` s until cancelled (take-off and landing too: not per tick)."""
        import asyncio

        while True:
            try:
                self.send_status()
            except Exception as exc:  # (never the flight's business)
                log.warning("vehicle %d: status not sent: %s", self.me, exc)
            await asyncio.sleep(every)

    def send_status(self) -> None:
        """The runner's dashboard status of this vehicle, now."""
        from commander.dashboard.api import json_ready

        st = self._runner.status()
        msg = {"v": 1, "id": self.me, "state": st.get("state"), "phase": st.get("phase"),
               "vehicle": (st.get("vehicles") or [{}])[0], "tick": st.get("tick", {})}
        self._status.put(json.dumps(json_ready(msg)).encode())

    def __getattr__(self, name: str) -> Any:  # (event, close, path, t0: the writer's)
        return getattr(self._inner, name)

    def close_publishers(self) -> None:
        for ent in (self._pub, self._status):
            try:
                ent.undeclare()
            except Exception:  # (a closed session undeclared them)
                pass
