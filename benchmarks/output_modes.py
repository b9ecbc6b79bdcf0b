"""One flight's numbers for docs/flying.md's output-mode table, from its log folder.

    python benchmarks/output_modes.py OUT [OUT ...]

Per flight (``swarm demo M.yaml --profile thrust --setpoints velocity|attitude --log-dir OUT``):
the RMS after settling and the steady-state error (the worst vehicle's largest error over the last
10 ticks) as `swarm report` computes them, on the measured and the true poses; the hold RMS (all
vehicles over the mission's last phase, the hexagon's 10 s hover); the largest error after settling;
the closest true pair over the whole log; from the .tlog over the mission's ticks, the largest tilt
sent in SET_ATTITUDE_TARGET and flown (ODOMETRY), and the thrust range sent. Deadline misses are
counted: a flight with one is not comparable (its holds are PX4's velocity holds).

The hold's true error is then split (``hold_parts``): its static part, each vehicle's mean error over
the hold, is where the measured poses put the vehicle, off the truth by the quantised origins
(docs/flying.md, "One world frame"), which no controller sees; its dynamic part is what the loop
let through of the telemetry's noise (the measured poses' own dynamic error, printed beside it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from commander import dq  # noqa: E402
from commander.metrics import compute_metrics  # noqa: E402


def _tilt(q: list[float]) -> float:
    """deg between the body z of quaternion q (w, x, y, z, body FRD -> NED) and the vertical."""
    w, x, y, z = q
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))


def tlog_limits(path: Path, t0: float, t1: float) -> dict[str, float | None]:
    """Largest tilt sent and flown, thrust range sent, between epoch times t0 and t1."""
    sent, flown, thrust = [], [], []
    log = mavutil.mavlink_connection(str(path))
    while True:
        m = log.recv_match(type=["SET_ATTITUDE_TARGET", "ODOMETRY"])
        if m is None:
            break
        t = getattr(m, "_timestamp", 0.0)
        if not t0 <= t <= t1:
            continue
        if m.get_type() == "SET_ATTITUDE_TARGET":
            sent.append(_tilt(list(m.q)))
            thrust.append(float(m.thrust))
        else:
            flown.append(_tilt(list(m.q)))
    return {"tilt_sent": max(sent) if sent else None, "tilt_flown": max(flown) if flown else None,
            "thrust_min": min(thrust) if thrust else None, "thrust_max": max(thrust) if thrust else None}


def hold_parts(measured: np.ndarray, truth: np.ndarray, desired: np.ndarray) -> dict[str, float]:
    """The hold's true error (ticks, vehicles, 3) split into its static part (each vehicle's mean
    over the hold) and the dynamic rest, RMS over vehicles and ticks (3D, m), with the measured
    poses' error against the truth split alike: total^2 = static^2 + dynamic^2 for both."""
    err = truth - desired
    noise = measured - truth
    parts = {}
    for name, e in (("true", err), ("measured_minus_true", noise)):
        mean = np.nanmean(e, axis=0)
        parts[f"{name}_static"] = float(np.sqrt(np.nanmean(np.sum(mean**2, axis=-1))))
        parts[f"{name}_dynamic"] = float(np.sqrt(np.nanmean(np.sum((e - mean) ** 2, axis=-1))))
    parts["passed"] = parts["true_dynamic"] / parts["measured_minus_true_dynamic"]
    return parts


def flight(out: Path) -> dict:
    lines = [json.loads(s) for s in (out / "flight.jsonl").read_text().splitlines() if s.strip()]
    header = lines[0]
    ticks = [r for r in lines if r.get("type") == "tick" and r["phase"] != "ready"]
    m, d, tr = (np.array([t[k] for t in ticks], float) for k in ("measured", "desired", "truth"))
    u = np.zeros((len(ticks), m.shape[1], 6))
    times = np.array([t["t"] for t in ticks])
    res = {"flight": str(out), "setpoints": header.get("setpoints", "velocity"),
           "deadline_misses": sum(bool(t.get("deadline_miss")) for t in ticks)}
    for name, poses in (("measured", m), ("truth", tr)):
        k = compute_metrics(times, poses, d, u, d_min=header.get("d_min"))
        res[name] = {"rms": k["rms_after_settling"], "steady": k["steady_state_error"],
                     "max": k["max_after_settling"], "settled_tick": k["settled_tick"]}
        last = [i for i, t in enumerate(ticks) if t["phase"] == ticks[-1]["phase"]]
        e = np.linalg.norm(dq.translation(poses[last]) - dq.translation(d[last]), axis=-1)
        res[name]["hold_rms"] = float(np.sqrt(np.nanmean(e**2)))
    res["hold_parts"] = hold_parts(*(dq.translation(a[last]) for a in (m, tr, d)))
    p = dq.translation(tr)
    iu = np.triu_indices(p.shape[1], 1)
    res["closest_true_pair"] = float(np.nanmin(np.linalg.norm(p[:, iu[0]] - p[:, iu[1]], axis=-1)))
    t0 = header["started"]
    res.update(tlog_limits(out / "flight.tlog", t0 + times[0], t0 + times[-1]))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", nargs="+", type=Path, help="flight log folders (--log-dir of swarm demo)")
    for out in ap.parse_args().out:
        r = flight(out)
        ms, tr = r["measured"], r["truth"]

        def f(x: float | None, fmt: str = ".4f") -> str:
            return "-" if x is None else format(x, fmt)

        print(f"{out}: {r['setpoints']}, deadline misses {r['deadline_misses']}; RMS after settling "
              f"{f(ms['rms'])} / {f(tr['rms'])} m, steady {f(ms['steady'])} / {f(tr['steady'])} m, hold RMS "
              f"{f(ms['hold_rms'])} / {f(tr['hold_rms'])} m (measured / truth); max after settling "
              f"{f(ms['max'], '.3f')} m, settled tick {ms['settled_tick']}, closest true pair "
              f"{r['closest_true_pair']:.2f} m; tilt sent {f(r['tilt_sent'], '.1f')} deg, flown "
              f"{f(r['tilt_flown'], '.1f')} deg, thrust {f(r['thrust_min'], '.3f')}-"
              f"{f(r['thrust_max'], '.3f')}")
        hp = r["hold_parts"]
        print(f"  hold, truth: static {hp['true_static']:.4f} m, dynamic {hp['true_dynamic']:.4f} m; "
              f"measured minus truth: static {hp['measured_minus_true_static']:.4f} m, dynamic "
              f"{hp['measured_minus_true_dynamic']:.4f} m; the loop passed {hp['passed']:.2f} of that noise")


if __name__ == "__main__":
    main()
