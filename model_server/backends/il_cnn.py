"""``il-cnn``: the imitation-learning baseline of the paper's Table 1 (first row), a small CNN. Not BiliVLA.

The network sees the frame downsized to ``input_width × input_height`` (BGR, as the edge sends it)
and the stage (one-hot: the instruction template depends on the stage alone, ``model_server.prompt``)
and has three heads: action logits over the paper's 11 actions, target logits over the 4 targets
(papilla, lumen, calculus, wall), and the box as sigmoid (cx, cy, w, h). The answer is the argmax
action, the argmax target and the box cut to the image, written with ``format_decision``: the result
is always a valid decision unless the network's output is not finite (then ``ok=False``).

A model directory holds ``model.safetensors`` (weights and batch-norm statistics, no pickle) and
``config.json`` (``ILCNNConfig`` under ``"architecture"``, plus whatever training recorded). It is
written by ``training.il.train_il``; ``preprocess`` and ``ILNet`` here are what training uses too, so
the server can never resize or normalise differently from how the model was trained.

Raises ``BackendError`` when the directory, a file or a weight is missing or does not fit the
architecture; never for one bad frame.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from model_server.backends.base import Backend, BackendError, BackendRequest, BackendResult, InferenceStats, ModelInfo
from model_server.decision_schema import SCALE, ParsedDecision, format_decision, parse_decision
from services.domain import Action, Box, Stage, Target

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
ACTIONS: tuple[Action, ...] = tuple(Action)
TARGETS: tuple[Target, ...] = tuple(Target)
STAGES: tuple[Stage, ...] = tuple(Stage)
_MIN_SIDE = 1.0 / SCALE  # the smallest box side the schema can write


@dataclass(frozen=True, slots=True)
class ILCNNConfig:
    # Size the frame is downsized to (area interpolation), pixels.
    input_width: int = 128
    input_height: int = 96
    # Output channels of the stride-2 3×3 convolutions (each halves the image).
    channels: tuple[int, ...] = (16, 32, 64, 96, 128)
    # Width of the fully connected layer the heads share.
    hidden: int = 256
    dropout: float = 0.2
    # The label spaces, in head order; a model trained on another order is refused at load.
    actions: tuple[str, ...] = tuple(a.value for a in ACTIONS)
    targets: tuple[str, ...] = tuple(t.value for t in TARGETS)
    stages: tuple[str, ...] = tuple(s.value for s in STAGES)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ILCNNConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown architecture keys {sorted(unknown)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class ILNet(nn.Module):
    """Conv trunk → flatten (keeps where things are, for the box) ⊕ stage one-hot → FC → three heads."""

    def __init__(self, config: ILCNNConfig) -> None:
        super().__init__()
        self.stage_count = len(config.stages)
        layers: list[nn.Module] = []
        width, height, previous = config.input_width, config.input_height, 3
        for channels in config.channels:
            layers += [
                nn.Conv2d(previous, channels, 3, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(channels),
                nn.ReLU(inplace=True),
            ]
            previous, width, height = channels, (width + 1) // 2, (height + 1) // 2
        self.trunk = nn.Sequential(*layers)
        self.fc = nn.Sequential(
            nn.Linear(previous * width * height + len(config.stages), config.hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(config.dropout),
        )
        self.action_head = nn.Linear(config.hidden, len(config.actions))
        self.target_head = nn.Linear(config.hidden, len(config.targets))
        self.box_head = nn.Linear(config.hidden, 4)

    def forward(self, images: torch.Tensor, stages: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``images`` N×3×H×W uint8 (BGR), ``stages`` N stage indices → action logits, target logits,
        box (cx, cy, w, h) in [0, 1]."""
        x = (images.float() / 255.0 - 0.5) / 0.25
        features = self.trunk(x).flatten(1)
        one_hot = nn.functional.one_hot(stages, self.stage_count).float()
        hidden = self.fc(torch.cat([features, one_hot], dim=1))
        return self.action_head(hidden), self.target_head(hidden), torch.sigmoid(self.box_head(hidden))


def preprocess(images: Sequence[np.ndarray], config: ILCNNConfig) -> np.ndarray:
    """BGR frames (any size) → N×3×H×W uint8 at the model's input size."""
    size = (config.input_width, config.input_height)
    out = np.empty((len(images), 3, config.input_height, config.input_width), dtype=np.uint8)
    for i, image in enumerate(images):
        out[i] = cv2.resize(image, size, interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    return out


def box_from_centre(cx: float, cy: float, w: float, h: float) -> Box | None:
    """The (cx, cy, w, h) output as a box inside the image that the schema can write; None if not finite."""
    if not all(math.isfinite(v) for v in (cx, cy, w, h)):
        return None
    x0, x1 = _span(cx, w)
    y0, y1 = _span(cy, h)
    return Box(x0, y0, x1 - x0, y1 - y0)


def _span(centre: float, side: float) -> tuple[float, float]:
    low = min(max(centre - side / 2.0, 0.0), 1.0 - _MIN_SIDE)
    high = min(max(centre + side / 2.0, low + _MIN_SIDE), 1.0)
    return low, high


def file_digest(model_dir: Path) -> str:
    """sha256 over the weights and the architecture: what a Decision names as the model."""
    digest = hashlib.sha256((model_dir / WEIGHTS_FILE).read_bytes())
    config = json.loads((model_dir / CONFIG_FILE).read_text())
    digest.update(json.dumps(config.get("architecture", {}), sort_keys=True).encode())
    return digest.hexdigest()


class ILCNNBackend(Backend):
    """The IL baseline (module docstring), loaded from ``model_dir``; ``device`` defaults to CPU."""

    name = "il-cnn"

    def __init__(self, model_dir: str | Path, device: str | None = None, *, adapter_dir: str | None = None) -> None:
        # ``adapter_dir`` only so that the registry's and the CLI's common options fit: an IL CNN has none.
        if adapter_dir is not None:
            raise BackendError(f"il-cnn takes no adapter (got {adapter_dir}); pass only the model directory")
        self.model_dir = Path(model_dir)
        self.device = torch.device(device or "cpu")
        self._net: ILNet | None = None
        self._config: ILCNNConfig | None = None
        self._info: ModelInfo | None = None

    @property
    def model(self) -> ModelInfo:
        if self._info is None:
            self.load()
        assert self._info is not None
        return self._info

    @property
    def config(self) -> ILCNNConfig:
        if self._config is None:
            self.load()
        assert self._config is not None
        return self._config

    def load(self) -> None:
        if self._net is not None:
            return
        from safetensors.torch import load_file

        weights, config_path = self.model_dir / WEIGHTS_FILE, self.model_dir / CONFIG_FILE
        for path in (weights, config_path):
            if not path.is_file():
                raise BackendError(
                    f"il-cnn: {path} is missing; train a model with `bilivla train il DATASET --out DIR`"
                )
        try:
            meta = json.loads(config_path.read_text())
            config = ILCNNConfig.from_dict(meta["architecture"])
        except (ValueError, KeyError, TypeError) as exc:
            raise BackendError(f"il-cnn: {config_path} is not an il-cnn config: {exc}") from exc
        if (
            config.actions != tuple(a.value for a in ACTIONS)
            or config.targets != tuple(t.value for t in TARGETS)
            or config.stages != tuple(s.value for s in STAGES)
        ):
            raise BackendError(f"il-cnn: {config_path} was trained on other action/target/stage lists")
        net = ILNet(config)
        try:
            net.load_state_dict(load_file(str(weights)), strict=True)
        except (RuntimeError, OSError) as exc:  # safetensors raises its own errors as OSError / RuntimeError
            raise BackendError(
                f"il-cnn: weights {weights} do not fit the architecture in {config_path}: {exc}"
            ) from exc
        self._net = net.to(self.device).eval()
        self._config = config
        self._info = ModelInfo(name="il-cnn", version=str(meta.get("version", "1")), digest=file_digest(self.model_dir))

    def unload(self) -> None:
        self._net = None

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        self.load()
        assert self._net is not None and self._config is not None
        results: list[BackendResult | None] = [None] * len(requests)
        valid: list[int] = []
        for i, request in enumerate(requests):
            problem = _image_problem(request.image)
            if problem:
                results[i] = BackendResult(ok=False, error=problem)
            else:
                valid.append(i)
        if valid:
            started = time.perf_counter()
            batch = preprocess([requests[i].image for i in valid], self._config)
            stages = torch.tensor([STAGES.index(requests[i].stage) for i in valid], dtype=torch.long)
            preprocess_s = time.perf_counter() - started
            with torch.inference_mode():
                action_logits, target_logits, boxes = self._net(
                    torch.from_numpy(batch).to(self.device), stages.to(self.device)
                )
            actions = action_logits.argmax(dim=1).tolist()
            targets = target_logits.argmax(dim=1).tolist()
            finite = torch.isfinite(action_logits).all(1) & torch.isfinite(target_logits).all(1)
            box_values = boxes.double().cpu().tolist()
            stats = InferenceStats(
                preprocess_s=preprocess_s, prefill_s=time.perf_counter() - started - preprocess_s, forward_passes=1
            )
            for row, i in enumerate(valid):
                box = box_from_centre(*box_values[row]) if bool(finite[row]) else None
                results[i] = _decision(ACTIONS[actions[row]], TARGETS[targets[row]], box, stats)
        return [r if r is not None else BackendResult(ok=False, error="not answered") for r in results]


def _decision(action: Action, target: Target, box: Box | None, stats: InferenceStats) -> BackendResult:
    if box is None:
        return BackendResult(ok=False, error="il-cnn: the network's output is not finite", stats=stats)
    raw = format_decision(target, box, action)
    parsed = parse_decision(raw)
    if not isinstance(parsed, ParsedDecision):  # cannot happen for a box from box_from_centre; never guess
        return BackendResult(ok=False, raw_output=raw, error=f"il-cnn: {parsed.reason}", stats=stats)
    return BackendResult(
        ok=True, target=parsed.target, box=parsed.box, action=parsed.action, raw_output=raw, stats=stats
    )


def _image_problem(image: object) -> str:
    if (
        isinstance(image, np.ndarray)
        and image.dtype == np.uint8
        and image.ndim == 3
        and image.shape[2] == 3
        and image.shape[0] >= 8
        and image.shape[1] >= 8
    ):
        return ""
    return f"expected an H×W×3 uint8 BGR image, got {getattr(image, 'shape', None)}"


__all__ = [
    "CONFIG_FILE",
    "WEIGHTS_FILE",
    "ILCNNBackend",
    "ILCNNConfig",
    "ILNet",
    "box_from_centre",
    "file_digest",
    "preprocess",
]
