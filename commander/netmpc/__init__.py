"""Networked MPC in dual-quaternion space (DESIGN section 4): config, per-tick API, backends."""

from .config import MpcConfig
from .core import NetMpc, TickResult
from .model import VehicleModel
from .problem import Layout, build_problem

__all__ = ["MpcConfig", "NetMpc", "TickResult", "VehicleModel", "Layout", "build_problem"]
