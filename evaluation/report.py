"""The paper's Table 1 for one evaluated backend, beside the paper's own rows; plots; ``bilivla eval``.

``write_report(result, out, offline=None)`` writes, under ``out``:

* ``results.json``: every trial record, the per-task summary, the offline figures given, the table
  rows and the paper's rows with the ``.tex`` lines they come from;
* ``report.md``: the Table 1-shaped table (our row first, then the paper's rows, each marked
  "reported by the paper on their physical phantom, not comparable 1:1"), per-task details (SR with
  its 95 % Wilson interval, steps, fallbacks, wall contacts, latency) and one line per trial;
* ``sr_by_task.png``, ``trajectories.png`` (the task target's box centre per trial, from the
  simulator's ground truth) and ``latency_hist.png`` (matplotlib, Agg).

mIoU and PR are offline figures (the paper computes them on a held-out test set); they are taken as
input, ``{"entry": {"miou": 0.91, "pr": 0.88}, …, "total": {…}}`` with PR as a fraction in [0, 1],
and shown as "-" where not given. Our total SR is all successes / all trials (for 11 trials per task
the mean of the task SRs, as the paper's own totals are where they add up).

``eval_command`` is the ``bilivla eval`` command (a typer signature); nothing heavy is imported at
module level, so ``apps.cli`` may import it on the edge extra.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from evaluation.paper import COLUMNS, NOT_COMPARABLE, PAPER_MAX_STEPS, PAPER_ROWS, PAPER_TRIALS_PER_TASK, TASKS

if TYPE_CHECKING:
    from evaluation.closed_loop import ClosedLoopResult

TASK_TITLES = {"entry": "Entry Navigation", "lumen": "Lumen Traversal", "calculus": "Calculus Localization"}
PAPER_MARK = "†"


@dataclass(frozen=True, slots=True)
class TableCell:
    miou: float | None
    pr_percent: float | None
    sr_percent: float | None


@dataclass(frozen=True, slots=True)
class TableRow:
    model: str
    cells: dict[str, TableCell]  # keys: COLUMNS
    from_paper: bool
    note: str = ""


def parse_offline(offline: Mapping[str, Any] | None) -> dict[str, dict[str, float]]:
    """Offline figures by column (entry, lumen, calculus, total): ``{"miou": …, "pr": …}``.

    Keys may be the tasks' long names ("entry navigation"). mIoU and PR are fractions in [0, 1];
    either may be missing. Raises ``ValueError`` naming the key for anything else.
    """
    from services.domain import Stage

    parsed: dict[str, dict[str, float]] = {}
    for key, figures in (offline or {}).items():
        column = "total" if str(key).strip().lower() == "total" else Stage.parse(str(key)).value
        if not isinstance(figures, Mapping):
            raise ValueError(f"offline[{key!r}] must be a mapping with 'miou' and/or 'pr', not {figures!r}")
        unknown = sorted(set(figures) - {"miou", "pr"})
        if unknown:
            raise ValueError(f"offline[{key!r}]: unknown keys {unknown}; expected 'miou' and 'pr'")
        cell: dict[str, float] = {}
        for name in ("miou", "pr"):
            value = figures.get(name)
            if value is None:
                continue
            if not isinstance(value, int | float) or not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"offline[{key!r}][{name!r}] must be a fraction in [0, 1], not {value!r}")
            cell[name] = float(value)
        parsed[column] = cell
    return parsed


def our_row(result: ClosedLoopResult, offline: Mapping[str, Any] | None = None, model: str | None = None) -> TableRow:
    """Our row: SR from the closed-loop records, mIoU / PR from ``offline`` (or None)."""
    figures = parse_offline(offline)
    cells: dict[str, TableCell] = {}
    for column in COLUMNS:
        ran = column == "total" or column in result.tasks
        sr = result.sr(None if column == "total" else column) if ran else None
        given = figures.get(column, {})
        cells[column] = TableCell(given.get("miou"), _pct(given.get("pr")), _pct(sr))
    name = model or _label(result.backend)
    return TableRow(name, cells, from_paper=False, note="this run, simulated phantom")


def _label(backend: str) -> str:
    from model_server.backends.base import backend_label  # not at module level: the CLI imports this module

    return backend_label(backend)


def paper_rows() -> list[TableRow]:
    return [
        TableRow(
            f"{row.model} {PAPER_MARK}",
            {c: TableCell(cell.miou, cell.pr_percent, cell.sr_percent) for c, cell in row.cells.items()},
            from_paper=True,
            note=f"{NOT_COMPARABLE} (tex line {', '.join(map(str, row.tex_lines))}"
            + (f"; {row.note}" if row.note else "")
            + ")",
        )
        for row in PAPER_ROWS
    ]


def table_rows(result: ClosedLoopResult, offline: Mapping[str, Any] | None = None) -> list[TableRow]:
    return [our_row(result, offline), *paper_rows()]


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_table(rows: Sequence[TableRow], markdown: bool = True) -> str:
    """Table 1's shape: per task and total, mIoU, PR (%) and SR (%); "-" for what is not known."""
    head = ["Model"] + [f"{c.capitalize()} {m}" for c in COLUMNS for m in ("mIoU", "PR(%)", "SR(%)")]
    body = [
        [row.model]
        + [
            text
            for c in COLUMNS
            for text in (
                _num(row.cells[c].miou, 4),
                _num(row.cells[c].pr_percent, 2),
                _num(row.cells[c].sr_percent, 2),
            )
        ]
        for row in rows
    ]
    notes = []
    if any(row.from_paper for row in rows):
        notes.append(f"{PAPER_MARK} {NOT_COMPARABLE}: Table 1 of the paper, mIoU/PR offline on their test set.")
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
    else:
        # Plain text: a two-line header (task, then metric) like the paper's.
        widths = [max(len(r[0]) for r in [["Model"], *body])] + [7] * (len(head) - 1)
        top = ["".ljust(widths[0])] + [TASK_TITLES.get(c, "Total").center(3 * 7 + 2) for c in COLUMNS]
        sub = ["Model".ljust(widths[0])] + [" ".join(m.rjust(7) for m in ("mIoU", "PR(%)", "SR(%)")) for _ in COLUMNS]
        lines = [" | ".join(top), " | ".join(sub), "-" * len(" | ".join(sub))]
        for cells in body:
            groups = [" ".join(v.rjust(7) for v in cells[1 + 3 * i : 4 + 3 * i]) for i in range(len(COLUMNS))]
            lines.append(" | ".join([cells[0].ljust(widths[0]), *groups]))
    return "\n".join(lines + (["", *notes] if notes else []))


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (what 11 trials can and cannot tell apart)."""
    if trials == 0:
        return (math.nan, math.nan)
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return (max(0.0, centre - half), min(1.0, centre + half))


# ------------------------------------------------------------------------------------------ writing


@dataclass(frozen=True, slots=True)
class ReportFiles:
    results_json: Path
    report_md: Path
    sr_png: Path
    trajectories_png: Path
    latency_png: Path


def write_report(
    result: ClosedLoopResult, out: Path, offline: Mapping[str, Any] | None = None, model: str | None = None
) -> ReportFiles:
    """Write results.json, report.md and the three plots under ``out`` (module docstring)."""
    from evaluation.closed_loop import summarise

    out.mkdir(parents=True, exist_ok=True)
    files = ReportFiles(
        out / "results.json",
        out / "report.md",
        out / "sr_by_task.png",
        out / "trajectories.png",
        out / "latency_hist.png",
    )
    figures = parse_offline(offline)
    rows = [our_row(result, figures, model), *paper_rows()]
    summary = summarise(result)
    payload = {
        "closed_loop": result.to_json(),
        "summary": summary,
        "offline": figures,
        "table": [_row_json(r) for r in rows],
        "paper_note": NOT_COMPARABLE,
    }
    files.results_json.write_text(json.dumps(payload, indent=1, allow_nan=False))
    plot_sr(result, files.sr_png)
    plot_trajectories(result, files.trajectories_png)
    plot_latency(result, files.latency_png)
    files.report_md.write_text(_markdown(result, rows, summary, files))
    return files


def _row_json(row: TableRow) -> dict[str, Any]:
    return {
        "model": row.model,
        "from_paper": row.from_paper,
        "note": row.note,
        "cells": {
            column: {"miou": cell.miou, "pr_percent": cell.pr_percent, "sr_percent": cell.sr_percent}
            for column, cell in row.cells.items()
        },
    }


def _markdown(result: ClosedLoopResult, rows: list[TableRow], summary: dict[str, Any], files: ReportFiles) -> str:
    protocol = result.trials == PAPER_TRIALS_PER_TASK and result.max_steps == PAPER_MAX_STEPS
    lines = [
        f"# Closed-loop evaluation: {_label(result.backend)}",
        "",
        f"Simulated phantom through the deployed stack (Zenoh router, model server `--backend {result.backend}`"
        + (f" {' '.join(result.backend_args)}" if result.backend_args else "")
        + ", one edge process per trial on simulated CANopen drives). "
        f"{result.trials} trials per task, at most {result.max_steps} steps, seed {result.seed}, "
        f"{result.step_hz:g} Hz, decision deadline {result.deadline_s * 1000:.0f} ms, "
        f"{'a new anatomy per trial' if result.vary_anatomy else f'one phantom (seed {result.seed}) for all trials'}; "
        f"wall time {result.wall_s:.0f} s.",
        "",
    ]
    if not protocol:
        lines += [
            f"**Not the paper's protocol** ({PAPER_TRIALS_PER_TASK} trials, ≤ {PAPER_MAX_STEPS} steps): "
            "a shortened run.",
            "",
        ]
    infra = summary["total"]["infrastructure_failures"]
    if infra:
        lines += [f"**{infra} trial(s) failed for infrastructure reasons** (counted as failures; see below).", ""]
    voided = summary["total"]["voided_attempts"]
    if voided:
        lines += [
            f"{voided} attempt(s) lost to infrastructure were redone from the same start pose "
            "(`--infra-retries`); each trial's voided attempts are listed below.",
            "",
        ]
    lines += ["## Table 1", "", format_table(rows, markdown=True), ""]
    lines += [
        "mIoU and PR: offline figures given to this report"
        + ("" if any(rows[0].cells[c].miou is not None for c in COLUMNS) else " (none were given: '-')")
        + ". SR: successes / trials of this run.",
        "",
        "## Per task",
        "",
        "| Task | Successes | SR (%) | 95 % CI (%) | Mean steps | Mean steps (success) | Fallbacks | "
        "Trials with wall contact | Wall-contact onsets | Latency p50 / p99 (ms) | Endings |",
        "|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    for key, s in summary.items():
        low, high = wilson_interval(s["successes"], s["trials"])
        fallbacks = ", ".join(f"{k} {v}" for k, v in s["fallbacks"].items()) or "none"
        endings = ", ".join(f"{k} {v}" for k, v in sorted(s["end_reasons"].items()))
        title = TASK_TITLES.get(key, "Total")
        lines.append(
            f"| {title} | {s['successes']}/{s['trials']} | {_num(_pct(s['sr']), 2)} | "
            f"{100 * low:.0f}–{100 * high:.0f} | {_num(s['mean_steps'], 1)} | {_num(s['mean_steps_success'], 1)} | "
            f"{fallbacks} | {s['trials_with_wall_contact']} | {s['wall_contact_onsets']} | "
            f"{_num(s['latency_ms_p50'], 1)} / {_num(s['latency_ms_p99'], 1)} | {endings} |"
        )
    lines += [
        "",
        "## Trials",
        "",
        "| Task | Trial | Start seed | Result | Steps | End | Fallbacks | Wall contact (samples) | "
        "p50 / p99 (ms) | Start-up (s) | Wall (s) |",
        "|---|---:|---:|---|---:|---|---|---:|---:|---:|---:|",
    ]
    for r in result.records:
        fallbacks = ", ".join(f"{k} {v}" for k, v in r.fallbacks.items()) or "none"
        startup = "-" if math.isnan(r.startup_s) else f"{r.startup_s:.2f}"
        lines.append(
            f"| {r.task} | {r.trial} | {r.start_seed} | {'success' if r.success else 'failed'} | {r.steps} | "
            f"{r.end_reason.replace('|', '/')}{_voided(r.voided)} | {fallbacks} | {r.wall_contact_samples} | "
            f"{_num(r.latency_ms_p50, 1)} / {_num(r.latency_ms_p99, 1)} | {startup} | {r.wall_s:.1f} |"
        )
    lines += [
        "",
        "## Plots",
        "",
        f"![SR per task]({files.sr_png.name})",
        "",
        f"![Target-centre trajectories]({files.trajectories_png.name})",
        "",
        f"![Decision latency]({files.latency_png.name})",
        "",
    ]
    return "\n".join(lines)


def _voided(reasons: list[str]) -> str:
    if not reasons:
        return ""
    return " (redone after: " + "; ".join(r.split(";")[0].replace("|", "/") for r in reasons) + ")"


def _pct(value: float | None) -> float | None:
    return None if value is None else 100.0 * value


# ------------------------------------------------------------------------------------------- plots


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_sr(result: ClosedLoopResult, path: Path) -> None:
    """SR per task: ours (with the 95 % Wilson interval) and, hatched, the paper's rows."""
    plt = _pyplot()
    tasks = [t for t in TASKS if t in result.tasks]
    groups = [_label(result.backend) + " (this run)"] + [f"{r.model} {PAPER_MARK}" for r in PAPER_ROWS]
    width = 0.8 / len(groups)
    fig, ax = plt.subplots(figsize=(11, 4.5))
    for g, label in enumerate(groups):
        xs = [i - 0.4 + width * (g + 0.5) for i in range(len(tasks))]
        if g == 0:
            values = [100 * (result.sr(t) or 0.0) for t in tasks]
            intervals = [wilson_interval(result.successes(t), len(result.task_records(t))) for t in tasks]
            errors = [[v - 100 * lo for v, (lo, _) in zip(values, intervals, strict=True)],
                      [100 * hi - v for v, (_, hi) in zip(values, intervals, strict=True)]]  # fmt: skip
            ax.bar(xs, values, width, label=label, color="tab:blue", yerr=errors, capsize=3)
            for x, t, v in zip(xs, tasks, values, strict=True):
                ax.text(x, v + 2, f"{result.successes(t)}/{len(result.task_records(t))}", ha="center", fontsize=8)
        else:
            row = PAPER_ROWS[g - 1]
            values = [row.cells[t].sr_percent for t in tasks]
            ax.bar(xs, values, width, label=label, color=str(0.35 + 0.1 * g), hatch="//", edgecolor="white")
    ax.set_xticks(range(len(tasks)), [TASK_TITLES[t] for t in tasks])
    ax.set_ylabel("SR (%)")
    ax.set_ylim(0, 115)
    ax.set_title(f"Success rate per task ({PAPER_MARK} {NOT_COMPARABLE})", fontsize=9)
    fig.legend(fontsize=7, ncol=4, loc="lower center")
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectories(result: ClosedLoopResult, path: Path) -> None:
    """Per task, the target's box centre in the image over each trial (green: success, red: failure)."""
    plt = _pyplot()
    tasks = [t for t in TASKS if t in result.tasks]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.6), squeeze=False)
    targets = {"entry": "papilla", "lumen": "lumen", "calculus": "calculus"}
    for ax, task in zip(axes[0], tasks, strict=True):
        for r in result.task_records(task):
            points = [(p.x, p.y) for p in r.trajectory if p.x is not None and p.y is not None]
            if not points:
                continue
            xs, ys = zip(*points, strict=True)
            colour = "tab:green" if r.success else "tab:red"
            ax.plot(xs, ys, "-", color=colour, alpha=0.6, linewidth=1)
            ax.plot(xs[0], ys[0], "o", color=colour, markersize=4)
            ax.plot(xs[-1], ys[-1], "x", color=colour, markersize=5)
        ax.axhline(0.5, color="grey", linewidth=0.5)
        ax.axvline(0.5, color="grey", linewidth=0.5)
        ax.set_xlim(0, 1)
        ax.set_ylim(1, 0)  # image coordinates: y down
        ax.set_aspect(0.75)
        ax.set_title(f"{TASK_TITLES[task]}: {targets[task]} centre", fontsize=9)
        ax.set_xlabel("x (normalised)")
    axes[0][0].set_ylabel("y (normalised, down)")
    fig.suptitle("Target-centre trajectories from the simulator's ground truth (o start, x end)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_latency(result: ClosedLoopResult, path: Path) -> None:
    """Histogram of the decision latency of every decided step, per task, with the deadline."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.6))
    series = [(TASK_TITLES[t], result.latencies_ms(t)) for t in TASKS if t in result.tasks]
    values = [v for _, vs in series for v in vs]
    deadline_ms = result.deadline_s * 1000
    if values:
        top = max(max(values), deadline_ms) * 1.05
        bins = [top * i / 40 for i in range(41)]
        ax.hist([vs for _, vs in series], bins=bins, stacked=True, label=[name for name, _ in series])
    ax.axvline(deadline_ms, color="tab:red", linestyle="--", label=f"deadline {deadline_ms:.0f} ms")
    from services.stats import percentile

    for q, style in ((50, ":"), (99, "-.")):
        value = percentile(values, q)
        if value is not None:
            ax.axvline(value, color="black", linestyle=style, linewidth=1, label=f"p{q} {value:.1f} ms")
    ax.set_xlabel("decision latency (ms), edge request → decision")
    ax.set_ylabel("steps")
    ax.set_title(f"Decision latency, {_label(result.backend)} ({len(values)} decisions)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ the CLI


def run_eval(
    backend: str = "reference",
    backend_args: Sequence[str] = (),
    tasks: Sequence[str] = TASKS,
    trials: int = PAPER_TRIALS_PER_TASK,
    max_steps: int = PAPER_MAX_STEPS,
    seed: int = 0,
    step_hz: float = 4.0,
    out: Path = Path("artifacts/eval"),
    offline: Mapping[str, Any] | None = None,
    **closed_loop_options: Any,
) -> tuple[ClosedLoopResult, ReportFiles]:
    """Closed loop (``evaluation.closed_loop.run_closed_loop``) and the report of it."""
    from evaluation.closed_loop import run_closed_loop

    figures = parse_offline(offline)  # refuse bad offline figures before an hour of trials
    result = run_closed_loop(
        backend, list(backend_args), tasks, trials, max_steps, seed, step_hz, out, **closed_loop_options
    )
    return result, write_report(result, out, figures)


def _edge_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``key=value`` pairs; values read as TOML (numbers, booleans, strings in quotes), else as text."""
    import tomllib

    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise typer.BadParameter(f"--edge-set expects key=value, got {item!r}")
        try:
            out[key.strip()] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = raw
    return out


def _offline_figures(
    backend: str, model: str | None, adapter: str | None, dataset: Path, limit: int | None
) -> dict[str, dict[str, float]]:
    """mIoU and PR of ``backend`` on the dataset's test split, in-process (the same backend class the
    server loads), as the Table 1 cells."""
    from evaluation.metrics import evaluate_backend, table1_figures
    from model_server.backends.base import BackendError, create_backend

    options: dict[str, object] = {"model_dir": model} if model else {}
    if adapter:
        options["adapter_dir"] = adapter
    try:
        chosen = create_backend(backend, **options)
        chosen.load()
        scores = evaluate_backend(chosen, dataset, split="test", limit=limit)
    except (BackendError, TypeError, OSError, ValueError) as exc:
        typer.echo(f"error: offline scoring on {dataset}: {exc}", err=True)
        raise typer.Exit(1) from exc
    return table1_figures(scores)


def eval_command(
    backend: Annotated[str, typer.Option(help="Model server backend: reference, qwen-vl, il-cnn …")] = "reference",
    model: Annotated[str | None, typer.Option(help="Checkpoint directory (passed to bilivla serve --model).")] = None,
    adapter: Annotated[str | None, typer.Option(help="LoRA adapter directory (bilivla serve --adapter).")] = None,
    serve_arg: Annotated[
        list[str] | None,
        typer.Option(
            "--serve-arg", help="Extra argument for bilivla serve, repeatable; write --serve-arg=--set for a dash."
        ),
    ] = None,
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks: entry, lumen, calculus.")] = "entry,lumen,calculus",
    trials: Annotated[int, typer.Option(help="Trials per task (the paper: 11).")] = PAPER_TRIALS_PER_TASK,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step budget per trial (the paper: 50).")] = 50,
    seed: Annotated[int, typer.Option(help="Seed of the phantom and of every trial's start pose.")] = 0,
    step_hz: Annotated[float, typer.Option("--step-hz", help="Decision rate, Hz (the paper runs at 2 Hz).")] = 4.0,
    deadline: Annotated[
        float | None, typer.Option(help="Decision deadline, s (default min(0.25, 0.6 / step-hz)).")
    ] = None,
    vary_anatomy: Annotated[
        bool, typer.Option("--vary-anatomy", help="A new phantom per trial (default: one, like the paper).")
    ] = False,
    infra_retries: Annotated[
        int,
        typer.Option(
            "--infra-retries", help="Redo a trial lost to infrastructure (edge start, stale camera) this often."
        ),
    ] = 0,
    edge_set: Annotated[
        list[str] | None,
        typer.Option("--edge-set", help="Override an edge config key in every trial: --edge-set camera.fps=15."),
    ] = None,
    offline: Annotated[
        Path | None, typer.Option(help="JSON of offline figures: {task: {miou, pr}} with pr in [0, 1].")
    ] = None,
    dataset: Annotated[
        Path | None,
        typer.Option(
            help="Dataset of `bilivla data generate`: score mIoU and PR of the same backend on its test split."
        ),
    ] = None,
    limit: Annotated[int | None, typer.Option(help="With --dataset: score only the first N test frames.")] = None,
    out: Annotated[Path, typer.Option(help="Folder for results.json, report.md, the plots and logs.")] = Path(
        "artifacts/eval"
    ),
) -> None:
    """Closed-loop SR like the paper's Sec. V on the simulated phantom, and its Table 1 beside the paper's."""
    figures = json.loads(offline.read_text()) if offline is not None else None
    if dataset is not None:
        if figures is not None:
            typer.echo("error: give --offline or --dataset, not both", err=True)
            raise typer.Exit(2)
        figures = _offline_figures(backend, model, adapter, dataset, limit)
    serve = [*(["--model", model] if model else []), *(["--adapter", adapter] if adapter else []), *(serve_arg or [])]
    if threading.current_thread() is threading.main_thread():
        # SIGTERM as Ctrl-C: the processes started for the run are stopped on the way out.
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    began = time.monotonic()
    try:
        result, files = run_eval(
            backend,
            serve,
            [t.strip() for t in tasks.split(",") if t.strip()],
            trials,
            max_steps,
            seed,
            step_hz,
            out,
            figures,
            deadline_s=deadline,
            vary_anatomy=vary_anatomy,
            edge_overrides=_edge_overrides(edge_set or []),
            infra_retries=infra_retries,
            progress=True,
        )
    except (ValueError, RuntimeError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo("")
    typer.echo(format_table(table_rows(result, figures), markdown=False))
    typer.echo(f"\n{len(result.records)} trials in {time.monotonic() - began:.0f} s; report: {files.report_md}")
    infra = sum(r.infrastructure for r in result.records)
    if infra:
        typer.echo(f"error: {infra} trial(s) failed for infrastructure reasons: see {files.report_md}", err=True)
        raise typer.Exit(1)
