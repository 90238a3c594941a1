"""The paper's prompt template T(c_task) (Sec. IV-B): one text per stage, naming the target and the schema.

The exact wording lives here and only here; ``PROMPT_VERSION`` changes whenever a character of it does,
because a LoRA is trained on one wording and the model manifest names the version it expects. The
template depends on the stage's target category alone (I = T(c_task)); the operator's free-text
instruction is not part of the model input.
"""

from __future__ import annotations

from services.domain import Action, Stage, Target

PROMPT_VERSION = "bilivla-prompt-v1"

_TEMPLATE = (
    "You are the navigation policy of a robotic biliary endoscope. "
    "Task: {stage}. Target: {target}.\n"
    "Find the {target} in the endoscopic image and choose the next motion.\n"
    "Answer with one JSON object and nothing else, exactly in this form:\n"
    '{{"target":"{target}","bbox":[x,y,w,h],"action":"<action>"}}\n'
    "bbox: the {target}'s bounding box in normalised image coordinates (origin top-left), "
    "x, y, w, h in [0, 1] with 3 decimals, x+w <= 1, y+h <= 1.\n"
    "action: one of {actions}.\n"
    'If the view shows luminal wall contact, answer target "{wall}", bbox [0.000,0.000,1.000,1.000] '
    'and action "{backward}".'
)


def build_prompt(stage: Stage) -> str:
    """T(c_task) for ``stage``: the user text that goes beside the image."""
    return _TEMPLATE.format(
        stage=stage.label,
        target=stage.target.value,
        actions=", ".join(a.value for a in Action),
        wall=Target.WALL.value,
        backward=Action.BACKWARD.value,
    )
