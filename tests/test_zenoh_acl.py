"""The deployment's Zenoh security, on loopback: the very config files of deploy/zenoh/ in a Python
router (the same TLS and access-control code as zenohd), certificates from `bilivla certs init`, and
each role's allowed and denied paths proved with real sessions."""

from __future__ import annotations

import json
import stat
import statistics
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509

from apps.certs import DEFAULT_IDENTITIES, CertError, init_certs, parse_identity
from edge_agent.inference import InferenceClient
from model_server.admin import send_command
from model_server.config import ServerConfig
from model_server.server import ModelServer
from protos import pb
from services import keys
from services.codec import encode_jpeg
from services.config import TlsConfig, ZenohConfig
from services.processes import free_port
from services.zenoh_session import ZenohConnectError, open_session

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "deploy" / "zenoh"


def _json5(path: Path) -> dict[str, object]:
    """Our config files are JSON with // comment lines (valid JSON5)."""
    text = "\n".join(line for line in path.read_text().splitlines() if not line.lstrip().startswith("//"))
    loaded: dict[str, object] = json.loads(text)
    return loaded


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("certs")
    init_certs(directory, [parse_identity(i) for i in DEFAULT_IDENTITIES])
    return directory


Client = Callable[[str], zenoh.Session]


@pytest.fixture(scope="module")
def router(certs: Path) -> Iterator[tuple[int, Client]]:
    port = free_port()
    config = zenoh.Config.from_file(str(CONFIGS / "gpu-router.json5"))
    config.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    tls = {
        "root_ca_certificate": "ca.pem",
        "listen_certificate": "router-gpu.pem",
        "listen_private_key": "router-gpu-key.pem",
        "connect_certificate": "router-gpu.pem",
        "connect_private_key": "router-gpu-key.pem",
    }
    for key, name in tls.items():  # the files' /etc/zenoh/certs/... become this test's directory
        config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(certs / name)))
    session = zenoh.open(config)
    sessions: list[zenoh.Session] = []

    def client(common_name: str) -> zenoh.Session:
        opened = open_session(_client_config(certs, port, common_name))
        sessions.append(opened)
        return opened

    try:
        yield port, client
    finally:
        for opened in reversed(sessions):
            opened.close()
        session.close()


def _client_config(certs: Path, port: int, common_name: str, ca: Path | None = None) -> ZenohConfig:
    tls = TlsConfig(
        str(ca or certs / "ca.pem"), str(certs / f"{common_name}.pem"), str(certs / f"{common_name}-key.pem")
    )
    return ZenohConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"], tls=tls)


@pytest.fixture(scope="module")
def server(router: tuple[int, Client], certs: Path) -> Iterator[ModelServer]:
    port, _ = router
    model_server = ModelServer(ServerConfig(server_id="gpu-1", zenoh=_client_config(certs, port, "server-gpu-1")))
    model_server.start()
    try:
        yield model_server
    finally:
        model_server.close()


def _received(session: zenoh.Session, key: str) -> list[bytes]:
    got: list[bytes] = []
    session.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
    return got


def _wait(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < end:
        time.sleep(0.02)
    return condition()


def test_both_routers_enforce_one_policy_with_mtls_and_no_scouting() -> None:
    cart, gpu = _json5(CONFIGS / "cart-router.json5"), _json5(CONFIGS / "gpu-router.json5")
    assert cart["access_control"] == gpu["access_control"]
    for config in (cart, gpu):
        acl = config["access_control"]
        assert isinstance(acl, dict) and acl["enabled"] is True and acl["default_permission"] == "deny"
        assert config["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
        tls = config["transport"]["link"]["tls"]  # type: ignore[index]
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
        endpoints = config["listen"]["endpoints"] + config["connect"]["endpoints"]  # type: ignore[index]
        assert endpoints and all(e.startswith("tls/") for e in endpoints)
    # Every common name the policy names is one `bilivla certs init` issues by default.
    issued = {parse_identity(i).common_name for i in DEFAULT_IDENTITIES}
    named = {cn for s in gpu["access_control"]["subjects"] for cn in s["cert_common_names"]}  # type: ignore[index]
    assert named == issued


def test_certs_carry_role_names_and_loopback_sans_and_are_never_overwritten(certs: Path) -> None:
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((certs / "router-gpu.pem").read_bytes())
    assert cert.issuer == ca.subject
    cert.verify_directly_issued_by(ca)
    assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == "router-gpu"
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "gpu-router" in sans.get_values_for_type(x509.DNSName)
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    assert [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert stat.S_IMODE((certs / "router-gpu-key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((certs / "ca-key.pem").stat().st_mode) == 0o600
    with pytest.raises(CertError, match="exists"):
        init_certs(certs, [parse_identity("edge:cart-1")])
    with pytest.raises(CertError, match="role:name"):
        parse_identity("surgeon:alice")


def test_unknown_or_missing_certificates_cannot_connect(
    router: tuple[int, Client], certs: Path, tmp_path: Path
) -> None:
    port, _ = router
    init_certs(tmp_path, [parse_identity("admin:ops")])  # another CA, the same common name
    with pytest.raises(ZenohConnectError):
        open_session(_client_config(tmp_path, port, "admin-ops", ca=certs / "ca.pem"))
    no_certificate = ZenohConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"], tls=TlsConfig(str(certs / "ca.pem")))
    with pytest.raises(ZenohConnectError):
        open_session(no_certificate)


def test_only_admins_reach_the_model_admin_api(router: tuple[int, Client], server: ModelServer) -> None:
    _, client = router
    listing = pb.ModelCommand(op=pb.MODEL_OP_LIST, requested_by="pytest")
    status = send_command(client("admin-ops"), "gpu-1", listing, timeout_s=5)
    assert status.ok and status.active.name == "reference-detector"
    for who in ("operator-console", "edge-cart-1", "server-gpu-2"):
        with pytest.raises(TimeoutError, match="no model server 'gpu-1' answered"):
            send_command(client(who), "gpu-1", listing, timeout_s=1)


def test_only_the_edge_publishes_its_carts_state_and_only_operators_command(router: tuple[int, Client]) -> None:
    _, client = router
    watcher = client("admin-ops")
    state, other_state = _received(watcher, keys.state("cart-1")), _received(watcher, keys.state("cart-2"))
    edge = client("edge-cart-1")
    stage = _received(edge, keys.stage("cart-1"))
    time.sleep(0.3)  # declarations reach the router
    client("operator-console").put(keys.state("cart-1"), b"forged by an operator")
    edge.put(keys.state("cart-2"), b"cart-1 speaking for cart-2")
    client("server-gpu-1").put(keys.stage("cart-1"), b"stage from a model server")
    edge.put(keys.state("cart-1"), b"from the edge")
    client("operator-cli").put(keys.stage("cart-1"), b"from an operator")
    assert _wait(lambda: bool(state) and bool(stage))
    time.sleep(0.3)  # anything denied would have arrived by now
    assert state == [b"from the edge"] and other_state == []
    assert stage == [b"from an operator"]


def test_the_decision_path_meets_its_deadline_with_tls(router: tuple[int, Client], server: ModelServer) -> None:
    _, client = router
    deadline = 0.25
    inference = InferenceClient(client("edge-cart-1"), "default", "cart-1", deadline)
    assert _wait(lambda: bool(inference.liveness.alive), 5)
    jpeg = encode_jpeg(np.full((480, 640, 3), 90, np.uint8))
    latencies = []
    for seq in range(1, 31):
        observation = pb.Observation(
            cart_id="cart-1", epoch=1, seq=seq, stage=pb.STAGE_LUMEN_TRAVERSAL, jpeg=jpeg, width=640, height=480
        )
        observation.deadline_s = deadline
        result = inference.request(observation)
        assert result.decision is not None, (seq, result.failure, result.detail)
        latencies.append(result.latency_s)
    inference.close()
    assert max(latencies) < deadline
    print(f"TLS decision latency p50 {statistics.median(latencies) * 1000:.1f} ms, max {max(latencies) * 1000:.1f} ms")


def test_an_operator_cannot_pose_as_a_model_server(router: tuple[int, Client], certs: Path) -> None:
    _, client = router

    def forge(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b"a forged decision")

    pool = keys.infer("forged")
    for who in ("operator-console", "server-gpu-2"):  # the second proves the check can pass
        queryable = client(who).declare_queryable(pool, forge)
        time.sleep(0.3)
        replies = [r.ok.payload.to_bytes() for r in client("edge-cart-1").get(pool, timeout=1.0) if r.ok is not None]
        queryable.undeclare()
        assert replies == ([] if who.startswith("operator") else [b"a forged decision"]), who


def test_operator_tools_speak_mtls_with_their_identity(
    router: tuple[int, Client], server: ModelServer, certs: Path
) -> None:
    """`bilivla model list` against the mTLS router: BILIVLA_TLS_DIR / BILIVLA_TLS_IDENTITY pick the
    certificate; an admin is answered, an operator is not, and half a setting is a clear error."""
    import subprocess
    import sys

    port, _ = router
    command = [sys.executable, "-m", "apps.cli", "model", "list", "--server", "gpu-1", "--timeout", "3"]
    command += ["--connect", f"tls/127.0.0.1:{port}"]

    def run(**env: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            command, cwd=ROOT, capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin", **env}
        )

    admin = run(BILIVLA_TLS_DIR=str(certs), BILIVLA_TLS_IDENTITY="admin-ops")
    assert admin.returncode == 0, admin.stderr
    assert "reference-detector/1" in admin.stdout
    operator = run(BILIVLA_TLS_DIR=str(certs), BILIVLA_TLS_IDENTITY="operator-cli")
    assert operator.returncode == 1 and "no model server 'gpu-1' answered" in operator.stderr
    half = run(BILIVLA_TLS_DIR=str(certs))
    assert half.returncode == 1 and "set both BILIVLA_TLS_DIR and BILIVLA_TLS_IDENTITY" in half.stderr
    plain = run()  # no certificate: the mTLS router refuses the session
    assert plain.returncode == 1 and "cannot open a Zenoh client session" in plain.stderr
