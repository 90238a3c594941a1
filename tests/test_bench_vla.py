"""The VLA benchmarks, small: the closed-loop throughput core in process, and the GPU script's
``--config small --device cpu`` end to end as a subprocess (the command a GPU box runs, on the CPU)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from bench import gpu_decision_latency, throughput
from model_server.backends.base import BackendRequest
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.backends.tiny_qwen import init_tiny
from services.codec import decode_jpeg

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def backend(tmp_path_factory: pytest.TempPathFactory) -> Iterator[QwenVLBackend]:
    yield throughput.load_backend(None, "cpu", None, tmp_path_factory.mktemp("bench-vla"))


def requests(count: int) -> list[BackendRequest]:
    images = [decode_jpeg(throughput.cart_frames(i)[0]) for i in range(count)]
    stages = throughput.STAGES
    return [BackendRequest(img, stages[i % 3], stages[i % 3].instruction) for i, img in enumerate(images)]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_closed_loop_carts_get_only_ok_decisions(backend: QwenVLBackend) -> None:
    # At least 4 decisions per setting however slow the host (at load 20 one took 5.0 s, longer than the
    # 1.5 s window, and a setting saw none): what is checked is what came back, not how fast.
    settings = throughput.measure(
        backend, [1, 2], seconds=1.5, warmup_s=0.3, rounds=1, log=lambda _: None, min_decisions=4
    )
    assert [s["carts"] for s in settings] == [1, 2]
    for setting in settings:
        assert setting["decisions_ok"] > 0, setting
        assert setting["decisions"] == setting["decisions_ok"], setting
        assert setting["not_ok"] == {} and setting["lost_carts"] == 0, setting
        assert setting["decisions_per_s"] > 0, setting
        assert 0 < setting["latency"]["p50_ms"] <= setting["latency"]["p99_ms"], setting
        assert setting["batches"] > 0, setting
        assert 1 <= setting["mean_batch_size"] <= setting["carts"], setting
    assert settings[0]["speedup_vs_1"] == 1.0 and settings[1]["speedup_vs_1"] > 0
    assert settings[0]["mean_batch_size"] == 1.0


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_profiling_changes_no_decision_and_is_removed(backend: QwenVLBackend) -> None:
    batch = requests(2)
    before = [r.raw_output for r in backend.infer_batch(batch)]
    with throughput.profiling(backend) as profiler:
        parts = profiler.batch(batch)
        assert [r.raw_output for r in backend.infer_batch(batch)] == before
    assert {"encode", "_grammar_step"}.isdisjoint(vars(backend))
    assert [r.raw_output for r in backend.infer_batch(batch)] == before
    for kind in ("wall", "cpu"):
        assert set(parts[kind]) == {*throughput.PARTS, "total"}
        assert parts[kind]["vision"] > 0 and parts[kind]["lm_prefill"] > 0 and parts[kind]["lm_decode"] > 0
    assert sum(parts["wall"][p] for p in throughput.PARTS) == pytest.approx(parts["wall"]["total"])
    profile = throughput.profile_batches(backend, [1, 2], repeats=1)
    assert profile["wall"]["batching_speedup_bound"] > 0
    assert set(profile["wall"]["ms_per_batch"]) == {"1", "2"}


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_injected_model_decides_as_the_same_model_loaded_from_disk(tmp_path: Path) -> None:
    """The GPU script's ``inject`` path serves what ``disk`` (the serving load) serves."""
    outputs = {}
    for load in ("inject", "disk"):
        backend, facts = gpu_decision_latency.prepare_backend("small", "cpu", None, load, 0, tmp_path / load)
        assert facts["load"] == load
        outputs[load] = [r.raw_output for r in backend.infer_batch(requests(2))]
    assert outputs["inject"] == outputs["disk"]


def test_8b_architecture_has_the_published_parameter_count(tmp_path: Path) -> None:
    """Every config value of the 8B shows in the count (built on the meta device: no memory, no init)."""
    init_tiny(tmp_path)
    config = gpu_decision_latency.model_config("qwen3-vl-8b", tmp_path)
    model = gpu_decision_latency.build_random_model(config, "meta", torch.bfloat16, seed=0)
    assert gpu_decision_latency.parameter_count(model) == gpu_decision_latency.QWEN3_VL_8B_PARAMETERS
    text: Any = config.text_config
    assert text.vocab_size == 151936 and config.image_token_id < 151936


def test_unknown_config_suggests_the_close_one() -> None:
    with pytest.raises(argparse.ArgumentTypeError, match="Did you mean 'qwen3-vl-8b'"):
        gpu_decision_latency.config_name("qwen3-vl-8")


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_gpu_script_small_config_on_cpu(tmp_path: Path) -> None:
    out = tmp_path / "gpu_decision_latency.json"
    command = [sys.executable, "bench/gpu_decision_latency.py", "--config", "small", "--device", "cpu"]
    command += ["--carts", "1", "2", "--seconds", "1", "--warmup-s", "0.3", "--profile-sizes", "1"]
    command += ["--out", str(out)]
    env = os.environ | {"HF_HUB_OFFLINE": "1"}
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=220)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "p50_ms_at_1_cart" in done.stdout
    results = json.loads(out.read_text())
    assert results["bench"] == "gpu_decision_latency" and results["device"] == "cpu"
    assert results["model"]["config"] == "small" and results["model"]["load"] == "disk"
    assert results["model"]["parameters"] > 0
    assert results["targets_apply"] is False
    assert [s["carts"] for s in results["settings"]] == [1, 2]
    for setting in results["settings"]:
        assert setting["decisions_ok"] > 0
        assert setting["decisions"] == setting["decisions_ok"] and setting["lost_carts"] == 0
        assert setting["latency"]["p50_ms"] > 0
    assert set(results["targets"]) == {"p50_ms_at_1_cart"}
    assert results["profile"]["forward_passes"]["1"] > 1


def test_8b_architecture_with_the_real_tokenizer_keeps_the_published_count(tmp_path: Path) -> None:
    """The GPU script's 8B checkpoint takes Qwen3's real tokenizer: its special-token ids, the same count."""
    init_tiny(tmp_path, tokenizer_dir=gpu_decision_latency.DEFAULT_TOKENIZER)
    config = gpu_decision_latency.model_config("qwen3-vl-8b", tmp_path)
    model = gpu_decision_latency.build_random_model(config, "meta", torch.bfloat16, seed=0)
    assert gpu_decision_latency.parameter_count(model) == gpu_decision_latency.QWEN3_VL_8B_PARAMETERS
    assert config.image_token_id == 151655  # <|image_pad|> of the real vocabulary
