"""A real uvicorn serving the HTTP API over an Engine with the reference backend, for the HTTP tests."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from prometheus_client import CollectorRegistry

from model_server.backends.reference import ReferenceBackend
from model_server.engine import Engine
from model_server.http_api import create_app
from model_server.metrics import ServerMetrics
from model_server.server import HttpServer
from services.processes import free_port


@contextlib.contextmanager
def reference_http_server(server_id: str) -> Iterator[str]:
    """Yields the server's base URL; stops the HTTP server and the engine on the way out."""
    registry = CollectorRegistry()
    engine = Engine(ReferenceBackend(), server_id, ServerMetrics(registry))
    engine.start()
    port = free_port()
    http = HttpServer(create_app(engine, registry), "127.0.0.1", port)
    http.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        http.stop()
        engine.stop()
