"""Domain vocabulary: the paper's actions, stages and targets, and the edge's modes.

Python enums are what the code speaks; ``services.wire`` maps them to the protobuf enums of the
wire contract in one place. The string values are the spellings of the paper and of the model's
output schema (``"left-up"``, ``"papilla"`` …).
"""

from __future__ import annotations

import difflib
import enum
from dataclasses import dataclass


class Action(enum.StrEnum):
    """The eleven motion primitives of the paper (eq. 1)."""

    LEFT_UP = "left-up"
    LEFT_DOWN = "left-down"
    RIGHT_UP = "right-up"
    RIGHT_DOWN = "right-down"
    LEFT = "left"
    RIGHT = "right"
    UP = "up"
    DOWN = "down"
    FORWARD = "forward"
    BACKWARD = "backward"
    STOP = "stop"

    @property
    def bend_direction(self) -> tuple[int, int]:
        """Unit bending direction in image coordinates (x right, y down); (0, 0) for axial actions."""
        return _BEND_DIRECTIONS[self]


_BEND_DIRECTIONS: dict[Action, tuple[int, int]] = {
    Action.LEFT_UP: (-1, -1),
    Action.LEFT_DOWN: (-1, 1),
    Action.RIGHT_UP: (1, -1),
    Action.RIGHT_DOWN: (1, 1),
    Action.LEFT: (-1, 0),
    Action.RIGHT: (1, 0),
    Action.UP: (0, -1),
    Action.DOWN: (0, 1),
    Action.FORWARD: (0, 0),
    Action.BACKWARD: (0, 0),
    Action.STOP: (0, 0),
}

BEND_ACTIONS: tuple[Action, ...] = tuple(a for a in Action if a.bend_direction != (0, 0))


class Target(enum.StrEnum):
    """Target categories a decision grounds; ``WALL`` is the paper's wall-contact label."""

    PAPILLA = "papilla"
    LUMEN = "lumen"
    CALCULUS = "calculus"
    WALL = "wall"


class Stage(enum.StrEnum):
    """The three ERCP subtasks (paper Sec. V-A)."""

    ENTRY_NAVIGATION = "entry"
    LUMEN_TRAVERSAL = "lumen"
    CALCULUS_LOCALISATION = "calculus"

    @property
    def target(self) -> Target:
        return _STAGE_TARGETS[self]

    @property
    def label(self) -> str:
        return _STAGE_TITLES[self]

    @property
    def instruction(self) -> str:
        """The operator's standard instruction for the stage (sent when a StageCommand has none)."""
        return _STAGE_INSTRUCTIONS[self]

    @classmethod
    def parse(cls, text: str) -> Stage:
        """Parse ``entry`` / ``lumen`` / ``calculus`` (or the long names); suggest on a typo."""
        key = text.strip().lower().replace("_", "-").replace(" ", "-")
        aliases = {s.value: s for s in cls} | {
            "entry-navigation": cls.ENTRY_NAVIGATION,
            "lumen-traversal": cls.LUMEN_TRAVERSAL,
            "calculus-localisation": cls.CALCULUS_LOCALISATION,
            "calculus-localization": cls.CALCULUS_LOCALISATION,
        }
        if key in aliases:
            return aliases[key]
        close = difflib.get_close_matches(key, list(aliases), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown stage {text!r}: expected entry, lumen or calculus.{hint}")


_STAGE_TARGETS = {
    Stage.ENTRY_NAVIGATION: Target.PAPILLA,
    Stage.LUMEN_TRAVERSAL: Target.LUMEN,
    Stage.CALCULUS_LOCALISATION: Target.CALCULUS,
}
_STAGE_INSTRUCTIONS = {
    Stage.ENTRY_NAVIGATION: "Align the view with the duodenal papilla and advance to the papillary orifice.",
    Stage.LUMEN_TRAVERSAL: "Advance along the bile duct lumen, keeping it centred, until the calculus is found.",
    Stage.CALCULUS_LOCALISATION: "Centre the calculus in the view and stop close to it.",
}
_STAGE_TITLES = {
    Stage.ENTRY_NAVIGATION: "entry navigation",
    Stage.LUMEN_TRAVERSAL: "lumen traversal",
    Stage.CALCULUS_LOCALISATION: "calculus localisation",
}


class Mode(enum.StrEnum):
    """Modes of the edge's safety supervisor (DESIGN §4)."""

    IDLE = "idle"
    AUTONOMOUS = "autonomous"
    PAUSED = "paused"
    FALLBACK = "fallback"
    FAULT = "fault"
    ESTOP = "estop"

    @property
    def moves(self) -> bool:
        """Whether the cart moves under the model in this mode: the only modes in which an event may
        produce a move, and the modes that guard a model activation."""
        return self in (Mode.AUTONOMOUS, Mode.FALLBACK)


class FallbackReason(enum.StrEnum):
    """Why the supervisor overrode or replaced the model's action."""

    DEADLINE_MISS = "deadline_miss"
    NO_SERVER = "no_server"
    MALFORMED = "malformed"
    STALE = "stale"
    WRONG_EPOCH = "wrong_epoch"
    FORMAT_FAILURE = "format_failure"
    SERVER_ERROR = "server_error"
    UNACCEPTED_MODEL = "unaccepted_model"  # a valid decision from a model version the cart does not accept
    # A reply not signed by a pinned model server's key, or signed for another frame than the one sent.
    UNAUTHENTICATED = "unauthenticated"
    # Two different valid decisions for one request: the edge cannot know which to trust.
    CONFLICTING_REPLIES = "conflicting_replies"
    WALL_CONTACT_MODEL = "wall_contact_model"
    WALL_CONTACT_LOCAL = "wall_contact_local"
    WALL_CONTACT_LIMIT = "wall_contact_limit"  # too many wall contacts in one stage: a latched fault
    CAMERA_STALE = "camera_stale"
    EXHAUSTED = "exhausted"
    DRIVE_FAULT = "drive_fault"

    @property
    def is_request_failure(self) -> bool:
        """Whether only a model request can end with this reason (the command answering it is that
        request's step): no valid decision by the deadline, for whatever cause."""
        return self in _REQUEST_FAILURES

    @property
    def is_wall_contact(self) -> bool:
        """Whether this is a retreat from a wall contact (the model's label or the local detector): the
        retreats bounded per stage by supervisor.max_wall_contacts_per_stage."""
        return self in (FallbackReason.WALL_CONTACT_MODEL, FallbackReason.WALL_CONTACT_LOCAL)


_REQUEST_FAILURES = frozenset(
    {
        FallbackReason.DEADLINE_MISS,
        FallbackReason.NO_SERVER,
        FallbackReason.MALFORMED,
        FallbackReason.STALE,
        FallbackReason.WRONG_EPOCH,
        FallbackReason.FORMAT_FAILURE,
        FallbackReason.SERVER_ERROR,
        FallbackReason.UNACCEPTED_MODEL,
        FallbackReason.UNAUTHENTICATED,
        FallbackReason.CONFLICTING_REPLIES,
    }
)


class ControlCommand(enum.StrEnum):
    ENABLE = "enable"
    PAUSE = "pause"
    RESUME = "resume"
    ESTOP = "estop"
    RESET = "reset"

    @property
    def leads_to(self) -> Mode:
        """The mode the supervisor is in once it has carried the command out (when it is not refused)."""
        return {
            ControlCommand.ENABLE: Mode.AUTONOMOUS,
            ControlCommand.PAUSE: Mode.PAUSED,
            ControlCommand.RESUME: Mode.AUTONOMOUS,
            ControlCommand.ESTOP: Mode.ESTOP,
            ControlCommand.RESET: Mode.IDLE,
        }[self]


@dataclass(frozen=True, slots=True)
class Box:
    """Normalised box ``[x, y, w, h]``, origin top-left, every value in [0, 1]."""

    x: float
    y: float
    w: float
    h: float

    @property
    def centre(self) -> tuple[float, float]:
        return (self.x + self.w / 2.0, self.y + self.h / 2.0)

    @property
    def area(self) -> float:
        return max(0.0, self.w) * max(0.0, self.h)

    def is_valid(self) -> bool:
        return (
            all(0.0 <= v <= 1.0 for v in (self.x, self.y, self.w, self.h))
            and self.w > 0.0
            and self.h > 0.0
            and self.x + self.w <= 1.0 + 1e-6
            and self.y + self.h <= 1.0 + 1e-6
        )

    def iou(self, other: Box) -> float:
        ix = max(0.0, min(self.x + self.w, other.x + other.w) - max(self.x, other.x))
        iy = max(0.0, min(self.y + self.h, other.y + other.h) - max(self.y, other.y))
        inter = ix * iy
        union = self.area + other.area - inter
        return inter / union if union > 0 else 0.0


WHOLE_IMAGE = Box(0.0, 0.0, 1.0, 1.0)
"""The paper's wall-contact box b^s = (0, 0, 1, 1)."""


@dataclass(frozen=True, slots=True)
class Joints:
    """A point of the paper's three-angle actuation space θ = (θx, θy, θz), radians.

    θx and θy are the bend X / bend Y knob motor angles; θz is the insertion roller angle
    (roller A turns by +θz, roller B by −θz).
    """

    theta_x: float = 0.0
    theta_y: float = 0.0
    theta_z: float = 0.0

    def __add__(self, other: Joints) -> Joints:
        return Joints(self.theta_x + other.theta_x, self.theta_y + other.theta_y, self.theta_z + other.theta_z)

    def __sub__(self, other: Joints) -> Joints:
        return Joints(self.theta_x - other.theta_x, self.theta_y - other.theta_y, self.theta_z - other.theta_z)

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.theta_x, self.theta_y, self.theta_z)
