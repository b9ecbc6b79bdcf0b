"""A separation safety filter on the Net-MPC's first input (control barrier functions).

The Net-MPC holds d_min through soft rows of a QP solved in bounded time. In a scramble of
many vehicles its active-set iteration can be cut off before every row holds (50 vehicles
crossing from a grid to a circle came within 5 cm of each other, docs/performance.md). This
filter is the last step before the setpoints: the velocities closest to the MPC's first
input that keep the velocity boxes and, for every pair within reach, the discrete barrier
condition on h = |p_a - p_b| - d_min over one tick,

    u^T (D_a - D_b) >= -rate Ts max(h, 0),   u = (p_a - p_b) / |p_a - p_b|,

with D the displacement the velocity makes in one tick. Since |p + D| >= |p| + u^T D (the
norm is convex), that gives h after the tick >= (1 - rate Ts) h exactly, not to first order:
a pair approaches d_min at most geometrically and a pair already inside gets no closer (a
control barrier function, as in the safety barrier certificates of Wang, Ames and Egerstedt,
IEEE T-RO 2017). D is linear in the velocity for two motions, and both are held:

- straight, D = Ts v: how PX4 (and the stub, integrating at 100 Hz) flies a world-frame
  velocity setpoint; the bound then holds all along the tick, not only at its end;
- the DQ twist held over Ts (the model's step, dq.step), a screw: D = M(w) v with
  M(w) = integral over the tick of exp(t [w]x), which bends off the straight line when the
  vehicle turns (8.5 cm per tick at 1 rad/s and 4 m/s); rows only for turning vehicles.

A command may be flown for longer than one tick: a commander whose process is not scheduled,
or whose link stalls, sends nothing, and PX4 keeps flying the last setpoint until COM_OF_LOSS_T
(1 s by default) has passed, then holds. At barrier_rate 2.5 a pair closing as fast as the rows
allow crosses d_min after 0.4 s of that; two vehicles 3.4 m apart closing at 6 m/s collide. The
stream re-sends a tick's command until the next one, so a commander stopped just before its next
tick leaves the command flown for Ts + COM_OF_LOSS_T. The straight rows ask the command held
that long, Ts + ``hold`` (MpcConfig.hold_time, PX4's COM_OF_LOSS_T), to keep
h >= (1 - rate Ts)^((Ts + hold) / Ts) h (``hold_rate``: 0.82 h per second of closing speed at the
defaults, against 2.5 h): the line is straight, so its end and its start bound it.

Obstacles (spheres [x, y, z, r]: vehicles outside the problem, on stale data or flown by a
pilot) get the same condition for one moving vehicle, h = |p_a - c| - r:
-u^T D_a >= -b Ts with u = (p_a - c) / |p_a - c| and b = rate max(h, 0) for an obstacle that
does not move towards the vehicle. Another vehicle running this same filter on this one's sphere
(a vehicle agent's neighbour, commander.agent.local) would close at that limit at the same time,
and the pair's gap would shrink by twice the rate (0.67 h a tick at the defaults, against the
pair row's 0.84 h). Such a sphere carries a share s and an allowance w (its fifth and sixth
columns, else s = 1, w = 0): b = s R + clip(w, -s R, s R) with R = rate max(h, 0). With s = 1/2
and the two vehicles' allowances opposite, w = (c_a - c_b) / 2 from the closing speeds c_a, c_b
that the plans both hold say each flies this tick, the two bounds add up to the pair row's R
(reciprocal barriers, as in the decentralised certificates of the same paper), each between 0
and R. The pair's budget is split by what each plans: taking half each, as if the other stood
still, held a ring neighbour that moves the same way 2 m ahead to 0.41 m/s towards it.

With a vehicle response (response.py: a lag and a dead time between the command and the
vehicle's velocity) a tick's command barely moves the vehicle within that tick: its straight
displacement is mostly the free response. The rows then look ahead K ticks, over which the
command held moves each vehicle by D_j = F_j + S_j v after j ticks (F the free response's
displacement, S the command's, per axis: SwarmResponse.preview), and ask h after every one of
those ticks >= (1 - rate Ts)^j h (a pair that brakes and turns back is closest before the
K-th tick; K covers the hold as well, then the vehicles' own braking):

    u^T (D_a,j - D_b,j) >= -(1 - (1 - rate Ts)^j) max(h - m, 0),   j = 1..K.

m is what the linear model misses when the response's acc_max limits the vehicle's
acceleration: the extra distance each of the two covers before it stops, braking with the
hardest command, at its speed towards the other (``_braking``). Two realistic-profile
vehicles closing at 5 m/s each (4 m/s^2) met within 2 cm without it, and stop at 0.99 m.

With the autopilots' own position uncertainty (NetMpc.tick's position_sigma: each vehicle's
standard deviation along east, north, up, from ODOMETRY's covariance) the pair's h is taken
from d_min + m_ab, m_ab = min(k sigma_ab, margin_max), sigma_ab the standard deviation of the
measured separation along the pair's line, sqrt(u^2 . (sigma_a^2 + sigma_b^2)) (independent
errors): the rows then hold d_min on the true positions, not only on the measured ones, to k
sigma. The cap keeps a vehicle with a bad estimate from pushing every other vehicle away (its
pairs widen to at most margin_max; NetMpc logs it).

Zero velocities meet every row without a response, so the QP is always feasible in exact
arithmetic. The MPC's plan is left as it is; the next tick re-plans from where the vehicles
are. One small sparse QP over the 3 n velocities; when the MPC's velocities already satisfy
every row (the steady state) it is not solved.
"""

from __future__ import annotations

import logging
import math

import clarabel
import numpy as np
import scipy.sparse as sp

from commander import dq
from commander.netmpc.response import Preview

log = logging.getLogger(__name__)

_ROW_TOL = 1e-7  # m/s: interior-point solutions are strictly inside, this is only rounding
_WORKING_MARGIN = 0.5  # m/s: rows this close to their bound at the MPC's velocities start working
_ROUNDS = 5  # solves with rows added before giving up (hover)


def hold_rate(rate: float, ts: float, hold: float) -> float:
    """1/s: the barrier rate a straight command needs so that flown until the next tick and then
    for ``hold`` s more, T = ts + hold in all, it leaves h >= (1 - rate ts)^(T / ts) h, the
    one-tick rows' decay compounded: closing speed T <= (1 - (1 - rate ts)^(T / ts)) h."""
    t = ts + max(hold, 0.0)
    return (1.0 - (1.0 - min(rate * ts, 1.0)) ** (t / ts)) / t


def held_twist_displacement(w: np.ndarray, ts: float) -> np.ndarray:
    """M (n, 3, 3) with p(ts) - p(0) = M v for the twists (w, v) held over ts.

    The model's own step (dq.step), taken for the three unit velocities: the inertial twist
    turns the velocity at rate w (p_dot(t) = exp(t [w]x) v), so the displacement is linear in
    v and the same wherever the vehicle is and however it is turned."""
    n = len(w)
    u = np.zeros((n, 3, 6))
    u[..., :3] = np.asarray(w, float)[:, None]
    u[:, [0, 1, 2], [3, 4, 5]] = 1.0
    return dq.translation(dq.step(np.broadcast_to(dq.IDENTITY, (n, 3, 8)), u, ts)).transpose(0, 2, 1)


def _rows(coef: np.ndarray, ends: np.ndarray, m: int) -> sp.csc_matrix:
    """[pair rows; I; -I] (the boxes) over m variables in one construction (scipy's stacking
    cost more than the smaller problem saved): row r has coef[r] (6) on the velocities of the
    variables' vehicles ends[r] (2)."""
    k, diag = len(coef), np.arange(m)
    cols = (3 * ends[:, :, None] + np.arange(3)).reshape(k, 6)
    return sp.csc_matrix((np.concatenate([coef.ravel(), np.ones(m), -np.ones(m)]),
                          (np.concatenate([np.repeat(np.arange(k), 6), k + diag, k + m + diag]),
                           np.concatenate([cols.ravel(), diag, diag]))), shape=(k + 2 * m, m))


class SeparationFilter:
    """The filter for ``n`` vehicles and the tick ``ts``.

    The QP is solved by Clarabel (an interior-point method: a fixed ~15 iterations, strictly
    feasible iterates; OSQP's ADMM took up to 0.6 s on the degenerate crowds of a 100-vehicle
    scramble) on sparse matrices (each row touches two vehicles), over a working set: the rows
    the MPC's velocities violate or nearly meet; rows the solution violates are added and it
    is solved again. A solution meeting every row of a subset is the whole problem's solution.
    Only the vehicles of working rows are variables: the objective is separable, so every other
    vehicle's optimum is its own velocity, which the rows outside the set are then checked at."""

    def __init__(self, n: int, d_min: float | None, v_max: np.ndarray, rate: float, reach: float,
                 ts: float, sigmas: float = 0.0, margin_max: float = 0.0, hold: float = 0.0) -> None:
        """``d_min`` None: no pair rows (obstacles only). ``sigmas`` (k) and ``margin_max`` (m):
        the pairs' margin for the position uncertainty (module docstring; 0: none). ``hold`` (s):
        how long PX4 may fly a command past its tick (module docstring; 0: the tick alone)."""
        self.n, self.d_min, self.rate, self.reach, self.ts = n, d_min, rate, reach, ts
        self.straight_rate = hold_rate(rate, ts, hold)
        self.sigmas, self.margin_max = sigmas, margin_max
        self.vmax = np.broadcast_to(np.asarray(v_max, float), (n, 3)).copy()  # (plain arrays: faster ufuncs)
        self._vmin = -self.vmax
        self._top_speed = float(np.sqrt(np.vecdot(self.vmax, self.vmax).max())) if n else 0.0
        self._a, self._b = np.triu_indices(n if d_min is not None else 0, 1)
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        # the objective is |v - v_mpc|^2: a duality gap of g leaves v off by ~sqrt(g)
        self._settings.tol_gap_abs = self._settings.tol_gap_rel = 1e-12
        self.solves = 0  # ticks on which the MPC's velocities had to be changed
        self.box_dropped = 0  # calls whose velocity bounds (``box``) gave way to separation
        self._looks: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # look-ahead K: (span, shrink)

    def margins(self, unit: np.ndarray, a: np.ndarray, b: np.ndarray,
                sigma: np.ndarray | None) -> np.ndarray | float:
        """(len(a),) m: the pairs (a, b)'s margin for position uncertainty along their lines
        ``unit``, min(k sigma_ab, margin_max) (module docstring); 0.0 without a sigma."""
        if sigma is None or self.sigmas <= 0 or self.margin_max <= 0:
            return 0.0
        var = sigma * sigma
        return np.minimum(self.sigmas * np.sqrt(np.vecdot(unit * unit, var[a] + var[b])), self.margin_max)

    def _sigma(self, sigma: np.ndarray | None) -> np.ndarray | None:
        """The sigma array the margins use: None when it adds none (none given, or all 0)."""
        if sigma is None or self.sigmas <= 0 or self.margin_max <= 0 or self.d_min is None:
            return None
        return sigma if sigma.any() else None

    def __call__(self, p: np.ndarray, v: np.ndarray, w: np.ndarray | None = None,
                 obstacles: np.ndarray | None = None,
                 preview: Preview | None = None, sigma: np.ndarray | None = None,
                 box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Velocities (n, 3) nearest ``v`` keeping the pairs out of d_min and each vehicle out of
        the ``obstacles`` (k, 4) spheres [x, y, z, r], or (k, 6) [x, y, z, r, share, allowance]
        (None: none; module docstring); ``p`` (n, 3) positions, ``w``
        (n, 3) the angular velocities sent with them (None: no vehicle turns). ``preview``: the
        vehicles' response over the look-ahead (module docstring). ``sigma`` (n, 3) m: each
        position's standard deviation along east, north, up (finite, >= 0; None: exact).

        ``box`` (lo, hi), each (n, 3): velocity bounds to keep as well (a vehicle agent's
        compatibility with its published plan, commander.agent.compat), within the velocity box.
        They give way to separation: when no velocity in them meets every row the filter is
        solved without them (``box_dropped`` counts it)."""
        sigma = self._sigma(sigma)
        if preview is not None:
            if box is not None:
                raise ValueError("velocity bounds with a response's look-ahead are not supported")
            return self._ahead(p, v, obstacles, preview, sigma)
        if box is not None:
            lo, hi = np.maximum(box[0], self._vmin), np.minimum(box[1], self.vmax)
            if np.all(lo <= hi):
                out = self._straight(p, v, w, obstacles, sigma, lo, hi, strict=True)
                if out is not None:
                    return out
            self.box_dropped += 1
            log.info("separation filter: no velocity within the compatibility bounds meets every row; "
                     "separation first")
        out = self._straight(p, v, w, obstacles, sigma, self._vmin, self.vmax, strict=False)
        assert out is not None
        return out

    def _straight(self, p: np.ndarray, v: np.ndarray, w: np.ndarray | None, obstacles: np.ndarray | None,
                  sigma: np.ndarray | None, vmin: np.ndarray, vmax: np.ndarray,
                  strict: bool) -> np.ndarray | None:
        """The filter without a look-ahead, the velocities within [vmin, vmax] ((n, 3) each);
        ``strict``: None when no velocity meets every row (else the rows' vehicles hover)."""
        n, ts = self.n, self.ts
        v0 = np.minimum(np.maximum(v, vmin), vmax)
        d = p.take(self._a, 0) - p.take(self._b, 0)
        dist2 = np.vecdot(d, d)
        # the widest margin any pair can have this tick (the clear test below is over all pairs)
        widest = 0.0 if sigma is None else min(self.sigmas * math.sqrt(2.0 * float((sigma * sigma).max())),
                                               self.margin_max)
        # |M(w) / ts - I| <= |w| ts / 2: a screw closes at most that much |v| faster than the line
        speed2 = np.vecdot(v0, v0)
        spin2 = None if w is None else np.vecdot(w, w)
        # the whole swarm at once: no pair closes faster than twice the largest speed, bent by
        # the largest spin (bounds from scalars: no per-vehicle pass in the steady state)
        spin_max = 0.0 if spin2 is None else math.sqrt(spin2.max())
        fastest = 2.0 * math.sqrt(speed2.max()) * (1.0 + 0.5 * ts * spin_max)
        obs = None if obstacles is None or not len(obstacles) else _obstacle_gaps(p, obstacles)
        rate = self.straight_rate  # (<= self.rate, the one-tick screws')
        pairs_clear = not dist2.size or rate * (math.sqrt(dist2.min()) - self.d_min - widest) >= fastest
        if pairs_clear and (obs is None or float(_shared_bound(rate, obs[0] * obs[2], obs[3]).min())
                                               >= 0.5 * fastest):
            return v0
        spin = np.zeros(n) if w is None else np.sqrt(spin2)  # |w| per vehicle
        bend = 0.5 * ts * spin * np.sqrt(speed2)
        near = np.flatnonzero(dist2 < (self.reach + widest) ** 2)
        a, b = self._a[near], self._b[near]
        dist = np.sqrt(dist2[near])
        unit = d[near] / np.maximum(dist, 1e-9)[:, None]
        h = np.maximum(dist - self.d_min - self.margins(unit, a, b, sigma), 0.0) if self.d_min is not None \
            else dist
        bound, turn_bound = rate * h, self.rate * h  # straight over the hold, screws over one tick
        closing = np.vecdot(unit, v0[b] - v0[a])  # -u^T (v_a - v_b), straight
        # obstacle rows: one vehicle each (its partner column: itself, coefficient 0); those any
        # velocity in the box could violate (the solution's, not only the MPC's, must be checked)
        zero = np.zeros((0, 3))
        oa, ounit, obound = np.zeros(0, int), zero, np.zeros(0)
        oh = oallow = obound
        if obs is not None:
            gap, towards, share, allow = obs
            oi, oo = np.nonzero(_shared_bound(rate, gap * share, allow)
                                < self._top_speed * (1.0 + 0.5 * ts * spin_max))
            oa, ounit = oi, towards[oi, oo]
            oh = np.maximum(gap[oi, oo], 0.0) * share[0, oo]  # (the share's h)
            oallow = allow[0, oo]
            obound = _shared_bound(rate, oh, oallow)
        oturn_bound = _shared_bound(self.rate, oh, oallow)
        oclosing = -np.vecdot(ounit, v0[oa])
        if (np.all(closing <= bound) and np.all(closing + bend[a] + bend[b] <= turn_bound)
                and np.all(oclosing <= obound) and np.all(oclosing + bend[oa] <= oturn_bound)):
            return v0  # both motions safe as they are (steady state)
        # straight rows: coefficients on (v_a, v_b) of the closing speed -u^T (D_a - D_b) / ts
        ca, cb = np.concatenate([-unit, -ounit]), np.concatenate([unit, np.zeros_like(ounit)])
        ra, rb, lim = np.concatenate([a, oa]), np.concatenate([b, oa]), np.concatenate([bound, obound])
        turn = np.flatnonzero((spin[a] > 0) | (spin[b] > 0))
        oturn = np.flatnonzero(spin[oa] > 0)
        if turn.size or oturn.size:
            assert w is not None
            m = held_twist_displacement(w, ts) / ts  # (n, 3, 3)
            ua = np.einsum("rij,ri->rj", m[a[turn]], unit[turn])  # M_a^T u
            ub = np.einsum("rij,ri->rj", m[b[turn]], unit[turn])
            uo = np.einsum("rij,ri->rj", m[oa[oturn]], ounit[oturn])
            ca, cb = np.concatenate([ca, -ua, -uo]), np.concatenate([cb, ub, np.zeros_like(uo)])
            ra = np.concatenate([ra, a[turn], oa[oturn]])
            rb = np.concatenate([rb, b[turn], oa[oturn]])
            lim = np.concatenate([lim, turn_bound[turn], oturn_bound[oturn]])

        return self._solve(v0, ca, cb, ra, rb, lim, vmin, vmax, strict)

    def _ahead(self, p: np.ndarray, v: np.ndarray, obstacles: np.ndarray | None, pv: Preview,
               sigma: np.ndarray | None = None) -> np.ndarray:
        """The filter with the response's look-ahead: rows after each tick j = 1..K, on the
        displacement D_j = free_j + gain_j v, in m/s of that displacement's mean."""
        k = pv.ticks
        if k not in self._looks:
            ticks = np.arange(1, k + 1)
            self._looks[k] = ticks * self.ts, 1.0 - (1.0 - min(self.rate * self.ts, 1.0)) ** ticks
        span, shrink = self._looks[k]  # (K,) each
        v0 = np.minimum(np.maximum(v, self._vmin), self.vmax)
        # the farthest any vehicle can move in the look-ahead, for the pairs worth a row
        reach = np.abs(pv.free) + np.abs(pv.gain) * self.vmax
        far = np.sqrt(np.vecdot(reach, reach)).max(axis=0)
        d = p.take(self._a, 0) - p.take(self._b, 0)
        dist = np.sqrt(np.vecdot(d, d))
        unit = d / np.maximum(dist, 1e-9)[:, None]
        a, b = self._a, self._b
        gap = dist - (self.d_min or 0.0) - self.margins(unit, a, b, sigma)
        limited = bool(np.isfinite(pv.acc_max).any())
        if limited:  # the stopping distance the linear model misses, each vehicle towards the other
            gap -= self._braking(pv, a, -unit) + self._braking(pv, b, unit)
        near = np.flatnonzero(gap < far.take(a) + far.take(b))
        a, b, unit = a[near], b[near], unit[near]
        bound = np.maximum(gap[near], 0.0) if self.d_min is not None else dist[near]
        oa, ounit, obound = np.zeros(0, int), np.zeros((0, 3)), np.zeros(0)
        if obstacles is not None and len(obstacles):
            ogap, towards, share, allow = _obstacle_gaps(p, obstacles)
            if np.any(allow):
                raise ValueError("spheres' allowances with a response's look-ahead are not supported")
            oa, oo = np.nonzero(ogap < far[:, None])
            ounit = towards[oa, oo]
            obound = np.maximum(ogap[oa, oo] - (self._braking(pv, oa, -ounit) if limited else 0.0),
                                0.0) * share[0, oo]
        # after j ticks: -u^T (D_a - D_b) / span_j <= shrink_j h / span_j, one row per pair and tick
        ra, rb, ua, ub, h = a, b, unit, unit, bound
        if len(oa):
            ra, rb, h = np.concatenate([a, oa]), np.concatenate([b, oa]), np.concatenate([bound, obound])
            ua, ub = np.concatenate([unit, ounit]), np.concatenate([unit, np.zeros_like(ounit)])
        moved = pv.free + pv.gain * v0  # (K, m, 3) at the MPC's velocities: safe as they are?
        if np.all(np.vecdot(ub, moved[:, rb]) - np.vecdot(ua, moved[:, ra]) <= shrink[:, None] * h):
            return v0
        per = 1.0 / span[:, None]  # (K, 1)
        ca = (-ua * pv.gain[:, ra] * per[..., None]).reshape(-1, 3)
        cb = (ub * pv.gain[:, rb] * per[..., None]).reshape(-1, 3)
        lim = ((shrink[:, None] * h + np.vecdot(ua, pv.free[:, ra])
                - np.vecdot(ub, pv.free[:, rb])) * per).ravel()
        ra, rb = np.tile(ra, k), np.tile(rb, k)
        return self._solve(v0, ca, cb, ra, rb, lim, self._vmin, self.vmax)

    def _braking(self, pv: Preview, who: np.ndarray, towards: np.ndarray) -> np.ndarray:
        """(len(who),) m: how much farther than the linear model the vehicles ``who`` go moving
        along ``towards`` (unit rows) before they stop, braking as hard as the box allows with
        their acceleration limited to acc_max (0 without a limit).

        A first-order lag tau commanded to -r (the box's reach along the direction) from speed c
        stops in c tau - r tau ln(1 + c / r); limited to acc_max = a it brakes at a while
        (v + r) / tau > a, i.e. down to v1 = a tau - r: (c^2 - v1^2) / 2a + the same from v1."""
        acc, tau = pv.acc_max[who], pv.tau[who]
        c = np.maximum(np.vecdot(pv.velocity[who], towards), 0.0)
        limited = np.isfinite(acc) & (c > 0)
        out = np.zeros(len(who))
        if not limited.any():
            return out
        acc, tau, c = acc[limited], tau[limited], c[limited]
        r = np.maximum(np.vecdot(np.abs(towards[limited]), self.vmax[who[limited]]), 1e-6)

        def linear(s: np.ndarray) -> np.ndarray:
            return s * tau - r * tau * np.log1p(s / r)

        v1 = acc * tau - r
        v1c = np.clip(v1, 0.0, c)
        stop = np.where(c <= v1, linear(c), (c ** 2 - v1c ** 2) / (2.0 * acc) + linear(v1c))
        out[limited] = np.maximum(stop - linear(c), 0.0)
        return out

    def _solve(self, v0: np.ndarray, ca: np.ndarray, cb: np.ndarray, ra: np.ndarray, rb: np.ndarray,
               lim: np.ndarray, vmin: np.ndarray, vmax: np.ndarray,
               strict: bool = False) -> np.ndarray | None:
        """The velocities nearest v0 within [vmin, vmax] meeting ca^T v[ra] + cb^T v[rb] <= lim
        (working-set Clarabel); ``strict``: None when none is found (else the rows' vehicles hover)."""
        def excess(x: np.ndarray) -> np.ndarray:
            return np.vecdot(ca, x[ra]) + np.vecdot(cb, x[rb]) - lim

        start = excess(v0)
        if not np.any(start > 0):
            return v0
        working = start > -_WORKING_MARGIN
        self.solves += 1
        for _ in range(_ROUNDS):
            k = np.flatnonzero(working)
            who, at = np.unique(np.concatenate([ra[k], rb[k]]), return_inverse=True)  # the variables
            m = 3 * who.size
            rows = _rows(np.concatenate([ca[k], cb[k]], axis=1), at.reshape(2, -1).T, m)
            cone = [clarabel.NonnegativeConeT(rows.shape[0])]
            hessian = sp.csc_matrix((np.full(m, 2.0), np.arange(m), np.arange(m + 1)), shape=(m, m))
            sol = clarabel.DefaultSolver(hessian, -2.0 * v0[who].ravel(), rows,
                                         np.concatenate([lim[k], vmax[who].ravel(), -vmin[who].ravel()]),
                                         cone, self._settings).solve()
            if sol.status != clarabel.SolverStatus.Solved:
                break
            out = v0.copy()
            out[who] = np.clip(np.asarray(sol.x).reshape(-1, 3), vmin[who], vmax[who])
            over = excess(out) > _ROW_TOL
            if not over.any():
                return out
            working |= over
        if strict:
            return None
        # zero velocities meet every row (without a response; with one, they brake hardest): the
        # vehicles of the rows hover
        log.warning("separation filter found no velocities meeting every row (Clarabel: %s, %d rows "
                    "working): the vehicles of its rows hover", sol.status, int(working.sum()))
        out = v0.copy()
        out[np.unique(np.concatenate([ra, rb]))] = 0.0
        return out


def _obstacle_gaps(p: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, ...]:
    """(gap (n, k), unit (n, k, 3), share (1, k), allowance (1, k)): each vehicle's distance to
    each obstacle's surface, the direction from its centre to the vehicle, and each obstacle's
    share of the barrier and allowance (m/s; its fifth and sixth columns, else 1 and 0)."""
    d = p[:, None, :] - obstacles[None, :, :3]
    dist = np.sqrt(np.vecdot(d, d))
    if obstacles.shape[1] > 4:
        share, allow = obstacles[None, :, 4], obstacles[None, :, 5]
    else:
        share, allow = np.ones((1, len(obstacles))), np.zeros((1, len(obstacles)))
    return dist - obstacles[:, 3], d / np.maximum(dist, 1e-9)[..., None], share, allow


def _shared_bound(rate: float, h: np.ndarray, allow: np.ndarray) -> np.ndarray:
    """m/s: the closing speed an obstacle row allows, rate h + clip(allowance, -rate h, rate h)
    (``h``: the gap times the sphere's share; module docstring): between 0 and twice rate h."""
    r = rate * np.maximum(h, 0.0)
    return r + np.clip(allow, -r, r)


def with_share(spheres: np.ndarray | None) -> np.ndarray | None:
    """``spheres`` (k, 4) or (k, 6) as (k, 6) [x, y, z, r, share, allowance], those without the
    columns given the whole barrier and no allowance: spheres of both kinds in one array."""
    if spheres is None or spheres.shape[1] > 4:
        return spheres
    return np.hstack([spheres, np.ones((len(spheres), 1)), np.zeros((len(spheres), 1))])
