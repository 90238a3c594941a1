"""The IL CNN baseline: trains on a tiny generated dataset, saves safetensors + JSON, serves valid
decisions through ``create_backend("il-cnn")``, and learns (beats the best constant action)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from typer.testing import CliRunner

from evaluation.dataset import generate, load_records, read_image
from evaluation.metrics import evaluate_backend
from model_server.backends.base import BackendError, BackendRequest, create_backend
from model_server.backends.il_cnn import CONFIG_FILE, WEIGHTS_FILE, ILCNNBackend, box_from_centre, file_digest
from model_server.decision_schema import ParsedDecision, format_decision, parse_decision
from services.domain import Action, Stage
from training.il import MIRROR_X, MIRROR_Y, ILTrainResult, train_app, train_il

ROOT = Path(__file__).resolve().parents[1]
EPOCHS = 12


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, ILTrainResult]:
    root = tmp_path_factory.mktemp("il")
    dataset, model = root / "ds", root / "model"
    generate(dataset, size=0.02, seed=5)
    result = train_il(dataset, model, epochs=EPOCHS, seed=0)
    return dataset, model, result


def test_saved_as_safetensors_and_json(trained: tuple[Path, Path, ILTrainResult]) -> None:
    from safetensors import safe_open

    dataset, model, result = trained
    assert sorted(p.name for p in model.iterdir()) == [CONFIG_FILE, WEIGHTS_FILE]
    with safe_open(str(model / WEIGHTS_FILE), framework="pt") as weights:
        assert "action_head.weight" in set(weights.keys())
        assert weights.get_tensor("action_head.weight").shape[0] == len(Action)
    meta = json.loads((model / CONFIG_FILE).read_text())
    assert meta["architecture"]["actions"] == [a.value for a in Action]
    assert meta["training"]["epochs"] == EPOCHS and len(meta["training"]["losses"]) == EPOCHS
    assert result.losses[-1] < result.losses[0], "the training loss went down"
    assert result.validation is not None, "scored on the validation split through the backend"
    assert meta["validation"] == result.validation
    assert result.validation["total"]["frames"] == len(load_records(dataset, "validation"))


def test_served_through_the_registry_with_valid_decisions(trained: tuple[Path, Path, ILTrainResult]) -> None:
    dataset, model, _ = trained
    backend = create_backend("il-cnn", model_dir=str(model))
    assert isinstance(backend, ILCNNBackend)
    backend.load()
    info = backend.model
    assert (info.name, info.digest) == ("il-cnn", file_digest(model))
    records = load_records(dataset, "test")
    requests = [BackendRequest(read_image(dataset, r), Stage(r["stage"]), r["instruction"]) for r in records]
    results = backend.infer_batch(requests)
    assert len(results) == len(requests) > 0
    for result in results:
        assert result.ok, result.error
        parsed = parse_decision(result.raw_output)
        assert isinstance(parsed, ParsedDecision), parsed
        assert (parsed.target, parsed.box, parsed.action) == (result.target, result.box, result.action)
        assert result.stats.forward_passes == 1
    one = backend.infer_batch(requests[:1])[0]
    assert one.raw_output == results[0].raw_output, "a frame's answer does not depend on its batch"


def test_learns_more_than_the_best_constant_action(trained: tuple[Path, Path, ILTrainResult]) -> None:
    dataset, model, _ = trained
    backend = ILCNNBackend(model)
    backend.load()
    scores = evaluate_backend(backend, dataset, split="train", batch_size=64)
    labels = Counter(r["action"] for r in load_records(dataset, "train"))
    constant_pr = max(labels.values()) / sum(labels.values())
    print(f"il-cnn train PR {scores['total']['pr']:.3f} vs best constant ({labels.most_common(1)}) {constant_pr:.3f}")
    assert scores["total"]["format_failures"] == 0
    assert scores["total"]["pr"] > constant_pr + 0.1
    # A box from a model that learnt something overlaps the labels more than the whole image does.
    whole_image_miou = float(np.mean([r["bbox"][2] * r["bbox"][3] for r in load_records(dataset, "train")]))
    assert scores["total"]["miou"] > whole_image_miou


def test_bad_frames_fail_alone_and_missing_models_say_what_to_do(
    trained: tuple[Path, Path, ILTrainResult], tmp_path: Path
) -> None:
    dataset, model, _ = trained
    backend = ILCNNBackend(model)
    good = read_image(dataset, load_records(dataset, "test")[0])
    results = backend.infer_batch(
        [
            BackendRequest(np.zeros((4, 4), np.uint8), Stage.ENTRY_NAVIGATION, ""),
            BackendRequest(good, Stage.LUMEN_TRAVERSAL, Stage.LUMEN_TRAVERSAL.instruction),
        ]
    )
    assert not results[0].ok and "H×W×3 uint8" in results[0].error
    assert results[1].ok
    with pytest.raises(BackendError, match="train il"):
        ILCNNBackend(tmp_path / "nothing").load()
    with pytest.raises(BackendError, match="no adapter"):
        create_backend("il-cnn", model_dir=str(model), adapter_dir=str(model))
    assert create_backend("il-cnn", model_dir=str(model), adapter_dir=None).model.name == "il-cnn"
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / WEIGHTS_FILE).write_bytes((model / WEIGHTS_FILE).read_bytes())
    meta = json.loads((model / CONFIG_FILE).read_text())
    meta["architecture"]["hidden"] = 64
    (broken / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(BackendError, match="do not fit the architecture"):
        ILCNNBackend(broken).load()


@given(
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
)
def test_every_sigmoid_box_is_expressible(cx: float, cy: float, w: float, h: float) -> None:
    box = box_from_centre(cx, cy, w, h)
    assert box is not None and box.is_valid()
    assert isinstance(parse_decision(format_decision("lumen", box, "forward")), ParsedDecision)


def test_non_finite_output_is_not_a_box() -> None:
    assert box_from_centre(math.nan, 0.5, 0.1, 0.1) is None
    assert box_from_centre(0.5, 0.5, math.inf, 0.1) is None


def test_mirrors_swap_bend_directions_and_keep_axial_actions() -> None:
    actions = list(Action)
    assert [actions[i] for i in MIRROR_X[:4]] == [Action.RIGHT_UP, Action.RIGHT_DOWN, Action.LEFT_UP, Action.LEFT_DOWN]
    assert [actions[i] for i in MIRROR_Y[:4]] == [Action.LEFT_DOWN, Action.LEFT_UP, Action.RIGHT_DOWN, Action.RIGHT_UP]
    for mirror in (MIRROR_X, MIRROR_Y):
        assert [mirror[i] for i in mirror] == list(range(len(actions))), "an involution"
        for axial in (Action.FORWARD, Action.BACKWARD, Action.STOP):
            assert actions[mirror[actions.index(axial)]] is axial


def test_train_command(trained: tuple[Path, Path, ILTrainResult], tmp_path: Path) -> None:
    dataset, _, _ = trained
    out = tmp_path / "cli-model"
    result = CliRunner().invoke(train_app, ["il", str(dataset), "--out", str(out), "--epochs", "1"])
    assert result.exit_code == 0, result.output
    assert "trained il-cnn" in result.output and (out / WEIGHTS_FILE).is_file()
    missing = CliRunner().invoke(train_app, ["il", str(tmp_path / "none"), "--out", str(out)])
    assert missing.exit_code == 1 and "no split 'train'" in missing.output


def test_cli_modules_import_nothing_heavy() -> None:
    """apps.cli registers these apps in every install: importing them must not pull torch or the sim."""
    code = (
        "import sys, evaluation.data_cli, training.il; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in {'torch', 'sim', 'model_server', 'datasets'}); "
        "print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
