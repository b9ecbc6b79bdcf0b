"""DQ-Net-MPC swarm commander: dual-quaternion networked MPC for PX4 swarms over MAVLink."""

import os
import sys

# The Net-MPC's matrices are small (60 x 60 blocks): OpenBLAS threads only add contention with
# the link and stub threads, and made a tick ~1.7x slower on 2 cores (docs/performance.md).
# Set before numpy loads, this reaches every process the commander spawns (the solver's); an
# explicit setting in the environment wins. A program that loaded numpy first already has its
# thread pool: that is limited at run time (with two threads, ticks of a 50-vehicle climb
# stalled for 60-110 ms where they took 23-27 ms).
if "OPENBLAS_NUM_THREADS" not in os.environ:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    if "numpy" in sys.modules:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1, user_api="blas")

__version__ = "0.1.0"
