"""NetMpc: the per-tick API over the backends and modes (NetMpc.tick documents the contract)."""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from commander import dq
from commander.identify import AxisModel

from .condensed import FALLBACK_MAX, CondensedBackend, finite, formed
from .config import MpcConfig
from .distributed import DistributedBackend, LocalKey, LocalSolver
from .model import Batched, VehicleModel, hold_point, point_function, position_function
from .nlp import NlpBackend
from .problem import layout_for, obstacle_slots
from .qp import QpBackend
from .response import SwarmResponse, TickResponse
from .safety import SeparationFilter, hold_rate
from .structures import Structure, index_at, structures

log = logging.getLogger(__name__)

Backend = CondensedBackend | QpBackend | NlpBackend | DistributedBackend

# Above this many active vehicles, d_min pairs are only those that can meet within the horizon
# (all pairs would grow like n^2); a change of that set rebuilds (and caches) the problem.
_ALL_PAIRS_MAX = 12


@dataclass
class TickResult:
    """Outcome of one tick; ``u`` is always safe to send (zeros = hold when not ok)."""

    u: np.ndarray  # (n,6) first input (w_xyz, v_xyz) per vehicle; zeros for missing
    active: np.ndarray  # (n,) bool, vehicles in this tick's problem
    ok: bool
    status: str  # "ok" or the solver's reason
    solve_time: float  # s, wall time of the tick
    iterations: int
    cost: float
    slack: float  # max state-constraint slack used (0 = all constraints met)
    notes: tuple[str, ...] = field(default=())  # e.g. followers re-pinned after a dropout
    prepared: bool = False  # only the feedback phase ran, on a preparation (NetMpc.prepare)


@dataclass
class _Preparation:
    """A prepared next tick: valid for these vehicles and exactly these references."""

    act: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    xr: np.ndarray  # x_ref of the active vehicles, sign-continuous
    problem: CondensedBackend

    def matches(self, act: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> bool:
        return (np.array_equal(act, self.act) and (x_ref is self.x_ref or np.array_equal(x_ref, self.x_ref))
                and (u_ref is self.u_ref or np.array_equal(u_ref, self.u_ref)))


def _selector(act: np.ndarray, n: int) -> np.ndarray | slice:
    """``act`` as an index into arrays of the ``n`` vehicles: a slice when every one is active
    (views, not gathers)."""
    return act if act.size < n else slice(None)


def _reachable(adj: np.ndarray, pin: np.ndarray) -> np.ndarray:
    """Vehicles with a path (in adj) to a vehicle with pin > 0."""
    seen = pin > 0
    frontier = seen.copy()
    while frontier.any():
        nxt = (adj[frontier] != 0).any(axis=0) & ~seen
        seen |= nxt
        frontier = nxt
    return seen


def as_obstacles(obstacles: Any) -> tuple[np.ndarray | None, str]:
    """(obstacles as a (k, 4) float array, or None for none (k = 0 too); "" or why they are bad)."""
    if obstacles is None:
        return None, ""
    obs = np.asarray(obstacles, dtype=float)
    if obs.size == 0:
        return None, ""
    if obs.ndim != 2 or obs.shape[1] != 4:
        return None, f"bad obstacles: shape {obs.shape}, want (k, 4) rows [x, y, z, r]"
    if not finite(obs) or np.any(obs[:, 3] < 0):
        return None, "bad obstacles: non-finite entries or a negative radius"
    return obs, ""


def sigma_cap(cfg: MpcConfig) -> float:
    """m: the position sigma past which a vehicle's pairs are at sigma_margin_max whatever it
    reports (one such vehicle alone takes up the whole margin: sigma_margin * sigma)."""
    return cfg.sigma_margin_max / cfg.sigma_margin if cfg.sigma_margin > 0 else float("inf")


def canonical_references(x_ref: np.ndarray) -> np.ndarray:
    """Make each vehicle's reference sequence sign-continuous along the horizon (double cover)."""
    flip = np.vecdot(x_ref[:, 1:, :4], x_ref[:, :-1, :4]) < 0  # (m, H): sign changes
    if not flip.any():  # (the usual case)
        return x_ref
    sign = np.concatenate([np.ones((x_ref.shape[0], 1)), np.cumprod(np.where(flip, -1.0, 1.0), axis=1)],
                          axis=1)
    return x_ref * sign[..., None]


class NetMpc:
    """Networked MPC of a swarm in DQ space (DESIGN section 4); one ``tick`` per control period."""

    def __init__(self, config: MpcConfig, adjacency: np.ndarray, pinned: np.ndarray,
                 ids: Sequence[int] | None = None, response: Sequence[Sequence[AxisModel]] | None = None,
                 response_kind: str = "velocity_bias",
                 phases: Sequence[tuple[float, MpcConfig, Any, Any]] = ()) -> None:
        """``response``: per vehicle 4 AxisModels (ENU columns east, north, up, yaw rate; e.g.
        Mission.response.enu_axes(id)) through which a vehicle answers its commands, or None for the
        paper's kinematics (the command is the twist). Then the prediction's twist is the models'
        period-mean velocity driven by the commands and the disturbance d of ``response_kind``
        (estimation.KINDS), from the response state ``tick`` is given (response.py): in every
        backend and mode, the condensed QP through the map G, the sparse ones (the conic plugins'
        QP, ipopt's NLP, the distributed local QPs) through its state-space form
        (problem.ActualTwist).

        ``phases``: (start, config, adjacency, pinned) of each later phase's structure
        (structures.py): from mission time ``start`` on (``tick``'s and ``prepare``'s t), its
        graph and limits; ``prebuild`` builds every structure's problems."""
        adjacency = np.asarray(adjacency, dtype=float)
        pinned = np.asarray(pinned, dtype=float).ravel()
        n = adjacency.shape[0]
        if adjacency.shape != (n, n) or not np.allclose(adjacency, adjacency.T):
            raise ValueError(f"adjacency must be a symmetric (n, n) matrix, got shape {adjacency.shape}")
        if np.any(np.diag(adjacency) != 0) or np.any(adjacency < 0):
            raise ValueError("adjacency must have a zero diagonal and non-negative weights")
        if pinned.shape != (n,) or np.any(pinned < 0):
            raise ValueError(f"pinned must be (n,) = ({n},) non-negative weights, got {pinned.shape}")
        self.cfg = config
        self.n = n
        self.adjacency, self.pinned = adjacency, pinned
        self.ids = tuple(ids) if ids is not None else tuple(range(1, n + 1))
        if len(self.ids) != n:
            raise ValueError(f"{len(self.ids)} ids for {n} vehicles")
        self.model = VehicleModel(config.ts)
        self.response: SwarmResponse | None = None
        if response is not None:
            if len(response) != n:
                raise ValueError(f"response models for {len(response)} vehicles, want {n}")
            self.response = SwarmResponse(response, config.ts, config.horizon,
                                          np.flatnonzero(np.array(config.u_max) > 0), response_kind,
                                          hold=config.hold_time)
            # the response state predicted from the commands sent, for ticks given none
            self._resp_x = self.response.rest()
            self._resp_d = np.zeros((n, 4))
            # the response states of the reference flown by the input targets (SwarmResponse.target)
            self._target_x = self.response.rest()
        self._problems: dict[tuple, Backend] = {}
        self._local: dict[LocalKey, LocalSolver] = {}  # distributed: local problems by structure
        self._subgraphs: dict[bytes, tuple[np.ndarray, list[str]]] = {}
        self._filters: dict[int, SeparationFilter] = {}  # by active vehicle count
        # the phases' graphs and limits, each with its own caches (the attributes above are the
        # structure in force: _use)
        self._structures = structures(Structure(-np.inf, config, adjacency, pinned, self._problems,
                                                self._subgraphs, self._filters, self._local), phases)
        self._current = 0
        H = config.horizon
        self._every = np.arange(n)  # the active vehicles' indices when every pose is valid
        self._every.setflags(write=False)
        self._px = np.tile(dq.IDENTITY, (n, H + 1, 1))  # the last plan's states: see plan()
        self._px_new: tuple[np.ndarray, Any] | None = None  # (act, states or a function forming them)
        self._pu = np.zeros((n, H, 6))
        self._pvalid = np.zeros(n, bool)
        self._umax = np.array(config.u_max)
        self._all_pairs: dict[int, np.ndarray] = {}  # m -> every (a, b) with a < b < m
        self._prepared: _Preparation | None = None
        self._next_refs: tuple[Any, Any] | None = None  # the last prepare's references (tick_prepared)
        self._sigma: np.ndarray | None = None  # the last tick's position sigma (n, 3), capped
        # model.hold_point and the positions, compiled, by active vehicle count (_point_functions)
        self._hold: dict[int, Batched] = {}
        self._positions: dict[int, Batched] = {}
        self.prepare_time = 0.0  # s, wall time of the last preparation
        self._last_problem: Any = None  # the last tick's problem (NetMpc._switch)
        # sparse backends: obstacles whose surface a vehicle can reach within the horizon get its slots
        self._obstacle_reach = float(np.linalg.norm(config.v_max)) * config.ts * H
        self.builds = 0  # problems built (by a tick, a preparation or prebuild)

    # ------------------------------------------------------------------ structures
    @property
    def structure(self) -> int:
        """The index of the structure in force (0: the mission's own graph and limits)."""
        return self._current

    def _use(self, k: int) -> None:
        """Make structure ``k`` the one in force: its config, graph and caches. A change drops the
        preparation (made on the other structure); the plan stays, the next tick's warm start."""
        if k == self._current:
            return
        s = self._structures[k]
        self.cfg, self.adjacency, self.pinned = s.cfg, s.adjacency, s.pinned
        self._problems, self._subgraphs = s.problems, s.subgraphs
        self._filters, self._local = s.filters, s.local
        self._umax = np.array(s.cfg.u_max)
        self._obstacle_reach = float(np.linalg.norm(s.cfg.v_max)) * s.cfg.ts * s.cfg.horizon
        self._current = k
        self._prepared = None
        log.info("net-mpc structure %d in force (from t = %.2f s)", k, s.start)

    def _select(self, t: float | None) -> None:
        if t is not None and len(self._structures) > 1:
            self._use(index_at(self._structures, float(t)))

    # ------------------------------------------------------------------ problem cache
    def _sep_pairs(self, act: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """(P, 2) index pairs (a < b, into ``act``) kept >= d_min apart this tick."""
        cfg, m = self.cfg, len(act)
        if cfg.d_min is None:
            return np.zeros((0, 2), int)
        if m not in self._all_pairs:
            self._all_pairs[m] = np.stack(np.triu_indices(m, 1), axis=1)
        pairs = self._all_pairs[m]
        if m <= _ALL_PAIRS_MAX:
            return pairs
        reach = cfg.d_min + 2.0 * float(np.linalg.norm(cfg.v_max)) * cfg.ts * cfg.horizon
        pos = dq.translation(x0)
        d = pos[pairs[:, 0]] - pos[pairs[:, 1]]
        return pairs[np.vecdot(d, d) < reach ** 2]

    def problem(self, act: np.ndarray, pin: np.ndarray, sep: tuple = (),
                fallback: bool | None = None) -> Backend:
        """The prebuilt problem for an active subset (built on first use, then cached).

        ``fallback`` (condensed): build its sparse fallback QP now; None: only for the first
        problem (the warm-up tick). A later one is built inside a tick (a vehicle left or came
        back): without it that takes ~3 ms instead of ~0.8 s, and ``prebuild`` adds it."""
        key = (tuple(act.tolist()), tuple(pin.tolist()), sep)
        if key not in self._problems:
            self._point_functions(len(act))
            cfg, adj = self.cfg, self.adjacency[np.ix_(act, act)]
            # the sparse problems' response (the condensed backend takes it per tick, as G)
            stages = None if self.response is None else [self.response.stage_model(i) for i in act]
            if cfg.mode == "distributed":
                prob: Any = DistributedBackend(cfg, adj, pin, self.model, self._local, response=stages)
            elif cfg.condensed:
                prob = CondensedBackend(cfg, layout_for(adj, pin), self.model,
                                        fallback=not self._problems if fallback is None else fallback)
            else:
                sparse = QpBackend if cfg.backend == "qp" else NlpBackend
                prob = sparse(cfg, layout_for(adj, pin, sep, cfg.obstacle_slots), self.model, response=stages)
            self._problems[key] = prob
            self.builds += 1
            log.info("built %s problem for vehicles %s in %.3f s", cfg.backend, [self.ids[i] for i in act],
                     prob.build_time)
        return self._problems[key]

    def prebuild(self, budget_s: float | None = None) -> bool:
        """Build ahead what a tick would otherwise build when vehicles leave or come back: the
        problems of the whole swarm and of every set with one vehicle fewer (each with its
        sparse fallback QP, ~0.8 s apiece at 6 vehicles), the fallbacks a tick left out, and the
        per-size functions and filters. For the solver's idle time (warm-up): each piece blocks
        the solver while it builds. Above FALLBACK_MAX vehicles a condensed problem is built
        inside its first tick (a few ms, ~7 MB at 50 vehicles: not 50 of them ahead). Stops
        starting pieces once ``budget_s`` is spent; returns whether everything is built."""
        t_end = None if budget_s is None else time.perf_counter() + budget_s
        current, prepared = self._current, self._prepared
        try:
            for k in [current] + [j for j in range(len(self._structures)) if j != current]:
                self._use(k)
                for piece in self._prebuild_pieces():
                    if t_end is not None and time.perf_counter() > t_end:
                        return False
                    piece()
        finally:
            if self._current != current:
                self._use(current)
                self._prepared = prepared
        return True

    def _prebuild_pieces(self) -> Any:
        """``prebuild``'s pieces, lazily (each a callable), only those not built yet."""
        cfg, n = self.cfg, self.n
        sets = [self._every] + ([np.delete(self._every, i) for i in range(n)] if n > 1 else [])
        for act in sets:
            m = act.size
            if m not in self._hold:
                yield functools.partial(self._point_functions, m)
            if cfg.barrier_rate > 0 and m not in self._filters:
                yield functools.partial(self._filters.__setitem__, m, self._filter(m))
            if cfg.condensed and FALLBACK_MAX < m < n:
                continue
            sep = self._prebuilt_sep(m)
            if sep is None:  # (sparse QP above _ALL_PAIRS_MAX: its pairs follow the geometry)
                continue
            pin = self._subgraph(act)[0]
            if (tuple(act.tolist()), tuple(pin.tolist()), sep) not in self._problems:
                yield functools.partial(self.problem, act, pin, sep, True)
        for prob in list(self._problems.values()):
            if isinstance(prob, CondensedBackend) and prob.fallback_pending:
                yield prob.build_fallback

    def _prebuilt_sep(self, m: int) -> tuple | None:
        """The separation-pair key of ``m`` active vehicles' problem (``problem``'s ``sep``); None
        when it depends on where they are."""
        cfg = self.cfg
        if cfg.condensed or cfg.mode == "distributed" or cfg.d_min is None:
            return ()
        if m > _ALL_PAIRS_MAX:
            return None
        return tuple(map(tuple, np.stack(np.triu_indices(m, 1), axis=1).tolist()))

    def _subgraph(self, act: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Pin weights of the active subgraph (cached per active set): followers cut off from
        every pinned vehicle track their own reference instead of drifting (reported in notes)."""
        key = act.tobytes()
        if key not in self._subgraphs:
            pin = self.pinned[act].copy()
            orphan = ~_reachable(self.adjacency[np.ix_(act, act)], pin)
            notes = []
            if orphan.any():
                pin[orphan] = 1.0
                notes.append("no path to a pinned vehicle, pinned to own reference: "
                             + ", ".join(str(self.ids[i]) for i in act[orphan]))
            self._subgraphs[key] = pin, notes
        pin, notes = self._subgraphs[key]
        return pin, list(notes)

    # ------------------------------------------------------------------------- tick
    def tick(self, poses: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray, t: float = 0.0,
             obstacles: np.ndarray | None = None, response_state: Any = None,
             disturbance: Any = None, position_sigma: Any = None) -> TickResult:
        """One control period; never raises on bad data or a solver failure (see TickResult).

        ``obstacles``: (k, 4) rows [x, y, z, r] in world ENU, spheres every active vehicle's
        predicted positions stay out of (soft rows with the separation rows' L1 penalty, static
        over the horizon: the caller grows r for their motion) and that the separation filter
        keeps the first input from approaching (vehicles outside the problem: dropped, taken by
        a pilot). k may change every tick; None or k = 0: none.

        With a ``response`` (constructor): ``response_state`` is each vehicle's response state
        now, in estimation.response_matrices' order per column (east, north, up, yaw rate): an
        (n, 4, >= width) array (entries past a column's nx ignored; response.estimator_state
        gives it from a SwarmEstimator) or per vehicle 4 vectors; ``disturbance`` (n, 4) the d of
        those columns (None: 0). Without a state the one predicted from the commands this NetMpc
        sent is used (open loop: no measurement). Both are ignored without a response.

        ``position_sigma``: (n, 3) each pose's position standard deviation along east, north, up
        (m, the autopilot's covariance; NaN: not reported, 0), which widens the separation
        filter's pairs (MpcConfig.sigma_margin); None: the poses are taken as exact."""
        t0 = time.perf_counter()
        self._select(t)
        n, H = self.n, self.cfg.horizon
        active = np.zeros(n, bool)
        try:
            obs, bad = as_obstacles(obstacles)
            if bad:
                return self._fail(t0, active, bad)
            sigma, bad = self._position_sigma(position_sigma)
            if bad:
                return self._fail(t0, active, bad)
            self._sigma = sigma
            resp_in, bad = self._response_inputs(response_state, disturbance)
            if bad:
                return self._fail(t0, active, bad)
            poses = np.asarray(poses, dtype=float)
            x_ref = np.asarray(x_ref, dtype=float)
            u_ref = np.asarray(u_ref, dtype=float)
            if poses.shape != (n, 8) or x_ref.shape != (n, H + 1, 8) or u_ref.shape != (n, H, 6):
                return self._fail(t0, active, f"bad shapes: poses {poses.shape}, x_ref {x_ref.shape}, "
                                  f"u_ref {u_ref.shape}; want ({n},8), ({n},{H + 1},8), ({n},{H},6)")
            if finite(poses):  # (the usual case: one reduction)
                active, act = np.ones(n, bool), self._every
            else:
                active = np.isfinite(poses).all(axis=1)
                act = np.flatnonzero(active)
            if act.size == 0:
                return self._fail(t0, active, "no vehicle with a valid pose")
            if self.cfg.tilt_rate_max == 0.0:
                # a multirotor's roll and pitch are its autopilot's, made to accelerate: the model
                # cannot change them, and kept in the pose they turn the DQ error's translation part
                # (1/2 x* t x) into a tilted frame, which yaw then chases (response-aware scrambles on
                # the px4 stub's tilting physics diverged to 17 m in 3 of 12 take-off orders). The
                # heading and the position are what is controlled
                poses = poses.copy()
                poses[act] = dq.level(poses[act])
            sel = _selector(act, n)
            prep, self._prepared = self._prepared, None
            prepared = prep is not None and prep.matches(act, x_ref, u_ref)  # (refs checked by prepare)
            if not prepared and not finite(x_ref[sel], u_ref[sel]):
                return self._fail(t0, active, "non-finite reference for an active vehicle")
            pin, notes = self._subgraph(act)
            fed = None
            resp = None if resp_in is None else \
                self.response.tick(act, *resp_in, self._target_ref(u_ref[sel]), self._target_x)
            if prepared:  # RTI feedback phase only
                self._switch(prep.problem)
                fed = prep.problem.feedback(poses[sel], obs, response=resp)
            sol = fed if fed is not None else \
                self._solve(act, sel, pin, poses, x_ref, u_ref, obs, notes, resp)
        except Exception as exc:  # a control loop must never die on one tick
            log.exception("net-mpc tick failed")
            return self._fail(t0, active, f"exception: {type(exc).__name__}: {exc}")
        res = self._result(t0, act, sel, active, poses[sel], sol, notes, prepared=fed is not None,
                           obstacles=obs, response=resp, sigma=None if sigma is None else sigma[sel])
        if resp_in is not None:  # the open-loop prediction of the state the next tick sees
            self._resp_x, self._resp_d = self.response.step(resp_in[0], res.u, resp_in[1]), resp_in[1]
            if resp is not None and resp.target is not None:  # ... and the reference's, on its target
                u_t = np.zeros((n, 6))
                u_t[act] = resp.target[:, 0]
                self._target_x[act] = self.response.step(self._target_x, u_t, resp_in[1])[act]
        return res

    def _target_ref(self, u_ref: np.ndarray) -> np.ndarray | None:
        """The reference twist the response's input target follows: only a "deviation" input
        cost measures from a reference (the paper's penalises the commands themselves)."""
        return u_ref if self.cfg.input_cost == "deviation" else None

    def _position_sigma(self, sigma: Any) -> tuple[np.ndarray | None, str]:
        """(sigma (n, 3) finite and >= 0, or None; "" or why it is bad): NaN (not reported) is 0,
        above what the cap allows (``sigma_cap``) it is the cap's: a vehicle with a bad estimate
        widens its pairs to sigma_margin_max, no more (ControlTick logs it)."""
        cfg = self.cfg
        if sigma is None or cfg.sigma_margin <= 0 or cfg.sigma_margin_max <= 0:
            return None, ""
        try:
            s = np.asarray(sigma, dtype=float)
        except (ValueError, TypeError) as exc:
            return None, f"bad position_sigma: {exc}"
        if s.shape != (self.n, 3):
            return None, f"bad position_sigma: shape {s.shape}, want ({self.n}, 3)"
        if np.any(s < 0):
            return None, "bad position_sigma: negative entries"
        top = sigma_cap(cfg)
        return np.minimum(np.nan_to_num(s, nan=0.0, posinf=top), top), ""

    def _pair_margins(self, act: np.ndarray, sep: np.ndarray) -> np.ndarray | None:
        """(P,) m: the condensed QP's margin on d_min for the separation pairs ``sep`` (into
        ``act``), min(k sqrt(s_a^2 + s_b^2), cap) with s each vehicle's largest axis sigma (the
        rows' directions change along the horizon), to the millimetre (a steady sigma keeps its
        rows); None without a sigma."""
        cfg, sigma = self.cfg, self._sigma
        if sigma is None or not len(sep):
            return None
        worst = (sigma[act] ** 2).max(axis=1)
        m = np.minimum(cfg.sigma_margin * np.sqrt(worst[sep[:, 0]] + worst[sep[:, 1]]), cfg.sigma_margin_max)
        return np.round(m, 3)

    def _response_inputs(self, states: Any, d: Any) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
        """((states (n, 4, width), d (n, 4)) or None without a response, "" or why they are bad)."""
        if self.response is None:
            return None, ""
        try:
            x = self._resp_x if states is None else self.response.state_array(states)
            dd = self._resp_d if d is None and states is None else \
                np.zeros((self.n, 4)) if d is None else np.asarray(d, float)
        except (ValueError, TypeError) as exc:
            return None, f"bad response_state: {exc}"
        if dd.shape != (self.n, 4):
            return None, f"bad disturbance: shape {dd.shape}, want ({self.n}, 4)"
        if not finite(x, dd):
            return None, "bad response_state or disturbance: non-finite entries"
        return (x, dd), ""

    def _solve(self, act: np.ndarray, sel: np.ndarray | slice, pin: np.ndarray, poses: np.ndarray,
               x_ref: np.ndarray, u_ref: np.ndarray, obs: np.ndarray | None = None,
               notes: list[str] | None = None, resp: TickResponse | None = None) -> dict[str, Any]:
        """A whole real-time iteration from the measured poses (no preparation to use); ``resp``:
        the response-aware prediction (None: the paper's kinematics)."""
        xr, ur = canonical_references(x_ref[sel]), u_ref[sel]
        # distributed: neighbour separation slots are chosen per tick inside; condensed: separation
        # rows are built per tick (no rebuild when pairs change). Either problem is fetched first:
        # a first build's compiles then run beside the linearisation point's
        prob = self.problem(act, pin) if self.cfg.condensed or self.cfg.mode == "distributed" else None
        x0, xbar, ubar = self._linearisation_point(act, poses[sel], xr, ur)
        if prob is not None and not self.cfg.condensed:  # distributed
            self._switch(prob)
            sol = prob.solve(x0, xr, ur, xbar, ubar, self.cfg.sweeps, self.cfg.jacobi_damping, obstacles=obs,
                             response=resp, held=~self._pvalid[act])
            self._obstacles_left(sol, notes)
            return sol
        sep = self._sep_pairs(act, x0)
        if prob is not None:
            self._switch(prob)
            prob.separation_margin = self._pair_margins(act, sep)
            return prob.solve(x0, xr, ur, xbar, ubar, sep, obs) if resp is None else \
                prob.solve(x0, xr, ur, xbar, ubar, sep, obs, response=resp)
        prob = self.problem(act, pin, tuple(map(tuple, sep.tolist())))
        self._switch(prob)
        if obs is None:
            return prob.solve(x0, xr, ur, xbar, ubar, response=resp)
        slots, left = obstacle_slots(self._point_functions(len(act))[1](x0)[0], obs, self.cfg.obstacle_slots,
                                     self._obstacle_reach)
        sol = prob.solve(x0, xr, ur, xbar, ubar, obstacles=slots, response=resp)
        self._obstacles_left({"obstacles_left": left}, notes)
        return sol

    def _switch(self, prob: Any) -> None:
        """The problem of this tick: a different one than the last tick's (the active set changed)
        starts from the plan, not from the warm start it was left with (possibly long ago)."""
        if prob is not self._last_problem:
            if self._last_problem is not None:
                prob.reset()
            self._last_problem = prob

    @staticmethod
    def _obstacles_left(sol: dict[str, Any], notes: list[str] | None) -> None:
        left = sol.get("obstacles_left", 0)
        if left and notes is not None:
            notes.append(f"{left} obstacle(s) within reach beyond the problem's obstacle slots: "
                         "left to the separation filter")

    def prepare(self, x_ref: np.ndarray, u_ref: np.ndarray, t: float | None = None) -> bool:
        """The preparation phase of the next tick's real-time iteration (condensed backend).

        Linearises and condenses around the plan's next state, so that the next ``tick`` with
        these same references (and the same vehicles) only solves the QP from the measured
        poses, which enter it linearly: the solve between telemetry and setpoint shrinks to
        that (Diehl's RTI split). Any other next tick solves in full. Returns whether a
        preparation was made; never raises. With a response model the preparation predicts the
        response state open loop from the commands sent; the next tick's measured state moves
        the free response, which enters the feedback linearly, like the pose. ``t``: the next
        tick's mission time, whose structure (a phase's graph and limits) it is made on.
        """
        self._select(t)
        self._prepared, self._next_refs = None, (x_ref, u_ref)
        if not self.cfg.condensed or self.cfg.mode == "distributed" or not self._pvalid.any():
            return False
        t0 = time.perf_counter()
        try:
            x_ref = np.array(x_ref, dtype=float)
            u_ref = np.array(u_ref, dtype=float)
            self._next_refs = x_ref, u_ref
            n, H = self.n, self.cfg.horizon
            act = np.flatnonzero(self._pvalid)
            sel = _selector(act, n)
            if x_ref.shape != (n, H + 1, 8) or u_ref.shape != (n, H, 6) or \
                    not finite(x_ref[sel], u_ref[sel]):
                return False
            xr, ur = canonical_references(x_ref[sel]), u_ref[sel]
            prob = self.problem(act, self._subgraph(act)[0])
            x0, xbar, ubar = self._linearisation_point(act, None, xr, ur)
            resp = None if self.response is None else \
                self.response.tick(act, self._resp_x, self._resp_d, self._target_ref(ur), self._target_x)
            sep = self._sep_pairs(act, x0)
            prob.separation_margin = self._pair_margins(act, sep)  # (the last tick's sigma)
            prob.prepare(x0, xr, ur, xbar, ubar, sep, response=resp)
            self._prepared = _Preparation(act, x_ref, u_ref, xr, prob)
        except Exception:
            log.exception("net-mpc preparation failed (the next tick solves in full)")
            return False
        self.prepare_time = time.perf_counter() - t0
        return True

    def tick_prepared(self, poses: np.ndarray, t: float = 0.0, obstacles: np.ndarray | None = None,
                      response_state: Any = None, disturbance: Any = None,
                      position_sigma: Any = None) -> TickResult:
        """``tick`` on the references given to the last ``prepare`` (whether or not it could
        prepare; once): a solver in another process is then sent the poses alone, not the references
        again (a request of 3.4 KB instead of 90.6 KB at n = 50). ``obstacles`` as in ``tick``
        (they come with the poses: the preparation does not depend on them)."""
        if self._next_refs is None:
            return self._fail(time.perf_counter(), np.zeros(self.n, bool), "no references prepared")
        (x_ref, u_ref), self._next_refs = self._next_refs, None
        return self.tick(poses, x_ref, u_ref, t, obstacles, response_state, disturbance, position_sigma)

    def plan(self) -> np.ndarray:
        """(n, H+1, 8) the last tick's predicted poses (NaN rows: vehicles not in it), formed
        from its solution on first use: the next preparation needs them, the setpoints do not."""
        return np.where(self._pvalid[:, None, None], self._plan_states(), np.nan)

    def _plan_states(self) -> np.ndarray:
        """The last plan's states, formed if they are pending (rows of vehicles not in it: stale)."""
        if self._px_new is not None:
            act, x = self._px_new
            self._px[act], self._px_new = formed(x), None
        return self._px

    def _result(self, t0: float, act: np.ndarray, sel: np.ndarray | slice, active: np.ndarray,
                poses: np.ndarray, sol: dict[str, Any], notes: list[str], prepared: bool,
                obstacles: np.ndarray | None = None, response: TickResponse | None = None,
                sigma: np.ndarray | None = None) -> TickResult:
        """``sel``: ``act``, or a slice of every vehicle when all are active; ``response``: the
        tick's prediction, whose look-ahead the separation filter then uses (safety.py);
        ``sigma``: the active vehicles' position standard deviations (the filter's margins)."""
        n = self.n
        if not sol["ok"]:
            self._pvalid[act] = False
            return self._fail(t0, active, sol["status"], sol["iterations"], tuple(notes))
        U = sol["u"]
        self._px_new, self._pu[sel] = (act, sol["x"]), U
        self._pvalid[:] = False
        self._pvalid[sel] = True
        u = np.zeros((n, 6))
        u[sel] = np.minimum(np.maximum(U[:, 0], -self._umax), self._umax)
        cfg = self.cfg
        if cfg.barrier_rate > 0 and ((cfg.d_min is not None and act.size > 1) or obstacles is not None):
            m = act.size  # the last word on separation
            if m not in self._filters:
                self._filters[m] = self._filter(m)
            try:
                positions = self._point_functions(m)[1](poses)[0]
                preview = None if response is None else self.response.preview(act, response)
                u[sel, 3:] = self._filters[m](positions, u[sel, 3:], u[sel, :3], obstacles, preview, sigma,
                                              self._velocity_box(sol))
            except Exception:  # never unfiltered: hover, the state every barrier row allows
                log.exception("separation filter failed: the vehicles hover this tick")
                u[sel, 3:] = 0.0
                notes.append("separation filter failed: hover")
        return TickResult(u=u, active=active, ok=True, status="ok", solve_time=time.perf_counter() - t0,
                          iterations=sol["iterations"], cost=sol["cost"], slack=max(sol["slack"], 0.0),
                          notes=tuple(notes), prepared=prepared)

    def _velocity_box(self, sol: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
        """Velocity bounds (lo, hi) (m, 3) the separation filter keeps if it can (None: none; a
        vehicle agent's compatibility with its published plan, commander.agent.local)."""
        return None

    def _linearisation_point(self, act: np.ndarray, x0: np.ndarray | None, xr: np.ndarray,
                             ur: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x0, xbar, ubar): the previous plan shifted by one step (first tick / new vehicle: hold
        at x0, u = u_ref), from the measured poses ``x0`` (either sign), or (None; every vehicle
        in the plan) from where the plan puts them next; x0 on the references' side."""
        valid = self._pvalid[act]
        sel = _selector(act, self.n)
        hold = self._point_functions(len(act))[0]
        px, pu = self._plan_states()[sel], self._pu[sel]
        xbar = hold.ins[0]  # (the shifted plan formed in the compiled function's input buffer)
        xbar[:, :-1], xbar[:, -1] = px[:, 1:], px[:, -1]
        ubar = np.concatenate([pu[:, 1:], pu[:, -1:]], axis=1)
        if x0 is not None:
            if not valid.all():
                xbar[~valid] = x0[~valid, None]
                ubar[~valid] = np.clip(ur[~valid], -self._umax, self._umax)
            xbar[:, 0] = x0
        side, held = hold(None, xr)
        return side[:, 0].copy(), held.copy(), ubar

    def _filter(self, m: int) -> SeparationFilter:
        cfg = self.cfg
        # the farthest pair a row can bind: two vehicles at top speed closing at the rows' rate
        rate = hold_rate(cfg.barrier_rate, cfg.ts, cfg.hold_time)
        reach = (cfg.d_min or 0.0) + 2.0 * float(np.linalg.norm(cfg.v_max)) / rate
        return SeparationFilter(m, cfg.d_min, np.array(cfg.v_max), cfg.barrier_rate, reach, cfg.ts,
                                cfg.sigma_margin, cfg.sigma_margin_max, cfg.hold_time)

    def _point_functions(self, m: int) -> tuple[Batched, Batched]:
        """The compiled hold point (model.hold_point) and positions for ``m`` active vehicles
        (made with their problem: compiling beside its own functions; the Functions are the
        model's, so another m reuses their compiled loops)."""
        if m not in self._hold:
            model = self.model
            self._hold[m] = Batched(model.function("dq_hold_point", lambda: point_function("dq_hold_point",
                                                                                           hold_point)),
                                    (m, self.cfg.horizon + 1))
            self._positions[m] = Batched(model.function("dq_position", position_function), (m,))
        return self._hold[m], self._positions[m]

    def _fail(self, t0: float, active: np.ndarray, status: str, iterations: int = 0,
              notes: tuple[str, ...] = ()) -> TickResult:
        log.warning("net-mpc tick not ok: %s", status)
        return TickResult(u=np.zeros((self.n, 6)), active=active, ok=False, status=status,
                          solve_time=time.perf_counter() - t0, iterations=iterations, cost=float("nan"),
                          slack=float("nan"), notes=notes)
