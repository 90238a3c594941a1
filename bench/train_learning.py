"""Does BiliVLA's training learn? SFT then GRPO of a tiny Qwen3-VL on a generated dataset, on a CPU.

A benchmark, not a timed test (``python -m bench.train_learning``, ``make bench-learning``): it
generates a dataset of the evaluation's phantom (``evaluation.dataset.generate``, difficulty
``default``), builds a random checkpoint somewhat larger than the tests' (``init_tiny(scale=2)``:
hidden 64, 3 language layers), and measures the action precision rate PR and mIoU on the held-out
**test** split (phantoms no training frame shows), decoded as served (``QwenVLBackend`` +
``evaluate_backend``, grammar-constrained), for:

* the majority-class baseline: the train split's most frequent action for every frame (and, as the
  stronger prior, the most frequent action of each frame's task);
* the checkpoint before training;
* after Stage I (``training.sft.train_sft``, ``configs/train/tiny.toml``);
* after Stage II (``training.grpo.train_grpo`` from the SFT adapter).

Steps: as many as fit in ``--budget-minutes`` (default 60), ``--sft-share`` of it for SFT and the rest
for GRPO (``max_seconds`` of each stage; the step counts reached are reported). GRPO samples at a
temperature where the action term carries a signal: before it runs, ``probe_temperatures`` samples
groups from the SFT adapter at each of ``--temperatures`` and the lowest one where at least half the
samples parse and at least ``--action-signal`` of the groups hold differing actions is taken (else the
one with the most signal). The gain of each reward term (R_bbox, R_act, R_fmt: eq. 4–7) over the run is
its mean over the last tenth of the steps minus the first tenth, from GRPO's metrics log.

GRPO samples as the recipe says: the tiny recipe samples within the decision grammar, by the server's
own decoder (``grpo.constrained``, see ``training.grpo``), because the tiny model's unconstrained
samples never parse; R_fmt is then 1 throughout and its gain 0 by construction.

``--reuse-sft`` takes the SFT stage an earlier run finished in the same ``--work`` folder (its
``sft_result.json``, adapter and registry version) instead of training it again; its recorded time
counts against the budget, so GRPO gets what an unbroken run would have left it.

With ``--closed-loop-trials N`` (default 3) each packed version also runs the closed loop through
``bilivla eval`` (the deployed stack at 2 Hz, N trials per task, a new anatomy per trial, seed 3117,
Table 1's deviations: ``CLOSED_LOOP_ARGS``), and its SR per task goes in the report; Table 1's rows
are the same run with ``--trials 11`` (docs/evaluation.md).

Each trained adapter is packed into a registry in the work folder (``<work>/registry``, versions
``bilivla/sft`` and ``bilivla/grpo``: what ``bilivla eval`` serves for the closed-loop rows of Table 1)
and evaluated loaded from there, the way the server loads it. Results go to stdout and ``--out``
(JSON). Wall and CPU times are this process's; the machine may be shared (the load average is
recorded at the start and the end), so they are indications.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import statistics
import subprocess
import sys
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
from training.grpo import probe_temperatures, train_grpo
from training.sft import SFTResult, train_sft

ROOT = Path(__file__).resolve().parents[1]
HELD_OUT = "test"
log = logging.getLogger("bilivla.bench.learning")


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


def finished_sft(out_dir: Path, registry: Path) -> SFTResult:
    """The SFT stage an earlier run of this benchmark finished in ``out_dir`` (``--reuse-sft``: its
    ``sft_result.json``, its adapter, its registry version); raises ``SystemExit`` when any is missing."""
    path = out_dir / "sft_result.json"
    if not path.is_file():
        raise SystemExit(f"--reuse-sft: no finished SFT stage in {out_dir} (no sft_result.json)")
    found = json.loads(path.read_text())
    version = str(found.get("version") or "")
    if not version or not (Path(found["adapter_dir"]) / "adapter_config.json").is_file():
        raise SystemExit(f"--reuse-sft: {path} names no packed adapter")
    Registry(registry).get(version)  # raises when the registry lacks it
    fields = {f.name for f in dataclasses.fields(SFTResult)}
    kept = {k: v for k, v in found.items() if k in fields}
    kept |= {"out_dir": Path(found["out_dir"]), "adapter_dir": Path(found["adapter_dir"])}
    kept["validation"] = found.get("validation_scores", {})
    log.info("reusing the finished SFT stage in %s (%s, %d steps)", out_dir, version, kept["steps"])
    return SFTResult(**kept)


def evaluate_version(registry: Path, ref: str, dataset: Path) -> dict[str, Any]:
    manifest = Registry(registry).get(ref)
    verify(manifest, registry)  # as the server does before it loads a version
    backend = QwenVLBackend(**backend_options(manifest, registry), device="cpu")  # type: ignore[arg-type]
    backend.load()
    scores = evaluate_backend(backend, dataset, HELD_OUT)
    return {**scores["total"], "tasks": scores["tasks"]}


# The closed loop's protocol deviations on this 2-core host (Table 1's, docs/evaluation.md): the tiny
# model's decisions take ~0.15 s here when idle, more beside the simulator, so the deadline is 0.45 s of the
# 2 Hz step, and the frame age, the drives' heartbeat and the first frame are as loose as Table 1's.
CLOSED_LOOP_ARGS = (
    "--deadline", "0.45", "--infra-retries", "2", "--no-baselines",
    "--edge-set", "camera.max_frame_age_s=1.0", "--edge-set", "can.heartbeat_period_s=0.3",
    "--edge-set", "camera.first_frame_timeout_s=40",
)  # fmt: skip


def closed_loop(registry: Path, ref: str, trials: int, seed: int, out: Path) -> dict[str, Any]:
    """SR of a registry version through ``bilivla eval`` (the deployed stack at 2 Hz, ``trials`` per
    task, a new anatomy per trial, seed ``seed``): per task and total, successes / trials, with the
    decision latency and the trials lost to infrastructure. Raises ``RuntimeError`` when the run fails."""
    command = [
        sys.executable, "-m", "apps.cli", "eval", "--backend", "qwen-vl",
        f"--serve-arg=--registry={registry}", f"--serve-arg=--version={ref}",
        "--trials", str(trials), "--seed", str(seed), *CLOSED_LOOP_ARGS, "--out", str(out),
    ]  # fmt: skip
    log.info("closed loop of %s: %s", ref, " ".join(command))
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    (out / "eval.log").parent.mkdir(parents=True, exist_ok=True)
    (out / "eval.log").write_text(done.stdout + done.stderr)
    if done.returncode != 0 or not (out / "results.json").is_file():
        raise RuntimeError(f"bilivla eval of {ref} failed ({done.returncode}): see {out / 'eval.log'}")
    summary = json.loads((out / "results.json").read_text())["summary"]
    keep = ("trials", "successes", "sr", "infrastructure_failures", "latency_ms_p50", "latency_ms_p99", "end_reasons")
    return {task: {k: row.get(k) for k in keep} for task, row in summary.items()}


def choose_temperature(probe: list[dict[str, float]], action_signal: float) -> float:
    """The lowest probed temperature where half the samples parse and ``action_signal`` of the groups
    hold differing actions; else the one with the most parsed action signal."""
    for row in sorted(probe, key=lambda r: r["temperature"]):
        if row["format"] >= 0.5 and row["groups_with_action_signal"] >= action_signal:
            return row["temperature"]
    return max(probe, key=lambda r: r["format"] * r["groups_with_action_signal"])["temperature"]


def term_gains(metrics_path: Path) -> dict[str, Any]:
    """Per reward term, its mean over the first and the last tenth of GRPO's steps (at least 3 each)."""
    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    train = [r for r in rows if r.get("kind") == "train" and "reward_bbox" in r]
    if not train:
        return {}
    n = max(3, len(train) // 10)
    out: dict[str, Any] = {"steps": len(train), "window": n}
    for term in ("reward_bbox", "reward_action", "reward_format", "reward", "groups_with_action_signal"):
        first = statistics.fmean(r[term] for r in train[:n])
        last = statistics.fmean(r[term] for r in train[-n:])
        out[term] = {"first": round(first, 4), "last": round(last, 4), "gain": round(last - first, 4)}
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(args.work or tempfile.mkdtemp(prefix="bilivla-learning-"))
    work.mkdir(parents=True, exist_ok=True)
    dataset = Path(args.data) if args.data else work / "dataset"
    started = time.perf_counter()
    load_start = os.getloadavg()
    if not (dataset / "train.jsonl").is_file():
        generate(dataset, size=args.size, seed=args.seed, workers=args.workers, difficulty=args.difficulty)
    base = work / "base"
    if not (base / "config.json").is_file():
        init_tiny(base, seed=args.seed, scale=args.scale)
    budget_s = 60.0 * args.budget_minutes
    overrides: dict[str, Any] = {"sft.seed": args.seed, "grpo.seed": args.seed}
    if budget_s:
        overrides |= {"sft.max_steps": 100_000, "grpo.max_steps": 100_000}
        overrides |= {"sft.eval_steps": 250, "sft.save_steps": 100_000, "grpo.eval_steps": 100_000}
        overrides |= {"grpo.save_steps": 100_000, "sft.max_seconds": budget_s * args.sft_share}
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
    sft_cpu_seconds: float | None
    if args.reuse_sft:
        sft = finished_sft(work / "sft", registry)
        sft_seconds, sft_cpu_seconds = sft.seconds, None
        sft_started -= sft_seconds  # the budget counts the reused stage's own time
    else:
        sft = train_sft(base, dataset, work / "sft", recipe, PackTarget(registry, "bilivla", "sft"))
        sft_seconds, sft_cpu_seconds = time.perf_counter() - sft_started, time.process_time() - sft_cpu
    after_sft = evaluate_version(registry, sft.version, dataset)

    probe = probe_temperatures(base, sft.adapter_dir, dataset, recipe, args.temperatures)
    temperature = choose_temperature(probe, args.action_signal)
    grpo_overrides = {**overrides, "grpo.temperature": temperature}
    if budget_s:
        grpo_overrides["grpo.max_seconds"] = max(60.0, budget_s - (time.perf_counter() - sft_started))
    grpo_recipe = load_recipe(args.config, grpo_overrides)
    grpo_started, grpo_cpu = time.perf_counter(), time.process_time()
    grpo = train_grpo(
        base, sft.adapter_dir, dataset, work / "grpo", grpo_recipe, PackTarget(registry, "bilivla", "grpo")
    )
    grpo_seconds, grpo_cpu_seconds = time.perf_counter() - grpo_started, time.process_time() - grpo_cpu
    after_grpo = evaluate_version(registry, grpo.version, dataset)
    loops: dict[str, Any] = {}
    if args.closed_loop_trials:
        for stage_name, version in (("after_sft", sft.version), ("after_grpo", grpo.version)):
            where = work / "closed-loop" / stage_name
            loops[stage_name] = closed_loop(registry, version, args.closed_loop_trials, args.closed_loop_seed, where)

    def figures(total: dict[str, Any]) -> dict[str, Any]:
        out = {"pr": total["pr"], "miou": total["miou"], "format_failures": total["format_failures"]}
        if "tasks" in total:  # per task, for Table 1's cells
            out["tasks"] = {task: {"pr": row["pr"], "miou": row["miou"]} for task, row in total["tasks"].items()}
        return out

    return {
        "load_average": {"start": [round(v, 2) for v in load_start], "end": [round(v, 2) for v in os.getloadavg()]},
        "model": {"scale": args.scale, "base": str(base)},
        "budget_minutes": args.budget_minutes,
        "dataset": {
            "path": str(dataset),
            "size": args.size,
            "difficulty": args.difficulty,
            "frames": {s: len(load_records(dataset, s)) for s in ("train", "validation", HELD_OUT)},
        },
        "registry": str(registry),
        "temperature_probe": probe,
        "grpo_temperature": temperature,
        "grpo_term_gains": term_gains(work / "grpo" / "metrics.jsonl"),
        "held_out_split": HELD_OUT,
        "config": str(args.config),
        "majority_action": baselines["majority_action"],
        "majority_baseline": figures(baselines["majority"]),
        "task_majority_actions": baselines["task_majority_actions"],
        "task_majority_baseline": figures(baselines["task_majority"]),
        "before_training": figures(before),
        "after_sft": figures(after_sft),
        "after_grpo": figures(after_grpo),
        "closed_loop": {
            "trials_per_task": args.closed_loop_trials,
            "seed": args.closed_loop_seed,
            "deviations": list(CLOSED_LOOP_ARGS),
            **loops,
        },
        "sft": {
            "steps": sft.steps,
            "wall_s": round(sft_seconds, 1),
            "cpu_s": round(sft_cpu_seconds, 1) if sft_cpu_seconds is not None else None,
            "reused": args.reuse_sft,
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
    parser.add_argument("--difficulty", default="default", help="Phantom difficulty of the generated dataset.")
    parser.add_argument("--scale", type=int, default=2, help="Model size (tiny_qwen._config): 1 the tests' model.")
    parser.add_argument(
        "--budget-minutes", type=float, default=60.0, help="Training time for SFT + GRPO (0: the config's steps)."
    )
    parser.add_argument("--sft-share", type=float, default=0.6, help="Share of the budget for SFT.")
    parser.add_argument(
        "--temperatures",
        type=lambda text: [float(v) for v in text.split(",")],
        default=[0.01, 0.3, 0.7, 1.0],
        help="Sampling temperatures probed for GRPO (comma-separated).",
    )
    parser.add_argument(
        "--action-signal", type=float, default=0.3, help="Share of groups with differing actions GRPO needs."
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="Dataset generation processes.")
    parser.add_argument("--sft-steps", type=int, default=0, help="Override sft.max_steps of the config.")
    parser.add_argument("--grpo-steps", type=int, default=0, help="Override grpo.max_steps of the config.")
    parser.add_argument(
        "--closed-loop-trials",
        type=int,
        default=3,
        help="Trials per task of bilivla eval after SFT and after GRPO, for SR (0: none; Table 1: 11).",
    )
    parser.add_argument("--closed-loop-seed", type=int, default=3117, help="bilivla eval's seed (no test uses it).")
    parser.add_argument("--work", help="Work folder (default: a new temporary one).")
    parser.add_argument(
        "--reuse-sft",
        action="store_true",
        help="Take the SFT stage an earlier run finished in the work folder (its time counts in the budget).",
    )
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
    loops = report["closed_loop"]
    for stage_name in ("after_sft", "after_grpo"):
        if stage_name in loops:
            rows = [(task, row) for task, row in loops[stage_name].items() if task != "total"]
            cells = ", ".join(f"{task} {row['successes']}/{row['trials']}" for task, row in rows)
            total = loops[stage_name]["total"]
            print(
                f"  closed loop {stage_name:<11} SR {100 * total['sr']:6.2f} % ({total['successes']}/{total['trials']}:"
                f" {cells}); decision p50 {total['latency_ms_p50']} ms; infrastructure-lost"
                f" {total['infrastructure_failures']}"
            )
    print(f"GRPO temperature {report['grpo_temperature']} (probe: {report['temperature_probe']})")
    for term, gain in report["grpo_term_gains"].items():
        if isinstance(gain, dict):
            print(f"  {term:<28} first {gain['first']:.4f}  last {gain['last']:.4f}  gain {gain['gain']:+.4f}")
    print(f"load average {report['load_average']}; total wall time {report['wall_s']} s; report in {args.out}")


if __name__ == "__main__":
    main()
