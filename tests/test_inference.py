"""The inference client against real Zenoh queryables on loopback that misbehave on purpose.

The scripted server signs what it sends like a model server (``tests.trust``); the attacks on that
signature are in tests/test_trust_boundary.py."""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from edge_agent.inference import InferenceClient
from protos import pb
from services.domain import Action, FallbackReason
from tests.sim_harness import PoolServer, decision
from tests.trust import seal, trust_for

pytestmark = pytest.mark.timeout(60)

DEADLINE = 0.2
# The retry tests need both queries to end within the budget, on a machine under any load: a first
# query that ends past 60 % of a 0.2 s deadline is not asked again (RETRY_MIN_BUDGET), by design.
RETRY_DEADLINE = 1.0


def _good(obs: pb.Observation, **changes: object) -> pb.Decision:
    return decision(obs, **changes)  # type: ignore[arg-type]


Reply = pb.Decision | bytes


class FakeServer:
    """A real queryable on the pool whose replies are scripted per test (a Decision is signed and names
    the query's Observation, bytes go as they are); declares server liveliness."""

    def __init__(
        self,
        session: zenoh.Session,
        script: Callable[[pb.Observation], list[Reply | tuple[float, Reply]]],
        server_id: str = "scripted",
    ) -> None:
        self.script = script
        self.queries = 0
        self._member = PoolServer(session, server_id, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        raw = query.payload.to_bytes()
        obs = pb.Observation.FromString(raw)
        key = query.key_expr
        self.queries += 1

        def answer() -> None:
            for item in self.script(obs):
                delay, reply = item if isinstance(item, tuple) else (0.0, item)
                time.sleep(delay)
                query.reply(key, seal(reply, raw) if isinstance(reply, pb.Decision) else reply)
            query.drop()

        threading.Thread(target=answer, daemon=True).start()

    def close(self) -> None:
        self._member.close()


def _client(session: zenoh.Session, deadline_s: float = DEADLINE) -> InferenceClient:
    return InferenceClient(session, "default", "cart-1", deadline_s, trust_for())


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
    server = FakeServer(zsession(), lambda obs: [_good(obs)])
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
        (lambda obs: [(0.4, _good(obs))], FallbackReason.DEADLINE_MISS),  # late
        (lambda obs: [_good(obs, epoch=obs.epoch - 1)], FallbackReason.WRONG_EPOCH),
        (lambda obs: [_good(obs, seq=obs.seq - 1)], FallbackReason.STALE),
        (lambda obs: [_good(obs, cart_id="cart-9")], FallbackReason.WRONG_EPOCH),
        (lambda obs: [random.Random(3).randbytes(64)], FallbackReason.MALFORMED),  # seeded: never parses
        (lambda obs: [b"\xff" * 10], FallbackReason.MALFORMED),
        (lambda obs: [_good(obs, action=pb.ACTION_UNSPECIFIED)], FallbackReason.MALFORMED),
        (
            lambda obs: [_good(obs, bbox=pb.BoundingBox(x=0.9, y=0.1, w=0.5, h=0.2))],
            FallbackReason.MALFORMED,
        ),
        (lambda obs: [_good(obs, model=pb.ModelRef())], FallbackReason.MALFORMED),
        (
            lambda obs: [_good(obs, status=pb.DECISION_FORMAT_FAILURE)],
            FallbackReason.FORMAT_FAILURE,
        ),
        (lambda obs: [_good(obs, status=pb.DECISION_SERVER_ERROR)], FallbackReason.SERVER_ERROR),
        (lambda obs: [_good(obs, status=pb.DECISION_BAD_REQUEST)], FallbackReason.SERVER_ERROR),
        (lambda obs: [_good(obs, status=pb.DECISION_DEADLINE_EXCEEDED)], FallbackReason.DEADLINE_MISS),
        # A status this edge does not know (a newer server's) is never taken for OK.
        (lambda obs: [_good(obs, status=42)], FallbackReason.SERVER_ERROR),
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
        "bad-request",
        "deadline-exceeded",
        "unknown-status",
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
    def script(obs: pb.Observation) -> list[Reply | tuple[float, Reply]]:
        return [_good(obs, epoch=obs.epoch + 7), os.urandom(20), _good(obs, action=pb.ACTION_LEFT)]

    server = FakeServer(zsession(), script)
    client = _client(zsession())
    _wait_alive(client)
    result = client.request(_obs())
    assert result.decision is not None and result.decision.action is Action.LEFT
    assert result.discarded[FallbackReason.WRONG_EPOCH] == 1
    assert result.discarded[FallbackReason.MALFORMED] == 1
    client.close()
    server.close()


def test_an_error_reply_is_counted_and_never_ends_the_wait_whatever_it_says(zsession) -> None:  # type: ignore[no-untyped-def]
    """Classification by the Decision's status, never by text: an error reply saying "Timeout" before the
    deadline is no deadline miss, and the signed answer after it is taken."""

    def answer(query: zenoh.Query) -> None:
        raw = query.payload.to_bytes()

        def later() -> None:
            query.reply_err(b"Timeout")
            time.sleep(0.02)
            query.reply(query.key_expr, seal(_good(pb.Observation.FromString(raw)), raw))
            query.drop()

        threading.Thread(target=later, daemon=True).start()

    member = PoolServer(zsession(), "scripted", answer)
    client = _client(zsession())
    _wait_alive(client)
    result = client.request(_obs())
    assert result.decision is not None, (result.failure, result.detail)
    assert result.discarded[FallbackReason.SERVER_ERROR] == 1
    client.close()
    member.close()


def test_a_query_that_ends_without_any_reply_is_sent_once_more_within_the_deadline(zsession) -> None:  # type: ignore[no-untyped-def]
    """What a reply dropped by congestion control looks like when its final gets through: zero replies.
    The client asks again while at least RETRY_MIN_BUDGET of the deadline is left."""
    server = FakeServer(zsession(), lambda obs: [] if server.queries == 1 else [_good(obs)])
    client = _client(zsession(), RETRY_DEADLINE)
    _wait_alive(client)
    result = client.request(_obs())
    assert result.decision is not None and result.retried
    assert server.queries == 2
    server.queries = 10  # from now on every query is answered at once: no retry
    again = client.request(_obs(seq=6))
    assert again.decision is not None and not again.retried
    client.close()
    server.close()


def test_no_reply_twice_is_no_server(zsession) -> None:  # type: ignore[no-untyped-def]
    server = FakeServer(zsession(), lambda obs: [])
    client = _client(zsession(), RETRY_DEADLINE)
    _wait_alive(client)
    result = client.request(_obs())
    assert result.failure is FallbackReason.NO_SERVER and result.retried
    assert "no queryable matched the pool (twice)" in result.detail
    assert server.queries == 2
    client.close()
    server.close()


def test_liveliness_tracks_server_death(zsession) -> None:  # type: ignore[no-untyped-def]
    server_session = zsession()
    server = FakeServer(server_session, lambda obs: [_good(obs)], server_id="gpu-7")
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


def test_the_edges_own_clock_ends_the_wait_not_zenohs_timer(zsession) -> None:  # type: ignore[no-untyped-def]
    """Zenoh's query stays open QUERY_CLEANUP_AFTER_S past the deadline; a reply inside that window
    still reaches the edge, but the edge's own clock has ended the step at the deadline: a miss, and the
    late decision is never taken."""
    from edge_agent.inference import QUERY_CLEANUP_AFTER_S

    late = DEADLINE + QUERY_CLEANUP_AFTER_S / 2
    server = FakeServer(zsession(), lambda obs: [(late, _good(obs, action=pb.ACTION_LEFT))])
    client = _client(zsession())
    _wait_alive(client)
    start = time.monotonic()
    result = client.request(_obs())
    elapsed = time.monotonic() - start
    assert result.decision is None and result.failure is FallbackReason.DEADLINE_MISS, result
    assert elapsed < late, f"waited {elapsed * 1000:.0f} ms: the reply at {late * 1000:.0f} ms ended it"
    assert elapsed <= DEADLINE + 0.05
    time.sleep(late - elapsed + 0.05)  # the late reply arrives into this request's own, finished queue
    again = client.request(_obs(seq=6))  # and never into the next request's
    assert again.decision is None and again.failure is FallbackReason.DEADLINE_MISS
    assert again.discarded[FallbackReason.STALE] == 0
    client.close()
    server.close()
