"""The token in front of the model server's inference routes: a pure ASGI middleware.

Every request whose path is under ``/v1/`` (the OpenAI-compatible routes, whatever ``http_api`` adds
there) needs ``Authorization: Bearer <token>`` when a token is configured: none is 401 (with
``WWW-Authenticate: Bearer``), a wrong one 403, both in the OpenAI error shape, counted in
``bilivla_server_auth_failures_total{route="inference"}`` and logged with the client's address (never
the token). The vLLM-style adapter routes under ``/v1/`` are admin routes with their own token check
(``http_admin``) and pass through; ``/health``, ``/ready`` and ``/metrics`` are open (probes, Prometheus).
A middleware rather than a dependency of each route keeps ``http_api`` free of it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from services.http_bind import token_matches

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[MutableMapping[str, Any]]]
Send = Callable[[MutableMapping[str, Any]], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

PROTECTED_PREFIX = "/v1/"
ADMIN_ROUTES = frozenset({"/v1/load_lora_adapter", "/v1/unload_lora_adapter"})


def bearer(headers: list[tuple[bytes, bytes]]) -> str | None:
    """The token of an ``Authorization: Bearer …`` header, or None."""
    for name, value in headers:
        if name.lower() == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            return token.strip() if scheme.lower() == "bearer" else None
    return None


class InferenceToken:
    """``app.add_middleware(InferenceToken, token=…, on_failure=…)``; ``on_failure(reason)`` counts."""

    def __init__(self, app: ASGIApp, token: str, on_failure: Callable[[str], None]) -> None:
        self.app = app
        self.token = token
        self.on_failure = on_failure

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or not path.startswith(PROTECTED_PREFIX) or path in ADMIN_ROUTES:
            await self.app(scope, receive, send)
            return
        given = bearer(scope.get("headers", []))
        if token_matches(given, self.token):
            await self.app(scope, receive, send)
            return
        reason = "missing" if given is None else "wrong"
        self.on_failure(reason)
        client = scope.get("client") or ("?", 0)
        log.warning("refused %s %s from %s: %s token", scope.get("method", "?"), path, client[0], reason)
        status = 401 if reason == "missing" else 403
        message = (
            "this route needs 'Authorization: Bearer <token>' (the server's api_token, or its admin token)"
            if reason == "missing"
            else "wrong token"
        )
        body = json.dumps({"error": {"message": message, "type": "authentication_error", "code": status}}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if status == 401:
            headers.append((b"www-authenticate", b"Bearer"))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
