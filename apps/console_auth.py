"""The console's operator login: a token, then a signed session cookie (``apps.console``).

With a login token configured (required when the console is bound beyond loopback), the page, its
status, its commands and its WebSocket need a session: the operator types the token once
(``POST /api/login``), and gets a cookie ``bilivla_console_session`` = ``<expiry>.<nonce>.<HMAC>``
signed with a key derived from the token (HttpOnly, SameSite=Strict, Secure under TLS). The session is
checked by its signature and expiry only, so it survives a restart of the console service: an operator
logged in at the start of the day keeps the E-STOP one press away through a restart (the page
reconnects with its cookie). Changing the token ends every session.

Every refusal (no session, an expired or forged one, a wrong token at login) is counted in
``bilivla_console_auth_failures_total{reason}`` and logged with the client address, never the token.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import time

from prometheus_client import CollectorRegistry, Counter

from services.http_bind import token_matches

log = logging.getLogger("bilivla.console")

COOKIE = "bilivla_console_session"
_KEY_LABEL = b"bilivla-console-session-v1"
REASONS = ("no_session", "bad_session", "expired_session", "missing_token", "wrong_token")


class ConsoleAuth:
    """Login and session checks; ``required`` is False when no token is configured (loopback only)."""

    def __init__(self, token: str, registry: CollectorRegistry, *, session_s: float, secure: bool) -> None:
        self.required = bool(token)
        self._token = token
        self._key = hmac.new(token.encode(), _KEY_LABEL, hashlib.sha256).digest()
        self.session_s = session_s
        self.secure = secure
        self.failures = Counter(
            "bilivla_console_auth_failures_total",
            "Console requests refused for want of a valid login, by reason: " + ", ".join(REASONS) + ".",
            ["reason"],
            registry=registry,
        )
        for reason in REASONS:  # series at 0 from the start, so increase() sees the first refusal
            self.failures.labels(reason=reason)

    def issue(self, now: float | None = None) -> str:
        expiry = int((time.time() if now is None else now) + self.session_s)
        body = f"{expiry}.{secrets.token_hex(16)}"
        return f"{body}.{self._mac(body)}"

    def check(self, cookie: str | None, now: float | None = None) -> str:
        """ "" for a valid session (or when no login is required), else the refusal's reason."""
        if not self.required:
            return ""
        if not cookie:
            return "no_session"
        body, _, mac = cookie.rpartition(".")
        expiry, _, _nonce = body.partition(".")
        if not body or not hmac.compare_digest(mac, self._mac(body)) or not expiry.isdigit():
            return "bad_session"
        if int(expiry) <= (time.time() if now is None else now):
            return "expired_session"
        return ""

    def login(self, given: str | None) -> str:
        """ "" when ``given`` is the token, else the reason (counted by ``refuse``)."""
        if not given:
            return "missing_token"
        return "" if token_matches(given, self._token) else "wrong_token"

    def refuse(self, reason: str, what: str, client: str) -> None:
        self.failures.labels(reason=reason).inc()
        log.warning("console refused %s from %s: %s", what, client, reason.replace("_", " "))

    def cookie_options(self) -> dict[str, object]:
        """Keyword arguments of Starlette's ``Response.set_cookie`` for a session."""
        return {
            "key": COOKIE,
            "max_age": int(self.session_s),
            "httponly": True,
            "samesite": "strict",
            "secure": self.secure,
            "path": "/",
        }

    def _mac(self, body: str) -> str:
        return hmac.new(self._key, body.encode(), hashlib.sha256).hexdigest()
