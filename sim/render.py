"""Shades the ray-cast phantom (sim.raycast) the way an endoscope sees it.

The only light is the LED at the lens: irradiance ∝ cos^k(field angle) / distance², so the far
lumen is dark and near tissue bright. Mucosa is Lambertian with procedural, tileable textures
(mottling, vessels, a fine height field for bump mapping), duodenal circular folds, and wet Blinn
highlights (light and eye coincide, so a highlight is where the surface faces the tip). An auto
exposure maps the 97th percentile of radiance to a fixed level, a filmic shoulder and a 2.2 gamma
make the picture. Tissue nearer than a few millimetres is out of focus and, nearer still,
"red-out": light passing through tissue pressed on the lens floods the view red (a stone on the lens
glows brown). A camera pressed into tissue sees only that glow.

Colour is albedo × tone(irradiance) with tone ≤ 1: a tissue's hue does not change with brightness,
as on a real scope, which keeps the pixel detectors' colour tests meaningful from dark to bright.

What the phantom's ``ImageConditions`` (sim.difficulty) add: a lens distortion of the fisheye (the
ray table), vignetting, stronger highlights, bile pooled in the duodenum (submerged tissue seen
through yellow-green bile) and tinting the duct's walls, bubbles on the mucosa (glossy rings drawn
where they are not hidden), the exposure's hunting (a gain ``render`` is given) and motion blur (a
smear ``render`` is given). None of it reaches ``Rendering.value``, ``kind`` or ``depth``: the ground
truth is made from the geometry and the nominal exposure, as a labeller sees through the artefacts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim.anatomy import Anatomy, Pose, Region, ScopeConfig
from sim.difficulty import ImageConditions
from sim.raycast import F32, Hits, Kind, RayCaster


@dataclass(frozen=True, slots=True)
class RenderConfig:
    # Internal render resolution; the image is upscaled to the output size (the optics are soft).
    width: int = 320
    height: int = 240
    # Output image size (the paper's 640×480).
    out_width: int = 640
    out_height: int = 480
    # Rays travelling farther than this are unlit, mm.
    far_mm: float = 150.0
    # Tissue nearer than red_out_far_mm starts to turn red-out; nearer than red_out_near_mm it is.
    red_out_far_mm: float = 2.6
    red_out_near_mm: float = 1.3
    # Near limit of the depth of field, mm: nearer tissue is progressively blurred.
    focus_near_mm: float = 4.5
    # Auto exposure maps the 97th percentile of radiance to this value before the tone curve.
    exposure_target: float = 1.0


@dataclass(frozen=True, slots=True)
class Rendering:
    """An image and the per-pixel facts the ground truth is made from (at the render resolution)."""

    image: np.ndarray  # out_height × out_width × 3 uint8 BGR
    kind: np.ndarray  # height × width uint8 (Kind)
    depth: np.ndarray  # height × width float32, mm along the ray (0 inside tissue)
    value: np.ndarray  # height × width float32 in [0, 1]: noise- and texture-free display brightness
    through_orifice: np.ndarray  # height × width bool: the ray entered the duct through the orifice
    region: Region
    surface: np.ndarray  # height × width uint8: sim.raycast surface id (duct segment, stone, side end …)


# Per-Kind tables (index = Kind): linear RGB albedo and material parameters.
_ALBEDO = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.80, 0.34, 0.25],  # duodenal mucosa: orange-red
        [0.84, 0.42, 0.47],  # papilla: pink
        [0.82, 0.43, 0.41],  # bile duct: pale pink
        [0.0, 0.0, 0.0],
        [0.52, 0.32, 0.09],  # calculus: yellow-brown
        [0.0, 0.0, 0.0],
        [0.46, 0.36, 0.12],  # debris: bile-stained sludge
    ],
    dtype=F32,
)
_VESSEL_TINT = (0.45, 0.72, 0.62)  # how much a vessel darkens R, G, B: red vessels
_VESSELS = np.array([0, 0.8, 0.6, 0.9, 0, 0.25, 0, 0.1], F32)  # on the stone: dark cracks
_MOTTLE = np.array([0, 0.12, 0.16, 0.10, 0, 0.5, 0, 0.6], F32)
_BUMP = np.array([0, 0.35, 0.30, 0.30, 0, 0.6, 0, 0.5], F32)
_SPECULAR = np.array([0, 0.4, 0.8, 0.9, 0, 0.35, 0, 0.5], F32)
_FOLDS = np.array([0, 1.0, 0, 0, 0, 0, 0, 0], F32)
# What bile does to each channel of what is seen through it (yellow-green: blue absorbed most).
_BILE_FILTER = (0.86, 0.9, 0.34)
_RED_OUT = (0.74, 0.03, 0.006)  # linear RGB of tissue pressed on the lens
_STONE_OUT = (0.50, 0.20, 0.03)  # … and of the calculus
_TEXELS_PER_MM = 16.0
_TEXTURE = 512  # texels: a 32 mm period


class Renderer:
    """Renders one ``Anatomy``; construction builds its texture, ray table and lookup tables (~0.2 s).

    Per frame everything runs on float32 rows of one entry per pixel. What does not change between
    frames is built here: the rays and the LED profile (camera intrinsics), the texture, and the
    per-``Kind`` material tables as 256-entry lookup tables, which ``cv2.LUT`` gathers by the
    pixels' ``Kind`` an order of magnitude faster than NumPy's fancy indexing.
    """

    def __init__(
        self,
        anatomy: Anatomy,
        scope: ScopeConfig,
        config: RenderConfig = RenderConfig(),
        look: ImageConditions | None = None,
    ) -> None:
        self.anatomy, self.scope, self.config = anatomy, scope, config
        self.look = look = look or ImageConditions()
        w, h = config.width, config.height
        focal = scope.focal_px * w / 640.0
        xs, ys = np.meshgrid(np.arange(w) + 0.5 - w / 2.0, np.arange(h) + 0.5 - h / 2.0)
        radius = np.hypot(xs, ys)
        # Equidistant fisheye (image radius = f × field angle), distorted by k: angle = r/f (1 + k (r/f)²).
        angle = radius / focal * (1.0 + look.lens_distortion * (radius / focal) ** 2)
        scale = np.sin(angle) / radius
        self._rays = np.stack([xs * scale, ys * scale, np.cos(angle)]).reshape(3, -1).astype(F32)
        # Field angle → image radius (render pixels), for projecting points (bubbles, culling).
        radii = np.linspace(0.0, float(radius.max()) * 1.05, 512)
        self._angle_table = radii / focal * (1.0 + look.lens_distortion * (radii / focal) ** 2)
        self._radius_table = radii
        self._px_per_rad = float(np.max(np.diff(radii) / np.maximum(np.diff(self._angle_table), 1e-9)))
        self._max_angle = float(angle.max())
        corner = float(radius.max())
        self._vignette = (1.0 - look.vignetting * (radius.reshape(-1) / corner) ** 2.5).astype(F32)
        self._profile = (np.cos(angle).reshape(-1) ** anatomy.light_falloff * anatomy.light_power).astype(F32)
        self._pixel_mm = F32(1.0 / focal)  # tissue per pixel per mm of distance
        self._texture = _make_texture(np.random.default_rng(anatomy.texture_seed))
        lut = (np.linspace(0.0, 1.0, 4096) ** (1 / 2.2) * 255.0 + 0.5).astype(np.uint8)
        self._lut = lut  # linear [0, 1] in 4096 steps → display uint8 (2.2 gamma)
        self._value_lut = lut.astype(F32) * F32(1.0 / 255.0)  # … → display brightness in [0, 1]
        table = _ALBEDO.copy()
        # Pallor: the papilla's colour drawn toward the mucosa's; bile tints the duct's walls.
        table[Kind.PAPILLA] += anatomy.papilla_pallor * (table[Kind.DUODENUM] - table[Kind.PAPILLA])
        table[Kind.DUCT] *= 1.0 + look.bile_tint * (np.array(_BILE_FILTER, F32) - 1.0)
        albedo = [(table[:, c] * anatomy.colour_jitter[c]).astype(F32) for c in range(3)]
        self._albedo = [_per_kind(column) for column in albedo]
        self._brightest = _per_kind(np.maximum(np.maximum(albedo[0], albedo[1]), albedo[2]))
        self._lit = _per_kind([float(k is not Kind.NOTHING) for k in Kind])
        self._vessels, self._mottle = _per_kind(_VESSELS), _per_kind(_MOTTLE)
        self._bump, self._specular, self._folds = _per_kind(_BUMP), _per_kind(_SPECULAR), _per_kind(_FOLDS)
        # Red-out colour per channel: brown for the stone, red for the rest.
        stony = (Kind.CALCULUS, Kind.DEBRIS)
        self._glow = [_per_kind([_STONE_OUT[c] if k in stony else _RED_OUT[c] for k in Kind]) for c in range(3)]
        # Pink channel lining: the papilla's albedo over the duct's, per channel.
        self._channel_ratio = [float(albedo[c][Kind.PAPILLA] / albedo[c][Kind.DUCT]) for c in range(3)]
        self._caster = RayCaster(anatomy, config.far_mm)
        blotches = cv2.resize(
            np.random.default_rng(anatomy.texture_seed + 1).random((6, 8)).astype(F32),
            (w, h),
            interpolation=cv2.INTER_CUBIC,
        )
        self._blotches = np.clip(0.82 + 0.25 * blotches, 0.0, 1.0)
        self._mucosa = tuple(float(c) for c in _ALBEDO[Kind.DUODENUM] * anatomy.colour_jitter)
        self._bubbles = _place_bubbles(anatomy, look.bubbles, np.random.default_rng(anatomy.texture_seed + 2))

    def render(self, pose: Pose, exposure_gain: float = 1.0, smear_px: tuple[float, float] = (0.0, 0.0)) -> Rendering:
        """The view from ``pose``. ``exposure_gain`` multiplies the auto exposure (its hunting);
        ``smear_px`` is how far the picture moved during the exposure (x, y at the output size):
        motion blur along it. Neither changes the ground-truth fields of the ``Rendering``."""
        cfg = self.config
        shape = (cfg.height, cfg.width)
        region, segment = self.anatomy.locate(pose, self.scope.tip_radius_mm)
        if region is Region.TISSUE:
            return self._pressed_into_tissue(pose)
        world = pose.rotation.astype(F32) @ self._rays
        d = (world[0], world[1], world[2])

        def cull(centre: np.ndarray, bound: float) -> np.ndarray | None:
            return self._rays_near(pose, centre, bound)

        hits = self._caster.cast(pose.position, d, region, segment, cull)
        reference = self._caster.axes[max(segment, 0)] if region is Region.DUCT else self.anatomy.approach
        image, value = self._shade(pose, d, hits, reference, exposure_gain, smear_px)
        return Rendering(
            image,
            hits.kind.reshape(shape),
            hits.t.reshape(shape),
            value.reshape(shape),
            hits.through_orifice.reshape(shape),
            region,
            hits.surface.reshape(shape),
        )

    def project(self, pose: Pose, point: np.ndarray) -> tuple[float, float, float, float] | None:
        """(column, row, distance mm, field angle rad) of a world point in the render image, or None
        when it lies outside the lens' field."""
        c = pose.rotation.T @ (np.asarray(point, dtype=float) - pose.position)
        distance = float(np.linalg.norm(c))
        rho = math.hypot(float(c[0]), float(c[1]))
        angle = math.atan2(rho, float(c[2]))
        if angle > self._max_angle or distance < 1e-6:
            return None
        radius = float(np.interp(angle, self._angle_table, self._radius_table))
        scale = radius / rho if rho > 1e-9 else 0.0
        return (
            self.config.width / 2.0 + float(c[0]) * scale,
            self.config.height / 2.0 + float(c[1]) * scale,
            distance,
            angle,
        )

    def _rays_near(self, pose: Pose, centre: np.ndarray, bound: float) -> np.ndarray | None:
        """Flat indices of the rays that may meet a sphere (``RayCaster``'s cull): a square around
        its projection; None (all rays) when the camera is near or inside it."""
        c = pose.rotation.T @ (centre - pose.position)
        distance = float(np.linalg.norm(c))
        if distance < 1.5 * bound:
            return None
        spread = math.asin(min(bound / distance, 1.0))
        rho = math.hypot(float(c[0]), float(c[1]))
        angle = math.atan2(rho, float(c[2]))
        if angle - spread > self._max_angle:
            return np.zeros(0, np.intp)
        w, h = self.config.width, self.config.height
        radius = float(np.interp(angle, self._angle_table, self._radius_table))
        cx = w / 2.0 + (float(c[0]) / rho * radius if rho > 1e-9 else 0.0)
        cy = h / 2.0 + (float(c[1]) / rho * radius if rho > 1e-9 else 0.0)
        half = self._px_per_rad * spread * 1.2 + 2.0
        x0, x1 = max(0, int(cx - half)), min(w, int(cx + half) + 1)
        y0, y1 = max(0, int(cy - half)), min(h, int(cy + half) + 1)
        if x0 >= x1 or y0 >= y1:
            return np.zeros(0, np.intp)
        if (x1 - x0) * (y1 - y0) > 0.5 * w * h:
            return None
        return (np.arange(y0, y1)[:, None] * w + np.arange(x0, x1)[None, :]).reshape(-1)

    def _shade(
        self,
        pose: Pose,
        d: tuple[np.ndarray, ...],
        hits: Hits,
        duct_axis: np.ndarray,
        exposure_gain: float,
        smear_px: tuple[float, float],
    ) -> tuple[np.ndarray, np.ndarray]:
        origin = pose.position
        cfg, a = self.config, self.anatomy
        kind, t = hits.kind, hits.t
        mottle, vessel, hu, hv = self._sample(hits.u, hits.v)
        # Fine detail fades where a pixel covers more tissue than the detail is wide (no aliasing).
        footprint = t * self._pixel_mm
        detail = _clip01(1.6 - footprint * 5.0)
        dx, dy, dz = d
        nx, ny, nz = hits.nx, hits.ny, hits.nz
        n_dot_v0 = _clip01(-(nx * dx + ny * dy + nz * dz))
        # Bumps fade at grazing angles, where they would only speckle the silhouette.
        bump = cv2.LUT(kind, self._bump) * detail * np.minimum(n_dot_v0 * 4.0, 1.0)
        hu *= bump
        hv *= bump
        occlusion: np.ndarray | float = 1.0
        if np.any(kind == Kind.DUODENUM):  # elsewhere the folds are zero and change nothing
            # Circular folds: a ridge profile along the duodenum's axis, coming and going around it.
            folds = cv2.LUT(kind, self._folds) * _clip01(2.0 - footprint * 3.0)
            folds *= 0.5 + 0.5 * np.sin(hits.v * 0.23 + 1.7 * np.sin(hits.u * 0.09))
            phase = F32(2.0 * np.pi / a.fold_spacing) * hits.u + 0.9 * np.sin(hits.v * 0.11) + 0.5 * mottle
            hu += folds * (0.75 * np.cos(phase))
            occlusion = 1.0 - folds * 0.12 * (1.0 - np.sin(phase))
        # Bump mapping in a tangent frame: tangent = the tube's axis (x for the duodenum and the
        # papilla, the duct's local axis, the stone's first axis) made orthogonal to the normal.
        rx, ry, rz = self._tangent_reference(kind, duct_axis)
        rn = rx * nx + ry * ny + rz * nz
        tx, ty, tz = rx - rn * nx, ry - rn * ny, rz - rn * nz
        bx, by, bz = ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx
        mx, my, mz = nx - hu * tx - hv * bx, ny - hu * ty - hv * by, nz - hu * tz - hv * bz
        n_dot_v = _clip01(-(mx * dx + my * dy + mz * dz) / np.sqrt(mx * mx + my * my + mz * mz + 1e-12))
        irradiance = self._profile / (t * t + 1.0)
        irradiance *= cv2.LUT(kind, self._lit)  # a ray into nothing is unlit
        diffuse = irradiance * n_dot_v
        base = [cv2.LUT(kind, table) for table in self._albedo]
        level = _percentile((diffuse * base[0])[::7], 97.0)
        # Auto exposure, bounded so that a view into nothing stays dark instead of amplifying noise.
        exposure = F32(min(cfg.exposure_target / max(level, 1e-6), 4000.0))
        seen = F32(exposure * exposure_gain)  # the picture's exposure: the nominal one, hunting
        shade = (1.0 - np.exp(-seen * diffuse)) * occlusion
        if self.look.vignetting:
            shade *= self._vignette
        tone0 = 1.0 - np.exp(-exposure * irradiance * n_dot_v0)
        value = self._value_lut.take((cv2.LUT(kind, self._brightest) * tone0 * 4095.0).astype(np.intp))
        texture = (1.0 + cv2.LUT(kind, self._mottle) * mottle) * shade
        vessels = cv2.LUT(kind, self._vessels) * vessel * detail
        albedo = [base[c] * texture * (1.0 - vessels * _VESSEL_TINT[c]) for c in range(3)]
        cap = np.flatnonzero(kind == Kind.PAPILLA)
        if cap.size:
            self._papilla(origin, d, t, cap, albedo, shade[cap])
        # The duct's first millimetres run through the papilla: its pink lines the channel.
        channel = np.flatnonzero((kind == Kind.DUCT) & (hits.u < 6.0))
        if channel.size:
            pink = 1.0 - _smoothstep(2.0, 6.0, hits.u[channel])
            for c in range(3):
                albedo[c][channel] *= 1.0 + pink * (self._channel_ratio[c] - 1.0)
        n2 = n_dot_v * n_dot_v
        n8 = (n2 * n2) * (n2 * n2)
        n32 = (n8 * n8) * (n8 * n8)  # (n·v)^32: Blinn with the light at the eye (half vector = view)
        wet = _clip01(0.35 + 1.4 * mottle)
        strength = 0.9 * a.specular * self.look.specular_scale * seen
        specular = F32(strength) * cv2.LUT(kind, self._specular) * wet * n32 * irradiance
        if self.look.fluid_depth_mm:
            self._submerge(origin, d, t, kind, albedo, specular)
        linear = [albedo[c] + specular for c in range(3)]
        # Near field: tissue on the lens glows red (light through it; brown for the stone).
        near = np.flatnonzero(t < cfg.red_out_far_mm)
        if near.size:
            red = _smoothstep(cfg.red_out_far_mm, cfg.red_out_near_mm, t[near])
            glow = 0.8 + 0.2 * mottle[near]
            kind_near = kind[near]
            for c in range(3):
                lin = linear[c][near]
                linear[c][near] = lin + red * (cv2.LUT(kind_near, self._glow[c]) * glow - lin)
        shape = (cfg.height, cfg.width)
        image = cv2.merge([self._display(linear[c]).reshape(shape) for c in (2, 1, 0)])  # BGR
        if self._bubbles:
            self._draw_bubbles(image, pose, t.reshape(shape), float(seen))
        if float(t.min()) < cfg.focus_near_mm:
            blur = _smoothstep(cfg.focus_near_mm, 1.5, t).reshape(shape)
            image = cv2.blendLinear(cv2.GaussianBlur(image, (0, 0), sigmaX=2.5), image, blur, 1.0 - blur)
        image = _smear(image, smear_px[0] * cfg.width / cfg.out_width, smear_px[1] * cfg.height / cfg.out_height)
        image = cv2.resize(image, (cfg.out_width, cfg.out_height), interpolation=cv2.INTER_LINEAR)
        return image, value

    def _submerge(
        self,
        origin: np.ndarray,
        d: tuple[np.ndarray, ...],
        t: np.ndarray,
        kind: np.ndarray,
        albedo: list[np.ndarray],
        specular: np.ndarray,
    ) -> None:
        """Tissue under the bile pooled at the bottom of the duodenum, seen through it: tinted and
        without highlights of its own (the pool's surface is calm and faces away)."""
        gx, gy, gz = self.look.fluid_down
        ox, oy, oz = (float(v) for v in origin)
        below = (ox * gx + oy * gy + oz * gz) + t * (d[0] * gx + d[1] * gy + d[2] * gz)
        level = self.anatomy.duodenum_radius - self.look.fluid_depth_mm
        wet = np.flatnonzero((below > level) & ((kind == Kind.DUODENUM) | (kind == Kind.PAPILLA)))
        if not wet.size:
            return
        depth = _smoothstep(level, level + 1.5, below[wet])
        for c in range(3):
            albedo[c][wet] *= 1.0 + depth * (_BILE_FILTER[c] - 1.0)
        specular[wet] *= 1.0 - depth

    def _draw_bubbles(self, image: np.ndarray, pose: Pose, depth: np.ndarray, exposure: float) -> None:
        """Glossy rings where bubbles sit on the mucosa and are not hidden behind nearer tissue."""
        h, w = depth.shape
        focal = self.scope.focal_px * w / 640.0
        for centre, radius in self._bubbles:
            seen = self.project(pose, centre)
            if seen is None:
                continue
            col, row, distance, _ = seen
            px = focal * radius / max(distance, 1e-3)
            if px < 0.6 or px > 0.3 * w or not (0 <= col < w and 0 <= row < h):
                continue
            if depth[int(row), int(col)] < distance - radius - 0.5:
                continue  # behind nearer tissue
            lit = 1.0 - math.exp(-exposure * 0.9 / (distance * distance + 1.0))
            grey = int(255 * min(1.0, 0.25 + lit) ** (1 / 2.2))
            centre_px = (round(col * 16), round(row * 16))
            cv2.circle(image, centre_px, max(16, round(px * 16)), (grey, grey, grey), 1, cv2.LINE_AA, 4)
            glint = (round((col - 0.35 * px) * 16), round((row - 0.35 * px) * 16))
            cv2.circle(image, glint, max(8, round(0.3 * px * 16)), (255, 255, 255), -1, cv2.LINE_AA, 4)

    def _tangent_reference(self, kind: np.ndarray, duct_axis: np.ndarray) -> list[np.ndarray]:
        """Per pixel, the direction its tangent frame starts from: x, the duct's axis or the stone's."""
        ref = np.zeros((3, 256), F32)
        ref[0, : len(Kind)] = 1.0
        ref[:, Kind.DUCT] = duct_axis
        ref[:, Kind.CALCULUS] = ref[:, Kind.DEBRIS] = self.anatomy.stones[0].rotation[:, 0]
        return [cv2.LUT(kind, row) for row in ref]

    def _display(self, linear: np.ndarray) -> np.ndarray:
        """Linear colour (one channel) → display uint8: clipped, quantised to 4096 steps, gamma."""
        index = np.clip(linear, 0.0, 1.0)
        index *= 4095.0
        return self._lut.take(index.astype(np.intp))

    def _papilla(
        self,
        origin: np.ndarray,
        d: tuple[np.ndarray, ...],
        t: np.ndarray,
        cap: np.ndarray,
        albedo: list[np.ndarray],
        shade: np.ndarray,
    ) -> None:
        """The papilla's pink fades into the mucosa at its base; the orifice has a redder rim."""
        a = self.anatomy
        tc = t[cap]
        p = [float(origin[i]) + tc * d[i][cap] for i in range(3)]
        rho = np.hypot(p[0] - float(a.papilla_centre[0]), p[1] - float(a.papilla_centre[1]))
        blend = _smoothstep(0.85 * a.papilla_base_radius, a.papilla_base_radius, rho)
        q = [p[i] - float(a.orifice[i]) for i in range(3)]
        along = q[0] * float(a.approach[0]) + q[1] * float(a.approach[1]) + q[2] * float(a.approach[2])
        lateral = np.sqrt(np.maximum(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] - along * along, 0.0))
        rim = _smoothstep(1.8 * a.orifice_radius, a.orifice_radius, lateral)
        for c, darken in enumerate((0.35, 0.6, 0.55)):
            pink = albedo[c][cap]
            albedo[c][cap] = (pink + blend * (self._mucosa[c] * shade - pink)) * (1.0 - rim * darken)

    def _pressed_into_tissue(self, pose: Pose) -> Rendering:
        cfg = self.config
        shape = (cfg.height, cfg.width)
        stone = self.anatomy.stone_clearance(pose.position) < self.scope.tip_radius_mm
        colour = np.array((_STONE_OUT if stone else _RED_OUT)[::-1], F32) ** (1 / 2.2)
        # Light scattered through what is on the lens: a smooth, blotchy glow, brighter in the middle.
        falloff = (0.7 + 0.3 * self._profile / self._profile.max()).reshape(shape) * self._blotches
        small = np.clip(colour * falloff[..., None], 0.0, 1.0)
        image = cv2.resize((small * 255.0 + 0.5).astype(np.uint8), (cfg.out_width, cfg.out_height))
        return Rendering(
            image,
            np.full(shape, Kind.TISSUE, np.uint8),
            np.zeros(shape, F32),
            np.zeros(shape, F32),
            np.zeros(shape, bool),
            Region.TISSUE,
            np.full(shape, 255, np.uint8),
        )

    def _sample(self, u: np.ndarray, v: np.ndarray) -> list[np.ndarray]:
        """Bilinear lookup of the 4-channel texture at surface coordinates (mm): 4 arrays."""
        cfg = self.config
        mx = _wrap(u * F32(_TEXELS_PER_MM), _TEXTURE).reshape(cfg.height, cfg.width)
        my = _wrap(v * F32(_TEXELS_PER_MM), _TEXTURE).reshape(cfg.height, cfg.width)
        out = cv2.remap(self._texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # Channel copies: contiguous rows for what follows (faster than cv2.split here).
        return [out[..., c].reshape(-1).copy() for c in range(4)]


def _smear(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Motion blur: ``image`` averaged along the segment (dx, dy) pixels it moved during the exposure."""
    length = math.hypot(dx, dy)
    if length < 1.0:
        return image
    size = math.ceil(length) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    cv2.line(kernel, (round(c - dx / 2), round(c - dy / 2)), (round(c + dx / 2), round(c + dy / 2)), 1.0, 1)
    return cv2.filter2D(image, -1, kernel / kernel.sum())


def _place_bubbles(anatomy: Anatomy, count: int, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
    """``count`` bubbles (centre, radius mm) on the papilla and the mucosa around it, and on the duct's
    walls: two in three near the papilla, where the scope's view dwells longest."""
    a = anatomy
    out: list[tuple[np.ndarray, float]] = []
    for _ in range(count):
        radius = float(rng.uniform(0.25, 0.9))
        if rng.random() < 0.65:  # on the papilla's cap or the wall around it
            spread = rng.uniform(0.0, 1.6 * a.papilla_base_radius)
            angle = rng.uniform(0.0, 2.0 * math.pi)
            point = a.orifice + np.array([spread * math.cos(angle), spread * math.sin(angle), 0.0])
            inside = float(np.linalg.norm(point[:2] - a.papilla_centre[:2])) < a.papilla_base_radius
            if inside:  # on the sphere of the cap
                offset = point - a.papilla_centre
                offset[2] = -math.sqrt(max(a.papilla_radius**2 - offset[0] ** 2 - offset[1] ** 2, 0.0))
                point = a.papilla_centre + offset * (1.0 + radius / a.papilla_radius)
            else:  # on the duodenal wall
                yz = np.array([point[1], a.duodenum_radius])
                yz *= (a.duodenum_radius - radius) / float(np.linalg.norm(yz))
                point = np.array([point[0], yz[0], yz[1]])
            out.append((point, radius))
        else:  # on a duct wall along the stone path
            branch = a.stone_branch or a.trunk
            sigma = float(rng.uniform(4.0, min(float(branch.sigmas[-1]) - 4.0, a.calculus_sigma)))
            holder = branch if sigma > float(a.trunk.sigmas[-1]) else a.trunk
            point, _, right, down = holder.centreline.frame(sigma)
            angle = rng.uniform(0.0, 2.0 * math.pi)
            side = math.cos(angle) * right + math.sin(angle) * down
            out.append((point + side * (holder.radius_at(sigma) - radius), radius))
    return out


def _per_kind(values: np.ndarray | list[float]) -> np.ndarray:
    """A 256-entry float32 table indexed by ``Kind``, for ``cv2.LUT(kind, table)``."""
    table = np.zeros(256, F32)
    table[: len(values)] = values
    return table


def _clip01(x: np.ndarray) -> np.ndarray:
    """``np.clip(x, 0, 1)`` in place, for a temporary ``x``."""
    return np.clip(x, 0.0, 1.0, out=x)


def _wrap(x: np.ndarray, period: int) -> np.ndarray:
    """``np.mod(x, period)`` for float32 ``x``, bit-identical (each step is exact) and many times faster."""
    return x - np.floor(x * F32(1.0 / period)) * F32(period)


def _percentile(x: np.ndarray, q: float) -> float:
    """``float(np.percentile(x, q))`` (linear method) for a 1-D float32 ``x`` without NaN, by partial
    sort of just the two neighbours: bit-identical (NumPy's own interpolation), several times faster."""
    fraction, alpha, beta = q / 100, 1.0, 1.0  # NumPy's virtual index for its linear method
    position = x.size * fraction + (alpha + fraction * (1 - alpha - beta)) - 1
    below = math.floor(position)
    if below >= x.size - 1:
        return float(x.max())
    low, high = np.partition(x, (below, below + 1))[below : below + 2]
    gamma = position - below
    step = high - low
    return float(high - step * (1 - gamma) if gamma >= 0.5 else low + step * gamma)


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    s = np.clip((x - F32(edge0)) * F32(1.0 / (edge1 - edge0)), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _band_noise(rng: np.random.Generator, size: int, low_mm: float, high_mm: float, slope: float) -> np.ndarray:
    """Tileable noise with wavelengths between ``high_mm`` and ``low_mm``, unit variance."""
    f = np.fft.fftfreq(size) * _TEXELS_PER_MM  # cycles per mm
    fr = np.hypot(*np.meshgrid(f, f))
    band = (fr >= 1.0 / low_mm) & (fr <= 1.0 / high_mm)
    spectrum = np.where(band, 1.0 / np.maximum(fr, 1e-6) ** slope, 0.0)
    noise = np.fft.ifft2(np.fft.fft2(rng.normal(size=(size, size))) * spectrum).real
    return (noise - noise.mean()) / (noise.std() + 1e-9)


def _make_texture(rng: np.random.Generator) -> np.ndarray:
    """Tileable channels: mottling, vessels, height gradient (d/du, d/dv); padded by one texel."""
    size = _TEXTURE
    # Broad bands on purpose: narrow-band noise looks like a labyrinth of stripes.
    mottle = 0.7 * _band_noise(rng, size, 12.0, 0.8, 1.2) + 0.3 * _band_noise(rng, size, 3.0, 0.2, 0.8)
    # Vessels: thin lines along the zero crossings of smooth noise, patchy, two calibres.
    big = np.exp(-((_band_noise(rng, size, 10.0, 2.5, 1.0) / 0.09) ** 2))
    small = np.exp(-((_band_noise(rng, size, 3.0, 0.8, 1.0) / 0.12) ** 2))
    patch = np.clip(_band_noise(rng, size, 16.0, 4.0, 1.0) * 0.6 + 0.4, 0.0, 1.0)
    vessels = np.clip(big * 0.9 + small * 0.5 * patch, 0.0, 1.0)
    height = 0.05 * (0.6 * _band_noise(rng, size, 2.0, 0.25, 1.2) + 0.4 * _band_noise(rng, size, 8.0, 1.0, 1.2))
    du = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) * (_TEXELS_PER_MM / 2.0)
    dv = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) * (_TEXELS_PER_MM / 2.0)
    tex = np.stack([np.clip(mottle / 2.5, -1.0, 1.0), vessels, du, dv], axis=-1).astype(F32)
    return np.pad(tex, ((0, 1), (0, 1), (0, 0)), mode="wrap")
