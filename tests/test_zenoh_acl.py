"""The deployment's Zenoh security, on loopback: the very config files of deploy/zenoh/ in a Python
router (the same TLS and access-control code as zenohd), certificates from `bilivla certs init`, and
each role's allowed and denied paths proved with real sessions. The router runs the policy that
`bilivla certs init` wrote after a second cart was added with one command, so two carts and two servers
prove that none can speak for another."""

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

from apps.acl import access_control, read_json5
from apps.certs import DEFAULT_IDENTITIES, CertError, init_certs, parse_identity
from edge_agent.config import TrustConfig
from edge_agent.inference import DecisionTrust, InferenceClient
from model_server.admin import admin_key, send_command
from model_server.config import ServerConfig
from model_server.server import ModelServer
from protos import pb
from services import keys
from services.codec import encode_jpeg
from services.config import TlsConfig, ZenohConfig
from services.processes import free_port
from services.signing import DecisionVerifier
from services.zenoh_session import ZenohConnectError, open_session

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "deploy" / "zenoh"


def _json5(path: Path) -> dict[str, object]:
    """Our config files are JSON with // comment lines (valid JSON5)."""
    return read_json5(path)[1]


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example deployment's identities, then a second cart added with one command, which rewrites
    the access control of a copy of the GPU router's config (``gpu-router.json5`` in the directory)."""
    import shutil
    import subprocess
    import sys

    directory = tmp_path_factory.mktemp("certs")
    init_certs(directory, [parse_identity(i) for i in DEFAULT_IDENTITIES])
    shutil.copy(CONFIGS / "gpu-router.json5", directory / "gpu-router.json5")
    command = [sys.executable, "-m", "apps.cli", "certs", "init", str(directory), "--identity", "edge:cart-2"]
    command += ["--router-config", str(directory / "gpu-router.json5")]
    added = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert added.returncode == 0, added.stderr
    assert "access control of every identity" in added.stdout
    return directory


Client = Callable[[str], zenoh.Session]


@pytest.fixture(scope="module")
def router(certs: Path) -> Iterator[tuple[int, Client]]:
    port = free_port()
    config = zenoh.Config.from_file(str(certs / "gpu-router.json5"))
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
    config = ServerConfig(
        server_id="gpu-1",
        zenoh=_client_config(certs, port, "server-gpu-1"),
        signing_key=str(certs / "server-gpu-1-decision-key.pem"),
    )
    model_server = ModelServer(config)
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
    # The committed policy is exactly what `bilivla certs init` writes for the identities it issues by default.
    identities = [parse_identity(i) for i in DEFAULT_IDENTITIES]
    assert gpu["access_control"] == access_control((i.role, i.name) for i in identities)
    issued = {i.common_name for i in identities}
    named = {cn for s in gpu["access_control"]["subjects"] for cn in s["cert_common_names"]}  # type: ignore[index]
    assert named == issued
    assert gpu["transport"]["link"]["tx"]["queue"]["size"]["real_time"] == 16  # type: ignore[index]


def test_certs_carry_role_names_and_loopback_sans_and_are_never_overwritten(certs: Path) -> None:
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((certs / "router-gpu.pem").read_bytes())
    assert cert.issuer == ca.subject
    cert.verify_directly_issued_by(ca)
    assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == "router-gpu"
    assert cert.subject.get_attributes_for_oid(x509.NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value == "router"
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "gpu-router" in sans.get_values_for_type(x509.DNSName)
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    assert [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert stat.S_IMODE((certs / "router-gpu-key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((certs / "ca-key.pem").stat().st_mode) == 0o600
    with pytest.raises(CertError, match="exists"):
        init_certs(certs, [parse_identity("edge:cart-1")])
    # Every server has its decision key (private) and every one of them is in the carts' server-keys.toml.
    for server in ("gpu-1", "gpu-2"):
        assert stat.S_IMODE((certs / f"server-{server}-decision-key.pem").stat().st_mode) == 0o600
    pinned = TrustConfig(server_keys_file=str(certs / "server-keys.toml")).pinned_keys()
    assert set(pinned) == {"gpu-1", "gpu-2"}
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


def test_two_carts_none_speaks_or_hears_for_the_other(router: tuple[int, Client]) -> None:
    """cart-2 joined with one `bilivla certs init` command: it speaks on its own keys, never cart-1's."""
    _, client = router
    watcher = client("operator-console")
    states = {cart: _received(watcher, keys.state(cart)) for cart in ("cart-1", "cart-2")}
    carts_alive: list[str] = []
    watcher.liveliness().declare_subscriber(
        keys.ALIVE_CARTS, lambda s: carts_alive.append(keys.last_segment(str(s.key_expr))), history=True
    )
    cart1, cart2 = client("edge-cart-1"), client("edge-cart-2")
    heard_by_cart2 = _received(cart2, keys.control("cart-1"))  # eavesdropping on cart-1's operator
    own_control = _received(cart2, keys.control("cart-2"))
    time.sleep(0.3)  # declarations reach the router
    cart2.liveliness().declare_token(keys.alive_cart("cart-1"))  # cart-2 claiming to be cart-1
    cart2.put(keys.state("cart-1"), b"cart-2 speaking for cart-1")
    cart2.put(keys.state("cart-2"), b"cart-2 itself")
    operator = client("operator-cli")
    operator.put(keys.control("cart-1"), b"for cart-1 only")
    operator.put(keys.control("cart-2"), b"for cart-2")
    assert _wait(lambda: bool(states["cart-2"]) and bool(own_control))
    time.sleep(0.3)  # anything denied would have arrived by now
    assert states == {"cart-1": [], "cart-2": [b"cart-2 itself"]}
    assert heard_by_cart2 == [] and own_control == [b"for cart-2"]
    assert "cart-1" not in carts_alive
    cart1.liveliness().declare_token(keys.alive_cart("cart-1"))  # the check can pass
    assert _wait(lambda: "cart-1" in carts_alive)


def test_a_server_certificate_cannot_act_for_another_server_id(router: tuple[int, Client], server: ModelServer) -> None:
    """server-gpu-2 may declare and answer only bilivla/server/gpu-2/admin/** and bilivla/alive/server/gpu-2."""
    _, client = router
    impostor = client("server-gpu-2")
    forged: list[str] = []

    def forge(query: zenoh.Query) -> None:
        forged.append(str(query.key_expr))
        status = pb.ModelStatus(ok=True, server_id="gpu-1", message="forged by gpu-2")
        query.reply(query.key_expr, status.SerializeToString())

    impostor.declare_queryable(keys.server_admin("gpu-1"), forge)
    impostor.liveliness().declare_token(keys.alive_server("gpu-3"))  # an id it has no certificate for
    watcher = client("admin-ops")
    servers_alive: list[str] = []
    watcher.liveliness().declare_subscriber(
        keys.ALIVE_SERVERS, lambda s: servers_alive.append(keys.last_segment(str(s.key_expr))), history=True
    )
    time.sleep(0.3)
    listing = pb.ModelCommand(op=pb.MODEL_OP_LIST, requested_by="pytest")
    replies = list(watcher.get(admin_key("gpu-1", pb.MODEL_OP_LIST), payload=listing.SerializeToString(), timeout=3))
    answers = [pb.ModelStatus.FromString(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    assert [a.message for a in answers if a.message] == [] and len(answers) == 1  # only the real gpu-1
    assert answers[0].active.name == "reference-detector"
    assert forged == [], "the impostor must not even see the query"
    assert _wait(lambda: "gpu-1" in servers_alive) and "gpu-3" not in servers_alive
    # The check can pass: gpu-2 answers its own admin key and announces its own id.
    impostor.declare_queryable(keys.server_admin("gpu-2"), forge)
    impostor.liveliness().declare_token(keys.alive_server("gpu-2"))
    time.sleep(0.3)
    status = send_command(watcher, "gpu-2", listing, timeout_s=3)
    assert status.message == "forged by gpu-2"
    assert _wait(lambda: "gpu-2" in servers_alive)


def test_the_decision_path_meets_its_deadline_with_tls(
    router: tuple[int, Client], server: ModelServer, certs: Path
) -> None:
    _, client = router
    deadline = 0.25
    # The cart's trust, as deployed: the server keys `bilivla certs init` wrote.
    pinned = TrustConfig(server_keys_file=str(certs / "server-keys.toml")).pinned_keys()
    trust = DecisionTrust(DecisionVerifier(pinned))
    inference = InferenceClient(client("edge-cart-1"), "default", "cart-1", deadline, trust)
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
        assert result.decision.server_id == "gpu-1"
        latencies.append(result.latency_s)
    inference.close()
    assert max(latencies) < deadline
    print(f"TLS decision latency p50 {statistics.median(latencies) * 1000:.1f} ms, max {max(latencies) * 1000:.1f} ms")


def test_an_operator_cannot_pose_as_a_model_server(router: tuple[int, Client], certs: Path) -> None:
    _, client = router

    def forge(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b"a forged decision")

    pool = keys.infer("forged", "gpu-2")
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


def test_a_rogue_server_cannot_take_another_servers_carts_or_answer_for_it(
    router: tuple[int, Client], server: ModelServer, certs: Path
) -> None:
    """server-gpu-2 may answer only bilivla/infer/*/gpu-2 and hold only its own pool token: it cannot
    declare gpu-1's queryable or place in the pool, nor tokens for ids it has no certificate for, and a
    cart cannot count for another cart. Its own place it may take, and then it carries its share."""
    _, client = router
    impostor = client("server-gpu-2")
    forged: list[str] = []

    def forge(query: zenoh.Query) -> None:
        forged.append(str(query.key_expr))
        query.reply(query.key_expr, b"a forged decision")

    # Each kept until the end of the test: a dropped declaration is undeclared.
    attempts = [
        impostor.declare_queryable(keys.infer("default", "gpu-1"), forge),  # gpu-1's own key
        impostor.liveliness().declare_token(keys.pool_server("default", "gpu-1")),  # gpu-1's place
        impostor.liveliness().declare_token(keys.pool_server("default", "gpu-3")),  # an id it has no certificate for
        impostor.liveliness().declare_token(keys.pool_cart("default", "cart-9")),  # a cart, to skew the shares
        client("edge-cart-2").liveliness().declare_token(keys.pool_cart("default", "cart-1")),  # a cart for another
    ]
    time.sleep(0.3)
    pinned = TrustConfig(server_keys_file=str(certs / "server-keys.toml")).pinned_keys()
    trust = DecisionTrust(DecisionVerifier(pinned))
    cart1 = InferenceClient(client("edge-cart-1"), "default", "cart-1", 0.25, trust)
    assert _wait(lambda: cart1.liveness.alive == {"gpu-1"} and cart1.carts.members == {"cart-1"}, 5)
    jpeg = encode_jpeg(np.full((480, 640, 3), 90, np.uint8))

    def ask(inference: InferenceClient, cart: str, seq: int) -> str:
        observation = pb.Observation(
            cart_id=cart, epoch=1, seq=seq, stage=pb.STAGE_LUMEN_TRAVERSAL, jpeg=jpeg, width=640, height=480
        )
        result = inference.request(observation)
        if result.decision is None:
            return f"refused: {result.failure.value if result.failure else '?'}"
        return result.decision.server_id

    assert [ask(cart1, "cart-1", seq) for seq in range(1, 11)] == ["gpu-1"] * 10
    assert forged == [], "the impostor must not even see gpu-1's queries"
    time.sleep(0.3)
    assert cart1.liveness.alive == {"gpu-1"} and cart1.carts.members == {"cart-1"}

    # The check can pass: under its own id gpu-2 joins the pool and is assigned one of two carts; what it
    # answers is unsigned here, so that cart refuses it (and moves nothing).
    declared = [impostor.declare_queryable(keys.infer("default", "gpu-2"), forge)]
    declared.append(impostor.liveliness().declare_token(keys.pool_server("default", "gpu-2")))
    cart2 = InferenceClient(client("edge-cart-2"), "default", "cart-2", 0.25, trust)
    both = {"gpu-1", "gpu-2"}
    views = (cart1, cart2)
    settled = _wait(lambda: all(c.liveness.alive == both and c.carts.members == {"cart-1", "cart-2"} for c in views), 5)
    assert settled, [(c.liveness.alive, c.carts.members) for c in views]
    answers = {ask(cart1, "cart-1", 20), ask(cart2, "cart-2", 1)}
    assert answers == {"gpu-1", "refused: malformed"}, answers
    assert forged == [keys.infer("default", "gpu-2")]
    cart1.close()
    cart2.close()
    for declaration in [*declared, *attempts]:
        declaration.undeclare()
