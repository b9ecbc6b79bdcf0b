"""Refresh docs/dashboard.png: `swarm demo MISSION` (the stub over UDP MAVLink) with its dashboard,
and a full-page screenshot through the Chromium the browser tests drive, mid-flight.

    python tests/dashboard_screenshot.py missions/route.yaml docs/dashboard.png --after 18

Waits until the page shows a mission phase, then ``--after`` seconds more (the route half flown),
takes the screenshot and lets the flight finish (the demo's own ending)."""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import time
from pathlib import Path

import playwright.async_api as playwright_api
from netutil import free_port_block
from test_dashboard_browser import ARGS, CHROMIUM

ROOT = Path(__file__).resolve().parents[1]


async def shoot(mission: str, out: str, after: float, timeout: float = 120.0) -> int:
    port = free_port_block(1, tcp=True)
    base = free_port_block(8)
    demo = subprocess.Popen([sys.executable, "-m", "commander.cli", "demo", mission, "--dashboard",
                             f"127.0.0.1:{port}", "--no-console", "--base-port", str(base)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        async with playwright_api.async_playwright() as p:
            browser = await p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = await (await browser.new_context(viewport={"width": 1400, "height": 1000})).new_page()
            deadline = time.monotonic() + timeout
            while True:
                try:
                    await page.goto(f"http://127.0.0.1:{port}/")
                    break
                except playwright_api.Error:
                    if time.monotonic() > deadline or demo.poll() is not None:
                        raise
                    await asyncio.sleep(0.5)
            flying = "['ready','takeoff','offboard','warmup','arm','preflight','connected','—',''].indexOf(" \
                     "document.getElementById('phase').textContent) < 0"
            while not await page.evaluate(flying):
                if time.monotonic() > deadline or demo.poll() is not None:
                    raise RuntimeError("the mission never reached a phase")
                await asyncio.sleep(0.2)
            await asyncio.sleep(after)
            await page.screenshot(path=out, full_page=True)
            phase = await page.inner_text("#phase")
            print(f"{out}: screenshot taken in phase {phase}")
            await browser.close()
        return demo.wait(timeout=timeout)
    finally:
        if demo.poll() is None:
            demo.terminate()
            demo.wait(timeout=30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mission")
    ap.add_argument("out")
    ap.add_argument("--after", type=float, default=15.0, help="s into the first mission phase")
    args = ap.parse_args()
    sys.exit(asyncio.run(shoot(args.mission, args.out, args.after)))


if __name__ == "__main__":
    main()
