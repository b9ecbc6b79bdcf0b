"""How often a plan put right after two Zenoh sessions' exchanges are set up is lost, and whether
waiting for the receiver's subscriptions (tests/netutil.zenoh_declared) removes the loss.

Two peer sessions on loopback, connected; each gets a PlanExchange (its subscriptions declared);
vehicle 1 then publishes one plan, with or without the wait, and the script counts the plans that
vehicle 2 never receives within 2 s. ``--burn N`` runs N CPU-busy processes beside it (the loss
shows on a loaded machine only).

    python benchmarks/zenoh_first_put.py --trials 20 --burn 3
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from netutil import wait_until, zenoh_declared  # noqa: E402

from commander.agent import exchange as ex  # noqa: E402


def _burn() -> None:
    while True:
        pass


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def first_put_lost(wait: bool) -> bool:
    port = _port()
    a = zenoh.open(ex.zenoh_config([f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(ex.zenoh_config([], [f"tcp/127.0.0.1:{port}"]))
    try:
        assert wait_until(lambda: str(b.info.zid()) in {str(z) for z in a.info.peers_zid()}, 10.0)
        pa, pb = ex.PlanExchange(a, "m", 1, timeout=5.0), ex.PlanExchange(b, "m", 2, timeout=5.0)
        if wait:
            assert zenoh_declared(a, b)
        now, W = time.time(), 16
        pa.publish(ex.Plan(1, 1, now, 0.0, np.zeros(8), np.zeros((W, 8)), np.zeros((W, 3))))
        lost = not wait_until(lambda: 1 in pb.fresh(now), 2.0)
        pa.close()
        pb.close()
        return lost
    finally:
        b.close()
        a.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--burn", type=int, default=0, help="CPU-busy processes beside the trials")
    args = ap.parse_args()
    burners = [multiprocessing.Process(target=_burn, daemon=True) for _ in range(args.burn)]
    for p in burners:
        p.start()
    try:
        lost = {False: 0, True: 0}
        for _ in range(args.trials):  # (alternating: both see the same load)
            for wait in lost:
                lost[wait] += first_put_lost(wait)
        print(f"{'publish':<24} {'lost':>9}   load average {os.getloadavg()[0]:.1f}")
        for wait, k in lost.items():
            print(f"{'after zenoh_declared' if wait else 'at once':<24} {k:>3} / {args.trials}")
    finally:
        for p in burners:
            p.terminate()


if __name__ == "__main__":
    main()
