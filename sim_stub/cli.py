"""`swarm sim`: run N emulated PX4 vehicles until Ctrl-C."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys

from sim_stub.config import PROFILES, StubConfig
from sim_stub.faults import FaultError
from sim_stub.stub import Stub

log = logging.getLogger(__name__)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sim", help="run the SITL stub: N PX4-like MAVLink vehicles", description=__doc__
    )
    p.add_argument("--vehicles", "-n", type=int, default=1, help="number of vehicles (sysid 1..N)")
    p.add_argument("--base-port", type=int, default=14540, help="vehicle i streams to host:BASE+i")
    p.add_argument("--gcs-port", type=int, default=None, help="also stream to host:GCS_PORT (e.g. 14550)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--profile", choices=sorted(PROFILES), default="ideal")
    p.add_argument("--faults", default=None, help="fault YAML file (see sim_stub/faults.py)")
    p.add_argument("--host", default="127.0.0.1", help="address the vehicles bind and send to")
    p.add_argument("--spacing", type=float, default=3.0, help="spawn grid pitch, m")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key (as swarm fly's): the vehicles sign everything and "
                        "drop unsigned frames; default: $MAVLINK_SIGNING_KEY, else unsigned")
    p.add_argument("--serial", metavar="PATH", default=None,
                   help="serve every vehicle on one pseudo-terminal, linked at PATH and paced as a "
                        "telemetry radio (connect with serial://PATH:BAUD)")
    p.add_argument("--baud", type=int, default=57600, help="--serial's baud rate (default 57600)")
    p.add_argument("--air-rate", type=float, default=None, metavar="BIT/S",
                   help="--serial's radio air rate (default: a SiK radio's, 64000 at 57600 baud)")
    p.add_argument("--tcp", metavar="HOST:PORT", default=None,
                   help="serve every vehicle on one TCP server (connect with tcp://HOST:PORT)")
    p.set_defaults(func=run)
    return p


def _tcp(where: str | None) -> tuple[str, int] | None:
    """``--tcp HOST:PORT`` (ValueError naming the problem)."""
    if where is None:
        return None
    host, sep, port = where.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--tcp {where!r}: expected HOST:PORT")
    return host or "127.0.0.1", int(port)


async def _main(cfg: StubConfig) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    async with Stub(cfg) as stub:
        ports = stub.ports()
        if stub.io.stream is not None:
            s = stub.io.stream
            where = (f"serial://{cfg.serial}:{cfg.baud} (air {s.air_rate:.0f} bit/s)" if cfg.serial
                     else "tcp://{}:{}".format(*s.local))
            print(f"swarm sim: {cfg.vehicles} vehicles on {where}, speed {cfg.speed}, profile "
                  f"{stub.physics.profile.name}; Ctrl-C to stop", flush=True)
            await stop.wait()
            print("swarm sim: stopped", flush=True)
            return
        print(
            f"swarm sim: {cfg.vehicles} vehicles, API links {cfg.host}:{cfg.base_port}"
            f"..{cfg.base_port + cfg.vehicles - 1} (local ports {ports[0]}..{ports[-1]}), "
            f"speed {cfg.speed}, profile {stub.physics.profile.name}"
            f"{', signed' if cfg.signing_key else ''}; Ctrl-C to stop",
            flush=True,
        )
        await stop.wait()
    print("swarm sim: stopped", flush=True)


def run(args: argparse.Namespace) -> int:
    from links.signing import SigningError, load_key

    try:
        key = load_key(getattr(args, "signing_key", None))
    except SigningError as exc:
        print(f"swarm sim: {exc}", file=sys.stderr)
        return 2
    try:
        cfg = StubConfig(
            vehicles=args.vehicles,
            base_port=args.base_port,
            gcs_port=args.gcs_port,
            speed=args.speed,
            profile=args.profile,
            faults=args.faults,
            host=args.host,
            spacing=args.spacing,
            signing_key=key,
            serial=args.serial,
            baud=args.baud,
            air_rate=args.air_rate,
            tcp=_tcp(args.tcp),
        )
        if args.serial is not None and args.tcp is not None:
            raise ValueError("--serial and --tcp: choose one")
        if not 50 <= args.baud <= 12_000_000:
            raise ValueError(f"--baud {args.baud}: out of range (50..12000000)")
        stub_check = Stub(cfg)  # validate config and faults before binding anything
        del stub_check
    except (ValueError, FaultError) as exc:
        print(f"swarm sim: {exc}", file=sys.stderr)
        return 2
    try:
        asyncio.run(_main(cfg))
    except OSError as exc:
        print(f"swarm sim: cannot open its links: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("swarm sim: stopped", flush=True)
    return 0
