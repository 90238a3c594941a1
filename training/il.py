"""The imitation-learning baseline (paper Table 1, first row): a small CNN trained on the labels.

``train_il(dataset_dir, out_dir, epochs, seed)`` trains ``model_server.backends.il_cnn.ILNet`` on the
``train`` split of a dataset written by ``evaluation.dataset`` by plain supervised imitation of the
expert's labels: cross-entropy on the action and on the target, smooth L1 on the box (cx, cy, w, h),
AdamW with a cosine schedule, on CPU in minutes. Augmentation mirrors frames left-right and
up-down and mirrors their labels with them (box, and the action's bend direction: left ↔ right,
up ↔ down), which the rule's symmetry about the image centre allows.

It writes ``out_dir/model.safetensors`` and ``out_dir/config.json`` (the architecture, the training
parameters, the per-epoch losses, and the scores on the validation split measured through
``ILCNNBackend`` and ``evaluation.metrics.evaluate_backend``, the path a served model takes).

torch and the model server are imported only inside ``train_il``, so that ``apps.cli`` can
register ``train_app`` without pulling torch into an edge-only install.

Raises ``FileNotFoundError`` for a missing dataset split or image, ``ValueError`` for bad parameters
or an empty training split.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from services.domain import Action, Stage, Target

if TYPE_CHECKING:
    import torch

    from model_server.backends.il_cnn import ILCNNConfig

log = logging.getLogger("bilivla.train.il")


@dataclass(frozen=True, slots=True)
class ILTrainConfig:
    epochs: int = 20
    seed: int = 0
    batch_size: int = 32
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    # Loss weights of the box (smooth L1 on cx, cy, w, h) and the target cross-entropy (action: 1).
    box_weight: float = 5.0
    target_weight: float = 0.5
    # Mirror frames and labels left-right and up-down at random.
    augment: bool = True
    # Torch CPU threads while training (None: torch's default). 1 by default: on the shared 2-core
    # machine this was measured on, one thread trained this small net ~5× faster than two.
    threads: int | None = 1

    def validate(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be at least 1 (got {self.epochs}, {self.batch_size})")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, not {self.learning_rate}")


@dataclass
class ILTrainResult:
    out_dir: Path
    train_frames: int
    epochs: int
    seconds: float
    losses: list[float] = field(default_factory=list)  # mean training loss per epoch
    train_action_accuracy: list[float] = field(default_factory=list)  # on the (augmented) batches
    validation: dict[str, Any] | None = None  # evaluate_backend on the validation split

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "out_dir": str(self.out_dir)}


def _mirrored(action: Action, flip_x: bool, flip_y: bool) -> Action:
    bx, by = action.bend_direction
    if (bx, by) == (0, 0):
        return action
    wanted = (-bx if flip_x else bx, -by if flip_y else by)
    return next(a for a in Action if a.bend_direction == wanted)


# Index maps of the actions under a left-right and an up-down mirror.
_ACTIONS = tuple(Action)
MIRROR_X = [_ACTIONS.index(_mirrored(a, True, False)) for a in _ACTIONS]
MIRROR_Y = [_ACTIONS.index(_mirrored(a, False, True)) for a in _ACTIONS]


def train_il(
    dataset_dir: Path,
    out_dir: Path,
    epochs: int = 20,
    seed: int = 0,
    *,
    config: ILTrainConfig | None = None,
    architecture: ILCNNConfig | None = None,
    device: str | None = None,
) -> ILTrainResult:
    """Train the IL CNN on ``dataset_dir``'s train split and save it to ``out_dir`` (module docstring).

    ``epochs`` and ``seed`` override those of ``config``.
    """
    import torch

    from model_server.backends.il_cnn import ILCNNConfig

    config = ILTrainConfig(**{**asdict(config or ILTrainConfig()), "epochs": epochs, "seed": seed})
    config.validate()
    architecture = architecture or ILCNNConfig()
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    threads_before = torch.get_num_threads()
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        return _train(dataset_dir, out_dir, config, architecture, torch.device(device or "cpu"))
    finally:
        torch.set_num_threads(threads_before)


def _train(
    dataset_dir: Path, out_dir: Path, config: ILTrainConfig, architecture: ILCNNConfig, dev: torch.device
) -> ILTrainResult:
    import torch
    from safetensors.torch import save_file

    from evaluation.dataset import load_records, read_image
    from model_server.backends.il_cnn import (
        CONFIG_FILE,
        STAGES,
        TARGETS,
        WEIGHTS_FILE,
        ILCNNBackend,
        ILNet,
        preprocess,
    )

    torch.manual_seed(config.seed)
    started = time.perf_counter()

    records = load_records(dataset_dir, "train")
    if not records:
        raise ValueError(f"the train split of {dataset_dir} is empty")
    images = torch.from_numpy(preprocess([read_image(dataset_dir, r) for r in records], architecture))
    stages = torch.tensor([STAGES.index(Stage(r["stage"])) for r in records])
    actions = torch.tensor([_ACTIONS.index(Action(r["action"])) for r in records])
    targets = torch.tensor([TARGETS.index(Target(r["target"])) for r in records])
    boxes = torch.tensor([_centre_box(r["bbox"]) for r in records], dtype=torch.float32)

    net = ILNet(architecture).to(dev)
    optimiser = torch.optim.AdamW(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    batches_per_epoch = -(-len(records) // config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=config.learning_rate, total_steps=config.epochs * batches_per_epoch, pct_start=0.15
    )
    order_rng = torch.Generator().manual_seed(config.seed)
    mirror_x, mirror_y = torch.tensor(MIRROR_X), torch.tensor(MIRROR_Y)
    result = ILTrainResult(out_dir=out_dir, train_frames=len(records), epochs=config.epochs, seconds=0.0)
    for epoch in range(config.epochs):
        net.train()
        loss_sum, correct = 0.0, 0
        for index in torch.randperm(len(records), generator=order_rng).split(config.batch_size):
            frames, stage_ids, action_ids = images[index], stages[index], actions[index]
            target_ids, box_labels = targets[index], boxes[index].clone()
            if config.augment:
                frames, action_ids, box_labels = _augment(frames, action_ids, box_labels, mirror_x, mirror_y, order_rng)
            action_logits, target_logits, box_pred = net(frames.to(dev), stage_ids.to(dev))
            loss = (
                torch.nn.functional.cross_entropy(action_logits, action_ids.to(dev))
                + config.target_weight * torch.nn.functional.cross_entropy(target_logits, target_ids.to(dev))
                + config.box_weight * torch.nn.functional.smooth_l1_loss(box_pred, box_labels.to(dev), beta=0.05)
            )
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            loss_sum += float(loss.detach()) * len(index)
            correct += int((action_logits.argmax(1).cpu() == action_ids).sum())
        result.losses.append(loss_sum / len(records))
        result.train_action_accuracy.append(correct / len(records))
        log.info("epoch %d/%d: loss %.4f, action accuracy %.3f", epoch + 1, config.epochs, *_last(result))

    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    save_file(state, str(out_dir / WEIGHTS_FILE), metadata={"format": "pt"})
    result.seconds = time.perf_counter() - started
    meta: dict[str, Any] = {
        "backend": "il-cnn",
        "version": "1",
        "architecture": architecture.to_dict(),
        "training": {
            **asdict(config),
            "dataset": str(dataset_dir),
            "train_frames": len(records),
            "seconds": result.seconds,
            "losses": result.losses,
            "train_action_accuracy": result.train_action_accuracy,
        },
    }
    (out_dir / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    if (dataset_dir / "validation.jsonl").is_file() and load_records(dataset_dir, "validation"):
        from evaluation.metrics import evaluate_backend

        backend = ILCNNBackend(out_dir, device=str(dev))
        backend.load()
        scores = evaluate_backend(backend, dataset_dir, split="validation", batch_size=64)
        result.validation = {k: scores[k] for k in ("frames", "tasks", "total", "macro")}
        meta["validation"] = result.validation
        (out_dir / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return result


def _centre_box(bbox: list[float]) -> tuple[float, float, float, float]:
    x, y, w, h = bbox
    return (x + w / 2.0, y + h / 2.0, w, h)


def _augment(
    images: torch.Tensor,
    actions: torch.Tensor,
    boxes: torch.Tensor,
    mirror_x: torch.Tensor,
    mirror_y: torch.Tensor,
    rng: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mirror each sample left-right and / or up-down with probability 1/2, labels included."""
    import torch

    images, actions = images.clone(), actions.clone()
    # (action map, image axis, box coordinate): width is axis 3 and cx; height is axis 2 and cy.
    for mirror, dim, coordinate in ((mirror_x, 3, 0), (mirror_y, 2, 1)):
        flip = torch.rand(len(images), generator=rng) < 0.5
        if flip.any():
            images[flip] = images[flip].flip(dim)
            actions[flip] = mirror[actions[flip]]
            boxes[flip, coordinate] = 1.0 - boxes[flip, coordinate]
    return images, actions, boxes


def _last(result: ILTrainResult) -> tuple[float, float]:
    return result.losses[-1], result.train_action_accuracy[-1]


train_app = typer.Typer(help="Train the baselines (the IL CNN of Table 1).", no_args_is_help=True)


@train_app.callback()
def _train_group() -> None:
    """Train the baselines (the IL CNN of Table 1); a group even with one command."""


@train_app.command("il")
def il_command(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder written by `bilivla data generate`.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for model.safetensors and config.json.")],
    epochs: Annotated[int, typer.Option(help="Passes over the train split.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed of the initialisation, batch order and augmentation.")] = 0,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames per optimiser step.")] = 32,
    learning_rate: Annotated[float, typer.Option("--lr", help="Peak learning rate (one-cycle schedule).")] = 2e-3,
    device: Annotated[str | None, typer.Option(help="Torch device (default cpu).")] = None,
) -> None:
    """Train the imitation-learning CNN baseline on a generated dataset (serve it with backend il-cnn)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    try:
        result = train_il(
            dataset,
            out,
            epochs,
            seed,
            config=ILTrainConfig(batch_size=batch_size, learning_rate=learning_rate),
            device=device,
        )
    except (FileNotFoundError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(f"trained il-cnn on {result.train_frames} frames, {result.epochs} epochs in {result.seconds:.1f} s")
    typer.echo(f"final loss {result.losses[-1]:.4f}, train action accuracy {result.train_action_accuracy[-1]:.3f}")
    if result.validation:
        total = result.validation["total"]
        typer.echo(f"validation: {total['frames']} frames, mIoU {total['miou']:.4f}, PR {100 * total['pr']:.2f}%")
    typer.echo(f"saved to {out} (serve or evaluate with --backend il-cnn --model {out})")


__all__ = ["ILTrainConfig", "ILTrainResult", "il_command", "train_app", "train_il"]
