"""The expert labeller (the paper's rule on constructed ground truth) and the offline metrics
(IoU, mIoU, PR) with hand-computed numbers, and ``evaluate_backend`` on a generated split."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from evaluation.dataset import generate, load_records
from evaluation.labeller import label
from evaluation.metrics import FORMAT_FAILURE, Prediction, evaluate_backend, iou, score_offline, table1_figures
from model_server.backends.base import Backend, BackendError, BackendRequest, BackendResult, ModelInfo, create_backend
from model_server.decision_schema import FormatFailure, format_decision
from services.decision_rule import centre_offset_px
from services.domain import WHOLE_IMAGE, Action, Box, Stage, Target
from sim.phantom import GroundTruth, Phantom

W, H = 640, 480


def truth(boxes: Mapping[Target, Box | None], wall_contact: bool = False) -> GroundTruth:
    return GroundTruth(
        boxes=dict(boxes),
        wall_contact=wall_contact,
        entry_reached=False,
        calculus_discovered=False,
        calculus_centred=False,
        region="duct",
        depth_mm=0.0,
        orifice_distance_mm=0.0,
        calculus_distance_mm=20.0,
    )


def box_at(dx_px: float, dy_px: float, side: float = 0.1) -> Box:
    """A square box whose centre is (dx, dy) pixels from the image centre (x right, y down)."""
    return Box(0.5 + dx_px / W - side / 2, 0.5 + dy_px / H - side / 2, side, side)


# --- labeller ------------------------------------------------------------------------------------


@pytest.mark.parametrize("stage", list(Stage))
def test_centred_target_is_forward(stage: Stage) -> None:
    got = label(truth({stage.target: box_at(10, -12)}), stage)
    assert got == (stage.target, box_at(10, -12), Action.FORWARD)


@pytest.mark.parametrize(
    ("dx", "dy", "expected"),
    [
        (120, 0, Action.RIGHT),
        (-120, 0, Action.LEFT),
        (0, -120, Action.UP),
        (0, 120, Action.DOWN),
        (100, -100, Action.RIGHT_UP),
        (-100, -100, Action.LEFT_UP),
        (100, 100, Action.RIGHT_DOWN),
        (-100, 100, Action.LEFT_DOWN),
        # Off the axes, eq. 3 decides with p_t(a) = p_t − 40 px · d(a):
        # (100, 15): right → (60, 15) 61.8 px, right-down → (60, −25) 65.0 px.
        (100, 15, Action.RIGHT),
        # (100, 30): right → (60, 30) 67.1 px, right-down → (60, −10) 60.8 px.
        (100, 30, Action.RIGHT_DOWN),
    ],
)
def test_off_centre_target_gets_the_bend_that_reduces_the_offset_most(dx: float, dy: float, expected: Action) -> None:
    for stage in Stage:
        target, box, action = label(truth({stage.target: box_at(dx, dy)}), stage)
        assert (target, box, action) == (stage.target, box_at(dx, dy), expected)
    bx, by = expected.bend_direction
    assert math.hypot(dx - 40 * bx, dy - 40 * by) < math.hypot(dx, dy), "the chosen bend reduces the offset"


def test_centred_close_calculus_is_stop_and_only_then() -> None:
    close, small = box_at(5, 5, side=0.25), box_at(5, 5, side=0.1)  # areas 0.0625 and 0.01 (stop from 0.04)
    assert label(truth({Target.CALCULUS: close}), Stage.CALCULUS_LOCALISATION)[2] is Action.STOP
    assert label(truth({Target.CALCULUS: small}), Stage.CALCULUS_LOCALISATION)[2] is Action.FORWARD
    assert label(truth({Target.CALCULUS: box_at(150, 0, 0.25)}), Stage.CALCULUS_LOCALISATION)[2] is Action.RIGHT
    # In lumen traversal the lumen is the target: a centred close calculus does not stop it.
    boxes = {Target.CALCULUS: close, Target.LUMEN: box_at(-150, 0)}
    assert label(truth(boxes), Stage.LUMEN_TRAVERSAL) == (Target.LUMEN, box_at(-150, 0), Action.LEFT)


@pytest.mark.parametrize("stage", list(Stage))
def test_wall_contact_is_backward_over_the_whole_image(stage: Stage) -> None:
    centred = {stage.target: box_at(0, 0, side=0.3), Target.WALL: WHOLE_IMAGE}
    assert label(truth(centred, wall_contact=True), stage) == (Target.WALL, Box(0.0, 0.0, 1.0, 1.0), Action.BACKWARD)


def test_invisible_target_is_backward_over_the_whole_image() -> None:
    assert label(truth({Target.PAPILLA: None}), Stage.ENTRY_NAVIGATION) == (
        Target.PAPILLA,
        WHOLE_IMAGE,
        Action.BACKWARD,
    )


def test_focus_region_boundary_is_44_px_inclusive() -> None:
    side = 0.125
    on = Box(0.5 - side / 2, 0.5 + 44 / H - side / 2, side, side)
    assert centre_offset_px(on, W, H) == (0.0, 44.0), "the construction is exactly on the boundary"
    assert label(truth({Target.LUMEN: on}), Stage.LUMEN_TRAVERSAL)[2] is Action.FORWARD
    beyond = Box(on.x, math.nextafter(on.y, 1.0), side, side)
    assert centre_offset_px(beyond, W, H)[1] > 44.0
    assert label(truth({Target.LUMEN: beyond}), Stage.LUMEN_TRAVERSAL)[2] is Action.DOWN
    # Diagonally the radius counts, not each axis: (31, 31) is 43.8 px, (32, 32) is 45.3 px.
    assert label(truth({Target.LUMEN: box_at(31, 31)}), Stage.LUMEN_TRAVERSAL)[2] is Action.FORWARD
    assert label(truth({Target.LUMEN: box_at(32, 32)}), Stage.LUMEN_TRAVERSAL)[2] is Action.RIGHT_DOWN
    # The radius is 44 px at the paper's 640×480, not a fraction of the frame.
    assert label(truth({Target.LUMEN: box_at(40, 0)}), Stage.LUMEN_TRAVERSAL, width=1280)[2] is Action.RIGHT


def test_label_of_a_rendered_frame_is_the_phantoms_own_rule() -> None:
    phantom = Phantom(3)  # the default difficulty: the evaluation's
    for stage in Stage:
        view = phantom.observe(phantom.start_joints(stage, np.random.default_rng(5)))
        rule = view.truth.label(stage)
        assert label(view.truth, stage) == (rule.target, rule.box, rule.action)


# --- IoU -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        (Box(0.1, 0.2, 0.3, 0.4), Box(0.1, 0.2, 0.3, 0.4), 1.0),  # identical
        (Box(0.0, 0.0, 0.2, 0.2), Box(0.5, 0.5, 0.2, 0.2), 0.0),  # disjoint
        (Box(0.0, 0.0, 0.5, 0.5), Box(0.5, 0.0, 0.5, 0.5), 0.0),  # touching edges
        (Box(0.0, 0.0, 1.0, 1.0), Box(0.25, 0.25, 0.5, 0.5), 0.25),  # full image vs a quarter
        (Box(0.0, 0.0, 1.0, 1.0), Box(0.0, 0.0, 1.0, 1.0), 1.0),  # full image with itself
        (Box(0.0, 0.0, 0.5, 0.5), Box(0.25, 0.0, 0.5, 0.5), 1 / 3),  # 0.125 / 0.375
        (Box(0.2, 0.2, 0.4, 0.4), Box(0.3, 0.3, 0.1, 0.1), 0.01 / 0.16),  # contained
        (Box(0.2, 0.2, 0.0, 0.4), Box(0.2, 0.2, 0.4, 0.4), 0.0),  # empty (w = 0)
        (Box(0.2, 0.2, 0.0, 0.0), Box(0.2, 0.2, 0.0, 0.0), 0.0),  # empty with itself
        (Box(0.2, 0.2, -0.1, 0.4), Box(0.0, 0.0, 1.0, 1.0), 0.0),  # negative width
        (Box(math.nan, 0.2, 0.1, 0.1), Box(0.0, 0.0, 1.0, 1.0), 0.0),  # not finite
    ],
)
def test_iou(a: Box, b: Box, expected: float) -> None:
    assert iou(a, b) == pytest.approx(expected, abs=1e-12)
    assert iou(b, a) == pytest.approx(expected, abs=1e-12)


# --- score_offline -------------------------------------------------------------------------------


def record(stage: str, target: str, bbox: list[float], action: str) -> dict[str, object]:
    return {"stage": stage, "target": target, "bbox": bbox, "action": action}


RECORDS = [
    record("entry", "papilla", [0.1, 0.2, 0.3, 0.4], "right"),
    record("entry", "papilla", [0.1, 0.2, 0.3, 0.4], "forward"),
    record("lumen", "lumen", [0.0, 0.0, 0.5, 0.5], "forward"),
    record("calculus", "calculus", [0.25, 0.25, 0.5, 0.5], "stop"),
]
PREDICTIONS: list[Prediction] = [
    # entry 1: exact box, right action → IoU 1, correct.
    BackendResult(ok=True, target=Target.PAPILLA, box=Box(0.1, 0.2, 0.3, 0.4), action=Action.RIGHT),
    # entry 2: a format failure → IoU 0, wrong.
    BackendResult(ok=False, error="no JSON"),
    # lumen: half-shifted box (IoU 1/3), wrong action and target.
    BackendResult(ok=True, target=Target.CALCULUS, box=Box(0.25, 0.0, 0.5, 0.5), action=Action.LEFT),
    # calculus: the raw text, full-image box (IoU 0.25), stop → correct.
    format_decision(Target.CALCULUS, WHOLE_IMAGE, Action.STOP),
]


def test_score_offline_hand_computed() -> None:
    scores = score_offline(RECORDS, PREDICTIONS)
    entry, lumen, calculus, total = (scores["tasks"]["entry"], scores["tasks"]["lumen"],
                                     scores["tasks"]["calculus"], scores["total"])  # fmt: skip
    assert (entry["frames"], entry["miou"], entry["pr"], entry["format_failures"]) == (2, 0.5, 0.5, 1)
    assert (lumen["frames"], lumen["pr"], lumen["target_accuracy"]) == (1, 0.0, 0.0)
    assert lumen["miou"] == pytest.approx(1 / 3)
    assert (calculus["miou"], calculus["pr"], calculus["correct_actions"]) == (0.25, 1.0, 1)
    assert total["frames"] == scores["frames"] == 4
    assert total["miou"] == pytest.approx((1 + 0 + 1 / 3 + 0.25) / 4)
    assert (total["pr"], total["correct_actions"], total["format_failures"]) == (0.5, 2, 1)
    assert total["target_accuracy"] == 0.5
    assert scores["macro"]["miou"] == pytest.approx((0.5 + 1 / 3 + 0.25) / 3)
    assert scores["macro"]["pr"] == pytest.approx((0.5 + 0.0 + 1.0) / 3)
    assert scores["actions"]["forward"] == {
        "support": 2, "predicted": 0, "correct": 0, "precision": None, "recall": 0.0,
    }  # fmt: skip
    assert scores["actions"]["stop"]["precision"] == 1.0
    assert scores["confusion"] == {
        "forward": {FORMAT_FAILURE: 1, "left": 1},
        "right": {"right": 1},
        "stop": {"stop": 1},
    }


def test_table1_figures_are_the_report_cells() -> None:
    figures = table1_figures(score_offline(RECORDS, PREDICTIONS))
    assert figures["entry"] == {"miou": 0.5, "pr": 0.5}
    assert figures["calculus"] == {"miou": 0.25, "pr": 1.0}
    assert set(figures) == {"entry", "lumen", "calculus", "total"}
    assert set(table1_figures(score_offline(RECORDS[:1], PREDICTIONS[:1]))) == {"entry", "total"}


def test_every_kind_of_non_answer_is_a_format_failure() -> None:
    records = [RECORDS[0]] * 5
    non_answers: list[Prediction] = [
        None,
        FormatFailure("x"),
        "forward",
        '{"target":"papilla"}',
        BackendResult(ok=True),
    ]
    scores = score_offline(records, non_answers)
    assert scores["total"] == {
        "frames": 5, "miou": 0.0, "pr": 0.0, "correct_actions": 0, "target_accuracy": 0.0, "format_failures": 5,
    }  # fmt: skip


def test_score_offline_refuses_mismatched_lengths_and_unknown_labels() -> None:
    with pytest.raises(ValueError, match="3 records but 2 predictions"):
        score_offline(RECORDS[:3], PREDICTIONS[:2])
    with pytest.raises(ValueError):
        score_offline([record("entry", "papilla", [0, 0, 1, 1], "sideways")], [None])


def test_empty_scores_have_no_figures() -> None:
    scores = score_offline([], [])
    assert scores["total"]["miou"] is None and scores["macro"]["pr"] is None


# --- evaluate_backend ----------------------------------------------------------------------------


class ConstantBackend(Backend):
    """A real backend that always answers the same decision (or fails): a yardstick for the scores."""

    name = "constant"

    def __init__(self, action: Action, box: Box = WHOLE_IMAGE, fail: bool = False, drop: bool = False) -> None:
        self.action, self.box, self.fail, self.drop = action, box, fail, drop
        self.batches: list[int] = []

    @property
    def model(self) -> ModelInfo:
        return ModelInfo("constant", "1", "0" * 64)

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        self.batches.append(len(requests))
        assert all(r.image.shape == (480, 640, 3) and r.instruction == r.stage.instruction for r in requests)
        if self.fail:
            return [BackendResult(ok=False, error="always fails") for _ in requests]
        answers = [BackendResult(ok=True, target=r.stage.target, box=self.box, action=self.action) for r in requests]
        return answers[:-1] if self.drop else answers


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "ds"
    generate(out, size=0.01, seed=3)
    return out


def test_evaluate_backend_scores_a_constant_backend_like_the_labels_say(tiny_dataset: Path) -> None:
    records = load_records(tiny_dataset, "test")
    backend = ConstantBackend(Action.FORWARD)
    scores = evaluate_backend(backend, tiny_dataset, split="test", batch_size=3)
    forward = sum(r["action"] == "forward" for r in records)
    assert scores["frames"] == len(records) > 0
    assert scores["total"]["correct_actions"] == forward
    assert scores["total"]["pr"] == pytest.approx(forward / len(records))
    # The whole-image box: IoU with a label box (x, y, w, h) inside the image is its area w·h.
    assert scores["total"]["miou"] == pytest.approx(np.mean([r["bbox"][2] * r["bbox"][3] for r in records]))
    assert backend.batches[:-1] == [3] * (len(backend.batches) - 1) and sum(backend.batches) == len(records)
    assert scores["model"] == {"backend": "constant", "name": "constant", "version": "1", "digest": "0" * 64}
    assert scores["split"] == "test" and scores["frames_per_s"] > 0


def test_evaluate_backend_limit_failures_and_bad_answers(tiny_dataset: Path) -> None:
    assert evaluate_backend(ConstantBackend(Action.STOP), tiny_dataset, split="train", limit=5)["frames"] == 5
    failed = evaluate_backend(ConstantBackend(Action.STOP, fail=True), tiny_dataset, split="validation")
    assert failed["total"]["format_failures"] == failed["frames"] > 0
    assert (failed["total"]["miou"], failed["total"]["pr"]) == (0.0, 0.0)
    with pytest.raises(BackendError, match="answered 4 requests with 3"):
        evaluate_backend(ConstantBackend(Action.STOP, drop=True), tiny_dataset)
    with pytest.raises(FileNotFoundError, match="no split 'dev'"):
        evaluate_backend(ConstantBackend(Action.STOP), tiny_dataset, split="dev")
    with pytest.raises(ValueError, match="batch_size"):
        evaluate_backend(ConstantBackend(Action.STOP), tiny_dataset, batch_size=0)


def test_reference_backend_through_evaluate_backend(tiny_dataset: Path) -> None:
    scores = evaluate_backend(create_backend("reference"), tiny_dataset, split="test")
    assert scores["frames"] == len(load_records(tiny_dataset, "test"))
    assert scores["total"]["format_failures"] == 0
    assert 0.0 <= scores["total"]["miou"] <= 1.0 and 0.0 <= scores["total"]["pr"] <= 1.0


def test_offline_eval_command_prints_the_table_and_writes_json(tiny_dataset: Path, tmp_path: Path) -> None:
    import typer

    from evaluation.data_cli import offline_eval

    app = typer.Typer()
    app.command()(offline_eval)
    app.command("other")(lambda: None)  # two commands: typer keeps the command name
    out = tmp_path / "scores.json"
    result = CliRunner().invoke(app, ["offline-eval", str(tiny_dataset), "--limit", "6", "--json-out", str(out)])
    assert result.exit_code == 0, result.output
    assert "reference (reference-detector 1) on test" in result.output
    for row in ("entry", "lumen", "calculus", "total", "macro"):
        assert row in result.output
    written = json.loads(out.read_text())
    assert written["frames"] == 6 and written["model"]["backend"] == "reference"
    bad = CliRunner().invoke(app, ["offline-eval", str(tiny_dataset), "--model", "/nowhere"])
    assert bad.exit_code == 2 and "does not take --model" in bad.output
    missing = CliRunner().invoke(app, ["offline-eval", str(tmp_path / "none")])
    assert missing.exit_code == 1 and "no split 'test'" in missing.output
