"""The simulated ERCP phantom: images from the tip for motor angles, ground truth, stage starts.

``Phantom(seed, difficulty=...)`` draws one anatomy (sim.anatomy), its conditions (sim.difficulty:
the scope's mechanics, the duodenum's motion, the image's degradations) and appearance from
``seed`` and renders it (sim.render): a pure function of (seed, difficulty). ``observe(where, t_s)``
is a pure function of where the tip is and the time: the same placement at the same time gives the
same picture and the same ``GroundTruth``. ``where`` is a ``TipPlacement`` (effective joints and
branch, from ``tip()``'s ``TipMechanics``, which remember backlash, slip and the branch taken) or
plain joints (taken as effective, the branch the tip points into). ``t_s`` matters only where the
phantom moves (breathing, peristalsis) or its exposure hunts: ``conditions.time_varying``.

Ground truth, per the paper (Sec. III-B, V-A), at the render resolution and normalised:

* ``boxes[Target.PAPILLA]``: the papilla cap, with what is seen through its orifice;
  ``LUMEN``: the lumen of the duct on the way to the stones (a bifurcation's side branch is not
  it): of the duct's pixels that are dark (noise-free brightness below ``lumen_level``) or seen at
  least ``lumen_depth_fraction`` as far as the deepest view (the way on where it is lit), the
  connected region holding the deepest view; ``CALCULUS``: the calculus seen best (most pixels lit enough to be seen,
  ``calculus_visible_level``, from inside the duct);
  ``WALL``: the whole image when in wall contact. A target that is not visible has no box.
* ``wall_contact``: the tip is pressed into tissue (sim.anatomy), or tissue nearer than ``contact_mm``
  covers at least ``contact_fraction`` of the view (the occluded, degraded views the paper labels as
  wall contact; floating debris is not tissue). It arises from the geometry only, never from the picture.
* success (``GroundTruth.success``): entry — the tip is at the orifice (within ``entry_margin_mm``
  and inside it by the tip's radius) or through it; lumen — a calculus is discovered (its box
  covers ``calculus_discovered_area``); calculus — centred within the 44 px focus region and close
  (box ≥ ``RuleConfig.calculus_close_area``), the rule's stop condition.
* ``GroundTruth.label(stage)``: the paper's rule (eq. 3) on the true box, the supervision a dataset
  made from the phantom would carry (and the oracle policy).

Duodenal motion moves the anatomy relative to the tip while the tip is in the duodenum (fading out
over the last 3 mm before the orifice: once cannulated the scope moves with the papilla).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from edge_agent.config import SupervisorConfig
from services.decision_rule import RuleConfig, RuleDecision, decide, is_centred
from services.domain import WHOLE_IMAGE, Box, Joints, Stage, Target
from sim.anatomy import Anatomy, Branch, Pose, Region, ScopeConfig
from sim.difficulty import Conditions, Difficulty, preset
from sim.raycast import OFF_WALL, SIDE_END, STONE_SURFACE, Kind
from sim.render import RenderConfig, Renderer, Rendering
from sim.tip import TipMechanics, TipPlacement, branch_at

Where = Joints | TipPlacement


@dataclass(frozen=True, slots=True)
class PhantomConfig:
    scope: ScopeConfig = field(default_factory=ScopeConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    rule: RuleConfig = field(default_factory=RuleConfig)
    # Tissue nearer than this counts as touching the lens, mm.
    contact_mm: float = 2.0
    # Fraction of the view that near tissue must cover for wall contact.
    contact_fraction: float = 0.5
    # Noise-free display brightness below which the duct counts as the dark lumen.
    lumen_level: float = 0.2
    # … and the duct seen at least this fraction as far as the deepest view counts as the lumen too:
    # the way on where it is lit (a stricture or bend ahead faces the light), not a shadow beside it.
    lumen_depth_fraction: float = 0.6
    # Display brightness from which the calculus counts as visible.
    calculus_visible_level: float = 0.15
    # The calculus counts as discovered (lumen traversal's success) once its box covers this much of
    # the image: clearly more than just visible, so that a bend right after does not lose it again.
    calculus_discovered_area: float = 0.005
    # Smallest visible target, pixels of the render resolution (320×240: 40 px ≈ 13×13 px at 640×480).
    min_target_px: int = 40
    # The tip counts as at the papilla entry from this far before the orifice plane, mm.
    entry_margin_mm: float = 0.5
    # Duodenal motion fades out over this many mm before the orifice (sigma −3 … 0, see the docstring).
    motion_fade_mm: float = 3.0
    # Roller steps of the constant-forward check of start poses (Difficulty.start_constant_action_fails),
    # and how many starts are checked before one is taken unchecked (a duct forward alone gets through).
    constant_check_steps: int = 50
    constant_check_starts: int = 20


@dataclass(frozen=True, slots=True)
class GroundTruth:
    boxes: dict[Target, Box | None]
    wall_contact: bool
    entry_reached: bool
    calculus_discovered: bool
    calculus_centred: bool
    region: str  # duodenum, duct or tissue
    depth_mm: float  # insertion depth along the guide
    orifice_distance_mm: float  # from the tip to the orifice plane (negative: through it)
    calculus_distance_mm: float  # from the tip to the first calculus' centre
    branch: str = Branch.STONE.name.lower()  # the duct branch the tip is on: stone or side

    def box(self, target: Target) -> Box | None:
        return self.boxes.get(target)

    def label(self, stage: Stage, rule: RuleConfig | None = None) -> RuleDecision:
        """The paper's label for this view in ``stage``: its rule applied to the true box (eq. 3, 6)."""
        return decide(stage, self.box(stage.target), wall_contact=self.wall_contact, config=rule or RuleConfig())

    def success(self, stage: Stage) -> bool:
        """The paper's success criterion of ``stage`` (Sec. V-A)."""
        if stage is Stage.ENTRY_NAVIGATION:
            return self.entry_reached
        if stage is Stage.LUMEN_TRAVERSAL:
            return self.calculus_discovered
        return self.calculus_centred


@dataclass(frozen=True, slots=True)
class SimView:
    image: np.ndarray  # 480×640×3 uint8 BGR
    truth: GroundTruth
    pose: Pose


class Phantom:
    """One randomised phantom (anatomy, conditions, appearance, lighting) drawn from ``seed``."""

    def __init__(
        self, seed: int, config: PhantomConfig = PhantomConfig(), difficulty: str | Difficulty = "default"
    ) -> None:
        self.seed, self.config = seed, config
        self.difficulty = preset(difficulty)
        self.conditions = Conditions.draw(seed, self.difficulty)
        self.anatomy = Anatomy.sample(np.random.default_rng([seed, 0x5EED]), self.difficulty, seed)
        self._start_branch: Branch | None = None  # where tip() sets the scope down past the junction
        self._renderer = Renderer(self.anatomy, config.scope, config.render, self.conditions.image)
        # Which surface ids (sim.raycast) belong to each branch past a bifurcation: walls and far end.
        self._side_surfaces, self._stone_surfaces = np.zeros(256, bool), np.zeros(256, bool)
        self._side_surfaces[SIDE_END] = self._stone_surfaces[OFF_WALL] = True
        for index, (branch, _) in enumerate(self.anatomy.segments()):
            self._side_surfaces[index] = branch is self.anatomy.side_branch
            self._stone_surfaces[index] = branch is self.anatomy.stone_branch

    @property
    def entry_theta_z(self) -> float:
        """Roller angle that puts the unbent tip at the orifice, rad."""
        return self.anatomy.entry_depth_mm / self.config.scope.roller_radius_mm

    def tip(self) -> TipMechanics:
        """Fresh mechanics of this phantom's scope: ``place`` it, then ``move`` it with the drives (set
        down on the stone branch after a calculus start that needs it: ``start_joints``)."""
        return TipMechanics(self.conditions.tip, self.anatomy, self.config.scope, self._start_branch)

    def placement(self, where: Where) -> TipPlacement:
        """``where`` as a placement: joints are taken as effective, on the branch the tip points into."""
        if isinstance(where, TipPlacement):
            return where
        scope = self.config.scope
        bend = (where.theta_x, where.theta_y)
        branch = branch_at(
            self.anatomy, scope, bend, scope.roller_radius_mm * where.theta_z, self.conditions.tip.free_length_mm
        )
        return TipPlacement(where, branch)

    def pose(self, where: Where, t_s: float = 0.0) -> Pose:
        """The camera pose at ``where`` and time ``t_s`` (the duodenum's motion applied)."""
        placed = self.placement(where)
        pose = self.anatomy.tip_pose(
            placed.joints, self.config.scope, placed.branch, self.conditions.tip.free_length_mm
        )
        motion = self.conditions.motion
        if motion.still:
            return pose
        sigma = pose.depth_mm - self.anatomy.entry_depth_mm
        weight = 1.0 - _smoothstep(-self.config.motion_fade_mm, 0.0, sigma)
        if weight <= 0.0:
            return pose
        return Pose(pose.position - weight * motion.offset(t_s), pose.rotation, pose.depth_mm, pose.branch)

    def render(self, where: Where, t_s: float = 0.0) -> np.ndarray:
        return self.observe(where, t_s).image

    def observe(self, where: Where, t_s: float = 0.0, smear_px: tuple[float, float] = (0.0, 0.0)) -> SimView:
        """Render the view at ``where`` and time ``t_s`` and its ground truth. ``smear_px``: how far
        the scope's own motion moved the picture during the exposure (motion blur; the duodenum's
        motion adds its own)."""
        pose = self.pose(where, t_s)
        image = self.conditions.image
        if image.motion_blur_s and not self.conditions.motion.still:
            smear_px = self._motion_smear(pose, t_s, smear_px)
        rendering = self._renderer.render(pose, image.exposure_gain(t_s), smear_px if image.motion_blur_s else (0, 0))
        return SimView(rendering.image, self._truth(pose, rendering), pose)

    def _motion_smear(self, pose: Pose, t_s: float, smear_px: tuple[float, float]) -> tuple[float, float]:
        """The scope's smear plus the duodenum's: its displacement during the exposure, projected at
        a typical viewing distance (20 mm)."""
        sigma = pose.depth_mm - self.anatomy.entry_depth_mm
        weight = 1.0 - _smoothstep(-self.config.motion_fade_mm, 0.0, sigma)
        if weight <= 0.0:
            return smear_px
        blur_s = self.conditions.image.motion_blur_s
        motion = self.conditions.motion
        moved = weight * (motion.offset(t_s + blur_s) - motion.offset(t_s))
        in_camera = pose.rotation.T @ moved  # the anatomy moves, so the picture moves with it
        scale = self.config.scope.focal_px / 20.0
        return smear_px[0] + float(in_camera[0]) * scale, smear_px[1] + float(in_camera[1]) * scale

    def start_joints(self, stage: Stage, rng: np.random.Generator, *, check_forward: bool = True) -> Joints:
        """A random start pose for ``stage`` (the paper's random start in the vicinity of the target).

        entry: 20–30 mm before the papilla, bent 0.25–0.5 rad so that it is visible off-centre (0.15 rad
        more after 5 and after 10 starts from which forward alone gets in); lumen: 2–5 mm inside
        the orifice, the calculus not yet discovered; calculus: 13–21 mm before the stone (7–15 mm
        after 40 tries, where it stays hidden farther off), which is visible off-centre. None of them
        is in wall contact; where the difficulty asks for it (``start_constant_action_fails``,
        ``start_retreat_clear_steps``) and ``check_forward`` (a dataset need not pay for it), driving
        forward alone from an entry or lumen start fails and the fallback's retreats from it stay clear.
        """
        self._start_branch = None
        found, fallback = self._search_start(stage, rng, check_forward)
        if found is None and stage is Stage.CALCULUS_LOCALISATION and self.anatomy.side_branch is not None:
            # Where every scope set down near the stone points into the side branch (a stone branch
            # leaving at a sharp angle), the start is set down on the stone branch, as the clinician
            # who brought it there would have it.
            self._start_branch = Branch.STONE
            found, _ = self._search_start(stage, rng, check_forward)
            if found is None:
                self._start_branch = None
        if found is not None:
            return found
        if fallback is None:
            raise RuntimeError(f"phantom seed {self.seed}: no start pose for {stage.label} without wall contact")
        return fallback

    def _search_start(
        self, stage: Stage, rng: np.random.Generator, check_forward: bool
    ) -> tuple[Joints | None, Joints | None]:
        """``start_joints``' draws: (a start that meets every condition or None, the first one clear of
        the wall or None)."""
        a, scope = self.anatomy, self.config.scope
        fallback: Joints | None = None
        checks = 0  # starts checked against a constant forward so far
        for attempt in range(60):
            if stage is Stage.ENTRY_NAVIGATION:
                # Where forward gets in from every such start, later tries bend farther off the way in.
                wider = 0.15 * min(checks // 5, 2)
                depth, bend = a.entry_depth_mm - rng.uniform(20.0, 30.0), rng.uniform(0.25, 0.5) + wider
            elif stage is Stage.LUMEN_TRAVERSAL:
                # In a duct that forward alone gets through from such starts, later tries point farther
                # off its axis, at the wall (seed 3117: from 3 of 11 lumen starts forward reached the stone).
                wider = 0.12 * min(checks // 5, 3)
                depth, bend = a.entry_depth_mm + rng.uniform(2.0, 5.0), rng.uniform(0.04, 0.22) + wider
            else:  # where the stone stays hidden (a stricture, a bend), later tries start nearer it
                nearer = 6.0 * min(attempt // 20, 2) / 2.0
                depth = a.entry_depth_mm + a.calculus_sigma - rng.uniform(13.0 - nearer, 21.0 - nearer)
                bend = rng.uniform(0.08, 0.3)
            heading = rng.uniform(0.0, 2.0 * math.pi)
            knob = bend / scope.bend_gain
            joints = Joints(knob * math.cos(heading), knob * math.sin(heading), depth / scope.roller_radius_mm)
            truth = self.observe(self.tip().place(joints)).truth  # where the scope set down there is
            if truth.wall_contact:
                continue
            fallback = fallback or joints
            target = truth.box(stage.target)
            if target is None:
                continue
            size = (self.config.render.out_width, self.config.render.out_height)
            if stage is Stage.ENTRY_NAVIGATION and is_centred(target, *size, self.config.rule):
                continue
            if stage is Stage.LUMEN_TRAVERSAL and truth.calculus_discovered:
                continue
            if stage is Stage.CALCULUS_LOCALISATION and truth.calculus_centred:
                continue
            steps = self.difficulty.start_retreat_clear_steps if stage is not Stage.CALCULUS_LOCALISATION else 0
            if check_forward and not self.retreat_stays_clear(joints, steps):
                continue  # in the duct a retreat meets the wall near any start (where the duct holds it)
            if self.difficulty.start_constant_action_fails and check_forward:
                checks += 1
                if checks <= self.config.constant_check_starts and self.forward_succeeds(stage, joints):
                    continue
            elif self._forward_until_contact(stage, joints):
                continue  # easy presets and datasets keep the starts they had before the replay above
            return joints, fallback
        return None, fallback

    def retreat_stays_clear(self, start: Joints, steps: int) -> bool:
        """Whether ``steps`` backward steps from ``start`` (the mechanics included, the duodenum
        moving, one step every 0.5 s) meet no wall contact (rendered: contact is what the view shows)."""
        tip = self.tip()
        placed = tip.place(start)
        commanded = start
        for k in range(steps):
            commanded = commanded - Joints(0.0, 0.0, 0.4)  # KinematicsConfig.insertion_step_rad: backward
            placed = tip.move(commanded)
            if self.observe(placed, 0.5 * (k + 1)).truth.wall_contact:
                return False
        return True

    def forward_succeeds(self, stage: Stage, start: Joints) -> bool:
        """Whether inserting alone from ``start`` meets ``stage``'s criterion within
        ``constant_check_steps`` decisions at 2 Hz, the mechanics included and the duodenum moving, in
        either of two ways the closed loop may answer a contact: with the edge supervisor's answer
        replayed (``SupervisorConfig``: each decision while the tip touches tissue is a retreat
        instead, at most ``max_fallback_steps`` in a row and ``max_wall_contacts_per_stage`` in all,
        one more latches a fault: failure; forward goes on once the tip is clear), or, for entry,
        unanswered (a graze of the orifice's rim the local detector misses: forward goes on; in the
        duct the wall fills the view and is seen). A tip that stops advancing without a retreat fails.
        Calculus localisation needs a stop, which forward never is: False.

        Followed on the geometry alone, without rendering (it runs for every start drawn): contact is
        the tip pressed into tissue; entry is the geometric criterion itself; for lumen traversal a
        calculus counts as discovered once it is in the lens' field, in sight through the duct and its
        apparent area reaches ``calculus_discovered_area`` (``_stone_in_sight``), which errs toward
        "discovered"."""
        if stage is Stage.CALCULUS_LOCALISATION:
            return False
        if self._forward_reaches(stage, start, retreat=True):
            return True
        return stage is Stage.ENTRY_NAVIGATION and self._forward_reaches(stage, start, retreat=False)

    def _forward_reaches(self, stage: Stage, start: Joints, *, retreat: bool) -> bool:
        """``forward_succeeds`` with the supervisor's retreats replayed (``retreat``), or with a contact
        that nothing answers (the local detector may miss a graze of the orifice's rim: the tip is
        pushed on while it still advances)."""
        tip, radius, bounds = self.tip(), self.config.scope.tip_radius_mm, SupervisorConfig()
        placed = tip.place(start)
        step = Joints(0.0, 0.0, 0.4)  # KinematicsConfig.insertion_step_rad: the edge's forward
        commanded, in_a_row, contacts, contact = start, 0, 0, False
        for k in range(self.config.constant_check_steps):
            if contact:  # the supervisor's retreat replaces the decision
                in_a_row, contacts = in_a_row + 1, contacts + 1
                if in_a_row > bounds.max_fallback_steps or contacts > bounds.max_wall_contacts_per_stage:
                    return False
                commanded = commanded - step
            else:
                in_a_row = 0
                commanded = commanded + step
            before = placed.joints.theta_z
            placed = tip.move(commanded)
            pose = self.pose(placed, 0.5 * (k + 1))
            region = self.anatomy.locate(pose, radius)[0]
            contact = retreat and region is Region.TISSUE
            if not contact and in_a_row == 0 and placed.joints.theta_z - before < 1e-6:
                return False  # blocked without contact: forward no longer gets anywhere
            if stage is Stage.ENTRY_NAVIGATION and self._entry_reached(pose, region):
                return True
            if stage is Stage.LUMEN_TRAVERSAL and region is Region.DUCT and self._stone_in_sight(pose):
                return True
        return False

    def _forward_until_contact(self, stage: Stage, start: Joints) -> bool:
        """The earlier, plainer check: forward alone from ``start``, the duodenum still, until the tip
        first touches tissue or stops advancing (no retreat replayed)."""
        if stage is Stage.CALCULUS_LOCALISATION:
            return False
        tip, radius = self.tip(), self.config.scope.tip_radius_mm
        placed = tip.place(start)
        commanded = start
        for _ in range(self.config.constant_check_steps):
            commanded = commanded + Joints(0.0, 0.0, 0.4)  # KinematicsConfig.insertion_step_rad
            before = placed.joints.theta_z
            placed = tip.move(commanded)
            pose = self.pose(placed)
            region = self.anatomy.locate(pose, radius)[0]
            if region is Region.TISSUE or placed.joints.theta_z - before < 1e-6:
                return False
            if stage is Stage.ENTRY_NAVIGATION and self._entry_reached(pose, region):
                return True
            if stage is Stage.LUMEN_TRAVERSAL and region is Region.DUCT and self._stone_in_sight(pose):
                return True
        return False

    def _stone_in_sight(self, pose: Pose) -> bool:
        """A calculus within the field (76° off the axis), not hidden by the duct's wall on the way (the
        line to it stays inside the tip's branch) and large enough to count as discovered."""
        cfg, a = self.config, self.anatomy
        pixels = cfg.render.out_width * cfg.render.out_height
        for stone in a.stones if pose.branch is Branch.STONE else ():
            offset = stone.centre - pose.position
            distance = float(np.linalg.norm(offset))
            size = float(np.mean(stone.axes))
            if distance <= size:
                return True
            if math.acos(min(1.0, float(offset @ pose.rotation[:, 2]) / distance)) > math.radians(76.0):
                continue
            apparent = math.pi * (cfg.scope.focal_px * size / distance) ** 2 / pixels
            if apparent < cfg.calculus_discovered_area:
                continue
            reach = (distance - size) / distance
            line = (pose.position + f * reach * offset for f in np.linspace(0.1, 1.0, 10))
            if all(a.duct_point(p, pose.branch) for p in line):
                return True
        return False

    def _entry_reached(self, pose: Pose, region: Region) -> bool:
        cfg, a = self.config, self.anatomy
        if region is Region.TISSUE:
            return False
        return region is Region.DUCT or (
            a.past_orifice(pose.position) >= -cfg.entry_margin_mm
            and a.orifice_offset(pose.position) <= a.orifice_radius - cfg.scope.tip_radius_mm
        )

    def _truth(self, pose: Pose, r: Rendering) -> GroundTruth:
        cfg, a = self.config, self.anatomy
        inside = r.region is Region.TISSUE
        near = float(np.mean((r.depth < cfg.contact_mm) & (r.kind != Kind.DEBRIS)))
        contact = inside or near >= cfg.contact_fraction
        papilla = (r.kind == Kind.PAPILLA) | r.through_orifice
        duct = (r.kind == Kind.DUCT) | (r.kind == Kind.DUCT_END)
        lumen = None
        if a.side_branch is None:
            lumen = _lumen_box(self._way_on(r, duct), r.depth, cfg.min_target_px)
        elif pose.branch is Branch.STONE:
            # Past a bifurcation the way on is the stone branch: seen from the trunk, its lumen, or
            # where that is hidden (a bend, a stricture) its opening; the trunk's own lumen while the
            # branch is not in view. Never the side branch.
            opening = self._stone_surfaces[r.surface] & (r.kind != Kind.TISSUE)
            lumen = _lumen_box(self._way_on(r, duct & opening), r.depth, cfg.min_target_px)
            if lumen is None:
                lumen = _lumen_box(opening, r.depth, cfg.min_target_px)
            if lumen is None:
                way = self._way_on(r, duct & ~self._side_surfaces[r.surface])
                lumen = _lumen_box(way, r.depth, cfg.min_target_px)
        stone = self._stone_box(r)
        boxes: dict[Target, Box | None] = {
            Target.PAPILLA: None if inside else _box_of(papilla, cfg.min_target_px),
            Target.LUMEN: None if inside else lumen,
            # Glimpsed through the orifice from the duodenum it would be a few dim pixels: not "seen".
            Target.CALCULUS: stone if r.region is Region.DUCT else None,
            Target.WALL: WHOLE_IMAGE if contact else None,
        }
        stone_box = boxes[Target.CALCULUS]
        centred = (
            stone_box is not None
            and not contact
            and is_centred(stone_box, cfg.render.out_width, cfg.render.out_height, cfg.rule)
            and stone_box.area >= cfg.rule.calculus_close_area
        )
        discovered = stone_box is not None and not contact and stone_box.area >= cfg.calculus_discovered_area
        return GroundTruth(
            boxes=boxes,
            wall_contact=contact,
            entry_reached=self._entry_reached(pose, r.region),
            calculus_discovered=discovered,
            calculus_centred=centred,
            region=r.region.value,
            depth_mm=pose.depth_mm,
            orifice_distance_mm=-a.past_orifice(pose.position),
            calculus_distance_mm=float(np.linalg.norm(pose.position - a.calculus_centre)),
            branch=pose.branch.name.lower(),
        )

    def _way_on(self, r: Rendering, duct: np.ndarray) -> np.ndarray:
        """The lumen's pixels among ``duct``: dark (noise-free brightness below ``lumen_level``) or seen
        at least ``lumen_depth_fraction`` as far as the deepest of them. Brightness alone fails where
        the duct ahead faces the light (a stricture, a bend): the way on is lit there and only shadow
        crescents beside it are dark, so the dark region holding the deepest pixel jumps between them
        as the tip bends, or there is none."""
        if not duct.any():
            return duct
        far = r.depth >= self.config.lumen_depth_fraction * float(r.depth[duct].max())
        return duct & ((r.value < self.config.lumen_level) | far)

    def _stone_box(self, r: Rendering) -> Box | None:
        """The box of the calculus with most visible pixels (the one a labeller would box)."""
        seen = np.flatnonzero(((r.kind == Kind.CALCULUS) & (r.value >= self.config.calculus_visible_level)).reshape(-1))
        if seen.size < self.config.min_target_px:
            return None
        ids = r.surface.reshape(-1)[seen]
        counts = np.bincount(ids - STONE_SURFACE)
        best = int(np.argmax(counts))
        if counts[best] < self.config.min_target_px:
            return None
        mask = np.zeros(r.kind.size, bool)
        mask[seen[ids == STONE_SURFACE + best]] = True
        return _box_of(mask.reshape(r.kind.shape), self.config.min_target_px)


def _smoothstep(edge0: float, edge1: float, x: float) -> float:
    s = min(max((x - edge0) / (edge1 - edge0), 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def _box_of(mask: np.ndarray, min_px: int) -> Box | None:
    """Normalised bounding box of ``mask``'s pixels, or None when fewer than ``min_px``."""
    if int(np.count_nonzero(mask)) < min_px:
        return None
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    x0, x1, y0, y1 = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
    return Box(x0 / w, y0 / h, (x1 - x0) / w, (y1 - y0) / h)


def _lumen_box(mask: np.ndarray, depth: np.ndarray, min_px: int) -> Box | None:
    """Bounding box of the 8-connected region of ``mask`` that holds its deepest pixel (the way on:
    through a stricture, the hole rather than a shadowed crescent before it), or of the largest
    region where that one is too small; None when every region is too small."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return None
    deepest = int(labels.reshape(-1)[int(np.argmax(np.where(mask, depth, -1.0)))])
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    best = deepest if stats[deepest, cv2.CC_STAT_AREA] >= min_px else largest
    x, y, w, h, area = (int(v) for v in stats[best])
    if area < min_px:
        return None
    height, width = mask.shape
    return Box(x / width, y / height, w / width, h / height)
