"""The environment variables the processes read, read here only: the entry points pass their values
down as arguments and settings, so nothing below the application layer looks at the environment."""

from __future__ import annotations

import os

from services.config import ZenohConfig
from services.zenoh_session import operator_config

# The certificate directory of `bilivla certs init` and the identity in it that an operator tool uses on
# the deployment's mTLS routers (both or neither).
TLS_DIR_ENV = "BILIVLA_TLS_DIR"
TLS_IDENTITY_ENV = "BILIVLA_TLS_IDENTITY"
# The model server's HTTP admin token, when its config sets none.
ADMIN_TOKEN_ENV = "BILIVLA_ADMIN_TOKEN"
# The console's operator login token, when no --login-token-file is given.
CONSOLE_TOKEN_ENV = "BILIVLA_CONSOLE_TOKEN"


def operator_zenoh(connect: list[str] | None) -> ZenohConfig:
    """``operator_config`` with the certificate the environment names. Raises ``ConfigError``."""
    return operator_config(connect, os.environ.get(TLS_DIR_ENV, ""), os.environ.get(TLS_IDENTITY_ENV, ""))


def admin_token(configured: str) -> str:
    """The server's admin token: the configured one, else the environment's (empty: admin routes 503)."""
    return configured or os.environ.get(ADMIN_TOKEN_ENV, "")


def console_token() -> str:
    """The console's login token from the environment (empty: no login, loopback only)."""
    return os.environ.get(CONSOLE_TOKEN_ENV, "")
