"""`rejoin GROUP`: the console and the dashboard's API take it, and a held group flown over UDP
MAVLink against the stub comes back into OFFBOARD and its formation while the other flies on, then
changes formation inside its group (a phase's `groups.NAME.formation`)."""

from __future__ import annotations

import asyncio
import io

import numpy as np
import pytest

from commander.console import ConsoleError, parse
from commander.mission import MISSIONS_DIR

TWO = MISSIONS_DIR / "two_groups.yaml"


@pytest.mark.parametrize(("line", "want"), [
    ("rejoin orbit", ("rejoin_group", "orbit")), ("REJOIN sweep\n", ("rejoin_group", "sweep")),
    ("rejoin 4", ("rejoin", 4)),
])
def test_console_parses_rejoin_of_a_group_or_a_vehicle(line, want):
    assert parse(line) == want


def test_console_rejoin_alone_says_what_it_takes():
    with pytest.raises(ConsoleError, match=r"rejoin N \| rejoin GROUP"):
        parse("rejoin")
    with pytest.raises(ConsoleError, match="rejoin G"):
        parse("help")


def test_dashboard_api_takes_rejoin_group():
    from commander.dashboard.api import ApiError, parse_command

    assert parse_command(b'{"command": "rejoin_group", "group": "orbit"}') == ("rejoin_group", "orbit")
    with pytest.raises(ApiError, match="needs a 'group' name"):
        parse_command(b'{"command": "rejoin_group", "vehicle": 4}')


@pytest.mark.flight
async def test_a_held_group_rejoins_its_formation_from_the_console(tmp_path):
    """`hold orbit`, then `rejoin orbit` typed on the console while the mission flies: the orbit
    holds (out of OFFBOARD), re-enters OFFBOARD and flies back to its turning slots; a second
    `rejoin orbit` is refused (all of it is in the mission); at the pass the orbit changes into a
    line (its own formation change, the sweep's unchanged); the sweep never leaves OFFBOARD and
    the mission completes, every pair d_min apart, the orbit on its line's slots."""
    from flightutil import fly_stub, until
    from test_group_phases import changed

    from commander import console
    from commander.mission import parse_mission

    m = parse_mission(changed(), str(TWO))
    said = io.StringIO()

    async def type_(runner, text: bytes) -> None:
        reader = asyncio.StreamReader()
        reader.feed_data(text)
        reader.feed_eof()
        await console.serve(runner, reader, out=said)

    async def script(stub, runner) -> None:
        await until(lambda: runner.phase_name == "form", 60.0, "phase form")
        await asyncio.sleep(2.0)
        await type_(runner, b"hold orbit\n")
        await asyncio.sleep(3.0)
        await type_(runner, b"rejoin nope\nrejoin orbit\nrejoin orbit\n")

    summary, watch, _ = await fly_stub(m, tmp_path, script)
    assert summary.state == "done", summary.reason
    lines = said.getvalue().splitlines()
    assert lines[0] == "ok: hold for group orbit (vehicles [4, 5, 6])", lines
    assert lines[1] == "refused: unknown group 'nope' (groups: sweep, orbit)", lines
    assert lines[2] == "ok: group orbit: vehicles [4, 5, 6] back in the mission", lines
    assert lines[3] == "refused: every vehicle of group orbit is in the mission", lines
    modes = watch.modes_while("mission")
    for s in (4, 5, 6):
        assert "OFFBOARD" in modes[s] and len(modes[s]) > 1, (s, modes[s])  # held, then back
    for s in (1, 2, 3):
        assert modes[s] == {"OFFBOARD"}, (s, modes[s])
    from commander import dq
    from commander.flightlog import read_flight_log

    flight = read_flight_log(summary.flight_log)
    truth = dq.translation(flight.truth)
    err = np.linalg.norm(truth - dq.translation(flight.desired), axis=-1)
    closest = min(float(np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(m.n, 1)].min())
                  for p in truth)
    print(f"rejoin orbit: orbit's tracking error at the end {err[-1, 3:].max():.3f} m, closest true pair "
          f"{closest:.3f} m (d_min {m.limits.d_min:g})")
    assert err[-1, 3:].max() < 0.2, err[-1]
    line = dq.translation(flight.desired[-1])[3:]  # (the reference the orbit flew: its line's slots)
    np.testing.assert_allclose(np.sort(line[:, 0]), [-2.0, 0.0, 2.0], atol=1e-3)
    np.testing.assert_allclose(line[:, 1:], [[0.0, 4.0]] * 3, atol=1e-3)
    assert closest >= m.limits.d_min
