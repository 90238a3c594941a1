"""``bilivla certs init``: a small CA and one certificate per identity of a deployment.

Zenoh's routers authenticate every connection with mutual TLS and match the peer's certificate
common name against the subjects of their access-control policy (``deploy/zenoh/*.json5``), so the
common name *is* the role: ``edge-<cart>``, ``server-<id>``, ``operator-<name>``, ``admin-<name>``,
``router-<name>``. Every certificate also carries the subject alternative names a TLS client checks
against the endpoint it dialled (the host names given, plus ``localhost`` and 127.0.0.1 for tests on
loopback).

Layout written under DIR: ``ca.pem`` / ``ca-key.pem`` (keep the key offline), and per identity
``<cn>.pem`` / ``<cn>-key.pem`` (mode 0600). Existing files are never overwritten: delete them to
re-issue. Keys are ECDSA P-256, validity 825 days (the CA 10 years).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

ROLES = ("edge", "server", "operator", "admin", "router")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
LEAF_DAYS = 825
CA_DAYS = 3650


class CertError(ValueError):
    """A certificate cannot be issued as asked (bad name, files already there)."""


@dataclass(frozen=True, slots=True)
class Identity:
    role: str
    name: str
    hosts: tuple[str, ...] = ()

    @property
    def common_name(self) -> str:
        return f"{self.role}-{self.name}"


def parse_identity(text: str) -> Identity:
    """``role:name[@host,host…]``, e.g. ``router:gpu@gpu-box.or.local`` or ``edge:cart-1``."""
    spec, _, hosts = text.partition("@")
    role, sep, name = spec.partition(":")
    if not sep or role not in ROLES:
        raise CertError(f"identity {text!r} must be role:name with role one of {', '.join(ROLES)}")
    if not _NAME.match(name):
        raise CertError(f"identity name {name!r} may only contain letters, digits, '.', '_' and '-'")
    return Identity(role, name, tuple(h for h in hosts.split(",") if h))


def _write(path: Path, data: bytes, private: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    fd = os.open(path, flags, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as stream:
        stream.write(data)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _names(hosts: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for host in dict.fromkeys([*hosts, "localhost", "127.0.0.1"]):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            out.append(x509.DNSName(host))
    return out


def _load_or_create_ca(directory: Path, now: dt.datetime) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    cert_path, key_path = directory / "ca.pem", directory / "ca-key.pem"
    if cert_path.exists() and key_path.exists():
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise CertError(f"{key_path} is not an ECDSA key")
        return x509.load_pem_x509_certificate(cert_path.read_bytes()), key
    if cert_path.exists() or key_path.exists():
        raise CertError(f"{directory} has only one of ca.pem / ca-key.pem: restore the other or remove both")
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "BiliVLA deployment CA")])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )  # key_cert_sign, crl_sign
        .sign(key, hashes.SHA256())
    )
    _write(key_path, _key_pem(key), private=True)
    _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), private=False)
    return cert, key


def init_certs(directory: Path, identities: Iterable[Identity]) -> list[Path]:
    """Create the CA (if absent) and a certificate per identity; returns the certificate files written.
    Raises ``CertError`` when an identity's files exist already (nothing is overwritten)."""
    directory.mkdir(parents=True, exist_ok=True)
    wanted = list(identities)
    for identity in wanted:
        for path in (directory / f"{identity.common_name}.pem", directory / f"{identity.common_name}-key.pem"):
            if path.exists():
                raise CertError(f"{path} exists: remove it to re-issue {identity.common_name}")
    now = dt.datetime.now(dt.UTC)
    ca_cert, ca_key = _load_or_create_ca(directory, now)
    written = []
    for identity in wanted:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, identity.common_name)]))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=LEAF_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(_names(identity.hosts)), critical=False)
            # Every identity both dials (client) and, for routers, listens (server).
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        cert_path = directory / f"{identity.common_name}.pem"
        _write(directory / f"{identity.common_name}-key.pem", _key_pem(key), private=True)
        _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), private=False)
        written.append(cert_path)
    return written


# The identities the example deployment in deploy/ names (its ACL lists these common names).
DEFAULT_IDENTITIES = (
    "router:cart@cart-router",
    "router:gpu@gpu-router",
    "edge:cart-1",
    "server:gpu-1",
    "server:gpu-2",
    "operator:console",
    "operator:cli",
    "admin:ops",
)
