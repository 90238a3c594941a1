"""Overfit the tiny random Qwen3-VL on phantom frames, so that plain decoding has something to say.

A random tiny model almost never writes a valid decision unconstrained, so comparing grammar decoding
with plain ``generate`` on it would compare nothing. ``overfit_tiny`` fine-tunes the tiny checkpoint's
language model (a few MB; the vision tower frozen) with AdamW and teacher forcing on (frame, label)
pairs from the simulated phantom. The input is exactly ``QwenVLBackend.encode`` (chat template, image
tokens, the forced prefix ``{"target":"``); the loss falls only on the answer: the rest of
``format_decision``'s canonical text, tokenised as one piece as a dataset would be, then
``<|im_end|>``. The result loads with ``QwenVLBackend`` like any checkpoint (safetensors, with the
source's tokenizer, image processor and chat template).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_server.backends.base import BackendRequest
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.decision_schema import format_decision
from services.domain import Stage
from sim.phantom import Phantom

END_OF_TURN = "<|im_end|>"
REPORT_FILE = "sft_report.json"
IGNORE = -100  # label of a position the loss skips (prompt, image, padding)
WARMUP_STEPS = 10


@dataclass(frozen=True, slots=True)
class LabelledFrame:
    """One supervised example: a phantom frame, its stage and the canonical decision text (the label)."""

    image: np.ndarray  # 480×640×3 uint8 BGR
    stage: Stage
    decision: str

    def request(self) -> BackendRequest:
        return BackendRequest(self.image, self.stage, self.stage.instruction)


@dataclass(frozen=True, slots=True)
class TrainingReport:
    """What one ``overfit_tiny`` run did (written beside the checkpoint it saved)."""

    steps: int
    samples: int
    seconds: float  # wall clock
    cpu_seconds: float  # this process's CPU time (all threads): less sensitive to a busy machine
    first_loss: float
    last_loss: float


def phantom_frames(count: int, seed: int = 0) -> list[LabelledFrame]:
    """``count`` frames from the phantom's stage start poses, stages in turn, one phantom per three frames,
    each labelled with the paper's rule on the true box (``GroundTruth.label``)."""
    frames: list[LabelledFrame] = []
    for phantom_seed in range(seed, seed + -(-count // len(Stage))):
        phantom = Phantom(phantom_seed)
        for stage in list(Stage)[: count - len(frames)]:
            rng = np.random.default_rng([seed, len(frames)])
            view = phantom.observe(phantom.start_joints(stage, rng))
            label = view.truth.label(stage)
            frames.append(LabelledFrame(view.image, stage, format_decision(label.target, label.box, label.action)))
    return frames


def _batch(backend: QwenVLBackend, frames: Sequence[LabelledFrame]) -> dict[str, torch.Tensor]:
    """Right-padded inputs and labels: prompt as the backend builds it, answer tokens supervised."""
    tokenizer = backend.tokenizer
    prefix = backend.grammar.forced_text(backend.grammar.start)
    end_id = int(tokenizer.convert_tokens_to_ids(END_OF_TURN))
    rows: list[tuple[list[int], list[int]]] = []
    pixels, grids = [], []
    for frame in frames:
        if not frame.decision.startswith(prefix):
            raise ValueError(f"label {frame.decision!r} does not start with the forced prefix {prefix!r}")
        prompt, vision = backend.encode(frame.request())
        answer = [*tokenizer.encode(frame.decision[len(prefix) :], add_special_tokens=False), end_id]
        rows.append((prompt + answer, [IGNORE] * len(prompt) + answer))
        pixels.append(vision["pixel_values"])
        grids.append(vision["image_grid_thw"])
    width = max(len(ids) for ids, _ in rows)
    input_ids = torch.full((len(rows), width), int(tokenizer.pad_token_id), dtype=torch.long)
    labels = torch.full((len(rows), width), IGNORE, dtype=torch.long)
    attention = torch.zeros((len(rows), width), dtype=torch.long)
    for i, (ids, supervised) in enumerate(rows):
        input_ids[i, : len(ids)] = torch.tensor(ids)
        labels[i, : len(ids)] = torch.tensor(supervised)
        attention[i, : len(ids)] = 1
    return {
        "input_ids": input_ids,
        "attention_mask": attention,
        "mm_token_type_ids": (input_ids == backend.image_token_id).long(),
        "pixel_values": torch.cat(pixels),
        "image_grid_thw": torch.cat(grids),
        "labels": labels,
    }


def overfit_tiny(
    model_dir: str | Path,
    out_dir: str | Path,
    samples: Sequence[LabelledFrame],
    steps: int = 60,
    seed: int = 0,
    learning_rate: float = 2e-2,
) -> Path:
    """Fine-tune the checkpoint in ``model_dir`` on ``samples`` (full batch, ``steps`` AdamW steps) and save
    it to ``out_dir``, which is returned; ``out_dir/sft_report.json`` records steps, losses and time.

    The language model (embeddings, decoder layers, head) is trained in full; the vision tower (patch
    embedding, blocks, mergers) stays frozen: its random features already differ from frame to frame, and
    a frozen tower is run once for the whole training instead of forward and backward on every step.
    """
    from transformers import AutoModelForImageTextToText

    source, out = Path(model_dir), Path(out_dir)
    encoder = QwenVLBackend(str(source), device="cpu")  # its tokenizer, image processor and prompt
    encoder.load()
    batch = _batch(encoder, samples)
    torch.manual_seed(seed)
    model: Any = AutoModelForImageTextToText.from_pretrained(str(source), local_files_only=True, dtype=torch.float32)
    model.train()
    model.model.visual.requires_grad_(False)
    trained = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trained, lr=learning_rate, weight_decay=0.0)
    # A short warm-up, then cosine decay: at this learning rate a constant one was unstable (measured).
    warmup = max(1, min(WARMUP_STEPS, steps // 4))
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: min(1.0, (step + 1) / warmup) * 0.5 * (1.0 + math.cos(math.pi * step / steps))
    )
    # The frozen tower's output cannot change between steps: computed once and passed as the model's
    # precomputed ``mm_encoder_outputs`` (same tensors the forward would compute), not 1,200 patches a frame
    # every step again (~45 % of a step).
    started, cpu_started = time.perf_counter(), time.process_time()
    pixel_values = batch.pop("pixel_values")
    with torch.no_grad():
        image_features = model.model.get_image_features(pixel_values, batch["image_grid_thw"], return_dict=True)
    losses: list[float] = []
    for _ in range(steps):
        optimizer.zero_grad(set_to_none=True)
        loss = model(**batch, mm_encoder_outputs={"image": image_features}, use_cache=False).loss
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, 1.0)
        optimizer.step()
        schedule.step()
        losses.append(float(loss.detach()))
    seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - cpu_started
    out.mkdir(parents=True, exist_ok=True)
    for path in source.iterdir():  # tokenizer, image processor, chat template; weights and config come next
        if path.is_file() and path.suffix != ".safetensors" and path.name != REPORT_FILE:
            shutil.copy2(path, out / path.name)
    model.eval().save_pretrained(str(out), safe_serialization=True)
    report = TrainingReport(
        steps, len(samples), round(seconds, 3), round(cpu_seconds, 3), round(losses[0], 4), round(losses[-1], 4)
    )
    (out / REPORT_FILE).write_text(json.dumps(asdict(report), indent=2))
    return out


def training_report(checkpoint_dir: str | Path) -> TrainingReport:
    """What ``overfit_tiny`` recorded for the checkpoint it wrote to ``checkpoint_dir``."""
    return TrainingReport(**json.loads((Path(checkpoint_dir) / REPORT_FILE).read_text()))
