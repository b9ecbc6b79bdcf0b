"""The control tick's solver process: real solves in a spawned process, and what happens when it dies."""

import asyncio
import os
import signal

import numpy as np

from commander import dq
from commander.control import ControlTick, Snapshot
from commander.netmpc import MpcConfig, NetMpc
from commander.netmpc.bench_tick import static_reference


async def test_solver_process_solves_and_a_dead_one_is_replaced():
    mpc = NetMpc(MpcConfig(), np.zeros((1, 1)), np.ones(1))
    ct = ControlTick(mpc, [1], deadline=5.0)
    try:
        snaps = {1: Snapshot(pose=dq.from_position_yaw(np.array([0.0, 0, 5]), 0.0), velocity=np.zeros(3),
                             age=0.01)}
        xr, ur = static_reference(np.array([[3.0, 0, 5]]), 15)
        await ct.warm_up(snaps, xr, ur)
        out = await ct.run(snaps, xr, ur, 0.0)
        assert out.result is not None and out.result.ok and not out.deadline_miss
        assert out.setpoints[1][0][0] > 0.5  # flies towards the reference, 3 m east
        assert os.getpid() not in list(ct._pool._processes)  # solved elsewhere
        assert ct.worker_cpu_time() > 0
        for pid in list(ct._pool._processes):
            os.kill(pid, signal.SIGKILL)
        out = await asyncio.wait_for(ct.run(snaps, xr, ur, 0.2), 10)
        assert out.result is None and np.all(out.setpoints[1][0] == 0)  # a hold, not a hang
        out = await asyncio.wait_for(ct.run(snaps, xr, ur, 0.4), 10)  # a new solver process
        assert out.result is not None and out.result.ok and out.setpoints[1][0][0] > 0.5
    finally:
        ct.close()
