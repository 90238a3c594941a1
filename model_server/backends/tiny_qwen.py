"""A tiny random Qwen3-VL checkpoint, built offline, for tests and laptops.

``init_tiny(DIR)`` writes a directory that loads exactly like a real Qwen3-VL checkpoint through
``AutoModelForImageTextToText`` / ``AutoProcessor``: a few-MB model (hidden 32, 2 layers, 4 heads /
2 KV heads, head_dim 8, as in transformers' own tests), a byte-level BPE tokenizer trained here with
Qwen2's pre-tokenizer on the prompts and the decision schema, wrapped as ``Qwen2Tokenizer`` with
Qwen's special tokens, and Qwen3-VL-8B's image settings (patch 16, merge 2, temporal patch 2,
mean/std 0.5), so a 640×480 frame gives the same 300 image tokens as on the real model. The PIL
image processor is used because torchvision is not a dependency. With ``adapter_dir`` a LoRA adapter
on the language model's q/k/v/o projections is saved too (random, non-zero B so it changes outputs).
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import torch
from peft import LoraConfig, get_peft_model
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    Qwen2Tokenizer,
    Qwen2VLImageProcessorPil,
    Qwen3VLConfig,
    Qwen3VLForConditionalGeneration,
)
from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX

from model_server.decision_schema import format_decision
from model_server.prompt import build_prompt
from services.domain import Action, Box, Stage, Target

# Qwen2/Qwen3 special tokens, in Qwen's order (ids follow the trained vocabulary here, not Qwen's).
SPECIAL_TOKENS = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
    "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
    "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>",
)  # fmt: skip

# Qwen3-VL-8B's image processor settings (preprocessor_config.json of the published checkpoint).
IMAGE_SETTINGS: dict[str, object] = {
    "patch_size": 16,
    "merge_size": 2,
    "temporal_patch_size": 2,
    "image_mean": [0.5, 0.5, 0.5],
    "image_std": [0.5, 0.5, 0.5],
    "size": {"shortest_edge": 65536, "longest_edge": 16777216},
}

# The content-list chat format of Qwen-VL, reduced to what a decision request uses (system, user
# turns with image and text parts, assistant turns, generation prompt).
CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

VOCAB_SIZE = 640
LORA_TARGETS = [r"model\.language_model\.layers\.\d+\.self_attn\.(q|k|v|o)_proj"]


def _training_text(seed: int) -> list[str]:
    rng = random.Random(seed)
    lines = [build_prompt(stage) for stage in Stage] * 4
    for _ in range(400):
        x, y = rng.randint(0, 900), rng.randint(0, 900)
        box = Box(x / 1000, y / 1000, rng.randint(1, 1000 - x) / 1000, rng.randint(1, 1000 - y) / 1000)
        lines.append(format_decision(rng.choice(list(Target)), box, rng.choice(list(Action))))
    lines.append("system user assistant\n")
    return lines


def _tokenizer(seed: int) -> Any:
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(PRETOKENIZE_REGEX, behavior="isolated"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=VOCAB_SIZE,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    bpe.train_from_iterator(_training_text(seed), trainer=trainer)
    vocab = {k: v for k, v in bpe.get_vocab().items() if k not in SPECIAL_TOKENS}
    merges = [tuple(m.split(" ", 1)) if isinstance(m, str) else tuple(m) for m in _merges(bpe)]
    # Merges as pairs and no unk token, as Qwen's own tokenizer.json has them.
    options: dict[str, Any] = {"vocab": vocab, "merges": merges, "eos_token": "<|im_end|>"}
    tokenizer: Any = Qwen2Tokenizer(**options, pad_token="<|endoftext|>", unk_token=None)  # type: ignore[arg-type]
    tokenizer.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS)})
    return tokenizer


def _merges(bpe: Tokenizer) -> list[Any]:
    import json

    merges: list[Any] = json.loads(bpe.to_str())["model"]["merges"]
    return merges


def real_tokenizer(tokenizer_dir: str | Path) -> Any:
    """A published tokenizer (``tokenizer.json`` + ``tokenizer_config.json``, e.g. Qwen3's from
    ``scripts/install-tokenizers.sh``), with the chat template above: Qwen3's own template has no image
    parts. Raises ``OSError`` if the folder has no tokenizer."""
    from transformers import AutoTokenizer

    tokenizer: Any = AutoTokenizer.from_pretrained(str(tokenizer_dir), local_files_only=True)
    missing = [t for t in SPECIAL_TOKENS if tokenizer.convert_tokens_to_ids(t) in (None, tokenizer.unk_token_id)]
    if missing:
        raise OSError(f"the tokenizer in {tokenizer_dir} lacks Qwen's special tokens {missing}")
    return tokenizer


# Qwen3-VL-8B's embedding rows (config.json vocab_size) for its 151,669 tokens.
QWEN_VOCAB_ROWS = 151936


def padded_vocabulary(tokenizer: Any) -> int:
    """The logits width for ``tokenizer``: Qwen's published width for a Qwen-sized vocabulary, else its size."""
    return QWEN_VOCAB_ROWS if VOCAB_SIZE + len(SPECIAL_TOKENS) < len(tokenizer) <= QWEN_VOCAB_ROWS else len(tokenizer)


def _config(tokenizer: Any, scale: int = 1) -> Qwen3VLConfig:
    """The tiny config; ``scale`` widens it (hidden 32·scale, head_dim 8·scale) and adds a language
    layer per step (2 + scale − 1): scale 2 is the learning benchmark's "somewhat larger" model."""
    if scale < 1:
        raise ValueError(f"scale must be at least 1, not {scale}")
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    text = {
        "vocab_size": padded_vocabulary(tokenizer),
        "hidden_size": 32 * scale,
        "intermediate_size": 64 * scale,
        "num_hidden_layers": 1 + scale,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": 8 * scale,
        "max_position_embeddings": 4096,
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": 5_000_000.0,
            "mrope_section": [2 * scale, scale, scale],  # sums to head_dim / 2
            "mrope_interleaved": True,
        },
        "tie_word_embeddings": False,
        "pad_token_id": ids["<|endoftext|>"],
        "eos_token_id": ids["<|im_end|>"],
    }
    vision = {
        "depth": 2,
        "hidden_size": 32 * scale,
        "intermediate_size": 64 * scale,
        "num_heads": 4,
        "patch_size": 16,
        "spatial_merge_size": 2,
        "temporal_patch_size": 2,
        "out_hidden_size": 32 * scale,  # = the text hidden size
        "num_position_embeddings": 2304,
        "deepstack_visual_indexes": [1],
    }
    return Qwen3VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )


def init_tiny(
    out_dir: str | Path,
    adapter_dir: str | Path | None = None,
    seed: int = 0,
    tokenizer_dir: str | Path | None = None,
    scale: int = 1,
) -> None:
    """Write a tiny random Qwen3-VL checkpoint to ``out_dir`` (and a LoRA adapter to ``adapter_dir``).
    With ``tokenizer_dir`` it uses that tokenizer (``real_tokenizer``) and its vocabulary instead of the
    640-token one trained here: the same model at Qwen3's real vocabulary (embeddings 151,936 × 32);
    ``scale`` > 1 a somewhat larger one (``_config``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    tokenizer = real_tokenizer(tokenizer_dir) if tokenizer_dir is not None else _tokenizer(seed)
    model = Qwen3VLForConditionalGeneration(_config(tokenizer, scale)).eval()
    model.generation_config.eos_token_id = tokenizer.convert_tokens_to_ids("<|im_end|>")
    model.generation_config.pad_token_id = tokenizer.pad_token_id
    model.save_pretrained(out, safe_serialization=True)
    image_processor = Qwen2VLImageProcessorPil(**IMAGE_SETTINGS)  # type: ignore[arg-type]
    # The image processor and tokenizer are saved as components: Qwen3VLProcessor itself cannot be
    # built without torchvision in transformers 5 (its video processor class check), and serving needs
    # only these two. The chat template goes with the tokenizer and as chat_template.jinja.
    image_processor.save_pretrained(out)
    tokenizer.chat_template = CHAT_TEMPLATE
    tokenizer.save_pretrained(out)
    (out / "chat_template.jinja").write_text(CHAT_TEMPLATE)
    if adapter_dir is not None:
        save_tiny_adapter(model, adapter_dir, seed=seed + 1)


def save_tiny_adapter(model: Qwen3VLForConditionalGeneration, adapter_dir: str | Path, seed: int) -> None:
    """A random LoRA (rank 4) on the language model's q/k/v/o projections, saved as safetensors."""
    torch.manual_seed(seed)
    config = LoraConfig(r=4, lora_alpha=8, target_modules=LORA_TARGETS[0], lora_dropout=0.0, init_lora_weights=False)
    peft_model = get_peft_model(model, config)
    peft_model.save_pretrained(str(adapter_dir), safe_serialization=True)
    peft_model.unload()
