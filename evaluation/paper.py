"""The paper's Table 1 (Sec. V-C), transcribed from /work/shared/paper/bilivla-paper.tex.

Every row keeps the line of the ``.tex`` it comes from. The numbers are as printed, with one
spelling fixed: EndoVLA's entry-navigation SR is printed ``51,69`` (a comma for the decimal point,
line 310) and is transcribed as 51.69.

What the paper measured (line 329): mIoU and PR on a held-out test set (offline); SR on their
physical phantom, each task 11 trials of at most 50 steps from a random start pose near the papilla.
None of it was measured on this project's simulated phantom: these rows are for orientation only and
are never comparable 1:1 with a simulated run.

Facts about the table worth knowing when reading it beside ours (checked by ``tests``, not fixed
here): with 11 trials an SR can only be k/11 (0, 9.09, …, 100 %); the IL, BiliVLA and ablation rows
are, but Qwen3-VL's and EndoVLA's per-task SRs (e.g. 43.28, 51.69) are not, and their total SRs are
not the mean of their task SRs (Qwen3-VL: mean 53.84 vs 51.82 printed; EndoVLA: 60.97 vs 58.86).
The total mIoU and PR are not the unweighted mean of the tasks' for any row (e.g. ours: mean mIoU
0.9536 vs 0.9625 printed), presumably weighted by test-set size, which the paper does not give.
"""

from __future__ import annotations

from dataclasses import dataclass

PAPER_TEX = "/work/shared/paper/bilivla-paper.tex"
# Line of the protocol sentence: 11 trials per task, at most 50 steps.
PROTOCOL_LINE = 329
PAPER_TRIALS_PER_TASK = 11
PAPER_MAX_STEPS = 50
TASKS = ("entry", "lumen", "calculus")
COLUMNS = (*TASKS, "total")
NOT_COMPARABLE = "reported by the paper on their physical phantom, not comparable 1:1"


@dataclass(frozen=True, slots=True)
class Cell:
    """One task's (or the total's) figures: mIoU in [0, 1], PR and SR in percent, as printed."""

    miou: float
    pr_percent: float
    sr_percent: float


@dataclass(frozen=True, slots=True)
class PaperRow:
    model: str
    cells: dict[str, Cell]  # keys: COLUMNS
    tex_lines: tuple[int, ...]
    note: str = ""


def _row(model: str, lines: tuple[int, ...], *cells: tuple[float, float, float], note: str = "") -> PaperRow:
    assert len(cells) == len(COLUMNS), model
    return PaperRow(model, {column: Cell(*cell) for column, cell in zip(COLUMNS, cells, strict=True)}, lines, note)


# Per row: (mIoU, PR %, SR %) for entry navigation, lumen traversal, calculus localisation, total.
PAPER_ROWS: tuple[PaperRow, ...] = (
    _row(
        "Imitation Learning",
        (308,),
        (0.7315, 74.17, 27.27),
        (0.7151, 76.92, 54.55),
        (0.7894, 78.80, 45.45),
        (0.7657, 77.31, 42.42),
    ),
    _row(
        "Qwen3-VL",
        (309,),
        (0.7595, 81.77, 43.28),
        (0.7352, 81.92, 64.83),
        (0.8465, 80.60, 53.42),
        (0.8117, 81.14, 51.82),
    ),
    _row(
        "EndoVLA",
        (310,),
        (0.8189, 84.49, 51.69),
        (0.8124, 84.62, 71.29),
        (0.8537, 84.26, 59.93),
        (0.8406, 84.44, 58.86),
        note="entry SR printed as '51,69'",
    ),
    _row(
        "BiliVLA (w/o GRPO)",
        (311,),
        (0.8832, 86.57, 54.55),
        (0.9480, 87.50, 72.73),
        (0.9782, 90.33, 63.64),
        (0.9488, 89.00, 63.64),
    ),
    _row(
        "BiliVLA (w/o Scene Aware)",
        (312, 313),
        (0.8980, 88.69, 63.64),
        (0.9477, 89.62, 81.82),
        (0.9798, 91.44, 72.73),
        (0.9430, 90.49, 72.73),
    ),
    _row(
        "BiliVLA (Ours)",
        (314, 315, 316, 317),
        (0.9162, 90.82, 72.73),
        (0.9630, 91.46, 100.00),
        (0.9816, 92.55, 81.82),
        (0.9625, 91.96, 84.85),
        note="printed as 'Ours'",
    ),
)


def paper_row(model: str) -> PaperRow:
    """The row named ``model`` (case-insensitive). Raises ``KeyError`` naming the rows there are."""
    for row in PAPER_ROWS:
        if row.model.lower() == model.lower():
            return row
    raise KeyError(f"no paper row {model!r}: there are {', '.join(r.model for r in PAPER_ROWS)}")
