"""One base for every adapter version (model_server/shared_base.py) and the hardened model operations of
``ModelHost``: three adapter versions on one tiny Qwen3-VL base hold one copy of it and answer as each
does alone; status answers and rollback goes through during a load; a load that fails for any reason
(a shape mismatch's RuntimeError here) is a refusal with its reason; the free-memory check; ``bases/``."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry
from safetensors import safe_open

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from transformers import Qwen3VLForConditionalGeneration

from model_server.backends.base import BackendRequest
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.backends.tiny_qwen import init_tiny, save_tiny_adapter
from model_server.engine import Engine
from model_server.metrics import ServerMetrics
from model_server.models import AdminError, ModelHost, check_free_memory, open_version
from model_server.registry import Registry, RegistryError, pack
from model_server.shared_base import BasePool
from protos import pb
from services.domain import Stage
from tests.base_lock import batch_in_flight

pytestmark = pytest.mark.timeout(240)

ADAPTERS = {"1.1": 1, "1.2": 7, "1.3": 11}  # version → adapter seed


@dataclass
class Work:
    base: Path
    adapters: dict[str, Path]
    registry: Registry


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Work:
    root = tmp_path_factory.mktemp("shared-base")
    base = root / "registry" / "bases" / "tiny"  # the documented layout: bases inside the registry folder
    init_tiny(base, seed=0)
    model = Qwen3VLForConditionalGeneration.from_pretrained(base, local_files_only=True)
    adapters = {}
    for version, seed in ADAPTERS.items():
        adapters[version] = root / f"adapter-{version}"
        save_tiny_adapter(model, adapters[version], seed=seed)
        pack(adapters[version], root / "registry", "bilivla", version, base=base)
    return Work(base, adapters, Registry(root / "registry"))


def frames() -> list[BackendRequest]:
    rng = np.random.default_rng(0)
    stages = list(Stage)
    images = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(2)]
    return [BackendRequest(img, stages[i], stages[i].instruction) for i, img in enumerate(images)]


def lora_parameters(adapter: Path) -> int:
    with safe_open(str(adapter / "adapter_model.safetensors"), framework="numpy") as tensors:
        return sum(int(np.prod(tensors.get_slice(k).get_shape())) for k in tensors.keys())  # noqa: SIM118


@pytest.fixture
def host(work: Work) -> Iterator[ModelHost]:
    bases = BasePool()
    first = open_version(work.registry, "bilivla/1.1", "cpu", None, bases)
    first.load()
    engine = Engine(first, "gpu-t", ServerMetrics(CollectorRegistry()))
    yield ModelHost(engine, work.registry, "gpu-t", device="cpu", warm_up=1, bases=bases)
    for loaded in list(bases.bases()):
        loaded.unload()


def command(op: int, version: str = "", **fields: Any) -> pb.ModelCommand:
    return pb.ModelCommand(op=op, version=version, requested_by="pytest", **fields)


def test_three_adapter_versions_hold_one_base_and_answer_as_alone(work: Work, host: ModelHost) -> None:
    (base,) = host.bases.bases()
    with_one = base.parameters_held()
    for version in ("1.2", "1.3"):
        status = host.execute(command(pb.MODEL_OP_LOAD, f"bilivla/{version}"))
        assert status.ok, status.error
    assert host.bases.bases() == [base]  # still one base
    with_three = base.parameters_held()
    added = lora_parameters(work.adapters["1.2"]) + lora_parameters(work.adapters["1.3"])
    assert with_three - with_one == added  # only the adapters' parameters were added
    alone = {}
    for version, adapter in work.adapters.items():
        single = QwenVLBackend(str(work.base), adapter_dir=str(adapter), device="cpu")
        single.load()
        alone[version] = [r.raw_output for r in single.infer_batch(frames())]
        assert single.parameters_held() == with_one  # the base plus one adapter, as the shared one held
        single.unload()
    assert len(set(map(tuple, alone.values()))) == 3  # the adapters do differ
    for version in ("1.1", "1.2", "1.3", "1.2", "1.1"):  # switching between batches, in any order
        shared = host._loaded[f"bilivla/{version}"].backend.infer_batch(frames())
        assert [r.raw_output for r in shared] == alone[version], version
    # Unloading a version deletes its adapter only; the others keep answering as before.
    assert host.execute(command(pb.MODEL_OP_UNLOAD, "bilivla/1.3")).ok
    assert base.parameters_held() == with_three - lora_parameters(work.adapters["1.3"])
    assert [r.raw_output for r in host._loaded["bilivla/1.2"].backend.infer_batch(frames())] == alone["1.2"]


def test_status_and_rollback_answer_while_a_load_runs(work: Work, host: ModelHost) -> None:
    assert host.execute(command(pb.MODEL_OP_LOAD, "bilivla/1.2")).ok
    assert host.execute(command(pb.MODEL_OP_ACTIVATE, "bilivla/1.2")).ok
    # A batch in flight on the base (its lock held) keeps the load of 1.3 waiting: the load is running.
    (shared,) = host.bases._bases.values()
    with batch_in_flight(shared.lock):
        loading = threading.Thread(target=host.execute, args=(command(pb.MODEL_OP_LOAD, "bilivla/1.3", warm_up=1),))
        loading.start()
        end = time.monotonic() + 10
        while host.execute(command(pb.MODEL_OP_STATUS)).message != "loading bilivla/1.3":
            assert time.monotonic() < end, "the load did not start"
            time.sleep(0.02)
        started = time.monotonic()
        refused = host.execute(command(pb.MODEL_OP_LOAD, "bilivla/1.3"))
        assert not refused.ok and "one load at a time" in refused.error
        rolled = host.execute(command(pb.MODEL_OP_ROLLBACK))
        assert rolled.ok, rolled.error
        assert rolled.active.version == "1.1" and time.monotonic() - started < 2.0
        assert loading.is_alive()  # the load still waits: the rollback did not wait for it
    loading.join(60)
    assert "bilivla/1.3" in host._loaded


def test_a_load_that_raises_runtime_error_is_a_refusal_with_its_reason(work: Work, host: ModelHost) -> None:
    broken = work.registry.root.parent / "broken"
    shutil.copytree(work.base, broken)
    config = json.loads((broken / "config.json").read_text())
    config["text_config"]["intermediate_size"] = 96  # the weights are 64 wide: a shape mismatch on load
    (broken / "config.json").write_text(json.dumps(config))
    pack(broken, work.registry.root, "broken", "1.0")
    status = host.execute(command(pb.MODEL_OP_LOAD, "broken/1.0"))
    assert not status.ok and "RuntimeError" in status.error and "broken/1.0" in status.error
    assert "broken/1.0" not in host._loaded and status.active.version == "1.1"
    assert host.execute(command(pb.MODEL_OP_STATUS)).ok  # nothing stuck: the next operation runs


def test_free_memory_check_refuses_what_does_not_fit() -> None:
    gib = 2**30
    check_free_memory(10 * gib, 13 * gib, "bilivla/1.3")  # 10 + 2 headroom fit in 13
    with pytest.raises(AdminError, match=r"need 17.00 GiB \+ 2.00 GiB headroom, 16.00 GiB is free"):
        check_free_memory(17 * gib, 16 * gib, "bilivla/2.0")


def test_the_bases_folder_is_not_a_version(work: Work) -> None:
    assert (work.registry.root / "bases" / "tiny" / "config.json").is_file()
    assert work.registry.problems() == []
    assert {m.ref for m in work.registry.versions()} >= {"bilivla/1.1", "bilivla/1.2", "bilivla/1.3"}
    with pytest.raises(RegistryError, match="folder of base checkpoints"):
        pack(work.adapters["1.1"], work.registry.root, "bases", "9", base=work.base)
