"""The qwen-vl backend on a tiny random Qwen3-VL built offline: same code path as a real checkpoint."""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from transformers import Qwen3VLForConditionalGeneration

from model_server.backends.base import BackendError, BackendRequest
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.backends.tiny_qwen import init_tiny, save_tiny_adapter
from model_server.decision_schema import ParsedDecision, parse_decision
from services.domain import Stage


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("tiny-qwen")
    init_tiny(root / "model", root / "adapter-a", seed=0)
    base = Qwen3VLForConditionalGeneration.from_pretrained(root / "model", local_files_only=True)
    save_tiny_adapter(base, root / "adapter-b", seed=7)  # same base and targets, other weights
    return root / "model", root / "adapter-a", root / "adapter-b"


@pytest.fixture(scope="module")
def backend(checkpoint: tuple[Path, Path, Path]) -> QwenVLBackend:
    model_dir, _, _ = checkpoint
    loaded = QwenVLBackend(str(model_dir), device="cpu")
    loaded.load()
    return loaded


def frames(count: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(count)]


def requests_for(images: list[np.ndarray]) -> list[BackendRequest]:
    stages = list(Stage)
    return [BackendRequest(img, stages[i % 3], stages[i % 3].instruction) for i, img in enumerate(images)]


def test_every_answer_is_a_valid_decision(backend: QwenVLBackend) -> None:
    results = backend.infer_batch(requests_for(frames(6, seed=1)))
    assert len(results) == 6
    for result in results:
        assert result.ok, result.error
        assert isinstance(parse_decision(result.raw_output), ParsedDecision)
        assert result.box is not None and result.box.is_valid()
    stats = backend.last_stats
    assert stats.image_tokens == [300] * 6
    assert stats.forward_passes < min(stats.generated_tokens)


def test_batch_equals_one_by_one(backend: QwenVLBackend) -> None:
    requests = requests_for(frames(3, seed=2))
    batched = backend.infer_batch(requests)
    single = [backend.infer_batch([r])[0] for r in requests]
    assert [r.raw_output for r in batched] == [r.raw_output for r in single]


def test_model_info_names_checkpoint_and_digest(backend: QwenVLBackend, checkpoint: tuple[Path, Path, Path]) -> None:
    info = backend.model
    assert info.name == checkpoint[0].name
    assert len(info.digest) == 64


@pytest.mark.slow
def test_adapters_load_switch_and_hotswap(checkpoint: tuple[Path, Path, Path]) -> None:
    model_dir, adapter_a, adapter_b = checkpoint
    backend = QwenVLBackend(str(model_dir), adapter_dir=str(adapter_a), device="cpu")
    backend.load()
    request = requests_for(frames(1, seed=3))
    digest_a = backend.model.digest
    out_a = backend.infer_batch(request)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second adapter loads without peft's "missing adapter keys"
        backend.load_adapter(str(adapter_b), "b")
    assert backend.active_adapter == "b" and backend.model.digest != digest_a
    out_b = backend.infer_batch(request)[0]
    assert out_a.ok and out_b.ok
    backend.set_adapter("default")
    assert backend.infer_batch(request)[0].raw_output == out_a.raw_output
    assert backend.model.digest == digest_a
    backend.hotswap_adapter(str(adapter_b))  # same targets and rank: weights swapped in place
    assert backend.infer_batch(request)[0].raw_output == out_b.raw_output
    with pytest.raises(BackendError, match="unknown adapter"):
        backend.set_adapter("nope")


def test_an_adapter_missing_weights_is_refused(checkpoint: tuple[Path, Path, Path], tmp_path: Path) -> None:
    from safetensors.torch import load_file, save_file

    model_dir, adapter_a, adapter_b = checkpoint
    broken = tmp_path / "broken"
    shutil.copytree(adapter_b, broken)
    weights = load_file(broken / "adapter_model.safetensors")
    save_file({k: v for k, v in weights.items() if "layers.1." not in k}, broken / "adapter_model.safetensors")
    backend = QwenVLBackend(str(model_dir), adapter_dir=str(adapter_a), device="cpu")
    backend.load()
    before = backend.infer_batch(requests_for(frames(1, seed=4)))[0].raw_output
    with pytest.raises(BackendError, match="missing adapter keys"):
        backend.load_adapter(str(broken), "broken")
    assert backend.active_adapter == "default"
    assert backend.infer_batch(requests_for(frames(1, seed=4)))[0].raw_output == before
    backend.load_adapter(str(adapter_b), "b")  # the failed load left nothing in the way
    assert backend.active_adapter == "b"


def test_missing_directory_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(BackendError, match="does not exist"):
        QwenVLBackend(str(tmp_path / "absent")).load()


def test_bin_weights_are_refused(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "pytorch_model.bin").write_bytes(b"\0")
    with pytest.raises(BackendError, match=r"no \.safetensors.*pytorch_model\.bin"):
        QwenVLBackend(str(tmp_path)).load()


def test_a_checkpoint_in_the_published_layout_is_served(tmp_path: Path) -> None:
    """Qwen3-VL-8B-Instruct's layout: sharded safetensors with model.safetensors.index.json, the chat
    template only in chat_template.json (as the published snapshot has it)."""
    import json

    init_tiny(tmp_path / "single", seed=0)
    published = tmp_path / "published"
    model = Qwen3VLForConditionalGeneration.from_pretrained(tmp_path / "single", local_files_only=True)
    model.save_pretrained(published, safe_serialization=True, max_shard_size="200KB")
    for name in ("tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"):
        shutil.copy2(tmp_path / "single" / name, published / name)
    config = json.loads((published / "tokenizer_config.json").read_text())
    template = config.pop("chat_template", None) or (tmp_path / "single" / "chat_template.jinja").read_text()
    (published / "tokenizer_config.json").write_text(json.dumps(config))
    (published / "chat_template.json").write_text(json.dumps({"chat_template": template}))
    shards = sorted(published.glob("model-*.safetensors"))
    assert len(shards) >= 3 and (published / "model.safetensors.index.json").is_file()
    assert not (published / "chat_template.jinja").exists()
    backend = QwenVLBackend(str(published), device="cpu")
    backend.load()
    single = QwenVLBackend(str(tmp_path / "single"), device="cpu")
    single.load()
    request = requests_for(frames(2, seed=6))
    assert [r.raw_output for r in backend.infer_batch(request)] == [r.raw_output for r in single.infer_batch(request)]
    assert backend._model.config._attn_implementation == "sdpa"
    assert backend.module.device.type == "cpu"
