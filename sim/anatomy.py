"""The phantom's randomised anatomy and where the scope's tip sits in it for given motor angles.

World frame, millimetres. The duodenum is a tube of radius ``duodenum_radius`` along the world x
axis. The papilla is a spherical cap on its far wall (+z) whose apex ``orifice`` is the entry of the
bile duct. The duct leaves the orifice along the approach direction ``approach``; its axis is a
``Centreline`` (curvature piecewise constant: a gentle arc, and with the ``DuctDifficulty`` a sharper
bend), rendered as a chain of mitred cone frusta whose vertices lie on it, each vertex with its wall
radius (a stricture narrows it smoothly). With a bifurcation the trunk ends at the junction and two
branches leave it: ``Branch.STONE`` leads to the calculi, ``Branch.SIDE`` narrows and holds nothing.
Calculi (ellipsoids) rest against the wall of the stone path; debris particles float around them.

The scope (``ScopeConfig``). Its shaft follows a guide path: a straight approach across the duodenum
to the orifice, then the duct's centreline along the tip's branch (a flexible scope in a narrow duct
is held on the axis by the walls). The depth along the guide is ``roller_radius_mm × θz``;
``θz = entry_theta_z`` puts the unbent tip at the orifice. The distal bending section is a
constant-curvature arc of length ``bending_section_mm`` bent by the tip angles ``bend_gain × (θx, θy)``
(the paper's linear knob → tip mapping): positive θx turns the camera right, positive θy up. The
last ``free_length_mm`` of the scope are not held on the centreline: they run straight on, along the
centreline's frame where they leave it, and end in the bending section. At 0 the unbent tip stays on
the axis (a curve follows itself, as on the phantom before the free length existed); beyond the
bending section's length a straight part comes first, so in a curve the tip must be bent into it
or it runs on into the outer wall. Bending
swings the tip sideways (about the middle of the section), so bending hard inside the narrow duct
drives the tip into the wall, and inserting while misaligned with the orifice runs it into the papilla.

The tip is a ball of ``tip_radius_mm``: where tissue comes nearer than that to the lens centre it is
pressed into the tissue (``Region.TISSUE``, wall contact). The orifice is narrow and widens into the
duct over the 8 mm of the duct's intramural segment. Insertion cannot push the tip through a
calculus, nor through the papilla beside the orifice: there the tip stays pressed against it while
the rollers turn on (the shaft buckles); pushed more than a millimetre past the orifice, a bent tip
is forced into the channel, in contact until the channel is wide enough for its bend.

The pose is a pure function of the three (effective) motor angles and the tip's branch; what
remembers history (backlash, slip, which branch was taken) is sim.tip.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.domain import Joints
from sim.difficulty import Difficulty, chance, group_rng, integer, uniform

Vec = np.ndarray  # shape (3,), float64

# Centreline samples, mm: the frame is integrated exactly per sample (piecewise-constant curvature).
_CENTRELINE_STEP_MM = 0.25
# Longest duct segment between two render vertices, mm, and the most a segment may turn, rad.
_SEGMENT_MM = 8.0
_SEGMENT_TURN_RAD = 0.22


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


class Branch(enum.IntEnum):
    """Which branch of a bifurcated duct (the trunk before the junction counts as ``STONE``)."""

    STONE = 0  # the trunk and the branch that leads to the calculi
    SIDE = 1  # the other branch: it narrows and holds nothing to find


@dataclass(frozen=True, slots=True)
class Pose:
    """Camera pose: ``rotation`` columns are the camera's right, down and forward axes in the world."""

    position: Vec
    rotation: np.ndarray  # (3, 3)
    depth_mm: float  # along the guide; the orifice is at Anatomy.entry_depth_mm
    branch: Branch = Branch.STONE


@dataclass(frozen=True)
class Centreline:
    """A duct axis sampled every ``step`` mm from arc coordinate ``sigma0``: points and frames
    (tangent, right, down), the frame parallel-transported so that the camera's roll carries on."""

    sigma0: float
    step: float
    points: np.ndarray  # (n, 3)
    tangents: np.ndarray
    rights: np.ndarray
    downs: np.ndarray

    @classmethod
    def build(
        cls,
        start: Vec,
        frame: tuple[Vec, Vec, Vec],
        sigma0: float,
        length: float,
        curvature: list[tuple[float, float, float, float]],
    ) -> Centreline:
        """Integrate from ``start`` with ``frame`` = (tangent, right, down) over ``length`` mm.

        ``curvature``: pieces ``(from σ, to σ, κ, φ)``: over [from, to) the axis turns with
        curvature κ toward ``cos φ · right + sin φ · down`` of the moving frame; pieces add up."""
        n = max(1, math.ceil(length / _CENTRELINE_STEP_MM))
        step = length / n
        t, r, d = (np.array(v, dtype=float) for v in frame)
        p = np.array(start, dtype=float)
        points, tangents, rights, downs = [p.copy()], [t.copy()], [r.copy()], [d.copy()]
        for i in range(n):
            s = sigma0 + (i + 0.5) * step
            cx = cy = 0.0
            for low, high, kappa, phi in curvature:
                if low <= s < high:
                    cx += kappa * math.cos(phi)
                    cy += kappa * math.sin(phi)
            kappa = math.hypot(cx, cy)
            if kappa < 1e-12:
                p = p + step * t
            else:
                normal = (cx * r + cy * d) / kappa
                angle = kappa * step
                p = p + (math.sin(angle) * t + (1.0 - math.cos(angle)) * normal) / kappa
                axis = _unit(_cross(t, normal))
                t, r, d = (_rotate(v, axis, angle) for v in (t, r, d))
            points.append(p.copy())
            tangents.append(t.copy())
            rights.append(r.copy())
            downs.append(d.copy())
        return cls(sigma0, step, np.array(points), np.array(tangents), np.array(rights), np.array(downs))

    @property
    def end(self) -> float:
        return self.sigma0 + self.step * (len(self.points) - 1)

    def frame(self, sigma: float) -> tuple[Vec, Vec, Vec, Vec]:
        """(point, tangent, right, down) at ``sigma``; straight on beyond either end."""
        last = len(self.points) - 1
        u = (sigma - self.sigma0) / self.step
        if u <= 0.0:
            return (
                self.points[0] + (sigma - self.sigma0) * self.tangents[0],
                self.tangents[0],
                self.rights[0],
                self.downs[0],
            )
        if u >= last:
            return (
                self.points[-1] + (sigma - self.end) * self.tangents[-1],
                self.tangents[-1],
                self.rights[-1],
                self.downs[-1],
            )
        i = int(u)
        f = u - i
        p = self.points[i] + f * (self.points[i + 1] - self.points[i])
        t, r, d = (_unit(a[i] + f * (a[i + 1] - a[i])) for a in (self.tangents, self.rights, self.downs))
        return p, t, r, d


@dataclass(frozen=True)
class DuctBranch:
    """One branch of the duct as rendered: a chain of frusta between ``vertices`` (on the centreline,
    at arc coordinates ``sigmas``) with wall radius ``radii`` at each vertex."""

    branch: Branch
    centreline: Centreline
    vertices: np.ndarray  # (n + 1, 3)
    sigmas: np.ndarray  # (n + 1,)
    radii: np.ndarray  # (n + 1,)

    def radius_at(self, sigma: float) -> float:
        return float(np.interp(sigma, self.sigmas, self.radii))


@dataclass(frozen=True)
class Ellipsoid:
    centre: Vec
    axes: Vec  # semi-axes, mm
    rotation: np.ndarray  # (3, 3) columns: the ellipsoid's axes in the world
    sigma: float = 0.0  # arc coordinate along the stone path

    def clearance(self, point: Vec) -> float:
        """Approximate distance from ``point`` to the surface (negative inside), mm."""
        local = self.rotation.T @ (point - self.centre) / self.axes
        return (float(np.linalg.norm(local)) - 1.0) * float(self.axes.min())


@dataclass(frozen=True)
class Anatomy:
    """One phantom's geometry and appearance parameters, all drawn from one seed (``sample``)."""

    duodenum_radius: float
    papilla_centre: Vec  # centre of the sphere whose cap is the papilla
    papilla_radius: float
    papilla_base_radius: float
    papilla_pallor: float  # 0 pink … 1 the mucosa's colour
    orifice: Vec  # apex of the papilla: the duct entry
    orifice_radius: float
    approach: Vec  # unit direction of the guide at the orifice (into the duct)
    approach_right: Vec  # camera right / down at zero bend on the approach (sets the roll)
    approach_down: Vec
    entry_depth_mm: float  # guide depth of the orifice
    duct_radius: float  # nominal wall radius of the duct
    duct_curvature: float  # 1/mm, the gentle arc of the whole duct
    trunk: DuctBranch  # from 1 mm before the orifice to the junction (or the duct's end)
    stone_branch: DuctBranch | None  # with a bifurcation: the branch to the calculi
    side_branch: DuctBranch | None  # … and the other one
    stones: tuple[Ellipsoid, ...]  # the first is "the calculus" of the base anatomy
    debris: tuple[Ellipsoid, ...]
    fold_spacing: float  # duodenal circular folds, mm
    colour_jitter: np.ndarray  # (3,) per-channel albedo multipliers
    light_power: float  # relative LED power (the auto exposure absorbs most of it)
    light_falloff: float  # exponent of the LED's angular profile cos^k
    specular: float  # strength of the wet highlights
    texture_seed: int

    @classmethod
    def sample(cls, rng: np.random.Generator, difficulty: Difficulty | None = None, seed: int = 0) -> Anatomy:
        """The base anatomy from ``rng`` (the same at every difficulty), shaped by ``difficulty``'s
        geometry groups drawn from phantom ``seed``'s streams (sim.difficulty.group_rng)."""
        from sim.difficulty import EASY

        difficulty = difficulty or EASY
        pap_rng, duct_rng, stone_rng = group_rng(seed, 2), group_rng(seed, 3), group_rng(seed, 4)
        r_duo = rng.uniform(16.0, 20.0)
        base = rng.uniform(5.0, 6.5) * uniform(pap_rng, difficulty.papilla.base_scale)
        height = rng.uniform(2.6, 3.6) * uniform(pap_rng, difficulty.papilla.height_scale)
        pallor = uniform(pap_rng, difficulty.papilla.pallor)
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
        r_duct = rng.uniform(3.7, 4.5)
        duct_end = 79.0  # arc coordinate of the modelled duct's end
        c_sigma = rng.uniform(36.0, 46.0)
        c_axes = rng.uniform(2.1, 2.6) * np.array([1.0, rng.uniform(0.8, 0.95), rng.uniform(0.75, 0.9)])
        c_rot = _random_rotation(rng)
        side_angle = rng.uniform(0.0, 2.0 * math.pi)
        orifice_radius = rng.uniform(2.0, 2.4)
        entry_depth = rng.uniform(55.0, 65.0)
        fold_spacing = rng.uniform(5.0, 8.0)
        colour_jitter = rng.uniform(0.92, 1.08, size=3)
        light_power = rng.uniform(0.8, 1.25)
        light_falloff = rng.uniform(1.0, 2.0)
        specular = rng.uniform(0.6, 1.2)
        texture_seed = int(rng.integers(0, 2**31 - 1))

        duct = _DuctPlan.draw(difficulty, duct_rng, curvature, phi, r_duct, duct_end)
        trunk_line = Centreline.build(apex, (approach, right, down), 0.0, duct.trunk_end + 2.0, duct.trunk_curvature)
        trunk = _branch(Branch.STONE, trunk_line, -1.0, duct.trunk_end, duct.profile)
        stone_branch = side_branch = None
        if duct.junction is not None:
            stone_line, side_line = _children(trunk_line, duct)
            stone_branch = _branch(Branch.STONE, stone_line, duct.junction, duct_end, duct.profile)
            side_branch = _branch(Branch.SIDE, side_line, duct.junction, duct.side_end, duct.side_profile)
        path = stone_branch.centreline if stone_branch is not None else trunk_line
        path_radius = (stone_branch or trunk).radius_at

        def resting(sigma: float, axes: Vec, angle: float) -> Vec:
            # Resting on the wall: the stone's centre sits so that it (nearly) touches the wall.
            point, tangent = path.frame(sigma)[:2]
            if sigma <= duct.trunk_end:
                point, tangent = trunk_line.frame(sigma)[:2]
            side = _unit(np.cross(tangent, math.cos(angle) * right + math.sin(angle) * down))
            return point + side * (path_radius(sigma) - 0.92 * float(axes.min()))

        c_sigma += uniform(stone_rng, difficulty.stones.deeper_mm)
        stones = [Ellipsoid(resting(c_sigma, c_axes, side_angle), c_axes, c_rot, c_sigma)]
        sigma = c_sigma
        for _ in range(integer(stone_rng, difficulty.stones.stones) - 1):
            sigma += stone_rng.uniform(7.0, 12.0)
            axes = stone_rng.uniform(1.6, 2.3) * np.array(
                [1.0, stone_rng.uniform(0.75, 0.95), stone_rng.uniform(0.7, 0.9)]
            )
            if sigma + axes.max() > duct_end - 4.0:
                break
            angle = stone_rng.uniform(0.0, 2.0 * math.pi)
            stones.append(Ellipsoid(resting(sigma, axes, angle), axes, _random_rotation(stone_rng), sigma))
        debris = _debris(difficulty, stone_rng, stones, path, path_radius, c_sigma, side_angle, right, down)
        return cls(
            duodenum_radius=r_duo,
            papilla_centre=pap_centre,
            papilla_radius=r_pap,
            papilla_base_radius=base,
            papilla_pallor=pallor,
            orifice=apex,
            orifice_radius=orifice_radius,
            approach=approach,
            approach_right=right,
            approach_down=down,
            entry_depth_mm=entry_depth,
            duct_radius=r_duct,
            duct_curvature=curvature,
            trunk=trunk,
            stone_branch=stone_branch,
            side_branch=side_branch,
            stones=tuple(stones),
            debris=tuple(debris),
            fold_spacing=fold_spacing,
            colour_jitter=colour_jitter,
            light_power=light_power,
            light_falloff=light_falloff,
            specular=specular,
            texture_seed=texture_seed,
        )

    # -- the calculus of the base anatomy (the first stone)

    @property
    def calculus_centre(self) -> Vec:
        return self.stones[0].centre

    @property
    def calculus_sigma(self) -> float:
        return self.stones[0].sigma

    @property
    def junction_sigma(self) -> float | None:
        """Arc coordinate of the bifurcation, None without one."""
        return float(self.trunk.sigmas[-1]) if self.stone_branch is not None else None

    def branches(self) -> tuple[DuctBranch, ...]:
        """Trunk, then the stone branch and the side branch where there is a bifurcation."""
        return tuple(b for b in (self.trunk, self.stone_branch, self.side_branch) if b is not None)

    def path(self, branch: Branch) -> tuple[DuctBranch, ...]:
        """The branches a tip in ``branch`` lies along: the trunk, then its branch past the junction."""
        if self.stone_branch is None or self.side_branch is None:
            return (self.trunk,)
        return (self.trunk, self.stone_branch if branch is Branch.STONE else self.side_branch)

    @property
    def duct_length(self) -> float:
        """Arc length of the duct beyond the orifice along the stone path, mm."""
        return float((self.stone_branch or self.trunk).sigmas[-1])

    def guide_frame(self, depth: float, branch: Branch = Branch.STONE) -> tuple[Vec, Vec, Vec, Vec]:
        """(position, forward, right, down) of the unbent tip at ``depth`` along the guide."""
        sigma = depth - self.entry_depth_mm
        if sigma <= 0.0:
            return self.orifice + sigma * self.approach, self.approach, self.approach_right, self.approach_down
        junction = self.junction_sigma
        if junction is None or sigma <= junction:
            return self.trunk.centreline.frame(sigma)
        child = self.stone_branch if branch is Branch.STONE else self.side_branch
        assert child is not None
        return child.centreline.frame(sigma)

    def tip_pose(
        self, joints: Joints, scope: ScopeConfig, branch: Branch = Branch.STONE, free_length_mm: float = 0.0
    ) -> Pose:
        """Camera pose for motor angles ``joints`` (the model described in the module docstring).

        Where the insertion path from just before an obstacle (the papilla's face and the orifice
        rim, a calculus) runs into it with the current bend, the tip stays pressed against it (the
        shaft behind buckles): at the papilla until the rollers are 1 mm past the orifice, at a
        calculus for good. ``Pose.depth_mm`` is then where the tip stopped.
        """
        depth = scope.roller_radius_mm * joints.theta_z
        bend = (scope.bend_gain * joints.theta_x, scope.bend_gain * joints.theta_y)
        junction = self.junction_sigma
        if junction is None or depth - self.entry_depth_mm <= junction:
            branch = Branch.STONE
        pose = self._pose(depth, bend, scope, branch, free_length_mm)
        # (from, to, stop beyond, stone or None): the papilla's face and the orifice rim while approaching
        # (not once the tip is through: a bend inside must not throw it back out), and each calculus
        # on the tip's path, which blocks the duct for good.
        obstacles: list[tuple[float, float, float, Ellipsoid | None]] = [
            (self.entry_depth_mm - 4.0, self.entry_depth_mm + 0.5, self.entry_depth_mm + 1.0, None)
        ]
        if branch is Branch.STONE:
            for calculus in self.stones:
                stone_depth = self.entry_depth_mm + calculus.sigma
                obstacles.append((stone_depth - 8.0, stone_depth + 4.0, math.inf, calculus))
        for zone_start, zone_end, stop_until, stone in obstacles:
            if not zone_start < depth <= stop_until:
                continue
            if (
                self._clearance(self._pose(zone_start, bend, scope, branch, free_length_mm), stone)
                < scope.tip_radius_mm
            ):
                continue  # the bend alone touches it: no insertion to stop
            probe = zone_start
            while probe < min(depth, zone_end):
                probe = min(probe + 0.25, depth)
                blocked = self._pose(probe, bend, scope, branch, free_length_mm)
                if self._clearance(blocked, stone) < scope.tip_radius_mm:
                    return blocked
        return pose

    def _pose(
        self, depth: float, bend: tuple[float, float], scope: ScopeConfig, branch: Branch, free_length_mm: float
    ) -> Pose:
        length = scope.bending_section_mm
        # The scope leaves the centreline ``free_length_mm`` behind the tip and runs straight from there
        # to the bending section's root (which lies behind that point where the free length is shorter).
        free = free_length_mm
        base, forward, right, down = self.guide_frame(depth - free, branch)
        root = base + (free - length) * forward
        ax, ay = bend
        angle = math.hypot(ax, ay)
        if angle < 1e-9:
            return Pose(root + length * forward, np.column_stack([right, down, forward]), depth, branch)
        # Bending plane direction in the image: +θx right, +θy up (image y points down).
        toward = (ax * right - ay * down) / angle
        sideways, along = (1.0 - math.cos(angle)) / angle, math.sin(angle) / angle  # arc of the section
        position = root + length * (sideways * toward + along * forward)
        axis = _unit(_cross(forward, toward))
        rotation = np.column_stack([_rotate(v, axis, angle) for v in (right, down, forward)])
        return Pose(position, rotation, depth, branch)

    def locate(self, pose: Pose, tip_radius: float) -> tuple[Region, int]:
        """Where the tip is: the duodenal lumen, a duct segment (an index of ``segments()``; the first
        also in the orifice), or tissue. It is in tissue when its clearance (distance from the lens
        centre to the nearest tissue) is below ``tip_radius``: pressed into the wall, the papilla or
        a stone."""
        region, segment, clearance = self._where(pose)
        return (region, segment) if clearance >= tip_radius else (Region.TISSUE, -1)

    def segments(self) -> list[tuple[DuctBranch, int]]:
        """Every duct segment as (branch, index in it), in the order the ray caster numbers them."""
        return [(b, k) for b in self.branches() for k in range(len(b.vertices) - 1)]

    def _clearance(self, pose: Pose, stone: Ellipsoid | None) -> float:
        if stone is not None:
            return stone.clearance(pose.position)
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
        found = self._duct_coordinates(p, pose.branch)
        if found is None:
            return Region.TISSUE, -1, -1.0
        segment, sigma, radial, radius = found
        # The duct's intramural segment: from the orifice it widens to the duct over the next 8 mm.
        widen = min(max(sigma / 8.0, 0.0), 1.0)
        radius = self.orifice_radius + (radius - self.orifice_radius) * widen * widen * (3 - 2 * widen)
        stones = min((s.clearance(p) for s in self.stones), default=math.inf)
        return Region.DUCT, segment, min(radius - radial, stones)

    def duct_point(self, point: Vec, branch: Branch = Branch.STONE) -> bool:
        """Whether ``point`` lies inside the duct along ``branch``'s path."""
        return self._duct_coordinates(point, branch) is not None

    def stone_clearance(self, point: Vec) -> float:
        """Approximate distance from ``point`` to the nearest calculus' surface (negative inside), mm."""
        return min(s.clearance(point) for s in self.stones)

    def _rim_axial(self, offset: float) -> float:
        """Height of the papilla's surface at ``offset`` from its apex, along the approach (≤ 0)."""
        r = self.papilla_radius
        return -(r - math.sqrt(max(r * r - offset * offset, 0.0)))

    def _duct_coordinates(self, point: Vec, branch: Branch) -> tuple[int, float, float, float] | None:
        """(segment, arc coordinate, distance from the axis, wall radius there) of ``point`` in the
        duct along ``branch``'s path, in the segment that gives it most room; None outside. Segments
        are numbered as by ``segments()``."""
        numbers, first = {}, 0
        for b in self.branches():
            numbers[b.branch, b is self.trunk] = first
            first += len(b.vertices) - 1
        best: tuple[int, float, float, float] | None = None
        for b in self.path(branch):
            v = b.vertices
            for k in range(len(v) - 1):
                axis = v[k + 1] - v[k]
                seg_len = float(np.linalg.norm(axis))
                axis = axis / seg_len
                w = point - v[k]
                along = float(w @ axis)
                if not -0.5 <= along <= seg_len + 0.5:
                    continue
                radial = float(np.linalg.norm(w - along * axis))
                f = min(max(along / seg_len, 0.0), 1.0)
                radius = float(b.radii[k] + f * (b.radii[k + 1] - b.radii[k]))
                if radial < radius and (best is None or radius - radial > best[3] - best[2]):
                    sigma = float(b.sigmas[k] + f * (b.sigmas[k + 1] - b.sigmas[k]))
                    best = (numbers[b.branch, b is self.trunk] + k, sigma, radial, radius)
        return best

    def past_orifice(self, point: Vec) -> float:
        """Signed distance of ``point`` beyond the orifice plane along the approach, mm."""
        return float((point - self.orifice) @ self.approach)

    def orifice_offset(self, point: Vec) -> float:
        """Distance of ``point`` from the duct's entry axis (the line through the orifice), mm."""
        w = point - self.orifice
        return float(np.linalg.norm(w - (w @ self.approach) * self.approach))


# ------------------------------------------------------------------------------------ the duct plan


@dataclass(frozen=True)
class _Profile:
    """A branch's wall radius along its arc coordinate: the nominal radius, narrowed by raised-cosine
    waists ``(at, length, narrowing)`` and by a linear ``taper`` ``(from, to, final share)``."""

    radius: float
    waists: tuple[tuple[float, float, float], ...] = ()
    taper: tuple[float, float, float] | None = None

    def __call__(self, sigma: float) -> float:
        factor = 1.0
        for at, length, narrowing in self.waists:
            u = (sigma - at) / length
            if 0.0 < u < 1.0:
                factor -= narrowing * (0.5 - 0.5 * math.cos(2.0 * math.pi * u))
        if self.taper is not None:
            start, end, share = self.taper
            factor *= 1.0 - (1.0 - share) * min(max((sigma - start) / (end - start), 0.0), 1.0)
        return self.radius * factor


@dataclass(frozen=True)
class _DuctPlan:
    """What the duct difficulty drew: curvature pieces, radius profiles, the junction."""

    trunk_curvature: list[tuple[float, float, float, float]]
    profile: _Profile
    trunk_end: float
    junction: float | None
    branch_angles: tuple[float, float]  # stone, side, rad
    branch_plane: float  # angle of the junction's plane around the axis, rad
    side_end: float
    side_profile: _Profile
    duct_end: float

    @classmethod
    def draw(
        cls, difficulty: Difficulty, rng: np.random.Generator, curvature: float, phi: float, radius: float, end: float
    ) -> _DuctPlan:
        d = difficulty.duct
        pieces = [(0.0, math.inf, curvature, phi)]
        bent = chance(rng, d.bend_probability)
        kappa = uniform(rng, d.bend_curvature)
        bend_len, bend_at = uniform(rng, d.bend_length_mm), uniform(rng, d.bend_start_mm)
        bend_phi = float(rng.uniform(0.0, 2.0 * math.pi))
        if bent and kappa > 0.0:
            pieces.append((bend_at, bend_at + bend_len, kappa, bend_phi))
        strictured = chance(rng, d.stricture_probability)
        narrowing = uniform(rng, d.stricture_narrowing)
        s_len, s_at = uniform(rng, d.stricture_length_mm), uniform(rng, d.stricture_at_mm)
        forked = chance(rng, d.bifurcation_probability)
        junction = uniform(rng, d.bifurcation_at_mm)
        angles = (
            math.radians(uniform(rng, d.stone_branch_angle_deg)),
            math.radians(uniform(rng, d.side_branch_angle_deg)),
        )
        plane = float(rng.uniform(0.0, 2.0 * math.pi))
        side_radius = uniform(rng, d.side_branch_radius) * radius
        side_len = float(rng.uniform(22.0, 32.0))
        if forked and s_at < junction + 4.0 and s_at + s_len > junction - 4.0:
            s_at = junction + 8.0  # a stricture sits clear of the junction, before it or on the stone branch
        waists = ((s_at, s_len, narrowing),) if strictured and narrowing > 0.0 else ()
        side_end = junction + side_len
        return cls(
            trunk_curvature=pieces,
            profile=_Profile(radius, waists),
            trunk_end=junction if forked else end,
            junction=junction if forked else None,
            branch_angles=angles,
            branch_plane=plane,
            side_end=side_end if forked else end,
            side_profile=_Profile(side_radius, taper=(junction + 4.0, side_end, 0.45)),
            duct_end=end,
        )


def _branch(
    branch: Branch,
    line: Centreline,
    start: float,
    end: float,
    profile: _Profile,
) -> DuctBranch:
    """Render vertices from ``start`` to ``end``: every 8 mm, closer where the axis turns fast or the
    radius changes, so that the chain of frusta stays close to the axis and the profile."""
    sigmas = [start]
    while sigmas[-1] < end - 1e-9:
        s = sigmas[-1]
        step = _SEGMENT_MM
        probe = 0.5
        while probe < step:
            turn = _angle(line.frame(s)[1], line.frame(s + probe)[1])
            change = abs(profile(s + probe) - profile(s)) / max(profile(s), 1e-6)
            if turn > _SEGMENT_TURN_RAD or change > 0.08:
                step = max(probe, 1.0)
                break
            probe += 0.5
        sigmas.append(min(s + step, end))
    points = np.array([line.frame(s)[0] for s in sigmas])
    radii = np.array([profile(s) for s in sigmas])
    return DuctBranch(branch, line, points, np.array(sigmas), radii)


def _children(trunk: Centreline, plan: _DuctPlan) -> tuple[Centreline, Centreline]:
    """The two branches' centrelines from the junction, turned apart in the junction's plane."""
    assert plan.junction is not None
    point, tangent, right, down = trunk.frame(plan.junction)
    away = math.cos(plan.branch_plane) * right + math.sin(plan.branch_plane) * down
    axis = _unit(_cross(tangent, away))
    lines = []
    for sign, angle, end in ((1.0, plan.branch_angles[0], plan.duct_end), (-1.0, plan.branch_angles[1], plan.side_end)):
        frame = tuple(_rotate(v, axis, sign * angle) for v in (tangent, right, down))
        gentle = [(plan.junction, math.inf, kappa, phi) for low, high, kappa, phi in plan.trunk_curvature[:1]]
        lines.append(Centreline.build(point, frame, plan.junction, end - plan.junction + 2.0, gentle))  # type: ignore[arg-type]
    return lines[0], lines[1]


def _debris(
    difficulty: Difficulty,
    rng: np.random.Generator,
    stones: list[Ellipsoid],
    path: Centreline,
    radius_at: Callable[[float], float],
    c_sigma: float,
    side_angle: float,
    right: Vec,
    down: Vec,
) -> list[Ellipsoid]:
    """Sludge around the stones, and with ``occlusion_probability`` a cluster in front of the first,
    on the side it rests on (so that it hides part of it from the approach, off the tip's way)."""
    out: list[Ellipsoid] = []
    last = stones[-1].sigma
    count = integer(rng, difficulty.stones.debris)
    occluded = chance(rng, difficulty.stones.occlusion_probability)
    placements: list[tuple[float, float, float]] = []  # (sigma, angle, radial share)
    for _ in range(count):
        placements.append(
            (
                float(rng.uniform(c_sigma - 10.0, last + 4.0)),
                float(rng.uniform(0, 2 * math.pi)),
                float(rng.uniform(0.5, 0.85)),
            )
        )
    if occluded:
        for _ in range(int(rng.integers(2, 5))):
            placements.append(
                (
                    c_sigma - float(rng.uniform(3.5, 6.5)),
                    side_angle + float(rng.uniform(-0.5, 0.5)),
                    float(rng.uniform(0.4, 0.65)),
                )
            )
    for sigma, angle, share in placements:
        point, tangent = path.frame(sigma)[:2]
        side = _unit(np.cross(tangent, math.cos(angle) * right + math.sin(angle) * down))
        axes = rng.uniform(0.25, 0.7) * np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.5, 0.9)])
        out.append(Ellipsoid(point + side * share * radius_at(sigma), axes, _random_rotation(rng), sigma))
    return out


def _angle(a: Vec, b: Vec) -> float:
    return math.acos(min(max(float(a @ b), -1.0), 1.0))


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
