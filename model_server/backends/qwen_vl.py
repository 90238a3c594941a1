"""``qwen-vl``: BiliVLA (Qwen3-VL + LoRA) through transformers and peft, with grammar-constrained decoding.

Loading is offline and safetensors-only (``trust_remote_code`` off), from a checkpoint in the published
layout (one ``model.safetensors`` or shards with ``model.safetensors.index.json``; the chat template in
the tokenizer config, ``chat_template.jinja`` or ``chat_template.json``), in the backend's dtype straight
onto its device (``device_map``: no full copy staged in host memory), with the attention implementation
``attention_implementation(device)`` picks. Preprocessing is the checkpoint's own image processor on the
frame as sent (640×480 BGR → RGB): on Qwen3-VL (patch 16, merge 2) that is 300 image tokens. The prompt is
``model_server.prompt.build_prompt(stage)`` as a user turn with the image.

Decoding walks the decision grammar at the token level (``model_server/grammar.py``, llguidance): where
the grammar allows one continuation only (the JSON scaffold, ``.000`` after a leading 1, a digit a bound
leaves no choice about) its tokens are appended to the next forward pass instead of costing one pass
each; where it branches (target, digits, action) only tokens the grammar allows can be chosen, greedily
or sampled (``BackendRequest.sampling``). The forced prefix ``{"target":"`` is part of the prefill. A
batch is left-padded; rows advance by chunks of different lengths, so positions (M-RoPE) are given
explicitly from each row's real-token count, and padding inside a chunk is masked out. A request with
``on_text`` is sent the text of each step's tokens as soon as the grammar has taken them (HTTP streaming).

Raises ``BackendError`` when the checkpoint cannot be loaded (missing directory, no safetensors, no chat
template, a tokenizer llguidance cannot read).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from PIL import Image

from model_server.backends.base import (
    CUT_AT_MAX_TOKENS,
    Backend,
    BackendError,
    BackendRequest,
    BackendResult,
    InferenceStats,
    ModelInfo,
    Sampling,
)
from model_server.decision_schema import DecisionGrammar, FormatFailure, parse_decision
from model_server.grammar import GrammarBatch, GrammarError, TokenGrammar, token_grammar
from model_server.prompt import PROMPT_VERSION, build_prompt
from services.domain import Stage

IMAGE_PAD = "<|image_pad|>"


@dataclass(slots=True)
class DecodeStats:
    """What the last ``infer_batch`` cost: forward passes for the batch and tokens per request."""

    forward_passes: int = 0
    prompt_tokens: list[int] = field(default_factory=list)
    generated_tokens: list[int] = field(default_factory=list)
    image_tokens: list[int] = field(default_factory=list)
    preprocess_s: float = 0.0
    prefill_s: float = 0.0
    decode_s: float = 0.0
    grammar_cpu_s: float = 0.0  # CPU time of the grammar work (masks, forced runs), all threads


def _weight_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.safetensors"))


def attention_implementation(device: torch.device) -> str:
    """FlashAttention 2 on a CUDA device where the ``flash_attn`` package is installed, else PyTorch's
    scaled-dot-product attention (which picks its own fused kernel on the GPU)."""
    if device.type == "cuda" and importlib.util.find_spec("flash_attn") is not None:
        return "flash_attention_2"
    return "sdpa"


def chat_template(model_dir: Path, tokenizer_template: str | None) -> str:
    """The checkpoint's chat template: the tokenizer's own, else ``chat_template.jinja``, else the
    ``chat_template`` of ``chat_template.json`` (the published Qwen3-VL layout). Raises ``BackendError``."""
    if tokenizer_template:
        return tokenizer_template
    jinja, as_json = model_dir / "chat_template.jinja", model_dir / "chat_template.json"
    if jinja.is_file():
        return jinja.read_text()
    if as_json.is_file():
        try:
            template = json.loads(as_json.read_text()).get("chat_template")
        except (ValueError, AttributeError) as exc:
            raise BackendError(f"{str(as_json)!r} is not a JSON object with a chat_template: {exc}") from exc
        if isinstance(template, str) and template:
            return template
        raise BackendError(f"{str(as_json)!r} has no 'chat_template' string")
    raise BackendError(
        f"no chat template in {str(model_dir)!r} (tokenizer_config.json, chat_template.jinja or chat_template.json)"
    )


def _check_checkpoint(directory: Path, what: str) -> None:
    if not directory.is_dir():
        raise BackendError(f"{what} directory {str(directory)!r} does not exist: check the path")
    if not _weight_files(directory):
        others = sorted(p.name for p in directory.iterdir() if p.suffix in {".bin", ".pt", ".pth", ".ckpt"})
        found = f" (found {', '.join(others)}: convert them to safetensors)" if others else ""
        raise BackendError(f"{what} directory {str(directory)!r} has no .safetensors weights{found}")


class QwenVLBackend(Backend):
    """A local Qwen-VL checkpoint, optionally with LoRA adapters (one active at a time)."""

    name = "qwen-vl"
    generates_tokens = True

    def __init__(
        self,
        model_dir: str,
        adapter_dir: str | None = None,
        device: str | None = None,
        dtype: str | None = None,
        max_new_tokens: int = 64,
    ) -> None:
        self.model_dir = Path(model_dir)
        self.adapter_dirs: dict[str, Path] = {}
        # peft's own adapter names are fixed-width slots: its key checks match adapter names as
        # substrings ("b" would match every "base_model…" key), so a user's name never reaches peft.
        self._slots: dict[str, str] = {}
        self._slot_count = 0
        self._initial_adapter = Path(adapter_dir) if adapter_dir else None
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        default_dtype = "bfloat16" if self.device.type == "cuda" else "float32"
        self.dtype: torch.dtype = getattr(torch, dtype or default_dtype)
        self.max_new_tokens = max_new_tokens
        self.active_adapter: str | None = None
        self.last_stats = DecodeStats()
        self.load_s = 0.0
        self._model: Any = None
        self._info: ModelInfo | None = None

    # --- loading ------------------------------------------------------------------------------

    def load(self) -> None:
        if self._model is not None:
            return
        from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoTokenizer

        started = time.perf_counter()
        _check_checkpoint(self.model_dir, "model")
        options: dict[str, Any] = {"trust_remote_code": False, "local_files_only": True}
        try:
            # device_map: each shard goes to the device as it is read, in the backend's dtype.
            model: Any = AutoModelForImageTextToText.from_pretrained(
                str(self.model_dir),
                use_safetensors=True,
                dtype=self.dtype,
                device_map={"": str(self.device)},
                attn_implementation=attention_implementation(self.device),
                **options,
            )
            self.tokenizer: Any = AutoTokenizer.from_pretrained(str(self.model_dir), **options)
            # AutoProcessor would build Qwen3VLProcessor, whose video-processor check needs torchvision;
            # serving needs only the image processor and the tokenizer, loaded from the same files.
            self.image_processor: Any = AutoImageProcessor.from_pretrained(str(self.model_dir), **options)
        except (OSError, ValueError) as exc:
            raise BackendError(f"cannot load the checkpoint in {str(self.model_dir)!r}: {exc}") from exc
        self._model = model.eval()
        self.image_token_id = int(cast(int, self.tokenizer.convert_tokens_to_ids(IMAGE_PAD)))
        self.chat_template = chat_template(self.model_dir, self.tokenizer.chat_template)
        self.grammar = DecisionGrammar()
        try:
            self.token_grammar: TokenGrammar = token_grammar(self.tokenizer, self._vocab_size(model))
        except GrammarError as exc:
            where = str(self.model_dir)
            raise BackendError(f"cannot constrain decoding with the tokenizer in {where!r}: {exc}") from exc
        self._prompt_cache: dict[tuple[Stage, int], list[int]] = {}
        if self._initial_adapter is not None:
            self.load_adapter(str(self._initial_adapter), "default")
        self.load_s = time.perf_counter() - started

    @staticmethod
    def _vocab_size(model: Any) -> int:
        """The width of the model's logits (Qwen3-VL-8B pads its 151,669 tokens to 151,936)."""
        return int(model.get_output_embeddings().weight.shape[0])

    @property
    def module(self) -> Any:
        """The loaded torch module (peft mutates it in place); training adds its LoRA here."""
        if self._model is None:
            raise BackendError("the model is not loaded: call load() first")
        return self._model

    def unload(self) -> None:
        import gc

        self._model = None
        self._prompt_cache.clear()
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.empty_cache()

    def load_adapter(self, adapter_dir: str, name: str, activate: bool = True) -> None:
        """Add a LoRA adapter under ``name`` (and make it active); raises ``BackendError``."""
        from peft import PeftModel

        path = Path(adapter_dir)
        _check_checkpoint(path, "adapter")
        if name in self.adapter_dirs:
            raise BackendError(f"an adapter named {name!r} is already loaded (from {str(self.adapter_dirs[name])!r})")
        slot, self._slot_count = f"slot{self._slot_count:04d}", self._slot_count + 1
        # "error": an adapter whose weights do not cover its own config is refused, not half-loaded.
        options: dict[str, Any] = {"adapter_name": slot, "is_trainable": False, "strict_adapter_check": "error"}
        try:
            if self._slots:
                self._model.load_adapter(str(path), **options)
            else:
                self._model = PeftModel.from_pretrained(self._model, str(path), **options)
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            if self._slots and slot in getattr(self._model, "peft_config", {}):
                self._model.delete_adapter(slot)  # injected before the check failed: leave no trace
                self._model.set_adapter(self._slots[self.active_adapter or next(iter(self._slots))])
            raise BackendError(f"cannot load the adapter in {adapter_dir!r}: {exc}") from exc
        self._model.eval()
        self._slots[name] = slot
        self.adapter_dirs[name] = path
        if activate or self.active_adapter is None:
            self.set_adapter(name)
        else:  # peft activates what it loads: put the active one back
            self._model.set_adapter(self._slots[self.active_adapter])

    def delete_adapter(self, name: str) -> None:
        """Remove adapter ``name`` and free its weights; the last one gone, the base is plain again."""
        if name not in self._slots:
            raise BackendError(f"unknown adapter {name!r} (loaded: {', '.join(self.adapter_dirs) or 'none'})")
        slot = self._slots.pop(name)
        del self.adapter_dirs[name]
        if not self._slots:
            self._model = self._model.unload()  # the LoRA layers out, the base modules back in place
            self.active_adapter = None
        else:
            if self.active_adapter == name:  # another one first: peft would warn and pick one itself
                self.set_adapter(next(iter(self._slots)))
            self._model.delete_adapter(slot)
        self._info = None

    def infer_with_adapter(self, requests: Sequence[BackendRequest], name: str | None) -> list[BackendResult]:
        """``infer_batch`` with adapter ``name`` active, or the base alone (None). Not thread-safe: the
        caller serialises (``model_server/shared_base.py`` holds the base's lock)."""
        if name is None and self._slots:
            with self._model.disable_adapter():
                return self.infer_batch(requests)
        if name is not None and name != self.active_adapter:
            self.set_adapter(name)
        return self.infer_batch(requests)

    def parameters_held(self) -> int:
        """Parameters in memory: the base's and every loaded adapter's."""
        return sum(p.numel() for p in self.module.parameters())

    def set_adapter(self, name: str) -> None:
        if name not in self.adapter_dirs:
            raise BackendError(f"unknown adapter {name!r} (loaded: {', '.join(self.adapter_dirs) or 'none'})")
        self._model.set_adapter(self._slots[name])
        self.active_adapter = name
        self._info = None

    def hotswap_adapter(self, adapter_dir: str) -> None:
        """Replace the active adapter's weights in place (same target layers and rank); else load it anew."""
        from peft.utils.hotswap import hotswap_adapter

        if self.active_adapter is None:
            self.load_adapter(adapter_dir, "default")
            return
        _check_checkpoint(Path(adapter_dir), "adapter")
        try:
            hotswap_adapter(
                self._model, adapter_dir, adapter_name=self._slots[self.active_adapter], torch_device=str(self.device)
            )
        except (ValueError, RuntimeError):  # shapes or targets differ: a separate adapter
            self.load_adapter(adapter_dir, f"adapter-{len(self.adapter_dirs)}")
            return
        self.adapter_dirs[self.active_adapter] = Path(adapter_dir)
        self._info = None

    @property
    def model(self) -> ModelInfo:
        if self._info is None:
            digest = hashlib.sha256()
            files = _weight_files(self.model_dir)
            if self.active_adapter is not None:
                adapter = self.adapter_dirs[self.active_adapter]
                files += [*_weight_files(adapter), adapter / "adapter_config.json"]
            for path in files:
                digest.update(path.name.encode())
                with path.open("rb") as stream:
                    while block := stream.read(1 << 20):
                        digest.update(block)
            version = PROMPT_VERSION + (f"+{self.active_adapter}" if self.active_adapter else "")
            self._info = ModelInfo(name=self.model_dir.name, version=version, digest=digest.hexdigest())
        return self._info

    # --- inference ----------------------------------------------------------------------------

    def encode(self, request: BackendRequest) -> tuple[list[int], dict[str, torch.Tensor]]:
        """Prompt token ids (image pads expanded, forced prefix appended) and the image tensors."""
        rgb = Image.fromarray(np.ascontiguousarray(request.image[:, :, ::-1]))
        vision = self.image_processor(images=[rgb], return_tensors="pt")
        merge = int(self.image_processor.merge_size)
        image_tokens = int(vision["image_grid_thw"][0].prod()) // (merge * merge)
        key = (request.stage, image_tokens)
        ids = self._prompt_cache.get(key)
        if ids is None:  # the text depends only on the stage and the image's size
            messages = [
                {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": build_prompt(request.stage)}]}
            ]
            text: str = self.tokenizer.apply_chat_template(
                messages, chat_template=self.chat_template, add_generation_prompt=True, tokenize=False
            )
            text = text.replace(IMAGE_PAD, IMAGE_PAD * image_tokens, 1)
            ids = self.tokenizer.encode(text, add_special_tokens=False)
            ids += self.token_grammar.prefix_ids  # the forced {"target":" as the tokenizer encodes it
            self._prompt_cache[key] = ids
        return list(ids), dict(vision)

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        if self._model is None:
            self.load()
        if not requests:
            return []
        with torch.inference_mode():
            return self._decode(requests)

    def _forward(self, **inputs: Any) -> Any:
        return self._model(use_cache=True, return_dict=True, **inputs)

    def _decode(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        stats = DecodeStats()
        started = time.perf_counter()
        encoded = [self.encode(r) for r in requests]
        stats.prompt_tokens = [len(ids) for ids, _ in encoded]
        pad_id = int(self.tokenizer.pad_token_id)
        width = max(len(ids) for ids, _ in encoded)
        input_ids = torch.full((len(requests), width), pad_id, dtype=torch.long)
        attention = torch.zeros((len(requests), width), dtype=torch.long)
        for index, (ids, _) in enumerate(encoded):
            input_ids[index, width - len(ids) :] = torch.tensor(ids)
            attention[index, width - len(ids) :] = 1
        mm_types = (input_ids == self.image_token_id).long()
        stats.image_tokens = mm_types.sum(dim=1).tolist()
        pixel_values = torch.cat([v["pixel_values"] for _, v in encoded]).to(self.device, self.dtype)
        grid = torch.cat([v["image_grid_thw"] for _, v in encoded]).to(self.device)
        input_ids, attention, mm_types = input_ids.to(self.device), attention.to(self.device), mm_types.to(self.device)
        core = self._model.get_base_model() if hasattr(self._model, "get_base_model") else self._model
        positions, deltas = core.model.get_rope_index(
            input_ids, mm_token_type_ids=mm_types, image_grid_thw=grid, attention_mask=attention
        )
        prefill_started = time.perf_counter()
        stats.preprocess_s = prefill_started - started
        out = self._forward(
            input_ids=input_ids,
            attention_mask=attention,
            position_ids=positions,
            pixel_values=pixel_values,
            image_grid_thw=grid,
            mm_token_type_ids=mm_types,
            logits_to_keep=1,  # only the last position's logits: the rest would be vocab × prompt length
        )
        stats.forward_passes = 1
        cache, logits = out.cache, out.logits[:, -1, :]
        decode_started = time.perf_counter()  # the logits are read: the first free token can be chosen
        stats.prefill_s = decode_started - prefill_started
        limits = [min(r.max_tokens or self.max_new_tokens, self.max_new_tokens) for r in requests]
        grammar_started = time.process_time()
        batch = self.token_grammar.batch(limits)
        stats.grammar_cpu_s += time.process_time() - grammar_started
        generators = [_generator(r.sampling) for r in requests]
        real_lengths = [len(ids) for ids, _ in encoded]
        streamed = [""] * len(requests)  # the text each streaming row has been sent so far
        while True:
            chunks = self._grammar_step(batch, logits, requests, generators, stats)
            self._stream(batch, requests, streamed)
            if batch.done:
                break
            length = max(len(c) for c in chunks)
            step_ids = torch.full((len(requests), length), pad_id, dtype=torch.long)
            step_mask = torch.zeros((len(requests), length), dtype=torch.long)
            step_pos = torch.zeros((len(requests), length), dtype=torch.long)
            for i, chunk in enumerate(chunks):
                step_ids[i, : len(chunk)] = torch.tensor(chunk, dtype=torch.long)
                step_mask[i, : len(chunk)] = 1
                step_pos[i] = torch.arange(length) + real_lengths[i] + int(deltas[i])
                real_lengths[i] += len(chunk)
            attention = torch.cat([attention, step_mask.to(self.device)], dim=1)
            out = self._forward(
                input_ids=step_ids.to(self.device),
                attention_mask=attention,
                position_ids=step_pos.to(self.device).unsqueeze(0).expand(3, -1, -1),
                cache=cache,
            )
            stats.forward_passes += 1
            cache = out.cache
            last = torch.tensor([max(len(c), 1) - 1 for c in chunks], device=self.device)
            logits = out.logits[torch.arange(len(requests), device=self.device), last]
        stats.decode_s = time.perf_counter() - decode_started
        stats.generated_tokens = [len(row.tokens) for row in batch.rows]
        self.last_stats = stats
        return [self._result(batch, i, self._row_stats(stats, i)) for i in range(len(requests))]

    def _stream(self, batch: GrammarBatch, requests: Sequence[BackendRequest], streamed: list[str]) -> None:
        """Send each streaming row the text its newest tokens add (decoded as ``raw_output`` will be, so the
        pieces add up to it; a character whose bytes are not all decoded yet waits for the next step)."""
        for index, request in enumerate(requests):
            if request.on_text is None:
                continue
            text = str(self.tokenizer.decode(batch.rows[index].tokens))
            done = batch.rows[index].done
            if not done:
                text = text.removesuffix("\ufffd")
            if text.startswith(streamed[index]) and len(text) > len(streamed[index]):
                request.on_text(text[len(streamed[index]) :])
                streamed[index] = text

    @staticmethod
    def _row_stats(stats: DecodeStats, index: int) -> InferenceStats:
        return InferenceStats(
            preprocess_s=stats.preprocess_s,
            prefill_s=stats.prefill_s,
            decode_s=stats.decode_s,
            forward_passes=stats.forward_passes,
            prompt_tokens=stats.prompt_tokens[index],
            generated_tokens=stats.generated_tokens[index],
        )

    def _grammar_step(
        self,
        batch: GrammarBatch,
        logits: torch.Tensor,
        requests: Sequence[BackendRequest],
        generators: Sequence[torch.Generator | None],
        stats: DecodeStats,
    ) -> list[list[int]]:
        """Every live row's next free token (greedy or sampled among those the grammar allows, from
        ``logits``, one row each) with the forced run after it; rows that are done get []."""
        started = time.process_time()
        allowed = batch.masks()
        stats.grammar_cpu_s += time.process_time() - started
        live = [i for i, ids in enumerate(allowed) if len(ids)]
        chunks: list[list[int]] = [[] for _ in requests]
        if not live:
            return chunks
        width = max(len(allowed[i]) for i in live)
        index = np.zeros((len(live), width), dtype=np.int64)
        for k, i in enumerate(live):
            index[k, : len(allowed[i])] = allowed[i]
            index[k, len(allowed[i]) :] = allowed[i][0]  # padding repeats an allowed token: never chosen twice
        rows = torch.tensor(live, device=logits.device)
        # One small gather and one copy to the host per step: the allowed tokens' logits only.
        values = logits[rows].gather(1, torch.from_numpy(index).to(logits.device)).float().cpu()
        for k, i in enumerate(live):
            count = len(allowed[i])
            choice = _choose(values[k, :count], requests[i].sampling, generators[i])
            started = time.process_time()
            chunks[i] = batch.accept(i, int(allowed[i][choice]))
            stats.grammar_cpu_s += time.process_time() - started
        return chunks

    def _result(self, batch: GrammarBatch, index: int, stats: InferenceStats) -> BackendResult:
        row = batch.rows[index]
        raw = str(self.tokenizer.decode(row.tokens))
        failed = BackendResult(ok=False, raw_output=raw, stats=stats, tokens=tuple(row.tokens))
        if row.cut:
            error = f"{CUT_AT_MAX_TOKENS}={row.max_tokens} before the decision was complete"
            return replace(failed, error=error, cut=True)
        if row.error:
            return replace(failed, error=row.error)
        parsed = parse_decision(raw)
        if isinstance(parsed, FormatFailure):
            return replace(failed, error=parsed.reason)
        return replace(failed, ok=True, target=parsed.target, box=parsed.box, action=parsed.action)


def _generator(sampling: Sampling) -> torch.Generator | None:
    """A CPU generator for a sampled request (seeded when asked: the same seed gives the same answer)."""
    if sampling.greedy:
        return None
    generator = torch.Generator()
    if sampling.seed is not None:
        generator.manual_seed(sampling.seed)
    else:
        generator.seed()
    return generator


def _choose(values: torch.Tensor, sampling: Sampling, generator: torch.Generator | None) -> int:
    """The index of the chosen token among the allowed tokens' logits ``values`` (CPU, float32)."""
    if sampling.greedy or generator is None:
        return int(torch.argmax(values))
    probabilities = torch.softmax(values / sampling.temperature, dim=0)
    if sampling.top_p < 1.0:
        ordered, order = torch.sort(probabilities, descending=True)
        keep = torch.cumsum(ordered, dim=0) - ordered < sampling.top_p  # the smallest set reaching top_p
        probabilities = torch.zeros_like(probabilities).scatter(0, order[keep], ordered[keep])
    return int(torch.multinomial(probabilities, 1, generator=generator))
