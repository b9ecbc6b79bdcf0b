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
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from commander import dq
from commander.netmpc import NetMpc, TickResult
from commander.netmpc.core import sigma_cap
from commander.solver_process import SOLVER_RT_PRIORITY, SolverLost, SolverProcess, Then

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Snapshots:
    """What the commander last heard from its vehicles, read at one instant (world ENU): one
    row per id, NaN where nothing was heard (age inf). Arrays, not one object per vehicle:
    this is read between telemetry and setpoint."""

    ids: tuple[int, ...]
    pose: np.ndarray  # (m, 8) unit DQs
    velocity: np.ndarray  # (m, 3) m/s
    age: np.ndarray  # (m,) s since each pose was measured
    yaw_rate: np.ndarray | None = None  # (m,) rad/s; None: not measured (0)
    # (m, 3) m: the autopilots' own position standard deviations along east, north, up (NaN:
    # not reported); None: none reports one. The separation margin (NetMpc.tick's position_sigma)
    sigma: np.ndarray | None = None

    def select(self, ids: Sequence[int]) -> Snapshots:
        """The rows of ``ids`` in that order (ids not here: nothing heard)."""
        row = {sysid: i for i, sysid in enumerate(self.ids)}
        idx = np.array([row.get(sysid, -1) for sysid in ids], int)
        have = idx >= 0
        take = np.where(have, idx, 0)

        def pick(a: np.ndarray, missing: float) -> np.ndarray:
            out = a[take] if len(a) else np.zeros((len(ids), *a.shape[1:]))
            out[~have] = missing
            return out

        yaw_rate = None if self.yaw_rate is None else pick(self.yaw_rate, 0.0)
        sigma = None if self.sigma is None else pick(self.sigma, np.nan)
        return Snapshots(tuple(ids), pick(self.pose, np.nan), pick(self.velocity, np.nan),
                         pick(self.age, np.inf), yaw_rate, sigma)


Setpoints = dict[int, tuple[tuple[float, float, float], float]]  # sysid -> (v_enu, yaw_rate)


class Hold(tuple):
    """A setpoint that is a hold, not a command: ((0, 0, 0), 0) like any zero velocity, but told
    apart where a zero input is not a hold (the attitude mode's zero acceleration keeps the
    velocity; a hold must be PX4's velocity hold)."""


HOLD = Hold(((0.0, 0.0, 0.0), 0.0))


@dataclass(frozen=True)
class StalePolicy:
    predict: float = 0.5  # s: past this age a vehicle is predicted from its last state
    drop: float = 1.5  # s: past this age it leaves the problem (the others re-solve)


@dataclass
class TickOutcome:
    setpoints: Setpoints
    result: TickResult | None
    poses: np.ndarray  # (n,8) poses fed to the solver (NaN rows = dropped)
    deadline_miss: bool
    dropped: list[int] = field(default_factory=list)
    predicted: list[int] = field(default_factory=list)
    wall_time: float = 0.0
    acted: bool = False  # its setpoints went to ``submit``'s ``act`` when the answer was read
    note: str = ""  # why it held without an answer ("solver restarting", "solver lost")


@dataclass
class Submitted:
    """A tick handed to the solver (ControlTick.submit), or decided without it (``outcome``)."""

    start: float  # perf_counter at submit
    poses: np.ndarray
    dropped: list[int]
    predicted: list[int]
    hold: Setpoints
    solve: asyncio.Future | None = None
    outcome: TickOutcome | None = None  # decided without the solver, or on its answer's arrival


def estimate_now(snapshots: Snapshots, policy: StalePolicy,
                 lookahead: float = 0.0) -> tuple[np.ndarray, list[str]]:
    """Bring snapshots to the moment their setpoints will act: compensate the telemetry's age
    and the solve still to come, predict stale data, drop dead. Returns (len, 8) poses (NaN
    rows: none) and each one's state: "fresh", "predicted", "dropped" or "missing".

    Telemetry is up to one stream period old when the tick runs, and the new setpoint leaves
    only after the solve; until then the vehicle keeps flying at its measured velocity. Moving
    the pose forward by both removes that lag (its error grows with speed, not with Ts). One
    batched DQ step for all vehicles: this runs between telemetry and setpoint.
    """
    pose, vel, age = snapshots.pose, snapshots.velocity, snapshots.age
    m = len(age)
    yaw_rate = np.zeros(m) if snapshots.yaw_rate is None else snapshots.yaw_rate
    heard = np.all(np.isfinite(pose), axis=1)
    keep = heard & (age <= policy.drop)
    states = ["missing" if not h else "dropped" if not k else "predicted" if a > policy.predict else "fresh"
              for h, k, a in zip(heard.tolist(), keep.tolist(), age.tolist())]
    moving = keep & np.all(np.isfinite(vel), axis=1)
    u = np.zeros((m, 6))
    u[:, 2] = np.where(moving, yaw_rate, 0.0)
    u[:, 3:] = np.where(moving[:, None], vel, 0.0)
    # exp(dt xi / 2): the step over dt of the twist u is the step over 1 s of dt u. One batch of
    # every row, no gathers: a vehicle that does not move steps by exactly nothing, a NaN row
    # (not kept) stays NaN
    dt = np.where(keep, age + lookahead, 0.0)
    poses = dq.step(np.where(keep[:, None], pose, np.nan), u * dt[:, None], 1.0)
    return poses, states


async def _within(fut: asyncio.Future, timeout: float) -> Any:
    """``fut``'s result, or TimeoutError after ``timeout`` s. On a deadline the future is
    cancelled, not the solve: the solver process goes on and drops the late answer (``busy``
    says so meanwhile). The answer reaches the caller one event-loop pass after it is read,
    where ``wait_for(shield(...))`` took three, each of which parsed telemetry first."""
    expired = False

    def expire() -> None:
        nonlocal expired
        expired = fut.cancel()

    timer = asyncio.get_running_loop().call_later(timeout, expire)
    try:
        return await fut
    except asyncio.CancelledError:
        if expired:
            raise asyncio.TimeoutError from None
        raise
    finally:
        timer.cancel()


class ControlTick:
    """Owns the Net-MPC and the solver process that solves it (commander.solver_process: a
    copy of ``mpc`` made before the first solve), one tick at a time.

    The process starts in ``start`` (off the event loop). One that dies, or that leaves a call
    unanswered for ``hang_after`` s without using CPU meanwhile (stopped, deadlocked, blocked: a
    slow solve on a loaded machine is not a hang, it is a deadline miss), is killed and replaced
    off the loop; meanwhile every tick holds (``TickOutcome.note``), and those holds are not
    deadline misses: the solver was not asked. ``mpc`` may be a function making it (called in a
    thread by ``start``: the build holds the interpreter for about a second)."""

    def __init__(self, mpc: NetMpc | Callable[[], NetMpc], ids: list[int], deadline: float,
                 policy: StalePolicy | None = None, hang_after: float = 2.0):
        self.mpc: NetMpc | None = mpc if isinstance(mpc, NetMpc) else None
        self._make = (lambda: mpc) if isinstance(mpc, NetMpc) else mpc
        self.ids = list(ids)
        self.deadline = deadline
        self.policy = policy or StalePolicy()
        self.hang_after = hang_after
        self.deadline_misses = 0
        self.restarts = 0  # solver processes replaced
        self.down_since: float | None = None  # monotonic s since no solver answers (None: one does)
        self._proc: SolverProcess | None = None
        self._replacing: asyncio.Task | None = None
        self._last: tuple[Any, ...] | None = None  # the last tick's arguments: a replacement's warm-up
        self._cpu: tuple[float, float] | None = None  # (when, CPU s) of the solver, while a call waits
        self._recent: collections.deque[float] = collections.deque(maxlen=10)  # solve times, s
        self._prepared: tuple[np.ndarray, np.ndarray] | None = None  # the solver holds these refs
        self._capped: set[int] = set()  # vehicles whose position sigma is past the margin's cap

    async def start(self) -> None:
        """Build the Net-MPC (if given a maker) and start its process, both in a thread."""
        if self.mpc is None:
            self.mpc = await asyncio.to_thread(self._make)
        if self._proc is None:
            self._proc = await asyncio.to_thread(SolverProcess, self.mpc)

    @property
    def ready(self) -> bool:
        """A solver process is up and not being replaced."""
        return self._proc is not None and not self._proc.lost and self._replacing is None

    def _call(self, name: str, *args: Any, then: Then | None = None) -> asyncio.Future:
        """NetMpc.<name>(*args) in the solver process (``then``: SolverProcess.call's)."""
        assert self._proc is not None
        fut = self._proc.call(name, *args, then=then)
        # a late answer (deadline passed) or a lost process is logged where it matters: the
        # future is looked at here so that asyncio does not report it as never retrieved
        fut.add_done_callback(lambda f: f.cancelled() or f.exception())
        return fut

    def _check_solver(self) -> None:
        """Replace a process that died or hangs (off the loop; the ticks hold meanwhile)."""
        proc = self._proc
        if proc is None or self._replacing is not None:
            return
        if not proc.lost and self._hung(proc):
            log.error("Net-MPC solver process %s has not answered for %.1f s and is not running: "
                      "killing it", proc.pid, proc.waiting())
            proc.kill(f"no answer for {self.hang_after:g} s")
        if proc.lost:
            log.error("Net-MPC solver process lost: starting a new one, holding meanwhile")
            self.down_since = time.monotonic()
            self._prepared = None
            self._replacing = asyncio.get_running_loop().create_task(self._replace(proc))

    def _hung(self, proc: SolverProcess) -> bool:
        """A call has waited over ``hang_after`` and the process used no CPU for that long (or is
        stopped). Where /proc is unreadable, waiting alone decides."""
        if proc.waiting() <= self.hang_after:
            self._cpu = None
            return False
        state, cpu = proc.sample()
        if state in ("T", "t", "Z", "X"):
            return True
        now = time.monotonic()
        if state == "?" or self._cpu is None or cpu > self._cpu[1]:
            if self._cpu is None or cpu > self._cpu[1]:
                self._cpu = (now, cpu)
            return state == "?"
        return now - self._cpu[0] > self.hang_after

    async def _replace(self, old: SolverProcess) -> None:
        try:
            await asyncio.to_thread(old.close)
            while True:
                proc = await asyncio.to_thread(SolverProcess, self.mpc)
                self._proc = proc
                if self._last is None:
                    break
                try:  # the first solve builds the problem again: before any tick is asked for
                    await asyncio.wait_for(self._call("tick", *self._last), 120.0)
                    await self.realtime()
                    break
                except (SolverLost, asyncio.TimeoutError) as exc:
                    log.error("new Net-MPC solver process failed its first solve (%r): another", exc)
                    proc.kill("failed its first solve")
                    await asyncio.to_thread(proc.close)
            self.restarts += 1
            log.warning("Net-MPC solver back after %.1f s", time.monotonic() - (self.down_since or 0.0))
            self.down_since = None
        finally:
            self._replacing = None

    @property
    def lookahead(self) -> float:
        """Expected time from tick start to setpoint out: the median of recent solves."""
        return statistics.median(self._recent) if self._recent else 0.0  # (np.median: ~20 us for ten)

    def gather(self, snapshots: Snapshots) -> tuple[np.ndarray, list[int], list[int]]:
        if snapshots.ids != tuple(self.ids):
            snapshots = snapshots.select(self.ids)
        poses, states = estimate_now(snapshots, self.policy, self.lookahead)
        dropped = [sysid for sysid, st in zip(self.ids, states) if st in ("missing", "dropped")]
        predicted = [sysid for sysid, st in zip(self.ids, states) if st == "predicted"]
        return poses, dropped, predicted

    def _holds(self, x_ref: np.ndarray, u_ref: np.ndarray) -> bool:
        """Whether the solver process was sent these very references to prepare."""
        p = self._prepared
        return p is not None and p[0] is x_ref and p[1] is u_ref and self.ready

    def submit(self, snapshots: Snapshots, x_ref: np.ndarray, u_ref: np.ndarray, t: float,
               act: Callable[[Setpoints], None] | None = None,
               obstacles: np.ndarray | None = None, response: tuple[np.ndarray, np.ndarray] | None = None
               ) -> Submitted:
        """The tick's first half, synchronous: poses estimated and the solve handed to the
        solver process, so that it can start from inside the telemetry callback that made
        the snapshot fresh (the event loop parses the rest of the burst meanwhile).

        ``act(setpoints)``, if given, is called with the answer's setpoints from the callback
        that reads it, on time (``collect`` then says ``acted``), not a loop pass later.
        ``obstacles``: NetMpc.tick's, (k, 4) spheres [x, y, z, r] world ENU (None: none).
        ``response``: NetMpc.tick's (response_state, disturbance), from the estimator (None: the
        problem has no response model)."""
        start = time.perf_counter()
        poses, dropped, predicted = self.gather(snapshots)
        hold = {sysid: HOLD for sysid in self.ids if sysid not in dropped}
        sub = Submitted(start, poses, dropped, predicted, hold)
        self._check_solver()
        if not self.ready:
            sub.outcome = TickOutcome(hold, None, poses, False, dropped, predicted, note="solver restarting")
        elif self._proc.busy:
            # the previous solve is still running past its deadline: do not queue another
            self.deadline_misses += 1
            sub.outcome = TickOutcome(hold, None, poses, True, dropped, predicted)
        elif len(dropped) == len(self.ids):
            sub.outcome = TickOutcome({}, None, poses, False, dropped, predicted)
        else:
            self._last = (poses, x_ref, u_ref, t)
            then = None if act is None else self._on_answer(sub, act)
            extra: tuple = () if obstacles is None else (obstacles,)
            if response is not None:
                extra = (obstacles, *response)
            sigma = self._sigma(snapshots)
            if sigma is not None:
                extra = (obstacles, *(response or (None, None)), sigma)
            if self._holds(x_ref, u_ref):
                sub.solve = self._call("tick_prepared", poses, t, *extra, then=then)
            else:
                sub.solve = self._call("tick", poses, x_ref, u_ref, t, *extra, then=then)
        self._prepared = None
        return sub

    def _sigma(self, snapshots: Snapshots) -> np.ndarray | None:
        """NetMpc.tick's position_sigma: the snapshots' in this tick's vehicle order (None when no
        vehicle reports one: the separation rows then carry no margin)."""
        sigma = snapshots.sigma
        if sigma is None:
            return None
        if snapshots.ids != tuple(self.ids):
            sigma = snapshots.select(self.ids).sigma
        if not np.isfinite(sigma).any():
            return None
        if self.mpc is not None:
            self._log_capped(sigma, sigma_cap(self.mpc.cfg), self.mpc.cfg.sigma_margin_max)
        return sigma

    def _log_capped(self, sigma: np.ndarray, cap: float, margin_max: float) -> None:
        """Log a vehicle whose reported position sigma goes past ``cap`` (a bad estimate: its
        separation margin is held at ``margin_max``) and when it comes back, once each."""
        over = sigma.max(axis=1) > cap  # (NaN: not over)
        if not over.any() and not self._capped:
            return
        now = {sysid for sysid, o in zip(self.ids, over.tolist()) if o}
        for sysid in sorted(now - self._capped):
            log.warning("vehicle %d reports a position sigma of %.2f m: its separation margin is held at "
                        "%.2f m", sysid, float(np.nanmax(sigma[self.ids.index(sysid)])), margin_max)
        for sysid in sorted(self._capped - now):
            log.info("vehicle %d's position sigma is back under %.2f m", sysid, cap)
        self._capped = now

    def _on_answer(self, sub: Submitted, act: Callable[[dict], None]) -> Then:
        """The solver's ``then`` for a tick: its outcome formed and acted on as the answer is read."""
        def then(ok: bool, value: Any) -> None:
            # (read after the deadline but before its timer ran: late all the same, not acted on)
            if ok and isinstance(value, TickResult) and time.perf_counter() - sub.start <= self.deadline:
                out = self._outcome(sub, value)
                act(out.setpoints)
                out.acted = True
                sub.outcome = out
        return then

    async def collect(self, sub: Submitted) -> TickOutcome:
        """The tick's second half: the solver's answer within the deadline (from ``submit``)."""
        out = sub.outcome if sub.solve is None else await self._answer(sub)
        if not out.acted:  # (an acted one's wall time is when its answer was read)
            out.wall_time = time.perf_counter() - sub.start
        return out

    async def _answer(self, sub: Submitted) -> TickOutcome:
        assert sub.solve is not None
        hold, poses, dropped, predicted = sub.hold, sub.poses, sub.dropped, sub.predicted
        try:
            left = self.deadline - (time.perf_counter() - sub.start)
            result = await _within(sub.solve, max(left, 0.0))
        except SolverLost as exc:
            log.error("Net-MPC solver process lost (%s): holding", exc)
            return TickOutcome(hold, None, poses, False, dropped, predicted, note="solver lost")
        except asyncio.TimeoutError:
            self.deadline_misses += 1
            log.warning("Net-MPC missed its %.0f ms deadline: holding", self.deadline * 1e3)
            return TickOutcome(hold, None, poses, True, dropped, predicted)
        except Exception as exc:  # tick() promises not to raise; a bug must still not stop the loop
            log.error("Net-MPC raised %r: holding", exc)
            return TickOutcome(hold, None, poses, False, dropped, predicted)
        out = sub.outcome if sub.outcome is not None else self._outcome(sub, result)
        if not out.acted and out.wall_time > self.deadline:  # late, though its timer had not run yet
            self.deadline_misses += 1
            return TickOutcome(hold, None, poses, True, dropped, predicted)
        self._recent.append(out.wall_time)
        return out

    def _outcome(self, sub: Submitted, result: TickResult) -> TickOutcome:
        """The setpoints of an answer (holds when it failed), its wall time taken now."""
        if not result.ok:
            setpoints = sub.hold
        else:  # (plain floats: the 50 sends after this would each unbox numpy scalars)
            setpoints = {sysid: ((u[3], u[4], u[5]), u[2])
                         for sysid, u, on in zip(self.ids, result.u.tolist(), result.active.tolist()) if on}
        return TickOutcome(setpoints, result, sub.poses, False, sub.dropped, sub.predicted,
                           wall_time=time.perf_counter() - sub.start)

    async def run(self, snapshots: Snapshots, x_ref: np.ndarray, u_ref: np.ndarray, t: float) -> TickOutcome:
        """One whole tick: ``submit``, then ``collect``."""
        return await self.collect(self.submit(snapshots, x_ref, u_ref, t))

    def prepare(self, x_ref: np.ndarray, u_ref: np.ndarray, t: float | None = None) -> None:
        """Queue the next tick's preparation phase (NetMpc.prepare) on the solver: it runs in the
        idle rest of the period, so the next ``run`` with these references only pays for the
        feedback phase between telemetry and setpoint. Not awaited; a failure only means the
        next tick solves in full."""
        if not self.ready or self._proc.busy:
            return  # a solve past its deadline still holds the solver, or there is none
        # (t: the next tick's mission time, whose phase's structure it is made on: NetMpc.prepare)
        self._call("prepare", x_ref, u_ref, *(() if t is None else (t,)))
        self._prepared = x_ref, u_ref

    async def warm_up(self, snapshots: Snapshots, x_ref: np.ndarray, u_ref: np.ndarray,
                      timeout: float = 120.0) -> TickResult:
        """First solve without a deadline, on the poses as heard, however old (on the ground they
        are the state): builds the problem before flight needs it."""
        await self.start()
        poses = snapshots.select(self.ids).pose if snapshots.ids != tuple(self.ids) else snapshots.pose
        self._last = (poses, x_ref, u_ref, 0.0)
        return await asyncio.wait_for(self._call("tick", poses, x_ref, u_ref, 0.0), timeout)

    async def realtime(self, timeout: float = 10.0) -> None:
        """Make the solver process real-time (solver_process), once its problems are built: its
        ticks then take a core whenever they run; logged if the system does not permit it."""
        why = await asyncio.wait_for(self._call("realtime"), timeout)
        if why:
            log.warning("%s", why)
        else:
            log.info("solver process %s real-time (SCHED_FIFO %d)", self.worker_pid, SOLVER_RT_PRIORITY)

    async def prebuild(self, timeout: float = 120.0) -> bool:
        """NetMpc.prebuild in the solver process: the problems of every "one vehicle fewer" set,
        so a vehicle leaving in flight costs no build (seconds, on the ground only)."""
        return bool(await asyncio.wait_for(self._call("prebuild"), timeout))

    @property
    def worker_pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def worker_cpu_time(self) -> float:
        """CPU seconds used so far by the solver process (Linux /proc only)."""
        return 0.0 if self._proc is None else self._proc.cpu_time()

    def close(self) -> None:
        if self._replacing is not None:
            self._replacing.cancel()
        if self._proc is not None:
            self._proc.close()
