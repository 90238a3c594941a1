"""Evaluation baselines as backends: the rows that stand beside every evaluated model. Never for a cart.

* ``oracle`` — an **upper bound, evaluation only**: the paper's rule (``services.decision_rule``) on
  the simulator's *ground truth* of the very frame it is asked about, which it fetches from the
  simulator's queryable ``bilivla/sim/<cart>/frame-truth?frame_id=…`` (``apps.sim.SimFrameTruth``,
  in the simulator's process; the Observation's cart and frame id, or its capture time where it has
  no frame id). It looks at no pixel. Where there is no simulator (a real cart), nothing answers
  that key and every request is refused (``ok=False``: the edge's fallback), so it can never drive a
  real endoscope. It shows how far the tasks are solvable through the deployed stack.
* ``always-forward`` — ``forward`` on every frame: the tasks must not be solvable by it.
* ``majority`` — the most frequent action of each task in a dataset's train split (``--model
  DATASET``, a folder of ``bilivla data generate``): what a policy that ignores the image earns.

The constant baselines answer with the stage's target and the centred half-size box.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from model_server.backends.base import Backend, BackendError, BackendRequest, BackendResult, ModelInfo
from services.decision_rule import RuleConfig, decide
from services.domain import Action, Box, Stage

log = logging.getLogger(__name__)

CENTRED_BOX = Box(0.25, 0.25, 0.5, 0.5)


def _info(name: str, content: object) -> ModelInfo:
    digest = hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode()).hexdigest()
    return ModelInfo(name=name, version="1", digest=digest)


class _ConstantBackend(Backend):
    """One fixed action per stage, the stage's target in the centred half-size box."""

    def __init__(self, actions: dict[Stage, Action], name: str) -> None:
        self.actions = actions
        self._info = _info(name, {s.value: a.value for s, a in actions.items()})

    @property
    def model(self) -> ModelInfo:
        return self._info

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        out = []
        for r in requests:
            action = self.actions[r.stage]
            raw = json.dumps({"target": r.stage.target.value, "box": [0.25, 0.25, 0.5, 0.5], "action": action.value})
            out.append(BackendResult(ok=True, target=r.stage.target, box=CENTRED_BOX, action=action, raw_output=raw))
        return out


class AlwaysForwardBackend(_ConstantBackend):
    name = "always-forward"

    def __init__(self) -> None:
        super().__init__(dict.fromkeys(Stage, Action.FORWARD), "always-forward")


class MajorityActionBackend(_ConstantBackend):
    """Each task's most frequent label in ``dataset``'s train split. Raises ``BackendError`` when
    the dataset has no train split or a task has no frames."""

    name = "majority"

    def __init__(self, model_dir: str | Path) -> None:
        dataset = model_dir
        path = Path(dataset) / "train.jsonl"
        if not path.is_file():
            raise BackendError(f"majority: no train split at {path}; give a dataset of `bilivla data generate`")
        counts: dict[Stage, Counter[str]] = {stage: Counter() for stage in Stage}
        with path.open(encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    record = json.loads(line)
                    counts[Stage.parse(record["stage"])][record["action"]] += 1
        missing = [s.value for s, c in counts.items() if not c]
        if missing:
            raise BackendError(f"majority: the train split of {dataset} has no frames of {', '.join(missing)}")
        actions = {stage: Action(c.most_common(1)[0][0]) for stage, c in counts.items()}
        super().__init__(actions, "majority-action")
        self.dataset = str(dataset)
        log.info("majority actions from %s: %s", dataset, {s.value: a.value for s, a in actions.items()})


class OracleBackend(Backend):
    """The paper's rule on the simulator's ground truth of each request's frame (module docstring)."""

    name = "oracle"

    def __init__(self, zenoh: Any = None, timeout_s: float = 0.3, rule: RuleConfig | None = None) -> None:
        self.zenoh_config, self.timeout_s, self.rule = zenoh, timeout_s, rule or RuleConfig()
        self._session: Any = None
        self._info = _info("oracle-ground-truth (evaluation only)", {"rule": self.rule.__repr__()})

    @property
    def model(self) -> ModelInfo:
        return self._info

    def load(self) -> None:
        from services.config import ZenohConfig
        from services.zenoh_session import ZenohConnectError, open_session

        try:
            self._session = open_session(self.zenoh_config or ZenohConfig())
        except ZenohConnectError as exc:
            raise BackendError(f"oracle: cannot reach the simulator's ground truth over Zenoh ({exc})") from exc

    def unload(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    def infer_batch(self, requests: Sequence[BackendRequest]) -> list[BackendResult]:
        return [self._infer(r) for r in requests]

    def _infer(self, request: BackendRequest) -> BackendResult:
        import zenoh

        from protos import pb
        from services import keys
        from services.wire import PB_TO_TARGET, box_from_pb

        if self._session is None:
            return BackendResult(ok=False, error="oracle: not loaded")
        if not request.cart_id:
            return BackendResult(ok=False, error="oracle: the request names no cart (no simulator to ask)")
        # The frame's id in the simulator's ring (the Observation's frame_id); its capture stamp otherwise.
        which = (
            {"frame_id": str(request.frame_id)} if request.frame_id else {"capture_ns": str(request.capture_mono_ns)}
        )
        selector = zenoh.Selector(keys.sim_frame_truth(request.cart_id), zenoh.Parameters(which))
        truth, why = None, "no reply (not a simulated cart?)"
        # Asked again while the budget lasts: measured at load 10, the first query of a trial (the
        # queryable just declared) went unanswered and its fallback retreat cost the trial.
        deadline = time.monotonic() + self.timeout_s
        while truth is None and time.monotonic() < deadline:
            for reply in self._session.get(selector, timeout=max(0.01, deadline - time.monotonic())):
                if reply.ok is not None:
                    truth = pb.SimTruth.FromString(reply.ok.payload.to_bytes())
                    break
                why = reply.err.payload.to_string() if reply.err is not None else why
            if truth is None:
                time.sleep(0.02)
        if truth is None:
            return BackendResult(ok=False, error=f"oracle: no ground truth for this frame: {why}")
        boxes = {PB_TO_TARGET[b.target]: box_from_pb(b.bbox) for b in truth.boxes if b.target in PB_TO_TARGET}
        height, width = request.image.shape[:2]
        decision = decide(
            request.stage,
            boxes.get(request.stage.target),
            wall_contact=truth.wall_contact,
            width=width,
            height=height,
            config=self.rule,
        )
        b = decision.box
        raw = json.dumps(
            {"target": decision.target.value, "box": [b.x, b.y, b.w, b.h], "action": decision.action.value}
        )
        return BackendResult(ok=True, target=decision.target, box=b, action=decision.action, raw_output=raw)


__all__ = ["AlwaysForwardBackend", "MajorityActionBackend", "OracleBackend"]
