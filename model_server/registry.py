"""The model registry: packed model versions on disk, each verified file by file before it is loaded.

Layout: ``<root>/<name>/<version>/manifest.json`` beside the version's files; ``<root>/bases/`` holds
base checkpoints that adapter versions name (it is not a version name, and never listed as one). A ``qwen-vl`` version
carries either a full checkpoint in ``model/`` (and optionally a LoRA in ``adapter/``), or only a LoRA
in ``adapter/`` on a base checkpoint outside the registry (an 8B base is 16 GB, shared by many
adapters), named by absolute path and hashed file by file as ``base:<path>`` entries. A ``reference``
version (the pixel detector baseline) has no files but its manifest.

``pack`` copies into a hidden folder beside the target and renames it at the end, so an interrupted
pack never leaves a half version; a version is never overwritten. ``verify`` checks, before any weight
is read into a model: the prompt template version, that every listed file exists and no other file
sits beside them, every sha256, and that an adapter's LoRA shapes fit its base's weights (tensor
headers only). ``Manifest.digest`` (sha256 of the canonical manifest) is the model digest a Decision
names: it covers every file's digest.

Errors: ``RegistryError(ValueError)`` for everything here (bad manifest, unknown version, missing or
changed file, unlisted file, pickle-format weights, an adapter for another base); each message names
the manifest or file and what to do.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from model_server.backends.base import BACKENDS, BackendError, backend_spec
from model_server.prompt import PROMPT_VERSION

SCHEMA = 1
MANIFEST = "manifest.json"
BASE_PREFIX = "base:"  # files entries of a base checkpoint outside the version folder
# Name and version become Zenoh key parts and folder names; a leading dot would hide the folder.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")
PICKLE_SUFFIXES = frozenset({".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle"})  # no pickle anywhere
EVALUATION_KEYS = ("miou", "pr", "sr")  # the paper's metrics, each in [0, 1]
_PARTIAL = ".partial-"  # infix of the hidden folder an unfinished pack writes into
BASES = "bases"  # <root>/bases/: base checkpoints beside the versions, not a version name
_BLOCK = 1 << 20
_SHA256 = re.compile(r"[0-9a-f]{64}")


class RegistryError(ValueError):
    """A model version cannot be packed, found, or trusted; the message says which file and why."""


@dataclass(frozen=True)
class Manifest:
    """What a packed version is, as written in its manifest.json. Treat the dicts as read-only."""

    schema: int
    name: str
    version: str
    backend: str  # a key of model_server.backends.base.BACKENDS
    # The base checkpoint directory: relative inside the version folder ("model") or an absolute path
    # outside the registry (an adapter version); None for a version with no checkpoint (reference).
    base: str | None
    adapter: str | None  # the LoRA adapter directory, relative inside the version folder
    prompt_version: str  # model_server.prompt.PROMPT_VERSION the adapter was trained on
    preprocessing: dict[str, Any]  # the base's preprocessor_config.json; {} for reference
    files: dict[str, str]  # "relative/path" or "base:relative/path" → sha256 hex
    created: str  # ISO 8601, UTC
    notes: str = ""
    evaluation: dict[str, float] | None = field(default=None)  # miou / pr / sr in [0, 1]

    @property
    def ref(self) -> str:
        return f"{self.name}/{self.version}"

    @property
    def external_base(self) -> bool:
        return self.base is not None and Path(self.base).is_absolute()

    @property
    def digest(self) -> str:
        """The model digest Decisions name: sha256 of the UTF-8 of ``json.dumps(fields, sort_keys=True,
        separators=(",", ":"), ensure_ascii=False)``, so it does not depend on the file's layout."""
        canonical = json.dumps(asdict(self), sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        return hashlib.sha256(canonical.encode("utf-8")).hexdigest()

    def to_json(self) -> str:
        raw = asdict(self)
        raw["files"] = dict(sorted(self.files.items()))
        return json.dumps(raw, indent=2, ensure_ascii=False) + "\n"

    @classmethod
    def from_json(cls, text: str, where: str) -> Manifest:
        """Parse and validate strictly; raises ``RegistryError`` naming ``where`` and the field."""
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RegistryError(f"{where}: not valid JSON ({exc}): restore the manifest or re-pack") from exc
        if not isinstance(raw, dict):
            raise RegistryError(f"{where}: a manifest is a JSON object, not {_kind(raw)}")
        return _validate(raw, where)


@dataclass(frozen=True)
class _Problem:
    """A folder in the registry that is not a usable version, and why."""

    ref: str
    path: Path
    reason: str


# --- manifest validation ----------------------------------------------------------------------


def _kind(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    return "an array" if isinstance(value, list) else "an object"


def _hint(word: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(word, choices, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def check_name(value: object, what: str, where: str) -> str:
    """A name or version usable as a folder name and Zenoh key part; raises ``RegistryError``."""
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value):
        shown = repr(value) if isinstance(value, str) else _kind(value)
        raise RegistryError(
            f"{where}: {what} {shown} is not allowed: use letters, digits, '_', '.' and '-' "
            "(not starting with '.'), it becomes a folder name and a Zenoh key part"
        )
    if "name" in what and value == BASES:
        raise RegistryError(f"{where}: the name {BASES!r} is the registry's folder of base checkpoints: choose another")
    return value


def _inside(value: str, what: str, where: str) -> str:
    """A relative POSIX path that stays inside its folder (no '..', no absolute path)."""
    parts = value.split("/")
    if not value or value.startswith("/") or any(p in ("", ".", "..") for p in parts) or "\\" in value:
        raise RegistryError(f"{where}: {what} {value!r} must be a relative path inside the version folder")
    return value


def _validate(raw: dict[str, Any], where: str) -> Manifest:
    fields = list(Manifest.__dataclass_fields__)
    schema = raw.get("schema")
    if isinstance(schema, int) and not isinstance(schema, bool) and schema != SCHEMA:
        raise RegistryError(f"{where}: manifest schema {schema}, this server reads schema {SCHEMA}")
    if unknown := sorted(set(raw) - set(fields)):
        named = ", ".join(f"{key!r}{_hint(key, fields)}" for key in unknown)
        raise RegistryError(f"{where}: unknown field(s) {named}")
    if missing := [f for f in fields if f not in raw]:
        raise RegistryError(f"{where}: missing field(s) {', '.join(map(repr, missing))}")

    def expect(key: str, types: type | tuple[type, ...], what: str) -> Any:
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, types):  # no field is a boolean
            raise RegistryError(f"{where}: field {key!r} must be {what}, not {_kind(value)}")
        return value

    expect("schema", int, "an integer")
    name = check_name(raw["name"], "field 'name':", where)
    version = check_name(raw["version"], "field 'version':", where)
    backend = expect("backend", str, "a string")
    if backend not in BACKENDS:
        raise RegistryError(f"{where}: field 'backend': unknown backend {backend!r}{_hint(backend, list(BACKENDS))}")
    base = expect("base", (str, type(None)), "a path string or null")
    adapter = expect("adapter", (str, type(None)), "a path string or null")
    prompt_version = expect("prompt_version", str, "a string")
    preprocessing = expect("preprocessing", dict, "an object")
    files = expect("files", dict, 'an object of "path": "sha256 hex"')
    created = expect("created", str, "an ISO 8601 time string")
    notes = expect("notes", str, "a string")
    evaluation = expect("evaluation", (dict, type(None)), "an object or null")

    if not prompt_version:
        raise RegistryError(f"{where}: field 'prompt_version' is empty")
    try:
        stamp = datetime.fromisoformat(created)
    except ValueError as exc:
        raise RegistryError(f"{where}: field 'created': {created!r} is not an ISO 8601 time") from exc
    offset = stamp.utcoffset()
    if offset is None or offset.total_seconds() != 0:
        raise RegistryError(f"{where}: field 'created': {created!r} must be in UTC (end it with +00:00 or Z)")
    for path, digest in files.items():
        if not isinstance(digest, str) or not _SHA256.fullmatch(digest):
            raise RegistryError(f"{where}: field 'files': {path!r} needs a 64-digit lowercase sha256 hex")
        _inside(path.removeprefix(BASE_PREFIX), "field 'files': path", where)
    if evaluation is not None:
        evaluation = _check_evaluation(evaluation, where)
    manifest = Manifest(
        schema=SCHEMA,
        name=name,
        version=version,
        backend=backend,
        base=base,
        adapter=adapter,
        prompt_version=prompt_version,
        preprocessing=preprocessing,
        files=dict(files),
        created=created,
        notes=notes,
        evaluation=evaluation,
    )
    _check_layout(manifest, where)
    return manifest


def _check_evaluation(evaluation: Mapping[str, object], where: str) -> dict[str, float]:
    checked: dict[str, float] = {}
    for key, value in evaluation.items():
        if key not in EVALUATION_KEYS:
            raise RegistryError(
                f"{where}: field 'evaluation': unknown figure {key!r}{_hint(key, list(EVALUATION_KEYS))} "
                f"(known: {', '.join(EVALUATION_KEYS)})"
            )
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
            raise RegistryError(f"{where}: field 'evaluation': {key} must be a number in [0, 1], not {value!r}")
        checked[key] = float(value)
    return checked


def _check_layout(manifest: Manifest, where: str) -> None:
    """What the backend needs is listed: a checkpoint's config and weights, an adapter's config and weights."""
    files = manifest.files
    if not _needs_model(manifest.backend, where):
        if manifest.base is not None or manifest.adapter is not None or files:
            raise RegistryError(
                f"{where}: a {manifest.backend} version has no base, adapter or files (it has no weights)"
            )
        return
    if manifest.base is None:
        raise RegistryError(f"{where}: field 'base': a {manifest.backend} version needs a base checkpoint")
    if manifest.external_base:
        if manifest.adapter is None:
            raise RegistryError(f"{where}: field 'adapter': a version on a base outside its folder needs an adapter")
        base_prefix = BASE_PREFIX
    else:
        base_prefix = _inside(manifest.base, "field 'base':", where) + "/"
    if base_prefix + "config.json" not in files:
        raise RegistryError(f"{where}: field 'files' lists no {base_prefix}config.json for the base checkpoint")
    if not any(p.startswith(base_prefix) and p.endswith(".safetensors") for p in files):
        raise RegistryError(f"{where}: field 'files' lists no .safetensors weights for the base checkpoint")
    if manifest.adapter is not None:
        adapter = _inside(manifest.adapter, "field 'adapter':", where)
        for needed in ("adapter_config.json", "adapter_model.safetensors"):
            if f"{adapter}/{needed}" not in files:
                raise RegistryError(f"{where}: field 'files' lists no {adapter}/{needed} for the adapter")
    if any(p.startswith(BASE_PREFIX) for p in files) and not manifest.external_base:
        raise RegistryError(f"{where}: field 'files' has {BASE_PREFIX} entries but the base is inside the version")


# --- files and digests ------------------------------------------------------------------------


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as stream:
        while block := stream.read(_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def _files(directory: Path) -> list[str]:
    """Every file under ``directory`` as sorted relative POSIX paths; a link to a folder is refused."""
    found: list[str] = []
    for current, dirs, names in os.walk(directory):
        here = Path(current)
        for sub in dirs:
            if (here / sub).is_symlink():
                raise RegistryError(f"{here / sub} is a link to a folder: the registry hashes files; copy it instead")
        found += [(here / n).relative_to(directory).as_posix() for n in names]
    return sorted(found)


def _pickles(directory: Path) -> list[str]:
    return [p for p in _files(directory) if Path(p).suffix.lower() in PICKLE_SUFFIXES]


def _refuse_pickles(directory: Path) -> None:
    if bad := _pickles(directory):
        raise RegistryError(
            f"{directory} holds pickle-format weights ({', '.join(bad[:5])}): only .safetensors are loaded; "
            "convert them (e.g. save_pretrained(..., safe_serialization=True)) and remove the originals"
        )


def _is_checkpoint(directory: Path) -> bool:
    return (directory / "config.json").is_file() and any(directory.glob("*.safetensors"))


def _is_adapter(directory: Path) -> bool:
    return (directory / "adapter_config.json").is_file()


def _check_checkpoint(directory: Path, what: str) -> None:
    if not directory.is_dir():
        raise RegistryError(f"{what} {directory} does not exist or is not a folder: check the path")
    _refuse_pickles(directory)
    if not _is_checkpoint(directory):
        raise RegistryError(f"{what} {directory} is not a checkpoint: it needs config.json and *.safetensors weights")
    if not (directory / "preprocessor_config.json").is_file():
        raise RegistryError(f"{what} {directory} has no preprocessor_config.json (the image processor's settings)")


def _check_adapter(directory: Path) -> None:
    if not (directory / "adapter_model.safetensors").is_file():
        raise RegistryError(f"adapter {directory} has adapter_config.json but no adapter_model.safetensors")


def _read_json_object(path: Path, where: str) -> dict[str, Any]:
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RegistryError(f"{where}: cannot read {path.name} ({exc})") from exc
    if not isinstance(raw, dict):
        raise RegistryError(f"{where}: {path.name} is not a JSON object")
    return raw


def _sync(directory: Path) -> None:
    """fsync every file and folder under ``directory``, so a rename after it publishes durable data."""
    for current, _, names in os.walk(directory):
        for name in [*names, "."]:
            fd = os.open(Path(current) / name, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


# --- packing ----------------------------------------------------------------------------------


def pack(
    src: Path | None,
    root: Path,
    name: str,
    version: str,
    *,
    backend: str = "qwen-vl",
    base: Path | None = None,
    notes: str = "",
    evaluation: Mapping[str, float] | None = None,
    created: datetime | None = None,
) -> Manifest:
    """Pack ``src`` as ``<root>/<name>/<version>`` with its manifest; raises ``RegistryError``.

    qwen-vl: ``src`` is a full checkpoint (config.json + *.safetensors → ``model/``; a ``src/adapter/``
    with adapter_config.json → ``adapter/``) or a LoRA adapter (→ ``adapter/``) on ``base``, a checkpoint
    outside the registry that stays where it is and is hashed in place. reference: ``src`` is None.
    """
    where = "pack"
    check_name(name, "name", where)
    check_name(version, "version", where)
    if backend not in BACKENDS:
        raise RegistryError(f"pack: unknown backend {backend!r}{_hint(backend, list(BACKENDS))}")
    root = Path(root)
    target = root / name / version
    if target.exists():
        raise RegistryError(f"{name}/{version} already exists in {root}: a packed version is never overwritten")
    copies, base_dir = _plan(src, backend, base)
    raw: dict[str, Any] = {
        "schema": SCHEMA,
        "name": name,
        "version": version,
        "backend": backend,
        "base": None,
        "adapter": None,
        "prompt_version": PROMPT_VERSION,
        "preprocessing": {},
        "files": {},
        "created": (created or datetime.now(UTC)).astimezone(UTC).isoformat(timespec="seconds"),
        "notes": notes,
        "evaluation": None if evaluation is None else _check_evaluation(evaluation, where),
    }
    if base_dir is not None:
        raw["preprocessing"] = _read_json_object(base_dir / "preprocessor_config.json", where)
        raw["base"] = "model" if "model" in copies else str(base_dir)
        if "adapter" in copies:
            _check_adapter_fits(copies["adapter"], base_dir, where)
    (root / name).mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{version}{_PARTIAL}", dir=root / name))
    try:
        for dest, source in copies.items():
            try:
                shutil.copytree(source, staging / dest, ignore=_skip_adapter(source) if dest == "model" else None)
            except OSError as exc:
                raise RegistryError(f"pack: copying {source} failed ({exc}); nothing was packed") from exc
        if "adapter" in copies:
            raw["adapter"] = "adapter"
        files = {rel: sha256_file(staging / rel) for rel in _files(staging)}
        if base_dir is not None and "model" not in copies:
            files |= {BASE_PREFIX + rel: sha256_file(base_dir / rel) for rel in _files(base_dir)}
        raw["files"] = files
        manifest = _validate(raw, where)
        (staging / MANIFEST).write_text(manifest.to_json())
        staging.chmod(0o755)  # mkdtemp's 0700 would hide the version from a server run as another user
        _sync(staging)
        if target.exists():  # packed by someone else meanwhile
            raise RegistryError(f"{name}/{version} already exists in {root}: a packed version is never overwritten")
        staging.rename(target)
        _sync_folder(root / name)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return manifest


def _skip_adapter(source: Path) -> Any:
    """A checkpoint's own ``adapter/`` becomes the version's adapter, not part of ``model/``."""
    return lambda folder, names: {"adapter"} & set(names) if Path(folder) == source else set()


def _sync_folder(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _plan(src: Path | None, backend: str, base: Path | None) -> tuple[dict[str, Path], Path | None]:
    """What to copy (destination folder → source) and the base checkpoint directory."""
    if not _needs_model(backend, "pack"):
        if base is not None:
            raise RegistryError(f"pack: a {backend} version has no base checkpoint")
        if src is not None and (not Path(src).is_dir() or _files(Path(src))):
            raise RegistryError(f"pack: a {backend} version carries no files; leave SRC out (got {src})")
        return {}, None
    if src is None:
        raise RegistryError(f"pack: a {backend} version needs SRC, a checkpoint or a LoRA adapter directory")
    src = Path(src)
    if not src.is_dir():
        raise RegistryError(f"pack: {src} does not exist or is not a folder: check the path")
    _refuse_pickles(src)
    if _is_checkpoint(src):
        if base is not None:
            raise RegistryError(f"pack: {src} is a full checkpoint; --base is only for an adapter")
        _check_checkpoint(src, "checkpoint")
        copies = {"model": src}
        if (src / "adapter").is_dir():
            if not _is_adapter(src / "adapter"):
                raise RegistryError(f"pack: {src / 'adapter'} has no adapter_config.json: not a LoRA adapter")
            _check_adapter(src / "adapter")
            copies["adapter"] = src / "adapter"
        return copies, src
    if _is_adapter(src):
        _check_adapter(src)
        if base is None:
            raise RegistryError(f"pack: {src} is a LoRA adapter: name its base checkpoint with --base")
        base = Path(base).absolute()
        _check_checkpoint(base, "base checkpoint")
        return {"adapter": src}, base
    if (src / "config.json").is_file():
        raise RegistryError(f"pack: {src} has config.json but no .safetensors weights")
    raise RegistryError(
        f"pack: {src} is neither a checkpoint (config.json + *.safetensors) "
        "nor a LoRA adapter (adapter_config.json + adapter_model.safetensors)"
    )


# --- the registry -----------------------------------------------------------------------------


class Registry:
    """The versions under ``root``. Every call reads the disk afresh (versions arrive while serving)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path(self, manifest: Manifest) -> Path:
        return self.root / manifest.name / manifest.version

    def versions(self) -> list[Manifest]:
        """Readable versions, by name then creation time; unreadable folders are in ``problems()``."""
        return self._scan()[0]

    def problems(self) -> list[str]:
        """One line per folder that is not a usable version: "name/version: why"."""
        return [f"{p.ref}: {p.reason}" if p.ref else p.reason for p in self._scan()[1]]

    def get(self, ref: str) -> Manifest:
        """The version ``name/version``, or the only one called ``version``; raises ``RegistryError``."""
        manifests, problems = self._scan()
        if "/" in ref:
            matches = [m for m in manifests if m.ref == ref]
            broken = [p for p in problems if p.ref == ref]
        else:
            matches = [m for m in manifests if m.version == ref]
            broken = [p for p in problems if p.path.name == ref]
        if len(matches) == 1:
            return matches[0]
        if matches:
            refs = ", ".join(m.ref for m in matches)
            raise RegistryError(f"version {ref!r} exists under several names ({refs}): say which, as name/version")
        if broken:
            raise RegistryError(f"model version {broken[0].ref} cannot be used: {broken[0].reason}")
        known = [m.ref for m in manifests]
        hint = _hint(ref, known + [m.version for m in manifests])
        listing = ", ".join(known) if known else "none"
        raise RegistryError(f"unknown model version {ref!r}{hint} in {self.root}; known: {listing}")

    def _scan(self) -> tuple[list[Manifest], list[_Problem]]:
        manifests: list[Manifest] = []
        problems: list[_Problem] = []
        if not self.root.is_dir():
            return [], [_Problem("", self.root, f"the registry folder {self.root} does not exist")]
        names = (p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".") and p.name != BASES)
        for name_dir in sorted(names):
            for version_dir in sorted(p for p in name_dir.iterdir() if p.is_dir()):
                ref = f"{name_dir.name}/{version_dir.name}"
                if version_dir.name.startswith("."):
                    if _PARTIAL in version_dir.name:
                        reason = "left over from an interrupted pack: remove the folder"
                        problems.append(_Problem(ref, version_dir, reason))
                    continue
                try:
                    manifests.append(read_manifest(version_dir))
                except RegistryError as exc:
                    problems.append(_Problem(ref, version_dir, str(exc)))
        manifests.sort(key=lambda m: (m.name, datetime.fromisoformat(m.created)))
        return manifests, problems


def read_manifest(version_dir: Path) -> Manifest:
    """The manifest of one version folder, checked against the folder's names; raises ``RegistryError``."""
    path = version_dir / MANIFEST
    try:
        text = path.read_text()
    except OSError as exc:
        raise RegistryError(f"{path}: cannot read the manifest ({exc.strerror or exc}): re-pack the version") from exc
    manifest = Manifest.from_json(text, str(path))
    if (manifest.name, manifest.version) != (version_dir.parent.name, version_dir.name):
        raise RegistryError(
            f"{path}: the manifest is for {manifest.ref} but sits in {version_dir.parent.name}/{version_dir.name}: "
            "versions are not renamed by moving folders; re-pack it"
        )
    return manifest


# --- verification and loading -----------------------------------------------------------------


def base_dir(manifest: Manifest, root: Path) -> Path | None:
    if manifest.base is None:
        return None
    base = Path(manifest.base)
    return base if base.is_absolute() else Path(root) / manifest.name / manifest.version / base


def verify(manifest: Manifest, root: Path) -> None:
    """Check the version against its manifest before anything loads it; raises ``RegistryError``.

    The manifest on disk still is ``manifest``; the prompt template is the one this server builds;
    every listed file exists, no unlisted file sits beside them (a stray tokenizer or chat template
    changes what the model sees as much as a weight does), none is pickle-format, every sha256 matches;
    an adapter's LoRA shapes fit the base's weights.
    """
    version_dir = Path(root) / manifest.name / manifest.version
    where = f"model version {manifest.ref} ({version_dir})"
    if not version_dir.is_dir():
        raise RegistryError(f"{where}: the version folder is gone")
    if read_manifest(version_dir).digest != manifest.digest:
        raise RegistryError(f"{where}: {MANIFEST} changed since it was read: read the version again")
    if manifest.prompt_version != PROMPT_VERSION:
        raise RegistryError(
            f"{where}: packed for prompt template {manifest.prompt_version!r}, this server builds "
            f"{PROMPT_VERSION!r}: the adapter was trained on another wording; serve it with a server that "
            "builds that prompt, or train and pack one for this prompt"
        )
    base = base_dir(manifest, root)
    locations = {rel: _location(rel, version_dir, base) for rel in manifest.files}
    missing = [rel for rel, path in locations.items() if not path.is_file()]
    if missing:
        raise RegistryError(f"{where}: missing file(s) {', '.join(missing)}: restore them or re-pack the version")
    on_disk = {rel for rel in _files(version_dir) if rel != MANIFEST}
    if manifest.external_base and base is not None:
        on_disk |= {BASE_PREFIX + rel for rel in _files(base)}
    if extra := sorted(on_disk - set(manifest.files)):
        raise RegistryError(
            f"{where}: file(s) not in the manifest: {', '.join(extra)}: added after packing; remove them or re-pack"
        )
    if pickles := [rel for rel in manifest.files if Path(rel).suffix.lower() in PICKLE_SUFFIXES]:
        raise RegistryError(f"{where}: pickle-format file(s) {', '.join(pickles)}: only .safetensors are loaded")
    changed = []
    for rel, expected in manifest.files.items():
        actual = sha256_file(locations[rel])
        if actual != expected:
            changed.append(
                f"{rel}: sha256 mismatch (manifest {expected[:12]}…, on disk {actual[:12]}…): "
                "the file changed since packing"
            )
    if changed:
        raise RegistryError(f"{where}: {'; '.join(changed)}; restore the files or re-pack the version")
    if manifest.adapter is not None and base is not None:
        _check_adapter_fits(version_dir / manifest.adapter, base, where)


def _location(rel: str, version_dir: Path, base: Path | None) -> Path:
    if rel.startswith(BASE_PREFIX):
        assert base is not None  # _check_layout: base: entries only with an external base
        return base / rel.removeprefix(BASE_PREFIX)
    return version_dir / rel


def _needs_model(backend: str, where: str) -> bool:
    try:
        return backend_spec(backend).needs_model
    except BackendError as exc:
        raise RegistryError(f"{where}: {exc}") from exc


def backend_options(manifest: Manifest, root: Path) -> dict[str, object]:
    """``create_backend(manifest.backend, **options)`` keyword arguments; call ``verify`` first."""
    if not _needs_model(manifest.backend, str(manifest.ref)):
        return {}
    base = base_dir(manifest, root)
    adapter = Path(root) / manifest.name / manifest.version / manifest.adapter if manifest.adapter else None
    return {"model_dir": str(base), "adapter_dir": str(adapter) if adapter else None}


# --- does an adapter fit its base? ------------------------------------------------------------

# transformers ≥ 4.52 names Qwen-VL modules model.language_model.* / model.visual.*; older checkpoints
# store model.* / visual.* and are converted on load, so either spelling names the same weight.
_ALIASES = (("model.language_model.", "model."), ("model.visual.", "visual."))


def _tensor_shapes(path: Path, where: str) -> dict[str, list[int]]:
    """Tensor names and shapes from a safetensors header; no tensor data is read."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="numpy") as tensors:
            return {key: list(tensors.get_slice(key).get_shape()) for key in tensors.keys()}  # noqa: SIM118
    except (OSError, SafetensorError) as exc:
        raise RegistryError(f"{where}: {path} is not a readable safetensors file ({exc})") from exc


def _base_weight(module: str, weights: Mapping[str, list[int]]) -> tuple[str, list[int]] | None:
    candidates = [module]
    for new, old in _ALIASES:
        if module.startswith(new):
            candidates.append(old + module.removeprefix(new))
        elif module.startswith(old):
            candidates.append(new + module.removeprefix(old))
    for name in candidates:
        if name + ".weight" in weights:
            return name, weights[name + ".weight"]
    return None


def _describe_base(config: Mapping[str, Any]) -> str:
    text = config.get("text_config", config)
    if not isinstance(text, dict):
        return str(config.get("model_type", "unknown"))
    heads, hidden = text.get("num_attention_heads"), text.get("hidden_size")
    head_dim = text.get("head_dim") or (hidden // heads if isinstance(hidden, int) and heads else "?")
    return (
        f"{config.get('model_type', 'unknown model type')}: text hidden_size {hidden}, "
        f"{heads} heads / {text.get('num_key_value_heads')} KV heads × head_dim {head_dim}"
    )


def _check_adapter_fits(adapter: Path, base: Path, where: str) -> None:
    """Refuse an adapter made for another base: its LoRA shapes must fit the base's weights."""
    config = _read_json_object(base / "config.json", where)
    adapter_config = _read_json_object(adapter / "adapter_config.json", where)
    if adapter_config.get("peft_type") != "LORA":
        raise RegistryError(f"{where}: adapter peft_type {adapter_config.get('peft_type')!r}: only LoRA is served")
    wanted = (adapter_config.get("auto_mapping") or {}).get("base_model_class")
    architectures = config.get("architectures") or []
    if wanted and architectures and wanted not in architectures:
        raise RegistryError(
            f"{where}: the adapter was made for a {wanted}, the base {base} is a {', '.join(architectures)}"
        )
    weights: dict[str, list[int]] = {}
    for shard in sorted(base.glob("*.safetensors")):
        weights |= _tensor_shapes(shard, where)
    lora = _tensor_shapes(adapter / "adapter_model.safetensors", where)
    modules = sorted({key.rsplit(".lora_", 1)[0] for key in lora if ".lora_" in key})
    if not modules:
        raise RegistryError(f"{where}: adapter_model.safetensors holds no LoRA weights")
    transposed = bool(adapter_config.get("fan_in_fan_out"))
    misfits = [m for m in (_misfit(module, lora, weights, transposed) for module in modules) if m]
    if misfits:
        more = f" (and {len(misfits) - 1} more)" if len(misfits) > 1 else ""
        raise RegistryError(
            f"{where}: the adapter does not fit its base {base} ({_describe_base(config)}): {misfits[0]}{more}; "
            "it was trained on another base checkpoint"
        )


def _misfit(module: str, lora: Mapping[str, list[int]], weights: Mapping[str, list[int]], transposed: bool) -> str:
    """Why ``module``'s LoRA tensors do not fit the base's weight, or "" when they do."""
    target = module.removeprefix("base_model.model.")
    found = _base_weight(target, weights)
    if found is None:
        return f"it targets {target}, which the base checkpoint does not have"
    name, shape = found
    a, b = lora.get(f"{module}.lora_A.weight"), lora.get(f"{module}.lora_B.weight")
    ea, eb = lora.get(f"{module}.lora_embedding_A"), lora.get(f"{module}.lora_embedding_B")
    if a is not None and b is not None and len(a) >= 2 and len(b) >= 2 and len(shape) >= 2:
        # Linear: A is r × in, B is out × r, the weight out × in (in × out with fan_in_fan_out);
        # a convolution adds its kernel dimensions to A and the weight.
        out_features, in_features = (shape[1], shape[0]) if transposed else (shape[0], shape[1])
        fits = a[0] == b[1] and a[1] == in_features and b[0] == out_features and a[2:] == shape[2:]
        got = f"lora_A {a}, lora_B {b}"
    elif ea is not None and eb is not None and len(shape) == 2:  # embedding: A r × vocabulary, B width × r
        fits = ea[0] == eb[1] and ea[1] == shape[0] and eb[0] == shape[1]
        got = f"lora_embedding_A {ea}, lora_embedding_B {eb}"
    else:
        return ""  # DoRA magnitudes and the like: no shape rule to check here
    return "" if fits else f"{target}: LoRA shapes {got} do not fit the base's {name}.weight {shape}"
