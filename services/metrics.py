"""Prometheus helpers both sides share: bucket edges at the deadline and the ``/metrics`` exporter.

Each side's metrics live beside it (``edge_agent.metrics``, ``model_server.metrics``), on an injected
``CollectorRegistry`` (tests read them with ``registry.get_sample_value``). Base units with the unit as
suffix, counters end in ``_total``, and latency histograms have bucket edges at the decision deadline so
"within the deadline" is one bucket.
"""

from __future__ import annotations

import threading
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, start_http_server


def latency_buckets(deadline_s: float) -> tuple[float, ...]:
    """Bucket edges around the deadline: fine below it, one edge exactly at it, coarse above."""
    fractions = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.85, 1.0, 1.5, 2.0, 4.0)
    return tuple(sorted({round(deadline_s * f, 6) for f in fractions}))


def serve_metrics(registry: CollectorRegistry, host: str, port: int) -> tuple[WSGIServer, threading.Thread]:
    """Expose ``/metrics`` on host:port in a daemon thread; returns the server to ``shutdown()``."""
    server, thread = start_http_server(port, addr=host, registry=registry)
    return server, thread
