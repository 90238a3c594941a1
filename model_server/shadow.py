"""Shadow comparison: how a candidate version's decisions agree with the active version's on the same
live requests. The engine adds each batch after the active replies are sent; nothing here is ever
returned to a cart. Agreement is on the action (what would have moved the endoscope), with the
target category and the IoU of the two boxes beside it, and a confusion count per (active, shadow)
action pair for the operator deciding whether to activate.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Sequence

from model_server.backends.base import BackendResult, ModelInfo
from protos import pb
from services.domain import Action
from services.wire import action_to_pb


class ShadowTally:
    def __init__(self, model: ModelInfo) -> None:
        self.model = model
        self._lock = threading.Lock()
        self.compared = self.agreed = self.target_agreed = self.shadow_failures = 0
        self._iou_sum = 0.0
        self._confusion: Counter[tuple[Action, Action]] = Counter()

    def add(self, active: Sequence[BackendResult], shadow: Sequence[BackendResult] | None) -> None:
        """One batch: the active results and the shadow's for the same requests (None: the shadow failed)."""
        with self._lock:
            if shadow is None or len(shadow) != len(active):
                self.shadow_failures += sum(1 for a in active if a.ok)
                return
            for ours, theirs in zip(active, shadow, strict=True):
                if not ours.ok:
                    continue  # nothing to compare against: the cart fell back on this one
                if not theirs.ok or theirs.action is None or theirs.box is None:
                    self.shadow_failures += 1
                    continue
                assert ours.action is not None and ours.box is not None
                self.compared += 1
                self.agreed += ours.action == theirs.action
                self.target_agreed += ours.target == theirs.target
                self._iou_sum += ours.box.iou(theirs.box)
                self._confusion[(ours.action, theirs.action)] += 1

    def report(self) -> pb.ShadowReport:
        with self._lock:
            return pb.ShadowReport(
                shadow=pb.ModelRef(name=self.model.name, version=self.model.version, digest=self.model.digest),
                compared=self.compared,
                agreed=self.agreed,
                target_agreed=self.target_agreed,
                mean_iou=self._iou_sum / self.compared if self.compared else 0.0,
                shadow_failures=self.shadow_failures,
                confusion=[
                    pb.ActionPair(active=action_to_pb(a), shadow=action_to_pb(b), count=n)
                    for (a, b), n in sorted(self._confusion.items())
                ],
            )
