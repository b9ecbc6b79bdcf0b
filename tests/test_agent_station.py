"""The ground station's side of a distributed swarm without flying: the agents' tick records
(their wire form, bad payloads named), the station's controller log that `swarm report` reads,
the epoch and phase-end decisions, and its dashboard status and commands over real Zenoh
sessions on loopback."""

from __future__ import annotations

import asyncio
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from netutil import zenoh_declared

from commander import dq
from commander.agent import diagnostics as dg
from commander.agent import ground as gs
from commander.agent.exchange import zenoh_config
from commander.agent.station import Station, on_grid
from commander.agent.station_log import StationLog
from commander.flightlog import read_flight_log
from commander.mission import load_mission
from commander.report import log_metrics

ROOT = Path(__file__).resolve().parents[1]
HEXAGON = load_mission(ROOT / "missions" / "hexagon.yaml")
CHAIN = load_mission(ROOT / "missions" / "square_chain.yaml")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pose(p) -> np.ndarray:
    return dq.from_pose(np.asarray(p, float), np.array([1.0, 0, 0, 0]))


def _diag(v: int, tick: int, t: float, p, slot, phase="form_hexagon", k=0, ok=True, awaiting=False,
          solve=0.004) -> dg.TickDiag:
    return dg.TickDiag(v, tick, t, time.time(), phase, k, "solved" if ok else "failed", ok, False, True, True,
                       awaiting, _pose(p), _pose(slot), np.arange(6.0) * 0.1, solve, 0.01, 0.02, 0.0, 1.5,
                       0.003)


def test_a_tick_record_round_trips_compactly():
    d = _diag(3, 123456, 12.4, [1, 2, 3], [1, 2, 3.5], phase="square", k=1, awaiting=True)
    data = dg.encode_tick(d)
    assert len(data) < 300  # (the plan message of H = 15 is 1508 bytes)
    e = dg.decode_tick(data)
    assert (e.vehicle, e.tick, e.t, e.phase, e.phase_index, e.status, e.ok, e.awaiting_epoch) == \
        (3, 123456, 12.4, "square", 1, "solved", True, True)
    np.testing.assert_array_equal(e.measured, d.measured)
    np.testing.assert_array_equal(e.u, d.u)
    assert e.solve_time == 0.004 and e.cost == 1.5
    none = dg.decode_tick(dg.encode_tick(_diag(1, 1, 0.0, [0, 0, 0], [0, 0, 0], k=None, solve=None)))
    assert none.solve_time is None and none.phase_index is None
    missing = _diag(1, 1, 0.0, [0, 0, 0], [0, 0, 0])
    missing = dg.TickDiag(**{**missing.__dict__, "measured": np.full(8, np.nan)})
    assert np.isnan(dg.decode_tick(dg.encode_tick(missing)).measured).all()  # (a missing pose stays missing)


GOOD = dg.encode_tick(_diag(1, 1, 0.0, [0, 0, 0], [0, 0, 0]))


@pytest.mark.parametrize("data, why", [
    (b"", "shorter than"),
    (b"XXXX" + GOOD[4:], "not a tick record"),
    (GOOD[:4] + b"\x07" + GOOD[5:], "version 7"),
    (GOOD + b"\x00", "bytes after the record"),
    (GOOD[:36 + 8 * 28] + bytes([200]) + b"abc", "overruns"),
    (GOOD[:36] + np.array([np.inf], "<f8").tobytes() + GOOD[44:], "infinite"),
])
def test_bad_tick_records_are_named(data, why):
    with pytest.raises(dg.BadDiag, match=why):
        dg.decode_tick(data)


def test_bad_status_is_named():
    for data, why in [(b"{", "not JSON"), (b'{"v": 1, "id": 1}', "vehicle entry"),
                      (b"x" * (dg.MAX_STATUS + 1), "more than")]:
        with pytest.raises(dg.BadDiag, match=why):
            dg.decode_status(data)


def test_the_station_log_is_a_controller_log_swarm_report_reads(tmp_path):
    slots = HEXAGON.reference_model.positions(0.0)
    log = StationLog(HEXAGON, tmp_path / "flight.jsonl", origin=(47.0, 8.0, 400.0), late=2)
    truth = {}
    # ready ticks (before the epoch) are not the mission's; a row of vehicle 4 never comes at tick 102
    for v in HEXAGON.ids:
        log.add(_diag(v, 99, 0.0, slots[v - 1] + 1.0, slots[v - 1], phase="ready", k=None))
    for tick in range(100, 130):
        for v in HEXAGON.ids:
            if (tick, v) == (102, 4):
                continue
            off = 0.5 * math.exp(-(tick - 100) / 3.0)
            truth[v] = _pose(slots[v - 1] + [off + 0.01, 0, 0])
            log.add(_diag(v, tick, 0.2 * (tick - 100), slots[v - 1] + [off, 0, 0], slots[v - 1]),
                    truth[v])
    assert log.last_record[1] == 0 and log.last_record[2] < 1e-4 and log.last_record[3] == set(HEXAGON.ids)
    log.close()
    flight = read_flight_log(tmp_path / "flight.jsonl")
    assert len(flight.t) == 30 and log.partial == 1
    assert flight.header["distributed"] is True and flight.header["ids"] == list(HEXAGON.ids)
    assert np.isnan(flight.measured[2, 3]).all() and np.isfinite(flight.measured[2, 2]).all()
    m = log_metrics(flight, "truth")
    assert abs(m["steady_state_error"] - 0.01) < 1e-3  # the truth rows, not the measured ones
    assert log_metrics(flight, "measured")["steady_state_error"] < 1e-3
    assert flight.ticks[5]["agents"] == list(HEXAGON.ids) and flight.ticks[5]["index"] == 105


def test_grid():
    assert on_grid(10.01, 0.2) == pytest.approx(10.2) and on_grid(10.2, 0.2) == pytest.approx(10.2)


async def test_the_station_gives_the_epoch_ends_a_phase_for_all_and_is_the_dashboards_control(tmp_path):
    """Six stand-in agents (CommandListener over Zenoh, tick records and status published as
    TickTee does): the epoch once all wait for it, the chain's until_converged phase ended for
    all once every vehicle has converged, dashboard commands answered per agent."""
    port = _port()
    a = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(zenoh_config([], [f"tcp/127.0.0.1:{port}"]))
    loop = asyncio.get_running_loop()

    class Runner:
        def __init__(self) -> None:
            self.mission_epoch, self.phase_ends, self.calls = None, {}, []

        async def command(self, name):
            self.calls.append(name)
            return True, f"{name} done"

    runners = {v: Runner() for v in CHAIN.ids}
    listeners = [gs.CommandListener(a, CHAIN.name, v, loop, lambda v=v: runners[v]) for v in CHAIN.ids]
    pubs = {v: a.declare_publisher(dg.tick_key(CHAIN.name, v)) for v in CHAIN.ids}
    status = {v: a.declare_publisher(dg.status_key(CHAIN.name, v)) for v in CHAIN.ids}
    station = Station(CHAIN, b, log_dir=tmp_path)
    slots = CHAIN.reference_model.positions(0.0)
    try:
        assert await asyncio.to_thread(zenoh_declared, a, b)
        tick = round(time.time() / CHAIN.ts)
        for v in CHAIN.ids:
            pubs[v].put(dg.encode_tick(_diag(v, tick, 0.0, slots[v - 1], slots[v - 1], phase="ready",
                                             k=None, awaiting=v != 6)))
            status[v].put(b'{"v": 1, "id": %d, "state": "OFFBOARD", "phase": "ready", '
                          b'"vehicle": {"id": %d, "mode": "OFFBOARD", "position": [0, 0, 10]}}' % (v, v))
        await asyncio.sleep(0.3)
        assert not station.all_awaiting_epoch()  # vehicle 6 still climbs
        pubs[6].put(dg.encode_tick(_diag(6, tick + 1, 0.0, slots[5], slots[5], phase="ready", k=None,
                                         awaiting=True)))
        await asyncio.sleep(0.2)
        assert station.all_awaiting_epoch()
        acks = await station.give_epoch()
        assert all(x is not None and x.ok for x in acks.values())
        assert all(r.mission_epoch == station.epoch for r in runners.values())
        assert abs(station.epoch / CHAIN.ts - round(station.epoch / CHAIN.ts)) < 1e-6  # on the tick grid
        # form_chain: vehicle 3 off by 0.2 m (tolerance 0.05), then all on their slots for the hold (2 s)
        ends = None
        for k in range(40):
            for v in CHAIN.ids:
                off = 0.2 if (v == 3 and k < 5) else 0.0
                pubs[v].put(dg.encode_tick(_diag(v, tick + 10 + k, 0.2 * k, slots[v - 1] + [off, 0, 0],
                                                 slots[v - 1], phase="form_chain", k=0)))
            await asyncio.sleep(0.1)
            ends = ends or station.phase_to_end()
            if k < 5:
                assert ends is None
        assert ends is not None and ends[0] == 0 and "within 0.05 m" in ends[1]
        acks = await station.end_phase(*ends)
        assert all(x is not None and x.ok for x in acks.values())
        end = station.phase_ends[0]
        assert all(r.phase_ends == {0: end} for r in runners.values())  # one instant, every agent
        # the dashboard
        st = station.status()
        assert [x["id"] for x in st["vehicles"]] == list(CHAIN.ids) and st["phase"] == "form_chain"
        assert st["vehicles"][0]["mode"] == "OFFBOARD"
        ok, detail = await station.command("hold_all")
        assert ok and detail.count("ok") == 6 and all(r.calls == ["hold_all"] for r in runners.values())
        ok, detail = await station.command("land", 2)
        assert ok and runners[2].calls == ["hold_all", "land_all"] and runners[1].calls == ["hold_all"]
        ok, detail = await station.command("rejoin", 2)
        assert not ok and "not for a distributed swarm" in detail
    finally:
        station.close()
        for x in (*listeners, *pubs.values(), *status.values()):
            (x.close if hasattr(x, "close") else x.undeclare)()
        b.close()
        a.close()
    text = (tmp_path / "flight.jsonl").read_text()
    assert "phase form_chain ends at" in text and "mission epoch" in text


def test_the_truth_trail_gives_the_truth_at_the_instant_a_row_was_sent():
    from commander.agent.demo import TruthTrail

    state = {"x": 0.0}
    trail = TruthTrail(lambda: _pose([state["x"], 0.0, 10.0])[None], every=0.01)
    t0 = time.time()
    for k in range(5):  # a vehicle at 1 m/s east, sampled every 10 ms
        state["x"] = k * 0.01
        trail.sample()
        trail._t[-1] = t0 + k * 0.01
    assert dq.translation(trail.at(t0 + 0.025))[0, 0] == pytest.approx(0.025, abs=1e-5)
    # past the newest sample: extrapolated over the last interval
    assert dq.translation(trail.at(t0 + 0.05))[0, 0] == pytest.approx(0.05, abs=1e-5)
    assert dq.translation(trail.at(t0 - 1.0))[0, 0] == pytest.approx(0.0)
