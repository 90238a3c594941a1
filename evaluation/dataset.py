"""BiliVLA-Motion on the simulated phantom: labelled trajectories, split by episode, as JSON lines.

``generate(out, size, seed, workers)`` writes, for the paper's three tasks in its proportions
(Sec. III-B: 3.0k entry, 2.6k lumen, 4.4k calculus frames, × ``size``)::

    out/README.md                         dataset card (YAML ``configs:`` front matter + counts)
    out/{train,validation,test}.jsonl     one record per frame
    out/images/<split>/<episode>/<step>.jpg

Each episode starts from the phantom's random start pose for its task (``Phantom.start_joints``) and
is driven by the expert labeller's action (``evaluation.labeller``) with exploration noise: with
probability ``burst_probability`` per step a burst of 1…``burst_max_steps`` repeats of one random
non-stop action replaces the expert, so the data holds off-centre views, lost targets and wall
contact with their recovery labels, as teleoperated data does. An episode ends at the task's
success (``GroundTruth.success``: for calculus localisation, the ``stop`` view), when the target has
been out of view for ``lost_frames`` frames in a row, or after ``max_steps`` frames. Every frame is
labelled by the rule whatever action was executed.

Splits are by episode, and by phantom too: ``phantoms`` anatomies (seeds ≥ ``phantom_seed_base``,
clear of the small seeds closed-loop runs use) are divided 80/10/10 between the splits, so a test
frame shows an anatomy no training frame shows. Each split gets its share of each task's frames
exactly; its last episode is cut to fit (a prefix of a trajectory is still one).

The phantom is ``Phantom(seed, difficulty)`` (``difficulty`` a preset of sim.difficulty, default
``"default"``, the evaluation's); its scope's mechanics (``TipMechanics``: backlash, slip, the branch
taken) follow each episode's commanded joints, and its clock runs at the paper's 2 Hz from a random
phase per episode (its motion, its exposure hunting). Frames carry the sensor noise its simulated
camera adds (``sensor_noise_sigma`` None: the phantom's own), JPEG-compressed as the edge sends them.

A record (JSON object, keys in this order): ``image`` (path relative to ``out``), ``stage``
(``entry`` / ``lumen`` / ``calculus``), ``instruction`` (``Stage.instruction``), ``target``,
``bbox`` [x, y, w, h] normalised, ``action`` (the paper's spelling), ``episode``, ``step``,
``seed`` (the phantom's), ``joints`` [θx, θy, θz] rad (commanded, one action from the frame
before), ``wall_contact``, ``target_visible``, ``difficulty``, and where the tip really was:
``tip`` [θx, θy, θz] (effective), ``branch`` and ``time_s``:
``Phantom(seed, difficulty).observe(TipPlacement(Joints(*tip), Branch[branch.upper()]), time_s)``
re-renders the frame (on ``easy``, ``tip`` equals ``joints`` and time does not matter).

Generation is deterministic: the same ``seed``, ``size`` and config give the same bytes, whatever
``workers``. ``datasets.load_dataset(str(out))`` opens it (the card's ``configs``), as does
``load_dataset("json", data_files={"test": str(out / "test.jsonl")})``.

Errors: ``FileExistsError`` when ``out`` holds files and ``overwrite`` is false; ``ValueError`` for a
bad size or config; ``FileNotFoundError`` from the readers for a missing split or image.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TypedDict

import cv2
import numpy as np

from edge_agent.config import KinematicsConfig
from edge_agent.kinematics import clamp, delta
from evaluation.labeller import label
from services.codec import encode_jpeg
from services.domain import Action, Stage
from sim.difficulty import preset
from sim.phantom import Phantom

SPLITS: tuple[str, ...] = ("train", "validation", "test")
# BiliVLA-Motion's frames per task (paper Sec. III-B), at size 1.
PAPER_FRAMES: dict[Stage, int] = {
    Stage.ENTRY_NAVIGATION: 3000,
    Stage.LUMEN_TRAVERSAL: 2600,
    Stage.CALCULUS_LOCALISATION: 4400,
}
_EXPLORATION_ACTIONS: tuple[Action, ...] = tuple(a for a in Action if a is not Action.STOP)


class FrameRecord(TypedDict):
    image: str
    stage: str
    instruction: str
    target: str
    bbox: list[float]
    action: str
    episode: str
    step: int
    seed: int
    joints: list[float]
    wall_contact: bool
    target_visible: bool
    difficulty: str
    tip: list[float]
    branch: str
    time_s: float


# The paper's closed-loop rate: the phantom's clock advances this much per dataset step.
STEP_S = 0.5


@dataclass(frozen=True, slots=True)
class DatasetConfig:
    # Fractions of each task's frames in train, validation and test (the paper's 80/10/10).
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    # Longest episode, frames (the paper's closed-loop horizon is 50 steps).
    max_steps: int = 50
    # Per step, the chance that a burst of one random non-stop action replaces the expert …
    burst_probability: float = 0.12
    # … repeated 1 to this many times.
    burst_max_steps: int = 5
    # An episode ends once its target has been out of view (without wall contact) this many frames.
    lost_frames: int = 3
    # Phantom anatomies in all, divided between the splits like the frames (at least one each).
    phantoms: int = 40
    # Consecutive episodes of a task and split that share one phantom (a phantom is costly to build).
    episodes_per_phantom: int = 5
    # Phantom seeds are drawn from [phantom_seed_base, 2**31): clear of closed-loop seeds 0, 1, 2 …
    phantom_seed_base: int = 10_000
    # JPEG quality of the frames (the edge sends quality 85).
    jpeg_quality: int = 85
    # Gaussian sensor noise added before JPEG, grey levels (0: the noise-free rendering; None: the
    # phantom's own, as its simulated camera adds it).
    sensor_noise_sigma: float | None = None
    # Phantom difficulty preset (sim.difficulty).
    difficulty: str = "default"

    def validate(self) -> None:
        if len(self.split_fractions) != 3 or any(f < 0 for f in self.split_fractions):
            raise ValueError(f"split_fractions must be three non-negative numbers, not {self.split_fractions}")
        if abs(sum(self.split_fractions) - 1.0) > 1e-9:
            raise ValueError(f"split_fractions must sum to 1, not {sum(self.split_fractions)}")
        if self.max_steps < 1 or self.lost_frames < 1 or self.burst_max_steps < 1 or self.episodes_per_phantom < 1:
            raise ValueError("max_steps, lost_frames, burst_max_steps and episodes_per_phantom must be at least 1")
        if not 0.0 <= self.burst_probability <= 1.0:
            raise ValueError(f"burst_probability must be in [0, 1], not {self.burst_probability}")
        if self.phantoms < len(SPLITS):
            raise ValueError(f"phantoms must be at least {len(SPLITS)} (one per split), not {self.phantoms}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, not {self.jpeg_quality}")
        preset(self.difficulty)  # ValueError naming the presets


@dataclass
class DatasetCard:
    """What ``generate`` wrote: its parameters and counts (also rendered as ``out/README.md``)."""

    out: Path
    size: float
    seed: int
    config: DatasetConfig
    phantom_seeds: dict[str, list[int]]
    frames: dict[str, dict[str, int]] = field(default_factory=dict)  # split → stage → frames
    episodes: dict[str, dict[str, int]] = field(default_factory=dict)  # split → stage → episodes
    actions: dict[str, dict[str, int]] = field(default_factory=dict)  # split → action → frames
    task_actions: dict[str, dict[str, int]] = field(default_factory=dict)  # stage → action → frames
    wall_contact: dict[str, int] = field(default_factory=dict)  # stage → frames
    target_not_visible: dict[str, int] = field(default_factory=dict)  # stage → frames (no wall contact)

    @property
    def total_frames(self) -> int:
        return sum(sum(by_stage.values()) for by_stage in self.frames.values())

    def to_markdown(self) -> str:
        return _card_markdown(self)


# --- generation ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Block:
    """Episodes ``first … first + count − 1`` of one task and split, all on one phantom."""

    seed: int
    stage: Stage
    split: str
    phantom_seed: int
    first: int
    count: int
    max_frames: int  # stop once the block holds this many frames (the split's remaining quota)
    config: DatasetConfig


@dataclass(frozen=True, slots=True)
class _Frame:
    record: FrameRecord
    jpeg: bytes


def generate(
    out: Path,
    size: float = 1.0,
    seed: int = 0,
    workers: int = 1,
    *,
    config: DatasetConfig | None = None,
    overwrite: bool = False,
    difficulty: str | None = None,
) -> DatasetCard:
    """Generate the dataset into ``out`` (module docstring) and return its card. ``difficulty``
    overrides the config's. Raises ``ValueError`` for a size outside (0, 1]: it is a fraction of the
    paper's 10k frames, and 300 would start three million."""
    config = config or DatasetConfig()
    if difficulty is not None:
        config = replace(config, difficulty=difficulty)
    config.validate()
    if not (math.isfinite(size) and 0 < size <= 1):
        total = sum(PAPER_FRAMES.values())
        raise ValueError(
            f"size is a fraction of the paper's {total} frames, in (0, 1], not {size}"
            + (f" (that would be {round(size * total)} frames); for a frame count use --frames" if size > 1 else "")
        )
    if workers < 1:
        raise ValueError(f"workers must be at least 1, not {workers}")
    out = Path(out)
    _prepare_out(out, overwrite)
    pools = _phantom_pools(seed, config)
    card = DatasetCard(out=out, size=size, seed=seed, config=config, phantom_seeds=pools)
    records: dict[str, list[FrameRecord]] = {split: [] for split in SPLITS}
    executor: Executor | None = None
    if workers > 1:
        executor = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    try:
        for stage in Stage:
            for split, quota in zip(SPLITS, _quotas(round(PAPER_FRAMES[stage] * size), config), strict=True):
                episodes = 0
                for frames in _episodes(seed, stage, split, quota, pools[split], config, executor, workers):
                    episodes += 1
                    for frame in frames:
                        path = out / frame.record["image"]
                        path.parent.mkdir(parents=True, exist_ok=True)
                        path.write_bytes(frame.jpeg)
                        records[split].append(frame.record)
                card.frames.setdefault(split, {})[stage.value] = quota
                card.episodes.setdefault(split, {})[stage.value] = episodes
    finally:
        if executor is not None:
            executor.shutdown()
    for split in SPLITS:
        with (out / f"{split}.jsonl").open("w", encoding="utf-8") as f:
            for record in records[split]:
                f.write(json.dumps(record, ensure_ascii=False) + "\n")
    _count(card, records)
    (out / "README.md").write_text(card.to_markdown(), encoding="utf-8")
    return card


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} is not empty: choose a new folder, or overwrite to replace a dataset there")
        # Remove only what generate writes, never anything else in the folder.
        shutil.rmtree(out / "images", ignore_errors=True)
        for name in [*(f"{s}.jsonl" for s in SPLITS), "README.md"]:
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def _quotas(frames: int, config: DatasetConfig) -> tuple[int, int, int]:
    train = round(frames * config.split_fractions[0])
    validation = min(frames - train, round(frames * config.split_fractions[1]))
    return train, validation, frames - train - validation


def _phantom_pools(seed: int, config: DatasetConfig) -> dict[str, list[int]]:
    rng = np.random.default_rng([seed, 0xDA7A])
    seeds: list[int] = []
    while len(seeds) < config.phantoms:
        candidate = int(rng.integers(config.phantom_seed_base, 2**31))
        if candidate not in seeds:
            seeds.append(candidate)
    counts = [max(1, round(config.phantoms * f)) for f in config.split_fractions[1:]]
    train = config.phantoms - sum(counts)
    bounds = [0, train, train + counts[0], config.phantoms]
    return {split: seeds[bounds[i] : bounds[i + 1]] for i, split in enumerate(SPLITS)}


def _episodes(
    seed: int,
    stage: Stage,
    split: str,
    quota: int,
    pool: Sequence[int],
    config: DatasetConfig,
    executor: Executor | None,
    workers: int,
) -> Iterator[list[_Frame]]:
    """The split's episodes of ``stage`` in order, the last one cut so that they hold ``quota`` frames.

    Blocks are computed ``workers`` at a time, each told the quota still open before its batch: an
    episode is causal, so one cut early is a prefix of the same episode cut later, and the frames
    taken do not depend on how many workers computed them.
    """
    remaining, block_index = quota, 0
    while remaining > 0:
        blocks = [
            _Block(
                seed=seed,
                stage=stage,
                split=split,
                phantom_seed=pool[(block_index + i) % len(pool)],
                first=(block_index + i) * config.episodes_per_phantom,
                count=config.episodes_per_phantom,
                max_frames=remaining,
                config=config,
            )
            for i in range(workers)
        ]
        block_index += workers
        results = executor.map(_run_block, blocks) if executor is not None else map(_run_block, blocks)
        for episodes in results:
            for episode in episodes:
                if remaining <= 0:
                    return
                taken = episode[:remaining]
                remaining -= len(taken)
                yield taken


@functools.lru_cache(maxsize=2)
def _phantom(seed: int, difficulty: str) -> Phantom:
    return Phantom(seed, difficulty=difficulty)


def _run_block(block: _Block) -> list[list[_Frame]]:
    episodes: list[list[_Frame]] = []
    frames = 0
    for index in range(block.first, block.first + block.count):
        if frames >= block.max_frames:
            break
        episode = _run_episode(block, index, block.max_frames - frames)
        frames += len(episode)
        episodes.append(episode)
    return episodes


def _run_episode(block: _Block, index: int, max_frames: int) -> list[_Frame]:
    """One trajectory: the expert's action, replaced by exploration bursts (module docstring)."""
    config, stage = block.config, block.stage
    stage_index, split_index = list(Stage).index(stage), SPLITS.index(block.split)
    rng = np.random.default_rng([block.seed, stage_index, split_index, index])
    noise_rng = np.random.default_rng([block.seed, stage_index, split_index, index, 1])
    phantom = _phantom(block.phantom_seed, config.difficulty)
    kinematics = KinematicsConfig()
    episode = f"{stage.value}-{block.split}-{index:04d}"
    joints = phantom.start_joints(stage, rng, check_forward=False)
    tip = phantom.tip()
    placement = tip.place(joints)
    clock = float(noise_rng.uniform(0.0, 20.0))  # the episode's phase of the phantom's motion
    sigma = phantom.conditions.image.noise_sigma if config.sensor_noise_sigma is None else config.sensor_noise_sigma
    frames: list[_Frame] = []
    burst_action, burst_left, lost = Action.FORWARD, 0, 0
    for step in range(min(config.max_steps, max_frames)):
        t_s = round(clock + STEP_S * step, 3)
        view = phantom.observe(placement, t_s)
        truth = view.truth
        target, box, action = label(truth, stage)
        visible = truth.box(stage.target) is not None
        image = view.image
        if sigma > 0:
            noise = noise_rng.standard_normal(image.shape, dtype=np.float32) * sigma
            image = np.clip(image + noise, 0, 255).astype(np.uint8)
        record: FrameRecord = {
            "image": f"images/{block.split}/{episode}/{step:03d}.jpg",
            "stage": stage.value,
            "instruction": stage.instruction,
            "target": target.value,
            "bbox": [round(v, 6) for v in (box.x, box.y, box.w, box.h)],
            "action": action.value,
            "episode": episode,
            "step": step,
            "seed": block.phantom_seed,
            "joints": list(joints.as_tuple()),
            "wall_contact": truth.wall_contact,
            "target_visible": visible,
            "difficulty": config.difficulty,
            "tip": list(placement.joints.as_tuple()),
            "branch": placement.branch.name.lower(),
            "time_s": t_s,
        }
        frames.append(_Frame(record, encode_jpeg(image, config.jpeg_quality)))
        lost = lost + 1 if not visible and not truth.wall_contact else 0
        if truth.success(stage) or action is Action.STOP or lost >= config.lost_frames:
            break
        if burst_left == 0 and rng.random() < config.burst_probability:
            burst_action = _EXPLORATION_ACTIONS[int(rng.integers(len(_EXPLORATION_ACTIONS)))]
            burst_left = int(rng.integers(1, config.burst_max_steps + 1))
        if burst_left > 0:
            action, burst_left = burst_action, burst_left - 1
        joints, _ = clamp(joints, joints + delta(action, kinematics), kinematics)
        if action is not Action.STOP:
            placement = tip.move(joints)
    return frames


# --- reading -------------------------------------------------------------------------------------


def load_records(dataset_dir: Path, split: str) -> list[FrameRecord]:
    """The records of ``split`` in file order; raises ``FileNotFoundError`` naming the splits there."""
    path = Path(dataset_dir) / f"{split}.jsonl"
    if not path.is_file():
        present = sorted(p.stem for p in Path(dataset_dir).glob("*.jsonl"))
        raise FileNotFoundError(
            f"no split {split!r} in {dataset_dir} (found: {', '.join(present) or 'none'}); "
            "generate one with `bilivla data generate`"
        )
    with path.open(encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def read_image(dataset_dir: Path, record: Mapping[str, Any]) -> np.ndarray:
    """The record's frame as BGR uint8 H×W×3; raises ``FileNotFoundError`` if it is missing or unreadable."""
    path = Path(dataset_dir) / record["image"]
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read frame {path}")
    return np.asarray(image, dtype=np.uint8)


# --- the card ------------------------------------------------------------------------------------


def _count(card: DatasetCard, records: dict[str, list[FrameRecord]]) -> None:
    task_actions: dict[str, Counter[str]] = {s.value: Counter() for s in Stage}
    for split in SPLITS:
        actions: Counter[str] = Counter(r["action"] for r in records[split])
        card.actions[split] = {a.value: actions[a.value] for a in Action}
        for r in records[split]:
            task_actions[r["stage"]][r["action"]] += 1
            card.wall_contact[r["stage"]] = card.wall_contact.get(r["stage"], 0) + r["wall_contact"]
            hidden = not r["target_visible"] and not r["wall_contact"]
            card.target_not_visible[r["stage"]] = card.target_not_visible.get(r["stage"], 0) + hidden
    card.task_actions = {stage: {a.value: c[a.value] for a in Action} for stage, c in task_actions.items()}
    for stage in Stage:
        card.wall_contact.setdefault(stage.value, 0)
        card.target_not_visible.setdefault(stage.value, 0)


def _card_markdown(card: DatasetCard) -> str:
    stages = [s.value for s in Stage]
    yaml = ["---", "configs:", "- config_name: default", "  data_files:"]
    yaml += [f"  - split: {split}\n    path: {split}.jsonl" for split in SPLITS]
    yaml += ["---", ""]

    def table(header: list[str], rows: list[list[Any]]) -> list[str]:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        return lines + ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]

    frames = [[split, *(card.frames[split][s] for s in stages), sum(card.frames[split].values())] for split in SPLITS]
    frames.append(["all", *(sum(card.frames[sp][s] for sp in SPLITS) for s in stages), card.total_frames])
    episodes = [
        [split, *(card.episodes[split][s] for s in stages), sum(card.episodes[split].values())] for split in SPLITS
    ]
    by_task = [[a.value, *(card.task_actions[s][a.value] for s in stages), _total(card, a)] for a in Action]
    by_split = [[a.value, *(card.actions[sp][a.value] for sp in SPLITS)] for a in Action]
    conditions = [
        ["wall contact (wall, (0,0,1,1), backward)", *(card.wall_contact[s] for s in stages)],
        ["target not visible (whole image, backward)", *(card.target_not_visible[s] for s in stages)],
    ]
    params = {"size": card.size, "seed": card.seed, **asdict(card.config)}
    body = [
        "# BiliVLA-Motion (simulated phantom)",
        "",
        "Frames of the simulated ERCP phantom labelled with the paper's rule (BiliVLA Sec. III-B, eq. 3 and 6),",
        "written by `evaluation.dataset.generate`. Tasks in the paper's proportions (3.0k / 2.6k / 4.4k × size),",
        "trajectories from random start poses driven by the expert with exploration bursts, split 80/10/10 by",
        "episode and by phantom anatomy. Not real endoscopy: every image is rendered.",
        "",
        "Record: `image` (relative JPEG path), `stage`, `instruction`, `target`, `bbox` [x, y, w, h] normalised,",
        "`action`, `episode`, `step`, `seed` (phantom), `joints` [θx, θy, θz] rad (commanded), `wall_contact`,",
        "`target_visible`, `difficulty`, and where the tip really was: `tip` [θx, θy, θz], `branch`, `time_s`.",
        f"Phantom difficulty: `{card.config.difficulty}`.",
        "",
        "## Frames per split and task",
        "",
        *table(["split", *stages, "total"], frames),
        "",
        "## Episodes per split and task",
        "",
        *table(["split", *stages, "total"], episodes),
        "",
        "## Labelled actions per task (all splits)",
        "",
        *table(["action", *stages, "total"], by_task),
        "",
        "## Labelled actions per split",
        "",
        *table(["action", *SPLITS], by_split),
        "",
        "## Safety labels per task",
        "",
        *table(["frames", *stages], conditions),
        "",
        "## Generation",
        "",
        "```json",
        json.dumps(params, indent=2),
        "```",
        "",
        "Phantom seeds per split: "
        + "; ".join(f"{split} {', '.join(map(str, card.phantom_seeds[split]))}" for split in SPLITS),
        "",
    ]
    return "\n".join(yaml + body)


def _total(card: DatasetCard, action: Action) -> int:
    return sum(card.task_actions[s.value][action.value] for s in Stage)


__all__ = [
    "PAPER_FRAMES",
    "SPLITS",
    "DatasetCard",
    "DatasetConfig",
    "FrameRecord",
    "generate",
    "load_records",
    "read_image",
]
