"""The ground station's controller log of a distributed swarm: every agent's tick records
(commander.agent.diagnostics) of one tick index gathered into one tick record of the usual
flight.jsonl (commander.flightlog), so `swarm report` and its metrics read a distributed flight
as they read a central one.

A tick index's record is written once every vehicle's row has arrived, or once records of a
later index ``late`` ticks on have: a row that never came is a missing vehicle (null) in that
record. Ticks before the mission epoch (agents hovering in ``ready``, each from its own
take-off) are not written: the log starts at mission time 0, every vehicle's.
"""

from __future__ import annotations

import collections
import logging
from pathlib import Path
from typing import Any

import numpy as np

from commander import dq
from commander.flightlog import FlightLogWriter

from .diagnostics import TickDiag

log = logging.getLogger(__name__)
_LATE = 3  # ticks a record waits for a missing vehicle's row


class StationLog:
    """``mission``'s flight.jsonl at ``path``; ``origin``: the world frame's geodetic origin."""

    def __init__(self, mission: Any, path: str | Path, origin: Any = None, late: int = _LATE) -> None:
        from commander.runner import flight_log_header

        self.ids = list(mission.ids)
        self.phases = [p.name for p in (mission.flight.phases or ())]
        self.path = Path(path)
        self.writer = FlightLogWriter(self.path, {**flight_log_header(mission, None if origin is None else
                                                                      [float(c) for c in origin]),
                                                  "distributed": True})
        self.late = late
        self._rows: dict[int, dict[int, tuple[TickDiag, np.ndarray | None]]] = collections.defaultdict(dict)
        self._newest: int | None = None
        self.ticks = 0  # records written
        self.partial = 0  # ... of which some vehicle's row was missing
        # the last record: (tick index, the phase index of every row or None, the worst position
        # error over its rows, the vehicles whose rows it has)
        self.last_record: tuple[int, int | None, float, frozenset[int]] | None = None

    def add(self, d: TickDiag, truth: np.ndarray | None = None) -> None:
        """One vehicle's tick record (``truth``: its ground-truth vec8 when sampled)."""
        if d.vehicle not in self.ids:
            return
        if self._newest is not None and d.tick <= self._newest - self.late - 1:
            return  # (its record is written already)
        self._rows[d.tick][d.vehicle] = (d, truth)
        self._newest = d.tick if self._newest is None else max(self._newest, d.tick)
        for k in sorted(self._rows):  # (in order: a record waiting for a row holds the later ones)
            if len(self._rows[k]) < len(self.ids) and k >= self._newest - self.late:
                break
            self._write(k, self._rows.pop(k))

    def flush(self) -> None:
        for k in sorted(self._rows):
            self._write(k, self._rows.pop(k))

    def event(self, name: str, detail: str, vehicle: int | None = None, t: float | None = None) -> None:
        self.writer.event(name, vehicle, detail, t=t)

    def close(self) -> None:
        self.flush()
        self.writer.close()

    def _write(self, tick: int, rows: dict[int, tuple[TickDiag, np.ndarray | None]]) -> None:
        diags = [d for d, _ in rows.values()]
        if all(d.phase not in self.phases for d in diags):
            return  # (before the epoch, or after the phases: not the mission's)
        n = len(self.ids)
        measured, desired = np.full((n, 8), np.nan), np.full((n, 8), np.nan)
        u, truth = np.full((n, 6), np.nan), np.full((n, 8), np.nan)
        active = np.zeros(n, bool)
        for v, (d, tr) in rows.items():
            i = self.ids.index(v)
            measured[i], desired[i], u[i], active[i] = d.measured, d.desired, d.u, d.active
            if tr is not None:
                truth[i] = tr
        bad = [f"{d.vehicle}: {d.status}" for d in diags if not d.ok or d.deadline_miss]

        def most(key: str, f: Any) -> float | None:
            vals = [getattr(d, key) for d in diags if getattr(d, key) is not None]
            return float(f(vals)) if vals else None

        phase = collections.Counter(d.phase for d in diags).most_common(1)[0][0]
        self.ticks += 1
        self.partial += len(rows) < n
        self.writer.tick(
            t=float(np.median([d.t for d in diags])), tick=self.ticks, phase=phase, active=active,
            measured=measured, desired=desired, u=u,
            status="ok" if not bad else "; ".join(bad), ok=all(d.ok for d in diags),
            solve_time=most("solve_time", max), deadline_miss=any(d.deadline_miss for d in diags),
            latency=most("latency", np.median), latency_max=most("latency_max", max),
            slack=most("slack", max), cost=most("cost", sum), prepared=all(d.prepared for d in diags),
            mpc_time=most("mpc_time", max), truth=truth if np.isfinite(truth).any() else None,
            index=tick, agents=sorted(rows), sent_max=max(d.sent for d in diags),
        )
        idx = {d.phase_index for d in diags}
        e = np.linalg.norm(dq.translation(measured) - dq.translation(desired), axis=-1)
        err = float(np.nanmax(e)) if np.isfinite(e).any() else float("inf")
        self.last_record = (tick, idx.pop() if len(idx) == 1 else None, err, frozenset(rows))
