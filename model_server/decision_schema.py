"""The model's output schema: one compact JSON object, formatted and parsed in exactly one way.

Canonical text (no spaces, keys in this order, every box value with three decimals)::

    {"target":"papilla","bbox":[0.412,0.305,0.180,0.240],"action":"left-up"}

``format_decision`` writes it (serving and, later, training targets use the same function);
``parse_decision`` accepts exactly that form and nothing else: an unknown target or action, a value
out of [0, 1], a box leaving the image (x + w > 1, y + h > 1), an empty box, another precision, a space,
an extra key — each is a ``FormatFailure`` with the reason, never a guess. The paper's wall-contact
label (target ``wall``, box (0, 0, 1, 1), ``backward``) is an ordinary decision of this schema.

``DecisionGrammar`` is the same language as a character-level automaton for constrained decoding: at
every prefix it knows which characters may follow, so a decoder forces the fixed scaffold and lets the
model choose only the target, the four bounded numbers and the action. ``regex()`` writes the language
as a regular expression for a token-level matcher (``model_server/grammar.py``), exact except for the
two bounds that depend on an earlier number (w ≤ 1 − x, h ≤ 1 − y): ``bounded(state)`` says where the
automaton must still filter what the expression admits.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from services.domain import Action, Box, Target

DECIMALS = 3
SCALE = 10**DECIMALS  # box values are integers in milli-units of the image side

_CANONICAL = re.compile(r'\{"target":"([^"]*)","bbox":\[([^\],]*),([^\],]*),([^\],]*),([^\],]*)\],"action":"([^"]*)"\}')
_NUMBER = re.compile(r"[01]\.\d{" + str(DECIMALS) + "}")


@dataclass(frozen=True, slots=True)
class ParsedDecision:
    target: Target
    box: Box
    action: Action


@dataclass(frozen=True, slots=True)
class FormatFailure:
    """The text is not a decision; ``reason`` says why (counted and sent to the edge as such)."""

    reason: str


def _milli(value: float) -> int:
    return round(value * SCALE)


def quantize_box(box: Box) -> tuple[int, int, int, int]:
    """The box in milli-units as the schema writes it; raises ``ValueError`` if it is not expressible."""
    x, y, w, h = (_milli(v) for v in (box.x, box.y, box.w, box.h))
    # Rounding may push the far edge one unit past the image border: shrink, never move the box.
    w, h = min(w, SCALE - x), min(h, SCALE - y)
    if not (0 <= x < SCALE and 0 <= y < SCALE and w > 0 and h > 0):
        raise ValueError(f"box {box} is not expressible at {DECIMALS} decimals inside the image")
    return x, y, w, h


def format_decision(target: Target | str, box: Box, action: Action | str) -> str:
    """The canonical text of a decision; raises ``ValueError`` for an unknown target/action or bad box."""
    target, action = Target(target), Action(action)
    values = ",".join(f"{v / SCALE:.{DECIMALS}f}" for v in quantize_box(box))
    return f'{{"target":"{target.value}","bbox":[{values}],"action":"{action.value}"}}'


def parse_decision(text: str) -> ParsedDecision | FormatFailure:
    """Parse the canonical text strictly; anything else is a ``FormatFailure`` with its reason."""
    match = _CANONICAL.fullmatch(text)
    if match is None:
        return FormatFailure(_shape_reason(text))
    target_text, *number_texts, action_text = match.groups()
    try:
        target = Target(target_text)
    except ValueError:
        return FormatFailure(f"unknown target {target_text!r} (known: {', '.join(t.value for t in Target)})")
    try:
        action = Action(action_text)
    except ValueError:
        return FormatFailure(f"unknown action {action_text!r} (known: {', '.join(a.value for a in Action)})")
    values: list[int] = []
    for name, number in zip("xywh", number_texts, strict=True):
        if not _NUMBER.fullmatch(number):
            return FormatFailure(f"bbox {name}={number!r} is not a number in [0, 1] with {DECIMALS} decimals")
        value = int(number.replace(".", ""))
        if value > SCALE:
            return FormatFailure(f"bbox {name}={number} is above 1")
        values.append(value)
    x, y, w, h = values
    if w == 0 or h == 0:
        return FormatFailure(f"bbox is empty (w={w / SCALE}, h={h / SCALE})")
    if x + w > SCALE or y + h > SCALE:
        return FormatFailure("bbox leaves the image (x + w or y + h above 1)")
    box = Box(x / SCALE, y / SCALE, w / SCALE, h / SCALE)
    return ParsedDecision(target=target, box=box, action=action)


def _shape_reason(text: str) -> str:
    if not text.strip():
        return "empty output"
    if text != text.strip():
        return "whitespace around the object"
    if not text.startswith('{"target":"'):
        return 'does not start with {"target":"'
    if not text.endswith('"}'):
        return "truncated or trailing text after the object"
    return 'not the schema {"target":"…","bbox":[x,y,w,h],"action":"…"} (keys, order, spacing, four values)'


# --- the same language as an automaton, for constrained decoding --------------------------------


@dataclass(frozen=True, slots=True)
class _Literal:
    text: str


@dataclass(frozen=True, slots=True)
class _Choice:
    options: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class _Number:
    """``d.ddd`` in milli-units within [minimum, SCALE - reserve - values[offset_of]]."""

    minimum: int
    reserve: int  # room left for what follows (x < 1 so that w > 0 fits)
    offset_of: int | None  # index of an earlier number this one is bounded by (x for w, y for h)


@dataclass(frozen=True, slots=True)
class GrammarState:
    """Where a prefix stands in the grammar; hashable, so a decoder can cache token masks per state."""

    segment: int
    partial: str
    values: tuple[int, ...]


class DecisionGrammar:
    """Character-level automaton of the canonical decision text."""

    def __init__(self, targets: Sequence[Target] = tuple(Target), actions: Sequence[Action] = tuple(Action)) -> None:
        self.segments: tuple[_Literal | _Choice | _Number, ...] = (
            _Literal('{"target":"'),
            _Choice(tuple(t.value for t in targets)),
            _Literal('","bbox":['),
            _Number(0, 1, None),
            _Literal(","),
            _Number(0, 1, None),
            _Literal(","),
            _Number(1, 0, 0),
            _Literal(","),
            _Number(1, 0, 1),
            _Literal('],"action":"'),
            _Choice(tuple(a.value for a in actions)),
            _Literal('"}'),
        )
        chars = {c for s in self.segments if isinstance(s, _Literal) for c in s.text}
        chars |= {c for s in self.segments if isinstance(s, _Choice) for o in s.options for c in o}
        self.alphabet = "".join(sorted(chars | set("0123456789.")))
        self.start = GrammarState(0, "", ())

    def is_complete(self, state: GrammarState) -> bool:
        return state.segment == len(self.segments)

    def advance(self, state: GrammarState | None, text: str) -> GrammarState | None:
        """The state after ``text``, or None if ``text`` cannot continue a decision from ``state``."""
        for char in text:
            if state is None:
                return None
            state = self._advance_char(state, char)
        return state

    def forced_text(self, state: GrammarState) -> str:
        """The longest run of characters that is the only way on from ``state`` (the scaffold, and the
        digits a number's bounds leave no choice about)."""
        return self.forced_run(state)[0]

    def forced_run(self, state: GrammarState) -> tuple[str, GrammarState]:
        """``forced_text(state)`` and the state after it (``advance(state, text)``, without the walk)."""
        run: list[str] = []
        while not self.is_complete(state):
            segment = self.segments[state.segment]
            if isinstance(segment, _Choice) and [o for o in segment.options if o.startswith(state.partial)] == [
                state.partial
            ]:  # the only option is complete: what follows is the next segment's
                state = GrammarState(state.segment + 1, "", state.values)
                continue
            forced = self._forced_in_segment(state)
            if not forced:
                break
            run.append(forced)
            state = self._jump(state, segment, state.partial + forced)
        return "".join(run), state

    @staticmethod
    def _jump(state: GrammarState, segment: _Literal | _Choice | _Number, partial: str) -> GrammarState:
        """The state once ``partial`` (forced, so in the language) stands in ``state``'s segment."""
        if isinstance(segment, _Literal):
            return GrammarState(state.segment + 1, "", state.values)  # forced text ends the literal
        if isinstance(segment, _Number) and len(partial) == DECIMALS + 2:  # "d.ddd": the number is complete
            return GrammarState(state.segment + 1, "", (*state.values, int(partial.replace(".", ""))))
        return GrammarState(state.segment, partial, state.values)

    def _forced_in_segment(self, state: GrammarState) -> str:
        """What is forced from ``state`` up to the end of its segment ("" where a choice comes first)."""
        segment = self.segments[state.segment]
        if isinstance(segment, _Literal):
            return segment.text[len(state.partial) :]
        if isinstance(segment, _Choice):
            options = [o for o in segment.options if o.startswith(state.partial)]
            if state.partial in options and len(options) > 1:
                return ""  # complete here or longer: a choice ("left" or "left-up")
            common = options[0]
            for option in options[1:]:
                while not option.startswith(common):
                    common = common[:-1]
            return common[len(state.partial) :]
        low, high = self.number_range(state)
        width = DECIMALS + 1
        digits = state.partial.replace(".", "")
        low, high = max(low, int(digits.ljust(width, "0"))), min(high, int(digits.ljust(width, "9")))
        if low > high:
            return ""
        first, last = f"{low:0{width}d}", f"{high:0{width}d}"
        shared = 0
        while shared < width and first[shared] == last[shared]:
            shared += 1
        # The point always follows the whole digit: once that is fixed, so is the point.
        written = f"{first[0]}.{first[1:shared]}" if shared else ""
        return written[len(state.partial) :]

    def number_range(self, state: GrammarState) -> tuple[int, int]:
        """The bounds (milli-units) of the number segment ``state`` stands in."""
        segment = self.segments[state.segment]
        assert isinstance(segment, _Number)
        offset = state.values[segment.offset_of] if segment.offset_of is not None else 0
        return segment.minimum, SCALE - segment.reserve - offset

    def next_digits(self, state: GrammarState) -> range:
        """The digits that may come next in the number ``state`` stands in (empty where the point comes).
        Equal to trying each digit with ``advance``, in a few integer operations."""
        if len(state.partial) == 1:
            return range(0)
        low, high = self.number_range(state)
        digits = state.partial.replace(".", "")
        scale = 10 ** (DECIMALS - len(digits))  # the weight of the next digit
        shift = int(digits or "0") * 10
        return range(max(0, low // scale - shift), min(9 if digits else 1, high // scale - shift) + 1)

    def in_number(self, state: GrammarState) -> bool:
        return not self.is_complete(state) and isinstance(self.segments[state.segment], _Number)

    def bounded(self, state: GrammarState) -> bool:
        """Whether ``state`` is in a number bounded by an earlier one (w by x, h by y): there ``regex()``
        admits digits the language does not, and a decoder filters them through ``advance``."""
        if self.is_complete(state):
            return False
        segment = self.segments[state.segment]
        return isinstance(segment, _Number) and segment.offset_of is not None

    def regex(self) -> str:
        """The language as a regular expression, each number within its own fixed bounds only."""
        parts: list[str] = []
        for segment in self.segments:
            if isinstance(segment, _Literal):
                parts.append(re.escape(segment.text))
            elif isinstance(segment, _Choice):
                parts.append("(" + "|".join(re.escape(o) for o in segment.options) + ")")
            else:
                parts.append(_number_regex(segment.minimum, SCALE - segment.reserve))
        return "".join(parts)

    def _advance_char(self, state: GrammarState, char: str) -> GrammarState | None:
        if self.is_complete(state):
            return None
        segment = self.segments[state.segment]
        partial = state.partial + char
        if isinstance(segment, _Literal):
            if not segment.text.startswith(partial):
                return None
            if partial == segment.text:
                return GrammarState(state.segment + 1, "", state.values)
            return GrammarState(state.segment, partial, state.values)
        if isinstance(segment, _Choice):
            if any(o.startswith(partial) for o in segment.options):
                return GrammarState(state.segment, partial, state.values)
            if state.partial in segment.options:  # the option ended; the char belongs to what follows
                return self._advance_char(GrammarState(state.segment + 1, "", state.values), char)
            return None
        return self._advance_number(segment, state, partial)

    def _advance_number(self, segment: _Number, state: GrammarState, partial: str) -> GrammarState | None:
        if not _NUMBER_PREFIX.fullmatch(partial):
            return None
        maximum = SCALE - segment.reserve - (state.values[segment.offset_of] if segment.offset_of is not None else 0)
        digits = partial.replace(".", "")
        width = DECIMALS + 1
        low, high = int(digits.ljust(width, "0")), int(digits.ljust(width, "9"))
        if max(low, segment.minimum) > min(high, maximum):
            return None
        if len(digits) == width:
            return GrammarState(state.segment + 1, "", (*state.values, low))
        return GrammarState(state.segment, partial, state.values)


_NUMBER_PREFIX = re.compile(r"[01](\.\d{0," + str(DECIMALS) + "})?")


def _digits_regex(low: int, high: int, width: int) -> str:
    """A regular expression for the ``width``-digit zero-padded integers in [low, high] (low ≤ high)."""
    if width == 0:
        return ""
    step = 10 ** (width - 1)
    branches: list[tuple[int, int, str]] = []  # (first digit, last digit, the rest), merged where equal
    for digit in range(low // step, high // step + 1):
        rest_low, rest_high = max(low - digit * step, 0), min(high - digit * step, step - 1)
        rest = "[0-9]" * (width - 1) if (rest_low, rest_high) == (0, step - 1) else None
        rest = rest if rest is not None else _digits_regex(rest_low, rest_high, width - 1)
        if branches and branches[-1][2] == rest and branches[-1][1] == digit - 1:
            branches[-1] = (branches[-1][0], digit, rest)
        else:
            branches.append((digit, digit, rest))
    alternatives = [(str(a) if a == b else f"[{a}-{b}]") + rest for a, b, rest in branches]
    return alternatives[0] if len(alternatives) == 1 else "(" + "|".join(alternatives) + ")"


def _number_regex(low: int, high: int) -> str:
    """``d.ddd`` for the milli-unit values in [low, high]."""
    alternatives = []
    for whole in range(low // SCALE, high // SCALE + 1):
        frac_low, frac_high = max(low - whole * SCALE, 0), min(high - whole * SCALE, SCALE - 1)
        alternatives.append(f"{whole}\\." + _digits_regex(frac_low, frac_high, DECIMALS))
    return alternatives[0] if len(alternatives) == 1 else "(" + "|".join(alternatives) + ")"
