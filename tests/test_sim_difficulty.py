"""The phantom's difficulty (sim.difficulty, sim.tip and what the anatomy, renderer and camera make of it).

Seeds here are small integers (0-9), pinned; the evaluation's phantoms come from 32-bit seeds drawn
with ``SeedSequence`` (evaluation.closed_loop.trial_start_seed), so no test tunes to them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import types

import numpy as np
import pytest

from services.domain import Action, Joints, Stage, Target
from sim.anatomy import Branch, Region
from sim.camera import SimCamera
from sim.difficulty import DEFAULT, EASY, HARD, PRESETS, Conditions, describe, preset
from sim.phantom import Phantom, _lumen_box
from sim.raycast import Kind
from sim.tip import TipMechanics, TipPlacement, branch_at

JUNCTION_SEED = 9  # default difficulty: a bifurcation at 18 mm, no stricture
STRICTURE_SEED = 6  # default difficulty: a stricture (radius 4.14 → 2.56 mm), no bifurcation


@functools.cache
def phantom(seed: int, difficulty: str = "default") -> Phantom:
    return Phantom(seed, difficulty=difficulty)


def test_presets_and_a_typo() -> None:
    assert set(PRESETS) == {"easy", "default", "hard"}
    assert preset("Default") is DEFAULT and preset(HARD) is HARD
    with pytest.raises(ValueError, match="Did you mean 'hard'"):
        preset("hrad")
    groups = describe(DEFAULT)
    assert set(groups) == {"tip", "motion", "papilla", "duct", "stones", "image", "start"}
    assert groups["tip"]["free_length_mm"] == 14.0


def test_easy_is_the_phantom_without_any_effect() -> None:
    for seed in range(3):
        c = Conditions.draw(seed, EASY)
        assert c.tip.ideal and c.tip.free_length_mm == 0.0
        assert c.motion.still and c.image.steady and not c.time_varying
        assert c.image.fluid_depth_mm == 0.0 and c.image.bubbles == 0 and c.image.lens_distortion == 0.0
        a = phantom(seed, "easy").anatomy
        assert a.stone_branch is None and len(a.stones) == 1 and not a.debris and a.papilla_pallor == 0.0
        assert np.all(a.trunk.radii == a.duct_radius)


def test_a_seed_is_one_patient_at_every_difficulty() -> None:
    """The base anatomy comes from its own stream: the difficulty shapes it, never redraws it."""
    easy, default = phantom(4, "easy").anatomy, phantom(4).anatomy
    assert easy.duodenum_radius == default.duodenum_radius
    assert easy.entry_depth_mm == default.entry_depth_mm
    assert np.array_equal(easy.approach, default.approach)
    assert easy.texture_seed == default.texture_seed


def test_same_seed_and_difficulty_same_phantom_and_pictures() -> None:
    a, b = Phantom(1, difficulty="default"), Phantom(1, difficulty="default")
    assert a.conditions == b.conditions
    start = a.start_joints(Stage.LUMEN_TRAVERSAL, np.random.default_rng(3))
    assert start == b.start_joints(Stage.LUMEN_TRAVERSAL, np.random.default_rng(3))
    va, vb = a.observe(start, 2.5), b.observe(start, 2.5)
    assert np.array_equal(va.image, vb.image) and va.truth == vb.truth


# ------------------------------------------------------------------------------------------ the tip


def test_backlash_delays_the_tip_after_a_reversal() -> None:
    ph = phantom(1)
    band = ph.conditions.tip.backlash_rad
    assert band > 0.03
    tip = ph.tip()
    start = Joints(0.2, 0.0, ph.entry_theta_z - 5.0)
    bent = tip.place(start).joints.theta_x
    forward = tip.move(start + Joints(0.1, 0.0, 0.0)).joints.theta_x
    back = tip.move(start + Joints(0.1 - band / 2, 0.0, 0.0)).joints.theta_x
    assert forward > bent
    assert back == pytest.approx(forward), "within the play the tip does not follow the knob back"
    assert tip.move(start).joints.theta_x < forward
    # The same knob angle, reached from either side, bends the tip differently: hysteresis.
    from_above = tip.move(start + Joints(0.05, 0.0, 0.0)).joints.theta_x
    tip.place(start)
    from_below = tip.move(start + Joints(0.05, 0.0, 0.0)).joints.theta_x
    assert from_above > from_below


def test_roller_slip_loses_depth_rate_independently() -> None:
    ph = phantom(1)
    start = Joints(0.0, 0.0, ph.entry_theta_z - 6.0)
    one, many = ph.tip(), ph.tip()
    one.place(start)
    many.place(start)
    far = one.move(start + Joints(0.0, 0.0, 2.0)).joints.theta_z
    for k in range(1, 11):
        near = many.move(start + Joints(0.0, 0.0, 0.2 * k)).joints.theta_z
    travelled = (far - start.theta_z) * ph.config.scope.roller_radius_mm
    assert 0.6 * 10.0 < travelled < 10.0, "a share of the rollers' 10 mm is lost to slip"
    assert near == pytest.approx(far, abs=1e-9), "sampling the same path more often changes nothing"


def test_a_blocked_tip_does_not_store_the_rollers_travel() -> None:
    """Pushed into the papilla's face beside the orifice, the rollers slip: one step back frees it."""
    ph = phantom(1)
    knob = 0.45 / ph.config.scope.bend_gain
    tip, commanded = ph.tip(), Joints(knob, 0.0, ph.entry_theta_z - 12.0 / 5.0)
    placed = tip.place(commanded)
    for _ in range(12):
        commanded = commanded + Joints(0.0, 0.0, 0.4)
        placed = tip.move(commanded)
    held = placed.joints.theta_z
    assert held < commanded.theta_z - 1.0, "the tip stopped at the tissue while the rollers turned on"
    retreated = tip.move(commanded - Joints(0.0, 0.0, 0.4)).joints.theta_z
    assert retreated < held


def test_the_free_length_runs_straight_out_of_a_bend_into_the_wall() -> None:
    """Easy holds an unbent tip on the duct's axis (it meets tissue only at the stone); the default's
    14 mm free length does not, so inserting straight into the sharper bend ends in wall contact."""
    seed = STRICTURE_SEED
    contact = {}
    for name in ("default", "easy"):
        ph = phantom(seed, name)
        hit = None
        for mm in range(2, 80, 2):
            pose = ph.pose(Joints(0.0, 0.0, ph.entry_theta_z + mm / 5.0))
            if ph.anatomy.locate(pose, ph.config.scope.tip_radius_mm)[0] is Region.TISSUE:
                hit = mm
                break
        contact[name] = (hit, ph.anatomy.calculus_sigma)
    hit, stone = contact["default"]
    assert hit is not None and hit < stone - 8.0, contact
    hit, stone = contact["easy"]
    assert hit is None or hit > stone - 8.0, contact


# ------------------------------------------------------------------------------------- the duct


def test_a_stricture_narrows_the_duct_smoothly() -> None:
    a = phantom(STRICTURE_SEED).anatomy
    radii = a.trunk.radii
    assert radii.min() < 0.7 * a.duct_radius
    assert np.max(np.abs(np.diff(radii))) < 0.2 * a.duct_radius, "a smooth waist, no step"


def test_a_bifurcation_the_tip_enters_the_branch_it_points_into() -> None:
    ph = phantom(JUNCTION_SEED)
    a, scope = ph.anatomy, ph.config.scope
    assert a.junction_sigma is not None and a.side_branch is not None and a.stone_branch is not None
    # The side branch's direction in the tip's frame at the junction: bend toward it.
    depth = a.entry_depth_mm + a.junction_sigma
    _, _, right, down = a.guide_frame(depth - ph.conditions.tip.free_length_mm)
    side = a.side_branch.centreline.tangents[0]
    bend = np.array([side @ right, -(side @ down)])
    bend = 0.5 * bend / np.linalg.norm(bend) / scope.bend_gain
    beyond = depth + 6.0
    assert branch_at(a, scope, (float(bend[0]), float(bend[1])), beyond, 14.0) is Branch.SIDE
    assert branch_at(a, scope, (0.0, 0.0), beyond, 14.0) is Branch.STONE
    assert branch_at(a, scope, (float(bend[0]), float(bend[1])), depth - 2.0, 14.0) is Branch.STONE
    # Stateful: once in the side branch, bending back does not switch branches; withdrawing does.
    tip = ph.tip()
    commanded = Joints(float(bend[0]), float(bend[1]), (depth - 3.0) / scope.roller_radius_mm)
    tip.place(commanded)
    placed = tip.move(commanded + Joints(0.0, 0.0, 9.0 / scope.roller_radius_mm * 2))
    assert placed.branch is Branch.SIDE
    assert tip.move(Joints(0.0, 0.0, placed.joints.theta_z * 1.0 + 0.0)).branch is Branch.SIDE
    assert tip.move(Joints(0.0, 0.0, (depth - 4.0) / scope.roller_radius_mm * 0.95)).branch is Branch.STONE


def test_the_side_branch_is_never_the_lumen_to_follow() -> None:
    ph = phantom(JUNCTION_SEED)
    a = ph.anatomy
    assert a.junction_sigma is not None
    before = Joints(0.0, 0.0, (a.entry_depth_mm + a.junction_sigma - 4.0) / 5.0)
    view = ph.observe(before)
    lumen = view.truth.box(Target.LUMEN)
    assert lumen is not None and view.truth.branch == "stone"
    inside = TipPlacement(Joints(0.0, 0.0, (a.entry_depth_mm + a.junction_sigma + 6.0) / 5.0), Branch.SIDE)
    side = ph.observe(inside).truth
    assert side.branch == "side" and side.box(Target.LUMEN) is None, "nothing to follow in the side branch"
    assert side.box(Target.CALCULUS) is None


# --------------------------------------------------------------------------------- stones, motion


def test_several_stones_the_truth_boxes_the_one_seen_best() -> None:
    ph = phantom(3)
    assert len(ph.anatomy.stones) == 3
    start = ph.start_joints(Stage.CALCULUS_LOCALISATION, np.random.default_rng(2))
    truth = ph.observe(start).truth
    stone = truth.box(Target.CALCULUS)
    assert stone is not None and stone.area < 0.5


def test_the_duodenum_moves_under_the_scope_but_not_inside_the_duct() -> None:
    ph = phantom(1)
    motion = ph.conditions.motion
    assert motion.breathing_mm > 0 and motion.peristalsis_mm > 0
    entry = ph.start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(1))
    poses = [ph.pose(entry, t) for t in np.arange(0.0, 12.0, 0.5)]
    travel = max(float(np.linalg.norm(p.position - poses[0].position)) for p in poses)
    assert 0.3 < travel < 4.0
    boxes = {ph.observe(entry, t).truth.box(Target.PAPILLA) for t in (0.0, 1.0, 2.0)}
    assert len(boxes) > 1, "the papilla's box moves with it"
    deep = Joints(0.0, 0.0, ph.entry_theta_z + 2.0)
    assert np.array_equal(ph.pose(deep, 0.0).position, ph.pose(deep, 3.0).position)


def test_exposure_hunting_changes_the_picture_not_the_truth() -> None:
    ph = phantom(7)  # flicker 0.51 stops
    assert not ph.conditions.image.steady
    deep = Joints(0.0, 0.0, ph.entry_theta_z + 3.0 / 5.0)
    frames = [ph.observe(deep, t) for t in (0.0, 0.9, 1.8, 2.7)]
    means = [float(f.image.mean()) for f in frames]
    assert max(means) - min(means) > 5.0
    assert all(f.truth == frames[0].truth for f in frames)


# ------------------------------------------------------------------------------------ start poses


@pytest.mark.parametrize("seed", [2, 5])
def test_start_poses_from_which_driving_forward_alone_fails(seed: int) -> None:
    ph = phantom(seed)
    for stage in (Stage.ENTRY_NAVIGATION, Stage.LUMEN_TRAVERSAL):
        start = ph.start_joints(stage, np.random.default_rng(seed))
        assert not ph.forward_succeeds(stage, start), stage
        truth = ph.observe(ph.tip().place(start)).truth
        assert not truth.wall_contact and truth.box(stage.target) is not None
        # The supervisor's fallback retreats from there (a failed first decision) stay clear of the wall.
        assert ph.retreat_stays_clear(start, ph.difficulty.start_retreat_clear_steps), stage
    assert not ph.forward_succeeds(Stage.CALCULUS_LOCALISATION, Joints()), "forward is never a stop"


def test_the_forward_check_runs_only_where_the_difficulty_asks_for_it() -> None:
    """The easy preset (and a dataset: check_forward=False) never pays for the replayed forward check
    (they keep the plain one they had, so that their starts stay as they were)."""
    calls: list[Stage] = []

    class Counting(Phantom):
        def forward_succeeds(self, stage: Stage, start: Joints) -> bool:
            calls.append(stage)
            return super().forward_succeeds(stage, start)

    Counting(5, difficulty="easy").start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(5))
    Counting(5).start_joints(Stage.LUMEN_TRAVERSAL, np.random.default_rng(5), check_forward=False)
    assert calls == []
    Counting(5).start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(5))
    assert calls, "the default preset checks its entry starts"


def test_forward_with_the_supervisors_retreats_or_pushing_on_fails_from_the_starts() -> None:
    """Both ways the closed loop may answer a contact on the way in (the supervisor's retreats, bounded
    as the edge bounds them, or at the orifice a graze nobody sees) fail from a default start."""
    for seed in (2, 5):
        ph = phantom(seed)
        for stage in (Stage.ENTRY_NAVIGATION, Stage.LUMEN_TRAVERSAL):
            start = ph.start_joints(stage, np.random.default_rng(seed))
            assert not ph._forward_reaches(stage, start, retreat=True), (seed, stage)
        entry = ph.start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(seed))
        assert not ph._forward_reaches(Stage.ENTRY_NAVIGATION, entry, retreat=False), seed


def test_a_calculus_start_on_a_sharply_leaving_stone_branch_is_set_down_on_it() -> None:
    """Seed 5 (default): every scope set down near the stone points into the side branch; the start
    is set down on the stone branch, the calculus in view off-centre, and the rule solves it."""
    ph = phantom(5)
    assert ph.anatomy.side_branch is not None
    start = ph.start_joints(Stage.CALCULUS_LOCALISATION, np.random.default_rng(5))
    truth = ph.observe(ph.tip().place(start)).truth
    assert truth.branch == "stone" and not truth.wall_contact
    assert truth.box(Target.CALCULUS) is not None and not truth.calculus_centred
    assert _oracle(ph, Stage.CALCULUS_LOCALISATION, start)[0]
    # Without the hint the same joints point into the side branch, where nothing is to be found.
    plain = TipMechanics(ph.conditions.tip, ph.anatomy, ph.config.scope)
    assert ph.observe(plain.place(start)).truth.branch == "side"


def test_the_lumen_is_the_way_on_where_the_duct_ahead_is_lit() -> None:
    """A stricture ahead facing the light: the far view is lit (above the dark level) and only two
    shadow crescents beside it are dark. The lumen is the far view, not the crescent that happens to
    hold the deepest dark pixel."""
    ph = phantom(STRICTURE_SEED)
    h, w = 240, 320
    kind = np.full((h, w), Kind.DUCT, np.uint8)
    depth = np.full((h, w), 4.0, np.float32)  # the walls around
    value = np.full((h, w), 0.5, np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    hole = (yy - 120) ** 2 + (xx - 160) ** 2 < 30**2
    depth[hole], value[hole] = 16.0, 0.4  # the way on: far, lit
    for cx in (110, 215):  # dark crescents beside it, nearer
        crescent = (yy - 120) ** 2 + (xx - cx) ** 2 < 8**2
        depth[crescent], value[crescent] = 6.0 + (cx > 160), 0.05
    rendering = types.SimpleNamespace(kind=kind, depth=depth, value=value)
    duct = kind == Kind.DUCT
    dark_only = _lumen_box(duct & (value < ph.config.lumen_level), depth, ph.config.min_target_px)
    assert dark_only is not None and dark_only.centre[0] > 0.6, "brightness alone boxes a crescent"
    lumen = _lumen_box(ph._way_on(rendering, duct), depth, ph.config.min_target_px)  # type: ignore[arg-type]
    assert lumen is not None
    assert lumen.centre == pytest.approx((0.5, 0.5), abs=0.02) and lumen.w == pytest.approx(60 / w, abs=0.02)


def _oracle(ph: Phantom, stage: Stage, start: Joints, steps: int = 50) -> tuple[bool, int]:
    """The rule on the true boxes through the tip's mechanics at 2 Hz: (success, wall-contact frames)."""
    from edge_agent.config import KinematicsConfig
    from edge_agent.kinematics import clamp, delta

    kinematics, tip, setpoint, contacts = KinematicsConfig(), ph.tip(), Joints(), 0
    placed = tip.place(start)
    for step in range(steps):
        truth = ph.observe(placed, 0.5 * step).truth
        contacts += truth.wall_contact
        action = truth.label(stage).action
        if stage is Stage.CALCULUS_LOCALISATION:
            if action is Action.STOP:
                return truth.calculus_centred, contacts
        elif truth.success(stage):
            return True, contacts
        setpoint, _ = clamp(setpoint, setpoint + delta(action, kinematics), kinematics)
        placed = tip.move(start + setpoint)
    return False, contacts


def test_the_rule_on_the_truth_solves_the_default_phantom() -> None:
    episodes = [(seed, stage) for seed in (1, 2) for stage in Stage]
    done = [
        _oracle(phantom(seed), stage, phantom(seed).start_joints(stage, np.random.default_rng([seed, 7])))
        for seed, stage in episodes
    ]
    assert sum(ok for ok, _ in done) >= len(episodes) - 1, done


def test_wall_contact_happens_and_the_rule_recovers_from_it() -> None:
    """Pushed straight on from a lumen start, the tip meets the wall; the rule's retreat (wall →
    backward) frees it within the supervisor's four retreats, and the rule then still gets through."""
    ph = phantom(STRICTURE_SEED)
    start = ph.start_joints(Stage.LUMEN_TRAVERSAL, np.random.default_rng(5))
    tip = ph.tip()
    placed, commanded = tip.place(start), start
    for _ in range(30):
        if ph.observe(placed).truth.wall_contact:
            break
        commanded = commanded + Joints(0.0, 0.0, 0.4)
        placed = tip.move(commanded)
    assert ph.observe(placed).truth.wall_contact, "driving forward alone ends in wall contact"
    retreats = 0
    while ph.observe(placed).truth.wall_contact and retreats < 4:
        assert ph.observe(placed).truth.label(Stage.LUMEN_TRAVERSAL).action is Action.BACKWARD
        commanded = commanded - Joints(0.0, 0.0, 0.4)
        placed = tip.move(commanded)
        retreats += 1
    assert not ph.observe(placed).truth.wall_contact, f"still in contact after {retreats} retreats"
    assert _oracle(ph, Stage.LUMEN_TRAVERSAL, commanded)[0], "the rule gets through from there"


# ----------------------------------------------------------------------------------------- camera


def test_the_camera_renders_again_as_the_phantoms_clock_runs() -> None:
    ph = phantom(1)
    joints = [ph.start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(1))]
    camera = SimCamera(ph, lambda: Joints(), origin=joints[0], fps=60.0, seed=1)
    assert camera.noise_sigma == ph.conditions.image.noise_sigma
    camera.start()
    try:
        deadline = time.monotonic() + 10.0
        while camera.renders < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        camera.read_latest(max_age_s=2.0)
        assert camera.truth is not None
        assert camera.renders >= 3, "a moving duodenum is rendered again as the phantom's clock runs"
    finally:
        camera.stop()


def test_hard_is_harder_than_default() -> None:
    for field in ("backlash_rad", "insertion_slip"):
        assert getattr(HARD.tip, field)[0] >= getattr(DEFAULT.tip, field)[0]
    assert HARD.duct.bifurcation_probability > DEFAULT.duct.bifurcation_probability
    assert dataclasses.replace(DEFAULT, name="x") != DEFAULT
    assert math.isclose(DEFAULT.image.motion_blur_s, 1 / 60)
