"""The backend interface: a batch of (image, stage, instruction) in, one result per request out.

A backend never raises for one bad request: it returns ``BackendResult(ok=False, …)`` (a format
failure, counted and sent to the edge as such). It raises ``BackendError`` only when it cannot serve
at all (weights missing, device lost). Backends are named in ``BACKENDS`` as ``module:Class`` and
imported only when chosen, so the server without the VLA stack never imports torch.
"""

from __future__ import annotations

import difflib
import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from services.domain import Action, Box, Stage, Target


class BackendError(RuntimeError):
    """The backend cannot serve (not loaded, weights missing, device lost)."""


@dataclass(frozen=True, slots=True)
class ModelInfo:
    name: str
    version: str
    digest: str


@dataclass(frozen=True, slots=True)
class Sampling:
    """How a backend that generates tokens chooses among those the grammar allows: greedy (temperature
    0, what every cart gets) or sampled from the softmax at ``temperature`` within ``top_p``, reproducibly
    when ``seed`` is given."""

    temperature: float = 0.0
    top_p: float = 1.0
    seed: int | None = None

    @property
    def greedy(self) -> bool:
        return self.temperature == 0.0


GREEDY = Sampling()


@dataclass(frozen=True, slots=True)
class BackendRequest:
    image: np.ndarray  # H×W×3 uint8 BGR, as decoded from the edge's JPEG
    stage: Stage
    instruction: str
    sampling: Sampling = GREEDY
    # At most this many completion tokens (the forced prefix counts); None: the backend's own bound.
    max_tokens: int | None = None
    # Called with each new piece of the completion's text as the decoder produces it (HTTP streaming), from
    # the thread running the batch; the pieces add up to ``raw_output``. A backend that generates no tokens
    # never calls it (its whole text comes with the result).
    on_text: Callable[[str], None] | None = None
    # Which cart sent it, when and which camera frame it was (the Observation's): no model reads them;
    # the evaluation's oracle asks the simulator for that frame's ground truth with them.
    cart_id: str = ""
    capture_mono_ns: int = 0
    frame_id: int = 0


@dataclass(frozen=True, slots=True)
class InferenceStats:
    """What one request cost inside the backend. Times and forward passes are its batch's (shared by
    the batch's requests); token counts are the request's own. A backend without a model leaves the
    defaults: its whole time is the engine's ``inference_s``."""

    preprocess_s: float = 0.0  # image processor and tokenizer
    prefill_s: float = 0.0  # the prompt's forward pass: vision encoder and prefill; ends at the first token
    decode_s: float = 0.0  # every forward pass after the prefill
    forward_passes: int = 0
    prompt_tokens: int = 0
    generated_tokens: int = 0


@dataclass(frozen=True, slots=True)
class BackendResult:
    ok: bool
    target: Target | None = None
    box: Box | None = None
    action: Action | None = None
    raw_output: str = ""
    error: str = ""
    stats: InferenceStats = InferenceStats()
    cut: bool = False  # stopped at the request's max_tokens before the decision was complete
    # The completion's token ids (the forced prefix first) of a backend that generates tokens: what
    # training's GRPO scores the sample by. Never sent to a cart.
    tokens: tuple[int, ...] = ()


# The start of a BackendResult.error for a request cut at its max_tokens (finish_reason "length").
CUT_AT_MAX_TOKENS = "cut at max_tokens"


class Backend(ABC):
    """A model that answers observations with decisions."""

    name: str = "backend"
    # Whether the backend decodes tokens: only then can it sample (``Sampling``) or stop at ``max_tokens``.
    generates_tokens: bool = False

    @property
    @abstractmethod
    def model(self) -> ModelInfo:
        """Name, version and digest of what is loaded; named in every Decision."""

    def load(self) -> None:  # noqa: B027 - optional hook
        """Load weights; raises ``BackendError``."""

    @abstractmethod
    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        """One result per request, in order."""

    def warm_up(self, decisions: int = 3) -> None:
        """Serve ``decisions`` synthetic 640×480 frames, one stage after another, so the first operator's
        frame does not pay for lazy initialisation (kernels, caches). Raises ``BackendError`` if the
        backend cannot answer."""
        frame = np.zeros((480, 640, 3), dtype=np.uint8)
        frame[120:360, 160:480] = 96  # not a blank image: some processors special-case constant input
        stages = list(Stage)
        for index in range(decisions):
            stage = stages[index % len(stages)]
            try:
                results = self.infer_batch([BackendRequest(frame, stage, stage.instruction)])
            except BackendError:
                raise
            except Exception as exc:
                raise BackendError(f"warm-up on a {stage.value} frame failed: {exc}") from exc
            if len(results) != 1:
                raise BackendError(f"warm-up on a {stage.value} frame returned {len(results)} results, not 1")

    def unload(self) -> None:  # noqa: B027 - optional hook
        """Free what ``load`` took (device memory); the backend is not used afterwards."""


@dataclass(frozen=True, slots=True)
class BackendSpec:
    """A backend in the registry: where its class is (imported lazily) and what it needs."""

    # "module:Class".
    target: str
    # Whether it serves files (a model directory or a registry version's); the reference baseline does not.
    needs_model: bool = True
    # Which of the server's model settings its constructor takes (model_dir, adapter_dir, device, dtype).
    options: tuple[str, ...] = ()
    # How reports and tables name it; empty: its registry name.
    label: str = ""
    # Whether its versions are LoRA adapters on a base that the model host's BasePool holds once for all.
    shares_base: bool = False


# The one place that names the backends: the config, the registry, the CLI and the reports ask it.
BACKENDS: dict[str, BackendSpec] = {
    "reference": BackendSpec(
        "model_server.backends.reference:ReferenceBackend",
        needs_model=False,
        label="reference (classical baseline, not BiliVLA)",
    ),
    "qwen-vl": BackendSpec(
        "model_server.backends.qwen_vl:QwenVLBackend",
        options=("model_dir", "adapter_dir", "device", "dtype"),
        shares_base=True,
    ),
    "il-cnn": BackendSpec("model_server.backends.il_cnn:ILCNNBackend", options=("model_dir", "device")),
    # Evaluation baselines (model_server.backends.baselines): never for a real cart.
    "oracle": BackendSpec(
        "model_server.backends.baselines:OracleBackend",
        needs_model=False,
        options=("zenoh",),
        label="oracle (ground truth + the paper's rule; upper bound, evaluation only)",
    ),
    "always-forward": BackendSpec(
        "model_server.backends.baselines:AlwaysForwardBackend", needs_model=False, label="always-forward (baseline)"
    ),
    # Its "model" is the dataset whose train split it counts actions in.
    "majority": BackendSpec(
        "model_server.backends.baselines:MajorityActionBackend",
        options=("model_dir",),
        label="majority action (baseline)",
    ),
}
# Baselines that stand beside every evaluation (evaluation.report), in the order of its table.
BASELINES: tuple[str, ...] = ("oracle", "always-forward", "majority")


def backend_spec(name: str) -> BackendSpec:
    """The registry's entry for ``name``; ``BackendError`` (with "did you mean") for an unknown one."""
    spec = BACKENDS.get(name)
    if spec is None:
        close = difflib.get_close_matches(name, list(BACKENDS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise BackendError(f"unknown backend {name!r} (known: {', '.join(sorted(BACKENDS))}).{hint}")
    return spec


def backend_label(name: str) -> str:
    """How reports name the backend ``name`` (an unknown name as it is)."""
    spec = BACKENDS.get(name)
    return spec.label or name if spec is not None else name


def create_backend(name: str, **kwargs: object) -> Backend:
    """Instantiate the backend registered under ``name`` (imported lazily)."""
    module, _, cls = backend_spec(name).target.partition(":")
    backend: Backend = getattr(importlib.import_module(module), cls)(**kwargs)
    return backend
