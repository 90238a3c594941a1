"""The engine: one request queue that every front end feeds, micro-batched across carts.

``submit`` checks each request at once, before it is queued: a known stage, and a frame that passes
``model_server.frame_check`` (a JPEG by its magic bytes, within the byte and pixel limits read from its
header); anything else is answered ``DECISION_BAD_REQUEST`` with the limit named, in the caller's
thread, so no bad frame ever occupies the worker.

A worker thread takes the oldest request, gathers what else is already queued or arrives within
``batch_window_s`` (0 by default: batches form while the backend is busy; up to ``max_batch_size``)
or, without a window, waits at most ``cohort_wait_s`` (2 ms) for the carts of the previous batch to
resubmit (closed-loop carts would otherwise alternate between two half-size batches), decodes the
JPEGs, runs the backend on the batch and answers each with a Decision that names the model and
carries the server's own timings.

Deadlines are kept on this host's monotonic clock: a request's deadline is its receipt time plus the
``deadline_s`` budget the edge put in the Observation, so no clock is compared across hosts. The
worker checks it between the stages of a batch: a request expired before its JPEG is decoded or
before the backend runs is answered ``DECISION_DEADLINE_EXCEEDED`` without that work
(``outcome="deadline_exceeded"``); one whose answer is ready only after its deadline is answered
``DECISION_DEADLINE_EXCEEDED`` too, never OK (``outcome="late"``). What one request can cost the
worker is thus bounded by the pixel limit (decoding) and one backend call.

Model versions: the worker reads the active backend (and the shadow, if any) once per batch, so
``swap`` is atomic between batches: a batch already taken finishes on the version it started with,
and every Decision names the version that computed it. ``release`` waits until no batch uses a
backend (before it is unloaded). A shadow backend runs on the same live requests after their replies
are sent; its results are only compared (``ShadowTally``), never returned.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from model_server.backends.base import GREEDY, Backend, BackendRequest, BackendResult, Sampling
from model_server.frame_check import FrameLimits, FrameRefused, check_frame
from model_server.metrics import ServerMetrics
from model_server.shadow import ShadowTally
from protos import pb
from services.codec import CodecError, decode_jpeg
from services.domain import Stage
from services.wire import PB_TO_STAGE, TARGET_TO_PB, action_to_pb, box_to_pb

log = logging.getLogger(__name__)

ReplyFn = Callable[[pb.Decision], None]
TextFn = Callable[[str], None]


class Outcome(enum.StrEnum):
    """How the engine answered a request: the ``outcome`` label of ``bilivla_server_requests_total``."""

    OK = "ok"
    FORMAT_FAILURE = "format_failure"
    DEADLINE_EXCEEDED = "deadline_exceeded"  # expired before the backend ran on it
    LATE = "late"  # the backend's answer was ready only after the deadline: answered DEADLINE_EXCEEDED
    SUPERSEDED = "superseded"  # a newer frame of the same cart replaced it in the queue
    OVERLOADED = "overloaded"
    CANCELLED = "cancelled"  # the server stopped
    BAD_REQUEST = "bad_request"
    ERROR = "error"  # the backend failed


@dataclass(frozen=True, slots=True)
class RequestOptions:
    """What an HTTP request may ask beyond an Observation: a loaded version other than the active one,
    sampling, a token limit, the text as it is decoded. Carts never set these (their requests run greedy
    on the active version, and their decision comes whole)."""

    backend: Backend | None = None
    sampling: Sampling = GREEDY
    max_tokens: int | None = None
    # Called from the engine's thread with each new piece of the completion's text while the backend decodes
    # (``BackendRequest.on_text``), before ``reply``; an exception in it is logged, never stops the batch.
    on_text: TextFn | None = None


@dataclass(slots=True)
class _Pending:
    observation: pb.Observation
    reply: ReplyFn
    received: float
    deadline: float
    options: RequestOptions | None = None


class Engine:
    """Queue → micro-batch → backend → one reply per request.

    At most one request per cart waits in the queue: a newer frame from the same cart replaces the
    queued older one, which is answered at once as superseded (the edge has moved on to the new one
    anyway). The queue is bounded (``max_queue``): past it a request is refused at once as overloaded
    rather than left to age. ``stop()`` answers everything still queued.
    """

    def __init__(
        self,
        backend: Backend,
        server_id: str,
        metrics: ServerMetrics,
        max_batch_size: int = 8,
        batch_window_s: float = 0.0,
        max_queue: int = 64,
        cohort_wait_s: float = 0.002,
        frame_limits: FrameLimits | None = None,
    ) -> None:
        self._backend = backend
        self.frame_limits = frame_limits if frame_limits is not None else FrameLimits()
        self._shadow: Backend | None = None
        self._in_use: set[int] = set()  # id() of the backends the batch in flight uses
        self.shadow_tally: ShadowTally | None = None
        self.server_id = server_id
        self.metrics = metrics
        self.max_batch_size = max_batch_size
        self.batch_window_s = batch_window_s
        self.max_queue = max_queue
        self.cohort_wait_s = cohort_wait_s
        self._last_carts: set[str] = set()  # the carts of the batch before: they are about to resubmit
        # Insertion-ordered: the oldest waiting cart first. Keyed by cart: one waiting request each.
        self._waiting: dict[str, _Pending] = {}
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None

    @property
    def backend(self) -> Backend:
        """The active backend (what the next batch will run on)."""
        with self._cond:
            return self._backend

    @property
    def shadow(self) -> Backend | None:
        with self._cond:
            return self._shadow

    def swap(self, backend: Backend) -> Backend:
        """Make ``backend`` (loaded and warmed up) the active one from the next batch on; returns the
        old one. A batch in flight finishes on the old one."""
        with self._cond:
            old, self._backend = self._backend, backend
            if self._shadow is backend:
                self._shadow, self.shadow_tally = None, None
        self._export_model()
        return old

    def set_shadow(self, backend: Backend | None) -> None:
        """Run ``backend`` on every live batch after the active one's replies (None: stop); new tally."""
        with self._cond:
            self._shadow = backend
            self.shadow_tally = ShadowTally(backend.model) if backend is not None else None

    def release(self, backend: Backend, timeout_s: float = 30.0) -> bool:
        """Wait until no batch in flight uses ``backend``; False if it is still in use after the timeout."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while id(backend) in self._in_use:
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
        return True

    def _export_model(self) -> None:
        model = self.backend.model
        self.metrics.model_info.info({"name": model.name, "version": model.version, "digest": model.digest})

    def start(self) -> None:
        """Start the worker; the backend is loaded by now, so the model it names is final."""
        self._export_model()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="engine", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Finish the batch in flight, answer every queued request as cancelled, stop the worker."""
        with self._cond:
            self._stopping = True
            cancelled = list(self._waiting.values())
            self._waiting.clear()
            self._cond.notify_all()
        for item in cancelled:
            self._answer(item, pb.DECISION_SERVER_ERROR, "server shutting down", Outcome.CANCELLED)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def submit(self, observation: pb.Observation, reply: ReplyFn, options: RequestOptions | None = None) -> None:
        """Queue one request; ``reply`` is called exactly once (from the engine thread, or at once
        from the caller's thread when the request is refused or supersedes nothing can take). A batch
        holds requests for one backend: ``options.backend``'s wait for a batch of their own."""
        now = time.monotonic()
        budget = observation.deadline_s if observation.deadline_s > 0 else 1.0
        item = _Pending(observation, reply, now, now + budget, options)
        bad = self._bad_request(observation)
        if bad:
            self._answer(item, pb.DECISION_BAD_REQUEST, bad, Outcome.BAD_REQUEST)
            return
        refused = superseded = None
        with self._cond:
            if self._stopping:
                refused = (item, "server shutting down", Outcome.CANCELLED)
            else:
                superseded = self._waiting.pop(observation.cart_id, None)
                if superseded is None and len(self._waiting) >= self.max_queue:
                    refused = (item, f"server overloaded: {self.max_queue} requests already queued", Outcome.OVERLOADED)
                else:
                    self._waiting[observation.cart_id] = item
                    self._cond.notify()
        if superseded is not None:
            self._answer(superseded, pb.DECISION_DEADLINE_EXCEEDED, "superseded by a newer frame", Outcome.SUPERSEDED)
        if refused is not None:
            self._answer(refused[0], pb.DECISION_SERVER_ERROR, refused[1], refused[2])

    def _bad_request(self, observation: pb.Observation) -> str:
        """Why ``observation`` cannot be served at all ("" when it can): checked before it is queued."""
        if observation.stage not in PB_TO_STAGE:
            return "observation has no known stage"
        try:
            check_frame(observation.jpeg, self.frame_limits)
        except FrameRefused as exc:
            return str(exc)
        return ""

    @property
    def queued(self) -> int:
        with self._cond:
            return len(self._waiting)

    def _take_batch(self) -> tuple[list[_Pending], Backend, Backend | None] | None:
        with self._cond:
            while not self._waiting and not self._stopping:
                self._cond.wait()
            if self._stopping and not self._waiting:
                return None
            if self.batch_window_s > 0 and len(self._waiting) < self.max_batch_size:
                end = time.monotonic() + self.batch_window_s
                while len(self._waiting) < self.max_batch_size and not self._stopping:
                    remaining = end - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
            elif self.cohort_wait_s > 0 and len(self._waiting) < self.max_batch_size:
                # The carts just answered usually resubmit within a millisecond or two: wait that long
                # (at most) for them rather than start a half-empty batch and leave them to the next one.
                end = time.monotonic() + self.cohort_wait_s
                while (
                    self._last_carts - self._waiting.keys()
                    and len(self._waiting) < self.max_batch_size
                    and not self._stopping
                ):
                    remaining = end - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
            if not self._waiting:  # stop() answered and cleared the queue while this waited
                return None
            oldest = next(iter(self._waiting.values()))
            chosen = oldest.options.backend if oldest.options is not None else None
            backend = chosen if chosen is not None else self._backend
            carts = [c for c, item in self._waiting.items() if self._backend_of(item) is backend]
            carts = carts[: self.max_batch_size]
            self._last_carts = set(carts)
            shadow = self._shadow if chosen is None else None  # the shadow compares on carts' requests
            self._in_use = {id(backend)} | ({id(shadow)} if shadow is not None else set())
            return [self._waiting.pop(cart) for cart in carts], backend, shadow

    def _backend_of(self, item: _Pending) -> Backend:
        chosen = item.options.backend if item.options is not None else None
        return chosen if chosen is not None else self._backend

    def _run(self) -> None:
        while True:
            taken = self._take_batch()
            if taken is None:
                return
            batch, backend, shadow = taken
            try:
                if batch:
                    self._serve(batch, backend, shadow)
            finally:
                with self._cond:
                    self._in_use = set()
                    self._cond.notify_all()

    def _serve(self, batch: list[_Pending], backend: Backend, shadow: Backend | None) -> None:
        start = time.monotonic()
        decoded: list[tuple[_Pending, BackendRequest]] = []
        for item in batch:
            if time.monotonic() >= item.deadline:  # checked before each decode: decoding takes time too
                self._expired(item, "deadline passed before inference")
                continue
            try:
                image = decode_jpeg(item.observation.jpeg)
            except CodecError as exc:
                self._answer(item, pb.DECISION_BAD_REQUEST, str(exc), Outcome.BAD_REQUEST)
                continue
            options = item.options or RequestOptions()
            o = item.observation
            request = BackendRequest(
                image,
                Stage(PB_TO_STAGE[o.stage]),
                o.instruction,
                options.sampling,
                options.max_tokens,
                _guarded(options.on_text, o.cart_id),
                cart_id=o.cart_id,
                capture_mono_ns=o.capture_mono_ns,
                frame_id=o.frame_id,
            )
            decoded.append((item, request))
        preprocessed = time.monotonic()
        live: list[tuple[_Pending, BackendRequest]] = []
        for item, request in decoded:  # the decoding of the others may have used up a budget
            if preprocessed >= item.deadline:
                self._expired(item, "deadline passed while the batch's frames were decoded")
            else:
                live.append((item, request))
        if not live:
            return
        try:
            results = backend.infer_batch([request for _, request in live])
        except Exception as exc:  # the backend cannot serve: every request gets an explicit error
            log.exception("backend %s failed on a batch of %d", backend.name, len(live))
            for item, _ in live:
                self._answer(item, pb.DECISION_SERVER_ERROR, f"backend error: {exc}", Outcome.ERROR)
            return
        done = time.monotonic()
        self.metrics.inference_time.observe(done - preprocessed)
        self.metrics.batch_size.observe(len(live))
        first = results[0].stats if results else None
        if first is not None and first.forward_passes:
            self.metrics.prefill_time.observe(first.prefill_s)
            self.metrics.decode_time.observe(first.decode_s)
        for (item, _), result in zip(live, results, strict=True):
            stats = result.stats
            timings = pb.ServerTimings(
                server_id=self.server_id,
                queue_s=start - item.received,
                preprocess_s=preprocessed - start + stats.preprocess_s,
                inference_s=done - preprocessed,
                batch_size=len(live),
                prefill_s=stats.prefill_s,
                decode_s=stats.decode_s,
                forward_passes=stats.forward_passes,
                prompt_tokens=stats.prompt_tokens,
                generated_tokens=stats.generated_tokens,
            )
            # The first free token's logits come out of the prefill; without a model, out of the call.
            first_token = preprocessed + stats.preprocess_s + stats.prefill_s if stats.forward_passes else done
            self.metrics.time_to_first_token.observe(first_token - item.received)
            if stats.forward_passes:
                self.metrics.forward_passes.observe(stats.forward_passes)
            self.metrics.prompt_tokens.inc(stats.prompt_tokens)
            self.metrics.generation_tokens.inc(stats.generated_tokens)
            self._answer_result(item, result, timings, backend)
        if shadow is not None:
            self._run_shadow(shadow, live, results)

    def _run_shadow(
        self, shadow: Backend, live: list[tuple[_Pending, BackendRequest]], results: list[BackendResult]
    ) -> None:
        tally = self.shadow_tally
        try:  # the shadow's text is compared, never streamed to the requests' callers
            shadowed = shadow.infer_batch([dataclasses.replace(request, on_text=None) for _, request in live])
        except Exception:
            log.exception("shadow backend %s failed on a batch of %d", shadow.name, len(live))
            shadowed = None
        if tally is not None and tally.model == shadow.model:
            tally.add(results, shadowed)

    def _decision(self, item: _Pending, backend: Backend | None = None) -> pb.Decision:
        model = (backend or self.backend).model
        obs = item.observation
        return pb.Decision(
            cart_id=obs.cart_id,
            epoch=obs.epoch,
            seq=obs.seq,
            model=pb.ModelRef(name=model.name, version=model.version, digest=model.digest),
        )

    def _expired(self, item: _Pending, why: str) -> None:
        budget = item.deadline - item.received
        self._answer(
            item, pb.DECISION_DEADLINE_EXCEEDED, f"{why} (budget {budget * 1000:.0f} ms)", Outcome.DEADLINE_EXCEEDED
        )

    def _answer(self, item: _Pending, status: pb.DecisionStatus, error: str, outcome: Outcome) -> None:
        decision = self._decision(item)
        decision.status = status
        decision.error = error
        decision.timings.server_id = self.server_id
        self._send(item, decision, outcome)

    def _answer_result(
        self, item: _Pending, result: BackendResult, timings: pb.ServerTimings, backend: Backend
    ) -> None:
        decision = self._decision(item, backend)
        decision.raw_output = result.raw_output
        if time.monotonic() >= item.deadline:  # the answer is ready, but too late to be of any use
            decision.status = pb.DECISION_DEADLINE_EXCEEDED
            budget = item.deadline - item.received
            decision.error = f"the answer was ready after the deadline (budget {budget * 1000:.0f} ms)"
            outcome = Outcome.LATE
        elif result.ok and result.target is not None and result.box is not None and result.action is not None:
            decision.status = pb.DECISION_OK
            decision.target = TARGET_TO_PB[result.target]
            decision.bbox.CopyFrom(box_to_pb(result.box))
            decision.action = action_to_pb(result.action)
            outcome = Outcome.OK
        else:
            decision.status = pb.DECISION_FORMAT_FAILURE
            decision.error = result.error or "model output did not parse under the decision schema"
            outcome = Outcome.FORMAT_FAILURE
            self.metrics.format_failures.inc()
        timings.total_s = time.monotonic() - item.received
        decision.timings.CopyFrom(timings)
        self._send(item, decision, outcome)

    def _send(self, item: _Pending, decision: pb.Decision, outcome: Outcome) -> None:
        self.metrics.requests.labels(outcome=outcome.value).inc()
        self.metrics.e2e_latency.observe(time.monotonic() - item.received)
        if decision.timings.queue_s:
            self.metrics.queue_time.observe(decision.timings.queue_s)
        try:
            item.reply(decision)
        except Exception:  # a front end that cannot deliver must not stop the engine
            log.exception("could not deliver the decision for %s/%d", decision.cart_id, decision.seq)


def _guarded(on_text: TextFn | None, cart: str) -> TextFn | None:
    """``on_text`` such that a front end that cannot deliver a piece of text (its caller gone, its loop
    closed) logs it once and stops streaming that request, leaving the batch, and every other request in
    it, to go on."""
    if on_text is None:
        return None
    failed = False

    def deliver(text: str) -> None:
        nonlocal failed
        if failed:
            return
        try:
            on_text(text)
        except Exception:
            failed = True
            log.exception("could not stream text for %s: no more of it is sent", cart)

    return deliver
