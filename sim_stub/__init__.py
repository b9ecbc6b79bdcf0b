"""Software-in-the-loop stub: PX4-like MAVLink vehicles flying DQ kinematics."""

from sim_stub.config import PROFILES, Profile, StubConfig
from sim_stub.faults import FaultError, VehicleFaults, load_faults
from sim_stub.stub import Stub
from sim_stub.vehicle import Vehicle

__all__ = [
    "Stub",
    "StubConfig",
    "Profile",
    "PROFILES",
    "Vehicle",
    "VehicleFaults",
    "FaultError",
    "load_faults",
]
