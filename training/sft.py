"""Stage I, grounding-enhanced navigation SFT (paper Sec. IV-D): LoRA on Qwen3-VL with TRL's SFTTrainer.

``train_sft(model_dir, dataset_dir, out_dir, recipe, pack_to=…)`` loads the base checkpoint as the
server does (``QwenVLBackend``), adds LoRA to the language model's projections (the LLM's own weights
and the tokenizer stay frozen) and, with ``sft.train_vision`` (the paper's trainable ViT and MLP
projector), LoRA on the vision tower's blocks and mergers too; a LoRA keeps the result one adapter
that the server loads, hot-swaps and the registry checks against its base. Examples are
``training.common.DecisionCollator`` (the server's ``encode`` and the schema's canonical text), so the
model learns the prompt, preprocessing and output it will be served with.

TRL's ``SFTTrainer`` runs the loop (pre-encoded batches: ``skip_prepare_dataset``, our collator, the
tokenizer as processing class; TRL's own VLM path would build ``AutoProcessor``, which needs
torchvision): the paper's linear schedule, 8-bit AdamW where bitsandbytes and CUDA are there
(``adamw_torch`` otherwise, logged), effective batch ``per_device_batch_size ×
gradient_accumulation_steps`` (8), checkpoints in ``out/checkpoints``, a tqdm progress bar, and every
``eval_steps`` the validation loss plus the offline metrics (mIoU, PR by ``evaluate_backend``, grammar
decoding as served) of the validation split. ``out/metrics.jsonl`` logs all of it, one object a line.

At the end the adapter is saved to ``out/adapter`` (safetensors, with ``training.json``: the recipe,
data and figures), scored on the whole validation split, and packed (``model_server.registry.pack``,
what ``bilivla model pack`` runs) as a registry version on the base, with the validation mIoU and PR
in its manifest. Errors: see ``training.common``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from training.common import (
    VALIDATION_SPLIT,
    DecisionCollator,
    FrozenVision,
    MetricsLog,
    PackTarget,
    StageResult,
    TrainRecipe,
    count_parameters,
    evaluate_split,
    finish_stage,
    headline,
    is_vision_parameter,
    load_policy,
    load_rows,
    lora_config,
    policy_module,
    resolve_optimizer,
)

log = logging.getLogger("bilivla.train.sft")

STAGE = "sft"


@dataclass
class SFTResult(StageResult):
    out_dir: Path
    adapter_dir: Path
    steps: int
    train_frames: int
    seconds: float
    optimizer: str
    trainable_parameters: int
    losses: list[float] = field(default_factory=list)  # training loss at each logging step
    evaluations: list[dict[str, Any]] = field(default_factory=list)  # step, eval_loss, miou, pr
    validation: dict[str, Any] = field(default_factory=dict)  # evaluate_backend on the whole split
    version: str = ""  # registry ref "name/version", when packed
    digest: str = ""


def _callbacks(
    backend: Any,
    model: Any,
    dataset_dir: Path,
    limit: int,
    metrics_log: MetricsLog,
    result: SFTResult,
    max_seconds: float = 0.0,
) -> Any:
    from transformers import TrainerCallback

    class OfflineMetrics(TrainerCallback):
        """After each evaluation: mIoU and PR of the validation split, decoded as served."""

        def on_evaluate(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:
            scores = evaluate_split(backend, model, dataset_dir, VALIDATION_SPLIT, limit)
            eval_loss = (kwargs.get("metrics") or {}).get("eval_loss")
            entry = {"step": state.global_step, "eval_loss": eval_loss, **headline(scores)}
            entry["format_failures"] = scores["total"]["format_failures"]
            result.evaluations.append(entry)
            log.info("step %d: validation mIoU %.4f, PR %.4f", state.global_step, entry["miou"], entry["pr"])
            metrics_log.write("offline_eval", state.global_step, entry)

    class LogLines(TrainerCallback):
        def on_log(self, args: Any, state: Any, control: Any, logs: dict[str, Any] | None = None, **_: Any) -> None:
            logs = logs or {}
            if "loss" in logs:
                result.losses.append(float(logs["loss"]))
            metrics_log.write("eval" if "eval_loss" in logs else "train", state.global_step, logs)

    class Budget(TrainerCallback):
        """Stops at the end of the step that passes ``max_seconds`` (``SFTSettings.max_seconds``)."""

        def __init__(self, max_seconds: float) -> None:
            self.max_seconds, self.began = max_seconds, time.perf_counter()

        def on_step_end(self, args: Any, state: Any, control: Any, **_: Any) -> None:
            if self.max_seconds and time.perf_counter() - self.began >= self.max_seconds:
                log.info("SFT: the %.0f s budget is spent after %d steps", self.max_seconds, state.global_step)
                control.should_training_stop = True

    return [OfflineMetrics(), LogLines(), Budget(max_seconds)]


def train_sft(
    model_dir: str | Path,
    dataset_dir: str | Path,
    out_dir: str | Path,
    recipe: TrainRecipe,
    pack_to: PackTarget | None = None,
) -> SFTResult:
    """Run Stage I (module docstring); returns what it did, packed into ``pack_to`` when given."""
    from datasets import Dataset
    from peft import get_peft_model
    from trl import SFTConfig, SFTTrainer

    settings = recipe.sft
    model_dir, dataset_dir, out = Path(model_dir), Path(dataset_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    torch.manual_seed(settings.seed)
    train_rows = load_rows(dataset_dir, "train", settings.train_frames)
    eval_rows = load_rows(dataset_dir, VALIDATION_SPLIT, settings.eval_frames)
    backend = load_policy(model_dir, recipe.runtime)
    model: Any = get_peft_model(policy_module(backend), lora_config(recipe.lora, vision=settings.train_vision))
    vision = None if settings.train_vision else FrozenVision(policy_module(backend), settings.cache_image_features)
    trainable, total = count_parameters(model)
    vision_trainable = any(p.requires_grad and is_vision_parameter(n) for n, p in model.named_parameters())
    log.info("LoRA: %d of %d parameters trainable (vision tower: %s)", trainable, total, vision_trainable)
    device = backend.device
    optimizer = resolve_optimizer(settings.optimizer, device)
    result = SFTResult(out, out / "adapter", 0, len(train_rows), 0.0, optimizer, trainable)
    metrics = MetricsLog(out / "metrics.jsonl")
    metrics.write("start", 0, {"stage": STAGE, "recipe": recipe.as_dict(), "train_frames": len(train_rows)})
    args = SFTConfig(
        output_dir=str(out / "checkpoints"),
        max_steps=settings.max_steps,
        per_device_train_batch_size=settings.per_device_batch_size,
        per_device_eval_batch_size=settings.per_device_batch_size,
        gradient_accumulation_steps=settings.gradient_accumulation_steps,
        learning_rate=settings.learning_rate,
        weight_decay=settings.weight_decay,
        warmup_steps=settings.warmup_steps,
        lr_scheduler_type=settings.lr_scheduler,
        optim=optimizer,
        max_grad_norm=settings.max_grad_norm,
        eval_strategy="steps",
        eval_steps=settings.eval_steps,
        save_strategy="steps",
        save_steps=settings.save_steps,
        save_total_limit=3,
        logging_steps=settings.logging_steps,
        seed=settings.seed,
        bf16=backend.dtype == torch.bfloat16,
        use_cpu=device.type == "cpu",
        gradient_checkpointing=settings.gradient_checkpointing,  # TRL turns it on unless told
        dataloader_num_workers=settings.dataloader_workers,
        report_to=[],
        disable_tqdm=False,
        remove_unused_columns=False,  # the collator reads frame, stage, instruction and the label
        dataset_kwargs={"skip_prepare_dataset": True},  # examples are encoded by the collator
        max_length=None,  # the collator refuses an example over max_seq_length instead of cutting it
    )
    trainer = SFTTrainer(
        model=model,
        args=args,
        train_dataset=Dataset.from_list(train_rows),
        eval_dataset=Dataset.from_list(eval_rows),
        data_collator=DecisionCollator(backend, dataset_dir, settings.max_seq_length, vision),
        processing_class=backend.tokenizer,
        callbacks=_callbacks(backend, model, dataset_dir, settings.eval_frames, metrics, result, settings.max_seconds),
    )
    trainer.train()
    result.steps = int(trainer.state.global_step)
    model.save_pretrained(str(result.adapter_dir))
    notes = (
        f"Stage I SFT (LoRA r={recipe.lora.rank}, vision {'LoRA' if settings.train_vision else 'frozen'}), "
        f"{result.steps} steps on {len(train_rows)} frames of {dataset_dir.name}"
    )
    finish_stage(
        STAGE,
        backend,
        model,
        result,
        model_dir=model_dir,
        dataset_dir=dataset_dir,
        recipe=recipe,
        metrics=metrics,
        started=started,
        pack_to=pack_to,
        notes=notes,
    )
    return result


__all__ = ["SFTResult", "train_sft"]
