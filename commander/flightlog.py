"""Per-tick controller log: JSON Lines, one record per line, flushed as written.

Format (version 1), one JSON object per line, each with a ``type``:

- ``header`` (first line): ``mission``, ``ids`` (vehicle sysids, the row order of every array),
  ``ts``, ``horizon``, ``adjacency``, ``pinned``, ``origin`` (geodetic lat/lon/alt of the ENU
  frame or null), ``started`` (UNIX time), ``format``.
- ``tick``: ``t`` (s since mission start), ``tick``, ``phase``, ``active`` (bool per vehicle),
  ``measured`` / ``desired`` (vec8 per vehicle, world ENU; null when missing), ``u`` (w_xyz,
  v_xyz per vehicle), ``status``, ``ok``, ``solve_time`` (s), ``deadline_miss`` (bool),
  ``latency`` / ``latency_max`` (s, median / max over vehicles from receiving the pose used to
  sending its setpoint),
  ``slack``, ``cost``, ``mpc_time`` (s, the Net-MPC's own share of ``solve_time``, in the
  solver process), ``prepared`` (only the QP's feedback phase ran, on the preparation
  made the tick before: NetMpc.prepare), and in simulation ``truth`` (the stub's ground-truth
  vec8 per vehicle).
- ``event``: ``t``, ``event`` (e.g. ``phase``, ``failsafe``, ``vehicle_dropped``), ``vehicle``
  (sysid or null), ``detail``.

A crash loses at most the line being written; the reader skips a truncated last line.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

FORMAT = 1


def _rows(a: np.ndarray | None) -> list | None:
    if a is None:
        return None
    return [None if not np.all(np.isfinite(r)) else [float(v) for v in r] for r in np.asarray(a, float)]


class FlightLogWriter:
    """Writes the controller log; every record reaches the disk before the next tick."""

    def __init__(self, path: str | Path, header: dict[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: TextIO | None = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
        self.t0 = time.monotonic()
        self._write({"type": "header", "format": FORMAT, "started": time.time(), **header})

    def _write(self, record: dict[str, Any]) -> None:
        """One line, on disk before this returns. The first write that fails (a full disk)
        raises; the log is closed then, keeping every line before it, and later writes do
        nothing, so that the safe stop that follows can still log its events elsewhere."""
        if self._file is None:
            return
        try:
            self._file.write(json.dumps(_clean(record), allow_nan=False, default=_json_default) + "\n")
            self._file.flush()
        except OSError:
            f, self._file = self._file, None
            with contextlib.suppress(OSError):
                f.close()
            raise

    def tick(self, **fields: Any) -> None:
        for key in ("measured", "desired", "u", "truth"):
            if key in fields and fields[key] is not None:
                fields[key] = _rows(fields[key])
        if "active" in fields:
            fields["active"] = [bool(v) for v in fields["active"]]
        self._write({"type": "tick", **fields})

    def event(self, event: str, vehicle: int | None = None, detail: str = "", t: float | None = None) -> None:
        t = time.monotonic() - self.t0 if t is None else t
        self._write({"type": "event", "t": t, "event": event, "vehicle": vehicle, "detail": detail})

    def close(self) -> None:
        if self._file is not None:
            f, self._file = self._file, None
            with contextlib.suppress(OSError):
                f.close()


def _clean(obj: Any) -> Any:
    """JSON has no NaN: a non-finite number (a solver's NaN cost, say) is written as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        v = obj.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


@dataclass
class FlightLog:
    """A controller log read back as arrays (NaN where a vehicle was missing)."""

    header: dict[str, Any]
    t: np.ndarray
    measured: np.ndarray  # (T, n, 8)
    desired: np.ndarray  # (T, n, 8)
    u: np.ndarray  # (T, n, 6)
    truth: np.ndarray | None
    ticks: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ids(self) -> list[int]:
        return list(self.header["ids"])


class FlightLogError(ValueError):
    """A file that is not a controller log (named in the message)."""


def _records(path: Path) -> Iterator[dict[str, Any]]:
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.readlines()
    except UnicodeDecodeError:
        raise FlightLogError(f"{path}: not a controller log (not UTF-8 text)") from None
    for i, line in enumerate(lines):
        try:
            yield json.loads(line)
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:
                return  # a crash mid-write: the last line may be cut short
            raise FlightLogError(f"{path}: line {i + 1} is not JSON ({exc.msg})") from None


def _array(rows: list, n: int, width: int) -> np.ndarray:
    out = np.full((len(rows), n, width), np.nan)
    for k, row in enumerate(rows):
        if row is None:
            continue
        for i, v in enumerate(row):
            if v is not None:
                out[k, i] = v
    return out


def read_flight_log(path: str | Path) -> FlightLog:
    path = Path(path)
    if not path.is_file():
        raise FlightLogError(f"{path}: no such log file")
    records = list(_records(path))
    if not records or records[0].get("type") != "header":
        raise FlightLogError(f"{path}: not a controller log (no header line)")
    header = records[0]
    n = len(header["ids"])
    ticks = [r for r in records if r.get("type") == "tick"]
    events = [r for r in records if r.get("type") == "event"]
    has_truth = any(r.get("truth") for r in ticks)
    return FlightLog(
        header=header,
        t=np.array([r["t"] for r in ticks], float),
        measured=_array([r.get("measured") for r in ticks], n, 8),
        desired=_array([r.get("desired") for r in ticks], n, 8),
        u=_array([r.get("u") for r in ticks], n, 6),
        truth=_array([r.get("truth") for r in ticks], n, 8) if has_truth else None,
        ticks=ticks,
        events=events,
    )
