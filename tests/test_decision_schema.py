"""The decision schema: canonical text round-trips, everything else is a FormatFailure with a reason."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from model_server.decision_schema import (
    DecisionGrammar,
    FormatFailure,
    ParsedDecision,
    format_decision,
    parse_decision,
)
from services.domain import Action, Box, Target


@pytest.mark.parametrize("target", list(Target))
@pytest.mark.parametrize("action", list(Action))
def test_round_trip_every_target_and_action(target: Target, action: Action) -> None:
    box = Box(0.125, 0.25, 0.5, 0.375)
    assert parse_decision(format_decision(target, box, action)) == ParsedDecision(target, box, action)


def test_wall_contact_label() -> None:
    text = format_decision(Target.WALL, Box(0.0, 0.0, 1.0, 1.0), Action.BACKWARD)
    assert text == '{"target":"wall","bbox":[0.000,0.000,1.000,1.000],"action":"backward"}'
    assert parse_decision(text) == ParsedDecision(Target.WALL, Box(0.0, 0.0, 1.0, 1.0), Action.BACKWARD)


GOOD = '{"target":"papilla","bbox":[0.100,0.200,0.300,0.400],"action":"left-up"}'
MALFORMED = [
    ("", "empty"),
    (" " + GOOD, "whitespace"),
    (GOOD[:-2], "truncated"),
    (GOOD + "x", "truncated or trailing"),
    ('{"target": "papilla","bbox":[0.100,0.200,0.300,0.400],"action":"left-up"}', "does not start"),
    ('{"target":"papilla","bbox":[0.100, 0.200,0.300,0.400],"action":"left-up"}', "3 decimals"),
    ('{"target":"papilla","action":"left-up","bbox":[0.100,0.200,0.300,0.400]}', "truncated"),
    ('{"target":"papilla","bbox":[0.100,0.200,0.300],"action":"left-up"}', "not the schema"),
    ('{"target":"duct","bbox":[0.100,0.200,0.300,0.400],"action":"left-up"}', "unknown target"),
    ('{"target":"papilla","bbox":[0.100,0.200,0.300,0.400],"action":"spin"}', "unknown action"),
    ('{"target":"papilla","bbox":[0.1,0.200,0.300,0.400],"action":"left-up"}', "3 decimals"),
    ('{"target":"papilla","bbox":[-0.100,0.200,0.300,0.400],"action":"left-up"}', "3 decimals"),
    ('{"target":"papilla","bbox":[1.100,0.200,0.300,0.400],"action":"left-up"}', "above 1"),
    ('{"target":"papilla","bbox":[0.800,0.200,0.300,0.400],"action":"left-up"}', "leaves the image"),
    ('{"target":"papilla","bbox":[0.100,0.700,0.300,0.400],"action":"left-up"}', "leaves the image"),
    ('{"target":"papilla","bbox":[0.100,0.200,0.000,0.400],"action":"left-up"}', "empty"),
    ('{"target":"PAPILLA","bbox":[0.100,0.200,0.300,0.400],"action":"left-up"}', "unknown target"),
]


@pytest.mark.parametrize(("text", "reason"), MALFORMED)
def test_malformed_is_a_failure_with_reason(text: str, reason: str) -> None:
    result = parse_decision(text)
    assert isinstance(result, FormatFailure)
    assert reason in result.reason


def test_format_rejects_unknown_and_inexpressible() -> None:
    with pytest.raises(ValueError):
        format_decision("duct", Box(0.1, 0.1, 0.1, 0.1), Action.STOP)
    with pytest.raises(ValueError):
        format_decision(Target.LUMEN, Box(0.5, 0.5, 0.0, 0.1), Action.STOP)


milli = st.integers(0, 999)


@st.composite
def decisions(draw: st.DrawFn) -> ParsedDecision:
    x, y = draw(milli), draw(milli)
    w, h = draw(st.integers(1, 1000 - x)), draw(st.integers(1, 1000 - y))
    box = Box(x / 1000, y / 1000, w / 1000, h / 1000)
    return ParsedDecision(draw(st.sampled_from(list(Target))), box, draw(st.sampled_from(list(Action))))


@given(decisions())
def test_parse_inverts_format(decision: ParsedDecision) -> None:
    text = format_decision(decision.target, decision.box, decision.action)
    assert parse_decision(text) == decision
    grammar = DecisionGrammar()
    state = grammar.advance(grammar.start, text)
    assert state is not None and grammar.is_complete(state)


@given(st.floats(0, 1), st.floats(0, 1), st.floats(0.001, 1), st.floats(0.001, 1))
def test_any_valid_box_formats_to_a_parseable_text(x: float, y: float, w: float, h: float) -> None:
    box = Box(x, y, min(w, 1 - x), min(h, 1 - y))
    try:
        text = format_decision(Target.LUMEN, box, Action.FORWARD)
    except ValueError:
        return  # too small or at the border at 3 decimals: refused, not distorted
    assert isinstance(parse_decision(text), ParsedDecision)


def test_grammar_forces_the_scaffold_and_rejects_bad_text() -> None:
    grammar = DecisionGrammar()
    assert grammar.forced_text(grammar.start) == '{"target":"'
    state = grammar.advance(grammar.start, '{"target":"lumen')
    assert state is not None and grammar.forced_text(state) == '","bbox":[0.'  # x < 1 leaves room for w
    assert grammar.advance(grammar.start, '{"target":"duct') is None
    assert grammar.advance(grammar.start, '{"target":"lumen","bbox":[0.600,0.000,0.5') is None  # x + w > 1
    after_one = grammar.advance(grammar.start, '{"target":"lumen","bbox":[0.100,0.100,0.900,0.100],"action":"left')
    assert after_one is not None and not grammar.is_complete(after_one)  # "left" or "left-up"/"left-down"
