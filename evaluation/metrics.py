"""Offline metrics of Table 1 (paper Sec. V-C): mIoU of the boxes and the action precision rate PR.

The paper computes both "on a held-out test set" (bilivla-paper.tex line 329) and gives no formula
for PR; it names it the "action precision rate" and scores an action by exact agreement during RFT
(R_act = 1 iff a_pred = a_gt, eq. 9, line 245). IoU is its eq. 8. Here, as in the brief:

* ``PR`` = (frames whose predicted action equals the label) / frames, as a fraction in [0, 1]
  (the tables print it in percent like the paper);
* ``mIoU`` = mean over frames of IoU(predicted box, labelled box);
* a format failure (no parsable decision) counts as IoU 0 and a wrong action, and is counted;
* per task (entry, lumen, calculus: the record's ``stage``) and in total. ``total`` pools all frames
  (micro average); ``macro`` is the unweighted mean of the tasks present. Table 1's mIoU / PR totals
  are not the task means (its SR totals are); they fit a pooled mean over a test set of other task
  proportions than the dataset's: weights fitted to two rows' PR (≈ 29 / 9 / 63 %) give the other
  rows' PR totals within 0.1 point. That is an inference from the table, so both are reported.

Per action, the dict also has support / predicted / correct, precision and recall, and the confusion
counts (label → prediction, ``format-failure`` for a failure), to read what a PR is made of.

``evaluate_backend`` runs any ``Backend`` over a split of a dataset written by ``evaluation.dataset``
(``BackendError`` from the backend passes through: it means the backend cannot serve at all).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evaluation.dataset import load_records, read_image
from model_server.backends.base import Backend, BackendError, BackendRequest, BackendResult
from model_server.decision_schema import FormatFailure, ParsedDecision, parse_decision
from services.domain import Action, Box, Stage, Target

FORMAT_FAILURE = "format-failure"

Prediction = BackendResult | ParsedDecision | FormatFailure | str | None
"""What a model answered for one frame: a backend result, a parsed decision, the raw text (parsed
strictly with ``parse_decision``), or a failure / ``None`` (no answer), both format failures."""


def iou(a: Box, b: Box) -> float:
    """Intersection over union of two normalised boxes, in [0, 1].

    An empty box (w or h ≤ 0) or one with a non-finite value overlaps nothing: 0, also against itself.
    """
    for box in (a, b):
        values = (box.x, box.y, box.w, box.h)
        if not all(math.isfinite(v) for v in values) or box.w <= 0.0 or box.h <= 0.0:
            return 0.0
    return min(1.0, max(0.0, a.iou(b)))


@dataclass(frozen=True, slots=True)
class _Decision:
    target: Target
    box: Box
    action: Action


def as_decision(prediction: Prediction) -> _Decision | None:
    """The decision in ``prediction``, or None for a format failure."""
    if isinstance(prediction, str):
        prediction = parse_decision(prediction)
    if isinstance(prediction, ParsedDecision):
        return _Decision(prediction.target, prediction.box, prediction.action)
    if isinstance(prediction, BackendResult):
        if prediction.ok and None not in (prediction.target, prediction.box, prediction.action):
            assert prediction.target is not None and prediction.box is not None and prediction.action is not None
            return _Decision(prediction.target, prediction.box, prediction.action)
        return None
    return None


@dataclass
class _Tally:
    frames: int = 0
    iou_sum: float = 0.0
    correct_actions: int = 0
    correct_targets: int = 0
    format_failures: int = 0

    def as_dict(self) -> dict[str, Any]:
        n = self.frames
        return {
            "frames": n,
            "miou": self.iou_sum / n if n else None,
            "pr": self.correct_actions / n if n else None,
            "correct_actions": self.correct_actions,
            "target_accuracy": self.correct_targets / n if n else None,
            "format_failures": self.format_failures,
        }


@dataclass
class OfflineScores:
    """Accumulates (record, prediction) pairs; ``as_dict()`` gives the scores (module docstring)."""

    tasks: dict[Stage, _Tally] = field(default_factory=lambda: {stage: _Tally() for stage in Stage})
    total: _Tally = field(default_factory=_Tally)
    confusion: Counter[tuple[str, str]] = field(default_factory=Counter)

    def add(self, record: Mapping[str, Any], prediction: Prediction) -> None:
        """Score one frame. ``record`` needs ``stage``, ``target``, ``bbox`` [x, y, w, h] and ``action``;
        raises ``ValueError`` for a record that does not name a known stage, target or action."""
        stage = Stage.parse(str(record["stage"]))
        label_target, label_action = Target(record["target"]), Action(record["action"])
        label_box = Box(*(float(v) for v in record["bbox"]))
        decision = as_decision(prediction)
        for tally in (self.tasks[stage], self.total):
            tally.frames += 1
            if decision is None:
                tally.format_failures += 1
                continue
            tally.iou_sum += iou(decision.box, label_box)
            tally.correct_actions += decision.action is label_action
            tally.correct_targets += decision.target is label_target
        self.confusion[(label_action.value, decision.action.value if decision else FORMAT_FAILURE)] += 1

    def as_dict(self) -> dict[str, Any]:
        tasks = {stage.value: tally.as_dict() for stage, tally in self.tasks.items()}
        present = [t for t in tasks.values() if t["frames"]]
        macro = {key: sum(t[key] for t in present) / len(present) if present else None for key in ("miou", "pr")}
        return {
            "frames": self.total.frames,
            "tasks": tasks,
            "total": self.total.as_dict(),
            "macro": macro,
            "actions": self._per_action(),
            "confusion": {
                label: {pred: n for (lab, pred), n in sorted(self.confusion.items()) if lab == label}
                for label in sorted({lab for lab, _ in self.confusion})
            },
        }

    def _per_action(self) -> dict[str, dict[str, Any]]:
        rows: dict[str, dict[str, Any]] = {}
        for action in Action:
            support = sum(n for (lab, _), n in self.confusion.items() if lab == action.value)
            predicted = sum(n for (_, pred), n in self.confusion.items() if pred == action.value)
            correct = self.confusion[(action.value, action.value)]
            rows[action.value] = {
                "support": support,
                "predicted": predicted,
                "correct": correct,
                "precision": correct / predicted if predicted else None,
                "recall": correct / support if support else None,
            }
        return rows


def score_offline(records: Sequence[Mapping[str, Any]], predictions: Sequence[Prediction]) -> dict[str, Any]:
    """mIoU and PR of ``predictions`` against the labels of ``records`` (one prediction per record, in
    order), per task and in total; raises ``ValueError`` when the lengths differ."""
    if len(records) != len(predictions):
        raise ValueError(f"{len(records)} records but {len(predictions)} predictions: one per record")
    scores = OfflineScores()
    for record, prediction in zip(records, predictions, strict=True):
        scores.add(record, prediction)
    return scores.as_dict()


def table1_figures(scores: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """The mIoU / PR cells of Table 1 from ``score_offline`` / ``evaluate_backend`` scores:
    ``{"entry": {"miou": …, "pr": …}, "lumen": …, "calculus": …, "total": …}``, PR a fraction; a task
    without frames is left out (the form ``evaluation.report`` takes as ``offline``)."""
    columns = {**scores["tasks"], "total": scores["total"]}
    return {name: {"miou": row["miou"], "pr": row["pr"]} for name, row in columns.items() if row["frames"]}


def evaluate_backend(
    backend: Backend,
    dataset_dir: Path,
    split: str = "test",
    limit: int | None = None,
    batch_size: int = 4,
) -> dict[str, Any]:
    """Run ``backend`` (already loaded) on ``split`` of the dataset at ``dataset_dir`` and score it.

    Requests are the frames as stored (JPEG decoded to BGR), the record's stage and instruction, in
    batches of ``batch_size``; the first ``limit`` frames only when given. The result is
    ``score_offline``'s dict plus ``split``, ``model`` (name, version, digest), ``seconds`` and
    ``frames_per_s``. Raises ``FileNotFoundError`` for a missing split or image, ``ValueError`` for a
    bad ``batch_size`` / ``limit``, and ``BackendError`` when the backend cannot serve or answers a
    batch with the wrong number of results.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, not {batch_size}")
    if limit is not None and limit < 0:
        raise ValueError(f"limit must not be negative, not {limit}")
    records = load_records(dataset_dir, split)
    if limit is not None:
        records = records[:limit]
    scores = OfflineScores()
    started = time.perf_counter()
    for batch in _batches(records, batch_size):
        requests = [
            BackendRequest(read_image(dataset_dir, r), Stage.parse(r["stage"]), r["instruction"]) for r in batch
        ]
        results = backend.infer_batch(requests)
        if len(results) != len(requests):
            raise BackendError(f"backend {backend.name!r} answered {len(requests)} requests with {len(results)}")
        for record, result in zip(batch, results, strict=True):
            scores.add(record, result)
    seconds = time.perf_counter() - started
    info = backend.model
    return {
        "split": split,
        "dataset": str(dataset_dir),
        "model": {"backend": backend.name, "name": info.name, "version": info.version, "digest": info.digest},
        **scores.as_dict(),
        "seconds": seconds,
        "frames_per_s": len(records) / seconds if seconds > 0 else None,
    }


def _batches(records: Sequence[Mapping[str, Any]], size: int) -> Iterable[Sequence[Mapping[str, Any]]]:
    for start in range(0, len(records), size):
        yield records[start : start + size]


__all__ = [
    "FORMAT_FAILURE",
    "OfflineScores",
    "Prediction",
    "as_decision",
    "evaluate_backend",
    "iou",
    "score_offline",
    "table1_figures",
]
