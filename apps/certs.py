"""``bilivla certs init``: a small CA, one certificate per identity of a deployment, the model servers'
decision-signing keys, and the routers' access control for all of them.

Zenoh's routers authenticate every connection with mutual TLS and match the peer's certificate
common name against the subjects of their access-control policy, so the common name carries role and
id: ``edge-<cart>``, ``server-<id>``, ``operator-<name>``, ``admin-<name>``, ``router-<name>`` (the role
is also the certificate's organisational unit). Every certificate also carries the subject alternative
names a TLS client checks against the endpoint it dialled (the host names given, plus ``localhost`` and
127.0.0.1 for tests on loopback).

Layout written under DIR: ``ca.pem`` / ``ca-key.pem`` (keep the key offline), and per identity
``<cn>.pem`` / ``<cn>-key.pem`` (mode 0600); per server ``server-<id>-decision-key.pem`` (Ed25519, mode
0600: the server signs every Decision with it) and ``server-keys.toml`` (every server's public key, for
the carts' ``trust.server_keys_file``); ``access-control.json5``, the routers' policy for every identity
issued in DIR so far (``apps/acl.py``), which is also written into the router configs named. Adding a
cart is therefore one command (``--identity edge:cart-2``). Existing keys and certificates are never
overwritten: delete them to re-issue. TLS keys are ECDSA P-256, validity 825 days (the CA 10 years).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from apps.acl import access_control, write_router_configs
from services.signing import (
    load_private_key,
    new_private_key,
    server_key_entry,
    write_private_key,
    write_server_keys_file,
)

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

    @property
    def decision_key_file(self) -> str:
        """A server's Ed25519 signing key (``server-<id>-decision-key.pem``)."""
        return f"{self.common_name}-decision-key.pem"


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
            .subject_name(
                x509.Name(
                    [
                        x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, identity.role),
                        x509.NameAttribute(NameOID.COMMON_NAME, identity.common_name),
                    ]
                )
            )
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
    issued = issued_identities(directory, ca_cert)
    for identity in issued:
        key_path = directory / identity.decision_key_file
        if identity.role == "server" and not key_path.exists():
            write_private_key(key_path, new_private_key())
    write_server_keys(directory, issued)
    (directory / "access-control.json5").write_text(
        "// The routers' access control for every identity issued here (bilivla certs init).\n"
        + json.dumps(access_control((i.role, i.name) for i in issued), indent=2)
        + "\n"
    )
    return written


def issued_identities(directory: Path, ca_cert: x509.Certificate | None = None) -> list[Identity]:
    """Every identity whose certificate in ``directory`` the deployment's CA issued."""
    ca = ca_cert or x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
    found = []
    for path in sorted(directory.glob("*.pem")):
        if path.name == "ca.pem" or path.name.endswith("-key.pem"):
            continue
        cert = x509.load_pem_x509_certificate(path.read_bytes())
        if cert.issuer != ca.subject:
            continue
        common_name = str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)
        role, _, name = common_name.partition("-")
        if role in ROLES and name and path.name == f"{common_name}.pem":
            found.append(Identity(role, name))
    return found


def write_server_keys(directory: Path, issued: Iterable[Identity]) -> Path:
    """``server-keys.toml``: every server's decision public key, for the carts' ``trust.server_keys_file``."""
    entries = [
        server_key_entry(i.name, load_private_key(directory / i.decision_key_file))
        for i in issued
        if i.role == "server"
    ]
    return write_server_keys_file(directory / "server-keys.toml", entries)


def update_router_configs(directory: Path, configs: Iterable[Path]) -> list[Path]:
    """Write the access control of every identity issued in ``directory`` into these zenohd configs."""
    section = access_control((i.role, i.name) for i in issued_identities(directory))
    return write_router_configs(configs, section)


# The identities the example deployment in deploy/ names (its ACL, deploy/zenoh/*.json5, is theirs).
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
