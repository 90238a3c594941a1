"""The console asks who you are: TLS and an operator login beyond loopback, refused starts otherwise.

The service runs in this process on a real uvicorn with the certificate of ``bilivla certs init``,
over a real Zenoh router with a fake edge on the wire (``tests/test_console.py``'s ``FakeEdge``), and
is called the way a stranger on the OR network would: no session, a forged one, an expired one, a
wrong token. Each refusal is checked to have sent nothing to the cart, and to be counted and logged.
The login itself runs in Debian's headless Chromium (``tests/console/console_login.mjs``).
"""

from __future__ import annotations

import json
import logging
import socket
import ssl
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from apps.certs import Identity, init_certs
from apps.console import ConsoleSettings, ConsoleStartError, run_console, settings_from
from apps.console_auth import COOKIE, ConsoleAuth
from bench.console_estop import NodeScript, browser_missing
from protos import pb
from services.config import ConfigError
from services.processes import free_port, wait_port
from tests.test_console import FakeEdge
from tests.waiting import wait_for

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "artifacts" / "test"
TOKEN = "operator-token-0123456789abcdef"


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("certs")
    init_certs(directory, [Identity("operator", "console")])
    return directory


# ----------------------------------------------------------------------------------------- refused starts
def _refused(settings: ConsoleSettings) -> str:
    with pytest.raises(ConsoleStartError) as refused:
        run_console(settings, threading.Event())
    with socket.socket() as probe:  # refused before anything listened
        assert probe.connect_ex(("127.0.0.1", settings.port)) != 0
    return str(refused.value)


@pytest.mark.timeout(30)
def test_beyond_loopback_the_console_refuses_to_start_without_tls_and_a_login(certs: Path) -> None:
    port = free_port()
    tls = {"tls_cert": str(certs / "operator-console.pem"), "tls_key": str(certs / "operator-console-key.pem")}
    bare = _refused(ConsoleSettings(host="0.0.0.0", port=port))
    assert "beyond loopback" in bare and "--tls-cert and --tls-key" in bare and "login token" in bare
    no_login = _refused(ConsoleSettings(host="0.0.0.0", port=port, **tls))
    assert "login token" in no_login and "--tls-cert" not in no_login
    no_tls = _refused(ConsoleSettings(host="0.0.0.0", port=port, login_token=TOKEN))
    assert "--tls-cert" in no_tls and "login token" not in no_tls
    wrong_key = dict(tls, tls_key=str(certs / "ca-key.pem"))
    assert "its own key" in _refused(ConsoleSettings(port=port, login_token=TOKEN, **wrong_key))
    # The command line says the same and exits 1, and a short token is refused.
    out = subprocess.run(
        [sys.executable, "-m", "apps.console", "--host", "0.0.0.0", "--port", str(port)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 1 and "beyond loopback" in out.stderr, out
    with pytest.raises(ConfigError, match="at least 16 characters"):
        settings_from(None, "0.0.0.0", port, None, None, 1.0, login_token="short")


def test_sessions_are_signed_and_expire() -> None:
    from prometheus_client import CollectorRegistry

    auth = ConsoleAuth(TOKEN, CollectorRegistry(), session_s=60, secure=True)
    cookie = auth.issue(now=1000.0)
    assert auth.check(cookie, now=1030.0) == ""
    assert auth.check(cookie, now=1061.0) == "expired_session"
    expiry, nonce, mac = cookie.split(".")
    assert auth.check(f"{int(expiry) + 3600}.{nonce}.{mac}", now=1030.0) == "bad_session"  # extended by hand
    assert auth.check("garbage", now=1030.0) == "bad_session" and auth.check(None) == "no_session"
    other = ConsoleAuth("another-token-0123456789", CollectorRegistry(), session_s=60, secure=True)
    assert other.check(cookie, now=1030.0) == "bad_session"  # a new token ends every session
    assert auth.login(TOKEN) == "" and auth.login("x") == "wrong_token" and auth.login(None) == "missing_token"
    assert ConsoleAuth("", CollectorRegistry(), session_s=60, secure=False).check(None) == ""  # no login


# ----------------------------------------------------------------------------------------- the service
@dataclass
class Served:
    url: str
    host: str
    ca: Path
    edge: FakeEdge
    restart: Callable[[], None]
    registry: Callable[[], Any]

    def verify(self) -> ssl.SSLContext:
        return ssl.create_default_context(cafile=str(self.ca))

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, verify=self.verify(), timeout=10)

    def failures(self, reason: str) -> float:
        return self.registry().get_sample_value("bilivla_console_auth_failures_total", {"reason": reason}) or 0.0


@pytest.fixture
def served(certs: Path, router_port: int, zsession: Callable[[], zenoh.Session]) -> Iterator[Served]:
    """The console with TLS and a login on loopback (the settings a bind beyond loopback needs)."""
    from prometheus_client import CollectorRegistry

    edge = FakeEdge(zsession(), "login-cart")
    port = free_port()
    settings = ConsoleSettings(
        cart_id="login-cart",
        port=port,
        connect=[f"tcp/127.0.0.1:{router_port}"],
        state_timeout_s=0.5,
        tls_cert=str(certs / "operator-console.pem"),
        tls_key=str(certs / "operator-console-key.pem"),
        login_token=TOKEN,
    )
    registries: list[CollectorRegistry] = []
    running: list[tuple[threading.Thread, threading.Event]] = []

    def start() -> None:
        stop = threading.Event()
        registries.append(CollectorRegistry())
        thread = threading.Thread(target=run_console, args=(settings, stop, registries[-1]), daemon=True)
        thread.start()
        running.append((thread, stop))
        wait_port(port, 15)

    def stop_all() -> None:
        for thread, stop in running:
            stop.set()
            thread.join(15)
            assert not thread.is_alive(), "the console service did not stop"
        running.clear()

    def restart() -> None:
        stop_all()
        start()

    start()
    try:
        yield Served(
            f"https://127.0.0.1:{port}", f"127.0.0.1:{port}", certs / "ca.pem", edge, restart, lambda: registries[-1]
        )
    finally:
        stop_all()
        edge.close()


def _login(served: Served, token: str) -> httpx.Response:
    with served.client() as client:
        return client.post(
            "/api/login", json={"token": token}, headers={"X-Bilivla-Console": "1", "Origin": served.url}
        )


@pytest.mark.timeout(60)
def test_without_a_session_nothing_reaches_the_cart(served: Served, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, "bilivla.console")
    headers = {"X-Bilivla-Console": "1", "Origin": served.url}
    with served.client() as client:
        page = client.get("/")
        assert page.status_code == 200 and 'id="login-form"' in page.text and 'id="estop"' not in page.text
        assert client.get("/api/status").status_code == 401
        assert client.post("/api/control/estop", headers=headers).status_code == 401
        assert client.post("/api/stage/entry", headers=headers).status_code == 401
        assert client.get("/metrics").status_code == 200  # counters only
    with served.client() as forger:
        forger.cookies.set(COOKIE, f"{int(time.time()) + 3600}.00.{'0' * 64}")
        assert forger.post("/api/control/enable", headers=headers).status_code == 401
    # The WebSocket is closed before it is accepted (the handshake answers 403), with nothing sent.
    with (
        pytest.raises(InvalidStatus, match="403"),
        connect(f"wss://{served.host}/ws", ssl=served.verify(), additional_headers={"Origin": served.url}),
    ):
        pass
    assert _login(served, "wrong-token-0123456789").status_code == 401
    time.sleep(0.5)
    assert served.edge.controls == [] and served.edge.stages == []
    # The page's GET / is the login form, not a refusal; status, estop, stage and the WebSocket are.
    assert served.failures("no_session") == 4
    assert served.failures("bad_session") == 1 and served.failures("wrong_token") == 1
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("console refused")]
    assert len(lines) == 6 and all("127.0.0.1" in line for line in lines)
    assert not any("wrong-token-0123456789" in r.getMessage() for r in caplog.records)


@pytest.mark.timeout(60)
def test_a_login_gives_a_session_and_the_estop_goes_through(served: Served) -> None:
    reply = _login(served, TOKEN)
    assert reply.status_code == 200 and reply.json()["ok"] is True
    cookie = reply.cookies[COOKIE]
    header = reply.headers["set-cookie"].lower()
    assert "httponly" in header and "secure" in header and "samesite=strict" in header
    headers = {"X-Bilivla-Console": "1", "Origin": served.url}
    with served.client() as client:
        client.cookies.set(COOKIE, cookie)
        assert 'id="estop"' in client.get("/").text
        assert client.get("/api/status").status_code == 200
        assert client.post("/api/control/estop", headers=headers).status_code == 200
    wait_for(lambda: len(served.edge.controls) == 1, 5, "the estop on Zenoh")
    assert served.edge.controls[0].command == pb.CONTROL_ESTOP
    with connect(
        f"wss://{served.host}/ws",
        ssl=served.verify(),
        additional_headers={"Origin": served.url, "Cookie": f"{COOKIE}={cookie}"},
    ) as ws:
        while not isinstance(message := ws.recv(timeout=5), str) or json.loads(message)["type"] != "status":
            pass
    # The session outlives a restart of the service (signed, not stored).
    served.restart()
    with served.client() as client:
        client.cookies.set(COOKIE, cookie)
        assert client.post("/api/control/estop", headers=headers).status_code == 200
    wait_for(lambda: len(served.edge.controls) == 2, 5, "the second estop on Zenoh")


@pytest.mark.timeout(30)
def test_plain_http_gets_nothing_from_the_tls_console(served: Served) -> None:
    with pytest.raises((httpx.HTTPError, InvalidStatus, OSError)):
        httpx.get(f"http://{served.host}/api/status", timeout=5)


# ----------------------------------------------------------------------------------------- in Chromium
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_console_login_in_chromium(served: Served, tmp_path: Path) -> None:
    missing = browser_missing()
    if missing:
        pytest.fail(f"the console's browser test cannot run: {missing}")
    SHOTS.mkdir(parents=True, exist_ok=True)
    script = NodeScript(
        ROOT / "tests" / "console" / "console_login.mjs",
        {"CONSOLE_URL": served.url + "/", "SCREENSHOT_DIR": str(SHOTS), "LOGIN_TOKEN": TOKEN},
        tmp_path / "node.log",
    )
    try:
        script.wait_for("estop-clicked", 60)
        assert served.failures("wrong_token") == 1  # the browser's wrong token, counted
        wait_for(lambda: len(served.edge.controls) == 1, 5, "the clicked estop on Zenoh")
        assert served.edge.controls[0].command == pb.CONTROL_ESTOP
        script.reply("ok")
        script.wait_for("restart-console", 20)
        served.restart()
        script.reply("restarted")
        script.wait_for("estop-key", 40)
        wait_for(lambda: len(served.edge.controls) == 2, 5, "the Escape estop on Zenoh")
        script.reply("ok")
        event = script.wait_end(30)
    finally:
        code = script.close()
    assert event["event"] == "result" and code == 0 and event["errors"] == [], (event, script.seen[-5:])
    assert any(e["event"] == "wrong-token" for e in script.seen)
    assert [c.command for c in served.edge.controls] == [pb.CONTROL_ESTOP, pb.CONTROL_ESTOP]
    for name in ("console-login.png", "console-logged-in.png"):
        assert (SHOTS / name).stat().st_size > 10_000, name
