"""The 63 % time of a flown 1 m/s lateral step (missions/step.yaml), from a flight's logs.

    .venv/bin/swarm demo step --profile thrust --setpoints attitude --no-dashboard --log-dir out/step-att
    .venv/bin/python benchmarks/step_response.py out/step-att/flight.jsonl

The reference steps at mission time ``--at`` (the mission's start_time, 8 s): mission time 0 is the
controller log's "offboard -> mission" event, on the log's wall clock (its header's ``started``).
The vehicle's east velocity comes from the MAVLink log beside it (ODOMETRY, else
LOCAL_POSITION_NED: NED vy, 30 Hz). Printed: the 63 % time after the reference's step (the Net-MPC
sees the step coming over its horizon, so it may start early) and the 5 %-to-63 % rise time (the
loop's own speed, whatever the preview), and the peak tilt and thrust the vehicle flew (ATTITUDE,
ATTITUDE_TARGET).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from pymavlink import mavutil


def mission_start(log: Path) -> float:
    """Wall time (s since the epoch) of mission time 0."""
    started, at = None, None
    for line in log.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("type") == "header":
            started = rec["started"]
        elif rec.get("type") == "event" and "-> mission" in rec.get("detail", ""):
            at = rec["t"]
            break
    if started is None or at is None:
        raise SystemExit(f"{log}: no header or no 'offboard -> mission' event")
    return started + at


def east_velocity(tlog: Path, sysid: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(times, NED vy) of the vehicle, and the largest tilt (rad) of its attitude (ODOMETRY's q,
    else ATTITUDE)."""
    conn = mavutil.mavlink_connection(str(tlog))
    odo: list[tuple[float, float]] = []
    lpn: list[tuple[float, float]] = []
    tilt = 0.0
    while True:
        m = conn.recv_match(type=["ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE"])
        if m is None:
            break
        if m.get_srcSystem() != sysid:
            continue
        t = getattr(m, "_timestamp", 0.0)
        if m.get_type() == "ODOMETRY":
            odo.append((t, m.vy))
            _, x, y, _ = m.q
            tilt = max(tilt, math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))
        elif m.get_type() == "LOCAL_POSITION_NED":
            lpn.append((t, m.vy))
        else:
            tilt = max(tilt, math.acos(max(-1.0, min(1.0, math.cos(m.roll) * math.cos(m.pitch)))))
    rows = np.array(odo or lpn)
    return rows[:, 0], rows[:, 1], tilt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", type=Path, help="the flight's flight.jsonl (flight.tlog beside it)")
    p.add_argument("--at", type=float, default=8.0, help="mission time of the step, s")
    p.add_argument("--speed", type=float, default=1.0, help="the step's size, m/s")
    p.add_argument("--sysid", type=int, default=1)
    a = p.parse_args()
    t_step = mission_start(a.log) + a.at
    t, v, tilt = east_velocity(a.log.with_name("flight.tlog"), a.sysid)
    before = (t >= t_step - 0.5) & (t < t_step - 0.2)  # (the preview may move it in the last 0.2 s)
    base = float(np.mean(v[before]))
    after = t >= t_step - 2.0
    rise = base + (a.speed - base) * np.array([0.05, 0.63])
    t05 = float(t[after][np.argmax(v[after] >= rise[0])])
    t63 = float(t[after][np.argmax(v[after] >= rise[1])])
    print(f"{a.log}: 63 % at {t63 - t_step:+.2f} s from the step, 5 %->63 % rise {t63 - t05:.2f} s, "
          f"velocity before {base:+.3f} m/s, peak tilt {math.degrees(tilt):.1f} deg")


if __name__ == "__main__":
    main()
