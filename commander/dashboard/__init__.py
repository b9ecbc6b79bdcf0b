"""Operator dashboard: a live web page (aiohttp, same process) over a `MissionControl` object.

Use `start_dashboard(control, host, port, token)`; see docs/dashboard.md for the JSON API.
"""

from commander.dashboard.api import KNOWN_COMMANDS, MissionControl
from commander.dashboard.server import Dashboard, create_app, needs_token, start_dashboard

__all__ = ["KNOWN_COMMANDS", "Dashboard", "MissionControl", "create_app", "needs_token", "start_dashboard"]
