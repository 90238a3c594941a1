"""BiliVLA training (Stage I SFT, Stage II GRPO) on the tiny Qwen3-VL: the recipe, the rewards of eq. 4–7,
one prompt path with the server, and the smoke run: two SFT steps and two GRPO steps, finite losses,
adapters saved, packed with validation metrics, loaded by a ModelServer and served over Zenoh."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from typer.testing import CliRunner

from evaluation.dataset import DatasetConfig, generate, load_records
from evaluation.metrics import iou
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.backends.tiny_qwen import init_tiny
from model_server.decision_schema import format_decision
from model_server.prompt import PROMPT_VERSION
from model_server.registry import Registry
from services.config import ConfigError
from services.domain import Box
from training.cli import parse_overrides, train_app_vla
from training.common import (
    END_OF_TURN,
    IGNORE_INDEX,
    DecisionCollator,
    PackTarget,
    decision_reward,
    encode_prompt,
    load_recipe,
    load_rows,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "train" / "tiny.toml"


@dataclass
class Work:
    root: Path
    base: Path
    dataset: Path


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Work:
    root = tmp_path_factory.mktemp("training")
    init_tiny(root / "base", root / "random-adapter", seed=0)  # a random LoRA on q/k/v/o, for GRPO
    # ~40 frames, 3 phantoms: every split has each task (validation: 4 frames).
    generate(root / "dataset", size=0.004, seed=3, config=DatasetConfig(phantoms=3, max_steps=12))
    return Work(root, root / "base", root / "dataset")


def test_both_recipes_load_and_a_typo_is_refused() -> None:
    paper = load_recipe(ROOT / "configs" / "train" / "qwen3-vl-8b.toml")
    assert paper.sft.max_seq_length == 1024 and paper.sft.lr_scheduler == "linear"
    assert paper.sft.per_device_batch_size * paper.sft.gradient_accumulation_steps == 8
    assert paper.sft.optimizer == "adamw_bnb_8bit" and paper.sft.train_vision
    assert load_recipe(TINY).runtime.device == "cpu"
    with pytest.raises(ConfigError, match=r"unknown config key 'sft\.learning_rat'\. Did you mean .*learning_rate"):
        load_recipe(TINY, {"sft.learning_rat": 1.0})
    with pytest.raises(ConfigError, match="num_generations"):
        load_recipe(TINY, {"grpo.num_generations": 1})
    assert parse_overrides(["sft.max_steps=2", 'runtime.device="cpu"', "grpo.beta=0.1", "lora.x=abc"]) == {
        "sft.max_steps": 2,
        "runtime.device": "cpu",
        "grpo.beta": 0.1,
        "lora.x": "abc",
    }


def test_rewards_are_eq_4_to_7_with_the_evaluation_functions() -> None:
    row = {"target": "papilla", "bbox": [0.4, 0.3, 0.2, 0.2], "action": "left-up"}
    exact = decision_reward(format_decision("papilla", Box(0.4, 0.3, 0.2, 0.2), "left-up"), row)
    assert (exact.bbox, exact.action, exact.format, exact.total) == (pytest.approx(1.0), 1.0, 1.0, pytest.approx(3.0))
    shifted = Box(0.5, 0.3, 0.2, 0.2)
    wrong = decision_reward(format_decision("papilla", shifted, "forward"), row)
    assert wrong.action == 0.0 and wrong.format == 1.0
    assert wrong.bbox == pytest.approx(iou(shifted, Box(0.4, 0.3, 0.2, 0.2)))
    for text in ('{"target":"papilla","bbox":[0.4,0.3,0.2,0.2],"action":"left-up"}', "", "left-up"):
        nothing = decision_reward(text, row)  # not the schema (3 decimals): no part of the reward
        assert (nothing.bbox, nothing.action, nothing.format) == (0.0, 0.0, 0.0)


def test_training_examples_are_the_server_prompt_and_the_canonical_answer(work: Work) -> None:
    backend = QwenVLBackend(str(work.base), device="cpu")
    backend.load()
    rows = load_rows(work.dataset, "train", limit=2)
    collator = DecisionCollator(backend, work.dataset, max_seq_length=1024)
    batch = collator(rows)
    tokenizer = backend.tokenizer
    for i, row in enumerate(rows):
        prompt = encode_prompt(backend, work.dataset, row)
        length = int(batch["attention_mask"][i].sum())
        assert batch["input_ids"][i, : len(prompt.ids)].tolist() == prompt.ids  # exactly QwenVLBackend.encode
        labels = batch["labels"][i, :length]
        assert (labels[: len(prompt.ids)] == IGNORE_INDEX).all()
        answer = str(tokenizer.decode(labels[len(prompt.ids) :].tolist()))
        label = format_decision(row["target"], Box(*row["bbox"]), row["action"])
        assert '{"target":"' + answer == label + END_OF_TURN
    assert int(batch["mm_token_type_ids"][0].sum()) == 300  # 640×480 → 300 image tokens, as served
    with pytest.raises(ValueError, match="exceed max_seq_length 64"):
        DecisionCollator(backend, work.dataset, max_seq_length=64)(rows)


def test_grpo_scores_samples_with_the_samplers_log_probabilities(work: Work) -> None:
    import torch

    from training.common import FrozenVision, forced_prefix, load_policy
    from training.grpo import _Policy, sample_group

    overrides = {"grpo.temperature": 0.7, "grpo.num_generations": 3, "grpo.max_new_tokens": 8}
    recipe = load_recipe(TINY, {**overrides, "grpo.constrained": False})  # the paper's Stage II: generate()
    backend = load_policy(work.base, recipe.runtime)
    policy = _Policy(backend, work.root / "random-adapter", recipe.grpo)
    assert policy.parameters and all(".visual." not in n for n, p in policy.model.named_parameters() if p.requires_grad)
    row = load_rows(work.dataset, "train", limit=1)[0]
    prompt = encode_prompt(backend, work.dataset, row)
    features = policy.vision.features(str(row["frame"]), prompt)
    ids = torch.tensor([prompt.ids])
    common = {
        "input_ids": ids,
        "attention_mask": torch.ones_like(ids),
        "mm_token_type_ids": (ids == backend.image_token_id).long(),
        "image_grid_thw": prompt.image_grid_thw,
    }
    with torch.no_grad():  # the frozen tower's features are what the forward computes from the pixels
        from_pixels = policy.model(**common, pixel_values=prompt.pixel_values).logits
        from_features = policy.model(**common, mm_encoder_outputs=FrozenVision.encoder_outputs([features])).logits
    assert torch.equal(from_pixels, from_features)
    torch.manual_seed(0)
    group, texts = sample_group(policy, work.dataset, row, recipe.grpo, forced_prefix(backend))
    assert group.completions.shape[0] == 3 and group.rewards.shape == (3, 3) and len(texts) == 3
    assert all(text.startswith('{"target":"') for text in texts)
    assert float(group.advantages.sum()) == pytest.approx(0.0, abs=1e-4)
    torch.manual_seed(0)
    with torch.no_grad():
        sampled = policy.model.generate(
            **common,
            mm_encoder_outputs=FrozenVision.encoder_outputs([features]),
            do_sample=True,
            temperature=0.7,
            top_k=0,
            top_p=1.0,
            num_return_sequences=3,
            max_new_tokens=8,
            eos_token_id=policy.end_id,
            pad_token_id=policy.pad_id,
            suppress_tokens=[backend.image_token_id],
            output_scores=True,
            return_dict_in_generate=True,
        )
        logps = policy.forward_logps(group, temperature=0.7)
    completions = sampled.sequences[:, ids.shape[1] :]
    assert torch.equal(completions.masked_fill(group.mask == 0, policy.pad_id), group.completions)
    scores = torch.stack([torch.log_softmax(step.float(), -1) for step in sampled.scores], 1)
    expected = scores.gather(-1, completions.unsqueeze(-1)).squeeze(-1)
    mask = group.mask.bool()
    assert torch.allclose(logps[mask], expected[mask], atol=1e-4)
    # With advantages, the clipped surrogate moves the language LoRA only (the vision tower is frozen).
    from training.grpo import grpo_loss

    group.advantages = torch.tensor([1.0, -0.5, -0.5])
    parts = grpo_loss(policy, group, recipe.grpo, tokens_in_step=int(group.mask.sum()))
    parts["loss"].backward()
    grads = {n: p.grad for n, p in policy.model.named_parameters() if p.grad is not None}
    assert math.isfinite(float(parts["loss"])) and float(parts["clip_fraction"]) == 0.0  # on-policy: ratio 1
    assert grads and all(".language_model." in n and "lora_" in n for n in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads.values())


def test_constrained_grpo_scores_the_servers_samples_by_the_grammars_distribution(
    work: Work, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With ``grpo.constrained`` the K samples come from the server's own decoder: every one parses, and
    the loss's log-probability of each free token is the one the sampler drew it with (the softmax over the
    tokens the grammar allowed, at the temperature); forced tokens are attended to but not scored."""
    import torch

    import model_server.backends.qwen_vl as qwen_vl
    from training.common import forced_prefix, load_policy
    from training.grpo import _Policy, free_choices, sample_group

    recipe = load_recipe(TINY, {"grpo.temperature": 1.0, "grpo.num_generations": 4, "grpo.max_new_tokens": 64})
    assert recipe.grpo.constrained  # the tiny recipe's setting
    backend = load_policy(work.base, recipe.runtime)
    policy = _Policy(backend, work.root / "random-adapter", recipe.grpo)
    row = load_rows(work.dataset, "train", limit=1)[0]
    drawn: list[tuple[torch.Tensor, int]] = []  # each free choice: the allowed tokens' logits and the pick
    real_choose = qwen_vl._choose

    def spy(values: torch.Tensor, sampling: object, generator: object) -> int:
        choice = real_choose(values, sampling, generator)  # type: ignore[arg-type]
        drawn.append((values.clone(), choice))
        return choice

    monkeypatch.setattr(qwen_vl, "_choose", spy)
    torch.manual_seed(0)
    group, texts = sample_group(policy, work.dataset, row, recipe.grpo, forced_prefix(backend))
    assert all(text.startswith('{"target":"') for text in texts)
    assert group.rewards[:, 2].tolist() == [1.0] * 4  # R_fmt: every sample parses
    assert group.attention is not None and group.allowed is not None
    free = group.mask.sum(1).tolist()
    assert all(0 < n < a for n, a in zip(free, group.attention.sum(1).tolist(), strict=True))  # forced runs too
    # The sampler's calls come step by step over the rows still live; rebuild each row's log-probabilities.
    expected: list[list[float]] = [[] for _ in free]
    calls = iter(drawn)
    for step in range(max(free)):
        for i, n in enumerate(free):
            if n > step:
                values, choice = next(calls)
                expected[i].append(float(torch.log_softmax(values / 1.0, 0)[choice]))
    assert next(calls, None) is None
    with torch.no_grad():
        logps = policy.forward_logps(group, temperature=1.0)
    for i in range(4):
        scored = logps[i][group.mask[i].bool()].tolist()
        assert scored == pytest.approx(expected[i], abs=1e-4)
    # The same samples drawn again from the same seed; the grammar's walk refuses a token it never allows.
    torch.manual_seed(0)
    again, _ = sample_group(policy, work.dataset, row, recipe.grpo, forced_prefix(backend))
    assert torch.equal(again.completions, group.completions)
    tokens = [*backend.token_grammar.prefix_ids, backend.image_token_id]
    with pytest.raises(ValueError, match="leaves the grammar"):
        free_choices(backend.token_grammar, tokens, 64)


@pytest.fixture(scope="module")
def trained(work: Work) -> Iterator[dict[str, object]]:
    from training.grpo import train_grpo
    from training.sft import train_sft

    recipe = load_recipe(
        TINY,
        {
            "sft.max_steps": 2,
            "sft.train_vision": True,  # the paper's Stage I: LoRA on the vision tower too (frozen in GRPO)
            "sft.per_device_batch_size": 2,
            "sft.gradient_accumulation_steps": 1,
            "sft.eval_steps": 2,
            "sft.save_steps": 2,
            "sft.logging_steps": 1,
            "grpo.max_steps": 2,
            "grpo.prompts_per_step": 1,
            "grpo.num_generations": 2,
            "grpo.max_new_tokens": 40,
            "grpo.beta": 0.05,  # exercises the reference-adapter pass too
        },
    )
    registry = work.root / "registry"
    started = time.perf_counter()
    sft = train_sft(work.base, work.dataset, work.root / "sft", recipe, PackTarget(registry, "bilivla", "sft-smoke"))
    grpo = train_grpo(
        work.base,
        sft.adapter_dir,
        work.dataset,
        work.root / "grpo",
        recipe,
        PackTarget(registry, "bilivla", "grpo-smoke"),
    )
    yield {"sft": sft, "grpo": grpo, "registry": registry, "seconds": time.perf_counter() - started}


@pytest.mark.slow
def test_the_learning_bench_takes_a_finished_sft_stage_again(work: Work, trained: dict[str, object]) -> None:
    """``bench/train_learning.py --reuse-sft``: the stage an earlier run finished, read back whole; a folder
    without one is refused, never trained silently."""
    from bench.train_learning import finished_sft
    from training.sft import SFTResult

    sft, registry = trained["sft"], trained["registry"]
    assert isinstance(sft, SFTResult) and isinstance(registry, Path)
    again = finished_sft(work.root / "sft", registry)
    assert (again.version, again.steps, again.adapter_dir, again.seconds) == (
        sft.version,
        sft.steps,
        sft.adapter_dir,
        sft.seconds,
    )
    assert again.validation["frames"] == sft.validation["frames"]
    with pytest.raises(SystemExit, match="no finished SFT stage"):
        finished_sft(work.root / "no-such-stage", registry)


@pytest.mark.slow
def test_two_sft_and_two_grpo_steps_train_save_and_pack(work: Work, trained: dict[str, object]) -> None:
    from training.grpo import GRPOResult
    from training.sft import SFTResult

    sft, grpo = trained["sft"], trained["grpo"]
    assert isinstance(sft, SFTResult) and isinstance(grpo, GRPOResult)
    assert sft.steps == 2 and len(sft.losses) == 2 and all(math.isfinite(x) for x in sft.losses)
    assert grpo.steps == 2 and len(grpo.losses) == 2 and all(math.isfinite(x) for x in grpo.losses)
    assert sft.evaluations and sft.evaluations[0]["step"] == 2  # the periodic validation ran
    assert (work.root / "sft" / "checkpoints" / "checkpoint-2").is_dir()
    for result in (sft, grpo):
        assert (result.adapter_dir / "adapter_model.safetensors").is_file()
        assert (result.adapter_dir / "training.json").is_file()
        log = (result.out_dir / "metrics.jsonl").read_text().splitlines()
        assert any('"kind": "final"' in line for line in log)
    registry = Registry(Path(str(trained["registry"])))
    for ref, result in (("bilivla/sft-smoke", sft), ("bilivla/grpo-smoke", grpo)):
        manifest = registry.get(ref)
        assert manifest.prompt_version == PROMPT_VERSION and manifest.adapter == "adapter"
        assert manifest.base == str(work.base.resolve())
        frames = len(load_records(work.dataset, "validation"))
        assert result.validation["frames"] == frames
        assert manifest.evaluation == {
            "miou": round(result.validation["total"]["miou"], 4),
            "pr": round(result.validation["total"]["pr"], 4),
        }
        assert all(len(digest) == 64 for digest in manifest.files.values())
    # Vision frozen in Stage II: the vision LoRA of the SFT adapter comes through unchanged.
    from safetensors.torch import load_file

    before = load_file(str(sft.adapter_dir / "adapter_model.safetensors"))
    after = load_file(str(grpo.adapter_dir / "adapter_model.safetensors"))
    vision = [k for k in before if ".visual." in k]
    language = [k for k in before if ".language_model." in k and "lora_B" in k]
    assert vision and all(np.array_equal(before[k].numpy(), after[k].numpy()) for k in vision)
    assert any(not np.array_equal(before[k].numpy(), after[k].numpy()) for k in language) or grpo.losses == [0.0, 0.0]
    print(f"smoke training: {trained['seconds']:.1f} s")


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_packed_versions_are_served_over_zenoh(work: Work, trained: dict[str, object]) -> None:
    from edge_agent.inference import InferenceClient
    from model_server.config import ServerConfig
    from model_server.server import ModelServer
    from protos import pb
    from services.codec import encode_jpeg
    from services.processes import free_port
    from services.zenoh_session import client_config, open_session, router_config
    from tests.trust import SERVER_KEY, signing_args, trust_for

    registry = Path(str(trained["registry"]))
    frame = encode_jpeg((np.random.default_rng(5).random((480, 640, 3)) * 255).astype(np.uint8))
    port = free_port()
    router = open_session(router_config(port))
    try:
        for version in ("sft-smoke", "grpo-smoke"):
            config = ServerConfig(
                server_id=f"train-{version}",
                pool=version,
                registry=str(registry),
                version=f"bilivla/{version}",
                device="cpu",
                zenoh=client_config(port),
                signing_key=signing_args()[1].removeprefix("signing_key="),
            )
            server = ModelServer(config)
            server.start()
            session = open_session(client_config(port))
            client = InferenceClient(session, version, "cart-train", 5.0, trust_for([(f"train-{version}", SERVER_KEY)]))
            try:
                end = time.monotonic() + 15
                while not client.liveness.alive and time.monotonic() < end:
                    time.sleep(0.02)
                observation = pb.Observation(
                    cart_id="cart-train",
                    epoch=1,
                    seq=1,
                    stage=pb.STAGE_ENTRY_NAVIGATION,
                    jpeg=frame,
                    width=640,
                    height=480,
                    deadline_s=5,
                )
                result = client.request(observation)
                for seq in range(2, 5):  # the first query of a fresh session may race Zenoh's routes
                    if result.decision is not None:
                        break
                    observation.seq = seq
                    result = client.request(observation)
                assert result.decision is not None, result.detail
                model = result.decision.message.model
                assert (model.name, model.version) == ("bilivla", version)
                assert model.digest == Registry(registry).get(f"bilivla/{version}").digest
            finally:
                client.close()
                session.close()
                server.close()
    finally:
        router.close()


def test_cli_reports_a_missing_dataset(work: Work, tmp_path: Path) -> None:
    out = CliRunner().invoke(
        train_app_vla,
        ["sft", "--model", str(work.base), "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")],
        catch_exceptions=False,
    )
    assert out.exit_code == 1
    assert "no split 'train'" in out.output and "bilivla data generate" in out.output
