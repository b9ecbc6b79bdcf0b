"""Frame conversions at the link boundary (DESIGN section 3): pure functions, no I/O.

The swarm has ONE world frame: ENU (x east, y north, z up) at a geodetic origin. Every PX4
vehicle has its own local NED frame at its own EKF origin, so each vehicle gets a
:class:`VehicleAnchor`: the constant offset (and the tiny tangent-plane rotation, ~d/R_earth) from
its local frame into the world frame, computed once from the 1e-7 deg integers of its origin
through pymap3d. Motion then comes from the float LOCAL_POSITION_NED; setpoints go back through
the inverse map into that vehicle's own frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d
from scipy.spatial.transform import Rotation

from commander import dq

# Vector maps: ENU <- NED swaps x/y and negates z (its own inverse); FLU <- FRD negates y/z.
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FRD_FLU = np.diag([1.0, -1.0, -1.0])


_SWAP, _FLIP = np.array([1, 0, 2]), np.array([1.0, 1.0, -1.0])


def ned_to_enu(v: np.ndarray | list | tuple) -> np.ndarray:
    """(n, e, d) -> (e, n, u) for positions and velocities; works on (..., 3)."""
    return np.asarray(v, dtype=float)[..., _SWAP] * _FLIP


def enu_to_ned(v: np.ndarray | list | tuple) -> np.ndarray:
    """(e, n, u) -> (n, e, d); the same swap (the map is an involution)."""
    return ned_to_enu(v)


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """Heading from north clockwise -> heading from east counter-clockwise, wrapped to (-pi, pi]."""
    return wrap_pi(math.pi / 2 - yaw_ned)


def yaw_enu_to_ned(yaw_enu: float) -> float:
    return wrap_pi(math.pi / 2 - yaw_enu)


def wrap_pi(a: float) -> float:
    """Angle wrapped into (-pi, pi]."""
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


def _quat_to_matrix(q_wxyz: np.ndarray | list | tuple) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def frd_to_ned(q_wxyz: np.ndarray | list | tuple, v_frd: np.ndarray | list | tuple) -> np.ndarray:
    """A body-FRD vector in NED, by the attitude q (w, x, y, z; FRD -> NED)."""
    return _quat_to_matrix(q_wxyz) @ np.asarray(v_frd, dtype=float)


def _matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) quaternions (w, x, y, z) with w >= 0."""
    q = Rotation.from_matrix(m).as_quat()[..., [3, 0, 1, 2]]
    return np.negative(q, out=q, where=q[..., :1] < 0)


def local_to_world(offset: np.ndarray | float, rot: np.ndarray, x_ned: np.ndarray | list | tuple
                   ) -> np.ndarray:
    """offset + rot @ ned_to_enu(x): a vehicle's local NED vector in the world ENU frame (offset 0
    for velocities). Broadcasts over leading axes, so one call serves a whole swarm."""
    return offset + (rot @ ned_to_enu(x_ned)[..., None])[..., 0]


# R_ENU_NED and R_FRD_FLU are half turns about (1, 1, 0)/sqrt(2) and x: q_enu_flu = q_world *
# Q_ENU_NED * q_ned_frd * Q_FRD_FLU, with the two constants folded into one 4 x 4 map
_Q_ENU_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
_Q_FRD_FLU = np.array([0.0, 1.0, 0.0, 0.0])
_FRAMES = dq.hplus4(_Q_ENU_NED) @ dq.hminus4(_Q_FRD_FLU)  # its own inverse up to sign (both half turns)


def _unit_w_positive(q: np.ndarray) -> np.ndarray:
    return q * np.copysign(1.0 / np.sqrt(np.einsum("...i,...i->...", q, q)), q[..., 0])[..., None]


def q_ned_frd_to_enu_flu(q_wxyz: np.ndarray | list | tuple, q_world: np.ndarray | None = None) -> np.ndarray:
    """PX4 attitude (body FRD -> world NED, w x y z) -> body FLU -> world ENU unit quaternion.

    ``q_world`` optionally rotates the vehicle's local ENU into the swarm ENU (the anchor's
    ``quat``). Broadcasts over leading axes ((m, 4) quaternions, (m, 4) anchors). Quaternion
    products, not rotation matrices: through matrices (scipy's Rotation) the map took ~90 us
    for 50 vehicles between telemetry and setpoint, ~60 of them matrix -> quaternion.
    """
    q = np.asarray(q_wxyz, dtype=float) @ _FRAMES.T
    if q_world is not None:
        q = dq.qmul(q_world, q)
    return _unit_w_positive(q)


def q_enu_flu_to_ned_frd(q_wxyz: np.ndarray | list | tuple, q_world: np.ndarray | None = None) -> np.ndarray:
    """Inverse of :func:`q_ned_frd_to_enu_flu` (what SET_ATTITUDE_TARGET wants)."""
    q = np.asarray(q_wxyz, dtype=float)
    if q_world is not None:
        q = dq.qmul(np.asarray(q_world, dtype=float) * [1.0, -1.0, -1.0, -1.0], q)
    return _unit_w_positive(q @ _FRAMES.T)


def world_poses(offset: np.ndarray, rot: np.ndarray, quat: np.ndarray, p_ned: np.ndarray, v_ned: np.ndarray,
                q_ned_frd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Many vehicles' local NED telemetry at once -> world ENU positions (m, 3), velocities (m, 3)
    and body FLU -> world ENU quaternions (m, 4), by the anchors' own maps; ``offset`` (m, 3),
    ``rot`` (m, 3, 3), ``quat`` (m, 4) their anchors. One batched conversion: per vehicle it
    costs ~0.1 ms of small numpy and scipy calls (5 ms a tick for 50 vehicles)."""
    return (local_to_world(offset, rot, p_ned), local_to_world(0.0, rot, v_ned),
            q_ned_frd_to_enu_flu(q_ned_frd, quat))


def euler_ned_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ATTITUDE's ZYX Euler angles (FRD in NED) -> quaternion (w, x, y, z), FRD -> NED."""
    x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    return np.array([w, x, y, z])


# ------------------------------------------------------------------------------ geodesy
@dataclass(frozen=True)
class GeoPoint:
    """A geodetic point: degrees and metres (altitude AMSL as PX4 reports it)."""

    lat: float
    lon: float
    alt: float

    @classmethod
    def from_int(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> GeoPoint:
        """From MAVLink's 1e-7 deg / mm integers (the ~1.1 cm grid of the wire format)."""
        return cls(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)

    def offset_ned(self, ned: np.ndarray | list | tuple) -> GeoPoint:
        """The point at local NED (n, e, d) metres from this one."""
        n, e, d = (float(c) for c in ned)
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, self.lat, self.lon, self.alt)
        return GeoPoint(float(lat), float(lon), float(alt))


@dataclass(frozen=True)
class SwarmFrame:
    """The swarm's world ENU frame, anchored at a geodetic origin."""

    origin: GeoPoint

    def enu(self, p: GeoPoint) -> np.ndarray:
        """World ENU position (m) of a geodetic point."""
        e, n, u = pymap3d.geodetic2enu(p.lat, p.lon, p.alt, self.origin.lat, self.origin.lon, self.origin.alt)
        return np.array([float(e), float(n), float(u)])

    def geodetic(self, p_enu: np.ndarray | list | tuple) -> GeoPoint:
        e, n, u = (float(c) for c in p_enu)
        lat, lon, alt = pymap3d.enu2geodetic(e, n, u, self.origin.lat, self.origin.lon, self.origin.alt)
        return GeoPoint(float(lat), float(lon), float(alt))

    def anchor(self, vehicle_origin: GeoPoint, source: str = "given") -> VehicleAnchor:
        """The constant map from a vehicle's local NED frame (origin given) into this frame."""
        offset = self.enu(vehicle_origin)
        cols = []
        for basis in np.eye(3):
            u, v, w = pymap3d.enu2uvw(*basis, vehicle_origin.lat, vehicle_origin.lon)
            cols.append(pymap3d.uvw2enu(u, v, w, self.origin.lat, self.origin.lon))
        rot = np.array(cols, dtype=float).T  # world ENU <- vehicle local ENU
        return VehicleAnchor(origin=vehicle_origin, offset=offset, rot=rot, source=source)


@dataclass(frozen=True)
class VehicleAnchor:
    """Vehicle local NED <-> swarm world ENU: p_world = offset + rot @ ned_to_enu(p_local)."""

    origin: GeoPoint
    offset: np.ndarray  # world ENU of the vehicle's local origin, m
    rot: np.ndarray  # 3x3, world ENU <- vehicle ENU (identity to ~1e-5 over a swarm's extent)
    source: str = "given"  # which message the origin came from
    quat: np.ndarray = field(init=False)  # rot as a unit quaternion (w, x, y, z)
    to_local: np.ndarray = field(init=False)  # v_ned = v_enu @ to_local (rot, then ENU -> NED)
    _columns: tuple = field(init=False, repr=False)  # to_local's columns as floats

    def __post_init__(self) -> None:
        # derived once: the setpoint path runs them for every vehicle between telemetry and setpoint
        rot = np.asarray(self.rot, dtype=float)
        object.__setattr__(self, "quat", _matrix_to_quat(rot))
        object.__setattr__(self, "to_local", rot @ R_ENU_NED)
        object.__setattr__(self, "_columns", tuple(map(tuple, self.to_local.T.tolist())))

    def position_to_world(self, p_ned: np.ndarray | list | tuple) -> np.ndarray:
        return local_to_world(self.offset, self.rot, p_ned)

    def velocity_to_world(self, v_ned: np.ndarray | list | tuple) -> np.ndarray:
        return local_to_world(0.0, self.rot, v_ned)

    def position_to_local(self, p_enu: np.ndarray | list | tuple) -> np.ndarray:
        return (np.asarray(p_enu, dtype=float) - self.offset) @ self.to_local

    def velocity_to_local(self, v_enu: np.ndarray | list | tuple) -> np.ndarray:
        return np.asarray(v_enu, dtype=float) @ self.to_local

    def velocity_xyz_to_local(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """One velocity in plain floats (the setpoint path: a 3 x 3 product in numpy costs
        2.3 us, here 0.5)."""
        (a, b, c), (d, e, f), (g, h, i) = self._columns
        return a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z

    def attitude_to_world(self, q_ned_frd: np.ndarray | list | tuple) -> np.ndarray:
        return q_ned_frd_to_enu_flu(q_ned_frd, self.quat)

    def attitude_to_local(self, q_enu_flu: np.ndarray | list | tuple) -> np.ndarray:
        return q_enu_flu_to_ned_frd(q_enu_flu, self.quat)

    def yaw_to_local(self, yaw_enu: float) -> float:
        """World ENU heading -> the vehicle's NED yaw (the anchor rotation's tiny yaw included)."""
        dyaw = math.atan2(self.rot[1, 0], self.rot[0, 0])
        return yaw_enu_to_ned(yaw_enu - dyaw)
