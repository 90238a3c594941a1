"""The model server's Prometheus metrics (``bilivla_server_*``), on an injected ``CollectorRegistry``."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, Info

from protos import pb
from services.metrics import latency_buckets

# The model operations that only read (they answer even while a load runs, and are not counted).
READ_ONLY_MODEL_OPS = frozenset({pb.MODEL_OP_LIST, pb.MODEL_OP_STATUS})


def model_op_name(op: int) -> str:
    """``MODEL_OP_LOAD`` → ``load``: the operation label of the metrics and the logs."""
    return pb.ModelOp.Name(op).removeprefix("MODEL_OP_").lower()


# The model operations that change something: every other ModelOp, counted from the start.
MODEL_OPERATIONS = tuple(
    model_op_name(op) for op in pb.ModelOp.values() if op != pb.MODEL_OP_UNSPECIFIED and op not in READ_ONLY_MODEL_OPS
)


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
            "Requests by outcome: ok, format_failure, deadline_exceeded (expired before the backend ran), late "
            "(answered after its deadline: DEADLINE_EXCEEDED, never ok), superseded, overloaded, cancelled, "
            "bad_request (refused before decoding: not a JPEG, over a byte or pixel limit), error.",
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
        self.auth_failures = Counter(
            "bilivla_server_auth_failures_total",
            "HTTP requests refused for their token, by route (inference, admin) and reason (missing, wrong).",
            ["route", "reason"],
            registry=registry,
        )
        for route in ("inference", "admin"):  # series at 0 from the start, so increase() sees the first
            for reason in ("missing", "wrong"):
                self.auth_failures.labels(route=route, reason=reason)
        self.model_operations = Counter(
            "bilivla_server_model_operations_total",
            "Model-version operations that change something (load, activate, rollback, unload, shadow) by outcome: "
            "ok, refused (the reason is in the reply and the log).",
            ["operation", "outcome"],
            registry=registry,
        )
        for operation in MODEL_OPERATIONS:  # series at 0 from the start, as above
            for outcome in ("ok", "refused"):
                self.model_operations.labels(operation=operation, outcome=outcome)
