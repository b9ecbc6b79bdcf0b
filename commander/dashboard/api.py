"""REST handlers, request validation, token/origin checks and the JSON error middleware.

Every failure leaves as a 4xx (or a bare 5xx) JSON body ``{"error": "..."}``: a bad HTTP request must
never crash the commander or leak a traceback to a browser (DESIGN.md section 7).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
from collections.abc import Awaitable, Callable
from pathlib import Path, PurePosixPath
from typing import Any, Protocol
from urllib.parse import urlsplit

from aiohttp import web

log = logging.getLogger(__name__)

#: Commands the dashboard forwards; "land" and "rejoin" need a vehicle id, the *_group ones a
#: group's name (a mission's groups: docs/missions.md, "Groups").
KNOWN_COMMANDS: tuple[str, ...] = ("start", "hold_all", "land_all", "rtl_all", "land", "rejoin",
                                   "land_group", "rtl_group", "hold_group", "rejoin_group")
VEHICLE_COMMANDS: frozenset[str] = frozenset({"land", "rejoin"})
GROUP_COMMANDS: frozenset[str] = frozenset({"land_group", "rtl_group", "hold_group", "rejoin_group"})
#: Host names that count as loopback: binding anything else (even 127.0.0.2) needs a token.
LOOPBACK_HOSTS: frozenset[str] = frozenset({"127.0.0.1", "localhost", "::1"})
#: Report files the page may fetch (no HTML: it would run with the dashboard's origin).
REPORT_SUFFIXES: dict[str, str] = {
    ".png": "image/png", ".svg": "image/svg+xml", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
    ".json": "application/json", ".md": "text/markdown", ".csv": "text/csv", ".txt": "text/plain",
}
MAX_REPORT_FILES = 500
MAX_BODY = 16 * 1024
BODY_TIMEOUT = 5.0  # s for a command's body to arrive (a trickled body must not hold a connection)


class MissionControl(Protocol):
    """What the mission runner hands the dashboard (see docs/dashboard.md for the status schema)."""

    def status(self) -> dict: ...

    async def command(self, name: str, vehicle: int | str | None = None) -> tuple[bool, str]: ...

    # optional: ``plan(dt) -> {"route": [[x, y, z], ...], "phases": [...]}`` (GET /api/plan)


class ApiError(Exception):
    """A request the dashboard refuses: becomes ``{"error": message}`` with `status`."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


# Application keys (typed, as aiohttp recommends over string keys).
CONTROL = web.AppKey("control", object)
SETTINGS = web.AppKey("settings", object)


class Settings:
    """Per-app security and timing settings, fixed at start."""

    def __init__(self, token: str | None, command_timeout: float = 30.0) -> None:
        self.token = token
        self.command_timeout = command_timeout


def json_ready(value: Any) -> Any:
    """Make `value` strict JSON: numpy scalars/arrays to lists, NaN/inf to null, tuples to lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return json_ready(tolist())
    if isinstance(value, Path):
        return str(value)
    return str(value)


def dumps(value: Any) -> str:
    return json.dumps(json_ready(value), separators=(",", ":"), allow_nan=False)


def json_response(data: Any, status: int = 200) -> web.Response:
    return web.Response(text=dumps(data), status=status, content_type="application/json")


def error_response(status: int, message: str) -> web.Response:
    return json_response({"error": message}, status=status)


@web.middleware
async def error_middleware(
    request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
) -> web.StreamResponse:
    """Turn every refusal or crash into a JSON error; log crashes server-side only."""
    try:
        return await handler(request)
    except ApiError as exc:
        return error_response(exc.status, exc.message)
    except web.HTTPException as exc:
        if exc.status < 400:
            raise
        text = exc.text or ""
        if not text or text.startswith(f"{exc.status}:"):  # aiohttp's default body: say what was asked
            text = f"{exc.reason}: {request.method} {request.path}"
        return error_response(exc.status, text)
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # noqa: BLE001 - the whole point: no 500 with a traceback
        log.exception("dashboard: internal error on %s %s", request.method, request.path)
        return error_response(500, f"internal error: {type(exc).__name__}")


def _host_of(netloc: str) -> str:
    """Host name of a `host[:port]` / `[v6]:port` string, lower case."""
    return (urlsplit("//" + netloc).hostname or "").lower()


@web.middleware
async def security_middleware(
    request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
) -> web.StreamResponse:
    """Token, same-origin and anti-DNS-rebinding checks for /api; hardening headers on every reply."""
    settings: Settings = request.app[SETTINGS]  # type: ignore[assignment]
    if request.path.startswith("/api/"):
        origin = request.headers.get("Origin")
        if origin and origin != "null" and urlsplit(origin).netloc.lower() != request.host.lower():
            raise ApiError(403, f"cross-origin request from {origin} refused")
        if settings.token is None:
            # Without a token the API trusts loopback only; a foreign Host header means DNS rebinding.
            if _host_of(request.host) not in LOOPBACK_HOSTS:
                raise ApiError(403, f"Host {request.host!r} refused: the dashboard serves loopback only")
        else:
            check_token(request, settings.token)
    response = await handler(request)
    if not isinstance(response, web.WebSocketResponse):
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        response.headers.setdefault(
            "Content-Security-Policy",
            "default-src 'self'; img-src 'self' data:; connect-src 'self' ws: wss:; frame-ancestors 'none'",
        )
        if request.path.startswith("/api/"):
            response.headers.setdefault("Cache-Control", "no-store")
    return response


def check_token(request: web.Request, token: str) -> None:
    """Accept ``Authorization: Bearer <token>`` or ``?token=<token>``; 401 if absent, 403 if wrong."""
    given: str | None = None
    auth = request.headers.get("Authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() != "bearer" or not value.strip():
            raise ApiError(401, "Authorization header must be 'Bearer <token>'")
        given = value.strip()
    elif "token" in request.query:
        given = request.query["token"]
    if not given:
        raise ApiError(401, "token required: send 'Authorization: Bearer <token>' or ?token=<token>")
    if not hmac.compare_digest(given.encode(), token.encode()):
        raise ApiError(403, "wrong token")


def _control(request: web.Request) -> MissionControl:
    return request.app[CONTROL]  # type: ignore[return-value]


def safe_status(control: MissionControl) -> dict:
    try:
        status = control.status()
    except Exception as exc:  # noqa: BLE001 - runner trouble must not become a 500 trace
        log.exception("dashboard: status() failed")
        raise ApiError(503, f"status unavailable: {type(exc).__name__}: {exc}") from exc
    if not isinstance(status, dict):
        raise ApiError(503, "status unavailable: status() did not return an object")
    return status


async def get_state(request: web.Request) -> web.Response:
    return json_response(safe_status(_control(request)))


PLAN_DT = (0.05, 60.0)  # s: the route's sample periods ?dt= may ask for


def parse_dt(query: Any) -> float:
    """``?dt=`` of GET /api/plan (default 0.5 s); raise ApiError naming the problem."""
    extra = sorted(set(query) - {"dt", "token"})
    if extra:
        raise ApiError(400, f"unknown query parameter(s): {', '.join(extra)}; known: dt")
    raw = query.get("dt", "0.5")
    try:
        dt = float(raw)
    except ValueError:
        raise ApiError(400, f"dt must be a number of seconds, got {raw!r}") from None
    lo, hi = PLAN_DT
    if not (math.isfinite(dt) and lo <= dt <= hi):
        raise ApiError(400, f"dt must be within {lo:g}..{hi:g} s, got {raw}")
    return dt


async def get_plan(request: web.Request) -> web.Response:
    """The mission's planned route and phases, for the page to draw once at load."""
    dt = parse_dt(request.query)
    plan = getattr(_control(request), "plan", None)
    if not callable(plan):
        raise ApiError(404, "no plan: this mission control does not offer one")
    try:
        data = await asyncio.to_thread(plan, dt)  # (a long mission's sampling must not stall the loop)
    except Exception as exc:  # noqa: BLE001 - runner trouble must not become a 500 trace
        log.exception("dashboard: plan() failed")
        raise ApiError(503, f"plan unavailable: {type(exc).__name__}: {exc}") from exc
    return json_response(data)


def parse_command(body: bytes) -> tuple[str, int | str | None]:
    """Validate a command body; raise ApiError naming the problem."""
    try:
        data = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ApiError(400, f"malformed JSON: {exc}") from exc
    except RecursionError:
        raise ApiError(400, "malformed JSON: nested too deep") from None
    if not isinstance(data, dict):
        raise ApiError(400, "body must be a JSON object like {\"command\": \"hold_all\"}")
    extra = sorted(set(data) - {"command", "vehicle", "group"})
    if extra:
        raise ApiError(400, f"unknown field(s): {', '.join(extra)}")
    name = data.get("command")
    if name is None:
        raise ApiError(400, "missing field 'command'")
    if not isinstance(name, str):
        raise ApiError(400, f"'command' must be a string, got {type(name).__name__}")
    vehicle = data.get("vehicle")
    if vehicle is not None and (isinstance(vehicle, bool) or not isinstance(vehicle, int)):
        raise ApiError(400, f"'vehicle' must be an integer system id, got {json.dumps(vehicle)}")
    if name not in KNOWN_COMMANDS:
        raise ApiError(404, f"unknown command {name!r}; known: {', '.join(KNOWN_COMMANDS)}")
    if name in VEHICLE_COMMANDS and vehicle is None:
        raise ApiError(400, f"command {name!r} needs a 'vehicle' id")
    if name in GROUP_COMMANDS and vehicle is not None:
        raise ApiError(400, f"command {name!r} needs a 'group' name, not a 'vehicle'")
    if name not in VEHICLE_COMMANDS and vehicle is not None:
        raise ApiError(400, f"command {name!r} applies to all vehicles; drop 'vehicle'")
    group = data.get("group")
    if name in GROUP_COMMANDS:
        if not isinstance(group, str) or not group:
            raise ApiError(400, f"command {name!r} needs a 'group' name (a string)")
        return name, group
    if group is not None:
        raise ApiError(400, f"command {name!r} is not for a group; drop 'group'")
    return name, vehicle


async def post_command(request: web.Request) -> web.Response:
    """Forward one command to the runner: the same path the CLI uses."""
    if request.content_type != "application/json":
        raise ApiError(415, "Content-Type must be application/json")
    try:
        body = await asyncio.wait_for(request.read(), BODY_TIMEOUT)
    except asyncio.TimeoutError:
        raise ApiError(408, f"the request body did not arrive within {BODY_TIMEOUT:g} s") from None
    name, vehicle = parse_command(body)
    settings: Settings = request.app[SETTINGS]  # type: ignore[assignment]
    try:
        result = await asyncio.wait_for(_control(request).command(name, vehicle), settings.command_timeout)
    except KeyError as exc:
        raise ApiError(404, f"unknown command {name!r}") from exc
    except LookupError as exc:
        what = str(exc) if isinstance(vehicle, str) else f"unknown vehicle id {vehicle}"
        raise ApiError(404, what) from exc
    except (ValueError, TypeError) as exc:
        raise ApiError(400, f"command {name!r} refused: {exc}") from exc
    except asyncio.TimeoutError as exc:
        raise ApiError(504, f"command {name!r} timed out after {settings.command_timeout:g} s") from exc
    try:
        accepted, message = result
    except (TypeError, ValueError) as exc:
        raise ApiError(500, "runner returned a malformed command result") from exc
    log.info("dashboard command %s vehicle=%s -> %s: %s", name, vehicle, accepted, message)
    who = {"group": vehicle} if name in GROUP_COMMANDS else {"vehicle": vehicle}
    return json_response({"command": name, **who, "accepted": bool(accepted), "message": str(message)})


def resolve_inside(root: Path, rel: str) -> Path | None:
    """``root / rel`` with every link resolved, if it stays inside ``root``; None otherwise, or
    when the name cannot be a path at all (a NUL byte in it raised ValueError: a 500)."""
    try:
        path = (root / rel).resolve()
    except (ValueError, OSError):
        return None
    return path if path.is_relative_to(root) else None


def _report_dir(control: MissionControl) -> Path | None:
    folder = safe_status(control).get("report")
    if not folder or not isinstance(folder, (str, Path)):
        return None
    path = Path(folder)
    return path if path.is_dir() else None


async def get_report(request: web.Request) -> web.Response:
    """List the report folder: figures and metrics the page can show after a mission."""
    folder = _report_dir(_control(request))
    if folder is None:
        return json_response({"available": False, "path": None, "files": [], "metrics": None,
                              "metrics_md": None})
    root = folder.resolve()
    files = []
    for path in sorted(root.rglob("*")):
        if len(files) >= MAX_REPORT_FILES:
            break
        if path.suffix.lower() not in REPORT_SUFFIXES or not path.is_file():
            continue
        resolved = path.resolve()
        if not resolved.is_relative_to(root):  # a symlink leading out of the folder
            continue
        rel = path.relative_to(root).as_posix()
        files.append({"name": rel, "size": path.stat().st_size, "kind": path.suffix.lower()[1:],
                      "url": f"/api/report/file/{rel}"})
    metrics = None
    metrics_md = None
    mj, mm = root / "metrics.json", root / "metrics.md"
    if mj.is_file() and mj.stat().st_size < 2_000_000:
        try:
            metrics = json.loads(mj.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            metrics = {"error": f"metrics.json unreadable: {exc}"}
    if mm.is_file() and mm.stat().st_size < 2_000_000:
        metrics_md = mm.read_text(encoding="utf-8", errors="replace")
    return json_response({"available": True, "path": str(folder), "files": files, "metrics": metrics,
                          "metrics_md": metrics_md})


async def get_report_file(request: web.Request) -> web.StreamResponse:
    """Serve one report file; anything outside the folder or of another type is a 404."""
    folder = _report_dir(_control(request))
    rel = request.match_info.get("name", "")
    if folder is None:
        raise ApiError(404, "no report yet")
    parts = PurePosixPath(rel).parts
    if not rel or rel.startswith("/") or "\\" in rel or any(p in ("..", ".", "") for p in parts):
        raise ApiError(404, "no such report file")
    root = folder.resolve()
    path = resolve_inside(root, rel)
    if path is None or not path.is_file() or path.suffix.lower() not in REPORT_SUFFIXES:
        raise ApiError(404, "no such report file")
    suffix = path.suffix.lower()
    return web.FileResponse(path, headers={"Content-Type": REPORT_SUFFIXES[suffix],
                                           "Cache-Control": "no-store"})
