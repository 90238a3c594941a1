"""Decision-signing keys for the tests: the product path (servers sign, edges verify) with throwaway keys.

``SERVER_KEY`` is what the tests' servers sign with, scripted ones (as server ``scripted``) and real
``bilivla serve`` processes alike (``signing_args()``, each under its own id); test edges pin it for the
server ids they expect (``pinned``, ``server_keys_file``). ``server_key_file`` writes a separate key
for one real ``ModelServer``; ``trust_for`` builds the ``DecisionTrust`` an ``InferenceClient`` needs.
"""

from __future__ import annotations

import functools
import tempfile
from collections.abc import Iterable
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from edge_agent.inference import DecisionTrust
from protos import pb
from services.signing import (
    DecisionSigner,
    DecisionVerifier,
    new_private_key,
    observation_digest,
    private_key_pem,
    server_key_entry,
    write_server_keys_file,
)

SCRIPTED = "scripted"
SERVER_KEY = new_private_key()


def seal(
    decision: pb.Decision, query_payload: bytes | None, server_id: str = SCRIPTED, key: Ed25519PrivateKey | None = None
) -> bytes:
    """``decision`` as a server would send it: answering ``query_payload`` (its digest filled in unless
    the decision names one already, or ``None``: left as it is), naming and signed by ``server_id``."""
    if query_payload is not None and not decision.observation_sha256:
        decision.observation_sha256 = observation_digest(query_payload)
    if not decision.timings.server_id:
        decision.timings.server_id = server_id
    return DecisionSigner(server_id, key or SERVER_KEY).seal(decision)


def pinned(server_ids: Iterable[str] = (SCRIPTED,)) -> list[str]:
    """``trust.server_keys`` entries pinning ``SERVER_KEY`` for these server ids."""
    return [server_key_entry(server_id, SERVER_KEY) for server_id in server_ids]


@functools.cache
def _key_directory() -> Path:
    return Path(tempfile.mkdtemp(prefix="bilivla-test-keys-"))


def signing_args() -> list[str]:
    """``bilivla serve`` arguments that make it sign with ``SERVER_KEY``."""
    path = _key_directory() / "server-key.pem"
    if not path.exists():
        path.write_bytes(private_key_pem(SERVER_KEY))
    return ["--set", f"signing_key={path}"]


def server_keys_file(server_ids: Iterable[str]) -> Path:
    """A ``trust.server_keys_file`` pinning ``SERVER_KEY`` for these server ids."""
    ids = list(server_ids)
    return write_server_keys_file(_key_directory() / f"keys-{'-'.join(ids)}.toml", pinned(ids))


def trust_for(
    servers: Iterable[tuple[str, Ed25519PrivateKey]] = ((SCRIPTED, SERVER_KEY),),
    accept: dict[str, str] | None = None,
    verify: bool = True,
) -> DecisionTrust:
    keys = {server_id: key.public_key() for server_id, key in servers}
    return DecisionTrust(DecisionVerifier(keys, verify), dict(accept or {}))


def server_key_file(directory: Path, server_id: str) -> tuple[Path, Ed25519PrivateKey]:
    """A fresh signing key for server ``server_id`` written to ``directory`` (for ``signing_key``)."""
    key = new_private_key()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"server-{server_id}-decision-key.pem"
    path.write_bytes(private_key_pem(key))
    return path, key
