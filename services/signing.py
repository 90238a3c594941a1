"""Authenticated decisions: every model server signs each Decision it sends with its Ed25519 key, and
the edge verifies the signature with the key it pins for that server before it reads anything else.

The reply payload of ``bilivla/infer/<pool>/<server>`` is a ``SignedDecision``: the serialized Decision, the
signature over exactly those bytes, and the signing server's id. Signing the bytes that travel (not a
re-serialisation) leaves nothing to canonicalise: the verifier checks the bytes it received and only
then parses them. The Decision itself names the Observation it answers (``observation_sha256``), so a
signed decision cannot be replayed against another frame.

Keys are made by ``bilivla certs init`` (``server-<id>-decision-key.pem``, PKCS#8 PEM, mode 0600, on the
server; the public keys, one ``"<id>:<base64>"`` line per server, go into the cart config's
``trust.server_keys``). Nothing here knows how a reply arrived (query reply today, maybe pub/sub later).

Errors: a key that cannot be read or parsed raises ``SigningKeyError`` (a ``ValueError``) naming the
file or the entry. Verification never raises: ``DecisionVerifier.open`` returns an ``Opened`` whose
``reason`` says why a reply is not usable.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from google.protobuf.message import DecodeError

from protos import pb
from services.domain import FallbackReason


class SigningKeyError(ValueError):
    """A signing key file or a pinned public key cannot be used; the message names which."""


def observation_digest(payload: bytes) -> bytes:
    """sha256 of a serialized Observation as sent (the edge) or received (the server)."""
    return hashlib.sha256(payload).digest()


def new_private_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def private_key_pem(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    """The server's signing key (PKCS#8 PEM). Raises ``SigningKeyError``."""
    file = Path(path)
    try:
        key = serialization.load_pem_private_key(file.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise SigningKeyError(f"cannot read the decision signing key {file}: {exc}") from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningKeyError(f"{file} is not an Ed25519 key: issue one with `bilivla certs init`")
    return key


def public_key_text(key: Ed25519PrivateKey | Ed25519PublicKey) -> str:
    """The raw 32-byte public key in base64, as pinned in a cart config."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return base64.b64encode(raw).decode()


def server_key_entry(server_id: str, key: Ed25519PrivateKey | Ed25519PublicKey) -> str:
    """``"<server id>:<public key>"``, one entry of ``trust.server_keys``."""
    return f"{server_id}:{public_key_text(key)}"


def write_private_key(path: Path, key: Ed25519PrivateKey) -> None:
    """Write a signing key (mode 0600); never overwrites (``FileExistsError``)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as stream:
        stream.write(private_key_pem(key))


def write_server_keys_file(path: Path, entries: Iterable[str]) -> Path:
    """A cart's ``trust.server_keys_file``: ``server_keys = ["<id>:<key>", …]`` in TOML."""
    lines = [
        "# The model servers' decision keys (bilivla certs init): a cart's trust.server_keys_file.",
        "server_keys = [",
    ]
    lines += [f'  "{entry}",' for entry in entries] + ["]"]
    path.write_text("\n".join(lines) + "\n")
    return path


def throwaway_keys(directory: Path, server_ids: Iterable[str]) -> Path:
    """Fresh keys for a local stack (the demo, the evaluation, tests): ``server-<id>-decision-key.pem`` per
    server in ``directory`` (replacing any from an earlier run) and their ``server-keys.toml``, whose path
    is returned. The product path runs, with keys that live as long as the run."""
    directory.mkdir(parents=True, exist_ok=True)
    entries = []
    for server_id in server_ids:
        key = new_private_key()
        path = directory / f"server-{server_id}-decision-key.pem"
        path.unlink(missing_ok=True)
        write_private_key(path, key)
        entries.append(server_key_entry(server_id, key))
    return write_server_keys_file(directory / "server-keys.toml", entries)


def parse_server_keys(entries: Iterable[str]) -> dict[str, Ed25519PublicKey]:
    """``["gpu-1:<base64>", …]`` → {server id: key}. Raises ``SigningKeyError`` naming the bad entry."""
    pinned: dict[str, Ed25519PublicKey] = {}
    for entry in entries:
        server_id, sep, text = entry.partition(":")
        if not sep or not server_id:
            raise SigningKeyError(f"server key {entry!r} must be '<server id>:<Ed25519 public key, base64>'")
        try:
            raw = base64.b64decode(text, validate=True)
            key = Ed25519PublicKey.from_public_bytes(raw)
        except (binascii.Error, ValueError) as exc:
            raise SigningKeyError(f"server key of {server_id!r} is not a base64 Ed25519 public key (32 bytes)") from exc
        if server_id in pinned:
            raise SigningKeyError(f"server {server_id!r} is pinned twice")
        pinned[server_id] = key
    return pinned


class DecisionSigner:
    """Seals Decisions for the wire. Without a key (a development server) the envelope is unsigned,
    which every verifying edge refuses."""

    def __init__(self, server_id: str, key: Ed25519PrivateKey | None) -> None:
        self.server_id = server_id
        self._key = key

    @property
    def signs(self) -> bool:
        return self._key is not None

    def seal(self, decision: pb.Decision) -> bytes:
        """The ``SignedDecision`` payload for ``decision`` (serialized once; the signature covers those bytes)."""
        body = decision.SerializeToString()
        signature = self._key.sign(body) if self._key is not None else b""
        return pb.SignedDecision(decision=body, signature=signature, server_id=self.server_id).SerializeToString()


@dataclass(frozen=True, slots=True)
class Opened:
    """A reply payload after verification: the Decision, or why there is none usable."""

    decision: pb.Decision | None
    reason: FallbackReason | None
    detail: str = ""
    server_id: str = ""


class DecisionVerifier:
    """Checks a reply's signature against the pinned keys, then parses the Decision.

    With ``verify=False`` (an explicit development setting) a missing or unknown signature is accepted,
    but a signature that is present and wrong is still refused."""

    def __init__(self, server_keys: Mapping[str, Ed25519PublicKey], verify: bool = True) -> None:
        self.server_keys = dict(server_keys)
        self.verify = verify

    def open(self, payload: bytes) -> Opened:
        try:
            envelope = pb.SignedDecision.FromString(payload)
        except DecodeError:
            return Opened(None, FallbackReason.MALFORMED, "reply is not a SignedDecision")
        server = envelope.server_id
        key = self.server_keys.get(server)
        if key is None and self.verify:
            signed = "signed" if envelope.signature else "unsigned"
            return Opened(
                None, FallbackReason.UNAUTHENTICATED, f"{signed} reply from unpinned server {server!r}", server
            )
        if not envelope.signature and self.verify:
            return Opened(None, FallbackReason.UNAUTHENTICATED, f"unsigned reply claiming server {server!r}", server)
        if key is not None and (envelope.signature or self.verify):
            try:
                key.verify(envelope.signature, envelope.decision)
            except InvalidSignature:
                return Opened(None, FallbackReason.UNAUTHENTICATED, f"bad signature for server {server!r}", server)
        try:
            decision = pb.Decision.FromString(envelope.decision)
        except DecodeError:
            return Opened(None, FallbackReason.MALFORMED, f"signed payload of {server!r} is not a Decision", server)
        if self.verify and decision.timings.server_id != server:
            detail = f"decision signed by {server!r} names server {decision.timings.server_id!r}"
            return Opened(None, FallbackReason.UNAUTHENTICATED, detail, server)
        return Opened(decision, None, "", server)
