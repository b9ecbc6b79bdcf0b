"""Where a vehicle agent's exchange faults come from (the mission's section, a file for
`swarm agent`/`swarm demo --distributed`), bad ones named in one line, and the fault layer on a
real agent's receive path over Zenoh: a cut window counting from the ground station's epoch,
its counts in the agent's numbers."""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from netutil import wait_until

from commander.agent import ground as gs
from commander.agent.exchange import Plan, PlanExchange
from commander.agent.exchange_faults import Cut, ExchangeFaultError, ExchangeFaults
from commander.agent.fault_wiring import load_faults
from commander.agent.local import AgentMpc
from commander.cli import main
from commander.mission import MissionError, load_mission
from commander.netmpc import MpcConfig
from commander.netmpc.bench_tick import paper_graph

ROOT = Path(__file__).resolve().parents[1]
HEXAGON = ROOT / "missions" / "hexagon.yaml"
FAULTS = ROOT / "missions" / "faults" / "exchange-50ms-5pct.yaml"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_repository_fault_file_is_50_ms_and_5_percent():
    assert load_faults(FAULTS) == ExchangeFaults(delay=0.05, loss=0.05, seed=1)


def test_a_mission_section_and_a_wrapped_file_give_the_same_faults(tmp_path):
    text = HEXAGON.read_text() + "\nexchange_faults:\n  delay: 0.02\n  cut: [{vehicle: 3, start: 5, end: 9}]\n"  # noqa: E501
    (tmp_path / "m.yaml").write_text(text)
    f = load_mission(tmp_path / "m.yaml").exchange_faults
    assert f.delay == 0.02 and f.cut[0].vehicle == 3 and (f.cut[0].start, f.cut[0].end) == (5.0, 9.0)
    assert load_faults(tmp_path / "m.yaml") == f  # (a mission file is a wrapped file too)
    assert load_mission(HEXAGON).exchange_faults is None


@pytest.mark.parametrize("section, why", [
    ("  loss: 1.5\n", "exchange_faults: loss: 1.5 outside [0, 1]"),
    ("  cut: [{vehicle: 9}]\n", "exchange_faults.cut: vehicle 9 is not in the mission"),
    ("  delays: 0.05\n", "exchange_faults: delays: unknown field"),
])
def test_a_bad_mission_section_is_named(tmp_path, section, why):
    (tmp_path / "m.yaml").write_text(HEXAGON.read_text() + "\nexchange_faults:\n" + section)
    with pytest.raises(MissionError, match=why.replace("[", r"\[").replace("]", r"\]")):
        load_mission(tmp_path / "m.yaml")


def test_bad_fault_files_are_one_line(tmp_path, capsys):
    (tmp_path / "bad.yaml").write_text("delay: -1\n")
    (tmp_path / "nine.yaml").write_text("cut: [{vehicle: 9}]\n")
    (tmp_path / "junk.yaml").write_text("delay: [\n")
    for name, why in [("bad.yaml", "delay: -1 outside"), ("nine.yaml", "vehicle 9 is not in the mission"),
                      ("junk.yaml", "not YAML"), ("none.yaml", "cannot read")]:
        f = str(tmp_path / name)
        assert main(["agent", str(HEXAGON), "--id", "1", "--origin", "47,8,400", "--exchange-faults", f,
                     "--log-dir", str(tmp_path / "logs")]) == 2
        err = capsys.readouterr().err
        assert why in err and name in err and "Traceback" not in err, err
        assert main(["demo", "--distributed", str(HEXAGON), "--exchange-faults", f]) == 2
        err = capsys.readouterr().err
        assert why in err and "Traceback" not in err, err
    assert not (tmp_path / "logs").exists()
    assert main(["demo", "--exchange-faults", str(FAULTS), "--no-dashboard"]) == 2
    assert "--exchange-faults: only with --distributed" in capsys.readouterr().err


async def test_an_agents_cut_window_counts_from_the_stations_epoch_and_is_counted():
    """Vehicle 1's AgentMpc with vehicle 2 cut off from 0.5 s to 1.5 s after the epoch: vehicle
    2's plans reach it before the epoch is given and after the window, not inside it."""
    pa, pb = _port(), _port()
    faults = ExchangeFaults(cut=(Cut(2, 0.5, 1.5),))
    agent = AgentMpc(MpcConfig(mode="distributed"), paper_graph(), np.ones(6), (1, 2, 3, 4, 5, 6), 1, "cutm",
                     listen=[f"tcp/127.0.0.1:{pa}"], connect=[f"tcp/127.0.0.1:{pb}"], faults=faults,
                     timeout=10.0)
    import zenoh

    from commander.agent.exchange import zenoh_config

    other = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{pb}"], [f"tcp/127.0.0.1:{pa}"]))
    two = PlanExchange(other, "cutm", 2, timeout=10.0)
    link = gs.GroundLink(other, "cutm")
    W = 16

    def send(tick: int) -> None:
        two.publish(Plan(2, tick, time.time(), 0.0, np.zeros(8), np.zeros((W, 8)), np.zeros((W, 3))))

    try:
        ex = agent.open()
        await asyncio.sleep(0.4)
        send(1)
        assert wait_until(lambda: 2 in ex.fresh())
        epoch = time.time()
        # (no agent answers: the solver process only listens for the epoch)
        await link.send("epoch", [1], epoch=epoch, timeout=0.3, every=0.1)
        assert abs(ex.faults.epoch - epoch) < 1e-9
        await asyncio.sleep(max(epoch + 0.7 - time.time(), 0.0))
        send(2)  # inside the window: cut
        await asyncio.sleep(0.2)
        assert ex.fresh()[2].tick == 1
        await asyncio.sleep(max(epoch + 1.6 - time.time(), 0.0))
        send(3)
        assert wait_until(lambda: ex.fresh()[2].tick == 3)
        assert agent.summary()["faults"] == {"received": 3, "lost": 0, "cut": 1, "delayed": 0}
    finally:
        link.close()
        two.close()
        agent.close()
        other.close()


def test_without_faults_an_agent_has_no_fault_layer():
    agent = AgentMpc(MpcConfig(mode="distributed"), paper_graph(), np.ones(6), (1, 2, 3, 4, 5, 6), 1, "nof",
                     listen=[f"tcp/127.0.0.1:{_port()}"], faults=ExchangeFaults())
    try:
        assert agent.open().faults is None and agent.summary()["faults"] is None
    finally:
        agent.close()


def test_fault_errors_are_value_errors():
    assert issubclass(ExchangeFaultError, ValueError)
