"""The dashboard page in real headless Chromium (Debian's /usr/bin/chromium driven by Playwright).

Most tests drive a `DemoControl` whose state the test changes; the last one flies the real
MissionRunner against the stub over UDP MAVLink and lands it from the page.
Set DASHBOARD_SCREENSHOT=path to save a mid-flight screenshot from that flight (docs/dashboard.png).
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import time
from pathlib import Path

import playwright.async_api as playwright_api  # noqa: E402
import pytest
import pytest_asyncio
from netutil import free_port_block

from commander.dashboard import start_dashboard
from commander.dashboard.demo import DemoControl
from links.rtcm import RtcmRelay

CHROMIUM = "/usr/bin/chromium"
# `make test` installs Debian's chromium; without it these tests must fail, not vanish.
assert os.path.exists(CHROMIUM), "Debian chromium missing (make test installs it: apt-get install chromium)"

ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "tests" / "data" / "missions" / "quick_square4.yaml"
PNG_1PX = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8BQDwAEhQGAhKmMIQAAAABJRU5ErkJggg==")

pytestmark = pytest.mark.asyncio(loop_scope="module")


async def wait_js(page, expr: str, timeout: float = 10.0) -> None:
    """Poll a page expression through CDP: Playwright's wait_for_function compiles its
    predicate inside the page, which the dashboard's strict CSP (no eval) rightly forbids."""
    deadline = asyncio.get_running_loop().time() + timeout
    while not await page.evaluate(expr):
        assert asyncio.get_running_loop().time() < deadline, f"timed out waiting for {expr}"
        await asyncio.sleep(0.05)


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def browser():
    async with playwright_api.async_playwright() as p:
        b = await p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        await b.close()


@pytest_asyncio.fixture(loop_scope="module")
async def page(browser):
    ctx = await browser.new_context(viewport={"width": 1400, "height": 1000})
    pg = await ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    await ctx.close()
    assert not errors, errors  # no JavaScript exception in any test


@pytest_asyncio.fixture(loop_scope="module")
async def demo():
    control = DemoControl(n=4)
    d = await start_dashboard(control, port=0, stream_hz=10.0, history_seconds=30.0, announce=False)
    yield d, control
    await control.stop_sim()
    await d.stop()


async def wait_for(pred, timeout: float = 5.0, what: str = "condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = await pred()
        if value:
            return value
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


async def row_attr(pg, vid: int, attr: str) -> str | None:
    return await pg.get_attribute(f'#vehicles tr[data-id="{vid}"]', attr)


async def test_page_shows_vehicles_states_and_live_updates(page, demo):
    d, control = demo
    await page.goto(d.url)
    await page.wait_for_selector('#vehicles tr[data-id="4"]')
    assert await page.inner_text("#conn") == "live"
    assert await page.inner_text("#phase") == "idle"
    assert await page.inner_text("#mission") == "demo-hexagon-4"
    row = await page.inner_text('#vehicles tr[data-id="1"]')
    assert "HOLD" in row and "disarmed" in row and "ON_GROUND" in row and "100 %" in row
    for vid, st in ((1, "not_offboard"), (2, "stale"), (3, "lost"), (4, "failsafe")):
        control.v[vid]["state"] = st
    await wait_for(lambda: row_attr(page, 3, "data-state"), what="state change")
    await wait_for(lambda: _eq(row_attr(page, 4, "data-state"), "failsafe"), what="failsafe row")
    colours = {}
    for vid in (1, 2, 3, 4):
        assert await row_attr(page, vid, "class") == f"st-{control.v[vid]['state']}"
        colours[vid] = await page.eval_on_selector(
            f'#vehicles tr[data-id="{vid}"] td', "td => getComputedStyle(td).backgroundColor")
    assert len(set(colours.values())) == 4 and "rgba(0, 0, 0, 0)" not in colours.values()
    assert "lost" in await page.inner_text('#vehicles tr[data-id="3"]')
    # Live: >= 5 frames a second reach the page, and a state change shows within a frame or two.
    f0 = await page.evaluate("window.__dash.frames")
    await asyncio.sleep(1.0)
    assert await page.evaluate("window.__dash.frames") - f0 >= 5
    control.phase = "formation"
    control.v[2]["pos"] = [1.24, -3.5, 7.76]
    await wait_for(lambda: _eq(page.inner_text("#phase"), "formation"), timeout=1.0, what="phase")
    await wait_for(lambda: _contains(page.inner_text('#vehicles tr[data-id="2"]'), "1.2, -3.5, 7.8"),
                   timeout=1.0, what="position")
    # the disturbance estimator's d, per vehicle (none without a vehicle response: a dash)
    assert await page.inner_text('#vehicles tr[data-id="1"] td.dist') == "—"
    control.v[1]["disturbance"] = [0.412, -0.05, 0.0, 0.01]
    await wait_for(lambda: _eq(page.inner_text('#vehicles tr[data-id="1"] td.dist'), "0.41, -0.05, 0.00"),
                   timeout=1.0, what="disturbance")
    # another source claiming vehicle 2's system id (dropped by the link) is shown on its row
    control.v[2]["spoofers"] = ["127.0.0.1:40999"]
    row2 = '#vehicles tr[data-id="2"]'
    await wait_for(lambda: _contains(page.inner_text(row2), "spoofed by 127.0.0.1:40999"), timeout=1.0,
                   what="spoofers")
    # the GPS fix (GPS_RAW_INT's fix_type) and the age of the last RTK correction relayed
    assert await page.inner_text('#vehicles tr[data-id="1"] td.gps') == "3D"
    control.v[1].update(gps_fix=6, rtcm_age=0.42)
    control.v[2]["gps_fix"] = 5
    gps1 = '#vehicles tr[data-id="1"] td.gps'
    await wait_for(lambda: _eq(page.inner_text(gps1), "RTK fixed · RTCM 0.4 s ago"), timeout=1.0,
                   what="RTK fix and correction age")
    assert await page.inner_text('#vehicles tr[data-id="2"] td.gps') == "RTK float"


async def _eq(coro, value):
    return (await coro) == value


async def _contains(coro, value):
    return value in (await coro)


async def canvas_ink(pg, sel: str) -> int:
    """Number of non-transparent pixels drawn on a canvas."""
    return await pg.eval_on_selector(sel, """c => {
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }""")


async def test_late_page_draws_history_and_top_view(page, demo):
    d, control = demo
    await control.command("start")
    control.start_sim()
    await asyncio.sleep(1.5)  # flight under way before the page opens
    await page.goto(d.url)
    await wait_js(page, "window.__dash.frames > 0")
    n = await page.evaluate("window.__dash.samples.length")
    assert n >= 12  # ~1.5 s of 10 Hz history arrived with the first message
    alts = await page.evaluate("window.__dash.samples.map(s => s.alt['1'])")
    assert alts[0] < alts[-1]  # climbing, drawn from the server-side ring
    for sel in ("#topview", "#plot-alt", "#plot-err", "#plot-solve"):
        assert await canvas_ink(page, sel) > 2000, sel
    # Top view is drawn from vehicles, slots and edges of the current state.
    st = await page.evaluate("window.__dash.state")
    assert all(v["slot"] is not None for v in st["vehicles"]) and len(st["edges"]) == 4


async def test_controls_confirm_dialog_and_results(page, demo):
    d, control = demo
    await page.goto(d.url)
    await page.wait_for_selector('#vehicles tr[data-id="2"]')
    assert await page.is_hidden("#confirm")
    # Destructive: asks first; cancel sends nothing.
    await page.click("#btn-land")
    await page.wait_for_selector("#confirm", state="visible")
    assert "Land ALL" in await page.inner_text("#confirm-text")
    await page.click("#confirm-cancel")
    assert await page.is_hidden("#confirm")
    assert "cancelled" in await page.inner_text("#result")
    assert control.commands == []
    # Confirmed, but refused by the runner: the page says so and why.
    await page.click("#btn-land")
    await page.click("#confirm-ok")
    await page.wait_for_selector('#result[data-status="refused"]')
    assert "no vehicle in the air" in await page.inner_text("#result")
    # Start (confirmed) is accepted; hold all needs no confirmation.
    await page.click("#btn-start")
    await page.click("#confirm-ok")
    await page.wait_for_selector('#result[data-status="accepted"]')
    assert "mission started" in await page.inner_text("#result")
    await page.click("#btn-hold")
    await wait_for(lambda: _contains(page.inner_text("#result"), "hold_all: accepted"), what="hold result")
    assert await page.is_hidden("#confirm")
    # Per-vehicle land, with its own confirmation naming the vehicle.
    await page.click('#vehicles tr[data-id="2"] button[data-command="land"]')
    assert await page.inner_text("#confirm-text") == "Land vehicle 2?"
    await page.click("#confirm-ok")
    await wait_for(lambda: _contains(page.inner_text("#result"), "land vehicle 2: accepted"), what="land 2")
    control.refuse["rtl_all"] = "RTL refused: no home position"
    await page.click("#btn-rtl")
    await page.click("#confirm-ok")
    await wait_for(lambda: _contains(page.inner_text("#result"), "refused — RTL refused: no home position"),
                   what="rtl refusal")
    assert control.commands == [("land_all", None), ("start", None), ("hold_all", None), ("land", 2),
                                ("rtl_all", None)]
    await wait_for(lambda: _eq(row_attr(page, 2, "data-landed"), "IN_AIR"), what="row landed attr")


async def test_report_figures_viewable(page, demo, tmp_path):
    d, control = demo
    await page.goto(d.url)
    await page.wait_for_selector('#vehicles tr[data-id="1"]')
    assert await page.is_hidden("#report")
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "errors.png").write_bytes(PNG_1PX)
    metrics = {"rmse_m": 0.0123, "vehicles": {"1": {"settle_s": 4.5}}}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    control.report = str(tmp_path)
    control.done = True
    await page.wait_for_selector("#report", state="visible")
    await wait_js(page, "document.querySelector('#report-figures img')?.naturalWidth > 0")
    metrics = await page.inner_text("#report-metrics")
    assert "rmse_m" in metrics and "0.0123" in metrics and "vehicles.1.settle_s" in metrics
    assert await page.inner_text("#report-figures figcaption") == "figures/errors.png"


async def test_group_buttons_send_each_group_command_with_its_name(page):
    """A mission flown as groups: the page lists each group with Hold, Land, RTL and Rejoin; the
    destructive and the rejoin ask first, naming the group and its vehicles; each sends
    {"command": "*_group", "group": NAME}. Without groups the panel stays hidden."""
    control = DemoControl(n=4, groups={"north": [1, 2], "south": [3, 4]})
    d = await start_dashboard(control, port=0, stream_hz=10.0, announce=False)
    try:
        await page.goto(d.url)
        await page.wait_for_selector('#group-table tr[data-group="south"]')
        assert await page.is_visible("#groups")
        rows = await page.eval_on_selector_all("#group-table tbody tr", "rs => rs.map(r => r.innerText)")
        assert [r.split("\t")[:2] for r in rows] == [["north", "1, 2"], ["south", "3, 4"]], rows
        await page.click("#btn-start")
        await page.click("#confirm-ok")
        await page.wait_for_selector('#result[data-status="accepted"]')
        south = '#group-table tr[data-group="south"] button'
        await page.click(f'{south}[data-command="hold_group"]')  # (no confirmation)
        await wait_for(lambda: _contains(page.inner_text("#result"), "hold_group group south: accepted"),
                       what="hold south")
        await page.click(f'{south}[data-command="land_group"]')
        assert await page.inner_text("#confirm-text") == "Land group south (vehicles 3, 4)?"
        await page.click("#confirm-cancel")
        assert "land_group group south: cancelled" in await page.inner_text("#result")
        await page.click(f'{south}[data-command="rejoin_group"]')
        assert "Take group south (vehicles 3, 4) back" in await page.inner_text("#confirm-text")
        await page.click("#confirm-ok")
        await wait_for(lambda: _contains(page.inner_text("#result"), "rejoin_group group south: accepted"),
                       what="rejoin south")
        control.refuse["rtl_group"] = "no mission phase flies"
        await page.click('#group-table tr[data-group="north"] button[data-command="rtl_group"]')
        await page.click("#confirm-ok")
        await wait_for(lambda: _contains(page.inner_text("#result"), "refused — no mission phase flies"),
                       what="rtl refusal")
        assert control.commands == [("start", None), ("hold_group", "south"), ("rejoin_group", "south"),
                                    ("rtl_group", "north")]
        assert control.v[3]["mode"] == control.v[4]["mode"] == "OFFBOARD"
    finally:
        await d.stop()
    plain = DemoControl(n=2)
    d = await start_dashboard(plain, port=0, stream_hz=10.0, announce=False)
    try:
        await page.goto(d.url)
        await page.wait_for_selector('#vehicles tr[data-id="2"]')
        assert await page.is_hidden("#groups")
    finally:
        await d.stop()


async def test_token_required_on_non_loopback_bind(page):
    control = DemoControl(n=2)
    d = await start_dashboard(control, host="127.0.0.2", port=0, announce=False)
    try:
        await page.goto(d.base_url)  # no token: the page loads but the API refuses it
        await page.wait_for_selector("#auth-banner", state="visible")
        assert "Not authorised" in await page.inner_text("#auth-banner")
        status = await page.evaluate("""async () => (await fetch('/api/command', {method: 'POST',
            headers: {'Content-Type': 'application/json'}, body: '{"command":"start"}'})).status""")
        assert status == 401 and control.commands == []
        await page.goto(d.url)  # the printed URL carries ?token=
        await page.wait_for_selector('#vehicles tr[data-id="2"]')
        await page.click("#btn-start")
        await page.click("#confirm-ok")
        await page.wait_for_selector('#result[data-status="accepted"]')
        assert control.commands == [("start", None)]
    finally:
        await d.stop()


# ------------------------------------------------------------------ the real runner + stub
async def test_e2e_demo_flight_land_all_from_page(page, tmp_path):
    import yaml

    import links
    from commander.flight import DEFAULT_HOME
    from commander.mission import parse_mission
    from commander.runner import MissionRunner
    from sim_stub import Stub, StubConfig

    data = yaml.safe_load(QUICK.read_text())
    # only the operator ends this flight (the second phase is there to be shown as the next one)
    data["flight"]["phases"] = [{"name": "form", "duration": 120.0}, {"name": "hold", "duration": 10.0}]
    # Chromium shares the 2 CI cores with the solver here; a late solve is the runner's business (its own
    # tests), not what this test is about, so do not let a few of them end the flight early.
    data["failsafe"].update(deadline=1.0, max_deadline_misses=1000)
    mission = parse_mission(data, str(QUICK))
    base = free_port_block(mission.n)
    home = mission.origin or DEFAULT_HOME
    spawn = [(float(x), float(y), 0.0) for x, y, _ in mission.initial_positions(None)]
    cfg = StubConfig(vehicles=mission.n, base_port=base, speed=1.0, profile=mission.simulation.profile,
                     home=home, spawn=spawn)
    urls = [f"udpin://127.0.0.1:{base + i}" for i in range(mission.n)]
    async with Stub(cfg) as stub:
        swarm = await links.connect_swarm(urls, backend="pymavlink", origin=home, timeout=10.0)
        runner = MissionRunner(mission, swarm, tmp_path, truth=stub.truth_poses, wait_for_start=True)
        runner.rtcm = RtcmRelay(list({id(v.link): v.link for v in swarm.vehicles}.values()))
        board = await start_dashboard(runner, port=0, announce=False)
        run = asyncio.create_task(runner.run())
        corrections = asyncio.create_task(_corrections(runner.rtcm))
        try:
            await page.goto(board.url)
            await page.wait_for_selector(f'#vehicles tr[data-id="{mission.n}"]')
            await page.click("#btn-start")
            await page.click("#confirm-ok")
            await page.wait_for_selector('#result[data-status="accepted"]')

            async def errors():
                st = await page.evaluate("window.__dash.state")
                errs = [v["error"] for v in st["vehicles"]]
                return errs if all(e is not None for e in errs) and st["phase"] == "form" else None

            first = await wait_for(errors, timeout=40.0, what="formation phase with slots")
            shot = os.environ.get("DASHBOARD_SCREENSHOT")
            if shot:  # mid-flight: vehicles on their way, dashed lines to their slots
                await asyncio.sleep(1.2)
                await page.screenshot(path=shot, full_page=True)
            await wait_for(lambda: _all_below(errors, [max(0.35, 0.5 * e) for e in first]), timeout=20.0,
                           what="every vehicle halfway to its slot")
            st = await page.evaluate("window.__dash.state")
            assert all(v["mode"] == "OFFBOARD" and v["state"] == "ok" for v in st["vehicles"])
            # RTK: the stub's GPS_RAW_INT says RTK fixed while corrections arrive, and the page shows it
            assert all(v["gps_fix"] == 6 and v["rtcm_age"] < 1.0 for v in st["vehicles"]), st["vehicles"]
            gps = await page.inner_text(f'#vehicles tr[data-id="{mission.ids[0]}"] td.gps')
            assert gps.startswith("RTK fixed · RTCM "), gps
            shown = [await page.inner_text(f'#vehicles tr[data-id="{v}"] td.err') for v in mission.ids]
            assert all(s.endswith(" m") for s in shown)
            assert await canvas_ink(page, "#topview") > 2000
            # the planned route, fetched once and drawn under the vehicles; the next phase and its time
            route = runner.plan()["route"]
            assert len(route) == 261  # 130 s of phases every 0.5 s
            assert await page.get_attribute("#topview", "data-route-points") == str(len(route))
            nxt = await page.inner_text("#next-phase")
            assert re.fullmatch(r"hold in \d+ s", nxt) and 90 <= int(nxt.split()[2]) <= 120, nxt
            last = await page.evaluate("window.__dash.samples[window.__dash.samples.length - 1]")
            assert last["solve_time"] is not None and 0 < last["solve_time"] < 1.0, last
            assert last["deadline"] is not None and last["formation_error"] is not None, last
            await page.click("#btn-land")
            await page.wait_for_selector("#confirm", state="visible")
            await page.click("#confirm-ok")
            await page.wait_for_selector('#result[data-status="accepted"]')
            assert "land" in await page.inner_text("#result")

            async def all_landed():
                # MAV_LANDED_STATE_ON_GROUND = 1, from the stub's own truth
                stub_down = all(not v.armed and v.landed_state == 1 for v in stub.vehicles)
                rows = [await row_attr(page, v, "data-landed") for v in mission.ids]
                return stub_down and all(r == "ON_GROUND" for r in rows)

            await wait_for(all_landed, timeout=40.0, what="every stub vehicle landed and shown landed")
            summary = await asyncio.wait_for(run, 30.0)
            assert summary.state == "done" and "land" in summary.reason
        finally:
            corrections.cancel()
            if not run.done():
                run.cancel()
                await asyncio.gather(run, return_exceptions=True)
            await board.stop()
            runner.close()
            await swarm.close()


async def _corrections(relay) -> None:
    """A base station's RTCM3 stream: a frame every 0.2 s, relayed to every vehicle."""
    from test_links_rtcm import stream

    while True:
        for frame in stream(10, seed=11):
            relay.feed(frame)
            await asyncio.sleep(0.2)


async def _all_below(getter, limits):
    errs = await getter()
    return errs is not None and all(e < lim for e, lim in zip(errs, limits))
