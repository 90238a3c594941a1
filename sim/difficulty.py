"""How hard the phantom is: what makes ERCP hard, each a seeded, documented parameter, and presets.

A ``Difficulty`` holds *ranges*; a phantom draws its own values from them (``Conditions.draw``) with
a generator seeded by the phantom's seed, so ``Phantom(seed, difficulty)`` is a pure function of the
two. A range ``(low, high)`` is drawn uniformly; ``(x, x)`` fixes the value; a probability is drawn
once per phantom. Each group has its own random stream (``[seed, 0xD1FF, group]``), so widening one
range never changes what another group draws, and the base anatomy (sim.anatomy, stream
``[seed, 0x5EED]``) is the same at every difficulty: a seed is the same patient, harder or easier.

The groups, and where each acts:

* ``TipDifficulty`` (sim.tip): the tendon-driven bending section and the insertion rollers remember
  their history. Backlash is play in each knob's tendon (a dead band the knob must cross after a
  reversal before the tip moves: hysteresis); a dead zone is slack around the straight tip; bend
  efficiency is the share of the nominal bend the tendon delivers; roller slip loses a share of the
  rollers' travel (more when withdrawing, varying along the shaft), and the rollers slip entirely
  while the tip is blocked. The edge commands the same joints as ever: only the tip's true pose,
  which the phantom renders, differs from what the drives report. The free length is how much of the
  scope's end the duct does not hold on its axis: an unbent tip then runs straight on out of a
  curve, into the wall, unless it is bent into the curve.
* ``MotionDifficulty`` (sim.phantom): the duodenum moves under the scope: breathing (a slow
  sinusoid, mostly along the approach) and peristalsis (brief contractions every several seconds,
  mostly across it) move the papilla relative to the tip while the tip is in the duodenum.
* ``PapillaDifficulty`` (sim.anatomy, sim.render): size and shape variants, and pallor (how close
  its colour comes to the surrounding mucosa).
* ``DuctDifficulty`` (sim.anatomy): a sharper bend of the duct, a stricture (a narrowing), and a
  bifurcation where only one branch leads to the stones; the other ends in nothing to find.
* ``StoneDifficulty`` (sim.anatomy): several calculi, bile-stained debris (sludge) around them, and
  debris in front of the first stone, which it then partly hides.
* ``ImageDifficulty`` (sim.render, sim.camera): bile pooled in the duodenum and tinting the duct,
  bubbles, stronger specular highlights, exposure hunting, lens distortion, vignetting, motion blur,
  sensor noise.

``start_constant_action_fails``: start poses are drawn again until driving forward alone from them
fails the task (sim.phantom.Phantom.start_joints). ``start_retreat_clear_steps``: and (entry and lumen) until
that many backward steps from them stay clear of wall contact, so that the supervisor's fallback (a retreat on
a failed or late decision) cannot push a bent tip into the wall it then cannot retreat from (measured
on seed 1707: 2 of 6 entry starts turned into a wall contact that backward kept, and an oracle trial
latched its fault after 4 retreats).

Presets (``PRESETS``): ``easy`` is the phantom as it was before these parameters existed (every
effect off; the demo's default), ``default`` the evaluation's, ``hard`` stronger still. ``preset``
resolves a name, suggesting the nearest for a typo.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, fields

import numpy as np

Range = tuple[float, float]
Vec = np.ndarray


@dataclass(frozen=True, slots=True)
class TipDifficulty:
    # Play of each bending knob's tendon: after a reversal the knob turns this far before the tip
    # follows (the width of the dead band), knob rad. A bend step is 0.06 knob rad.
    backlash_rad: Range = (0.0, 0.0)
    # Slack around the straight tip: knob travel on each side of zero that bends nothing, knob rad.
    dead_zone_rad: Range = (0.0, 0.0)
    # Share of the nominal bend (ScopeConfig.bend_gain) the tendons deliver beyond the dead zone.
    bend_efficiency: Range = (1.0, 1.0)
    # Share of the rollers' travel lost to slip when inserting, and when withdrawing.
    insertion_slip: Range = (0.0, 0.0)
    withdrawal_slip: Range = (0.0, 0.0)
    # The slip varies along the shaft (wet and dry stretches) by ± this share, over this period, mm.
    slip_variation: float = 0.0
    slip_period_mm: Range = (10.0, 20.0)
    # The scope's last millimetres the duct does not hold on its axis: they run straight on from where
    # they leave it and end in the bending section. 0 keeps an unbent tip on the centreline (the
    # phantom before these parameters); longer, a curve must be steered through or the tip hits its wall.
    free_length_mm: float = 0.0


@dataclass(frozen=True, slots=True)
class MotionDifficulty:
    # Breathing: peak displacement of the papilla relative to the tip, mm, and the period, s.
    breathing_mm: Range = (0.0, 0.0)
    breathing_period_s: Range = (3.5, 5.0)
    # Peristalsis: peak displacement of a contraction, mm; time between contractions, s; and the
    # share of that time a contraction lasts.
    peristalsis_mm: Range = (0.0, 0.0)
    peristalsis_period_s: Range = (8.0, 14.0)
    peristalsis_duty: float = 0.2


@dataclass(frozen=True, slots=True)
class PapillaDifficulty:
    # How close the papilla's colour comes to the surrounding mucosa: 0 pink, 1 the same colour.
    pallor: Range = (0.0, 0.0)
    # Scale of the papilla's base radius and of its height (flat to protruding variants).
    base_scale: Range = (1.0, 1.0)
    height_scale: Range = (1.0, 1.0)


@dataclass(frozen=True, slots=True)
class DuctDifficulty:
    # A sharper bend of the duct: its curvature, 1/mm, length, mm, and where it starts past the
    # orifice, mm (its direction is drawn around the duct's axis).
    bend_probability: float = 0.0
    bend_curvature: Range = (0.0, 0.0)
    bend_length_mm: Range = (12.0, 20.0)
    bend_start_mm: Range = (10.0, 18.0)
    # A stricture: the share of the radius lost at its waist, its length, mm, and where it is, mm.
    stricture_probability: float = 0.0
    stricture_narrowing: Range = (0.0, 0.0)
    stricture_length_mm: Range = (6.0, 10.0)
    stricture_at_mm: Range = (12.0, 26.0)
    # A bifurcation: where, mm past the orifice; the angle of the stone branch (which carries on)
    # and of the side branch from the duct's axis, degrees; and the side branch's radius as a share
    # of the duct's (it narrows to less than half of that).
    bifurcation_probability: float = 0.0
    bifurcation_at_mm: Range = (16.0, 24.0)
    stone_branch_angle_deg: Range = (6.0, 16.0)
    side_branch_angle_deg: Range = (24.0, 38.0)
    side_branch_radius: Range = (0.8, 1.0)


@dataclass(frozen=True, slots=True)
class StoneDifficulty:
    # Number of calculi (inclusive), the first where the base anatomy puts it, the others beyond.
    stones: tuple[int, int] = (1, 1)
    # How much deeper than the base anatomy's the first calculus lies, mm (farther to traverse).
    deeper_mm: Range = (0.0, 0.0)
    # Bile-stained debris particles (sludge) in the duct around the stones (inclusive).
    debris: tuple[int, int] = (0, 0)
    # Chance that a cluster of debris floats in front of the first stone, partly hiding it.
    occlusion_probability: float = 0.0


@dataclass(frozen=True, slots=True)
class ImageDifficulty:
    # Chance of bile pooled in the duodenum, and the pool's depth, mm.
    fluid_probability: float = 0.0
    fluid_depth_mm: Range = (2.0, 5.0)
    # Yellow tint of the duct's walls seen through bile: 0 none, 1 fully bile-coloured.
    bile_tint: Range = (0.0, 0.0)
    # Bubbles on the mucosa near the papilla and in the duct (inclusive).
    bubbles: tuple[int, int] = (0, 0)
    # Scale of the wet specular highlights.
    specular_scale: Range = (1.0, 1.0)
    # Exposure hunting: peak change of the exposure, in stops (log2), over periods of a few seconds.
    exposure_flicker_stops: Range = (0.0, 0.0)
    # Lens distortion beyond the equidistant fisheye: k in angle = r/f · (1 + k (r/f)²); < 0 barrel.
    lens_distortion: Range = (0.0, 0.0)
    # Vignetting: darkening at the image corners, share of the brightness.
    vignetting: Range = (0.0, 0.0)
    # Motion blur: the exposure time over which a moving view smears, s (0: none).
    motion_blur_s: float = 0.0
    # Gaussian sensor noise the camera adds to every frame, grey levels.
    noise_sigma: Range = (2.0, 2.0)


@dataclass(frozen=True, slots=True)
class Difficulty:
    name: str
    tip: TipDifficulty = field(default_factory=TipDifficulty)
    motion: MotionDifficulty = field(default_factory=MotionDifficulty)
    papilla: PapillaDifficulty = field(default_factory=PapillaDifficulty)
    duct: DuctDifficulty = field(default_factory=DuctDifficulty)
    stones: StoneDifficulty = field(default_factory=StoneDifficulty)
    image: ImageDifficulty = field(default_factory=ImageDifficulty)
    # Redraw a start pose while driving forward alone from it would succeed (entry and lumen).
    start_constant_action_fails: bool = False
    # Redraw a start pose while this many backward steps from it meet wall contact (0: not checked).
    start_retreat_clear_steps: int = 0


EASY = Difficulty("easy")

DEFAULT = Difficulty(
    "default",
    tip=TipDifficulty(
        backlash_rad=(0.02, 0.06),
        dead_zone_rad=(0.0, 0.03),
        bend_efficiency=(0.8, 1.0),
        insertion_slip=(0.05, 0.25),
        withdrawal_slip=(0.1, 0.3),
        slip_variation=0.1,
        free_length_mm=14.0,
    ),
    motion=MotionDifficulty(breathing_mm=(0.4, 1.0), peristalsis_mm=(0.5, 1.5)),
    papilla=PapillaDifficulty(pallor=(0.0, 0.75), base_scale=(0.75, 1.15), height_scale=(0.6, 1.3)),
    duct=DuctDifficulty(
        bend_probability=0.95,
        bend_curvature=(0.035, 0.06),
        bend_start_mm=(6.0, 14.0),
        stricture_probability=0.5,
        stricture_narrowing=(0.3, 0.45),
        stricture_at_mm=(8.0, 20.0),
        bifurcation_probability=0.5,
    ),
    stones=StoneDifficulty(stones=(1, 3), deeper_mm=(6.0, 16.0), debris=(2, 10), occlusion_probability=0.4),
    image=ImageDifficulty(
        fluid_probability=0.4,
        bile_tint=(0.0, 0.5),
        bubbles=(0, 10),
        specular_scale=(1.0, 1.8),
        exposure_flicker_stops=(0.0, 0.6),
        lens_distortion=(-0.08, 0.04),
        vignetting=(0.1, 0.4),
        motion_blur_s=1 / 60,
        noise_sigma=(2.0, 5.0),
    ),
    start_constant_action_fails=True,
    start_retreat_clear_steps=4,
)

HARD = Difficulty(
    "hard",
    tip=TipDifficulty(
        backlash_rad=(0.05, 0.1),
        dead_zone_rad=(0.02, 0.05),
        bend_efficiency=(0.65, 0.9),
        insertion_slip=(0.15, 0.4),
        withdrawal_slip=(0.2, 0.45),
        slip_variation=0.15,
        free_length_mm=20.0,
    ),
    motion=MotionDifficulty(breathing_mm=(0.8, 1.8), peristalsis_mm=(1.0, 2.5)),
    papilla=PapillaDifficulty(pallor=(0.3, 1.0), base_scale=(0.65, 1.2), height_scale=(0.5, 1.4)),
    duct=DuctDifficulty(
        bend_probability=1.0,
        bend_curvature=(0.04, 0.07),
        stricture_probability=0.7,
        stricture_narrowing=(0.35, 0.5),
        bifurcation_probability=0.8,
    ),
    stones=StoneDifficulty(stones=(1, 3), deeper_mm=(10.0, 20.0), debris=(6, 16), occlusion_probability=0.7),
    image=ImageDifficulty(
        fluid_probability=0.7,
        bile_tint=(0.3, 0.8),
        bubbles=(4, 16),
        specular_scale=(1.4, 2.4),
        exposure_flicker_stops=(0.3, 1.0),
        lens_distortion=(-0.12, 0.06),
        vignetting=(0.3, 0.55),
        motion_blur_s=1 / 30,
        noise_sigma=(4.0, 8.0),
    ),
    start_constant_action_fails=True,
    start_retreat_clear_steps=4,
)

PRESETS: dict[str, Difficulty] = {d.name: d for d in (EASY, DEFAULT, HARD)}


def preset(name: str | Difficulty) -> Difficulty:
    """The preset called ``name`` (a ``Difficulty`` passes through). Raises ``ValueError`` with a hint."""
    if isinstance(name, Difficulty):
        return name
    found = PRESETS.get(name.strip().lower())
    if found is None:
        close = difflib.get_close_matches(name.strip().lower(), list(PRESETS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown phantom difficulty {name!r} (presets: {', '.join(PRESETS)}).{hint}")
    return found


# ---------------------------------------------------------------------------------- drawn values


@dataclass(frozen=True, slots=True)
class TipConditions:
    """One phantom's scope mechanics (sim.tip), drawn from ``TipDifficulty``."""

    backlash_rad: float = 0.0
    dead_zone_rad: float = 0.0
    bend_efficiency: float = 1.0
    insertion_slip: float = 0.0
    withdrawal_slip: float = 0.0
    slip_variation: float = 0.0
    slip_period_mm: float = 15.0
    slip_phase: float = 0.0
    free_length_mm: float = 0.0

    @property
    def ideal(self) -> bool:
        """No history: the tip is where the drives say (every effect off)."""
        return (
            self.backlash_rad == 0.0
            and self.dead_zone_rad == 0.0
            and self.bend_efficiency == 1.0
            and self.insertion_slip == 0.0
            and self.withdrawal_slip == 0.0
            and self.slip_variation == 0.0
        )

    def slip(self, depth_mm: float, inserting: bool) -> float:
        """Share of roller travel lost at ``depth_mm`` (clipped to [0, 0.9])."""
        base = self.insertion_slip if inserting else self.withdrawal_slip
        wave = self.slip_variation * math.sin(2.0 * math.pi * depth_mm / self.slip_period_mm + self.slip_phase)
        return min(max(base + wave, 0.0), 0.9) if base or self.slip_variation else 0.0


@dataclass(frozen=True, slots=True)
class MotionConditions:
    """One phantom's duodenal motion, drawn from ``MotionDifficulty``."""

    breathing_mm: float = 0.0
    breathing_period_s: float = 4.0
    breathing_phase: float = 0.0
    breathing_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)  # unit, world
    peristalsis_mm: float = 0.0
    peristalsis_period_s: float = 10.0
    peristalsis_phase: float = 0.0
    peristalsis_duty: float = 0.2
    peristalsis_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)

    @property
    def still(self) -> bool:
        return self.breathing_mm == 0.0 and self.peristalsis_mm == 0.0

    def offset(self, t_s: float) -> Vec:
        """Displacement of the duodenum (papilla included) relative to the scope at time ``t_s``, mm."""
        if self.still:
            return np.zeros(3)
        breath = self.breathing_mm * math.sin(2.0 * math.pi * t_s / self.breathing_period_s + self.breathing_phase)
        # A contraction: a raised-cosine pulse lasting ``duty`` of each period.
        phase = (t_s / self.peristalsis_period_s + self.peristalsis_phase) % 1.0
        pulse = 0.0
        if phase < self.peristalsis_duty:
            pulse = 0.5 - 0.5 * math.cos(2.0 * math.pi * phase / self.peristalsis_duty)
        return breath * np.array(self.breathing_axis) + self.peristalsis_mm * pulse * np.array(self.peristalsis_axis)

    def speed(self, t_s: float, dt_s: float = 0.01) -> float:
        """How fast the duodenum moves at ``t_s``, mm/s (for motion blur)."""
        return float(np.linalg.norm(self.offset(t_s + dt_s) - self.offset(t_s))) / dt_s


@dataclass(frozen=True, slots=True)
class ImageConditions:
    """One phantom's image degradations, drawn from ``ImageDifficulty``."""

    fluid_depth_mm: float = 0.0  # 0: no pool
    fluid_down: tuple[float, float, float] = (0.0, 0.0, -1.0)  # gravity, unit, ⊥ the duodenum's axis
    bile_tint: float = 0.0
    bubbles: int = 0
    specular_scale: float = 1.0
    exposure_flicker_stops: float = 0.0
    exposure_periods_s: tuple[float, float] = (3.0, 7.0)
    exposure_phases: tuple[float, float] = (0.0, 0.0)
    lens_distortion: float = 0.0
    vignetting: float = 0.0
    motion_blur_s: float = 0.0
    noise_sigma: float = 2.0

    @property
    def steady(self) -> bool:
        """The exposure does not change with time."""
        return self.exposure_flicker_stops == 0.0

    def exposure_gain(self, t_s: float) -> float:
        """Multiplier of the auto exposure at ``t_s`` (1: nominal)."""
        if self.exposure_flicker_stops == 0.0:
            return 1.0
        (p1, p2), (f1, f2) = self.exposure_periods_s, self.exposure_phases
        wave = 0.6 * math.sin(2.0 * math.pi * t_s / p1 + f1) + 0.4 * math.sin(2.0 * math.pi * t_s / p2 + f2)
        return float(2.0 ** (self.exposure_flicker_stops * wave))


@dataclass(frozen=True, slots=True)
class Conditions:
    """What one phantom drew from a ``Difficulty`` besides its geometry (which sim.anatomy draws)."""

    difficulty: Difficulty
    tip: TipConditions
    motion: MotionConditions
    image: ImageConditions

    @classmethod
    def draw(cls, seed: int, difficulty: Difficulty) -> Conditions:
        return cls(
            difficulty=difficulty,
            tip=_draw_tip(difficulty.tip, group_rng(seed, 0)),
            motion=_draw_motion(difficulty.motion, group_rng(seed, 1)),
            image=_draw_image(difficulty.image, group_rng(seed, 5)),
        )

    @property
    def time_varying(self) -> bool:
        """The view changes with time at a still pose (motion or exposure hunting)."""
        return not self.motion.still or not self.image.steady


def group_rng(seed: int, group: int) -> np.random.Generator:
    """The random stream of one parameter group of phantom ``seed`` (module docstring).

    Groups: 0 tip, 1 motion, 2 papilla, 3 duct, 4 stones, 5 image."""
    return np.random.default_rng([seed, 0xD1FF, group])


def uniform(rng: np.random.Generator, bounds: Range) -> float:
    """A value of ``bounds`` (``(x, x)`` is ``x`` and still consumes one draw, so streams stay aligned)."""
    low, high = bounds
    return float(rng.uniform(low, high)) if high > low else float(low) + 0.0 * float(rng.random())


def integer(rng: np.random.Generator, bounds: tuple[int, int]) -> int:
    low, high = bounds
    return int(rng.integers(low, high + 1))


def chance(rng: np.random.Generator, probability: float) -> bool:
    return bool(rng.random() < probability)


def _draw_tip(d: TipDifficulty, rng: np.random.Generator) -> TipConditions:
    return TipConditions(
        backlash_rad=uniform(rng, d.backlash_rad),
        dead_zone_rad=uniform(rng, d.dead_zone_rad),
        bend_efficiency=uniform(rng, d.bend_efficiency),
        insertion_slip=uniform(rng, d.insertion_slip),
        withdrawal_slip=uniform(rng, d.withdrawal_slip),
        slip_variation=d.slip_variation,
        slip_period_mm=uniform(rng, d.slip_period_mm),
        slip_phase=float(rng.uniform(0.0, 2.0 * math.pi)),
        free_length_mm=d.free_length_mm,
    )


def _draw_motion(d: MotionDifficulty, rng: np.random.Generator) -> MotionConditions:
    # Breathing moves the papilla mostly along the approach (the world z toward the far wall) and the
    # duodenum's axis (x); a contraction mostly across the view (x, y).
    breathing_axis = _unit(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 1.0]))
    angle = rng.uniform(0.0, 2.0 * math.pi)
    peristalsis_axis = _unit(np.array([math.cos(angle), math.sin(angle), rng.uniform(-0.4, 0.4)]))
    return MotionConditions(
        breathing_mm=uniform(rng, d.breathing_mm),
        breathing_period_s=uniform(rng, d.breathing_period_s),
        breathing_phase=float(rng.uniform(0.0, 2.0 * math.pi)),
        breathing_axis=_triple(breathing_axis),
        peristalsis_mm=uniform(rng, d.peristalsis_mm),
        peristalsis_period_s=uniform(rng, d.peristalsis_period_s),
        peristalsis_phase=float(rng.random()),
        peristalsis_duty=d.peristalsis_duty,
        peristalsis_axis=_triple(peristalsis_axis),
    )


def _draw_image(d: ImageDifficulty, rng: np.random.Generator) -> ImageConditions:
    pooled = chance(rng, d.fluid_probability)
    depth = uniform(rng, d.fluid_depth_mm)
    down_angle = rng.uniform(0.6 * math.pi, 1.4 * math.pi)  # below the scope, away from the papilla (+z)
    return ImageConditions(
        fluid_depth_mm=depth if pooled else 0.0,
        fluid_down=(0.0, math.sin(down_angle), math.cos(down_angle)),
        bile_tint=uniform(rng, d.bile_tint),
        bubbles=integer(rng, d.bubbles),
        specular_scale=uniform(rng, d.specular_scale),
        exposure_flicker_stops=uniform(rng, d.exposure_flicker_stops),
        exposure_periods_s=(float(rng.uniform(2.5, 4.5)), float(rng.uniform(5.0, 9.0))),
        exposure_phases=(float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(0, 2 * math.pi))),
        lens_distortion=uniform(rng, d.lens_distortion),
        vignetting=uniform(rng, d.vignetting),
        motion_blur_s=d.motion_blur_s,
        noise_sigma=uniform(rng, d.noise_sigma),
    )


def _unit(v: Vec) -> Vec:
    return v / float(np.linalg.norm(v))


def _triple(v: Vec) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def describe(difficulty: Difficulty) -> dict[str, dict[str, object]]:
    """The preset's parameters by group, for reports and docs."""
    out: dict[str, dict[str, object]] = {}
    for group in fields(difficulty):
        value = getattr(difficulty, group.name)
        if hasattr(value, "__dataclass_fields__"):
            out[group.name] = {f.name: getattr(value, f.name) for f in fields(value)}
    out["start"] = {
        "constant_action_fails": difficulty.start_constant_action_fails,
        "retreat_clear_steps": difficulty.start_retreat_clear_steps,
    }
    return out
