"""The PX4 parameters the stub honours, with PX4's defaults, types and wire encoding.

PX4 sends every parameter in PARAM_VALUE's float field *bytewise*: an INT32 parameter's four
bytes are copied into the float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), which is
what MAVSDK expects from a PX4 autopilot. REAL32 parameters are plain floats.
"""

from __future__ import annotations

import math
import struct

REAL32 = 9  # MAV_PARAM_TYPE_REAL32
INT32 = 6  # MAV_PARAM_TYPE_INT32

# name -> (default, type, min, max)
PARAM_DEFS: dict[str, tuple[float, int, float, float]] = {
    "COM_OF_LOSS_T": (1.0, REAL32, 0.0, 60.0),
    "COM_OBL_RC_ACT": (0, INT32, 0, 7),  # 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold
    "COM_DISARM_LAND": (2.0, REAL32, -1.0, 20.0),
    "COM_DISARM_PRFLT": (10.0, REAL32, -1.0, 20.0),
    "MIS_TAKEOFF_ALT": (2.5, REAL32, 0.0, 1000.0),
    "MPC_XY_VEL_MAX": (12.0, REAL32, 0.0, 20.0),
    "MPC_Z_VEL_MAX_UP": (3.0, REAL32, 0.5, 8.0),
    "MPC_Z_VEL_MAX_DN": (1.5, REAL32, 0.5, 4.0),
    "MPC_YAWRAUTO_MAX": (45.0, REAL32, 0.0, 360.0),  # deg/s
    "MPC_TKO_SPEED": (1.5, REAL32, 1.0, 5.0),
    "MPC_LAND_SPEED": (0.7, REAL32, 0.6, 2.0),
    "MPC_XY_CRUISE": (5.0, REAL32, 3.0, 20.0),
    "MPC_THR_HOVER": (0.5, REAL32, 0.1, 0.8),
    "MPC_THR_MIN": (0.12, REAL32, 0.05, 1.0),
    "MPC_THR_MAX": (1.0, REAL32, 0.0, 1.0),
    "MPC_TILTMAX_AIR": (45.0, REAL32, 20.0, 89.0),  # deg
    "RTL_RETURN_ALT": (30.0, REAL32, 0.0, 150.0),
    "BAT_LOW_THR": (0.15, REAL32, 0.12, 0.5),
    "BAT_CRIT_THR": (0.07, REAL32, 0.05, 0.5),
    "MAV_SYS_ID": (1, INT32, 1, 250),
}
NAMES: list[str] = sorted(PARAM_DEFS)


def encode(value: float, ptype: int) -> float:
    """Value as it travels in PARAM_VALUE.param_value (bytewise for integers)."""
    if ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode(wire: float, ptype: int) -> float:
    """Inverse of encode(); a PARAM_SET float for an INT32 parameter is read bytewise."""
    if ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


class Params:
    """One vehicle's parameter table."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._v: dict[str, float] = {n: float(d[0]) for n, d in PARAM_DEFS.items()}
        for k, v in (overrides or {}).items():
            if k not in self._v:
                raise ValueError(f"unknown parameter {k!r}; the stub honours {NAMES}")
            self._v[k] = float(v)

    def __getitem__(self, name: str) -> float:
        return self._v[name]

    def get(self, name: str) -> float | None:
        return self._v.get(name)

    def set(self, name: str, value: float) -> bool:
        """Set a parameter, clamped to its range; False if unknown or not a number."""
        d = PARAM_DEFS.get(name)
        if d is None or not math.isfinite(value):
            return False
        v = min(max(value, d[2]), d[3])
        self._v[name] = float(int(v)) if d[1] == INT32 else float(v)
        return True

    def index(self, name: str) -> int:
        return NAMES.index(name)

    def type(self, name: str) -> int:
        return PARAM_DEFS[name][1]
