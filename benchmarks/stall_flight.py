"""A mission flown with deterministic commander stalls, for comparing the output modes under them.

    python benchmarks/stall_flight.py missions/hexagon.yaml --setpoints attitude --log-dir OUT \
        [--kind loop|solver] [--length 0.6] [--at 4,9,14,19,24]

The stub (``--profile``, default thrust) runs in this process; `swarm fly` in its own, over real UDP.
At each time of ``--at`` (s after every vehicle is in OFFBOARD) the commander is stopped for
``--length`` s: ``loop`` stops its whole process (SIGSTOP: the event loop, the setpoint streams and
the telemetry stop, as when a loaded machine does not schedule it; the vehicles fly their last
setpoint meanwhile, as PX4 does until COM_OF_LOSS_T), ``solver`` stops only its solver process (the
ticks miss their deadline, the commander holds). Prints, per stall and over the flight: the largest
formation error (true pose to desired, the worst vehicle) in the 2 s after the stall's end and the
one just before it, the closest true pair, the largest tilt flown (the stub's truth, 20 ms samples)
and sent (SET_ATTITUDE_TARGET in the .tlog), and the deadline misses.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.output_modes import tlog_limits  # noqa: E402
from commander import dq  # noqa: E402
from commander.flight import DEFAULT_HOME  # noqa: E402
from commander.flightlog import read_flight_log  # noqa: E402
from commander.mission import load_mission  # noqa: E402
from commander.soak.run import free_port_block  # noqa: E402

AFTER = 2.0  # s after a stall's end that its errors are counted


def solver_pids(pid: int) -> list[int]:
    """The spawned children (the solver process) of process ``pid``."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            for c in (task / "children").read_text().split():
                with contextlib.suppress(OSError):
                    if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes():
                        out.append(int(c))
    return out


def _pairs(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())


async def fly(mission_path: Path, setpoints: str, log_dir: Path, kind: str, length: float,
              at: list[float], profile: str) -> dict:
    from sim_stub import Stub, StubConfig

    mission = load_mission(mission_path, None, setpoints)
    base = free_port_block(mission.n)
    home = mission.origin or DEFAULT_HOME
    spawn = [(float(x), float(y), 0.0) for x, y, _ in mission.initial_positions(None)]
    cfg = StubConfig(vehicles=mission.n, base_port=base, home=home, spawn=spawn, profile=profile)
    urls = [a for i in range(mission.n) for a in ("--connect", f"udpin://127.0.0.1:{base + i}")]
    stalls: list[tuple[float, float]] = []  # (epoch start, epoch end)
    samples: list[tuple[float, np.ndarray, float]] = []  # (epoch, true positions, largest tilt deg)
    async with Stub(cfg) as stub:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "commander.cli", "fly", str(mission_path), "--setpoints", setpoints, *urls,
            "--log-dir", str(log_dir), "--no-console", cwd=ROOT,
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL)
        stopped: list[int] = []
        try:
            t_off = None
            todo = sorted(at)
            while proc.returncode is None:
                await asyncio.sleep(0.02)
                if all(v.mode == "OFFBOARD" for v in stub.vehicles):
                    sample(stub, samples)
                    if t_off is None:
                        t_off = time.monotonic()
                if t_off is not None and todo and time.monotonic() - t_off >= todo[0]:
                    todo.pop(0)
                    stopped = [proc.pid] if kind == "loop" else solver_pids(proc.pid)
                    start = time.time()
                    for p in stopped:
                        os.kill(p, signal.SIGSTOP)
                    t_stop = time.monotonic()
                    while time.monotonic() - t_stop < length:  # (the stub flies on meanwhile)
                        await asyncio.sleep(0.01)
                        sample(stub, samples)
                    for p in stopped:
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(p, signal.SIGCONT)
                    stopped = []
                    stalls.append((start, time.time()))
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(proc.wait(), 0.001)
            code = await proc.wait()
        finally:
            for p in stopped:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p, signal.SIGCONT)
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    out = sorted(log_dir.glob("*/flight.jsonl"))[-1].parent
    np.savez(out / "stall_samples.npz", t=np.array([s[0] for s in samples]),
             p=np.array([s[1] for s in samples]),
             tilt=np.array([s[2] for s in samples]), stalls=np.array(stalls))
    return {"code": code, "out": out, "stalls": stalls, **errors(out, stalls, samples)}


def sample(stub: object, samples: list) -> None:
    """The stub's true positions and largest tilt now."""
    p = dq.translation(stub.truth_poses()).copy()  # type: ignore[attr-defined]
    dyn = getattr(stub.physics, "dyn", None)  # type: ignore[attr-defined]
    tilt = 0.0 if dyn is None else float(np.degrees(np.arccos(np.clip(dyn.up[:, 2], -1.0, 1.0))).max())
    samples.append((time.time(), p, tilt))


def errors(out: Path, stalls: list[tuple[float, float]], samples: list) -> dict:
    """The true formation error (each 20 ms sample of the stub's truth against the log's desired
    poses, interpolated between ticks; the worst vehicle) per stall: its largest in the 2 s before
    the stall and from its start to 2 s after its end; the closest pair, the largest tilt."""
    log = read_flight_log(out / "flight.jsonl")
    mission = np.array([t["phase"] != "ready" for t in log.ticks])
    ticks = [t for t, m in zip(log.ticks, mission) if m]
    # a tick's t is mission time, from the state change into the mission (the log's event clock)
    t_mission = next(e["t"] for e in log.events
                     if e["event"] == "state" and e["detail"].endswith("-> mission"))
    tt = log.header["started"] + t_mission + log.t[mission]
    desired = dq.translation(log.desired[mission])
    ts = np.array([s[0] for s in samples])
    keep = (ts >= tt[0]) & (ts <= tt[-1])
    ts, p = ts[keep], np.array([s[1] for s in samples])[keep]
    tilt = np.array([s[2] for s in samples])[keep]
    n = desired.shape[1]
    want = np.stack([[np.interp(ts, tt, desired[:, i, k]) for k in range(3)] for i in range(n)])
    # `swarm fly`'s world origin is a vehicle's home, the stub's its own: the one offset between
    # them is the median of the measured poses minus the truth at the ticks
    measured = dq.translation(log.measured[mission])
    at = np.searchsorted(ts, tt).clip(0, len(ts) - 1)
    p = p + np.nanmedian((measured - p[at]).reshape(-1, 3), axis=0)
    e = np.linalg.norm(p - want.transpose(2, 0, 1), axis=-1).max(axis=1)
    per = []
    for s0, s1 in stalls:
        before = e[(ts >= s0 - AFTER) & (ts < s0)]
        after = e[(ts >= s0) & (ts <= s1 + AFTER)]
        per.append(tuple(float(x.max()) if x.size else math.nan for x in (before, after)))
    lim = tlog_limits(out / "flight.tlog", tt[0], tt[-1]) if (out / "flight.tlog").exists() else {}
    return {"per_stall": per, "deadline_misses": sum(bool(r.get("deadline_miss")) for r in ticks),
            "final_error": float(e[-1]), "tilt_sent": lim.get("tilt_sent"), "tilt_flown": float(tilt.max()),
            "closest_true_pair": min(_pairs(x) for x in p)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mission", type=Path)
    ap.add_argument("--setpoints", choices=("velocity", "attitude"), required=True)
    ap.add_argument("--log-dir", type=Path, required=True)
    ap.add_argument("--kind", choices=("loop", "solver"), default="loop")
    ap.add_argument("--length", type=float, default=0.6, help="s each stall lasts")
    ap.add_argument("--at", default="4,9,14,19,24", help="s after OFFBOARD the stalls start (comma list)")
    ap.add_argument("--profile", default="thrust")
    ap.add_argument("--analyse", type=Path, default=None, help="only analyse this flight's folder again")
    a = ap.parse_args()
    if a.analyse is not None:
        z = np.load(a.analyse / "stall_samples.npz")
        samples = list(zip(z["t"], z["p"], z["tilt"]))
        stalls = [tuple(s) for s in z["stalls"]]
        r = {"code": "-", "out": a.analyse, "stalls": stalls, **errors(a.analyse, stalls, samples)}
    else:
        r = asyncio.run(fly(a.mission, a.setpoints, a.log_dir, a.kind, a.length,
                            [float(x) for x in a.at.split(",")], a.profile))
    per = ", ".join(f"{b:.2f}->{x:.2f}" for b, x in r["per_stall"])
    sent = "-" if r["tilt_sent"] is None else f"{r['tilt_sent']:.1f}"
    print(f"{a.mission.stem} {a.setpoints} {a.kind} stalls {a.length:g} s x {len(r['stalls'])}: "
          f"error before->after (m) {per}; closest true pair {r['closest_true_pair']:.2f} m; tilt flown "
          f"{r['tilt_flown']:.1f} deg, sent {sent} deg; deadline misses {r['deadline_misses']}; "
          f"final error {r['final_error']:.3f} m; exit {r['code']}; {r['out']}")


if __name__ == "__main__":
    main()
