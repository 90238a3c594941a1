"""Command line of the dataset and of the offline evaluation (registered by ``apps.cli``).

``data_app`` is the ``bilivla data`` group (``generate OUT --size --seed``); ``offline_eval`` is a
command function for ``bilivla eval``: any backend on a split, scored like Table 1 (mIoU, PR).

Only typer and the standard library are imported here at module level: ``apps.cli`` imports
this module in every install, the edge's (no sim, no model server, no torch) included.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

data_app = typer.Typer(help="The BiliVLA-Motion dataset on the simulated phantom.", no_args_is_help=True)


@data_app.callback()
def _data_group() -> None:
    """The BiliVLA-Motion dataset on the simulated phantom (a group even with one command)."""


@data_app.command("generate")
def generate_command(
    out: Annotated[Path, typer.Argument(help="Empty (or new) folder for the dataset.")],
    size: Annotated[
        float, typer.Option(help="Fraction of the paper's 10k frames, at most 1 (1.0: 3.0k/2.6k/4.4k).")
    ] = 1.0,
    frames: Annotated[
        int | None, typer.Option(help="Total frames instead of --size (split in the paper's proportions).")
    ] = None,
    difficulty: Annotated[
        str, typer.Option(help="Phantom difficulty preset: easy, default (the evaluation's) or hard.")
    ] = "default",
    seed: Annotated[int, typer.Option(help="Dataset seed: phantoms, start poses, exploration.")] = 0,
    workers: Annotated[int, typer.Option(help="Processes rendering episodes (same bytes for any number).")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace a dataset already in OUT.")] = False,
) -> None:
    """Render and label episodes on the phantom; write JSON lines, JPEG frames and a dataset card."""
    from evaluation.dataset import PAPER_FRAMES, SPLITS, generate

    started = time.perf_counter()
    if frames is not None:
        size = frames / sum(PAPER_FRAMES.values())
    try:
        card = generate(out, size=size, seed=seed, workers=workers, overwrite=overwrite, difficulty=difficulty)
    except (FileExistsError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    seconds = time.perf_counter() - started
    stages = list(card.frames[SPLITS[0]])
    rows = [[split, *(card.frames[split][s] for s in stages), sum(card.frames[split].values())] for split in SPLITS]
    typer.echo(_table(["split", *stages, "total"], rows))
    typer.echo(f"{card.total_frames} frames in {seconds:.1f} s → {out} (card: {out / 'README.md'})")


def offline_eval(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder written by `bilivla data generate`.")],
    backend: Annotated[str, typer.Option(help="Backend by name: reference, qwen-vl or il-cnn.")] = "reference",
    model: Annotated[str | None, typer.Option(help="qwen-vl: checkpoint directory; il-cnn: model directory.")] = None,
    adapter: Annotated[str | None, typer.Option(help="qwen-vl: LoRA adapter directory.")] = None,
    split: Annotated[str, typer.Option(help="Split to score: train, validation or test.")] = "test",
    limit: Annotated[int | None, typer.Option(help="Score only the first N frames.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json-out", help="Write the full scores as JSON here.")] = None,
) -> None:
    """Offline metrics of Table 1 on a dataset split: mIoU of the boxes and action precision PR."""
    from evaluation.metrics import evaluate_backend
    from model_server.backends.base import BackendError, create_backend

    options: dict[str, object] = {}
    if model:
        options["model_dir"] = model
    if adapter:
        options["adapter_dir"] = adapter
    try:
        chosen = create_backend(backend, **options)
    except TypeError as exc:  # the backend's constructor does not take --model / --adapter
        given = ", ".join(f"--{k.removesuffix('_dir')}" for k in options)
        typer.echo(f"error: backend {backend!r} does not take {given} ({exc})", err=True)
        raise typer.Exit(2) from exc
    except BackendError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    try:
        chosen.load()
        scores = evaluate_backend(chosen, dataset, split=split, limit=limit)
    except (BackendError, FileNotFoundError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(format_scores(scores))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(scores, indent=2) + "\n")
        typer.echo(f"scores written to {json_out}")


def format_scores(scores: dict[str, Any]) -> str:
    """The Table 1 layout of ``evaluate_backend`` / ``score_offline`` scores as text."""
    rows = []
    for name, row in [*scores["tasks"].items(), ("total", scores["total"])]:
        rows.append([name, row["frames"], _fmt(row["miou"], 4), _fmt(row["pr"], 2, 100), row["format_failures"]])
    macro = scores.get("macro", {})
    rows.append(["macro", "", _fmt(macro.get("miou"), 4), _fmt(macro.get("pr"), 2, 100), ""])
    model = scores.get("model")
    title = f"{model['backend']} ({model['name']} {model['version']}) on {scores['split']}" if model else "scores"
    return f"{title}\n" + _table(["task", "frames", "mIoU", "PR (%)", "format failures"], rows)


def _fmt(value: float | None, decimals: int, scale: float = 1.0) -> str:
    return "-" if value is None else f"{value * scale:.{decimals}f}"


def _table(header: list[str], rows: list[list[Any]]) -> str:
    cells = [header, *[[str(v) for v in row] for row in rows]]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    lines = [
        "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True)))
        for row in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


__all__ = ["data_app", "format_scores", "generate_command", "offline_eval"]
