"""The images' supply chain: base images pinned by digest, Python dependencies locked with hashes.

* each Dockerfile's default ``BASE_IMAGE`` is ``name:tag@sha256:<64 hex>`` and says plainly that the
  digest was not verified against the registry (none is reachable here); the cart's compose file
  builds from the same one;
* ``deploy/requirements/{edge,server}.txt`` agree with ``pyproject.toml``: every requirement of the
  image's extras (and of the build backend) is pinned at a version its specifier allows, every pin
  carries hashes, the edge lock has no torch stack and the server lock no torch (it comes from the CUDA
  index), and the Dockerfile installs that file with ``--require-hashes``;
* (slow, needs PyPI) ``scripts/lock-requirements`` makes exactly the committed files today.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SELF = canonicalize_name(PYPROJECT["project"]["name"])
# image: (Dockerfile, lock, extras, Python the lock is for, packages left out of the lock)
IMAGES = {
    "edge": ("edge.Dockerfile", "edge.txt", ("edge", "console"), "3.11", frozenset()),
    "server": ("server.Dockerfile", "server.txt", ("vla",), "3.12", frozenset({"torch"})),
}
HEAVY = {"torch", "transformers", "peft", "trl", "torchvision", "triton"}
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)((?:\s*\\\n\s*--hash=sha256:[0-9a-f]{64})*)", re.MULTILINE)


def pins(lock: Path) -> dict[str, tuple[Version, int]]:
    """name → (pinned version, number of hashes)."""
    out = {}
    for name, version, hashes in _PIN.findall(lock.read_text()):
        out[canonicalize_name(name)] = (Version(version), hashes.count("--hash=sha256:"))
    return out


def requirements(extras: tuple[str, ...]) -> list[Requirement]:
    """The project's requirements with these extras, self-references expanded, plus the build backend."""
    optional = PYPROJECT["project"]["optional-dependencies"]
    wanted = [Requirement(r) for r in PYPROJECT["project"]["dependencies"]]
    wanted += [Requirement(r) for r in PYPROJECT["build-system"]["requires"]]
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for text in optional[extra]:
            requirement = Requirement(text)
            if canonicalize_name(requirement.name) == SELF:
                todo += sorted(requirement.extras)
            else:
                wanted.append(requirement)
    return wanted


def default_base(dockerfile: str) -> str:
    match = re.search(r"^ARG BASE_IMAGE=(\S+)$", (DEPLOY / dockerfile).read_text(), re.MULTILINE)
    assert match, dockerfile
    return match.group(1)


@pytest.mark.parametrize("image", sorted(IMAGES))
def test_the_base_image_is_pinned_by_digest_and_says_how_far_to_trust_it(image: str) -> None:
    dockerfile = IMAGES[image][0]
    base = default_base(dockerfile)
    assert re.fullmatch(r"docker\.io/[a-z0-9./_-]+:[A-Za-z0-9._-]+@sha256:[0-9a-f]{64}", base), base
    text = (DEPLOY / dockerfile).read_text()
    assert "NOT verified against Docker Hub" in text and "imagetools inspect" in text


def test_the_cart_builds_from_the_edge_dockerfile_base() -> None:
    cart = yaml.safe_load((DEPLOY / "cart" / "compose.yaml").read_text())
    args = [s["build"]["args"]["BASE_IMAGE"] for s in cart["services"].values() if "build" in s]
    assert args and {a.split(":-", 1)[1].rstrip("}") for a in args} == {default_base("edge.Dockerfile")}


@pytest.mark.parametrize("image", sorted(IMAGES))
def test_the_lock_agrees_with_pyproject(image: str) -> None:
    dockerfile, lock_name, extras, python, left_out = IMAGES[image]
    lock = DEPLOY / "requirements" / lock_name
    pinned = pins(lock)
    environment = {"python_version": python, "python_full_version": f"{python}.0", "sys_platform": "linux"}
    environment |= {"platform_system": "Linux", "platform_machine": "x86_64", "implementation_name": "cpython"}
    environment |= {"os_name": "posix", "platform_python_implementation": "CPython", "extra": ""}
    problems = []
    for requirement in requirements(extras):
        name = canonicalize_name(requirement.name)
        if name in left_out or (requirement.marker and not requirement.marker.evaluate(environment)):
            continue
        if name not in pinned:
            problems.append(f"{requirement} is not in {lock_name}")
        elif not requirement.specifier.contains(pinned[name][0], prereleases=True):
            problems.append(f"{lock_name} pins {name}=={pinned[name][0]}, outside {requirement}")
    assert problems == [], f"run `make lock` and commit deploy/requirements/: {problems}"
    assert all(hashes > 0 for _, hashes in pinned.values()), "every pin has its hashes"
    assert len(pinned) == len(re.findall(r"^\S+==", lock.read_text(), re.MULTILINE))
    assert SELF not in pinned
    if image == "edge":
        assert not HEAVY & set(pinned), HEAVY & set(pinned)
    assert not left_out & set(pinned)
    # The Dockerfile installs exactly this file, hash-checked, and the project without its dependencies.
    text = (DEPLOY / dockerfile).read_text()
    assert f"COPY deploy/requirements/{lock_name} requirements.txt" in text
    assert "--require-hashes" in text and "-r requirements.txt" in text
    assert "--no-deps --no-build-isolation ." in text and "pip check" in text


def test_the_check_catches_a_lock_that_disagrees(tmp_path: Path) -> None:
    lock = tmp_path / "edge.txt"
    text = (DEPLOY / "requirements" / "edge.txt").read_text()
    lock.write_text(re.sub(r"^python-can==\S+", "python-can==3.0.0", text, flags=re.MULTILINE))
    requirement = next(r for r in requirements(("edge",)) if r.name == "python-can")
    assert not requirement.specifier.contains(pins(lock)["python-can"][0])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_lock_is_what_the_script_makes(tmp_path: Path) -> None:
    """Re-lock from PyPI (the index frozen at the script's date) and compare with the committed files."""
    result = subprocess.run(
        [str(ROOT / "scripts" / "lock-requirements"), str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
        env=dict(os.environ, UV=str(Path(sys.executable).with_name("uv"))),
    )
    assert result.returncode == 0, result.stderr
    for name in ("edge.txt", "server.txt"):
        assert (tmp_path / name).read_text() == (DEPLOY / "requirements" / name).read_text(), name
