"""The simulated phantom: images, ground truth, the scope's kinematics, the paper's tasks in closed loop.

These tests pin the ``easy`` difficulty (sim.difficulty): the phantom as it was before the difficulty
parameters, whose kinematics and views they check exactly. tests/test_sim_difficulty.py checks the
``default`` and ``hard`` presets.

The closed loops here apply the edge's joint convention directly to the joints (no drives, no
network): Δθx = bx·bend_step, Δθy = −by·bend_step, forward / backward ±insertion_step, clamped to
the joint limits. The oracle grounds the stage's target with the phantom's true box and picks the
action with the paper's rule (``services.decision_rule.decide``).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from edge_agent.camera import CameraStaleError, Frame, open_camera
from edge_agent.config import CameraConfig, KinematicsConfig
from services.domain import Action, Joints, Stage, Target
from sim.camera import SimCamera, register
from sim.phantom import GroundTruth, Phantom, SimView

SEEDS = range(11)  # the paper's 11 trials per task
KINEMATICS = KinematicsConfig()
Policy = Callable[[SimView, Stage], Action]


@functools.cache
def phantom(seed: int) -> Phantom:
    """Phantoms are pure functions of the joints, so tests may share them."""
    return Phantom(seed, difficulty="easy")


def start(seed: int, stage: Stage) -> Joints:
    return phantom(seed).start_joints(stage, np.random.default_rng(1000 + seed))


def apply(joints: Joints, action: Action, k: KinematicsConfig = KINEMATICS) -> Joints:
    """The edge's Δθ(a), clamped to the joint limits."""
    bx, by = action.bend_direction
    dz = {Action.FORWARD: k.insertion_step_rad, Action.BACKWARD: -k.insertion_step_rad}.get(action, 0.0)
    return Joints(
        min(max(joints.theta_x + bx * k.bend_step_rad, -k.theta_x_limit_rad), k.theta_x_limit_rad),
        min(max(joints.theta_y - by * k.bend_step_rad, -k.theta_y_limit_rad), k.theta_y_limit_rad),
        min(max(joints.theta_z + dz, k.theta_z_min_rad), k.theta_z_max_rad),
    )


def oracle(view: SimView, stage: Stage) -> Action:
    return view.truth.label(stage).action


@dataclass
class Episode:
    success: bool
    steps: int
    joints: Joints
    views: list[SimView]  # every view the policy acted on


def run(ph: Phantom, stage: Stage, joints: Joints, policy: Policy = oracle, max_steps: int = 50) -> Episode:
    """At most ``max_steps`` actions; success is checked on every view, as the paper's SR is."""
    views: list[SimView] = []
    for step in range(max_steps + 1):
        view = ph.observe(joints)
        if view.truth.success(stage):
            return Episode(True, step, joints, views)
        if step == max_steps:
            break
        views.append(view)
        action = policy(view, stage)
        if action is Action.STOP:
            break
        joints = apply(joints, action)
    return Episode(False, len(views), joints, views)


@functools.cache
def oracle_episode(seed: int, stage: Stage) -> Episode:
    return run(phantom(seed), stage, start(seed, stage))


def test_image_is_640x480_bgr_uint8() -> None:
    for stage in Stage:
        image = phantom(0).render(start(0, stage))
        assert image.shape == (480, 640, 3)
        assert image.dtype == np.uint8
        assert 20 < image.mean() < 235, "an exposed picture, neither black nor white"


def test_same_seed_same_phantom_and_start() -> None:
    a, b = Phantom(5, difficulty="easy"), Phantom(5, difficulty="easy")
    ja = a.start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(1))
    jb = b.start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(1))
    assert ja == jb
    va, vb = a.observe(ja), b.observe(jb)
    assert np.array_equal(va.image, vb.image)
    assert va.truth == vb.truth
    assert np.array_equal(a.observe(ja).image, va.image), "observe is a pure function of the joints"


def test_seeds_vary_anatomy_lighting_and_start() -> None:
    radii = {round(phantom(s).anatomy.duodenum_radius, 3) for s in SEEDS}
    curvatures = {round(phantom(s).anatomy.duct_curvature, 5) for s in SEEDS}
    assert len(radii) == len(curvatures) == len(SEEDS)
    images = [phantom(s).render(start(s, Stage.ENTRY_NAVIGATION)).astype(np.float32) for s in range(5)]
    for i in range(5):
        for j in range(i + 1, 5):
            assert np.abs(images[i] - images[j]).mean() > 10.0, f"seeds {i} and {j} look alike"
    boxes = [start_truth(s, Stage.ENTRY_NAVIGATION).box(Target.PAPILLA) for s in range(5)]
    assert len({(round(b.centre[0], 2), round(b.centre[1], 2)) for b in boxes if b is not None}) == 5


def start_truth(seed: int, stage: Stage) -> GroundTruth:
    return phantom(seed).observe(start(seed, stage)).truth


@pytest.mark.parametrize("seed", [0, 4, 9])
def test_ground_truth_at_each_stage_start(seed: int) -> None:
    entry = start_truth(seed, Stage.ENTRY_NAVIGATION)
    assert entry.region == "duodenum" and not entry.wall_contact and not entry.entry_reached
    papilla = entry.box(Target.PAPILLA)
    assert papilla is not None and papilla.is_valid() and papilla.area < 0.25
    assert entry.label(Stage.ENTRY_NAVIGATION).action.bend_direction != (0, 0), "starts off-centre"
    assert 20.0 <= entry.orifice_distance_mm <= 31.0, "a few cm from the papilla"
    assert entry.box(Target.WALL) is None

    lumen = start_truth(seed, Stage.LUMEN_TRAVERSAL)
    assert lumen.region == "duct" and lumen.entry_reached and not lumen.wall_contact
    assert lumen.box(Target.PAPILLA) is None
    box = lumen.box(Target.LUMEN)
    assert box is not None and box.is_valid()
    assert not lumen.calculus_discovered

    calculus = start_truth(seed, Stage.CALCULUS_LOCALISATION)
    stone = calculus.box(Target.CALCULUS)
    assert calculus.region == "duct" and calculus.calculus_discovered and not calculus.calculus_centred
    assert stone is not None and stone.is_valid()
    assert 10.0 < calculus.calculus_distance_mm < 25.0


def _project(ph: Phantom, joints: Joints, point: np.ndarray) -> tuple[float, float]:
    """Image offset (px from the centre, x right / y down) of a world point, equidistant lens."""
    pose = ph.pose(joints)
    c = pose.rotation.T @ (point - pose.position)
    r = ph.config.scope.focal_px * math.atan2(math.hypot(c[0], c[1]), c[2])
    return r * c[0] / math.hypot(c[0], c[1]), r * c[1] / math.hypot(c[0], c[1])


@pytest.mark.parametrize(
    ("action", "expected"),
    [
        (Action.RIGHT, (-40.0, 0.0)),
        (Action.LEFT, (40.0, 0.0)),
        (Action.UP, (0.0, 40.0)),
        (Action.DOWN, (0.0, -40.0)),
        (Action.RIGHT_UP, (-40.0, 40.0)),
    ],
)
def test_one_bend_step_shifts_a_target_near_the_centre_by_about_40_px(
    action: Action, expected: tuple[float, float]
) -> None:
    """RuleConfig.bend_shift_px: bending toward d(a) moves the content ~40 px the other way."""
    ph = phantom(2)
    joints = Joints(0.0, 0.0, ph.entry_theta_z - 25.0 / ph.config.scope.roller_radius_mm)
    pose = ph.pose(joints)
    target = pose.position + 20.0 * pose.rotation[:, 2]  # 20 mm ahead, on the axis
    x0, y0 = _project(ph, joints, target)
    x1, y1 = _project(ph, apply(joints, action), target)
    assert (x1 - x0, y1 - y0) == pytest.approx(expected, abs=4.0)


def test_bend_moves_the_papilla_box_the_other_way() -> None:
    ph = phantom(3)
    joints = start(3, Stage.ENTRY_NAVIGATION)
    before = ph.observe(joints).truth.box(Target.PAPILLA)
    after = ph.observe(apply(joints, Action.RIGHT)).truth.box(Target.PAPILLA)
    assert before is not None and after is not None
    assert -60.0 < (after.centre[0] - before.centre[0]) * 640 < -25.0


def test_one_insertion_step_is_2_mm() -> None:
    ph = phantom(1)
    joints = start(1, Stage.ENTRY_NAVIGATION)
    a, b = ph.pose(joints), ph.pose(apply(joints, Action.FORWARD))
    assert b.depth_mm - a.depth_mm == pytest.approx(2.0)
    assert float(np.linalg.norm(b.position - a.position)) == pytest.approx(2.0, abs=0.05)


def test_inserting_misaligned_runs_into_the_papilla() -> None:
    """A tip bent 0.45 rad pushed straight on hits the papilla beside the orifice and stays there."""
    ph = phantom(0)
    knob = 0.45 / ph.config.scope.bend_gain
    joints = Joints(knob, 0.0, ph.entry_theta_z - 12.0 / ph.config.scope.roller_radius_mm)
    seen = []
    for _ in range(9):
        truth = ph.observe(joints).truth
        seen.append((truth.wall_contact, truth.entry_reached))
        joints = apply(joints, Action.FORWARD)
    assert (True, False) in seen, f"no contact before entry: {seen}"
    assert not any(entry for _, entry in seen[: seen.index((True, False))])


def test_bending_into_the_duct_wall_is_contact() -> None:
    ph = phantom(1)
    joints = start(1, Stage.LUMEN_TRAVERSAL)
    contact_after = None
    for step in range(12):
        if ph.observe(joints).truth.wall_contact:
            contact_after = step
            break
        joints = apply(joints, Action.RIGHT)
    assert contact_after is not None and 1 <= contact_after <= 10


def test_pushing_into_the_calculus_is_contact_and_does_not_pass_it() -> None:
    ph = phantom(2)
    joints = start(2, Stage.CALCULUS_LOCALISATION)
    truths = []
    for _ in range(16):
        truths.append(ph.observe(joints).truth)
        joints = apply(joints, Action.FORWARD)
    assert truths[-1].wall_contact and truths[-2].wall_contact
    assert truths[-1].depth_mm == truths[-2].depth_mm, "the stone stops the tip; the shaft buckles"


@pytest.mark.parametrize("stage", list(Stage))
def test_oracle_succeeds_in_each_stage(stage: Stage) -> None:
    episodes = [oracle_episode(seed, stage) for seed in SEEDS]
    successes = sum(e.success for e in episodes)
    print(f"oracle {stage.value}: {successes}/11, steps {[e.steps for e in episodes]}")
    assert successes >= 9
    assert all(e.steps <= 50 for e in episodes)


def test_oracle_runs_the_whole_episode_from_the_entry_start() -> None:
    done = []
    for seed in SEEDS:
        joints, ok = start(seed, Stage.ENTRY_NAVIGATION), True
        for stage in Stage:
            episode = run(phantom(seed), stage, joints)
            joints, ok = episode.joints, episode.success
            if not ok:
                break
        done.append(ok)
    print(f"oracle entry → lumen → calculus: {sum(done)}/11")
    assert sum(done) >= 9


def test_observe_benchmark_reports_every_stage() -> None:
    """The render-time target lives in ``bench/sim_observe.py`` (``make bench``), not in a timed test."""
    from bench.sim_observe import measure

    result = measure(frames=3)
    assert set(result["stages"]) == {s.value for s in Stage}
    assert result["threads"]["opencv"] == 1, "measured on one core: one OpenCV thread"
    for row in result["stages"].values():
        assert 0 < row["median_ms"] <= row["p90_ms"]
        assert row["fps_median"] >= row["fps_p90"] > 0
        assert row["cpu_fps_median"] > 0
    assert result["target_met"] == (min(row["fps_median"] for row in result["stages"].values()) >= result["target_fps"])


def test_sim_camera_renders_only_when_the_drives_move() -> None:
    ph = phantom(6)
    joints = [start(6, Stage.ENTRY_NAVIGATION)]
    camera = SimCamera(ph, lambda: joints[0], fps=200.0, seed=1)
    camera.start()
    try:
        first = _wait_frame(camera, min_index=5)  # a few frames of a still scene
        assert camera.renders == 1, "a still pose is rendered once and re-emitted"
        truth = camera.truth
        assert truth is not None and truth.box(Target.PAPILLA) is not None
        assert camera.pose() == joints[0]
        first, second = _consecutive_frames(camera)
        assert camera.renders == 1
        assert not np.array_equal(first.image, second.image), "fresh sensor noise on every frame"
        assert np.abs(first.image.astype(int) - second.image.astype(int)).mean() < 4.0
        joints[0] = apply(joints[0], Action.FORWARD)
        deadline = time.monotonic() + 5.0
        while camera.renders < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert camera.renders == 2
        assert camera.truth is not None and camera.truth.depth_mm == pytest.approx(truth.depth_mm + 2.0)
    finally:
        camera.stop()


def test_sim_camera_is_homed_at_origin_and_registers_as_sim() -> None:
    ph = phantom(7)
    origin = start(7, Stage.ENTRY_NAVIGATION)
    register(ph, lambda: Joints(), origin=origin)
    camera = open_camera(CameraConfig(source="sim", fps=100.0))
    assert isinstance(camera, SimCamera)
    with pytest.raises(CameraStaleError):
        camera.read_latest(max_age_s=1.0)
    camera.start()
    try:
        _wait_frame(camera)
        assert camera.truth == ph.observe(origin).truth, "drives at zero render the homed start pose"
    finally:
        camera.stop()


def _consecutive_frames(camera: SimCamera, timeout_s: float = 5.0) -> tuple[Frame, Frame]:
    """Two frames the camera emitted one after the other (polled faster than its frame period)."""
    deadline = time.monotonic() + timeout_s
    previous = camera.read_latest(max_age_s=1.0)
    while time.monotonic() < deadline:
        frame = camera.read_latest(max_age_s=1.0)
        if frame.index == previous.index + 1:
            return previous, frame
        previous = frame
        time.sleep(0.0005)
    raise AssertionError(f"no two consecutive frames within {timeout_s} s")


def _wait_frame(camera: SimCamera, min_index: int = 0, timeout_s: float = 5.0) -> Frame:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            frame = camera.read_latest(max_age_s=1.0)
            if frame.index >= min_index:
                return frame
        except CameraStaleError:
            if time.monotonic() > deadline:
                raise
        if time.monotonic() > deadline:
            raise AssertionError(f"no frame {min_index} within {timeout_s} s")
        time.sleep(0.01)
