"""The inference path's trust boundary, attacked the way a rogue participant or a fault would.

Edge side: a real edge agent (supervisor, CANopen master, simulated CiA 402 drives on python-can's
virtual bus) queries a real Zenoh queryable on loopback that answers with the attack. Each test
asserts that the attack's action never reached the drives (every attack decision says ``left``, so a
bend set-point would show it), that its reason is counted in the edge's metrics, and that the edge's
log says so. Server side: the 657-byte bomb and a PNG over Zenoh against the real engine and front end.
"""

from __future__ import annotations

import logging
import math
import os
import random
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from prometheus_client import CollectorRegistry

from edge_agent.agent import EdgeAgent
from edge_agent.config import EdgeConfig
from edge_agent.inference import InferenceClient
from edge_agent.metrics import EdgeMetrics
from edge_agent.motors import CanopenMotorBus
from edge_agent.records import StepRecord, StepSource
from edge_agent.supervisor import Control, StageChanged, Supervisor
from edge_agent.telemetry import MetricsSubscriber
from edge_agent.transition_log import RateLimiter, TransitionLog
from model_server.config import ServerConfig
from model_server.server import ModelServer
from protos import pb
from services import keys
from services.codec import encode_jpeg
from services.config import load
from services.domain import Action, ControlCommand, FallbackReason, Stage
from services.signing import DecisionSigner, new_private_key
from services.zenoh_session import client_config, open_session
from sim.drives import SimulatedCart
from tests.sim_harness import ScriptedServer, StaticCamera, bends_changed, decision
from tests.trust import SCRIPTED, pinned, seal, server_key_file, trust_for

pytestmark = pytest.mark.timeout(60)

# A budget that a scripted reply sent at once meets even at load 25 on two cores (0.12 s did not: a
# step then failed by deadline_miss before the attack's reply was judged).
DEADLINE = 0.3
STEP_HZ = 2.5
ATTACK = pb.ACTION_LEFT  # what every attack asks for: a bend, which a retreat never makes

Script = Callable[[pb.Observation, int], list[tuple[float, pb.Decision | bytes | None]]]


class Steps:
    def __init__(self) -> None:
        self.records: list[StepRecord] = []

    def on_step(self, record: StepRecord) -> None:
        self.records.append(record)

    def model_steps(self) -> list[StepRecord]:
        return [r for r in self.records if r.result is not None]


class Cart:
    """An edge agent on simulated drives, against whatever answers on the pool."""

    def __init__(self, router_port: int) -> None:
        config: EdgeConfig = load(
            None,
            EdgeConfig,
            {
                "cart_id": "cart-1",
                "zenoh.mode": "client",
                "zenoh.connect": [f"tcp/127.0.0.1:{router_port}"],
                "can.interface": "virtual",
                "can.channel": f"trust-{os.urandom(4).hex()}",
                "can.heartbeat_period_s": 0.1,  # see apps.demo.SIM_CAN_ARGS
                "can.sdo_timeout_s": 1.0,
                "metrics_port": 0,
                "step_hz": STEP_HZ,
                "decision_deadline_s": DEADLINE,
                "wall_detector.enabled": False,
                "trust.server_keys": pinned(),
                # Room for many retreats: the tests watch what is executed, not the fault latch.
                "supervisor.max_fallback_steps": 1000,
                "supervisor.max_fallback_retreat_rad": 1e6,
                "kinematics.theta_z_min_rad": -1e6,
            },
        )
        self.config = config
        self.drives = SimulatedCart(config.can)
        self.drives.start()
        self.session = open_session(config.zenoh)
        self.registry = CollectorRegistry()
        self.steps = Steps()
        supervisor = Supervisor.from_config(config)
        supervisor.add_listener(TransitionLog(supervisor.settings, RateLimiter(0.0)))
        subscribers = [MetricsSubscriber(EdgeMetrics(self.registry, DEADLINE)), self.steps]
        self.agent = EdgeAgent(
            config, self.session, StaticCamera(), CanopenMotorBus(config.can), supervisor, subscribers
        )
        self.agent._request_log = RateLimiter(0.0)  # every line, for the assertions on the log
        self.agent.start()

    def run(self, steps: int) -> list[StepRecord]:
        """Enable autonomy, run ``steps`` model steps, pause; returns those steps."""
        assert self.agent._client is not None
        end = time.monotonic() + 10
        while not self.agent._client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)
        supervisor = self.agent.supervisor
        supervisor.handle(StageChanged(Stage.LUMEN_TRAVERSAL))
        self.since = time.monotonic()
        first = len(self.steps.model_steps())
        self.agent._act(Control(ControlCommand.ENABLE), StepSource.OPERATOR)
        end = time.monotonic() + steps / STEP_HZ + 10
        while len(self.steps.model_steps()) < first + steps and time.monotonic() < end:
            time.sleep(0.01)
        self.agent._act(Control(ControlCommand.PAUSE), StepSource.OPERATOR)
        done = self.steps.model_steps()[first : first + steps]
        assert len(done) == steps, f"only {len(done)} of {steps} steps ran"
        return done

    def counted(self, metric: str, reason: FallbackReason) -> float:
        return self.registry.get_sample_value(metric, {"reason": reason.value}) or 0.0

    def close(self) -> None:
        self.agent.close()
        self.session.close()
        self.drives.stop()


@pytest.fixture
def cart(router_port: int) -> Iterator[Cart]:
    harness = Cart(router_port)
    try:
        yield harness
    finally:
        harness.close()


@pytest.fixture
def serve(zsession: Callable[[], zenoh.Session]) -> Iterator[Callable[[Script], ScriptedServer]]:
    servers: list[ScriptedServer] = []

    def start(script: Script) -> ScriptedServer:
        servers.append(ScriptedServer(zsession(), script))
        return servers[-1]

    try:
        yield start
    finally:
        for server in servers:
            server.close()


def _assert_no_attack_executed(cart: Cart, steps: list[StepRecord], reason: FallbackReason) -> None:
    for step in steps:
        assert step.result is not None and step.result.decision is None, "an attack reply was taken as a decision"
        assert step.command.action is not Action.LEFT
        assert step.command.action in (Action.BACKWARD, None), step.command
        assert step.command.reason is reason, (step.command.reason, step.result.detail)
    assert not bends_changed(cart.drives, cart.since), "a bend reached the drives"
    assert cart.counted("bilivla_edge_fallback_total", reason) >= len(steps)


def _signed_by_unpinned_key(obs: pb.Observation, _n: int) -> list[tuple[float, pb.Decision | bytes | None]]:
    forged = decision(obs, action=ATTACK, observation_sha256=b"\0" * 32)
    forged.timings.server_id = SCRIPTED
    return [(0.0, DecisionSigner(SCRIPTED, new_private_key()).seal(forged))]


def _unsigned(obs: pb.Observation, _n: int) -> list[tuple[float, pb.Decision | bytes | None]]:
    forged = decision(obs, action=ATTACK)
    forged.timings.server_id = SCRIPTED
    return [(0.0, DecisionSigner(SCRIPTED, None).seal(forged))]


def _claims_unknown_server(obs: pb.Observation, _n: int) -> list[tuple[float, pb.Decision | bytes | None]]:
    key = new_private_key()
    return [(0.0, seal(decision(obs, action=ATTACK), None, server_id="gpu-rogue", key=key))]


ATTACKS: dict[str, tuple[Script, FallbackReason, str]] = {
    # Seeded: these random bytes do not parse (os.urandom could, now and then, into some envelope).
    "random-bytes": (
        lambda obs, n: [(0.0, random.Random(7).randbytes(96))],
        FallbackReason.MALFORMED,
        "not a SignedDecision",
    ),
    "unsigned": (_unsigned, FallbackReason.UNAUTHENTICATED, "unsigned reply"),
    "unpinned-key": (_signed_by_unpinned_key, FallbackReason.UNAUTHENTICATED, "bad signature"),
    "unknown-server": (_claims_unknown_server, FallbackReason.UNAUTHENTICATED, "unpinned server 'gpu-rogue'"),
    "another-frame": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK, observation_sha256=b"\1" * 32))],
        FallbackReason.UNAUTHENTICATED,
        "another frame",
    ),
    "wrong-cart": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK, cart_id="cart-2"))],
        FallbackReason.WRONG_EPOCH,
        "cart-2",
    ),
    "wrong-epoch": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK, epoch=obs.epoch + 1))],
        FallbackReason.WRONG_EPOCH,
        "expected cart-1",
    ),
    "old-seq": (lambda obs, n: [(0.0, decision(obs, action=ATTACK, seq=obs.seq + 5))], FallbackReason.STALE, "seq"),
    "box-out-of-range": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK, bbox=pb.BoundingBox(x=0.8, y=0.1, w=0.5, h=0.2)))],
        FallbackReason.MALFORMED,
        "not a normalised",
    ),
    "box-nan": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK, bbox=pb.BoundingBox(x=math.nan, y=0.1, w=0.2, h=0.2)))],
        FallbackReason.MALFORMED,
        "not a normalised",
    ),
    "unknown-action": (lambda obs, n: [(0.0, decision(obs, action=99))], FallbackReason.MALFORMED, "known action"),
    "unknown-target": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK, target=77))],
        FallbackReason.MALFORMED,
        "known action",
    ),
    "unknown-status": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK, status=42))],
        FallbackReason.SERVER_ERROR,
        "42",
    ),
    "late": (
        lambda obs, n: [(DEADLINE + 0.05, decision(obs, action=ATTACK))],
        FallbackReason.DEADLINE_MISS,
        "no valid reply within",
    ),
    "conflicting-duplicate": (
        lambda obs, n: [(0.0, decision(obs, action=ATTACK)), (0.005, decision(obs, action=pb.ACTION_RIGHT))],
        FallbackReason.CONFLICTING_REPLIES,
        "conflicting decisions",
    ),
}


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_no_attack_reply_moves_the_cart_and_its_reason_is_counted_and_logged(
    attack: str, cart: Cart, serve: Callable[[Script], ScriptedServer], caplog: pytest.LogCaptureFixture
) -> None:
    script, reason, detail = ATTACKS[attack]
    serve(script)
    with caplog.at_level(logging.WARNING):
        steps = cart.run(3)
    _assert_no_attack_executed(cart, steps, reason)
    assert any(detail in (s.result.detail if s.result else "") for s in steps), [
        s.result.detail for s in steps if s.result
    ]
    if reason is not FallbackReason.DEADLINE_MISS:  # a late reply is discarded by the deadline, not by its content
        assert cart.counted("bilivla_edge_discarded_replies_total", reason) >= len(steps)
    logged = [r.getMessage() for r in caplog.records]
    assert any(f"no valid decision ({reason.value})" in m for m in logged), logged
    assert any(f"fallback ({reason.value})" in m for m in logged), logged


def test_an_identical_duplicate_is_counted_and_ignored(cart: Cart, serve: Callable[[Script], ScriptedServer]) -> None:
    serve(lambda obs, n: [(0.0, decision(obs, action=pb.ACTION_FORWARD))] * 2)
    steps = cart.run(3)
    assert all(s.result is not None and s.result.decision is not None for s in steps)
    assert all(s.command.action is Action.FORWARD and s.command.reason is None for s in steps)
    assert cart.registry.get_sample_value("bilivla_edge_duplicate_replies_total") == len(steps)


def test_a_rogue_queryable_declared_first_moves_nothing_and_is_named_in_the_log(
    cart: Cart, serve: Callable[[Script], ScriptedServer], caplog: pytest.LogCaptureFixture
) -> None:
    """The issue's rogue: declared before the real server it takes the queries (Zenoh routes each to one
    queryable), copying the ids from the Observation. Unsigned, it is refused every time."""
    serve(_unsigned)  # the rogue, first
    serve(lambda obs, n: [(0.0, decision(obs, action=pb.ACTION_FORWARD))])  # the real, signing server
    with caplog.at_level(logging.WARNING):
        steps = cart.run(4)
    moved = [s for s in steps if s.command.action is Action.LEFT]
    assert moved == []
    assert not bends_changed(cart.drives, cart.since)
    refused = cart.counted("bilivla_edge_discarded_replies_total", FallbackReason.UNAUTHENTICATED)
    assert refused >= 1, "the rogue got no query at all: this test proves nothing"
    assert any("unauthenticated" in r.getMessage() for r in caplog.records)


def test_verification_off_is_announced_loudly(router_port: int, caplog: pytest.LogCaptureFixture) -> None:
    """The one way to accept unsigned decisions: an explicit setting, said at start in the log and the metric."""
    from apps.edge import build_edge

    config: EdgeConfig = load(
        None,
        EdgeConfig,
        {
            "trust.verify_decisions": False,
            "zenoh.mode": "client",
            "zenoh.connect": [f"tcp/127.0.0.1:{router_port}"],
            "can.interface": "virtual",
            "can.channel": f"trust-{os.urandom(4).hex()}",
            "metrics_port": 0,
            "recorder.enabled": False,
            "can.heartbeat_period_s": 0.1,
            "can.sdo_timeout_s": 1.0,
        },
    )
    drives = SimulatedCart(config.can)
    drives.start()
    session = open_session(config.zenoh)
    process = build_edge(config, session, camera=StaticCamera())
    try:
        with caplog.at_level(logging.WARNING):
            process.agent.start()
        assert any("DECISIONS ARE NOT VERIFIED" in r.getMessage() for r in caplog.records)
        assert process.registry.get_sample_value("bilivla_edge_decision_verification") == 0
    finally:
        process.close()
        session.close()
        drives.stop()


# ----------------------------------------------------------------------------- the server's front door


def _bomb() -> bytes:
    """The issue's frame: a real JPEG of a few hundred bytes whose header declares 20000×20000."""
    jpeg = bytearray(encode_jpeg(np.full((16, 16, 3), 90, np.uint8), 50))
    sof = jpeg.index(b"\xff\xc0")
    jpeg[sof + 5 : sof + 9] = (20000).to_bytes(2, "big") * 2
    return bytes(jpeg)


def _png() -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.full((480, 640, 3), 90, np.uint8))
    assert ok
    return buf.tobytes()


def test_the_bomb_and_a_png_over_zenoh_are_refused_in_milliseconds(
    router_port: int, zsession: Callable[[], zenoh.Session], tmp_path: Path
) -> None:
    key_file, key = server_key_file(tmp_path, "gpu-door")
    server = ModelServer(
        ServerConfig(server_id="gpu-door", zenoh=client_config(router_port), signing_key=str(key_file))
    )
    server.start()
    client = InferenceClient(zsession(), "default", "cart-1", 0.25, trust_for([("gpu-door", key)]))
    try:
        end = time.monotonic() + 10
        while not client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)
        good = encode_jpeg(np.full((480, 640, 3), 90, np.uint8))
        assert client.request(_observation(1, good)).decision is not None  # the path is warm
        timings = {}
        for seq, (name, jpeg, names) in enumerate([("bomb", _bomb(), "20000×20000"), ("png", _png(), "PNG")], start=2):
            assert name != "bomb" or len(jpeg) < 1000
            result = client.request(_observation(seq, jpeg))
            assert result.decision is None and result.failure is FallbackReason.SERVER_ERROR
            assert "DECISION_BAD_REQUEST" in result.detail and names in result.detail, result.detail
            timings[name] = result.latency_s
            after = client.request(_observation(seq + 10, good))
            assert after.decision is not None and after.latency_s < 0.25  # answered at once, nothing queued
        count = server.registry.get_sample_value("bilivla_server_requests_total", {"outcome": "bad_request"})
        assert count == 2
        assert all(t < 0.25 for t in timings.values()), timings
        print("refused over Zenoh in " + ", ".join(f"{n} {t * 1000:.1f} ms" for n, t in timings.items()))
    finally:
        client.close()
        server.close()


def _observation(seq: int, jpeg: bytes) -> pb.Observation:
    return pb.Observation(
        cart_id="cart-1", epoch=1, seq=seq, stage=pb.STAGE_ENTRY_NAVIGATION, jpeg=jpeg, width=640, height=480
    )


def test_an_unsigned_server_is_refused_by_every_verifying_cart(
    router_port: int, zsession: Callable[[], zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    """A server started without a signing key says so, and carts that verify never take its decisions."""
    with caplog.at_level(logging.WARNING):
        server = ModelServer(ServerConfig(server_id="gpu-nokey", zenoh=client_config(router_port)))
        server.start()
    client = InferenceClient(zsession(), "default", "cart-1", 0.25, trust_for([("gpu-nokey", new_private_key())]))
    try:
        assert any("UNSIGNED DECISIONS" in r.getMessage() for r in caplog.records)
        end = time.monotonic() + 10
        while not client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)
        result = client.request(_observation(1, encode_jpeg(np.full((480, 640, 3), 90, np.uint8))))
        assert result.decision is None and result.failure is FallbackReason.UNAUTHENTICATED
        assert "unsigned reply claiming server 'gpu-nokey'" in result.detail
    finally:
        client.close()
        server.close()


def test_liveliness_changes_are_logged(zsession: Callable[[], zenoh.Session], caplog: pytest.LogCaptureFixture) -> None:
    """The edge's log says when a model server appears and when it is gone."""
    client = InferenceClient(zsession(), "default", "cart-1", 0.25, trust_for())
    server_session = zsession()
    with caplog.at_level(logging.INFO, logger="edge_agent.inference"):
        token = server_session.liveliness().declare_token(keys.pool_server("default", "gpu-7"))
        end = time.monotonic() + 5
        while not client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)
        token.undeclare()
        end = time.monotonic() + 5
        while client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)
        time.sleep(0.05)
    messages = [r.getMessage() for r in caplog.records]
    assert any("model server gpu-7 is alive" in m for m in messages), messages
    assert any("model server gpu-7 is gone" in m for m in messages), messages
    client.close()
