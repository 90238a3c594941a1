"""The expert labeller: the paper's labelling rule (Sec. III-B, eq. 3 and 6) on the phantom's ground truth.

A frame of BiliVLA-Motion carries (target, box, action). Here they come from the simulator's true
boxes and wall-contact flag through ``services.decision_rule.decide``, the one implementation of the
rule (the reference backend uses it too), so labels and baseline cannot drift apart:

* wall contact → target ``wall``, box (0, 0, 1, 1), ``backward`` (eq. 6);
* calculus localisation, calculus centred in the 44 px focus region and close → ``stop``;
* target centre within 44 px of the image centre → ``forward``;
* otherwise the bend of eq. 3's argmin (``decision_rule.best_bend``);
* the stage's target not visible (and no wall contact) → the whole image and ``backward``. The paper
  does not label this case; it is ``decision_rule``'s choice, kept so the labels match what the edge
  expects of a model that cannot ground its target.

Nothing of the rule is re-implemented here: the labeller only chooses the stage's true box and the
resolution the focus radius is measured at (the paper's 640×480).
"""

from __future__ import annotations

from services.decision_rule import RuleConfig, decide
from services.domain import Action, Box, Stage, Target
from sim.phantom import GroundTruth

# The paper's image resolution (Sec. III-A); the 44 px focus radius is measured at it.
IMAGE_WIDTH = 640
IMAGE_HEIGHT = 480


def label(
    truth: GroundTruth,
    stage: Stage,
    *,
    rule: RuleConfig | None = None,
    width: int = IMAGE_WIDTH,
    height: int = IMAGE_HEIGHT,
) -> tuple[Target, Box, Action]:
    """The expert's (target, box, action) for a view with ground truth ``truth`` in ``stage``."""
    decision = decide(
        stage,
        truth.box(stage.target),
        wall_contact=truth.wall_contact,
        width=width,
        height=height,
        config=rule or RuleConfig(),
    )
    return decision.target, decision.box, decision.action


__all__ = ["IMAGE_HEIGHT", "IMAGE_WIDTH", "label"]
