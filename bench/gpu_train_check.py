"""One command that checks both training stages on a CUDA machine: a few real steps of each, on the real
architecture, then the packed result loaded back the way the server loads it.

    python -m bench.gpu_train_check --model /models/Qwen3-VL-8B-Instruct      # the real checkpoint
    python -m bench.gpu_train_check --synthetic 8b                            # no weights at hand: the
        # Qwen3-VL-8B architecture with random weights (~17 GB bf16 written to the work folder)
    python -m bench.gpu_train_check --synthetic 8b --layers 4                 # 8B widths, 4 layers: quick
    python -m bench.gpu_train_check --synthetic tiny --config configs/train/tiny.toml   # CPU: the code path

With the recipe (default ``configs/train/qwen3-vl-8b.toml``: bf16, 8-bit AdamW, batch 2 × 4, LoRA on the
LLM and the vision tower, K = 8) it runs ``--steps`` SFT steps (``training.sft.train_sft``, evaluation and
a checkpoint at the last step) and ``--steps`` GRPO steps from that adapter (``training.grpo.train_grpo``),
each packed into a registry in the work folder, then loads the GRPO version through the registry
(``verify`` + ``QwenVLBackend``) and decodes a validation frame. The dataset is generated
(``evaluation.dataset.generate``, ``--size``) unless ``--data`` names one.

It prints and writes (``--out``, JSON) per stage: seconds, seconds per step, losses (all finite or the
check fails), the optimiser actually used, CUDA peak memory, and the validation mIoU / PR of the few
frames scored; exit status 1 when a loss is not finite or a stage fails.

The synthetic 8B is built from the published Qwen3-VL-8B config's sizes as listed in
``SYNTHETIC_8B`` (text: 36 layers, hidden 4096, 32 / 8 heads, head_dim 128, MLP 12288, vocabulary
151,936, M-RoPE [24, 20, 20]; vision: depth 27, hidden 1152, 16 heads, MLP 4304, deepstack [8, 16, 24])
with the tiny checkpoint's tokenizer (its ids are a subset of the vocabulary): sequence lengths are then
shorter than with Qwen's tokenizer (~400 text tokens instead of ~150 for the prompt, 300 image tokens
either way), so use a real checkpoint for memory figures at the paper's sequence length.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

from evaluation.dataset import DatasetConfig, generate
from evaluation.metrics import evaluate_backend
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.backends.tiny_qwen import init_tiny
from model_server.registry import Registry, backend_options, verify
from training.common import PackTarget, TrainRecipe, load_recipe
from training.grpo import train_grpo
from training.sft import train_sft

ROOT = Path(__file__).resolve().parents[1]

SYNTHETIC_8B: dict[str, dict[str, Any]] = {
    "text": {
        "vocab_size": 151_936,
        "hidden_size": 4096,
        "intermediate_size": 12_288,
        "num_hidden_layers": 36,
        "num_attention_heads": 32,
        "num_key_value_heads": 8,
        "head_dim": 128,
        "max_position_embeddings": 262_144,
        "rms_norm_eps": 1e-6,
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": 5_000_000.0,
            "mrope_section": [24, 20, 20],
            "mrope_interleaved": True,
        },
        "tie_word_embeddings": False,
    },
    "vision": {
        "depth": 27,
        "hidden_size": 1152,
        "intermediate_size": 4304,
        "num_heads": 16,
        "patch_size": 16,
        "spatial_merge_size": 2,
        "temporal_patch_size": 2,
        "out_hidden_size": 4096,
        "num_position_embeddings": 2304,
        "deepstack_visual_indexes": [8, 16, 24],
    },
}


def write_synthetic_8b(out: Path, layers: int, device: torch.device) -> None:
    """The Qwen3-VL-8B architecture (``layers`` text layers) with random bf16 weights, saved to ``out``
    beside the tiny checkpoint's tokenizer, image processor and chat template."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    tiny = out.parent / f"{out.name}-tokenizer"
    init_tiny(tiny)
    out.mkdir(parents=True, exist_ok=True)
    for path in tiny.iterdir():
        if path.suffix != ".safetensors" and path.name not in ("config.json", "generation_config.json"):
            shutil.copy2(path, out / path.name)
    tiny_config = json.loads((tiny / "config.json").read_text())
    ids = {key: tiny_config[key] for key in ("image_token_id", "video_token_id")}
    ids |= {key: tiny_config[key] for key in ("vision_start_token_id", "vision_end_token_id")}
    text = {**SYNTHETIC_8B["text"], "num_hidden_layers": layers}
    text |= {key: tiny_config["text_config"][key] for key in ("pad_token_id", "eos_token_id")}
    config = Qwen3VLConfig(text_config=text, vision_config=SYNTHETIC_8B["vision"], tie_word_embeddings=False, **ids)
    torch.manual_seed(0)
    with torch.device(device):  # built in place, in bf16: 17 GB, not 35 GB of fp32 first
        model = Qwen3VLForConditionalGeneration._from_config(config, dtype=torch.bfloat16)
    model.generation_config.eos_token_id = text["eos_token_id"]
    model.generation_config.pad_token_id = text["pad_token_id"]
    model.save_pretrained(out, safe_serialization=True)
    del model
    shutil.rmtree(tiny)


def _finite(values: list[float]) -> bool:
    return bool(values) and all(math.isfinite(v) for v in values)


def _peak_memory_gib(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    peak = torch.cuda.max_memory_allocated(device) / 2**30
    torch.cuda.reset_peak_memory_stats(device)
    return round(peak, 2)


def _recipe(args: argparse.Namespace) -> TrainRecipe:
    steps, frames = args.steps, args.eval_frames
    return load_recipe(
        args.config,
        {
            "sft.max_steps": steps,
            "sft.eval_steps": steps,
            "sft.save_steps": steps,
            "sft.logging_steps": 1,
            "sft.eval_frames": frames,
            "grpo.max_steps": steps,
            "grpo.prompts_per_step": args.prompts_per_step,
            "grpo.eval_steps": steps,
            "grpo.save_steps": steps,
            "grpo.logging_steps": 1,
            "grpo.eval_frames": frames,
            **({"runtime.device": args.device} if args.device else {}),
        },
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(args.work or tempfile.mkdtemp(prefix="bilivla-gpu-check-"))
    work.mkdir(parents=True, exist_ok=True)
    recipe = _recipe(args)
    device = torch.device(recipe.runtime.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    started = time.perf_counter()
    if args.model:
        model = Path(args.model)
    else:
        model = work / f"synthetic-{args.synthetic}"
        if not (model / "config.json").is_file():
            if args.synthetic == "tiny":
                init_tiny(model)
            else:
                write_synthetic_8b(model, args.layers, device)
    dataset = Path(args.data) if args.data else work / "dataset"
    if not (dataset / "train.jsonl").is_file():
        generate(dataset, size=args.size, seed=0, config=DatasetConfig(phantoms=3))
    prepared_s = time.perf_counter() - started
    registry = work / "registry"
    report: dict[str, Any] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "model": str(model),
        "config": str(args.config),
        "steps": args.steps,
        "prepare_s": round(prepared_s, 1),
    }
    _peak_memory_gib(device)
    sft_started = time.perf_counter()
    sft = train_sft(model, dataset, work / "sft", recipe, PackTarget(registry, "bilivla", "gpu-check-sft"))
    report["sft"] = {
        "seconds": round(time.perf_counter() - sft_started, 1),
        "losses": sft.losses,
        "optimizer": sft.optimizer,
        "trainable_parameters": sft.trainable_parameters,
        "peak_memory_gib": _peak_memory_gib(device),
        "validation": {k: v for k, v in sft.summary().items() if k in ("miou", "pr")},
        "version": sft.version,
    }
    grpo_started = time.perf_counter()
    grpo = train_grpo(
        model, sft.adapter_dir, dataset, work / "grpo", recipe, PackTarget(registry, "bilivla", "gpu-check-grpo")
    )
    report["grpo"] = {
        "seconds": round(time.perf_counter() - grpo_started, 1),
        "losses": grpo.losses,
        "mean_rewards": grpo.mean_rewards,
        "optimizer": grpo.optimizer,
        "peak_memory_gib": _peak_memory_gib(device),
        "validation": {k: v for k, v in grpo.summary().items() if k in ("miou", "pr")},
        "version": grpo.version,
    }
    manifest = Registry(registry).get(grpo.version)
    verify(manifest, registry)
    served = QwenVLBackend(**backend_options(manifest, registry), device=str(device))  # type: ignore[arg-type]
    served.load()
    scores = evaluate_backend(served, dataset, "validation", limit=2)
    report["served"] = {
        "version": manifest.ref,
        "frames": scores["frames"],
        "format_failures": scores["total"]["format_failures"],
    }
    report["ok"] = _finite(sft.losses) and _finite(grpo.losses)
    report["wall_s"] = round(time.perf_counter() - started, 1)
    report["work"] = str(work)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--model", help="A Qwen3-VL checkpoint directory (e.g. Qwen3-VL-8B-Instruct).")
    source.add_argument("--synthetic", choices=("8b", "tiny"), default="8b", help="Build a random checkpoint.")
    parser.add_argument("--layers", type=int, default=36, help="Text layers of the synthetic 8B (36: all).")
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "train" / "qwen3-vl-8b.toml")
    parser.add_argument("--device", default="", help="Override runtime.device of the config.")
    parser.add_argument("--steps", type=int, default=3, help="Optimiser steps of each stage.")
    parser.add_argument("--prompts-per-step", type=int, default=2, help="GRPO frames per step (K samples each).")
    parser.add_argument("--eval-frames", type=int, default=4, help="Validation frames scored per evaluation.")
    parser.add_argument("--data", help="An existing dataset folder (default: generate one).")
    parser.add_argument("--size", type=float, default=0.01, help="Generated dataset size (1.0: 10k frames).")
    parser.add_argument("--work", help="Work folder (default: a new temporary one).")
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts" / "bench" / "gpu_train_check.json")
    args = parser.parse_args()
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    report = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for stage in ("sft", "grpo"):
        row = report[stage]
        per_step = row["seconds"] / max(report["steps"], 1)
        print(
            f"{stage}: {report['steps']} steps in {row['seconds']} s ({per_step:.1f} s/step incl. evaluation), "
            f"losses {[round(x, 4) for x in row['losses']]}, optimizer {row['optimizer']}, "
            f"peak memory {row['peak_memory_gib']} GiB, packed {row['version']}"
        )
    print(f"served {report['served']['version']}: {report['served']['frames']} frames decoded on {report['device']}")
    print(("OK" if report["ok"] else "FAILED: a loss is not finite") + f" in {report['wall_s']} s; report {args.out}")
    sys.exit(0 if report["ok"] else 1)


if __name__ == "__main__":
    main()
