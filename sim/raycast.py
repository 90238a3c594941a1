"""Closed-form ray casting of the phantom: which surface each pixel's ray hits, where, and its normal.

No ray marching: every primitive is intersected analytically. The duodenum is a cylinder about the
world x axis seen from inside (the larger root of a quadratic); the papilla a sphere seen from
outside (the smaller root), counted where it lies in front of the wall; rays that hit the papilla
inside the orifice carry on into the duct. The duct is a chain of mitred cylinders: a ray is followed
segment by segment, leaving a segment either through its wall (a hit) or through the miter plane
into the next one. The calculus is an ellipsoid (a unit sphere after an affine map).

Arrays are float32 structure-of-arrays (one 1-D array per component): NumPy is several times faster
on contiguous rows than on fancy-indexed (3, n) blocks, and this runs for 77k rays per frame.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from sim.anatomy import Anatomy, Region

F32 = np.float32
Scalar = float | np.ndarray  # a ray origin component: shared (float) or per ray


class Kind(enum.IntEnum):
    """What a pixel's ray hit first."""

    NOTHING = 0  # the far duodenum, beyond the light's reach
    DUODENUM = 1
    PAPILLA = 2
    DUCT = 3
    DUCT_END = 4  # left the modelled duct at either end: the dark lumen
    CALCULUS = 5
    TISSUE = 6  # the camera itself is in tissue


@dataclass(slots=True)
class Hits:
    """Per-ray record: distance from the camera, kind, unit normal, texture coordinates (mm)."""

    t: np.ndarray
    kind: np.ndarray  # uint8 Kind
    nx: np.ndarray
    ny: np.ndarray
    nz: np.ndarray
    u: np.ndarray
    v: np.ndarray
    through_orifice: np.ndarray

    def put(self, index: np.ndarray, other: Hits, offset: np.ndarray) -> None:
        """Write ``other`` (one entry per ``index``) into this record, distances plus ``offset``."""
        self.t[index] = other.t + offset
        for name in ("kind", "nx", "ny", "nz", "u", "v"):
            getattr(self, name)[index] = getattr(other, name)


_OFF_WALL = 255  # segment index of a ray that hits no duct wall (a cv2.LUT index, hence uint8)


class RayCaster:
    def __init__(self, anatomy: Anatomy, far_mm: float) -> None:
        a = self.anatomy = anatomy
        self.far = F32(far_mm)
        v = a.duct_vertices
        self.axes = np.stack([_unit(v[k + 1] - v[k]) for k in range(len(v) - 1)])
        count = len(self.axes)
        # Miter planes halve the angle between neighbours, so neighbouring cross-sections coincide.
        self.ahead = np.stack([_unit(self.axes[k] + self.axes[min(k + 1, count - 1)]) for k in range(count)])
        self.behind = np.stack([_unit(self.axes[k] + self.axes[max(k - 1, 0)]) for k in range(count)])
        # Miter plane j passes through vertex j: segment k lies between planes k (behind) and k + 1
        # (ahead). A segment's plane ahead is its successor's plane behind (the same sum of axes).
        self._planes = [
            (_floats(v[j]), _floats(self.behind[j] if j < count else self.ahead[-1])) for j in range(count + 1)
        ]
        # Angle reference per segment, parallel-transported so that the texture runs on across joints.
        side = [_unit(np.cross(self.axes[0], a.approach_down))]
        for axis in self.axes[1:]:
            side.append(_unit(side[-1] - (side[-1] @ axis) * axis))
        self.side = np.stack(side)
        self.side2 = np.cross(self.axes, self.side)
        self.sigma = a.duct_start_sigma + a.duct_segment_mm * np.arange(count)
        self.around = 32.0 / (2 * np.pi)  # texture mm per radian: one 32 mm texture period around
        # Around the duodenum the texture seam must fall on a whole number of periods.
        self.duodenum_v = round(2 * np.pi * a.duodenum_radius / 32.0) * 32.0 / (2 * np.pi)
        # Per segment, what a wall hit is computed from, as 256-entry tables (cv2.LUT by segment):
        # axis, first vertex, the two angle references (3 rows each) and the arc coordinate.
        per_segment = np.concatenate([self.axes.T, v[:-1].T, self.side.T, self.side2.T, self.sigma[None]])
        self._segment_tables = np.zeros((len(per_segment), 256), F32)
        self._segment_tables[:, :count] = per_segment
        self._segment_kind = np.full(256, Kind.DUCT_END, np.uint8)
        self._segment_kind[:count] = Kind.DUCT
        # The calculus: world → unit-sphere frame.
        self._stone_frame = (a.calculus_rotation.T / a.calculus_axes[:, None]).astype(F32)

    def cast(
        self, origin: np.ndarray, d: tuple[np.ndarray, np.ndarray, np.ndarray], region: Region, segment: int
    ) -> Hits:
        """Cast unit rays ``d`` from ``origin`` (a camera in ``region``; ``segment`` in the duct)."""
        if region is Region.DUCT:
            return self._duct(float(origin[0]), float(origin[1]), float(origin[2]), *d, segment)
        hits = self._duodenum(origin, *d)
        hole = np.flatnonzero(hits.through_orifice)
        if hole.size:
            dx, dy, dz = (c[hole] for c in d)
            t0 = hits.t[hole]
            ox, oy, oz = _floats(origin)
            inner = self._duct(ox + t0 * dx, oy + t0 * dy, oz + t0 * dz, dx, dy, dz, 0)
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
        self, ox: Scalar, oy: Scalar, oz: Scalar, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, start: int
    ) -> Hits:
        """Rays from inside the duct, starting in segment ``start``; origins shared or per ray."""
        o, d = (ox, oy, oz), (dx, dy, dz)
        segment = np.full(dx.size, _OFF_WALL, np.uint8)  # whose wall each ray hits …
        t = np.full(dx.size, np.inf, F32)  # … and how far away
        back = self._walk(o, d, start, np.arange(dx.size), +1, segment, t)
        if back.size and start > 0:  # only rays bent far back leave their first segment backward
            self._walk(o, d, start - 1, back, -1, segment, t)
        out = self._walls(o, d, segment, t)
        self._stone(o, d, out)
        out.t[~np.isfinite(out.t)] = 200.0
        return out

    def _walk(
        self,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        k: int,
        active: np.ndarray,
        direction: int,
        segment: np.ndarray,
        t: np.ndarray,
    ) -> np.ndarray:
        """Follow ``active`` rays segment by segment in ``direction``, noting in ``segment`` and ``t``
        where each meets the wall; returns the rays that left the first segment the other way."""
        reverse = np.zeros(0, np.intp)
        first = True
        r2 = self.anatomy.duct_radius**2
        # The rays still travelling, as compact rows that shrink with every segment.
        if active.size == d[0].size:  # all of them, in order
            (dx, dy, dz), (ox, oy, oz) = d, o
        else:
            (dx, dy, dz), (ox, oy, oz) = _subset(d, o, active)
        entered: _Plane | None = None  # the plane the rays came through, from the previous segment
        while active.size and 0 <= k < len(self.axes):
            ax, ay, az = _floats(self.axes[k])
            vx, vy, vz = self.vertices_at(k)
            wx, wy, wz = ox - vx, oy - vy, oz - vz
            wa = wx * ax + wy * ay + wz * az
            wx, wy, wz = wx - wa * ax, wy - wa * ay, wz - wa * az  # origin's offset from the axis
            da = dx * ax + dy * ay + dz * az
            qa = np.maximum(1.0 - da * da, F32(1e-9))
            qb = wx * dx + wy * dy + wz * dz
            qc = wx * wx + wy * wy + wz * wz - r2
            t_wall = (np.sqrt(np.maximum(qb * qb - qa * qc, 0.0)) - qb) / qa
            # The rays came in through one miter plane and may leave through the other.
            near, far = (k, k + 1) if direction > 0 else (k + 1, k)
            entry = entered if entered is not None else self._plane((ox, oy, oz), (dx, dy, dz), near)
            toward = self._plane((ox, oy, oz), (dx, dy, dz), far)
            behind, ahead = (entry, toward) if direction > 0 else (toward, entry)
            t_ahead, t_behind = ahead.exit(+1), behind.exit(-1)
            on_wall = (t_wall <= t_ahead) & (t_wall <= t_behind)
            hit = active[on_wall]
            segment[hit] = k
            t[hit] = t_wall[on_wall]
            onward = t_ahead < t_behind if direction > 0 else t_behind <= t_ahead
            moving = ~on_wall & onward
            if first:
                reverse = active[~on_wall & ~onward]
                first = False
            active = active[moving]
            if active.size:
                (dx, dy, dz), (ox, oy, oz) = _subset((dx, dy, dz), (ox, oy, oz), moving)
                entered = toward.subset(moving)
            k += direction
        return reverse

    def _plane(self, o: tuple[Scalar, Scalar, Scalar], d: tuple[np.ndarray, np.ndarray, np.ndarray], j: int) -> _Plane:
        (px, py, pz), (nx, ny, nz) = self._planes[j]
        return _Plane(
            d[0] * nx + d[1] * ny + d[2] * nz,
            (px - o[0]) * nx + (py - o[1]) * ny + (pz - o[2]) * nz,
        )

    def vertices_at(self, k: int) -> tuple[float, float, float]:
        return _floats(self.anatomy.duct_vertices[k])

    def _walls(
        self,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        segment: np.ndarray,
        t: np.ndarray,
    ) -> Hits:
        """Hits of the rays on the walls found by ``_walk``: ray i on segment ``segment[i]``'s wall at
        ``t[i]``; rays off the wall (``_OFF_WALL``) have left the modelled duct (DUCT_END).

        All rays at once, each with its segment's constants gathered by cv2.LUT: the same float32
        arithmetic per ray as segment by segment, without a gather and a scatter per segment."""
        wall = segment != _OFF_WALL
        tw = np.where(wall, t, F32(0.0))  # keeps the arithmetic finite off the wall
        ax, ay, az, vx, vy, vz, s1x, s1y, s1z, s2x, s2y, s2z, sigma = (
            cv2.LUT(segment, table) for table in self._segment_tables
        )
        rx, ry, rz = o[0] + tw * d[0] - vx, o[1] + tw * d[1] - vy, o[2] + tw * d[2] - vz
        along = rx * ax + ry * ay + rz * az
        rx, ry, rz = rx - along * ax, ry - along * ay, rz - along * az
        inv_r = -1.0 / self.anatomy.duct_radius
        angle = np.arctan2(rx * s2x + ry * s2y + rz * s2z, rx * s1x + ry * s1y + rz * s1z)
        zero = F32(0.0)
        return Hits(
            t,
            cv2.LUT(segment, self._segment_kind),
            np.where(wall, rx * inv_r, zero),
            np.where(wall, ry * inv_r, zero),
            np.where(wall, rz * inv_r, zero),
            np.where(wall, sigma + along, zero),
            np.where(wall, angle * F32(self.around) + 61.0, zero),
            np.zeros(t.size, bool),
        )

    def _stone(self, o: tuple[Scalar, Scalar, Scalar], d: tuple[np.ndarray, np.ndarray, np.ndarray], out: Hits) -> None:
        """Intersect the calculus (an ellipsoid) and keep it where it is nearer than the wall."""
        m = self._stone_frame
        c = _floats(self.anatomy.calculus_centre)
        w = (o[0] - c[0], o[1] - c[1], o[2] - c[2])
        ol = [m[i, 0] * w[0] + m[i, 1] * w[1] + m[i, 2] * w[2] for i in range(3)]
        dl = [m[i, 0] * d[0] + m[i, 1] * d[1] + m[i, 2] * d[2] for i in range(3)]
        qa = dl[0] * dl[0] + dl[1] * dl[1] + dl[2] * dl[2]
        qb = ol[0] * dl[0] + ol[1] * dl[1] + ol[2] * dl[2]
        qc = ol[0] * ol[0] + ol[1] * ol[1] + ol[2] * ol[2] - 1.0
        disc = qb * qb - qa * qc
        t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa
        hit = np.flatnonzero((disc > 0.0) & (t > 0.0) & (t < out.t))
        if not hit.size:
            return
        th = t[hit]
        pl = [_take(x, hit) + th * y[hit] for x, y in zip(ol, dl, strict=True)]
        # Normal: the gradient of |M (p − c)|², i.e. Mᵀ p_local, normalised.
        n = [m[0, i] * pl[0] + m[1, i] * pl[1] + m[2, i] * pl[2] for i in range(3)]
        norm = 1.0 / np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        out.t[hit] = th
        out.kind[hit] = Kind.CALCULUS
        out.nx[hit], out.ny[hit], out.nz[hit] = n[0] * norm, n[1] * norm, n[2] * norm
        # Box projection: each point takes the face of the cube its local normal points to most, so
        # the texture is never squeezed into streaks (a single planar map degenerates somewhere).
        ax, ay = np.abs(pl[0]), np.abs(pl[1])
        big_x, big_y = (ax >= ay) & (ax >= np.abs(pl[2])), ay >= np.abs(pl[2])
        out.u[hit] = np.where(big_x, pl[1], np.where(big_y, pl[2], pl[0])) * 4.0 + 101.0
        out.v[hit] = np.where(big_x, pl[2], np.where(big_y, pl[0], pl[1])) * 4.0 + 57.0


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
