"""The model server's HTTP beyond loopback: TLS or no start, and the inference routes behind a token.

A real ``ModelServer`` (reference backend, Zenoh client of a loopback router, uvicorn with the
certificate of ``bilivla certs init``) is called the way an attacker on the network would: plain HTTP,
no token, a wrong one, the API token on the admin routes. Each refusal is checked to have run nothing
(the engine counted no request), to be counted by reason and to be logged.
"""

from __future__ import annotations

import base64
import logging
import socket
import ssl
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from apps.certs import Identity, init_certs
from model_server.config import ServerConfig
from model_server.server import ModelServer
from services.codec import encode_jpeg
from services.http_bind import HttpBindError, is_loopback, require_safe_bind, tls_options
from services.processes import free_port
from services.zenoh_session import client_config

pytestmark = pytest.mark.timeout(60)
API, ADMIN = "inference-token-1", "admin-token-2"


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("certs")
    init_certs(directory, [Identity("server", "gpu-t"), Identity("operator", "console")])
    return directory


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        *[("127.0.0.1", True), ("127.9.9.9", True), ("::1", True), ("[::1]", True), ("localhost", True)],
        *[("0.0.0.0", False), ("::", False), ("10.1.2.3", False), ("gpu-box.or.local", False)],
    ],
)
def test_what_counts_as_loopback(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_the_bind_rule_and_the_tls_files(certs: Path, tmp_path: Path) -> None:
    require_safe_bind("x", "127.0.0.1", tls=False, token=False, tls_hint="T", token_hint="K")
    with pytest.raises(HttpBindError, match=r"bound to 0\.0\.0\.0, beyond loopback.*set T and K"):
        require_safe_bind("x", "0.0.0.0", tls=False, token=False, tls_hint="T", token_hint="K")
    with pytest.raises(HttpBindError, match="set K "):
        require_safe_bind("x", "0.0.0.0", tls=True, token=False, tls_hint="T", token_hint="K")
    require_safe_bind("x", "0.0.0.0", tls=True, token=True, tls_hint="T", token_hint="K")
    cert, key = str(certs / "server-gpu-t.pem"), str(certs / "server-gpu-t-key.pem")
    assert tls_options("", "", "x") == {}
    assert tls_options(cert, key, "x") == {"ssl_certfile": cert, "ssl_keyfile": key}
    with pytest.raises(HttpBindError, match="only the certificate"):
        tls_options(cert, "", "x")
    with pytest.raises(HttpBindError, match="does not exist"):
        tls_options(str(tmp_path / "none.pem"), key, "x")
    with pytest.raises(HttpBindError, match="its own key"):
        tls_options(cert, str(certs / "operator-console-key.pem"), "x")  # another identity's key


def _refused_start(config: ServerConfig) -> str:
    server = ModelServer(config, registry=CollectorRegistry())
    try:
        with pytest.raises(HttpBindError) as refused:
            server.start()
    finally:
        server.close()
    # Nothing listens on the port: the refusal came before the bind.
    with socket.socket() as probe:
        assert probe.connect_ex(("127.0.0.1", config.http_port)) != 0
    return str(refused.value)


def test_beyond_loopback_the_server_refuses_to_start_without_tls_and_a_token(certs: Path) -> None:
    port = free_port()
    plain = _refused_start(ServerConfig(http_port=port, http_host="0.0.0.0", admin_token=ADMIN))
    assert "must serve TLS" in plain and "http_tls_cert and http_tls_key" in plain and "api_token" not in plain
    tls = {"http_tls_cert": str(certs / "server-gpu-t.pem"), "http_tls_key": str(certs / "server-gpu-t-key.pem")}
    tokenless = _refused_start(ServerConfig(http_port=port, http_host="0.0.0.0", **tls))
    assert "api_token or admin_token" in tokenless and "http_tls_cert" not in tokenless


def test_the_example_config_binds_to_loopback() -> None:
    from services.config import load

    root = Path(__file__).resolve().parents[1]
    config = load(root / "deploy/server.example.toml", ServerConfig)
    assert is_loopback(config.http_host)


@dataclass
class TlsServer:
    url: str
    ca: Path
    server: ModelServer

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, verify=self.verify(), headers=headers, timeout=20)

    def verify(self) -> ssl.SSLContext:
        return ssl.create_default_context(cafile=str(self.ca))

    def sample(self, name: str, **labels: str) -> float:
        return self.server.registry.get_sample_value(name, labels) or 0.0

    def requests_run(self) -> float:
        return sum(
            s.value
            for metric in self.server.registry.collect()
            if metric.name == "bilivla_server_requests"
            for s in metric.samples
            if s.name == "bilivla_server_requests_total"
        )


@pytest.fixture
def tls_server(certs: Path, router_port: int) -> Iterator[TlsServer]:
    port = free_port()
    config = ServerConfig(
        server_id="gpu-t",
        http_port=port,
        http_host="127.0.0.1",
        http_tls_cert=str(certs / "server-gpu-t.pem"),
        http_tls_key=str(certs / "server-gpu-t-key.pem"),
        api_token=API,
        admin_token=ADMIN,
        zenoh=client_config(router_port),
    )
    server = ModelServer(config, registry=CollectorRegistry())
    server.start()
    try:
        yield TlsServer(f"https://127.0.0.1:{port}", certs / "ca.pem", server)
    finally:
        server.close()


def _chat_body() -> dict[str, object]:
    image = (np.random.default_rng(1).random((480, 640, 3)) * 255).astype(np.uint8)
    url = "data:image/jpeg;base64," + base64.b64encode(encode_jpeg(image)).decode()
    content = [{"type": "text", "text": "entry"}, {"type": "image_url", "image_url": {"url": url}}]
    return {"model": "reference-detector", "messages": [{"role": "user", "content": content}], "stage": "entry"}


def test_inference_needs_tls_and_the_token(tls_server: TlsServer, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)
    port = int(tls_server.url.rsplit(":", 1)[1])
    # Plain HTTP gets no answer from the TLS port.
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"http://127.0.0.1:{port}/health", timeout=5)
    # Probes and Prometheus need no token; the certificate verifies against our CA for 127.0.0.1.
    with tls_server.client() as anonymous:
        assert anonymous.get("/health").status_code == 200
        assert anonymous.get("/metrics").status_code == 200
        missing = anonymous.post("/v1/chat/completions", json=_chat_body())
        assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer"
        assert missing.json()["error"]["type"] == "authentication_error"
        assert anonymous.get("/v1/models").status_code == 401
    with tls_server.client("not-the-token") as wrong:
        assert wrong.post("/v1/chat/completions", json=_chat_body()).status_code == 403
    # Nothing reached the engine; every refusal was counted and logged, without the token.
    assert tls_server.requests_run() == 0
    assert tls_server.sample("bilivla_server_auth_failures_total", route="inference", reason="missing") == 2
    assert tls_server.sample("bilivla_server_auth_failures_total", route="inference", reason="wrong") == 1
    refusals = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(refusals) == 3 and all("127.0.0.1" in line for line in refusals)
    assert not any("not-the-token" in r.getMessage() for r in caplog.records)
    # With the token: the official OpenAI client gets a decision over HTTPS.
    from openai import OpenAI

    with httpx.Client(verify=tls_server.verify()) as http:
        client = OpenAI(base_url=f"{tls_server.url}/v1", api_key=API, max_retries=0, http_client=http)
        assert [m.id for m in client.models.list().data] == ["reference-detector/1"]  # name/version
        body = _chat_body()
        completion = client.chat.completions.create(
            model=str(body["model"]),
            messages=body["messages"],  # type: ignore[arg-type]
            extra_body={"stage": body["stage"]},
        )
        assert completion.choices[0].message.content
    assert tls_server.requests_run() == 1


def test_the_api_token_is_not_an_admin_token(tls_server: TlsServer) -> None:
    with tls_server.client(API) as api:
        assert api.get("/admin/status").status_code == 403
        assert api.post("/v1/unload_lora_adapter", json={"lora_name": "x/1"}).status_code == 403
    with tls_server.client(ADMIN) as admin:
        assert admin.get("/admin/status").status_code == 200
    assert tls_server.sample("bilivla_server_auth_failures_total", route="admin", reason="wrong") == 2
    assert tls_server.sample("bilivla_server_auth_failures_total", route="inference", reason="wrong") == 0


def test_without_an_api_token_the_admin_token_guards_inference(certs: Path, router_port: int) -> None:
    port = free_port()
    config = ServerConfig(
        server_id="gpu-t", http_port=port, admin_token=ADMIN, zenoh=client_config(router_port)
    )  # plain HTTP on loopback, as on one machine
    server = ModelServer(config, registry=CollectorRegistry())
    server.start()
    try:
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/v1/models", timeout=10).status_code == 401
        ok = httpx.get(f"{base}/v1/models", headers={"Authorization": f"Bearer {ADMIN}"}, timeout=10)
        assert ok.status_code == 200
    finally:
        server.close()
