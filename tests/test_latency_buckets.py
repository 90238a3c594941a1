"""Latency histograms resolve what they measure: edges from 0.25 ms up to the deadline, one at it."""

from __future__ import annotations

import itertools
import math

import pytest
from prometheus_client import CollectorRegistry

from edge_agent.metrics import EdgeMetrics
from model_server.metrics import ServerMetrics
from services.metrics import latency_buckets


def histogram_quantile(q: float, registry: CollectorRegistry, name: str) -> float:
    """Prometheus's histogram_quantile on one histogram (linear within the bucket)."""
    buckets = sorted(
        (float(s.labels["le"]), s.value)
        for metric in registry.collect()
        for s in metric.samples
        if s.name == f"{name}_bucket"
    )
    total = buckets[-1][1]
    rank = q * total
    lower, below = 0.0, 0.0
    for upper, count in buckets:
        if count >= rank:
            return lower + (upper - lower) * (rank - below) / (count - below)
        lower, below = upper, count
    return math.inf


@pytest.mark.parametrize("deadline_s", [0.25, 0.15, 0.02])
def test_edges_from_a_quarter_millisecond_to_the_deadline(deadline_s: float) -> None:
    edges = latency_buckets(deadline_s)
    assert edges[0] == 0.00025 and list(edges) == sorted(set(edges))
    assert deadline_s in edges and max(edges) == pytest.approx(4 * deadline_s)
    below = [e for e in edges if e < deadline_s]
    # Never more than a factor 2.5 between neighbours below the deadline: each decade has three edges.
    assert all(b / a <= 2.5 + 1e-9 for a, b in itertools.pairwise(below))


def test_a_sub_millisecond_queue_time_reads_as_such() -> None:
    """The issue's case: a true median queue time of 0.15 ms read as 2.5 ms with edges from 5 ms."""
    registry = CollectorRegistry()
    server = ServerMetrics(registry, deadline_s=0.25)
    for i in range(1000):
        server.queue_time.observe(0.0001 + 0.0001 * (i % 2))  # 0.10 and 0.20 ms: median 0.15 ms
    median = histogram_quantile(0.5, registry, "bilivla_server_request_queue_time_seconds")
    assert median <= 0.00025, median
    edge_registry = CollectorRegistry()
    edge = EdgeMetrics(edge_registry, deadline_s=0.02)
    for _ in range(100):
        edge.decision_latency.observe(0.0018)
    assert histogram_quantile(0.5, edge_registry, "bilivla_edge_decision_latency_seconds") <= 0.0025


def test_the_edge_counts_where_a_steps_frame_period_goes() -> None:
    """Per model step: the camera's latency (capture → arrival), capture → command against the frame
    period, and the frames from one step's frame to the next's; an operator's command starts afresh."""
    import numpy as np

    from edge_agent.camera import Frame
    from edge_agent.inference import InferenceResult
    from edge_agent.records import StepRecord, StepSource
    from edge_agent.supervisor import Command, CommandKind
    from edge_agent.telemetry import MetricsSubscriber
    from services.domain import Action, Joints, Mode

    registry = CollectorRegistry()
    subscriber = MetricsSubscriber(EdgeMetrics(registry, 0.02))
    image = np.zeros((2, 2, 3), np.uint8)
    move = Command(
        kind=CommandKind.MOVE,
        action=Action.FORWARD,
        target=Joints(),
        requested=Joints(),
        clamped=False,
        reason=None,
        mode=Mode.AUTONOMOUS,
    )

    def step(index: int, captured: float, arrived: float, sent: float, model: bool = True) -> None:
        frame = Frame(image, captured, index, arrived)
        result = InferenceResult(None, None, 0.005) if model else None
        source = StepSource.STEP if model else StepSource.OPERATOR
        subscriber.on_step(StepRecord(source=source, epoch=1, seq=index, stage=None, command=move, sent_mono=sent,
                                      result=result, frame=frame))  # fmt: skip

    period = 1 / 30
    step(10, 0.0, 0.020, 0.028)  # a step that fits: the next frame shows it
    step(11, period, period + 0.021, period + 0.036)  # 36 ms: the next frame predates the move
    step(13, 3 * period, 3 * period + 0.019, 3 * period + 0.027)  # so the next step skipped a frame
    step(14, 4 * period, 0.0, 4 * period + 0.026, model=False)  # an operator's: no model step, resets
    step(900, 30.0, 30.023, 30.027)  # after a pause: no run of frames back to 13

    def counts(name: str) -> dict[float, float]:
        return {
            float(s.labels["le"]): s.value
            for metric in registry.collect()
            for s in metric.samples
            if s.name == f"{name}_bucket"
        }

    latency = counts("bilivla_edge_camera_latency_seconds")
    assert latency[0.0167] == 0 and latency[0.02] == 2 and latency[0.025] == 4
    to_command = counts("bilivla_edge_capture_to_command_seconds")
    assert to_command[0.03] == 3 and to_command[0.0333] == 3 and to_command[0.04] == 4
    frames = counts("bilivla_edge_frames_between_steps")
    assert frames[0] == 0 and frames[1] == 1 and frames[2] == 2 and frames[math.inf] == 2
