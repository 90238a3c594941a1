"""The edge's local wall-contact detector: on synthetic pictures, on the phantom's contact views, and
with no false alarm on the normal views along the oracle's trajectories (with camera noise)."""

from __future__ import annotations

import functools
import statistics
import time

import cv2
import numpy as np
import pytest

from edge_agent.config import WallDetectorConfig
from edge_agent.wall_contact import WallContactDetector
from services.domain import Action, Joints, Stage
from sim.camera import sensor_noise
from tests.test_sim_phantom import SEEDS, apply, oracle_episode, phantom, start

DETECTOR = WallContactDetector()


def _smooth_red(size: tuple[int, int] = (480, 640)) -> np.ndarray:
    rng = np.random.default_rng(0)
    glow = cv2.resize(rng.random((6, 8)).astype(np.float32), size[::-1], interpolation=cv2.INTER_CUBIC)
    image = np.zeros((*size, 3), np.float32)
    image[..., 2] = 200 + 40 * glow  # saturated red, brightness varying slowly
    image[..., 1] = 40 + 10 * glow
    image[..., 0] = 20
    return np.clip(image, 0, 255).astype(np.uint8)


def test_smooth_saturated_red_is_contact_at_any_size() -> None:
    assert DETECTOR(_smooth_red())
    assert DETECTOR(_smooth_red((240, 320)))
    score = DETECTOR.score(_smooth_red())
    assert score.red_fraction > 0.95 and score.sharpness < 60.0


def test_textured_red_is_not_contact() -> None:
    """Red with structure (vessels, folds, a sharp view) is mucosa in focus, not tissue on the lens."""
    image = _smooth_red().astype(np.int16)
    rng = np.random.default_rng(1)
    stripes = (np.indices((480, 640))[1] // 3 % 2) * 60
    image[..., 2] -= (stripes + rng.integers(0, 40, (480, 640))).astype(np.int16)
    score = DETECTOR.score(np.clip(image, 0, 255).astype(np.uint8))
    assert score.red_fraction > 0.45 and not score.contact


@pytest.mark.parametrize("bgr", [(120, 130, 210), (128, 128, 128), (10, 10, 10), (40, 150, 200)])
def test_pale_grey_dark_and_yellow_views_are_not_contact(bgr: tuple[int, int, int]) -> None:
    image = np.full((480, 640, 3), bgr, np.uint8)
    assert not DETECTOR(image)


def test_config_thresholds_are_used() -> None:
    strict = WallContactDetector(WallDetectorConfig(red_fraction=0.99))
    half = _smooth_red()
    half[:, :320] = (120, 130, 210)
    assert DETECTOR(half)
    assert not strict(half)


@functools.cache
def contact_views() -> list[tuple[str, np.ndarray]]:
    """Wall contact as it arises: pressing into the papilla, bending into the duct wall, running into
    the stone, and tissue close over much of the view with the tip still free (partial red-out)."""
    views: list[tuple[str, np.ndarray]] = []
    rng = np.random.default_rng(7)
    for seed in range(6):
        ph = phantom(seed)
        scripts = [
            ("papilla", Joints(0.45 / ph.config.scope.bend_gain, 0.0, ph.entry_theta_z - 2.4), Action.FORWARD, 9),
            ("duct wall", start(seed, Stage.LUMEN_TRAVERSAL), Action.UP, 12),
            ("calculus", start(seed, Stage.CALCULUS_LOCALISATION), Action.FORWARD, 16),
        ]
        for name, joints, action, steps in scripts:
            for _ in range(steps):
                view = ph.observe(joints)
                if view.truth.wall_contact:
                    views.append((f"{name} seed {seed} ({view.truth.region})", sensor_noise(view.image, rng)))
                joints = apply(joints, action)
        # Random bends and depths around the stage starts: tissue near the lens over much of the view.
        for k in range(30):
            base = start(seed, list(Stage)[k % 3])
            joints = Joints(
                base.theta_x + rng.normal(0, 0.35),
                base.theta_y + rng.normal(0, 0.35),
                base.theta_z + rng.uniform(-1.0, 6.0),
            )
            view = ph.observe(joints)
            if view.truth.wall_contact and view.truth.region != "tissue":
                views.append((f"near seed {seed} ({view.truth.region})", sensor_noise(view.image, rng)))
    return views


def test_contact_views_are_detected() -> None:
    views = contact_views()
    kinds = {name.split(" seed")[0] for name, _ in views}
    assert kinds == {"papilla", "duct wall", "calculus", "near"}
    assert any("(duct)" in name for name, _ in views), "partial red-out views, not only the tip in tissue"
    missed = [name for name, image in views if not DETECTOR(image)]
    print(f"wall contact detected in {len(views) - len(missed)}/{len(views)} contact views")
    assert not missed, missed


def test_no_false_alarm_on_normal_views_along_oracle_trajectories() -> None:
    rng = np.random.default_rng(3)
    normal = [
        sensor_noise(v.image, rng)
        for seed in SEEDS
        for stage in Stage
        for v in oracle_episode(seed, stage).views
        if not v.truth.wall_contact
    ]
    alarms = sum(DETECTOR(image) for image in normal)
    print(f"false-positive rate {alarms}/{len(normal)}")
    assert len(normal) >= 100
    assert alarms == 0


def test_runs_at_camera_rate() -> None:
    """≤ 3 ms per 640×480 frame, measured on a normal view and on a red-out."""
    images = [phantom(0).render(start(0, Stage.ENTRY_NAVIGATION)), contact_views()[0][1]]
    for image in images:
        DETECTOR(image)
        samples = []
        for _ in range(50):
            t0 = time.perf_counter()
            DETECTOR(image)
            samples.append(time.perf_counter() - t0)
        print(f"wall-contact detector median {statistics.median(samples) * 1000:.2f} ms")
        assert statistics.median(samples) < 0.003
