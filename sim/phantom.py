"""The simulated ERCP phantom: images from the tip for motor angles, ground truth, stage starts.

``Phantom(seed)`` draws one anatomy (sim.anatomy), lighting and appearance from ``seed`` and renders
it (sim.render). ``observe(joints)`` is a pure function of the three motor angles: the same angles
give the same picture and the same ``GroundTruth``.

Ground truth, per the paper (Sec. III-B, V-A), at the render resolution and normalised:

* ``boxes[Target.PAPILLA]``: the papilla cap, with what is seen through its orifice; ``LUMEN``: the
  dark lumen of the duct (noise-free brightness below ``lumen_level``), largest connected region;
  ``CALCULUS``: the stone, from inside the duct, where it is lit enough to be seen
  (``calculus_visible_level``); ``WALL``:
  the whole image when in wall contact. A target that is not visible has no box.
* ``wall_contact``: the tip is pressed into tissue (sim.anatomy), or tissue nearer than ``contact_mm``
  covers at least ``contact_fraction`` of the view (the occluded, degraded views the paper labels as
  wall contact). It arises from the geometry only, never from the picture.
* success (``GroundTruth.success``): entry — the tip is at the orifice (within ``entry_margin_mm``
  and inside it by the tip's radius) or through it; lumen — the calculus is discovered (its box
  covers ``calculus_discovered_area``); calculus — centred within the 44 px focus region and close
  (box ≥ ``RuleConfig.calculus_close_area``), the rule's stop condition.
* ``GroundTruth.label(stage)``: the paper's rule (eq. 3) on the true box, the supervision a dataset
  made from the phantom would carry (and the oracle policy of the tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.decision_rule import RuleConfig, RuleDecision, decide, is_centred
from services.domain import WHOLE_IMAGE, Box, Joints, Stage, Target
from sim.anatomy import Anatomy, Pose, Region, ScopeConfig
from sim.raycast import Kind
from sim.render import RenderConfig, Renderer, Rendering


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
    # Display brightness from which the calculus counts as visible.
    calculus_visible_level: float = 0.15
    # The calculus counts as discovered (lumen traversal's success) once its box covers this much of
    # the image: clearly more than just visible, so that a bend right after does not lose it again.
    calculus_discovered_area: float = 0.005
    # Smallest visible target, pixels of the render resolution (320×240: 40 px ≈ 13×13 px at 640×480).
    min_target_px: int = 40
    # The tip counts as at the papilla entry from this far before the orifice plane, mm.
    entry_margin_mm: float = 0.5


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
    calculus_distance_mm: float  # from the tip to the calculus centre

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
    """One randomised phantom (anatomy, appearance, lighting) drawn from ``seed``."""

    def __init__(self, seed: int, config: PhantomConfig = PhantomConfig()) -> None:
        self.seed, self.config = seed, config
        self.anatomy = Anatomy.sample(np.random.default_rng([seed, 0x5EED]))
        self._renderer = Renderer(self.anatomy, config.scope, config.render)

    @property
    def entry_theta_z(self) -> float:
        """Roller angle that puts the unbent tip at the orifice, rad."""
        return self.anatomy.entry_depth_mm / self.config.scope.roller_radius_mm

    def pose(self, joints: Joints) -> Pose:
        return self.anatomy.tip_pose(joints, self.config.scope)

    def render(self, joints: Joints) -> np.ndarray:
        return self.observe(joints).image

    def observe(self, joints: Joints) -> SimView:
        """Render the view for motor angles ``joints`` and its ground truth."""
        pose = self.pose(joints)
        rendering = self._renderer.render(pose)
        return SimView(rendering.image, self._truth(pose, rendering), pose)

    def start_joints(self, stage: Stage, rng: np.random.Generator) -> Joints:
        """A random start pose for ``stage`` (the paper's random start in the vicinity of the target).

        entry: 20–30 mm before the papilla, bent so that it is visible off-centre; lumen: 2–5 mm inside
        the orifice, the calculus not yet discovered; calculus: 13–21 mm before the stone, which is
        visible off-centre. None of them is in wall contact.
        """
        a, scope = self.anatomy, self.config.scope
        fallback: Joints | None = None
        for _ in range(60):
            if stage is Stage.ENTRY_NAVIGATION:
                depth, bend = a.entry_depth_mm - rng.uniform(20.0, 30.0), rng.uniform(0.25, 0.5)
            elif stage is Stage.LUMEN_TRAVERSAL:
                depth, bend = a.entry_depth_mm + rng.uniform(2.0, 5.0), rng.uniform(0.04, 0.22)
            else:
                depth = a.entry_depth_mm + a.calculus_sigma - rng.uniform(13.0, 21.0)
                bend = rng.uniform(0.08, 0.3)
            heading = rng.uniform(0.0, 2.0 * math.pi)
            knob = bend / scope.bend_gain
            joints = Joints(knob * math.cos(heading), knob * math.sin(heading), depth / scope.roller_radius_mm)
            truth = self.observe(joints).truth
            if truth.wall_contact:
                continue
            fallback = fallback or joints
            target = truth.box(stage.target)
            if target is None:
                continue
            size = (self.config.render.out_width, self.config.render.out_height)
            if stage is Stage.ENTRY_NAVIGATION and not is_centred(target, *size, self.config.rule):
                return joints
            if stage is Stage.LUMEN_TRAVERSAL and not truth.calculus_discovered:
                return joints
            if stage is Stage.CALCULUS_LOCALISATION and not truth.calculus_centred:
                return joints
        if fallback is None:
            raise RuntimeError(f"phantom seed {self.seed}: no start pose for {stage.label} without wall contact")
        return fallback

    def _truth(self, pose: Pose, r: Rendering) -> GroundTruth:
        cfg, a = self.config, self.anatomy
        inside = r.region is Region.TISSUE
        near = float(np.mean(r.depth < cfg.contact_mm))
        contact = inside or near >= cfg.contact_fraction
        papilla = (r.kind == Kind.PAPILLA) | r.through_orifice
        in_duct = (r.kind == Kind.DUCT) | (r.kind == Kind.DUCT_END)
        lumen = _largest_box(in_duct & (r.value < cfg.lumen_level), cfg.min_target_px)
        stone = _box_of((r.kind == Kind.CALCULUS) & (r.value >= cfg.calculus_visible_level), cfg.min_target_px)
        boxes: dict[Target, Box | None] = {
            Target.PAPILLA: None if inside else _box_of(papilla, cfg.min_target_px),
            Target.LUMEN: None if inside else lumen,
            # Glimpsed through the orifice from the duodenum it would be a few dim pixels: not "seen".
            Target.CALCULUS: stone if r.region is Region.DUCT else None,
            Target.WALL: WHOLE_IMAGE if contact else None,
        }
        past = a.past_orifice(pose.position)
        entry = not inside and (
            r.region is Region.DUCT
            or (
                past >= -cfg.entry_margin_mm
                and a.orifice_offset(pose.position) <= a.orifice_radius - cfg.scope.tip_radius_mm
            )
        )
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
            entry_reached=entry,
            calculus_discovered=discovered,
            calculus_centred=centred,
            region=r.region.value,
            depth_mm=pose.depth_mm,
            orifice_distance_mm=-past,
            calculus_distance_mm=float(np.linalg.norm(pose.position - a.calculus_centre)),
        )


def _box_of(mask: np.ndarray, min_px: int) -> Box | None:
    """Normalised bounding box of ``mask``'s pixels, or None when fewer than ``min_px``."""
    if int(np.count_nonzero(mask)) < min_px:
        return None
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    x0, x1, y0, y1 = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
    return Box(x0 / w, y0 / h, (x1 - x0) / w, (y1 - y0) / h)


def _largest_box(mask: np.ndarray, min_px: int) -> Box | None:
    """Bounding box of the largest 8-connected region of ``mask``, or None when it is too small."""
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h, area = (int(v) for v in stats[best])
    if area < min_px:
        return None
    height, width = mask.shape
    return Box(x / width, y / height, w / width, h / height)
