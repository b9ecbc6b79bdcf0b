"""One Net-MPC control tick from telemetry snapshots, with staleness rules and a deadline.

This is the numeric core of the control loop, kept free of sockets: the runner hands it what
the links last heard, it returns the setpoints. The solve runs in a worker *process* so the
event loop (telemetry, setpoint streaming, heartbeats) never stalls and the two do not share
one interpreter lock: with 50 vehicles the MAVLink parsing held it about half the time and a
14 ms solve took 40-170 ms on a worker thread. A solve that misses its deadline yields a hold
and is counted (DESIGN section 7).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from commander import dq
from commander.netmpc import NetMpc, TickResult
from commander.solver_process import SolverLost, SolverProcess

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Snapshot:
    """What the commander last heard from one vehicle (world ENU)."""

    pose: np.ndarray | None  # vec8 unit DQ
    velocity: np.ndarray | None  # (3,) m/s
    yaw_rate: float = 0.0
    age: float = float("inf")  # s since the pose was measured


@dataclass(frozen=True)
class StalePolicy:
    predict: float = 0.5  # s: past this age a vehicle is predicted from its last state
    drop: float = 1.5  # s: past this age it leaves the problem (the others re-solve)


@dataclass
class TickOutcome:
    setpoints: dict[int, tuple[np.ndarray, float]]  # sysid -> (v_enu (3,), yaw_rate)
    result: TickResult | None
    poses: np.ndarray  # (n,8) poses fed to the solver (NaN rows = dropped)
    deadline_miss: bool
    dropped: list[int] = field(default_factory=list)
    predicted: list[int] = field(default_factory=list)
    wall_time: float = 0.0


def estimate_now(snapshots: list[Snapshot], policy: StalePolicy,
                 lookahead: float = 0.0) -> tuple[np.ndarray, list[str]]:
    """Bring snapshots to the moment their setpoints will act: compensate the telemetry's age
    and the solve still to come, predict stale data, drop dead. Returns (len, 8) poses (NaN
    rows: none) and each one's state: "fresh", "predicted", "dropped" or "missing".

    Telemetry is up to one stream period old when the tick runs, and the new setpoint leaves
    only after the solve; until then the vehicle keeps flying at its measured velocity. Moving
    the pose forward by both removes that lag (its error grows with speed, not with Ts). One
    batched DQ step for all vehicles: this runs between telemetry and setpoint.
    """
    m = len(snapshots)
    nan8, nan3 = np.full(8, np.nan), np.full(3, np.nan)
    pose = np.array([nan8 if s.pose is None else s.pose for s in snapshots], float).reshape(m, 8)
    vel = np.array([nan3 if s.velocity is None else s.velocity for s in snapshots], float).reshape(m, 3)
    age = np.array([s.age for s in snapshots], float)
    yaw_rate = np.array([s.yaw_rate for s in snapshots], float)
    heard = np.all(np.isfinite(pose), axis=1)
    keep = heard & (age <= policy.drop)
    fresh = np.where(age > policy.predict, "predicted", "fresh")
    states = np.where(~heard, "missing", np.where(~keep, "dropped", fresh)).tolist()
    poses = np.where(keep[:, None], pose, np.nan)
    dt = np.where(keep, np.minimum(age, policy.drop) + lookahead, 0.0)
    u = np.zeros((m, 6))
    moving = keep & np.all(np.isfinite(vel), axis=1)
    u[moving, 2] = yaw_rate[moving]
    u[moving, 3:] = vel[moving]
    move = np.isfinite(poses[:, 0]) & (dt > 0) & np.any(u != 0, axis=1)
    if move.any():
        # exp(dt xi / 2): the step over dt of the twist u is the step over 1 s of dt u
        poses[move] = dq.step(poses[move], u[move] * dt[move, None], 1.0)
    return poses, states


class ControlTick:
    """Owns the Net-MPC and the solver process that solves it (commander.solver_process: a
    copy of ``mpc`` made before the first solve), one tick at a time."""

    def __init__(self, mpc: NetMpc, ids: list[int], deadline: float, policy: StalePolicy | None = None):
        self.mpc = mpc
        self.ids = list(ids)
        self.deadline = deadline
        self.policy = policy or StalePolicy()
        self.deadline_misses = 0
        self._proc = SolverProcess(mpc)
        self._recent: collections.deque[float] = collections.deque(maxlen=10)  # solve times, s

    def _call(self, name: str, *args: Any) -> asyncio.Future:
        """NetMpc.<name>(*args) in the solver process."""
        if self._proc.lost:  # replaced lazily: the tick that found it dead held instead
            self._restart()
        fut = self._proc.call(name, *args)
        # a late answer (deadline passed) or a lost process is logged where it matters: the
        # future is looked at here so that asyncio does not report it as never retrieved
        fut.add_done_callback(lambda f: f.cancelled() or f.exception())
        return fut

    def _restart(self) -> None:
        """A dead solver process is replaced by a fresh one (cold: its first solve rebuilds)."""
        log.error("Net-MPC solver process lost: starting a new one, holding meanwhile")
        self._proc.close()
        self._proc = SolverProcess(self.mpc)

    @property
    def lookahead(self) -> float:
        """Expected time from tick start to setpoint out: the median of recent solves."""
        return float(np.median(self._recent)) if self._recent else 0.0

    def gather(self, snapshots: dict[int, Snapshot]) -> tuple[np.ndarray, list[int], list[int]]:
        poses, states = estimate_now([snapshots.get(sysid, Snapshot(None, None)) for sysid in self.ids],
                                     self.policy, self.lookahead)
        dropped = [sysid for sysid, st in zip(self.ids, states) if st in ("missing", "dropped")]
        predicted = [sysid for sysid, st in zip(self.ids, states) if st == "predicted"]
        return poses, dropped, predicted

    async def run(
        self, snapshots: dict[int, Snapshot], x_ref: np.ndarray, u_ref: np.ndarray, t: float
    ) -> TickOutcome:
        start = time.perf_counter()
        poses, dropped, predicted = self.gather(snapshots)
        hold = {sysid: (np.zeros(3), 0.0) for sysid in self.ids if sysid not in dropped}
        if self._proc.busy:
            # the previous solve is still running past its deadline: do not queue another
            self.deadline_misses += 1
            return TickOutcome(hold, None, poses, True, dropped, predicted, time.perf_counter() - start)
        if len(dropped) == len(self.ids):
            return TickOutcome({}, None, poses, False, dropped, predicted, time.perf_counter() - start)
        try:
            # shielded: on a deadline the solve goes on in the solver, and busy still says so
            result = await asyncio.wait_for(asyncio.shield(self._call("tick", poses, x_ref, u_ref, t)),
                                            self.deadline)
            self._recent.append(time.perf_counter() - start)
        except SolverLost as exc:
            log.error("Net-MPC solver process lost (%s): holding", exc)
            return TickOutcome(hold, None, poses, False, dropped, predicted, time.perf_counter() - start)
        except asyncio.TimeoutError:
            self.deadline_misses += 1
            log.warning("Net-MPC missed its %.0f ms deadline: holding", self.deadline * 1e3)
            return TickOutcome(hold, None, poses, True, dropped, predicted, time.perf_counter() - start)
        except Exception as exc:  # tick() promises not to raise; a bug must still not stop the loop
            log.error("Net-MPC raised %r: holding", exc)
            return TickOutcome(hold, None, poses, False, dropped, predicted, time.perf_counter() - start)
        if not result.ok:
            return TickOutcome(hold, result, poses, False, dropped, predicted, time.perf_counter() - start)
        setpoints = {
            sysid: (np.asarray(result.u[i, 3:6], float), float(result.u[i, 2]))
            for i, sysid in enumerate(self.ids)
            if result.active[i]
        }
        return TickOutcome(setpoints, result, poses, False, dropped, predicted, time.perf_counter() - start)

    def prepare(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """Queue the next tick's preparation phase (NetMpc.prepare) on the solver: it runs in the
        idle rest of the period, so the next ``run`` with these references only pays for the
        feedback phase between telemetry and setpoint. Not awaited; a failure only means the
        next tick solves in full."""
        if self._proc.busy:
            return  # a solve past its deadline still holds the solver
        self._call("prepare", x_ref, u_ref)

    async def warm_up(self, snapshots: dict[int, Snapshot], x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """First solve without a deadline: builds (and caches) the problem before flight needs it."""
        poses, _, _ = self.gather(snapshots)
        await self._call("tick", poses, x_ref, u_ref, 0.0)

    @property
    def worker_pid(self) -> int | None:
        return self._proc.pid

    def worker_cpu_time(self) -> float:
        """CPU seconds used so far by the solver process (Linux /proc only)."""
        return self._proc.cpu_time()

    def close(self) -> None:
        self._proc.close()
