"""Stage II, reward-guided policy optimisation (paper Sec. IV-D, eq. 4–7): GRPO from the SFT adapter.

**Not TRL's GRPOTrainer, and why.** In the installed TRL (1.16) the trainer feeds images to a VLM only
through a ``ProcessorMixin``: it renders prompts with ``processing_class.apply_chat_template`` and calls
``processing_class(images=…, text=…)`` again to build the forward pass's pixel inputs
(``GRPOTrainer._tokenize_prompts`` / ``_generate_and_score_completions``). For Qwen3-VL that processor is
``Qwen3VLProcessor``, which cannot be built without torchvision in transformers 5 (its video processor;
checked here: ``AutoProcessor.from_pretrained`` raises ImportError), and even with it the prompt would be
TRL's rendering, not the server's ``QwenVLBackend.encode`` (forced prefix included). TRL's
``rollout_func`` hook returns token ids only and drops the images from the loss pass. So this module
runs the same objective itself, on the same prompt path, ~200 lines:

* for each of ``prompts_per_step`` training frames, ``num_generations`` (K) completions are sampled
  (temperature, top-p) after the server's prompt, which ends in the forced prefix ``{"target":"``:
  - by default (the paper's Stage II) with ``generate`` and **no grammar**, so R_fmt can be 0;
    generation stops at ``<|im_end|>``;
  - with ``constrained = true``, by the server's own decoder (``QwenVLBackend.infer_batch`` with a
    seeded ``Sampling``): only tokens the decision grammar allows, the forced runs fed whole, exactly
    as a cart's request is decoded at a temperature. Every sample then parses (R_fmt is 1 throughout and
    carries no signal) and the action and box terms are what the advantages rank. The loss covers the
    *free* tokens only (a forced token has probability 1), each scored by the softmax over the tokens
    the grammar allowed there, which is the distribution the sampler drew from (top-p aside: as TRL,
    the log-probabilities ignore it). Why: a small or young model's unconstrained samples may never
    parse (the tiny model's did not, at any temperature), and then every reward is 0 and GRPO learns
    nothing, while serving never sees an unparsed answer;
* each completion's text (forced prefix + sampled text) gets the paper's reward
  ``R = R_bbox + R_act + R_fmt`` (``training.common.decision_reward``: ``evaluation.metrics.as_decision``
  = strict ``parse_decision``, ``evaluation.metrics.iou``, exact action match);
* advantages are group-relative, ``A_i = (r_i − mean(r)) / (std(r) + 1e-4)`` over the K samples of a frame
  (TRL's default ``scale_rewards="group"``);
* the loss is the clipped surrogate ``−min(ρ A, clip(ρ, 1 − ε, 1 + ε) A)`` per completion token, with
  ``ρ = π_θ / π_θ_old`` (1 on the first of ``iterations`` updates), plus ``β`` times the k3 estimate of
  KL(π_θ ‖ π_ref) against the SFT adapter when ``beta > 0`` (a second, frozen copy of the adapter);
  token losses are averaged over all completion tokens of the step (TRL's default ``loss_type="dapo"``)
  or per completion (``loss_aggregation = "sequence"``, the original GRPO). Log-probabilities use the
  sampling temperature, as TRL's do, and the sampler's distribution exactly (the image pad token,
  suppressed in sampling, is masked there too: a test checks them against ``generate``'s scores).

The vision encoder is frozen (the tower and any LoRA the SFT adapter put on it): only the language
model's LoRA is optimised, and each frame's image features are computed once, under ``no_grad``, for
its K samples and their loss pass (``training.common.FrozenVision``). Linear schedule, 8-bit AdamW where
available; a progress bar, ``out/metrics.jsonl`` (loss, rewards and their parts, format rate, clipped
fraction, KL, completion length per step; mIoU and PR of the validation split every ``eval_steps``),
adapter checkpoints in ``out/checkpoints``; at the end ``out/adapter``, scored on the validation split and
packed into the registry like Stage I. Errors: see ``training.common``.
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_server.backends.base import Sampling
from model_server.grammar import TokenGrammar
from training.common import (
    END_OF_TURN,
    TRAIN_SPLIT,
    VALIDATION_SPLIT,
    EncodedPrompt,
    FrozenVision,
    GRPOSettings,
    MetricsLog,
    PackTarget,
    StageResult,
    TrainRecipe,
    backend_request,
    decision_reward,
    encode_prompt,
    evaluate_split,
    evaluating,
    finish_stage,
    forced_prefix,
    headline,
    is_vision_parameter,
    load_policy,
    load_rows,
    policy_module,
    resolve_optimizer,
)

log = logging.getLogger("bilivla.train.grpo")

STAGE = "grpo"
POLICY, REFERENCE = "default", "reference"


@dataclass
class Group:
    """K sampled completions of one frame, with what the loss needs."""

    prompt: EncodedPrompt
    features: tuple[torch.Tensor, list[torch.Tensor]]
    completions: torch.Tensor  # K × C token ids, right-padded
    mask: torch.Tensor  # K × C, 1 on the tokens the loss scores (unconstrained: up to and including <|im_end|>)
    rewards: torch.Tensor  # K × 3: R_bbox, R_act, R_fmt
    advantages: torch.Tensor  # K
    old_logps: torch.Tensor | None = None  # K × C, with iterations > 1
    ref_logps: torch.Tensor | None = None  # K × C, with beta > 0
    # Constrained sampling: 1 on every real completion token (forced ones too), the forward pass's attention;
    # None: ``mask``.
    attention: torch.Tensor | None = None
    # Constrained sampling: K × C × V, the tokens the grammar allowed at each scored position (all True
    # elsewhere); None: every token but the image pad.
    allowed: torch.Tensor | None = None


@dataclass
class GRPOResult(StageResult):
    out_dir: Path
    adapter_dir: Path
    steps: int
    train_frames: int
    seconds: float
    optimizer: str
    trainable_parameters: int
    losses: list[float] = field(default_factory=list)
    mean_rewards: list[float] = field(default_factory=list)
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    validation: dict[str, Any] = field(default_factory=dict)
    version: str = ""
    digest: str = ""


class _Policy:
    """The peft model with the SFT adapter trainable on the language model only (and a frozen reference)."""

    def __init__(self, backend: Any, adapter_dir: Path, settings: GRPOSettings) -> None:
        from peft import PeftModel

        self.backend = backend
        self.core = policy_module(backend)
        self.model: Any = PeftModel.from_pretrained(self.core, str(adapter_dir), adapter_name=POLICY, is_trainable=True)
        if settings.beta > 0:
            self.model.load_adapter(str(adapter_dir), adapter_name=REFERENCE, is_trainable=False)
        self.freeze()
        self.parameters = [p for p in self.model.parameters() if p.requires_grad]
        if not self.parameters:
            raise ValueError(f"the adapter in {adapter_dir} has no LoRA on the language model to optimise")
        self.vision = FrozenVision(self.core)
        self.end_id = int(backend.tokenizer.convert_tokens_to_ids(END_OF_TURN))
        self.pad_id = int(backend.tokenizer.pad_token_id)

    def freeze(self) -> None:
        """Only the policy adapter's LoRA on the language model is trainable (peft's set_adapter resets this)."""
        for name, parameter in self.model.named_parameters():
            parameter.requires_grad = f".{POLICY}." in name and "lora_" in name and not is_vision_parameter(name)

    def forward_logps(self, group: Group, temperature: float) -> torch.Tensor:
        """Per-token log-probabilities (K × C) of the group's completions after its prompt."""
        k, width = group.completions.shape
        prompt = torch.tensor(group.prompt.ids, device=self.backend.device).unsqueeze(0).expand(k, -1)
        input_ids = torch.cat([prompt, group.completions], dim=1)
        completion_attention = group.attention if group.attention is not None else group.mask
        attention = torch.cat([torch.ones_like(prompt), completion_attention], dim=1)
        logits = self.model(
            input_ids=input_ids,
            attention_mask=attention,
            mm_token_type_ids=(input_ids == self.backend.image_token_id).long(),
            image_grid_thw=group.prompt.image_grid_thw.to(self.backend.device).expand(k, -1),
            mm_encoder_outputs=FrozenVision.encoder_outputs([group.features] * k),
            use_cache=False,
            logits_to_keep=width + 1,
        ).logits[:, :-1]  # position t predicts token t + 1
        scaled = logits.float() / temperature
        if group.allowed is not None:  # the grammar's choice at each free token: the sampler's distribution
            scaled = scaled.masked_fill(~group.allowed, float("-inf"))
        else:
            scaled[..., self.backend.image_token_id] = float("-inf")  # suppressed in sampling: the same distribution
        logps = torch.log_softmax(scaled, dim=-1)
        return logps.gather(-1, group.completions.unsqueeze(-1)).squeeze(-1)

    def reference_logps(self, group: Group, temperature: float) -> torch.Tensor:
        self.model.set_adapter(REFERENCE)
        try:
            with torch.no_grad():
                return self.forward_logps(group, temperature)
        finally:
            self.model.set_adapter(POLICY)
            self.freeze()


def sample_group(
    policy: _Policy, dataset_dir: Path, row: dict[str, Any], settings: GRPOSettings, prefix: str
) -> tuple[Group, list[str]]:
    """K completions of one frame, sampled after the server's prompt, with their rewards and advantages."""
    backend = policy.backend
    prompt = encode_prompt(backend, dataset_dir, row)
    features = policy.vision.features(str(row["frame"]), prompt)
    if settings.constrained:
        return _sample_constrained(policy, dataset_dir, row, settings, prompt, features)
    input_ids = torch.tensor([prompt.ids], device=backend.device)
    with torch.no_grad(), evaluating(policy.model):
        generated = policy.model.generate(
            input_ids=input_ids,
            attention_mask=torch.ones_like(input_ids),
            mm_token_type_ids=(input_ids == backend.image_token_id).long(),
            image_grid_thw=prompt.image_grid_thw.to(backend.device),
            mm_encoder_outputs=FrozenVision.encoder_outputs([features]),
            do_sample=True,
            temperature=settings.temperature,
            top_p=settings.top_p,
            top_k=0,
            num_return_sequences=settings.num_generations,
            max_new_tokens=settings.max_new_tokens,
            eos_token_id=policy.end_id,
            pad_token_id=policy.pad_id,
            suppress_tokens=[backend.image_token_id],  # an image pad would need image features
        )
    completions = generated[:, input_ids.shape[1] :]
    is_end = completions == policy.end_id
    # Tokens up to and including the first <|im_end|>; all of them when it never came (truncated).
    first_end = torch.where(is_end.any(1), is_end.int().argmax(1), completions.shape[1])
    positions = torch.arange(completions.shape[1], device=completions.device).unsqueeze(0)
    mask = (positions <= first_end.unsqueeze(1)).long()
    completions = completions.masked_fill(mask == 0, policy.pad_id)
    texts = []
    for ids, end in zip(completions.tolist(), first_end.tolist(), strict=True):
        texts.append(prefix + str(backend.tokenizer.decode(ids[:end])))
    rewards, advantages = _scored(texts, row, settings)
    group = Group(prompt, features, completions, mask, rewards, advantages.to(backend.device))
    return group, texts


def _scored(texts: Sequence[str], row: dict[str, Any], settings: GRPOSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """Each text's reward terms (K × 3: R_bbox, R_act, R_fmt) and the group-relative advantages."""
    parts = [decision_reward(text, row) for text in texts]
    rewards = torch.tensor([[r.bbox, r.action, r.format] for r in parts], dtype=torch.float32)
    total = rewards.sum(1)
    advantages = total - total.mean()
    if settings.scale_rewards:
        advantages = advantages / (total.std() + 1e-4)
    return rewards, advantages


def _sample_constrained(
    policy: _Policy,
    dataset_dir: Path,
    row: dict[str, Any],
    settings: GRPOSettings,
    prompt: EncodedPrompt,
    features: tuple[torch.Tensor, list[torch.Tensor]],
) -> tuple[Group, list[str]]:
    """K completions from the server's grammar-constrained decoder at the settings' temperature (module
    docstring), each seeded from torch's generator (``train_grpo`` seeds it: a run is reproducible)."""
    backend = policy.backend
    request = backend_request(dataset_dir, row)
    requests = []
    for _ in range(settings.num_generations):
        seed = int(torch.randint(0, 2**31 - 1, ()))
        sampling = Sampling(temperature=settings.temperature, top_p=settings.top_p, seed=seed)
        requests.append(replace(request, sampling=sampling, max_tokens=settings.max_new_tokens))
    with evaluating(policy.model):
        results = backend.infer_batch(requests)
    grammar = backend.token_grammar
    start = len(grammar.prefix_ids)
    walks = [free_choices(grammar, r.tokens, settings.max_new_tokens) for r in results]
    k, width = len(results), max(max(len(r.tokens) - start for r in results), 1)
    vocabulary = backend.module.get_output_embeddings().weight.shape[0]
    completions = torch.full((k, width), policy.pad_id, dtype=torch.long)
    attention = torch.zeros((k, width), dtype=torch.long)
    mask = torch.zeros((k, width), dtype=torch.long)
    allowed = torch.ones((k, width, vocabulary), dtype=torch.bool)
    for i, (result, walk) in enumerate(zip(results, walks, strict=True)):
        tokens = result.tokens[start:]
        completions[i, : len(tokens)] = torch.tensor(tokens, dtype=torch.long)
        attention[i, : len(tokens)] = 1
        for position, ids in walk:
            mask[i, position] = 1
            allowed[i, position] = False
            allowed[i, position, torch.tensor(ids, dtype=torch.long)] = True
    texts = [r.raw_output for r in results]
    rewards, advantages = _scored(texts, row, settings)
    device = backend.device
    group = Group(
        prompt,
        features,
        completions.to(device),
        mask.to(device),
        rewards,
        advantages.to(device),
        attention=attention.to(device),
        allowed=allowed.to(device),
    )
    return group, texts


def free_choices(grammar: TokenGrammar, tokens: Sequence[int], max_tokens: int) -> list[tuple[int, np.ndarray]]:
    """Where a grammar-constrained completion ``tokens`` (the forced prefix first, as
    ``BackendResult.tokens``) had a choice: (position after the prefix, the token ids allowed there), by
    walking the grammar along it again (deterministic: the decoder's own walk). Raises ``ValueError``
    when the tokens are not a walk of the grammar."""
    batch = grammar.batch([max_tokens])
    row = batch.rows[0]
    start = len(row.tokens)
    if list(tokens[:start]) != row.tokens:
        raise ValueError("the completion does not start with the grammar's forced prefix")
    choices = []
    while not row.done and len(row.tokens) < len(tokens):
        (ids,) = batch.masks()
        if not len(ids):
            break
        position = len(row.tokens)
        choices.append((position - start, ids))
        batch.accept(0, int(tokens[position]))
    if row.error or row.tokens != list(tokens):
        where = len(row.tokens) - 1 if row.error else len(row.tokens)
        raise ValueError(f"the completion {list(tokens)} leaves the grammar's walk at token {where}")
    return choices


def grpo_loss(policy: _Policy, group: Group, settings: GRPOSettings, tokens_in_step: int) -> dict[str, torch.Tensor]:
    """The clipped surrogate (+ β KL) of one group, scaled for its share of the step (module docstring)."""
    logps = policy.forward_logps(group, settings.temperature)
    old = group.old_logps if group.old_logps is not None else logps.detach()
    ratio = torch.exp(logps - old)
    advantages = group.advantages.unsqueeze(1)
    clipped = torch.clamp(ratio, 1 - settings.epsilon, 1 + settings.epsilon)
    per_token = -torch.min(ratio * advantages, clipped * advantages)
    mask = group.mask.float()
    kl = torch.zeros((), device=logps.device)
    if group.ref_logps is not None:
        delta = group.ref_logps - logps
        per_token_kl = torch.exp(delta) - delta - 1  # k3, always ≥ 0
        per_token = per_token + settings.beta * per_token_kl
        kl = (per_token_kl * mask).sum() / mask.sum().clamp(min=1)
    if settings.loss_aggregation == "token":
        loss = (per_token * mask).sum() / max(tokens_in_step, 1)
    else:
        per_sequence = (per_token * mask).sum(1) / mask.sum(1).clamp(min=1)
        loss = per_sequence.sum() / (settings.num_generations * settings.prompts_per_step)
    clip_fraction = ((ratio - clipped).abs() > 0).float().mul(mask).sum() / mask.sum().clamp(min=1)
    return {"loss": loss, "kl": kl.detach(), "clip_fraction": clip_fraction.detach()}


def _optimizer(
    settings: GRPOSettings, parameters: Sequence[torch.nn.Parameter], device: torch.device
) -> tuple[str, Any]:
    name = resolve_optimizer(settings.optimizer, device)
    if name == "adamw_bnb_8bit":
        import bitsandbytes as bnb

        return name, bnb.optim.AdamW8bit(parameters, lr=settings.learning_rate, weight_decay=settings.weight_decay)
    if name != "adamw_torch":
        raise ValueError(f"grpo.optimizer {settings.optimizer!r}: use adamw_bnb_8bit or adamw_torch")
    return name, torch.optim.AdamW(parameters, lr=settings.learning_rate, weight_decay=settings.weight_decay)


def _frames(rows: list[dict[str, Any]], seed: int) -> Iterator[dict[str, Any]]:
    """The training frames in a fresh random order each pass, for ever."""
    rng = random.Random(seed)
    while True:
        order = list(rows)
        rng.shuffle(order)
        yield from order


def probe_temperatures(
    model_dir: str | Path,
    adapter_dir: str | Path,
    dataset_dir: str | Path,
    recipe: TrainRecipe,
    temperatures: Sequence[float],
    frames: int = 12,
) -> list[dict[str, float]]:
    """At each temperature, ``frames`` train frames' groups of K samples from the adapter, as GRPO
    draws them: the share of samples that parse (R_fmt), the mean action and box terms, and the share of
    groups whose actions differ (the action term carries a learning signal only there). A GRPO run
    should sample where both the parse rate and that share are high enough to learn from."""
    model_dir, adapter_dir, dataset_dir = Path(model_dir), Path(adapter_dir), Path(dataset_dir)
    settings = recipe.grpo
    rows = load_rows(dataset_dir, TRAIN_SPLIT, settings.train_frames)
    backend = load_policy(model_dir, recipe.runtime)
    policy = _Policy(backend, adapter_dir, settings)
    prefix = forced_prefix(backend)
    order = _frames(rows, settings.seed)
    chosen = [next(order) for _ in range(frames)]
    out = []
    for temperature in temperatures:
        probe = replace(settings, temperature=temperature)
        groups = [sample_group(policy, dataset_dir, row, probe, prefix)[0] for row in chosen]
        rewards = torch.cat([g.rewards for g in groups])
        out.append(
            {
                "temperature": temperature,
                "format": float(rewards[:, 2].mean()),
                "action": float(rewards[:, 1].mean()),
                "bbox": float(rewards[:, 0].mean()),
                "groups_with_action_signal": sum(int(g.rewards[:, 1].std() > 0) for g in groups) / len(groups),
            }
        )
        log.info("temperature %.2f: %s", temperature, out[-1])
    return out


def train_grpo(
    model_dir: str | Path,
    adapter_dir: str | Path,
    dataset_dir: str | Path,
    out_dir: str | Path,
    recipe: TrainRecipe,
    pack_to: PackTarget | None = None,
) -> GRPOResult:
    """Run Stage II from the SFT adapter in ``adapter_dir`` (module docstring); packed into ``pack_to``."""
    from tqdm.auto import tqdm
    from transformers import get_scheduler

    settings = recipe.grpo
    model_dir, adapter_dir, dataset_dir, out = Path(model_dir), Path(adapter_dir), Path(dataset_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    torch.manual_seed(settings.seed)
    rows = load_rows(dataset_dir, TRAIN_SPLIT, settings.train_frames)
    load_rows(dataset_dir, VALIDATION_SPLIT)  # fail now, not after training, when the split is missing
    backend = load_policy(model_dir, recipe.runtime)
    policy = _Policy(backend, adapter_dir, settings)
    optimizer_name, optimizer = _optimizer(settings, policy.parameters, backend.device)
    scheduler = get_scheduler(
        settings.lr_scheduler, optimizer, num_warmup_steps=settings.warmup_steps, num_training_steps=settings.max_steps
    )
    trainable = sum(p.numel() for p in policy.parameters)
    log.info("GRPO: %d LoRA parameters trainable (language model; vision frozen)", trainable)
    result = GRPOResult(out, out / "adapter", 0, len(rows), 0.0, optimizer_name, trainable)
    metrics = MetricsLog(out / "metrics.jsonl")
    metrics.write("start", 0, {"stage": STAGE, "recipe": recipe.as_dict(), "adapter": str(adapter_dir)})
    prefix = forced_prefix(backend)
    frames = _frames(rows, settings.seed)
    policy.model.train()
    progress = tqdm(range(1, settings.max_steps + 1), desc="grpo", unit="step")
    for step in progress:
        groups = [
            sample_group(policy, dataset_dir, next(frames), settings, prefix)[0]
            for _ in range(settings.prompts_per_step)
        ]
        with torch.no_grad():
            for group in groups:
                if settings.iterations > 1:
                    group.old_logps = policy.forward_logps(group, settings.temperature)
                if settings.beta > 0:
                    group.ref_logps = policy.reference_logps(group, settings.temperature)
        tokens = int(sum(int(g.mask.sum()) for g in groups))
        for _ in range(settings.iterations):
            optimizer.zero_grad(set_to_none=True)
            loss_sum, kl_sum, clip_sum = 0.0, 0.0, 0.0
            for group in groups:
                parts = grpo_loss(policy, group, settings, tokens)
                parts["loss"].backward()
                loss_sum += float(parts["loss"].detach())
                kl_sum += float(parts["kl"]) / len(groups)
                clip_sum += float(parts["clip_fraction"]) / len(groups)
            grad_norm = float(torch.nn.utils.clip_grad_norm_(policy.parameters, settings.max_grad_norm))
            optimizer.step()
        scheduler.step()
        rewards = torch.cat([g.rewards for g in groups])
        entry = {
            "loss": loss_sum,
            "reward": float(rewards.sum(1).mean()),
            "reward_bbox": float(rewards[:, 0].mean()),
            "reward_action": float(rewards[:, 1].mean()),
            "reward_format": float(rewards[:, 2].mean()),
            "reward_std_in_group": float(torch.stack([g.rewards.sum(1).std() for g in groups]).mean()),
            "groups_without_signal": sum(int(g.rewards.sum(1).std() == 0) for g in groups) / len(groups),
            # Where the sampled actions of a group differ, the action term gives GRPO something to learn.
            "groups_with_action_signal": sum(int(g.rewards[:, 1].std() > 0) for g in groups) / len(groups),
            "completion_tokens": tokens / (len(groups) * settings.num_generations),
            "kl": kl_sum,
            "clip_fraction": clip_sum,
            "grad_norm": grad_norm,
            "learning_rate": float(scheduler.get_last_lr()[0]),
        }
        result.losses.append(loss_sum)
        result.mean_rewards.append(entry["reward"])
        progress.set_postfix(
            loss=f"{loss_sum:.4f}", reward=f"{entry['reward']:.3f}", fmt=f"{entry['reward_format']:.2f}"
        )
        if step % settings.logging_steps == 0 or step == settings.max_steps:
            metrics.write("train", step, entry)
        if step % settings.eval_steps == 0 and step != settings.max_steps:
            scores = evaluate_split(backend, policy.model, dataset_dir, VALIDATION_SPLIT, settings.eval_frames)
            evaluation = {"step": step, **headline(scores), "format_failures": scores["total"]["format_failures"]}
            result.evaluations.append(evaluation)
            metrics.write("offline_eval", step, evaluation)
            log.info("step %d: validation mIoU %.4f, PR %.4f", step, evaluation["miou"], evaluation["pr"])
        if step % settings.save_steps == 0 and step != settings.max_steps:
            policy.model.save_pretrained(str(out / "checkpoints" / f"checkpoint-{step}"), selected_adapters=[POLICY])
        result.steps = step
        if settings.max_seconds and time.perf_counter() - started >= settings.max_seconds:
            log.info("GRPO: the %.0f s budget is spent after %d steps", settings.max_seconds, step)
            break
    progress.close()
    policy.model.save_pretrained(str(result.adapter_dir), selected_adapters=[POLICY])
    notes = (
        f"Stage II GRPO (K={settings.num_generations}, beta={settings.beta}, vision frozen) from "
        f"{adapter_dir}, {result.steps} steps on {len(rows)} frames of {dataset_dir.name}"
    )
    finish_stage(
        STAGE,
        backend,
        policy.model,
        result,
        model_dir=model_dir,
        dataset_dir=dataset_dir,
        recipe=recipe,
        metrics=metrics,
        started=started,
        pack_to=pack_to,
        notes=notes,
        initial_adapter=adapter_dir,
    )
    return result


__all__ = ["GRPOResult", "Group", "free_choices", "grpo_loss", "probe_temperatures", "sample_group", "train_grpo"]
