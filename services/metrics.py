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

# The finest bucket edge: the server's queue and decode times are a fraction of a millisecond.
FINEST_BUCKET_S = 0.00025


def latency_buckets(deadline_s: float) -> tuple[float, ...]:
    """Bucket edges from 0.25 ms up to the deadline on the 1-2.5-5 series (0.25, 0.5, 1, 2.5, 5, 10 ms …),
    so sub-millisecond times (a queue, a JPEG decode) resolve as well as the deadline does, plus edges
    at 0.7, 0.85 and exactly 1 × the deadline ("within the deadline" is one bucket) and coarse ones
    above it (1.5, 2, 4 ×)."""
    edges = {round(deadline_s * f, 6) for f in (0.7, 0.85, 1.0, 1.5, 2.0, 4.0)}
    decade = FINEST_BUCKET_S
    while decade < deadline_s:
        edges |= {round(decade * m, 6) for m in (1.0, 2.0, 4.0) if decade * m < deadline_s}
        decade *= 10
    return tuple(sorted(edges))


def serve_metrics(registry: CollectorRegistry, host: str, port: int) -> tuple[WSGIServer, threading.Thread]:
    """Expose ``/metrics`` on host:port in a daemon thread; returns the server to ``shutdown()``."""
    server, thread = start_http_server(port, addr=host, registry=registry)
    return server, thread
