"""``bilivla train sft`` and ``bilivla train grpo``: the two BiliVLA training stages on the command line.

``train_app_vla`` is a typer app with the commands ``sft`` and ``grpo``; ``apps.cli`` merges them into
``bilivla train`` beside ``il``. torch, transformers and the model server are imported only when a
command runs, so registering the app costs an edge-only install nothing.

The recipe is a TOML file (``--config``, default: the paper's setting, ``configs/train/qwen3-vl-8b.toml``
spelled out) with ``--set table.key=value`` overrides (the value in TOML syntax: ``--set sft.max_steps=2``,
``--set runtime.device="cpu"``). Both commands end by packing the adapter into ``--registry`` as
``--name``/``--version`` (default version: ``sft-``/``grpo-`` and the UTC time), as ``bilivla model pack``
does, with the validation split's mIoU and PR in the manifest. Exit status 1 with ``error: …`` for a bad
recipe, dataset, checkpoint or registry.
"""

from __future__ import annotations

import logging
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from training.common import PackTarget, TrainRecipe

train_app_vla = typer.Typer(
    help="Train BiliVLA: Stage I SFT and Stage II GRPO (LoRA on Qwen3-VL).", no_args_is_help=True
)

ConfigOption = Annotated[
    Path | None,
    typer.Option(
        "--config", help="Recipe TOML: tables lora, sft, grpo, runtime (default: the built-in paper settings)."
    ),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a recipe key, TOML value: --set sft.max_steps=2 (repeatable)."),
]
RegistryOption = Annotated[Path, typer.Option(help="Registry root the result is packed into.")]
NameOption = Annotated[str, typer.Option(help="Model name in the registry.")]
VersionOption = Annotated[str, typer.Option(help="Version to pack as (default: <stage>-<UTC time>).")]
NoPackOption = Annotated[bool, typer.Option("--no-pack", help="Leave the adapter in OUT/adapter, do not pack it.")]


def parse_overrides(assignments: list[str] | None) -> dict[str, Any]:
    """``["sft.max_steps=2", "runtime.device=cpu"]`` → ``{"sft.max_steps": 2, "runtime.device": "cpu"}``;
    a value that is not TOML is taken as a string. Raises ``ValueError`` without ``=``."""
    overrides: dict[str, Any] = {}
    for assignment in assignments or []:
        key, sep, text = assignment.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {assignment!r}: expected table.key=value, e.g. sft.max_steps=2")
        try:
            overrides[key.strip()] = tomllib.loads(f"value = {text}")["value"]
        except tomllib.TOMLDecodeError:
            overrides[key.strip()] = text
    return overrides


def _setup(config: Path | None, assignments: list[str] | None, extra: dict[str, Any]) -> TrainRecipe:
    from training.common import load_recipe

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    return load_recipe(config, {**parse_overrides(assignments), **extra})


def _target(no_pack: bool, registry: Path, name: str, version: str) -> PackTarget | None:
    from training.common import PackTarget

    return None if no_pack else PackTarget(registry, name, version)


def _report(stage: str, summary: dict[str, Any]) -> None:
    typer.echo(
        f"{stage}: {summary['steps']} steps on {summary['train_frames']} frames in {summary['seconds']:.1f} s "
        f"({summary['optimizer']}); validation mIoU {summary['miou']:.4f}, PR {100 * summary['pr']:.2f} %"
    )
    typer.echo(f"adapter: {summary['adapter_dir']}")
    if summary["version"]:
        typer.echo(f"packed {summary['version']} (digest {summary['digest'][:12]})")


def _errors() -> tuple[type[BaseException], ...]:
    from model_server.backends.base import BackendError

    return (ValueError, FileNotFoundError, FileExistsError, BackendError)  # ConfigError, RegistryError: ValueErrors


@train_app_vla.command("sft")
def sft_command(
    model: Annotated[Path, typer.Option("--model", help="Base checkpoint directory (Qwen3-VL, safetensors).")],
    data: Annotated[Path, typer.Option("--data", help="Dataset folder written by `bilivla data generate`.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for checkpoints, metrics.jsonl and the adapter.")],
    config: ConfigOption = None,
    assignments: SetOption = None,
    train_vision: Annotated[
        bool | None,
        typer.Option("--train-vision/--freeze-vision", help="LoRA on the vision tower and projector too (paper)."),
    ] = None,
    registry: RegistryOption = Path("models"),
    name: NameOption = "bilivla",
    version: VersionOption = "",
    no_pack: NoPackOption = False,
) -> None:
    """Stage I: grounding-enhanced SFT, LoRA on the language model (and the vision tower), then pack."""
    extra = {} if train_vision is None else {"sft.train_vision": train_vision}
    try:
        from training.sft import train_sft

        recipe = _setup(config, assignments, extra)
        result = train_sft(model, data, out, recipe, _target(no_pack, registry, name, version))
    except _errors() as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    _report("sft", result.summary())


@train_app_vla.command("grpo")
def grpo_command(
    model: Annotated[Path, typer.Option("--model", help="Base checkpoint directory the SFT adapter was trained on.")],
    adapter: Annotated[Path, typer.Option("--adapter", help="The Stage I LoRA adapter (OUT/adapter of `sft`).")],
    data: Annotated[Path, typer.Option("--data", help="Dataset folder written by `bilivla data generate`.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for checkpoints, metrics.jsonl and the adapter.")],
    config: ConfigOption = None,
    assignments: SetOption = None,
    registry: RegistryOption = Path("models"),
    name: NameOption = "bilivla",
    version: VersionOption = "",
    no_pack: NoPackOption = False,
) -> None:
    """Stage II: GRPO from the SFT adapter, vision frozen, rewards IoU + action + format; then pack."""
    try:
        from training.grpo import train_grpo

        recipe = _setup(config, assignments, {})
        result = train_grpo(model, adapter, data, out, recipe, _target(no_pack, registry, name, version))
    except _errors() as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    _report("grpo", result.summary())


__all__ = ["grpo_command", "parse_overrides", "sft_command", "train_app_vla"]
