"""The generated BiliVLA-Motion dataset: proportions, split by episode, labels that re-derive from the
phantom, exploration, determinism, and that ``datasets`` opens it.

The module's dataset is of the ``easy`` phantom without sensor noise (where commanded and effective
joints coincide, so trajectories can be checked action by action); one of the ``default`` difficulty
checks that its frames re-derive from the recorded tip placement and time."""

from __future__ import annotations

import itertools
import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from edge_agent.config import KinematicsConfig
from edge_agent.kinematics import clamp, delta
from evaluation.dataset import PAPER_FRAMES, SPLITS, DatasetConfig, FrameRecord, generate, load_records, read_image
from evaluation.labeller import label
from services.domain import Action, Box, Joints, Stage
from sim.anatomy import Branch
from sim.phantom import Phantom
from sim.tip import TipPlacement

SIZE = 0.01
EASY = DatasetConfig(difficulty="easy", sensor_noise_sigma=0.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("motion") / "ds"
    generate(out, size=SIZE, seed=0, config=EASY)
    return out


def all_records(root: Path) -> dict[str, list[FrameRecord]]:
    return {split: load_records(root, split) for split in SPLITS}


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_frames_per_task_in_the_papers_proportions_and_80_10_10(dataset: Path) -> None:
    records = all_records(dataset)
    for stage, full in PAPER_FRAMES.items():
        per_split = [sum(r["stage"] == stage.value for r in records[split]) for split in SPLITS]
        frames = round(full * SIZE)
        assert sum(per_split) == frames
        assert per_split[0] == round(frames * 0.8)
        assert abs(per_split[1] - frames * 0.1) <= 1 and abs(per_split[2] - frames * 0.1) <= 1


def test_split_by_episode_and_by_phantom(dataset: Path) -> None:
    records = all_records(dataset)
    episodes = {split: {r["episode"] for r in records[split]} for split in SPLITS}
    phantoms = {split: {r["seed"] for r in records[split]} for split in SPLITS}
    for i, a in enumerate(SPLITS):
        for b in SPLITS[i + 1 :]:
            assert not episodes[a] & episodes[b], f"an episode in {a} and {b}"
            assert not phantoms[a] & phantoms[b], f"a phantom in {a} and {b}"
    for split in SPLITS:
        for r in records[split]:
            assert r["image"] == f"images/{split}/{r['episode']}/{r['step']:03d}.jpg"
            assert (dataset / r["image"]).is_file()
            assert r["seed"] >= 10_000, "clear of the small phantom seeds closed-loop runs use"
        steps: dict[str, list[int]] = {}
        for r in records[split]:
            steps.setdefault(r["episode"], []).append(r["step"])
        assert all(s == list(range(len(s))) for s in steps.values()), "each episode is a trajectory from step 0"


def test_records_are_valid_labels(dataset: Path) -> None:
    for split, records in all_records(dataset).items():
        for r in records:
            stage = Stage(r["stage"])
            assert r["instruction"] == stage.instruction
            assert Action(r["action"]).value == r["action"]
            box = Box(*r["bbox"])
            assert box.is_valid()
            if r["wall_contact"]:
                assert (r["target"], r["bbox"], r["action"]) == ("wall", [0.0, 0.0, 1.0, 1.0], "backward")
            else:
                assert r["target"] == stage.target.value, split


def test_labels_and_images_re_derive_from_the_phantom(dataset: Path) -> None:
    """Re-render frames from (seed, joints): the stored label is the labeller's, the image the rendering."""
    records = [r for split in SPLITS for r in load_records(dataset, split)]
    for r in records[:: max(1, len(records) // 12)]:
        view = Phantom(r["seed"], difficulty="easy").observe(Joints(*r["joints"]))
        target, box, action = label(view.truth, Stage(r["stage"]))
        assert (target.value, action.value) == (r["target"], r["action"])
        assert r["bbox"] == pytest.approx([box.x, box.y, box.w, box.h], abs=1e-6)
        stored = read_image(dataset, r).astype(np.int16)
        assert stored.shape == (480, 640, 3)
        assert np.abs(stored - view.image.astype(np.int16)).mean() < 3.0, "JPEG of the same rendering"


def test_trajectories_follow_the_expert_with_exploration(dataset: Path) -> None:
    """Consecutive frames are one action apart; mostly the label's, sometimes an exploration burst's."""
    kinematics = KinematicsConfig()
    followed = explored = 0
    for records in all_records(dataset).values():
        for prev, nxt in itertools.pairwise(records):
            if prev["episode"] != nxt["episode"]:
                continue
            before, after = Joints(*prev["joints"]), Joints(*nxt["joints"])
            moves = {a for a in Action if clamp(before, before + delta(a, kinematics), kinematics)[0] == after}
            assert moves, f"{nxt['image']} is not one action away from the frame before"
            if Action(prev["action"]) in moves:
                followed += 1
            else:
                explored += 1
    assert explored > 0 and followed > explored


def test_without_exploration_every_step_is_the_experts(tmp_path: Path) -> None:
    config = DatasetConfig(burst_probability=0.0, difficulty="easy")
    generate(tmp_path / "expert", size=0.003, seed=1, config=config)
    kinematics = KinematicsConfig()
    steps = 0
    for records in all_records(tmp_path / "expert").values():
        for prev, nxt in itertools.pairwise(records):
            if prev["episode"] == nxt["episode"]:
                before = Joints(*prev["joints"])
                expected = clamp(before, before + delta(Action(prev["action"]), kinematics), kinematics)[0]
                assert Joints(*nxt["joints"]) == expected
                steps += 1
    assert steps >= 10, "enough steps to check"


def test_exploration_reaches_off_centre_views_and_wall_contact(tmp_path: Path) -> None:
    # On the default phantom: the easy one's wide lumen gave no wall contact in these 100 frames
    # (seeds 0 and 1), the default one 12 and 10.
    generate(tmp_path / "ds", size=SIZE, seed=0, config=DatasetConfig(difficulty="default", sensor_noise_sigma=0.0))
    records = [r for split in SPLITS for r in load_records(tmp_path / "ds", split)]
    actions = Counter(r["action"] for r in records)
    bends = sum(n for a, n in actions.items() if Action(a).bend_direction != (0, 0))
    assert bends >= 10
    assert sum(r["wall_contact"] for r in records) >= 1
    assert actions["stop"] >= 1


def test_same_seed_same_bytes_other_seed_other_data(tmp_path: Path, dataset: Path) -> None:
    again = tmp_path / "again"
    generate(again, size=SIZE, seed=0, config=EASY)
    first, second = files(dataset), files(again)
    assert list(first) == list(second)
    assert first == second
    # Another seed draws other phantoms and starts (compared on the first frame, which is the same
    # trajectory's whatever the size).
    other = tmp_path / "other"
    generate(other, size=0.003, seed=1, config=EASY)
    mine, theirs = load_records(dataset, "train")[0], load_records(other, "train")[0]
    assert mine["episode"] == theirs["episode"] == "entry-train-0000"
    assert (mine["seed"], mine["joints"]) != (theirs["seed"], theirs["joints"])


@pytest.mark.slow
def test_workers_do_not_change_the_bytes(tmp_path: Path, dataset: Path) -> None:
    parallel = tmp_path / "parallel"
    generate(parallel, size=SIZE, seed=0, workers=2, config=EASY)
    assert files(parallel) == files(dataset)


def test_card_counts_and_yaml_configs(dataset: Path) -> None:
    card = (dataset / "README.md").read_text()
    front, _, body = card.removeprefix("---\n").partition("\n---\n")
    assert "configs:" in front
    for split in SPLITS:
        assert f"- split: {split}\n    path: {split}.jsonl" in front
    records = all_records(dataset)
    for split in SPLITS:
        counts = Counter(r["stage"] for r in records[split])
        row = f"| {split} | {counts['entry']} | {counts['lumen']} | {counts['calculus']} | {len(records[split])} |"
        assert row in body
    everything = Counter(r["action"] for split in SPLITS for r in records[split])
    assert f"| stop | 0 | 0 | {everything['stop']} | {everything['stop']} |" in body


def test_datasets_opens_the_folder_and_the_json_files(dataset: Path, tmp_path: Path) -> None:
    import datasets

    opened = datasets.load_dataset(str(dataset), cache_dir=str(tmp_path / "cache"))
    assert set(opened) == set(SPLITS)
    for split in SPLITS:
        assert opened[split].num_rows == len(load_records(dataset, split))
    first = opened["test"][0]
    assert first == load_records(dataset, "test")[0]
    plain = datasets.load_dataset(
        "json", data_files={"test": str(dataset / "test.jsonl")}, cache_dir=str(tmp_path / "cache")
    )
    assert plain["test"].num_rows == opened["test"].num_rows
    assert cv2.imread(str(dataset / first["image"])) is not None


def test_refuses_a_non_empty_folder_unless_overwriting(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not empty"):
        generate(out, size=0.003, config=EASY)
    generate(out, size=0.003, overwrite=True, config=EASY)
    assert (out / "notes.txt").read_text() == "keep me", "overwrite removes only what generate writes"
    with pytest.raises(ValueError, match="size"):
        generate(tmp_path / "zero", size=0.0)
    # A size is a fraction: 300 would be three million frames, refused before anything is written.
    with pytest.raises(ValueError, match=r"in \(0, 1\], not 300 \(that would be 3000000 frames\); .*--frames"):
        generate(tmp_path / "huge", size=300)
    assert not (tmp_path / "huge").exists()
    with pytest.raises(ValueError, match="Did you mean 'hard'"):
        generate(tmp_path / "typo", size=0.003, difficulty="hrad")
    with pytest.raises(ValueError, match="sum to 1"):
        generate(tmp_path / "bad", size=0.01, config=DatasetConfig(split_fractions=(0.8, 0.1, 0.2)))


def test_generate_command(tmp_path: Path) -> None:
    from evaluation.data_cli import data_app

    out = tmp_path / "cli"
    result = CliRunner().invoke(
        data_app, ["generate", str(out), "--size", "0.003", "--seed", "2", "--difficulty", "easy"]
    )
    assert result.exit_code == 0, result.output
    assert "train" in result.output and "frames in" in result.output
    train = sum(round(round(n * 0.003) * 0.8) for n in PAPER_FRAMES.values())
    assert sum(1 for _ in (out / "train.jsonl").open()) == train
    again = CliRunner().invoke(data_app, ["generate", str(out), "--size", "0.003"])
    assert again.exit_code == 2 and "not empty" in again.output
    assert json.loads((out / "test.jsonl").read_text().splitlines()[0])["stage"] == "entry"
    huge = CliRunner().invoke(data_app, ["generate", str(tmp_path / "huge"), "--size", "300"])
    assert huge.exit_code == 2 and "3000000 frames" in huge.output and not (tmp_path / "huge").exists()
    counted = CliRunner().invoke(
        data_app, ["generate", str(tmp_path / "counted"), "--frames", "30", "--difficulty", "easy"]
    )
    assert counted.exit_code == 0, counted.output
    assert sum(len(load_records(tmp_path / "counted", split)) for split in SPLITS) == 30


def test_default_difficulty_frames_re_derive_from_the_tip_placement_and_time(tmp_path: Path) -> None:
    """On the evaluation's phantom the tip's history and the clock matter: each record says where the
    tip really was (effective joints, branch) and when, and re-rendering that gives the frame."""
    out = tmp_path / "default"
    generate(out, size=0.003, seed=3, config=DatasetConfig(sensor_noise_sigma=0.0))
    records = [r for split in SPLITS for r in load_records(out, split)]
    assert {r["difficulty"] for r in records} == {"default"}
    assert any(r["tip"] != r["joints"] for r in records), "backlash and slip: the tip is not where commanded"
    times = [r["time_s"] for r in records if r["episode"] == records[0]["episode"]]
    assert times == pytest.approx([times[0] + 0.5 * i for i in range(len(times))]), "the paper's 2 Hz"
    for r in records[:: max(1, len(records) // 6)]:
        placement = TipPlacement(Joints(*r["tip"]), Branch[r["branch"].upper()])
        view = Phantom(r["seed"], difficulty="default").observe(placement, r["time_s"])
        target, box, action = label(view.truth, Stage(r["stage"]))
        assert (target.value, action.value) == (r["target"], r["action"])
        assert r["bbox"] == pytest.approx([box.x, box.y, box.w, box.h], abs=1e-6)
        stored = read_image(out, r).astype(np.int16)
        assert np.abs(stored - view.image.astype(np.int16)).mean() < 3.0, "JPEG of the same rendering"
