"""The Zenoh front end: this server's queryable of the pool, ``bilivla/infer/<pool>/<server>``, and its
liveliness tokens: ``bilivla/alive/server/<id>`` (the server is up) and
``bilivla/alive/pool/<pool>/server/<id>`` (it takes carts of the pool: ``edge_agent.pool`` assigns them).

Each query's payload is an Observation; a payload that does not parse is answered with an error
reply at once (the edge counts it as a server error and keeps waiting for a signed answer). Valid
ones go to the engine, which checks the frame before it queues it (``model_server.frame_check``) and
answers exactly once; that reply finalises the query. Every reply is a ``SignedDecision``
(``services.signing``): the Decision names the sha256 of the Observation payload it answers and is
signed with the server's key, so an edge can tell this server's answer to this very frame from
anything else on the network.
"""

from __future__ import annotations

import logging
import threading

import zenoh
from google.protobuf.message import DecodeError

from model_server.engine import Engine, Outcome
from protos import pb
from services import keys
from services.signing import DecisionSigner, observation_digest

log = logging.getLogger(__name__)


class ZenohFrontend:
    def __init__(
        self, session: zenoh.Session, engine: Engine, pool: str, server_id: str, signer: DecisionSigner
    ) -> None:
        self.engine = engine
        self.signer = signer
        # Queries are read from Zenoh's FIFO channel by our own thread rather than taken in a Python
        # callback on Zenoh's runtime thread: measured here, the channel hand-off is about twice as fast.
        self._queryable = session.declare_queryable(keys.infer(pool, server_id), complete=True)
        # The pool token last: a cart assigned to this server finds its queryable declared.
        self._tokens = [
            session.liveliness().declare_token(keys.alive_server(server_id)),
            session.liveliness().declare_token(keys.pool_server(pool, server_id)),
        ]
        # Read from the handler, not the queryable, so that undeclare() can close it under recv().
        self._channel = self._queryable.handler
        self._thread = threading.Thread(target=self._receive, name="zenoh-frontend", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while True:
            try:
                query = self._channel.recv()
            except zenoh.ZError:  # undeclared: the channel is closed
                return
            try:
                self._on_query(query)
            except Exception:
                log.exception("could not take a query")

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            observation = pb.Observation.FromString(payload)
        except DecodeError:
            query.reply_err(b"payload is not a bilivla.v1.Observation")
            query.drop()
            self.engine.metrics.requests.labels(outcome=Outcome.BAD_REQUEST.value).inc()
            return
        key = query.key_expr
        digest = observation_digest(payload)

        def reply(decision: pb.Decision) -> None:
            decision.observation_sha256 = digest
            try:
                # A reply inherits the query's priority and congestion control (DROP, set by the edge).
                query.reply(key, self.signer.seal(decision), express=True)
            finally:
                query.drop()

        self.engine.submit(observation, reply)

    def close(self) -> None:
        for token in reversed(self._tokens):  # carts move away before the queryable goes
            token.undeclare()
        self._queryable.undeclare()
        self._thread.join(timeout=2.0)
