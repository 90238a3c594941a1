"""The compose files of deploy/ as compose reads them: YAML (anchors and merge keys resolved), then
interpolated (compose specification §12). Shared by tests/test_deploy_files.py, which checks the files
against the code, and tests/deploy/, which runs what they say on two network namespaces."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE_FILES = {"cart": DEPLOY / "cart" / "compose.yaml", "gpu": DEPLOY / "gpu" / "compose.yaml"}
DOCS = ROOT / "docs" / "deploy.md"
# Values for the settings a deployment must give (${VAR:?…}); everything else takes its default.
REQUIRED = {
    "BILIVLA_GPU_BOX_ADDRESS": "192.0.2.10",
    "BILIVLA_CART_ADDRESS": "192.0.2.20",
    "BILIVLA_ADMIN_TOKEN": "test-admin-token",
    "GRAFANA_ADMIN_PASSWORD": "test-grafana-password",
}

_VARIABLE = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?+])([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's interpolation (spec §12): $$, $VAR, ${VAR}, ${VAR:-default}, ${VAR-default},
    ${VAR:?error}, ${VAR?error}, ${VAR:+alternative}. Raises ``KeyError`` for a required variable."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def substitute(match: re.Match[str]) -> str:
        if match.group(0) == "$$":
            return "$"
        name = match.group(1) or match.group(4)
        op, arg = match.group(2), match.group(3) or ""
        present = name in env
        set_and_not_empty = bool(env.get(name))
        if op in (":-", "-"):
            return env[name] if (set_and_not_empty if op == ":-" else present) else arg
        if op in (":?", "?"):
            if not (set_and_not_empty if op == ":?" else present):
                raise KeyError(f"{name}: {arg}")
            return env[name]
        if op in (":+", "+"):
            return arg if (set_and_not_empty if op == ":+" else present) else ""
        return env.get(name, "")

    return _VARIABLE.sub(substitute, value)


def variables(text: str) -> dict[str, str]:
    """Every ${VAR…} of a compose file: name → its operator ('' for none)."""
    return {m.group(1): m.group(2) or "" for m in _VARIABLE.finditer(text) if m.group(1)}


def compose(name: str, env: dict[str, str] | None = None) -> dict[str, Any]:
    """A compose file as compose sees it: YAML (anchors and merge keys resolved), then interpolated."""
    raw = yaml.safe_load(COMPOSE_FILES[name].read_text())
    document: dict[str, Any] = interpolate(raw, dict(REQUIRED) if env is None else env)
    return document


def binds(service: dict[str, Any]) -> list[tuple[str, str, bool]]:
    """(source, target, read-only) of every short-syntax volume of a service."""
    out = []
    for volume in service.get("volumes", []):
        source, target, *mode = volume.split(":")
        out.append((source, target, "ro" in mode))
    return out


def host_path(compose_file: Path, source: str) -> Path:
    return (compose_file.parent / source).resolve() if source.startswith(".") else Path(source)


def service_command(service: dict[str, Any]) -> list[str]:
    """The ``bilivla`` arguments a service runs; a ``sh -c`` wrapper is expanded with its environment."""
    command = list(service["command"])
    if service.get("entrypoint") == ["/bin/sh", "-c"]:
        (script,) = command
        env = {k: str(v) for k, v in service.get("environment", {}).items()}
        script = re.sub(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)\}?", lambda m: env[m.group(1)], script)
        words = shlex.split(script)
        assert words[:2] == ["exec", "bilivla"], f"the wrapper must exec bilivla, not {words[:2]}"
        return words[2:]
    return command
