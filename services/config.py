"""The config loader every process shares, and the Zenoh settings every process has.

Each process has one dataclass tree, kept beside the part it configures (``edge_agent.config.EdgeConfig``,
``model_server.config.ServerConfig``, the router's in ``apps.cli``); the comment above a field is its
documentation. ``load(path, EdgeConfig)`` reads a TOML file, refuses unknown keys
with a "did you mean …?" hint and checks types and ranges, so a typo in a cart's config is an error at
start, never a silently ignored setting. The environment is read only by the CLI, never here.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the key and what is expected."""


@dataclass
class TlsConfig:
    # PEM file of the CA that signs every host of this deployment.
    root_ca_certificate: str = ""
    # This host's certificate and private key (PEM).
    certificate: str = ""
    private_key: str = ""
    # Require the peer to present a certificate signed by root_ca_certificate (mTLS).
    enable_mtls: bool = True


@dataclass
class ZenohConfig:
    # peer, client or router.
    mode: str = "peer"
    # Endpoints to connect to, e.g. "tcp/127.0.0.1:7447".
    connect: list[str] = field(default_factory=list)
    # Endpoints to listen on.
    listen: list[str] = field(default_factory=list)
    # Multicast scouting; off unless a deployment wants discovery on a trusted LAN.
    scouting: bool = False
    # TLS settings, used by tls/ endpoints (the deployment turns them on).
    tls: TlsConfig = field(default_factory=TlsConfig)

    def validate(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh.mode must be peer, client or router, not {self.mode!r}")
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh.mode = 'client' needs at least one zenoh.connect endpoint (a router)")


def require_positive(obj: Any, *names: str) -> None:
    for name in names:
        if getattr(obj, name) <= 0:
            raise ConfigError(f"{name} must be positive, not {getattr(obj, name)}")


T = TypeVar("T")


def load(path: str | Path | None, cls: type[T], overrides: dict[str, Any] | None = None) -> T:
    """Load ``cls`` from a TOML file (``None``: defaults), apply dotted overrides, validate."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    config = from_dict(cls, data)
    validate = getattr(config, "validate", None)
    if validate is not None:
        validate()
    return config


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build a dataclass from nested dicts, refusing unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'} must be a table, not {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{where}{key}"
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" Did you mean {where}{close[0]!r}?" if close else ""
            raise ConfigError(f"unknown config key {name!r}.{hint}")
        kwargs[key] = _convert(hints[key], value, name)
    return cls(**kwargs)


def _convert(hint: Any, value: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, f"{name}.")  # type: ignore[arg-type]
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list, not {type(value).__name__}")
        (item,) = typing.get_args(hint)[:1]
        items = [_convert(item, v, f"{name}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{name}: union types are not supported in config")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not (
        isinstance(value, hint) and not (hint is int and isinstance(value, bool))
    ):
        raise ConfigError(f"{name} must be {hint.__name__}, not {value!r}")
    return value
