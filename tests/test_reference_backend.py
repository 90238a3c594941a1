"""The reference backend (classical baseline): its contract, its agreement with the oracle on the
phantom's frames, and the paper's tasks in closed loop on rendered pixels.

Frames reach the backend as the edge sends them: with camera noise and through JPEG (quality 85).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

from model_server.backends import BackendRequest, create_backend
from model_server.backends.reference import ReferenceBackend, ReferenceParams
from services.decision_rule import is_wall_contact_label
from services.domain import WHOLE_IMAGE, Action, Stage, Target
from sim.camera import sensor_noise
from sim.phantom import SimView
from tests.test_sim_phantom import SEEDS, oracle_episode, phantom, run, start
from tests.test_wall_contact import contact_views

BACKEND = ReferenceBackend()


def as_sent(image: np.ndarray) -> np.ndarray:
    """With camera noise (seeded by the picture, so results do not depend on test order) and JPEG."""
    rng = np.random.default_rng(int(image[::37, ::41].sum()))
    ok, jpeg = cv2.imencode(".jpg", sensor_noise(image, rng), [cv2.IMWRITE_JPEG_QUALITY, 85])
    decoded = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
    assert ok and decoded is not None
    return np.asarray(decoded, np.uint8)


def reference_policy(view: SimView, stage: Stage) -> Action:
    result = BACKEND.infer_batch([BackendRequest(as_sent(view.image), stage, f"{stage.value} instruction")])[0]
    assert result.ok and result.action is not None
    return result.action


def test_model_info_names_the_baseline_and_digests_its_parameters() -> None:
    info = BACKEND.model
    assert (info.name, info.version) == ("reference-detector", "1")
    assert len(info.digest) == 64 and int(info.digest, 16) >= 0
    assert ReferenceBackend().model.digest == info.digest
    assert ReferenceBackend(ReferenceParams(lumen_max_value=0.3)).model.digest != info.digest
    assert (
        "not bilivla"
        in (ReferenceBackend.__doc__ or "").lower()
        + (__import__("model_server.backends.reference", fromlist=["x"]).__doc__ or "").lower()
    )


def test_created_by_name() -> None:
    backend = create_backend("reference")
    assert isinstance(backend, ReferenceBackend)
    backend.load()


def test_one_result_per_request_in_order() -> None:
    requests = [
        BackendRequest(as_sent(phantom(s).render(start(s, stage))), stage, f"{stage.value} instruction")
        for s in (0, 1)
        for stage in Stage
    ]
    results = BACKEND.infer_batch(requests)
    assert len(results) == len(requests)
    for request, result in zip(requests, results, strict=True):
        assert result.ok and result.box is not None and result.action is not None
        assert result.target is request.stage.target
        assert result.box.is_valid()
        assert '"action"' in result.raw_output


def test_wall_contact_gives_the_papers_safety_label() -> None:
    for name, image in contact_views()[::5]:
        result = BACKEND.infer_batch([BackendRequest(image, Stage.LUMEN_TRAVERSAL, "")])[0]
        assert result.ok, name
        assert result.target is Target.WALL and result.box == WHOLE_IMAGE and result.action is Action.BACKWARD, name
        assert is_wall_contact_label(result.box, result.action)


@pytest.mark.parametrize(
    "image", [np.zeros((480, 640), np.uint8), np.zeros((4, 4, 3), np.uint8), np.zeros((480, 640, 3), np.float32)]
)
def test_a_bad_frame_is_a_failed_result_not_an_exception(image: np.ndarray) -> None:
    (result,) = BACKEND.infer_batch([BackendRequest(image, Stage.ENTRY_NAVIGATION, "")])
    assert not result.ok and "uint8" in result.error


@functools.cache
def agreement(stage: Stage) -> tuple[int, float, float]:
    """(frames, action agreement, mean IoU) against the oracle along the oracle's trajectories."""
    agree, ious = [], []
    for seed in SEEDS:
        for view in oracle_episode(seed, stage).views:
            label = view.truth.label(stage)
            result = BACKEND.infer_batch([BackendRequest(as_sent(view.image), stage, f"{stage.value} instruction")])[0]
            assert result.box is not None
            agree.append(result.action is label.action)
            ious.append(result.box.iou(label.box))
    return len(agree), float(np.mean(agree)), float(np.mean(ious))


@pytest.mark.parametrize("stage", list(Stage))
def test_agrees_with_the_oracle_on_sampled_frames(stage: Stage) -> None:
    frames, action_agreement, miou = agreement(stage)
    print(f"reference vs oracle, {stage.value}: {frames} frames, actions {action_agreement:.1%}, mIoU {miou:.3f}")
    assert frames >= 30
    assert action_agreement >= 0.85
    assert miou >= 0.7


@pytest.mark.parametrize("stage", list(Stage))
def test_closed_loop_on_rendered_pixels(stage: Stage) -> None:
    episodes = [run(phantom(seed), stage, start(seed, stage), reference_policy) for seed in SEEDS]
    successes = sum(e.success for e in episodes)
    print(f"reference {stage.value}: {successes}/11, steps {[e.steps for e in episodes]}")
    assert successes >= 8
