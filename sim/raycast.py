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


class Hits:
    """Per-ray record: distance from the camera, kind, unit normal, texture coordinates (mm)."""

    def __init__(self, n: int) -> None:
        self.t = np.zeros(n, F32)
        self.kind = np.zeros(n, np.uint8)
        self.nx, self.ny, self.nz = np.zeros(n, F32), np.zeros(n, F32), np.zeros(n, F32)
        self.u, self.v = np.zeros(n, F32), np.zeros(n, F32)
        self.through_orifice = np.zeros(n, bool)

    def put(self, index: np.ndarray, other: Hits, offset: np.ndarray) -> None:
        """Write ``other`` (one entry per ``index``) into this record, distances plus ``offset``."""
        self.t[index] = other.t + offset
        for name in ("kind", "nx", "ny", "nz", "u", "v"):
            getattr(self, name)[index] = getattr(other, name)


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
        hits = Hits(dx.size)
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
        cap = (disc > 0.0) & (t_cap > 0.0) & (t_cap < t_wall)
        t = np.where(cap, t_cap, t_wall)
        hits.t = t
        hits.kind = np.where(cap, Kind.PAPILLA, np.where(t_wall >= self.far, Kind.NOTHING, Kind.DUODENUM)).astype(
            np.uint8
        )
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        inv_r = F32(1.0 / a.duodenum_radius)
        hits.ny, hits.nz = -py * inv_r, -pz * inv_r  # toward the axis; nx stays 0
        hits.u = px
        hits.v = np.arctan2(py, pz) * F32(self.duodenum_v)  # the seam is behind the camera
        idx = np.flatnonzero(cap)
        if idx.size:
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
        out = Hits(dx.size)
        out.t[:] = np.inf
        out.kind[:] = Kind.DUCT_END
        back = self._walk((ox, oy, oz), (dx, dy, dz), start, np.arange(dx.size), +1, out)
        if back.size and start > 0:  # only rays bent far back leave their first segment backward
            self._walk((ox, oy, oz), (dx, dy, dz), start - 1, back, -1, out)
        self._stone((ox, oy, oz), (dx, dy, dz), out)
        out.t[~np.isfinite(out.t)] = 200.0
        return out

    def _walk(
        self,
        o: tuple[Scalar, Scalar, Scalar],
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        k: int,
        active: np.ndarray,
        direction: int,
        out: Hits,
    ) -> np.ndarray:
        """Follow ``active`` rays segment by segment in ``direction``; returns the rays that left the
        first segment the other way."""
        reverse = np.zeros(0, np.int64)
        first = True
        r2 = self.anatomy.duct_radius**2
        while active.size and 0 <= k < len(self.axes):
            full = active.size == d[0].size
            dx, dy, dz = d if full else (d[0][active], d[1][active], d[2][active])
            ox, oy, oz = o if full else (_take(o[0], active), _take(o[1], active), _take(o[2], active))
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
            t_ahead = _plane_exit((ox, oy, oz), (dx, dy, dz), self.vertices_at(k + 1), self.ahead[k], +1)
            t_behind = _plane_exit((ox, oy, oz), (dx, dy, dz), (vx, vy, vz), self.behind[k], -1)
            on_wall = (t_wall <= t_ahead) & (t_wall <= t_behind)
            hit = np.flatnonzero(on_wall)
            if hit.size:
                self._wall_hit(
                    k,
                    active[hit],
                    t_wall[hit],
                    (dx[hit], dy[hit], dz[hit]),
                    (_take(ox, hit), _take(oy, hit), _take(oz, hit)),
                    out,
                )
            onward = t_ahead < t_behind if direction > 0 else t_behind <= t_ahead
            moving = ~on_wall & onward
            if first:
                reverse = active[~on_wall & ~onward]
                first = False
            active = active[moving]
            k += direction
        return reverse

    def vertices_at(self, k: int) -> tuple[float, float, float]:
        return _floats(self.anatomy.duct_vertices[k])

    def _wall_hit(
        self,
        k: int,
        index: np.ndarray,
        t: np.ndarray,
        d: tuple[np.ndarray, np.ndarray, np.ndarray],
        o: tuple[Scalar, Scalar, Scalar],
        out: Hits,
    ) -> None:
        ax, ay, az = _floats(self.axes[k])
        vx, vy, vz = self.vertices_at(k)
        rx, ry, rz = o[0] + t * d[0] - vx, o[1] + t * d[1] - vy, o[2] + t * d[2] - vz
        along = rx * ax + ry * ay + rz * az
        rx, ry, rz = rx - along * ax, ry - along * ay, rz - along * az
        inv_r = -1.0 / self.anatomy.duct_radius
        s1, s2 = _floats(self.side[k]), _floats(self.side2[k])
        out.t[index] = t
        out.kind[index] = Kind.DUCT
        out.nx[index], out.ny[index], out.nz[index] = rx * inv_r, ry * inv_r, rz * inv_r
        out.u[index] = float(self.sigma[k]) + along
        angle = np.arctan2(rx * s2[0] + ry * s2[1] + rz * s2[2], rx * s1[0] + ry * s1[1] + rz * s1[2])
        out.v[index] = angle * F32(self.around) + 61.0

    def _stone(self, o: tuple[Scalar, Scalar, Scalar], d: tuple[np.ndarray, np.ndarray, np.ndarray], out: Hits) -> None:
        """Intersect the calculus (an ellipsoid) and keep it where it is nearer than the wall."""
        a = self.anatomy
        m = (a.calculus_rotation.T / a.calculus_axes[:, None]).astype(F32)  # world → unit-sphere frame
        c = _floats(a.calculus_centre)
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


def _plane_exit(
    o: tuple[Scalar, Scalar, Scalar],
    d: tuple[np.ndarray, np.ndarray, np.ndarray],
    point: tuple[float, float, float],
    normal: np.ndarray,
    sign: int,
) -> np.ndarray:
    """Distance to the plane through ``point`` for rays crossing it along ``sign × normal``; else inf."""
    nx, ny, nz = (float(c) for c in normal)
    dn = d[0] * nx + d[1] * ny + d[2] * nz
    gap = (point[0] - o[0]) * nx + (point[1] - o[1]) * ny + (point[2] - o[2]) * nz
    crossing = dn * sign > 1e-6
    return np.where(crossing, gap / np.where(crossing, dn, F32(1.0)), F32(np.inf)).astype(F32)


def _take(c: Scalar, index: np.ndarray) -> Scalar:
    """``c[index]`` for a per-ray component, ``c`` itself for a shared one."""
    return c[index] if isinstance(c, np.ndarray) and c.ndim else c


def _floats(v: np.ndarray) -> tuple[float, float, float]:
    # Python floats, so that arithmetic with float32 arrays stays float32 (NumPy scalars would not).
    return float(v[0]), float(v[1]), float(v[2])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / float(np.linalg.norm(v))
