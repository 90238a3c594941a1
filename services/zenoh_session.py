"""Opening Zenoh sessions from our config: peer, client or router mode, explicit endpoints, scouting
off unless asked for, TLS ready for the deployment.

Sessions must be closed explicitly (Zenoh's callbacks run in non-daemon threads, so a process that
never closes hangs at exit) and never opened before a ``fork()``: processes are started with
``spawn``. ``open_session`` translates Zenoh's errors into ``ZenohConnectError`` naming the endpoint.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import zenoh

from services.config import ZenohConfig

log = logging.getLogger(__name__)

# Batches of 64 KiB in each link's real-time transmission queue (Zenoh's default is 2, its maximum 16).
# The request path (Observation out, SignedDecision back, the query's final) runs at real-time priority
# with DROP congestion control, and Zenoh drops such a message when no batch frees within 1 ms (later
# fragments of a large one: a few ms more); after one drop it drops every further message of that
# priority until a batch frees. With 2 batches, one batch's replies (each an express message, like
# its final) or a few frames in fragments were enough to lose requests whenever the process's single
# transmit thread was not scheduled for a millisecond: measured with 4 carts at 10 Hz on a loaded
# 2-core machine, 19 of ~770 requests in 5 of 5 runs at 2 batches, 0 of ~880 in 5 runs at 16.
REAL_TIME_QUEUE_BATCHES = 16


class ZenohConnectError(ConnectionError):
    """A session could not be opened (client mode with no router answering, a bad endpoint …)."""


def build_config(config: ZenohConfig) -> zenoh.Config:
    """A ``zenoh.Config`` from our settings (values are JSON5 strings, hence ``json.dumps``)."""
    zc = zenoh.Config()

    def put(key: str, value: object) -> None:
        zc.insert_json5(key, json.dumps(value))

    put("mode", config.mode)
    put("connect/endpoints", list(config.connect))
    put("listen/endpoints", list(config.listen))
    put("scouting/multicast/enabled", config.scouting)
    put("scouting/gossip/enabled", config.scouting or config.mode != "client")
    put("transport/link/tx/queue/size/real_time", REAL_TIME_QUEUE_BATCHES)
    # Zenoh's implicit shared-memory transport (payloads >= 3 KB between processes of one host) made the
    # first frames of every new session cost 30-160 ms instead of 0.5-0.8 ms (measured here, load ~10):
    # a fresh cart's first decision could miss its deadline. Nothing of ours needs it; hosts talk TCP.
    put("transport/shared_memory/enabled", False)
    tls = config.tls
    if tls.root_ca_certificate:
        put("transport/link/tls/root_ca_certificate", tls.root_ca_certificate)
        put("transport/link/tls/enable_mtls", tls.enable_mtls)
    if tls.certificate and tls.private_key:
        put("transport/link/tls/listen_certificate", tls.certificate)
        put("transport/link/tls/listen_private_key", tls.private_key)
        put("transport/link/tls/connect_certificate", tls.certificate)
        put("transport/link/tls/connect_private_key", tls.private_key)
    return zc


def open_session(config: ZenohConfig) -> zenoh.Session:
    """Open a session. Raises ``ZenohConnectError`` with the endpoints it tried."""
    try:
        return zenoh.open(build_config(config))
    except zenoh.ZError as exc:
        where = ", ".join(config.connect or config.listen) or "(no endpoints)"
        hint = " Is the router running (bilivla router)?" if config.mode == "client" else ""
        raise ZenohConnectError(f"cannot open a Zenoh {config.mode} session on {where}: {exc}.{hint}") from exc


def operator_config(connect: list[str] | None, tls_dir: str = "", tls_identity: str = "") -> ZenohConfig:
    """The client session of an operator tool (stage, control, status, model, console): the given
    endpoints (default the local router), and, with ``tls_dir`` and ``tls_identity``, that identity's
    certificate from ``bilivla certs init`` (``<dir>/<identity>.pem``, its key and ``<dir>/ca.pem``) for
    the deployment's mTLS routers. Raises ``ConfigError`` for half a setting or a missing file (the
    messages name the environment variables the entry points read them from, ``apps/env.py``)."""
    from services.config import ConfigError, TlsConfig

    endpoints = list(connect or ["tcp/127.0.0.1:7447"])
    if not tls_dir and not tls_identity:
        return ZenohConfig(mode="client", connect=endpoints)
    if not tls_dir or not tls_identity:
        raise ConfigError(
            "set both BILIVLA_TLS_DIR and BILIVLA_TLS_IDENTITY (e.g. deploy/certs and operator-cli), or neither"
        )
    base = Path(tls_dir)
    files = (base / "ca.pem", base / f"{tls_identity}.pem", base / f"{tls_identity}-key.pem")
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise ConfigError(f"{', '.join(missing)} not found: issue them with `bilivla certs init {tls_dir}`")
    tls = TlsConfig(str(files[0]), str(files[1]), str(files[2]))
    return ZenohConfig(mode="client", connect=endpoints, tls=tls)


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def client_config(router_port: int) -> ZenohConfig:
    """Client mode against a router on loopback (what the demo and the tests use)."""
    return ZenohConfig(mode="client", connect=[loopback_endpoint(router_port)])


def router_config(port: int) -> ZenohConfig:
    return ZenohConfig(mode="router", listen=[loopback_endpoint(port)])
