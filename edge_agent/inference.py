"""The edge's inference client: one Observation out to the pool server assigned to this cart
(``bilivla/infer/<pool>/<server>``, chosen by ``edge_agent.pool`` from the pool's liveliness), one valid
Decision back by the deadline, or a failure with its reason. Never a wait.

Hot-path rules (DESIGN §3, NOTES): the querier uses congestion control DROP, express and real-time
priority, so the request never blocks behind congested traffic; a query that matches no queryable
finalises at once with zero replies; the deadline is the edge's own: replies are handed from Zenoh's
thread to a queue the step thread waits on until the deadline on its monotonic clock (``Replies``), and
anything arriving after it is late. Zenoh's query timer only cleans up, ``QUERY_CLEANUP_AFTER_S`` later.

Every reply is judged by ``check_reply``, which does not care how it arrived: first the signature of a
pinned model server over the reply's bytes (``services.signing``; a missing, unknown or bad one is
``UNAUTHENTICATED``), then the echo of the outstanding (cart, epoch, seq) and of the sha256 of the very
Observation sent, then the Decision's *status* (never its text): a signed failure for this request
ends the wait at once (format failure, deadline exceeded, bad request or server error), and an OK
decision must be schema-valid (a known action and target, a finite normalised box, the model named)
and, when the cart pins versions, from an accepted version *and digest*. ``ReplyTally`` keeps the first
valid decision and keeps reading until the query ends or the deadline: an identical second decision
is counted and ignored; a different one makes the step ``CONFLICTING_REPLIES`` (the edge cannot know
which to trust). Everything discarded is counted by reason.

Zenoh drops a DROP message when its transmission queue stays full (see
``services.zenoh_session.REAL_TIME_QUEUE_BATCHES``): when a query ends with no reply at all while a
server is alive and at least ``RETRY_MIN_BUDGET`` of the deadline is left, the client asks once more.
"""

from __future__ import annotations

import logging
import math
import queue
import time
from collections import Counter
from dataclasses import dataclass, field

import zenoh

from edge_agent.config import EdgeConfig, parse_accepted_model
from edge_agent.pool import Members, server_for
from protos import pb
from services import keys
from services.domain import Action, Box, FallbackReason, Target
from services.signing import DecisionVerifier, observation_digest
from services.wire import PB_TO_ACTION, PB_TO_TARGET, box_from_pb

log = logging.getLogger(__name__)

# A query that ended without any reply is sent once more only while this share of the deadline is left.
RETRY_MIN_BUDGET = 0.4

# Zenoh's query timeout is the deadline plus this: its timer only cleans the query up, well after the
# edge's own clock has decided (the timer fired 1.5-2 ms late, and its reply queued behind other threads).
QUERY_CLEANUP_AFTER_S = 0.2

# How a signed failure status for this very request ends the step.
_STATUS_REASONS: dict[int, FallbackReason] = {
    pb.DECISION_FORMAT_FAILURE: FallbackReason.FORMAT_FAILURE,
    pb.DECISION_DEADLINE_EXCEEDED: FallbackReason.DEADLINE_MISS,
    pb.DECISION_SERVER_ERROR: FallbackReason.SERVER_ERROR,
    pb.DECISION_BAD_REQUEST: FallbackReason.SERVER_ERROR,
}

_STATUS_NAMES = frozenset(pb.DecisionStatus.values())

# When a step fails with discarded replies, the most telling of them names the failure.
_WORST_FIRST = (
    FallbackReason.UNAUTHENTICATED,
    FallbackReason.MALFORMED,
    FallbackReason.WRONG_EPOCH,
    FallbackReason.STALE,
    FallbackReason.FORMAT_FAILURE,
    FallbackReason.SERVER_ERROR,
    FallbackReason.UNACCEPTED_MODEL,
)


@dataclass(frozen=True, slots=True)
class ValidDecision:
    """A signed, schema-valid decision echoing the outstanding request."""

    epoch: int
    seq: int
    target: Target
    box: Box
    action: Action
    message: pb.Decision  # the decision as received, for the recorder and telemetry
    server_id: str = ""  # whose signature it carries ("" when verification is off and it had none)


@dataclass(frozen=True, slots=True)
class Request:
    """What a reply must echo: the outstanding request and the sha256 of the Observation as sent."""

    cart_id: str
    epoch: int
    seq: int
    observation_sha256: bytes


@dataclass(frozen=True, slots=True)
class DecisionTrust:
    """What a reply must prove: a pinned server's signature, and (when any are listed) an accepted
    model version with its digest (``"name/version"`` → digest)."""

    verifier: DecisionVerifier
    accept_models: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_config(cls, config: EdgeConfig) -> DecisionTrust:
        """The cart config's ``trust`` section and ``accept_models``. Raises ``ConfigError``."""
        verifier = DecisionVerifier(config.trust.pinned_keys(), verify=config.trust.verify_decisions)
        return cls(verifier, dict(parse_accepted_model(entry) for entry in config.accept_models))


@dataclass(frozen=True, slots=True)
class Checked:
    """One reply judged: a valid decision, or the reason it is not one. ``final``: the reply is a pinned
    server's answer to this very request saying there is no decision, so waiting longer is pointless."""

    decision: ValidDecision | None
    reason: FallbackReason | None = None
    detail: str = ""
    final: bool = False


def check_reply(payload: bytes, request: Request, trust: DecisionTrust) -> Checked:
    """Judge one reply payload (a ``SignedDecision``) for ``request``: signature first, then ids, the
    frame's digest, the status, the schema and the accepted models."""
    opened = trust.verifier.open(payload)
    if opened.decision is None:
        assert opened.reason is not None
        return Checked(None, opened.reason, opened.detail)
    message = opened.decision
    if message.cart_id != request.cart_id or message.epoch != request.epoch:
        detail = f"reply for {message.cart_id}/{message.epoch}, expected {request.cart_id}/{request.epoch}"
        return Checked(None, FallbackReason.WRONG_EPOCH, detail)
    if message.seq != request.seq:
        return Checked(None, FallbackReason.STALE, f"reply for seq {message.seq}, expected {request.seq}")
    if message.observation_sha256 != request.observation_sha256:
        return Checked(None, FallbackReason.UNAUTHENTICATED, "decision made for another frame than the one sent")
    if message.status != pb.DECISION_OK:
        failed = _STATUS_REASONS.get(message.status, FallbackReason.SERVER_ERROR)
        status = pb.DecisionStatus.Name(message.status) if message.status in _STATUS_NAMES else str(message.status)
        return Checked(None, failed, f"server {opened.server_id}: {status}: {message.error}", final=True)
    valid, invalid, detail = validate_decision(message, trust.accept_models)
    if invalid is not None:
        return Checked(None, invalid, detail, final=True)
    assert valid is not None
    return Checked(ValidDecision(request.epoch, request.seq, valid[0], valid[1], valid[2], message, opened.server_id))


def validate_decision(
    message: pb.Decision, accept_models: dict[str, str]
) -> tuple[tuple[Target, Box, Action] | None, FallbackReason | None, str]:
    """The output schema of an OK decision, and the accepted models (empty: any)."""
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
    if accept_models and accept_models.get(made_by) != message.model.digest:
        detail = (
            f"decision from {made_by}@{message.model.digest[:12]}; this cart accepts {', '.join(sorted(accept_models))}"
        )
        return None, FallbackReason.UNACCEPTED_MODEL, detail
    return (target, box, action), None, ""


def _same_decision(a: pb.Decision, b: pb.Decision) -> bool:
    """Whether two decisions for one request say the same (timings and raw text may differ)."""
    return (a.status, a.target, a.action, a.model.name, a.model.version, a.model.digest) == (
        b.status,
        b.target,
        b.action,
        b.model.name,
        b.model.version,
        b.model.digest,
    ) and box_from_pb(a.bbox) == box_from_pb(b.bbox)


@dataclass(slots=True)
class ReplyTally:
    """Every reply of one request: the first valid decision, duplicates, conflicts, discards."""

    decision: ValidDecision | None = None
    failure: FallbackReason | None = None  # a final reason (signed failure or conflict)
    discarded: Counter[FallbackReason] = field(default_factory=Counter)
    duplicates: int = 0
    details: list[str] = field(default_factory=list)
    replies: int = 0

    @property
    def finished(self) -> bool:
        """Nothing later can change the outcome."""
        return self.failure is not None

    def add(self, checked: Checked) -> None:
        self.replies += 1
        if checked.decision is None:
            assert checked.reason is not None
            self.discarded[checked.reason] += 1
            self.details.append(checked.detail)
            if checked.final and self.decision is None and self.failure is None:
                self.failure = checked.reason
            return
        if self.decision is None:
            self.decision = checked.decision
        elif _same_decision(self.decision.message, checked.decision.message):
            self.duplicates += 1
        else:
            self.discarded[FallbackReason.CONFLICTING_REPLIES] += 1
            self.details.append(
                f"conflicting decisions for seq {checked.decision.seq}: "
                f"{self.decision.action.value} from {self.decision.server_id or '?'}, "
                f"{checked.decision.action.value} from {checked.decision.server_id or '?'}"
            )
            self.failure = FallbackReason.CONFLICTING_REPLIES

    def failure_reason(self, fallback: FallbackReason) -> FallbackReason:
        """Why the step failed: a final reason, else the most telling discard, else ``fallback``."""
        if self.failure is not None:
            return self.failure
        return next((r for r in _WORST_FIRST if self.discarded[r]), fallback)


@dataclass(slots=True)
class InferenceResult:
    decision: ValidDecision | None
    failure: FallbackReason | None
    latency_s: float
    discarded: Counter[FallbackReason] = field(default_factory=Counter)
    detail: str = ""
    started_mono: float = 0.0  # when the request went out, edge monotonic clock
    duplicates: int = 0  # identical second decisions, counted and ignored
    retried: bool = False  # the query ended without any reply and was sent once more


_QUERY_END = object()  # what ``Replies.next`` returns once the query has finalised


class Replies:
    """The replies of one query, handed by Zenoh's own thread (``indirect=False``: no Python thread in
    between) to a queue that the step thread waits on with a timeout of its own clock. So the deadline is
    ours: Zenoh's query timer fires 1.5–2 ms after it, and reading Zenoh's FIFO channel could only block
    until that timer's reply (measured: a fallback 16.7 ms after the deadline at p99 that way). The end of
    the query (Zenoh drops the handler) is ``_QUERY_END``. Each query has its own ``Replies``: a reply to an
    earlier one can only land in that one's queue, which nobody reads any more."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()

    def handler(self) -> zenoh.handlers.Callback[zenoh.Reply]:
        # SimpleQueue.put never blocks and never raises: nothing can stall or be swallowed on Zenoh's thread.
        return zenoh.handlers.Callback(self._queue.put, self._ended, indirect=False)

    def _ended(self) -> None:
        self._queue.put(_QUERY_END)

    def next(self, deadline: float) -> object | None:
        """The next reply or ``_QUERY_END``; None once ``deadline`` (monotonic) has passed."""
        left = deadline - time.monotonic()
        try:
            return self._queue.get_nowait() if left <= 0 else self._queue.get(timeout=left)
        except queue.Empty:
            return None


class ServerLiveness:
    """Which model servers of the pool are alive, from their pool tokens
    (``bilivla/alive/pool/<pool>/server/*``); every change is logged, so the edge's log says when a
    server was lost."""

    def __init__(self, session: zenoh.Session, pool: str) -> None:
        self._members = Members(session, keys.pool_servers(pool), self._logged)

    @staticmethod
    def _logged(kind: zenoh.SampleKind, server: str, alive: frozenset[str]) -> None:
        if kind == zenoh.SampleKind.PUT:
            log.info("model server %s is alive (alive: %s)", server, ", ".join(sorted(alive)))
        else:
            log.warning("model server %s is gone (alive: %s)", server, ", ".join(sorted(alive)) or "none")

    @property
    def alive(self) -> frozenset[str]:
        return self._members.members

    def close(self) -> None:
        self._members.close()


class InferenceClient:
    """Sends Observations to the pool server assigned to this cart (``edge_agent.pool``) and returns the
    first valid Decision by the deadline."""

    def __init__(
        self, session: zenoh.Session, pool: str, cart_id: str, deadline_s: float, trust: DecisionTrust
    ) -> None:
        self.cart_id = cart_id
        self.pool = pool
        self.deadline_s = deadline_s
        self.trust = trust
        self.liveness = ServerLiveness(session, pool)
        self.carts = Members(session, keys.pool_carts(pool))
        self._session = session
        self._token = session.liveliness().declare_token(keys.pool_cart(pool, cart_id))
        self._queriers: dict[str, zenoh.Querier] = {}
        self._serving: str | None = None  # the server of the last request, to log a move once

    def assigned(self, exclude: frozenset[str] = frozenset()) -> str | None:
        """The pool server that carries this cart in the current membership view (``exclude``: servers
        left out of it, e.g. one that just went silent)."""
        return server_for(self.cart_id, self.carts.members, self.liveness.alive - exclude)

    def _querier(self, server: str) -> zenoh.Querier:
        querier = self._queriers.get(server)
        if querier is None:
            # The deadline is the edge's own wait (``Replies.next``); Zenoh's timer ends the query later.
            querier = self._session.declare_querier(
                keys.infer(self.pool, server),
                target=zenoh.QueryTarget.ALL,  # one key, one server: nothing to choose between
                # Every reply as it arrives: consolidation would hold replies back until the query ends
                # and merge duplicates, hiding exactly what the client must see and count.
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.deadline_s + QUERY_CLEANUP_AFTER_S,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME,
                express=True,
            )
            self._queriers[server] = querier
        return querier

    def _ask(self, server: str, payload: bytes) -> Replies:
        # A retry goes through the same querier: its timeout only cleans the query up (the deadline is
        # ``Replies.next``'s), so it needs no shorter timeout of its own.
        replies = Replies()
        self._querier(server).get(payload=payload, handler=replies.handler())
        return replies

    def _note_move(self, server: str) -> None:
        if server != self._serving:
            log.info(
                "cart %s: pool %r assigns it to server %s (was %s; %d servers, %d carts in view)",
                self.cart_id,
                self.pool,
                server,
                self._serving or "none",
                len(self.liveness.alive),
                len(self.carts.members | {self.cart_id}),
            )
            self._serving = server

    def request(self, observation: pb.Observation) -> InferenceResult:
        """Blocks at most ``deadline_s`` on the edge's own clock. Never raises for a failed
        request: the result says why."""
        start = time.monotonic()
        deadline = start + self.deadline_s
        server = self.assigned()
        if server is None:
            return InferenceResult(
                None, FallbackReason.NO_SERVER, 0.0, detail="no model server is alive", started_mono=start
            )
        self._note_move(server)
        observation.deadline_s = self.deadline_s
        payload = observation.SerializeToString()
        replies = self._ask(server, payload)
        # Hashed while the request is on its way: the replies must name exactly this frame.
        request = Request(self.cart_id, observation.epoch, observation.seq, observation_digest(payload))
        tally = ReplyTally()
        finalised = self._read(replies, request, tally, deadline)
        retried = False
        asked = [server]
        left = deadline - time.monotonic()
        if finalised and tally.replies == 0 and left >= RETRY_MIN_BUDGET * self.deadline_s:
            # Nothing came back, not even an error: the query or its reply was dropped on the way, the
            # server just died (its liveliness "gone" may not be here yet) or the routes are settling.
            # Once more while the budget allows, to the cart's server in the view without the silent one
            # when there is another (any server of the pool can answer any cart).
            retry_to = self.assigned(exclude=frozenset({server})) or self.assigned()
            if retry_to is not None:
                retried = True
                asked.append(retry_to)
                replies = self._ask(retry_to, payload)
                finalised = self._read(replies, request, tally, deadline)
        latency = time.monotonic() - start
        if tally.decision is not None and tally.failure is None:
            return InferenceResult(tally.decision, None, latency, tally.discarded, "", start, tally.duplicates, retried)
        if tally.replies == 0 and finalised:
            tally.details.append(
                "no queryable matched the pool" + (" (twice)" if retried else "") + f" (asked {', then '.join(asked)})"
            )
            reason = FallbackReason.NO_SERVER
        else:
            reason = tally.failure_reason(FallbackReason.DEADLINE_MISS)
        if not tally.details:
            tally.details.append(f"no valid reply within {self.deadline_s * 1000:.0f} ms")
        detail = "; ".join(d for d in tally.details[-3:] if d)
        return InferenceResult(None, reason, latency, tally.discarded, detail, start, tally.duplicates, retried)

    def _read(self, replies: Replies, request: Request, tally: ReplyTally, deadline: float) -> bool:
        """Feed ``tally`` until the query ends (True), the deadline passes or the outcome is final (False).
        The deadline is this thread's own wait on the edge's monotonic clock, not Zenoh's query timer."""
        while True:
            reply = replies.next(deadline)
            if reply is None:  # the deadline, by our clock
                return False
            if reply is _QUERY_END:  # the query finalised: every matching queryable has answered
                return True
            assert isinstance(reply, zenoh.Reply)
            if time.monotonic() > deadline:
                # Handed over just as the deadline passed: late, whatever it says.
                if reply.ok is not None:
                    tally.discarded[FallbackReason.DEADLINE_MISS] += 1
                    tally.details.append("reply arrived after the deadline")
                return False
            if reply.ok is None:
                # An error reply is no signed Decision: counted, never trusted to end the wait.
                tally.replies += 1
                tally.discarded[FallbackReason.SERVER_ERROR] += 1
                tally.details.append("an error reply (not a signed decision)")
                continue
            tally.add(check_reply(reply.ok.payload.to_bytes(), request, self.trust))
            if tally.finished:
                return False

    def close(self) -> None:
        for querier in self._queriers.values():
            querier.undeclare()
        self._queriers.clear()
        self._token.undeclare()
        self.carts.close()
        self.liveness.close()
