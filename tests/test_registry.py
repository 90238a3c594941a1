"""The model registry on tiny Qwen3-VL checkpoints built offline: packing, listing, and every refusal."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from model_server.backends.base import create_backend
from model_server.prompt import PROMPT_VERSION
from model_server.registry import (
    MANIFEST,
    Manifest,
    Registry,
    RegistryError,
    backend_options,
    pack,
    sha256_file,
    verify,
)

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
CREATED = datetime(2025, 3, 1, 12, 0, tzinfo=UTC)
EVALUATION = {"miou": 0.62, "pr": 0.81, "sr": 0.91}


@dataclass(frozen=True)
class Checkpoints:
    base: Path  # tiny Qwen3-VL, text hidden 32
    adapter: Path  # LoRA trained on base
    full: Path  # base with the adapter in adapter/
    other_base: Path  # same layout, text hidden 48: the adapter does not fit it


@dataclass(frozen=True)
class Packed:
    root: Path
    full: Manifest  # bilivla/1.0: checkpoint + adapter in the version folder
    on_base: Manifest  # bilivla/1.1: adapter only, on the external base
    reference: Manifest  # reference/1


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> Checkpoints:
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    from model_server.backends.tiny_qwen import init_tiny

    root = tmp_path_factory.mktemp("checkpoints")
    init_tiny(root / "base", root / "adapter", seed=0)
    shutil.copytree(root / "base", root / "full")
    shutil.copytree(root / "adapter", root / "full" / "adapter")
    # Another base: same tokenizer and image settings, a wider language model (hidden 48, still 4 heads
    # × head_dim 8), so q/k/v/o take 48 inputs where the adapter's lora_A expects 32.
    config = Qwen3VLConfig.from_pretrained(root / "base")
    config.text_config.hidden_size = 48  # type: ignore[union-attr]
    config.vision_config.out_hidden_size = 48  # type: ignore[union-attr]
    Qwen3VLForConditionalGeneration(config).save_pretrained(root / "other-base", safe_serialization=True)
    for name in ("preprocessor_config.json", "tokenizer.json", "tokenizer_config.json", "chat_template.jinja"):
        shutil.copy(root / "base" / name, root / "other-base" / name)
    return Checkpoints(root / "base", root / "adapter", root / "full", root / "other-base")


@pytest.fixture(scope="module")
def packed(tmp_path_factory: pytest.TempPathFactory, checkpoints: Checkpoints) -> Packed:
    root = tmp_path_factory.mktemp("registry")
    full = pack(checkpoints.full, root, "bilivla", "1.0", notes="tiny full", evaluation=EVALUATION, created=CREATED)
    on_base = pack(checkpoints.adapter, root, "bilivla", "1.1", base=checkpoints.base)
    reference = pack(None, root, "reference", "1", backend="reference", notes="pixel detector baseline")
    return Packed(root, full, on_base, reference)


@pytest.fixture
def scratch(tmp_path: Path, packed: Packed) -> Registry:
    """A copy of the packed registry to damage (the adapter version still points at the shared base)."""
    shutil.copytree(packed.root, tmp_path / "registry")
    return Registry(tmp_path / "registry")


def _edit_manifest(version_dir: Path, **changes: Any) -> None:
    path = version_dir / MANIFEST
    raw = json.loads(path.read_text())
    raw.update(changes)
    path.write_text(json.dumps(raw, indent=2))


# --- packing and reading back ----------------------------------------------------------------


def test_full_checkpoint_is_packed_with_every_file_and_its_digest(packed: Packed, checkpoints: Checkpoints) -> None:
    manifest = packed.full
    assert (manifest.backend, manifest.base, manifest.adapter) == ("qwen-vl", "model", "adapter")
    assert manifest.prompt_version == PROMPT_VERSION
    assert manifest.created == "2025-03-01T12:00:00+00:00"
    assert manifest.evaluation == EVALUATION and manifest.notes == "tiny full"
    assert manifest.preprocessing["patch_size"] == 16 and manifest.preprocessing["merge_size"] == 2
    assert manifest.preprocessing["image_mean"] == [0.5, 0.5, 0.5]
    expected = {f"model/{p.name}" for p in checkpoints.base.iterdir()} | {
        f"adapter/{p.name}" for p in checkpoints.adapter.iterdir()
    }
    assert set(manifest.files) == expected  # adapter/ is not copied into model/ too
    assert manifest.files["model/model.safetensors"] == sha256_file(checkpoints.base / "model.safetensors")
    assert sorted(p.name for p in (packed.root / "bilivla").iterdir()) == ["1.0", "1.1"]  # no partial left


def test_manifest_round_trips_and_its_digest_is_the_canonical_json(packed: Packed) -> None:
    text = (packed.root / "bilivla" / "1.0" / MANIFEST).read_text()
    again = Manifest.from_json(text, "manifest.json")
    assert again == packed.full and again.digest == packed.full.digest
    canonical = json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"))
    assert again.digest == hashlib.sha256(canonical.encode()).hexdigest()
    assert Manifest.from_json(json.dumps(json.loads(text), indent=8), "x").digest == again.digest  # layout-free


def test_adapter_version_names_its_external_base_and_hashes_it(packed: Packed, checkpoints: Checkpoints) -> None:
    manifest = packed.on_base
    assert manifest.base == str(checkpoints.base.absolute()) and manifest.adapter == "adapter"
    assert manifest.files["base:model.safetensors"] == sha256_file(checkpoints.base / "model.safetensors")
    assert not (packed.root / "bilivla" / "1.1" / "model").exists()  # the base is not copied
    assert backend_options(manifest, packed.root) == {
        "model_dir": str(checkpoints.base.absolute()),
        "adapter_dir": str(packed.root / "bilivla" / "1.1" / "adapter"),
    }


def test_reference_version_has_only_its_manifest(packed: Packed) -> None:
    assert packed.reference.files == {} and packed.reference.preprocessing == {}
    assert [p.name for p in (packed.root / "reference" / "1").iterdir()] == [MANIFEST]
    verify(packed.reference, packed.root)
    assert backend_options(packed.reference, packed.root) == {}


def test_verify_passes_and_the_options_load_the_backend(packed: Packed) -> None:
    for manifest in (packed.full, packed.on_base):
        verify(manifest, packed.root)
    backend = create_backend("qwen-vl", **backend_options(packed.full, packed.root), device="cpu")
    backend.load()
    assert getattr(backend, "active_adapter", None) == "default"


# --- listing and looking up ------------------------------------------------------------------


def test_listing_reports_broken_folders_beside_the_good_versions(scratch: Registry) -> None:
    (scratch.root / "bilivla" / "2.0").mkdir()
    (scratch.root / "bilivla" / "2.1").mkdir()
    (scratch.root / "bilivla" / "2.1" / MANIFEST).write_text("{not json")
    shutil.copytree(scratch.root / "bilivla" / "1.0", scratch.root / "bilivla" / "1.2")  # moved, not re-packed
    (scratch.root / "bilivla" / ".3.0.partial-x1y2").mkdir()
    assert [m.ref for m in scratch.versions()] == ["bilivla/1.0", "bilivla/1.1", "reference/1"]
    problems = dict(line.split(": ", 1) for line in scratch.problems())
    assert set(problems) == {"bilivla/1.2", "bilivla/2.0", "bilivla/2.1", "bilivla/.3.0.partial-x1y2"}
    assert "cannot read the manifest" in problems["bilivla/2.0"]
    assert "not valid JSON" in problems["bilivla/2.1"]
    assert str(scratch.root / "bilivla" / "2.1" / MANIFEST) in problems["bilivla/2.1"]
    assert "the manifest is for bilivla/1.0 but sits in bilivla/1.2" in problems["bilivla/1.2"]
    assert "interrupted pack" in problems["bilivla/.3.0.partial-x1y2"]
    with pytest.raises(RegistryError, match=r"bilivla/2\.1 cannot be used: .*not valid JSON"):
        scratch.get("bilivla/2.1")


def test_versions_are_sorted_by_name_then_creation_time(tmp_path: Path) -> None:
    for version, day in (("b", 3), ("a", 5), ("c", 1)):
        pack(None, tmp_path, "ref", version, backend="reference", created=datetime(2025, 1, day, tzinfo=UTC))
    assert [m.version for m in Registry(tmp_path).versions()] == ["c", "b", "a"]


def test_get_by_name_and_version_or_by_a_unique_version(packed: Packed) -> None:
    registry = Registry(packed.root)
    assert registry.get("bilivla/1.1") == packed.on_base
    assert registry.get("1.0") == packed.full
    assert registry.get("reference/1") == packed.reference
    assert registry.path(packed.full) == packed.root / "bilivla" / "1.0"


def test_unknown_version_lists_what_exists_and_suggests(packed: Packed) -> None:
    with pytest.raises(RegistryError) as caught:
        Registry(packed.root).get("bilivla/1.2")
    message = str(caught.value)
    assert "unknown model version 'bilivla/1.2'" in message and "did you mean 'bilivla/1.1'?" in message
    assert "known: bilivla/1.0, bilivla/1.1, reference/1" in message
    with pytest.raises(RegistryError, match="known: none"):
        Registry(packed.root / "nowhere").get("1.0")


def test_a_version_under_two_names_needs_the_name(tmp_path: Path) -> None:
    for name in ("a", "b"):
        pack(None, tmp_path, name, "1", backend="reference")
    with pytest.raises(RegistryError, match=r"version '1' exists under several names \(a/1, b/1\)"):
        Registry(tmp_path).get("1")


# --- verify: each failure names the file --------------------------------------------------------


def test_a_flipped_byte_is_a_digest_mismatch_naming_the_file(scratch: Registry) -> None:
    manifest = scratch.get("bilivla/1.0")
    weights = scratch.path(manifest) / "model" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x01
    weights.write_bytes(bytes(data))
    with pytest.raises(RegistryError) as caught:
        verify(manifest, scratch.root)
    message = str(caught.value)
    assert "model/model.safetensors: sha256 mismatch (manifest " in message
    listed, actual = manifest.files["model/model.safetensors"], sha256_file(weights)
    assert f"(manifest {listed[:12]}…, on disk {actual[:12]}…)" in message
    assert "the file changed since packing" in message and "model/config.json" not in message


def test_a_changed_external_base_file_is_named_as_a_base_file(tmp_path: Path, checkpoints: Checkpoints) -> None:
    base = tmp_path / "base"
    shutil.copytree(checkpoints.base, base)
    manifest = pack(checkpoints.adapter, tmp_path / "registry", "bilivla", "1.1", base=base)
    (base / "config.json").write_text((base / "config.json").read_text() + " ")
    with pytest.raises(RegistryError, match=r"base:config\.json: sha256 mismatch"):
        verify(manifest, tmp_path / "registry")
    (base / "config.json").write_text((checkpoints.base / "config.json").read_text())
    verify(manifest, tmp_path / "registry")
    (base / "extra.safetensors").write_bytes(b"")
    with pytest.raises(RegistryError, match=r"not in the manifest: base:extra\.safetensors"):
        verify(manifest, tmp_path / "registry")


def test_a_deleted_file_is_named(scratch: Registry) -> None:
    manifest = scratch.get("bilivla/1.0")
    (scratch.path(manifest) / "model" / "tokenizer.json").unlink()
    with pytest.raises(RegistryError, match=r"bilivla/1\.0 .*missing file\(s\) model/tokenizer\.json: restore"):
        verify(manifest, scratch.root)


def test_an_unlisted_weight_file_is_refused(scratch: Registry) -> None:
    manifest = scratch.get("bilivla/1.0")
    model_dir = scratch.path(manifest) / "model"
    shutil.copy(model_dir / "model.safetensors", model_dir / "extra.safetensors")
    with pytest.raises(RegistryError, match=r"not in the manifest: model/extra\.safetensors"):
        verify(manifest, scratch.root)


def test_a_manifest_changed_after_reading_is_refused(scratch: Registry) -> None:
    manifest = scratch.get("bilivla/1.0")
    _edit_manifest(scratch.path(manifest), notes="edited")
    with pytest.raises(RegistryError, match=r"manifest\.json changed since it was read"):
        verify(manifest, scratch.root)


def test_another_prompt_version_is_refused_before_hashing(scratch: Registry) -> None:
    _edit_manifest(scratch.root / "bilivla" / "1.0", prompt_version="bilivla-prompt-v0")
    manifest = scratch.get("bilivla/1.0")
    with pytest.raises(RegistryError) as caught:
        verify(manifest, scratch.root)
    assert f"packed for prompt template 'bilivla-prompt-v0', this server builds {PROMPT_VERSION!r}" in str(caught.value)


BAD_MANIFESTS = [
    ({"nmae": "bilivla"}, r"unknown field\(s\) 'nmae' \(did you mean 'name'\?\)"),
    ({"created": None}, r"field 'created' must be an ISO 8601 time string, not null"),
    ({"files": ["model/config.json"]}, r"field 'files' must be an object .*, not an array"),
    ({"schema": True}, r"field 'schema' must be an integer, not a boolean"),
    ({"schema": 2}, r"manifest schema 2, this server reads schema 1"),
    ({"version": "1.0/../x"}, r"field 'version': '1\.0/\.\./x' is not allowed"),
    ({"name": ".hidden"}, r"field 'name': '\.hidden' is not allowed"),
    ({"backend": "qwen_vl"}, r"unknown backend 'qwen_vl' \(did you mean 'qwen-vl'\?\)"),
    ({"created": "2025-03-01T12:00:00"}, r"'created': .* must be in UTC"),
    ({"evaluation": {"miou": 1.5}}, r"miou must be a number in \[0, 1\]"),
    ({"evaluation": {"iou": 0.5}}, r"unknown figure 'iou' \(did you mean 'miou'\?\)"),
    ({"adapter": "../elsewhere"}, r"field 'adapter': '\.\./elsewhere' must be a relative path inside"),
    ({"files": {"../../etc/passwd": "0" * 64}}, r"'\.\./\.\./etc/passwd' must be a relative path inside"),
    ({"files": {"model/config.json": "abc"}}, r"'model/config\.json' needs a 64-digit lowercase sha256"),
]


@pytest.mark.parametrize(("change", "expected"), BAD_MANIFESTS)
def test_a_bad_manifest_names_the_manifest_and_the_field(packed: Packed, change: dict[str, Any], expected: str) -> None:
    raw = json.loads(packed.full.to_json())
    raw.update(change)
    with pytest.raises(RegistryError, match=r"^/reg/bilivla/1\.0/manifest\.json: .*" + expected):
        Manifest.from_json(json.dumps(raw), "/reg/bilivla/1.0/manifest.json")


def test_a_missing_field_is_named(packed: Packed) -> None:
    raw = json.loads(packed.full.to_json())
    del raw["prompt_version"], raw["files"]
    with pytest.raises(RegistryError, match=r"^m\.json: missing field\(s\) 'prompt_version', 'files'$"):
        Manifest.from_json(json.dumps(raw), "m.json")


def test_an_adapter_for_another_base_is_refused_at_pack(tmp_path: Path, checkpoints: Checkpoints) -> None:
    with pytest.raises(RegistryError) as caught:
        pack(checkpoints.adapter, tmp_path, "bilivla", "1.1", base=checkpoints.other_base)
    message = str(caught.value)
    assert "the adapter does not fit its base" in message and "text hidden_size 48" in message
    assert "k_proj: LoRA shapes lora_A [4, 32], lora_B [16, 4] do not fit" in message and "[16, 48]" in message
    assert not (tmp_path / "bilivla" / "1.1").exists()


def test_an_adapter_for_another_base_is_refused_at_verify(tmp_path: Path, checkpoints: Checkpoints) -> None:
    """A version whose digests all match but whose adapter was made for another base (packed by hand)."""
    root = tmp_path / "registry"
    good = pack(checkpoints.adapter, root, "bilivla", "1.1", base=checkpoints.base)
    version_dir = root / "bilivla" / "1.1"
    other = checkpoints.other_base.absolute()
    files = {k: v for k, v in good.files.items() if not k.startswith("base:")}
    files |= {f"base:{p.name}": sha256_file(p) for p in other.iterdir()}
    _edit_manifest(version_dir, base=str(other), files=files)
    manifest = Registry(root).get("bilivla/1.1")
    with pytest.raises(RegistryError, match=r"bilivla/1\.1 .*the adapter does not fit its base .*self_attn"):
        verify(manifest, root)


# --- pack refusals --------------------------------------------------------------------------------


def test_packing_over_an_existing_version_is_refused(packed: Packed, checkpoints: Checkpoints) -> None:
    before = (packed.root / "bilivla" / "1.0" / MANIFEST).read_text()
    with pytest.raises(RegistryError, match=r"bilivla/1\.0 already exists .*never overwritten"):
        pack(checkpoints.full, packed.root, "bilivla", "1.0")
    assert (packed.root / "bilivla" / "1.0" / MANIFEST).read_text() == before


@pytest.mark.parametrize("weights", ["pytorch_model.bin", "adapter_model.pt", "model.ckpt"])
def test_pickle_format_weights_are_refused(tmp_path: Path, checkpoints: Checkpoints, weights: str) -> None:
    src = tmp_path / "src"
    shutil.copytree(checkpoints.full, src)
    (src / "adapter" / weights).write_bytes(b"\x80\x04")
    with pytest.raises(RegistryError, match=rf"pickle-format weights \(adapter/{weights}\): only \.safetensors"):
        pack(src, tmp_path / "registry", "bilivla", "1.0")
    assert not (tmp_path / "registry").exists()


def test_an_interrupted_copy_leaves_no_version_and_no_partial_folder(tmp_path: Path, checkpoints: Checkpoints) -> None:
    src = tmp_path / "src"
    shutil.copytree(checkpoints.base, src)
    (src / "tokenizer.vocab").symlink_to(tmp_path / "gone")  # copytree fails after copying the rest
    with pytest.raises(RegistryError, match=r"copying .* failed .*nothing was packed"):
        pack(src, tmp_path / "registry", "bilivla", "1.0")
    assert list((tmp_path / "registry" / "bilivla").iterdir()) == []


@pytest.mark.parametrize(
    ("call", "expected"),
    [
        (lambda c, r: pack(c.base / "nope", r, "b", "1"), r"nope does not exist"),
        (lambda c, r: pack(c.adapter, r, "b", "1"), r"is a LoRA adapter: name its base checkpoint with --base"),
        (lambda c, r: pack(c.full, r, "b", "1", base=c.base), r"is a full checkpoint; --base is only for an adapter"),
        (lambda c, r: pack(c.adapter, r, "b", "1", base=c.adapter), r"is not a checkpoint: it needs config\.json"),
        (lambda c, r: pack(c.base, r, "b", "1", backend="reference"), r"a reference version carries no files"),
        (lambda c, r: pack(None, r, "b", "1"), r"needs SRC"),
        (lambda c, r: pack(c.base, r, "b b", "1"), r"name 'b b' is not allowed"),
        (lambda c, r: pack(c.base, r, "b", "1", evaluation={"sr": 2}), r"sr must be a number in \[0, 1\]"),
        (
            lambda c, r: pack(c.base, r, "b", "1", backend="qwen"),
            r"unknown backend 'qwen' \(did you mean 'qwen-vl'\?\)",
        ),
    ],
)
def test_pack_refuses_what_it_cannot_pack(tmp_path: Path, checkpoints: Checkpoints, call: Any, expected: str) -> None:
    with pytest.raises(RegistryError, match=expected):
        call(checkpoints, tmp_path)
    assert not (tmp_path / "b").exists() or list((tmp_path / "b").iterdir()) == []


def test_the_registry_imports_no_torch() -> None:
    code = "import model_server.registry, sys; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)
