"""The edge's inference client: one Observation out on ``bilivla/infer/<pool>``, one valid Decision
back by the deadline, or a failure with its reason. Never a wait.

Hot-path rules (DESIGN §3, NOTES): the querier uses congestion control DROP, express and real-time
priority, so the request never blocks behind congested traffic; a query that matches no queryable
finalises at once with zero replies, which is ``NO_SERVER`` immediately; the querier's timeout is the
decision deadline, and anything arriving after the deadline on the edge's monotonic clock is late
whatever Zenoh's timer says. A reply that does not echo the outstanding
(cart, epoch, seq), that does not parse, or that is not schema-valid is discarded and counted, and the
client keeps waiting for the right one until the deadline.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import zenoh
from google.protobuf.message import DecodeError

from protos import pb
from services import keys
from services.domain import Action, Box, FallbackReason, Target
from services.wire import PB_TO_ACTION, PB_TO_TARGET, box_from_pb

# Failures that a reply echoing the outstanding (epoch, seq) reports about that request itself.
_FINAL_FOR_REQUEST = frozenset(
    {
        FallbackReason.FORMAT_FAILURE,
        FallbackReason.SERVER_ERROR,
        FallbackReason.DEADLINE_MISS,
        FallbackReason.MALFORMED,
        FallbackReason.UNACCEPTED_MODEL,
    }
)


@dataclass(frozen=True, slots=True)
class ValidDecision:
    """A schema-valid decision echoing the outstanding request."""

    epoch: int
    seq: int
    target: Target
    box: Box
    action: Action
    message: pb.Decision  # the decision as received, for the recorder and telemetry


@dataclass(slots=True)
class InferenceResult:
    decision: ValidDecision | None
    failure: FallbackReason | None
    latency_s: float
    discarded: Counter[FallbackReason] = field(default_factory=Counter)
    detail: str = ""
    started_mono: float = 0.0  # when the request went out, edge monotonic clock


class ServerLiveness:
    """Which model servers are alive, from their liveliness tokens (``bilivla/alive/server/*``)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(keys.ALIVE_SERVERS, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        server = keys.last_segment(str(sample.key_expr))
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(server)
            else:
                self._alive.discard(server)

    @property
    def alive(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._alive)

    def close(self) -> None:
        self._subscriber.undeclare()


def validate_decision(
    message: pb.Decision, cart_id: str, epoch: int, seq: int, accepted: frozenset[str] = frozenset()
) -> tuple[ValidDecision | None, FallbackReason | None, str]:
    """Check a decoded Decision against the outstanding request and the output schema, and, when
    ``accepted`` is not empty, that the model version ("name/version") that made it is one of those."""
    if message.cart_id != cart_id or message.epoch != epoch:
        return (
            None,
            FallbackReason.WRONG_EPOCH,
            f"reply for {message.cart_id}/{message.epoch}, expected {cart_id}/{epoch}",
        )
    if message.seq != seq:
        return None, FallbackReason.STALE, f"reply for seq {message.seq}, expected {seq}"
    if message.status == pb.DECISION_FORMAT_FAILURE:
        return None, FallbackReason.FORMAT_FAILURE, message.error or "model output did not parse"
    if message.status == pb.DECISION_DEADLINE_EXCEEDED:
        return None, FallbackReason.DEADLINE_MISS, "server dropped the request: deadline passed"
    if message.status != pb.DECISION_OK:
        return None, FallbackReason.SERVER_ERROR, message.error or f"server status {message.status}"
    action = PB_TO_ACTION.get(message.action)
    target = PB_TO_TARGET.get(message.target)
    box = box_from_pb(message.bbox)
    if action is None or target is None or not message.HasField("bbox"):
        return None, FallbackReason.MALFORMED, "decision lacks a known action, target or box"
    if not all(math.isfinite(v) for v in (box.x, box.y, box.w, box.h)) or not box.is_valid():
        return None, FallbackReason.MALFORMED, f"box {box} is not a normalised [x, y, w, h]"
    if not message.model.name or not message.model.version:
        return None, FallbackReason.MALFORMED, "decision does not name the model version that made it"
    made_by = f"{message.model.name}/{message.model.version}"
    if accepted and made_by not in accepted:
        return (
            None,
            FallbackReason.UNACCEPTED_MODEL,
            f"decision from {made_by}; this cart accepts {', '.join(sorted(accepted))}",
        )
    return ValidDecision(epoch, seq, target, box, action, message), None, ""


class InferenceClient:
    """Sends Observations to the pool and returns the first valid Decision by the deadline."""

    def __init__(
        self,
        session: zenoh.Session,
        pool: str,
        cart_id: str,
        deadline_s: float,
        accept_models: Iterable[str] = (),
    ) -> None:
        self.cart_id = cart_id
        self.deadline_s = deadline_s
        self.accept_models = frozenset(accept_models)
        self.liveness = ServerLiveness(session)
        # The query's timeout is the decision deadline: at it Zenoh ends the query with a timeout
        # reply (measured here: 1.5–2 ms late), which is the deadline miss.
        self._querier = session.declare_querier(
            keys.infer(pool),
            target=zenoh.QueryTarget.BEST_MATCHING,
            # Every reply as it arrives: consolidation would hold replies back until the query ends
            # and merge duplicates, hiding exactly what the client must see and count.
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=deadline_s,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )

    def request(self, observation: pb.Observation) -> InferenceResult:
        """Blocks at most ``deadline_s`` (plus Zenoh's timer, ~2 ms). Never raises for a failed
        request: the result says why."""
        start = time.monotonic()
        deadline = start + self.deadline_s
        if not self.liveness.alive:
            return InferenceResult(
                None, FallbackReason.NO_SERVER, 0.0, detail="no model server is alive", started_mono=start
            )
        observation.deadline_s = self.deadline_s
        # A FIFO channel read in this thread: measured here, about twice as fast as a Python
        # callback handing replies to a queue (0.27 vs 0.47 ms p50 for a 37 kB frame via a router).
        replies = self._querier.get(payload=observation.SerializeToString())
        discarded: Counter[FallbackReason] = Counter()
        details: list[str] = []
        count = 0
        while True:
            try:
                reply = replies.recv()
            except zenoh.ZError:  # the query finalised: every matching queryable has answered
                if count == 0:
                    details.append("no queryable matched the pool")
                    return self._failed(FallbackReason.NO_SERVER, start, discarded, details)
                return self._failed(FallbackReason.DEADLINE_MISS, start, discarded, details)
            count += 1
            if time.monotonic() > deadline:
                # Zenoh's timer fires a little after ours: whatever arrives past the deadline is late.
                if reply.ok is not None:
                    discarded[FallbackReason.DEADLINE_MISS] += 1
                    details.append("reply arrived after the deadline")
                return self._failed(FallbackReason.DEADLINE_MISS, start, discarded, details)
            if reply.ok is None:
                err = reply.err
                text = err.payload.to_string() if err is not None else "error reply"
                if "timeout" in text.lower():
                    return self._failed(FallbackReason.DEADLINE_MISS, start, discarded, details)
                discarded[FallbackReason.SERVER_ERROR] += 1
                details.append(text)
                continue
            try:
                message = pb.Decision.FromString(reply.ok.payload.to_bytes())
            except DecodeError:
                discarded[FallbackReason.MALFORMED] += 1
                details.append("reply is not a Decision")
                continue
            valid, invalid, detail = validate_decision(
                message, self.cart_id, observation.epoch, observation.seq, self.accept_models
            )
            if valid is not None:
                return InferenceResult(valid, None, time.monotonic() - start, discarded, started_mono=start)
            assert invalid is not None
            discarded[invalid] += 1
            details.append(detail)
            if invalid in _FINAL_FOR_REQUEST:
                # The server answered this very request and said it has no decision: do not wait.
                return self._failed(invalid, start, discarded, details)

    @staticmethod
    def _failed(
        reason: FallbackReason, start: float, discarded: Counter[FallbackReason], details: list[str]
    ) -> InferenceResult:
        # A bogus reply is the more telling cause than the deadline it made us miss.
        worst = next(
            (
                r
                for r in (
                    FallbackReason.MALFORMED,
                    FallbackReason.WRONG_EPOCH,
                    FallbackReason.STALE,
                    FallbackReason.FORMAT_FAILURE,
                    FallbackReason.SERVER_ERROR,
                    FallbackReason.UNACCEPTED_MODEL,
                )
                if discarded[r]
            ),
            reason,
        )
        return InferenceResult(None, worst, time.monotonic() - start, discarded, "; ".join(details[-3:]), start)

    def close(self) -> None:
        self._querier.undeclare()
        self.liveness.close()
