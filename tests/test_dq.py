"""Algebraic identities of commander.dq and a cross-check against the independent dqrobotics."""

import casadi as ca
import numpy as np
import pytest

from commander import dq

RNG = np.random.default_rng(7)
N = 1000


def random_quaternions(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_poses(n: int = N) -> np.ndarray:
    return dq.from_pose(RNG.uniform(-50, 50, size=(n, 3)), random_quaternions(n))


def random_dq(n: int = N) -> np.ndarray:
    return RNG.normal(size=(n, 8))


def test_hamilton_operators_commute_products():
    a, b = random_dq(), random_dq()
    ab = dq.mul(a, b)
    assert np.allclose(np.einsum("nij,nj->ni", dq.hplus8(a), b), ab, atol=1e-12)
    assert np.allclose(np.einsum("nij,nj->ni", dq.hminus8(b), a), ab, atol=1e-12)
    # and their 4 x 4 blocks for quaternions: the primary part of a rotation-only product
    p, q = a[:, :4], b[:, :4]
    pq = dq.mul(np.concatenate([p, 0 * p], 1), np.concatenate([q, 0 * q], 1))[:, :4]
    assert np.allclose(np.einsum("nij,nj->ni", dq.hplus4(p), q), pq, atol=1e-12)
    assert np.allclose(np.einsum("nij,nj->ni", dq.hminus4(q), p), pq, atol=1e-12)


def test_conjugate_operator():
    a = random_dq()
    assert np.allclose(dq.conj(a), a @ dq.C8.T)
    # (ab)* = b* a*
    b = random_dq()
    assert np.allclose(dq.conj(dq.mul(a, b)), dq.mul(dq.conj(b), dq.conj(a)), atol=1e-12)


def test_error_is_linear_in_state():
    x, xd = random_poses(), random_poses()
    lin = 1 * dq.IDENTITY - np.einsum("nij,jk,nk->ni", dq.hminus8(xd), dq.C8, x)
    assert np.allclose(dq.error(x, xd), lin, atol=1e-12)
    assert np.allclose(dq.error(xd, xd), 0, atol=1e-12)
    # error_matrix is that map, numeric and symbolic
    assert np.allclose(dq.IDENTITY - np.einsum("nij,nj->ni", dq.error_matrix(xd), x), dq.error(x, xd),
                       atol=1e-12)
    sym = ca.SX.sym("xd", 8)
    m = ca.Function("m", [sym], [dq.error_matrix(sym)])
    assert np.allclose(np.array(m(xd[0])), dq.error_matrix(xd[0]), atol=1e-15)


def test_pose_round_trip_and_unit_norm():
    p, q = RNG.uniform(-50, 50, size=(N, 3)), random_quaternions(N)
    x = dq.from_pose(p, q)
    assert np.allclose(dq.translation(x), p, atol=1e-12)
    assert np.allclose(dq.rotation(x), q)
    assert np.allclose(dq.norm(x), dq.IDENTITY, atol=1e-12)
    yaw = RNG.uniform(-np.pi, np.pi, N)
    assert np.allclose(dq.yaw(dq.from_position_yaw(p, yaw)), yaw, atol=1e-12)


def test_exp_log_inverse():
    x = random_poses()
    x = dq.canonicalize(x, np.tile(dq.IDENTITY, (N, 1)))  # log picks the w >= 0 cover
    assert np.allclose(dq.exp(dq.log(x)), x, atol=1e-10)
    # near the identity the Taylor branch must agree as well
    small = dq.from_pose(RNG.normal(size=(N, 3)) * 1e-5, dq.yaw_quaternion(RNG.normal(size=N) * 1e-5))
    assert np.allclose(dq.exp(dq.log(small)), small, atol=1e-14)


def test_exact_exp_matches_matrix_exponential():
    from scipy.linalg import expm

    for h in RNG.normal(size=(50, 8)):
        h[[0, 4]] = 0.0
        assert np.allclose(dq.exp_exact(h), expm(dq.hplus8(h))[:, 0], atol=1e-12)


@pytest.mark.parametrize("exact", [True, False])
def test_step_preserves_unit_norm(exact):
    x = random_poses()
    u = RNG.uniform(-2, 2, size=(N, 6))
    for _ in range(50):
        x = dq.step(x, u, 0.2, exact=exact)
    assert np.allclose(dq.norm(x), dq.IDENTITY, atol=1e-9)


def test_small_step_velocity_equals_command():
    x = random_poses()
    u = RNG.uniform(-1, 1, size=(N, 6))
    h = 1e-6
    v_num = (dq.translation(dq.step(x, u, h)) - dq.translation(x)) / h
    assert np.allclose(v_num, u[:, 3:], atol=1e-4)
    # the exact step holds v and w constant over a long step too: rotation about a moving point
    w, v = u[:, :3], u[:, 3:]
    xi = dq.twist(w, v, dq.translation(x))
    w2, v2 = dq.velocity_from_twist(xi, dq.translation(x))
    assert np.allclose(w2, w) and np.allclose(v2, v)


def test_exact_step_integrates_held_twist():
    # eq. 9 with the twist held over Ts (zero-order hold) is a screw motion; the exact step
    # must match a fine Runge-Kutta integration of x_dot = (1/2) xi x, the chart only roughly
    x = dq.from_position_yaw(np.array([1.0, 2.0, 3.0]), 0.3)
    u = np.array([0, 0, 1.0, 1.0, 0, 0])
    xi = dq.twist(u[:3], u[3:], dq.translation(x))
    f = lambda y: 0.5 * dq.mul(xi, y)  # noqa: E731
    y, h = x.copy(), 0.2 / 2000
    for _ in range(2000):
        k1 = f(y)
        k2 = f(y + h / 2 * k1)
        k3 = f(y + h / 2 * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.allclose(dq.step(x, u, 0.2), y, atol=1e-12)
    chart_err = np.linalg.norm(dq.translation(dq.step(x, u, 0.2, exact=False)) - dq.translation(y))
    assert 1e-3 < chart_err < 0.1


def test_double_cover_canonicalisation():
    x, xd = random_poses(), random_poses()
    c = dq.canonicalize(-x, xd)
    assert np.all(dq.mul(dq.conj(c), xd)[:, 0] >= 0)
    assert np.allclose(np.abs(np.sum(c * x, axis=1)), np.sum(x * x, axis=1))


def test_symbolic_matches_numeric():
    xs, us = ca.SX.sym("x", 8), ca.SX.sym("u", 6)
    f = ca.Function("f", [xs, us], [dq.step(xs, us, 0.2), dq.error(xs, xs * 0 + dq.IDENTITY)])
    jac = ca.Function("j", [xs, us], [ca.jacobian(dq.step(xs, us, 0.2), us)])
    for x, u in zip(random_poses(20), RNG.uniform(-1, 1, (20, 6))):
        y, e = f(x, u)
        assert np.allclose(np.array(y).ravel(), dq.step(x, u, 0.2), atol=1e-12)
        assert np.allclose(np.array(e).ravel(), dq.error(x, dq.IDENTITY), atol=1e-12)
    # zero angular velocity is a removable singularity: the Jacobian must stay finite there
    assert np.all(np.isfinite(np.array(jac(dq.IDENTITY, np.zeros(6)))))


def test_numeric_fast_paths_match_the_component_formulas():
    # step, translation, canonicalize, normalize and from_pose have whole-array numeric paths beside the
    # component formulas (which the symbolic model uses); both must agree on every branch of
    # the small-angle series: all rotations small, none, and a batch mixing both
    xs, us = ca.SX.sym("x", 8), ca.SX.sym("u", 6)
    sym = ca.Function("f", [xs, us], [dq.step(xs, us, 0.2), dq.translation(xs), dq.normalize(2.0 * xs),
                                      dq.canonicalize(-xs, ca.DM(dq.IDENTITY)), dq.from_pose(us[3:], xs[:4])])
    x = random_poses(30)
    u = RNG.uniform(-1, 1, (30, 6))
    for w_scale in (1.0, 1e-5, 0.0):
        uu = u.copy()
        uu[: 15 if w_scale else 30, :3] *= w_scale  # first half scaled (all of it for 0)
        ref = [np.array(r).T for r in sym.map(30)(x.T, uu.T)]
        got = [dq.step(x, uu, 0.2), dq.translation(x), dq.normalize(2.0 * x),
               dq.canonicalize(-x, dq.IDENTITY), dq.from_pose(uu[:, 3:], x[:, :4])]
        for r, g in zip(ref, got):
            np.testing.assert_allclose(g, r, atol=1e-12)
    # batched shapes broadcast like the component path (the safety filter steps (n, 3) twists)
    stepped = dq.step(np.broadcast_to(dq.IDENTITY, (4, 3, 8)), RNG.normal(size=(4, 3, 6)), 0.2)
    assert stepped.shape == (4, 3, 8)


def test_against_dqrobotics():
    import dqrobotics as dqr

    x, y = random_poses(), random_poses()
    xi = dq.twist(RNG.uniform(-1, 1, (N, 3)), RNG.uniform(-1, 1, (N, 3)), dq.translation(x))
    for a, b, h in zip(x, y, xi):
        A, B, Hh = dqr.DQ(a), dqr.DQ(b), dqr.DQ(0.1 * h)
        assert np.allclose(dqr.vec8(A * B), dq.mul(a, b), atol=1e-12)
        assert np.allclose(dqr.vec8(A.conj()), dq.conj(a), atol=1e-12)
        assert np.allclose(dqr.hamiplus8(A), dq.hplus8(a), atol=1e-12)
        assert np.allclose(dqr.haminus8(A), dq.hminus8(a), atol=1e-12)
        assert np.allclose(dqr.vec8(dqr.log(A)), dq.log(a), atol=1e-12)
        assert np.allclose(dqr.vec8(dqr.exp(Hh)), dq.exp(0.1 * h), atol=1e-12)
        assert np.allclose(dqr.vec3(A.translation()), dq.translation(a), atol=1e-12)
