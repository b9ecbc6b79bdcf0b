"""Software-in-the-loop stub: PX4-like MAVLink vehicles flying DQ kinematics."""
