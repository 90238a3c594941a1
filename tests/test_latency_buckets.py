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
