"""`swarm fly` and `swarm demo`: connect (or start the stub), fly a mission, write the logs.

Both jobs share one path: load and check the mission, connect the swarm through `links`,
run the MissionRunner with Ctrl-C / SIGTERM mapped to its interrupt (commander.interrupts),
then write the report from the controller log. `swarm fly --adopt` connects to a swarm already
in the air instead of taking off (commander.adoption). Every expected failure prints one line and exits
non-zero; the flight's whole log (tracebacks included) is in ``commander.log`` beside it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from commander.adoption import AdoptError, Resume, check_airborne, last_log, resume_point
from commander.mission import MISSIONS_DIR, Mission, MissionError, load_mission
from commander.runner import MissionRunner, make_netmpc
from commander.stall import LoopWatchdog
from commander.status import Summary
from links.transport import LinkError, parse_address
from sim_stub.config import PROFILES

log = logging.getLogger(__name__)

DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
DEFAULT_DEMO = MISSIONS_DIR / "hexagon.yaml"


class FlightError(Exception):
    """An expected failure before or around a flight; printed as one line."""


def mission_urls(mission: Mission, connect: list[str] | None, base_port: int = 14540) -> list[str]:
    """Connection strings: --connect, else the mission's per-vehicle ones, else PX4 SITL ports."""
    if connect:
        return connect
    if mission.link.get("connection"):
        return [mission.link["connection"]]  # one link for every vehicle (a radio)
    urls = [v.connection for v in mission.vehicles]
    if all(urls):
        return urls  # type: ignore[return-value]
    return [f"udpin://0.0.0.0:{base_port + i}" for i in range(mission.n)]


async def _progress(runner: MissionRunner, stop: asyncio.Event, every: float = 1.0) -> None:
    """One status line per second on stderr: phase, formation error, per-vehicle state."""
    tty = sys.stderr.isatty()
    while not stop.is_set():
        st = runner.status()
        tick = st["tick"]
        err = tick.get("tracking_error")
        form = tick.get("formation_error")
        cells = " ".join(f"{v['id']}:{v['mode'][:8]}/{v['state']}" for v in st["vehicles"])
        line = (f"[{st['elapsed']:6.1f}s] {st['phase']:<14} err {_fmt(err)} m  form {_fmt(form)} m  "
                f"solve {_fmt(tick.get('solve_time'), 1e3)} ms  misses {tick['deadline_misses']}  {cells}")
        print(("\r" if tty else "") + line[:200], end="" if tty else "\n", file=sys.stderr, flush=True)
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), every)
    if tty:
        print(file=sys.stderr)


def _fmt(v: Any, scale: float = 1.0) -> str:
    return "  -   " if v is None else f"{v * scale:.3g}"


async def fly(
    mission: Mission,
    urls: list[str],
    *,
    link: str | None = None,
    log_dir: Path,
    origin: tuple[float, float, float] | None = None,
    truth: Any = None,
    dashboard: str | None = None,
    wait_for_start: bool = False,
    connect_timeout: float | None = None,
    progress: bool = True,
    mpc_overrides: dict[str, Any] | None = None,
    signing_key: bytes | None = None,
    on_runner: Any = None,
    console: bool = False,
    resume: Resume | None = None,
    forward: list[str] | None = None,
    rtcm: str | None = None,
    mpc: Any = None,
    aligned: bool = False,
    report: bool = True,
) -> Summary:
    """Connect the swarm and fly; the caller owns the event loop (and the stub, if any).

    ``mpc``: the Net-MPC to fly with (a vehicle agent's: commander.agent), else the mission's;
    ``aligned``: ticks at multiples of Ts of wall-clock time (MissionRunner's).

    ``rtcm``: an RTCM3 source (serial or tcp URL) relayed to every vehicle (links.rtcm).

    ``forward``: ground stations (connection strings) that see every vehicle (links.forward).

    ``on_runner(runner)`` is called once the runner exists (benchmarks and tests watch it).
    ``console``: operator commands from standard input (commander.console).
    ``report``: the figures and metrics after landing (commander.report; seconds of plotting, which
    `swarm report LOG` can also do later).
    ``resume``: adopt the swarm in the air and go on from there (commander.adoption).
    """

    link = link or mission.link.get("backend", "pymavlink")
    if dashboard:  # a typo must not cost the last flight's logs: checked before they are opened
        _address(dashboard)
    log_dir.mkdir(parents=True, exist_ok=True)
    with _log_file(log_dir / "commander.log"):
        return await _fly(mission, urls, link=link, log_dir=log_dir, origin=origin, truth=truth,
                          dashboard=dashboard, wait_for_start=wait_for_start, connect_timeout=connect_timeout,
                          progress=progress, mpc_overrides=mpc_overrides, signing_key=signing_key,
                          on_runner=on_runner, console=console, resume=resume, forward=forward, rtcm=rtcm,
                          mpc=mpc, aligned=aligned, report=report)


@contextlib.contextmanager
def _log_file(path: Path) -> Any:
    """Everything logged at INFO and above during the flight, to ``path`` (besides the console)."""
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    level, quiet = root.level, [h for h in root.handlers if h.level == logging.NOTSET]
    if level > logging.INFO:  # the console keeps the level it was given
        for h in quiet:
            h.setLevel(level)
        root.setLevel(logging.INFO)
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        for h in quiet:
            h.setLevel(logging.NOTSET)
        handler.close()


async def _fly(mission: Mission, urls: list[str], *, link: str, log_dir: Path, origin: Any, truth: Any,
               dashboard: str | None, wait_for_start: bool, connect_timeout: float | None, progress: bool,
               mpc_overrides: dict[str, Any] | None, signing_key: bytes | None, on_runner: Any,
               console: bool, resume: Resume | None, forward: list[str] | None = None,
               rtcm: str | None = None, mpc: Any = None, aligned: bool = False,
               report: bool = True) -> Summary:
    tlog = log_dir / "flight.tlog"
    timeout = connect_timeout if connect_timeout is not None else mission.failsafe.connect_timeout
    # adopting, every second counts: the Net-MPC is built while the swarm connects (PX4 holds it)
    built = asyncio.ensure_future(asyncio.to_thread(make_netmpc, mission, mpc_overrides)) if resume else None
    try:
        swarm = await _connect(mission, urls, link, origin, timeout, signing_key, tlog, rtk=rtcm is not None)
    finally:
        made = await _built(built)
        mpc = mpc if mpc is not None else made
    if resume is not None:
        try:
            await check_airborne(swarm, list(mission.ids))
        except AdoptError as exc:
            await swarm.close()
            raise FlightError(f"--adopt: {exc}") from None
    stations = await _forward(swarm, forward or [])
    relay = None
    if rtcm is not None:
        relay = await _rtcm(swarm, rtcm, stations)
        stations.append(relay)
    runner = MissionRunner(mission, swarm, log_dir, truth=truth, wait_for_start=wait_for_start,
                           tlog_path=str(tlog) if tlog.exists() else None, mpc_overrides=mpc_overrides,
                           resume=resume, mpc=mpc, aligned=aligned)
    runner.rtcm = relay
    if on_runner is not None:
        on_runner(runner)
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, runner.interrupt)
            installed.append(sig)
    board = None
    stop = asyncio.Event()
    watchdog = LoopWatchdog()
    bar = asyncio.create_task(_progress(runner, stop)) if progress else None
    typed = None
    if console:
        from commander.console import serve_stdin

        typed = asyncio.create_task(serve_stdin(runner))
    try:
        if dashboard:
            board = await _start_dashboard(runner, dashboard)
        summary = await runner.run()
        summary.links = link_counters(swarm)
        for where, c in summary.links.items():
            log.info("link %s: %s", where, ", ".join(f"{k} {v}" for k, v in c.items() if v))
    finally:
        stop.set()
        watchdog.close()
        if bar is not None:
            await bar
        if typed is not None:
            typed.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await typed
        for sig in installed:
            loop.remove_signal_handler(sig)
        runner.close()
        for f in stations:
            f.close()
        await swarm.close()
    try:
        from commander.report import write_report

        # (a flight that ended on the ground has nothing to plot; handed over: the operator wants
        # out, `swarm report` draws it later; off the loop: seconds)
        if report and runner.ticks and not runner.handed_over:
            runner.report_dir = str(await asyncio.to_thread(write_report, runner.flight_log_path,
                                                            log_dir / "report"))
    except Exception as exc:  # the flight is over and logged: a plotting problem must not hide that
        log.error("report failed: %s", exc)
    if board is not None:
        if sys.stdin.isatty() and not runner.handed_over:  # an operator watches: keep the page up
            print(f"flight over; report on the dashboard at {board.url} - Ctrl-C to quit", file=sys.stderr)
            quit_ = asyncio.Event()
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(signal.SIGINT, quit_.set)
                loop.add_signal_handler(signal.SIGTERM, quit_.set)
            await quit_.wait()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        await board.stop()
    return summary


async def _forward(swarm: Any, urls: list[str]) -> list[Any]:
    """A links.forward.Forwarder per ground station over the swarm's links; FlightError (the
    swarm closed) when one cannot be opened."""
    if not urls:
        return []
    import links
    from links.forward import Forwarder

    lks = list({id(v.link): v.link for v in swarm.vehicles if hasattr(v, "link")}.values())
    if not lks:
        await swarm.close()
        raise FlightError("--forward: needs the pymavlink link backend (MAVSDK owns its sockets)")
    out: list[Any] = []
    try:
        for u in urls:
            out.append(await Forwarder.open(u, lks))
    except links.LinkError as exc:
        await _close_all(swarm, out, f"--forward: {exc}")
    return out


async def _close_all(swarm: Any, opened: list[Any], why: str) -> None:
    """A relay that cannot open ends the start: what was opened closed, then FlightError(why)."""
    for f in opened:
        f.close()
    await swarm.close()
    raise FlightError(why) from None


def _rtcm_source(url: str) -> None:
    """LinkError in one line unless ``url`` is an RTCM3 source: serial://, tcp:// or ntrip://."""
    if url.lower().startswith("ntrip://"):
        from links.ntrip import parse_ntrip

        parse_ntrip(url)
    elif parse_address(url).mode not in ("serial", "tcp"):
        raise LinkError(f"--rtcm {url!r}: an RTCM3 source is serial:// (a GNSS base), tcp:// or "
                        "ntrip://USER:PASS@HOST:PORT/MOUNT")


async def _rtcm(swarm: Any, url: str, others: list[Any]) -> Any:
    """The RTK corrections relay (links.rtcm.RtcmRelay) reading ``url``; FlightError (everything
    closed) when it cannot be opened."""
    import links
    from links.rtcm import RtcmRelay

    relay = RtcmRelay(list({id(v.link): v.link for v in swarm.vehicles if hasattr(v, "link")}.values()))
    try:
        await relay.open(url)
    except links.LinkError as exc:
        await _close_all(swarm, others, f"--rtcm: {exc}")
    return relay


async def _built(build: Any) -> Any:
    """The Net-MPC built beside the connect, or None (the runner's warm-up builds it again, and
    reports a failure as it does any): a thread's build cannot be cancelled, only awaited."""
    if build is None:
        return None
    try:
        return await build
    except Exception as exc:
        log.warning("Net-MPC build beside the connect failed (%s): building it at warm-up", exc)
        return None


async def _connect(mission: Mission, urls: list[str], link: str, origin: Any, timeout: float,
                   signing_key: bytes | None, tlog: Path, rtk: bool = False) -> Any:
    """The mission's vehicles, connected (links.connect_swarm); FlightError naming the problem."""
    import links

    try:
        swarm = await links.connect_swarm(
            urls,
            sysids=list(mission.ids) if len(urls) == 1 else None,
            backend=link,
            origin=origin or mission.origin,
            timeout=timeout,
            signing_key=signing_key,
            setpoint_rate=mission.link.get("setpoint_rate", 20.0),
            ts=mission.ts,  # (links with a capacity get a stream plan that fits this tick)
            bandwidth=mission.link.get("bandwidth"),
            margin=mission.link.get("margin", 0.2),
            rtcm=mission.link.get("rtcm_rate", 0.0),
            rtk=rtk,  # (--rtcm: GPS_RAW_INT stays in a budgeted link's plan, for the RTK fix)
            **({"tlog": str(tlog)} if link == "pymavlink" else {}),  # MAVSDK hides its raw frames
        )
    except (links.VehicleTimeout, links.LinkError, OSError) as exc:
        raise FlightError(f"connect: {exc}") from None
    missing = [s for s in mission.ids if s not in swarm.ids]
    if missing:
        await swarm.close()
        raise FlightError(f"connect: mission vehicles {missing} not found (connected: {swarm.ids})")
    return swarm


def link_counters(swarm: Any) -> dict[str, dict[str, int]]:
    """Each pymavlink endpoint's counters (links.transport.LinkStats) by its address, once per
    endpoint (a shared port serves many vehicles); MAVSDK vehicles have none."""
    out: dict[str, dict[str, int]] = {}
    for v in swarm.vehicles:
        ep = getattr(getattr(v, "link", None), "endpoint", None)
        if ep is None or str(ep.address) in out:
            continue
        out[str(ep.address)] = {f.name: getattr(ep.stats, f.name) for f in dataclasses.fields(ep.stats)
                                if f.name != "unknown_ids"}
    return out


DROPS = ("rx_bad", "rx_truncated", "rx_unknown", "rx_unsigned", "rx_signature_mismatch", "rx_replayed",
         "rx_spoofed", "rx_unparsed")


def _links_line(links: dict[str, dict[str, int]]) -> str | None:
    """One line of what the links received and turned away, summed over the endpoints (foreign:
    frames of a system with no vehicle on the link, which includes a vehicle's own before the
    commander took it on at connection)."""
    if not links:
        return None
    keys = ("rx_datagrams", "rx_messages", "rx_foreign", "tx_messages", *DROPS)
    total = {k: sum(c.get(k, 0) for c in links.values()) for k in keys}
    dropped = ", ".join(f"{k[3:].replace('_', ' ')} {total[k]}" for k in DROPS if total[k])
    return (f"  links: {total['rx_datagrams']} datagrams in, {total['rx_messages']} frames taken, "
            f"{total['rx_foreign']} foreign, {total['tx_messages']} sent"
            + (f"; turned away: {dropped}" if dropped else ""))


def _address(where: str) -> tuple[str, int]:
    host, _, port = where.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError:
        raise FlightError(f"--dashboard: {where!r} is not HOST:PORT") from None


async def _start_dashboard(runner: MissionRunner, where: str) -> Any:
    from commander.dashboard import start_dashboard

    host, port_no = _address(where)
    try:
        return await start_dashboard(runner, host=host, port=port_no)  # prints URL + token
    except OSError as exc:
        raise FlightError(f"dashboard: cannot listen on {where}: {exc.strerror or exc}") from None


async def demo(
    mission: Mission,
    *,
    link: str | None = None,
    log_dir: Path,
    base_port: int = 14540,
    speed: float = 1.0,
    profile: str | None = None,
    faults: Any = None,
    dashboard: str | None = None,
    progress: bool = True,
    seed: int | None = None,
    mpc_overrides: dict[str, Any] | None = None,
    stub_overrides: dict[str, Any] | None = None,
    console: bool = False,
    report: bool = True,
) -> Summary:
    """Start the stub in this process, spawned at the mission's initial positions, and fly."""
    from sim_stub import Stub, StubConfig

    if list(mission.ids) != list(range(1, mission.n + 1)):
        raise FlightError(f"demo: stub vehicles are numbered 1..{mission.n}; mission has {list(mission.ids)}")
    home = mission.origin or DEFAULT_HOME
    spawn = [tuple(float(c) for c in p) for p in mission.initial_positions(seed)]
    spawn = [(x, y, 0.0) for x, y, _ in spawn]  # vehicles boot on the ground
    cfg = StubConfig(
        vehicles=mission.n,
        base_port=base_port,
        speed=speed,
        profile=profile or mission.simulation.profile,
        home=home,
        spawn=spawn,
        faults=faults,
        **(stub_overrides or {}),
    )
    urls = [f"udpin://127.0.0.1:{base_port + i}" for i in range(mission.n)]
    async with Stub(cfg) as stub:
        return await fly(mission, urls, link=link, log_dir=log_dir, origin=home, truth=stub.truth_poses,
                         dashboard=dashboard, progress=progress, mpc_overrides=mpc_overrides,
                         console=console, report=report)


# ---------------------------------------------------------------------------- CLI
def outcome(s: Summary) -> str:
    """The flight's ending in a word: a mission a failsafe or the operator ended is not "done"."""
    if s.state == "done" and s.failsafe:
        return "interrupted" if s.failsafe == "interrupted by the operator" else "ended by a failsafe"
    return s.state


def _print_summary(s: Summary) -> None:
    print(f"mission {s.mission}: {outcome(s)} ({s.reason})")
    if s.failsafe and s.failsafe != s.reason:
        print(f"  ended by: {s.failsafe}")
    print(f"  ticks {s.ticks}, deadline misses {s.deadline_misses}, solver failures {s.solver_failures}")
    if s.tick_ms is not None:
        med, p99, top = s.tick_ms
        print(f"  tick time median {med:.1f} ms, p99 {p99:.1f} ms, max {top:.1f} ms; pose-to-setpoint "
              f"latency max {s.latency_ms:.1f} ms")
    if s.final_error is not None:
        print(f"  final tracking error {s.final_error:.3g} m")
    line = _links_line(s.links)
    if line:
        print(line)
    print(f"  controller log {s.flight_log}" + (f", MAVLink log {s.tlog}" if s.tlog else ""))


def _run(coro: Any) -> int:
    try:
        summary = asyncio.run(coro)
    except (MissionError, FlightError) as exc:
        print(f"swarm: {exc}", file=sys.stderr)
        return 2
    _print_summary(summary)
    return exit_status(summary)


def exit_status(s: Summary) -> int:
    """0: the mission completed; 130: the operator interrupted it; 1: aborted, or a failsafe
    ended it (the summary names which)."""
    if s.state == "done" and not s.failsafe:
        return 0
    if s.state == "done" and s.failsafe == "interrupted by the operator":
        return 130
    return 1


def run_fly(args: argparse.Namespace) -> int:
    if args.distributed:
        return _ground_station(args)
    try:
        mission = load_mission(args.mission, args.response, args.setpoints)
        urls = mission_urls(mission, args.connect)
        for u in args.forward or []:
            parse_address(u)
        if args.rtcm:
            _rtcm_source(args.rtcm)
    except (MissionError, LinkError) as exc:
        print(f"swarm: {exc}", file=sys.stderr)
        return 2
    from links.signing import SigningError, load_key

    try:
        key = load_key(args.signing_key)  # else $MAVLINK_SIGNING_KEY, else unsigned
    except SigningError as exc:
        print(f"swarm: {exc}", file=sys.stderr)
        return 2
    resume = None
    if args.phase is not None and not args.adopt:
        print("swarm: --phase: only with --adopt (a new flight starts at the first phase)", file=sys.stderr)
        return 2
    if args.adopt:
        try:  # before the new run's folder exists: the last log is the flight being adopted
            resume = resume_point(mission, args.phase, last_log(Path(args.log_dir), mission))
        except AdoptError as exc:
            print(f"swarm: --adopt: {exc}", file=sys.stderr)
            return 2
        print(f"swarm: adopting: {resume.describe(mission)}", file=sys.stderr)
    return _run(fly(mission, urls, link=args.link, log_dir=new_log_dir(Path(args.log_dir)),
                    dashboard=args.dashboard, wait_for_start=args.dashboard is not None and args.wait,
                    connect_timeout=args.connect_timeout, signing_key=key, console=_console(args),
                    resume=resume, forward=args.forward, rtcm=args.rtcm, report=args.report))


def new_log_dir(root: Path) -> Path:
    """A new folder per flight, ``root/YYYYmmdd-HHMMSS`` (``-2``, ``-3``, ... when one flight
    started in the same second): a flight never writes into another's logs."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for k in range(1, 1000):
        path = root / (stamp if k == 1 else f"{stamp}-{k}")
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            continue
    raise FlightError(f"--log-dir: no new folder for {stamp} under {root}")


def _console(args: argparse.Namespace) -> bool:
    """Operator commands from the terminal: by default when standard input is one."""
    return sys.stdin.isatty() if args.console is None else args.console


def run_demo(args: argparse.Namespace) -> int:
    try:
        mission = load_mission(args.mission or DEFAULT_DEMO, args.response, args.setpoints)
    except MissionError as exc:
        print(f"swarm: {exc}", file=sys.stderr)
        return 2
    dashboard = None if args.no_dashboard else args.dashboard
    if args.distributed:
        return _run_distributed(mission, args)
    for flag, given in (("--kill", args.kill), ("--exchange-faults", args.exchange_faults)):
        if given is not None:
            print(f"swarm: {flag}: only with --distributed", file=sys.stderr)
            return 2
    return _run(demo(mission, link=args.link, log_dir=Path(args.log_dir), base_port=args.base_port,
                     speed=args.speed, profile=args.profile, faults=args.faults, dashboard=dashboard,
                     console=_console(args), report=args.report))


def _ground_station(args: argparse.Namespace) -> int:
    """`swarm fly MISSION --distributed`: the ground station of vehicle agents (commander.agent.station)."""
    from commander.agent.exchange import loopback_endpoints
    from commander.agent.station import ground_station

    try:
        mission = load_mission(args.mission)
    except MissionError as exc:
        print(f"swarm: {exc}", file=sys.stderr)
        return 2
    from commander.agent.exchange import check_mission_name, zenoh_config

    try:
        check_mission_name(mission.name)
        if args.dashboard:
            _address(args.dashboard)
        if args.zenoh is not None:
            if not Path(args.zenoh).is_file():
                raise ValueError(f"{args.zenoh}: no such file")
            zenoh_config(path=args.zenoh)
    except FlightError as exc:
        print(f"swarm: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"swarm: {'' if str(exc).startswith('mission name') else '--zenoh: '}{exc}", file=sys.stderr)
        return 2
    peers = list(args.peer) if args.peer else loopback_endpoints(0, mission.ids, args.zenoh_port)[1]

    async def station() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, stop.set)
        return await ground_station(mission, peers, zenoh_file=args.zenoh, stop=stop,
                                    log_root=Path(args.log_dir), origin=mission.origin,
                                    dashboard=args.dashboard)

    return asyncio.run(station())


def _run_distributed(mission: Mission, args: argparse.Namespace) -> int:
    """`swarm demo --distributed`: commander.agent.demo; 0 when every agent completed its mission
    (the killed one aside) with no separation violation on the ground truth."""
    from commander.agent.demo import distributed_demo, print_result

    kill = None
    if args.kill is not None:
        try:
            who, _, after = args.kill.partition("@")
            kill = (int(who), float(after or 5.0))
        except ValueError:
            print(f"swarm: --kill {args.kill!r}: expected ID[@SECONDS]", file=sys.stderr)
            return 2
    try:
        res = asyncio.run(distributed_demo(mission, Path(args.log_dir), base_port=args.base_port, kill=kill,
                                           exchange_faults=args.exchange_faults, report=args.report))
    except ValueError as exc:  # (ExchangeFaultError is one)
        print(f"swarm: {exc}", file=sys.stderr)
        return 2
    print_result(res)
    codes = [c for v, c in res["exit_codes"].items() if kill is None or v != kill[0]]
    return 0 if all(c == 0 for c in codes) and not res.get("separation_violations") else 1


def _response_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--response", metavar="FILE", default=None,
                   help="the vehicles' identified response (swarm identify --yaml's file, e.g. "
                        "missions/responses/px4-sih-v1.16.yaml): the Net-MPC predicts it, the "
                        "estimator removes steady offsets; replaces the mission's own")
    p.add_argument("--setpoints", choices=("velocity", "attitude"), default=None,
                   help="output mode, replacing the mission's link.setpoints: velocity setpoints, or "
                        "attitude + thrust from the Net-MPC's acceleration (docs/flying.md)")


def add_parser(sub: Any) -> None:
    p = sub.add_parser("fly", help="fly a mission with real or SITL vehicles")
    p.add_argument("mission", help="mission YAML file")
    p.add_argument("--connect", action="append", metavar="URL",
                   help="connection string per vehicle (repeat), or one shared one; "
                        "default: the mission's, else udpin://0.0.0.0:14540+i")
    p.add_argument("--link", choices=("pymavlink", "mavsdk"), default=None,
                   help="vehicle link backend (default: the mission's link.backend, else pymavlink)")
    p.add_argument("--forward", action="append", metavar="URL",
                   help="relay every vehicle to a ground station and its commands back (repeat), "
                        "e.g. udpout://127.0.0.1:14550 for QGroundControl (docs/links.md)")
    p.add_argument("--rtcm", metavar="URL", default=None,
                   help="RTK corrections: an RTCM3 stream (serial:///dev/ttyACM1:115200 from a GNSS base, "
                        "tcp://HOST:PORT, ntrip://USER:PASS@HOST:PORT/MOUNT from a caster) sent to every "
                        "vehicle as GPS_RTCM_DATA; give its rate as the mission's link.rtcm_rate for the "
                        "link budget (docs/links.md)")
    p.add_argument("--dashboard", nargs="?", const="127.0.0.1:8080", metavar="HOST:PORT")
    p.add_argument("--wait", action="store_true", help="with --dashboard: wait for 'start' on the page")
    _response_option(p)
    p.add_argument("--connect-timeout", type=float, default=None, metavar="S",
                   help="seconds to wait for every vehicle (default: the mission's failsafe.connect_timeout)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key (32 bytes, 64 hex digits or a passphrase); "
                        "default: $MAVLINK_SIGNING_KEY, else unsigned")
    p.add_argument("--log-dir", default="logs")
    p.add_argument("--adopt", action="store_true",
                   help="take over a swarm already in the air (its commander died): no arming or "
                        "take-off; OFFBOARD again and the mission goes on from where the last "
                        "controller log under --log-dir stopped")
    p.add_argument("--phase", metavar="NAME", default=None,
                   help="with --adopt: go on from this phase of the mission (from its start)")
    p.add_argument("--distributed", action="store_true",
                   help="be the ground station of `swarm agent` processes (started with --wait-start): "
                        "start them all, show them, land them all on Ctrl-C (docs/distributed.md)")
    p.add_argument("--zenoh", metavar="CONFIG", default=None, help="with --distributed: a Zenoh JSON5 config")
    p.add_argument("--zenoh-port", type=int, default=7450, metavar="PORT",
                   help="with --distributed: the agents' base port on this machine")
    p.add_argument("--peer", action="append", metavar="ENDPOINT",
                   help="with --distributed: an agent's Zenoh endpoint (repeat)")
    _console_flags(p)
    report_flag(p)
    p.set_defaults(func=run_fly)

    d = sub.add_parser("demo", help="start the built-in stub and fly a mission against it")
    d.add_argument("mission", nargs="?", help="mission YAML (default: the paper's hexagon)")
    d.add_argument("--link", choices=("pymavlink", "mavsdk"), default=None)
    d.add_argument("--profile", choices=tuple(sorted(PROFILES)), default=None)
    d.add_argument("--speed", type=float, default=1.0)
    d.add_argument("--faults", default=None, help="stub fault YAML")
    _response_option(d)
    d.add_argument("--base-port", type=int, default=14540)
    d.add_argument("--dashboard", default="127.0.0.1:8080", metavar="HOST:PORT")
    d.add_argument("--no-dashboard", action="store_true")
    d.add_argument("--log-dir", default="out/demo")
    d.add_argument("--distributed", action="store_true",
                   help="one `swarm agent` process per vehicle, plans over Zenoh (docs/distributed.md)")
    d.add_argument("--exchange-faults", metavar="FILE", default=None,
                   help="with --distributed: faults on every agent's received plans (YAML: delay, jitter, "
                        "loss, cut, seed), replacing the mission's exchange_faults section")
    d.add_argument("--kill", metavar="ID[@S]", default=None,
                   help="with --distributed: SIGKILL vehicle ID's agent S s (default 5) after it formed")
    _console_flags(d)
    report_flag(d)
    d.set_defaults(func=run_demo)


def report_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--report", action=argparse.BooleanOptionalAction, default=True,
                   help="write the figures and metrics into LOG_DIR/report after landing (default); "
                        "--no-report skips the seconds of plotting (`swarm report` draws them later)")


def _console_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--console", action=argparse.BooleanOptionalAction, default=None,
                   help="operator commands typed on standard input (hold, land, rtl, land N, rejoin N); "
                        "default: when it is a terminal")
