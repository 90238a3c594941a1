"""Closed-form ray casting of the phantom: which surface each pixel's ray hits, where, and its normal.

No ray marching: every primitive is intersected analytically. The duodenum is a cylinder about the
world x axis seen from inside (the larger root of a quadratic); the papilla a sphere seen from
outside (the smaller root), counted where it lies in front of the wall; rays that hit the papilla
inside the orifice carry on into the duct. The duct is a chain of mitred cone frusta (a radius per
vertex: strictures narrow it): a ray is followed segment by segment, leaving a segment either through
its wall (a hit) or through the miter plane into the next one. Past a bifurcation the space is the
union of the two branches: a ray from the trunk is followed down both and meets the wall of the one
it leaves last. Calculi and debris are ellipsoids (unit spheres after an affine map), each tested
only against the rays the caller's ``cull`` says may meet its bounding sphere.

Seen from inside a branch, the other branch is not modelled (a camera past the junction looks
forward down its own branch; a ray sent back across the junction meets the junction's rim or the
trunk).

Arrays are float32 structure-of-arrays (one 1-D array per component): NumPy is several times faster
on contiguous rows than on fancy-indexed (3, n) blocks, and this runs for 77k rays per frame.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from sim.anatomy import Anatomy, Branch, Region

F32 = np.float32
Scalar = float | np.ndarray  # a ray origin component: shared (float) or per ray


class Kind(enum.IntEnum):
    """What a pixel's ray hit first."""

    NOTHING = 0  # the far duodenum, beyond the light's reach
    DUODENUM = 1
    PAPILLA = 2
    DUCT = 3
    DUCT_END = 4  # left the modelled duct at a far end: the dark lumen
    CALCULUS = 5
    TISSUE = 6  # the camera itself is in tissue
    DEBRIS = 7  # bile-stained sludge floating in the duct


# Surface ids (``Hits.surface``): duct segments are numbered 0, 1, … as ``Anatomy.segments()``; above them:
STONE_SURFACE = 232  # + the stone's index (at most 16 stones)
DEBRIS_SURFACE = 250
JUNCTION = 253  # (while casting) crossed the junction outside the stone branch's section
SIDE_END = 254  # left the side branch's far end (dark lumen of the branch that holds nothing)
OFF_WALL = 255  # no duct wall: the duodenum, or left the stone path's far end (a cv2.LUT index, hence uint8)

# ``cull(centre, radius)``: the rays (flat pixel indices) that may meet a sphere, or None for all.
Cull = Callable[[np.ndarray, float], np.ndarray | None]


@dataclass(slots=True)
class Hits:
    """Per-ray record: distance from the camera, kind, unit normal, texture coordinates (mm), surface id."""

    t: np.ndarray
    kind: np.ndarray  # uint8 Kind
    nx: np.ndarray
    ny: np.ndarray
    nz: np.ndarray
    u: np.ndarray
    v: np.ndarray
    through_orifice: np.ndarray
    surface: np.ndarray  # uint8: duct segment, STONE_SURFACE + i, DEBRIS_SURFACE, SIDE_END or OFF_WALL

    def put(self, index: np.ndarray, other: Hits, offset: np.ndarray) -> None:
        """Write ``other`` (one entry per ``index``) into this record, distances plus ``offset``."""
        self.t[index] = other.t + offset
        for name in ("kind", "nx", "ny", "nz", "u", "v", "surface"):
            getattr(self, name)[index] = getattr(other, name)


@dataclass(frozen=True, slots=True)
class _Chain:
    """The segments (global ids) a tip on one branch's path lies along, and the planes between them:
    plane ``i`` lies behind chain position ``i`` (so ``len(planes) == len(segments) + 1``)."""

    segments: list[int]
    planes: list[tuple[tuple[float, float, float], tuple[float, float, float]]]
    junction: int | None  # chain position of the branch's first segment past the junction


@dataclass(frozen=True, slots=True)
class _Object:
    """An ellipsoid as the caster intersects it: world → unit-sphere frame, centre, bound, what it is."""

    frame: np.ndarray  # (3, 3) float32
    centre: tuple[float, float, float]
    bound: float  # radius of a sphere that holds it, mm
    kind: Kind
    surface: int


class RayCaster:
    def __init__(self, anatomy: Anatomy, far_mm: float) -> None:
        a = self.anatomy = anatomy
        self.far = F32(far_mm)
        segments = a.segments()
        count = len(segments)
        if count > STONE_SURFACE:
            raise ValueError(f"the duct has {count} segments; the ray caster numbers at most {STONE_SURFACE}")
        starts = [b.vertices[k] for b, k in segments]
        ends = [b.vertices[k + 1] for b, k in segments]
        self.axes = np.stack([_unit(e - s) for s, e in zip(starts, ends, strict=True)])
        lengths = np.array([float(np.linalg.norm(e - s)) for s, e in zip(starts, ends, strict=True)])
        r0 = np.array([b.radii[k] for b, k in segments])
        r1 = np.array([b.radii[k + 1] for b, k in segments])
        self.r0, self.slope = r0, (r1 - r0) / lengths
        self.vertices = np.stack(starts)
        first = {id(b): i for i, (b, k) in enumerate(segments) if k == 0}
        trunk = list(range(first[id(a.trunk)], first[id(a.trunk)] + len(a.trunk.vertices) - 1))
        self.chains: dict[Branch, _Chain] = {}
        self._junction_normal = _floats(self.axes[trunk[-1]])
        self.branch_of = np.zeros(count, np.uint8)  # Branch of each segment (the trunk's: STONE)
        for branch in Branch:
            path = a.path(branch)
            ids = [i for b in path for i in range(first[id(b)], first[id(b)] + len(b.vertices) - 1)]
            junction = len(trunk) if len(path) > 1 else None
            self.chains[branch] = _Chain(ids, self._chain_planes(ids, junction), junction)
            for i in ids[len(trunk) :]:
                self.branch_of[i] = branch
        # Angle reference per segment, parallel-transported along each chain so that the texture runs
        # on across joints (the trunk's is the same on both chains).
        side = np.zeros((count, 3))
        for chain in self.chains.values():
            previous = _unit(np.cross(self.axes[chain.segments[0]], a.approach_down))
            for i in chain.segments:
                previous = _unit(previous - (previous @ self.axes[i]) * self.axes[i])
                side[i] = previous
        self.side = side
        self.side2 = np.cross(self.axes, self.side)
        self.sigma = np.array([b.sigmas[k] for b, k in segments])
        self.around = 32.0 / (2 * np.pi)  # texture mm per radian: one 32 mm texture period around
        # Around the duodenum the texture seam must fall on a whole number of periods.
        self.duodenum_v = round(2 * np.pi * a.duodenum_radius / 32.0) * 32.0 / (2 * np.pi)
        # Per segment, what a wall hit is computed from, as 256-entry tables (cv2.LUT by segment):
        # axis, first vertex, the two angle references (3 rows each), arc coordinate, radius at the
        # first vertex, slope of the radius, and the cone normal's scale 1/√(1 + slope²).
        per_segment = np.concatenate(
            [
                self.axes.T,
                self.vertices.T,
                self.side.T,
                self.side2.T,
                self.sigma[None],
                r0[None],
                self.slope[None],
                (1.0 / np.sqrt(1.0 + self.slope**2))[None],
            ]
        )
        self._segment_tables = np.zeros((len(per_segment), 256), F32)
        self._segment_tables[:, :count] = per_segment
        self._segment_kind = np.full(256, Kind.DUCT_END, np.uint8)
        self._segment_kind[:count] = Kind.DUCT
        objects = [(s, Kind.CALCULUS, STONE_SURFACE + i) for i, s in enumerate(a.stones[:16])]
        objects += [(d, Kind.DEBRIS, DEBRIS_SURFACE) for d in a.debris]
        self._objects = [
            _Object((e.rotation.T / e.axes[:, None]).astype(F32), _floats(e.centre), float(e.axes.max()), kind, surface)
            for e, kind, surface in objects
        ]

    def _chain_planes(
        self, ids: list[int], junction: int | None
    ) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
        """Miter planes of a chain: each halves the angle between its neighbours, so that their
        cross-sections coincide; at the junction the plane is square to the trunk's last segment (its
        disc lies inside both branches), and at either end square to the end segment."""
        planes = []
        for i in range(len(ids) + 1):
            if i == 0:
                point, normal = self.vertices[ids[0]], self.axes[ids[0]]
            elif i == len(ids):
                point, normal = self.vertices[ids[-1]] + self._length(ids[-1]) * self.axes[ids[-1]], self.axes[ids[-1]]
            elif i == junction:
                point, normal = self.vertices[ids[i]], self.axes[ids[i - 1]]
            else:
                point, normal = self.vertices[ids[i]], _unit(self.axes[ids[i - 1]] + self.axes[ids[i]])
            planes.append((_floats(point), _floats(normal)))
        return planes

    def _length(self, segment: int) -> float:
        b, k = self.anatomy.segments()[segment]
        return float(np.linalg.norm(b.vertices[k + 1] - b.vertices[k]))

    def cast(
        self,
        origin: np.ndarray,
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        region: Region,
        segment: int,
        cull: Cull | None = None,
    ) -> Hits:
        """Cast unit rays ``d`` from ``origin`` (a camera in ``region``; ``segment`` in the duct).
        ``cull`` narrows the rays an ellipsoid is tested against (see ``Cull``)."""
        if region is Region.DUCT:
            branch = Branch(int(self.branch_of[segment]))
            chain = self.chains[branch]
            position = chain.segments.index(segment)
            return self._duct(float(origin[0]), float(origin[1]), float(origin[2]), *d, branch, position, cull)
        hits = self._duodenum(origin, *d)
        hole = np.flatnonzero(hits.through_orifice)
        if hole.size:
            dx, dy, dz = (c[hole] for c in d)
            t0 = hits.t[hole]
            ox, oy, oz = _floats(origin)
            inner = self._duct(ox + t0 * dx, oy + t0 * dy, oz + t0 * dz, dx, dy, dz, Branch.STONE, 0, None)
            hits.put(hole, inner, t0)
        return hits

    def _duodenum(self, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> Hits:
        a = self.anatomy
        ox, oy, oz = _floats(o)
        pcx, pcy, pcz = _floats(a.papilla_centre)
        tx, ty, tz = _floats(a.orifice)
        ux, uy, uz = _floats(a.approach)
        # Cylinder about x, from inside: the larger root of |(o + t d)_yz|² = R².
        qa = np.maximum(dy * dy + dz * dz, F32(1e-9))
        qb = oy * dy + oz * dz
        qc = oy * oy + oz * oz - a.duodenum_radius**2
        t_wall = np.minimum((np.sqrt(np.maximum(qb * qb - qa * qc, 0.0)) - qb) / qa, self.far)
        # Papilla sphere, from outside: the smaller root; the cap is where it is in front of the wall.
        cx, cy, cz = ox - pcx, oy - pcy, oz - pcz
        b = cx * dx + cy * dy + cz * dz
        disc = b * b - (cx * cx + cy * cy + cz * cz - a.papilla_radius**2)
        t_cap = -b - np.sqrt(np.maximum(disc, 0.0))
        idx = np.flatnonzero((disc > 0.0) & (t_cap > 0.0) & (t_cap < t_wall))
        t = t_wall.copy()
        t[idx] = t_cap[idx]
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        inv_r = F32(1.0 / a.duodenum_radius)
        hits = Hits(
            t,
            (t_wall < self.far).view(np.uint8),  # Kind.DUODENUM (1) within the light's reach, else NOTHING (0)
            np.zeros(t.size, F32),  # toward the axis: no x component
            -py * inv_r,
            -pz * inv_r,
            px,
            np.arctan2(py, pz) * F32(self.duodenum_v),  # the seam is behind the camera
            np.zeros(t.size, bool),
            np.full(t.size, OFF_WALL, np.uint8),
        )
        if idx.size:
            hits.kind[idx] = Kind.PAPILLA
            qx, qy, qz = px[idx], py[idx], pz[idx]
            inv_p = F32(1.0 / a.papilla_radius)
            hits.nx[idx] = (qx - pcx) * inv_p
            hits.ny[idx] = (qy - pcy) * inv_p
            hits.nz[idx] = (qz - pcz) * inv_p
            hits.u[idx] = qx + 37.0  # planar texture, offset from the wall's
            hits.v[idx] = qy + 11.0
            # The orifice: the disc around the duct's entry axis.
            ex, ey, ez = qx - tx, qy - ty, qz - tz
            along = ex * ux + ey * uy + ez * uz
            hits.through_orifice[idx] = ex * ex + ey * ey + ez * ez - along * along < a.orifice_radius**2
        return hits

    def _duct(
        self,
        ox: Scalar,
        oy: Scalar,
        oz: Scalar,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        branch: Branch,
        position: int,
        cull: Cull | None,
    ) -> Hits:
        """Rays from inside the duct on ``branch``'s path, starting at chain ``position``; origins
        shared or per ray. From the trunk, the rays that pass the junction are followed down both
        branches: the space past it is their union, so a ray meets the wall of the one it leaves last."""
        o, d = (ox, oy, oz), (dx, dy, dz)
        chain = self.chains[branch]
        surface = np.full(dx.size, OFF_WALL, np.uint8)  # whose wall each ray hits …
        t = np.full(dx.size, np.inf, F32)  # … and how far away
        face = np.zeros(dx.size, bool)  # … on the junction plane's rim rather than a wall
        forks = chain.junction is not None and branch is Branch.STONE and position < chain.junction
        t_junction = np.full(dx.size, np.inf, F32) if forks else None
        back = self._walk(chain, o, d, position, np.arange(dx.size), +1, surface, t, face, t_junction)
        if back.size and position > 0:  # only rays bent far back leave their first segment backward
            self._walk(chain, o, d, position - 1, back, -1, surface, t, face, None)
        if branch is Branch.SIDE:
            surface[surface == OFF_WALL] = SIDE_END
        if t_junction is not None:
            self._side_branch(o, d, t_junction, surface, t, face)
        out = self._walls(o, d, surface, t, face)
        self._ellipsoids(o, d, out, cull)
        out.t[~np.isfinite(out.t)] = 200.0
        return out

    def _side_branch(
        self,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        t_junction: np.ndarray,
        surface: np.ndarray,
        t: np.ndarray,
        face: np.ndarray,
    ) -> None:
        """Follow the rays that passed the junction down the side branch too; keep the farther exit.
        A ray that crossed the junction plane outside both branches' sections meets its rim."""
        crossed = np.flatnonzero(np.isfinite(t_junction))
        if not crossed.size:
            return
        chain = self.chains[Branch.SIDE]
        assert chain.junction is not None
        (dx, dy, dz), (ox, oy, oz) = _subset(d, o, crossed)
        tj = t_junction[crossed]
        outside = self._outside(chain.segments[chain.junction], (ox, oy, oz), (dx, dy, dz), tj)
        rim = crossed[outside & (surface[crossed] == JUNCTION)]
        surface[rim], t[rim], face[rim] = chain.segments[chain.junction - 1], t_junction[rim], True
        inside = ~outside
        rays = crossed[inside]
        if not rays.size:
            return
        tj = tj[inside]
        dx, dy, dz = dx[inside], dy[inside], dz[inside]
        ox, oy, oz = _take(ox, inside), _take(oy, inside), _take(oz, inside)
        start = (ox + tj * dx, oy + tj * dy, oz + tj * dz)
        side_surface = np.full(rays.size, SIDE_END, np.uint8)
        side_t = np.full(rays.size, np.inf, F32)
        side_face = np.zeros(rays.size, bool)
        self._walk(
            chain, start, (dx, dy, dz), chain.junction, np.arange(rays.size), +1, side_surface, side_t, side_face
        )
        side_surface[side_surface == OFF_WALL] = SIDE_END
        total = tj + side_t
        # An exit at infinity (down a branch's end) is farther than any wall; a ray that left the
        # stone branch's section at the junction (JUNCTION) is the side branch's.
        farther = (total > t[rays]) | (surface[rays] == JUNCTION)
        chosen = rays[farther]
        surface[chosen], t[chosen], face[chosen] = side_surface[farther], total[farther], side_face[farther]

    def _walk(
        self,
        chain: _Chain,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        position: int,
        active: np.ndarray,
        direction: int,
        surface: np.ndarray,
        t: np.ndarray,
        face: np.ndarray,
        t_junction: np.ndarray | None = None,
    ) -> np.ndarray:
        """Follow ``active`` rays segment by segment along ``chain`` in ``direction``, noting in
        ``surface`` and ``t`` where each meets the wall; returns the rays that left the first segment
        the other way. With ``t_junction``, notes where rays cross the junction plane going on."""
        reverse = np.zeros(0, np.intp)
        first = True
        # The rays still travelling, as compact rows that shrink with every segment.
        if active.size == d[0].size:  # all of them, in order
            (dx, dy, dz), (ox, oy, oz) = d, o
        else:
            (dx, dy, dz), (ox, oy, oz) = _subset(d, o, active)
        entered: _Plane | None = None  # the plane the rays came through, from the previous segment
        ids = chain.segments
        while active.size and 0 <= position < len(ids):
            k = ids[position]
            ax, ay, az = _floats(self.axes[k])
            vx, vy, vz = _floats(self.vertices[k])
            t_wall = self._frustum((ox, oy, oz), (dx, dy, dz), (ax, ay, az), (vx, vy, vz), k)
            # The rays came in through one miter plane and may leave through the other.
            near, far = (position, position + 1) if direction > 0 else (position + 1, position)
            entry = entered if entered is not None else self._plane(chain, (ox, oy, oz), (dx, dy, dz), near)
            toward = self._plane(chain, (ox, oy, oz), (dx, dy, dz), far)
            behind, ahead = (entry, toward) if direction > 0 else (toward, entry)
            t_ahead, t_behind = ahead.exit(+1), behind.exit(-1)
            on_wall = (t_wall <= t_ahead) & (t_wall <= t_behind) & (t_wall < np.inf)
            hit = active[on_wall]
            surface[hit] = k
            t[hit] = t_wall[on_wall]
            onward = t_ahead < t_behind if direction > 0 else t_behind <= t_ahead
            moving = ~on_wall & onward
            if first:
                reverse = active[~on_wall & ~onward]
                first = False
            if chain.junction is not None and direction < 0 and position == chain.junction:
                # Back into the trunk through the junction plane: the part of the branch's section
                # outside the trunk's disc is the rim of the junction, a wall facing the branch.
                rim = moving & self._outside(ids[position - 1], (ox, oy, oz), (dx, dy, dz), t_behind)
                rays = active[rim]
                surface[rays], t[rays], face[rays] = k, t_behind[rim], True
                moving &= ~rim
            elif t_junction is not None and direction > 0 and position + 1 == chain.junction:
                t_junction[active[moving]] = t_ahead[moving]
                # Outside the stone branch's section there: only the side branch (or the rim) is ahead.
                astray = moving & self._outside(ids[position + 1], (ox, oy, oz), (dx, dy, dz), t_ahead)
                rays = active[astray]
                surface[rays], t[rays] = JUNCTION, t_ahead[astray]
                moving &= ~astray
            active = active[moving]
            if active.size:
                (dx, dy, dz), (ox, oy, oz) = _subset((dx, dy, dz), (ox, oy, oz), moving)
                entered = toward.subset(moving)
            position += direction
        return reverse

    def _frustum(
        self,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        axis: tuple[float, float, float],
        vertex: tuple[float, float, float],
        k: int,
    ) -> np.ndarray:
        """Distance along each ray to where it leaves segment ``k``'s cone, seen from inside:
        |w⊥(t)| = r0 + slope · along(t), the larger root (the first crossing where the cone narrows
        faster than the ray turns toward its axis); inf where it never leaves through the wall."""
        (ox, oy, oz), (dx, dy, dz), (ax, ay, az), (vx, vy, vz) = o, d, axis, vertex
        wx, wy, wz = ox - vx, oy - vy, oz - vz
        wa = wx * ax + wy * ay + wz * az
        wx, wy, wz = wx - wa * ax, wy - wa * ay, wz - wa * az  # origin's offset from the axis
        da = dx * ax + dy * ay + dz * az
        qb = wx * dx + wy * dy + wz * dz
        slope = float(self.slope[k])
        if slope == 0.0:  # a cylinder
            qa = np.maximum(1.0 - da * da, F32(1e-9))
            qc = wx * wx + wy * wy + wz * wz - float(self.r0[k]) ** 2
            return (np.sqrt(np.maximum(qb * qb - qa * qc, 0.0)) - qb) / qa
        radius = float(self.r0[k]) + slope * wa  # the cone's radius level with the origin
        qa = 1.0 - da * da * F32(1.0 + slope * slope)
        qb = qb - radius * slope * da
        qc = wx * wx + wy * wy + wz * wz - radius * radius
        disc = qb * qb - qa * qc
        safe = np.where(np.abs(qa) < 1e-6, F32(1e-6), qa)
        root = (np.sqrt(np.maximum(disc, 0.0)) - qb) / safe
        never = (disc < 0.0) | (root < 0.0)
        return np.where(never, F32(np.inf), root).astype(F32)

    def _outside(
        self,
        segment: int,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        t_cross: np.ndarray,
    ) -> np.ndarray:
        """Rays whose point at ``t_cross`` lies outside ``segment``'s cone."""
        ax, ay, az = _floats(self.axes[segment])
        vx, vy, vz = _floats(self.vertices[segment])
        tc = np.where(np.isfinite(t_cross), t_cross, F32(0.0))
        px, py, pz = o[0] + tc * d[0] - vx, o[1] + tc * d[1] - vy, o[2] + tc * d[2] - vz
        along = px * ax + py * ay + pz * az
        px, py, pz = px - along * ax, py - along * ay, pz - along * az
        radius = float(self.r0[segment]) + float(self.slope[segment]) * along
        return np.asarray(px * px + py * py + pz * pz > radius * radius)

    def _plane(
        self, chain: _Chain, o: tuple[Scalar, Scalar, Scalar], d: tuple[np.ndarray, np.ndarray, np.ndarray], j: int
    ) -> _Plane:
        (px, py, pz), (nx, ny, nz) = chain.planes[j]
        return _Plane(
            d[0] * nx + d[1] * ny + d[2] * nz,
            (px - o[0]) * nx + (py - o[1]) * ny + (pz - o[2]) * nz,
        )

    def _walls(
        self,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        surface: np.ndarray,
        t: np.ndarray,
        face: np.ndarray,
    ) -> Hits:
        """Hits of the rays on the walls found by ``_walk``: ray i on segment ``surface[i]``'s wall at
        ``t[i]``; rays off the wall (``OFF_WALL``, ``SIDE_END``) have left the modelled duct (DUCT_END).

        All rays at once, each with its segment's constants gathered by cv2.LUT: the same float32
        arithmetic per ray as segment by segment, without a gather and a scatter per segment."""
        wall = surface < STONE_SURFACE
        tw = np.where(wall, t, F32(0.0))  # keeps the arithmetic finite off the wall
        ax, ay, az, vx, vy, vz, s1x, s1y, s1z, s2x, s2y, s2z, sigma, r0, slope, scale = (
            cv2.LUT(surface, table) for table in self._segment_tables
        )
        rx, ry, rz = o[0] + tw * d[0] - vx, o[1] + tw * d[1] - vy, o[2] + tw * d[2] - vz
        along = rx * ax + ry * ay + rz * az
        rx, ry, rz = rx - along * ax, ry - along * ay, rz - along * az
        # Inward normal of the cone: −(radial / radius − slope · axis) / √(1 + slope²).
        inv_r = -scale / np.maximum(r0 + slope * along, F32(1e-3))
        tilt = slope * scale
        angle = np.arctan2(rx * s2x + ry * s2y + rz * s2z, rx * s1x + ry * s1y + rz * s1z)
        zero = F32(0.0)
        nx, ny, nz = rx * inv_r + tilt * ax, ry * inv_r + tilt * ay, rz * inv_r + tilt * az
        if face.any():  # the junction's rim: the plane's normal, turned toward the ray
            fx, fy, fz = self._junction_normal
            toward = np.where(d[0] * fx + d[1] * fy + d[2] * fz > 0.0, F32(-1.0), F32(1.0))
            nx = np.where(face, toward * fx, nx)
            ny = np.where(face, toward * fy, ny)
            nz = np.where(face, toward * fz, nz)
        return Hits(
            t,
            cv2.LUT(surface, self._segment_kind),
            np.where(wall, nx, zero),
            np.where(wall, ny, zero),
            np.where(wall, nz, zero),
            np.where(wall, sigma + along, zero),
            np.where(wall, angle * F32(self.around) + 61.0, zero),
            np.zeros(t.size, bool),
            surface,
        )

    def _ellipsoids(
        self,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        out: Hits,
        cull: Cull | None,
    ) -> None:
        """Intersect the calculi and the debris (ellipsoids) and keep each where it is nearest."""
        shared = not any(isinstance(c, np.ndarray) and c.ndim for c in o)
        for obj in self._objects:
            rays: np.ndarray | None = None
            if shared and cull is not None:
                rays = cull(np.array(obj.centre), obj.bound)
            elif not shared:  # per-ray origins (seen through the orifice): the rays whose line passes near
                cx, cy, cz = obj.centre[0] - o[0], obj.centre[1] - o[1], obj.centre[2] - o[2]
                along = cx * d[0] + cy * d[1] + cz * d[2]
                miss = cx * cx + cy * cy + cz * cz - along * along
                rays = np.flatnonzero((miss < obj.bound * obj.bound) & (along > -obj.bound))
            if rays is not None and not rays.size:
                continue
            self._ellipsoid(obj, o, d, out, rays)

    def _ellipsoid(
        self,
        obj: _Object,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        out: Hits,
        rays: np.ndarray | None,
    ) -> None:
        m, c = obj.frame, obj.centre
        if rays is not None:
            d = (d[0][rays], d[1][rays], d[2][rays])
            o = (_take(o[0], rays), _take(o[1], rays), _take(o[2], rays))
        w = (o[0] - c[0], o[1] - c[1], o[2] - c[2])
        ol = [m[i, 0] * w[0] + m[i, 1] * w[1] + m[i, 2] * w[2] for i in range(3)]
        dl = [m[i, 0] * d[0] + m[i, 1] * d[1] + m[i, 2] * d[2] for i in range(3)]
        qa = dl[0] * dl[0] + dl[1] * dl[1] + dl[2] * dl[2]
        qb = ol[0] * dl[0] + ol[1] * dl[1] + ol[2] * dl[2]
        qc = ol[0] * ol[0] + ol[1] * ol[1] + ol[2] * ol[2] - 1.0
        disc = qb * qb - qa * qc
        t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa
        current = out.t if rays is None else out.t[rays]
        hit = np.flatnonzero((disc > 0.0) & (t > 0.0) & (t < current))
        if not hit.size:
            return
        th = t[hit]
        pl = [_take(x, hit) + th * y[hit] for x, y in zip(ol, dl, strict=True)]
        # Normal: the gradient of |M (p − c)|², i.e. Mᵀ p_local, normalised.
        n = [m[0, i] * pl[0] + m[1, i] * pl[1] + m[2, i] * pl[2] for i in range(3)]
        norm = 1.0 / np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        where = hit if rays is None else rays[hit]
        out.t[where] = th
        out.kind[where] = obj.kind
        out.surface[where] = obj.surface
        out.nx[where], out.ny[where], out.nz[where] = n[0] * norm, n[1] * norm, n[2] * norm
        # Box projection: each point takes the face of the cube its local normal points to most, so
        # the texture is never squeezed into streaks (a single planar map degenerates somewhere).
        ax, ay = np.abs(pl[0]), np.abs(pl[1])
        big_x, big_y = (ax >= ay) & (ax >= np.abs(pl[2])), ay >= np.abs(pl[2])
        out.u[where] = np.where(big_x, pl[1], np.where(big_y, pl[2], pl[0])) * 4.0 + 101.0
        out.v[where] = np.where(big_x, pl[2], np.where(big_y, pl[0], pl[1])) * 4.0 + 57.0


@dataclass(frozen=True, slots=True)
class _Plane:
    """A miter plane as the rays see it: ``dn`` = direction · normal, ``gap`` = (point − origin) · normal."""

    dn: np.ndarray
    gap: Scalar  # shared (float) or per ray, like the origin

    def exit(self, sign: int) -> np.ndarray:
        """Distance to the plane for rays crossing it along ``sign × normal``; else inf."""
        crossing = self.dn * sign > 1e-6
        return np.divide(self.gap, self.dn, out=np.full(self.dn.shape, np.inf, F32), where=crossing)

    def subset(self, select: np.ndarray) -> _Plane:
        return _Plane(self.dn[select], _take(self.gap, select))


def _subset(
    d: tuple[np.ndarray, np.ndarray, np.ndarray], o: tuple[Scalar, Scalar, Scalar], select: np.ndarray
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], tuple[Scalar, Scalar, Scalar]]:
    """The rays ``select`` (indices or a mask) picks: directions, and origins where per ray."""
    return (d[0][select], d[1][select], d[2][select]), (_take(o[0], select), _take(o[1], select), _take(o[2], select))


def _take(c: Scalar, index: np.ndarray) -> Scalar:
    """``c[index]`` for a per-ray component, ``c`` itself for a shared one."""
    return c[index] if isinstance(c, np.ndarray) and c.ndim else c


def _floats(v: np.ndarray) -> tuple[float, float, float]:
    # Python floats, so that arithmetic with float32 arrays stays float32 (NumPy scalars would not).
    return float(v[0]), float(v[1]), float(v[2])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / float(np.linalg.norm(v))
