"""DQ-Net-MPC swarm commander: dual-quaternion networked MPC for PX4 swarms over MAVLink."""

import os

# The Net-MPC's matrices are small (60 x 60 blocks): OpenBLAS threads only add contention with
# the link and stub threads, and made a tick ~1.7x slower on 2 cores (docs/performance.md).
# Set before numpy loads; an explicit setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
