"""Obstacles (vehicles outside the problem) and active-set changes without a rebuild: real solves in
closed loop on the exact DQ kinematics."""

import numpy as np
import pytest

from commander import dq
from commander.netmpc import MpcConfig, NetMpc
from commander.netmpc.bench_tick import HEXAGON, ground_start, paper_graph, static_reference
from commander.netmpc.problem import obstacle_slots
from commander.netmpc.safety import SeparationFilter

TS, H = 0.2, 15
SPEED = 1.5  # m/s along the reference line
START, GOAL = np.array([-8.0, 0.3, 10.0]), np.array([8.0, 0.3, 10.0])  # passes 0.3 m off the centre
OBSTACLE = np.array([[0.0, 0.0, 10.0, 2.0]])


def line_reference(t: float) -> tuple[np.ndarray, np.ndarray]:
    """One vehicle's reference moving from START to GOAL at SPEED, with its velocity feed-forward."""
    length = float(np.linalg.norm(GOAL - START))
    s = np.minimum(SPEED * (t + TS * np.arange(H + 1)), length)
    p = START + (GOAL - START) / length * s[:, None]
    xr = dq.from_position_yaw(p[None], np.zeros((1, H + 1)))
    v = np.diff(p, axis=0) / TS
    ur = np.zeros((1, H, 6))
    ur[0, :, 3:] = v
    return xr, ur


def fly_line(mpc: NetMpc, ticks: int, obstacles: np.ndarray | None) -> tuple[np.ndarray, list]:
    x = dq.from_position_yaw(START[None], np.zeros(1))
    ps, res = [dq.translation(x)[0]], []
    for k in range(ticks):
        xr, ur = line_reference(k * TS)
        r = mpc.tick(x, xr, ur, k * TS, obstacles)
        assert r.ok, r.status
        x = dq.step(x, r.u, TS)
        ps.append(dq.translation(x)[0])
        res.append(r)
    return np.array(ps), res


@pytest.mark.parametrize("config", [dict(), dict(barrier_rate=0.0), dict(qp_solver="hpipm", barrier_rate=0.0),
                                    dict(backend="ipopt", barrier_rate=0.0),
                                    dict(mode="distributed", barrier_rate=0.0)])
def test_reference_through_an_obstacle_is_flown_around(config):
    # the reference passes 0.3 m from the centre of a 2 m sphere; the vehicle keeps out of it
    # (the MPC's rows alone when the filter is off) and still gets past it to the goal
    mpc = NetMpc(MpcConfig(**config), np.zeros((1, 1)), np.ones(1))
    ps, res = fly_line(mpc, 70, OBSTACLE)
    gap = np.linalg.norm(ps - OBSTACLE[0, :3], axis=1) - OBSTACLE[0, 3]
    assert gap.min() >= -0.02, gap.min()  # (a linearised soft row: cm, not the 1.7 m of no rows)
    assert gap.min() < 0.5  # it is near: the obstacle was in the way (0.34 m with the filter on)
    assert np.linalg.norm(ps[-1] - GOAL) < 0.1
    assert max(r.slack for r in res) < 0.05
    # without the obstacle the same reference goes straight through
    free, _ = fly_line(NetMpc(MpcConfig(**config), np.zeros((1, 1)), np.ones(1)), 70, None)
    assert (np.linalg.norm(free - OBSTACLE[0, :3], axis=1) - OBSTACLE[0, 3]).min() < -1.5


@pytest.mark.parametrize("turning", [False, True])
def test_filter_alone_stops_short_of_an_obstacle(turning):
    # nominal input straight at the centre of an obstacle 3 m ahead, every tick: the filter holds
    # it outside r on the exact step (straight, and turning at 1 rad/s: the screw's bend counts)
    f = SeparationFilter(1, None, np.array([5.0, 5.0, 3.0]), 2.5, 10.0, TS)
    obs = np.array([[3.0, 0.0, 10.0, 1.0]])
    x = dq.from_position_yaw(np.array([[0.0, 0.0, 10.0]]), np.zeros(1))
    w = np.array([[0.0, 0.0, 1.0 if turning else 0.0]])
    gaps = []
    for _ in range(40):
        p = dq.translation(x)
        at = obs[:, :3] - p
        v = f(p, 4.0 * at / np.linalg.norm(at), w, obs)
        x = dq.step(x, np.concatenate([w, v], axis=1), TS)
        gaps.append(float(np.linalg.norm(dq.translation(x)[0] - obs[0, :3]) - obs[0, 3]))
    assert min(gaps) >= -1e-6
    assert gaps[-1] < 0.05  # it came as close as allowed: it did not just stop anywhere
    assert f.solves > 0
    # sideways motion past the obstacle is left alone, and so is one far away
    p = np.array([[1.5, 0.0, 10.0]])
    assert np.allclose(f(p, np.array([[0.0, 2.0, 0.0]]), None, obs), [[0.0, 2.0, 0.0]])
    assert np.array_equal(f(p, np.array([[4.0, 0, 0]]), None, np.array([[30.0, 0, 10, 1.0]])), [[4.0, 0, 0]])


@pytest.mark.parametrize("turning", [False, True])
def test_a_spheres_share_and_allowance_split_the_barrier(turning):
    # share 1/2 (another vehicle running the same filter on this one): half the closing speed an
    # obstacle that stays put allows; an allowance moves it by up to that half either way, so that
    # two vehicles' bounds with opposite allowances add up to one obstacle's
    f = SeparationFilter(1, None, np.array([5.0, 5.0, 3.0]), 2.5, 10.0, TS)
    p, w = np.array([[0.0, 0.0, 10.0]]), np.array([[0.0, 0.0, 1.0 if turning else 0.0]])

    def closing(*extra):
        return float(f(p, np.array([[4.0, 0.0, 0.0]]), w, np.array([[2.0, 0.0, 10.0, 1.0, *extra]]))[0, 0])

    whole = closing()  # (four columns: the whole barrier)
    assert 0.0 < whole < 4.0
    assert closing(1.0, 0.0) == pytest.approx(whole, abs=1e-9)
    half = closing(0.5, 0.0)
    assert half == pytest.approx(0.5 * whole, rel=0.05)
    for allow in (0.1, 0.3):
        assert closing(0.5, allow) + closing(0.5, -allow) == pytest.approx(whole, rel=0.05)
        assert closing(0.5, allow) > half > closing(0.5, -allow)
    assert closing(0.5, 9.0) == pytest.approx(whole, rel=0.05)  # (clipped: at most the whole)
    assert abs(closing(0.5, -9.0)) < 1e-6  # (and at least standing still)


def test_obstacle_count_changes_between_ticks_without_a_rebuild():
    cfg = MpcConfig(d_min=1.0, z_min=0.0)
    mpc = NetMpc(cfg, paper_graph(), np.ones(6))
    xr, ur = static_reference(HEXAGON, H)
    x = ground_start(HEXAGON, seed=2)
    centre = HEXAGON.mean(axis=0)
    for k, count in enumerate([0, 1, 3, 0, 2, 6, 1, 0] * 3):
        obs = np.array([[*(centre + [0.0, 0.0, -4.0 + j]), 0.5] for j in range(count)]).reshape(-1, 4)
        if k == 1:
            built = (mpc.builds, len(mpc._problems))
        r = mpc.tick_prepared(x, k * TS, obs) if k % 2 and k > 1 else mpc.tick(x, xr, ur, k * TS, obs)
        assert r.ok, r.status
        x = dq.step(x, r.u, TS)
        mpc.prepare(xr, ur)
        if count:
            p = dq.translation(x)
            gap = np.linalg.norm(p[:, None] - obs[None, :, :3], axis=-1) - obs[:, 3]
            assert gap.min() >= -1e-6
    assert (mpc.builds, len(mpc._problems)) == built
    # malformed obstacles are refused loudly, never raised
    for bad in (np.zeros((2, 3)), np.array([[0.0, 0, 0, -1.0]]), np.array([[np.nan, 0, 0, 1.0]])):
        r = mpc.tick(x, xr, ur, 0.0, bad)
        assert not r.ok and "obstacles" in r.status and not r.u.any()


def test_no_obstacles_is_bit_identical():
    # obstacles None, an empty (0, 4) array and no argument at all: the same bits, tick after tick,
    # in whole ticks and prepared ones
    cfg = MpcConfig(d_min=1.0, z_min=0.0)
    mpcs = [NetMpc(cfg, paper_graph(), np.ones(6)) for _ in range(3)]
    xr, ur = static_reference(HEXAGON, H)
    xs = [ground_start(HEXAGON, seed=5)] * 3
    for k in range(25):
        args = [(), (None,), (np.zeros((0, 4)),)]
        if k % 2:
            res = [m.tick_prepared(x, k * TS, *a) for m, x, a in zip(mpcs, xs, args)]
        else:
            res = [m.tick(x, xr, ur, k * TS, *a) for m, x, a in zip(mpcs, xs, args)]
        assert all(r.ok for r in res)
        assert np.array_equal(res[0].u, res[1].u) and np.array_equal(res[0].u, res[2].u)
        assert res[0].cost == res[1].cost == res[2].cost
        xs = [dq.step(x, r.u, TS) for x, r in zip(xs, res)]
        for m in mpcs:
            m.prepare(xr, ur)


def test_obstacle_slots_nearest_within_reach():
    pos = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    obs = np.array([[3.0, 0, 0, 1.0], [1.5, 0, 0, 0.5], [50.0, 0, 0, 1.0], [9.0, 0, 0, 0.5]])
    slots, left = obstacle_slots(pos, obs, 2, 5.0)
    assert np.array_equal(slots[0], obs[[1, 0]])  # nearest surface first
    assert np.array_equal(slots[1, 0], obs[3])
    assert np.array_equal(slots[1, 1], [1010.0, 0, 0, 0])  # unused: 1 km away, radius 0
    assert left == 0  # (vehicle 1's others are more than 5 m away)
    slots, left = obstacle_slots(pos, obs, 1, 100.0)
    assert left == 3 + 3 and np.array_equal(slots[:, 0], obs[[1, 3]])


@pytest.mark.parametrize("prebuild", [True, False])
def test_first_tick_after_a_drop_is_not_a_rebuild(prebuild):
    # 6 vehicles: with prebuild (the warm-up) a vehicle leaving and coming back builds nothing;
    # without it the tick builds only the condensed problem, leaving the sparse fallback QP (the
    # ~0.8 s part) to prebuild, in idle time
    cfg = MpcConfig(d_min=1.0, z_min=0.0)
    mpc = NetMpc(cfg, paper_graph(), np.ones(6))
    xr, ur = static_reference(HEXAGON, H)
    x = ground_start(HEXAGON, seed=1)
    r = mpc.tick(x, xr, ur)
    assert r.ok and mpc.builds == 1
    whole = next(iter(mpc._problems.values()))
    assert whole.fallback is not None  # the warm-up's own problem: as before
    if prebuild:
        assert mpc.prebuild()
        assert mpc.builds == 1 + 6
    built = mpc.builds
    x = dq.step(x, r.u, TS)
    gone = x.copy()
    gone[2] = np.nan  # stale: dropped, and now an obstacle where it was last seen
    r = mpc.tick(gone, xr, ur, TS, np.array([[*dq.translation(x[2]), 1.5]]))
    assert r.ok and not r.active[2] and not r.u[2].any()
    prob = mpc._last_problem
    assert prob is not whole and prob.n == 5
    if prebuild:
        assert mpc.builds == built and prob.fallback is not None
    else:
        assert mpc.builds == built + 1 and prob.fallback is None and prob.fallback_pending
        assert mpc.prebuild(budget_s=0.0) is False  # nothing started: the budget is spent
        assert mpc.prebuild() and prob.fallback is not None and not prob.fallback_pending
    built = mpc.builds
    r = mpc.tick(dq.step(x, r.u, TS), xr, ur, 2 * TS)  # it comes back
    assert r.ok and r.active.all() and mpc._last_problem is whole and mpc.builds == built
