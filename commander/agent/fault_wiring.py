"""Where an agent's exchange faults come from and when their cut windows start.

The faults (commander.agent.exchange_faults) are the mission's ``exchange_faults`` section, or a
file given to `swarm agent --exchange-faults FILE` / `swarm demo --distributed
--exchange-faults FILE` (the section's fields, or a file with an ``exchange_faults`` section),
which replaces it. A cut window counts from the mission epoch: the solver process, which owns
the fault layer, hears the ground station's epoch command itself on its own Zenoh session
(until then the windows count from when the layer was made).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import yaml

from .exchange_faults import ExchangeFaultError, ExchangeFaults, ReceiveFaults
from .ground import BadCommand, command_key, decode_command

log = logging.getLogger(__name__)


def load_faults(path: str | Path) -> ExchangeFaults:
    """The faults in YAML file ``path``; ExchangeFaultError naming the file and the field."""
    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ExchangeFaultError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ExchangeFaultError(f"{p}: not YAML: {str(exc).splitlines()[0]}") from None
    if isinstance(raw, dict) and "exchange_faults" in raw:
        raw = raw["exchange_faults"]
    return ExchangeFaults.from_mapping(raw, f"{p}: exchange_faults")


def check_vehicles(faults: ExchangeFaults, ids: Any, where: str) -> None:
    unknown = sorted({c.vehicle for c in faults.cut} - set(ids))
    if unknown:
        raise ExchangeFaultError(f"{where}: cut: vehicle {unknown[0]} is not in the mission")


class EpochFollower:
    """Sets ``faults.epoch`` to the mission epoch of the ground station's commands on ``session``."""

    def __init__(self, session: Any, mission: str, faults: ReceiveFaults) -> None:
        self.faults = faults
        self._sub = session.declare_subscriber(command_key(mission), self._sample)

    def _sample(self, sample: Any) -> None:  # (a Zenoh thread: one float assignment)
        try:
            cmd = decode_command(sample.payload.to_bytes())
        except BadCommand:
            return  # (the main process's listener names it)
        if cmd.action in ("epoch", "start") and cmd.epoch is not None and cmd.epoch != self.faults.epoch:
            self.faults.epoch = cmd.epoch
            log.info("exchange faults: cut windows count from the mission epoch %.3f", cmd.epoch)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # (a closed session undeclared it)
            pass


def receive_faults(session: Any, mission: str, me: int, faults: ExchangeFaults | None
                   ) -> tuple[ReceiveFaults | None, EpochFollower | None]:
    """Agent ``me``'s fault layer (None without active faults) and what keeps its epoch."""
    if faults is None or not faults.active:
        return None, None
    rf = ReceiveFaults(faults, me)
    log.info("vehicle %d: exchange faults on received plans: delay %g s, jitter %g s, loss %g, cut %s, "
             "seed %d", me, faults.delay, faults.jitter, faults.loss,
             [(c.vehicle, c.start, c.end) for c in faults.cut] or "none", faults.seed)
    return rf, (EpochFollower(session, mission, rf) if faults.cut else None)


def counts(rf: ReceiveFaults | None) -> dict[str, int] | None:
    """For agent.json: plans received, lost, cut off, and delivered late (all the others, with a delay)."""
    if rf is None:
        return None
    c = rf.counts()
    late = rf.faults.delay > 0 or rf.faults.jitter > 0
    return {**c, "delayed": c["received"] - c["lost"] - c["cut"] if late else 0}
