"""The Zenoh front end: the ``bilivla/infer/<pool>`` queryable and the server's liveliness token.

Each query's payload is an Observation; a payload that does not parse is answered with an error
reply at once (the edge counts it as malformed). Valid ones go to the engine, whose single reply
finalises the query.
"""

from __future__ import annotations

import logging

import zenoh
from google.protobuf.message import DecodeError

from model_server.engine import Engine
from protos import pb
from services import keys

log = logging.getLogger(__name__)


class ZenohFrontend:
    def __init__(self, session: zenoh.Session, engine: Engine, pool: str, server_id: str) -> None:
        self.engine = engine
        self._queryable = session.declare_queryable(keys.infer(pool), self._on_query, complete=True)
        self._token = session.liveliness().declare_token(keys.alive_server(server_id))

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload
        try:
            observation = pb.Observation.FromString(payload.to_bytes() if payload is not None else b"")
        except DecodeError:
            query.reply_err(b"payload is not a bilivla.v1.Observation")
            query.drop()
            self.engine.metrics.requests.labels(outcome="bad_request").inc()
            return
        key = query.key_expr

        def reply(decision: pb.Decision) -> None:
            try:
                # A reply inherits the query's priority and congestion control (DROP, set by the edge).
                query.reply(key, decision.SerializeToString(), express=True)
            finally:
                query.drop()

        self.engine.submit(observation, reply)

    def close(self) -> None:
        self._token.undeclare()
        self._queryable.undeclare()
