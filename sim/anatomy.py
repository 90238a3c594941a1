"""The phantom's randomised anatomy and where the scope's tip sits in it for given motor angles.

World frame, millimetres. The duodenum is a tube of radius ``duodenum_radius`` along the world x
axis. The papilla is a spherical cap on its far wall (+z) whose apex ``orifice`` is the entry of the
bile duct. The duct leaves the orifice along the approach direction ``approach`` and curves gently
(a circular arc of curvature ``duct_curvature``), rendered as a chain of mitred straight cylinders
whose vertices lie on the arc. A calculus (an ellipsoid) rests against the duct wall.

The scope (``ScopeConfig``). Its shaft follows a guide path: a straight approach across the duodenum
to the orifice, then the duct's centreline (a flexible scope in a narrow duct is held on the axis by
the walls). The depth along the guide is ``roller_radius_mm × θz``; ``θz = entry_theta_z`` puts the
unbent tip at the orifice. The distal bending section is a constant-curvature arc of length
``bending_section_mm`` bent by the tip angles ``bend_gain × (θx, θy)`` (the paper's linear knob → tip
mapping): positive θx turns the camera right, positive θy up. Bending swings the tip sideways (about
the middle of the section), so bending hard inside the narrow duct drives the tip into the wall, and
inserting while misaligned with the orifice runs it into the papilla.

The tip is a ball of ``tip_radius_mm``: where tissue comes nearer than that to the lens centre it is
pressed into the tissue (``Region.TISSUE``, wall contact). The orifice is narrow and widens into the
duct over the 8 mm of the duct's intramural segment. Insertion cannot push the tip through the
calculus, nor through the papilla beside the orifice: there the tip stays pressed against it while
the rollers turn on (the shaft buckles); pushed more than a millimetre past the orifice, a bent tip
is forced into the channel, in contact until the channel is wide enough for its bend.

The pose is a pure function of the three motor angles: the simulator needs no history.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from services.domain import Joints

Vec = np.ndarray  # shape (3,), float64


@dataclass(frozen=True, slots=True)
class ScopeConfig:
    # Tip bending angle per knob angle, rad/rad; 1.78 × 0.06 rad = 0.107 rad per bend step, which
    # moves a target near the image centre by ~40 px at 20 mm (RuleConfig.bend_shift_px).
    bend_gain: float = 1.78
    # Length of the distal bending section, mm: the tip swings about a point half of it behind.
    bending_section_mm: float = 10.0
    # Radius of the scope's tip, mm: it must pass the orifice, and where tissue comes nearer than
    # this to the lens centre the tip is pressed into it (wall contact).
    tip_radius_mm: float = 0.8
    # Insertion roller radius, mm: depth = radius × θz, so one 0.4 rad step inserts 2 mm.
    roller_radius_mm: float = 5.0
    # Focal length of the equidistant fisheye lens, pixels at 640×480 (image radius = f × angle):
    # 122° across the width, 153° across the diagonal, like a wide-angle endoscope.
    focal_px: float = 300.0


class Region(enum.Enum):
    """Where the tip is."""

    DUODENUM = "duodenum"
    DUCT = "duct"
    TISSUE = "tissue"  # pressed into (or inside) tissue: wall contact


@dataclass(frozen=True, slots=True)
class Pose:
    """Camera pose: ``rotation`` columns are the camera's right, down and forward axes in the world."""

    position: Vec
    rotation: np.ndarray  # (3, 3)
    depth_mm: float  # along the guide; the orifice is at Anatomy.entry_depth_mm


@dataclass(frozen=True)
class Anatomy:
    """One phantom's geometry and appearance parameters, all drawn from one seed (``sample``)."""

    duodenum_radius: float
    papilla_centre: Vec  # centre of the sphere whose cap is the papilla
    papilla_radius: float
    papilla_base_radius: float
    orifice: Vec  # apex of the papilla: the duct entry
    orifice_radius: float
    approach: Vec  # unit direction of the guide at the orifice (into the duct)
    approach_right: Vec  # camera right / down at zero bend on the approach (sets the roll)
    approach_down: Vec
    entry_depth_mm: float  # guide depth of the orifice
    duct_radius: float
    duct_curvature: float  # 1/mm
    duct_turn: Vec  # unit, ⊥ approach: the direction the duct curves toward
    duct_vertices: np.ndarray  # (N+1, 3) chain vertices on the arc, the first 1 mm before the orifice
    duct_start_sigma: float  # arc coordinate of the first vertex (negative: before the orifice)
    duct_segment_mm: float
    calculus_centre: Vec
    calculus_axes: Vec  # semi-axes, mm
    calculus_rotation: np.ndarray  # (3, 3) columns: the ellipsoid's axes in the world
    calculus_sigma: float  # arc coordinate of the calculus along the duct
    fold_spacing: float  # duodenal circular folds, mm
    colour_jitter: np.ndarray  # (3,) per-channel albedo multipliers
    light_power: float  # relative LED power (the auto exposure absorbs most of it)
    light_falloff: float  # exponent of the LED's angular profile cos^k
    specular: float  # strength of the wet highlights
    texture_seed: int

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Anatomy:
        r_duo = rng.uniform(16.0, 20.0)
        base = rng.uniform(5.0, 6.5)
        height = rng.uniform(2.6, 3.6)
        r_pap = (base * base + height * height) / (2.0 * height)
        apex = np.array([0.0, 0.0, r_duo - height])
        pap_centre = np.array([0.0, 0.0, r_duo - height + r_pap])
        # Approach: oblique along the duodenum's axis (x) more than across it (y).
        tx, ty = np.radians(rng.uniform(-20.0, 20.0)), np.radians(rng.uniform(-9.0, 9.0))
        approach = _unit(np.array([math.sin(tx), math.sin(ty), math.cos(tx) * math.cos(ty)]))
        right0 = _unit(np.cross(np.array([0.0, 1.0, 0.0]), approach))
        down0 = np.cross(approach, right0)
        roll = rng.uniform(-math.pi, math.pi)  # the scope's roll: the duodenum appears at any angle
        right = math.cos(roll) * right0 + math.sin(roll) * down0
        down = np.cross(approach, right)
        curvature = rng.uniform(0.007, 0.013)
        phi = rng.uniform(0.0, 2.0 * math.pi)
        turn = math.cos(phi) * right + math.sin(phi) * down
        r_duct = rng.uniform(3.7, 4.5)
        seg = 8.0
        sigma0 = -1.0
        sigmas = sigma0 + seg * np.arange(11)
        vertices = np.stack([arc_point(apex, approach, turn, curvature, s) for s in sigmas])
        c_sigma = rng.uniform(36.0, 46.0)
        c_axes = rng.uniform(2.1, 2.6) * np.array([1.0, rng.uniform(0.8, 0.95), rng.uniform(0.75, 0.9)])
        c_rot = _random_rotation(rng)
        centre_line = arc_point(apex, approach, turn, curvature, c_sigma)
        tangent = arc_tangent(approach, turn, curvature, c_sigma)
        side_angle = rng.uniform(0.0, 2.0 * math.pi)
        side = _unit(np.cross(tangent, math.cos(side_angle) * right + math.sin(side_angle) * down))
        # Resting on the wall: the stone's centre sits so that it (nearly) touches the wall.
        c_centre = centre_line + side * (r_duct - 0.92 * float(c_axes.min()))
        return cls(
            duodenum_radius=r_duo,
            papilla_centre=pap_centre,
            papilla_radius=r_pap,
            papilla_base_radius=base,
            orifice=apex,
            orifice_radius=rng.uniform(2.0, 2.4),
            approach=approach,
            approach_right=right,
            approach_down=down,
            entry_depth_mm=rng.uniform(55.0, 65.0),
            duct_radius=r_duct,
            duct_curvature=curvature,
            duct_turn=turn,
            duct_vertices=vertices,
            duct_start_sigma=sigma0,
            duct_segment_mm=seg,
            calculus_centre=c_centre,
            calculus_axes=c_axes,
            calculus_rotation=c_rot,
            calculus_sigma=c_sigma,
            fold_spacing=rng.uniform(5.0, 8.0),
            colour_jitter=rng.uniform(0.92, 1.08, size=3),
            light_power=rng.uniform(0.8, 1.25),
            light_falloff=rng.uniform(1.0, 2.0),
            specular=rng.uniform(0.6, 1.2),
            texture_seed=int(rng.integers(0, 2**31 - 1)),
        )

    @property
    def duct_length(self) -> float:
        """Arc length of the duct beyond the orifice, mm."""
        return self.duct_start_sigma + self.duct_segment_mm * (len(self.duct_vertices) - 1)

    def guide_frame(self, depth: float) -> tuple[Vec, Vec, Vec, Vec]:
        """(position, forward, right, down) of the unbent tip at ``depth`` along the guide."""
        sigma = depth - self.entry_depth_mm
        if sigma <= 0.0:
            return self.orifice + sigma * self.approach, self.approach, self.approach_right, self.approach_down
        angle = self.duct_curvature * sigma
        axis = _unit(_cross(self.approach, self.duct_turn))
        position = arc_point(self.orifice, self.approach, self.duct_turn, self.duct_curvature, sigma)
        forward = arc_tangent(self.approach, self.duct_turn, self.duct_curvature, sigma)
        return position, forward, _rotate(self.approach_right, axis, angle), _rotate(self.approach_down, axis, angle)

    def tip_pose(self, joints: Joints, scope: ScopeConfig) -> Pose:
        """Camera pose for motor angles ``joints`` (the model described in the module docstring).

        Where the insertion path from just before an obstacle (the papilla's face and the orifice
        rim, the calculus) runs into it with the current bend, the tip stays pressed against it (the
        shaft behind buckles): at the papilla until the rollers are 1 mm past the orifice, at the
        calculus for good.
        """
        depth = scope.roller_radius_mm * joints.theta_z
        bend = (scope.bend_gain * joints.theta_x, scope.bend_gain * joints.theta_y)
        pose = self._pose(depth, bend, scope)
        stone_depth = self.entry_depth_mm + self.calculus_sigma
        # (from, to, stop beyond, stone only): the papilla's face and the orifice rim while approaching
        # (not once the tip is through: a bend inside must not throw it back out), and the calculus,
        # which blocks the duct for good.
        obstacles = (
            (self.entry_depth_mm - 4.0, self.entry_depth_mm + 0.5, self.entry_depth_mm + 1.0, False),
            (stone_depth - 8.0, stone_depth + 4.0, math.inf, True),
        )
        for zone_start, zone_end, stop_until, stone in obstacles:
            if not zone_start < depth <= stop_until:
                continue
            if self._clearance(self._pose(zone_start, bend, scope), stone) < scope.tip_radius_mm:
                continue  # the bend alone touches it: no insertion to stop
            probe = zone_start
            while probe < min(depth, zone_end):
                probe = min(probe + 0.25, depth)
                if self._clearance(self._pose(probe, bend, scope), stone) < scope.tip_radius_mm:
                    return self._pose(probe, bend, scope)
        return pose

    def _pose(self, depth: float, bend: tuple[float, float], scope: ScopeConfig) -> Pose:
        base, forward, right, down = self.guide_frame(depth)
        ax, ay = bend
        angle = math.hypot(ax, ay)
        if angle < 1e-9:
            return Pose(base, np.column_stack([right, down, forward]), depth)
        # Bending plane direction in the image: +θx right, +θy up (image y points down).
        toward = (ax * right - ay * down) / angle
        length = scope.bending_section_mm
        sideways, along = (1.0 - math.cos(angle)) / angle, math.sin(angle) / angle - 1.0  # arc of the section
        position = base + length * (sideways * toward + along * forward)
        axis = _unit(_cross(forward, toward))
        rotation = np.column_stack([_rotate(v, axis, angle) for v in (right, down, forward)])
        return Pose(position, rotation, depth)

    def locate(self, pose: Pose, tip_radius: float) -> tuple[Region, int]:
        """Where the tip is: the duodenal lumen, a duct segment (index; 0 also in the orifice), or
        tissue. It is in tissue when its clearance (distance from the lens centre to the nearest
        tissue) is below ``tip_radius``: the tip is pressed into the wall, the papilla or the stone."""
        region, segment, clearance = self._where(pose)
        return (region, segment) if clearance >= tip_radius else (Region.TISSUE, -1)

    def _clearance(self, pose: Pose, stone_only: bool) -> float:
        if stone_only:
            return self.stone_clearance(pose.position)
        return self._where(pose)[2]

    def _where(self, pose: Pose) -> tuple[Region, int, float]:
        p = pose.position
        past, offset = self.past_orifice(p), self.orifice_offset(p)
        in_orifice = offset < self.orifice_radius and past > self._rim_axial(offset)
        if pose.depth_mm <= self.entry_depth_mm and not in_orifice:
            wall = self.duodenum_radius - math.hypot(p[1], p[2])
            papilla = float(np.linalg.norm(p - self.papilla_centre)) - self.papilla_radius
            if offset < self.orifice_radius:  # in front of the orifice: only its rim is tissue
                papilla = math.hypot(self.orifice_radius - offset, past - self._rim_axial(self.orifice_radius))
            return Region.DUODENUM, -1, min(wall, papilla)
        segment, sigma, radial = self._duct_coordinates(p)
        if segment < 0:
            return Region.TISSUE, -1, -1.0
        # The duct's intramural segment: from the orifice it widens to the duct over the next 8 mm.
        widen = min(max(sigma / 8.0, 0.0), 1.0)
        radius = self.orifice_radius + (self.duct_radius - self.orifice_radius) * widen * widen * (3 - 2 * widen)
        return Region.DUCT, segment, min(radius - radial, self.stone_clearance(p))

    def stone_clearance(self, point: Vec) -> float:
        """Approximate distance from ``point`` to the calculus' surface (negative inside), mm."""
        local = self.calculus_rotation.T @ (point - self.calculus_centre) / self.calculus_axes
        return (float(np.linalg.norm(local)) - 1.0) * float(self.calculus_axes.min())

    def _rim_axial(self, offset: float) -> float:
        """Height of the papilla's surface at ``offset`` from its apex, along the approach (≤ 0)."""
        r = self.papilla_radius
        return -(r - math.sqrt(max(r * r - offset * offset, 0.0)))

    def _duct_coordinates(self, point: Vec) -> tuple[int, float, float]:
        """(segment, arc coordinate, distance from the axis) of ``point`` in the duct; segment −1 outside."""
        v = self.duct_vertices
        for k in range(len(v) - 1):
            axis = _unit(v[k + 1] - v[k])
            w = point - v[k]
            along = float(w @ axis)
            if -0.5 <= along <= self.duct_segment_mm + 0.5:
                radial = float(np.linalg.norm(w - along * axis))
                if radial < self.duct_radius:
                    return k, self.duct_start_sigma + k * self.duct_segment_mm + along, radial
        return -1, 0.0, 0.0

    def past_orifice(self, point: Vec) -> float:
        """Signed distance of ``point`` beyond the orifice plane along the approach, mm."""
        return float((point - self.orifice) @ self.approach)

    def orifice_offset(self, point: Vec) -> float:
        """Distance of ``point`` from the duct's entry axis (the line through the orifice), mm."""
        w = point - self.orifice
        return float(np.linalg.norm(w - (w @ self.approach) * self.approach))


def arc_point(start: Vec, tangent: Vec, turn: Vec, curvature: float, sigma: float) -> Vec:
    """Point at arc length ``sigma`` of a circle leaving ``start`` along ``tangent``, bending to ``turn``."""
    if sigma <= 0.0:
        return start + sigma * tangent
    angle = curvature * sigma
    return start + (math.sin(angle) * tangent + (1.0 - math.cos(angle)) * turn) / curvature


def arc_tangent(tangent: Vec, turn: Vec, curvature: float, sigma: float) -> Vec:
    angle = curvature * max(sigma, 0.0)
    return math.cos(angle) * tangent + math.sin(angle) * turn


def _unit(v: Vec) -> Vec:
    return v / float(np.linalg.norm(v))


def _rotate(v: Vec, axis: Vec, angle: float) -> Vec:
    """Rodrigues' rotation of ``v`` about the unit ``axis``."""
    c, s = math.cos(angle), math.sin(angle)
    return v * c + _cross(axis, v) * s + axis * float(axis @ v) * (1.0 - c)


def _cross(a: Vec, b: Vec) -> Vec:
    """``np.cross`` of two 3-vectors: the same products and differences (bit for bit), without the
    general function's overhead, which dominated the pose (it runs a few times per pose)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))
