"""The engine and its Zenoh front end, with a scripted backend (a real fake, not a mock)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from edge_agent.inference import InferenceClient
from model_server.backends.base import Backend, BackendRequest, BackendResult, ModelInfo
from model_server.engine import Engine, RequestOptions, _Pending
from model_server.metrics import ServerMetrics
from model_server.zenoh_frontend import ZenohFrontend
from protos import pb
from services.codec import encode_jpeg
from services.domain import Action, Box, FallbackReason, Target
from services.signing import DecisionSigner, new_private_key
from tests.trust import server_key_file, trust_for
from tests.waiting import wait_for

pytestmark = pytest.mark.timeout(60)


class ScriptedBackend(Backend):
    name = "scripted"

    def __init__(self, delay_s: float = 0.0, fail_every: int = 0, shape: tuple[int, ...] = (48, 64, 3)) -> None:
        self.shape = shape
        self.delay_s = delay_s
        self.fail_every = fail_every
        self.batches: list[int] = []
        self.calls = 0

    @property
    def model(self) -> ModelInfo:
        return ModelInfo("scripted", "3", "c0ffee")

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        self.batches.append(len(requests))
        time.sleep(self.delay_s)
        out = []
        for request in requests:
            self.calls += 1
            if self.fail_every and self.calls % self.fail_every == 0:
                out.append(BackendResult(ok=False, raw_output="{garbage", error="unterminated object"))
            else:
                assert request.image.shape == self.shape
                out.append(
                    BackendResult(
                        ok=True,
                        target=Target.LUMEN,
                        box=Box(0.1, 0.2, 0.3, 0.4),
                        action=Action.RIGHT_DOWN,
                        raw_output="{}",
                    )
                )
        return out


def _observation(seq: int, deadline_s: float = 0.5, cart_id: str = "cart-1") -> pb.Observation:
    jpeg = encode_jpeg(np.full((48, 64, 3), 120, np.uint8))
    return pb.Observation(
        cart_id=cart_id,
        epoch=1,
        seq=seq,
        stage=pb.STAGE_LUMEN_TRAVERSAL,
        jpeg=jpeg,
        width=64,
        height=48,
        deadline_s=deadline_s,
    )


def _wait_taken(engine: Engine) -> None:
    """Until the worker has taken everything queued (the backend is then busy with it)."""
    end = time.monotonic() + 5
    while engine.queued and time.monotonic() < end:
        time.sleep(0.001)
    assert engine.queued == 0


def _engine(backend: Backend, registry: CollectorRegistry, **kwargs: object) -> Engine:
    engine = Engine(backend, "gpu-1", ServerMetrics(registry), **kwargs)  # type: ignore[arg-type]
    engine.start()
    return engine


def test_engine_answers_and_names_the_model() -> None:
    registry = CollectorRegistry()
    engine = _engine(ScriptedBackend(), registry)
    got: list[pb.Decision] = []
    done = threading.Event()
    engine.submit(_observation(4), lambda d: (got.append(d), done.set()))
    assert done.wait(5)
    decision = got[0]
    assert decision.status == pb.DECISION_OK
    assert (decision.cart_id, decision.epoch, decision.seq) == ("cart-1", 1, 4)
    assert decision.action == pb.ACTION_RIGHT_DOWN and decision.target == pb.TARGET_LUMEN
    assert (decision.model.name, decision.model.version, decision.model.digest) == ("scripted", "3", "c0ffee")
    assert decision.timings.server_id == "gpu-1" and decision.timings.total_s > 0
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "ok"}) == 1
    assert (
        registry.get_sample_value("bilivla_server_model_info", {"name": "scripted", "version": "3", "digest": "c0ffee"})
        == 1
    )
    engine.stop()


def test_engine_batches_across_carts_and_drops_expired() -> None:
    registry = CollectorRegistry()
    backend = ScriptedBackend(delay_s=0.1)
    engine = _engine(backend, registry, max_batch_size=8, batch_window_s=0.01)
    got: dict[int, pb.Decision] = {}
    lock = threading.Lock()

    def reply(d: pb.Decision) -> None:
        with lock:
            got[d.seq] = d

    engine.submit(_observation(0, cart_id="first"), reply)  # occupies the backend for 100 ms
    _wait_taken(engine)
    for seq in range(1, 6):
        engine.submit(_observation(seq, cart_id=f"other-{seq}"), reply)
    engine.submit(_observation(99, deadline_s=0.03, cart_id="cart-99"), reply)  # expires during the first batch
    end = time.monotonic() + 5
    while len(got) < 7 and time.monotonic() < end:
        time.sleep(0.01)
    assert len(got) == 7
    assert got[99].status == pb.DECISION_DEADLINE_EXCEEDED
    assert all(got[s].status == pb.DECISION_OK for s in range(6))
    assert max(backend.batches) >= 5, f"requests were not batched: {backend.batches}"
    assert backend.calls == 6, "no compute may be spent on an expired request"
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "deadline_exceeded"}) == 1
    engine.stop()


def test_format_failure_and_bad_jpeg_are_explicit() -> None:
    registry = CollectorRegistry()
    engine = _engine(ScriptedBackend(fail_every=1), registry)
    got: list[pb.Decision] = []
    engine.submit(_observation(1), got.append)
    bad = _observation(2, cart_id="cart-2")  # another cart: the same one would supersede seq 1
    bad.jpeg = b"not a jpeg"
    engine.submit(bad, got.append)
    end = time.monotonic() + 5
    while len(got) < 2 and time.monotonic() < end:
        time.sleep(0.01)
    by_seq = {d.seq: d for d in got}
    assert by_seq[1].status == pb.DECISION_FORMAT_FAILURE and by_seq[1].raw_output == "{garbage"
    assert by_seq[2].status == pb.DECISION_BAD_REQUEST and "not a JPEG" in by_seq[2].error
    engine.stop()


def test_over_zenoh_end_to_end(zsession) -> None:  # type: ignore[no-untyped-def]
    registry = CollectorRegistry()
    engine = _engine(ScriptedBackend(), registry)
    key = new_private_key()
    frontend = ZenohFrontend(zsession(), engine, "default", "gpu-1", DecisionSigner("gpu-1", key))
    client = InferenceClient(zsession(), "default", "cart-1", 0.2, trust_for([("gpu-1", key)]))
    end = time.monotonic() + 5
    while not client.liveness.alive and time.monotonic() < end:
        time.sleep(0.01)
    results = [client.request(_observation(seq)) for seq in range(1, 21)]
    assert all(r.decision is not None for r in results), [r.failure for r in results]
    assert results[-1].decision is not None and results[-1].decision.action is Action.RIGHT_DOWN
    # A payload that is not an Observation gets an error reply, which the client counts as malformed.
    session = zsession()
    replies = list(session.get("bilivla/infer/default/gpu-1", payload=b"\x00\x01garbage", timeout=2))
    assert len(replies) == 1 and replies[0].err is not None
    frontend.close()
    end = time.monotonic() + 5
    while client.liveness.alive and time.monotonic() < end:
        time.sleep(0.01)
    assert client.request(_observation(30)).failure is FallbackReason.NO_SERVER
    client.close()
    engine.stop()


def test_server_exports_metrics_over_http(zsession, router_port: int, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import httpx

    from model_server.config import ServerConfig
    from model_server.server import ModelServer
    from services.processes import free_port
    from services.zenoh_session import client_config

    port = free_port()
    key_file, key = server_key_file(tmp_path, "gpu-m")
    config = ServerConfig(
        server_id="gpu-m", http_port=port, zenoh=client_config(router_port), signing_key=str(key_file)
    )
    server = ModelServer(config)
    server.start()
    try:
        client = InferenceClient(zsession(), "default", "cart-1", 0.5, trust_for([("gpu-m", key)]))
        end = time.monotonic() + 5
        while not client.liveness.alive and time.monotonic() < end:
            time.sleep(0.01)
        observation = _observation(1)
        observation.jpeg = encode_jpeg(np.full((480, 640, 3), 90, np.uint8))
        assert client.request(observation).decision is not None
        text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
        assert 'bilivla_server_requests_total{outcome="ok"} 1.0' in text
        assert "bilivla_server_e2e_request_latency_seconds_bucket" in text
        assert 'bilivla_server_model_info{digest="' in text and 'name="reference-detector"' in text
        client.close()
    finally:
        server.close()


def test_a_newer_frame_replaces_the_queued_one_of_the_same_cart() -> None:
    registry = CollectorRegistry()
    backend = ScriptedBackend(delay_s=0.1)
    engine = _engine(backend, registry)
    got: dict[int, pb.Decision] = {}
    engine.submit(_observation(1, cart_id="cart-a"), lambda d: got.__setitem__(d.seq, d))  # in flight
    _wait_taken(engine)
    engine.submit(_observation(2, cart_id="cart-b"), lambda d: got.__setitem__(d.seq, d))  # queued
    engine.submit(_observation(3, cart_id="cart-b"), lambda d: got.__setitem__(d.seq, d))  # replaces 2
    assert got[2].status == pb.DECISION_DEADLINE_EXCEEDED and "superseded" in got[2].error
    end = time.monotonic() + 5
    while len(got) < 3 and time.monotonic() < end:
        time.sleep(0.01)
    assert got[1].status == pb.DECISION_OK and got[3].status == pb.DECISION_OK
    assert backend.calls == 2, "the superseded frame must cost no compute"
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "superseded"}) == 1
    engine.stop()


def test_a_full_queue_refuses_at_once_and_stop_cancels_the_queue() -> None:
    registry = CollectorRegistry()
    engine = _engine(ScriptedBackend(delay_s=0.2), registry, max_queue=2)
    got: dict[str, pb.Decision] = {}
    lock = threading.Lock()

    def reply(d: pb.Decision) -> None:
        with lock:
            got[d.cart_id] = d

    engine.submit(_observation(1, cart_id="c0"), reply)  # in flight
    _wait_taken(engine)
    for cart in ("c1", "c2", "c3"):
        engine.submit(_observation(1, cart_id=cart), reply)
    assert got["c3"].status == pb.DECISION_SERVER_ERROR and "overloaded" in got["c3"].error
    assert engine.queued == 2
    engine.stop()
    assert {got[c].error for c in ("c1", "c2")} == {"server shutting down"}
    assert got["c0"].status == pb.DECISION_OK, "the batch in flight finishes"
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "cancelled"}) == 2


class GatedBackend(ScriptedBackend):
    """Loads only when ``gate`` is set; counts warm-up requests; can fail every inference."""

    def __init__(self, broken: bool = False) -> None:
        super().__init__()
        self.gate = threading.Event()
        self.broken = broken
        self.seen: list[tuple[tuple[int, ...], str]] = []

    def load(self) -> None:
        assert self.gate.wait(10)

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        if self.broken:
            raise RuntimeError("CUDA error: device-side assert triggered")
        self.seen += [(r.image.shape, r.stage.value) for r in requests]
        return [BackendResult(ok=True, target=Target.PAPILLA, box=Box(0, 0, 1, 1), action=Action.STOP)] * len(requests)


def _server(backend: Backend, router_port: int, port: int):  # type: ignore[no-untyped-def]
    from model_server.config import ServerConfig
    from model_server.server import ModelServer
    from services.zenoh_session import client_config

    return ModelServer(ServerConfig(server_id="gpu-r", http_port=port, zenoh=client_config(router_port)), backend)


def test_ready_only_after_the_model_is_loaded_and_warmed_up(router_port: int) -> None:
    import httpx

    from services.processes import free_port

    port = free_port()
    backend = GatedBackend()
    server = _server(backend, router_port, port)
    starting = threading.Thread(target=server.start)
    starting.start()
    try:
        end = time.monotonic() + 10
        while time.monotonic() < end:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/health", timeout=1)
                break
            except httpx.TransportError:
                time.sleep(0.02)
        assert health.status_code == 200  # alive while loading
        loading = httpx.get(f"http://127.0.0.1:{port}/ready", timeout=1)
        assert loading.status_code == 503 and loading.json()["status"] == "loading"
        assert backend.seen == []
        backend.gate.set()
        starting.join(10)
        ready = httpx.get(f"http://127.0.0.1:{port}/ready", timeout=1)
        assert ready.status_code == 200 and ready.json()["status"] == "ready"
        # Warm-up: one synthetic 640×480 frame per stage, before any request is served.
        assert backend.seen == [((480, 640, 3), "entry"), ((480, 640, 3), "lumen"), ((480, 640, 3), "calculus")]
        assert server.warm_up_s > 0
        assert server.registry.get_sample_value("bilivla_server_requests_total", {"outcome": "ok"}) is None
    finally:
        backend.gate.set()
        starting.join(10)
        server.close()


def test_a_failed_warm_up_stops_the_start_and_frees_the_port(router_port: int) -> None:
    import socket

    from model_server.backends.base import BackendError
    from services.processes import free_port

    port = free_port()
    backend = GatedBackend(broken=True)
    backend.gate.set()
    server = _server(backend, router_port, port)
    with pytest.raises(BackendError, match="warm-up on a entry frame failed: CUDA error"):
        server.start()
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
        pass


def test_decisions_carry_the_backends_costs_and_metrics_count_them() -> None:
    from model_server.backends.base import InferenceStats

    class CostedBackend(ScriptedBackend):
        def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
            stats = InferenceStats(
                preprocess_s=0.004, prefill_s=0.02, decode_s=0.01, forward_passes=12, prompt_tokens=400
            )
            results = super().infer_batch(requests)  # sleeps as long as the costs it reports
            return [replace(r, stats=replace(stats, generated_tokens=36)) for r in results]

    registry = CollectorRegistry()
    engine = _engine(CostedBackend(delay_s=0.035), registry)
    got: list[pb.Decision] = []
    engine.submit(_observation(1), got.append)
    end = time.monotonic() + 5
    while not got and time.monotonic() < end:
        time.sleep(0.005)
    engine.stop()
    timings = got[0].timings
    assert (timings.forward_passes, timings.prompt_tokens, timings.generated_tokens) == (12, 400, 36)
    assert timings.prefill_s == pytest.approx(0.02) and timings.decode_s == pytest.approx(0.01)
    assert timings.preprocess_s >= 0.004  # JPEG decode + the backend's processor
    assert timings.total_s >= timings.queue_s + timings.inference_s
    sample = registry.get_sample_value
    assert sample("bilivla_server_prompt_tokens_total") == 400
    assert sample("bilivla_server_generation_tokens_total") == 36
    assert sample("bilivla_server_forward_passes_per_decision_sum") == 12
    assert sample("bilivla_server_time_to_first_token_seconds_count") == 1
    # The first token comes out of the prefill: before the end of the request, after its prefill.
    ttft = sample("bilivla_server_time_to_first_token_seconds_sum")
    assert ttft is not None and 0.024 <= ttft < timings.total_s
    assert sample("bilivla_server_request_prefill_time_seconds_sum") == pytest.approx(0.02)
    assert sample("bilivla_server_format_failures_total") == 0


def test_format_failures_are_counted() -> None:
    registry = CollectorRegistry()
    engine = _engine(ScriptedBackend(fail_every=1), registry)
    got: list[pb.Decision] = []
    engine.submit(_observation(1), got.append)
    end = time.monotonic() + 5
    while not got and time.monotonic() < end:
        time.sleep(0.005)
    engine.stop()
    assert got[0].status == pb.DECISION_FORMAT_FAILURE
    assert registry.get_sample_value("bilivla_server_format_failures_total") == 1


def test_closed_loop_carts_are_batched_together() -> None:
    """Two carts that resubmit shortly after each answer share a batch: the engine waits (bounded)
    for the carts of the previous batch instead of starting a half-empty one."""
    registry = CollectorRegistry()
    backend = ScriptedBackend(delay_s=0.01)
    engine = _engine(backend, registry, cohort_wait_s=0.05)
    answered: list[pb.Decision] = []
    done = threading.Event()

    def reply(decision: pb.Decision) -> None:
        answered.append(decision)
        if len(answered) >= 20:
            done.set()
            return
        resubmit = threading.Timer(
            0.002, engine.submit, (_observation(decision.seq + 2, cart_id=decision.cart_id), reply)
        )
        resubmit.start()

    engine.submit(_observation(1, cart_id="cart-a"), reply)
    engine.submit(_observation(2, cart_id="cart-b"), reply)
    assert done.wait(10)
    served = list(answered[:20])
    engine.stop()  # a resubmitted request still queued is answered "shutting down": not one of the 20
    assert all(d.status == pb.DECISION_OK for d in served), [d.status for d in served]
    # After the 20th answer the other cart's resubmitted request may already be in a batch being served:
    # stop() lets that batch finish (CI at stop 22: seq 21 answered OK in a batch of 2); one still queued
    # is answered "shutting down". Never more than the one batch in flight.
    late = answered[20:]
    assert all(d.status in (pb.DECISION_OK, pb.DECISION_SERVER_ERROR) for d in late), late
    assert sum(d.status == pb.DECISION_OK for d in late) <= 2, late
    assert backend.batches[1:10] == [2] * 9, backend.batches


def test_stop_during_the_cohort_wait_ends_the_worker_cleanly() -> None:
    """stop() while the worker waits for the previous batch's carts: the queued request is answered
    "shutting down" and the worker ends without an exception (it used to die in StopIteration)."""
    errors: list[BaseException | None] = []
    hook = threading.excepthook
    threading.excepthook = lambda args: errors.append(args.exc_value)
    try:
        engine = Engine(ScriptedBackend(), "gpu-1", ServerMetrics(CollectorRegistry()), cohort_wait_s=5.0)
        first: list[pb.Decision] = []
        # Both queued before the worker starts, so that they are one batch: submitted to a running
        # worker, cart-a was sometimes taken alone, and cart-b then waited the whole 5 s cohort wait
        # for it (CI at stop 22: "timed out after 5 s waiting for the first two decisions").
        engine.submit(_observation(1, cart_id="cart-a"), first.append)
        engine.submit(_observation(2, cart_id="cart-b"), first.append)
        engine.start()
        wait_for(lambda: len(first) == 2, 5, "the first two decisions")
        assert engine._last_carts == {"cart-a", "cart-b"}
        queued: list[pb.Decision] = []
        engine.submit(_observation(3, cart_id="cart-a"), queued.append)
        time.sleep(0.2)  # the worker now waits (up to 5 s) for the other cart of the last batch
        assert queued == []
        started = time.monotonic()
        engine.stop()
        assert time.monotonic() - started < 2.0  # the worker ended at once, not by the join's timeout
        assert [d.status for d in queued] == [pb.DECISION_SERVER_ERROR] and "shutting down" in queued[0].error
        assert errors == []
    finally:
        threading.excepthook = hook


class SpeakingBackend(ScriptedBackend):
    """Sends each request's text in two pieces through ``on_text`` before its result, as a decoder does."""

    def __init__(self, version: str) -> None:
        super().__init__()
        self.version = version

    @property
    def model(self) -> ModelInfo:
        return ModelInfo("speaking", self.version, "d1ce")

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        for request in requests:
            if request.on_text is not None:
                request.on_text("{")
                request.on_text(f"{self.version}}}")
        return super().infer_batch(requests)


def test_text_streams_to_its_request_only_from_the_active_version_and_a_failing_sink_stops_nothing(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A request's text callback hears its own pieces, before its decision, from the version that answers;
    the shadow's text goes nowhere; a callback that raises is logged once and its batch goes on."""
    registry = CollectorRegistry()
    active, shadow = SpeakingBackend("1"), SpeakingBackend("2")
    engine = _engine(active, registry)
    engine.set_shadow(shadow)
    events: list[tuple[str, str]] = []
    answered = threading.Semaphore(0)

    def broken(_text: str) -> None:
        raise RuntimeError("the HTTP loop is closed")

    def reply(cart: str) -> Callable[[pb.Decision], None]:
        return lambda decision: (events.append((cart, f"decision {decision.status}")), answered.release())

    with caplog.at_level(logging.ERROR, logger="model_server.engine"):
        for cart, sink in (("cart-s", lambda text: events.append(("cart-s", text))), ("cart-b", broken)):
            engine.submit(_observation(1, 2.0, cart), reply(cart), RequestOptions(on_text=sink))
        assert answered.acquire(timeout=5) and answered.acquire(timeout=5)
        end = time.monotonic() + 5
        while shadow.calls < 2 and time.monotonic() < end:  # the shadow runs after the replies
            time.sleep(0.01)
        engine.stop()
    assert shadow.calls == 2
    assert [text for cart, text in events if cart == "cart-s"] == ["{", "1}", f"decision {pb.DECISION_OK}"]
    assert [text for cart, text in events if cart == "cart-b"] == [f"decision {pb.DECISION_OK}"]
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "ok"}) == 2
    assert [r.getMessage() for r in caplog.records] == ["could not stream text for cart-b: no more of it is sent"]


def _frame_with_header(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header is rewritten to declare width × height (a decompression bomb)."""
    jpeg = bytearray(encode_jpeg(np.full((8, 8, 3), 100, np.uint8)))
    sof = jpeg.index(b"\xff\xc0")
    jpeg[sof + 5 : sof + 7] = height.to_bytes(2, "big")
    jpeg[sof + 7 : sof + 9] = width.to_bytes(2, "big")
    return bytes(jpeg)


def _png() -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((48, 64, 3), np.uint8))
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize(
    ("jpeg", "stage", "names"),
    [
        (_frame_with_header(20000, 20000), pb.STAGE_LUMEN_TRAVERSAL, "20000×20000 pixels"),
        (b"", pb.STAGE_LUMEN_TRAVERSAL, "empty"),
        (b"\xff\xd8" + b"\x00" * 600, pb.STAGE_LUMEN_TRAVERSAL, "corrupt"),
        (encode_jpeg(np.full((48, 64, 3), 120, np.uint8))[:-2], pb.STAGE_LUMEN_TRAVERSAL, "truncated"),
        (b"\xff\xd8" + b"\x01" * (5 * 1024 * 1024), pb.STAGE_LUMEN_TRAVERSAL, "max_frame_bytes"),
        (encode_jpeg(np.full((48, 64, 3), 120, np.uint8)), pb.STAGE_UNSPECIFIED, "no known stage"),
    ],
    ids=["bomb", "empty", "corrupt-header", "truncated", "too-many-bytes", "no-stage"],
)
def test_a_bad_request_is_refused_at_once_before_any_decoding(jpeg: bytes, stage: int, names: str) -> None:
    """The engine's one check (model_server/frame_check.py) runs in ``submit``: the reply comes before
    ``submit`` returns, names the limit, and the backend never sees the request."""
    registry = CollectorRegistry()
    backend = ScriptedBackend()
    engine = _engine(backend, registry)
    observation = _observation(1)
    observation.jpeg, observation.stage = jpeg, stage  # type: ignore[assignment]
    got: list[pb.Decision] = []
    started = time.perf_counter()
    engine.submit(observation, got.append)
    elapsed = time.perf_counter() - started
    assert len(got) == 1 and got[0].status == pb.DECISION_BAD_REQUEST
    assert names in got[0].error, got[0].error
    assert elapsed < 0.05, f"refusing took {elapsed * 1000:.1f} ms"
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "bad_request"}) == 1
    # The next good frame is answered at once, as if nothing had happened.
    done = threading.Event()
    engine.submit(_observation(2), lambda d: (got.append(d), done.set()))
    assert done.wait(5) and got[1].status == pb.DECISION_OK
    assert backend.calls == 1
    engine.stop()


def test_a_png_is_refused_by_its_magic_bytes_whatever_the_observation_says() -> None:
    registry = CollectorRegistry()
    engine = _engine(ScriptedBackend(), registry)
    observation = _observation(1)
    observation.jpeg = _png()
    got: list[pb.Decision] = []
    engine.submit(observation, got.append)
    assert got[0].status == pb.DECISION_BAD_REQUEST and "PNG" in got[0].error
    engine.stop()


def test_an_answer_ready_after_the_deadline_is_late_never_ok() -> None:
    registry = CollectorRegistry()
    engine = _engine(ScriptedBackend(delay_s=0.3), registry)
    done = threading.Event()
    got: list[pb.Decision] = []
    engine.submit(_observation(1, deadline_s=0.1), lambda d: (got.append(d), done.set()))
    assert done.wait(5)
    assert got[0].status == pb.DECISION_DEADLINE_EXCEEDED and "after the deadline" in got[0].error
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "late"}) == 1
    assert registry.get_sample_value("bilivla_server_requests_total", {"outcome": "ok"}) is None
    engine.stop()


def test_work_that_expires_while_its_batch_is_decoded_gets_no_inference() -> None:
    """Between the stages of a batch: a request still alive when the batch starts but expired once the
    batch's frames are decoded (here behind a 4096×4096 frame) is answered DEADLINE_EXCEEDED and never
    reaches the backend."""
    registry = CollectorRegistry()
    backend = ScriptedBackend(shape=(4096, 4096, 3))
    engine = Engine(backend, "gpu-1", ServerMetrics(registry))  # not started: the batch is served here
    gradient = np.dstack([np.tile(np.linspace(0, 255, 4096).astype(np.uint8), (4096, 1))] * 3)
    big = _observation(1, deadline_s=30, cart_id="big")
    big.jpeg = encode_jpeg(np.ascontiguousarray(gradient))
    got: dict[str, pb.Decision] = {}
    now = time.monotonic()
    # Alive when its turn to be decoded comes, but only 20 ms of budget: the big frame's decoding takes longer.
    short = _Pending(_observation(2, cart_id="short"), lambda d: got.update(short=d), now, now + 0.02)
    whole = _Pending(big, lambda d: got.update(big=d), now, now + 30)
    engine._serve([short, whole], backend, None)
    assert got["short"].status == pb.DECISION_DEADLINE_EXCEEDED
    assert "while the batch's frames were decoded" in got["short"].error
    assert got["big"].status == pb.DECISION_OK
    assert backend.calls == 1, "only the live request reaches the backend"
