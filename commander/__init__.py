"""DQ-Net-MPC swarm commander: dual-quaternion networked MPC for PX4 swarms over MAVLink."""

__version__ = "0.1.0"
