"""The inference client against real Zenoh queryables on loopback that misbehave on purpose."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from edge_agent.inference import InferenceClient
from protos import pb
from services import keys
from services.domain import Action, FallbackReason
from tests.sim_harness import decision

pytestmark = pytest.mark.timeout(60)

DEADLINE = 0.2


def _good(obs: pb.Observation, **changes: object) -> pb.Decision:
    return decision(obs, **changes)  # type: ignore[arg-type]


class FakeServer:
    """A real queryable on the pool whose replies are scripted per test; declares server liveliness."""

    def __init__(
        self,
        session: zenoh.Session,
        script: Callable[[pb.Observation], list[bytes | tuple[float, bytes]]],
        server_id: str = "fake",
    ) -> None:
        self.script = script
        self._queryable = session.declare_queryable(keys.infer("default"), self._on_query, complete=True)
        self._token = session.liveliness().declare_token(keys.alive_server(server_id))

    def _on_query(self, query: zenoh.Query) -> None:
        obs = pb.Observation.FromString(query.payload.to_bytes())
        key = query.key_expr

        def answer() -> None:
            for item in self.script(obs):
                delay, payload = item if isinstance(item, tuple) else (0.0, item)
                time.sleep(delay)
                query.reply(key, payload)
            query.drop()

        threading.Thread(target=answer, daemon=True).start()

    def close(self) -> None:
        self._token.undeclare()
        self._queryable.undeclare()


def _client(session: zenoh.Session) -> InferenceClient:
    client = InferenceClient(session, "default", "cart-1", DEADLINE)
    return client


def _wait_alive(client: InferenceClient) -> None:
    end = time.monotonic() + 5
    while not client.liveness.alive and time.monotonic() < end:
        time.sleep(0.01)
    assert client.liveness.alive


def _obs(seq: int = 5, epoch: int = 2) -> pb.Observation:
    return pb.Observation(cart_id="cart-1", epoch=epoch, seq=seq, stage=pb.STAGE_ENTRY_NAVIGATION, jpeg=b"x")


def test_no_server_fails_at_once(zsession) -> None:  # type: ignore[no-untyped-def]
    client = _client(zsession())
    start = time.monotonic()
    result = client.request(_obs())
    assert result.failure is FallbackReason.NO_SERVER
    assert time.monotonic() - start < 0.05
    client.close()


def test_valid_reply(zsession) -> None:  # type: ignore[no-untyped-def]
    server = FakeServer(zsession(), lambda obs: [_good(obs).SerializeToString()])
    client = _client(zsession())
    _wait_alive(client)
    result = client.request(_obs())
    assert result.failure is None and result.decision is not None
    assert result.decision.action is Action.FORWARD
    assert (result.decision.epoch, result.decision.seq) == (2, 5)
    assert result.latency_s < DEADLINE
    client.close()
    server.close()


@pytest.mark.parametrize(
    ("script", "reason"),
    [
        (lambda obs: [(0.4, _good(obs).SerializeToString())], FallbackReason.DEADLINE_MISS),  # late
        (lambda obs: [_good(obs, epoch=obs.epoch - 1).SerializeToString()], FallbackReason.WRONG_EPOCH),
        (lambda obs: [_good(obs, seq=obs.seq - 1).SerializeToString()], FallbackReason.STALE),
        (lambda obs: [_good(obs, cart_id="cart-9").SerializeToString()], FallbackReason.WRONG_EPOCH),
        (lambda obs: [os.urandom(64)], FallbackReason.MALFORMED),
        (lambda obs: [b"\xff" * 10], FallbackReason.MALFORMED),
        (lambda obs: [_good(obs, action=pb.ACTION_UNSPECIFIED).SerializeToString()], FallbackReason.MALFORMED),
        (
            lambda obs: [_good(obs, bbox=pb.BoundingBox(x=0.9, y=0.1, w=0.5, h=0.2)).SerializeToString()],
            FallbackReason.MALFORMED,
        ),
        (lambda obs: [_good(obs, model=pb.ModelRef()).SerializeToString()], FallbackReason.MALFORMED),
        (
            lambda obs: [_good(obs, status=pb.DECISION_FORMAT_FAILURE).SerializeToString()],
            FallbackReason.FORMAT_FAILURE,
        ),
        (lambda obs: [_good(obs, status=pb.DECISION_SERVER_ERROR).SerializeToString()], FallbackReason.SERVER_ERROR),
    ],
    ids=[
        "late",
        "wrong-epoch",
        "stale-seq",
        "other-cart",
        "random-bytes",
        "garbage",
        "no-action",
        "box-outside",
        "no-model",
        "format-failure",
        "server-error",
    ],
)
def test_bad_replies_are_failures(zsession, script, reason: FallbackReason) -> None:  # type: ignore[no-untyped-def]
    server = FakeServer(zsession(), script)
    client = _client(zsession())
    _wait_alive(client)
    start = time.monotonic()
    result = client.request(_obs())
    elapsed = time.monotonic() - start
    assert result.decision is None
    assert result.failure is reason
    assert elapsed <= DEADLINE + 0.05, "the client must never wait past its deadline"
    client.close()
    server.close()


def test_wrong_then_right_reply_is_accepted_and_counted(zsession) -> None:  # type: ignore[no-untyped-def]
    def script(obs: pb.Observation) -> list[bytes | tuple[float, bytes]]:
        return [
            _good(obs, epoch=obs.epoch + 7).SerializeToString(),
            os.urandom(20),
            _good(obs, action=pb.ACTION_LEFT).SerializeToString(),
            _good(obs, action=pb.ACTION_RIGHT).SerializeToString(),
        ]  # a duplicate: never seen

    server = FakeServer(zsession(), script)
    client = _client(zsession())
    _wait_alive(client)
    result = client.request(_obs())
    assert result.decision is not None and result.decision.action is Action.LEFT
    assert result.discarded[FallbackReason.WRONG_EPOCH] == 1
    assert result.discarded[FallbackReason.MALFORMED] == 1
    client.close()
    server.close()


def test_liveliness_tracks_server_death(zsession) -> None:  # type: ignore[no-untyped-def]
    server_session = zsession()
    server = FakeServer(server_session, lambda obs: [_good(obs).SerializeToString()], server_id="gpu-7")
    client = _client(zsession())
    _wait_alive(client)
    assert client.liveness.alive == {"gpu-7"}
    server.close()
    end = time.monotonic() + 5
    while client.liveness.alive and time.monotonic() < end:
        time.sleep(0.01)
    assert not client.liveness.alive
    start = time.monotonic()
    assert client.request(_obs()).failure is FallbackReason.NO_SERVER
    assert time.monotonic() - start < 0.01
    client.close()
