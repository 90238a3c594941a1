"""Does BiliVLA's training learn? SFT then GRPO of the tiny Qwen3-VL on a small generated dataset, on a CPU.

A benchmark, not a timed test (``python -m bench.train_learning``): it generates a dataset
(``evaluation.dataset.generate``), builds the tiny random checkpoint (``init_tiny``), and measures the
action precision rate PR and mIoU on the held-out **test** split (phantoms no training frame shows),
decoded as served (``QwenVLBackend`` + ``evaluate_backend``, grammar-constrained), for:

* the majority-class baseline: the train split's most frequent action for every frame (and, as the
  stronger prior, the most frequent action of each frame's task);
* the tiny checkpoint before training;
* after Stage I (``training.sft.train_sft``, ``configs/train/tiny.toml``);
* after Stage II (``training.grpo.train_grpo`` from the SFT adapter).

Each trained adapter is packed into a registry in the work folder and evaluated loaded from there,
the way the server loads it. Results go to stdout and ``--out`` (JSON). Wall and CPU times are this
process's; the machine may be shared, so they are indications.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from evaluation.dataset import generate, load_records
from evaluation.metrics import evaluate_backend, score_offline
from model_server.backends.qwen_vl import QwenVLBackend
from model_server.backends.tiny_qwen import init_tiny
from model_server.decision_schema import format_decision
from model_server.registry import Registry, backend_options, verify
from services.domain import Box, Stage
from training.common import PackTarget, load_recipe
from training.grpo import train_grpo
from training.sft import train_sft

ROOT = Path(__file__).resolve().parents[1]
HELD_OUT = "test"


def majority_baselines(dataset: Path) -> dict[str, Any]:
    """PR / mIoU on the held-out split of the train split's most frequent action, overall and per task
    (box: the centred half-size box; target: the task's)."""
    train, test = load_records(dataset, "train"), load_records(dataset, HELD_OUT)
    overall = Counter(r["action"] for r in train).most_common(1)[0][0]
    per_task = {
        stage: Counter(r["action"] for r in train if r["stage"] == stage).most_common(1)[0][0]
        for stage in {r["stage"] for r in train}
    }
    box = Box(0.25, 0.25, 0.5, 0.5)

    def constant(action_of: dict[str, str]) -> dict[str, Any]:
        texts = [format_decision(Stage.parse(r["stage"]).target, box, action_of.get(r["stage"], overall)) for r in test]
        return score_offline(test, texts)["total"]

    return {
        "majority_action": overall,
        "majority": constant({}),
        "task_majority_actions": per_task,
        "task_majority": constant(per_task),
    }


def evaluate_version(registry: Path, ref: str, dataset: Path) -> dict[str, Any]:
    manifest = Registry(registry).get(ref)
    verify(manifest, registry)  # as the server does before it loads a version
    backend = QwenVLBackend(**backend_options(manifest, registry), device="cpu")  # type: ignore[arg-type]
    backend.load()
    return evaluate_backend(backend, dataset, HELD_OUT)["total"]


def run(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(args.work or tempfile.mkdtemp(prefix="bilivla-learning-"))
    work.mkdir(parents=True, exist_ok=True)
    dataset = Path(args.data) if args.data else work / "dataset"
    started = time.perf_counter()
    if not (dataset / "train.jsonl").is_file():
        generate(dataset, size=args.size, seed=args.seed, workers=args.workers)
    base = work / "base"
    if not (base / "config.json").is_file():
        init_tiny(base, seed=args.seed)
    overrides: dict[str, Any] = {"sft.seed": args.seed, "grpo.seed": args.seed}
    if args.sft_steps:
        overrides["sft.max_steps"] = args.sft_steps
    if args.grpo_steps:
        overrides["grpo.max_steps"] = args.grpo_steps
    recipe = load_recipe(args.config, overrides)
    registry = work / "registry"
    baselines = majority_baselines(dataset)
    before_backend = QwenVLBackend(str(base), device="cpu")
    before_backend.load()
    before = evaluate_backend(before_backend, dataset, HELD_OUT)["total"]

    sft_started, sft_cpu = time.perf_counter(), time.process_time()
    sft = train_sft(base, dataset, work / "sft", recipe, PackTarget(registry, "bilivla", "sft"))
    sft_seconds, sft_cpu_seconds = time.perf_counter() - sft_started, time.process_time() - sft_cpu
    after_sft = evaluate_version(registry, sft.version, dataset)

    grpo_started, grpo_cpu = time.perf_counter(), time.process_time()
    grpo = train_grpo(base, sft.adapter_dir, dataset, work / "grpo", recipe, PackTarget(registry, "bilivla", "grpo"))
    grpo_seconds, grpo_cpu_seconds = time.perf_counter() - grpo_started, time.process_time() - grpo_cpu
    after_grpo = evaluate_version(registry, grpo.version, dataset)

    def figures(total: dict[str, Any]) -> dict[str, Any]:
        return {"pr": total["pr"], "miou": total["miou"], "format_failures": total["format_failures"]}

    return {
        "dataset": {
            "path": str(dataset),
            "size": args.size,
            "frames": {s: len(load_records(dataset, s)) for s in ("train", "validation", HELD_OUT)},
        },
        "held_out_split": HELD_OUT,
        "config": str(args.config),
        "majority_action": baselines["majority_action"],
        "majority_baseline": figures(baselines["majority"]),
        "task_majority_actions": baselines["task_majority_actions"],
        "task_majority_baseline": figures(baselines["task_majority"]),
        "before_training": figures(before),
        "after_sft": figures(after_sft),
        "after_grpo": figures(after_grpo),
        "sft": {
            "steps": sft.steps,
            "wall_s": round(sft_seconds, 1),
            "cpu_s": round(sft_cpu_seconds, 1),
            "first_loss": sft.losses[0] if sft.losses else None,
            "last_loss": sft.losses[-1] if sft.losses else None,
            "validation": {k: v for k, v in sft.summary().items() if k in ("miou", "pr")},
            "version": sft.version,
        },
        "grpo": {
            "steps": grpo.steps,
            "wall_s": round(grpo_seconds, 1),
            "cpu_s": round(grpo_cpu_seconds, 1),
            "mean_reward_first": grpo.mean_rewards[0] if grpo.mean_rewards else None,
            "mean_reward_last": grpo.mean_rewards[-1] if grpo.mean_rewards else None,
            "validation": {k: v for k, v in grpo.summary().items() if k in ("miou", "pr")},
            "version": grpo.version,
        },
        "wall_s": round(time.perf_counter() - started, 1),
        "work": str(work),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "train" / "tiny.toml")
    parser.add_argument("--data", help="An existing dataset folder (default: generate one in the work folder).")
    parser.add_argument("--size", type=float, default=0.1, help="Dataset size (1.0: the paper's 10k frames).")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="Dataset generation processes.")
    parser.add_argument("--sft-steps", type=int, default=0, help="Override sft.max_steps of the config.")
    parser.add_argument("--grpo-steps", type=int, default=0, help="Override grpo.max_steps of the config.")
    parser.add_argument("--work", help="Work folder (default: a new temporary one).")
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts" / "bench" / "train_learning.json")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    report = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    rows = [
        ("majority-class baseline", report["majority_baseline"]),
        ("per-task majority baseline", report["task_majority_baseline"]),
        ("tiny checkpoint, untrained", report["before_training"]),
        (f"after SFT ({report['sft']['steps']} steps, {report['sft']['wall_s']} s)", report["after_sft"]),
        (f"after GRPO ({report['grpo']['steps']} steps, {report['grpo']['wall_s']} s)", report["after_grpo"]),
    ]
    print(f"held-out split {HELD_OUT!r}: {report['dataset']['frames'][HELD_OUT]} frames")
    for label, row in rows:
        print(f"  {label:<40} PR {100 * row['pr']:6.2f} %   mIoU {row['miou']:.4f}   failures {row['format_failures']}")
    print(f"total wall time {report['wall_s']} s; report in {args.out}")


if __name__ == "__main__":
    main()
