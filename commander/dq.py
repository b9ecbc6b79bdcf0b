"""Dual-quaternion algebra, written once for numpy arrays and CasADi symbols.

A dual quaternion is stored as its vec8 (paper eq. 3): ``[r0 r1 r2 r3 d0 d1 d2 d3]`` for
``x = r + eps d``. Numeric inputs are arrays whose *last* axis has length 8 (any leading
batch shape, e.g. one row per vehicle); symbolic inputs are CasADi column vectors (8x1
SX/MX). Every formula below is expressed on the components, so the same code path serves
the numeric simulator, the stub and the symbolic MPC model (no second copy to drift).

Conventions (DESIGN section 3): pose ``x = r + eps (1/2) p r``; twist in the inertial frame
``xi = w + eps (v + p x w)``; ``x_dot = (1/2) xi x``; discrete step
``x_{k+1} = exp(Ts xi / 2) x_k``. ``exp``/``log`` are DQ Robotics' decoupled chart;
``exp_exact`` is the algebra's true exponential (used for prediction).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

Array = Any  # numpy.ndarray (..., 8) or casadi SX/MX/DM column

C8 = np.diag([1.0, -1.0, -1.0, -1.0, 1.0, -1.0, -1.0, -1.0])
IDENTITY = np.array([1.0, 0, 0, 0, 0, 0, 0, 0])
_C8_DIAG = np.diag(C8).copy()
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])  # (p x a)_i = p_{i+1} a_{i+2} - p_{i+2} a_{i+1}

# Below this squared angle the trigonometric ratios use their Taylor series: exact to
# double precision there, and free of the 0/0 that would poison automatic differentiation.
_SMALL2 = 1e-6


# --------------------------------------------------------------------------- backend
def _is_sym(x: Array) -> bool:
    return isinstance(x, (ca.SX, ca.MX, ca.DM))


def _parts(x: Array, n: int) -> list:
    if _is_sym(x):
        return [x[i] for i in range(n)]
    x = np.asarray(x, dtype=float)
    return [x[..., i] for i in range(n)]


def _join(parts: list, like: Array) -> Array:
    if _is_sym(like):
        return ca.vertcat(*parts)
    return np.stack(np.broadcast_arrays(*parts), axis=-1)


def _halves(x: Array) -> tuple[Array, Array]:
    """(primary, dual) quaternions as whole blocks: 4-rows of a column, or the last axis split."""
    if _is_sym(x):
        return x[:4], x[4:]
    x = np.asarray(x, dtype=float)
    return x[..., :4], x[..., 4:]


def _dot(a: Array, b: Array) -> Array:
    """Euclidean inner product of blocks (kept as a trailing axis of 1 for numpy)."""
    return ca.dot(a, b) if _is_sym(a) or _is_sym(b) else (a[..., None, :] @ b[..., :, None])[..., 0]


def _cat(*blocks: Array) -> Array:
    """Blocks joined along the component axis (numpy: leading axes broadcast)."""
    if any(_is_sym(b) for b in blocks):
        return ca.vertcat(*blocks)
    try:
        return np.concatenate(blocks, axis=-1)
    except ValueError:  # leading axes that differ: broadcast them first
        blocks = tuple(np.asarray(b, dtype=float) for b in blocks)
        lead = np.broadcast_shapes(*(b.shape[:-1] for b in blocks))
        return np.concatenate([np.broadcast_to(b, lead + b.shape[-1:]) for b in blocks], axis=-1)


def _cross(p: Array, a: Array) -> Array:
    """p x a of 3-blocks."""
    if _is_sym(p) or _is_sym(a):
        return ca.cross(p, a)
    p, a = np.asarray(p, dtype=float), np.asarray(a, dtype=float)
    return p.take(_NEXT, axis=-1) * a.take(_PREV, axis=-1) - p.take(_PREV, axis=-1) * a.take(_NEXT, axis=-1)


def _fn(x: Array):
    """The math namespace of x's backend (numpy or casadi)."""
    return ca if _is_sym(x) else np


def _where(cond, a, b, like: Array):
    return ca.if_else(cond, a, b) if _is_sym(like) else np.where(cond, a, b)


def _matrix(rows: list[list], like: Array) -> Array:
    if _is_sym(like):
        return ca.vertcat(*[ca.horzcat(*r) for r in rows])
    cols = [np.stack(np.broadcast_arrays(*r), axis=-1) for r in rows]
    return np.stack(cols, axis=-2)


# ------------------------------------------------------------------------ quaternions
def _qmul(a: list, b: list) -> list:
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return [
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    ]


def _qconj(a: list) -> list:
    return [a[0], -a[1], -a[2], -a[3]]


def _h4plus(q: list) -> list[list]:
    q1, q2, q3, q4 = q
    return [[q1, -q2, -q3, -q4], [q2, q1, -q4, q3], [q3, q4, q1, -q2], [q4, -q3, q2, q1]]


def _h4minus(q: list) -> list[list]:
    q1, q2, q3, q4 = q
    return [[q1, -q2, -q3, -q4], [q2, q1, q4, -q3], [q3, -q4, q1, q2], [q4, q3, -q2, q1]]


def _table(parts: Callable[[list, list], list], m: int, k: int) -> np.ndarray:
    """The bilinear map ``parts`` (an m- and a k-vector's components -> components) as a table T
    with parts(a, b)_i = sum_jl a_j T[j, l, i] b_l, read off the component formula on basis pairs
    (one source of truth), reshaped (m, k out): numeric batches then take two matmuls, not one
    small op per term (~1.4 us each, whatever the batch)."""
    t = np.array([[parts(list(ej), list(el)) for el in np.eye(k)] for ej in np.eye(m)])
    return t.reshape(m, -1)


def _fixed(a: np.ndarray, table: np.ndarray, k: int) -> np.ndarray:
    """The map b -> parts(a, b) of ``_table`` per batch element, as M with parts(a, b) = b M:
    (..., m) -> (..., k, out). Transposed, the matrices H+ / H- of a product."""
    return (a @ table).reshape(*a.shape[:-1], k, -1)


def _bilinear(a: np.ndarray, table: np.ndarray, b: np.ndarray) -> np.ndarray:
    """parts(a, b) per batch element (``_table``): (..., m), (m, k out), (..., k) -> (..., out)."""
    return (b[..., None, :] @ _fixed(a, table, b.shape[-1]))[..., 0, :]


def _h8(h4, x: Array) -> Array:
    c = _parts(x, 8)
    p, d = h4(c[:4]), h4(c[4:])
    zero = 0.0 * c[0]
    rows = [p[i] + [zero] * 4 for i in range(4)] + [d[i] + p[i] for i in range(4)]
    return _matrix(rows, x)


def hplus8(x: Array) -> Array:
    """H+8(x) (eq. 4): vec8(x y) = H+8(x) vec8(y)."""
    if _is_sym(x):
        return _h8(_h4plus, x)
    return np.swapaxes(_fixed(np.asarray(x, dtype=float), _PRODUCT, 8), -1, -2)


def hminus8(x: Array) -> Array:
    """H-8(x) (eq. 4): vec8(y x) = H-8(x) vec8(y)."""
    if _is_sym(x):
        return _h8(_h4minus, x)
    return np.swapaxes(_fixed(np.asarray(x, dtype=float), _PRODUCT_RIGHT, 8), -1, -2)


_Q_PRODUCT = _table(_qmul, 4, 4)
_Q_PRODUCT_RIGHT = _Q_PRODUCT.reshape(4, 4, 4).transpose(1, 0, 2).reshape(4, 16)


def hplus4(q: Array) -> Array:
    """H+4(q): vec4(q p) = H+4(q) vec4(p) for quaternions (w x y z), batched over leading axes."""
    if _is_sym(q):
        return _matrix(_h4plus(_parts(q, 4)), q)
    return np.swapaxes(_fixed(np.asarray(q, dtype=float), _Q_PRODUCT, 4), -1, -2)


def hminus4(q: Array) -> Array:
    """H-4(q): vec4(p q) = H-4(q) vec4(p)."""
    if _is_sym(q):
        return _matrix(_h4minus(_parts(q, 4)), q)
    return np.swapaxes(_fixed(np.asarray(q, dtype=float), _Q_PRODUCT_RIGHT, 4), -1, -2)


def qmul(a: Array, b: Array) -> Array:
    """Quaternion product a b (w x y z), batched over leading axes."""
    if _is_sym(a) or _is_sym(b):
        return _join(_qmul(_parts(a, 4), _parts(b, 4)), a if _is_sym(a) else b)
    return _bilinear(np.asarray(a, dtype=float), _Q_PRODUCT, np.asarray(b, dtype=float))


# -------------------------------------------------------------------- dual quaternions
def _mul_parts(pa: list, pb: list) -> list:
    r = _qmul(pa[:4], pb[:4])
    return r + [u + v for u, v in zip(_qmul(pa[:4], pb[4:]), _qmul(pa[4:], pb[:4]))]


_PRODUCT = _table(_mul_parts, 8, 8)  # vec8(a b) = a T b
_PRODUCT_RIGHT = _PRODUCT.reshape(8, 8, 8).transpose(1, 0, 2).reshape(8, 64)  # the same, by the right factor


def mul(a: Array, b: Array) -> Array:
    """Product a b."""
    if _is_sym(a) or _is_sym(b):
        return _join(_mul_parts(_parts(a, 8), _parts(b, 8)), a if _is_sym(a) else b)
    return _bilinear(np.asarray(a, dtype=float), _PRODUCT, np.asarray(b, dtype=float))


def conj(x: Array) -> Array:
    """Conjugate x* (eq. 7: vec8(x*) = C8 vec8(x))."""
    if _is_sym(x):
        c = _parts(x, 8)
        return _join(_qconj(c[:4]) + _qconj(c[4:]), x)
    return np.asarray(x, dtype=float) * _C8_DIAG


def norm(x: Array) -> Array:
    """Dual-number norm |x| = sqrt(x* x) as a DQ: [|r|, 0,0,0, (r.d)/|r|, 0,0,0]."""
    c = _parts(x, 8)
    f = _fn(x)
    nr = f.sqrt(sum(v * v for v in c[:4]))
    nd = sum(u * v for u, v in zip(c[:4], c[4:])) / nr
    z = 0.0 * nr
    return _join([nr, z, z, z, nd, z, z, z], x)


def _translation_parts(c: list) -> list:
    t = _qmul(c[4:], _qconj(c[:4]))
    return [2.0 * t[1], 2.0 * t[2], 2.0 * t[3]]


_TRANSLATION = _table(lambda d, r: _translation_parts([*r, *d]), 4, 4)  # p = d T r (dual, primary parts)


def translation(x: Array) -> Array:
    """Position p (3 components) of a pose: p = 2 D(x) P(x)*."""
    if _is_sym(x):
        return _join(_translation_parts(_parts(x, 8)), x)
    x = np.asarray(x, dtype=float)
    return _bilinear(x[..., 4:], _TRANSLATION, x[..., :4])


def rotation(x: Array) -> Array:
    """Unit quaternion r (w, x, y, z) of a pose."""
    return _join(_parts(x, 4), x)


def normalize(x: Array) -> Array:
    """Nearest unit DQ: unit rotation, translation kept, non-unit dual component dropped."""
    if not _is_sym(x):
        x = np.asarray(x, dtype=float)
    r, d = _halves(x)
    n2 = _dot(r, r)
    inv = 1.0 / _fn(x).sqrt(n2)
    # d = (1/2) p r + a r with a scalar (the non-unit part): d - (r.d / |r|^2) r drops a r
    return _cat(r * inv, (d - (_dot(r, d) / n2) * r) * inv)


def from_pose(p: Array, q: Array) -> Array:
    """Unit DQ from position p (3) and unit quaternion q (w, x, y, z) (eq. 8):
    r = q, d = (1/2) (0, p) q = (1/2) (-p.q_v, q_0 p + p x q_v)."""
    if _is_sym(p) or _is_sym(q):
        return _cat(q, _join(_pose_dual(_parts(p, 3), _parts(q, 4)), q if _is_sym(q) else p))
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    return _cat(q, _bilinear(p, _FROM_POSE, q))


def _pose_dual(p: list, q: list) -> list:
    return [0.5 * v for v in _qmul([0.0 * q[0], *p], q)]


_FROM_POSE = _table(_pose_dual, 3, 4)  # d = p T q


def yaw_quaternion(yaw: Array) -> Array:
    """Unit quaternion of a rotation by yaw about +z."""
    f = _fn(yaw)
    h = 0.5 * yaw
    z = 0.0 * yaw
    return _join([f.cos(h), z, z, f.sin(h)], yaw if _is_sym(yaw) else np.asarray(yaw, float)[..., None])


def from_position_yaw(p: Array, yaw: Array) -> Array:
    """Unit DQ of a level pose: position p (3) and heading yaw about +z."""
    return from_pose(p, yaw_quaternion(yaw))


def level(x: Array) -> Array:
    """The pose without its roll and pitch: same position and heading, attitude level."""
    return from_position_yaw(translation(x), yaw(x))


def yaw(x: Array) -> Array:
    """Heading (rotation about +z, ZYX convention) of a pose."""
    w, a, b, c = _parts(x, 4)
    f = _fn(x)
    return f.arctan2(2 * (w * c + a * b), 1 - 2 * (b * b + c * c))


def canonicalize(x: Array, x_ref: Array) -> Array:
    """Pick the sign of x (x and -x are one pose) so that Re(x* x_ref) >= 0 (double cover)."""
    if not _is_sym(x):
        x = np.asarray(x, dtype=float)
    s = _dot(_halves(x)[0], _halves(x_ref)[0])  # Re(r_x* r_ref)
    return _where(s < 0, -x, x, x)


def error(x: Array, x_d: Array) -> Array:
    """Invariant tracking error e = 1 - x* x_d (eq. 24); linear in x for a fixed x_d."""
    xe = mul(conj(x), x_d)
    return (ca.DM(IDENTITY) if _is_sym(xe) else IDENTITY) - xe


def error_matrix(x_d: Array) -> Array:
    """M with error(x, x_d) = 1 - M vec8(x): M = H-8(x_d) C8 (vec8(x* x_d) = H-8(x_d) C8 x)."""
    if _is_sym(x_d):
        return ca.mtimes(hminus8(x_d), ca.DM(C8))
    return hminus8(x_d) * _C8_DIAG  # (C8 diagonal: its columns scaled)


# ------------------------------------------------------------------------ exp and log
def _sinc_terms(phi2, like: Array):
    """cos(phi), sin(phi)/phi and (cos(phi) - sin(phi)/phi)/phi^2 as functions of phi^2."""
    f = _fn(like)
    small = phi2 < _SMALL2
    # numeric, one branch for the whole batch when it can: a hovering swarm is all small
    count = None if _is_sym(like) else np.count_nonzero(small)
    if count != 0:
        def series(x, c0, c1, c2):
            return c0 + x * (c1 + x * c2)

        if count is None:
            cos_s, s_s, c3_s = (series(phi2, *c) for c in _SERIES.T.tolist())
        else:  # the three in one pass (numeric ops cost per call, not per element)
            both = series(np.asarray(phi2)[..., None], *_SERIES)
            cos_s, s_s, c3_s = both[..., 0], both[..., 1], both[..., 2]
            if count == np.size(small):
                return cos_s, s_s, c3_s
    safe2 = phi2 if count == 0 else _where(small, 1.0, phi2, like)
    phi = f.sqrt(safe2)
    cos_b = f.cos(phi)
    s_b = f.sin(phi) / phi
    c3_b = (cos_b - s_b) / safe2
    if count == 0:
        return cos_b, s_b, c3_b
    return _where(small, cos_s, cos_b, like), _where(small, s_s, s_b, like), _where(small, c3_s, c3_b, like)


# cos(phi), sin(phi)/phi, (cos(phi) - sin(phi)/phi)/phi^2 to second order in phi^2 (rows: powers)
_SERIES = np.array([[1.0, 1.0, -1.0 / 3], [-1.0 / 2, -1.0 / 6, 1.0 / 30], [1.0 / 24, 1.0 / 120, -1.0 / 840]])


def exp(h: Array) -> Array:
    """DQ Robotics' exp of a pure DQ h = a + eps b: exp(a) + eps b exp(a) (a decoupled chart)."""
    c = _parts(h, 8)
    a = c[1:4]
    cos_p, s, _ = _sinc_terms(sum(v * v for v in a), h)
    r = [cos_p, s * a[0], s * a[1], s * a[2]]
    return _join(r + _qmul([0.0 * cos_p] + c[5:8], r), h)


def exp_exact(h: Array) -> Array:
    """The algebra's exponential of a pure DQ h = a + eps b (closed form, DESIGN section 3),
    on 3-blocks (numpy: the whole batch in a few calls; the stub steps every vehicle at 100 Hz)."""
    if not _is_sym(h):
        h = np.asarray(h, dtype=float)
    a, b = (h[1:4], h[5:8]) if _is_sym(h) else (h[..., 1:4], h[..., 5:8])
    cos_p, s, c3 = _sinc_terms(_dot(a, a), h)
    ab = _dot(a, b)
    return _cat(cos_p, s * a, -ab * s, s * b + (ab * c3) * a)


def log(x: Array) -> Array:
    """DQ Robotics' log of a unit DQ: (1/2)(phi n + eps p), with r = cos(phi/2) + n sin(phi/2)."""
    c = _parts(x, 8)
    f = _fn(x)
    w, v = c[0], c[1:4]
    n2 = sum(u * u for u in v)
    small = n2 < _SMALL2
    nv = f.sqrt(_where(small, 1.0, n2, x))
    ratio_b = f.arctan2(nv, w) / nv
    # atan2(|v|, w)/|v| for a unit quaternion near identity: (1/w)(1 - n2/(3 w^2)), w ~ 1
    ratio_s = (1 - n2 / (3 * w * w)) / w
    ratio = _where(small, ratio_s, ratio_b, x)
    p = translation(x)
    pp = _parts(p, 3)
    z = 0.0 * w
    return _join([z] + [ratio * u for u in v] + [z] + [0.5 * u for u in pp], x)


# ------------------------------------------------------------------------- kinematics
def twist(w: Array, v: Array, p: Array) -> Array:
    """Inertial-frame twist xi = w + eps (v + p x w) (eq. 10) from world angular/linear velocity."""
    if not any(_is_sym(t) for t in (w, v, p)):
        w, v, p = (np.asarray(t, dtype=float) for t in (w, v, p))
        d = v + _cross(p, w)
        xi = np.zeros(d.shape[:-1] + (8,))
        xi[..., 1:4], xi[..., 5:8] = w, d
        return xi
    z = 0.0 * w[0]
    return _cat(z, w, z, v + _cross(p, w))


def _split_u(u: Array) -> tuple[Array, Array]:
    if _is_sym(u):
        return u[0:3], u[3:6]
    u = np.asarray(u, dtype=float)
    return u[..., 0:3], u[..., 3:6]


def step(x: Array, u: Array, ts: float, exact: bool = True) -> Array:
    """One discrete step x+ = exp(Ts xi / 2) x (eq. 11) for input u = (w, v), world ENU.

    ``exact=True`` uses the true exponential (exact for a twist held constant over Ts);
    ``exact=False`` is the paper's DQ Robotics chart (first-order in translation under rotation).
    """
    w, v = _split_u(u)
    xi = twist(w, v, translation(x))
    e = (exp_exact if exact else exp)(0.5 * ts * xi)
    return mul(e, x)


def velocity_from_twist(xi: Array, p: Array) -> tuple[Array, Array]:
    """Inverse of twist(): (w, v) from xi and the position p."""
    c = _parts(xi, 8)
    ww = c[1:4]
    pp = _parts(p, 3)
    cross = [
        pp[1] * ww[2] - pp[2] * ww[1],
        pp[2] * ww[0] - pp[0] * ww[2],
        pp[0] * ww[1] - pp[1] * ww[0],
    ]
    return _join(ww, xi), _join([c[5 + i] - cross[i] for i in range(3)], xi)
