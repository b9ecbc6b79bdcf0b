"""Response-aware prediction: the vehicles' actual twist over the horizon as a linear map of the commands.

A real vehicle answers a commanded twist through a lag and a dead time (estimation.py's per-axis
model x_{k+1} = A x_k + B u_k + E d). The DQ step is driven by the period's mean velocity
ua_k = Cm x_k + Dm u_k + Em d (its integral is the period's displacement), so over the horizon

    ua = G U + f,   G: per axis a lower-triangular Toeplitz block (the Markov parameters
                       g_0 = Dm, g_i = Cm A^(i-1) B), f = O x_r(0) + Gamma d (the free response)

and the condensed QP, linear in the actual twist, stays linear in the commands: S -> S G and
s -> s + S f (condensed.py). Roll and pitch rates stay 0 (a multirotor's tilt is not commanded).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from commander.estimation import mean_velocity_matrices, response_matrices
from commander.identify import AxisModel

if TYPE_CHECKING:
    from commander.estimation import SwarmEstimator

# the input target's regularisation (SwarmResponse.target), against Markov parameters of order 0.1-0.5
TARGET_WEIGHT = 1e-2
# the twist component (w_x, w_y, w_z, v_x, v_y, v_z) of each ENU response column (east, north, up, yaw rate)
COLUMN_INPUT = (3, 4, 5, 2)


@dataclass(frozen=True)
class AxisPrediction:
    """One axis model's prediction over H periods: ua_k = sum_j g[k-j] u_j + O[k] x0 + gamma[k] d."""

    a: np.ndarray  # (nx, nx) the response state's step ...
    b: np.ndarray  # (nx,)
    e: np.ndarray  # (nx,)
    g: np.ndarray  # (H,) Markov parameters of the mean velocity
    o: np.ndarray  # (H, nx) free response from the state
    gamma: np.ndarray  # (H,) ... and from d
    c: np.ndarray  # (nx,) the velocity at the tick from the state: v_k = c . x_k

    @property
    def nx(self) -> int:
        return self.a.shape[0]


def axis_prediction(model: AxisModel, ts: float, horizon: int, kind: str) -> AxisPrediction:
    """The mean-velocity prediction of one axis over ``horizon`` periods (from estimation's matrices)."""
    a, b, e, c = response_matrices(model, ts, kind)
    cm, dm, em = mean_velocity_matrices(model, ts, kind)
    nx = a.shape[0]
    g, o, gamma = np.zeros(horizon), np.zeros((horizon, nx)), np.zeros(horizon)
    g[0] = dm[0, 0]
    ak = np.eye(nx)  # A^k
    esum = np.zeros(nx)  # sum_{i<k} A^i E
    for k in range(horizon):
        o[k] = cm[0] @ ak
        gamma[k] = cm[0] @ esum + em[0, 0]
        if k + 1 < horizon:
            g[k + 1] = cm[0] @ ak @ b[:, 0]
        esum = esum + ak @ e[:, 0]
        ak = a @ ak
    return AxisPrediction(a, b[:, 0], e[:, 0], g, o, gamma, c[0])


def toeplitz_block(g: np.ndarray) -> np.ndarray:
    """(H, H) lower-triangular Toeplitz matrix of the Markov parameters g: T[k, j] = g[k - j]."""
    h = len(g)
    k, j = np.indices((h, h))
    return np.where(k >= j, g[np.clip(k - j, 0, h - 1)], 0.0)


@dataclass(frozen=True)
class Preview:
    """The separation filter's look-ahead (safety.py): after j = 1..K ticks a command v held from
    now has moved each vehicle by free[j - 1] + gain[j - 1] v (world ENU), by the linear model."""

    free: np.ndarray  # (K, m, 3)
    gain: np.ndarray  # (K, m, 3)
    velocity: np.ndarray  # (m, 3) now
    acc_max: np.ndarray  # (m,) m/s^2, the acceleration the model leaves out (inf: none)
    tau: np.ndarray  # (m,) s, the slowest fast lag of the translation axes

    @property
    def ticks(self) -> int:
        return self.free.shape[0]


@dataclass(frozen=True)
class TickResponse:
    """One tick's actual-twist map for the vehicles in its problem: ua = G U + f."""

    groups: list[tuple[np.ndarray | slice, np.ndarray]]  # (rows, G (H mf, H mf)) per distinct G
    f: np.ndarray  # (m, H, 6) the free response
    free: np.ndarray  # the free input components (U's layout: stage-major, then these)
    # (m, H, 6) the commands whose actual twist follows the reference twist (SwarmResponse.target):
    # what the input cost's "deviation" is measured from (None: the reference twist itself)
    target: np.ndarray | None = None
    velocity: np.ndarray | None = None  # (m, 3) the vehicles' velocity now (world ENU), from the state

    def markov(self, m: int) -> np.ndarray:
        """(m, H, H, mf) per vehicle G's per-axis blocks: [i, k, j, a] = g_a(k - j) (0 for j > k)."""
        out = np.empty((m, *self._blocks(self.groups[0][1]).shape))
        for rows, g in self.groups:
            out[rows] = self._blocks(g)
        return out

    def _blocks(self, g: np.ndarray) -> np.ndarray:
        mf = len(self.free)
        h = g.shape[0] // mf
        return np.einsum("kaja->kja", g.reshape(h, mf, h, mf))

    def actual(self, u: np.ndarray) -> np.ndarray:
        """(m, H, 6) the actual twist under the commands u (m, H, 6)."""
        m, H = u.shape[:2]
        mf = len(self.free)
        uf = u[..., self.free].reshape(m, H * mf)
        ua = self.f[..., self.free].copy()
        for rows, g in self.groups:
            ua[rows] += (uf[rows] @ g.T).reshape(-1, H, mf)
        out = self.f.copy()
        out[..., self.free] = ua
        return out


@dataclass(frozen=True, eq=False)
class StageModel:
    """One vehicle's ua = G U + f as a state-space system over the free input components, for the
    sparse problems (problem.py), whose stages may couple only neighbouring stages:

        xi_{k+1} = A xi_k + B u_k,   ua_k = C xi_k + D u_k + f_k,   xi_0 = 0

    (f the free response, TickResponse.f: xi carries the commands' forced part only). Its Markov
    parameters D, C B, C A B, ... are G's (SwarmResponse.maps, from the same axis predictions).
    Compared and hashed by identity: SwarmResponse makes one per distinct row of models."""

    a: np.ndarray  # (nr, nr) block diagonal over the free components' axes
    b: np.ndarray  # (nr, mf)
    c: np.ndarray  # (mf, nr)
    d: np.ndarray  # (mf,)

    @property
    def nr(self) -> int:
        return self.a.shape[0]

    def forced(self, u: np.ndarray) -> np.ndarray:
        """(H, nr) xi_0..xi_{H-1} under the free commands u (H, mf): a warm start for xi."""
        xi = np.zeros((len(u), self.nr))
        for k in range(1, len(u)):
            xi[k] = self.a @ xi[k - 1] + self.b @ u[k - 1]
        return xi


class SwarmResponse:
    """Every vehicle's four axis predictions, the actual-twist map G per vehicle in the condensed
    QP's input layout (stage-major, then the free input components) and the free response per tick.

    ``models``: per vehicle 4 AxisModels in ENU column order (east, north, up, yaw rate);
    ``kind``: the disturbance's (estimation.KINDS)."""

    def __init__(self, models: Sequence[Sequence[AxisModel]], ts: float, horizon: int,
                 free: Sequence[int], kind: str = "velocity_bias",
                 target_weight: float = TARGET_WEIGHT, hold: float = 0.0) -> None:
        """``hold`` (s): how long a command may be flown unchanged (MpcConfig.hold_time), which
        the separation filter's look-ahead covers too."""
        self.n, self.H, self.kind = len(models), horizon, kind
        self.free = np.asarray(free, int)
        cache: dict[AxisModel, AxisPrediction] = {}
        self.axes: list[list[AxisPrediction]] = []
        for i, row in enumerate(models):
            if len(row) != 4:
                raise ValueError(f"vehicle {i}: needs 4 axis models (east, north, up, yaw), got {len(row)}")
            for m in row:
                if m not in cache:
                    cache[m] = axis_prediction(m, ts, horizon, kind)
            self.axes.append([cache[m] for m in row])
        self.nx = np.array([[p.nx for p in row] for row in self.axes])  # (n, 4)
        self.width = int(self.nx.max())
        # G per distinct row of models (the px4 profile: one for the whole swarm)
        keys: dict[tuple, int] = {}
        self.group = np.zeros(self.n, int)  # vehicle -> index into self.maps
        self.maps: list[np.ndarray] = []
        for i, row in enumerate(models):
            key = tuple(row)
            if key not in keys:
                keys[key] = len(self.maps)
                self.maps.append(self._map(self.axes[i]))
            self.group[i] = keys[key]
        self.inverses = [self._inverse(g, target_weight) for g in self.maps]
        self._stage_models: dict[int, StageModel] = {}  # by group (stage_model)
        # the separation filter's look-ahead (safety.py): K ticks, past a command flown for the
        # tick and held for ``hold`` more (the + 1), then the slowest dead time and fast lag of
        # the translation axes (the vehicle's own hold brakes it), and each vehicle's
        # displacement per unit command held
        # over them, ts sum_{i<K} s_i with s_i = sum_{j<=i} g_j the step response's period means
        lag = max(m.delay + m.tau for row in models for m in row[:3])
        self.lookahead = int(min(max(math.ceil((lag + hold) / ts) + 1, 1), horizon))
        k = self.lookahead
        # (n, K, 3): after j ticks, ts sum_{i<j} s_i
        self.preview_gain = np.array([[ts * np.cumsum(np.cumsum(p.g[:k])) for p in row[:3]]
                                      for row in self.axes]).transpose(0, 2, 1)
        # the acceleration limit the linear model has not (the separation filter's braking margin)
        self.acc_max = np.array([min(m.acc_max for m in row[:3]) for row in models])
        self.tau = np.array([max(m.tau for m in row[:3]) for row in models])
        self._ts = ts
        # free response per column, padded to the widest state: f[v, k, c] = O[v, c, k] . x[v, c] + gam d
        self._o = np.zeros((self.n, 4, horizon, self.width))
        self._gamma = np.zeros((self.n, 4, horizon))
        self._a = np.zeros((self.n, 4, self.width, self.width))
        self._b = np.zeros((self.n, 4, self.width))
        self._e = np.zeros((self.n, 4, self.width))
        self._c = np.zeros((self.n, 4, self.width))
        for i, row in enumerate(self.axes):
            for c, p in enumerate(row):
                self._c[i, c, :p.nx] = p.c
                self._o[i, c, :, :p.nx] = p.o
                self._gamma[i, c] = p.gamma
                self._a[i, c, :p.nx, :p.nx] = p.a
                self._b[i, c, :p.nx] = p.b
                self._e[i, c, :p.nx] = p.e

    def stage_model(self, i: int) -> StageModel:
        """Vehicle i's StageModel (one per distinct row of models, made on first use)."""
        cache = self._stage_models
        k = int(self.group[i])
        if k not in cache:
            mf = len(self.free)
            blocks = [(a, self.axes[i][COLUMN_INPUT.index(comp)]) for a, comp in enumerate(self.free)
                      if comp in COLUMN_INPUT]  # (w_x, w_y free: no state, their actual rate stays 0)
            nr = sum(p.nx for _, p in blocks)
            sa, sb, sc, sd = np.zeros((nr, nr)), np.zeros((nr, mf)), np.zeros((mf, nr)), np.zeros(mf)
            at = 0
            for a, p in blocks:
                s = slice(at, at + p.nx)
                sa[s, s], sb[s, a], sc[a, s], sd[a] = p.a, p.b, p.o[0], p.g[0]  # (o[0] = Cm, g[0] = Dm)
                at += p.nx
            cache[k] = StageModel(sa, sb, sc, sd)
        return cache[k]

    def _map(self, axes: list[AxisPrediction]) -> np.ndarray:
        """(H mf, H mf) G of one vehicle: ua = G U over the free components, stage-major."""
        mf, H = len(self.free), self.H
        g = np.zeros((H, mf, H, mf))
        for a, comp in enumerate(self.free):
            if comp in COLUMN_INPUT:  # (w_x, w_y free: their actual rate stays 0)
                g[:, a, :, a] = toeplitz_block(axes[COLUMN_INPUT.index(comp)].g)
        return g.reshape(H * mf, H * mf)

    @staticmethod
    def _inverse(g: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """(K G^T, eps K) with K = (G^T G + eps I)^-1: the regularised least-squares inverse of G."""
        k = np.linalg.inv(g.T @ g + eps * np.eye(g.shape[0]))
        return k @ g.T, eps * k

    def target(self, act: np.ndarray, x: np.ndarray, d: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
        """(m, H, 6) the commands U of the vehicles ``act`` whose actual twist G U + f follows
        ``u_ref`` (m, H, 6): min |G U + f - u_ref|^2 + eps |U - u_ref|^2 per vehicle, f the free
        response from the *reference's* response states x (n, 4, width) (where the earlier
        targets have brought the response, NetMpc keeps them) under the disturbance d (n, 4).
        The offset-free MPC's input target (Muske & Badgwell): it leads the reference through
        the lag and dead time and cancels the estimated disturbance, so that the input cost no
        longer pulls the vehicle behind its reference. It depends on the reference and d only:
        the vehicle's own transient is the tracking cost's to correct, not the input cost's.
        eps only decides the horizon's last commands, which the dead time hides from the twist."""
        m, H = u_ref.shape[:2]
        mf = len(self.free)
        ur = u_ref[..., self.free].reshape(m, H * mf)
        f = self.free_response(x, d)[act]
        rest = ur - f[..., self.free].reshape(m, H * mf)
        out = np.array(u_ref, float)
        grp = self.group[act]
        for k in np.unique(grp):
            rows = np.flatnonzero(grp == k)
            kg, ke = self.inverses[int(k)]
            sub = out[rows]
            sub[..., self.free] = (rest[rows] @ kg.T + ur[rows] @ ke.T).reshape(len(rows), H, mf)
            out[rows] = sub
        return out

    def preview(self, act: np.ndarray, tick: TickResponse) -> Preview:
        """The look-ahead of the vehicles ``act`` from their tick's prediction."""
        k = self.lookahead
        free = self._ts * np.cumsum(tick.f[:, :k, 3:], axis=1).transpose(1, 0, 2)
        v = np.zeros((len(free[0]), 3)) if tick.velocity is None else tick.velocity
        return Preview(free, self.preview_gain[act].transpose(1, 0, 2), v, self.acc_max[act], self.tau[act])

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) the translation velocity (world ENU) in the states x (n, 4, width)."""
        return np.einsum("ncx,ncx->nc", self._c[:, :3], x[:, :3])

    def groups(self, act: np.ndarray) -> list[tuple[np.ndarray | slice, np.ndarray]]:
        """[(rows of the active vehicles, G)] per distinct G among ``act`` (a slice when one for all)."""
        grp = self.group[act]
        if (grp == grp[0]).all():
            return [(slice(None), self.maps[int(grp[0])])]
        return [(np.flatnonzero(grp == k), self.maps[int(k)]) for k in np.unique(grp)]

    def state_array(self, states: Any) -> np.ndarray:
        """(n, 4, width) from an (n, 4, >= width) array or per vehicle 4 state vectors (each its
        model's nx, response_matrices' order); entries past a column's nx are ignored."""
        if isinstance(states, np.ndarray) and states.ndim == 3:
            if states.shape[:2] != (self.n, 4) or states.shape[2] < self.width:
                raise ValueError(f"response_state shape {states.shape}, want ({self.n}, 4, >= {self.width})")
            out = np.array(states[..., :self.width], float)
        else:
            if len(states) != self.n:
                raise ValueError(f"response_state for {len(states)} vehicles, want {self.n}")
            out = np.zeros((self.n, 4, self.width))
            for i, row in enumerate(states):
                if len(row) != 4:
                    raise ValueError(f"response_state of vehicle {i}: {len(row)} columns, want 4")
                for c, x in enumerate(row):
                    x = np.asarray(x, float).ravel()
                    if x.size != self.nx[i, c]:
                        raise ValueError(f"response_state of vehicle {i} column {c}: {x.size} entries, "
                                         f"want {self.nx[i, c]}")
                    out[i, c, :x.size] = x
        mask = np.arange(self.width) < self.nx[..., None]
        return np.where(mask, out, 0.0)

    def free_response(self, x: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(n, H, 6) the actual twist with every command 0 from the states x (n, 4, width) and d (n, 4)."""
        f = np.einsum("nckx,ncx->nkc", self._o, x) + self._gamma.transpose(0, 2, 1) * d[:, None, :]
        out = np.zeros((self.n, self.H, 6))
        out[..., list(COLUMN_INPUT)] = f
        return out

    def tick(self, act: np.ndarray, x: np.ndarray, d: np.ndarray, u_ref: np.ndarray | None = None,
             x_target: np.ndarray | None = None) -> TickResponse:
        """The prediction of the vehicles ``act`` this tick from the states x (n, 4, width) and d
        (n, 4); with ``u_ref`` (m, H, 6) of those vehicles, also their input target, from the
        reference's response states ``x_target`` (n, 4, width; default: at rest)."""
        f = self.free_response(x, d)[act]
        target = None if u_ref is None else \
            self.target(act, self.rest() if x_target is None else x_target, d, u_ref)
        return TickResponse(self.groups(act), f, self.free, target, self.velocity(x)[act])

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(n, 4, width) the states one period on under the commands u (n, 6) held and d (n, 4)."""
        uc = u[:, list(COLUMN_INPUT)]
        return np.einsum("ncij,ncj->nci", self._a, x) + self._b * uc[..., None] + self._e * d[..., None]

    def mean_twist(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(n, 6) the actual twist (the period's mean) under the commands u (n, 6) held from the
        states x (n, 4, width) with d (n, 4): what moves a simulated vehicle (roll, pitch rates 0)."""
        g0 = np.array([[p.g[0] for p in row] for row in self.axes])
        f = np.einsum("ncx,ncx->nc", self._o[:, :, 0], x) + self._gamma[:, :, 0] * d
        out = np.zeros((self.n, 6))
        out[:, list(COLUMN_INPUT)] = f + g0 * np.asarray(u, float)[:, list(COLUMN_INPUT)]
        return out

    def rest(self, u: np.ndarray | None = None) -> np.ndarray:
        """(n, 4, width) the steady states holding the commands u (n, 6) (default 0: hover)."""
        x = np.zeros((self.n, 4, self.width))
        uc = np.zeros((self.n, 4)) if u is None else np.asarray(u, float)[:, list(COLUMN_INPUT)]
        for i, row in enumerate(self.axes):
            for c, p in enumerate(row):
                # the fixed point of x = A x + B u: (I - A)^-1 B u
                x[i, c, :p.nx] = np.linalg.solve(np.eye(p.nx) - p.a, p.b * uc[i, c])
        return x


def estimator_state(est: SwarmEstimator, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(states (n, 4, width), d (n, 4)) of a SwarmEstimator, as NetMpc.tick's response_state and
    disturbance take them (the filter's state now, after its update with the last period)."""
    n = est.n if n is None else n
    width = max(g.filter.nx for g in est.groups)
    x = np.zeros((n, 4, width))
    for g in est.groups:
        x[g.vehicle, g.column, :g.filter.nx] = g.filter.x
    return x, est.d
