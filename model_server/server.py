"""The model server process: backend → engine → Zenoh front end, plus HTTP (OpenAI API, ``/metrics``).

``ModelServer`` is the composition used by ``bilivla serve`` and by the tests. ``start`` brings up
HTTP first, so ``/health`` answers and ``/ready`` says 503 "loading" while the backend loads its
weights and warms up (one synthetic frame per stage); only then does the engine take requests and the
Zenoh front end declare itself, and ``/ready`` turns 200. ``run`` blocks until the stop event is set
(SIGINT / SIGTERM in the CLI) and then closes everything in order.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from fastapi import FastAPI
from prometheus_client import CollectorRegistry

from model_server.admin import AdminFrontend
from model_server.backends.base import Backend, create_backend
from model_server.config import ServerConfig
from model_server.engine import Engine
from model_server.http_admin import add_admin_routes
from model_server.http_api import create_app
from model_server.http_auth import InferenceToken
from model_server.metrics import ServerMetrics
from model_server.models import ModelHost, MovingCarts, open_version
from model_server.registry import Registry
from model_server.shared_base import BasePool
from model_server.zenoh_frontend import ZenohFrontend
from services.http_bind import require_safe_bind, tls_options
from services.signing import DecisionSigner, load_private_key
from services.zenoh_session import open_session

log = logging.getLogger(__name__)


class ModelServer:
    def __init__(
        self, config: ServerConfig, backend: Backend | None = None, registry: CollectorRegistry | None = None
    ) -> None:
        self.config = config
        self.registry = registry if registry is not None else CollectorRegistry()
        self.metrics = ServerMetrics(self.registry)
        self.versions = Registry(Path(config.registry)) if config.registry else None
        self.bases = BasePool()  # one copy of each base checkpoint, whatever versions use it
        if backend is None:
            if self.versions is not None and config.version:  # verified before a weight is read
                device, dtype = config.device or None, config.dtype or None
                backend = open_version(self.versions, config.version, device, dtype, self.bases)
            else:
                backend = create_backend(config.backend, **config.backend_options())
        self.backend = backend
        self.warm_up_s = 0.0
        self.engine = Engine(
            self.backend,
            config.server_id,
            self.metrics,
            config.max_batch_size,
            config.batch_window_s,
            config.max_queue,
            config.cohort_wait_s,
            frame_limits=config.frame_limits(),
        )
        self.signer = DecisionSigner(
            config.server_id, load_private_key(config.signing_key) if config.signing_key else None
        )
        self.host = ModelHost(
            self.engine,
            self.versions,
            config.server_id,
            device=config.device or None,
            dtype=config.dtype or None,
            warm_up=config.warm_up_decisions,
            bases=self.bases,
        )
        self._session: zenoh.Session | None = None
        self._frontend: ZenohFrontend | None = None
        self._admin: AdminFrontend | None = None
        self._carts: MovingCarts | None = None
        self._http: HttpServer | None = None

    def start(self) -> None:
        """HTTP up, load and warm the backend, then serve. Raises ``BackendError`` (nothing left running)."""
        app = None
        if self.config.http_port:
            config = self.config
            admin_token = config.admin_token  # the entry point fills it from BILIVLA_ADMIN_TOKEN (apps/env.py)
            api_token = config.api_token or admin_token
            tls = tls_options(config.http_tls_cert, config.http_tls_key, "the model server's HTTP API")
            require_safe_bind(
                "the model server's HTTP API",
                config.http_host,
                tls=bool(tls),
                token=bool(api_token),
                tls_hint="http_tls_cert and http_tls_key",
                token_hint="api_token or admin_token (or BILIVLA_ADMIN_TOKEN)",
            )
            app = create_app(self.engine, self.registry, ready=False, host=self.host)
            failures = self.metrics.auth_failures

            def counter(route: str) -> Callable[[str], None]:
                return lambda reason: failures.labels(route=route, reason=reason).inc()

            if api_token:
                app.add_middleware(InferenceToken, token=api_token, on_failure=counter("inference"))
            add_admin_routes(app, self.host, admin_token, on_failure=counter("admin"))
            self._http = HttpServer(app, config.http_host, config.http_port, tls)
            self._http.start()
        try:
            self.backend.load()
            started = time.perf_counter()
            self.backend.warm_up(self.config.warm_up_decisions)
            self.warm_up_s = time.perf_counter() - started
            log.info("backend %s loaded and warmed up in %.2f s", self.backend.name, self.warm_up_s)
            self.engine.start()
            self._session = open_session(self.config.zenoh)
            self._carts = self.host.carts = MovingCarts(self._session, self.config.cart_state_stale_s)
            self._admin = AdminFrontend(self._session, self.host, self.config.server_id)
            self._frontend = ZenohFrontend(
                self._session, self.engine, self.config.pool, self.config.server_id, self.signer
            )
        except BaseException:
            self.close()
            raise
        if app is not None:
            app.state.ready = True
        model = self.backend.model
        log.info(
            "server %s serving pool %r with %s %s (%s)",
            self.config.server_id,
            self.config.pool,
            model.name,
            model.version,
            model.digest[:12],
        )
        if not self.signer.signs:
            log.warning(
                "UNSIGNED DECISIONS: server %s has no signing_key, so every cart that verifies decisions "
                "refuses its answers (issue a key with `bilivla certs init` and set signing_key)",
                self.config.server_id,
            )

    def close(self) -> None:
        if self._frontend is not None:
            self._frontend.close()
            self._frontend = None
        if self._admin is not None:
            self._admin.close()
            self._admin = None
        if self._carts is not None:
            self._carts.close()
            self._carts = None
        self.engine.stop()
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._http is not None:
            self._http.stop()
            self._http = None

    def run(self, stop: threading.Event) -> None:
        self.start()
        try:
            stop.wait()
        finally:
            self.close()


class HttpServer:
    """uvicorn serving the FastAPI app in a thread of this process (the engine is shared in memory);
    ``tls``: uvicorn's ssl options (``services.http_bind.tls_options``)."""

    def __init__(self, app: FastAPI, host: str, port: int, tls: dict[str, Any] | None = None) -> None:
        import uvicorn

        config = uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="off", **(tls or {}))
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, name="http", daemon=True)

    def start(self, timeout_s: float = 10.0) -> None:
        """Start and wait until it accepts connections. Raises ``RuntimeError`` if it does not."""
        self._thread.start()
        end = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > end:
                raise RuntimeError("the HTTP server did not start: is the port already in use?")
            time.sleep(0.01)

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=5.0)
