"""Net-MPC configuration: weights, limits, solver choice (the formulation: README, "Net-MPC")."""

from __future__ import annotations

from dataclasses import dataclass

_BACKENDS = ("qp", "ipopt")
_INPUT_COSTS = ("deviation", "paper")
_MODES = ("central", "distributed")


@dataclass(frozen=True)
class MpcConfig:
    """Weights, limits and solver choice of one Net-MPC.

    The paper's defaults (Q = 2 I, R = 0.1 I, H = 15, Ts = 0.2 s); state constraints are soft
    with an exact L1 penalty so the problem is always feasible.
    """

    horizon: int = 15
    ts: float = 0.2
    q: float = 2.0  # tracking weight on pinned vehicles (Q = q I8)
    r: float = 0.1  # input weight (R = r I6)
    formation_weight: float = 1.0  # gamma on (L kron I8)
    terminal_weight: float = 1.0  # multiplier of the stage state weight at k = H
    input_cost: str = "deviation"  # "deviation": (u - u_ref)^T R (u - u_ref); "paper": u^T R u
    v_max: tuple[float, float, float] = (5.0, 5.0, 3.0)  # |v| per world axis, m/s
    yaw_rate_max: float = 1.0  # rad/s
    tilt_rate_max: float = 0.0  # roll/pitch rate bound (multirotor: ~0)
    d_max: float | None = 50.0  # communication range on graph edges, m
    d_min: float | None = None  # minimum separation between any two vehicles, m
    z_min: float | None = None  # altitude floor, m (ENU z)
    geofence: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    slack_weight: float = 1e3  # exact L1 penalty on state-constraint slack
    backend: str = "qp"  # "qp" (default, real-time iteration) | "ipopt"
    # "pdas": the condensed QP and its primal-dual active-set solver (condensed.py, pdas.py);
    # any other name: that CasADi conic plugin on the sparse QP (qp.py), e.g. "hpipm", "osqp"
    qp_solver: str = "pdas"
    # "central": one RTI QP for the whole swarm; "distributed": one local RTI QP per vehicle,
    # neighbours' shifted plans as parameters, Jacobi sweeps (DESIGN section 8, distributed.py)
    mode: str = "central"
    # condensed ("pdas"): share of Ts its active-set iterations may take; past it the best
    # iterate so far is the tick's real-time-iteration step (a scramble of many vehicles)
    solve_budget: float = 0.4
    # separation safety filter on the first input (safety.py): pairs close in no faster than
    # barrier_rate (|p_a - p_b| - d_min) (1/s, < 1/ts); 0 turns it off
    barrier_rate: float = 2.5
    # s: how long a vehicle may fly a command past its tick, PX4's COM_OF_LOSS_T (its default),
    # after which its offboard-loss failsafe holds: a stalled commander sends nothing, PX4 keeps
    # flying the last setpoint. The filter keeps d_min with every command flown for Ts + hold_time
    # (safety.py); 0 counts the tick only
    hold_time: float = 1.0
    # the filter's pairs keep d_min + min(sigma_margin sigma_ab, sigma_margin_max) on the measured
    # poses, sigma_ab the standard deviation of the pair's measured separation from the
    # autopilots' reported position covariances (safety.py): d_min then holds on the true
    # positions to sigma_margin sigmas. 0 turns either off; vehicles reporting none add nothing
    sigma_margin: float = 3.0
    sigma_margin_max: float = 0.3  # m: a vehicle with a bad estimate widens its pairs up to this
    # sparse backends (qp_solver other than "pdas", ipopt, distributed): obstacle slots per
    # vehicle (NetMpc.tick's obstacles: the nearest this many within reach enter its problem,
    # the others only the separation filter); the condensed backend takes every obstacle
    obstacle_slots: int = 2
    sweeps: int = 1  # distributed: Jacobi sweeps per tick (1 = one exchange per tick)
    jacobi_damping: float = 1.0  # distributed: convex combination of new and old neighbour plans
    # vehicle agents (commander.agent.compat): m per axis and per stage. Stage j of each new plan
    # stays within j compat_radius of the plan last published, at the same times, for the stages
    # a neighbour may still be using; a neighbour holding a plan u re-plans old bounds the
    # vehicle by sqrt(3) compat_radius u (u + 1) / 2 around it. 0 turns it off (the stale plan's
    # sphere then grows by |v_max| Ts per re-plan)
    compat_radius: float = 0.1

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if not self.ts > 0:
            raise ValueError(f"ts must be > 0, got {self.ts}")
        if self.q < 0 or self.r <= 0 or self.formation_weight < 0 or self.terminal_weight < 0:
            raise ValueError("weights: need q >= 0, r > 0, formation_weight >= 0, terminal_weight >= 0")
        if self.input_cost not in _INPUT_COSTS:
            raise ValueError(f"input_cost must be one of {_INPUT_COSTS}, got {self.input_cost!r}")
        if self.backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}, got {self.backend!r}")
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {self.mode!r}")
        if self.mode == "distributed" and self.backend != "qp":
            raise ValueError("mode 'distributed' needs backend 'qp' (local RTI QPs)")
        if not 0 < self.solve_budget <= 1:
            raise ValueError(f"solve_budget must be in (0, 1] (a share of ts), got {self.solve_budget}")
        if not 0 <= self.hold_time <= 10:
            raise ValueError(f"hold_time must be in [0, 10] s (PX4's COM_OF_LOSS_T), got {self.hold_time}")
        if not (self.sigma_margin >= 0 and self.sigma_margin_max >= 0):
            raise ValueError(f"sigma_margin and sigma_margin_max must be >= 0, got {self.sigma_margin}, "
                             f"{self.sigma_margin_max}")
        if self.obstacle_slots < 0:
            raise ValueError(f"obstacle_slots must be >= 0, got {self.obstacle_slots}")
        if self.sweeps < 1:
            raise ValueError(f"sweeps must be >= 1, got {self.sweeps}")
        if not 0 < self.jacobi_damping <= 1:
            raise ValueError(f"jacobi_damping must be in (0, 1], got {self.jacobi_damping}")
        if len(self.v_max) != 3 or min(self.v_max) < 0:
            raise ValueError(f"v_max must be three non-negative numbers, got {self.v_max}")
        if self.yaw_rate_max < 0 or self.tilt_rate_max < 0:
            raise ValueError("yaw_rate_max and tilt_rate_max must be >= 0")
        if self.d_max is not None and self.d_max <= 0:
            raise ValueError(f"d_max must be > 0, got {self.d_max}")
        if self.d_min is not None and self.d_min <= 0:
            raise ValueError(f"d_min must be > 0, got {self.d_min}")
        if self.d_max is not None and self.d_min is not None and self.d_min >= self.d_max:
            raise ValueError(f"d_min ({self.d_min}) must be < d_max ({self.d_max})")
        if self.geofence is not None:
            lo, hi = self.geofence
            if len(lo) != 3 or len(hi) != 3 or any(a >= b for a, b in zip(lo, hi)):
                raise ValueError(f"geofence must be ((xmin,ymin,zmin),(xmax,ymax,zmax)) with min < max, "
                                 f"got {self.geofence}")
        if not 0 <= self.compat_radius < 10:
            raise ValueError(f"compat_radius must be in [0, 10) m, got {self.compat_radius}")
        if self.slack_weight <= 0:
            raise ValueError(f"slack_weight must be > 0, got {self.slack_weight}")

    @property
    def condensed(self) -> bool:
        """Whether ticks go to the condensed active-set backend (condensed.py)."""
        return self.backend == "qp" and self.qp_solver == "pdas" and self.mode == "central"

    @property
    def conic_solver(self) -> str:
        """The CasADi conic plugin for the sparse QPs (qp.py, distributed.py): qp_solver, or
        hpipm when qp_solver is "pdas" (which solves only the centralised condensed QP)."""
        return "hpipm" if self.qp_solver == "pdas" else self.qp_solver

    @property
    def u_max(self) -> tuple[float, ...]:
        """Per-component input bound, in the order (w_x, w_y, w_z, v_x, v_y, v_z)."""
        t = self.tilt_rate_max
        return (t, t, self.yaw_rate_max, *self.v_max)
