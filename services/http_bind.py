"""Where our HTTP services may listen, and with what: one rule for the console and the model server.

On loopback (127.0.0.0/8, ::1, ``localhost``) a service may serve plain HTTP, as on one machine.
Bound anywhere else (an address of a network interface, ``0.0.0.0``, ``::``, a host name) it must
serve TLS (a certificate and key, e.g. from ``bilivla certs init``) and ask who is calling (a token):
``require_safe_bind`` refuses to start otherwise, with a message that says which setting to add.

``tls_options`` checks the PEM files by loading them the way the server will (``ssl``), so that a wrong
path or a key that does not match is a clear error at start, not a failed handshake in the browser, and
returns the keyword arguments of ``uvicorn.Config``. Raises ``HttpBindError`` (a ``ValueError``).
"""

from __future__ import annotations

import hmac
import ipaddress
import ssl
from pathlib import Path
from typing import Any


class HttpBindError(ValueError):
    """The service may not listen as configured; the message names the setting to change."""


def is_loopback(host: str) -> bool:
    """True for loopback addresses and ``localhost``; False for every other address or name."""
    if host.strip().lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def require_safe_bind(what: str, host: str, *, tls: bool, token: bool, tls_hint: str, token_hint: str) -> None:
    """Refuse ``what`` bound to ``host`` beyond loopback without TLS and a token. Raises ``HttpBindError``."""
    if is_loopback(host):
        return
    missing = [hint for ok, hint in ((tls, tls_hint), (token, token_hint)) if not ok]
    if missing:
        raise HttpBindError(
            f"{what} is bound to {host}, beyond loopback, so it must serve TLS and ask who is calling: set "
            + " and ".join(missing)
            + " (or bind it to 127.0.0.1)"
        )


def tls_options(cert: str, key: str, what: str) -> dict[str, Any]:
    """uvicorn's ``ssl_certfile`` / ``ssl_keyfile`` for these PEM files, checked now; ``{}`` when both are
    empty. Raises ``HttpBindError``."""
    if not cert and not key:
        return {}
    if not cert or not key:
        raise HttpBindError(
            f"{what}: TLS needs both a certificate and its key (got only the {'key' if key else 'certificate'})"
        )
    for path in (cert, key):
        if not Path(path).is_file():
            raise HttpBindError(f"{what}: {path} does not exist (make one with `bilivla certs init DIR`)")
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as exc:
        raise HttpBindError(
            f"{what}: cannot use {cert} with {key}: {exc} (a PEM certificate and its own key?)"
        ) from exc
    return {"ssl_certfile": cert, "ssl_keyfile": key}


def token_matches(given: str | None, expected: str) -> bool:
    """Constant-time comparison; never true for an empty expected token."""
    return bool(expected) and given is not None and hmac.compare_digest(given.encode(), expected.encode())


__all__ = ["HttpBindError", "is_loopback", "require_safe_bind", "tls_options", "token_matches"]
