"""The paper's scenarios in closed loop with the real Net-MPC (both backends).

QP backend: all three scenarios over their full length (the paper's iteration counts).
ipopt backend (~0.15-0.5 s per tick): scenario 1 in full; scenarios 2 and 3 over a SHORTENED
window (the first 60 ticks: transient + start of the motion), to keep the suite in budget.
The full ipopt runs are `swarm replicate --backend ipopt`.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from commander import dq
from commander.metrics import compute_metrics
from commander.mission import load_mission, parse_mission
from commander.replicate import PAPER, beats_paper, simulate, table

ROOT = Path(__file__).resolve().parents[1]
_CACHE: dict = {}


def run(name, backend, ticks=None):
    key = (name, backend, ticks)
    if key not in _CACHE:
        _CACHE[key] = simulate(load_mission(name), backend=backend, ticks=ticks, progress=False).metrics()
    return _CACHE[key]


def check_limits(m):
    assert m["input_violation"] <= 1e-9, m
    assert m["range_violation"] == 0.0, m
    assert m["solver_failures"] == 0, m


@pytest.mark.parametrize("backend", ["qp", "ipopt"])
def test_scenario1_hexagon_converges_within_40_ticks(backend):
    m = run("hexagon", backend)
    assert m["ticks"] == 100
    assert m["ticks_to_converge"] is not None and m["ticks_to_converge"] <= 40, m
    assert m["steady_state_error"] <= 8.95e-5, m
    check_limits(m)
    assert beats_paper("hexagon", m)


def test_scenario2_square_chain_qp_full():
    m = run("square_chain", "qp")
    assert m["ticks"] == 718
    assert m["rms_after_settling"] is not None and m["rms_after_settling"] <= 4.12e-2, m
    check_limits(m)
    assert beats_paper("square_chain", m)


def test_scenario3_dynamic_circle_qp_full():
    m = run("dynamic_circle", "qp")
    assert m["ticks"] == 916
    assert m["rms_after_settling"] is not None and m["rms_after_settling"] <= 8.83e-2, m
    check_limits(m)
    assert beats_paper("dynamic_circle", m)


def test_scenario2_in_the_one_process_distributed_mode_beats_the_paper():
    # the leader-follower chain by Jacobi local problems (controller.mode: distributed): the
    # followers keep up with the leader (with each neighbour predicted to stop at the horizon's
    # end they trailed it by up to 58 cm: RMS 0.35 m)
    data = yaml.safe_load((ROOT / "missions" / "square_chain.yaml").read_text())
    data["controller"]["mode"] = "distributed"
    m = simulate(parse_mission(data, "square_chain"), progress=False).metrics()
    rms = m["rms_after_settling"]
    assert rms is not None and rms <= 0.5 * PAPER["square_chain"]["error"], m
    check_limits(m)


@pytest.mark.parametrize("name", ["square_chain", "dynamic_circle"])
def test_scenarios_2_3_ipopt_shortened_window(name):
    m = run(name, "ipopt", ticks=60)
    assert m["rms_after_settling"] is not None and m["rms_after_settling"] <= PAPER[name]["error"], m
    check_limits(m)


def test_metrics_definitions_on_synthetic_data():
    T, n = 50, 2
    t = 0.2 * np.arange(T)
    pd = np.zeros((T, n, 3))
    pd[:, 1, 0] = 3.0
    err = np.zeros(T)
    err[:10] = np.linspace(1.0, 0.05, 10)  # settles (<= 0.1) at tick 9 (0.156 at tick 8)
    err[20] = 0.002  # a later excursion above 1e-3: converged only after it
    p = pd.copy()
    p[:, 0, 1] = err
    x, xd = dq.from_position_yaw(p, np.zeros((T, n))), dq.from_position_yaw(pd, np.zeros((T, n)))
    u = np.zeros((T, n, 6))
    u[5, 0, 3] = 5.5
    m = compute_metrics(t, x, xd, u, u_max=(0, 0, 1, 5, 5, 3), edges=[(0, 1)], d_max=3.05, d_min=3.5,
                        solve_times=np.full(T, 0.01), steady_window=10)
    assert m["ticks_to_converge"] == 21 and m["settled_tick"] == 9
    assert m["rms_after_settling"] == pytest.approx(np.sqrt(np.sum(err[9:] ** 2) / (2 * (T - 9))))
    assert m["steady_state_error"] == 0.0
    assert m["input_violation"] == pytest.approx(0.5)
    assert m["range_violation"] == pytest.approx(np.hypot(3, 1.0) - 3.05)
    assert m["separation_violation"] == pytest.approx(0.5)


def test_table_and_json_output_of_cli(capsys, tmp_path):
    from commander.cli import main

    rc = main(["replicate", "--scenario", "hexagon", "--ticks", "45", "--json", "--out", str(tmp_path)])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["scenario"] == "hexagon" and rows[0]["metrics"]["ticks"] == 45
    assert rows[0]["metrics"]["ticks_to_converge"] <= 40
    names = {p.name for p in (tmp_path / "hexagon").glob("*.png")}
    assert names == {"3d_view.png", "top_view.png", "positions.png", "attitudes.png", "control_actions.png",
                     "tracking_error.png"}
    txt = table(rows)
    assert "8.95e-05" in txt and "hexagon" in txt
