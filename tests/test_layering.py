"""The layering rules of DESIGN §2, checked on the source and in a fresh virtual environment."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = {"torch", "transformers", "peft", "trl", "torchvision"}


def _imports(package: str) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for path in (ROOT / package).rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
        found[str(path.relative_to(ROOT))] = names
    return found


PARTS = {"edge_agent", "model_server", "sim", "evaluation", "training"}
APPS = {"apps"}


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("protos", {"services"} | PARTS | APPS),
        # What every part shares imports none of the parts and not the application layer.
        ("services", PARTS | APPS),
        ("edge_agent", HEAVY | {"model_server", "sim"} | APPS),
        ("model_server", {"edge_agent", "sim"} | APPS),
        ("sim", HEAVY | {"model_server"} | APPS),
        # Only the application layer, bench/ and tests/ import the application layer.
        ("evaluation", APPS),
        ("training", APPS),
    ],
)
def test_package_does_not_import(package: str, forbidden: set[str]) -> None:
    offenders = {path: names & forbidden for path, names in _imports(package).items() if names & forbidden}
    assert not offenders, f"{package} must not import {sorted(forbidden)}: {offenders}"


def test_model_server_imports_torch_only_inside_backends() -> None:
    offenders = {p: n & HEAVY for p, n in _imports("model_server").items() if n & HEAVY and "/backends/" not in p}
    assert not offenders


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_edge_extra_installs_without_torch(tmp_path: Path) -> None:
    """`pip install .[edge]` in a fresh venv: no torch, transformers or peft, and the edge imports."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", f"{ROOT}[edge]"], check=True, cwd=tmp_path)
    listed = subprocess.run(
        [str(py), "-m", "pip", "list", "--format=freeze"], check=True, capture_output=True, text=True, cwd=tmp_path
    ).stdout.lower()
    installed = {line.split("==")[0] for line in listed.splitlines()}
    assert not installed & HEAVY, f"the edge extra pulled in {installed & HEAVY}"
    code = (
        "import sys; import edge_agent.agent, edge_agent.motors, edge_agent.supervisor, edge_agent.wall_contact, "
        "apps.cli, apps.edge; bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        f"{sorted(HEAVY | {'model_server', 'sim'})!r}); assert not bad, bad; print('ok')"
    )
    out = subprocess.run([str(py), "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path)
    assert out.stdout.strip() == "ok"
    help_text = subprocess.run(
        [str(venv / "bin" / "bilivla"), "edge", "--help"], check=True, capture_output=True, text=True, cwd=tmp_path
    ).stdout
    assert "edge agent" in help_text
