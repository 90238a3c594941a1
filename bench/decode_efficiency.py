"""Decode efficiency benchmark (``make bench``): forward passes per decision, grammar vs plain ``generate``.

On one tiny Qwen3-VL, overfitted on phantom frames (``bench.tiny_sft``) so that it writes decisions
unconstrained too, and on those same frames:

(a) grammar decoding — ``QwenVLBackend``, one request at a time: the scaffold is forced, only the free
    tokens (target, digits, action) cost a forward pass, and it ends when the grammar is complete;
(b) plain greedy ``model.generate`` (``do_sample=False``) from the same prompt ids, forced prefix
    ``{"target":"`` included, until ``<|im_end|>`` or ``max_new_tokens``.

Forward passes are counted, not assumed: a global module forward hook counts calls of the top-level
``Qwen3VLForConditionalGeneration`` in both cases (and the backend's own ``last_stats`` must agree).
A plain output is valid when it stopped at ``<|im_end|>`` and the text before it passes
``parse_decision``; for those frames the grammar output must be the same text, and the ratio of the
mean forward passes over them is the benchmark's number (target ≤ 0.40). Means over all frames, where
invalid plain outputs may run to ``max_new_tokens``, are reported beside it.

Prints a table and writes JSON (``--out``). A missed target is printed as MISSED, not an exit code.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # everything here is built locally; never ask a hub

from bench.tiny_sft import END_OF_TURN, LabelledFrame, overfit_tiny, phantom_frames, training_report  # noqa: E402
from model_server.backends.qwen_vl import QwenVLBackend  # noqa: E402
from model_server.backends.tiny_qwen import init_tiny  # noqa: E402
from model_server.decision_schema import FormatFailure, parse_decision  # noqa: E402

TARGET_RATIO = 0.40
MAX_NEW_TOKENS = 64  # QwenVLBackend's own bound; a canonical decision is ~35 tokens with <|im_end|>


@dataclass(frozen=True, slots=True)
class FrameOutcome:
    stage: str
    label: str
    action: str  # the grammar's decided action ("" if it failed)
    grammar_text: str
    grammar_ok: bool
    grammar_passes: int  # counted by the hook
    grammar_tokens: int  # tokens appended after the prompt (free and forced)
    plain_text: str  # prefix + decoded tokens before <|im_end|>
    plain_valid: bool
    plain_stopped: bool  # emitted <|im_end|> within max_new_tokens
    plain_passes: int  # counted by the hook
    plain_tokens: int  # generated tokens, <|im_end|> included
    identical: bool  # grammar text == plain text
    grammar_s: float
    plain_s: float


@contextmanager
def counting_forwards(model_type: type) -> Iterator[list[int]]:
    """Count calls of ``forward`` of any ``model_type`` module while inside the block (``box[0]``)."""
    box = [0]

    def hook(module: torch.nn.Module, args: Any, output: Any) -> None:
        if isinstance(module, model_type):
            box[0] += 1

    handle = torch.nn.modules.module.register_module_forward_hook(hook)
    try:
        yield box
    finally:
        handle.remove()


def compare(
    checkpoint: Path, frames: Sequence[LabelledFrame], max_new_tokens: int = MAX_NEW_TOKENS
) -> list[FrameOutcome]:
    """Decode every frame both ways on the checkpoint in ``checkpoint``; raises ``AssertionError`` if the
    backend's ``last_stats`` disagrees with the passes the hook counted."""
    from transformers import AutoModelForImageTextToText, Qwen3VLForConditionalGeneration

    backend = QwenVLBackend(str(checkpoint), device="cpu", max_new_tokens=max_new_tokens)
    backend.load()
    plain: Any = AutoModelForImageTextToText.from_pretrained(str(checkpoint), local_files_only=True)
    plain.eval()
    tokenizer = backend.tokenizer
    end_id = int(tokenizer.convert_tokens_to_ids(END_OF_TURN))
    prefix = backend.grammar.forced_text(backend.grammar.start)
    outcomes: list[FrameOutcome] = []
    for frame in frames:
        request = frame.request()
        started = time.perf_counter()
        with counting_forwards(Qwen3VLForConditionalGeneration) as grammar_calls:
            result = backend.infer_batch([request])[0]
        grammar_s = time.perf_counter() - started
        stats = backend.last_stats
        if stats.forward_passes != grammar_calls[0]:
            raise AssertionError(f"last_stats says {stats.forward_passes} passes, the hook counted {grammar_calls[0]}")

        started = time.perf_counter()  # preprocessing included, as in infer_batch above
        ids, vision = backend.encode(request)
        input_ids = torch.tensor([ids])
        with torch.inference_mode(), counting_forwards(Qwen3VLForConditionalGeneration) as plain_calls:
            generated = plain.generate(
                input_ids=input_ids,
                attention_mask=torch.ones_like(input_ids),
                mm_token_type_ids=(input_ids == backend.image_token_id).long(),
                pixel_values=vision["pixel_values"],
                image_grid_thw=vision["image_grid_thw"],
                do_sample=False,
                max_new_tokens=max_new_tokens,
                eos_token_id=end_id,
                pad_token_id=int(tokenizer.pad_token_id),
            )
        plain_s = time.perf_counter() - started
        new = generated[0, len(ids) :].tolist()
        stopped = end_id in new
        answer = new[: new.index(end_id)] if stopped else new
        plain_text = prefix + str(tokenizer.decode(answer))
        valid = stopped and not isinstance(parse_decision(plain_text), FormatFailure)
        outcomes.append(
            FrameOutcome(
                stage=frame.stage.value,
                label=frame.decision,
                action=result.action.value if result.action is not None else "",
                grammar_text=result.raw_output,
                grammar_ok=result.ok,
                grammar_passes=grammar_calls[0],
                grammar_tokens=stats.generated_tokens[0],
                plain_text=plain_text,
                plain_valid=valid,
                plain_stopped=stopped,
                plain_passes=plain_calls[0],
                plain_tokens=len(new),
                identical=result.raw_output == plain_text,
                grammar_s=round(grammar_s, 4),
                plain_s=round(plain_s, 4),
            )
        )
    return outcomes


def _mean(values: Sequence[float]) -> float | None:
    return round(statistics.fmean(values), 3) if values else None


def summarise(outcomes: Sequence[FrameOutcome]) -> dict[str, Any]:
    valid = [o for o in outcomes if o.plain_valid]
    grammar_valid, plain_valid = _mean([o.grammar_passes for o in valid]), _mean([o.plain_passes for o in valid])
    grammar_all, plain_all = _mean([o.grammar_passes for o in outcomes]), _mean([o.plain_passes for o in outcomes])
    ratio = round(grammar_valid / plain_valid, 3) if grammar_valid and plain_valid else None
    met = ratio is not None and ratio <= TARGET_RATIO and all(o.identical for o in valid)
    return {
        "frames": len(outcomes),
        "plain_valid": len(valid),
        "plain_stopped": sum(o.plain_stopped for o in outcomes),
        "grammar_ok": sum(o.grammar_ok for o in outcomes),
        "identical_where_plain_valid": sum(o.identical for o in valid),
        "plain_equals_label": sum(o.plain_text == o.label for o in outcomes),
        "grammar_equals_label": sum(o.grammar_text == o.label for o in outcomes),
        "passes_per_decision_where_plain_valid": {"grammar": grammar_valid, "plain": plain_valid},
        "passes_per_decision_all_frames": {"grammar": grammar_all, "plain": plain_all},
        "ratio": ratio,
        "ratio_all_frames": round(grammar_all / plain_all, 3) if grammar_all and plain_all else None,
        "target_ratio": TARGET_RATIO,
        "plain_passes_equal_generated_tokens": all(o.plain_passes == o.plain_tokens for o in outcomes),
        "seconds_per_decision": {
            "grammar": _mean([o.grammar_s for o in outcomes]),
            "plain": _mean([o.plain_s for o in outcomes]),
        },
        "by_action": _by_action(valid),
        "target_met": met,
    }


def _by_action(outcomes: Sequence[FrameOutcome]) -> dict[str, dict[str, Any]]:
    """Passes each way per decided action: the grammar's share depends on how many tokens are free."""
    table: dict[str, dict[str, Any]] = {}
    for action in sorted({o.action for o in outcomes}):
        mine = [o for o in outcomes if o.action == action]
        grammar, plain = _mean([o.grammar_passes for o in mine]), _mean([o.plain_passes for o in mine])
        table[action] = {"n": len(mine), "grammar": grammar, "plain": plain}
        table[action]["ratio"] = round(grammar / plain, 3) if grammar and plain else None
    return table


def run(frames: int, steps: int, seed: int = 0, work_dir: Path | None = None) -> dict[str, Any]:
    """Build the tiny checkpoint, overfit it on ``frames`` phantom frames and compare on the same frames."""
    with tempfile.TemporaryDirectory(prefix="decode-efficiency-", dir=work_dir) as tmp:
        root = Path(tmp)
        init_tiny(root / "random", seed=seed)
        samples = phantom_frames(frames, seed=seed)
        checkpoint = overfit_tiny(root / "random", root / "overfitted", samples, steps=steps, seed=seed)
        outcomes = compare(checkpoint, samples)
        training = asdict(training_report(checkpoint))
    return {"summary": summarise(outcomes), "training": training, "frames": [asdict(o) for o in outcomes]}


def _row(name: str, grammar: float, plain: float, ratio: float | None, target: str = "") -> str:
    shown = f"{ratio:>10.3f}" if ratio is not None else f"{'-':>10}"
    return f"{name:<44}{grammar:>10.2f}{plain:>10.2f}{shown}{target:>10}"


def print_report(results: dict[str, Any]) -> None:
    s, t = results["summary"], results["training"]
    print(
        f"overfitted on {t['samples']} phantom frames: {t['steps']} steps in {t['seconds']:.1f} s "
        f"({t['cpu_seconds']:.1f} s CPU), loss {t['first_loss']:.3f} → {t['last_loss']:.3f}"
    )
    print(f"{'forward passes per decision':<44}{'grammar':>10}{'plain':>10}{'ratio':>10}{'target':>10}")
    valid, every = s["passes_per_decision_where_plain_valid"], s["passes_per_decision_all_frames"]
    if s["ratio"] is not None:
        print(_row("  frames where plain is valid", valid["grammar"], valid["plain"], s["ratio"], "≤ 0.40"))
    print(_row("  all frames", every["grammar"], every["plain"], s["ratio_all_frames"]))
    for action, row in s["by_action"].items():
        print(_row(f"    {action} ({row['n']})", row["grammar"], row["plain"], row["ratio"]))
    print(
        f"plain outputs valid: {s['plain_valid']}/{s['frames']} (stopped at <|im_end|>: {s['plain_stopped']}); "
        f"grammar identical where plain is valid: {s['identical_where_plain_valid']}/{s['plain_valid']}"
    )
    print(f"equal to the label: grammar {s['grammar_equals_label']}, plain {s['plain_equals_label']} of {s['frames']}")
    for o in results["frames"]:
        if o["plain_valid"] and not o["identical"]:
            print(f"  mismatch: grammar {o['grammar_text']}\n            plain   {o['plain_text']}")
    print("target met" if s["target_met"] else "MISSED")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=24, help="phantom frames to train on and decode")
    parser.add_argument("--steps", type=int, default=60, help="fine-tuning steps (full batch)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the tiny model, the phantoms and training")
    parser.add_argument("--out", type=Path, default=Path("artifacts/bench/decode_efficiency.json"))
    args = parser.parse_args()
    import transformers

    results: dict[str, Any] = {
        "machine": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
    }
    load_before = os.getloadavg()[0]
    results |= run(args.frames, args.steps, args.seed)
    # Times are only as good as the machine was idle: a busy one inflates them, never the pass counts.
    results["load_average_1m"] = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
    print_report(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
