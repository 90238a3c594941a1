"""``bilivla console``: the operator's web console, a small FastAPI service beside the edge agent.

It opens its own Zenoh client session, watches one cart (``apps.cart_watch``) and pushes to
every browser over one WebSocket (``/ws``):

* text frames: ``{"type": "status", …}`` snapshots (coalesced, at most ``status_hz`` a second plus
  one per change; also the browser's heartbeat) and ``{"type": "ack", …}`` for its commands;
* binary frames: camera JPEGs as ``[u32 big-endian header length][header JSON][JPEG]``, header
  ``{"frame": F, "seq": N}``: the edge's live preview (``seq`` null; at the edge's ``preview_fps`` in
  every mode, idle and paused included) and the frame each model step was decided on (``seq`` the
  step's). Each browser gets the newest of both kinds, never a backlog. Binary, not base64: a third
  fewer bytes and no string decode in the page.

Browser → service: ``{"type": "command", "id": n, "control": "estop"}`` or ``… "stage": "lumen"``;
the service sends them with ``CartLink`` as operator "console". ``POST /api/control/{command}`` and
``POST /api/stage/{stage}`` do the same over plain HTTP (the page's estop falls back to it while its
WebSocket reconnects). Commands need a same-origin browser (Origin header) and, over HTTP, the
``X-Bilivla-Console`` header, so another web page cannot command the cart through the operator's browser.

The overlays of the paper's Fig. 5 are drawn in the page on a canvas above the untouched JPEG
(``console_static/overlay.js``, the twin of ``apps/overlay.py``): the service stays free of
OpenCV and image work, the overlay of step N is drawn only on the frame step N was decided on, when
ExecutedDecision N arrives (after the frame), the paper's focus region is drawn on the live view, and
the supervisor's override is a DOM banner that cannot be mistaken for model output.

Who you are: on loopback the console works as on one machine. Bound beyond loopback it refuses to start
without TLS (``tls_cert`` / ``tls_key``, e.g. ``operator-console.pem`` of ``bilivla certs init``) and an
operator login token (``apps.console_auth``): the page then shows a login form first, and status,
commands and the WebSocket need the session cookie it gets (refusals: 401 / close 1008, counted in
``bilivla_console_auth_failures_total`` on ``/metrics`` and logged). A token also turns the login on
loopback. Once logged in, the E-STOP is one press away as before.

Safety: the service never sends anything on its own (no command on connect, disconnect, reconnect
or exit; nothing queued is replayed), so losing the browser or this service moves nothing. Estop is
accepted in every state, including while the page believes the edge is lost.

Raises at start: ``ConsoleStartError`` (no router, a bad cart config, the port taken, beyond loopback
without TLS or a login, unusable TLS files).
"""

# No `from __future__ import annotations` here: FastAPI reads the route handlers' annotations at
# run time, and they name classes imported inside ``Console.app`` (FastAPI is imported lazily so that
# `bilivla --help` and the edge's install need no web stack).
import asyncio
import contextlib
import json
import logging
import signal
import socket
import struct
import threading
from collections import deque
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any
from urllib.parse import urlparse

import typer

from apps.console_auth import COOKIE, ConsoleAuth
from edge_agent.config import EdgeConfig, KinematicsConfig
from services.config import ConfigError, load
from services.domain import ControlCommand, Stage
from services.http_bind import HttpBindError, require_safe_bind, tls_options
from services.wire import PreviewTag

if TYPE_CHECKING:
    import zenoh
    from fastapi import FastAPI, WebSocket
    from prometheus_client import CollectorRegistry, Counter


log = logging.getLogger("bilivla.console")

STATIC = Path(__file__).with_name("console_static")
COMMAND_HEADER = "x-bilivla-console"
# Why a console command was refused (bilivla_console_commands_refused_total's reasons).
REFUSALS = ("cross_origin", "no_console_header", "not_a_form", "unknown_command")


class ConsoleStartError(RuntimeError):
    """The console could not start; the message says what to check."""


@dataclass
class ConsoleSettings:
    # The cart this console watches and commands.
    cart_id: str = "cart-1"
    # Where the page is served. Loopback by default; beyond loopback the console refuses to start without
    # TLS (tls_cert, tls_key) and an operator login (login_token).
    host: str = "127.0.0.1"
    port: int = 8090
    # Host names the page may be reached by besides loopback and ``host`` (the cart's name on the OR
    # network); any other Host header is refused, so a web page cannot reach the console by DNS rebinding.
    allowed_hosts: list[str] = field(default_factory=list)
    # Zenoh router(s) to connect to as a client.
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    # No EdgeState for this long (or the liveliness token gone): the page shows EDGE LOST.
    state_timeout_s: float = 1.0
    # Status snapshots per second to each browser (also the page's own link heartbeat).
    status_hz: float = 10.0
    # Joint limits and decision deadline shown against the live values (from the cart's config file).
    limits: KinematicsConfig = field(default_factory=KinematicsConfig)
    decision_deadline_s: float | None = None
    # Where the limits came from, shown in the page ("defaults" or the cart config's path).
    limits_source: str = "defaults"
    # HTTPS: a PEM certificate and its key (e.g. operator-console.pem of `bilivla certs init`).
    tls_cert: str = ""
    tls_key: str = ""
    # The operator's login token (empty: no login, loopback only). Read from a file or BILIVLA_CONSOLE_TOKEN.
    login_token: str = field(default="", repr=False)
    # How long a login lasts, hours (a day's list; sessions survive a restart of the console service).
    session_hours: float = 14.0


def parse_command(message: dict[str, Any]) -> ControlCommand | Stage:
    """The control or stage a browser message asks for. Raises ``ValueError`` with the reason."""
    if "control" in message:
        try:
            return ControlCommand(str(message["control"]).strip().lower())
        except ValueError:
            raise ValueError(f"unknown control {message['control']!r}: enable, pause, resume, estop or reset") from None
    if "stage" in message:
        return Stage.parse(str(message["stage"]))
    raise ValueError("a command names either 'control' or 'stage'")


def refused_commands(registry: "CollectorRegistry") -> "Counter":
    """``bilivla_console_commands_refused_total`` on ``registry``, every reason's series at 0."""
    from prometheus_client import Counter

    counter = Counter(
        "bilivla_console_commands_refused_total",
        "Console commands refused before reaching the cart, by reason: " + ", ".join(REFUSALS) + ".",
        ["reason"],
        registry=registry,
    )
    for reason in REFUSALS:
        counter.labels(reason=reason)
    return counter


def same_origin(headers: Any) -> bool:
    """True when a request carries no Origin (not a browser) or the page's own origin."""
    origin = headers.get("origin")
    return origin is None or urlparse(origin).netloc == headers.get("host")


def frame_message(tag: PreviewTag, jpeg: bytes) -> bytes:
    header = json.dumps({"frame": tag.frame_id, "seq": tag.seq}).encode()
    return struct.pack(">I", len(header)) + header + jpeg


class _Viewer:
    """One browser: what it still has to be sent (newest status and frame only, acks in order)."""

    def __init__(self) -> None:
        self.wake = asyncio.Event()
        self.status_due = True
        self.frame_due = True
        self.sent: dict[str, tuple[int, float]] = {}  # kind → (frame id, receipt time) sent last
        self.acks: deque[dict[str, Any]] = deque(maxlen=64)


class Console:
    """The service: a CartWatch and a CartLink on one Zenoh session, and the FastAPI app on top."""

    def __init__(
        self, settings: ConsoleSettings, session: "zenoh.Session", registry: "CollectorRegistry | None" = None
    ) -> None:
        from prometheus_client import CollectorRegistry

        from apps.cart_watch import CartWatch
        from services.operator import CartLink

        self.settings = settings
        self.session = session
        self.registry = registry if registry is not None else CollectorRegistry()
        self.auth = ConsoleAuth(
            settings.login_token,
            self.registry,
            session_s=settings.session_hours * 3600,
            secure=bool(settings.tls_cert),
        )
        self.refused = refused_commands(self.registry)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._viewers: set[_Viewer] = set()
        # Zenoh puts with congestion control BLOCK must never stall the event loop; one thread per
        # topic keeps each topic's commands in order and a stuck stage put from delaying an estop.
        self._control_thread = ThreadPoolExecutor(1, thread_name_prefix="console-control")
        self._stage_thread = ThreadPoolExecutor(1, thread_name_prefix="console-stage")
        self.link: CartLink = CartLink(session, settings.cart_id, operator_id="console")
        self.watch: CartWatch = CartWatch(
            session,
            settings.cart_id,
            settings.limits,
            state_timeout_s=settings.state_timeout_s,
            decision_deadline_s=settings.decision_deadline_s,
            on_change=self._on_change,
        )

    # ------------------------------------------------------------------ Zenoh thread → event loop
    def _on_change(self, kind: str) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop is shutting down
            loop.call_soon_threadsafe(self._mark, kind)

    def _mark(self, kind: str) -> None:
        for viewer in self._viewers:
            if kind == "frame":
                viewer.frame_due = True
            else:
                viewer.status_due = True
            viewer.wake.set()

    async def _tick(self) -> None:
        period = 1.0 / self.settings.status_hz
        while True:
            await asyncio.sleep(period)
            self._mark("tick")

    def snapshot(self) -> dict[str, Any]:
        snap = self.watch.snapshot()
        snap["limits"]["source"] = self.settings.limits_source
        return snap

    # ------------------------------------------------------------------ commands
    def refuse_command(self, reason: str, what: str, client: str, origin: str | None, detail: str) -> None:
        """Count (``bilivla_console_commands_refused_total``) and log a refused command; nothing is sent."""
        self.refused.labels(reason=reason).inc()
        log.warning("console refused %s from %s (origin %s): %s", what, client, origin, detail)

    async def command(self, target: ControlCommand | Stage, origin: str) -> None:
        """Send one command to the cart (in its topic's thread). Raises what CartLink raises."""
        assert self._loop is not None
        if isinstance(target, ControlCommand):
            log.info("control %s from the console (%s)", target.value, origin)
            reason = f"console {origin}"
            await self._loop.run_in_executor(self._control_thread, self.link.send_control, target, reason)
        else:
            log.info("stage %s from the console (%s)", target.value, origin)
            await self._loop.run_in_executor(self._stage_thread, self.link.send_stage, target, "")

    # ------------------------------------------------------------------ the web app
    def app(self) -> "FastAPI":
        from fastapi import FastAPI, HTTPException, Request, WebSocket
        from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, RedirectResponse
        from fastapi.staticfiles import StaticFiles
        from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
        from starlette.middleware.trustedhost import TrustedHostMiddleware

        @contextlib.asynccontextmanager
        async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
            self._loop = asyncio.get_running_loop()
            tick = asyncio.create_task(self._tick())
            try:
                yield
            finally:
                tick.cancel()
                self._loop = None

        app = FastAPI(title="BiliVLA console", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
        hosts = {"127.0.0.1", "localhost", self.settings.host, *self.settings.allowed_hosts}
        app.add_middleware(TrustedHostMiddleware, allowed_hosts=sorted(hosts))

        auth = self.auth

        def client_of(request: Request | WebSocket) -> str:
            return request.client.host if request.client else "?"

        def require_session(request: Request, what: str) -> None:
            reason = auth.check(request.cookies.get(COOKIE))
            if reason:
                auth.refuse(reason, what, client_of(request))
                raise HTTPException(401, "log in first: open the console page and enter the operator token")

        @app.get("/", include_in_schema=False)
        async def index(request: Request) -> FileResponse:
            page = "login.html" if auth.check(request.cookies.get(COOKIE)) else "index.html"
            return FileResponse(STATIC / page, headers={"Cache-Control": "no-store"})

        @app.post("/api/login")
        async def login(request: Request) -> JSONResponse:
            if not same_origin(request.headers) or COMMAND_HEADER not in request.headers:
                raise HTTPException(403, f"logging in needs the page's origin and the {COMMAND_HEADER} header")
            try:
                body = await request.json()
                given = body.get("token") if isinstance(body, dict) else None
            except ValueError:
                given = None
            reason = auth.login(given if isinstance(given, str) else None)
            if reason:
                auth.refuse(reason, "a login", client_of(request))
                return JSONResponse({"ok": False, "error": reason.replace("_", " ")}, status_code=401)
            log.info("operator logged in from %s", client_of(request))
            reply = JSONResponse({"ok": True, "session_hours": self.settings.session_hours})
            reply.set_cookie(value=auth.issue(), **auth.cookie_options())  # type: ignore[arg-type]
            return reply

        @app.post("/api/logout")
        async def logout() -> JSONResponse:
            reply = JSONResponse({"ok": True})
            reply.delete_cookie(COOKIE, path="/")
            return reply

        @app.get("/metrics", include_in_schema=False)
        async def metrics() -> PlainTextResponse:
            return PlainTextResponse(generate_latest(self.registry).decode(), media_type=CONTENT_TYPE_LATEST)

        @app.get("/api/status")
        async def status(request: Request) -> JSONResponse:
            require_session(request, "GET /api/status")
            return JSONResponse(self.snapshot())

        def refuse(request: Request, reason: str, what: str, status: int, detail: str) -> HTTPException:
            self.refuse_command(reason, what, client_of(request), request.headers.get("origin"), detail)
            return HTTPException(status, detail)

        async def http_command(request: Request, target: ControlCommand | Stage) -> JSONResponse:
            what = f"the command {target.value}"
            if not same_origin(request.headers):
                raise refuse(request, "cross_origin", what, 403, "commands need the page's own origin")
            if COMMAND_HEADER not in request.headers:
                raise refuse(request, "no_console_header", what, 403, f"commands need the {COMMAND_HEADER} header")
            require_session(request, what)
            client = client_of(request)
            await self.command(target, f"http {client}")
            return JSONResponse({"ok": True, "sent": target.value})

        @app.post("/api/control/{name}")
        async def control(name: str, request: Request) -> JSONResponse:
            try:
                target = parse_command({"control": name})
            except ValueError as exc:
                raise refuse(request, "unknown_command", f"the control {name!r}", 400, str(exc)) from exc
            return await http_command(request, target)

        @app.post("/api/stage/{name}")
        async def stage(name: str, request: Request) -> JSONResponse:
            try:
                target = parse_command({"stage": name})
            except ValueError as exc:
                raise refuse(request, "unknown_command", f"the stage {name!r}", 400, str(exc)) from exc
            return await http_command(request, target)

        @app.post("/api/estop", include_in_schema=False)
        async def estop_form(request: Request) -> RedirectResponse:
            # The page's E-STOP is a form that posts here: it stops the cart before the page's script has
            # run, or where it failed (the script takes the press over once it runs). A browser sends its
            # Origin with every form post and cannot add our header to one, so here the origin must be
            # present and the page's own, the body a form, and the session valid as for every command.
            what = "the form estop"
            if request.headers.get("origin") is None or not same_origin(request.headers):
                raise refuse(request, "cross_origin", what, 403, "the E-STOP form needs the page's own origin")
            kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
            if kind != "application/x-www-form-urlencoded":
                raise refuse(request, "not_a_form", what, 415, "the E-STOP form posts a form, nothing else")
            require_session(request, what)
            await self.command(ControlCommand.ESTOP, f"form {client_of(request)}")
            return RedirectResponse("/?estop=sent", status_code=303)  # the page again, showing the edge's mode

        @app.websocket("/ws")
        async def ws(websocket: WebSocket) -> None:
            if not same_origin(websocket.headers):
                origin = websocket.headers.get("origin")
                detail = "the live view needs the page's own origin"
                self.refuse_command("cross_origin", "the live view (WebSocket)", client_of(websocket), origin, detail)
                await websocket.close(code=1008, reason="cross-origin console connection refused")
                return
            reason = auth.check(websocket.cookies.get(COOKIE))
            if reason:
                auth.refuse(reason, "the live view (WebSocket)", client_of(websocket))
                await websocket.close(code=1008, reason="log in first")
                return
            await websocket.accept()
            await self._serve_viewer(websocket)

        app.mount("/static", StaticFiles(directory=STATIC), name="static")
        return app

    async def _serve_viewer(self, websocket: "WebSocket") -> None:
        from starlette.websockets import WebSocketDisconnect

        viewer = _Viewer()
        self._viewers.add(viewer)
        client = f"ws {websocket.client.host if websocket.client else '?'}"
        log.info("browser connected (%s), %d viewing", client, len(self._viewers))
        sender = asyncio.create_task(self._send_loop(websocket, viewer))
        try:
            while True:
                text = await websocket.receive_text()
                ack: dict[str, Any] = {"type": "ack", "id": None, "ok": False, "error": ""}
                try:
                    message = json.loads(text)
                    ack["id"] = message.get("id")
                    target = parse_command(message)
                    ack["sent"] = target.value
                    await self.command(target, client)
                    ack["ok"] = True
                except (ValueError, AttributeError) as exc:
                    ack["error"] = str(exc)
                    origin = websocket.headers.get("origin")
                    self.refuse_command("unknown_command", "a command (WebSocket)", client, origin, str(exc))
                except Exception as exc:  # the Zenoh put failed: the operator must know
                    log.exception("command from %s failed", client)
                    ack["error"] = f"not sent: {exc}"
                viewer.acks.append(ack)
                viewer.wake.set()
        except WebSocketDisconnect:
            pass
        finally:
            # Nothing is sent to the cart when a browser goes: losing the console moves nothing.
            self._viewers.discard(viewer)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
            log.info("browser disconnected (%s), %d viewing", client, len(self._viewers))

    async def _send_loop(self, websocket: "WebSocket", viewer: _Viewer) -> None:
        try:
            await self._send_updates(websocket, viewer)
        except asyncio.CancelledError:
            raise
        except Exception:  # a browser that is sent nothing must not look connected: log, close, it reconnects
            log.exception("console: sending to a browser failed; closing its connection")
            with contextlib.suppress(Exception):
                await websocket.close(code=1011, reason="console error")

    async def _send_updates(self, websocket: "WebSocket", viewer: _Viewer) -> None:
        while True:
            await viewer.wake.wait()
            viewer.wake.clear()
            while viewer.acks:
                await websocket.send_text(json.dumps(viewer.acks.popleft()))
            if viewer.status_due:
                viewer.status_due = False
                await websocket.send_text(json.dumps(self.snapshot()))
            if viewer.frame_due:
                viewer.frame_due = False
                # The step's frame first (its overlay needs it), then the live view's newest.
                for kind, frame in (("step", self.watch.latest_step_frame()), ("live", self.watch.latest_frame())):
                    if frame is None or any(sent == (frame[0].frame_id, frame[2]) for sent in viewer.sent.values()):
                        continue
                    viewer.sent[kind] = (frame[0].frame_id, frame[2])
                    await websocket.send_bytes(frame_message(frame[0], frame[1]))

    def close(self) -> None:
        self.watch.close()
        self.link.close()
        self._control_thread.shutdown(wait=True)
        self._stage_thread.shutdown(wait=True)


def _bind(host: str, port: int) -> socket.socket:
    """The listening socket, bound here so that a taken port is a clear error, not uvicorn's exit."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ConsoleStartError(
            f"cannot serve the console on {host}:{port}: {exc.strerror} (is the port taken?)"
        ) from exc
    return sock


def _stop_on_signals(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set ``stop`` (uvicorn re-raises the signal after its graceful shutdown: this
    handler makes that a no-op, so the Zenoh session is always closed)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda _signum, _frame: stop.set())


def run_console(
    settings: ConsoleSettings, stop: threading.Event | None = None, registry: "CollectorRegistry | None" = None
) -> None:
    """Serve until SIGINT/SIGTERM (or ``stop`` is set); metrics on ``registry`` (a new one by default).
    Raises ``ConsoleStartError``."""
    import uvicorn

    from apps.env import operator_zenoh
    from services.zenoh_session import ZenohConnectError, open_session

    stop = stop if stop is not None else threading.Event()
    try:
        tls = tls_options(settings.tls_cert, settings.tls_key, "the console")
        require_safe_bind(
            "the console",
            settings.host,
            tls=bool(tls),
            token=bool(settings.login_token),
            tls_hint="--tls-cert and --tls-key (e.g. operator-console.pem of `bilivla certs init`)",
            token_hint="an operator login token (--login-token-file FILE or BILIVLA_CONSOLE_TOKEN)",
        )
    except HttpBindError as exc:
        raise ConsoleStartError(str(exc)) from exc
    _stop_on_signals(stop)
    sock = _bind(settings.host, settings.port)
    try:
        session = open_session(operator_zenoh(list(settings.connect)))
    except (ZenohConnectError, ValueError) as exc:  # ValueError: ConfigError of the TLS environment
        sock.close()
        raise ConsoleStartError(str(exc)) from exc
    console = Console(settings, session, registry)
    try:
        config = uvicorn.Config(
            console.app(),
            log_level="warning",
            access_log=False,
            # JPEG does not compress; deflating it only costs both ends CPU.
            ws_per_message_deflate=False,
            timeout_graceful_shutdown=2,
            **tls,
        )
        server = uvicorn.Server(config)

        def watch_stop() -> None:
            stop.wait()
            server.should_exit = True

        threading.Thread(target=watch_stop, name="console-stop", daemon=True).start()
        log.info(
            "console for cart %s on %s://%s:%d (%s; Zenoh %s)",
            settings.cart_id,
            "https" if tls else "http",
            settings.host,
            settings.port,
            "operator login" if settings.login_token else "no login: loopback only",
            ", ".join(settings.connect),
        )
        server.run(sockets=[sock])
    finally:
        sock.close()
        console.close()
        session.close()


def settings_from(
    cart_id: str | None,
    host: str,
    port: int,
    connect: list[str] | None,
    cart_config: Path | None,
    state_timeout_s: float,
    allowed_hosts: list[str] | None = None,
    *,
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
    login_token: str = "",
) -> ConsoleSettings:
    """Settings from the command line; limits and deadline from the cart's own config file if given.
    Raises ``ConfigError``."""
    if state_timeout_s <= 0:
        raise ConfigError(f"--state-timeout must be positive, not {state_timeout_s}")
    if login_token and len(login_token) < 16:
        raise ConfigError("the console's login token must have at least 16 characters (openssl rand -hex 16)")
    edge = load(cart_config, EdgeConfig) if cart_config is not None else None
    return ConsoleSettings(
        cart_id=cart_id or (edge.cart_id if edge else "cart-1"),
        host=host,
        port=port,
        allowed_hosts=list(allowed_hosts or []),
        connect=list(connect or ["tcp/127.0.0.1:7447"]),
        state_timeout_s=state_timeout_s,
        limits=edge.kinematics if edge else KinematicsConfig(),
        decision_deadline_s=edge.decision_deadline_s if edge else None,
        limits_source=str(cart_config) if cart_config else "defaults (pass --cart-config for this cart's)",
        tls_cert=str(tls_cert or ""),
        tls_key=str(tls_key or ""),
        login_token=login_token,
    )


def read_login_token(path: Path | None, environment: str) -> str:
    """The token from ``path`` (its first line) or else from ``environment``. Raises ``ConfigError``."""
    if path is None:
        return environment.strip()
    try:
        lines = path.read_text(encoding="utf-8").strip().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read the login token from {path}: {exc}") from exc
    return lines[0].strip() if lines else ""


def console(
    cart_id: Annotated[
        str | None,
        typer.Option("--cart-id", help="The cart to watch and command (default: the cart config's, or cart-1)."),
    ] = None,
    port: Annotated[int, typer.Option("--port", help="HTTP port of the console page.")] = 8090,
    host: Annotated[
        str,
        typer.Option(
            "--host", help="Address to serve on; beyond loopback it needs --tls-cert/--tls-key and a login token."
        ),
    ] = ("127.0.0.1"),
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447.")
    ] = None,
    cart_config: Annotated[
        Path | None, typer.Option("--cart-config", help="The cart's TOML (joint limits, deadline, cart id).")
    ] = None,
    state_timeout: Annotated[
        float, typer.Option("--state-timeout", help="Seconds without EdgeState before the page shows EDGE LOST.")
    ] = 1.0,
    allowed_host: Annotated[
        list[str] | None,
        typer.Option("--allowed-host", help="Another host name the page is opened by (e.g. the cart's name)."),
    ] = None,
    tls_cert: Annotated[Path | None, typer.Option("--tls-cert", help="PEM certificate: serve HTTPS.")] = None,
    tls_key: Annotated[Path | None, typer.Option("--tls-key", help="Its PEM key.")] = None,
    login_token_file: Annotated[
        Path | None,
        typer.Option(
            "--login-token-file", help="File with the operator's login token (default: env BILIVLA_CONSOLE_TOKEN)."
        ),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """Serve the operator's web console for one cart: live view with overlays, stage and control, estop."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
    )
    logging.getLogger("zenoh").setLevel(logging.WARNING)
    try:
        from apps.env import console_token

        token = read_login_token(login_token_file, console_token())
        settings = settings_from(
            cart_id,
            host,
            port,
            connect,
            cart_config,
            state_timeout,
            allowed_host,
            tls_cert=tls_cert,
            tls_key=tls_key,
            login_token=token,
        )
        run_console(settings)
    except (ConfigError, ConsoleStartError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


def _main() -> None:
    # `python -m apps.console` works before (and besides) the `bilivla console` registration.
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(console)
    app()


if __name__ == "__main__":
    _main()
