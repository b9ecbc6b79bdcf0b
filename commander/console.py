"""Operator commands typed on the terminal during `swarm fly` / `swarm demo`: the same command path
as the dashboard (MissionRunner.command).

    start            start a mission waiting for it (--wait)
    hold | land | rtl       the whole swarm
    land N | rejoin N       one vehicle (rejoin: take it back into OFFBOARD and the formation)
    land G | rtl G | hold G one group of a mission's groups (by name); the others fly on
    rejoin G                take a group back into OFFBOARD and its formation (after hold G)
    help
"""

from __future__ import annotations

import asyncio
import logging
import sys
from typing import Any

log = logging.getLogger(__name__)

SWARM = {"start": "start", "hold": "hold_all", "land": "land_all", "rtl": "rtl_all"}
VEHICLE = ("land", "rejoin")
GROUP = {"land": "land_group", "rtl": "rtl_group", "hold": "hold_group", "rejoin": "rejoin_group"}


class ConsoleError(ValueError):
    """A line that is not a command; the message says what would be."""


def parse(line: str) -> tuple[str, int | str | None] | None:
    """A typed line as (runner command, vehicle id, group name or None); None for an empty line."""
    words = line.split()
    if not words:
        return None
    name, args = words[0].lower(), words[1:]
    if name == "help":
        raise ConsoleError(__doc__.split("\n\n", 1)[1].rstrip())
    if len(args) == 1 and name in GROUP and not args[0].isdigit():
        return GROUP[name], args[0]
    if args and name in VEHICLE:
        if len(args) != 1 or not args[0].isdigit():
            raise ConsoleError(f"{name} takes one vehicle id, got {' '.join(args)!r}")
        return name, int(args[0])
    if name in SWARM and not args:
        return SWARM[name], None
    if name == "rejoin":
        raise ConsoleError("rejoin needs a vehicle id or a group: rejoin N | rejoin GROUP")
    raise ConsoleError(f"unknown command {line.strip()!r} (type help)")


async def serve(runner: Any, reader: asyncio.StreamReader, out: Any = sys.stderr) -> None:
    """Read commands until end of input; every answer is one line on ``out``."""
    while line := (await reader.readline()).decode(errors="replace"):
        try:
            cmd = parse(line)
            if cmd is None:
                continue
            ok, message = await runner.command(*cmd)
            print(f"{'ok' if ok else 'refused'}: {message}", file=out, flush=True)
        except ConsoleError as exc:
            print(str(exc), file=out, flush=True)
        except (LookupError, KeyError) as exc:
            print(f"refused: {exc}", file=out, flush=True)


async def serve_stdin(runner: Any) -> None:
    """``serve`` on the process's standard input (until cancelled or end of input)."""
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    transport, _ = await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    print("commands: hold | land | rtl | land N | rejoin N | land/rtl/hold/rejoin GROUP | help",
          file=sys.stderr, flush=True)
    try:
        await serve(runner, reader)
    finally:
        transport.close()
