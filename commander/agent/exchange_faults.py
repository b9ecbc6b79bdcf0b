"""Faults on an agent's plan receive path: delay, loss, a neighbour cut off.

The distributed Net-MPC must hold up when the exchange between companion computers is late or
lossy. The same rules serve the real Zenoh exchange (``PlanExchange(faults=...)``) and the
in-process simulated one, so what a test shows on one holds for the other. A fault decides, for
each plan that reaches this agent, when it becomes visible (its receive time plus a delay) or
that it is lost; nothing is re-sent, as in Zenoh's best-effort, drop-on-congestion publishers.
Each agent draws from its own seeded stream, so a run is reproducible.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

_FIELDS = ("delay", "jitter", "loss", "cut", "seed")


class ExchangeFaultError(ValueError):
    """A malformed fault section; the text is ``<where>: <field>: <problem>``."""


@dataclass(frozen=True)
class Cut:
    """Plans from ``vehicle`` are lost from ``start`` to ``end`` s after the epoch."""

    vehicle: int
    start: float = 0.0
    end: float = math.inf


@dataclass(frozen=True)
class ExchangeFaults:
    """Faults on every plan an agent receives (the mission's ``exchange_faults`` section)."""

    delay: float = 0.0  # s added to every received plan
    jitter: float = 0.0  # s, a further delay drawn uniformly from [0, jitter]
    loss: float = 0.0  # probability that a plan is lost
    cut: tuple[Cut, ...] = ()  # neighbours cut off, each over a window since the epoch
    seed: int = 0

    @property
    def active(self) -> bool:
        return bool(self.delay or self.jitter or self.loss or self.cut)

    @classmethod
    def from_mapping(cls, raw: Any, where: str = "exchange_faults") -> ExchangeFaults:
        """Parse ``{delay, jitter, loss, cut: [{vehicle, start, end}], seed}``."""
        if raw is None:
            return cls()
        if not isinstance(raw, Mapping):
            raise ExchangeFaultError(f"{where}: expected a mapping of {', '.join(_FIELDS)}")
        unknown = sorted(set(map(str, raw)) - set(_FIELDS))
        if unknown:
            raise ExchangeFaultError(f"{where}: {unknown[0]}: unknown field (known: {', '.join(_FIELDS)})")
        kw: dict[str, Any] = {}
        for key in ("delay", "jitter"):
            if key in raw:
                kw[key] = _number(raw[key], f"{where}: {key}", lo=0.0, unit="s")
        if "loss" in raw:
            kw["loss"] = _number(raw["loss"], f"{where}: loss", lo=0.0, hi=1.0)
        if "seed" in raw:
            if isinstance(raw["seed"], bool) or not isinstance(raw["seed"], int):
                raise ExchangeFaultError(f"{where}: seed: expected an integer, got {raw['seed']!r}")
            kw["seed"] = raw["seed"]
        if "cut" in raw:
            cuts = _list(raw["cut"], f"{where}: cut")
            kw["cut"] = tuple(_cut(c, f"{where}: cut[{k}]") for k, c in enumerate(cuts))
        return cls(**kw)


def _list(v: Any, where: str) -> list[Any]:
    if not isinstance(v, list):
        raise ExchangeFaultError(f"{where}: expected a list, got {type(v).__name__}")
    return v


def _number(v: Any, where: str, lo: float, hi: float = math.inf, unit: str = "") -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        unit = f" in {unit}" if unit else ""
        raise ExchangeFaultError(f"{where}: expected a finite number{unit}, got {v!r}")
    if not lo <= v <= hi:
        raise ExchangeFaultError(f"{where}: {v} outside [{lo:g}, {hi:g}]")
    return float(v)


def _cut(raw: Any, where: str) -> Cut:
    if not isinstance(raw, Mapping) or "vehicle" not in raw:
        raise ExchangeFaultError(f"{where}: expected {{vehicle: ID, start: s, end: s}}")
    unknown = sorted(set(map(str, raw)) - {"vehicle", "start", "end"})
    if unknown:
        raise ExchangeFaultError(f"{where}: {unknown[0]}: unknown field (known: vehicle, start, end)")
    vehicle = raw["vehicle"]
    if isinstance(vehicle, bool) or not isinstance(vehicle, int) or not 1 <= vehicle <= 255:
        raise ExchangeFaultError(f"{where}: vehicle: expected a system id 1..255, got {vehicle!r}")
    start = _number(raw.get("start", 0.0), f"{where}: start", lo=0.0, unit="s")
    end = math.inf if raw.get("end") is None else _number(raw["end"], f"{where}: end", lo=0.0, unit="s")
    if end <= start:
        raise ExchangeFaultError(f"{where}: end: {end:g} s is not after start {start:g} s")
    return Cut(vehicle, start, end)


class ReceiveFaults:
    """One agent's draw of ``faults``: ``admit`` says when a received plan becomes visible.

    ``epoch`` (wall-clock s) is when the cut windows count from: the mission epoch the ground
    station gives, else the time this object is made. Counts are kept for the agent's log."""

    def __init__(self, faults: ExchangeFaults, me: int, epoch: float | None = None) -> None:
        self.faults = faults
        self.epoch = time.time() if epoch is None else epoch
        self._rng = random.Random(f"{faults.seed}/{me}")
        self.received = self.lost = self.cut = 0

    def admit(self, sender: int, now: float) -> float | None:
        """The time a plan from ``sender`` received at ``now`` is delivered; None if it is lost."""
        self.received += 1
        f = self.faults
        since = now - self.epoch
        if any(c.vehicle == sender and c.start <= since < c.end for c in f.cut):
            self.cut += 1
            return None
        if f.loss and self._rng.random() < f.loss:
            self.lost += 1
            return None
        return now + f.delay + (self._rng.uniform(0.0, f.jitter) if f.jitter else 0.0)

    def counts(self) -> dict[str, int]:
        return {"received": self.received, "lost": self.lost, "cut": self.cut}


__all__ = ["Cut", "ExchangeFaultError", "ExchangeFaults", "ReceiveFaults"]
