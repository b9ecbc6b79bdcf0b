"""The soak's fault schedule: a YAML file in the missions' style, drawn into timed events by a seed.

A schedule says which faults happen and how big they may be; the seed decides when, to which
vehicle, and how big each one is within its range, so one seed always gives the same events::

    name: soak
    seed: 1
    window: {start: 120, end: -90}   # s of mission time; a negative end counts back from its end
    max_concurrent: 2                # faults under way at once, swarm-wide (recovery included)
    guard: 10                        # s after a fault's end before its vehicle takes another
    link: {latency: 0.02, loss: 0.01}   # every link, the whole flight
    faults:
      - {kind: link_drop, count: 4, duration: [1, 10]}
      - {kind: battery, level: 0.18, vehicle: 5, at: 400}

A number is fixed, ``[low, high]`` is drawn uniformly. Every problem is one ScheduleError,
``<file>: <field>: <problem>``, the field a dotted path (``faults[2].loss``), as for missions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from commander.mission import MissionError
from commander.yaml_fields import Fields, read_yaml

# kind -> {parameter: (required, low bound, high bound, unit)}; bounds are inclusive
KINDS: dict[str, dict[str, tuple[bool, float, float, str]]] = {
    "link_drop": {"duration": (True, 0.05, 600.0, "s")},
    "loss_burst": {"duration": (True, 0.05, 600.0, "s"), "loss": (True, 0.0, 1.0, "probability")},
    "latency_spike": {"duration": (True, 0.05, 600.0, "s"), "latency": (True, 0.0, 5.0, "s")},
    "gps_drift": {"duration": (True, 0.05, 600.0, "s"), "offset": (True, 0.0, 100.0, "m")},
    "death": {},
    "battery": {"level": (False, 0.0, 1.0, "fraction")},
    "refuse_rearm": {},
}
PERMANENT = ("death", "battery")  # the vehicle leaves the mission for good
INSTANT = ("refuse_rearm",)  # no effect in flight: it shows when the swarm is relaunched
DEFAULT_LEVEL = 0.18  # battery left after the failure (the mission's low_battery at 20 % follows)
_TRIES = 5000


class ScheduleError(MissionError):
    """A schedule file problem: ``<file>: <field>: <problem>``."""


class _SCtx(Fields):
    def fail(self, path: str, problem: str) -> ScheduleError:
        return ScheduleError(f"{self.source}: {path or '<top>'}: {problem}")


@dataclass(frozen=True)
class Entry:
    """One line of ``faults``: ``count`` events of ``kind``; each parameter a (low, high) range."""

    kind: str
    count: int = 1
    vehicle: int | None = None
    at: float | None = None
    params: Mapping[str, tuple[float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class Schedule:
    source: str
    name: str
    seed: int
    window: tuple[float, float]  # (start, end); end <= 0 counts back from the mission's end
    max_concurrent: int
    guard: float
    link: Mapping[str, float]
    entries: tuple[Entry, ...]

    def span(self, length: float) -> tuple[float, float]:
        """The window in seconds of a mission ``length`` s long."""
        start, end = self.window
        return start, (length + end if end <= 0 else end)


@dataclass(frozen=True)
class SoakEvent:
    """One fault as it will be played: on ``vehicle`` from ``at`` (s of mission time) for
    ``duration`` (0: a moment, or for good); ``value`` is its size (loss probability, latency s,
    GPS offset m, battery fraction), ``direction`` the GPS drift's (east, north) unit vector."""

    name: str  # kind#k, numbered per kind in time order
    kind: str
    vehicle: int
    at: float
    duration: float = 0.0
    value: float | None = None
    direction: tuple[float, float] | None = None

    @property
    def end(self) -> float:
        return math.inf if self.kind in PERMANENT else self.at + self.duration

    def describe(self) -> str:
        size = {"loss_burst": lambda v: f"{v:.0%} loss", "latency_spike": lambda v: f"{v * 1e3:.0f} ms",
                "gps_drift": lambda v: f"{v:.2f} m", "battery": lambda v: f"{v:.0%} left"}
        bits = [f"vehicle {self.vehicle}", f"at {self.at:.1f} s"]
        if self.duration:
            bits.append(f"for {self.duration:.1f} s")
        if self.value is not None and self.kind in size:
            bits.append(size[self.kind](self.value))
        return ", ".join(bits)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "vehicle": self.vehicle, "at": self.at,
                "duration": self.duration, "value": self.value,
                "direction": list(self.direction) if self.direction else None}


# ------------------------------------------------------------------------ loading
_TOP = ("name", "seed", "window", "max_concurrent", "guard", "link", "faults")


def load_schedule(path: str | Path) -> Schedule:
    """Read and validate a schedule file (ScheduleError names the file and the field)."""
    p = Path(path)
    try:
        data = read_yaml(p)
    except ScheduleError:
        raise
    except MissionError as exc:  # the file's YAML itself
        raise ScheduleError(str(exc)) from None
    return parse_schedule(data, str(p))


def parse_schedule(data: Any, source: str = "<schedule>") -> Schedule:
    ctx = _SCtx(source)
    if data is None:
        raise ctx.fail("", "the file is empty")
    top = ctx.section(data, "", _TOP, required=("faults",))
    name = ctx.string(top, "name", "", default=Path(source).stem)
    seed = ctx.integer(top, "seed", "", default=0, ge=0)
    w = ctx.section(top.get("window"), "window", ("start", "end"))
    start = ctx.number(w, "start", "window", 0.0, ge=0)
    end = ctx.number(w, "end", "window", 0.0)
    if end > 0 and end <= start:
        raise ctx.fail("window.end", f"must be after window.start ({start:g} s), got {end:g}")
    max_concurrent = ctx.integer(top, "max_concurrent", "", default=2, ge=1)
    guard = ctx.number(top, "guard", "", 10.0, ge=0)
    lk = ctx.section(top.get("link"), "link", ("latency", "loss"))
    link = {"latency": ctx.number(lk, "latency", "link", 0.0, ge=0),
            "loss": ctx.number(lk, "loss", "link", 0.0, ge=0)}
    if link["loss"] > 1:
        raise ctx.fail("link.loss", f"must be a probability in [0, 1], got {link['loss']:g}")
    items = ctx.listof(top["faults"], "faults")
    if not items:
        raise ctx.fail("faults", "needs at least one fault")
    entries = tuple(_entry(ctx, item, f"faults[{k}]") for k, item in enumerate(items))
    return Schedule(source, name, seed, (start, end), max_concurrent, guard, link, entries)


def _entry(ctx: _SCtx, item: Any, path: str) -> Entry:
    if not isinstance(item, Mapping) or "kind" not in item:
        raise ctx.fail(path, f"must be a mapping with a kind (one of {', '.join(KINDS)})")
    kind = ctx.string(item, "kind", path, choices=tuple(KINDS))
    spec = KINDS[kind]
    d = ctx.section(item, path, ("kind", "count", "vehicle", "at", *spec))
    count = ctx.integer(d, "count", path, default=1, ge=1)
    vehicle = ctx.integer(d, "vehicle", path, default=None, ge=1) if d.get("vehicle") is not None else None
    at = ctx.number(d, "at", path, None, ge=0, allow_none=True)
    if at is not None and count > 1:
        raise ctx.fail(f"{path}.at", f"a fixed time needs count 1, got count {count}")
    if kind in PERMANENT + INSTANT and count > 1 and vehicle is not None:
        raise ctx.fail(f"{path}.count", f"{kind} happens once per vehicle: one vehicle, count {count}")
    params: dict[str, tuple[float, float]] = {}
    for key, (required, lo, hi, unit) in spec.items():
        if key not in d:
            if required:
                raise ctx.fail(f"{path}.{key}", f"missing required field ({unit}, a number or [low, high])")
            params[key] = (DEFAULT_LEVEL, DEFAULT_LEVEL)
            continue
        params[key] = _range(ctx, d[key], f"{path}.{key}", lo, hi, unit)
    return Entry(kind, count, vehicle, at, params)


def _range(ctx: _SCtx, v: Any, path: str, lo: float, hi: float, unit: str) -> tuple[float, float]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        a = b = float(v)
    elif isinstance(v, Sequence) and not isinstance(v, (str, bytes)) and len(v) == 2:
        a, b = ctx.vector(v, path, size=2)
        if a > b:
            raise ctx.fail(path, f"[low, high] needs low <= high, got [{a:g}, {b:g}]")
    else:
        raise ctx.fail(path, f"must be a number or [low, high] ({unit}), got {v!r}")
    if not (math.isfinite(a) and math.isfinite(b)) or a < lo or b > hi or (unit == "s" and a <= 0):
        raise ctx.fail(path, f"must be within [{lo:g}, {hi:g}] {unit}, got {v!r}")
    return a, b


# ------------------------------------------------------------------------ drawing
@dataclass
class _Slot:
    kind: str
    entry: int  # index in schedule.entries
    vehicle: int | None
    at: float | None
    duration: float
    value: float | None
    direction: tuple[float, float] | None


def draw(schedule: Schedule, vehicles: Sequence[int], length: float, seed: int | None = None,
         *, low_battery: float | None = None) -> list[SoakEvent]:
    """The schedule's events for a mission of ``length`` s with ``vehicles`` (sysids), in time
    order; the same for the same seed (``seed`` or the schedule's). ``low_battery``: the mission's
    failsafe.low_battery_percent / 100, which a battery failure must go below."""
    ctx = _SCtx(schedule.source)
    ids = list(vehicles)
    t_lo, t_hi = schedule.span(length)
    if t_hi <= t_lo:
        raise ctx.fail("window", f"[{t_lo:g}, {t_hi:g}] s is empty in a {length:g} s mission")
    rng = np.random.default_rng(schedule.seed if seed is None else seed)
    slots: list[_Slot] = []
    permanent = 0
    for k, e in enumerate(schedule.entries):
        path = f"faults[{k}]"
        if e.vehicle is not None and e.vehicle not in ids:
            raise ctx.fail(f"{path}.vehicle", f"vehicle {e.vehicle} is not in the mission (vehicles {ids})")
        if e.at is not None and not t_lo <= e.at <= t_hi:
            raise ctx.fail(f"{path}.at", f"{e.at:g} s is outside the window [{t_lo:g}, {t_hi:g}] s")
        if e.kind == "battery" and low_battery is not None and e.params["level"][1] >= low_battery:
            raise ctx.fail(f"{path}.level", f"{e.params['level'][1]:g} is not below the mission's low "
                                            f"battery threshold {low_battery:g}: no failsafe would follow")
        for _ in range(e.count):
            dur = _pick(rng, e.params.get("duration"))
            val = None
            for key in ("loss", "latency", "offset", "level"):
                if key in e.params:
                    val = _pick(rng, e.params[key])
            direction = None
            if e.kind == "gps_drift":
                a = float(rng.uniform(0.0, 2 * math.pi))
                direction = (math.cos(a), math.sin(a))
            slots.append(_Slot(e.kind, k, e.vehicle, e.at, dur or 0.0, val, direction))
            permanent += e.kind in PERMANENT
    if permanent + schedule.max_concurrent >= len(ids):
        raise ctx.fail("max_concurrent", f"{permanent} vehicles leave for good and {schedule.max_concurrent} "
                                         f"may be faulted at once: {len(ids)} vehicles leave none flying "
                                         f"(fly more vehicles, or lower max_concurrent)")
    for s in slots:
        if s.kind not in PERMANENT + INSTANT and t_lo + s.duration > t_hi:
            raise ctx.fail(f"faults[{s.entry}].duration", f"{s.duration:.3g} s does not fit in the window "
                                                         f"[{t_lo:g}, {t_hi:g}] s")
    # the fixed ones first, then those that leave for good, then the longest first
    order = sorted(range(len(slots)), key=lambda i: (slots[i].at is None or slots[i].vehicle is None,
                                                     slots[i].kind not in PERMANENT, -slots[i].duration))
    placed: list[SoakEvent] = []
    for i in order:
        s = slots[i]
        ev = _place(rng, s, ids, placed, (t_lo, t_hi), schedule)
        if ev is None:
            raise ctx.fail(f"faults[{s.entry}]", f"cannot place this {s.kind} in the window [{t_lo:g}, "
                                                 f"{t_hi:g}] s with {len(ids)} vehicles, max_concurrent "
                                                 f"{schedule.max_concurrent} and guard {schedule.guard:g} s "
                                                 f"(widen the window, or fewer or shorter faults)")
        placed.append(ev)
    placed.sort(key=lambda e: (e.at, e.vehicle))
    counts: dict[str, int] = {}
    out = []
    for e in placed:
        counts[e.kind] = counts.get(e.kind, 0) + 1
        out.append(SoakEvent(f"{e.kind}#{counts[e.kind]}", e.kind, e.vehicle, e.at, e.duration, e.value,
                             e.direction))
    return out


def _pick(rng: np.random.Generator, r: tuple[float, float] | None) -> float | None:
    if r is None:
        return None
    return float(r[0]) if r[0] == r[1] else float(rng.uniform(r[0], r[1]))


def _busy(e: SoakEvent, guard: float) -> tuple[float, float]:
    """When ``e`` keeps its vehicle (and the swarm's concurrency) busy: its span and the recovery
    after it; a permanent fault's vehicle for good, the swarm for ``guard``."""
    if e.kind in INSTANT:
        return e.at, e.at
    return e.at, e.at + e.duration + guard


def _place(rng: np.random.Generator, s: _Slot, ids: list[int], placed: list[SoakEvent],
           window: tuple[float, float], sch: Schedule) -> SoakEvent | None:
    t_lo, t_hi = window
    gone = {e.vehicle for e in placed if e.kind in PERMANENT}
    refusing = {e.vehicle for e in placed if e.kind in INSTANT}
    for _ in range(_TRIES):
        v = s.vehicle if s.vehicle is not None else ids[int(rng.integers(len(ids)))]
        latest = t_hi if s.kind in PERMANENT + INSTANT else t_hi - s.duration
        at = s.at if s.at is not None else float(rng.uniform(t_lo, latest))
        ev = SoakEvent(s.kind, s.kind, v, round(at, 1), round(s.duration, 1), s.value, s.direction)
        if s.kind in INSTANT:  # a survivor that does not refuse already
            if v in gone or v in refusing:
                continue
            return ev
        if s.kind in PERMANENT and (v in gone or v in refusing):
            continue
        a, b = _busy(ev, sch.guard)
        mine = [e for e in placed if e.vehicle == v and e.kind not in INSTANT]
        if any(_overlap((a, math.inf if s.kind in PERMANENT else b), _vehicle_span(e, sch.guard))
               for e in mine):
            continue
        if _concurrency(placed, (a, b), sch.guard) >= sch.max_concurrent:
            continue
        return ev
    return None


def _vehicle_span(e: SoakEvent, guard: float) -> tuple[float, float]:
    a, b = _busy(e, guard)
    return (a, math.inf) if e.kind in PERMANENT else (a, b)


def _overlap(x: tuple[float, float], y: tuple[float, float]) -> bool:
    return x[0] < y[1] and y[0] < x[1]


def _concurrency(placed: list[SoakEvent], span: tuple[float, float], guard: float) -> int:
    """The most faults under way at one moment of ``span`` (their recovery included)."""
    spans = [_busy(e, guard) for e in placed if e.kind not in INSTANT]
    points = [span[0]] + [a for a, _ in spans if span[0] <= a < span[1]]
    return max((sum(1 for a, b in spans if a <= t < b) for t in points), default=0)
