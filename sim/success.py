"""The paper's success criteria per task (Sec. V-A), judged on the phantom's ground truth (``SimTruth``),
for the demo and the evaluation: never seen by the edge or the model server."""

from __future__ import annotations

from protos import pb
from services.domain import Stage


def stage_succeeded(stage: Stage, truth: pb.SimTruth, last_action: int = pb.ACTION_UNSPECIFIED) -> bool:
    """The paper's success criteria per task, on the phantom's ground truth. Calculus localisation
    "aligns the visual axis with the calculus and halts in close proximity": centred and close per
    the ground truth, and the edge has executed the model's stop."""
    if stage is Stage.ENTRY_NAVIGATION:
        return truth.entry_reached
    if stage is Stage.LUMEN_TRAVERSAL:
        return truth.calculus_discovered
    return truth.calculus_centred and last_action == pb.ACTION_STOP
