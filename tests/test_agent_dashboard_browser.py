"""The dashboard of a distributed swarm in real headless Chromium: the ground station's page
(commander.agent.station.Station as its MissionControl) shows the agents' vehicles from their
status and tick records over Zenoh, and its Hold all / Land all reach every agent's command
listener as Zenoh commands, answered per agent. The agents are stand-ins that publish what an
agent's TickTee publishes; the whole flight is tests/test_agent_flight.py's."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import time
from pathlib import Path

import numpy as np
import playwright.async_api as playwright_api
import pytest
import zenoh

from commander import dq
from commander.agent import diagnostics as dg
from commander.agent import ground as gs
from commander.agent.exchange import Plan, PlanExchange, zenoh_config
from commander.agent.station import Station
from commander.dashboard import start_dashboard
from commander.mission import load_mission

CHROMIUM = "/usr/bin/chromium"
assert os.path.exists(CHROMIUM), "Debian chromium missing (make test installs it: apt-get install chromium)"
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
MISSION = load_mission(Path(__file__).resolve().parents[1] / "missions" / "hexagon.yaml")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class StandIn:
    def __init__(self) -> None:
        self.mission_epoch, self.phase_ends, self.calls = None, {}, []

    async def command(self, name: str) -> tuple[bool, str]:
        self.calls.append(name)
        return True, f"{name} done"


async def _agents(session, runners, stop: asyncio.Event) -> None:
    """Six agents' plans, tick records and status, every Ts: vehicle v 0.1 v m east of its slot."""
    slots = MISSION.reference_model.positions(0.0)
    plans = {v: PlanExchange(session, MISSION.name, v, timeout=5.0) for v in MISSION.ids}
    ticks = {v: session.declare_publisher(dg.tick_key(MISSION.name, v)) for v in MISSION.ids}
    status = {v: session.declare_publisher(dg.status_key(MISSION.name, v)) for v in MISSION.ids}
    W = MISSION.horizon + 1
    try:
        while not stop.is_set():
            now = time.time()
            for v in MISSION.ids:
                here = slots[v - 1] + [0.1 * v, 0.0, 0.0]
                pose, slot = (dq.from_pose(p, np.array([1.0, 0, 0, 0])) for p in (here, slots[v - 1]))
                tick = round(now / 0.2)
                plans[v].publish(Plan(v, tick, now, 0.0, pose, np.zeros((W, 8)), np.tile(here, (W, 1))))
                ticks[v].put(dg.encode_tick(dg.TickDiag(
                    v, tick, 3.0, now, "form_hexagon", 0, "solved", True, False, True, True, False,
                    pose, slot, np.zeros(6), 0.004)))
                status[v].put(json.dumps({"v": 1, "id": v, "state": "MISSION", "phase": "form_hexagon",
                                          "vehicle": {
                    "id": v, "mode": "OFFBOARD", "armed": True, "landed": "IN_AIR", "battery": 90.0,
                    "link_age": 0.05, "position": list(here), "slot": list(slots[v - 1]), "error": 0.1 * v,
                    "state": "ok", "yaw": 0.0, "disturbance": None, "spoofers": [], "gps_fix": 3,
                    "gps_age": 0.1, "rtcm_age": None}}).encode())
            await asyncio.sleep(0.2)
    finally:
        for x in (*plans.values(), *ticks.values(), *status.values()):
            (x.close if isinstance(x, PlanExchange) else x.undeclare)()


@pytest.mark.timeout(60)
async def test_the_stations_dashboard_shows_the_agents_and_commands_each_one(tmp_path):
    port = _port()
    a = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(zenoh_config([], [f"tcp/127.0.0.1:{port}"]))
    loop = asyncio.get_running_loop()
    runners = {v: StandIn() for v in MISSION.ids}
    listeners = [gs.CommandListener(a, MISSION.name, v, loop, lambda v=v: runners[v]) for v in MISSION.ids]
    stop = asyncio.Event()
    feed = asyncio.create_task(_agents(a, runners, stop))
    station = Station(MISSION, b, log_dir=tmp_path)
    station.started = True
    board = await start_dashboard(station, port=0, announce=False)
    try:
        async with playwright_api.async_playwright() as p:
            browser = await p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = await (await browser.new_context(viewport={"width": 1400, "height": 1000})).new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            await page.goto(board.url)
            await page.wait_for_selector('#vehicles tr[data-id="6"]')
            assert await page.inner_text("#mission") == "hexagon"
            deadline = time.monotonic() + 5.0
            while "OFFBOARD" not in await page.inner_text('#vehicles tr[data-id="3"]'):
                assert time.monotonic() < deadline, await page.inner_text("#vehicles")
                await asyncio.sleep(0.1)
            assert await page.inner_text("#phase") == "form_hexagon"
            row3 = await page.inner_text('#vehicles tr[data-id="3"]')
            assert "0.30" in row3 or "0.3 " in row3, row3  # its error, from its tick records
            await page.click("#btn-hold")
            await page.wait_for_selector('#result[data-status="accepted"]', timeout=10_000)
            assert all(r.calls == ["hold_all"] for r in runners.values())
            assert "6 ok" in await page.inner_text("#result")
            await page.click("#btn-land")
            await page.click("#confirm-ok")
            deadline = time.monotonic() + 10.0
            while not all(r.calls == ["hold_all", "land_all"] for r in runners.values()):
                assert time.monotonic() < deadline, {v: r.calls for v, r in runners.items()}
                await asyncio.sleep(0.1)
            await browser.close()
            assert not errors, errors
    finally:
        stop.set()
        await feed
        await board.stop()
        station.close()
        for x in listeners:
            x.close()
        b.close()
        a.close()
    assert "hold_all sent" in (tmp_path / "flight.jsonl").read_text()
