"""Prometheus metrics of both sides, on an injected ``CollectorRegistry`` (tests read them with
``registry.get_sample_value``). Base units with the unit as suffix, counters end in ``_total``, and
latency histograms have bucket edges at the decision deadline so "within the deadline" is one bucket.
"""

from __future__ import annotations

import threading
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, start_http_server

from services.domain import Mode

MODE_VALUES: dict[Mode, int] = {m: i for i, m in enumerate(Mode)}


def latency_buckets(deadline_s: float) -> tuple[float, ...]:
    """Bucket edges around the deadline: fine below it, one edge exactly at it, coarse above."""
    fractions = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.85, 1.0, 1.5, 2.0, 4.0)
    return tuple(sorted({round(deadline_s * f, 6) for f in fractions}))


class EdgeMetrics:
    def __init__(self, registry: CollectorRegistry, deadline_s: float) -> None:
        self.registry = registry
        self.decision_latency = Histogram(
            "bilivla_edge_decision_latency_seconds",
            "Time from sending an Observation to holding a valid Decision (misses are observed at the deadline).",
            buckets=latency_buckets(deadline_s),
            registry=registry,
        )
        self.fallbacks = Counter(
            "bilivla_edge_fallback_total",
            "Supervisor fallbacks and overrides, by reason.",
            ["reason"],
            registry=registry,
        )
        self.actions = Counter(
            "bilivla_edge_actions_total", "Actions sent to the drives, by action.", ["action"], registry=registry
        )
        self.frame_age = Gauge(
            "bilivla_edge_frame_age_seconds", "Age of the frame the last request was built from.", registry=registry
        )
        self.mode = Gauge(
            "bilivla_edge_mode",
            "Supervisor mode: " + ", ".join(f"{v}={m.value}" for m, v in MODE_VALUES.items()),
            registry=registry,
        )
        self.discarded_replies = Counter(
            "bilivla_edge_discarded_replies_total",
            "Replies discarded because they did not echo the outstanding request or were invalid.",
            ["reason"],
            registry=registry,
        )
        self.clamped = Counter(
            "bilivla_edge_clamped_commands_total", "Commands clamped by joint or rate limits.", registry=registry
        )
        self.can_errors = Counter(
            "bilivla_edge_can_errors_total", "Errors from the CANopen master (EMCY, send failures).", registry=registry
        )
        self.steps = Counter("bilivla_edge_steps_total", "Model decision steps taken.", registry=registry)


class ServerMetrics:
    """The model server's metrics, named after vLLM's (``vllm:e2e_request_latency_seconds`` →
    ``bilivla_server_e2e_request_latency_seconds`` …) so dashboards built for vLLM read the same way."""

    def __init__(self, registry: CollectorRegistry, deadline_s: float = 0.25) -> None:
        self.registry = registry
        buckets = latency_buckets(deadline_s)

        def seconds(name: str, documentation: str) -> Histogram:
            return Histogram(f"bilivla_server_{name}_seconds", documentation, buckets=buckets, registry=registry)

        self.e2e_latency = seconds("e2e_request_latency", "Time from receiving an Observation to sending its Decision.")
        self.queue_time = seconds("request_queue_time", "Time a request waited for the engine.")
        self.time_to_first_token = seconds(
            "time_to_first_token", "Time from receiving a request to the logits of its first free decision token."
        )
        self.prefill_time = seconds(
            "request_prefill_time", "The batch's prompt forward pass (vision encoder and prefill)."
        )
        self.decode_time = seconds("request_decode_time", "The batch's forward passes after the prefill.")
        self.inference_time = seconds("inference_time", "Backend time per batch (preprocess, prefill, decode).")
        self.requests = Counter(
            "bilivla_server_requests_total",
            "Requests by outcome: ok, format_failure, deadline_exceeded, superseded, overloaded, cancelled, "
            "bad_request, error.",
            ["outcome"],
            registry=registry,
        )
        self.format_failures = Counter(
            "bilivla_server_format_failures_total",
            "Model outputs that did not parse under the decision schema (answered as format failures).",
            registry=registry,
        )
        self.forward_passes = Histogram(
            "bilivla_server_forward_passes_per_decision",
            "Model forward passes spent on one decision's batch, prefill included.",
            buckets=(1, 2, 4, 8, 12, 16, 24, 32, 48, 64),
            registry=registry,
        )
        self.batch_size = Histogram(
            "bilivla_server_batch_size", "Requests per backend batch.", buckets=(1, 2, 4, 8, 16, 32), registry=registry
        )
        self.prompt_tokens = Counter(
            "bilivla_server_prompt_tokens", "Prompt tokens processed, image tokens included.", registry=registry
        )
        self.generation_tokens = Counter(
            "bilivla_server_generation_tokens",
            "Decision tokens generated, forced scaffold included.",
            registry=registry,
        )
        self.model_info = Info("bilivla_server_model", "The active model.", registry=registry)


def serve_metrics(registry: CollectorRegistry, host: str, port: int) -> tuple[WSGIServer, threading.Thread]:
    """Expose ``/metrics`` on host:port in a daemon thread; returns the server to ``shutdown()``."""
    server, thread = start_http_server(port, addr=host, registry=registry)
    return server, thread
