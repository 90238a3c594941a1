"""The paper's Table 1 for an evaluated backend, beside baselines and the paper's rows; plots; ``bilivla eval``.

``write_report(result, out, offline=None, *, source=None, others=())`` writes, under ``out``:

* ``results.json``: every trial record, the per-task summary, the offline figures given and where
  they come from (``source``: dataset, split, frames per task), the table rows and the paper's rows
  with the ``.tex`` lines they come from; ``rows`` holds every evaluated row (ours and ``others``:
  the baselines and rows of earlier runs) with its own records and summary;
* ``report.md``: the Table 1-shaped table (our row first, then the others, then the paper's rows,
  each marked "reported by the paper on their physical phantom, not comparable 1:1"), what stands
  behind each row (dataset and test frames of mIoU / PR, step rate, phantom difficulty), per-task
  details (SR with its 95 % Wilson interval, steps, fallbacks, wall contacts, latency) and one line
  per trial;
* ``sr_by_task.png``, ``trajectories.png`` (the task target's box centre per trial, from the
  simulator's ground truth) and ``latency_hist.png`` (matplotlib, Agg).

mIoU and PR are offline figures (the paper computes them on a held-out test set); they are taken as
input, ``{"entry": {"miou": 0.91, "pr": 0.88}, …, "total": {…}}`` with PR as a fraction in [0, 1],
and shown as "-" where not given. Our total SR is all successes / all trials (for 11 trials per task
the mean of the task SRs, as the paper's own totals are where they add up).

Baselines (``model_server.backends.base.BASELINES``) run beside every evaluation on the same seeds,
each through its own model server: the ``oracle`` (the rule on the simulator's ground truth: an
upper bound, evaluation only; it has no offline figures, the labels being its own decisions),
``always-forward`` and ``majority`` (a dataset's per-task majority action; only with ``--dataset``).
The step rate is the paper's 2 Hz by default; another one is flagged in the report.

``eval_command`` is the ``bilivla eval`` command (a typer signature); nothing heavy is imported at
module level, so ``apps.cli`` may import it on the edge extra.
"""

from __future__ import annotations

import json
import logging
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
    from model_server.backends.base import Backend

log = logging.getLogger("bilivla.eval")

TASK_TITLES = {"entry": "Entry Navigation", "lumen": "Lumen Traversal", "calculus": "Calculus Localization"}
PAPER_MARK = "†"
PAPER_STEP_HZ = 2.0  # the paper's closed-loop decision rate (Sec. V-B)
ORACLE_NOTE = "no offline figures: the dataset's labels are the oracle's own decisions"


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


@dataclass
class Evaluated:
    """One evaluated row: its closed-loop result and, where scored on a dataset, its offline figures
    and where they come from (``source``: ``dataset``, ``split``, ``frames`` per column; or ``note``)."""

    result: ClosedLoopResult
    label: str
    offline: dict[str, dict[str, float]]
    source: dict[str, Any] | None = None
    baseline: bool = False

    def row(self) -> TableRow:
        return our_row(self.result, self.offline, self.label)

    def to_json(self) -> dict[str, Any]:
        from evaluation.closed_loop import summarise

        return {
            "label": self.label,
            "backend": self.result.backend,
            "backend_args": self.result.backend_args,
            "baseline": self.baseline,
            "offline": self.offline,
            "offline_source": self.source,
            "summary": summarise(self.result),
            "closed_loop": self.result.to_json(),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Evaluated:
        from evaluation.closed_loop import ClosedLoopResult

        return cls(
            ClosedLoopResult.from_json(data["closed_loop"]),
            str(data["label"]),
            parse_offline(data.get("offline")),
            data.get("offline_source"),
            bool(data.get("baseline", False)),
        )


def offline_source(scores: Mapping[str, Any]) -> dict[str, Any]:
    """Where ``evaluate_backend`` scores come from: dataset, split and frames per column."""
    frames = {name: int(row["frames"]) for name, row in scores["tasks"].items()}
    frames["total"] = int(scores["total"]["frames"])
    return {"dataset": str(scores.get("dataset", "")), "split": str(scores.get("split", "")), "frames": frames}


PROTOCOL_FIELDS = ("tasks", "trials", "max_steps", "seed", "step_hz", "vary_anatomy", "difficulty")


def protocol(result: ClosedLoopResult) -> dict[str, Any]:
    """What rows must share to stand in one table: the seeds, trials, steps, rate and phantom."""
    return {name: getattr(result, name) for name in PROTOCOL_FIELDS}


def load_beside(paths: Sequence[Path], expected: Mapping[str, Any] | None = None) -> list[Evaluated]:
    """Rows of earlier runs (their ``results.json``) to stand beside this one. Raises ``ValueError``
    when one was run under another protocol (``PROTOCOL_FIELDS``) than ``expected`` (or than the
    first row)."""
    from evaluation.closed_loop import ClosedLoopResult

    rows: list[Evaluated] = []
    for path in paths:
        data = json.loads(Path(path).read_text())
        found = [Evaluated.from_json(r) for r in data.get("rows", [])]
        if not found:  # a report from before rows existed: its one result
            found = [
                Evaluated(
                    ClosedLoopResult.from_json(data["closed_loop"]),
                    _label(data["closed_loop"]["backend"]),
                    parse_offline(data.get("offline")),
                )
            ]
        rows += found
    reference = dict(expected) if expected is not None else (protocol(rows[0].result) if rows else None)
    for row in rows:
        if protocol(row.result) != reference:
            raise ValueError(
                f"row {row.label!r} ran under another protocol: {protocol(row.result)} (this one: {reference}); "
                "rows stand beside each other only on the same seeds, trials, steps, rate and difficulty"
            )
    return rows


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
    result: ClosedLoopResult,
    out: Path,
    offline: Mapping[str, Any] | None = None,
    model: str | None = None,
    *,
    source: Mapping[str, Any] | None = None,
    others: Sequence[Evaluated] = (),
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
    ours = Evaluated(result, model or _label(result.backend), figures, dict(source) if source else None)
    evaluated = [ours, *others]
    rows = [e.row() for e in evaluated] + paper_rows()
    summary = summarise(result)
    payload = {
        "protocol": protocol(result),
        "closed_loop": result.to_json(),
        "summary": summary,
        "offline": figures,
        "offline_source": ours.source,
        "rows": [e.to_json() for e in evaluated],
        "table": [_row_json(r) for r in rows],
        "paper_note": NOT_COMPARABLE,
    }
    files.results_json.write_text(json.dumps(payload, indent=1, allow_nan=False))
    plot_sr(result, files.sr_png, others)
    plot_trajectories(result, files.trajectories_png)
    plot_latency(result, files.latency_png)
    files.report_md.write_text(_markdown(result, rows, summary, files, evaluated))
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


def _markdown(
    result: ClosedLoopResult,
    rows: list[TableRow],
    summary: dict[str, Any],
    files: ReportFiles,
    evaluated: Sequence[Evaluated] = (),
) -> str:
    paper_protocol = result.trials == PAPER_TRIALS_PER_TASK and result.max_steps == PAPER_MAX_STEPS
    lines = [
        f"# Closed-loop evaluation: {_label(result.backend)}",
        "",
        f"Simulated phantom (difficulty `{result.difficulty}`) through the deployed stack (Zenoh router, model "
        f"server `--backend {result.backend}`"
        + (f" {' '.join(result.backend_args)}" if result.backend_args else "")
        + ", one edge process per trial on simulated CANopen drives). "
        f"{result.trials} trials per task, at most {result.max_steps} steps, seed {result.seed}, "
        f"{result.step_hz:g} Hz, decision deadline {result.deadline_s * 1000:.0f} ms, "
        f"{'a new anatomy per trial' if result.vary_anatomy else f'one phantom (seed {result.seed}) for all trials'}; "
        f"wall time {result.wall_s:.0f} s.",
        "",
    ]
    if result.step_hz != PAPER_STEP_HZ:
        lines += [f"**Step rate {result.step_hz:g} Hz, not the paper's {PAPER_STEP_HZ:g} Hz.**", ""]
    if not paper_protocol:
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
    ]
    if evaluated:
        lines += _provenance(evaluated)
    if len(evaluated) > 1:
        lines += _rows_detail(evaluated)
    lines += [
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


def _provenance(evaluated: Sequence[Evaluated]) -> list[str]:
    """What stands behind each row: dataset and test frames of mIoU / PR, rate, difficulty, seeds."""
    lines = [
        "## What stands behind each row",
        "",
        "| Row | mIoU / PR from | Test frames (entry / lumen / calculus / total) | Step rate | Difficulty | "
        "Trials × steps | Seed |",
        "|---|---|---:|---:|---|---:|---:|",
    ]
    for e in evaluated:
        r, source = e.result, e.source or {}
        if "dataset" in source:
            frames = source.get("frames", {})
            where = f"`{source['dataset']}` ({source.get('split', 'test')} split)"
            counts = " / ".join(str(frames.get(c, "-")) for c in COLUMNS)
        else:
            where, counts = source.get("note", "not scored (no --dataset)"), "-"
        rate = f"{r.step_hz:g} Hz" + ("" if r.step_hz == PAPER_STEP_HZ else " (not the paper's 2 Hz)")
        lines.append(
            f"| {e.label} | {where} | {counts} | {rate} | {r.difficulty} | {r.trials} × {r.max_steps} | {r.seed} |"
        )
    settings = {(f"{e.result.deadline_s * 1000:.0f} ms", json.dumps(e.result.edge_overrides)) for e in evaluated}
    lines += [
        "",
        "Decision deadline and edge settings of the trials: "
        + "; ".join(f"{deadline}, {overrides}" for deadline, overrides in sorted(settings))
        + ".",
    ]
    return [*lines, ""]


def _rows_detail(evaluated: Sequence[Evaluated]) -> list[str]:
    """Every row's closed loop at a glance: successes per task, how trials ended, wall contacts."""
    from evaluation.closed_loop import summarise

    lines = [
        "## Every row's closed loop",
        "",
        "| Row | Entry | Lumen | Calculus | Total | Endings | Trials with wall contact | Fallbacks |",
        "|---|---:|---:|---:|---:|---|---:|---|",
    ]
    for e in evaluated:
        s = summarise(e.result)
        cells = [f"{s[t]['successes']}/{s[t]['trials']}" if t in s else "-" for t in (*TASKS, "total")]
        endings = ", ".join(f"{k} {v}" for k, v in sorted(s["total"]["end_reasons"].items()))
        fallbacks = ", ".join(f"{k} {v}" for k, v in s["total"]["fallbacks"].items()) or "none"
        lines.append(
            f"| {e.label} | {' | '.join(cells)} | {endings} | {s['total']['trials_with_wall_contact']} | {fallbacks} |"
        )
    return [*lines, ""]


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


def plot_sr(result: ClosedLoopResult, path: Path, others: Sequence[Evaluated] = ()) -> None:
    """SR per task: ours and the other rows (with the 95 % Wilson interval) and, hatched, the paper's."""
    plt = _pyplot()
    tasks = [t for t in TASKS if t in result.tasks]
    ran = [(_label(result.backend) + " (this run)", result), *((e.label, e.result) for e in others)]
    groups = [label for label, _ in ran] + [f"{r.model} {PAPER_MARK}" for r in PAPER_ROWS]
    width = 0.8 / len(groups)
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
    fig, ax = plt.subplots(figsize=(11, 4.5))
    for g, label in enumerate(groups):
        xs = [i - 0.4 + width * (g + 0.5) for i in range(len(tasks))]
        if g < len(ran):
            run = ran[g][1]
            values = [100 * (run.sr(t) or 0.0) for t in tasks]
            intervals = [wilson_interval(run.successes(t), len(run.task_records(t))) for t in tasks]
            errors = [[v - 100 * lo for v, (lo, _) in zip(values, intervals, strict=True)],
                      [100 * hi - v for v, (_, hi) in zip(values, intervals, strict=True)]]  # fmt: skip
            ax.bar(xs, values, width, label=label, color=colours[g % len(colours)], yerr=errors, capsize=3)
            for x, t, v in zip(xs, tasks, values, strict=True):
                ax.text(x, v + 2, f"{run.successes(t)}/{len(run.task_records(t))}", ha="center", fontsize=7)
        else:
            row = PAPER_ROWS[g - len(ran)]
            values = [row.cells[t].sr_percent for t in tasks]
            grey = str(min(0.85, 0.35 + 0.08 * (g - len(ran))))
            ax.bar(xs, values, width, label=label, color=grey, hatch="//", edgecolor="white")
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
    step_hz: float = PAPER_STEP_HZ,
    out: Path = Path("artifacts/eval"),
    offline: Mapping[str, Any] | None = None,
    *,
    source: Mapping[str, Any] | None = None,
    baselines: Sequence[str] = (),
    dataset: Path | None = None,
    limit: int | None = None,
    beside: Sequence[Evaluated] = (),
    progress: bool = False,
    **closed_loop_options: Any,
) -> tuple[ClosedLoopResult, ReportFiles, list[Evaluated]]:
    """Closed loop of ``backend`` (``evaluation.closed_loop.run_closed_loop``), then of each of
    ``baselines`` on the same seeds (under ``out/baselines/<name>``; ``majority`` needs ``dataset``, from
    which it takes its actions and on whose test split the constant baselines are scored), and the
    report of all of them with ``beside`` (rows of earlier runs). Returns our result, the report's
    files and the other rows."""
    from evaluation.closed_loop import run_closed_loop

    figures = parse_offline(offline)  # refuse bad offline figures before an hour of trials
    options = {"progress": progress, **closed_loop_options}
    result = run_closed_loop(backend, list(backend_args), tasks, trials, max_steps, seed, step_hz, out, **options)
    others: list[Evaluated] = []
    for name in baselines:
        if name == backend:
            continue
        args = ["--model", str(dataset)] if name == "majority" and dataset is not None else []
        if name == "majority" and dataset is None:
            log.warning("the majority baseline needs --dataset (its actions come from one): not run")
            continue
        if progress:
            print(f"baseline {name} …", flush=True)
        # Each baseline's router on a free port: the evaluated run's, just closed, may still hold its own.
        free = {**options, "router_port": 0}
        run = run_closed_loop(name, args, tasks, trials, max_steps, seed, step_hz, out / "baselines" / name, **free)
        others.append(_baseline_row(name, run, dataset, limit))
    others += list(beside)
    return result, write_report(result, out, figures, source=source, others=others), others


def _baseline_row(name: str, run: ClosedLoopResult, dataset: Path | None, limit: int | None) -> Evaluated:
    """A baseline's row; the constant ones scored offline on ``dataset`` (in-process, as served)."""
    if name == "oracle" or dataset is None:
        note = ORACLE_NOTE if name == "oracle" else "not scored (no --dataset)"
        return Evaluated(run, _label(name), {}, {"note": note}, baseline=True)
    from evaluation.metrics import evaluate_backend, table1_figures
    from model_server.backends.base import create_backend

    backend = create_backend(name, **({"dataset": str(dataset)} if name == "majority" else {}))
    scores = evaluate_backend(backend, dataset, split="test", limit=limit)
    return Evaluated(run, _label(name), table1_figures(scores), offline_source(scores), baseline=True)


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


def _served_version(serve_args: Sequence[str]) -> tuple[str | None, str | None]:
    """The ``--registry`` and ``--version`` among the arguments for ``bilivla serve`` (either spelling:
    ``--registry R`` or ``--registry=R``; also ``--set registry=R``)."""
    import argparse

    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--registry")
    parser.add_argument("--version")
    parser.add_argument("--set", action="append", default=[])
    known, _ = parser.parse_known_args(list(serve_args))
    settings = dict(item.partition("=")[::2] for item in known.set)
    return known.registry or settings.get("registry"), known.version or settings.get("version")


def _offline_figures(
    backend: str,
    model: str | None,
    adapter: str | None,
    dataset: Path,
    limit: int | None,
    serve_args: Sequence[str] = (),
) -> tuple[dict[str, dict[str, float]], dict[str, Any]]:
    """mIoU and PR of what the server will serve on the dataset's test split, in-process (the same
    backend class the server loads; a registry version verified and built as the server builds it),
    as the Table 1 cells, and where they come from (``offline_source``)."""
    from evaluation.metrics import evaluate_backend, table1_figures
    from model_server.backends.base import BackendError, create_backend

    registry, version = _served_version(serve_args)
    chosen: Backend
    try:
        if version:
            from model_server.models import open_version
            from model_server.registry import Registry, RegistryError

            if not registry:
                raise ValueError(f"--version {version} needs --serve-arg=--registry=DIR (where the version is packed)")
            try:
                chosen = open_version(Registry(Path(registry)), version)
            except RegistryError as exc:
                raise ValueError(str(exc)) from exc
        else:
            options: dict[str, object] = {"model_dir": model} if model else {}
            if adapter:
                options["adapter_dir"] = adapter
            chosen = create_backend(backend, **options)
        chosen.load()
        scores = evaluate_backend(chosen, dataset, split="test", limit=limit)
    except (BackendError, TypeError, OSError, ValueError) as exc:
        typer.echo(f"error: offline scoring on {dataset}: {exc}", err=True)
        raise typer.Exit(1) from exc
    return table1_figures(scores), offline_source(scores)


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
    seed: Annotated[int, typer.Option(help="Seed of the phantoms and of every trial's start pose.")] = 0,
    step_hz: Annotated[
        float, typer.Option("--step-hz", help="Decision rate, Hz (the paper's 2 Hz; another is flagged).")
    ] = PAPER_STEP_HZ,
    deadline: Annotated[
        float | None, typer.Option(help="Decision deadline, s (default min(0.25, 0.6 / step-hz)).")
    ] = None,
    difficulty: Annotated[
        str, typer.Option(help="Phantom difficulty preset: easy, default (the evaluation's) or hard.")
    ] = "default",
    vary_anatomy: Annotated[
        bool,
        typer.Option(
            "--vary-anatomy/--one-anatomy", help="A new phantom per trial (default), or one for all, like the paper's."
        ),
    ] = True,
    baselines: Annotated[
        bool,
        typer.Option(
            "--baselines/--no-baselines", help="Run the oracle, always-forward and majority (with --dataset) beside."
        ),
    ] = True,
    beside: Annotated[
        list[Path] | None,
        typer.Option("--beside", help="results.json of an earlier run (same protocol) whose rows stand beside."),
    ] = None,
    router_port: Annotated[
        int,
        typer.Option(
            "--router-port",
            help="Router port on 127.0.0.1 of the evaluated run (0: a free one; refused if taken); "
            "the baselines take free ones.",
        ),
    ] = 0,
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
    """Closed-loop SR like the paper's Sec. V on the simulated phantom, beside baselines and the paper's Table 1."""
    from model_server.backends.base import BASELINES
    from services.domain import Stage

    figures = json.loads(offline.read_text()) if offline is not None else None
    source: dict[str, Any] | None = {"note": f"given in {offline}"} if offline is not None else None
    serve = [*(["--model", model] if model else []), *(["--adapter", adapter] if adapter else []), *(serve_arg or [])]
    if dataset is not None:
        if figures is not None:
            typer.echo("error: give --offline or --dataset, not both", err=True)
            raise typer.Exit(2)
        if backend == "oracle":
            source = {"note": ORACLE_NOTE}
        else:
            figures, source = _offline_figures(backend, model, adapter, dataset, limit, serve)
    try:
        task_list = [Stage.parse(t.strip()).value for t in tasks.split(",") if t.strip()]
    except ValueError as exc:
        typer.echo(f"error: --tasks: {exc}", err=True)
        raise typer.Exit(2) from exc
    wanted = dict(
        zip(PROTOCOL_FIELDS, (task_list, trials, max_steps, seed, step_hz, vary_anatomy, difficulty), strict=True)
    )
    try:
        earlier = load_beside(beside or [], wanted)
    except (OSError, KeyError, ValueError) as exc:
        typer.echo(f"error: --beside: {exc}", err=True)
        raise typer.Exit(2) from exc
    if threading.current_thread() is threading.main_thread():
        # SIGTERM as Ctrl-C: the processes started for the run are stopped on the way out. SIGINT is set
        # too: Python installs its Ctrl-C handler only when SIGINT was not ignored at start, and a
        # process started in the background of a non-interactive shell inherits it ignored (CI at stop
        # 22: the run went on through two more trials after Ctrl-C, test_ctrl_c_stops_every_process).
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    began = time.monotonic()
    try:
        result, files, others = run_eval(
            backend,
            serve,
            task_list,
            trials,
            max_steps,
            seed,
            step_hz,
            out,
            figures,
            source=source,
            baselines=BASELINES if baselines else (),
            dataset=dataset,
            limit=limit,
            beside=earlier,
            deadline_s=deadline,
            vary_anatomy=vary_anatomy,
            difficulty=difficulty,
            router_port=router_port,
            edge_overrides=_edge_overrides(edge_set or []),
            infra_retries=infra_retries,
            progress=True,
        )
    except (ValueError, RuntimeError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo("")
    rows = [Evaluated(result, _label(result.backend), parse_offline(figures)).row()]
    rows += [e.row() for e in others] + paper_rows()
    typer.echo(format_table(rows, markdown=False))
    runs = [result, *(e.result for e in others if e.baseline)]
    typer.echo(
        f"\n{sum(len(r.records) for r in runs)} trials in {time.monotonic() - began:.0f} s; report: {files.report_md}"
    )
    infra = sum(r.infrastructure for run in runs for r in run.records)
    if infra:
        typer.echo(f"error: {infra} trial(s) failed for infrastructure reasons: see {files.report_md}", err=True)
        raise typer.Exit(1)
