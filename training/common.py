"""What both BiliVLA training stages share: the recipe, the policy, the dataset rows, collation, rewards.

**One code path.** The policy is a ``QwenVLBackend`` loaded like the server loads it; training adds LoRA
to the very module the backend decodes with. Every example's input is ``QwenVLBackend.encode`` (chat
template, ``model_server.prompt.build_prompt(stage)``, the checkpoint's image processor on the 640×480
frame, the forced prefix ``{"target":"``); the supervised answer is the rest of
``model_server.decision_schema.format_decision``'s canonical text, then ``<|im_end|>``. Evaluation is
``evaluation.metrics.evaluate_backend`` on that same backend (grammar-constrained decoding, as served),
and the GRPO rewards are ``evaluation.metrics.as_decision`` (strict ``parse_decision``) and
``evaluation.metrics.iou``, the functions the offline metrics use.

**The recipe** (``TrainRecipe``: ``[lora]``, ``[sft]``, ``[grpo]``, ``[runtime]`` tables of a TOML file,
``configs/train/*.toml``) is loaded by ``services.config.load``: unknown keys are refused with a
"did you mean", types are checked. LoRA targets are module-name regular expressions: the language
model's projections always; the vision tower's blocks and merger (the "projector") only where a stage
trains the vision encoder (the paper's Stage I does; its Stage II keeps it frozen).

Errors: ``services.config.ConfigError`` (a ``ValueError``) for a bad recipe, ``ValueError`` for an
example longer than ``max_seq_length`` or a label outside the schema, ``FileNotFoundError`` for a
missing split or frame, ``model_server.backends.base.BackendError`` for a checkpoint that cannot load,
``model_server.registry.RegistryError`` when packing fails.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, cast

import torch

from evaluation.dataset import load_records, read_image
from evaluation.metrics import as_decision, evaluate_backend, iou
from model_server.backends.base import BackendRequest
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.decision_schema import format_decision
from model_server.prompt import PROMPT_VERSION
from model_server.registry import Manifest, pack
from services.config import ConfigError, load
from services.domain import Action, Box, Stage

log = logging.getLogger("bilivla.train")

END_OF_TURN = "<|im_end|>"
IGNORE_INDEX = -100  # label of a position the loss skips (prompt, image, padding)
TRAIN_SPLIT, VALIDATION_SPLIT = "train", "validation"

# Qwen3-VL's language-model projections (attention and MLP), and the vision tower's linear layers: its
# blocks, the merger that projects patches into the language model (the paper's MLP projector) and the
# deepstack mergers. Explicit, because peft's "all-linear" would take the vision tower too.
LANGUAGE_TARGETS = r"model\.language_model\.layers\.\d+\.(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)"
VISION_TARGETS = (
    r"model\.visual\.(blocks\.\d+\.(attn\.(qkv|proj)|mlp\.linear_fc(1|2))"
    r"|merger\.linear_fc(1|2)|deepstack_merger_list\.\d+\.linear_fc(1|2))"
)


# --- the recipe -----------------------------------------------------------------------------------


@dataclass
class LoraSettings:
    # LoRA rank and scaling (alpha / rank multiplies the update).
    rank: int = 16
    alpha: int = 16
    dropout: float = 0.0
    # Module-name regex of the language model's LoRA targets.
    language_targets: str = LANGUAGE_TARGETS
    # Module-name regex of the vision tower's LoRA targets (used where a stage trains the vision encoder).
    vision_targets: str = VISION_TARGETS

    def validate(self) -> None:
        if self.rank < 1 or self.alpha < 1:
            raise ConfigError(f"lora.rank and lora.alpha must be at least 1 (got {self.rank}, {self.alpha})")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"lora.dropout must be in [0, 1), not {self.dropout}")


@dataclass
class SFTSettings:
    # Optimiser steps (each one effective batch = per_device_batch_size × gradient_accumulation_steps).
    max_steps: int = 2000
    per_device_batch_size: int = 1
    gradient_accumulation_steps: int = 8
    learning_rate: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int = 5
    # transformers' scheduler name (the paper: linear).
    lr_scheduler: str = "linear"
    # transformers' optimiser name; "adamw_bnb_8bit" (the paper's 8-bit AdamW) falls back to "adamw_torch"
    # where bitsandbytes or CUDA is missing, and the fallback is logged and recorded.
    optimizer: str = "adamw_bnb_8bit"
    max_grad_norm: float = 1.0
    # Longest example, tokens (prompt with its image tokens + answer); a longer one is an error, never cut.
    max_seq_length: int = 1024
    # Train the vision tower and projector (LoRA on them) as in the paper's Stage I.
    train_vision: bool = True
    # With train_vision off: each frame's image features computed once for the run, not every step
    # (the tower is frozen, so they are the same tensors; memory: see FrozenVision).
    cache_image_features: bool = False
    gradient_checkpointing: bool = False
    # Every this many steps: validation loss and the offline metrics; a checkpoint.
    eval_steps: int = 200
    save_steps: int = 200
    logging_steps: int = 10
    # Frames of the validation split scored (mIoU, PR) at each evaluation; 0: all of them.
    eval_frames: int = 0
    # Frames of the train split used; 0: all of them.
    train_frames: int = 0
    # DataLoader worker processes (frames are read and encoded in the collator).
    dataloader_workers: int = 0
    # Stop after this many seconds of training, at the end of a step (0: run max_steps). The schedule
    # stays the one of max_steps: a budget cuts it short (a benchmark's "as many steps as fit").
    max_seconds: float = 0.0
    seed: int = 0

    def validate(self) -> None:
        for name in ("max_steps", "per_device_batch_size", "gradient_accumulation_steps", "max_seq_length"):
            if getattr(self, name) < 1:
                raise ConfigError(f"sft.{name} must be at least 1, not {getattr(self, name)}")
        for name in ("eval_steps", "save_steps", "logging_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"sft.{name} must be at least 1, not {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ConfigError(f"sft.learning_rate must be positive, not {self.learning_rate}")
        if self.eval_frames < 0 or self.train_frames < 0 or self.warmup_steps < 0:
            raise ConfigError("sft.eval_frames, sft.train_frames and sft.warmup_steps must not be negative")
        if not self.train_vision and self.dataloader_workers:
            # The frozen tower's features are computed in the collator, with the model: not in a worker.
            raise ConfigError("sft.dataloader_workers must be 0 when sft.train_vision is false")


@dataclass
class GRPOSettings:
    # Optimiser steps; each samples num_generations completions for each of prompts_per_step frames.
    max_steps: int = 500
    prompts_per_step: int = 8
    # K, the group size of eq. 4–7's GRPO.
    num_generations: int = 8
    temperature: float = 1.0
    top_p: float = 1.0
    # Longest completion, tokens (a decision is ~32 with Qwen's vocabulary; longer cannot parse).
    max_new_tokens: int = 64
    learning_rate: float = 1e-5
    weight_decay: float = 0.0
    warmup_steps: int = 0
    lr_scheduler: str = "linear"
    optimizer: str = "adamw_bnb_8bit"
    max_grad_norm: float = 1.0
    # Sample within the decision grammar, by the server's decoder (training.grpo's docstring): R_fmt is then
    # always 1, and the loss scores the free tokens under the grammar's choice. False: the paper's Stage II.
    constrained: bool = False
    # KL coefficient β against the SFT policy (0: no reference pass, TRL's default).
    beta: float = 0.0
    # Clipping ε of the probability ratio, and updates μ per batch of samples (1: on-policy).
    epsilon: float = 0.2
    iterations: int = 1
    # "token": token losses averaged over every completion token of the step (TRL's default, DAPO);
    # "sequence": averaged per completion, then over completions (the original GRPO).
    loss_aggregation: str = "token"
    # Advantage = (r − mean) / (std + 1e-4) within the group when true, else r − mean.
    scale_rewards: bool = True
    eval_steps: int = 50
    save_steps: int = 50
    logging_steps: int = 1
    eval_frames: int = 0
    train_frames: int = 0
    # Stop after this many seconds of training, at the end of a step (0: run max_steps); the schedule
    # stays the one of max_steps.
    max_seconds: float = 0.0
    seed: int = 0

    def validate(self) -> None:
        for name in ("max_steps", "prompts_per_step", "max_new_tokens", "iterations"):
            if getattr(self, name) < 1:
                raise ConfigError(f"grpo.{name} must be at least 1, not {getattr(self, name)}")
        for name in ("eval_steps", "save_steps", "logging_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"grpo.{name} must be at least 1, not {getattr(self, name)}")
        if self.num_generations < 2:
            raise ConfigError(f"grpo.num_generations (K) must be at least 2 for a group, not {self.num_generations}")
        if not (self.temperature > 0 and 0 < self.top_p <= 1 and self.learning_rate > 0):
            raise ConfigError("grpo.temperature and grpo.learning_rate must be positive, grpo.top_p in (0, 1]")
        if self.beta < 0 or not 0 < self.epsilon < 1:
            raise ConfigError(f"grpo.beta must be ≥ 0 and grpo.epsilon in (0, 1) (got {self.beta}, {self.epsilon})")
        if self.loss_aggregation not in ("token", "sequence"):
            raise ConfigError(f"grpo.loss_aggregation must be 'token' or 'sequence', not {self.loss_aggregation!r}")
        if self.eval_frames < 0 or self.train_frames < 0 or self.warmup_steps < 0:
            raise ConfigError("grpo.eval_frames, grpo.train_frames and grpo.warmup_steps must not be negative")


@dataclass
class RuntimeSettings:
    # Torch device ("cuda", "cpu"); empty: CUDA when available.
    device: str = ""
    # Weights' dtype ("bfloat16", "float32"); empty: bfloat16 on CUDA, float32 on CPU (as served).
    dtype: str = ""
    # Torch CPU threads; 0: torch's default.
    threads: int = 0


@dataclass
class TrainRecipe:
    lora: LoraSettings = field(default_factory=LoraSettings)
    sft: SFTSettings = field(default_factory=SFTSettings)
    grpo: GRPOSettings = field(default_factory=GRPOSettings)
    runtime: RuntimeSettings = field(default_factory=RuntimeSettings)

    def validate(self) -> None:
        self.lora.validate()
        self.sft.validate()
        self.grpo.validate()

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_recipe(path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> TrainRecipe:
    """The recipe in the TOML file at ``path`` (None: the defaults, the paper's setting) with dotted
    ``overrides`` (``{"sft.max_steps": 2}``); raises ``ConfigError``."""
    return load(path, TrainRecipe, dict(overrides or {}))


# --- the policy -------------------------------------------------------------------------------------


def load_policy(model_dir: str | Path, runtime: RuntimeSettings) -> QwenVLBackend:
    """The base checkpoint loaded as the server loads it (raises ``BackendError``)."""
    if runtime.threads:
        torch.set_num_threads(runtime.threads)
    backend = QwenVLBackend(str(model_dir), device=runtime.device or None, dtype=runtime.dtype or None)
    backend.load()
    return backend


def policy_module(backend: QwenVLBackend) -> Any:
    """The torch module ``backend`` decodes with. peft mutates it in place, so a LoRA added to it for
    training is the LoRA the backend evaluates with: no second copy of the weights, no second code path."""
    return backend.module


def lora_config(lora: LoraSettings, *, vision: bool) -> Any:
    from peft import LoraConfig

    targets = f"({lora.language_targets})|({lora.vision_targets})" if vision else lora.language_targets
    return LoraConfig(
        r=lora.rank, lora_alpha=lora.alpha, lora_dropout=lora.dropout, target_modules=targets, bias="none"
    )


def is_vision_parameter(name: str) -> bool:
    return ".visual." in name


def count_parameters(model: torch.nn.Module) -> tuple[int, int]:
    """(trainable, all) parameter counts."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return trainable, sum(p.numel() for p in model.parameters())


@contextlib.contextmanager
def evaluating(model: torch.nn.Module) -> Iterator[None]:
    """``model`` in eval mode (no dropout) for the block, back in its former mode after."""
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


def resolve_optimizer(name: str, device: torch.device) -> str:
    """``name``, or "adamw_torch" where the 8-bit AdamW cannot run (no CUDA or no bitsandbytes)."""
    if name != "adamw_bnb_8bit":
        return name
    if device.type != "cuda":
        log.warning("8-bit AdamW needs CUDA: using adamw_torch on %s", device)
        return "adamw_torch"
    try:
        import bitsandbytes  # noqa: F401
    except ImportError:
        log.warning("bitsandbytes is not installed: using adamw_torch instead of 8-bit AdamW")
        return "adamw_torch"
    return name


# --- dataset rows and collation ----------------------------------------------------------------------


def load_rows(dataset_dir: str | Path, split: str, limit: int = 0) -> list[dict[str, Any]]:
    """The records of ``split`` (``evaluation.dataset`` format), the first ``limit`` when given; the
    ``image`` key is renamed ``frame`` (a path, not an image: TRL treats an ``image`` column as pixels)."""
    records = load_records(Path(dataset_dir), split)
    if limit:
        records = records[:limit]
    rows = []
    for record in records:
        row: dict[str, Any] = {k: v for k, v in record.items() if k != "image"}
        row["frame"] = record["image"]
        rows.append(row)
    if not rows:
        raise ValueError(f"split {split!r} of {dataset_dir} has no frames")
    return rows


def label_text(row: Mapping[str, Any]) -> str:
    """The canonical decision of a row's label (``format_decision``); raises ``ValueError``."""
    return format_decision(str(row["target"]), Box(*(float(v) for v in row["bbox"])), str(row["action"]))


def backend_request(dataset_dir: Path, row: Mapping[str, Any]) -> BackendRequest:
    image = read_image(dataset_dir, {"image": row["frame"]})
    return BackendRequest(image, Stage.parse(str(row["stage"])), str(row["instruction"]))


@dataclass(frozen=True, slots=True)
class EncodedPrompt:
    """One frame as the server encodes it: prompt ids (image pads expanded, forced prefix) and pixels."""

    ids: list[int]
    pixel_values: torch.Tensor
    image_grid_thw: torch.Tensor


def encode_prompt(backend: QwenVLBackend, dataset_dir: Path, row: Mapping[str, Any]) -> EncodedPrompt:
    ids, vision = backend.encode(backend_request(dataset_dir, row))
    return EncodedPrompt(ids, vision["pixel_values"], vision["image_grid_thw"])


class FrozenVision:
    """The vision tower's output for a frame (image embeddings and deepstack features), computed under
    ``no_grad`` and handed to the model as its ``mm_encoder_outputs``: the tensors its forward would
    compute from the pixels, so valid only while the tower (and any LoRA on it) is frozen. With ``cache``
    each frame is encoded once for the whole run (a few hundred KB a frame on the tiny model, ~10 MB on
    the 8B: leave it off there)."""

    def __init__(self, model: Any, cache: bool = False) -> None:
        self.model = model  # the Qwen3-VL module (policy_module), LoRA injected or not
        self.cache: dict[str, tuple[torch.Tensor, list[torch.Tensor]]] | None = {} if cache else None

    def features(self, key: str, prompt: EncodedPrompt) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if self.cache is not None and key in self.cache:
            return self.cache[key]
        device = next(self.model.parameters()).device
        with torch.no_grad(), evaluating(self.model):
            out = self.model.model.get_image_features(
                prompt.pixel_values.to(device), prompt.image_grid_thw.to(device), return_dict=True
            )
        (embeds,) = out.pooler_output  # one image
        found = (embeds, [layer[0] for layer in out.deepstack_features])
        if self.cache is not None:
            self.cache[key] = found
        return found

    @staticmethod
    def encoder_outputs(features: Sequence[tuple[torch.Tensor, list[torch.Tensor]]]) -> dict[str, Any]:
        """``mm_encoder_outputs`` for a batch with one frame a row, in row order."""
        from transformers.models.qwen3_vl.modeling_qwen3_vl import BaseModelOutputWithDeepstackFeatures

        layers = len(features[0][1])
        # As get_image_features returns them: a tuple of per-image tensors, per deepstack layer too.
        pooled: Any = tuple(embeds for embeds, _ in features)
        deepstack: Any = [tuple(deep[layer] for _, deep in features) for layer in range(layers)]
        return {"image": BaseModelOutputWithDeepstackFeatures(pooler_output=pooled, deepstack_features=deepstack)}


def forced_prefix(backend: QwenVLBackend) -> str:
    return backend.grammar.forced_text(backend.grammar.start)


class DecisionCollator:
    """Rows → a right-padded teacher-forcing batch: the prompt as ``QwenVLBackend.encode`` builds it,
    the loss on the answer (the label's canonical text after the forced prefix, then ``<|im_end|>``)."""

    def __init__(
        self, backend: QwenVLBackend, dataset_dir: str | Path, max_seq_length: int, vision: FrozenVision | None = None
    ) -> None:
        self.backend = backend
        self.vision = vision  # given: image features instead of pixels (a frozen vision tower)
        self.dataset_dir = Path(dataset_dir)
        self.max_seq_length = max_seq_length
        self.prefix = forced_prefix(backend)
        self.end_id = int(backend.tokenizer.convert_tokens_to_ids(END_OF_TURN))

    def answer_ids(self, row: Mapping[str, Any]) -> list[int]:
        text = label_text(row)
        if not text.startswith(self.prefix):
            raise ValueError(f"label {text!r} does not start with the forced prefix {self.prefix!r}")
        return [*self.backend.tokenizer.encode(text[len(self.prefix) :], add_special_tokens=False), self.end_id]

    def __call__(self, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        sequences: list[tuple[list[int], list[int]]] = []
        pixels, grids, features = [], [], []
        for row in rows:
            prompt = encode_prompt(self.backend, self.dataset_dir, row)
            if self.vision is not None:
                features.append(self.vision.features(str(row["frame"]), prompt))
            answer = self.answer_ids(row)
            ids = prompt.ids + answer
            if len(ids) > self.max_seq_length:
                raise ValueError(
                    f"frame {row['frame']}: {len(ids)} tokens (prompt {len(prompt.ids)}, answer {len(answer)}) "
                    f"exceed max_seq_length {self.max_seq_length}; raise it (an example is never cut)"
                )
            sequences.append((ids, [IGNORE_INDEX] * len(prompt.ids) + answer))
            pixels.append(prompt.pixel_values)
            grids.append(prompt.image_grid_thw)
        batch: dict[str, Any] = {**self.pad(sequences), "image_grid_thw": torch.cat(grids)}
        if self.vision is not None:
            batch["mm_encoder_outputs"] = self.vision.encoder_outputs(features)
        else:
            batch["pixel_values"] = torch.cat(pixels)
        return batch

    def pad(self, sequences: Sequence[tuple[list[int], list[int]]]) -> dict[str, torch.Tensor]:
        """Right-pad (ids, labels) pairs; ``mm_token_type_ids`` marks the image tokens."""
        width = max(len(ids) for ids, _ in sequences)
        pad_id = int(self.backend.tokenizer.pad_token_id)
        input_ids = torch.full((len(sequences), width), pad_id, dtype=torch.long)
        labels = torch.full((len(sequences), width), IGNORE_INDEX, dtype=torch.long)
        attention = torch.zeros((len(sequences), width), dtype=torch.long)
        for i, (ids, supervised) in enumerate(sequences):
            input_ids[i, : len(ids)] = torch.tensor(ids)
            labels[i, : len(ids)] = torch.tensor(supervised)
            attention[i, : len(ids)] = 1
        mm_types = (input_ids == self.backend.image_token_id).long()
        return {"input_ids": input_ids, "attention_mask": attention, "mm_token_type_ids": mm_types, "labels": labels}


# --- rewards (paper eq. 4–7) ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Reward:
    """R = R_bbox + R_act + R_fmt for one sampled completion."""

    bbox: float  # IoU(predicted box, labelled box); 0 when the text does not parse
    action: float  # 1 if the predicted action equals the label
    format: float  # 1 if the text parses under the schema (parse_decision)

    @property
    def total(self) -> float:
        return self.bbox + self.action + self.format


def decision_reward(text: str, row: Mapping[str, Any]) -> Reward:
    """The paper's reward of the decision text ``text`` (forced prefix included) for the row's label.

    Parsing is ``evaluation.metrics.as_decision`` (strict ``parse_decision``), the box term
    ``evaluation.metrics.iou``, the action term the same exact match the PR counts."""
    decision = as_decision(text)
    if decision is None:
        return Reward(0.0, 0.0, 0.0)
    label_box = Box(*(float(v) for v in row["bbox"]))
    return Reward(iou(decision.box, label_box), float(decision.action is Action(row["action"])), 1.0)


# --- evaluation, metrics log, packing ------------------------------------------------------------------


def evaluate_split(
    backend: QwenVLBackend, model: torch.nn.Module, dataset_dir: str | Path, split: str, limit: int = 0
) -> dict[str, Any]:
    """``evaluate_backend`` (the served decoding) on ``split`` with the LoRA being trained, in eval mode."""
    with evaluating(model):
        return evaluate_backend(backend, Path(dataset_dir), split, limit or None)


def headline(scores: Mapping[str, Any]) -> dict[str, float]:
    """mIoU and PR of the total row (the manifest's ``evaluation``), rounded to 4 decimals."""
    total = scores["total"]
    return {"miou": round(float(total["miou"] or 0.0), 4), "pr": round(float(total["pr"] or 0.0), 4)}


class MetricsLog:
    """Appends one JSON object a line to ``path`` (each with the wall-clock seconds since the start)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.started = time.perf_counter()
        path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, kind: str, step: int, values: Mapping[str, Any]) -> None:
        entry = {"kind": kind, "step": step, "elapsed_s": round(time.perf_counter() - self.started, 3), **values}
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(_finite(entry)) + "\n")


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


@dataclass(frozen=True, slots=True)
class PackTarget:
    """Where a finished stage packs its adapter (``bilivla model pack``'s registry, name and version)."""

    registry: Path
    name: str = "bilivla"
    version: str = ""

    def resolved_version(self, stage: str) -> str:
        return self.version or f"{stage}-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}"


def pack_adapter(
    adapter_dir: Path, model_dir: Path, target: PackTarget, stage: str, validation: Mapping[str, Any], notes: str
) -> Manifest:
    """Pack the adapter on its base into the registry with the validation split's mIoU and PR."""
    manifest = pack(
        adapter_dir,
        target.registry,
        target.name,
        target.resolved_version(stage),
        base=model_dir.resolve(),
        notes=notes,
        evaluation=headline(validation),
    )
    log.info("packed %s into %s (digest %s)", manifest.ref, target.registry, manifest.digest[:12])
    return manifest


def write_json(path: Path, value: Any) -> None:
    path.write_text(json.dumps(_finite(value), indent=2, default=str) + "\n", encoding="utf-8")


class StageResult:
    """What a finished stage reports (mixed into each stage's result dataclass, which holds the fields)."""

    out_dir: Path
    adapter_dir: Path
    steps: int
    train_frames: int
    seconds: float
    optimizer: str
    validation: dict[str, Any]
    version: str
    digest: str

    def summary(self) -> dict[str, Any]:
        out = {k: v for k, v in asdict(cast(Any, self)).items() if k != "validation"}
        return {**out, "out_dir": str(self.out_dir), "adapter_dir": str(self.adapter_dir), **headline(self.validation)}


def finish_stage(
    stage: str,
    backend: QwenVLBackend,
    model: torch.nn.Module,
    result: StageResult,
    *,
    model_dir: Path,
    dataset_dir: Path,
    recipe: TrainRecipe,
    metrics: MetricsLog,
    started: float,
    pack_to: PackTarget | None,
    notes: str,
    initial_adapter: Path | None = None,
) -> None:
    """The end both stages share, after the adapter is saved: validation split scored as served, the
    final metrics line, ``training.json`` provenance beside the adapter, the registry pack (when asked)
    and ``<stage>_result.json``."""
    result.validation = evaluate_split(backend, model, dataset_dir, VALIDATION_SPLIT)
    result.seconds = round(time.perf_counter() - started, 3)
    figures = headline(result.validation)
    metrics.write("final", result.steps, {**figures, "seconds": result.seconds})
    log.info("validation (%d frames): mIoU %.4f, PR %.4f", result.validation["frames"], figures["miou"], figures["pr"])
    provenance = {
        "stage": stage,
        "base": str(model_dir.resolve()),
        **({"initial_adapter": str(initial_adapter.resolve())} if initial_adapter is not None else {}),
        "dataset": str(dataset_dir.resolve()),
        "prompt_version": PROMPT_VERSION,
        "recipe": recipe.as_dict(),
        "optimizer": result.optimizer,
        "steps": result.steps,
        "train_frames": result.train_frames,
        "validation": figures,
        "seconds": result.seconds,
    }
    write_json(result.adapter_dir / "training.json", provenance)
    if pack_to is not None:
        manifest = pack_adapter(result.adapter_dir, model_dir, pack_to, stage, result.validation, notes)
        result.version, result.digest = manifest.ref, manifest.digest
    write_json(result.out_dir / f"{stage}_result.json", {**result.summary(), "validation_scores": result.validation})


__all__ = [
    "END_OF_TURN",
    "IGNORE_INDEX",
    "LANGUAGE_TARGETS",
    "VISION_TARGETS",
    "DecisionCollator",
    "EncodedPrompt",
    "FrozenVision",
    "GRPOSettings",
    "LoraSettings",
    "MetricsLog",
    "PackTarget",
    "Reward",
    "RuntimeSettings",
    "SFTSettings",
    "StageResult",
    "TrainRecipe",
    "decision_reward",
    "encode_prompt",
    "evaluate_split",
    "finish_stage",
    "headline",
    "load_policy",
    "load_recipe",
    "load_rows",
    "pack_adapter",
]
